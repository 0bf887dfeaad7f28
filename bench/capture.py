"""Full-rate capture beside a running scan: Aravis's fake camera at the DFM 37UX178's full
3072 x 2048, in each pixel format the fake offers, at 30 and 60 fps, feeding the live service.

    .venv/bin/python -m fzascan.bench.capture [--seconds 6] [--rates 30 60] [--formats Mono8 ...] [--out DIR]

For each format and rate it first reads the stream alone for a few seconds (what the fake
camera and the driver deliver on this machine with nothing else running here), then starts
the real app (``create_app`` on uvicorn, 127.0.0.1, the
DFM camera model, scanning every frame it can), lets it warm up, and over ``seconds``
reports from ``/health`` (once the worker has warmed up): frames the driver delivered, the stream's incomplete, failed and
underrun buffers and the reads that found every buffer out (starved), frames the worker
scanned and dropped (the one-slot mailbox replaces unscanned frames by design), the
driver's unpack time per frame, and the CPU this process used (all its threads: Aravis's
stream thread, the driver's copy, the scans) in cores. Then, with the scan still running,
it times one frame's unpack plus the worker's own check and binning
(``pipeline.scan.check_frame`` and ``bin_frame``, straight from the integers, at the DFM's
automatic factor for the frame's shape) on a
buffer of that format, and does the same for ``Mono12p``, which the fake does not offer.

The fake camera's sensor is 2048 x 2048; its sensor-width register is raised to 3072 before
the settings are applied (:class:`FullSensorFake`). GigE Vision discovery stays off.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from fzascan.bench import harness
from fzascan.bench.common import machine
from fzascan.drivers.aravis import AravisDriver, load_aravis
from fzascan.drivers.formats import packed_row_bytes, unpack
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import auto_binning, bin_frame, check_frame

WIDTH, HEIGHT = 3072, 2048


class FullSensorFake(AravisDriver):
    """The fake camera with the DFM's 3072 x 2048 sensor."""

    def _configure_device(self, cam: Any) -> None:
        aravis = self._aravis
        cam.get_device().write_register(aravis.FAKE_CAMERA_REGISTER_SENSOR_WIDTH, WIDTH)
        cam.get_device().write_register(aravis.FAKE_CAMERA_REGISTER_SENSOR_HEIGHT, HEIGHT)


def fake_formats() -> list[str]:
    aravis = load_aravis(fake=True)
    cam = aravis.Camera.new("Fake_1")
    return list(cam.dup_available_pixel_formats_as_strings())


class Service(harness.AppServer):
    """The app on uvicorn in a thread of this process, on loopback."""

    def __init__(self, driver: AravisDriver, journal: Path) -> None:
        from fzascan.service.app import create_app
        from fzascan.service.settings import Settings

        settings = Settings(driver="aravis", camera="dfm37ux178", journal_path=journal, web=False)
        super().__init__(create_app(settings, driver))

    def health(self) -> dict[str, Any]:
        return dict(httpx.get(f"{self.url}/health", timeout=10).json())


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def loadavg() -> float:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except OSError:
        return float("nan")


def unpack_bin_ms(pixel_format: str, repeats: int) -> dict[str, float]:
    """One full frame's unpack + check + binning, as the worker does it (ms)."""
    rng = np.random.default_rng(0)
    size = packed_row_bytes(pixel_format, WIDTH) * HEIGHT
    buf = rng.integers(0, 256, size=size, dtype=np.uint8)
    if pixel_format == "Mono16":
        buf.view("<u2")[:] &= 0x0FFF
    shape = unpack(
        buf, width=WIDTH, height=HEIGHT, pixel_format=pixel_format
    ).shape  # (compiles or loads the kernels)
    factor = auto_binning(PRESETS["dfm37ux178"], shape, 400.0)  # a Bayer plane is half size
    t_unpack, t_total = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pixels = unpack(buf, width=WIDTH, height=HEIGHT, pixel_format=pixel_format)
        t1 = time.perf_counter()
        bin_frame(check_frame(pixels), factor)  # as the worker does it
        t2 = time.perf_counter()
        t_unpack.append(1e3 * (t1 - t0))
        t_total.append(1e3 * (t2 - t0))
        time.sleep(0.02)  # interleave with the scan rather than hog a core
    return {
        "unpack_ms_median": statistics.median(t_unpack),
        "unpack_bin_ms_median": statistics.median(t_total),
        "unpack_bin_ms_max": max(t_total),
        "bin_factor": factor,
    }


def driver_alone(pixel_format: str, fps: float, seconds: float) -> dict[str, float]:
    """The same stream read in a loop with nothing else in this process: what the fake
    camera and the driver deliver on this machine before any scanning."""
    driver = FullSensorFake(
        "Fake_1", pixel_format=pixel_format, roi=(0, 0, WIDTH, HEIGHT), frame_rate=fps, link_policy="off"
    )
    with driver:
        driver.start()
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:  # the first buffers queue up during the start
            driver.read(2.0)
        n0, c0, t0 = driver.stats.delivered, cpu_s(), time.monotonic()
        while time.monotonic() - t0 < seconds:
            driver.read(2.0)
        span = time.monotonic() - t0
        return {
            "alone_fps": round((driver.stats.delivered - n0) / span, 2),
            "alone_cpu_cores": round((cpu_s() - c0) / span, 2),
        }


