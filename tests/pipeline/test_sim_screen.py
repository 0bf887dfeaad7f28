"""The ``screen`` effect: a code on a self-lit display in a lit room, with a lamp's glare on
its glass. Each part changes what it should (the display's light, the room's, the exposure
reference, the spot), a scene without it renders as before, bad parameters are refused by
name, and a real scan reads a bright screen and a screen with a glare spot."""

import math

import numpy as np
import pytest

from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import Scene, SceneObject, render, render_clean
from fzascan.pipeline.sim.effects import apply_frame_effects, object_config, optics_config
from fzascan.pipeline.sim.render import (
    _margin,
    glare_strips,
    object_strips,
    shadow_convolution,
    viewing_cosine,
)

SMALL = {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [128, 128]}
FILL = 0.7


def scene(effects=(), camera=None, **obj):
    o = {"kind": "qr", "payload": "E", "version": 1, "ecc": "L", "side_mm": 60, "distance_mm": 250}
    o.update(obj)
    return Scene.from_dict({"camera": camera or SMALL, "objects": [o], "effects": list(effects), "seed": 11})


def screen(**params):
    return {"name": "screen", "fill": FILL, **params}


def test_brightness_scales_the_codes_light_and_not_the_rooms():
    bright, t1 = render(scene([screen(brightness=1.0, room_light=0.8)]))
    dim, t2 = render(scene([screen(brightness=0.2, room_light=0.8)]))
    room = t1["screen"]["room_light"]
    assert t2["screen"]["room_light"] == pytest.approx(room, rel=1e-12)
    assert room == pytest.approx(0.8 * float(np.mean(bright - room)), rel=1e-12)
    # the code's light scales with the backlight, the room's stays
    np.testing.assert_allclose(dim - 0.2 * bright, 0.8 * room, rtol=1e-9)
    np.testing.assert_allclose(t2["object_image"], 0.2 * t1["object_image"], rtol=1e-12, atol=1e-15)
    # the exposure is set once, for the full-brightness screen in the room
    assert t1["screen"]["full_scale"] == pytest.approx(float(bright.max()), rel=1e-12)
    assert t2["screen"]["full_scale"] == pytest.approx(t1["screen"]["full_scale"], rel=1e-12)


def test_white_is_the_backlight_through_the_grid_and_black_its_leak():
    """An image object of a white and a black half: the pinhole image's white is brightness x
    fill (the grid's lit share), its black that times the black level."""
    obj = SceneObject(kind="image", distance_mm=250.0, side_mm=60.0, image=np.array([[1.0, 0.0]]))
    s = Scene(
        camera=scene().camera,
        objects=(obj,),
        effects=(screen(brightness=0.4, black_level=0.05, pitch_mm=0.02),),
    )
    _, truth = render_clean(s)
    # the object spans 60 mm x 2.5 / 250 = 0.6 mm = 60 px, centred, inverted by the pinhole
    white, black = truth[50:78, 66:92], truth[50:78, 36:62]
    assert white.mean() == pytest.approx(0.4 * FILL, rel=0.02)
    assert black.mean() == pytest.approx(0.4 * FILL * 0.05, rel=0.02)


def test_black_rises_off_axis_with_the_viewing_angle():
    on_axis = SceneObject(kind="qr", distance_mm=200.0, side_mm=50.0, payload="E")
    tilted = SceneObject(
        kind="qr", distance_mm=200.0, side_mm=50.0, payload="E", tilt_deg=30.0, tilt_axis_deg=40
    )
    aside = SceneObject(kind="qr", distance_mm=200.0, side_mm=50.0, payload="E", center_mm=(150.0, 0.0))
    assert viewing_cosine(on_axis) == pytest.approx(1.0)
    assert viewing_cosine(tilted) == pytest.approx(math.cos(math.radians(30.0)))
    assert viewing_cosine(aside) == pytest.approx(0.8)
    cfg = object_config([screen(black_level=0.003, black_rise=0.02)]).screen
    assert cfg is not None
    assert cfg.black_at(1.0) == pytest.approx(0.003)
    assert cfg.black_at(0.8) == pytest.approx(0.003 + 0.02 * 0.36)
    _, t = render(scene([screen(black_level=0.003, black_rise=0.02)], tilt_deg=30.0))
    assert t["objects"][0]["viewing_angle_deg"] == pytest.approx(30.0)


