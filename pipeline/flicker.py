"""Rolling-shutter flicker: each row's gain estimated from the frame and divided out.

A lamp on the mains flickers at twice the mains frequency. A rolling shutter exposes row
``y`` from ``t_y = t_0 + y * line_time`` for the exposure ``T``, so each row collects its own
share of the light: the frame is ``g(y) * S(y, x)`` with

    g(y) = 1 + sum_k A_k sin(k w y + phi_k),     w = 2 pi / P,     P = 1 / (2 f_mains line_time)

(the exposure scales harmonic ``k`` by ``sinc(k 2 f_mains T)`` and delays it, which keeps the
form; an exposure of whole flicker periods makes every ``A_k`` zero). The whole frame is
modulated, fringes and ambient light alike, and a lensless frame's fringes are a small part
of its light, so a few per cent of banding is larger than the signal.

Only the frame's row means ``m(y)`` carry ``g``: the flicker is constant along a row. The
scene's own row means are a smooth trend (vignetting, ambient light) plus a small residue of
the shadow (the chirp a centred zone plate leaves in them, the code's projection); the
estimate models

    m(y) / mean(m) = s(y) g(y),     s(y) = a Legendre polynomial of degree :data:`TREND_DEGREE`

and fits ``g`` by linear least squares at a given period, the period by the best fit: the
variance a sinusoid explains is evaluated on a frequency grid and its best peak refined by a
bounded scalar search; a half or a third of that frequency is taken where its harmonics
explain clearly more (a harmonic stronger than its fundamental). The fit is
linear in the trend; the product ``s g`` is fitted as ``s + s_i h`` with ``s_i`` the previous
pass's trend, whose fixed point is the product itself.

Flicker is told from the scene by what is not in the columns: the shadow of a zone plate is
radially symmetric, so the column means ``n(x)`` carry the same kind of residue as the rows,
and no flicker at all. The same search over the columns gives the amplitude the scene alone
reaches (the "null"); the rows' fit is taken as flicker only when it is at least
:data:`NULL_RATIO` times that and at least ``min_depth``. A frame without flicker is returned
unchanged (the same array), so everything downstream of it is the same bits.

A known period (the mains frequency and the camera's line time) replaces the search by a
refinement within :data:`KNOWN_PERIOD_TOLERANCE` of it; a known line time alone compares the
50 Hz and 60 Hz periods and says which mains it found.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.optimize

from .record import Flicker, dump

FloatArray = npt.NDArray[np.floating[Any]]

#: Degree of the Legendre polynomial that models the scene's own trend along the rows.
TREND_DEGREE = 3
#: Degree of the trend the period is searched against (see :class:`_Profiles`).
SEARCH_TREND_DEGREE = 1
#: Harmonics of the flicker fitted (the fundamental included).
HARMONICS = 3
#: How many times the columns' best fit the rows' must reach to be flicker.
NULL_RATIO = 3.0
#: Relative tolerance of a period computed from the mains frequency and the line time.
KNOWN_PERIOD_TOLERANCE = 0.03
#: Lowest gain a row is divided by: a row that saw almost no light cannot be restored.
MIN_ROW_GAIN = 0.05
#: Grid points of the period search per frequency resolution (one cycle over the frame).
GRID_OVERSAMPLING = 8
#: Passes of the product fit (each reweights the harmonics by the last pass's trend).
PRODUCT_PASSES = 4
#: Longest period searched by default, as a share of the frame's height.
MAX_PERIOD_SHARE = 0.8
#: Terms of the radial envelope divided out of both profiles first (r^0, r^2, ... ).
ENVELOPE_TERMS = 4
#: How many times the noise's share the envelope must explain of the columns to be used.
ENVELOPE_SIGNIFICANCE = 25.0
#: Fewest rows a frame needs for an estimate.
MIN_ROWS = 32
#: Share of the explained variance by which a sub-harmonic's fit must beat the candidate's to
#: be taken as the fundamental (a pure sinusoid is fitted as well at half its frequency).
SUBHARMONIC_GAIN = 0.02


@dataclasses.dataclass(frozen=True)
class FlickerOptions:
    """What the estimate knows and how strict it is.

    ``mains_hz`` 50, 60 or ``None`` (unknown); ``line_time_us`` the sensor's time from one
    row's exposure to the next's (``None``: unknown). With both the period is known, with the
    line time alone it is one of two. ``min_period_rows`` and ``max_period_rows`` bound the
    search in sensor rows (``None``: :data:`MAX_PERIOD_SHARE` of the frame's height; a longer
    period shows less than a cycle and a quarter, which a smooth trend explains as well).
    ``min_depth`` is the smallest amplitude taken as flicker.
    """

    enabled: bool = True
    mains_hz: float | None = None
    line_time_us: float | None = None
    min_period_rows: float = 16.0
    max_period_rows: float | None = None
    min_depth: float = 0.003

    def __post_init__(self) -> None:
        if self.mains_hz is not None and self.mains_hz not in (50.0, 60.0):
            raise ValueError(f"mains_hz must be 50, 60 or None (auto), got {self.mains_hz!r}")
        if self.line_time_us is not None and not (math.isfinite(self.line_time_us) and self.line_time_us > 0):
            raise ValueError(f"line_time_us must be positive, got {self.line_time_us!r}")
        if not (math.isfinite(self.min_period_rows) and self.min_period_rows >= 4):
            raise ValueError(f"min_period_rows must be >= 4, got {self.min_period_rows!r}")
        if self.max_period_rows is not None and not self.max_period_rows > self.min_period_rows:
            raise ValueError("max_period_rows must exceed min_period_rows")
        if not (math.isfinite(self.min_depth) and 0 < self.min_depth < 1):
            raise ValueError(f"min_depth must be in (0, 1), got {self.min_depth!r}")

    def known_periods_rows(self) -> tuple[float, ...]:
        """The flicker periods in sensor rows that the mains and line time allow (empty:
        the line time is unknown)."""
        if self.line_time_us is None:
            return ()
        mains = (self.mains_hz,) if self.mains_hz is not None else (50.0, 60.0)
        return tuple(1e6 / (2.0 * f * self.line_time_us) for f in mains)


@dataclasses.dataclass(frozen=True)
class FlickerEstimate:
    """The row gain that was divided out of a frame.

    ``depth`` is the fundamental's amplitude (0.1: rows from 0.9 to 1.1 of the mean),
    ``period_rows`` its period and ``phase_rad`` its phase at sensor row 0 (``A sin(2 pi y /
    P + phase)``), both in sensor rows; ``harmonics`` the amplitudes of harmonics 2, 3, ...
    relative to the fundamental; ``peak_to_peak`` the divided gain's range; ``mains_hz`` the
    mains frequency the period matches where the line time is known (else ``None``);
    ``null_depth`` the amplitude the scene alone reaches (the columns' fit)."""

    depth: float
    period_rows: float
    phase_rad: float
    harmonics: tuple[float, ...]
    peak_to_peak: float
    mains_hz: float | None
    null_depth: float

    def record(self) -> Flicker:
        """The record's ``quality.flicker`` (pipeline.record.Flicker)."""
        return Flicker(
            depth=round(self.depth, 6),
            period_rows=round(self.period_rows, 3),
            phase_rad=round(self.phase_rad, 6),
            harmonics=[round(h, 6) for h in self.harmonics],
            peak_to_peak=round(self.peak_to_peak, 6),
            mains_hz=self.mains_hz,
            null_depth=round(self.null_depth, 6),
        )

    def to_dict(self) -> dict[str, Any]:
        return dump(self.record())


@dataclasses.dataclass(frozen=True)
class _Fit:
    frequency: float  # cycles per (binned) row
    explained: float  # sum of squares the harmonics explain beyond the trend
    residual: float  # sum of squares left
    coefficients: FloatArray  # [a_1, b_1, a_2, b_2, ...]: a_k cos + b_k sin
    trend: FloatArray  # the polynomial part of the fit

    @property
    def amplitudes(self) -> FloatArray:
        c = self.coefficients.reshape(-1, 2)
        return np.hypot(c[:, 0], c[:, 1])


class _Profile:
    """One normalised profile (row or column means) and the fits of the harmonic model to it."""

    def __init__(self, values: FloatArray, degree: int = TREND_DEGREE) -> None:
        n = values.size
        self.values = values
        self.positions = np.arange(n, dtype=np.float64)
        u = (self.positions - (n - 1) / 2.0) / max(1.0, n / 2.0)
        self.legendre = np.polynomial.legendre.legvander(u, degree)
        q, _ = np.linalg.qr(self.legendre)
        self._q = q
        self.detrended = values - q @ (q.T @ values)

    def harmonic_basis(self, frequency: float, harmonics: int = HARMONICS) -> FloatArray:
        count = sum(1 for k in range(1, harmonics + 1) if k * frequency < 0.5)  # below Nyquist
        basis = np.empty((self.positions.size, 2 * count))
        fundamental = np.exp(2j * np.pi * frequency * self.positions)
        power = fundamental
        for k in range(count):  # harmonic k + 1 as a power of the fundamental's phasor
            if k:
                power = power * fundamental
            basis[:, 2 * k] = power.real
            basis[:, 2 * k + 1] = power.imag
        return basis

    def explained(self, frequency: float, harmonics: int = HARMONICS) -> float:
        """The sum of squares the first ``harmonics`` harmonics at ``frequency`` explain
        beyond the trend: the search's objective, by normal equations on the basis with the
        trend projected out."""
        harmonic = self.harmonic_basis(frequency, harmonics)
        harmonic -= self._q @ (self._q.T @ harmonic)
        rhs = harmonic.T @ self.detrended
        try:
            coef = np.linalg.solve(harmonic.T @ harmonic, rhs)
        except np.linalg.LinAlgError:
            return 0.0
        return float(rhs @ coef)

    def fit(self, frequency: float, weight: FloatArray | None = None) -> _Fit:
        """Least squares of ``trend + weight * harmonics`` at ``frequency``."""
        harmonic = self.harmonic_basis(frequency)
        if weight is not None:
            harmonic = harmonic * weight[:, None]
        design = np.hstack([self.legendre, harmonic])
        coef, *_ = np.linalg.lstsq(design, self.values, rcond=None)
        fitted_trend = self.legendre @ coef[: self.legendre.shape[1]]
        residual = float(np.sum((self.values - design @ coef) ** 2))
        explained = float(np.sum(self.detrended**2)) - residual
        coefficients = np.zeros(2 * HARMONICS)
        coefficients[: harmonic.shape[1]] = coef[self.legendre.shape[1] :]
        return _Fit(frequency, explained, residual, coefficients, fitted_trend)

    def explained_on_grid(self, bins: npt.NDArray[np.intp], nfft: int, harmonics: int = 1) -> FloatArray:
        """:meth:`explained` at the frequencies ``bins / nfft`` at once, with every sum the
        normal equations need read off four FFTs: the data's (right-hand side), the trend
        basis's (its projection) and a constant's (the Gram matrix of the harmonics, through
        ``cos a cos b = (cos(a - b) + cos(a + b)) / 2`` and its kin). Harmonics above the
        Nyquist frequency alias, which a coarse search may ignore."""
        n = self.values.size
        ffts = np.fft.fft(np.column_stack([self.detrended, self._q, np.ones(n)]), nfft, axis=0)
        data, trend, ones = ffts[:, 0], ffts[:, 1:-1], ffts[:, -1]
        k = np.arange(1, harmonics + 1)

        def at(spectrum: npt.NDArray[Any], multiple: npt.NDArray[np.intp]) -> npt.NDArray[Any]:
            return spectrum[np.outer(bins, multiple) % nfft]

        h = 2 * harmonics
        # sums of v(y) cos(k w y) and v(y) sin(k w y): Re X and -Im X at bin k j
        rhs = np.empty((bins.size, h))
        d = at(data, k)
        rhs[:, 0::2], rhs[:, 1::2] = d.real, -d.imag
        qb = np.empty((bins.size, self._q.shape[1], h))
        t = trend[np.outer(bins, k) % nfft]  # (bins, harmonics, trend columns)
        qb[:, :, 0::2], qb[:, :, 1::2] = t.real.transpose(0, 2, 1), -t.imag.transpose(0, 2, 1)
        diff = (k[:, None] - k[None, :]).ravel()
        summ = (k[:, None] + k[None, :]).ravel()
        o_diff = at(ones, diff).reshape(bins.size, harmonics, harmonics)
        o_sum = at(ones, summ).reshape(bins.size, harmonics, harmonics)
        gram = np.empty((bins.size, h, h))
        gram[:, 0::2, 0::2] = 0.5 * (o_diff.real + o_sum.real)  # cos_k cos_l
        gram[:, 1::2, 1::2] = 0.5 * (o_diff.real - o_sum.real)  # sin_k sin_l
        # cos_k sin_l = (sin((l + k) t) + sin((l - k) t)) / 2, and sum sin(m t) = -Im X(m)
        cs = 0.5 * (-o_sum.imag + o_diff.imag)
        gram[:, 0::2, 1::2] = cs
        gram[:, 1::2, 0::2] = cs.transpose(0, 2, 1)
        gram -= qb.transpose(0, 2, 1) @ qb
        gram += np.eye(h) * (1e-9 * np.trace(gram, axis1=1, axis2=2)[:, None, None] + 1e-300)
        coef = np.linalg.solve(gram, rhs[:, :, None])[:, :, 0]
        return np.einsum("nk,nk->n", rhs, coef)

    def refine(self, frequency: float, *, lo: float, hi: float, harmonics: int = HARMONICS) -> _Fit:
        """The best fit in ``[lo, hi]`` about ``frequency`` (bounded Brent on :meth:`explained`
        with ``harmonics`` harmonics; the fit returned has all :data:`HARMONICS`)."""
        if not hi > lo:
            return self.fit(frequency)
        res = scipy.optimize.minimize_scalar(
            lambda f: -self.explained(f, harmonics),
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-3 / self.values.size},
        )
        best = float(res.x) if -float(res.fun) >= self.explained(frequency, harmonics) else frequency
        return self.fit(best)


