"""The commands on frames: ``scan`` frame files, ``simulate`` a scene, ``record`` a camera or
scenes, ``calibrate`` the mask distance from frames at known distances."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2

from fzascan.drivers.base import DriverError
from fzascan.drivers.factory import DriverSpec, make_driver
from fzascan.drivers.frame_files import FrameFileError, read_frame, write_frame
from fzascan.drivers.recording import RecordingError, record_driver, write_recording
from fzascan.drivers.sim import SceneError, scene_frames
from fzascan.pipeline.calibrate import calibrate
from fzascan.pipeline.decode import to_gray8
from fzascan.pipeline.scan import InvalidFrameError, ScanResult, scan
from fzascan.pipeline.sim import render
from fzascan.service.progress import Progress
from fzascan.service.schema import scan_line

from .common import (
    EXIT_BAD_INPUT,
    CliError,
    add_scan_options,
    camera_model,
    non_negative_int,
    scan_options,
    scene_file,
)


def add_parsers(sub: Any) -> None:
    sp = sub.add_parser("scan", help="scan frame files for QR codes")
    sp.add_argument("frames", nargs="+", metavar="FRAME", help="PNG (8/16-bit), TIFF or .npy frame")
    sp.add_argument("--camera", default="paper-sim", help="preset name or camera JSON file")
    add_scan_options(sp)
    sp.add_argument("--json", action="store_true", help="one JSON object per frame and line")
    sp.add_argument("--save-dir", type=Path, help="write backprop, reconstruction and focus-curve PNGs")
    sp.set_defaults(run=cmd_scan)

    sm = sub.add_parser("simulate", help="render a frame of a scene JSON file")
    sm.add_argument("scene", type=Path)
    sm.add_argument("-o", "--output", type=Path, required=True, help="frame file (.png 16-bit or .npy)")
    sm.add_argument("--truth", type=Path, help="write the ground truth JSON here")
    sm.set_defaults(run=cmd_simulate)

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
    sr.add_argument("--frames", type=non_negative_int, default=10)
    sr.add_argument("--fps", type=float, default=10.0, help="timestamps of the recording (sim)")
    sr.add_argument(
        "--sweep-distance", nargs=2, type=float, metavar=("MIN", "MAX"), help="move all objects linearly"
    )
    sr.add_argument("--vary-payload", action="store_true", help="append the frame number to every payload")
    sr.add_argument("--out", type=Path, required=True)
    sr.set_defaults(run=cmd_record)

    sc = sub.add_parser(
        "calibrate", help="estimate the mask distance from frames of a target at known distances"
    )
    sc.add_argument(
        "frames", nargs="+", metavar="FRAME:Z_MM", help="a frame file and its known distance in mm"
    )
    sc.add_argument("--camera", default="paper-sim", help="the camera to correct (preset or JSON)")
    sc.add_argument("--fit-zone-radius", action="store_true", help="fit r1 too (needs two or more distances)")
    sc.add_argument("-o", "--output", type=Path, required=True, help="camera JSON to write")
    sc.set_defaults(run=cmd_calibrate)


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
    camera = camera_model(args.camera)
    options = scan_options(args)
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
            print(json.dumps(scan_line(path, result)), flush=True)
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
    scene = scene_file(args.scene)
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
    progress = Progress(args.frames, stream=sys.stderr, label="fzascan record")
    try:
        driver = make_driver(spec)
        done = record_driver(
            driver,
            args.out,
            frames=args.frames,
            timeout_s=args.timeout_s,
            default_camera=lambda: camera_model(args.camera),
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
    scenes = [scene_file(p) for p in args.scene]
    progress = Progress(args.frames, stream=sys.stderr, label="fzascan record")
    try:
        frames = scene_frames(
            scenes,
            frames=args.frames,
            fps=args.fps,
            sweep_distance_mm=args.sweep_distance,
            vary_payload=args.vary_payload,
        )
        write_recording(args.out, scenes[0].camera, frames, on_frame=lambda written: progress.update())
    except (SceneError, RecordingError) as exc:
        raise CliError(str(exc)) from None
    finally:
        progress.close()
    print(f"{args.out}: {args.frames} frames", flush=True)
    return 0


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
    camera = camera_model(args.camera)
    frames, distances = _calibration_frames(args.frames)
    progress = Progress(len(frames), stream=sys.stderr, label="fzascan calibrate")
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
