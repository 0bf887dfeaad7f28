"""Each simulator effect changes what it should and leaves the rest alone."""

import math

import numpy as np
import pytest

from fzascan.pipeline.optics import CameraModel
from fzascan.pipeline.sim import EFFECTS, Scene, SceneObject, render, render_clean
from fzascan.pipeline.sim.render import chirp_vector

SMALL = {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [128, 128]}


def scene(effects=(), camera=None, **obj):
    o = {"kind": "qr", "payload": "E", "version": 1, "ecc": "L", "side_mm": 60, "distance_mm": 250}
    o.update(obj)
    return Scene.from_dict({"camera": camera or SMALL, "objects": [o], "effects": list(effects), "seed": 11})


def point_scene(effects=()):
    """A 1 mm bright square at 250 mm, one pixel on the sensor: the frame is the shadow."""
    obj = SceneObject(kind="image", distance_mm=250.0, side_mm=1.0, image=np.ones((1, 1)))
    return Scene(camera=CameraModel.from_dict(SMALL), objects=(obj,), effects=tuple(effects), seed=3)


def test_every_effect_has_a_doc_and_a_stage():
    assert {e.stage for e in EFFECTS.values()} == {"optics", "object", "frame"}
    for name, effect in EFFECTS.items():
        assert effect.doc, name


def test_unnamed_effects_cost_nothing(monkeypatch):
    """Every effect wrapped to say it was called (and then do its work): a scene naming none
    calls none; the positive control, a scene naming one of each stage, calls exactly those."""
    called = []

    def counted(name, fn):
        def run(*a, **k):
            called.append(name)
            return fn(*a, **k)

        return run

    for name, spec in list(EFFECTS.items()):
        monkeypatch.setitem(
            EFFECTS, name, type(spec)(spec.stage, counted(name, spec.fn), spec.params, spec.doc)
        )
    plain, _ = render(scene())
    assert called == []
    named = [
        {"name": "finite_aperture", "radius_mm": 0.5},
        {"name": "motion_blur", "length_modules": 1.0},
        {"name": "gaussian_noise", "snr_db": 20},
    ]
    assert {EFFECTS[e["name"]].stage for e in named} == {"optics", "object", "frame"}
    affected, _ = render(scene(named))
    assert set(called) == {e["name"] for e in named}  # each named one, and no other
    assert not np.array_equal(plain, affected)  # and their work was done


def test_binary_mask_is_the_square_wave_shadow():
    clean, _ = render_clean(point_scene())
    binary, _ = render_clean(point_scene([{"name": "binary_mask", "harmonics": 25}]))
    cam = CameraModel.from_dict(SMALL)
    a2 = cam.shadow_zone_radius_mm(250.0) ** 2
    y = (np.arange(128) - 64 + 0.5) * 0.01
    r2 = y[:, None] ** 2 + y[None, :] ** 2
    ideal = 0.5 + 0.5 * np.sign(np.cos(np.pi * r2 / a2))
    central = r2 < 0.3**2  # where the harmonics are sampled
    norm = lambda f: f / f.max()  # noqa: E731
    assert np.corrcoef(norm(binary)[central], ideal[central])[0, 1] > 0.9
    assert (
        np.corrcoef(norm(clean)[central], ideal[central])[0, 1]
        < np.corrcoef(norm(binary)[central], ideal[central])[0, 1]
    )
    assert binary.sum() == pytest.approx(clean.sum(), rel=0.02)  # same mean transmission


def test_finite_aperture_darkens_outside_the_shadow_of_the_mask():
    frame, _ = render_clean(point_scene([{"name": "finite_aperture", "radius_mm": 0.2}]))
    cam = CameraModel.from_dict(SMALL)
    radius = 0.2 * cam.magnification(250.0)
    y = (np.arange(128) - 64 + 0.5) * 0.01
    r = np.hypot(y[:, None], y[None, :])
    assert np.all(np.abs(frame[r > radius + 0.03]) < 1e-9)
    assert frame[r < radius - 0.03].min() >= 0 and frame[r < radius - 0.03].max() > 0.5


