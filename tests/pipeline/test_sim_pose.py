"""Posed objects in the simulator: in-plane rotation, tilt (strips at their own distances),
partial field of view, motion during the exposure. Each changes only what it should."""

import math

import numpy as np
import pytest

from fzascan.pipeline.optics import CameraModel
from fzascan.pipeline.sim import Scene, SceneObject, render, render_clean
from fzascan.pipeline.sim.render import (
    STRIP_SCALE_TOLERANCE_PX,
    SUPERSAMPLE,
    in_view_fraction,
    object_strips,
    pinhole_image,
    strip_count,
)

SMALL = {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [160, 160]}


def scene(effects=(), camera=None, **obj):
    o = {"kind": "qr", "payload": "POSE", "version": 1, "ecc": "L", "side_mm": 100, "distance_mm": 250}
    o.update(obj)
    return Scene.from_dict({"camera": camera or SMALL, "objects": [o], "effects": list(effects), "seed": 5})


# -- in-plane rotation ---------------------------------------------------------------------
def test_rotation_by_zero_and_full_turns_is_no_rotation_bit_for_bit():
    base, truth = render(scene([{"name": "binary_mask"}, {"name": "gaussian_noise", "snr_db": 20}]))
    for angle in (0.0, 360.0, -720.0):
        frame, t = render(
            scene([{"name": "binary_mask"}, {"name": "gaussian_noise", "snr_db": 20}], rotation_deg=angle)
        )
        np.testing.assert_array_equal(frame, base)
        np.testing.assert_array_equal(t["object_image"], truth["object_image"])


@pytest.mark.parametrize("angle, turns", [(90.0, 1), (180.0, 2), (-90.0, 3), (450.0, 1)])
def test_rotation_by_quarter_turns_is_rot90_of_the_object_image(angle, turns):
    _, truth = render_clean(scene())
    _, turned = render_clean(scene(rotation_deg=angle))
    np.testing.assert_allclose(turned, np.rot90(truth, turns), rtol=0, atol=1e-12)
    assert not np.allclose(turned, truth)  # the code is not symmetric


def test_the_ray_traced_raster_agrees_with_the_exact_one():
    # an angle a hair off 90 degrees takes the ray tracer; 90 the exact box integration
    _, exact = render_clean(scene(rotation_deg=90.0))
    _, traced = render_clean(scene(rotation_deg=90.0 + 1e-7))
    # an axis-aligned edge through a pixel is its worst case: 1/(2S) per axis, two axes at a corner
    assert np.abs(traced - exact).max() <= 1.0 / SUPERSAMPLE + 1e-9
    assert traced.sum() == pytest.approx(exact.sum(), rel=5e-3)
    frame_exact, _ = render_clean(scene(rotation_deg=90.0))
    frame_traced, _ = render_clean(scene(rotation_deg=90.0 + 1e-7))
    assert np.abs(frame_traced - frame_exact).max() <= 5e-3 * np.abs(frame_exact).max()


def test_rotation_keeps_the_area_and_turns_the_outline():
    ones = SceneObject(kind="image", distance_mm=250.0, side_mm=100.0, image=np.ones((20, 20)))
    cam = CameraModel.from_dict(SMALL)
    flat = pinhole_image(ones, cam, margin=0)
    turned = pinhole_image(SceneObject(**{**ones.__dict__, "rotation_deg": 45.0}), cam, margin=0)
    assert turned.sum() == pytest.approx(flat.sum(), rel=2e-3)  # 1 mm on the sensor, squared
    cols = np.flatnonzero(turned.sum(axis=0) > 0)
    assert (cols[-1] - cols[0] + 1) == pytest.approx(100 * math.sqrt(2), abs=2)  # the diagonal
    assert turned[80, 80] == pytest.approx(1.0) and turned[80 - 60, 80 - 60] == 0.0  # corner cut


