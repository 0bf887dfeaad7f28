"""What accuracy costs in time: every knob measured on the same frames (``fzascan bench``).

    fzascan bench [--quick] [--out DIR] [--protocol NAME ...] [--images-per-kind N] [--seed N]

Protocols (all by default; ``--quick`` runs them all in a few minutes on 2 cores):

paper       QR versions 1-6 x ECC L/M/Q/H over 150-350 mm (the paper's 16 kinds x 30 images
            x 21 distances, scaled by ``--images-per-kind`` and the distance step): recognition
            of BP and of ADMM after 5, 10, 20 and 50 iterations, per decoder and all together,
            by distance, with the time each configuration costs.
autofocus   every metric x every strategy (sweep at 5 and 10 mm, fast search): mean and worst
            relative distance error, planes evaluated, time.
resolution  the DFM 37UX178 full sensor: recognition and time against the binning factor.
effects     recognition and distance error as each simulator effect grows, one at a time.
stages      each stage's time, and each iterative stage against the floor of the real FFTs it
            must do at that size, in the same run.

Writes ``results.json`` (every number, machine, versions, seed), ``report.md`` (the tables) and
two plots of the Pareto front: time per frame against recognition, and against distance
error.
peers       PyHoloscope's focus search and LenslessPiCam's ADMM on the same frames, each in a
            virtual environment of its own that the benchmark creates and caches.
live        scripted recordings (paper-sim, and the full DFM sensor as .npy) replayed in real
            time through ``fzascan serve`` to a websocket client: time from a code entering the
            view to its first result, results per second, latency, frames scanned, CPU
            (``bench.live``; quick: each recording once, full: paper-sim with three seeds).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from bench import live, realistic
from bench.core import NOISE, machine, make_scene, percent
from pipeline import metrics as M
from pipeline.admm import ADMMParams, normalise_measurement, reconstruct
from pipeline.autofocus import fast_search, sweep
from pipeline.backprop import BackPropagator
from pipeline.decode import DECODERS, decode, zxing_available
from pipeline.operators import irfft2, rfft2
from pipeline.optics import PRESETS
from pipeline.scan import ScanOptions, scan
from pipeline.sim import qr_scene, render

ITERATIONS = (5, 10, 20, 50)
PROTOCOLS = ("paper", "autofocus", "resolution", "effects", "realistic", "stages", "peers", "live")


def _decoders() -> list[str]:
    return [n for n in DECODERS if n != "zxing" or zxing_available()]


def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)


# -- paper ---------------------------------------------------------------------------------
def run_paper(quick: bool, images: int, seed: int) -> dict[str, Any]:
    cam = PRESETS["paper-sim"]
    distances = [150, 250, 350] if quick else list(range(150, 351, 10))
    names = _decoders()
    configs = ["bp", *[f"admm{k}" for k in ITERATIONS]]
    hits: dict[str, dict[str, list[bool]]] = {c: {d: [] for d in [*names, "all"]} for c in configs}
    by_distance: dict[str, dict[int, list[bool]]] = {c: {z: [] for z in distances} for c in configs}
    cost_ms: dict[str, list[float]] = {c: [] for c in configs}
    for version in range(1, 7):
        for ecc in "LMQH":
            for z in distances:
                for image in range(images):
                    scene, payload = make_scene(
                        "paper-sim", float(z), version, ecc, 200.0, seed + 7 * image + 1000 * version + z
                    )
                    frame, _ = render(scene)
                    t0 = time.perf_counter()
                    bp = BackPropagator(frame, cam)
                    focus = fast_search(bp, "wtn", (100.0, 400.0))
                    focus_ms = _ms(t0)
                    spectrum = normalise_measurement(frame)
                    images_by_config = {"bp": (np.rot90(bp.refocus(focus.distance_mm), 2), focus_ms)}
                    for k in ITERATIONS:
                        t0 = time.perf_counter()
                        r = reconstruct(
                            frame, cam, focus.distance_mm, ADMMParams(iterations=k), spectrum=spectrum
                        )
                        images_by_config[f"admm{k}"] = (np.rot90(r.x, 2), focus_ms + _ms(t0))
                    for config, (image_, ms) in images_by_config.items():
                        found_any = False
                        decode_ms = 0.0
                        for name in names:
                            t0 = time.perf_counter()
                            ok = payload in [c.text for c in decode(image_, (name,))]
                            decode_ms += _ms(t0)
                            hits[config][name].append(ok)
                            found_any |= ok
                        hits[config]["all"].append(found_any)
                        by_distance[config][z].append(found_any)
                        cost_ms[config].append(ms + decode_ms / len(names))
    return {
        "frames": len(cost_ms["bp"]),
        "distances_mm": distances,
        "recognition_pct": {c: {d: percent(v) for d, v in per.items()} for c, per in hits.items()},
        "by_distance_pct": {
            c: {str(z): percent(v) for z, v in per.items()} for c, per in by_distance.items()
        },
        "time_ms": {c: statistics.median(v) for c, v in cost_ms.items()},
        "time_ms_p10_p90": {
            c: [float(np.percentile(v, 10)), float(np.percentile(v, 90))] for c, v in cost_ms.items()
        },
    }


# -- autofocus -----------------------------------------------------------------------------
def run_autofocus(quick: bool, seed: int) -> dict[str, Any]:
    cam = PRESETS["paper-sim"]
    distances = [160, 230, 300, 345] if quick else list(range(150, 351, 20))
    versions = [1, 3, 6] if quick else [1, 2, 3, 4, 5, 6]
    metric_list = [m for m in M.metric_names() if m != "nog-exact" or not quick]
    strategies = ("sweep5", "sweep10", "fast")
    rows: dict[str, dict[str, list[tuple[float, int, float]]]] = {
        m: {s: [] for s in strategies} for m in metric_list
    }
    for version in versions:
        for z in distances:
            scene, _ = make_scene("paper-sim", float(z), version, "M", 200.0, seed + 31 * version + z)
            frame, _ = render(scene)
            bp = BackPropagator(frame, cam)
            for metric in metric_list:
                for strategy in strategies:
                    t0 = time.perf_counter()
                    if strategy == "fast":
                        r = fast_search(bp, metric, (100.0, 400.0))
                    else:
                        r = sweep(bp, metric, (100.0, 400.0), 5.0 if strategy == "sweep5" else 10.0)
                    rows[metric][strategy].append((abs(r.distance_mm - z) / z, r.planes_evaluated, _ms(t0)))
    out: dict[str, Any] = {}
    for metric, per in rows.items():
        for strategy, vals in per.items():
            errs = [v[0] for v in vals]
            out[f"{metric}/{strategy}"] = {
                "metric": metric,
                "strategy": strategy,
                "error_mean_pct": percent(errs),
                "error_max_pct": 100 * max(errs),
                "planes_mean": float(np.mean([v[1] for v in vals])),
                "time_ms": statistics.median(v[2] for v in vals),
                "time_ms_p10_p90": [float(np.percentile([v[2] for v in vals], q)) for q in (10, 90)],
            }
    return {"frames": len(versions) * len(distances), "rows": out}


# -- resolution ----------------------------------------------------------------------------
def run_resolution(quick: bool, seed: int) -> dict[str, Any]:
    cam = PRESETS["dfm37ux178"]
    factors = [3, 4, 5, 6, 8, 10, 12] if quick else [1, 2, 3, 4, 5, 6, 7, 8, 10, 12, 16]
    cases = [
        (z, v) for z in ((150, 350) if quick else (150, 250, 350)) for v in ((2, 6) if quick else (1, 3, 6))
    ]
    frames: list[tuple[Any, str, int]] = []
    for z, v in cases:
        scene, payload = make_scene("dfm37ux178", float(z), v, "M", 180.0, seed + z + v)
        frame, _ = render(scene)
        frames.append((frame.astype(np.uint16), payload, z))
    out = {}
    for b in factors:
        ok, err, ms = [], [], []
        for frame, payload, z in frames:
            r = scan(frame, cam, ScanOptions(binning=b, keep_images=False))
            ok.append(payload in [c.text for c in r.codes])
            err.append(abs(r.distance_mm - z) / z)
            ms.append(r.timings_ms["total"])
        out[str(b)] = {
            "pixel_um": 2.4 * b,
            "recognition_pct": percent(ok),
            "error_mean_pct": percent(err),
            "time_ms": statistics.median(ms),
        }
    limit = cam.sampling_ratio(400.0) / max(cam.shape)
    return {"frames": len(frames), "zone_plate_limit_binning": limit, "rows": out}


# -- effects -------------------------------------------------------------------------------
EFFECT_LADDERS: dict[str, list[dict[str, Any]]] = {
    "gaussian_noise": [{"name": "gaussian_noise", "snr_db": s} for s in (30, 25, 20, 15, 10)],
    "quantize": [{"name": "quantize", "bits": b} for b in (12, 10, 8, 6)],
    "binary_mask": [{"name": "binary_mask"}],
    "broadband": [{"name": "broadband", "band_nm": [440, 700]}],
    "ambient_light": [{"name": "ambient_light", "fraction": f} for f in (0.5, 1.0, 2.0)],
    "distance_error": [{"name": "mask_misalignment", "distance_error": e} for e in (0.01, 0.02, 0.05)],
    "mask_shift": [{"name": "mask_misalignment", "shift_mm": [s, 0.0]} for s in (0.05, 0.2)],
    "shot_noise": [{"name": "shot_noise", "photons": p} for p in (2e6, 2e5, 5e4)],
}


def run_effects(quick: bool, seed: int) -> dict[str, Any]:
    cam = PRESETS["paper-sim"]
    cases = [
        (z, v)
        for z in ((170, 260, 340) if quick else (150, 200, 250, 300, 350))
        for v in ((2, 5) if quick else (1, 3, 6))
    ]
    out = {}
    for family, ladder in EFFECT_LADDERS.items():
        for effect in ladder:
            effects = [effect]
            if effect["name"] not in ("gaussian_noise", "quantize", "shot_noise"):
                effects = [effect, *NOISE]
            elif effect["name"] != "quantize":
                effects = [effect, {"name": "quantize", "bits": 12}]
            ok, err = [], []
            for z, v in cases:
                payload = f"E{v}{z}"
                scene = qr_scene(payload, float(z), v, "M", 200.0, "paper-sim", effects, seed + z + v)
                frame, _ = render(scene)
                r = scan(frame, cam, ScanOptions(keep_images=False))
                ok.append(payload in [c.text for c in r.codes])
                err.append(abs(r.distance_mm - z) / z)
            label = ", ".join(f"{k}={val}" for k, val in effect.items() if k != "name") or effect["name"]
            out[f"{family}: {label}"] = {"recognition_pct": percent(ok), "error_mean_pct": percent(err)}
    return {"frames_per_level": len(cases), "rows": out}


# -- stages --------------------------------------------------------------------------------
SPREAD: dict[str, list[float]] = {}


def _median_ms(fn: Any, repeats: int, key: str | None = None) -> float:
    """Median time of ``fn`` over ``repeats``; with ``key``, its min and max go to SPREAD."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(_ms(t0))
    if key is not None:
        SPREAD[key] = [min(times), max(times)]
    return statistics.median(times)


