"""What accuracy costs in time: every knob measured on the same frames.

Protocols of ``fzascan bench`` (``bench.registry``; the run itself is ``bench.run``):

paper       QR versions 1-6 x ECC L/M/Q/H over 150-350 mm (the paper's 16 kinds x 30 images
            x 21 distances, scaled by ``--images-per-kind`` and the distance step): recognition
            of BP and of ADMM after 5, 10, 20 and 50 iterations, per decoder and all together,
            by distance, with the time each configuration costs; plot: its Pareto front.
autofocus   every metric x every strategy (sweep at 5 and 10 mm, fast search): mean and worst
            relative distance error, planes evaluated, time (the pooled NoG and W-T-N against
            their exact forms among them); plot: the Pareto front of time and error.
resolution  the DFM 37UX178 full sensor: recognition and time against the binning factor.
effects     recognition and distance error as each simulator effect grows, one at a time.
stages      each stage's time, and each iterative stage against the floor of the real FFTs it
            must do at that size, in the same run (in this process, not on the engine).
peers       PyHoloscope's focus search and LenslessPiCam's ADMM on the same frames, each in a
            virtual environment of its own that the benchmark creates and caches.

Times measured on the batch engine are one core's, with the other core scanning another
frame (``bench.engine``).
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from fzascan.bench.common import NOISE, VERSIONS, decoders, elapsed_ms, kinds_at, make_scene, percent, timed
from fzascan.bench.registry import Context, Protocol
from fzascan.pipeline import metrics as M
from fzascan.pipeline.admm import ADMMParams, normalise_measurement, reconstruct
from fzascan.pipeline.autofocus import fast_search, sweep
from fzascan.pipeline.backprop import BackPropagator
from fzascan.pipeline.decode import decode
from fzascan.pipeline.memory import retain_freed_memory
from fzascan.pipeline.operators import irfft2, rfft2
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import qr_scene, render

ITERATIONS = (5, 10, 20, 50)


# -- paper ---------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PaperSize:
    distances: tuple[int, ...]
    images: int = 1  # per kind and distance (``--images-per-kind``)
    grid: bool = True  # every kind at every distance; False: each kind at one (``kinds_at``)

    @property
    def frames(self) -> int:
        return len(kinds_at(self.distances, self.grid)) * self.images


def paper_frame(item: tuple[int, str, int, int, int]) -> dict[str, Any]:
    """One frame: BP and ADMM after each iteration count, each image decoded by every decoder."""
    version, ecc, z, image, seed = item
    cam = PRESETS["paper-sim"]
    names = decoders()
    scene, payload = make_scene(
        "paper-sim",
        z=float(z),
        version=version,
        ecc=ecc,
        side_mm=200.0,
        seed=seed + 7 * image + 1000 * version + z,
    )
    frame, _ = render(scene)
    t0 = time.perf_counter()
    bp = BackPropagator(frame, cam)
    focus = fast_search(bp, metric="wtn", z_range_mm=(100.0, 400.0))
    focus_ms = elapsed_ms(t0)
    spectrum = normalise_measurement(frame)
    images = {"bp": (np.rot90(bp.refocus(focus.distance_mm), 2), focus_ms)}
    for k in ITERATIONS:
        t0 = time.perf_counter()
        r = reconstruct(frame, cam, focus.distance_mm, params=ADMMParams(iterations=k), spectrum=spectrum)
        images[f"admm{k}"] = (np.rot90(r.x, 2), focus_ms + elapsed_ms(t0))
    out: dict[str, Any] = {"z": z}
    for config, (image_, ms) in images.items():
        hits, decode_ms = {}, 0.0
        for name in names:
            t0 = time.perf_counter()
            hits[name] = payload in [c.text for c in decode(image_, (name,))]
            decode_ms += elapsed_ms(t0)
        out[config] = {"hits": hits, "ms": ms + decode_ms / len(names)}
    return out


def run_paper(ctx: Context, size: PaperSize) -> dict[str, Any]:
    names = decoders()
    configs = ["bp", *[f"admm{k}" for k in ITERATIONS]]
    items = [
        (version, ecc, z, image, ctx.seed)
        for version, ecc, z in kinds_at(size.distances, size.grid)
        for image in range(size.images)
    ]
    rows = ctx.map(paper_frame, items)
    hits = {c: {d: [r[c]["hits"][d] for r in rows] for d in names} for c in configs}
    for c in configs:
        hits[c]["all"] = [any(r[c]["hits"].values()) for r in rows]
    cost_ms = {c: [r[c]["ms"] for r in rows] for c in configs}
    return {
        "frames": len(rows),
        "distances_mm": list(size.distances),
        "recognition_pct": {c: {d: percent(v) for d, v in per.items()} for c, per in hits.items()},
        "by_distance_pct": {
            c: {
                str(z): percent([any(r[c]["hits"].values()) for r in rows if r["z"] == z])
                for z in size.distances
            }
            for c in configs
        },
        "time_ms": {c: statistics.median(v) for c, v in cost_ms.items()},
        "time_ms_p10_p90": {
            c: [float(np.percentile(v, 10)), float(np.percentile(v, 90))] for c, v in cost_ms.items()
        },
    }


def report_paper(p: dict[str, Any]) -> list[str]:
    names = [*decoders(), "all"]
    lines = [f"## Recognition, paper-sim ({p['frames']} frames)", ""]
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
    return lines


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


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_paper(p: dict[str, Any], out: Path) -> list[str]:
    plt = _pyplot()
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
    return ["pareto_recognition.png"]


# -- autofocus -----------------------------------------------------------------------------
STRATEGIES = ("sweep5", "sweep10", "fast")


#: the exact and the authors' forms of NoG and W-T-N: 10-20x a pooled metric's cost per plane
COSTLY_METRICS = ("nog-exact", "nog-authors", "wtn-exact", "wtn-authors")


@dataclasses.dataclass(frozen=True)
class AutofocusSize:
    distances: tuple[int, ...]
    versions: tuple[int, ...]
    exact_nog: bool  # the exact nuclear norm alone (``nog-exact``) too; W-T-N exact always
    grid: bool = True  # every version at every distance; False: each version at one, in turn
    costly_strategies: tuple[str, ...] = STRATEGIES  # where the COSTLY_METRICS run

    def cases(self) -> list[tuple[int, int]]:
        if self.grid:
            return [(v, z) for v in self.versions for z in self.distances]
        return [(v, self.distances[i % len(self.distances)]) for i, v in enumerate(self.versions)]

    @property
    def frames(self) -> int:
        return len(self.cases())


def autofocus_frame(
    item: tuple[int, int, int, tuple[str, ...], tuple[str, ...]],
) -> dict[str, list[float]]:
    """One frame: every metric x strategy (the costly metrics on ``costly_strategies`` only),
    as (relative error, planes, ms)."""
    version, z, seed, metric_list, costly_strategies = item
    cam = PRESETS["paper-sim"]
    scene, _ = make_scene(
        "paper-sim", z=float(z), version=version, ecc="M", side_mm=200.0, seed=seed + 31 * version + z
    )
    frame, _ = render(scene)
    bp = BackPropagator(frame, cam)
    out = {}
    for metric in metric_list:
        for strategy in STRATEGIES:
            if metric in COSTLY_METRICS and strategy not in costly_strategies:
                continue
            t0 = time.perf_counter()
            if strategy == "fast":
                r = fast_search(bp, metric=metric, z_range_mm=(100.0, 400.0))
            else:
                r = sweep(
                    bp,
                    metric=metric,
                    z_range_mm=(100.0, 400.0),
                    step_mm=5.0 if strategy == "sweep5" else 10.0,
                )
            out[f"{metric}/{strategy}"] = [abs(r.distance_mm - z) / z, r.planes_evaluated, elapsed_ms(t0)]
    return out


def run_autofocus(ctx: Context, size: AutofocusSize) -> dict[str, Any]:
    metric_list = tuple(m for m in M.metric_names() if m != "nog-exact" or size.exact_nog)
    items = [(version, z, ctx.seed, metric_list, size.costly_strategies) for version, z in size.cases()]
    frames = ctx.map(autofocus_frame, items)
    out: dict[str, Any] = {}
    for metric in metric_list:
        for strategy in STRATEGIES:
            if f"{metric}/{strategy}" not in frames[0]:
                continue
            vals = [f[f"{metric}/{strategy}"] for f in frames]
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
    return {"frames": len(frames), "rows": out}


def report_autofocus(a: dict[str, Any]) -> list[str]:
    rows = a["rows"]
    lines = [f"## Autofocus ({a['frames']} frames)", ""]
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
    x5 = rows.get("wtn-exact/sweep5")
    if w5 and x5:
        lines.append(
            f"Pooled NoG against the exact nuclear norm (W-T-N, 5 mm sweep): {w5['error_mean_pct']:.2f} % vs "
            f"{x5['error_mean_pct']:.2f} % mean error, {w5['error_max_pct']:.2f} % vs {x5['error_max_pct']:.2f} % worst."
        )
    return lines


def plot_autofocus(a: dict[str, Any], out: Path) -> list[str]:
    plt = _pyplot()
    pts = [(k, v["time_ms"], v["error_mean_pct"]) for k, v in a["rows"].items()]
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
    return ["pareto_distance.png"]


# -- resolution ----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ResolutionSize:
    factors: tuple[int, ...]
    distances: tuple[int, ...]
    versions: tuple[int, ...]

    @property
    def frames(self) -> int:
        return len(self.distances) * len(self.versions)


def resolution_frame(item: tuple[int, int, int, tuple[int, ...]]) -> dict[str, list[Any]]:
    """One full-sensor frame scanned at every binning factor: (decoded, error, ms) each."""
    z, v, seed, factors = item
    cam = PRESETS["dfm37ux178"]
    scene, payload = make_scene(
        "dfm37ux178", z=float(z), version=v, ecc="M", side_mm=180.0, seed=seed + z + v
    )
    frame = render(scene)[0].astype(np.uint16)
    out = {}
    for b in factors:
        r = scan(frame, cam, ScanOptions(binning=b, keep_images=False))
        out[str(b)] = [
            payload in [c.text for c in r.codes],
            abs(r.distance_mm - z) / z,
            r.timings_ms["total"],
        ]
    return out


def run_resolution(ctx: Context, size: ResolutionSize) -> dict[str, Any]:
    cam = PRESETS["dfm37ux178"]
    items = [(z, v, ctx.seed, size.factors) for z in size.distances for v in size.versions]
    frames = ctx.map(resolution_frame, items)
    out = {}
    for b in size.factors:
        vals = [f[str(b)] for f in frames]
        out[str(b)] = {
            "pixel_um": 2.4 * b,
            "recognition_pct": percent([v[0] for v in vals]),
            "error_mean_pct": percent([v[1] for v in vals]),
            "time_ms": statistics.median(v[2] for v in vals),
        }
    limit = cam.sampling_ratio(400.0) / max(cam.shape)
    return {"frames": len(frames), "zone_plate_limit_binning": limit, "rows": out}


def report_resolution(r: dict[str, Any]) -> list[str]:
    lines = [f"## Resolution, DFM 37UX178 full sensor ({r['frames']} frames)", ""]
    lines.append(f"Zone-plate limit r1'^2/(N p^2) at 400 mm: binning {r['zone_plate_limit_binning']:.2f}.")
    lines += [
        "",
        "| binning | pixel (um) | recognition (%) | error mean (%) | time (ms) |",
        "|---|---|---|---|---|",
    ]
    for b, v in r["rows"].items():
        lines.append(
            f"| {b} | {v['pixel_um']:.1f} | {v['recognition_pct']:.0f} | {v['error_mean_pct']:.2f} | {v['time_ms']:.0f} |"
        )
    return lines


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
    # a 100 Hz lamp through the rolling shutter: bands of the period, a second harmonic at 30 %
    "flicker": [
        {
            "name": "flicker",
            "depth": depth,
            "mains_hz": 50.0,
            "line_time_us": round(1e6 / (100.0 * period), 4),
            "harmonics": [0.3],
            "phase_deg": 40.0,
        }
        for depth, period in ((0.1, 180), (0.3, 60), (0.3, 400))
    ],
}
LEVELS = sum(len(ladder) for ladder in EFFECT_LADDERS.values())


@dataclasses.dataclass(frozen=True)
class EffectsSize:
    distances: tuple[int, ...]
    versions: tuple[int, ...]

    @property
    def frames(self) -> int:
        return LEVELS * len(self.distances) * len(self.versions)


def _effect_label(effect: dict[str, Any]) -> str:
    return ", ".join(f"{k}={val}" for k, val in effect.items() if k != "name") or effect["name"]


def effects_frame(item: tuple[dict[str, Any], int, int, int]) -> tuple[bool, float]:
    """One frame with one effect (plus the standard noise where the effect is no noise)."""
    effect, z, v, seed = item
    effects = [effect]
    if effect["name"] not in ("gaussian_noise", "quantize", "shot_noise"):
        effects = [effect, *NOISE]
    elif effect["name"] != "quantize":
        effects = [effect, {"name": "quantize", "bits": 12}]
    payload = f"E{v}{z}"
    frame, _ = render(
        qr_scene(
            payload,
            float(z),
            version=v,
            effects=effects,
            seed=seed + z + v,
        )
    )
    r = scan(frame, PRESETS["paper-sim"], ScanOptions(keep_images=False))
    return payload in [c.text for c in r.codes], abs(r.distance_mm - z) / z


def run_effects(ctx: Context, size: EffectsSize) -> dict[str, Any]:
    cases = [(z, v) for z in size.distances for v in size.versions]
    levels = [(family, effect) for family, ladder in EFFECT_LADDERS.items() for effect in ladder]
    items = [(effect, z, v, ctx.seed) for _, effect in levels for z, v in cases]
    rows = ctx.map(effects_frame, items)
    out = {}
    for i, (family, effect) in enumerate(levels):
        mine = rows[i * len(cases) : (i + 1) * len(cases)]
        out[f"{family}: {_effect_label(effect)}"] = {
            "recognition_pct": percent([ok for ok, _ in mine]),
            "error_mean_pct": percent([err for _, err in mine]),
        }
    return {"frames_per_level": len(cases), "rows": out}


def report_effects(e: dict[str, Any]) -> list[str]:
    lines = [f"## Effects, one at a time ({e['frames_per_level']} frames per level)", ""]
    lines += ["| effect | recognition (%) | distance error mean (%) |", "|---|---|---|"]
    for k, v in e["rows"].items():
        lines.append(f"| {k} | {v['recognition_pct']:.0f} | {v['error_mean_pct']:.2f} |")
    return lines


# -- stages --------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class StagesSize:
    repeats: int

    @property
    def frames(self) -> int:  # timed repetitions of the whole scan
        return self.repeats


def _metric_on_plane(bp: BackPropagator, metric: str) -> float:
    return float(M.METRICS[metric](bp.refocus(250.0)))


def run_stages(ctx: Context, size: StagesSize) -> dict[str, Any]:
    """In this process (the floor and the stage must share the machine's state)."""
    cam = PRESETS["paper-sim"]
    scene, _ = make_scene("paper-sim", z=250.0, version=3, ecc="M", side_mm=200.0, seed=ctx.seed)
    frame, _ = render(scene)
    repeats = size.repeats
    progress = ctx.progress(7)
    x = np.ascontiguousarray(frame, dtype=np.float32)
    spec = rfft2(x)
    fft_pair = timed(lambda: (rfft2(x), irfft2(spec, x.shape)), repeats * 10)
    fft_ms = fft_pair.median / 2  # one real FFT
    four = timed(lambda: (rfft2(x), rfft2(x), irfft2(spec, x.shape), irfft2(spec, x.shape)), repeats * 10)
    progress.update()
    bp = BackPropagator(frame, cam)
    plane = timed(lambda: bp.refocus(250.0), repeats * 5)
    plane_ms = plane.median
    progress.update()
    metric_ms = {
        m: timed(partial(_metric_on_plane, bp, m), repeats).median - plane_ms
        for m in ("tog", "nog", "nog-exact")
    }
    progress.update()
    admm20 = timed(lambda: reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=20)), repeats)
    progress.update()
    admm0 = timed(lambda: reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=0)), repeats)
    progress.update()
    # the iteration against four FFTs with the best of each, which a busy machine disturbs least
    it_best = (admm20.min - admm0.min) / 20
    stage_rows = [scan(frame, cam, ScanOptions(keep_images=False)).timings_ms for _ in range(repeats)]
    progress.update()
    stages = {k: statistics.median(r[k] for r in stage_rows) for k in stage_rows[0]}
    it = (admm20.median - admm0.median) / 20
    progress.update()
    progress.close()
    return {
        "shape": list(x.shape),
        "one_real_fft_ms": fft_ms,
        "four_real_ffts_ms": four.median,
        "backprop_plane_ms": plane_ms,
        "backprop_plane_over_fft": plane_ms / fft_ms,
        "metric_ms": metric_ms,
        "admm_iteration_ms": it,
        "admm_iteration_over_two_ffts": it / (2 * fft_ms),
        "admm_iteration_over_four_ffts": it / (4 * fft_ms),
        "admm_iteration_over_four_ffts_best": it_best / four.min,
        "scan_stages_ms": stages,
        "spread_ms_min_max": {"fft_pair": fft_pair.spread, "plane": plane.spread, "admm20": admm20.spread},
        "scan_total_ms_min_max": [min(r["total"] for r in stage_rows), max(r["total"] for r in stage_rows)],
    }