# -- tilt ----------------------------------------------------------------------------------
def test_tilt_zero_is_the_plain_render_bit_for_bit():
    effects = [{"name": "finite_aperture", "radius_mm": 0.6}, {"name": "quantize", "bits": 8}]
    base, _ = render(scene(effects))
    tilted, _ = render(scene(effects, tilt_deg=0.0, tilt_axis_deg=37.0))
    np.testing.assert_array_equal(tilted, base)


def test_tilted_strips_sit_at_the_distances_the_geometry_gives():
    # axis along x: a row of the code at offset v from the centre is at depth z0 + v sin(t),
    # lateral y = v cos(t); on the sensor at row position y_s = -y d / z
    z0, tilt, side = 250.0, 40.0, 100.0
    obj = SceneObject(
        kind="qr", payload="POSE", version=1, ecc="L", side_mm=side, distance_mm=z0, tilt_deg=tilt
    )
    cam = CameraModel.from_dict(SMALL)
    strips = object_strips(obj, cam, margin=0)
    s, c = math.sin(math.radians(tilt)), math.cos(math.radians(tilt))
    z_near, z_far = z0 - 0.5 * side * s, z0 + 0.5 * side * s
    n = len(strips)
    assert n == strip_count(z_near, z_far_mm=z_far, camera=cam, margin=0) > 1
    half = 0.5 * (z_far - z_near) / n
    np.testing.assert_allclose([z for z, _ in strips], z_near + half * (2 * np.arange(n) + 1), rtol=1e-12)
    # the strips are thin enough: their zone-plate scale error at the farthest offset
    r_max = 0.01 * math.hypot(160, 160)
    assert r_max * 2.5 * half / (z_near * (z_near + 2.5)) <= STRIP_SCALE_TOLERANCE_PX * 0.01
    # each strip's light lies on the rows whose points have that strip's depth
    y_s = (np.arange(160) - 80 + 0.5) * 0.01  # row centres on the sensor
    v = -y_s * z0 / (2.5 * c + y_s * s)  # solve y_s = -(v c) d / (z0 + v s)
    depth = z0 + v * s
    row_depth_step = np.abs(np.gradient(depth))
    for z, img in strips:
        rows = np.flatnonzero(img.sum(axis=1) > 1e-12)
        assert rows.size
        assert np.all(depth[rows] >= z - half - row_depth_step[rows] - 1e-9)
        assert np.all(depth[rows] <= z + half + row_depth_step[rows] + 1e-9)
    # and together they are the whole pinhole image
    np.testing.assert_allclose(sum(img for _, img in strips), pinhole_image(obj, cam, margin=0), atol=1e-12)


def test_a_tilted_code_is_foreshortened_in_perspective():
    z0, tilt, side = 250.0, 30.0, 100.0
    _, truth = render_clean(scene(tilt_deg=tilt, side_mm=side, distance_mm=z0))
    s, c = math.sin(math.radians(tilt)), math.cos(math.radians(tilt))
    # near edge (v = -side/2) nearer and lower on the sensor (the pinhole inverts), far edge farther
    near_y = 0.5 * side * c * 2.5 / (z0 - 0.5 * side * s)
    far_y = -0.5 * side * c * 2.5 / (z0 + 0.5 * side * s)
    rows = np.flatnonzero(truth.sum(axis=1) > 0.5)  # rows mostly covered (the quiet zone is white)
    assert (rows[0] - 80) * 0.01 == pytest.approx(far_y, abs=0.015)
    assert (rows[-1] + 1 - 80) * 0.01 == pytest.approx(near_y, abs=0.015)
    # widths: the near edge is magnified more than the far one
    width = lambda r: np.count_nonzero(truth[r] > 0.5) * 0.01  # noqa: E731
    assert width(rows[-1] - 1) == pytest.approx(side * 2.5 / (z0 - 0.5 * side * s), abs=0.03)
    assert width(rows[0] + 1) == pytest.approx(side * 2.5 / (z0 + 0.5 * side * s), abs=0.03)