def run_stages(quick: bool, seed: int) -> dict[str, Any]:
    cam = PRESETS["paper-sim"]
    scene, _ = make_scene("paper-sim", 250.0, 3, "M", 200.0, seed)
    frame, _ = render(scene)
    repeats = 5 if quick else 15
    x = np.ascontiguousarray(frame, dtype=np.float32)
    spec = rfft2(x)
    fft_ms = (
        _median_ms(lambda: (rfft2(x), irfft2(spec, x.shape)), repeats * 10, "fft_pair") / 2
    )  # one real FFT
    bp = BackPropagator(frame, cam)
    plane_ms = _median_ms(lambda: bp.refocus(250.0), repeats * 5, "plane")
    metric_ms = {
        m: _median_ms(lambda m=m: M.METRICS[m](bp.refocus(250.0)), repeats) - plane_ms for m in ("tog", "nog")
    }
    admm20 = _median_ms(lambda: reconstruct(frame, cam, 250.0, ADMMParams(iterations=20)), repeats, "admm20")
    admm0 = _median_ms(lambda: reconstruct(frame, cam, 250.0, ADMMParams(iterations=0)), repeats)
    stage_rows = [scan(frame, cam, ScanOptions(keep_images=False)).timings_ms for _ in range(repeats)]
    stages = {k: statistics.median(r[k] for r in stage_rows) for k in stage_rows[0]}
    it = (admm20 - admm0) / 20
    return {
        "shape": list(x.shape),
        "one_real_fft_ms": fft_ms,
        "backprop_plane_ms": plane_ms,
        "backprop_plane_over_fft": plane_ms / fft_ms,
        "metric_ms": metric_ms,
        "admm_iteration_ms": it,
        "admm_iteration_over_two_ffts": it / (2 * fft_ms),
        "admm_iteration_over_four_ffts": it / (4 * fft_ms),
        "scan_stages_ms": stages,
        "spread_ms_min_max": dict(SPREAD),
        "scan_total_ms_min_max": [min(r["total"] for r in stage_rows), max(r["total"] for r in stage_rows)],
    }