def report_stages(s: dict[str, Any]) -> list[str]:
    lines = ["## Stages against their FFT floor (512 x 512)", ""]
    lines += ["| quantity | value |", "|---|---|"]
    lines.append(f"| one real FFT | {s['one_real_fft_ms']:.2f} ms |")
    lines.append(
        f"| one BP plane (multiply + inverse FFT) | {s['backprop_plane_ms']:.2f} ms = {s['backprop_plane_over_fft']:.2f} FFTs |"
    )
    m = s["metric_ms"]
    lines.append(
        f"| TOG / NoG (pooled) / NoG (exact) on one plane | {m['tog']:.2f} / {m['nog']:.2f} / {m['nog-exact']:.2f} ms |"
    )
    lines.append(
        f"| one ADMM iteration (its floor: 2 FFTs) | {s['admm_iteration_ms']:.2f} ms = {s['admm_iteration_over_two_ffts']:.2f}x the floor, "
        f"{s['admm_iteration_over_four_ffts']:.2f}x four FFTs ({s['admm_iteration_over_four_ffts_best']:.2f}x, best of each) |"
    )
    lines.append(
        "| scan stages | " + ", ".join(f"{k} {v:.1f} ms" for k, v in s["scan_stages_ms"].items()) + " |"
    )
    lo, hi = s["scan_total_ms_min_max"]
    lines.append(f"| whole scan, min-max over repeats | {lo:.0f}-{hi:.0f} ms |")
    return lines


