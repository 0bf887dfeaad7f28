"""Linear operators of the FZA forward model, each with an explicit adjoint.

Every operator knows its input and output shapes, applies itself and its adjoint, and
composes with ``@``. :func:`dot_test` checks ``<A x, y> == <x, A^H y>`` for any of them and is
applied to all of them in the tests. The algorithms in :mod:`pipeline.admm` work on Fourier
symbols directly (everything here is shift-invariant), and these operators are the reference
they are tested against.

All transforms go through :func:`rfft2` / :func:`irfft2` (scipy.fft's interface, backed by
:data:`FFT_BACKEND`; all cores unless the calling thread set its own count with
:func:`set_thread_fft_workers`): the frame and the object are real, and the FZA kernel is
real and even, so the half spectrum suffices.
"""

from __future__ import annotations

import os
import threading
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.fft

FloatArray = npt.NDArray[np.floating[Any]]
ComplexArray = npt.NDArray[np.complexfloating[Any, Any]]

#: scipy.fft worker count of a thread that set none; -1 means all cores.
FFT_WORKERS = -1

_thread = threading.local()


def _load_backend(name: str) -> tuple[str, Any]:
    """The FFT implementation: ``mkl`` (Intel MKL through mkl_fft's scipy.fft interface),
    ``pocketfft`` (scipy's own) or ``auto`` (MKL where it is installed, else pocketfft)."""
    if name not in ("auto", "mkl", "pocketfft"):
        raise ValueError(f"unknown FFT backend {name!r}; known: auto, mkl, pocketfft")
    if name in ("auto", "mkl"):
        try:
            import mkl_fft.interfaces.scipy_fft as mkl_scipy_fft

            return "mkl", mkl_scipy_fft
        except ImportError:
            if name == "mkl":
                raise
    return "pocketfft", scipy.fft


#: Which FFT runs every transform of a scan: the environment's ``FZASCAN_FFT_BACKEND``
#: (default ``auto``: MKL where it is installed, being the faster at a scan's sizes on x86;
#: ``python -m fzascan.bench.fft`` measures both, and the README quotes it).
FFT_BACKEND, _fft = _load_backend(os.environ.get("FZASCAN_FFT_BACKEND", "auto"))


def set_fft_backend(name: str) -> str:
    """Switch the FFT implementation for the whole process (``auto``, ``mkl``, ``pocketfft``);
    returns the one now in use. For benchmarks and tests: a service sets it before it starts."""
    global FFT_BACKEND, _fft
    FFT_BACKEND, _fft = _load_backend(name)
    return FFT_BACKEND


def set_thread_fft_workers(workers: int | None) -> None:
    """The FFT worker count of every transform the calling thread makes from now on
    (``None``: back to :data:`FFT_WORKERS`). A service that scans two frames at once on two
    cores gives each scanning thread one worker, once, when the thread starts: a count set
    per call would be a process-wide state that overlapping scans race on."""
    _thread.workers = workers


def fft_workers() -> int:
    """The calling thread's FFT worker count."""
    workers = getattr(_thread, "workers", None)
    return FFT_WORKERS if workers is None else int(workers)


def rfft2(x: FloatArray) -> ComplexArray:
    return _fft.rfft2(x, workers=fft_workers())  # type: ignore[no-any-return]


def irfft2(x: ComplexArray, shape: tuple[int, int], overwrite: bool = False) -> FloatArray:
    """Inverse of :func:`rfft2`; ``overwrite=True`` lets the transform reuse ``x``'s memory."""
    return _fft.irfft2(x, s=shape, workers=fft_workers(), overwrite_x=overwrite)  # type: ignore[no-any-return]


def fft(x: ComplexArray, axis: int, overwrite: bool = False) -> ComplexArray:
    """Complex forward transform along one axis."""
    return _fft.fft(x, axis=axis, workers=fft_workers(), overwrite_x=overwrite)  # type: ignore[no-any-return]


def rfft(x: FloatArray, axis: int) -> ComplexArray:
    """Real forward transform along one axis (the half spectrum along it)."""
    return _fft.rfft(x, axis=axis, workers=fft_workers())  # type: ignore[no-any-return]


def ifft(x: ComplexArray, axis: int, overwrite: bool = False) -> ComplexArray:
    """Complex inverse transform along one axis."""
    return _fft.ifft(x, axis=axis, workers=fft_workers(), overwrite_x=overwrite)  # type: ignore[no-any-return]


