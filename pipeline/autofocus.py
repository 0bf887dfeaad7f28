"""Autofocus: find the object distance whose back propagation is sharpest.

Depth enters the model only through ``r1'^2 = (1 + d/z)^2 r1^2``, so searches run in the
variable ``s = (1 + d/z)^2`` (the squared shadow magnification), in which the focus curve is
close to symmetric about its peak (:mod:`pipeline.depth` converts).

Strategies
----------
``sweep``  the paper's reference: every plane from ``z_min`` to ``z_max`` in steps of
           ``step_mm`` (5 mm over 100..400 mm is 61 planes); the peak of the curve wins.
``fast``   a coarse grid of ``coarse_planes`` planes uniform in ``s``, then a bounded Brent
           search (scipy) between the neighbours of the best coarse plane. Composite
           metrics are normalised with the coarse grid's min and max, a fixed affine map,
           so Brent sees one consistent function. Falls back to the sweep when the coarse
           peak sits at the edge of the range, the curve is flat, or a second local maximum
           comes within ``ambiguity`` of the peak.

Each plane costs one multiply and one inverse real FFT (:class:`BackPropagator`) plus the
metric; planes are cached, so no distance is evaluated twice.

Noise
-----
The BP filter's passband grows with distance (its support is the fringe square of half-width
``N p / (2 r1'^2)``), so the metrics of white noise alone rise towards the far end of the
range, and at low signal-to-noise that trend, not the object, makes the peak (near, large
codes "focused" at 400 mm). Given a ``reference`` (:class:`NoiseTrend`: the expected metrics of a white-noise frame
of the frame's estimated noise level, fitted across the range), every plane is scored as the
frame's metric minus the reference's at the same distance, which removes the trend. The
trend matters only where noise is comparable with the fringe signal; above that the
correction changes nothing measurable and costs the reference's own planes, so the scan uses
it only below :data:`pipeline.scan.NOISE_CORRECTED_FOCUS_DB` (bench.realistic's shot-noise
conditions show the difference; the README quotes it).

:func:`noise_excess` says how far the focused plane's metrics exceed noise alone:
``(m(frame) - m(reference)) / m(reference)`` at the focused distance, about 0 (within 0.01)
for a frame of pure noise; the focus is *noise-explained* when every base metric's excess is
below :data:`NOISE_EXPLAINED_EXCESS`.

Low light
---------
Far below 0 dB the frame's noise fills every plane up to the fringe limit, and the metrics
(gradients) are made mostly of the noise's finest pixels: even against the noise trend the
curve has several peaks of noise's making, often at the range's ends, and near, large codes
(whose modules span many pixels) lose their focus to them. Below :data:`LOW_LIGHT_FOCUS_DB`
the search therefore scores every plane, and the noise reference's, through a Gaussian
low-pass of :data:`LOW_LIGHT_FOCUS_SIGMA_PX` (:class:`LowPassPropagator`: the frame's
spectrum multiplied once, no extra transform): the metrics then weigh the frequencies that
carry a code's modules, where the signal still stands above the noise.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import scipy.optimize

from . import metrics as M
from .backprop import BackPropagator
from .cores import helper, map_split
from .depth import s_of_z, s_tolerance, z_of_s
from .record import Focus, FocusCurve, dump

FloatArray = npt.NDArray[np.floating[Any]]

#: How a focus was found: ``fast`` (coarse grid and Brent), ``fast-hint`` (the same near a
#: live stream's previous distance), ``fast->sweep`` (the fast search fell back), ``sweep``;
#: and, for frames no search ran on (pipeline.live), ``tracked`` and ``blank``.
FocusStrategy = Literal["fast", "fast-hint", "fast->sweep", "sweep", "tracked", "blank"]
#: Why a fast search fell back to the sweep: a flat coarse curve, a rival peak, or a peak on
#: the range's bound.
FocusFallback = Literal["flat", "ambiguous", "edge"]


@dataclasses.dataclass(frozen=True)
class FocusResult:
    """Outcome of a focus search.

    ``distances_mm``/``scores`` hold every evaluated plane sorted by distance, the scores of
    composites normalised as the strategy normalised them; ``planes_evaluated`` counts the
    back propagations done; ``fallback`` says why a fast search fell back to the sweep.
    """

    distance_mm: float
    distances_mm: FloatArray
    scores: FloatArray
    planes_evaluated: int
    strategy: FocusStrategy
    metric: str
    fallback: FocusFallback | None = None
    noise_corrected: bool = False
    #: per base metric, the excess of the focused plane over noise alone (see noise_excess)
    signal_excess: dict[str, float] | None = None
    #: the base metrics of the focused plane itself (not normalised, no reference subtracted)
    peak_metrics: dict[str, float] | None = None

    @property
    def noise_explained(self) -> bool | None:
        """True when noise alone could have produced the focused plane's sharpness."""
        if not self.signal_excess:
            return None
        return all(not v >= NOISE_EXPLAINED_EXCESS for v in self.signal_excess.values())

    def record(self, *, include_curve: bool = True) -> Focus:
        """The record's ``focus`` (pipeline.record.Focus); ``include_curve=False`` leaves out
        the curve of every evaluated plane."""
        curve = (
            {
                "curve": FocusCurve(
                    distance_mm=[float(z) for z in self.distances_mm],
                    score=[float(s) for s in self.scores],
                )
            }
            if include_curve
            else {}
        )
        return Focus(
            distance_mm=self.distance_mm,
            strategy=self.strategy,
            metric=self.metric,
            planes_evaluated=self.planes_evaluated,
            fallback=self.fallback,
            noise_corrected=self.noise_corrected,
            signal_excess=None
            if self.signal_excess is None
            else {k: round(v, 4) if math.isfinite(v) else None for k, v in self.signal_excess.items()},
            noise_explained=self.noise_explained,
            **curve,
        )

    def to_dict(self) -> dict[str, Any]:
        return dump(self.record())