class _Profiles:
    """One profile's fits against trends of several degrees. The period is searched against
    a straight line (:data:`SEARCH_TREND_DEGREE`): a cubic trend and a long period's harmonics
    can mimic a shorter period over a frame that shows little more than a cycle, a line
    cannot. The amplitudes are fitted at that period against the full trend
    (:data:`TREND_DEGREE`)."""

    def __init__(self, values: FloatArray) -> None:
        self.values = values
        self._by_degree: dict[int, _Profile] = {}

    def at(self, degree: int) -> _Profile:
        if degree not in self._by_degree:
            self._by_degree[degree] = _Profile(self.values, degree)
        return self._by_degree[degree]

    def search(self, f_lo: float, f_hi: float, *, subharmonics: bool = True) -> _Fit | None:
        """The best fit over ``[f_lo, f_hi]``. The period is that of the sinusoid alone that
        explains most beyond a straight line (:data:`SEARCH_TREND_DEGREE`), on a grid of
        1 / :data:`GRID_OVERSAMPLING` of the frequency resolution, its peak interpolated by a
        parabola, then refined with the harmonics within half a resolution (they pull a long
        period's sinusoid-alone peak; bounded Brent). With ``subharmonics`` a half or a third
        of that frequency is taken where its harmonics explain clearly more (by
        :data:`SUBHARMONIC_GAIN`, and beyond the noise that four more parameters explain): a
        harmonic stronger than its fundamental. Without, the sinusoid's peak alone (the
        columns' null needs no more)."""
        n = self.values.size
        nfft = 1 << math.ceil(math.log2(GRID_OVERSAMPLING * n))
        bins = np.arange(math.ceil(f_lo * nfft), math.floor(f_hi * nfft) + 1)
        if bins.size < 3:
            return None
        profile = self.at(SEARCH_TREND_DEGREE)
        explained = profile.explained_on_grid(bins, nfft, harmonics=1)
        f = _parabolic_peak(bins / nfft, explained)
        if not subharmonics:
            return profile.fit(f)
        lobe = 0.5 / n
        fit = profile.refine(f, lo=max(f_lo, f - lobe), hi=min(f_hi, f + lobe))
        f = fit.frequency
        best = fit
        for divisor in (2, 3):
            sub_f = f / divisor
            near = bins[np.abs(bins / nfft - sub_f) <= lobe]
            if sub_f < f_lo or near.size == 0:
                continue
            # on the grid first (cheap); refined only where it wins
            sub_explained = profile.explained_on_grid(near, nfft, harmonics=HARMONICS)
            top = int(np.argmax(sub_explained))
            residual = float(np.sum(profile.detrended**2)) - float(sub_explained[top])
            # four more parameters explain about four residual variances of noise alone
            floor = max(SUBHARMONIC_GAIN * fit.explained, 20.0 * residual / n)
            if float(sub_explained[top]) - fit.explained > floor and (
                best is fit or float(sub_explained[top]) > best.explained
            ):
                g = float(near[top] / nfft)
                best = profile.refine(g, lo=max(f_lo, g - 1.0 / nfft), hi=g + 1.0 / nfft)
        return best


