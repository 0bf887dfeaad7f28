"""Frames per second of the sim driver: the shadow rendered once, each frame only scaled,
clipped, given its noise and digitised.

    .venv/bin/python -m fzascan.bench.sim_driver [--out DIR] [--frames N]

Streams a QR version 3 symbol (200 mm at 250 mm) at rate 0 (a frame as soon as one is read)
from a 512 x 512 ``paper-sim`` camera and from the ``dfm37ux178`` preset, with no light
effects and with vignetting, flicker and a light schedule; times the render when the driver
opens and each read (medians over the frames); prints a table and writes ``results.json``.
The machine is shared, so read each row against the others of the same run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from fzascan.bench.common import elapsed_ms, machine, timed
from fzascan.drivers.sim import SimDriver
from fzascan.pipeline.sim import Scene

LIGHT: list[dict[str, Any]] = [
    {"name": "vignetting"},
    {"name": "flicker", "depth": 0.2},
    {"name": "light_schedule", "levels": [[0.0, 1.0], [0.5, 0.5]]},
]
CAMERAS = {"paper-sim": "paper-sim", "dfm37ux178": "dfm37ux178"}


def scene(camera: str, effects: list[dict[str, Any]]) -> Scene:
    obj = {"kind": "qr", "payload": "BENCH", "version": 3, "ecc": "M", "side_mm": 200, "distance_mm": 250}
    return Scene.from_dict({"camera": camera, "objects": [obj], "effects": effects, "seed": 1})


def measure(camera: str, effects: list[dict[str, Any]], frames: int) -> dict[str, Any]:
    s = scene(camera, effects)
    driver = SimDriver(s, fps=0)
    t0 = time.perf_counter()
    driver.open()
    render_ms = elapsed_ms(t0)
    driver.start()
    try:
        read = timed(lambda: driver.read(60.0), frames)
    finally:
        driver.close()
    ms = read.median
    return {
        "camera": camera,
        "shape": list(s.camera.shape),
        "effects": "+".join(e["name"] for e in effects) or "none",
        "render_ms": render_ms,
        "read_ms": ms,
        "read_ms_min": read.min,
        "read_ms_max": read.max,
        "fps": 1000.0 / ms if ms > 0 else float("inf"),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="sim driver frames per second")
    parser.add_argument("--out", type=Path, default=Path("bench-out/sim_driver"))
    parser.add_argument("--frames", type=int, default=30, help="frames timed per row (512 x 512)")
    parser.add_argument("--large-frames", type=int, default=8, help="frames timed per dfm37ux178 row")
    args = parser.parse_args(argv)
    rows: list[dict[str, Any]] = []
    for camera in CAMERAS:
        n = args.frames if camera == "paper-sim" else args.large_frames
        for effects in ([], LIGHT):
            rows.append(measure(camera, effects, n))
    print(
        "## Sim driver, rate 0\n| camera | shape | effects | render ms | read ms | frames/s |\n|---|---|---|---|---|---|"
    )
    for r in rows:
        shape = "x".join(map(str, r["shape"]))
        print(
            f"| {r['camera']} | {shape} | {r['effects']} | {r['render_ms']:.0f} | "
            f"{r['read_ms']:.1f} | {r['fps']:.1f} |"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    print(f"\nwrote {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