#: Below this excess over noise alone (every base metric) a focus is noise-explained: pure
#: noise gives an excess of 0 up to its jitter, and the threshold sits between that jitter
#: and the excess of the faintest frames that still decode.
NOISE_EXPLAINED_EXCESS = 0.02


class NoisePlanes:
    """Base metrics of a noise-only frame's back propagation, plane by plane."""

    def __init__(self, reference: BackPropagator, metric: str) -> None:
        self.reference = reference
        self.bases = M.base_metrics(metric)
        self.cache: dict[float, dict[str, float]] = {}

    def values(self, distance_mm: float) -> dict[str, float]:
        key = float(distance_mm)
        if key not in self.cache:
            self.cache[key] = M.evaluate(self.bases, self.reference.refocus(key))
        return self.cache[key]


class NoiseTrend(NoisePlanes):
    """The expected metrics of noise alone across a search range: the noise frame scored on
    ``planes`` planes uniform in ``s`` and fitted by a polynomial of ``degree`` in ``s``.

    One noise realisation's curve fluctuates as much as the frame's own noise does, and
    subtracting it plane by plane doubles that jitter; the fit keeps the trend (the growing
    passband) and drops the jitter, so the corrected search errs less than one corrected
    against the raw noise planes.
    """

    def __init__(
        self,
        reference: BackPropagator,
        *,
        metric: str,
        z_range_mm: tuple[float, float],
        planes: int = 7,
        degree: int = 2,
    ) -> None:
        super().__init__(reference, metric)
        z_min, z_max = z_range_mm
        _check_range(z_min, z_max)
        self.d = reference.camera.mask_distance_mm
        s = np.linspace(s_of_z(self.d, z_max), s_of_z(self.d, z_min), planes)
        zs = [z_of_s(self.d, float(si)) for si in s]
        samples = map_split(lambda z: M.evaluate(self.bases, reference.refocus(z)), zs, helper())
        self.cache.update(zip(zs, samples, strict=True))
        self.planes = planes
        self.fits = {b: np.polyfit(s, [v[b] for v in samples], min(degree, planes - 1)) for b in self.bases}

    def values(self, distance_mm: float) -> dict[str, float]:
        s = s_of_z(self.d, distance_mm)
        return {b: float(np.polyval(fit, s)) for b, fit in self.fits.items()}


#: Below this estimated SNR (dB) the focus search scores low-passed planes (see "Low light").
LOW_LIGHT_FOCUS_DB = 0.0
#: The low-pass's Gaussian sigma, in pixels of the scanned grid.
LOW_LIGHT_FOCUS_SIGMA_PX = 1.0