def _parabolic_peak(x: FloatArray, y: FloatArray) -> float:
    """The abscissa of the parabola through the highest sample and its neighbours."""
    i = int(np.argmax(y))
    if i == 0 or i == y.size - 1:
        return float(x[i])
    y0, y1, y2 = float(y[i - 1]), float(y[i]), float(y[i + 1])
    curvature = y0 - 2.0 * y1 + y2
    if not curvature < 0:
        return float(x[i])
    return float(x[i] + 0.5 * (y0 - y2) / curvature * (x[i + 1] - x[i]))


def radial_envelope(col_means: FloatArray, rows: int) -> tuple[FloatArray, FloatArray]:
    """The scene's smooth envelope in the row means and in the column means, from the
    columns alone (which no lamp bands): a radial ``E(r) = sum_k c_k r^(2k)`` about the
    frame's centre (vignetting, the mask's aperture), fitted to the column means as
    ``mean_y E(sqrt(x^2 + y^2))`` and predicted for the rows as ``mean_x E(...)``, both linear
    in ``c`` through the moments of ``x`` and ``y``. A smooth envelope explained by a long
    period in both profiles would raise the columns' null above a lamp's bands; divided out
    first, it leaves the bands. Ones where the fit is not positive or not significant (no
    envelope to trust)."""
    cols = col_means.size
    scale = 2.0 / max(rows, cols)
    x = (np.arange(cols) - (cols - 1) / 2.0) * scale
    y = (np.arange(rows) - (rows - 1) / 2.0) * scale
    k = ENVELOPE_TERMS

    def basis(t: FloatArray, other: FloatArray) -> FloatArray:
        # mean over ``other`` of (t^2 + o^2)^j = sum_i C(j, i) t^(2(j - i)) mean(o^(2i))
        moments = [float(np.mean(other ** (2 * i))) for i in range(k)]
        out = np.empty((t.size, k))
        for j in range(k):
            out[:, j] = sum(math.comb(j, i) * t ** (2 * (j - i)) * moments[i] for i in range(j + 1))
        return out

    col_basis, row_basis = basis(x, y), basis(y, x)
    coef, *_ = np.linalg.lstsq(col_basis, col_means, rcond=None)
    cols_env, rows_env = col_basis @ coef, row_basis @ coef
    flat = (np.ones(rows), np.ones(cols))
    if not (np.all(np.isfinite(coef)) and cols_env.min() > 0.05 and rows_env.min() > 0.05):
        return flat
    # an envelope fitted to noise alone would carry its error into the rows: it must explain
    # clearly more of the columns than its k - 1 shape terms explain of noise
    residual = float(np.sum((col_means - cols_env) ** 2))
    explained = float(np.sum((col_means - np.mean(col_means)) ** 2)) - residual
    if explained <= ENVELOPE_SIGNIFICANCE * (k - 1) * residual / max(1, cols - k):
        return flat
    return rows_env / rows_env.mean(), cols_env / cols_env.mean()


