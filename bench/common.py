"""What every benchmark protocol shares: the machine's description, the standard noisy scene,
percentages, the decoders present, and the one timing helper.

Times are wall-clock (``time.perf_counter``). :func:`timed` calls its function once untimed
(caches, FFT plans, numba's compiled loops) and then ``repeats`` times; a protocol reports
the median and, where a spread says something, the min and max of the same samples.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy

from fzascan.pipeline.decode import DECODERS, zxing_available
from fzascan.pipeline.sim import Scene, qr_scene

#: Gaussian noise at 25 dB against the fringe signal, then a 12-bit ADC: the standard frame.
NOISE: list[dict[str, Any]] = [{"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12}]


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "loadavg": list(os.getloadavg()),
    }


def make_scene(
    camera: str, *, z: float, version: int, ecc: str, side_mm: float, seed: int
) -> tuple[Scene, str]:
    payload = f"F{version}{ecc}{int(z)}-{seed % 100:02d}"  # fits a version 1-H symbol
    return qr_scene(
        payload, z, version=version, ecc=ecc, side_mm=side_mm, camera=camera, effects=NOISE, seed=seed
    ), payload


def finish(results: dict[str, Any], out: Path, *, heading: str, lines: Sequence[str]) -> None:
    """Print a standalone run's report (``heading``, then ``lines``) and write its
    ``results.json`` into ``out`` (``results['seconds']``: the run's wall time)."""
    print("\n".join(["", f"## {heading}", "", *lines]))
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    print(f"\nwrote {out / 'results.json'} ({results['seconds']:.0f} s)")


def percent(values: Sequence[bool] | Sequence[float]) -> float:
    return 100.0 * float(np.mean(values)) if len(values) else float("nan")


VERSIONS = (1, 2, 3, 4, 5, 6)
ECC = "LMQH"


def kinds_at(distances: Sequence[int], grid: bool) -> list[tuple[int, str, int]]:
    """(version, ECC level, distance) of the paper's 24 kinds of code: every kind at every
    distance (``grid``), or each kind at one distance, the distances taken in turn (kind i at
    ``distances[i % len]``: every version meets several distances), in the grid's order."""
    kinds = [(v, e) for v in VERSIONS for e in ECC]
    if grid:
        return [(v, e, z) for v, e in kinds for z in distances]
    return [(v, e, distances[i % len(distances)]) for i, (v, e) in enumerate(kinds)]


def decoders() -> list[str]:
    """The decoders installed here (zxing-cpp is an extra)."""
    return [n for n in DECODERS if n != "zxing" or zxing_available()]


def elapsed_ms(t0: float) -> float:
    """Milliseconds since ``t0`` (a ``time.perf_counter()`` reading)."""
    return 1e3 * (time.perf_counter() - t0)


@dataclasses.dataclass(frozen=True)
class Timing:
    """The samples of :func:`timed`, in milliseconds."""

    samples_ms: tuple[float, ...]

    @property
    def median(self) -> float:
        return statistics.median(self.samples_ms)

    @property
    def min(self) -> float:
        return min(self.samples_ms)

    @property
    def max(self) -> float:
        return max(self.samples_ms)

    @property
    def spread(self) -> list[float]:
        return [self.min, self.max]


def timed(fn: Callable[[], Any], repeats: int, warm_up: bool = True) -> Timing:
    """``fn`` timed ``repeats`` times (after one untimed call unless ``warm_up`` is off)."""
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, not {repeats}")
    if warm_up:
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(elapsed_ms(t0))
    return Timing(tuple(samples))
