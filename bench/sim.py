"""Cost of the scene simulator, effect by effect.

    .venv/bin/python -m fzascan.bench.sim [--out DIR] [--repeats N]

Times one 512 x 512 ``paper-sim`` frame (QR version 3, 200 mm at 250 mm) with no effects,
with each effect alone, and with all effects together; prints a table and writes
``results.json``. Medians over repeats; the machine is shared, so read the ratios to the
no-effect time, measured in the same run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from fzascan.bench.common import machine, timed
from fzascan.pipeline.sim import Scene, render

EACH: list[dict[str, Any]] = [
    {"name": "binary_mask"},
    {"name": "finite_aperture", "radius_mm": 3.0},
    {"name": "broadband", "band_nm": [440, 700]},
    {"name": "pixel_integration"},
    {"name": "mask_misalignment", "shift_mm": [0.05, 0.0], "distance_error": 0.02},
    {"name": "display_pixels", "pitch_mm": 0.25, "fill": 0.8},
    {"name": "motion_blur", "length_mm": 2.0},
    {"name": "vignetting"},
    {"name": "ambient_light", "fraction": 0.5},
    {"name": "exposure_drift", "sigma": 0.02},
    {"name": "shot_noise", "photons": 200000},
    {"name": "read_noise", "electrons": 5},
    {"name": "gaussian_noise", "snr_db": 25},
    {"name": "saturation", "level": 0.95},
    {"name": "quantize", "bits": 12},
    {"name": "black_level", "adu": 64},
]


def scene(effects: list[dict[str, Any]]) -> Scene:
    obj = {"kind": "qr", "payload": "BENCH", "version": 3, "ecc": "M", "side_mm": 200, "distance_mm": 250}
    return Scene.from_dict({"camera": "paper-sim", "objects": [obj], "effects": effects, "seed": 1})


def render_ms(s: Scene, repeats: int) -> float:
    return timed(lambda: render(s), repeats).median


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="simulator cost per effect")
    parser.add_argument("--out", type=Path, default=Path("bench-out/sim"))
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    base = render_ms(scene([]), args.repeats)
    rows: list[dict[str, Any]] = [{"effects": "none", "ms": base}]
    for effect in EACH:
        effects = [{"name": "quantize", "bits": 12}, effect] if effect["name"] == "black_level" else [effect]
        rows.append({"effects": effect["name"], "ms": render_ms(scene(effects), args.repeats)})
    rows.append({"effects": "all", "ms": render_ms(scene(EACH), args.repeats)})
    print("## Simulator, one 512 x 512 paper-sim frame\n| effects | ms | x no effects |\n|---|---|---|")
    for r in rows:
        print(f"| {r['effects']} | {r['ms']:.1f} | {r['ms'] / base:.2f} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    print(f"\nwrote {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