def test_a_tilted_object_casts_each_point_shadow_at_its_own_distance():
    # two bright cells of a tilted image: the frame is the two points' shadows, each at the
    # depth of its point, and clearly not both at the centre's distance
    image = np.zeros((201, 201))
    image[20, 100] = image[180, 100] = 1.0  # v = -80 and +80 mm on a 201 mm object
    z0, tilt = 250.0, 40.0
    s, c = math.sin(math.radians(tilt)), math.cos(math.radians(tilt))
    tilted = Scene(
        camera=CameraModel.from_dict(SMALL),
        objects=(SceneObject(kind="image", distance_mm=z0, side_mm=201.0, image=image, tilt_deg=tilt),),
    )
    frame, _ = render_clean(tilted)

    def points(depths):
        return Scene(
            camera=CameraModel.from_dict(SMALL),
            objects=tuple(
                SceneObject(
                    kind="image", distance_mm=z, side_mm=1.0, image=np.ones((1, 1)), center_mm=(0.0, v * c)
                )
                for v, z in zip((-80.0, 80.0), depths, strict=True)
            ),
        )

    right, _ = render_clean(points((z0 - 80 * s, z0 + 80 * s)))
    flat, _ = render_clean(points((z0, z0)))
    corr = lambda a, b: np.corrcoef(a.ravel(), b.ravel())[0, 1]  # noqa: E731
    assert corr(frame, right) > 0.98
    assert corr(frame, right) > corr(frame, flat) + 0.05


def test_pose_validation_and_round_trip():
    with pytest.raises(ValueError, match="tilt_deg must be a number in"):
        scene(tilt_deg=85.0)
    with pytest.raises(ValueError, match="reaches .* towards the camera"):
        scene(tilt_deg=60.0, distance_mm=40.0)
    with pytest.raises(ValueError, match="rotation_deg must be a number"):
        scene(rotation_deg="a lot")
    s = scene(rotation_deg=12.5, tilt_deg=20.0, tilt_axis_deg=-30.0)
    d = s.to_dict()["objects"][0]
    assert (d["rotation_deg"], d["tilt_deg"], d["tilt_axis_deg"]) == (12.5, 20.0, -30.0)
    assert "rotation_deg" not in scene().to_dict()["objects"][0]  # only what a scene names


# -- partial field of view ------------------------------------------------------------------
def test_a_code_partly_outside_the_view_is_cropped_flagged_and_still_casts_its_shadow():
    # 100 mm code at 250 mm: 100 px on a 160 px sensor; centred 60 px right: 30 px outside
    obj = {"center_mm": [-60 * 250 / 2.5 * 0.01, 0.0]}  # scene x is mirrored on the sensor
    frame, truth = render(scene(**obj))
    record = truth["objects"][0]
    assert record["partial_view"] and record["in_view_fraction"] == pytest.approx(0.7, abs=1e-9)
    lit = np.flatnonzero(truth["object_image"].sum(axis=0) > 1e-6)
    assert (lit[0], lit[-1]) == (80 + 60 - 50, 159)  # the 30 px beyond the edge are not in view
    # the part outside still shadows the sensor: the frame is the central part of a larger sensor's
    big, _ = render(scene(camera=dict(SMALL, shape=[480, 480]), **obj))
    np.testing.assert_allclose(frame, big[160:320, 160:320], rtol=1e-9, atol=1e-9 * np.abs(big).max())
    _, t_inside = render(scene())
    assert not t_inside["objects"][0]["partial_view"] and t_inside["objects"][0]["in_view_fraction"] == 1.0


def test_in_view_fraction_of_a_tilted_and_of_an_unseen_code():
    cam = CameraModel.from_dict(SMALL)
    far_away = SceneObject(kind="qr", payload="X", side_mm=100, distance_mm=250, center_mm=(150.0, 0.0))
    assert in_view_fraction(far_away, cam) == 0.0
    tilted = SceneObject(kind="qr", payload="X", side_mm=100, distance_mm=250, tilt_deg=30.0)
    assert in_view_fraction(tilted, cam) == 1.0
    with pytest.raises(ValueError, match="beyond the sensor's edge"):
        render(scene(center_mm=[400.0, 0.0]))


