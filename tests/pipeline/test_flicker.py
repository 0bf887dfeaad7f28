"""The flicker estimate finds a rolling shutter's bands, divides them out, and leaves a frame
without them alone; the simulator's ``flicker`` effect is its oracle."""

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fzascan.pipeline.flicker import FlickerOptions, estimate_flicker, remove_flicker
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, bin_frame, scan
from fzascan.pipeline.sim import Scene, SceneObject, qr_scene, render
from fzascan.pipeline.sim.effects import flicker_gain

NOISE = [{"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12}]


def line_time_us(period_rows: float, mains_hz: float = 50.0) -> float:
    """The line time at which a lamp on ``mains_hz`` bands every ``period_rows`` rows."""
    return 1e6 / (2.0 * mains_hz * period_rows)


def flicker(depth, period_rows, phase_deg=0.0, mains_hz=50.0, **extra):
    return {
        "name": "flicker",
        "depth": depth,
        "mains_hz": mains_hz,
        "line_time_us": line_time_us(period_rows, mains_hz),
        "phase_deg": phase_deg,
        **extra,
    }


def frame(effects=(), z=250.0, version=3, seed=1, payload="FLICKER"):
    f, _ = render(
        qr_scene(
            payload,
            z,
            version=version,
            effects=[*effects, *NOISE],
            seed=seed,
        )
    )
    return f.astype(np.float32)


@functools.cache
def clean_frame():
    return frame()


def row_banding(f):
    """The rms of a frame's row means about a cubic trend, relative to their mean."""
    m = f.mean(axis=1, dtype=np.float64)
    m = m / m.mean()
    y = np.arange(m.size)
    return float(np.std(m - np.polyval(np.polyfit(y, m, 3), y)))


@pytest.mark.parametrize(
    "depth, period, phase",
    [(0.1, 180.0, 30.0), (0.3, 60.0, 200.0), (0.1, 400.0, 290.0), (0.2, 123.0, 0.0)],
)
def test_the_bands_of_the_simulator_are_found_and_divided_out(depth, period, phase):
    banded = frame([flicker(depth, period, phase, harmonics=[0.3], harmonic_phases_deg=[75.0])])
    out, est = remove_flicker(banded)
    assert est is not None
    assert est.depth == pytest.approx(depth, rel=0.02)
    assert est.period_rows == pytest.approx(period, rel=0.01)
    assert math.remainder(est.phase_rad - math.radians(phase), 2 * math.pi) == pytest.approx(0.0, abs=0.03)
    assert est.harmonics[0] == pytest.approx(0.3, abs=0.02)
    assert est.mains_hz is None  # no line time given: the period is all it knows
    # what is left of the bands is the scene's own residue in the row means
    assert row_banding(out) < 1.5 * row_banding(clean_frame())
    assert row_banding(banded) > 20 * row_banding(clean_frame())


@pytest.mark.parametrize("z, version", [(150.0, 1), (250.0, 3), (350.0, 6), (200.0, 5)])
def test_a_frame_without_flicker_is_left_alone(z, version):
    f = frame(z=z, version=version, seed=int(z) + version)
    out, est = remove_flicker(f)
    assert est is None and out is f


def test_the_chirp_of_a_centred_point_is_not_flicker():
    # a small bright square at the centre: its shadow is the zone plate itself, whose row
    # means are a chirp about the frame's centre
    obj = SceneObject(kind="image", distance_mm=250.0, side_mm=2.0, image=np.ones((2, 2)))
    scene = Scene(camera=PRESETS["paper-sim"], objects=(obj,), effects=tuple(NOISE), seed=4)
    f, _ = render(scene)
    f = f.astype(np.float32)
    m = f.mean(axis=1) / f.mean()
    assert np.std(m) > 0.003  # the chirp is there, larger than the smallest depth taken
    out, est = remove_flicker(f)
    assert est is None and out is f


def test_a_known_line_time_says_which_mains():
    period = 150.0
    for mains in (50.0, 60.0):
        banded = frame([flicker(0.15, period, 40.0, mains_hz=mains)])
        options = FlickerOptions(line_time_us=line_time_us(period, mains))
        _, est = remove_flicker(banded, options=options)
        assert est is not None and est.mains_hz == mains
        assert est.period_rows == pytest.approx(period, rel=0.005)


def test_an_exposure_of_whole_flicker_periods_leaves_no_bands():
    # 10 ms at 50 Hz mains is one period of the 100 Hz flicker: every row sees the same light
    banded = frame([flicker(0.5, 100.0, exposure_us=10_000.0)])
    assert remove_flicker(banded)[1] is None
    gain = flicker_gain(
        512,
        mains_hz=50.0,
        depth=0.5,
        harmonics=[],
        harmonic_phases_deg=[],
        line_time_us=line_time_us(100.0),
        exposure_us=10_000.0,
        start_s=0.0,
        phase_deg=0.0,
    )
    np.testing.assert_allclose(gain, 1.0, atol=1e-12)


def test_a_harmonic_stronger_than_its_fundamental_keeps_the_fundamental_period():
    banded = frame([flicker(0.05, 240.0, 10.0, harmonics=[2.0], harmonic_phases_deg=[30.0])])
    out, est = remove_flicker(banded)
    assert est is not None
    assert est.period_rows == pytest.approx(240.0, rel=0.01)
    assert est.harmonics[0] == pytest.approx(2.0, rel=0.05)
    assert row_banding(out) < 1.5 * row_banding(clean_frame())


def test_periods_and_phases_are_in_sensor_rows_of_a_binned_frame():
    sensor = np.tile(clean_frame().astype(np.float64), (2, 2))  # 1024 x 1024 "sensor" rows
    period, phase = 300.0, 1.0
    y = np.arange(sensor.shape[0])
    gain = 1.0 + 0.2 * np.sin(2 * np.pi * y / period + phase)
    binned = bin_frame(sensor * gain[:, None], 4)
    _, est = remove_flicker(binned, binning=4)
    assert est is not None
    assert est.period_rows == pytest.approx(period, rel=0.01)
    assert est.depth == pytest.approx(0.2, rel=0.02)
    assert math.remainder(est.phase_rad - phase, 2 * math.pi) == pytest.approx(0.0, abs=0.05)


@settings(max_examples=25, deadline=None)
@given(
    depth=st.floats(0.02, 0.6),
    period=st.floats(40.0, 400.0),
    phase=st.floats(0.0, 2 * math.pi),
    second=st.floats(0.0, 0.5),
)
def test_any_banding_in_the_issue_range_is_divided_out(depth, period, phase, second):
    clean = clean_frame()
    y = np.arange(clean.shape[0])
    w = 2 * np.pi * y / period
    gain = 1.0 + depth * (np.sin(w + phase) + second * np.sin(2 * w + 2.0 * phase + 1.0))
    out, est = remove_flicker((clean * gain[:, None]).astype(np.float32))
    assert est is not None
    # the scene's own residue in the row means (about 0.15 % rms) bounds what a shallow
    # flicker's period can be told to, and a deep one's gain (it multiplies the residue)
    assert est.depth == pytest.approx(depth, rel=0.03, abs=0.003)
    assert est.period_rows == pytest.approx(period, rel=max(0.01, 0.001 / depth))
    np.testing.assert_allclose(out / clean, 1.0, atol=0.003 + 0.006 * depth)


@pytest.mark.parametrize(
    "f",
    [
        np.zeros((64, 64), np.float32),
        np.full((64, 64), 4095.0, np.float32),  # saturated
        np.full((64, 48), 7.5, np.float32),  # flat
        np.ones((1, 1), np.float32),
        np.ones((5, 5), np.float32),
        np.random.default_rng(0).normal(100.0, 1.0, (63, 41)).astype(np.float32),  # odd-sized noise
    ],
)
def test_degenerate_frames_are_left_alone(f):
    out, est = remove_flicker(f)
    assert est is None and out is f


def test_a_dark_row_is_not_divided_by_nothing():
    clean = clean_frame()
    gain = 1.0 + np.sin(2 * np.pi * np.arange(512) / 128.0)  # rows without light at all
    out, est = remove_flicker((clean * gain[:, None]).astype(np.float32))
    assert est is not None and np.isfinite(out).all()
    assert est.depth == pytest.approx(1.0, rel=0.03)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"mains_hz": 55.0}, "mains_hz"),
        ({"line_time_us": -1.0}, "line_time_us"),
        ({"min_period_rows": 2.0}, "min_period_rows"),
        ({"min_period_rows": 50.0, "max_period_rows": 40.0}, "max_period_rows"),
        ({"min_depth": 0.0}, "min_depth"),
    ],
)
def test_bad_options_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FlickerOptions(**kwargs)