# -- peers ---------------------------------------------------------------------------------
def run_peers(quick: bool, seed: int) -> dict[str, Any]:
    """PyHoloscope's focus search and LenslessPiCam's ADMM against ours, on the same frames."""
    import tempfile

    from bench import peers
    from pipeline.optics import zone_pattern

    cam = PRESETS["paper-sim"]
    cases = [
        (z, v)
        for z in ((170, 260, 340) if quick else (150, 200, 250, 300, 350))
        for v in ((2, 5) if quick else (1, 3, 6))
    ]
    out: dict[str, Any] = {"frames": len(cases)}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        frames: list[tuple[Path, str, float, Any]] = []
        for i, (z_case, v) in enumerate(cases):
            scene, payload = make_scene("paper-sim", float(z_case), v, "M", 200.0, seed + 13 * i)
            frame, _ = render(scene)
            path = work / f"frame{i}.npy"
            np.save(path, frame.astype(np.float32))
            frames.append((path, payload, float(z_case), frame))
        # ours, the reference
        ours: dict[str, list[Any]] = {"err": [], "ms": [], "ok": [], "admm_ms": [], "z": []}
        for _, payload, z, frame in frames:
            t0 = time.perf_counter()
            focus = fast_search(BackPropagator(frame, cam), "wtn", (100.0, 400.0))
            ours["ms"].append(_ms(t0))
            ours["err"].append(abs(focus.distance_mm - z) / z)
            ours["z"].append(focus.distance_mm)
            t0 = time.perf_counter()
            r = reconstruct(frame, cam, focus.distance_mm, ADMMParams(iterations=20))
            ours["admm_ms"].append(_ms(t0))
            ours["ok"].append(payload in [c.text for c in decode(np.rot90(r.x, 2))])
        out["ours"] = {
            "focus_error_mean_pct": percent(ours["err"]),
            "focus_ms": statistics.median(ours["ms"]),
            "admm20_recognition_pct": percent(ours["ok"]),
            "admm20_ms": statistics.median(ours["admm_ms"]),
        }
        # PyHoloscope: Fresnel propagation by lambda z is FZA back propagation at r1'^2
        lam = 1e-3
        depth_range = [
            cam.shadow_zone_radius_mm(400.0) ** 2 / lam,
            cam.shadow_zone_radius_mm(100.0) ** 2 / lam,
        ]
        methods = ["brenner", "sobel", "sobel_variance", "norm_var"]
        try:
            job = {
                "frames": [{"file": str(p)} for p, *_ in frames],
                "methods": methods,
                "wavelength_mm": lam,
                "pitch_mm": cam.pitch_mm,
                "depth_range": depth_range,
                "max_iter": 16,
            }
            ph: dict[str, Any] = {}
            # as given (512 px of 10 um: its analytic Fresnel chirp is aliased, N < r1'^2/p^2),
            # and 2x binned (256 px of 20 um: N >= r1'^2/p^2, the chirp is adequately sampled)
            binned = []
            for i, (_, _, _, frame) in enumerate(frames):
                b = work / f"frame{i}-bin2.npy"
                np.save(b, frame.reshape(256, 2, 256, 2).mean(axis=(1, 3)).astype(np.float32))
                binned.append({"file": str(b)})
            for label, job_frames, pitch in (
                ("", job["frames"], cam.pitch_mm),
                (", 2x binned", binned, 2 * cam.pitch_mm),
            ):
                res = peers.run("pyholoscope", {**job, "frames": job_frames, "pitch_mm": pitch}, work)
                for m in methods:
                    errs, ms = [], []
                    for row, (_, _, z, _) in zip(res["rows"], frames, strict=True):
                        z_found = cam.distance_from_shadow_radius(math.sqrt(row[m]["depth"] * lam))
                        errs.append(abs(z_found - z) / z)
                        ms.append(row[m]["ms"])
                    ph[m + label] = {
                        "focus_error_mean_pct": percent(errs),
                        "focus_error_max_pct": 100 * max(errs),
                        "focus_ms": statistics.median(ms),
                    }
            out["pyholoscope"] = ph
        except peers.PeerUnavailable as exc:
            out["pyholoscope"] = {"unavailable": str(exc)}
        # LenslessPiCam: its ADMM with the FZA shadow as PSF, at our focused distance
        try:
            items = []
            for i, (p, *_rest) in enumerate(frames):
                psf = work / f"psf{i}.npy"
                np.save(psf, zone_pattern(cam, ours["z"][i]).astype(np.float32))
                items.append({"file": str(p), "psf": str(psf), "out": str(work / f"recon{i}.npy")})
            res = peers.run("lensless", {"frames": items, "iterations": 20, "pad": False}, work)
            ok = []
            for item, (_, payload, _, _) in zip(items, frames, strict=True):
                image = np.load(item["out"])
                texts = [c.text for c in decode(np.rot90(image, 2))] + [c.text for c in decode(image)]
                ok.append(payload in texts)
            out["lensless"] = {
                "admm20_recognition_pct": percent(ok),
                "admm20_ms": statistics.median(r["ms"] for r in res["rows"]),
            }
        except peers.PeerUnavailable as exc:
            out["lensless"] = {"unavailable": str(exc)}
    return out