# -- motion --------------------------------------------------------------------------------
def test_motion_blur_in_modules_is_the_module_length_and_conserves_the_light():
    _, truth = render_clean(scene())
    _, by_modules = render_clean(scene([{"name": "motion_blur", "length_modules": 2.0}]))
    module_mm = 100.0 / 29  # version 1 with its quiet zone
    _, by_mm = render_clean(scene([{"name": "motion_blur", "length_mm": 2 * module_mm}]))
    np.testing.assert_allclose(by_modules, by_mm, rtol=1e-12, atol=1e-12)
    assert by_modules.sum() == pytest.approx(truth.sum(), rel=1e-12)
    np.testing.assert_allclose(by_modules.sum(axis=1), truth.sum(axis=1), rtol=1e-9, atol=1e-9)


def test_motion_blur_is_a_box_of_the_motion_length():
    # a one-pixel-wide bright line moving L pixels across: its profile is the line's box,
    # the pixel's box and a box of L convolved, variance (1 + 1 + L^2) / 12 (an average that
    # counts both ends of the motion fully, or interpolates shifted pixels, comes out wider:
    # the former implementation gave about (2 + 8^2) / 12 here)
    line = np.zeros((9, 101))
    line[:, 50] = 1.0
    obj = SceneObject(kind="image", distance_mm=250.0, side_mm=101.0, image=line)  # 1 px cells
    length_px = 7.0
    s = Scene(
        camera=CameraModel.from_dict(SMALL),
        objects=(obj,),
        effects=({"name": "motion_blur", "length_mm": length_px * 250 / 2.5 * 0.01},),
    )
    _, img = render_clean(s)
    profile = img.sum(axis=0)
    x = np.arange(profile.size)
    mean = (profile * x).sum() / profile.sum()
    var = (profile * (x - mean) ** 2).sum() / profile.sum()
    assert var == pytest.approx((2 + length_px**2) / 12, rel=0.005)


def test_a_rotated_moving_code_conserves_the_light_of_the_rotated_one():
    _, still = render_clean(scene(rotation_deg=30.0))
    _, moving = render_clean(
        scene([{"name": "motion_blur", "length_modules": 1.0, "angle_deg": 30}], rotation_deg=30.0)
    )
    assert moving.sum() == pytest.approx(still.sum(), rel=2e-3)
    assert np.abs(np.diff(moving, axis=1)).sum() < np.abs(np.diff(still, axis=1)).sum()


@pytest.mark.parametrize(
    "effect, message",
    [
        ({"name": "motion_blur", "length_mm": 1.0, "length_modules": 1.0}, "takes one parameter of"),
        ({"name": "motion_blur", "angle_deg": 3.0}, "needs parameter 'length_mm' or 'length_modules'"),
        ({"name": "motion_blur", "length_modules": -1.0}, "'length_modules' must be a number >= 0"),
    ],
)
def test_bad_motion_blur(effect, message):
    with pytest.raises(ValueError, match=message):
        scene([effect])


def test_a_turned_code_on_a_monitor_keeps_its_pixels():
    # the ray tracer's monitor pixels (lit part, cell under the pixel centre) against the exact
    # raster's, a hair off 90 degrees
    shown = [{"name": "display_pixels", "pitch_mm": 0.5, "fill": 0.64}]
    _, exact = render_clean(scene(shown, rotation_deg=90.0))
    _, traced = render_clean(scene(shown, rotation_deg=90.0 + 1e-7))
    assert traced.sum() == pytest.approx(exact.sum(), rel=1e-3)  # the fill's dimming, not aliased
    assert np.abs(traced - exact).mean() < 1e-3 * exact.mean()
    # the lit squares are resolved where the monitor's pixels are coarse
    _, coarse = render_clean(
        scene([{"name": "display_pixels", "pitch_mm": 2.0, "fill": 0.5}], rotation_deg=30.0)
    )
    _, plain = render_clean(scene(rotation_deg=30.0))
    assert coarse.sum() == pytest.approx(0.5 * plain.sum(), rel=0.02)