def _normalised(values: FloatArray) -> FloatArray | None:
    mean = float(np.mean(values))
    if not (math.isfinite(mean) and mean > 0):
        return None
    return values / mean


def estimate_flicker(
    frame: FloatArray, *, binning: int = 1, options: FlickerOptions | None = None
) -> tuple[FloatArray, FlickerEstimate] | None:
    """The row gain of ``frame`` (binned ``binning`` x from the sensor: periods and phases
    are reported in sensor rows) and its estimate, or ``None`` where the frame shows no
    flicker above the scene's own (or is too small, dark or flat to tell)."""
    options = options or FlickerOptions()
    rows, cols = frame.shape
    if not options.enabled or rows < MIN_ROWS or cols < 2:
        return None
    row_means = _normalised(np.mean(frame, axis=1, dtype=np.float64))
    col_means = _normalised(np.mean(frame, axis=0, dtype=np.float64))
    if row_means is None or col_means is None:
        return None
    b = float(binning)
    p_lo = max(4.0, options.min_period_rows / b)
    p_hi = (options.max_period_rows / b) if options.max_period_rows else MAX_PERIOD_SHARE * rows
    if not p_hi > p_lo:
        return None
    f_lo, f_hi = 1.0 / p_hi, 1.0 / p_lo

    rows_envelope, cols_envelope = radial_envelope(col_means, rows)
    rows_profiles = _Profiles(row_means / rows_envelope)
    cols_profiles = _Profiles(col_means / cols_envelope)
    # a cheap bound first: a frame whose periodogram is far below the smallest depth stops here
    detrended = rows_profiles.at(TREND_DEGREE).detrended
    amplitude_bound = 2.0 * float(np.max(np.abs(np.fft.rfft(detrended)))) / rows
    if amplitude_bound < 0.5 * options.min_depth:
        return None

    known = [p / b for p in options.known_periods_rows()]
    mains: float | None = None
    fit: _Fit | None
    if known:
        fits = [
            rows_profiles.at(SEARCH_TREND_DEGREE).refine(
                1.0 / p, lo=(1 - KNOWN_PERIOD_TOLERANCE) / p, hi=(1 + KNOWN_PERIOD_TOLERANCE) / p
            )
            for p in known
        ]
        i = int(np.argmax([f.explained for f in fits]))
        fit = fits[i]
        mains = options.mains_hz if options.mains_hz is not None else (50.0, 60.0)[i]
    else:
        fit = rows_profiles.search(f_lo, f_hi)
    if fit is None or float(fit.amplitudes[0]) < options.min_depth:
        return None
    # the scene alone: the columns' strongest periodicity in the same range
    null = cols_profiles.search(f_lo, min(f_hi, 0.5), subharmonics=False)
    null_depth = 0.0 if null is None else float(null.amplitudes[0])
    if float(fit.amplitudes[0]) < NULL_RATIO * null_depth:
        return None
    profile = rows_profiles.at(TREND_DEGREE)

    # the product trend x gain: the harmonics weighted by the previous pass's trend, whose
    # fixed point is the exact product (a deep, long flicker biases the first, additive pass)
    final = profile.fit(fit.frequency)
    for _ in range(PRODUCT_PASSES):
        final = profile.fit(fit.frequency, weight=final.trend)
    harmonic = profile.harmonic_basis(fit.frequency)
    gain = 1.0 + harmonic @ final.coefficients[: harmonic.shape[1]]
    gain = np.maximum(gain, MIN_ROW_GAIN)

    amps = final.amplitudes
    a1, b1 = final.coefficients[0], final.coefficients[1]
    period_binned = 1.0 / fit.frequency
    # binned row j is the mean of sensor rows j b .. j b + b - 1, centred at j b + (b - 1) / 2
    attenuation = float(np.sinc(1.0 / period_binned)) if b > 1 else 1.0
    phase_binned = math.atan2(a1, b1)  # A sin(w j + phi) = A cos(phi) sin + A sin(phi) cos
    phase_sensor = phase_binned - 2.0 * math.pi * ((b - 1.0) / 2.0) / (period_binned * b)
    estimate = FlickerEstimate(
        depth=float(amps[0]) / attenuation,
        period_rows=period_binned * b,
        phase_rad=math.remainder(phase_sensor, 2.0 * math.pi),
        harmonics=tuple(float(a / amps[0]) for a in amps[1:]) if amps[0] > 0 else (),
        peak_to_peak=float(np.max(gain) - np.min(gain)),
        mains_hz=mains,
        null_depth=null_depth,
    )
    return gain, estimate


def remove_flicker(
    frame: FloatArray, *, binning: int = 1, options: FlickerOptions | None = None
) -> tuple[FloatArray, FlickerEstimate | None]:
    """``frame`` with its row gain divided out, and what was removed; a frame without
    flicker is returned as it is (the same array) with ``None``."""
    found = estimate_flicker(frame, binning=binning, options=options)
    if found is None:
        return frame, None
    gain, estimate = found
    return (frame / gain[:, None]).astype(frame.dtype, copy=False), estimate