def test_broadband_lowers_fringe_contrast_but_not_the_light():
    clean, _ = render_clean(scene())
    band, _ = render_clean(scene([{"name": "broadband", "band_nm": [440, 700]}]))
    assert band.mean() == pytest.approx(clean.mean(), rel=0.02)
    assert np.std(band) < np.std(clean)


@pytest.mark.parametrize(("distance_mm", "side_mm"), [(150, 60), (250, 60), (350, 100)])
def test_broadband_frame_edges_are_what_a_larger_sensor_sees_there(distance_mm, side_mm):
    """A frame equals the centre of the frame of a sensor twice its size (same pitch, same
    optical axis), at the edges too: the band's blur is applied to the shadow cast on the
    sensor and a margin, not to a kernel cut at its grid's edge (whose cut rang into the
    frame's edges by a quarter to a third of the frame's spread here)."""
    effects = [{"name": "binary_mask"}, {"name": "broadband", "band_nm": [440, 700]}]
    big_camera = {**SMALL, "shape": [256, 256]}
    small, _ = render_clean(scene(effects, distance_mm=distance_mm, side_mm=side_mm))
    big, _ = render_clean(scene(effects, camera=big_camera, distance_mm=distance_mm, side_mm=side_mm))
    assert np.abs(small - big[64:192, 64:192]).max() < 0.01 * np.std(small)


def test_pixel_integration_averages_the_chirp_over_the_pixel():
    offsets = np.array([0.0, 0.05, 0.2])
    a2 = 0.09
    exact = [
        np.mean(np.exp(1j * np.pi * np.linspace(o - 0.005, o + 0.005, 20001) ** 2 / a2)) for o in offsets
    ]
    np.testing.assert_allclose(chirp_vector(offsets, a2, 0.01), exact, atol=1e-6)
    clean, _ = render_clean(scene())
    integ, _ = render_clean(scene([{"name": "pixel_integration"}]))
    assert integ.mean() == pytest.approx(clean.mean(), rel=1e-3)
    assert np.std(integ) <= np.std(clean)


def test_mask_shift_moves_the_whole_frame():
    cam = CameraModel.from_dict(SMALL)
    m = cam.magnification(250.0)
    shift = 3 * 0.01 / m  # three pixels on the sensor after magnification
    base, _ = render_clean(scene())
    moved, _ = render_clean(scene([{"name": "mask_misalignment", "shift_mm": [shift, 0.0]}]))
    np.testing.assert_allclose(moved[:, 10:-10], base[:, 7:-13], rtol=1e-6, atol=1e-6 * base.max())


def test_rotating_a_centred_mask_changes_nothing_and_distance_error_rescales():
    base, _ = render_clean(scene())
    rot, _ = render_clean(scene([{"name": "mask_misalignment", "rotation_deg": 30}]))
    np.testing.assert_allclose(rot, base, rtol=1e-12)
    err, _ = render_clean(scene([{"name": "mask_misalignment", "distance_error": 0.02}]))
    cam = dict(SMALL, mask_distance_mm=2.5 * 1.02)
    expected, _ = render_clean(scene(camera=cam))
    np.testing.assert_allclose(err, expected, rtol=1e-12)


def test_display_pixels_dim_by_the_fill_factor():
    clean, truth = render_clean(scene())
    shown, truth_shown = render_clean(scene([{"name": "display_pixels", "pitch_mm": 0.25, "fill": 0.64}]))
    assert truth_shown.sum() == pytest.approx(0.64 * truth.sum(), rel=0.03)
    assert shown.mean() == pytest.approx(0.64 * clean.mean(), rel=0.03)


def test_motion_blur_keeps_the_light_and_smears_edges():
    _, truth = render_clean(scene())
    _, blurred = render_clean(scene([{"name": "motion_blur", "length_mm": 4.0, "angle_deg": 0}]))
    assert blurred.sum() == pytest.approx(truth.sum(), rel=1e-6)
    assert np.abs(np.diff(blurred, axis=1)).sum() < np.abs(np.diff(truth, axis=1)).sum()
    # a horizontal motion moves light along rows only
    np.testing.assert_allclose(blurred.sum(axis=1), truth.sum(axis=1), rtol=1e-9, atol=1e-9)


