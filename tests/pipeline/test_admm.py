import dataclasses

import numpy as np
import pytest

from fzascan.pipeline import admm as admm_module
from fzascan.pipeline import kernels
from fzascan.pipeline.admm import (
    KERNEL_CACHE_BYTES,
    ADMMParams,
    ADMMState,
    TVDeconvolution,
    clear_kernel_cache,
    continued,
    normalise_measurement,
    reconstruct,
    solve_tv_admm,
)
from fzascan.pipeline.operators import (
    CircularConvolution,
    forward_difference,
    forward_difference_adjoint,
    laplacian_symbol,
)
from fzascan.pipeline.optics import PRESETS, CameraModel, fringe_gain, transfer_function
from tests.conftest import qr_frame

# pitch chosen so that r1'^2 / p^2 is close to N: the transfer function then covers the whole
# band and vanishes only on rings, where TV must fill in.
CAM = CameraModel(pitch_mm=0.031, zone_radius_mm=0.3, mask_distance_mm=2.5, shape=(96, 96))


def _blocks(shape, rng):
    img = np.kron(rng.integers(0, 2, (shape[0] // 8, shape[1] // 8)), np.ones((8, 8))).astype(np.float64)
    return img - img.mean()


def _problem(x_true, z=220.0, tau=1e-4, dtype=np.float64):
    g = transfer_function(CAM, z, dtype=dtype, include_dc=False) / fringe_gain(CAM, z)
    b = CircularConvolution(g, CAM.shape)(x_true)
    return TVDeconvolution(
        np.fft.rfft2(b).astype(np.result_type(dtype, np.complex64)), g.astype(dtype), CAM.shape, tau
    )


def test_exact_recovery_on_noise_free_circular_data(rng):
    x_true = _blocks(CAM.shape, rng)
    problem = _problem(x_true, tau=1e-3)
    result = solve_tv_admm(problem, ADMMParams(tau=1e-3, iterations=400, tol=1e-9))
    err = np.linalg.norm(result.x - x_true) / np.linalg.norm(x_true)
    assert err < 0.01


def test_objective_decreases_and_residuals_vanish(rng):
    x_true = _blocks(CAM.shape, rng)
    problem = _problem(x_true, tau=0.05)
    result = solve_tv_admm(problem, ADMMParams(tau=0.05, iterations=150, tol=0))
    obj = np.array([h.objective for h in result.history])
    primal = np.array([h.primal_residual for h in result.history])
    assert obj[-1] < 0.5 * obj[0]
    # monotone after the transient, up to a small tolerance
    assert np.all(np.diff(obj[20:]) <= 1e-3 * obj[0])
    assert primal[-1] < 1e-2 * primal[0]
    assert problem.objective(result.x) == pytest.approx(obj[-1], rel=0.05)


def test_stops_on_tolerance(rng):
    problem = _problem(_blocks(CAM.shape, rng), tau=0.05)
    result = solve_tv_admm(problem, ADMMParams(tau=0.05, iterations=5000, tol=1e-3))
    assert result.status == "converged" and result.iterations < 5000


def test_stops_on_non_finite_values(rng):
    problem = _problem(_blocks(CAM.shape, rng))
    spectrum = problem.spectrum.copy()
    spectrum[3, 4] = np.inf
    bad = TVDeconvolution(spectrum, problem.transfer, problem.shape, problem.tau)
    result = solve_tv_admm(bad, ADMMParams(iterations=10))
    assert result.status == "non_finite"
    assert np.all(np.isfinite(result.x))


def test_float32_matches_float64(rng):
    x_true = _blocks(CAM.shape, rng)
    r64 = solve_tv_admm(_problem(x_true, tau=0.05), ADMMParams(tau=0.05, iterations=30))
    r32 = solve_tv_admm(_problem(x_true, tau=0.05, dtype=np.float32), ADMMParams(tau=0.05, iterations=30))
    assert r32.x.dtype == np.float32
    assert np.linalg.norm(r32.x - r64.x) / np.linalg.norm(r64.x) < 1e-3


def test_normalisation_makes_tau_scale_free():
    frame = qr_frame(250.0, 3)
    cam = PRESETS["paper-sim"]
    a = reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=10))
    b = reconstruct(frame * 37.0 + 1000.0, cam, 250.0, params=ADMMParams(iterations=10))
    np.testing.assert_allclose(a.x, b.x, atol=1e-3 * np.abs(a.x).max())


def test_warm_start_continues_where_it_stopped():
    frame = qr_frame(250.0, 3)
    cam = PRESETS["paper-sim"]
    cold = reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=10))
    warm = reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=10), x0=cold.x)
    assert warm.history[0].objective < cold.history[0].objective


