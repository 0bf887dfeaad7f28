"""The retry ladder's own report: what each rung recovers and what it costs.

    .venv/bin/python -m fzascan.bench.ladder [--quick] [--out DIR] [--seed N] [--frames N]

Scenes (bench.hard's rows, on frames of this benchmark's own seeds: QR versions 1-6, ECC
and distance 150-350 mm drawn per frame, 200 mm symbols):

mismatched-mask  a binary zone plate with a finite aperture (radius 4.5 mm), 8-bit, 20 dB
                 against the fringe signal, scanned with the ``paper-sim`` (Gabor) camera
low-light        bench.realistic's optics (binary mask, 440-700 nm, monitor pixels, ambient
                 light, d 2 % off, 12-bit) at 5e4 photons full scale, one frame, scanned with
                 the camera that knows the mask and the band
motion-2         the paper's conditions (Gabor plate, 25 dB, 12-bit) and a code moving two
                 modules during the exposure in a random direction (bench.hard's motion-2)

Every frame is scanned as the product scans it (``scan()``, the default ladder and budget).
A frame the focused reconstruction did not read (the ladder ran) is then given to each rung
alone, without a time or solver-run limit, from the same prepared frame, focus and reconstruction: frames
recovered and milliseconds per attempted frame, per rung ("offered": frames on which the
rung made an image at all; the motion rung makes none without a motion). The false-positive
rows scan frames without a code (noise alone; random module textures, the same moving two
cells during the exposure, and smooth textures through the simulator) with every rung and no
limit: the ladder must return no code.

Times are wall time on the machine the benchmark runs on (printed with the load); read them
relative to each other within one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from fzascan.pipeline.admm import reconstruct
from fzascan.pipeline.optics import PRESETS, CameraModel
from fzascan.pipeline.retry import DEFAULT_RUNGS, RetryOptions, climb
from fzascan.pipeline.scan import ScanOptions, focus_prepared, prepare, scan
from fzascan.pipeline.sim import Scene, SceneObject, qr_scene, render

from . import realistic
from .common import NOISE, machine, percent

MISMATCHED: list[dict[str, Any]] = [
    {"name": "binary_mask"},
    {"name": "finite_aperture", "radius_mm": 4.5},
    {"name": "gaussian_noise", "snr_db": 20},
    {"name": "quantize", "bits": 8},
]


#: "no limit": more solver runs than every rung together makes
UNLIMITED_RUNS = 99


@dataclasses.dataclass(frozen=True)
class SceneKind:
    effects: list[dict[str, Any]]
    camera: CameraModel
    motion_modules: float = 0.0  # a motion of this many modules, in a direction drawn per frame


def scene_kinds() -> dict[str, SceneKind]:
    return {
        "mismatched-mask": SceneKind(MISMATCHED, PRESETS["paper-sim"]),
        "low-light": SceneKind(realistic.effects("shot-5e4"), realistic.cameras()["aware"]),
        "motion-2": SceneKind(NOISE, PRESETS["paper-sim"], motion_modules=2.0),
    }


def _motion(modules: float, angle_deg: float) -> dict[str, Any]:
    return {"name": "motion_blur", "length_modules": modules, "angle_deg": angle_deg}


def frames(kind: SceneKind, n: int, seed: int) -> list[tuple[np.ndarray, str, float]]:
    """``n`` frames of one scene kind: (frame, payload, true distance)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        version = int(rng.integers(1, 7))
        ecc = "LMQH"[int(rng.integers(0, 4))]
        z = float(rng.integers(150, 351))
        payload = f"H{version}{ecc}{int(z)}-{i:02d}"
        effects = kind.effects
        if kind.motion_modules:
            effects = [_motion(kind.motion_modules, float(rng.uniform(0.0, 360.0))), *effects]
        scene = qr_scene(
            payload,
            z,
            version=version,
            ecc=ecc,
            effects=effects,
            seed=seed * 1000 + i,
        )
        out.append((render(scene)[0], payload, z))
    return out