class LowPassPropagator(BackPropagator):
    """The planes of ``propagator`` through a Gaussian low-pass of ``sigma_px`` pixels: the
    frame's half spectrum times the Gaussian's transfer function ``exp(-2 pi^2 sigma^2
    rho^2)`` (``rho`` in cycles per pixel), once; every plane is then the back propagation of
    that spectrum, at the cost of a plain one."""

    def __init__(self, propagator: BackPropagator, sigma_px: float) -> None:
        if not (math.isfinite(sigma_px) and sigma_px > 0):
            raise ValueError(f"low-pass sigma must be a positive number of pixels, got {sigma_px}")
        self.camera = propagator.camera
        self.shape = propagator.shape
        self.dtype = propagator.dtype
        self.sigma_px = float(sigma_px)
        rows, cols = self.shape
        rho2 = np.fft.fftfreq(rows)[:, None] ** 2 + np.fft.rfftfreq(cols)[None, :] ** 2
        gain = np.exp(-2.0 * math.pi**2 * self.sigma_px**2 * rho2).astype(self.dtype)
        self.spectrum = propagator.spectrum * gain


def low_pass_planes(
    propagator: BackPropagator,
    *,
    reference: BackPropagator,
    metric: str,
    z_range_mm: tuple[float, float],
    sigma_px: float = LOW_LIGHT_FOCUS_SIGMA_PX,
) -> tuple[LowPassPropagator, NoiseTrend]:
    """The low-light focus search's planes: the frame's and the noise frame's back
    propagations through the same low-pass, and the noise trend fitted to the latter."""
    return LowPassPropagator(propagator, sigma_px), NoiseTrend(
        LowPassPropagator(reference, sigma_px), metric=metric, z_range_mm=z_range_mm
    )


class PlaneScorer:
    """Base-metric values of back-propagated planes, cached per distance; with a
    ``reference`` (noise alone), each value is the frame's minus the reference's."""

    def __init__(self, propagator: BackPropagator, metric: str, reference: NoisePlanes | None = None) -> None:
        self.propagator = propagator
        self.metric = metric
        self.bases = M.base_metrics(metric)
        self.reference = reference
        self.cache: dict[float, dict[str, float]] = {}
        self.raw: dict[float, dict[str, float]] = {}

    def _plane(self, distance_mm: float) -> dict[str, float]:
        return M.evaluate(self.bases, self.propagator.refocus(distance_mm))

    def _store(self, key: float, values: dict[str, float]) -> None:
        self.raw[key] = values
        if self.reference is None:
            self.cache[key] = values
        else:
            ref = self.reference.values(key)
            self.cache[key] = {b: values[b] - ref[b] for b in values}

    def __call__(self, distance_mm: float) -> dict[str, float]:
        key = float(distance_mm)
        if key not in self.cache:
            self._store(key, self._plane(key))
        return self.cache[key]

    def curve(self, distances: npt.ArrayLike) -> dict[str, FloatArray]:
        """The planes at ``distances``; those not yet evaluated are evaluated together, half
        of them on the scan's second core where it has one (:func:`pipeline.cores.helper`)."""
        zs = [float(z) for z in np.asarray(distances, dtype=np.float64)]
        missing = [z for z in dict.fromkeys(zs) if z not in self.cache]
        for z, values in zip(missing, map_split(self._plane, missing, helper()), strict=True):
            self._store(z, values)
        return {b: np.array([self.cache[z][b] for z in zs]) for b in self.bases}

    def evaluated(self) -> tuple[FloatArray, dict[str, FloatArray]]:
        zs = np.array(sorted(self.cache))
        return zs, self.curve(zs)


def excess_over_noise(values: dict[str, float], noise_values: dict[str, float]) -> dict[str, float]:
    """``(m(frame) - m(noise)) / |m(noise)|`` per base metric; NaN where the noise's metric
    is 0 (a zero-noise frame)."""
    return {
        b: (values[b] - noise_values[b]) / abs(noise_values[b]) if noise_values[b] != 0 else float("nan")
        for b in values
    }


def noise_excess(scorer: PlaneScorer, distance_mm: float) -> dict[str, float]:
    """:func:`excess_over_noise` of the plane at ``distance_mm`` against the scorer's
    reference (which it needs)."""
    if scorer.reference is None:
        raise ValueError("noise_excess needs a scorer with a noise reference")
    scorer(distance_mm)
    return excess_over_noise(scorer.raw[float(distance_mm)], scorer.reference.values(distance_mm))