def test_disabled_estimate_leaves_the_bands():
    banded = frame([flicker(0.2, 100.0)])
    assert estimate_flicker(banded, options=FlickerOptions(enabled=False)) is None


def test_a_scan_reads_through_the_bands_and_says_what_it_removed():
    z = 230.0
    banded = frame([flicker(0.3, 60.0, 120.0, harmonics=[0.3])], z=z, version=4, seed=9, payload="BANDS")
    r = scan(banded, PRESETS["paper-sim"], ScanOptions(keep_images=False))
    assert "BANDS" in [c.text for c in r.codes]
    assert abs(r.distance_mm - z) / z < 0.01
    assert r.quality.flicker is not None and r.quality.flicker.period_rows == pytest.approx(60.0, rel=0.01)
    record = r.to_dict()["quality"]["flicker"]
    assert record["depth"] == pytest.approx(0.3, rel=0.02)
    assert scan(clean_frame(), PRESETS["paper-sim"], ScanOptions(keep_images=False)).quality.flicker is None


@pytest.mark.parametrize("power", [1.0, 4.0])
def test_bands_under_a_strong_vignetting_are_found_and_the_envelope_is_not_flicker(power):
    # cos^4 over the paper-sim sensor 2.5 mm behind the mask: the corners get a quarter of the
    # centre's light, a smooth envelope that a long "period" would explain in rows and columns alike
    vignetting = {"name": "vignetting", "power": power}
    plain = frame([vignetting], z=260.0, version=2, seed=5)
    assert remove_flicker(plain)[1] is None
    banded = frame([vignetting, flicker(0.2, 180.0, 70.0, harmonics=[0.3])], z=260.0, version=2, seed=5)
    out, est = remove_flicker(banded)
    assert est is not None
    assert est.depth == pytest.approx(0.2, rel=0.03) and est.period_rows == pytest.approx(180.0, rel=0.01)
    assert row_banding(out) < 2 * row_banding(plain)
