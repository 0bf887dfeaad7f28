"""Fused loops of one ADMM iteration and of the focus metrics' gradient, compiled by numba.

An ADMM iteration is two FFTs plus elementwise updates. Written as numpy expressions those
updates are about twenty passes over frame-sized arrays (every temporary is written and read
back), and on a 2-core machine they cost more than the transforms. Each function here makes
one pass instead and accumulates the residual norms on the way (in float64 whatever the
array precision). The maths is in :mod:`pipeline.admm`; ``tests/pipeline/test_admm.py``
checks these loops against a plain numpy transcription of the paper's iteration.

The compiled code is cached on disk (``NUMBA_CACHE_DIR`` or ``__pycache__``) and releases
the GIL, so the capture thread keeps running while a frame is reconstructed. Numba keys that
cache by this file's path and stamp, not by its module name (``fzascan.pipeline.kernels``),
so a cache written under another name loads and then fails to import it: an editable
checkout whose packages were renamed must drop its ``*.nbi``/``*.nbc`` files (a changed file
invalidates them by itself). No fast-math:
the solver must see a NaN or an infinity to stop on it.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

# Reassociation only (so that the norm reductions vectorise): no "nnan"/"ninf" flags.
_FASTMATH = {"reassoc", "contract"}
_jit = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
_inline = numba.njit(cache=True, nogil=True, inline="always", fastmath=_FASTMATH)


@_inline
def _shrink_update(d: Any, u: Any, w_old: Any, thresh: Any, beta: Any) -> tuple[Any, Any, Any, Any]:
    """One component of the w-step: new ``w``, new ``u_w``, residual ``w - d``, change of w.
    The clip is written as two selects, which vectorise (``min``/``max`` do not)."""
    v = d - u
    clipped = v if v < thresh else thresh
    clipped = clipped if clipped > -thresh else -thresh
    w_new = v - clipped
    r = w_new - d
    return w_new, u + beta * r, r, w_old - w_new


@_inline
def _prior_pixel(
    dy: Any, dx: Any, u_w: Any, w: Any, z: Any, i: int, j: int, thresh: Any, beta: Any
) -> tuple[Any, Any, Any]:
    wy, uy, ry, cy = _shrink_update(dy, u_w[0, i, j], w[0, i, j], thresh, beta)
    wx, ux, rx, cx = _shrink_update(dx, u_w[1, i, j], w[1, i, j], thresh, beta)
    w[0, i, j] = wy
    w[1, i, j] = wx
    u_w[0, i, j] = uy
    u_w[1, i, j] = ux
    z[0, i, j] = wy + uy
    z[1, i, j] = wx + ux
    return abs(dy) + abs(dx), ry * ry + rx * rx, cy * cy + cx * cx


@_jit
def fourier_step(
    *,
    X: Any,
    k_tv: Any,
    k_s: Any,
    g_w: Any,
    b: Any,
    Q: Any,
    U: Any,
    c_b: Any,
    c_u: Any,
    beta: Any,
    form_x: bool,
) -> tuple[float, float, float]:
    """x-step's diagonal solve and the fidelity split's q- and multiplier updates.

    ``X``, ``b``, ``Q`` and ``U`` are flat complex arrays of the (weighted) half spectrum seen
    as their real arrays (``z.view(real dtype)``: real and imaginary parts interleaved, twice
    the length), ``k_tv``, ``k_s`` and ``g_w`` its real diagonals; as real arithmetic on
    interleaved pairs the loop vectorises, which numba's complex type did not. With ``form_x`` the input ``X`` holds ``F = rfft2(D^T (w + u_w))`` and becomes
    ``k_tv F + k_s (Q + U)``; without, ``X`` is used as it is (the start point). Then, with
    ``G X`` weighted as ``g_w X``::

        R = c_b (b - G X) - c_u U,   Q <- G X + R,   U <- U + beta R

    Returns ``(||b - G X||^2, ||R||^2, ||Q_old - Q_new||^2)``.
    """
    fidelity = 0.0
    primal = 0.0
    dual = 0.0
    for k in range(k_tv.size):
        re, im = 2 * k, 2 * k + 1
        q_re, q_im, u_re, u_im = Q[re], Q[im], U[re], U[im]
        x_re, x_im = X[re], X[im]
        if form_x:
            x_re = x_re * k_tv[k] + k_s[k] * (q_re + u_re)
            x_im = x_im * k_tv[k] + k_s[k] * (q_im + u_im)
            X[re], X[im] = x_re, x_im
        g = g_w[k]
        gx_re, gx_im = g * x_re, g * x_im
        e_re, e_im = b[re] - gx_re, b[im] - gx_im
        r_re, r_im = c_b * e_re - c_u * u_re, c_b * e_im - c_u * u_im
        nq_re, nq_im = gx_re + r_re, gx_im + r_im
        d_re, d_im = q_re - nq_re, q_im - nq_im
        # the norms in float64 whatever the arrays' precision
        fidelity += np.float64(e_re) * e_re + np.float64(e_im) * e_im
        primal += np.float64(r_re) * r_re + np.float64(r_im) * r_im
        dual += np.float64(d_re) * d_re + np.float64(d_im) * d_im
        Q[re], Q[im] = nq_re, nq_im
        U[re], U[im] = u_re + beta * r_re, u_im + beta * r_im
    return fidelity, primal, dual


@_jit
def prior_rows(
    x: Any, u_w: Any, w: Any, z: Any, thresh: Any, beta: Any, r0: int, r1: int
) -> tuple[float, float, float]:
    """:func:`prior_step` on the rows ``r0 <= i < r1`` only (it reads ``x``'s next row, writes
    only its own rows): two calls on complementary ranges make one step, on two threads."""
    rows, cols = x.shape
    tv = 0.0
    primal = 0.0
    dual = 0.0
    for i in range(r0, r1):
        i1 = i + 1 if i + 1 < rows else 0
        # inner columns in one branch-free loop (it vectorises), the periodic column after it
        for j in range(cols - 1):
            here = x[i, j]
            t, p, d = _prior_pixel(x[i1, j] - here, x[i, j + 1] - here, u_w, w, z, i, j, thresh, beta)
            tv += t
            primal += p
            dual += d
        j = cols - 1
        here = x[i, j]
        t, p, d = _prior_pixel(x[i1, j] - here, x[i, 0] - here, u_w, w, z, i, j, thresh, beta)
        tv += t
        primal += p
        dual += d
    return tv, primal, dual


@_jit
def prior_step(x: Any, u_w: Any, w: Any, z: Any, thresh: Any, beta: Any) -> tuple[float, float, float]:
    """w-step (soft threshold of ``D x - u_w``) and its multiplier, with ``D x`` formed on
    the fly (periodic forward differences, ``[D_y x, D_x x]`` as in
    :func:`pipeline.operators.forward_difference`)::

        v = D x - u_w,   w <- v - clip(v, -t, t),   u_w <- u_w + beta (w - D x),
        z <- w + u_w     (the x-step's next input)

    ``x`` is ``(rows, cols)``; ``u_w``, ``w`` and ``z`` are ``(2, rows, cols)``, updated in
    place. Returns ``(||D x||_1, ||w - D x||^2, ||w_old - w_new||^2)``.
    """
    return prior_rows(x, u_w, w, z, thresh, beta, 0, x.shape[0])


@_jit
def difference_adjoint_rows(g: Any, out: Any, r0: int, r1: int) -> None:
    """:func:`difference_adjoint` on the rows ``r0 <= i < r1`` of ``out`` only."""
    rows, cols = out.shape
    for i in range(r0, r1):
        i0 = i - 1 if i > 0 else rows - 1
        for j in range(cols):
            j0 = j - 1 if j > 0 else cols - 1
            out[i, j] = g[0, i0, j] - g[0, i, j] + g[1, i, j0] - g[1, i, j]


@_jit
def difference_adjoint(g: Any, out: Any) -> None:
    """``out = D_y^T g_y + D_x^T g_x`` with periodic indices, as
    :func:`pipeline.operators.forward_difference_adjoint` (tested equal)."""
    difference_adjoint_rows(g, out, 0, out.shape[0])


@_jit
def gradient_statistics(img: Any, pool: int, pooled: Any) -> tuple[float, float]:
    """One pass over an image's backward-difference gradient ``g_x, g_y`` on the interior:
    returns ``(sum sqrt(E), sum E)`` with ``E = g_x^2 + g_y^2`` (float64), and adds the
    ``pool x pool`` block sums of ``E`` into ``pooled`` (shape ``((rows - 1) // pool,
    (cols - 1) // pool)``; the partial blocks at the far edges are left out). The metrics TOG
    and NoG of one plane then cost one read of the plane.

    Each row's ``E`` is summed into a band of ``pool`` rows, which is pooled by columns when
    the band is complete: the row loop then has no scattered writes and vectorises, which
    adding into ``pooled`` pixel by pixel prevented."""
    rows, cols = img.shape
    prow, pcol = pooled.shape
    s_mag = 0.0
    s_e = 0.0
    band = np.zeros(cols, dtype=np.float64)  # E of the band's rows so far, by column
    for i in range(1, rows):
        row_e = 0.0
        row_mag = 0.0
        for j in range(1, cols):
            here = np.float64(img[i, j])
            gx = here - np.float64(img[i, j - 1])
            gy = here - np.float64(img[i - 1, j])
            e = gx * gx + gy * gy
            row_e += e
            row_mag += np.sqrt(e)
            band[j] += e
        s_e += row_e
        s_mag += row_mag
        if i % pool == 0:  # gradient rows i - pool + 1 .. i: block row (i - 1) // pool
            ip = (i - 1) // pool
            if ip < prow:
                for jp in range(pcol):
                    acc = 0.0
                    for k in range(1 + jp * pool, 1 + (jp + 1) * pool):
                        acc += band[k]
                    pooled[ip, jp] += acc
            band[:] = 0.0

    return s_mag, s_e


@_jit
def filtered_spectrum(
    spectrum: Any, cy_re: Any, cy_im: Any, cx_re: Any, cx_im: Any, contrast: Any, scale: Any, out: Any
) -> None:
    """``out = spectrum * G`` with ``G = scale (Re cy Re cx - Im cy Im cx) [* contrast]`` formed
    on the fly (:class:`pipeline.optics.TransferFactors`), DC zero: a back-propagated plane's
    filter in one pass instead of the filter's five and the product's one. ``contrast`` of
    shape ``(0, 0)`` stands for none."""
    rows, cols = out.shape
    banded = contrast.shape[0] == rows
    for i in range(rows):
        a = cy_re[i] * scale
        b = cy_im[i] * scale
        if banded:
            for j in range(cols):
                out[i, j] = spectrum[i, j] * ((a * cx_re[j] - b * cx_im[j]) * contrast[i, j])
        else:
            for j in range(cols):
                out[i, j] = spectrum[i, j] * (a * cx_re[j] - b * cx_im[j])
    out[0, 0] = 0.0


@_jit
def block_mean(src: Any, factor: int, out: Any) -> None:
    """``out[i, j]`` = mean of ``src``'s ``factor x factor`` block ``(i, j)`` (float64 sums),
    read straight from the sensor's integer array: binning the full DFM frame is one pass
    over its 12 MB instead of a float copy, a check and a reduction of 25 MB each."""
    rows, cols = out.shape
    scale = 1.0 / (factor * factor)
    for i in range(rows):
        for j in range(cols):
            out[i, j] = 0.0
        for di in range(factor):
            r = i * factor + di
            for j in range(cols):
                acc = 0.0
                c0 = j * factor
                for dj in range(factor):
                    acc += np.float64(src[r, c0 + dj])
                out[i, j] += acc
        for j in range(cols):
            out[i, j] *= scale


@_jit
def cross_spectrum(frame: Any, obj: Any, weights: Any, out: Any) -> None:
    """``out = Re(conj(frame) obj) * weights[column]`` over a half spectrum, in one pass (the
    shadow fit's products with the frame, :class:`pipeline.refine.ShadowFit`)."""
    rows, cols = out.shape
    for i in range(rows):
        for j in range(cols):
            f = frame[i, j]
            o = obj[i, j]
            out[i, j] = (f.real * o.real + f.imag * o.imag) * weights[j]


@_jit
def nuclear_norm(m: Any) -> float:
    """Sum of the singular values of a float64 matrix, from the eigenvalues of its smaller
    Gram matrix (``sigma_i = sqrt(lambda_i(M M^T))``). Compiled so that LAPACK runs without
    the GIL: scipy's and numpy's SVD wrappers hold it, and NoG's SVD of every focus plane
    would serialise two scans running at once. Squaring costs precision only in singular
    values below ``sqrt(eps)`` of the largest (each then off by ~1e-8 of it)."""
    rows, cols = m.shape
    gram = m @ m.T if rows <= cols else m.T @ m
    total = 0.0
    for v in np.linalg.eigvalsh(gram):
        if v > 0.0:
            total += np.sqrt(v)
    return total


def warm_up() -> None:
    """Compile (or load from the cache) every kernel for float32 and float64, so the first
    frame a service scans does not pay for it."""
    for real, cplx in ((np.float32, np.complex64), (np.float64, np.complex128)):
        spec = np.zeros(4, dtype=cplx)
        weights = np.zeros(4, dtype=real)
        flat = spec.view(real)
        for c, beta in ((0.5, 1.0), (real(0.5), real(0.5))):  # ADMM's scalars: the arrays' precision
            fourier_step(
                X=flat,
                k_tv=weights,
                k_s=weights,
                g_w=weights,
                b=flat,
                Q=flat.copy(),
                U=flat.copy(),
                c_b=c,
                c_u=c,
                beta=beta,
                form_x=True,
            )
        x = np.zeros((2, 2), dtype=real)
        stack = np.zeros((2, 2, 2), dtype=real)
        prior_step(x, stack, stack.copy(), stack.copy(), 0.1, 1.0)
        prior_rows(x, stack, stack.copy(), stack.copy(), 0.1, 1.0, 0, 1)
        difference_adjoint(stack, x)
        difference_adjoint_rows(stack, x, 0, 1)
        gradient_statistics(x, 1, np.zeros((1, 1)))
    nuclear_norm(np.eye(2))
    for real, cplx in ((np.float32, np.complex64), (np.float64, np.complex128)):
        line = np.zeros(2, dtype=real)
        for contrast in (np.zeros((0, 0), dtype=np.float32), np.zeros((2, 2), dtype=np.float32)):
            spec = np.zeros((2, 2), dtype=cplx)
            filtered_spectrum(spec, line, line, line, line, contrast, real(1), np.empty_like(spec))
    half = np.zeros((2, 2), dtype=np.complex64)
    cross_spectrum(half, half, np.zeros(2, np.float32), np.zeros((2, 2), np.float32))
    for dtype in (np.uint8, np.uint16, np.float32, np.float64):
        for writeable in (True, False):  # drivers hand frames over read-only
            src = np.zeros((2, 2), dtype=dtype)
            src.flags.writeable = writeable
            block_mean(src, 2, np.zeros((1, 1), dtype=np.float32))