def _check_range(z_min: float, z_max: float) -> None:
    if not (math.isfinite(z_min) and math.isfinite(z_max) and 0 < z_min < z_max):
        raise ValueError(f"focus range must satisfy 0 < z_min < z_max, got {z_min}, {z_max}")


def sweep_distances(z_min: float, z_max: float, step_mm: float) -> FloatArray:
    _check_range(z_min, z_max)
    if not step_mm > 0:
        raise ValueError(f"sweep step must be positive, got {step_mm}")
    n = math.floor((z_max - z_min) / step_mm + 1e-9) + 1
    return z_min + step_mm * np.arange(n)


def sweep(
    propagator: BackPropagator,
    *,
    metric: str = "wtn",
    z_range_mm: tuple[float, float] = (100.0, 400.0),
    step_mm: float = 5.0,
    scorer: PlaneScorer | None = None,
    reference: NoisePlanes | None = None,
) -> FocusResult:
    """The exhaustive reference search on a regular grid of distances."""
    scorer = PlaneScorer(propagator, metric, reference) if scorer is None else scorer
    zs = sweep_distances(*z_range_mm, step_mm)
    scores = M.combine(metric, scorer.curve(zs))
    best = int(np.argmax(scores))
    return _searched(
        scorer, metric=metric, distance_mm=float(zs[best]), distances_mm=zs, scores=scores, strategy="sweep"
    )


def _searched(
    scorer: PlaneScorer,
    *,
    metric: str,
    distance_mm: float,
    distances_mm: FloatArray,
    scores: FloatArray,
    strategy: FocusStrategy,
    fallback: FocusFallback | None = None,
) -> FocusResult:
    """The record of a search that found ``distance_mm`` (an evaluated plane) on the
    ``scores`` of ``distances_mm``: the focused plane's own metrics and, with a noise
    reference, its excess over noise alone."""
    return FocusResult(
        signal_excess=None if scorer.reference is None else noise_excess(scorer, distance_mm),
        peak_metrics=scorer.raw[float(distance_mm)],
        distance_mm=distance_mm,
        distances_mm=distances_mm,
        scores=scores,
        planes_evaluated=len(scorer.cache),
        strategy=strategy,
        metric=metric,
        fallback=fallback,
        noise_corrected=scorer.reference is not None,
    )


def _local_maxima(values: FloatArray) -> list[int]:
    n = len(values)
    return [
        i
        for i in range(n)
        if (i == 0 or values[i] >= values[i - 1]) and (i == n - 1 or values[i] >= values[i + 1])
    ]


def fast_search(
    propagator: BackPropagator,
    *,
    metric: str = "wtn",
    z_range_mm: tuple[float, float] = (100.0, 400.0),
    coarse_planes: int = 7,
    max_refine_planes: int = 9,
    tolerance: float = 1e-3,
    ambiguity: float = 0.9,
    fallback_step_mm: float = 5.0,
    hint_mm: float | None = None,
    reference: NoisePlanes | None = None,
    hint_span: float = 0.05,
    hint_planes: int = 3,
) -> FocusResult:
    """Coarse grid in ``s = (1 + d/z)^2``, then bounded Brent; falls back to the sweep.

    ``tolerance`` is the relative distance precision Brent aims for. With ``hint_mm`` (the
    distance found in an earlier frame of a live stream) the coarse grid first spans only
    ``hint_span`` either side of the hint with ``hint_planes`` planes (a code moving in depth
    at walking pace moves about 1 % a frame at 30 fps); a peak that Brent leaves at that
    window's bound widens the search to the whole range.
    """
    z_min, z_max = z_range_mm
    _check_range(z_min, z_max)
    d = propagator.camera.mask_distance_mm
    scorer = PlaneScorer(propagator, metric, reference)
    if hint_mm is not None and z_min < hint_mm < z_max:
        near = (max(z_min, hint_mm / (1.0 + hint_span)), min(z_max, hint_mm * (1.0 + hint_span)))
        result = _fast_in(
            scorer,
            metric=metric,
            z_range_mm=near,
            coarse_planes=hint_planes,
            max_refine_planes=max_refine_planes,
            tolerance=tolerance,
            ambiguity=ambiguity,
            d=d,
        )
        if result.fallback is None:
            return dataclasses.replace(result, strategy="fast-hint")
    result = _fast_in(
        scorer,
        metric=metric,
        z_range_mm=z_range_mm,
        coarse_planes=coarse_planes,
        max_refine_planes=max_refine_planes,
        tolerance=tolerance,
        ambiguity=ambiguity,
        d=d,
    )
    if result.fallback is None:
        return result
    reason = result.fallback
    full = sweep(propagator, metric=metric, z_range_mm=z_range_mm, step_mm=fallback_step_mm, scorer=scorer)
    return dataclasses.replace(full, strategy="fast->sweep", fallback=reason)