def test_a_resumed_solve_gives_the_bits_of_one_run():
    """The live path's early stop (pipeline.live): four iterations, then the rest resumed from
    the first part's iterate and whole state, is the plain run of twenty, bit for bit."""
    frame = qr_frame(250.0, 3)
    cam = PRESETS["paper-sim"]
    whole = reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=20, tol=0))
    first = reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=4, tol=0))
    rest = reconstruct(
        frame, cam, 250.0, params=ADMMParams(iterations=16, tol=0), x0=first.x, state=first.state, resume=True
    )
    both = continued(first, rest)
    assert np.array_equal(both.x, whole.x)
    assert both.history == whole.history and both.iterations == 20 and both.status == whole.status
    # without resume the splits are formed afresh (a warm start for another frame): close, not equal
    warm = reconstruct(
        frame, cam, 250.0, params=ADMMParams(iterations=16, tol=0), x0=first.x, state=first.state
    )
    assert not np.array_equal(warm.x, whole.x)
    assert np.linalg.norm(warm.x - whole.x) < 0.05 * np.linalg.norm(whole.x)


def test_resuming_needs_the_whole_state():
    frame = qr_frame(250.0, 3)
    cam = PRESETS["paper-sim"]
    first = reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=2))
    partial = first.state.multipliers()
    assert first.state.resumable and not partial.resumable
    for x0, state in ((None, first.state), (first.x, partial), (first.x, None)):
        with pytest.raises(ValueError, match="resuming"):
            reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=2), x0=x0, state=state, resume=True)


def test_a_state_rebuilt_from_its_fields_resumes_to_the_bits_of_one_run():
    """The state round-trips: rebuilt field by field from copies of its arrays, a stopped
    solve's state resumes to the uninterrupted run's bits, and resuming leaves the state it
    was given as it was (the solver copies it, so one state serves any number of resumes)."""
    frame = qr_frame(250.0, 3)
    cam = PRESETS["paper-sim"]
    whole = reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=12, tol=0))
    first = reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=5, tol=0))
    fields = {f.name: np.array(getattr(first.state, f.name)) for f in dataclasses.fields(ADMMState)}
    rebuilt = ADMMState(**fields)
    for state in (first.state, rebuilt):
        rest = reconstruct(
            frame, cam, 250.0, params=ADMMParams(iterations=7, tol=0), x0=first.x, state=state, resume=True
        )
        assert np.array_equal(continued(first, rest).x, whole.x)
        for name, kept in fields.items():
            assert np.array_equal(getattr(first.state, name), kept)
    assert np.array_equal(rest.state.u_q_weighted, whole.state.u_q_weighted)
    assert np.array_equal(rest.state.w, whole.state.w)
    with pytest.raises(dataclasses.FrozenInstanceError):
        rebuilt.w = None  # type: ignore[misc]


def test_a_multiplier_warm_start_rereads_the_next_frame_in_few_iterations():
    """The tracked path continues the previous frame's solve, multipliers included: from the
    iterate and multipliers two iterations land nearer the next frame's converged image
    than two from the iterate alone."""
    cam = PRESETS["paper-sim"]
    before, after = qr_frame(250.0, 3, seed=1), qr_frame(250.0, 3, seed=2)
    prev = reconstruct(before, cam, 250.0, params=ADMMParams(iterations=20))
    target = reconstruct(after, cam, 250.0, params=ADMMParams(iterations=200, tol=0)).x
    with_state = reconstruct(
        after, cam, 250.0, params=ADMMParams(iterations=2), x0=prev.x, state=prev.state
    ).x
    x_only = reconstruct(after, cam, 250.0, params=ADMMParams(iterations=2), x0=prev.x).x
    assert np.linalg.norm(with_state - target) < np.linalg.norm(x_only - target)


def test_cached_kernels_give_the_same_bits_and_stay_in_budget():
    frame = qr_frame(250.0, 3)
    cam = PRESETS["paper-sim"]
    clear_kernel_cache()
    first = reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=5))
    again = reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=5))  # from the cache
    assert len(admm_module._kernel_cache) == 1
    spec, _ = normalise_measurement(frame)
    from fzascan.pipeline.optics import fringe_transfer_function

    unkeyed = TVDeconvolution(spec, fringe_transfer_function(cam, 250.0, shape=frame.shape), frame.shape, 0.3)
    fresh = solve_tv_admm(unkeyed, ADMMParams(iterations=5))  # built for this problem alone
    assert np.array_equal(first.x, again.x) and np.array_equal(first.x, fresh.x)
    # another penalty is another kernel; many distances never outgrow the budget
    reconstruct(frame, cam, 250.0, params=ADMMParams(iterations=1, mu=2.0))
    assert len(admm_module._kernel_cache) == 2
    for z in np.linspace(150.0, 350.0, 40):
        reconstruct(frame, cam, float(z), params=ADMMParams(iterations=0))
    held = sum(g.nbytes + k.nbytes for g, k in admm_module._kernel_cache.values())
    assert 0 < held <= KERNEL_CACHE_BYTES
    clear_kernel_cache()