def _glare_image(effects, **obj):
    """The glare's part of the pinhole image: the render's less the same one without glare."""
    _, with_glare = render_clean(scene(effects, **obj))
    plain = [{**e, "glare_area": 0.0} for e in effects]
    _, without = render_clean(scene(plain, **obj))
    return with_glare - without


def test_glare_is_a_spot_of_the_stated_area_intensity_and_place():
    effects = [screen(brightness=0.5, glare_area=0.1, glare_center=[0.2, -0.1], glare_intensity=1.5)]
    spot = _glare_image(effects)
    # the spot's peak: 1.5 x the full-brightness white's light (the grid's lit share)
    assert spot.max() == pytest.approx(1.5 * FILL, rel=0.02)
    # its half-maximum contour encloses 10 % of the code: 0.1 x (60 px)^2
    assert np.count_nonzero(spot >= 0.5 * spot.max()) == pytest.approx(0.1 * 60 * 60, rel=0.05)
    # at the stated place: 0.2 of the width right and 0.1 up, inverted on the sensor
    r, c = np.unravel_index(np.argmax(spot), spot.shape)
    assert (r - 63.5, c - 63.5) == pytest.approx((0.1 * 60, -0.2 * 60), abs=1.0)
    # reflected room light: the backlight does not dim it
    brighter = _glare_image([{**effects[0], "brightness": 1.0}])
    np.testing.assert_allclose(brighter, spot, atol=1e-12)


def test_glare_stays_on_the_same_modules_whatever_the_pose():
    """A code turned by 90 degrees is rendered exactly; turned a hair more, it is ray-traced:
    the two spots agree, so the spot's place follows the code's own axes."""
    effects = [screen(glare_area=0.08, glare_center=[0.25, 0.1])]
    exact = _glare_image(effects, rotation_deg=90.0)
    traced = _glare_image(effects, rotation_deg=90.001)
    assert np.abs(traced - exact).max() < 1e-3 * exact.max()
    upright = _glare_image(effects)
    assert np.abs(np.rot90(upright) - exact).max() < 1e-9 * exact.max() + 1e-12


def test_glare_adds_its_light_to_the_frame_and_the_ideal_image():
    plain, tp = render(scene([screen(brightness=0.5)]))
    glare, tg = render(scene([screen(brightness=0.5, glare_area=0.1)]))
    assert glare.mean() > plain.mean()
    # the exposure reference is the glare-free full-brightness frame's: the glare adds above it
    assert tg["screen"]["full_scale"] == pytest.approx(tp["screen"]["full_scale"], rel=1e-12)
    assert tg["object_image"].sum() > tp["object_image"].sum()


def test_a_dim_screen_gets_fewer_codes_and_photons_from_a_fixed_exposure():
    adc = [{"name": "quantize", "bits": 12}]
    bright, _ = render(scene([screen(brightness=1.0, room_light=0.0), *adc]))
    dim, _ = render(scene([screen(brightness=0.25, room_light=0.0), *adc]))
    assert bright.max() == pytest.approx(0.9 * 4095, abs=1)
    assert dim.max() == pytest.approx(0.25 * 0.9 * 4095, abs=1)
    # shot noise of the fixed budget: variance signal x full scale / photons
    effects = [screen(brightness=0.25), {"name": "shot_noise", "photons": 1e4}]
    clean, _ = render(scene(effects[:1]))
    noisy, truth = render(scene(effects))
    expected = float(np.mean(clean)) * truth["screen"]["full_scale"] / 1e4
    assert np.var(noisy - clean) == pytest.approx(expected, rel=0.05)