# -- peers ---------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PeersSize:
    distances: tuple[int, ...]
    versions: tuple[int, ...]

    @property
    def frames(self) -> int:
        return len(self.distances) * len(self.versions)


def run_peers(ctx: Context, size: PeersSize) -> dict[str, Any]:
    """PyHoloscope's focus search and LenslessPiCam's ADMM against ours, on the same frames
    (in this process: the peers run in subprocesses of their own and are timed there)."""
    from fzascan.bench import peers
    from fzascan.pipeline.optics import zone_pattern

    cam = PRESETS["paper-sim"]
    seed = ctx.seed
    cases = [(z, v) for z in size.distances for v in size.versions]
    progress = ctx.progress(len(cases) + 3)
    out: dict[str, Any] = {"frames": len(cases)}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        frames: list[tuple[Path, str, float, Any]] = []
        for i, (z_case, v) in enumerate(cases):
            scene, payload = make_scene(
                "paper-sim", z=float(z_case), version=v, ecc="M", side_mm=200.0, seed=seed + 13 * i
            )
            frame, _ = render(scene)
            path = work / f"frame{i}.npy"
            np.save(path, frame.astype(np.float32))
            frames.append((path, payload, float(z_case), frame))
        # ours, the reference, with the process's memory set up as a scan sets it (the focus
        # search and ADMM are called here directly, not through pipeline.scan)
        retain_freed_memory()
        ours: dict[str, list[Any]] = {"err": [], "ms": [], "ok": [], "admm_ms": [], "z": []}
        for _, payload, z, frame in frames:
            t0 = time.perf_counter()
            focus = fast_search(BackPropagator(frame, cam), metric="wtn", z_range_mm=(100.0, 400.0))
            ours["ms"].append(elapsed_ms(t0))
            ours["err"].append(abs(focus.distance_mm - z) / z)
            ours["z"].append(focus.distance_mm)
            t0 = time.perf_counter()
            r = reconstruct(frame, cam, focus.distance_mm, params=ADMMParams(iterations=20))
            ours["admm_ms"].append(elapsed_ms(t0))
            ours["ok"].append(payload in [c.text for c in decode(np.rot90(r.x, 2))])
            progress.update()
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
        given: list[dict[str, Any]] = [{"file": str(p)} for p, *_ in frames]
        try:
            job = {
                "frames": given,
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
            # both sets in one run: PyHoloscope's import compiles for seconds
            both = [{**f, "pitch_mm": cam.pitch_mm} for f in given]
            both += [{**f, "pitch_mm": 2 * cam.pitch_mm} for f in binned]
            res = peers.run("pyholoscope", {**job, "frames": both}, work)
            n = len(frames)
            for label, rows in (("", res["rows"][:n]), (", 2x binned", res["rows"][n:])):
                for m in methods:
                    errs, ms = [], []
                    for row, (_, _, z, _) in zip(rows, frames, strict=True):
                        z_found = cam.distance_from_shadow_radius(math.sqrt(row[m]["depth"] * lam))
                        errs.append(abs(z_found - z) / z)
                        ms.append(row[m]["ms"])
                    ph[m + label] = {
                        "focus_error_mean_pct": percent(errs),
                        "focus_error_max_pct": 100 * max(errs),
                        "focus_ms": statistics.median(ms),
                    }
                progress.update()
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
    progress.close()
    return out


def report_peers(pr: dict[str, Any]) -> list[str]:
    lines = [f"## Peers on the same frames ({pr['frames']} frames, paper-sim, 25 dB)", ""]
    lines += [
        "| who | what | distance error mean (%) | recognition (%) | time (ms) |",
        "|---|---|---|---|---|",
    ]
    o = pr["ours"]
    lines.append(f"| fzascan | W-T-N fast search | {o['focus_error_mean_pct']:.2f} | | {o['focus_ms']:.0f} |")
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
    return lines


PROTOCOLS = (
    Protocol(
        "paper",
        "the paper's recognition table: BP and ADMM after 5-50 iterations, per decoder, by distance",
        run_paper,
        report_paper,
        # quick: each of the 24 kinds once, 8 at each of three distances
        quick=PaperSize((150, 250, 350), grid=False),
        full=PaperSize(tuple(range(150, 351, 10))),
        plot=plot_paper,
    ),
    Protocol(
        "autofocus",
        "every focus metric x strategy: distance error, planes, time",
        run_autofocus,
        report_autofocus,
        # quick: four frames, one at each of four distances (QR v1, v3, v5, v6: the smallest
        # and the largest codes among them), every metric x strategy on each (a frame costs
        # ~13 core-s here); the exact and the authors' NoG and W-T-N on the 5 mm sweep only
        # (their error against the pooled forms is the figure; their cost per plane is the
        # stages protocol's)
        quick=AutofocusSize(
            (160, 230, 300, 345), (1, 3, 5, 6), exact_nog=False, grid=False, costly_strategies=("sweep5",)
        ),
        full=AutofocusSize(tuple(range(150, 351, 20)), VERSIONS, exact_nog=True),
        plot=plot_autofocus,
    ),
    Protocol(
        "resolution",
        "the DFM full sensor: recognition and time against the binning factor",
        run_resolution,
        report_resolution,
        quick=ResolutionSize((3, 4, 5, 6, 8, 10, 12), (150, 350), (2, 6)),
        full=ResolutionSize((1, 2, 3, 4, 5, 6, 7, 8, 10, 12, 16), (150, 250, 350), (1, 3, 6)),
    ),
    Protocol(
        "effects",
        "recognition and distance error as each simulator effect grows alone",
        run_effects,
        report_effects,
        quick=EffectsSize((200, 320), (2, 5)),
        full=EffectsSize((150, 200, 250, 300, 350), (1, 3, 6)),
    ),
    Protocol(
        "stages",
        "each stage's time against the floor of its real FFTs, in the same run",
        run_stages,
        report_stages,
        quick=StagesSize(5),
        full=StagesSize(15),
        engine=False,
    ),
    Protocol(
        "peers",
        "PyHoloscope's focus search and LenslessPiCam's ADMM on the same frames",
        run_peers,
        report_peers,
        # quick: three frames, one QR v3 at each of three distances (the peers' own code costs
        # seconds per frame and method here: LenslessPiCam's ADMM ~10x ours)
        quick=PeersSize((170, 260, 340), (3,)),
        full=PeersSize((150, 200, 250, 300, 350), (1, 3, 6)),
        engine=False,
    ),
)
