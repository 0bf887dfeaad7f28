"""Low light: the distance of each decoded single frame, and how far the scan says to trust it.

    .venv/bin/python -m fzascan.bench.lowlight_distance [--frames N] [--seed N] [--out DIR]

The frames are ``bench.hard``'s ``low-light`` row (:func:`bench.hard.frames_low_light`:
``bench.realistic``'s optics, binary mask, 440-700 nm, monitor pixels, ambient light, true
mask distance 2 % longer than the model's, mask 50 um off centre, 12-bit, 5e4 photons full
scale; scanned with the "aware" camera model), each through :func:`pipeline.scan.scan` with
default options (the retry ladder included). Per frame: whether the code decoded, the rung
that read it, the result's distance and its source, the error against the true distance, the
shadow fit (start, distance, correlation, accepted) and the result's
``distance_uncertainty_mm``, with the error in units of it (``|z - z_true| / sigma``).

The summary gives recognition and the mean and largest distance error of the decoded frames
(the row's own statistic, restricted to what a client is told a code's distance is), how
many decoded frames are more than :data:`FAR_OFF` off, and how many of those carry an
uncertainty that covers the truth within three sigma. Prints a table and writes
``results.json``.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import render

from . import hard
from .common import finish, machine, percent

#: A decoded frame whose distance is more than this far (relative) from the truth is far off.
FAR_OFF = 0.05


def measure(spec: hard.FrameSpec) -> dict[str, Any]:
    """Render one frame, scan it, and score its distance and uncertainty."""
    ((payload, z_true),) = spec.codes
    pixels, _ = render(spec.scene)
    t0 = time.perf_counter()
    result = scan(pixels, spec.camera, ScanOptions(keep_images=False))
    scan_ms = 1e3 * (time.perf_counter() - t0)
    fit = result.quality.distance_refinement
    sigma = getattr(result, "distance_uncertainty_mm", None)
    error_mm = result.distance_mm - z_true
    return {
        "truth_mm": z_true,
        "version": spec.scene.objects[0].version,
        "decoded": payload in [c.text for c in result.codes],
        "wrong_codes": sum(c.text != payload for c in result.codes),
        "rung": None if result.retry is None else result.retry.rung,
        "snr_db": result.quality.noise.snr_db,
        "focus_mm": result.focus.distance_mm,
        "distance_mm": result.distance_mm,
        "distance_source": result.distance_source,
        "error_pct": 100.0 * error_mm / z_true,
        "uncertainty_mm": sigma,
        "sigmas": abs(error_mm) / sigma if sigma is not None and sigma > 0 else None,
        "fit": None if fit is None else fit.to_dict(),
        "fit_uncertainty_mm": getattr(fit, "uncertainty_mm", None),
        "scan_ms": scan_ms,
    }


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    decoded = [r for r in rows if r["decoded"]]
    errors = [abs(r["error_pct"]) for r in decoded]
    far = [r for r in decoded if abs(r["error_pct"]) > 100 * FAR_OFF]
    return {
        "frames": len(rows),
        "recognition_pct": percent([r["decoded"] for r in rows]),
        "decoded": len(decoded),
        "error_pct": {
            "mean": float(np.mean(errors)) if errors else math.nan,
            "max": float(np.max(errors)) if errors else math.nan,
        },
        "far_off": len(far),
        "far_off_covered_3sigma": sum(r["sigmas"] is not None and r["sigmas"] <= 3.0 for r in far),
        "decoded_covered_3sigma": sum(r["sigmas"] is not None and r["sigmas"] <= 3.0 for r in decoded),
        "decoded_without_uncertainty": sum(r["uncertainty_mm"] is None for r in decoded),
        "sources": {s: sum(r["distance_source"] == s for r in decoded) for s in ("refined", "focus")},
        "wrong_codes": sum(r["wrong_codes"] for r in rows),
        "rows": rows,
    }


def report_lines(s: dict[str, Any]) -> list[str]:
    e = s["error_pct"]
    return [
        f"{s['frames']} frames (seed {s['seed']}): decoded {s['recognition_pct']:.1f} %, "
        f"distance error of decoded frames mean / max {e['mean']:.2f} / {e['max']:.1f} %, "
        f"more than {100 * FAR_OFF:.0f} % off {s['far_off']} (covered within 3 sigma "
        f"{s['far_off_covered_3sigma']}), decoded within 3 sigma {s['decoded_covered_3sigma']} / "
        f"{s['decoded']}, sources {s['sources']}, wrong codes {s['wrong_codes']}",
    ]


def _row_line(i: int, r: dict[str, Any]) -> str:
    fit = r["fit"]
    fit_text = (
        "no fit"
        if fit is None
        else f"fit {fit['start_mm']:.1f}->{fit['distance_mm']:.1f} c {fit['correlation']:.3f} "
        f"{'ok' if fit['accepted'] else 'REJ'}"
    )
    sigma = "-" if r["uncertainty_mm"] is None else f"{r['uncertainty_mm']:.1f}"
    return (
        f"{i:3d} z {r['truth_mm']:.0f} v{r['version']} {'dec' if r['decoded'] else '---'} "
        f"rung {r['rung']} snr {r['snr_db']:+.1f} focus {r['focus_mm']:.1f} -> {r['distance_mm']:.1f} "
        f"({r['distance_source']}) err {r['error_pct']:+.1f} % sigma {sigma} {fit_text}"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--seed", type=int, default=9100)
    parser.add_argument("--first", type=int, default=0, help="skip the frames before this index")
    parser.add_argument("--out", type=Path, default=Path("bench-out/lowlight-distance"))
    args = parser.parse_args(argv)
    t = time.perf_counter()
    rows = []
    with threadpool_limits(limits=1, user_api="blas"):
        for i, spec in enumerate(hard.frames_low_light(args.frames, args.seed)):
            if i < args.first:
                continue
            rows.append({"index": i, **measure(spec)})
            print("  " + _row_line(i, rows[-1]), flush=True)
    results = summarise(rows)
    results.update(machine=machine(), seed=args.seed, seconds=time.perf_counter() - t)
    finish(
        results, args.out, heading="Low light: distance of decoded single frames", lines=report_lines(results)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
