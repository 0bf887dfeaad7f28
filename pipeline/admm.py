"""Twin-image removal: ADMM with an anisotropic total-variation prior.

Problem (the paper's model, fidelity on differences so that the frame's pedestal and DC do
not matter)::

    minimise_x  1/2 ||D (A x - b)||_2^2 + tau ||D x||_1

with ``A`` the FZA convolution at the focused distance and ``D`` periodic forward differences.
Splitting ``q = D A x`` (fidelity) and ``w = D x`` (prior) with penalties ``eta`` and ``mu``,
multipliers ``y_q``, ``y_w`` and dual step ``beta`` in (0, (1 + sqrt 5)/2) gives closed-form
subproblems:

    x:  (eta A^T D^T D A + mu D^T D) x = A^T D^T (eta q + y_q) + D^T (mu w + y_w)
        diagonal in Fourier: denominator |D|^2 (eta G^2 + mu), zero only at DC, where x is
        unobservable (differences remove it) and is set to 0;
    q:  (D b + eta D A x - y_q) / (1 + eta);
    w:  soft-threshold(D x - y_w / mu, tau / mu);
    y:  y_q += beta eta (q - D A x),   y_w += beta mu (w - D x).

Everything but the soft threshold is linear and shift-invariant, so ``q`` and ``y_q`` live in
the Fourier domain and never need a transform; there they collapse to one array each (see
``_solve``). One iteration costs one forward and one inverse real FFT plus elementwise work.

Error bound: per frequency, the fidelity part of the x-step maps the measurement to the
image with gain ``eta G / (eta G^2 + mu) <= sqrt(eta / mu) / 2``, so the rings where the
transfer function ``G`` vanishes lose information (the prior fills them in) but never
amplify noise; the x-step's denominator is at least ``mu |D|^2 > 0`` off DC.

Scale: :func:`normalise_measurement` divides the frame by the RMS of its band-passed part
(DC and the lowest frequencies removed), and the transfer function is divided by its peak
fringe gain, so one ``tau`` serves any exposure, bit depth and frame size.

Each iteration records the objective and the primal and dual residuals; the solver stops
when both residuals fall below ``tol`` (relative) or when any value stops being finite, in
which case the last finite iterate is returned with status ``"non_finite"``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
from collections import OrderedDict
from collections.abc import Hashable
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from . import kernels
from .cores import helper, map_split
from .operators import (
    difference_symbols,
    forward_difference,
    half_spectrum_weights,
    irfft2,
    laplacian_symbol,
    rfft2,
)
from .optics import CameraModel, fringe_transfer_function

FloatArray = npt.NDArray[np.floating[Any]]
ComplexArray = npt.NDArray[np.complexfloating[Any, Any]]

GOLDEN_STEP = (1.0 + math.sqrt(5.0)) / 2.0

#: Why the solver stopped: both residuals below ``tol``, the iteration cap, or a value that
#: stopped being finite (the last finite iterate is returned).
ADMMStatus = Literal["converged", "max_iterations", "non_finite"]


@dataclasses.dataclass(frozen=True)
class ADMMParams:
    """Regularisation ``tau``, penalties ``mu`` (prior split) and ``eta`` (fidelity split),
    dual step ``beta``, iteration cap and relative residual tolerance."""

    tau: float = 0.3
    mu: float = 1.0
    eta: float = 1.0
    beta: float = 1.0
    iterations: int = 20
    tol: float = 1e-4

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tau) and self.tau >= 0):
            raise ValueError(f"ADMM tau must be >= 0, got {self.tau}")
        for name in ("mu", "eta"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ADMM {name} must be positive, got {v}")
        if not (0 < self.beta < GOLDEN_STEP):
            raise ValueError(f"ADMM beta must lie in (0, {GOLDEN_STEP:.3f}), got {self.beta}")
        if self.iterations < 0:
            raise ValueError(f"ADMM iterations must be >= 0, got {self.iterations}")


@dataclasses.dataclass(frozen=True)
class IterationStats:
    objective: float
    primal_residual: float
    dual_residual: float


@dataclasses.dataclass(frozen=True, eq=False)
class ADMMState:
    """Where a solve stopped, besides its iterate ``x`` (:attr:`ADMMResult.x`): what a later
    run needs to go on from there (:func:`solve_tv_admm`).

    In the scaled form the solver runs (``u_q = y_q / eta``, ``u_w = y_w / mu``), with the
    Fourier-side quantities kept on the half spectrum weighted by ``sqrt(w |D|^2)`` (see
    ``_solve``):

    ``u_q_weighted``
        ``U``, the fidelity split's scaled multiplier ``u_q = D U`` (complex, the half
        spectrum's shape).
    ``u_w``
        The prior split's scaled multiplier, one plane per difference direction
        (``(2, rows, cols)``, real).
    ``q_weighted``
        ``Q``, the fidelity split ``q = D A x`` as the last q-step left it (``q = D Q``;
        complex, the half spectrum's shape).
    ``w``
        The prior split ``w = D x`` after the last soft threshold (``(2, rows, cols)``, real).

    The multipliers alone warm-start a frame of the same scene; resuming the same problem
    bit for bit needs the splits too. ``q_weighted`` and ``w`` are ``None`` in a state that
    carries the multipliers only (:meth:`multipliers`). The solver copies what it starts
    from and never writes these arrays.
    """

    u_q_weighted: ComplexArray
    u_w: FloatArray
    q_weighted: ComplexArray | None = None
    w: FloatArray | None = None

    @property
    def resumable(self) -> bool:
        """Whether the state holds the splits too, which resuming a solve needs."""
        return self.q_weighted is not None and self.w is not None

    def multipliers(self) -> ADMMState:
        """The state without its splits: what a warm start for another frame uses."""
        return dataclasses.replace(self, q_weighted=None, w=None)


@dataclasses.dataclass
class ADMMResult:
    """The reconstruction ``x`` (zero mean, in units of the normalised measurement),
    per-iteration statistics, why the solver stopped, and the solver's state for warm starts
    and resumes (:class:`ADMMState`)."""

    x: FloatArray
    history: list[IterationStats]
    status: ADMMStatus
    iterations: int
    state: ADMMState = dataclasses.field(repr=False)


@dataclasses.dataclass(frozen=True)
class TVDeconvolution:
    """The problem ``1/2 ||D (A x - b)||^2 + tau ||D x||_1`` on the half spectrum.

    ``spectrum`` is ``rfft2(b)``; ``transfer`` the real half-spectrum ``G`` of ``A``.
    ``kernels``: the solver's Fourier-side kernels of ``transfer``, where the caller has them
    (:func:`cached_operators`); the solver builds them when they are missing or were built
    for other penalties.
    """

    spectrum: ComplexArray
    transfer: FloatArray
    shape: tuple[int, int]
    tau: float
    kernels: FourierKernels | None = None

    def objective(self, x: FloatArray) -> float:
        dy, dx = difference_symbols(self.shape, self.spectrum.dtype)
        resid = self.transfer * rfft2(x) - self.spectrum
        weights = half_spectrum_weights(self.shape, self.transfer.dtype)
        fidelity = float(np.sum(weights * (np.abs(dy * resid) ** 2 + np.abs(dx * resid) ** 2)))
        return 0.5 * fidelity + self.tau * float(np.sum(np.abs(forward_difference(x))))


def fringe_rms(spectrum: ComplexArray, shape: tuple[int, int], low_cut: int = 2) -> float:
    """RMS of the band-passed measurement: frequencies within ``low_cut`` bins of DC (the
    pedestal, vignetting, ambient gradients) excluded, by Parseval on the half spectrum."""
    rows, cols = shape
    power = np.abs(spectrum.astype(np.complex128)) ** 2
    return math.sqrt(float(np.vdot(_band_weights(rows, cols, low_cut), power)) / (rows * cols))


@functools.lru_cache(maxsize=8)
def _band_weights(rows: int, cols: int, low_cut: int) -> FloatArray:
    """Parseval weights of the half spectrum, zero within ``low_cut`` bins of DC (cached:
    every scan asks for the same grid)."""
    weights = np.broadcast_to(half_spectrum_weights((rows, cols), np.float64), (rows, cols // 2 + 1))
    ky = np.minimum(np.arange(rows), rows - np.arange(rows))[:, None]
    kx = np.arange(cols // 2 + 1)[None, :]
    out = np.where(np.hypot(ky, kx) <= low_cut, 0.0, weights)
    out.flags.writeable = False
    return out


def normalise_measurement(frame: FloatArray, dtype: npt.DTypeLike = np.float32) -> tuple[ComplexArray, float]:
    """Half spectrum of ``(frame - mean) / fringe_rms`` and the scale used (0 for a frame
    with no fringe signal at all, which then stays all zero)."""
    work = np.array(frame, dtype=dtype)
    work -= work.mean(dtype=np.float64)  # see BackPropagator: keep the pedestal out of the FFT
    return normalise_spectrum(rfft2(work), work.shape)


def normalise_spectrum(spectrum: ComplexArray, shape: tuple[int, int]) -> tuple[ComplexArray, float]:
    """:func:`normalise_measurement` from the frame's half spectrum (a copy is scaled), so a
    scan reuses the transform its back propagation already took."""
    spec = np.array(spectrum, copy=True)
    spec[0, 0] = 0.0
    scale = fringe_rms(spec, shape)
    if scale > 0 and math.isfinite(scale):
        spec *= np.asarray(1.0 / scale, dtype=spec.real.dtype)
    else:
        spec[...] = 0.0
        scale = 0.0
    return spec, scale


@dataclasses.dataclass(frozen=True)
class FourierKernels:
    """The x-step's diagonal operators on the half spectrum for one transfer function and
    the penalties ``eta``, ``mu`` (never written): ``k_tv = mu / denom`` (the prior's part, 0
    at DC), ``k_s`` the fidelity's part over ``root_w``, ``g_w = G root_w``, and ``root_w =
    sqrt(w |D|^2)``, the weighting the Fourier-side quantities are kept in (see ``_solve``)."""

    k_tv: FloatArray
    k_s: FloatArray
    g_w: FloatArray
    root_w: FloatArray
    eta: float
    mu: float

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.k_tv, self.k_s, self.g_w, self.root_w))


def fourier_kernels(g: FloatArray, shape: tuple[int, int], *, eta: float, mu: float) -> FourierKernels:
    """The :class:`FourierKernels` of transfer function ``g`` for penalties ``eta``, ``mu``."""
    rdtype = g.dtype
    eta_, mu_ = rdtype.type(eta), rdtype.type(mu)
    lap = laplacian_symbol(shape, rdtype)
    denom = lap * (eta_ * g * g + mu_)
    denom[0, 0] = 1.0
    k_tv = (mu_ / denom).astype(rdtype)
    k_tv[0, 0] = 0.0  # DC: x's mean is unobservable (differences remove it), X[0, 0] = 0
    k_q = (eta_ * g * lap / denom).astype(rdtype)
    # The Fourier-side quantities are kept multiplied by sqrt(w |D|^2) (w: the half-spectrum
    # Parseval weights), where sum_k ||d_k Z||^2 over the full spectrum is a plain sum of
    # squares; the x-step divides the weight out again through k_s (G, D real diagonal).
    root_w = np.sqrt(half_spectrum_weights(shape, rdtype) * lap).astype(rdtype)
    safe = np.where(root_w > 0, root_w, 1)
    k_s = np.where(root_w > 0, k_q / safe, 0).astype(rdtype)
    g_w = (g * root_w).astype(rdtype)
    # shared between scans once cached, and only ever read; not flagged read-only, which
    # would make numba compile the kernels a second time for read-only arrays
    return FourierKernels(k_tv, k_s, g_w, root_w, float(eta), float(mu))


#: Bytes of transfer functions and their Fourier kernels kept for reuse: a few distances of a
#: 512 x 512 frame (2.5 MiB each), or the one distance of a tracked full-resolution frame;
#: the least recently used go first, and a set larger than the whole budget is not kept.
KERNEL_CACHE_BYTES = 48 << 20

_kernel_cache: OrderedDict[Hashable, tuple[FloatArray, FourierKernels]] = OrderedDict()
_kernel_lock = threading.Lock()


def cached_operators(
    camera: CameraModel,
    distance_mm: float,
    *,
    shape: tuple[int, int],
    dtype: npt.DTypeLike,
    eta: float,
    mu: float,
) -> tuple[FloatArray, FourierKernels]:
    """The transfer function at ``distance_mm`` and its :class:`FourierKernels`, from the
    cache when they were built before, which every frame a live stream re-reads at one
    distance was; building them costs about as much as an iteration. Never written."""
    rdtype = np.dtype(dtype)
    key = (camera, float(distance_mm), shape, rdtype.str, float(eta), float(mu))
    with _kernel_lock:
        found = _kernel_cache.get(key)
        if found is not None:
            _kernel_cache.move_to_end(key)
            return found
    g = fringe_transfer_function(camera, distance_mm, shape=shape, dtype=rdtype)
    built = (g, fourier_kernels(g, shape, eta=eta, mu=mu))
    if g.nbytes + built[1].nbytes <= KERNEL_CACHE_BYTES:
        with _kernel_lock:
            _kernel_cache[key] = built
            while sum(t.nbytes + k.nbytes for t, k in _kernel_cache.values()) > KERNEL_CACHE_BYTES:
                _kernel_cache.popitem(last=False)
    return built


def clear_kernel_cache() -> None:
    """Forget every cached kernel (tests; a service whose camera changed)."""
    with _kernel_lock:
        _kernel_cache.clear()


def solve_tv_admm(
    problem: TVDeconvolution,
    params: ADMMParams,
    *,
    x0: FloatArray | None = None,
    state: ADMMState | None = None,
    resume: bool = False,
) -> ADMMResult:
    """Run ADMM on ``problem`` from ``x0`` (default zero) and an optional ``state`` (its
    multipliers; the splits too when resuming).

    ``resume``: ``x0`` and ``state`` are an earlier run's on this very problem, which goes
    on exactly where it stopped (its splits too): a run of ``k`` iterations resumed for
    ``n - k`` more gives the bits of one run of ``n``. Without it the splits are formed
    afresh from ``x0`` for this problem, the warm start for a frame of the same scene.

    Implemented in scaled form (``u_q = y_q / eta``, ``u_w = y_w / mu``), with the
    fidelity split ``q`` and its multiplier on the half spectrum. Floating-point warnings
    are silenced inside: a non-finite value is detected after each iteration and stops it.
    """
    if resume and (x0 is None or state is None or not state.resumable):
        raise ValueError("resuming a solve needs its x and its whole state (an ADMMResult's)")
    with np.errstate(all="ignore"):
        return _solve(problem, params, x0=x0, state=state, resume=resume)


def _solve(
    problem: TVDeconvolution,
    params: ADMMParams,
    *,
    x0: FloatArray | None,
    state: ADMMState | None,
    resume: bool,
) -> ADMMResult:
    # The fidelity split lives on the half spectrum, where it collapses exactly: D is
    # diagonal there, D_k = d_k, so if u_q,k = d_k U then r_q,k = d_k R, q_k = d_k Q and
    # the update keeps that form. With R = c_b (B - G X) - c_u U, Q = G X + R and
    # U <- U + beta R, one array per quantity replaces one per difference direction, and
    # the x-step needs sum_k conj(d_k G) (q_k + u_q,k) = G |D|^2 (Q + U).
    # Memory traffic, not arithmetic, bounds an iteration: the elementwise work is two fused
    # loops (pipeline.kernels), one over the spectrum and one over the image, between the
    # two transforms; every array is allocated once.
    shape = problem.shape
    rdtype = problem.transfer.dtype
    cdtype = problem.spectrum.dtype
    one = rdtype.type(1)
    eta, mu, beta = rdtype.type(params.eta), rdtype.type(params.mu), rdtype.type(params.beta)
    thresh = rdtype.type(params.tau / params.mu)
    kern = problem.kernels
    if kern is None or (kern.eta, kern.mu) != (float(params.eta), float(params.mu)):
        kern = fourier_kernels(problem.transfer, shape, eta=params.eta, mu=params.mu)
    c_b, c_u = one / (one + eta), eta / (one + eta)

    def flat(a: Any) -> Any:
        return a.reshape(-1)

    b = (problem.spectrum * kern.root_w).astype(cdtype)
    if x0 is None:  # the zero start: its transform is zero, no FFT needed
        x = np.zeros(shape, dtype=rdtype)
        X = np.zeros((shape[0], shape[1] // 2 + 1), dtype=cdtype)
    else:
        x = np.array(x0, dtype=rdtype, order="C")
        X = rfft2(x).astype(cdtype, copy=False)
        X[0, 0] = 0.0
    if state is None:
        U = np.zeros_like(X)
        uw = np.zeros((2, *shape), dtype=rdtype)
    else:  # copies: a state is never written
        U = np.array(state.u_q_weighted, dtype=cdtype)
        uw = np.array(state.u_w, dtype=rdtype)
    if resume:  # the splits where the run stopped (checked by solve_tv_admm)
        assert state is not None and state.q_weighted is not None and state.w is not None
        Q = np.array(state.q_weighted, dtype=cdtype)
        w = np.array(state.w, dtype=rdtype)
        zsum = w + uw  # what the prior step leaves: the shrunk differences plus multipliers
    else:
        Q = np.empty_like(X)
        w = np.zeros((2, *shape), dtype=rdtype)
        zsum = np.empty_like(w)
    dt = np.empty(shape, dtype=rdtype)
    # Each elementwise pass is split in two halves, one on the scan's second core where it
    # has one (pipeline.cores): the spectrum's flat arrays at their middle, the image's rows.
    # Without a helper the halves run one after the other, so the residuals' partial sums
    # are added in the same order on one core and two: the same bits either way.
    pool = helper()
    spectrum_halves = ((0, X.size // 2), (X.size // 2, X.size))
    row_halves = ((0, shape[0] // 2), (shape[0] // 2, shape[0]))
    # the complex arrays seen as real ones, parts interleaved (the kernel's layout)
    fk_tv, fk_s, fg_w = flat(kern.k_tv), flat(kern.k_s), flat(kern.g_w)
    fb, fQ, fU = (flat(a).view(rdtype) for a in (b, Q, U))

    def fourier(X: Any, beta: Any, form_x: bool) -> tuple[float, float, float]:
        fX = flat(X).view(rdtype)

        def part(k: tuple[int, int]) -> tuple[float, float, float]:
            lo, hi = k
            c = slice(2 * lo, 2 * hi)  # its real and imaginary parts
            out = kernels.fourier_step(
                X=fX[c],
                k_tv=fk_tv[lo:hi],
                k_s=fk_s[lo:hi],
                g_w=fg_w[lo:hi],
                b=fb[c],
                Q=fQ[c],
                U=fU[c],
                c_b=c_b,
                c_u=c_u,
                beta=beta,
                form_x=form_x,
            )
            return out  # type: ignore[no-any-return]

        return _added(*map_split(part, spectrum_halves, pool))

    def prior(x: Any, beta: Any) -> tuple[float, float, float]:
        def part(r: tuple[int, int]) -> tuple[float, float, float]:
            return kernels.prior_rows(x, uw, w, zsum, thresh, beta, *r)  # type: ignore[no-any-return]

        return _added(*map_split(part, row_halves, pool))

    def adjoint() -> None:
        map_split(lambda r: kernels.difference_adjoint_rows(zsum, dt, *r), row_halves, pool)

    if not resume:  # the start point's splits, without moving the multipliers (beta = 0)
        fourier(X, rdtype.type(0), False)
        prior(x, rdtype.type(0))

    history: list[IterationStats] = []
    status: ADMMStatus = "max_iterations"
    iterations = 0
    b_norm = math.sqrt(float(np.vdot(b, b).real)) or 1.0
    for _ in range(params.iterations):
        x_prev = x
        # x-step: the prior's part takes one forward FFT, the solve is diagonal.
        adjoint()
        X = rfft2(dt).astype(cdtype, copy=False)  # the kernel views it as cdtype's parts
        fidelity, primal_q, dual_q = fourier(X, beta, True)
        x = irfft2(X, shape, overwrite=True).astype(rdtype, copy=False)
        # w-step (soft threshold) and its multiplier, in space
        tv, primal_w, dual_w = prior(x, beta)
        iterations += 1

        primal = math.sqrt(primal_q + primal_w)
        dual = math.sqrt(float(eta) ** 2 * dual_q + float(mu) ** 2 * dual_w)
        objective = 0.5 * fidelity + params.tau * tv
        if not (math.isfinite(primal) and math.isfinite(dual) and math.isfinite(objective)):
            x = x_prev
            status = "non_finite"
            break
        history.append(IterationStats(objective, primal / b_norm, dual / b_norm))
        if primal <= params.tol * b_norm and dual <= params.tol * b_norm:
            status = "converged"
            break
    return ADMMResult(
        x=x,
        history=history,
        status=status,
        iterations=iterations,
        state=ADMMState(u_q_weighted=U, u_w=uw, q_weighted=Q, w=w),
    )


def continued(first: ADMMResult, then: ADMMResult) -> ADMMResult:
    """One solve run in two parts (``then`` resumed from ``first``, ``resume=True``): both
    parts' history and iterations, the second's iterate, status and state."""
    return ADMMResult(
        x=then.x,
        history=[*first.history, *then.history],
        status=then.status,
        iterations=first.iterations + then.iterations,
        state=then.state,
    )


def _added(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    return a[0] + b[0], a[1] + b[1], a[2] + b[2]


def reconstruct(
    frame: FloatArray,
    camera: CameraModel,
    distance_mm: float,
    *,
    params: ADMMParams | None = None,
    x0: FloatArray | None = None,
    dtype: npt.DTypeLike = np.float32,
    spectrum: tuple[ComplexArray, float] | None = None,
    state: ADMMState | None = None,
    resume: bool = False,
) -> ADMMResult:
    """Normalise ``frame`` and remove the twin image by TV-ADMM at ``distance_mm``.

    ``spectrum`` may pass a precomputed :func:`normalise_measurement` of the frame. ``x0``
    and ``state`` (an earlier result's ``x`` and ``state``) warm-start the solver: with
    ``resume``, the same frame's solve goes on exactly where it stopped; without, a frame of
    the same scene continues from the previous frame's solve (see :func:`solve_tv_admm`).
    """
    params = ADMMParams() if params is None else params
    frame = np.asarray(frame)
    shape = (int(frame.shape[0]), int(frame.shape[1]))
    spec, _ = normalise_measurement(frame, dtype) if spectrum is None else spectrum
    # the DC bin of G is zero; it would not matter here either: D removes DC from the fidelity
    g, kern = cached_operators(camera, distance_mm, shape=shape, dtype=dtype, eta=params.eta, mu=params.mu)
    problem = TVDeconvolution(spec, g, shape, params.tau, kernels=kern)
    return solve_tv_admm(problem, params, x0=x0, state=state, resume=resume)
