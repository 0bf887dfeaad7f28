"""Where single low-light frames are lost: focus, solver or decoders.

    .venv/bin/python -m fzascan.bench.lowlight [--frames N] [--seed N] [--out DIR]

The frames are ``bench.hard``'s ``low-light`` row (``bench.realistic``'s optics: binary mask,
440-700 nm, monitor pixels, ambient light, true d 2 % longer than the model's, 12-bit, at 5e4
photons full scale; one frame, scanned with the "aware" model: mask and band known, nominal
d), drawn from the same seeds, so a row of this table is a frame of that row.

Each frame is scanned as the product scans it (:func:`pipeline.scan.scan`, default options,
the retry ladder included). A frame the scan did not read is then taken apart, from the same
prepared frame:

focus       ADMM (the scan's ``tau`` and iterations) at the model's own distance for the code,
            ``z / (1 + distance_error)`` (the plane where the model's shadow matches the
            true one); if that reads, the focus is the loss (``outlier``: the found
            distance more than :data:`OUTLIER` off, otherwise ``off by a few %``);
solver      otherwise ADMM at that distance with ``tau`` / 3, ``tau`` x 2 or 3x the iterations;
decoders    otherwise the true-distance reconstruction through contrast normalisation
            (``pipeline.retry.local_contrast``) and a light smoothing before the decoders;
lost        none of these reads it (the noise-free pinhole image says whether the scene itself
            would).

Every decode here is the scan's (``pipeline.decode.decode``, default decoders); a text that is
not the frame's counts as a wrong code. Prints the table and writes ``results.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from fzascan.pipeline.admm import reconstruct
from fzascan.pipeline.decode import decode
from fzascan.pipeline.retry import local_contrast
from fzascan.pipeline.scan import PreparedFrame, ScanOptions, focus_prepared, prepare, scan
from fzascan.pipeline.sim import render

from . import hard, realistic
from .common import finish, machine, percent

#: A focus more than this far (relative) from the model's distance for the code is an outlier.
OUTLIER = 0.10
#: The true mask distance's excess over the model's in bench.realistic's optics.
DISTANCE_ERROR = next(e["distance_error"] for e in realistic.OPTICS if e["name"] == "mask_misalignment")
SMOOTH_PX = (1.5, 2.0)
STAGES = ("decoded", "focus-outlier", "focus-few-%", "solver", "decoders", "lost")


def _reads(image: np.ndarray, payload: str) -> tuple[bool, int]:
    texts = [c.text for c in decode(np.asarray(image))]
    return payload in texts, sum(t != payload for t in texts)


def _admm(
    prep: PreparedFrame,
    options: ScanOptions,
    *,
    z: float,
    tau_factor: float = 1.0,
    iterations: int | None = None,
) -> np.ndarray:
    params = prep.admm_params(options, iterations)
    params = dataclasses.replace(params, tau=params.tau * tau_factor)
    result = reconstruct(prep.data, prep.camera, z, params=params, spectrum=prep.normalised)
    return np.rot90(result.x, 2)


def _smooth(image: np.ndarray, sigma_px: float) -> np.ndarray:
    return cv2.GaussianBlur(np.ascontiguousarray(image, dtype=np.float32), (0, 0), sigma_px)


def diagnose(spec: hard.FrameSpec, options: ScanOptions | None = None) -> dict[str, Any]:
    """Scan one frame and, if it is lost, find the first stage that would have read it."""
    ((payload, z_true),) = spec.codes
    pixels, truth = render(spec.scene)
    options = ScanOptions(keep_images=False) if options is None else options
    t0 = time.perf_counter()
    result = scan(pixels, spec.camera, options)
    scan_ms = 1e3 * (time.perf_counter() - t0)
    texts = [c.text for c in result.codes]
    z_model = z_true / (1.0 + DISTANCE_ERROR)
    row: dict[str, Any] = {
        "truth_mm": z_true,
        "model_mm": z_model,
        "version": spec.scene.objects[0].version,
        "decoded": payload in texts,
        "wrong_codes": sum(t != payload for t in texts),
        "found_mm": result.distance_mm,
        "focus_mm": result.focus.distance_mm,
        "error_pct": 100.0 * abs(result.distance_mm - z_true) / z_true,
        "focus_error_pct": 100.0 * (result.focus.distance_mm - z_model) / z_model,
        "snr_db": result.quality.noise.snr_db,
        "rung": None if result.retry is None else result.retry.rung,
        "scan_ms": scan_ms,
        "ideal_decoded": payload in {c.text for c in decode(np.rot90(truth["object_image"], 2))},
    }
    if row["decoded"]:
        row["stage"] = "decoded"
        return row
    prep = prepare(pixels, spec.camera, options)
    focus_prepared(prep, options, None)
    tries: dict[str, bool] = {}
    wrong = 0

    def attempt(name: str, image: np.ndarray) -> None:
        nonlocal wrong
        tries[name], w = _reads(image, payload)
        wrong += w

    images = {
        "tau": _admm(prep, options, z=z_model),
        "tau/3": _admm(prep, options, z=z_model, tau_factor=1 / 3),
        "tau*2": _admm(prep, options, z=z_model, tau_factor=2.0),
        "iter*3": _admm(prep, options, z=z_model, iterations=3 * options.admm.iterations),
    }
    for name, image in images.items():
        attempt(f"model {name}", image)
    attempt("model bp", np.rot90(prep.propagator.refocus(z_model), 2))
    for name in ("tau", "tau/3"):
        attempt(f"model {name} contrast", local_contrast(images[name]))
        for sigma in SMOOTH_PX:
            attempt(f"model {name} smooth{sigma:g}", _smooth(images[name], sigma))
    at_focus = {"tau": _admm(prep, options, z=result.focus.distance_mm)}
    at_focus["tau/3"] = _admm(prep, options, z=result.focus.distance_mm, tau_factor=1 / 3)
    for name, image in at_focus.items():
        for sigma in SMOOTH_PX:
            attempt(f"focus {name} smooth{sigma:g}", _smooth(image, sigma))
    row["tries"] = tries
    row["wrong_codes_in_tries"] = wrong
    model = {k: v for k, v in tries.items() if k.startswith("model ")}
    if tries["model tau"]:
        row["stage"] = "focus-outlier" if abs(row["focus_error_pct"]) > 100 * OUTLIER else "focus-few-%"
    elif any(model[f"model {k}"] for k in ("tau/3", "tau*2", "iter*3", "bp")):
        row["stage"] = "solver"
    elif any(model.values()):
        row["stage"] = "decoders"
    else:
        row["stage"] = "lost"
    row["reads_at_focus_smoothed"] = any(v for k, v in tries.items() if k.startswith("focus "))
    return row


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    errors = [r["error_pct"] for r in rows]
    return {
        "frames": len(rows),
        "recognition_pct": percent([r["decoded"] for r in rows]),
        "ideal_image_pct": percent([r["ideal_decoded"] for r in rows]),
        "distance_error_pct": {"mean": float(np.mean(errors)), "max": float(np.max(errors))},
        "wrong_codes": sum(r["wrong_codes"] for r in rows),
        "scan_ms_median": statistics.median(r["scan_ms"] for r in rows),
        "stages": {s: sum(r["stage"] == s for r in rows) for s in STAGES},
        "rungs": {
            str(k): sum(str(r["rung"]) == k for r in rows if r["decoded"])
            for k in sorted({str(r["rung"]) for r in rows if r["decoded"]})
        },
        "rows": rows,
    }


def report_lines(results: dict[str, Any]) -> list[str]:
    s = results
    e = s["distance_error_pct"]
    lines = [
        f"{s['frames']} frames (seed {s['seed']}): decoded {s['recognition_pct']:.1f} %, "
        f"distance error mean / max {e['mean']:.2f} / {e['max']:.1f} %, wrong codes {s['wrong_codes']}, "
        f"scan ms median {s['scan_ms_median']:.0f}, ideal image {s['ideal_image_pct']:.0f} %",
        "",
        "| where | frames | truth mm | focus error % (signed, vs the model's distance) |",
        "|---|---|---|---|",
    ]
    for stage in STAGES:
        mine = [r for r in s["rows"] if r["stage"] == stage]
        zs = ", ".join(f"{r['truth_mm']:.0f}" for r in mine) if stage != "decoded" else "-"
        fe = ", ".join(f"{r['focus_error_pct']:+.1f}" for r in mine) if stage != "decoded" else "-"
        lines.append(f"| {stage} | {len(mine)} | {zs} | {fe} |")
    lines += ["", "Decoded frames by retry rung: " + ", ".join(f"{k} {v}" for k, v in s["rungs"].items())]
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--seed", type=int, default=1601)
    parser.add_argument("--out", type=Path, default=Path("bench-out/lowlight"))
    parser.add_argument("--only", type=int, action="append", help="only these frame indices (repeatable)")
    args = parser.parse_args(argv)
    t = time.perf_counter()
    with threadpool_limits(limits=1, user_api="blas"):
        rows = []
        for i, spec in enumerate(hard.frames_low_light(args.frames, args.seed)):
            if args.only and i not in args.only:
                continue
            rows.append(diagnose(spec))
            r = rows[-1]
            print(
                f"  {len(rows):3d} z {r['truth_mm']:.0f} v{r['version']} {r['stage']:14s} focus {r['focus_error_pct']:+.1f} % err {r['error_pct']:.1f} % {r.get('tries', '')}",
                flush=True,
            )
    results = summarise(rows)
    results.update(machine=machine(), seed=args.seed, seconds=time.perf_counter() - t)
    finish(results, args.out, heading="Low light: where single frames are lost", lines=report_lines(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