# -- report --------------------------------------------------------------------------------
def _pareto(points: list[tuple[str, float, float]], better_high: bool) -> list[str]:
    """Labels of the points no other point beats on both time and quality."""
    front = []
    for label, t, q in points:
        dominated = any(
            (t2 <= t and (q2 >= q if better_high else q2 <= q)) and (t2 < t or q2 != q)
            for l2, t2, q2 in points
            if l2 != label
        )
        if not dominated:
            front.append(label)
    return front


def plots(results: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    if "paper" in results:
        p = results["paper"]
        pts = [(c, p["time_ms"][c], p["recognition_pct"][c]["all"]) for c in p["time_ms"]]
        front = _pareto(pts, better_high=True)
        fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
        for label, t, q in pts:
            ax.plot(t, q, "o", color="tab:red" if label in front else "tab:gray")
            ax.annotate(label, (t, q), textcoords="offset points", xytext=(5, -10), fontsize=8)
        ax.set_xlabel("time per frame (ms): focus + reconstruction + decode")
        ax.set_ylabel("recognition (%), all decoders")
        ax.set_title(f"paper-sim, {p['frames']} frames (red: Pareto front)")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "pareto_recognition.png")
        plt.close(fig)
        written.append("pareto_recognition.png")
    if "autofocus" in results:
        rows = results["autofocus"]["rows"]
        pts = [(k, v["time_ms"], v["error_mean_pct"]) for k, v in rows.items()]
        front = _pareto(pts, better_high=False)
        fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
        for label, t, q in pts:
            on = label in front
            ax.plot(t, q, "o", color="tab:red" if on else "tab:gray", alpha=1.0 if on else 0.5)
            if on:
                ax.annotate(label, (t, q), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("focus time per frame (ms)")
        ax.set_ylabel("mean distance error (%)")
        ax.set_title("autofocus: metric / strategy (red: Pareto front)")
        ax.grid(alpha=0.3, which="both")
        fig.tight_layout()
        fig.savefig(out / "pareto_distance.png")
        plt.close(fig)
        written.append("pareto_distance.png")
    return written


def report(results: dict[str, Any]) -> str:
    lines = ["# fzascan benchmark report", ""]
    m = results["machine"]
    lines.append(
        f"Machine: {m['processor']}, {m['cpus']} cores, Python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}; "
        f"seed {results['seed']}; {'quick' if results['quick'] else 'full'} run, {results['wall_s']:.0f} s. "
        "Times are medians; compare them as ratios within this run."
    )
    if "paper" in results:
        p = results["paper"]
        names = [*_decoders(), "all"]
        lines += ["", f"## Recognition, paper-sim ({p['frames']} frames)", ""]
        lines.append("| method | " + " | ".join(names) + " | time/frame, ms (p10-p90) |")
        lines.append("|---" * (len(names) + 2) + "|")
        for c, per in p["recognition_pct"].items():
            lo, hi = p.get("time_ms_p10_p90", {}).get(c, (float("nan"), float("nan")))
            cells = " | ".join(f"{per[n]:.1f}" for n in names)
            lines.append(f"| {c} | {cells} | {p['time_ms'][c]:.0f} ({lo:.0f}-{hi:.0f}) |")
        lines += [
            "",
            "| distance (mm) | " + " | ".join(p["by_distance_pct"]) + " |",
            "|---" * (len(p["by_distance_pct"]) + 1) + "|",
        ]
        for z in p["distances_mm"]:
            lines.append(
                f"| {z} | "
                + " | ".join(f"{p['by_distance_pct'][c][str(z)]:.0f}" for c in p["by_distance_pct"])
                + " |"
            )
        need = next((k for k in ITERATIONS if p["recognition_pct"][f"admm{k}"]["all"] >= 99.0), None)
        lines.append("")
        lines.append(
            f"ADMM reaches >= 99 % recognition after {need} iterations."
            if need
            else "ADMM stays below 99 % up to 50 iterations."
        )
    if "autofocus" in results:
        rows = results["autofocus"]["rows"]
        lines += ["", f"## Autofocus ({results['autofocus']['frames']} frames)", ""]
        lines += [
            "| metric | strategy | error mean (%) | error max (%) | planes | time (ms) |",
            "|---|---|---|---|---|---|",
        ]
        for v in sorted(rows.values(), key=lambda r: (r["metric"], r["strategy"])):
            lines.append(
                f"| {v['metric']} | {v['strategy']} | {v['error_mean_pct']:.2f} | {v['error_max_pct']:.2f} | {v['planes_mean']:.1f} | {v['time_ms']:.0f} |"
            )
        w5, wf = rows.get("wtn/sweep5"), rows.get("wtn/fast")
        if w5 and wf:
            lines.append("")
            lines.append(
                f"W-T-N fast search against the 5 mm sweep: {wf['error_mean_pct']:.2f} % vs {w5['error_mean_pct']:.2f} % mean error, "
                f"{wf['planes_mean']:.1f} vs {w5['planes_mean']:.0f} planes, {w5['time_ms'] / wf['time_ms']:.1f}x faster."
            )
    if "resolution" in results:
        r = results["resolution"]
        lines += ["", f"## Resolution, DFM 37UX178 full sensor ({r['frames']} frames)", ""]
        lines.append(
            f"Zone-plate limit r1'^2/(N p^2) at 400 mm: binning {r['zone_plate_limit_binning']:.2f}."
        )
        lines += [
            "",
            "| binning | pixel (um) | recognition (%) | error mean (%) | time (ms) |",
            "|---|---|---|---|---|",
        ]
        for b, v in r["rows"].items():
            lines.append(
                f"| {b} | {v['pixel_um']:.1f} | {v['recognition_pct']:.0f} | {v['error_mean_pct']:.2f} | {v['time_ms']:.0f} |"
            )
    if "effects" in results:
        e = results["effects"]
        lines += ["", f"## Effects, one at a time ({e['frames_per_level']} frames per level)", ""]
        lines += ["| effect | recognition (%) | distance error mean (%) |", "|---|---|---|"]
        for k, v in e["rows"].items():
            lines.append(f"| {k} | {v['recognition_pct']:.0f} | {v['error_mean_pct']:.2f} |")
    if "realistic" in results:
        r = results["realistic"]
        lines += ["", "## Realistic held-out scenes (bench.realistic)", ""]
        lines.append(
            "Binary mask, 440-700 nm, monitor pixels, ambient light 0.5, d 2 % long, mask 50 um off "
            "centre, 12-bit; QR v1-6."
        )
        lines += realistic.report_lines(r)
    if "stages" in results:
        s = results["stages"]
        lines += ["", "## Stages against their FFT floor (512 x 512)", ""]
        lines += ["| quantity | value |", "|---|---|"]
        lines.append(f"| one real FFT | {s['one_real_fft_ms']:.2f} ms |")
        lines.append(
            f"| one BP plane (multiply + inverse FFT) | {s['backprop_plane_ms']:.2f} ms = {s['backprop_plane_over_fft']:.2f} FFTs |"
        )
        lines.append(
            f"| TOG / NoG on one plane | {s['metric_ms']['tog']:.2f} / {s['metric_ms']['nog']:.2f} ms |"
        )
        lines.append(
            f"| one ADMM iteration (its floor: 2 FFTs) | {s['admm_iteration_ms']:.2f} ms = {s['admm_iteration_over_two_ffts']:.2f}x the floor, "
            f"{s['admm_iteration_over_four_ffts']:.2f}x four FFTs |"
        )
        lines.append(
            "| scan stages | " + ", ".join(f"{k} {v:.1f} ms" for k, v in s["scan_stages_ms"].items()) + " |"
        )
        if "scan_total_ms_min_max" in s:
            lo, hi = s["scan_total_ms_min_max"]
            lines.append(f"| whole scan, min-max over repeats | {lo:.0f}-{hi:.0f} ms |")
    if "peers" in results:
        pr = results["peers"]
        lines += ["", f"## Peers on the same frames ({pr['frames']} frames, paper-sim, 25 dB)", ""]
        lines += [
            "| who | what | distance error mean (%) | recognition (%) | time (ms) |",
            "|---|---|---|---|---|",
        ]
        o = pr["ours"]
        lines.append(
            f"| fzascan | W-T-N fast search | {o['focus_error_mean_pct']:.2f} | | {o['focus_ms']:.0f} |"
        )
        lines.append(
            f"| fzascan | TV-ADMM, 20 iterations | | {o['admm20_recognition_pct']:.0f} | {o['admm20_ms']:.0f} |"
        )
        ph = pr["pyholoscope"]
        if "unavailable" in ph:
            lines.append(f"| PyHoloscope | not measured: {ph['unavailable']} | | | |")
        else:
            for m, v in ph.items():
                lines.append(
                    f"| PyHoloscope | find_focus, {m} | {v['focus_error_mean_pct']:.2f} | | {v['focus_ms']:.0f} |"
                )
        ll = pr["lensless"]
        if "unavailable" in ll:
            lines.append(f"| LenslessPiCam | not measured: {ll['unavailable']} | | | |")
        else:
            lines.append(
                f"| LenslessPiCam | ADMM (default steps, circular), 20 iterations | | {ll['admm20_recognition_pct']:.0f} | {ll['admm20_ms']:.0f} |"
            )
    if "live" in results:
        lines += ["", "## Live scanning, end to end (bench.live)", ""]
        lines += live.report_lines(results["live"])
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="fzascan bench", description="what accuracy costs in time")
    parser.add_argument("--quick", action="store_true", help="every protocol, fewer frames (minutes)")
    parser.add_argument("--out", type=Path, default=Path("bench-out/suite"))
    parser.add_argument("--protocol", choices=PROTOCOLS, action="append", help="run only these (repeatable)")
    parser.add_argument(
        "--images-per-kind", type=int, default=1, help="paper protocol: images per kind and distance"
    )
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    chosen = args.protocol or list(PROTOCOLS)
    results: dict[str, Any] = {"machine": machine(), "seed": args.seed, "quick": args.quick}
    t0 = time.perf_counter()
    with threadpool_limits(limits=1, user_api="blas"):
        for name in chosen:
            t = time.perf_counter()
            if name == "paper":
                results["paper"] = run_paper(args.quick, args.images_per_kind, args.seed)
            elif name == "autofocus":
                results["autofocus"] = run_autofocus(args.quick, args.seed)
            elif name == "resolution":
                results["resolution"] = run_resolution(args.quick, args.seed)
            elif name == "effects":
                results["effects"] = run_effects(args.quick, args.seed)
            elif name == "realistic":
                results["realistic"] = realistic.run(args.quick, args.seed)
            elif name == "stages":
                results["stages"] = run_stages(args.quick, args.seed)
            elif name == "live":
                results["live"] = live.run(args.quick, args.seed, args.out / "recordings")
            else:
                results["peers"] = run_peers(args.quick, args.seed)
            print(f"{name}: {time.perf_counter() - t:.0f} s", flush=True)
    results["wall_s"] = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    results["plots"] = plots(results, args.out)
    text = report(results)
    (args.out / "report.md").write_text(text)
    print(text)
    print(f"wrote {args.out}/results.json, report.md, {', '.join(results['plots'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
