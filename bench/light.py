"""Real light: recognition and distance error under a mains lamp's rolling-shutter bands.

    fzascan bench [--quick] --protocol light        (or python -m fzascan.bench.light)

Frames of this protocol's own seeds (``--seed``), every frame through
:func:`pipeline.scan.scan` with default options (the flicker estimate on, nothing known of
the mains or the line time):

flicker   512 x 512 ``paper-sim`` frames (QR v1-6, ECC L/M/Q/H in turn, 200 mm codes at
          150-350 mm, 25 dB against the fringe signal, 12-bit) under the simulator's
          ``flicker`` effect, one row per depth x period: the fundamental's depth, its
          period in rows, a random phase and a second harmonic at 30 % of it with a random
          phase of its own; the ``none`` row is the same frames without flicker
dfm       the full 3072 x 2048 DFM 37UX178 sensor, 18 cm codes, the same lamp at periods of
          the camera's rows (a 100 Hz flicker at its line times), scanned with automatic
          binning

Each row gives recognition, the mean and largest distance error, the flicker estimate's
found depth and period against the truth (mean relative error over the frames where one
was found), and how many frames it found none on. Prints a table and writes
``results.json`` (the suite's report takes the section as it is).
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
from typing import Any

import numpy as np

from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import qr_scene, render

from .common import ECC, NOISE, percent
from .registry import Context, Protocol

#: Relative amplitude of the lamp's second harmonic, as in the acceptance frames.
SECOND_HARMONIC = 0.3
#: Recognition and mean distance error the flicker rows are held to.
TARGETS = {"recognition_pct": 95.0, "distance_error_mean_pct": 1.0}


def line_time_us(period_rows: float, mains_hz: float = 50.0) -> float:
    """The line time at which a lamp on ``mains_hz`` bands every ``period_rows`` rows."""
    return 1e6 / (2.0 * mains_hz * period_rows)


@dataclasses.dataclass(frozen=True)
class LightSize:
    """Per flicker row (depth x period, plus one without) ``frames`` paper-sim frames; per
    DFM period ``dfm_frames`` full-sensor frames."""

    depths: tuple[float, ...]
    periods_rows: tuple[int, ...]
    frames_per_row: int
    dfm_periods_rows: tuple[int, ...]
    dfm_frames: int
    dfm_depth: float = 0.2

    @property
    def frames(self) -> int:
        rows = 1 + len(self.depths) * len(self.periods_rows)
        return rows * self.frames_per_row + len(self.dfm_periods_rows) * self.dfm_frames


@dataclasses.dataclass(frozen=True)
class FlickerFrame:
    """One frame to render and scan (parameters, not pixels: it travels to the engine)."""

    row: str
    camera: str
    payload: str
    version: int
    ecc: str
    side_mm: float
    distance_mm: float
    seed: int
    depth: float
    period_rows: float
    phase_deg: float
    harmonic_phase_deg: float


def flicker_effect(f: FlickerFrame) -> dict[str, Any]:
    return {
        "name": "flicker",
        "depth": f.depth,
        "mains_hz": 50.0,
        "line_time_us": line_time_us(f.period_rows),
        "harmonics": [SECOND_HARMONIC],
        "harmonic_phases_deg": [f.harmonic_phase_deg],
        "phase_deg": f.phase_deg,
    }


def flicker_frame(f: FlickerFrame) -> dict[str, Any]:
    """Render, scan, and score one frame."""
    effects = [flicker_effect(f), *NOISE] if f.depth > 0 else list(NOISE)
    scene = qr_scene(f.payload, f.distance_mm, f.version, f.ecc, f.side_mm, f.camera, effects, f.seed)
    pixels = render(scene)[0].astype(np.uint16)
    result = scan(pixels, PRESETS[f.camera], ScanOptions(keep_images=False))
    found = result.quality.flicker
    return {
        "row": f.row,
        "distance_mm": f.distance_mm,
        "version": f.version,
        "ok": f.payload in [c.text for c in result.codes],
        "error": abs(result.distance_mm - f.distance_mm) / f.distance_mm,
        "depth": f.depth,
        "period_rows": f.period_rows,
        "found_depth": None if found is None else found.depth,
        "found_period_rows": None if found is None else found.period_rows,
        "scan_ms": result.timings_ms["total"],
        "flicker_ms": result.timings_ms.get("flicker"),
    }


def _row_name(depth: float, period: float) -> str:
    return "none" if depth == 0 else f"depth {depth:.0%}, period {period:g} rows"


def plan(size: LightSize, seed: int) -> list[FlickerFrame]:
    """Every frame of a run: the same codes and distances in every paper-sim row (so the rows
    differ only by the lamp), each row's phases its own."""
    rng = np.random.default_rng([seed, 24])
    codes = []
    for i in range(size.frames_per_row):
        version, ecc = 1 + i % 6, ECC[(i // 6) % 4]
        codes.append((version, ecc, float(rng.integers(150, 351)), int(rng.integers(1 << 30))))
    cells = [(0.0, 0.0)] + [(d, float(p)) for d in size.depths for p in size.periods_rows]
    out = []
    for depth, period in cells:
        for i, (version, ecc, z, frame_seed) in enumerate(codes):
            out.append(
                FlickerFrame(
                    _row_name(depth, period),
                    "paper-sim",
                    f"L{version}{ecc}{int(z)}-{i:02d}",
                    version,
                    ecc,
                    200.0,
                    z,
                    frame_seed,
                    depth,
                    period,
                    float(rng.uniform(0, 360)),
                    float(rng.uniform(0, 360)),
                )
            )
    for period in size.dfm_periods_rows:
        for i in range(size.dfm_frames):
            version = 1 + (i * 5 + period) % 6
            z = float(rng.integers(150, 351))
            out.append(
                FlickerFrame(
                    f"dfm: depth {size.dfm_depth:.0%}, period {period} rows",
                    "dfm37ux178",
                    f"D{version}{int(z)}-{i:02d}",
                    version,
                    "M",
                    180.0,
                    z,
                    int(rng.integers(1 << 30)),
                    size.dfm_depth,
                    float(period),
                    float(rng.uniform(0, 360)),
                    float(rng.uniform(0, 360)),
                )
            )
    return out


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    err = [r["error"] for r in rows]
    found = [r for r in rows if r["found_depth"] is not None]
    out: dict[str, Any] = {
        "frames": len(rows),
        "recognition_pct": percent([r["ok"] for r in rows]),
        "distance_error_mean_pct": percent(err),
        "distance_error_max_pct": 100.0 * max(err),
        "flicker_found": len(found),
        "scan_ms_median": statistics.median(r["scan_ms"] for r in rows),
    }
    if found and rows[0]["depth"] > 0:
        out["depth_error_pct"] = percent([abs(r["found_depth"] / r["depth"] - 1) for r in found])
        out["period_error_pct"] = percent([abs(r["found_period_rows"] / r["period_rows"] - 1) for r in found])
    return out


def run_light(ctx: Context, size: LightSize) -> dict[str, Any]:
    frames = plan(size, ctx.seed)
    rows = ctx.map(flicker_frame, frames)
    by_row: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_row.setdefault(r["row"], []).append(r)
    return {
        "second_harmonic": SECOND_HARMONIC,
        "targets": TARGETS,
        "rows": {name: summarise(rs) for name, rs in by_row.items()},
        "frames": rows,
    }


def report_light(section: dict[str, Any]) -> list[str]:
    t = section["targets"]
    lines = [
        "## Light: a mains lamp's rolling-shutter bands (second harmonic at "
        f"{section['second_harmonic']:.0%}, random phases)",
        "",
        f"Target on every banded row: >= {t['recognition_pct']:.0f} % recognition, "
        f"<= {t['distance_error_mean_pct']:.0f} % mean distance error.",
        "",
        "| row | frames | recognition (%) | distance error mean / max (%) | flicker found | "
        "depth / period error (%) | scan median (ms) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in section["rows"].items():
        est = f"{r['depth_error_pct']:.1f} / {r['period_error_pct']:.2f}" if "depth_error_pct" in r else "-"
        lines.append(
            f"| {name} | {r['frames']} | {r['recognition_pct']:.0f} | {r['distance_error_mean_pct']:.2f} / "
            f"{r['distance_error_max_pct']:.2f} | {r['flicker_found']} | {est} | {r['scan_ms_median']:.0f} |"
        )
    return lines


PROTOCOLS = (
    Protocol(
        "light",
        "a mains lamp's rolling-shutter bands: recognition and distance error by depth x period, and the DFM",
        run_light,
        report_light,
        # quick: the corners of the acceptance range, two frames a row, one DFM frame
        quick=LightSize((0.1, 0.3), (60, 400), 2, (1000,), 1),
        full=LightSize((0.1, 0.2, 0.3), (60, 120, 180, 260, 400), 24, (150, 600, 1300), 8),
    ),
)


if __name__ == "__main__":
    from fzascan.bench.run import main

    raise SystemExit(main(["--protocol", "light", "--out", "bench-out/light", *sys.argv[1:]]))
