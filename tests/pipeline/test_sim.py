import numpy as np
import pytest
import scipy.signal

from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.sim import Scene, qr_modules, render, render_clean
from fzascan.pipeline.sim.render import pinhole_image


def _scene(effects=(), **obj):
    o = {"kind": "qr", "payload": "SIM", "version": 2, "ecc": "M", "side_mm": 200, "distance_mm": 250}
    o.update(obj)
    return Scene.from_dict({"camera": "paper-sim", "objects": [o], "effects": list(effects), "seed": 3})


def test_qr_modules_have_the_quiet_zone_and_version():
    m = qr_modules("x", version=3, ecc="H")
    assert m.shape == (29 + 8, 29 + 8)
    assert not m[:4].any() and not m[:, -4:].any()
    with pytest.raises(ValueError, match="does not fit"):
        qr_modules("x" * 300, version=1, ecc="H")


def test_clean_frame_is_the_linear_model():
    # independent implementation: FFT linear convolution of the pinhole image with the shadow
    scene = _scene(center_mm=[30.0, -20.0])
    frame, truth = render_clean(scene)
    cam = scene.camera
    rows, cols = cam.shape
    a2 = cam.shadow_zone_radius_mm(250.0) ** 2
    y = (np.arange(-(rows - 1), rows)) * cam.pitch_mm
    x = (np.arange(-(cols - 1), cols)) * cam.pitch_mm
    shadow = 0.5 + 0.5 * np.cos(np.pi * (y[:, None] ** 2 + x[None, :] ** 2) / a2)
    full = scipy.signal.fftconvolve(truth, shadow, mode="full")
    expected = full[rows - 1 : 2 * rows - 1, cols - 1 : 2 * cols - 1]
    corr = np.corrcoef(frame.ravel(), expected.ravel())[0, 1]
    assert corr >= 0.9999
    np.testing.assert_allclose(frame, expected, rtol=1e-6, atol=1e-6 * np.abs(expected).max())


def test_pinhole_image_is_inverted_and_demagnified():
    scene = _scene(center_mm=[40.0, 0.0])
    img = pinhole_image(scene.objects[0], scene.camera, margin=0)
    cols = np.flatnonzero(img.sum(axis=0) > 0)
    centre_px = 0.5 * (cols[0] + cols[-1] + 1) - 256
    assert centre_px * 0.01 == pytest.approx(-40.0 * 2.5 / 250.0, abs=0.02)
    assert (cols[-1] - cols[0] + 1) * 0.01 == pytest.approx(200.0 * 2.5 / 250.0, abs=0.03)


def test_empty_effects_mean_no_noise_and_no_quantisation():
    frame, _ = render(_scene())
    clean, _ = render_clean(_scene())
    np.testing.assert_array_equal(frame, clean)
    assert not np.allclose(frame, np.rint(frame))


def test_gaussian_noise_hits_the_requested_snr():
    clean, _ = render_clean(_scene())
    noisy, _ = render(_scene([{"name": "gaussian_noise", "snr_db": 20}]))
    snr = 10 * np.log10(np.var(clean) / np.var(noisy - clean))
    assert snr == pytest.approx(20.0, abs=0.3)


def test_quantize_gives_integer_codes_at_the_exposure():
    frame, _ = render(_scene([{"name": "quantize", "bits": 12, "exposure": 0.5}]))
    assert np.all(frame == np.rint(frame)) and frame.max() == pytest.approx(0.5 * 4095, abs=1)
    msb, _ = render(_scene([{"name": "quantize", "bits": 12, "alignment": "msb"}]))
    assert np.all(msb % 16 == 0) and msb.max() <= 65535


def test_objects_at_different_distances_add_up():
    a = {
        "kind": "qr",
        "payload": "A",
        "version": 1,
        "ecc": "L",
        "side_mm": 100,
        "distance_mm": 200,
        "center_mm": [-60, 0],
    }
    b = {
        "kind": "qr",
        "payload": "B",
        "version": 1,
        "ecc": "L",
        "side_mm": 100,
        "distance_mm": 300,
        "center_mm": [60, 0],
    }
    both, _ = render(Scene.from_dict({"objects": [a, b]}))
    fa, _ = render(Scene.from_dict({"objects": [a]}))
    fb, _ = render(Scene.from_dict({"objects": [b]}))
    np.testing.assert_allclose(both, fa + fb, rtol=1e-12)


@pytest.mark.parametrize(
    "effect, message",
    [
        ({"name": "fog"}, "unknown effect 'fog'"),
        ({"name": "quantize"}, "needs parameter 'bits'"),
        ({"name": "quantize", "bits": 40}, "parameter 'bits' must be"),
        ({"name": "gaussian_noise", "snr_db": "loud"}, "parameter 'snr_db'"),
        ({"name": "gaussian_noise", "snr_db": 20, "colour": 1}, "unknown parameters: colour"),
    ],
)
def test_bad_effects_are_named(effect, message):
    with pytest.raises(ValueError, match=message):
        _scene([effect])


def test_scene_validation():
    with pytest.raises(ValueError, match="at least one object"):
        Scene.from_dict({"objects": []})
    with pytest.raises(ValueError, match="unknown keys"):
        Scene.from_dict({"objects": [], "lights": 1})
    with pytest.raises(ValueError, match="payload"):
        Scene.from_dict({"objects": [{"kind": "qr", "side_mm": 1, "distance_mm": 100}]})
    assert PRESETS["paper-sim"] == _scene().camera


def test_clean_frame_matches_the_forward_operator_on_a_padded_grid():
    # Zero-padding to twice the sensor makes the circular forward operator a linear
    # convolution over the sensor; 2N stays below r1'^2/p^2, so the transfer function is
    # built from the sampled pattern on both sides.
    from fzascan.pipeline.operators import CircularConvolution
    from fzascan.pipeline.optics import transfer_function

    camera = {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [200, 200]}
    scene = Scene.from_dict(
        {
            "camera": camera,
            "objects": [{"kind": "qr", "payload": "OP", "version": 1, "side_mm": 100, "distance_mm": 300}],
        }
    )
    frame, truth = render_clean(scene)
    cam = scene.camera.with_shape((400, 400))
    assert cam.spatially_sampled(300.0)
    padded = np.zeros((400, 400))
    padded[:200, :200] = truth
    expected = CircularConvolution(transfer_function(cam, 300.0, dtype=np.float64), (400, 400))(padded)[
        :200, :200
    ]
    np.testing.assert_allclose(frame, expected, rtol=1e-9, atol=1e-9 * expected.max())
