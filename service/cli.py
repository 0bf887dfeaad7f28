"""The ``fzascan`` console script: thin subcommands over the pipeline and the drivers.

Each subcommand parses its flags, calls the layer that does the work (``pipeline.scan``,
``pipeline.sim``, ``pipeline.calibrate``, ``drivers.factory`` and ``drivers.recording``,
``service.app``, ``service.batch``, ``service.doctor``) and prints the outcome; long ones
(``record``, ``calibrate``, ``batch``) show a bar on a terminal and plain lines when piped.

``fzascan scan FRAME...``      scan frame files and print what was decoded
``fzascan simulate SCENE.json`` render a frame of a scene with exactly its effects
``fzascan record --driver ...``  write a recording (sim, aravis, v4l2 or replay)
``fzascan devices``             list the cameras each driver can see
``fzascan serve``               the live service (REST, websocket, SSE, kiosk page)
``fzascan bench``               what accuracy costs in time (``fzascan bench --help``)
``fzascan calibrate``           the mask distance from frames at known distances
``fzascan doctor``              check the camera install (udev, usbfs, link, formats, ...)
``fzascan tail``                follow results from NATS JetStream
``fzascan batch``               re-scan recordings on Dask

Exit status: 0 when every input was processed (a frame without a code is a normal result),
2 when any input could not be read or was invalid (each gets a one-line error on stderr and
the others are still processed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
from pydantic import ValidationError

from fzascan.drivers import aravis, v4l2
from fzascan.drivers.base import DriverError
from fzascan.drivers.factory import CameraError, DriverSpec, load_camera, make_driver
from fzascan.drivers.frame_files import FrameFileError, read_frame, write_frame
from fzascan.drivers.recording import RecordingError, record_driver, write_recording
from fzascan.drivers.sim import SceneError, load_scene, scene_frames
from fzascan.pipeline.admm import ADMMParams
from fzascan.pipeline.calibrate import calibrate
from fzascan.pipeline.decode import DECODERS, DEFAULT_ORDER, to_gray8
from fzascan.pipeline.optics import PRESETS, CameraModel
from fzascan.pipeline.scan import InvalidFrameError, ScanOptions, ScanResult, scan
from fzascan.pipeline.sim import render

from . import doctor, logs
from .progress import Progress
from .results import JournalError
from .settings import Settings, format_errors

EXIT_BAD_INPUT = 2


class CliError(Exception):
    """A usage or input problem reported as one line, exit status 2."""


def _camera(spec: str) -> CameraModel:
    try:
        return load_camera(spec)
    except CameraError as exc:
        raise CliError(str(exc)) from None


def _scene(path: Path) -> Any:
    try:
        return load_scene(path)
    except SceneError as exc:
        raise CliError(str(exc)) from None


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError("must be >= 0")
    return value


def _add_scan_options(sp: argparse.ArgumentParser) -> None:
    """The scan settings ``scan`` and ``batch`` share (``batch`` must scan as ``scan`` does)."""
    sp.add_argument("--z-range-mm", nargs=2, type=float, metavar=("MIN", "MAX"), default=(100.0, 400.0))
    sp.add_argument("--focus", choices=("fast", "sweep"), default="fast")
    sp.add_argument("--metric", default="wtn", help="focus metric (default: wtn)")
    sp.add_argument("--iterations", type=_positive_int, default=20, help="ADMM iterations")
    sp.add_argument("--tau", type=float, default=0.3, help="TV weight on the normalised frame")
    sp.add_argument("--binning", default="auto", help="'auto' or an integer factor")
    sp.add_argument(
        "--decoders",
        default=",".join(DEFAULT_ORDER),
        help=f"comma-separated order from {', '.join(DECODERS)}",
    )
    sp.add_argument(
        "--no-distance-fit",
        action="store_true",
        help="keep the focus search's distance (skip fitting the decoded code's shadow)",
    )
    sp.add_argument(
        "--no-cross-check",
        action="store_true",
        help="do not run the other decoders on a decoded image (confirmed_by stays empty)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fzascan", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    sp = sub.add_parser("scan", help="scan frame files for QR codes")
    sp.add_argument("frames", nargs="+", metavar="FRAME", help="PNG (8/16-bit), TIFF or .npy frame")
    sp.add_argument("--camera", default="paper-sim", help="preset name or camera JSON file")
    _add_scan_options(sp)
    sp.add_argument("--json", action="store_true", help="one JSON object per frame and line")
    sp.add_argument("--save-dir", type=Path, help="write backprop, reconstruction and focus-curve PNGs")

    sm = sub.add_parser("simulate", help="render a frame of a scene JSON file")
    sm.add_argument("scene", type=Path)
    sm.add_argument("-o", "--output", type=Path, required=True, help="frame file (.png 16-bit or .npy)")
    sm.add_argument("--truth", type=Path, help="write the ground truth JSON here")

    sr = sub.add_parser("record", help="write a recording (manifest.json + 16-bit PNG frames)")
    sr.add_argument(
        "--driver", choices=("sim", "aravis", "v4l2", "replay"), default="sim", help="frame source"
    )
    sr.add_argument("--device", help="camera id (aravis), device node (v4l2) or recording directory (replay)")
    sr.add_argument("--camera", default="dfm37ux178", help="camera model for the manifest (aravis, v4l2)")
    sr.add_argument("--exposure-us", type=float)
    sr.add_argument("--gain-db", type=float)
    sr.add_argument("--timeout-s", type=float, default=5.0, help="per-frame read timeout")
    sr.add_argument("--scene", type=Path, action="append", help="scene JSON (sim); repeat to cycle scenes")
    sr.add_argument("--frames", type=_positive_int, default=10)
    sr.add_argument("--fps", type=float, default=10.0, help="timestamps of the recording (sim)")
    sr.add_argument(
        "--sweep-distance", nargs=2, type=float, metavar=("MIN", "MAX"), help="move all objects linearly"
    )
    sr.add_argument("--vary-payload", action="store_true", help="append the frame number to every payload")
    sr.add_argument("--out", type=Path, required=True)

    sv = sub.add_parser("serve", help="run the live scanning service")
    sv.add_argument("--driver", choices=("replay", "sim", "aravis", "v4l2"))
    sv.add_argument("--source", help="recording directory (replay) or scene JSON (sim)")
    sv.add_argument("--device", help="camera id (aravis) or device node (v4l2)")
    sv.add_argument("--camera", help="preset or camera JSON (replay: the manifest's by default)")
    sv.add_argument("--host")
    sv.add_argument("--port", type=int)
    sv.add_argument("--no-web", action="store_true", help="API only, no kiosk page (headless daemon)")
    sv.add_argument("--log-format", choices=("text", "json"), help="default: json with --no-web, else text")
    sv.add_argument("--env-file", type=Path, help="settings file of FZASCAN_* lines")

    sub.add_parser(
        "bench", help="what accuracy costs in time (tables, JSON, plots); see 'fzascan bench --help'"
    )

    sc = sub.add_parser(
        "calibrate", help="estimate the mask distance from frames of a target at known distances"
    )
    sc.add_argument(
        "frames", nargs="+", metavar="FRAME:Z_MM", help="a frame file and its known distance in mm"
    )
    sc.add_argument("--camera", default="paper-sim", help="the camera to correct (preset or JSON)")
    sc.add_argument("--fit-zone-radius", action="store_true", help="fit r1 too (needs two or more distances)")
    sc.add_argument("-o", "--output", type=Path, required=True, help="camera JSON to write")

    sd = sub.add_parser("devices", help="list the cameras each driver can see")
    sd.add_argument(
        "--gige",
        action="store_true",
        help="also discover GigE Vision cameras (broadcasts on every interface)",
    )
    sd.add_argument("--fake", action="store_true", help="include Aravis's fake camera")

    sdr = sub.add_parser("doctor", help="check the camera install (udev, usbfs, link, formats, ...)")
    sdr.add_argument("--json", action="store_true", help="one JSON list of the checks")

    st = sub.add_parser("tail", help="follow results from NATS JetStream as JSON lines")
    st.add_argument("--nats", required=True, metavar="URL", help="server URL(s), comma-separated")
    st.add_argument("--stream", default="FZASCAN")
    st.add_argument("--subject", default="fzascan.*.*.results", help="subject, wildcards allowed")
    st.add_argument("--after", type=_positive_int, default=0, help="skip results with this id or less")
    st.add_argument("--new", action="store_true", help="only results published from now on")
    st.add_argument("--count", type=_positive_int, help="stop after this many results")
    st.add_argument("--creds", help="credentials file (user/password/token: FZASCAN_NATS_* variables)")
    st.add_argument("--nkey-seed", help="NKey seed file")
    st.add_argument("--tls-ca", help="CA bundle of a TLS broker")

    sb = sub.add_parser("batch", help="scan recordings and frame folders on Dask (JSON lines, resumable)")
    sb.add_argument(
        "sources", nargs="+", metavar="SOURCE", help="recording folder, folder of frames or frame"
    )
    sb.add_argument("--out", type=Path, required=True, help="JSON lines; frames already in it are skipped")
    sb.add_argument("--camera", help="preset or camera JSON (default: the manifest's, else paper-sim)")
    sb.add_argument("--workers", type=_positive_int, help="local worker processes (default: one per core)")
    sb.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786")
    _add_scan_options(sb)
    return parser


def _scan_options(args: argparse.Namespace) -> ScanOptions:
    binning: int | str = args.binning
    if binning != "auto":
        try:
            binning = int(binning)
        except ValueError:
            raise CliError(f"--binning must be 'auto' or an integer, got {args.binning!r}") from None
    try:
        return ScanOptions(
            z_range_mm=(float(args.z_range_mm[0]), float(args.z_range_mm[1])),
            focus=args.focus,
            metric=args.metric,
            admm=ADMMParams(tau=args.tau, iterations=args.iterations),
            decoders=tuple(d.strip() for d in args.decoders.split(",") if d.strip()),
            binning=binning,
            refine_distance=not args.no_distance_fit,
            confirm=not args.no_cross_check,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _result_json(path: str, result: ScanResult) -> dict[str, Any]:
    out = {"file": path, **result.to_dict(include_curve=False)}
    out.pop("sequence")
    return out


def _save_images(save_dir: Path, stem: str, result: ScanResult) -> None:
    import matplotlib  # only for --save-dir: slow to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    save_dir.mkdir(parents=True, exist_ok=True)
    for name, image in (("backprop", result.backprop), ("recon", result.reconstruction)):
        if image is not None and not cv2.imwrite(str(save_dir / f"{stem}.{name}.png"), to_gray8(image)):
            raise OSError(f"cannot write {save_dir / f'{stem}.{name}.png'}")
    fig, ax = plt.subplots(figsize=(5, 3), dpi=100)
    ax.plot(result.focus.distances_mm, result.focus.scores, "o-", ms=3)
    ax.axvline(result.distance_mm, color="tab:red", lw=1)
    ax.set_xlabel("distance (mm)")
    ax.set_ylabel(result.focus.metric)
    ax.set_title(
        f"{result.focus.strategy}: {result.distance_mm:.1f} mm, {result.focus.planes_evaluated} planes"
    )
    fig.tight_layout()
    fig.savefig(save_dir / f"{stem}.focus.png")
    plt.close(fig)


def cmd_scan(args: argparse.Namespace) -> int:
    camera = _camera(args.camera)
    options = _scan_options(args)
    status = 0
    for path in args.frames:
        try:
            frame = read_frame(path)
            result = scan(frame, camera, options)
        except (FrameFileError, InvalidFrameError) as exc:
            print(f"fzascan: {path}: {exc}", file=sys.stderr)
            status = EXIT_BAD_INPUT
            continue
        if args.json:
            print(json.dumps(_result_json(path, result)), flush=True)
        else:
            texts = ", ".join(repr(c.text) for c in result.codes) or "no code"
            print(
                f"{path}: {result.distance_mm:.1f} mm: {texts} ({result.timings_ms['total']:.0f} ms)",
                flush=True,
            )
        if args.save_dir is not None:
            try:
                _save_images(args.save_dir, Path(path).stem, result)
            except OSError as exc:
                print(f"fzascan: {path}: cannot save images: {exc}", file=sys.stderr)
                status = EXIT_BAD_INPUT
    return status


def cmd_simulate(args: argparse.Namespace) -> int:
    scene = _scene(args.scene)
    try:
        frame, truth = render(scene)
    except ValueError as exc:
        raise CliError(f"{args.scene}: {exc}") from None
    try:
        write_frame(args.output, frame)
        if args.truth is not None:
            write_frame(args.truth.with_suffix(".object.npy"), truth["object_image"])
            meta = {k: v for k, v in truth.items() if k != "object_image"}
            meta["object_image"] = str(args.truth.with_suffix(".object.npy").name)
            meta["scene"] = scene.to_dict()
            args.truth.write_text(json.dumps(meta, indent=2))
    except (OSError, FrameFileError) as exc:
        raise CliError(f"{args.output}: {exc}") from None
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    if args.driver == "sim":
        return _record_scenes(args)
    if args.driver == "replay" and not args.device:
        raise CliError("--driver replay needs --device RECORDING_DIR")
    source = Path(args.device) if args.driver == "replay" else None
    spec = DriverSpec(args.driver, source=source, device=None if source else args.device, fps=0)
    controls = {
        k: v for k, v in (("exposure_us", args.exposure_us), ("gain_db", args.gain_db)) if v is not None
    }
    progress = Progress(args.frames, sys.stderr, "fzascan record")
    try:
        driver = make_driver(spec)
        done = record_driver(
            driver,
            args.out,
            args.frames,
            args.timeout_s,
            default_camera=lambda: _camera(args.camera),
            controls=controls,
            on_frame=lambda written, skipped: progress.update(skipped=skipped),
            on_skip=lambda exc: print(f"fzascan: {exc}", file=sys.stderr),
        )
    except (DriverError, RecordingError) as exc:
        raise CliError(str(exc)) from None
    finally:
        progress.close()
    print(f"{args.out}: {done.written} frames ({done.skipped} skipped) from {done.camera_id}", flush=True)
    return 0


def _record_scenes(args: argparse.Namespace) -> int:
    if not args.scene:
        raise CliError("--driver sim needs at least one --scene")
    scenes = [_scene(p) for p in args.scene]
    progress = Progress(args.frames, sys.stderr, "fzascan record")
    try:
        frames = scene_frames(scenes, args.frames, args.fps, args.sweep_distance, args.vary_payload)
        write_recording(args.out, scenes[0].camera, frames, on_frame=lambda written: progress.update())
    except (SceneError, RecordingError) as exc:
        raise CliError(str(exc)) from None
    finally:
        progress.close()
    print(f"{args.out}: {args.frames} frames", flush=True)
    return 0


def cmd_devices(args: argparse.Namespace) -> int:
    try:
        for dev in aravis.list_devices(allow_gige=args.gige, fake=args.fake):
            print(json.dumps({"driver": "aravis", **dev}))
    except DriverError as exc:
        print(f"fzascan: aravis: {exc}", file=sys.stderr)
    for node in v4l2.list_devices():
        print(json.dumps({"driver": "v4l2", **v4l2.describe_device(node)}))
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    results = doctor.run(doctor.Host())
    print(json.dumps(doctor.to_json(results)) if args.json else doctor.render(results))
    return doctor.exit_status(results)


def _calibration_frames(specs: Sequence[str]) -> tuple[list[Any], list[float]]:
    """The frames and known distances of ``FILE:DISTANCE_MM`` arguments."""
    frames, distances = [], []
    for spec in specs:
        path, sep, z = spec.rpartition(":")
        try:
            distance = float(z)
        except ValueError:
            distance = float("nan")
        if not sep or not distance > 0:
            raise CliError(f"{spec}: give each frame as FILE:DISTANCE_MM")
        try:
            frames.append(read_frame(path))
        except FrameFileError as exc:
            raise CliError(f"{path}: {exc}") from None
        distances.append(distance)
    return frames, distances


class _Reported(Sequence[Any]):
    """The calibration frames, telling ``progress`` as each is taken: ``calibrate`` measures
    them one by one in order, so taking frame i means frame i - 1 is measured."""

    def __init__(self, frames: Sequence[Any], progress: Progress) -> None:
        self.frames, self.progress = frames, progress

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: Any) -> Any:
        return self.frames[index]

    def __iter__(self) -> Iterator[Any]:
        for i, frame in enumerate(self.frames):
            if i:
                self.progress.update()
            yield frame


def cmd_calibrate(args: argparse.Namespace) -> int:
    camera = _camera(args.camera)
    frames, distances = _calibration_frames(args.frames)
    progress = Progress(len(frames), sys.stderr, "fzascan calibrate")
    try:
        result = calibrate(
            _Reported(frames, progress), distances, camera, fit_zone_radius=args.fit_zone_radius
        )
        progress.update()  # the last frame
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        progress.close()
    try:
        args.output.write_text(json.dumps(result.camera.to_dict(), indent=2) + "\n")
    except OSError as exc:
        raise CliError(f"{args.output}: cannot write: {exc.strerror or exc}") from None
    print(json.dumps(result.to_dict()))
    return 0


def _serve_settings(args: argparse.Namespace) -> Settings:
    overrides: dict[str, Any] = {
        k: v
        for k, v in {
            "driver": args.driver,
            "source": args.source,
            "device": args.device,
            "camera": args.camera,
            "host": args.host,
            "port": args.port,
        }.items()
        if v is not None
    }
    if args.no_web:
        overrides["web"] = False
    if args.env_file is not None and not args.env_file.is_file():
        raise CliError(f"{args.env_file}: no such settings file")
    try:
        return Settings(_env_file=args.env_file, **overrides)  # type: ignore[call-arg]
    except (ValidationError, ValueError) as exc:
        raise CliError(f"invalid settings: {format_errors(exc)}") from None


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn  # the web stack, only for serve

    from .app import create_app, server_options

    settings = _serve_settings(args)
    logs.configure(args.log_format or ("json" if not settings.web else "text"))
    try:
        app = create_app(settings)
        if settings.web:
            print(f"fzascan: kiosk page at http://{settings.host}:{settings.port}/", flush=True)
        uvicorn.run(
            app,
            host=settings.host,
            port=settings.port,
            log_config=None,
            **server_options(settings),  # connection limit, websocket implementation, shutdown bound
        )
    except (DriverError, RecordingError, JournalError, CameraError, SceneError) as exc:
        raise CliError(str(exc)) from None
    return 0


def cmd_tail(args: argparse.Namespace) -> int:
    import asyncio

    import nats.errors  # the fleet extra

    from .fleet import FleetConfig, follow

    config = FleetConfig(
        servers=tuple(s.strip() for s in args.nats.split(",") if s.strip()),
        stream=args.stream,
        subject=args.subject,
        user=os.environ.get("FZASCAN_NATS_USER"),
        password=os.environ.get("FZASCAN_NATS_PASSWORD"),
        token=os.environ.get("FZASCAN_NATS_TOKEN"),
        creds_file=args.creds,
        nkey_seed_file=args.nkey_seed,
        tls_ca_file=args.tls_ca,
    )
    shown = 0

    def show(record: dict[str, Any]) -> bool:
        nonlocal shown
        print(json.dumps(record), flush=True)
        shown += 1
        return args.count is None or shown < args.count

    if args.count == 0:
        return 0
    try:
        asyncio.run(follow(config, args.subject, show, after_id=args.after, new_only=args.new))
    except (OSError, TimeoutError, nats.errors.Error) as exc:
        raise CliError(f"tail: {config.scrub(f'{type(exc).__name__}: {exc}')}") from None
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from .batch import BatchError, expand_sources, make_client, pending, run_batch, summarise

    if args.workers is not None and args.scheduler is not None:
        raise CliError("--workers is for the local cluster; an existing scheduler has its own")
    if args.workers == 0:
        raise CliError("--workers must be at least 1")
    options = dataclasses.replace(_scan_options(args), keep_images=False)  # none travel back
    camera = _camera(args.camera) if args.camera else None
    tasks, source_errors = expand_sources(args.sources, camera, PRESETS["paper-sim"])
    for message in source_errors:
        print(f"fzascan: {message}", file=sys.stderr)
    try:
        # nothing left to scan (a finished batch run again): no cluster to start
        client, cluster = (
            make_client(args.workers, args.scheduler) if pending(tasks, args.out) else (None, None)
        )
        try:
            run = run_batch(
                tasks,
                options,
                args.out,
                client,
                on_error=lambda line: print(f"fzascan: {line['file']}: {line['error']}", file=sys.stderr),
            )
        finally:
            if client is not None:
                client.close()
            if cluster is not None:
                cluster.close()
        summary = summarise(tasks, args.out)
    except BatchError as exc:
        raise CliError(str(exc)) from None
    rate = run.scanned / run.scan_s if run.scan_s > 0 else 0.0
    print(
        f"{args.out}: {run.scanned} frames scanned ({run.skipped} already there, {run.errors} errors) "
        f"on {run.workers} workers in {run.scan_s:.1f} s ({rate:.2f} frames/s)",
        flush=True,
    )
    if summary is not None:
        d = summary["distance_error_pct"]
        dist = (
            "no distance"
            if d is None
            else f"distance error mean {d['mean']:.2f} %, median {d['median']:.2f} %, max {d['max']:.2f} %"
        )
        print(
            f"truth: {summary['frames_with_truth']} frames, recognition {summary['recognition_pct']:.1f} %, {dist}"
        )
    return EXIT_BAD_INPUT if run.errors or source_errors else 0


COMMANDS = {
    "scan": cmd_scan,
    "simulate": cmd_simulate,
    "record": cmd_record,
    "devices": cmd_devices,
    "doctor": cmd_doctor,
    "serve": cmd_serve,
    "calibrate": cmd_calibrate,
    "tail": cmd_tail,
    "batch": cmd_batch,
}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bench"]:  # its own options, parsed by bench.run from the protocol registry
        from fzascan.bench.run import main as bench_main

        return bench_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except CliError as exc:
        print(f"fzascan: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
