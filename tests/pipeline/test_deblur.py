"""Motion blur (pipeline/deblur.py): the blur operator, its estimate, and the solve with it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fzascan.pipeline.admm import ADMMParams, normalise_measurement
from fzascan.pipeline.deblur import (
    MIN_ANISOTROPY,
    MotionBlur,
    deblur_problem,
    estimate_motion,
    motion_transfer,
    reconstruct_deblurred,
    structure_anisotropy,
)
from fzascan.pipeline.operators import CircularConvolution, FiniteDifference, dot_test
from fzascan.pipeline.optics import PRESETS, fringe_transfer_function
from fzascan.pipeline.sim import Scene, SceneObject, render

SMALL = dataclasses.replace(PRESETS["paper-sim"], shape=(256, 256))


def _angle_error(a: float, b: float) -> float:
    d = abs(a - b) % 180.0
    return min(d, 180.0 - d)


@pytest.mark.parametrize("shape", [(1, 1), (5, 7), (16, 16), (31, 64), (64, 33)])
@pytest.mark.parametrize("length, angle", [(0.0, 0.0), (3.0, 0.0), (7.5, 37.0), (12.0, 90.0), (4.0, 200.0)])
def test_the_blur_and_its_composition_with_the_fza_pass_the_dot_test(shape, length, angle):
    blur = MotionBlur(shape, length, angle)
    cam = dataclasses.replace(SMALL, shape=shape)
    fza = CircularConvolution(fringe_transfer_function(cam, 250.0, shape=shape, dtype=np.float64), shape)
    for op in (blur, fza @ blur, FiniteDifference(shape) @ fza @ blur, blur.H):
        lhs, rhs = dot_test(op, np.random.default_rng(5))
        assert lhs == pytest.approx(rhs, rel=1e-10, abs=1e-10)


def test_the_blur_spreads_a_point_along_its_direction_and_keeps_the_mean():
    shape = (64, 64)
    point = np.zeros(shape)
    point[32, 32] = 1.0
    out = MotionBlur(shape, 16.0, 30.0)(point)
    assert out.sum() == pytest.approx(1.0, abs=1e-9)  # a box of unit area: the mean is kept
    rows, cols = np.nonzero(out > 0.02)
    # the spread points lie on the line through the point at 30 degrees (rows grow with sin)
    dr, dc = rows - 32, cols - 32
    assert np.max(np.abs(dr * math.cos(math.radians(30)) - dc * math.sin(math.radians(30)))) < 1.5
    assert np.ptp(dc) >= 12  # about 16 cos 30 = 13.9 pixels long
    np.testing.assert_allclose(MotionBlur(shape, 0.0, 30.0)(point), point, atol=1e-12)


@pytest.mark.parametrize("length, angle", [(math.nan, 0.0), (-1.0, 0.0), (3.0, math.inf)])
def test_bad_motions_are_refused(length, angle):
    with pytest.raises(ValueError, match="motion"):
        motion_transfer((8, 8), length_px=length, angle_deg=angle)


def _code_images(length_modules: float, angle_deg: float, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's pinhole image (its truth) of a code at 200 mm, still and moving."""
    obj = SceneObject(kind="qr", distance_mm=200.0, side_mm=120.0, payload="MOTION-7", version=2)
    still = Scene(camera=SMALL, objects=(obj,), seed=seed)
    blur = {"name": "motion_blur", "length_modules": length_modules, "angle_deg": angle_deg}
    moving = dataclasses.replace(still, effects=(blur,))
    return render(still)[1]["object_image"], render(moving)[1]["object_image"]


def _module_px() -> float:
    return 120.0 * SMALL.image_scale(200.0) / SMALL.pitch_mm / (4 * 2 + 17 + 8)