def rungs_alone(frame: np.ndarray, camera: CameraModel, payload: str) -> dict[str, dict[str, Any]]:
    """Each rung alone, no time limit, on the frame as the scan left it before the ladder."""
    options = ScanOptions(keep_images=False)
    prep = prepare(frame, camera, options)
    focus = focus_prepared(prep, options, None)
    admm = prep.admm_params(options)
    t = time.perf_counter()
    solved = reconstruct(prep.data, prep.camera, focus.distance_mm, params=admm, spectrum=prep.normalised)
    solver_ms = (time.perf_counter() - t) * 1e3
    recon = np.rot90(solved.x, 2)
    out = {}
    for rung in (*DEFAULT_RUNGS, "all"):
        names = DEFAULT_RUNGS if rung == "all" else (rung,)
        opts = dataclasses.replace(options, retry=RetryOptions(UNLIMITED_RUNS, math.inf, names))
        t = time.perf_counter()
        res = climb(prep, opts, focus=focus, admm=admm, recon=recon, solver_ms=solver_ms)
        texts = [c.text for c in res.codes]
        out[rung] = {
            "ok": payload in texts,
            "wrong": sum(t != payload for t in texts),
            "ms": (time.perf_counter() - t) * 1e3,
            "unconfirmed": sum(a.unconfirmed for a in res.attempts),
            "skipped": res.skipped,
            "by": res.rung,
            "images": sum(a.images for a in res.attempts),
        }
    return out


def run_scene(name: str, kind: SceneKind, *, n: int, seed: int) -> dict[str, Any]:
    rows = []
    for frame, payload, z in frames(kind, n, seed):
        t = time.perf_counter()
        result = scan(frame, kind.camera, ScanOptions(keep_images=False))
        ms = (time.perf_counter() - t) * 1e3
        texts = [c.text for c in result.codes]
        retry = result.retry
        row: dict[str, Any] = {
            "payload_version": payload[1],
            "distance_mm": z,
            "ok": payload in texts,
            "wrong": sum(t != payload for t in texts),
            "baseline_ok": payload in texts and retry is None,
            "found_mm": result.distance_mm,
            "focus_mm": result.focus.distance_mm,
            "scan_ms": ms,
            "retry": None if retry is None else retry.to_dict(),
            "retry_ms": result.timings_ms.get("retry"),
        }
        if retry is not None and retry.skipped is None:
            row["alone"] = rungs_alone(frame, kind.camera, payload)
        rows.append(row)
    return {"frames": n, "summary": summarise(rows), "rows": rows}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    failed = [r for r in rows if "alone" in r]

    def err(r: dict[str, Any], key: str) -> float:
        return abs(r[key] - r["distance_mm"]) / r["distance_mm"]

    per_rung = {}
    for rung in (*DEFAULT_RUNGS, "all"):
        got = [r["alone"][rung] for r in failed]
        recovered = sum(g["ok"] for g in got)
        ms = statistics.median(g["ms"] for g in got) if got else float("nan")
        per_rung[rung] = {
            "recovered": recovered,
            "attempted": len(got),
            "offered": sum(g.get("images", 1) > 0 for g in got),
            "ms_median": ms,
            "recovered_per_s": recovered / (sum(g["ms"] for g in got) / 1e3) if got else float("nan"),
            "wrong": sum(g["wrong"] for g in got),
            "unconfirmed": sum(g["unconfirmed"] for g in got),
        }
    baseline_dist = [
        err(r, "found_mm") if r["baseline_ok"] else err(r, "focus_mm") for r in rows
    ]  # a frame the ladder recovered had the focus search's distance before it
    return {
        "frames": len(rows),
        "baseline_decoded": sum(r["baseline_ok"] for r in rows),
        "ladder_decoded": sum(r["ok"] for r in rows),
        "wrong_codes": sum(r["wrong"] for r in rows),
        "ladder_ran": sum(r["retry"] is not None for r in rows),
        "ladder_skipped": sum(r["retry"] is not None and r["retry"]["skipped"] is not None for r in rows),
        "ladder_ms_median": statistics.median(r["retry_ms"] for r in rows if r["retry_ms"] is not None)
        if any(r["retry_ms"] is not None for r in rows)
        else None,
        "distance_error_pct": {
            "baseline": percent(baseline_dist),
            "ladder": percent([err(r, "found_mm") for r in rows]),
        },
        "scan_ms_median": statistics.median(r["scan_ms"] for r in rows),
        "rungs_alone": per_rung,
    }