def irfft(x: ComplexArray, n: int, axis: int) -> FloatArray:
    """Real inverse transform of ``n`` points along one axis."""
    return _fft.irfft(x, n=n, axis=axis, workers=fft_workers())  # type: ignore[no-any-return]


def half_spectrum_weights(shape: tuple[int, int], dtype: npt.DTypeLike = np.float32) -> FloatArray:
    """Weights ``w`` with ``sum(w * |rfft2(x)|^2) == sum(x^2)`` (Parseval on a half spectrum).

    Columns 1 .. ceil(n/2)-1 stand for two columns of the full spectrum; column 0 and, for
    even widths, the Nyquist column stand for one.
    """
    rows, cols = shape
    w = np.full(cols // 2 + 1, 2.0)
    w[0] = 1.0
    if cols % 2 == 0:
        w[-1] = 1.0
    return (w / (rows * cols)).astype(dtype)[None, :]


def difference_symbols(
    shape: tuple[int, int], dtype: npt.DTypeLike = np.complex64
) -> tuple[ComplexArray, ComplexArray]:
    """Half-spectrum symbols of the periodic forward differences along rows and columns:
    ``x[i+1] - x[i]`` has symbol ``exp(2 pi i k / n) - 1``. Returned broadcastable as
    ``(rows, 1)`` and ``(1, cols // 2 + 1)``."""
    rows, cols = shape
    ky = np.exp(2j * np.pi * np.fft.fftfreq(rows)) - 1.0
    kx = np.exp(2j * np.pi * np.arange(cols // 2 + 1) / cols) - 1.0
    return ky.astype(dtype)[:, None], kx.astype(dtype)[None, :]


def laplacian_symbol(shape: tuple[int, int], dtype: npt.DTypeLike = np.float32) -> FloatArray:
    """``|D_y|^2 + |D_x|^2`` on the half spectrum, the symbol of ``D^T D``."""
    rows, cols = shape
    sy = 4.0 * np.sin(np.pi * np.fft.fftfreq(rows)) ** 2
    sx = 4.0 * np.sin(np.pi * np.arange(cols // 2 + 1) / cols) ** 2
    return (sy[:, None] + sx[None, :]).astype(dtype)


def forward_difference(x: FloatArray, out: FloatArray | None = None) -> FloatArray:
    """Periodic forward differences, stacked as ``(2, rows, cols)``: ``[D_y x, D_x x]``.

    The x-part runs on the flattened array (one contiguous pass; the wrap of each row is
    fixed afterwards on one column): this sits in every ADMM iteration.
    """
    x = np.ascontiguousarray(x)
    if out is None:
        out = np.empty((2, *x.shape), dtype=x.dtype)
    np.subtract(x[1:], x[:-1], out=out[0, :-1])
    np.subtract(x[:1], x[-1:], out=out[0, -1:])
    flat_x, flat_out = x.reshape(-1), out[1].reshape(-1)
    np.subtract(flat_x[1:], flat_x[:-1], out=flat_out[:-1])
    np.subtract(x[:, 0], x[:, -1], out=out[1, :, -1])
    return out


def forward_difference_adjoint(g: FloatArray, out: FloatArray | None = None) -> FloatArray:
    """Adjoint of :func:`forward_difference`: ``D_y^T g_y + D_x^T g_x``, i.e.
    ``g_y[i-1, j] + g_x[i, j-1] - g_y[i, j] - g_x[i, j]`` with periodic indices."""
    g = np.ascontiguousarray(g)
    gy, gx = g[0], g[1]
    if out is None:
        out = np.empty(gy.shape, dtype=g.dtype)
    np.add(gy, gx, out=out)
    np.subtract(gy[:-1], out[1:], out=out[1:])
    np.subtract(gy[-1:], out[:1], out=out[:1])
    flat_out, flat_gx = out.reshape(-1), gx.reshape(-1)
    flat_out[1:] += flat_gx[:-1]  # g_x[i, j-1]; at j = 0 this brought g_x[i-1, N-1] ...
    out[:, 0] += gx[:, -1]  # ... where the periodic term is g_x[i, N-1]
    out[1:, 0] -= gx[:-1, -1]
    return out


class LinearOperator:
    """A linear map from arrays of ``ishape`` to arrays of ``oshape``.

    Subclasses implement :meth:`_apply` and :meth:`_adjoint`; ``A.H`` is the adjoint as an
    operator and ``A @ B`` the composition.
    """

    ishape: tuple[int, ...]
    oshape: tuple[int, ...]

    def __init__(self, ishape: tuple[int, ...], oshape: tuple[int, ...]) -> None:
        self.ishape = tuple(ishape)
        self.oshape = tuple(oshape)

    def __call__(self, x: Any) -> Any:
        return self.apply(x)

    def apply(self, x: Any) -> Any:
        if tuple(x.shape) != self.ishape:
            raise ValueError(f"{type(self).__name__} expects shape {self.ishape}, got {x.shape}")
        return self._apply(x)

    def adjoint(self, y: Any) -> Any:
        if tuple(y.shape) != self.oshape:
            raise ValueError(f"{type(self).__name__}.H expects shape {self.oshape}, got {y.shape}")
        return self._adjoint(y)

    def _apply(self, x: Any) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def _adjoint(self, y: Any) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def H(self) -> LinearOperator:  # noqa: N802 - the conventional name
        return _Adjoint(self)

    def __matmul__(self, other: LinearOperator) -> LinearOperator:
        return _Composition(self, other)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.ishape} -> {self.oshape}>"


class _Adjoint(LinearOperator):
    def __init__(self, op: LinearOperator) -> None:
        super().__init__(op.oshape, op.ishape)
        self.op = op

    def _apply(self, x: Any) -> Any:
        return self.op.adjoint(x)

    def _adjoint(self, y: Any) -> Any:
        return self.op.apply(y)

    @property
    def H(self) -> LinearOperator:  # noqa: N802
        return self.op


class _Composition(LinearOperator):
    def __init__(self, outer: LinearOperator, inner: LinearOperator) -> None:
        if inner.oshape != outer.ishape:
            raise ValueError(f"cannot compose {outer!r} after {inner!r}")
        super().__init__(inner.ishape, outer.oshape)
        self.outer, self.inner = outer, inner

    def _apply(self, x: Any) -> Any:
        return self.outer.apply(self.inner.apply(x))

    def _adjoint(self, y: Any) -> Any:
        return self.inner.adjoint(self.outer.adjoint(y))


class CircularConvolution(LinearOperator):
    """``x -> irfft2(G * rfft2(x))`` for a half-spectrum transfer function ``G``.

    With ``G`` from :func:`pipeline.optics.transfer_function` this is the FZA forward model
    ``I = O * T`` on the sensor grid. The adjoint multiplies by ``conj(G)`` (equal to ``G`` for
    the real FZA kernel).
    """

    def __init__(self, transfer: ComplexArray | FloatArray, shape: tuple[int, int]) -> None:
        rows, cols = shape
        if transfer.shape != (rows, cols // 2 + 1):
            raise ValueError(f"transfer function of shape {transfer.shape} does not fit {shape}")
        super().__init__(shape, shape)
        self.transfer = transfer

    def _apply(self, x: FloatArray) -> FloatArray:
        return irfft2(self.transfer * rfft2(x), self.oshape)  # type: ignore[arg-type]

    def _adjoint(self, y: FloatArray) -> FloatArray:
        return irfft2(np.conj(self.transfer) * rfft2(y), self.ishape)  # type: ignore[arg-type]


class FiniteDifference(LinearOperator):
    """Periodic forward differences ``D x = [D_y x, D_x x]`` of shape ``(2, rows, cols)``,
    the operator of the anisotropic total variation ``||D x||_1``."""

    def __init__(self, shape: tuple[int, int]) -> None:
        super().__init__(shape, (2, *shape))

    def _apply(self, x: FloatArray) -> FloatArray:
        return forward_difference(x)

    def _adjoint(self, y: FloatArray) -> FloatArray:
        return forward_difference_adjoint(y)


def dot_test(
    op: LinearOperator,
    rng: np.random.Generator | None = None,
    dtype: npt.DTypeLike = np.float64,
) -> tuple[float, float]:
    """Return ``(<A x, y>, <x, A^H y>)`` for random ``x`` and ``y``; they agree to rounding
    error for a correct adjoint."""
    rng = np.random.default_rng(0) if rng is None else rng
    x = rng.standard_normal(op.ishape).astype(dtype)
    y = rng.standard_normal(op.oshape).astype(dtype)
    lhs = float(np.vdot(op.apply(x), y).real)
    rhs = float(np.vdot(x, op.adjoint(y)).real)
    return lhs, rhs