def test_vignetting_is_cos4_of_the_obliquity():
    clean, _ = render_clean(scene())
    vig, _ = render(scene([{"name": "vignetting"}]))
    ratio = vig / clean
    corner = math.hypot(63.5 * 0.01, 63.5 * 0.01)
    assert ratio[0, 0] == pytest.approx(math.cos(math.atan(corner / 2.5)) ** 4, rel=1e-9)
    assert ratio[63:65, 63:65].min() > 0.9999


def test_ambient_light_adds_a_constant():
    clean, _ = render_clean(scene())
    amb, _ = render(scene([{"name": "ambient_light", "fraction": 0.5}]))
    np.testing.assert_allclose(amb - clean, 0.5 * clean.mean())


def test_ambient_light_raises_the_exposure_reference_instead_of_saturating():
    effects = [{"name": "ambient_light", "fraction": 1.0}, {"name": "quantize", "bits": 12}]
    frame, _ = render(scene(effects))
    assert frame.max() <= 0.9 * 4095 + 1 and np.count_nonzero(frame >= 4095) == 0
    assert np.std(frame) > 5  # fringes survive, with fewer codes per fringe


def test_shot_noise_variance_follows_the_signal():
    clean, _ = render_clean(scene())
    noisy, _ = render(scene([{"name": "shot_noise", "photons": 1000}]))
    resid = noisy - clean
    expected_var = clean * clean.max() / 1000
    assert np.var(resid) == pytest.approx(expected_var.mean(), rel=0.05)


def test_read_noise_and_gaussian_noise_levels():
    clean, _ = render_clean(scene())
    rn, _ = render(scene([{"name": "read_noise", "electrons": 30, "full_well_electrons": 15000}]))
    assert np.std(rn - clean) == pytest.approx(30 / 15000 * clean.max(), rel=0.05)
    gn, _ = render(scene([{"name": "gaussian_noise", "snr_db": 20}]))
    assert 10 * np.log10(np.var(clean) / np.var(gn - clean)) == pytest.approx(20, abs=0.3)


def test_quantize_saturation_and_black_level():
    q, _ = render(scene([{"name": "quantize", "bits": 12, "exposure": 0.5}]))
    assert np.all(q == np.rint(q)) and q.max() == pytest.approx(0.5 * 4095, abs=1)
    msb, _ = render(scene([{"name": "quantize", "bits": 12, "alignment": "msb"}]))
    assert np.all(msb % 16 == 0) and msb.max() <= 65535
    bl, _ = render(
        scene([{"name": "quantize", "bits": 12, "exposure": 0.5}, {"name": "black_level", "adu": 64}])
    )
    np.testing.assert_array_equal(bl, q + 64)
    clean, _ = render_clean(scene())
    sat, _ = render(scene([{"name": "saturation", "level": 0.9}]))
    assert sat.max() == pytest.approx(0.9 * clean.max())
    np.testing.assert_array_equal(sat[clean < 0.9 * clean.max()], clean[clean < 0.9 * clean.max()])


def test_exposure_drift_varies_between_frames_only():
    s = scene([{"name": "exposure_drift", "sigma": 0.05}])
    f0, _ = render(s, frame_index=0)
    f0b, _ = render(s, frame_index=0)
    f5, _ = render(s, frame_index=5)
    np.testing.assert_array_equal(f0, f0b)
    ratio = f5 / f0
    assert np.allclose(ratio, ratio.flat[0]) and ratio.flat[0] != pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize(
    "effects, message",
    [
        ([{"name": "black_level", "adu": 10}], "after 'quantize'"),
        ([{"name": "quantize", "bits": 8}, {"name": "quantize", "bits": 8}], "listed twice"),
        ([{"name": "broadband", "band_nm": [700, 440]}], "'band_nm'"),
        ([{"name": "mask_misalignment", "shift_mm": [1]}], "'shift_mm'"),
        ([{"name": "display_pixels", "pitch_mm": 0.2, "fill": 2}], "'fill'"),
        ([{"name": "motion_blur"}], "needs parameter 'length_mm'"),
    ],
)
def test_bad_effect_lists(effects, message):
    with pytest.raises(ValueError, match=message):
        scene(effects)
