"""Held-out realistic scenes: what the idealised model loses on real optics, and what
modelling diffraction, noise and calibration buys back.

    .venv/bin/python -m bench.realistic [--quick] [--out DIR] [--seed N] [--setup NAME]

Scenes (issue 8's acceptance set): the ``paper-sim`` geometry with a binary mask, broadband
light 440-700 nm, the code shown on a monitor (0.25 mm pixels, 80 % fill), ambient light at
half the signal, the true mask distance 2 % longer than the model's, the mask shifted by
50 um, 12-bit quantisation; QR versions 1-6 (ECC cycling L/M/Q/H), 200 mm symbols,
150-350 mm (10 mm steps; ``--quick``: 25 mm). Noise: Gaussian at 25 dB against the fringe
signal, shot noise at 2e5 photons full scale (the acceptance conditions), and shot noise at
5e4 photons. The same optics on the product camera (``dfm37ux178``, full 3072 x 2048
sensor, 18 cm codes, shot noise of 2e5 photons per 4 x 4 binned pixel, 25 mm steps;
``--quick``: 50 mm) say what the figures are on the real sensor's larger aperture.

Each frame is scanned by cameras that know more and more of the optics:

geometric     the paper's model (Gabor plate, no band), nominal d
aware         binary mask and the 440-700 nm band in the camera model, nominal d
calibrated    as ``aware``, with d from ``fzascan calibrate`` on separate frames (QR
              v1-6 at each of 180, 250 and 320 mm, other payloads and noise)

Reported per camera and noise condition: ADMM and BP recognition, distance error (mean, signed
median, p90, max), time per frame. Prints tables and writes ``results.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.calibrate import calibrate
from pipeline.optics import PRESETS, CameraModel
from pipeline.scan import ScanOptions, scan
from pipeline.sim import qr_scene, render

from .core import machine, percent

BAND_NM = (440.0, 700.0)
OPTICS: list[dict[str, Any]] = [
    {"name": "binary_mask"},
    {"name": "broadband", "band_nm": list(BAND_NM)},
    {"name": "mask_misalignment", "shift_mm": [0.05, 0.0], "distance_error": 0.02},
    {"name": "display_pixels", "pitch_mm": 0.25, "fill": 0.8},
    {"name": "ambient_light", "fraction": 0.5},
]
NOISE = {
    "gaussian-25dB": [{"name": "gaussian_noise", "snr_db": 25}],
    "shot-2e5": [{"name": "shot_noise", "photons": 2e5}],
    # four times less light than the acceptance condition: where noise-aware focus matters
    "shot-5e4": [{"name": "shot_noise", "photons": 5e4}],
}
ADC: list[dict[str, Any]] = [{"name": "quantize", "bits": 12}]
#: The calibration set: every version at three known distances, payloads and noise of their
#: own (per-frame focus errors of a few % depend on the code; calibrating on codes like the
#: ones scanned averages that out).
CALIBRATION_DISTANCES_MM = (180.0, 250.0, 320.0)
CALIBRATION_VERSIONS = (1, 2, 3, 4, 5, 6)


@dataclasses.dataclass(frozen=True)
class Setup:
    """A camera geometry with its code size, distance step and noise conditions."""

    preset: str
    side_mm: float
    step_mm: int
    quick_step_mm: int
    noise: dict[str, list[dict[str, Any]]]


SETUPS = {
    # the acceptance set: the paper's geometry
    "paper-sim": Setup("paper-sim", 200.0, 10, 25, NOISE),
    # the product: the full DFM 37UX178 sensor, 18 cm codes as in the paper's experiment; 2e5
    # photons per 4 x 4 binned pixel is 1.25e4 per 2.4 um pixel
    "dfm37ux178": Setup(
        "dfm37ux178", 180.0, 25, 50, {"shot-2e5-per-4x4": [{"name": "shot_noise", "photons": 1.25e4}]}
    ),
}


def effects(noise: str, setup: Setup = SETUPS["paper-sim"]) -> list[dict[str, Any]]:
    return [*OPTICS, *setup.noise[noise], *ADC]


def cameras(preset: str = "paper-sim") -> dict[str, CameraModel]:
    base = PRESETS[preset]
    aware = dataclasses.replace(base, mask="binary", wavelength_band_nm=BAND_NM, name=f"{preset}/aware")
    return {"geometric": base, "aware": aware}


def calibration_frames(
    noise: str, seed: int, setup: Setup = SETUPS["paper-sim"]
) -> tuple[list[np.ndarray], list[float]]:
    frames, distances = [], []
    for i, z in enumerate(CALIBRATION_DISTANCES_MM):
        for version in CALIBRATION_VERSIONS:
            ecc = "LMQH"[(version + i) % 4]
            payload = f"CAL-{i}-{version}{ecc}"
            cal_seed = seed + 7919 * (i + 1) + version
            scene = qr_scene(
                payload, z, version, ecc, setup.side_mm, setup.preset, effects(noise, setup), cal_seed
            )
            frames.append(render(scene)[0])
            distances.append(z)
    return frames, distances


def run(quick: bool, seed: int, setups: tuple[str, ...] = tuple(SETUPS)) -> dict[str, Any]:
    results: dict[str, Any] = {"conditions": {}}
    for setup_name in setups:
        setup = SETUPS[setup_name]
        distances = list(range(150, 351, setup.quick_step_mm if quick else setup.step_mm))
        for noise in setup.noise:
            results["conditions"][f"{setup_name}/{noise}"] = run_condition(setup, noise, distances, seed)
    return results


def run_condition(setup: Setup, noise: str, distances: list[int], seed: int) -> dict[str, Any]:
    cams = cameras(setup.preset)
    t = time.perf_counter()
    cal = calibrate(*calibration_frames(noise, seed, setup), cams["aware"])
    cal_s = time.perf_counter() - t
    cams["calibrated"] = cal.camera
    rows = []
    for version in range(1, 7):
        for k, z in enumerate(distances):
            ecc = "LMQH"[(version + k) % 4]
            frame_seed = seed * 100_000 + version * 1000 + z
            payload = f"R{version}{ecc}{z}-{frame_seed % 97:02d}"
            scene = qr_scene(
                payload,
                float(z),
                version,
                ecc,
                setup.side_mm,
                setup.preset,
                effects(noise, setup),
                frame_seed,
            )
            frame, _ = render(scene)
            for name, cam in cams.items():
                result = scan(frame, cam, ScanOptions(decode_backprop=True, keep_images=False))
                rows.append(
                    {
                        "camera": name,
                        "version": version,
                        "ecc": ecc,
                        "distance_mm": z,
                        "found_mm": result.distance_mm,
                        "focus_mm": result.focus.distance_mm,
                        "admm_ok": payload in [c.text for c in result.codes],
                        "bp_ok": payload in [c.text for c in result.backprop_codes or []],
                        "scan_ms": result.timings_ms["total"] - result.timings_ms.get("decode_backprop", 0.0),
                        "snr_db": result.quality.noise.to_dict()["snr_db"],
                        "noise_explained": result.focus.noise_explained,
                    }
                )
    summary = {}
    for name in cams:
        mine = [r for r in rows if r["camera"] == name]
        signed = [(r["found_mm"] - r["distance_mm"]) / r["distance_mm"] for r in mine]
        err = [abs(e) for e in signed]
        focus_err = [abs(r["focus_mm"] - r["distance_mm"]) / r["distance_mm"] for r in mine]
        summary[name] = {
            "frames": len(mine),
            "admm_pct": percent([r["admm_ok"] for r in mine]),
            "bp_pct": percent([r["bp_ok"] for r in mine]),
            "distance_error_pct": {
                "mean": percent(err),
                "median_signed": 100 * float(np.median(signed)),
                "p90": 100 * float(np.percentile(err, 90)),
                "max": 100 * max(err),
                "focus_search_mean": percent(focus_err),
            },
            "scan_ms_median": statistics.median(r["scan_ms"] for r in mine),
        }
    return {
        "distances_mm": distances,
        "side_mm": setup.side_mm,
        "calibration": {**cal.to_dict(), "seconds": cal_s},
        "summary": summary,
        "rows": rows,
    }


def report_lines(results: dict[str, Any]) -> list[str]:
    """The markdown tables of a run (also a section of ``fzascan bench``'s report)."""
    lines: list[str] = []
    for noise, cond in results["conditions"].items():
        cal = cond["calibration"]
        zs = cond["distances_mm"]
        lines += [
            "",
            f"### {noise}, {cond['side_mm']:.0f} mm codes at {zs[0]}-{zs[-1]} mm: calibrated d = "
            f"{cal['mask_distance_mm']:.3f} mm (true 2.550, model 2.500)",
            "",
            "| camera | ADMM % | BP % | distance error: mean / median (signed) / p90 / max % "
            "| focus search alone, mean % | scan ms |",
            "|---|---|---|---|---|---|",
        ]
        for name, s in cond["summary"].items():
            e = s["distance_error_pct"]
            lines.append(
                f"| {name} | {s['admm_pct']:.1f} | {s['bp_pct']:.1f} "
                f"| {e['mean']:.2f} / {e['median_signed']:+.2f} / {e['p90']:.1f} / {e['max']:.1f} "
                f"| {e['focus_search_mean']:.2f} "
                f"| {s['scan_ms_median']:.0f} |"
            )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("bench-out/realistic"))
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--setup", choices=tuple(SETUPS), action="append", help="only these geometries")
    args = parser.parse_args(argv)
    t = time.perf_counter()
    results = run(args.quick, args.seed, tuple(args.setup or SETUPS))
    results.update(machine=machine(), seed=args.seed, quick=args.quick, seconds=time.perf_counter() - t)
    print("\n".join(report_lines(results)))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print(f"\nwrote {args.out / 'results.json'} ({results['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
