import json

import numpy as np
import pytest

from fzascan.pipeline.admm import ADMMParams
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import InvalidFrameError, ScanOptions, auto_binning, bin_frame, fast_window, scan
from tests.conftest import qr_frame

CAM = PRESETS["paper-sim"]


@pytest.mark.parametrize("z, version, ecc", [(160.0, 1, "L"), (240.0, 4, "Q"), (330.0, 6, "H")])
def test_end_to_end_decodes_simulated_frames(z, version, ecc):
    payload = f"fza {z:.0f} v{version}-{ecc}"
    result = scan(qr_frame(z, version, ecc, payload), CAM)
    assert [c.text for c in result.codes] == [payload]
    assert abs(result.distance_mm - z) / z < 0.03
    assert result.focus.planes_evaluated <= 16
    assert set(result.timings_ms) >= {"focus", "admm", "decode", "total"}
    assert result.reconstruction is not None and np.all(np.isfinite(result.reconstruction))
    json.dumps(result.to_dict())  # serialisable as is


def test_sweep_option_and_backprop_decoding():
    opts = ScanOptions(focus="sweep", decode_backprop=True, admm=ADMMParams(iterations=20))
    result = scan(qr_frame(250.0, 2, "M", "bp too"), CAM, opts)
    assert result.focus.planes_evaluated == 61
    # this code at 250 mm reads on its back propagation too (BP reads about 80 % of these
    # frames, bench.core): the option decodes the BP image and reports it
    assert result.backprop_codes is not None and [c.text for c in result.backprop_codes] == ["bp too"]
    assert [c["text"] for c in result.to_dict()["backprop_codes"]] == ["bp too"]


def test_the_typed_result_is_the_declared_record():
    """ScanResult carries typed parts (Quality, Refinement, NoiseEstimate, FocusResult);
    to_dict flattens them into the record service.schema declares, field for field, and the
    pipeline's fixed sets of strings are the schema's."""
    import typing

    from fzascan.pipeline.live import LiveOptions, scan_live
    from fzascan.pipeline.refine import Refinement
    from fzascan.pipeline.scan import DistanceSource, Quality, ScanPath
    from fzascan.service import schema

    result = scan(qr_frame(250.0, 2, "M", "typed"), CAM, ScanOptions(confirm=False))
    assert isinstance(result.quality, Quality)
    fit = result.quality.distance_refinement
    assert isinstance(fit, Refinement) and fit.accepted and result.distance_source == "refined"
    assert result.distance_mm == fit.distance_mm
    record = result.to_dict()
    assert record["quality"]["distance_refinement"] == fit.to_dict()
    assert record["quality"]["noise"] == result.quality.noise.to_dict()
    assert list(record["quality"]) == list(schema.Quality.model_fields)
    schema.ScanRecord.model_validate(record)
    live = scan_live(
        qr_frame(250.0, 2, "M", "typed"), CAM, ScanOptions(), live=LiveOptions(), track=None, moved=True
    )
    assert live.result.quality.distance_refinement is None and live.result.distance_source == "focus"
    schema.ScanRecord.model_validate(live.result.to_dict())
    assert set(typing.get_args(DistanceSource)) == set(typing.get_args(schema.DistanceSource))
    assert set(typing.get_args(ScanPath)) == set(typing.get_args(schema.LivePath))


DEGENERATE = {
    "zeros": np.zeros((512, 512)),
    "constant": np.full((512, 512), 1000.0),
    "saturated": np.full((512, 512), 4095, np.uint16),
    "hot-pixel": np.pad(np.ones((1, 1)), ((100, 411), (7, 504))) * 4095,
    "tiny-1x1": np.ones((1, 1)),
    "tiny-2x2": np.arange(4.0).reshape(2, 2),
    "odd": np.random.default_rng(0).integers(0, 4096, (101, 77)),
    "non-square": np.random.default_rng(1).integers(0, 4096, (3072, 16)).astype(np.uint16),
    "negative": -np.random.default_rng(2).random((64, 64)),
    "uint8-few-levels": np.random.default_rng(3).integers(120, 124, (256, 256)).astype(np.uint8),
}