@pytest.mark.parametrize("angle", [0.0, 33.0, 120.0, 250.0])
def test_the_operator_blurs_as_the_simulator_moves(angle):
    still, moving = _code_images(2.0, angle)
    # the simulator's motion angle is in the scene (x right, y up, mirrored by the pinhole):
    # on the sensor grid the motion runs at 180 - angle from the column axis
    ours = MotionBlur(still.shape, 2.0 * _module_px(), 180.0 - angle)(still)
    assert np.abs(ours - moving).mean() < 0.1 * np.abs(still - moving).mean()


@pytest.mark.parametrize("modules, angle", [(2.0, 33.0), (2.0, 120.0), (1.5, 250.0), (2.0, 160.0)])
def test_the_estimate_finds_the_motion_of_a_blurred_code(modules, angle):
    _, moving = _code_images(modules, angle)
    estimate = estimate_motion(moving)
    assert estimate is not None and estimate.anisotropy > MIN_ANISOTROPY
    length, found = estimate.motions[0]
    assert length == pytest.approx(modules * _module_px(), rel=0.15)
    assert _angle_error(found, 180.0 - angle) < 10.0
    assert estimate.to_dict()["motions"][0][0] == round(length, 1)


@pytest.mark.parametrize("rotation", [0.0, 30.0])
def test_a_still_code_shows_no_motion(rotation):
    obj = SceneObject(
        kind="qr", distance_mm=200.0, side_mm=120.0, payload="STILL", version=3, rotation_deg=rotation
    )
    image = render(Scene(camera=SMALL, objects=(obj,), seed=1))[1]["object_image"]
    assert structure_anisotropy(image)[1] < 0.1
    assert estimate_motion(image) is None


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((64, 64)),
        np.full((64, 64), 5.0),
        np.zeros((8, 8)),
        np.full((64, 64), np.nan),
        np.ones((64, 3)),
        np.zeros(10),
        np.tile(np.arange(65.0), (33, 1)),  # a ramp: every gradient along the columns
    ],
)
def test_degenerate_images_give_a_defined_estimate(image):
    estimate = estimate_motion(image)
    assert estimate is None or (
        all(math.isfinite(v) for m in estimate.motions for v in m) and math.isfinite(estimate.anisotropy)
    )
    angle, anisotropy = structure_anisotropy(image if image.ndim == 2 else image[None, :])
    assert math.isfinite(angle) and math.isfinite(anisotropy)


def test_the_deblurred_solve_brings_back_what_the_motion_smoothed():
    """Noise-free frame of a moving code on the small grid: ADMM with the blur in its model
    gives an image closer to the still code than ADMM without it, and stays finite."""
    obj = SceneObject(kind="qr", distance_mm=200.0, side_mm=120.0, payload="MOTION-7", version=2)
    blur = {"name": "motion_blur", "length_modules": 2.0, "angle_deg": 33.0}
    frame, _ = render(Scene(camera=SMALL, objects=(obj,), effects=(blur,), seed=3))
    still = render(Scene(camera=SMALL, objects=(obj,), seed=3))[1]["object_image"]
    spectrum, _ = normalise_measurement(frame)
    params = ADMMParams(tau=0.03, iterations=40)
    length = 2.0 * _module_px()

    def score(x: np.ndarray) -> float:
        """Correlation of the image's edges with the still code's (what the motion smooths)."""
        a, b = np.gradient(x), np.gradient(still)
        num = sum(float(np.vdot(u, v)) for u, v in zip(a, b, strict=True))
        return num / math.sqrt(sum(float(np.vdot(u, u)) for u in a) * sum(float(np.vdot(v, v)) for v in b))

    plain = reconstruct_deblurred(
        spectrum, SMALL, distance_mm=200.0, length_px=0.0, angle_deg=0.0, params=params
    ).x
    deblurred = reconstruct_deblurred(
        spectrum, SMALL, distance_mm=200.0, length_px=length, angle_deg=147.0, params=params
    ).x
    assert np.all(np.isfinite(deblurred))
    assert score(deblurred) > score(plain) + 0.05
    with pytest.raises(ValueError, match="does not fit"):
        deblur_problem(
            spectrum[:, :-1], SMALL, distance_mm=200.0, length_px=length, angle_deg=147.0, tau=0.03
        )