def codeless_frames(n: int, seed: int) -> dict[str, list[np.ndarray]]:
    """Frames without a code: noise alone (Gaussian, on a pedestal) and, through the
    simulator, random module textures (QR-like cells, no finder patterns) and smooth
    random textures."""
    rng = np.random.default_rng(seed)
    out: dict[str, list[np.ndarray]] = {"noise": [], "modules": [], "moving-modules": [], "smooth": []}
    cam = PRESETS["paper-sim"]
    for i in range(n):
        out["noise"].append(np.clip(2000 + 200 * rng.standard_normal(cam.shape), 0, 4095))
        cells = (rng.random((int(rng.integers(21, 42)),) * 2) > 0.5).astype(float)
        smooth = rng.random((12, 12))
        motion = _motion(2.0, float(rng.uniform(0.0, 360.0)))
        for key, image in (("modules", cells), ("moving-modules", cells), ("smooth", smooth)):
            obj = SceneObject(
                kind="image", distance_mm=float(rng.integers(150, 351)), side_mm=180.0, image=image
            )
            effects = [*MISMATCHED] if i % 2 else realistic.effects("shot-2e5")
            if key == "moving-modules":  # two cells of motion (an image object's cell is its pixel)
                effects = [motion, *NOISE]
            scene = Scene(camera=cam, objects=(obj,), effects=tuple(effects), seed=seed * 1000 + i)
            out[key].append(render(scene)[0])
    return out


def run_codeless(n: int, seed: int) -> dict[str, Any]:
    options = ScanOptions(keep_images=False, retry=RetryOptions(UNLIMITED_RUNS, math.inf))
    out = {}
    for name, group in codeless_frames(n, seed).items():
        results = [scan(f, PRESETS["paper-sim"], options) for f in group]
        out[name] = {
            "frames": len(group),
            "codes": sum(len(r.codes) for r in results),
            "ladder_ran": sum(r.retry is not None and r.retry.skipped is None for r in results),
            "unconfirmed": sum(a.unconfirmed for r in results if r.retry for a in r.retry.attempts),
        }
    return out


def report_lines(results: dict[str, Any]) -> list[str]:
    lines = []
    for name, scene in results["scenes"].items():
        s = scene["summary"]
        e = s["distance_error_pct"]
        lines += [
            "",
            f"### {name}: {s['frames']} frames; decoded {s['baseline_decoded']} without the ladder, "
            f"{s['ladder_decoded']} with it (default budget: {RetryOptions().solver_runs} solver runs; "
            f"median {s['ladder_ms_median'] or 0:.0f} ms where it ran, {s['ladder_ran']} frames, "
            f"{s['ladder_skipped']} skipped as noise); wrong codes {s['wrong_codes']}; distance error "
            f"{e['baseline']:.2f} % -> {e['ladder']:.2f} %",
            "",
            "| rung alone (no limit) | recovered / attempted | ms per attempted frame, median "
            "| recovered per s | unconfirmed reads | wrong codes | offered an image |",
            "|---|---|---|---|---|---|---|",
        ]
        for rung, r in s["rungs_alone"].items():
            lines.append(
                f"| {rung} | {r['recovered']} / {r['attempted']} | {r['ms_median']:.0f} "
                f"| {r['recovered_per_s']:.2f} | {r['unconfirmed']} | {r['wrong']} | {r['offered']} |"
            )
    lines += ["", "### frames without a code, every rung, no limit", ""]
    lines += ["| frames | n | codes returned | ladder ran | unconfirmed reads |", "|---|---|---|---|---|"]
    for name, r in results["codeless"].items():
        lines.append(f"| {name} | {r['frames']} | {r['codes']} | {r['ladder_ran']} | {r['unconfirmed']} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="16 frames per scene, 4 per code-less kind")
    parser.add_argument("--frames", type=int, default=None, help="frames per scene (default 64)")
    parser.add_argument("--out", type=Path, default=Path("bench-out/ladder"))
    parser.add_argument("--seed", type=int, default=1616)
    parser.add_argument("--scene", choices=tuple(scene_kinds()), action="append", help="only these scenes")
    args = parser.parse_args(argv)
    n = args.frames or (16 if args.quick else 64)
    t = time.perf_counter()
    kinds = scene_kinds()
    results: dict[str, Any] = {"scenes": {}}
    for i, name in enumerate(args.scene or kinds):
        results["scenes"][name] = run_scene(name, kinds[name], n=n, seed=args.seed + i)
    results["codeless"] = run_codeless(4 if args.quick else 8, args.seed + 99)
    results.update(
        machine=machine(),
        load_1min=os.getloadavg()[0],
        seed=args.seed,
        quick=args.quick,
        seconds=time.perf_counter() - t,
    )
    print(f"load (1 min) at the end: {results['load_1min']:.1f}")
    print("\n".join(report_lines(results)))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print(f"\nwrote {args.out / 'results.json'} ({results['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