def test_zero_frame_reconstructs_to_zero():
    spec, scale = normalise_measurement(np.zeros((32, 32)))
    assert scale == 0.0 and not np.any(spec)
    result = reconstruct(np.zeros((32, 32)), CAM, 200.0)
    assert np.all(result.x == 0)


@pytest.mark.parametrize(
    "kwargs", [{"beta": 0.0}, {"beta": 1.62}, {"mu": 0.0}, {"eta": -1.0}, {"tau": -0.1}, {"iterations": -1}]
)
def test_invalid_parameters(kwargs):
    with pytest.raises(ValueError):
        ADMMParams(**kwargs)


def _paper_admm(problem, params, iterations):
    """The paper's iteration written out plainly in space: q = D A x and w = D x as
    (2, rows, cols) arrays, unscaled multipliers, the x-step solved in Fourier. Returns the
    iterates; the solver (collapsed Fourier split, fused loops) must reproduce them."""
    shape, g = problem.shape, problem.transfer
    eta, mu, beta, tau = params.eta, params.mu, params.beta, params.tau
    b = np.fft.irfft2(problem.spectrum, s=shape)

    def conv(x):  # A
        return np.fft.irfft2(g * np.fft.rfft2(x), s=shape)

    diff, diff_t = forward_difference, forward_difference_adjoint  # D, D^T

    lap = laplacian_symbol(shape, np.float64)
    denom = lap * (eta * g * g + mu)
    denom[0, 0] = 1.0
    x = np.zeros(shape)
    yq = np.zeros((2, *shape))
    yw = np.zeros((2, *shape))
    q = (diff(b) + eta * diff(conv(x)) - yq) / (1 + eta)
    v = diff(x) - yw / mu
    w = np.sign(v) * np.maximum(np.abs(v) - tau / mu, 0)
    iterates = []
    for _ in range(iterations):
        num = g * np.fft.rfft2(diff_t(eta * q + yq)) + np.fft.rfft2(diff_t(mu * w + yw))
        X = num / denom
        X[0, 0] = 0.0
        x = np.fft.irfft2(X, s=shape)
        dax = diff(conv(x))
        q = (diff(b) + eta * dax - yq) / (1 + eta)
        yq = yq + beta * eta * (q - dax)
        v = diff(x) - yw / mu
        w = np.sign(v) * np.maximum(np.abs(v) - tau / mu, 0)
        yw = yw + beta * mu * (w - diff(x))
        iterates.append(x)
    return iterates


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"eta": 2.0, "beta": 1.3, "mu": 0.5}, {"eta": 0.3, "beta": 0.6, "mu": 3.0, "tau": 0.05}],
)
@pytest.mark.parametrize("shape", [(96, 96), (37, 50)])
def test_solver_reproduces_the_paper_iteration(rng, kwargs, shape):
    cam = dataclasses.replace(CAM, shape=shape)
    x_true = rng.standard_normal(shape)
    g = transfer_function(cam, 220.0, dtype=np.float64, include_dc=False) / fringe_gain(cam, 220.0)
    b = CircularConvolution(g, shape)(x_true) + 0.1 * rng.standard_normal(shape)
    params = ADMMParams(iterations=12, tol=0, **kwargs)
    problem = TVDeconvolution(np.fft.rfft2(b), g, shape, params.tau)
    result = solve_tv_admm(problem, params)
    reference = _paper_admm(problem, params, params.iterations)
    scale = np.abs(reference[-1]).max()
    np.testing.assert_allclose(result.x, reference[-1], atol=1e-9 * scale)
    # the recorded objective is the problem's objective at each iterate
    for stats, x_k in zip(result.history, reference, strict=True):
        assert stats.objective == pytest.approx(problem.objective(x_k), rel=1e-9)


def test_fused_difference_adjoint_equals_the_operator(rng):
    for shape in [(1, 1), (1, 7), (6, 1), (5, 8), (64, 33)]:
        g = rng.standard_normal((2, *shape))
        out = np.empty(shape)
        kernels.difference_adjoint(g, out)
        np.testing.assert_allclose(out, forward_difference_adjoint(g), atol=1e-12)


def test_normalising_a_spectrum_equals_normalising_the_frame():
    from fzascan.pipeline.admm import normalise_spectrum
    from fzascan.pipeline.backprop import BackPropagator

    frame = qr_frame(230.0, 2)
    a, sa = normalise_measurement(frame)
    bp = BackPropagator(frame, PRESETS["paper-sim"])
    b, sb = normalise_spectrum(bp.spectrum, bp.shape)
    assert sa == pytest.approx(sb, rel=1e-5)
    np.testing.assert_allclose(a, b, atol=1e-5 * np.abs(a).max())
    assert bp.spectrum[1, 1] != b[1, 1]  # the propagator's spectrum is left alone
