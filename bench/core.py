"""The scanning core's acceptance figures: recognition, distance error, speed of the product scan.

    fzascan bench [--quick] --protocol core --protocol dfm     (or python -m fzascan.bench.core)

Protocols (``bench.registry``):

core    paper-sim: QR versions 1-6 x ECC L/M/Q/H, 200 mm symbols (quiet zone included) at
        150..350 mm (full: every kind at 10 mm steps, 504 frames; quick: each kind once, at
        150..350 mm in 50 mm steps in turn, 24 frames), Gaussian noise at
        25 dB against the fringe signal, 12-bit. For every frame: the product scan (fast
        focus, 20 ADMM iterations) and its decode; BP decoded at the same distance; the W-T-N
        sweep (100..400 mm, 5 mm) for the reference distance error.
dfm     the full 3072 x 2048 DFM 37UX178 sensor, 18 cm codes at 150..350 mm, scanned with
        automatic binning to the zone plate's resolution limit.

The speed at 512 x 512 (one ADMM iteration against four real FFTs, the whole scan's median)
is the ``stages`` protocol's; each decoder alone is the ``paper`` protocol's table, and the
pooled NoG against the exact one the ``autofocus`` (error) and ``stages`` (cost per plane)
protocols'.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
from typing import Any

import numpy as np

from fzascan.bench.common import ECC, VERSIONS, kinds_at, make_scene, percent
from fzascan.bench.registry import Context, Protocol
from fzascan.pipeline.autofocus import sweep
from fzascan.pipeline.backprop import BackPropagator
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import render


# -- core ------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class CoreSize:
    distances: tuple[int, ...]
    grid: bool = True  # every kind at every distance; False: each kind at one (``kinds_at``)

    @property
    def frames(self) -> int:
        return len(kinds_at(self.distances, self.grid))


def core_frame(item: tuple[int, str, int, int]) -> dict[str, Any]:
    """One paper-sim frame: the product scan, BP at its distance, the reference sweep."""
    version, ecc, z, seed = item
    cam = PRESETS["paper-sim"]
    frame_seed = seed * 100_000 + version * 10_000 + ECC.index(ecc) * 1000 + z
    scene, payload = make_scene(
        "paper-sim", z=float(z), version=version, ecc=ecc, side_mm=200.0, seed=frame_seed
    )
    frame, _ = render(scene)
    result = scan(frame, cam, ScanOptions(decode_backprop=True, keep_images=False))
    ref = sweep(BackPropagator(frame, cam), metric="wtn", z_range_mm=(100.0, 400.0), step_mm=5.0)
    return {
        "version": version,
        "ecc": ecc,
        "distance_mm": z,
        "admm_ok": payload in [c.text for c in result.codes],
        "bp_ok": payload in [c.text for c in (result.backprop_codes or [])],
        "fast_distance_mm": result.focus.distance_mm,
        "refined_distance_mm": result.distance_mm,
        "fast_planes": result.focus.planes_evaluated,
        "fast_strategy": result.focus.strategy,
        "sweep_distance_mm": ref.distance_mm,
        "scan_ms": result.timings_ms["total"] - result.timings_ms.get("decode_backprop", 0.0),
        "timings_ms": result.timings_ms,
    }


def run_core(ctx: Context, size: CoreSize) -> dict[str, Any]:
    items = [(version, ecc, z, ctx.seed) for version, ecc, z in kinds_at(size.distances, size.grid)]
    rows = ctx.map(core_frame, items)
    fast_err = [abs(r["fast_distance_mm"] - r["distance_mm"]) / r["distance_mm"] for r in rows]
    refined_err = [abs(r["refined_distance_mm"] - r["distance_mm"]) / r["distance_mm"] for r in rows]
    sweep_err = [abs(r["sweep_distance_mm"] - r["distance_mm"]) / r["distance_mm"] for r in rows]
    by_distance = {
        str(z): {
            "admm_pct": percent([r["admm_ok"] for r in rows if r["distance_mm"] == z]),
            "bp_pct": percent([r["bp_ok"] for r in rows if r["distance_mm"] == z]),
        }
        for z in size.distances
    }
    stages = {
        s: statistics.median(r["timings_ms"].get(s, 0.0) for r in rows)
        for s in ("bin", "fft", "focus", "admm", "decode", "refine")
    }
    return {
        "frames": len(rows),
        "admm_recognition_pct": percent([r["admm_ok"] for r in rows]),
        "bp_recognition_pct": percent([r["bp_ok"] for r in rows]),
        "sweep_wtn_error_pct": {"mean": percent(sweep_err), "max": 100 * max(sweep_err)},
        "fast_wtn_error_pct": {"mean": percent(fast_err), "max": 100 * max(fast_err)},
        "refined_error_pct": {"mean": percent(refined_err), "max": 100 * max(refined_err)},
        "fast_planes": {
            "mean": float(np.mean([r["fast_planes"] for r in rows])),
            "max": max(r["fast_planes"] for r in rows),
        },
        "fast_fallbacks": sum(r["fast_strategy"] != "fast" for r in rows),
        "scan_ms": {
            "median": statistics.median(r["scan_ms"] for r in rows),
            "p90": float(np.percentile([r["scan_ms"] for r in rows], 90)),
        },
        "stage_median_ms": stages,
        "by_distance": by_distance,
        "rows": rows,
    }


def report_core(p: dict[str, Any]) -> list[str]:
    e = p["sweep_wtn_error_pct"], p["fast_wtn_error_pct"], p["refined_error_pct"]
    lines = [
        f"## paper-sim: QR v1-6 x L/M/Q/H, 150-350 mm, 25 dB, 12-bit, the product scan ({p['frames']} frames)",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| ADMM recognition | {p['admm_recognition_pct']:.1f} % |",
        f"| BP recognition | {p['bp_recognition_pct']:.1f} % |",
        f"| W-T-N sweep distance error, mean / max | {e[0]['mean']:.2f} / {e[0]['max']:.2f} % |",
        f"| fast search distance error, mean / max | {e[1]['mean']:.2f} / {e[1]['max']:.2f} % |",
        f"| refined by the decoded code's shadow, mean / max | {e[2]['mean']:.2f} / {e[2]['max']:.2f} % |",
        f"| fast search planes, mean / max | {p['fast_planes']['mean']:.1f} / {p['fast_planes']['max']} |",
        f"| fast search fallbacks to the sweep | {p['fast_fallbacks']} |",
        f"| scan time median / p90 | {p['scan_ms']['median']:.0f} / {p['scan_ms']['p90']:.0f} ms |",
        "| stage medians (ms) | " + ", ".join(f"{k} {v:.1f}" for k, v in p["stage_median_ms"].items()) + " |",
        "",
        "| distance (mm) | ADMM % | BP % |",
        "|---|---|---|",
    ]
    for z, v in p["by_distance"].items():
        lines.append(f"| {z} | {v['admm_pct']:.0f} | {v['bp_pct']:.0f} |")
    return lines


# -- dfm -------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class DfmSize:
    distances: tuple[int, ...]
    versions: tuple[int, ...]

    @property
    def frames(self) -> int:
        return len(self.distances) * len(self.versions)


def dfm_frame(item: tuple[int, int, int]) -> dict[str, Any]:
    """One full-sensor frame scanned with automatic binning."""
    z, version, seed = item
    scene, payload = make_scene(
        "dfm37ux178", z=float(z), version=version, ecc="M", side_mm=180.0, seed=seed * 1000 + z + version
    )
    frame = render(scene)[0].astype(np.uint16)
    result = scan(frame, PRESETS["dfm37ux178"], ScanOptions(keep_images=False))
    return {
        "distance_mm": z,
        "version": version,
        "ok": payload in [c.text for c in result.codes],
        "found_mm": result.distance_mm,
        "binning": result.binning,
        "planes": result.focus.planes_evaluated,
        "scan_ms": result.timings_ms["total"],
        "timings_ms": result.timings_ms,
    }


def run_dfm(ctx: Context, size: DfmSize) -> dict[str, Any]:
    rows = ctx.map(dfm_frame, [(z, v, ctx.seed) for z in size.distances for v in size.versions])
    err = [abs(r["found_mm"] - r["distance_mm"]) / r["distance_mm"] for r in rows]
    return {
        "frames": len(rows),
        "shape": list(PRESETS["dfm37ux178"].shape),
        "recognition_pct": percent([r["ok"] for r in rows]),
        "distance_error_pct": {"mean": percent(err), "max": 100 * max(err)},
        "binning": sorted({r["binning"] for r in rows}),
        "scan_ms": {
            "median": statistics.median(r["scan_ms"] for r in rows),
            "max": max(r["scan_ms"] for r in rows),
        },
        "rows": rows,
    }


def report_dfm(d: dict[str, Any]) -> list[str]:
    e = d["distance_error_pct"]
    return [
        f"## dfm37ux178 full sensor {d['shape'][1]} x {d['shape'][0]}, 18 cm codes, automatic binning ({d['frames']} frames)",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| recognition | {d['recognition_pct']:.1f} % |",
        f"| distance error, mean / max | {e['mean']:.2f} / {e['max']:.2f} % |",
        f"| binning | {d['binning']} |",
        f"| scan time median / max | {d['scan_ms']['median']:.0f} / {d['scan_ms']['max']:.0f} ms |",
    ]


PROTOCOLS = (
    Protocol(
        "core",
        "the product scan on paper-sim: recognition, BP, sweep / fast / refined distance error, time",
        run_core,
        report_core,
        # quick: each of the 24 kinds once, at five distances in turn
        quick=CoreSize((150, 200, 250, 300, 350), grid=False),
        full=CoreSize(tuple(range(150, 351, 10))),
    ),
    Protocol(
        "dfm",
        "the full DFM 37UX178 sensor with automatic binning: recognition, distance error, time",
        run_dfm,
        report_dfm,
        quick=DfmSize((150, 250, 350), (2, 6)),
        full=DfmSize((150, 200, 250, 300, 350), VERSIONS),
    ),
)


if __name__ == "__main__":
    from fzascan.bench.run import main

    raise SystemExit(
        main(["--protocol", "core", "--protocol", "dfm", "--out", "bench-out/core", *sys.argv[1:]])
    )