@pytest.mark.parametrize("name", sorted(DEGENERATE))
def test_degenerate_frames_give_a_defined_result(name):
    result = scan(DEGENERATE[name], CAM)
    assert np.isfinite(result.distance_mm) and 100.0 <= result.distance_mm <= 400.0
    assert result.codes == []
    assert result.reconstruction is not None and np.all(np.isfinite(result.reconstruction))
    assert all(np.isfinite(v) for v in result.timings_ms.values())
    text = json.dumps(result.to_dict())
    assert "NaN" not in text and "Infinity" not in text


@pytest.mark.parametrize(
    "frame, message",
    [
        (np.full((8, 8), np.nan), "non-finite"),
        (np.array([[1.0, np.inf]]), "non-finite"),
        (np.zeros((4, 4, 3)), "2-D"),
        (np.zeros((0, 5)), "empty"),
        (np.array([["a"]]), "real numbers"),
        (np.zeros((4, 4), complex), "real numbers"),
    ],
)
def test_invalid_frames_are_refused_clearly(frame, message):
    with pytest.raises(InvalidFrameError, match=message):
        scan(frame, CAM)


def test_auto_binning_follows_the_zone_plate_limit():
    dfm = PRESETS["dfm37ux178"]
    assert auto_binning(CAM, CAM.shape, 400.0) == 1
    factor = auto_binning(dfm, dfm.shape, 400.0)
    assert factor == int(dfm.sampling_ratio(400.0) // 3072) == 5
    binned = bin_frame(np.ones((2048, 3072), np.float32), factor)
    assert binned.shape == (409, 614)


def test_the_scan_runs_on_the_largest_fft_friendly_centred_window():
    assert fast_window((409, 614)) == (2, 7, 405, 600)  # the DFM binned 5x: primes 409 and 307
    assert fast_window((512, 512)) == (0, 0, 512, 512)
    assert fast_window((509, 509)) == (4, 4, 500, 500)
    assert fast_window((7, 7)) == (0, 0, 7, 7)  # 6 would give up 14 %: kept
    assert fast_window((1, 1)) == (0, 0, 1, 1)
    frame = qr_frame(250.0, 3, "M", "WINDOW")[:509, :509]
    result = scan(frame, CAM, ScanOptions(confirm=False))
    assert result.window == (4, 4, 500, 500) and result.to_dict()["window"] == [4, 4, 500, 500]
    assert result.reconstruction is not None and result.reconstruction.shape == (500, 500)
    assert [c.text for c in result.codes] == ["WINDOW"]


def test_invalid_options():
    with pytest.raises(ValueError):
        ScanOptions(z_range_mm=(300.0, 100.0))
    with pytest.raises(ValueError):
        ScanOptions(focus="guess")
    with pytest.raises(ValueError):
        ScanOptions(binning=0)


def test_diffraction_aware_camera_decodes_broadband_binary_mask_frames():
    import dataclasses

    from fzascan.pipeline.sim import qr_scene, render

    effects = [
        {"name": "binary_mask"},
        {"name": "broadband", "band_nm": [440, 700]},
        {"name": "gaussian_noise", "snr_db": 25},
        {"name": "quantize", "bits": 12},
    ]
    aware = dataclasses.replace(CAM, wavelength_band_nm=(440.0, 700.0))
    geometric_ok = aware_ok = 0
    for z, v in ((200.0, 6), (320.0, 4), (240.0, 6)):
        payload = f"bb{v}"
        frame, _ = render(
            qr_scene(
                payload,
                z,
                version=v,
                effects=effects,
                seed=int(z) + v,
            )
        )
        geometric_ok += payload in [c.text for c in scan(frame, CAM).codes]
        aware_ok += payload in [c.text for c in scan(frame, aware).codes]
    assert aware_ok == 3 and geometric_ok < aware_ok
