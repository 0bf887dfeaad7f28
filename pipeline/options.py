"""What a scan is asked to do: :class:`ScanOptions` and the retry ladder's
:class:`RetryOptions`.

Plain data, below every stage that reads it: :mod:`pipeline.scan` (which re-exports both),
:mod:`pipeline.retry`, :mod:`pipeline.multicode` and :mod:`pipeline.prepared` import them
from here, so none of them imports another for its options.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from .admm import ADMMParams
from .decode import DEFAULT_ORDER, check_decoders
from .flicker import FlickerOptions

#: The retry ladder's rungs (pipeline.retry.RUNGS), by frames recovered per millisecond
#: (bench.ladder: mismatched-mask, low-light and motion-blur scenes); ``motion`` offers
#: nothing on a frame without a motion, ``smooth`` and ``smooth-tau`` nothing above low light
DEFAULT_RUNGS: tuple[str, ...] = (
    "motion",
    "tau",
    "smooth",
    "smooth-tau",
    "neighbours",
    "flatten",
    "backprop",
    "peaks",
    "contrast",
)


@dataclasses.dataclass(frozen=True)
class RetryOptions:
    """The ladder's rungs, in order, and its budget per frame: at most ``solver_runs`` ADMM
    runs (the rung budget: what a frame may cost does not depend on the machine's load), and
    optionally a wall-time cap ``budget_ms`` for callers with a deadline. ``budget_ms`` 0 or
    no rungs turns the ladder off."""

    solver_runs: int = 3
    budget_ms: float = math.inf
    rungs: tuple[str, ...] = DEFAULT_RUNGS

    def __post_init__(self) -> None:
        if not self.budget_ms >= 0:  # NaN fails too; math.inf is no limit
            raise ValueError(f"retry budget must be >= 0 ms, got {self.budget_ms}")
        if not (isinstance(self.solver_runs, int) and self.solver_runs >= 0):
            raise ValueError(f"retry solver_runs must be an integer >= 0, got {self.solver_runs!r}")
        unknown = [r for r in self.rungs if r not in DEFAULT_RUNGS]
        if unknown:
            raise ValueError(
                f"unknown retry rung(s) {', '.join(map(repr, unknown))}; known: {', '.join(DEFAULT_RUNGS)}"
            )
        if len(set(self.rungs)) != len(self.rungs):
            raise ValueError(f"retry rungs repeat: {self.rungs}")

    @property
    def enabled(self) -> bool:
        return self.budget_ms > 0 and bool(self.rungs)


@dataclasses.dataclass(frozen=True)
class ScanOptions:
    z_range_mm: tuple[float, float] = (100.0, 400.0)
    focus: Literal["fast", "sweep"] = "fast"
    metric: str = "wtn"
    sweep_step_mm: float = 5.0
    admm: ADMMParams = dataclasses.field(default_factory=ADMMParams)
    decoders: tuple[str, ...] = DEFAULT_ORDER
    binning: int | str = "auto"
    decode_backprop: bool = False
    keep_images: bool = True
    confirm: bool = True  # run the other decoders on a decoded image: their agreement is the confidence
    noise_scaled_tau: bool = True  # tau relative to the signal, not to signal + noise (signal_share)
    # fit the decoded code's shadow to the frame (pipeline.refine): the known object measures
    # the distance better than any sharpness metric (bench.core and bench.realistic report both)
    refine_distance: bool = True
    # what a frame whose focus decodes nothing tries next, within a budget (pipeline.retry)
    retry: RetryOptions = dataclasses.field(default_factory=RetryOptions)
    # several codes at several depths: each code focused, reconstructed and fitted on its own
    # where more than one decoded or the code's region focuses elsewhere (pipeline.multicode);
    # each by its shadow fit, so only with refine_distance
    per_code_depth: bool = True
    # a lamp's rolling-shutter bands estimated and divided out before anything reads the frame
    # (pipeline.flicker); the camera's line time is used where the options give none
    flicker: FlickerOptions = dataclasses.field(default_factory=FlickerOptions)

    def __post_init__(self) -> None:
        z0, z1 = self.z_range_mm
        if not (math.isfinite(z0) and math.isfinite(z1) and 0 < z0 < z1):
            raise ValueError(f"z range must satisfy 0 < min < max, got {self.z_range_mm}")
        if self.focus not in ("fast", "sweep"):
            raise ValueError(f"focus strategy must be 'fast' or 'sweep', got {self.focus!r}")
        if not (isinstance(self.binning, int) and self.binning >= 1) and self.binning != "auto":
            raise ValueError(f"binning must be 'auto' or an integer >= 1, got {self.binning!r}")
        check_decoders(self.decoders)