def run_one(
    pixel_format: str, *, fps: float, seconds: float, warmup_s: float, repeats: int
) -> dict[str, Any]:
    alone = driver_alone(pixel_format, fps, min(seconds, 3.0))
    driver = FullSensorFake(
        "Fake_1", pixel_format=pixel_format, roi=(0, 0, WIDTH, HEIGHT), frame_rate=fps, link_policy="off"
    )
    with tempfile.TemporaryDirectory() as tmp, Service(driver, Path(tmp) / "journal.sqlite3") as svc:
        deadline = time.monotonic() + 180  # the worker warms its scan threads up first
        while svc.health()["worker"]["state"] == "starting":
            if time.monotonic() > deadline:
                raise RuntimeError("the service did not finish warming up in 180 s")
            time.sleep(0.5)
        time.sleep(warmup_s)
        h0, c0, t0 = svc.health(), cpu_s(), time.monotonic()
        time.sleep(seconds)
        h1, c1, t1 = svc.health(), cpu_s(), time.monotonic()
        beside = unpack_bin_ms(pixel_format, repeats)
        load = loadavg()
    span = t1 - t0
    d0, d1, w0, w1 = h0["driver"], h1["driver"], h0["worker"], h1["worker"]

    def delta(a: dict[str, Any], b: dict[str, Any], key: str) -> int:
        return int(b[key]) - int(a[key])

    delivered = delta(d0, d1, "delivered")
    return {
        "format": pixel_format,
        "fps_set": fps,
        "seconds": round(span, 2),
        "delivered": delivered,
        "delivered_fps": round(delivered / span, 2),
        "incomplete": delta(d0, d1, "incomplete"),
        "failed": delta(d0, d1, "failed"),
        "underruns": delta(d0, d1, "underruns"),
        "starved": delta(d0, d1, "starved"),
        "timeouts": delta(d0, d1, "timeouts"),
        "scanned": delta(w0, w1, "frames_scanned"),
        "mailbox_dropped": delta(w0, w1, "frames_dropped"),
        "driver_unpack_ms": d1["unpack_ms"],
        "cpu_cores": round((c1 - c0) / span, 2),
        "loadavg_1min": load,
        **alone,
        **{k: round(v, 2) if isinstance(v, float) else v for k, v in beside.items()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="full-rate fake-camera capture beside the live service")
    parser.add_argument("--seconds", type=float, default=6.0, help="measured window per configuration")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds before the window")
    parser.add_argument("--rates", type=float, nargs="+", default=[30.0, 60.0])
    parser.add_argument("--formats", nargs="+", help="default: every format the fake offers")
    parser.add_argument("--repeats", type=int, default=15, help="unpack + bin timings per configuration")
    parser.add_argument("--out", type=Path, default=Path("bench-out/capture"))
    args = parser.parse_args(argv)

    offered = fake_formats()
    formats = args.formats or offered
    rows, skipped = [], {}
    for fmt in formats:
        try:
            packed_row_bytes(fmt, WIDTH)
        except ValueError as exc:
            skipped[fmt] = str(exc)
            continue
        for fps in args.rates:
            rows.append(
                run_one(fmt, fps=fps, seconds=args.seconds, warmup_s=args.warmup, repeats=args.repeats)
            )
            print(json.dumps(rows[-1]), flush=True)
    mono12p = unpack_bin_ms("Mono12p", args.repeats * 2)

    print(f"\n## Capture: fake camera at {WIDTH} x {HEIGHT}, the live service scanning (DFM model)\n")
    print(
        "| format | fps set | driver alone fps | delivered fps | incomplete | failed | underruns | starved | "
        "scanned | mailbox dropped | unpack ms (driver) | unpack + bin ms (median / max) | CPU cores |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['format']} | {r['fps_set']:g} | {r['alone_fps']:.1f} | {r['delivered_fps']:.1f} | "
            f"{r['incomplete']} | {r['failed']} | "
            f"{r['underruns']} | {r['starved']} | {r['scanned']} | {r['mailbox_dropped']} | "
            f"{r['driver_unpack_ms']} | {r['unpack_bin_ms_median']:.1f} / {r['unpack_bin_ms_max']:.1f} | "
            f"{r['cpu_cores']:.2f} |"
        )
    print(
        f"\nMono12p (not offered by the fake), beside the last scan: unpack {mono12p['unpack_ms_median']:.2f} ms, "
        f"unpack + bin {mono12p['unpack_bin_ms_median']:.1f} ms median, {mono12p['unpack_bin_ms_max']:.1f} ms max"
    )
    for fmt, why in skipped.items():
        print(f"skipped {fmt}: {why}")
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine(), "offered": offered, "rows": rows, "mono12p": mono12p, "skipped": skipped}
    (args.out / "results.json").write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