def _fast_in(
    scorer: PlaneScorer,
    *,
    metric: str,
    z_range_mm: tuple[float, float],
    coarse_planes: int,
    max_refine_planes: int,
    tolerance: float,
    ambiguity: float,
    d: float,
) -> FocusResult:
    z_min, z_max = z_range_mm
    s_grid = np.linspace(s_of_z(d, z_max), s_of_z(d, z_min), max(coarse_planes, 3))
    z_grid = np.array([z_of_s(d, s) for s in s_grid])
    base = scorer.curve(z_grid)
    bounds = {b: (float(np.min(v)), float(np.max(v))) for b, v in base.items()}
    coarse = M.combine(metric, base, bounds)
    best = int(np.argmax(coarse))

    def finish(z: float, fallback: FocusFallback | None) -> FocusResult:
        scorer(z)  # an evaluated plane: cached
        zs, curves = scorer.evaluated()
        return _searched(
            scorer,
            metric=metric,
            distance_mm=z,
            distances_mm=zs,
            scores=M.combine(metric, curves, bounds),
            strategy="fast",
            fallback=fallback,
        )

    span = float(np.max(coarse) - np.min(coarse))
    if not span > 0:
        return finish(float(z_grid[best]), "flat")
    floor = float(np.min(coarse))
    rivals = [i for i in _local_maxima(coarse) if abs(i - best) > 1]
    if any(coarse[i] - floor >= ambiguity * (coarse[best] - floor) for i in rivals):
        return finish(float(z_grid[best]), "ambiguous")

    def objective(s: float) -> float:
        z = z_of_s(d, s)
        values = scorer(z)
        return -float(M.combine(metric, {b: [values[b]] for b in values}, bounds)[0])

    # A coarse peak at the grid's edge is refined towards its one neighbour; only a refined
    # peak that still sits on the range bound sends the search to the sweep.
    s_lo = float(s_grid[max(best - 1, 0)])
    s_hi = float(s_grid[min(best + 1, len(s_grid) - 1)])
    s_best = float(s_grid[best])
    xatol = s_tolerance(s_best, tolerance)
    opt = scipy.optimize.minimize_scalar(
        objective,
        bounds=(s_lo, s_hi),
        method="bounded",
        options={"xatol": xatol, "maxiter": max_refine_planes},
    )
    s_found = float(opt.x)
    # Brent's returned point was evaluated; keep the best of it and the coarse peak.
    z_found = z_of_s(d, s_found)
    if objective(s_found) > -coarse[best]:
        s_found, z_found = s_best, float(z_grid[best])
    at_bound = min(s_found - s_grid[0], s_grid[-1] - s_found) <= 2.0 * xatol
    return finish(z_found, "edge" if at_bound else None)


def autofocus(
    propagator: BackPropagator,
    *,
    strategy: Literal["fast", "sweep"] = "fast",
    metric: str = "wtn",
    z_range_mm: tuple[float, float] = (100.0, 400.0),
    step_mm: float = 5.0,
    hint_mm: float | None = None,
    reference: NoisePlanes | None = None,
) -> FocusResult:
    """Dispatch to :func:`sweep` or :func:`fast_search`."""
    if strategy == "sweep":
        return sweep(propagator, metric=metric, z_range_mm=z_range_mm, step_mm=step_mm, reference=reference)
    if strategy == "fast":
        return fast_search(
            propagator,
            metric=metric,
            z_range_mm=z_range_mm,
            fallback_step_mm=step_mm,
            hint_mm=hint_mm,
            reference=reference,
        )
    raise ValueError(f"unknown focus strategy {strategy!r}; known: sweep, fast")