def test_without_the_screen_the_render_is_the_objects_shadow_as_before():
    """No screen: the frame is the sum of the objects' strips convolved with the shadow, then
    the frame effects, bit for bit, and the truth says nothing of a screen."""
    effects = [{"name": "display_pixels", "pitch_mm": 0.25}, {"name": "shot_noise", "photons": 1e5}]
    for pose in ({}, {"tilt_deg": 20.0, "tilt_axis_deg": 30.0}):
        s = scene(effects, **pose)
        frame, truth = render(s)
        ocfg, ocfg_obj = optics_config(s.effects), object_config(s.effects)
        assert ocfg_obj.screen is None
        margin = _margin(s, s.camera, ocfg_obj=ocfg_obj, mask_centre_mm=ocfg.mask_offset_mm)
        obj = s.objects[0]
        assert (
            glare_strips(obj, s.camera, margin=margin, mask_centre_mm=ocfg.mask_offset_mm, ocfg=ocfg_obj)
            == []
        )
        clean = np.zeros((128, 128))
        for distance, img in object_strips(
            obj, s.camera, margin=margin, mask_centre_mm=ocfg.mask_offset_mm, ocfg=ocfg_obj
        ):
            clean += shadow_convolution(img, s.camera, distance, margin=margin, ocfg=ocfg)
        ctx = {"camera": s.camera, "mask_distance_mm": 2.5, "mask_offset_mm": (0.0, 0.0)}
        ctx.update(frame_index=0, drift_seed=s.seed)
        expected = apply_frame_effects(clean, s.effects, rng=np.random.default_rng([s.seed, 0]), ctx=ctx)
        np.testing.assert_array_equal(frame, expected)
        assert "screen" not in truth and "viewing_angle_deg" not in truth["objects"][0]


@pytest.mark.parametrize(
    "params, message",
    [
        ({"brightness": 0}, "'brightness' must be in \\(0, 1\\]"),
        ({"brightness": 1.5}, "'brightness'"),
        ({"black_level": 1.0}, "'black_level' must be in \\[0, 1\\)"),
        ({"black_rise": -0.1}, "'black_rise'"),
        ({"black_level": 0.5, "black_rise": 0.6}, "'black_level' and 'black_rise'"),
        ({"pitch_mm": 0}, "'pitch_mm' must be a positive number"),
        ({"fill": 1.2}, "'fill'"),
        ({"room_light": -1}, "'room_light' must be a number >= 0"),
        ({"glare_area": 1.5}, "'glare_area' must be in \\[0, 1\\]"),
        ({"glare_center": [0.7, 0.0]}, "'glare_center' must be \\[u, v\\]"),
        ({"glare_center": [0.1]}, "'glare_center'"),
        ({"glare_intensity": 0}, "'glare_intensity' must be a positive number"),
        ({"brightnes": 0.5}, "unknown parameters: brightnes"),
    ],
)
def test_bad_screen_parameters_are_named(params, message):
    with pytest.raises(ValueError, match=message):
        scene([{"name": "screen", **params}])


def test_screen_and_display_pixels_are_not_both_named():
    with pytest.raises(ValueError, match="'screen' and 'display_pixels'"):
        scene([{"name": "display_pixels", "pitch_mm": 0.1}, {"name": "screen"}])


# -- real scans: a phone's 50 mm code at a kiosk's distance, paper-sim, 12-bit ------------
def _phone_scan(screen_effect, photons):
    obj = SceneObject(kind="qr", distance_mm=120.0, side_mm=50.0, payload="PAY-0042", version=2, ecc="M")
    effects = (screen_effect, {"name": "shot_noise", "photons": photons}, {"name": "quantize", "bits": 12})
    frame, _ = render(Scene(camera=PRESETS["paper-sim"], objects=(obj,), effects=effects, seed=5))
    return scan(frame, PRESETS["paper-sim"], ScanOptions(keep_images=False))


def test_a_bright_screen_reads():
    result = _phone_scan({"name": "screen", "brightness": 1.0}, photons=1e7)
    assert [c.text for c in result.codes] == ["PAY-0042"]
    assert result.distance_mm == pytest.approx(120.0, rel=0.02)


def test_a_screen_with_a_glare_spot_over_a_tenth_of_the_code_reads():
    glare = {"name": "screen", "brightness": 0.5, "glare_area": 0.1, "glare_center": [-0.15, 0.1]}
    result = _phone_scan(glare, photons=1e7)
    assert [c.text for c in result.codes] == ["PAY-0042"]
    assert result.distance_mm == pytest.approx(120.0, rel=0.02)
