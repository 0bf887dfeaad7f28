"""Held-out realistic scenes: what the idealised model loses on real optics, and what
modelling diffraction, noise and calibration buys back.

    fzascan bench [--quick] --protocol realistic      (or python -m fzascan.bench.realistic)

Scenes (the held-out acceptance set): the ``paper-sim`` geometry with a binary mask, broadband
light 440-700 nm, the code shown on a monitor (0.25 mm pixels, 80 % fill), ambient light at
half the signal, the true mask distance 2 % longer than the model's, the mask shifted by
50 um, 12-bit quantisation; QR versions 1-6 (ECC cycling L/M/Q/H), 200 mm symbols,
150-350 mm (10 mm steps; ``--quick``: 40 mm, one version at each distance in turn). Noise: Gaussian at 25 dB against the fringe
signal, shot noise at 2e5 photons full scale (the acceptance conditions), and shot noise at
5e4 photons. The same optics on the product camera (``dfm37ux178``, full 3072 x 2048
sensor, 18 cm codes, shot noise of 2e5 photons per 4 x 4 binned pixel, 25 mm steps;
``--quick``: 100 mm, two versions at each) say what the figures are on the real sensor's larger aperture.

Each frame is scanned by cameras that know more and more of the optics:

geometric     the paper's model (Gabor plate, no band), nominal d
aware         binary mask and the 440-700 nm band in the camera model, nominal d
calibrated    as ``aware``, with d from ``fzascan calibrate`` on separate frames (QR
              v1-6 at each of 180, 250 and 320 mm, other payloads and noise)

Reported per camera and noise condition: ADMM and BP recognition, distance error (mean, signed
median, p90, max), time per frame. Prints tables and writes ``results.json``.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
import time
from typing import Any

import numpy as np

from fzascan.bench.common import percent
from fzascan.bench.registry import Context, Protocol
from fzascan.pipeline.calibrate import calibrate
from fzascan.pipeline.optics import PRESETS, CameraModel
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import qr_scene, render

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
    """A camera geometry with its code size and noise conditions (the distance step is the size's)."""

    preset: str
    side_mm: float
    noise: dict[str, list[dict[str, Any]]]


SETUPS = {
    # the acceptance set: the paper's geometry
    "paper-sim": Setup("paper-sim", 200.0, NOISE),
    # the product: the full DFM 37UX178 sensor, 18 cm codes as in the paper's experiment; 2e5
    # photons per 4 x 4 binned pixel is 1.25e4 per 2.4 um pixel
    "dfm37ux178": Setup(
        "dfm37ux178", 180.0, {"shot-2e5-per-4x4": [{"name": "shot_noise", "photons": 1.25e4}]}
    ),
}


def effects(noise: str, setup: Setup = SETUPS["paper-sim"]) -> list[dict[str, Any]]:
    return [*OPTICS, *setup.noise[noise], *ADC]


def cameras(preset: str = "paper-sim") -> dict[str, CameraModel]:
    base = PRESETS[preset]
    aware = dataclasses.replace(base, mask="binary", wavelength_band_nm=BAND_NM, name=f"{preset}/aware")
    return {"geometric": base, "aware": aware}


def versions_at(k: int, distances: int, per_distance: int) -> list[int]:
    """The QR versions shown at the ``k``-th of ``distances`` distances: all six, or
    ``per_distance`` consecutive ones starting further along at each distance, so that every
    version appears, at different distances, about equally often."""
    if per_distance >= len(VERSIONS):
        return list(VERSIONS)
    start = k * len(VERSIONS) // distances
    return sorted(VERSIONS[(start + j) % len(VERSIONS)] for j in range(per_distance))


def calibration_frames(
    noise: str, *, seed: int, setup: Setup = SETUPS["paper-sim"], versions_per_distance: int = 6
) -> tuple[list[np.ndarray], list[float]]:
    frames, distances = [], []
    for i, z in enumerate(CALIBRATION_DISTANCES_MM):
        for version in versions_at(i, len(CALIBRATION_DISTANCES_MM), versions_per_distance):
            ecc = "LMQH"[(version + i) % 4]
            payload = f"CAL-{i}-{version}{ecc}"
            cal_seed = seed + 7919 * (i + 1) + version
            scene = qr_scene(
                payload,
                z,
                version=version,
                ecc=ecc,
                side_mm=setup.side_mm,
                camera=setup.preset,
                effects=effects(noise, setup),
                seed=cal_seed,
            )
            frames.append(render(scene)[0])
            distances.append(z)
    return frames, distances


@dataclasses.dataclass(frozen=True)
class RealisticSize:
    """Per setup, the distance step (mm) and the QR versions shown at each distance (6: all of
    them), and the versions at each calibration distance; every noise condition of each setup
    is run."""

    setups: tuple[tuple[str, int, int], ...]  # (setup, step_mm, versions per distance)
    calibration_per_distance: int = 6
    #: setups whose calibration takes another number of versions per distance than
    #: ``calibration_per_distance``: (setup, versions per distance)
    calibration_overrides: tuple[tuple[str, int], ...] = ()

    def calibration_versions(self, setup: str) -> int:
        """Versions at each calibration distance for ``setup``."""
        per = dict(self.calibration_overrides).get(setup, self.calibration_per_distance)
        return min(per, len(CALIBRATION_VERSIONS))

    @property
    def steps_mm(self) -> dict[str, int]:
        return {name: step for name, step, _ in self.setups}

    def distances(self, setup: str) -> list[int]:
        return list(range(150, 351, self.steps_mm[setup]))

    def held_out(self, setup: str) -> list[tuple[int, int, int]]:
        """(version, k, z) of each held-out frame, in the order of the full protocol's loop."""
        per_distance = {name: n for name, _, n in self.setups}[setup]
        zs = self.distances(setup)
        shown = [versions_at(k, len(zs), per_distance) for k in range(len(zs))]
        return [(v, k, z) for v in VERSIONS for k, z in enumerate(zs) if v in shown[k]]

    @property
    def frames(self) -> int:
        per_condition = {
            name: len(self.held_out(name)) + len(CALIBRATION_DISTANCES_MM) * self.calibration_versions(name)
            for name in self.steps_mm
        }
        return sum(n * len(SETUPS[name].noise) for name, n in per_condition.items())


VERSIONS = (1, 2, 3, 4, 5, 6)


def calibration_task(item: tuple[str, str, int, int]) -> dict[str, Any]:
    """One condition's calibration: its frames rendered and ``calibrate`` fitted, on a worker."""
    setup_name, noise, seed, per_distance = item
    setup = SETUPS[setup_name]
    t = time.perf_counter()
    cal = calibrate(
        *calibration_frames(noise, seed=seed, setup=setup, versions_per_distance=per_distance),
        cameras(setup.preset)["aware"],
    )
    return {"camera": cal.camera, "calibration": {**cal.to_dict(), "seconds": time.perf_counter() - t}}


def frame_task(item: tuple[str, str, int, int, int, int, dict[str, CameraModel]]) -> list[dict[str, Any]]:
    """One held-out frame scanned by every camera model."""
    setup_name, noise, version, k, z, seed, cams = item
    setup = SETUPS[setup_name]
    ecc = "LMQH"[(version + k) % 4]
    frame_seed = seed * 100_000 + version * 1000 + z
    payload = f"R{version}{ecc}{z}-{frame_seed % 97:02d}"
    scene = qr_scene(
        payload,
        float(z),
        version=version,
        ecc=ecc,
        side_mm=setup.side_mm,
        camera=setup.preset,
        effects=effects(noise, setup),
        seed=frame_seed,
    )
    frame, _ = render(scene)
    rows = []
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
    return rows


def _pixels(setup: str) -> int:
    h, w = PRESETS[SETUPS[setup].preset].shape
    return h * w


def _largest_first(fn: Any, items: list[Any], *, setups: list[str], ctx: Context, unit: str) -> list[Any]:
    """``ctx.map`` with the full-sensor tasks submitted first (the longest first, so that no
    worker is left with one of them at the end), the results in ``items``' order."""
    order = sorted(range(len(items)), key=lambda i: -_pixels(setups[i]))
    done = ctx.map(fn, [items[i] for i in order], unit)
    out: list[Any] = [None] * len(items)
    for i, r in zip(order, done, strict=True):
        out[i] = r
    return out


def run(ctx: Context, size: RealisticSize) -> dict[str, Any]:
    """Every condition's calibration, then every condition's frames, on the engine."""
    conditions = [(name, noise) for name in size.steps_mm for noise in SETUPS[name].noise]
    cals = _largest_first(
        calibration_task,
        [(name, noise, ctx.seed, size.calibration_versions(name)) for name, noise in conditions],
        setups=[name for name, _ in conditions],
        ctx=ctx,
        unit="calibration",
    )
    items, owner = [], []
    for (name, noise), cal in zip(conditions, cals, strict=True):
        cams: dict[str, CameraModel] = {**cameras(SETUPS[name].preset), "calibrated": cal["camera"]}
        for version, k, z in size.held_out(name):
            items.append((name, noise, version, k, z, ctx.seed, cams))
            owner.append((name, noise))
    frames = _largest_first(frame_task, items, setups=[name for name, _ in owner], ctx=ctx, unit="frame")
    results: dict[str, Any] = {"conditions": {}}
    for (name, noise), cal in zip(conditions, cals, strict=True):
        rows = [r for o, rs in zip(owner, frames, strict=True) if o == (name, noise) for r in rs]
        results["conditions"][f"{name}/{noise}"] = summarise(
            rows, distances=size.distances(name), side_mm=SETUPS[name].side_mm, calibration=cal["calibration"]
        )
    return results


def summarise(
    rows: list[dict[str, Any]], *, distances: list[int], side_mm: float, calibration: dict[str, Any]
) -> dict[str, Any]:
    summary = {}
    for name in ("geometric", "aware", "calibrated"):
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
        "side_mm": side_mm,
        "calibration": calibration,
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


def report(results: dict[str, Any]) -> list[str]:
    return [
        "## Realistic held-out scenes (bench.realistic)",
        "",
        "Binary mask, 440-700 nm, monitor pixels, ambient light 0.5, d 2 % long, mask 50 um off "
        "centre, 12-bit; QR v1-6.",
        *report_lines(results),
    ]


PROTOCOLS = (
    Protocol(
        "realistic",
        "held-out realistic scenes: geometric, optics-aware and calibrated camera models",
        run,
        report,
        # quick: paper-sim at 6 distances, one version at each; the DFM at 3, two at each (every
        # version shown once); paper-sim calibrates on six frames (two versions at each
        # distance), the DFM on three (one at each: a full-sensor frame costs ~7 core-s to
        # render and scan here, and one distance would do for d alone)
        quick=RealisticSize(
            (("paper-sim", 40, 1), ("dfm37ux178", 100, 2)),
            calibration_per_distance=2,
            calibration_overrides=(("dfm37ux178", 1),),
        ),
        full=RealisticSize((("paper-sim", 10, 6), ("dfm37ux178", 25, 6))),
    ),
)

if __name__ == "__main__":
    from fzascan.bench.run import main

    raise SystemExit(
        main(["--protocol", "realistic", "--seed", "3", "--out", "bench-out/realistic", *sys.argv[1:]])
    )
