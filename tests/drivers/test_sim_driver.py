"""The sim driver: a scene through a physical sensor, rendered once, with exposure, gain and
frame rate as controls and the scene's light changing over its stream's time."""

import dataclasses
import math

import numpy as np
import pytest

from fzascan.drivers import sim as sim_driver
from fzascan.drivers.base import ControlLimits, UnsupportedControl
from fzascan.drivers.sim import (
    LIGHT_GAINS,
    MAX_FPS,
    STATIC_LIGHT,
    LightPlan,
    SceneError,
    SensorModel,
    SimDriver,
)
from fzascan.pipeline.sim import EFFECTS, Scene, render_clean
from fzascan.pipeline.sim.effects import SENSOR_EFFECTS, flicker_gain

SMALL = {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [64, 64]}
QR = {"kind": "qr", "payload": "S", "version": 1, "side_mm": 60, "distance_mm": 250}


def scene(effects=(), fps=None, camera=None, **obj):
    data = {"camera": camera or SMALL, "objects": [{**QR, **obj}], "effects": list(effects), "seed": 7}
    if fps is not None:
        data["fps"] = fps
    return Scene.from_dict(data)


@pytest.fixture
def renders(monkeypatch):
    """How many times the driver renders a scene's shadow."""
    count = {"n": 0}

    def counted(s):
        count["n"] += 1
        return render_clean(s)

    monkeypatch.setattr(sim_driver, "render_clean", counted)
    return count


def light(s):
    """The scene's light relative to the exposure reference (no light effects: the clean max)."""
    clean, _ = render_clean(s)
    return clean / clean.max()


def expected_codes(s, sensor, exposure_us, gain_db, level=1.0):
    electrons = np.minimum(
        light(s) * level * sensor.electrons_per_us * exposure_us, sensor.full_well_electrons
    )
    return np.minimum(electrons * sensor.adu_per_electron(gain_db), sensor.max_code)


def test_sim_driver_renders_a_stream_with_truth():
    s = scene([{"name": "gaussian_noise", "snr_db": 20}, {"name": "quantize", "bits": 12}])
    with SimDriver(s, fps=50) as d:
        d.start()
        frames = [d.read(1.0) for _ in range(4)]
    assert frames[0].truth["codes"] == ["S"]
    assert frames[0].truth["distances_mm"] == [250]
    assert not np.array_equal(frames[0].pixels, frames[1].pixels)  # fresh noise per frame
    assert [f.sequence for f in frames] == [0, 1, 2, 3]
    assert [f.truth["stream_time_s"] for f in frames] == [0.0, 0.02, 0.04, 0.06]
    sensor = SensorModel()
    for f in frames:
        assert f.pixels.dtype == np.uint16 and f.pixel_format == "Mono12"
        assert f.exposure_us == sensor.nominal_exposure_us and f.gain_db == 0.0
        assert int(f.pixels.max()) <= sensor.max_code


def test_frames_are_paced_on_the_rate_grid(clock):
    with SimDriver(scene(), fps=50) as d:
        d.start()
        t0 = clock.now
        frames = [d.read(1.0) for _ in range(4)]
        # frame k waits for t0 + k / 50; frame 0 is due at once
        assert clock.waits == pytest.approx([t0 + k / 50 for k in (1, 2, 3)], abs=1e-9)
        # a deadline before the next due time: a timeout at the deadline, the frame kept
        with pytest.raises(sim_driver.FrameTimeout):
            d.read(0.005)
        assert d.read(1.0).truth["stream_time_s"] == 0.08
    assert [f.truth["stream_time_s"] for f in frames] == [0.0, 0.02, 0.04, 0.06]
    assert d.stats.timeouts == 1


def test_a_change_of_rate_continues_from_the_frame_before_it(clock):
    with SimDriver(scene(), fps=10) as d:
        d.start()
        times = [d.read(1.0).truth["stream_time_s"] for _ in range(3)]
        d.set_control("frame_rate", 4)
        times += [d.read(1.0).truth["stream_time_s"] for _ in range(2)]
    assert times == [0.0, 0.1, 0.2, 0.45, 0.7]


def test_the_scene_sets_the_rate_unless_the_driver_is_told_one():
    assert SimDriver(scene(fps=25)).fps == 25.0
    assert SimDriver(scene(fps=25), fps=5).fps == 5.0
    assert SimDriver(scene()).fps == sim_driver.DEFAULT_FPS
    with pytest.raises(ValueError, match="sim fps"):
        SimDriver(scene(), fps=-1)


def test_the_shadow_is_rendered_once_per_scene(renders, clock):
    s = scene(
        [{"name": "vignetting"}, {"name": "light_schedule", "levels": [[0.0, 1.0], [0.2, 0.5]]}], fps=20
    )
    with SimDriver(s) as d:
        d.start()
        for _ in range(12):
            d.read(1.0)
        assert renders["n"] == 1
        # a new light schedule or new noise effects change no shadow: no render
        d.set_scene(dataclasses.replace(s, effects=(*s.effects[:1], {"name": "read_noise", "electrons": 3})))
        d.read(1.0)
        assert renders["n"] == 1
        # the object moved: one render, at the change, none per frame after it
        moved = dataclasses.replace(s, objects=(dataclasses.replace(s.objects[0], distance_mm=300.0),))
        d.set_scene(moved)
        assert renders["n"] == 2
        frames = [d.read(1.0) for _ in range(5)]
        assert renders["n"] == 2
    assert all(f.truth["distances_mm"] == [300.0] for f in frames)


def test_a_scene_of_another_camera_is_refused():
    d = SimDriver(scene())
    with pytest.raises(SceneError, match="camera"):
        d.set_scene(scene(camera={**SMALL, "shape": [32, 32]}))


def test_mean_and_percentile_scale_with_exposure_until_the_well_clips():
    s = scene()
    sensor = SensorModel()
    means, p90 = [], []
    with SimDriver(s, fps=0) as d:
        d.start()
        for exposure in (200.0, 400.0, 800.0, 1600.0):
            d.set_control("exposure_us", exposure)
            f = d.read(1.0)
            assert f.exposure_us == exposure
            px = f.pixels.astype(np.float64)
            means.append(px.mean())
            p90.append(np.percentile(px, 90))
            assert px.mean() == pytest.approx(expected_codes(s, sensor, exposure, 0.0).mean(), rel=0.01)
        # beyond the well: the brightest pixels clip at full scale, the mean grows less
        d.set_control("exposure_us", 2500.0)
        over = d.read(1.0).pixels
    for k in range(1, 4):
        assert means[k] / means[0] == pytest.approx(2.0**k, rel=0.01)
        assert p90[k] / p90[0] == pytest.approx(2.0**k, rel=0.02)
    electrons = light(s) * sensor.electrons_per_us * 2500.0
    full = sensor.full_well_electrons
    clipped = electrons > full
    assert clipped.any() and not clipped.all()
    # pixels well beyond the well (five shot-noise sigmas) read full scale less the read noise
    deep = electrons > full + 5 * math.sqrt(full)
    assert deep.sum() > 100
    assert np.all(over[deep] >= sensor.max_code - 4) and over[deep].mean() > sensor.max_code - 1
    assert int(over.max()) == sensor.max_code
    assert over.mean() < 2500.0 / 1600.0 * means[3] * 0.95


def test_mean_scales_with_gain_in_db_and_the_adc_clips_first():
    s = scene()
    sensor = SensorModel()
    exposure = 300.0
    with SimDriver(s, fps=0, exposure_us=exposure) as d:
        d.start()
        means = {}
        for gain in (0.0, 6.0, 12.0):
            d.set_control("gain_db", gain)
            f = d.read(1.0)
            assert f.gain_db == gain
            means[gain] = f.pixels.astype(np.float64).mean()
        # at 20 dB the ADC's range ends at a tenth of the well: the brightest pixels clip in
        # the ADC, the well is nowhere near full
        d.set_control("gain_db", 20.0)
        loud = d.read(1.0).pixels
    for gain in (6.0, 12.0):
        assert means[gain] / means[0.0] == pytest.approx(10 ** (gain / 20), rel=0.01)
    electrons = light(s) * sensor.electrons_per_us * exposure
    assert electrons.max() < 0.25 * sensor.full_well_electrons
    adc_clipped = electrons * sensor.adu_per_electron(20.0) > sensor.max_code + 5 * sensor.adu_per_electron(
        20.0
    ) * math.sqrt(electrons.max())
    assert adc_clipped.any()
    assert np.all(loud[adc_clipped] == sensor.max_code)


def test_noise_variance_is_shot_plus_read_noise():
    """Photon transfer: the variance of a frame's difference from another at the same
    settings is twice the pixel's variance, (electrons + read noise^2) in codes squared plus
    the rounding's 1/12."""
    sensor = SensorModel(read_noise_electrons=12.0)
    s = scene(camera={**SMALL, "shape": [128, 128]})
    for exposure, gain in ((150.0, 0.0), (900.0, 0.0), (300.0, 12.0)):
        with SimDriver(s, fps=0, exposure_us=exposure, gain_db=gain, sensor=sensor) as d:
            d.start()
            a, b = (d.read(1.0).pixels.astype(np.float64) for _ in range(2))
        k = sensor.adu_per_electron(gain)
        electrons = light(s) * sensor.electrons_per_us * exposure
        expected = k * k * (electrons + sensor.read_noise_electrons**2) + 1.0 / 12.0
        assert np.var(a - b) / 2 == pytest.approx(expected.mean(), rel=0.05)


def test_sensor_noise_at_flat_light_shot_and_read_apart():
    """At flat light the variance is the electrons' (Poisson below the normal
    approximation's threshold too) plus the read noise's, each at its own level."""
    rng = np.random.default_rng(5)
    quiet = SensorModel(read_noise_electrons=0.0, bit_depth=16)
    loud = SensorModel(read_noise_electrons=20.0, bit_depth=16)
    flat = np.full((256, 256), 0.25, dtype=np.float32)
    # 20, 80 (Poisson), 4000 and, near the well (where the shot and read noise are drawn
    # apart for the well to clip between them), 14500 electrons
    for exposure in (10.0, 40.0, 2000.0, 7250.0):
        e = 0.25 * quiet.electrons_per_us * exposure
        k = quiet.adu_per_electron(0.0)
        # (the loud sensor's read noise below zero would clip at code 0 at 20 electrons)
        for sensor, read in ((quiet, 0.0), (loud, 20.0)) if e > 50 else ((quiet, 0.0),):
            codes = sensor.expose(flat, exposure_us=exposure, gain_db=0.0, rng=rng).astype(np.float64)
            assert codes.mean() / k == pytest.approx(e, rel=0.01)
            assert codes.var() == pytest.approx(k * k * (e + read * read) + 1 / 12, rel=0.04)


def test_controls_limits_and_refusals():
    sensor = SensorModel()
    d = SimDriver(scene())
    assert {"exposure_us", "gain_db", "frame_rate"} <= d.supported_controls()
    assert d.control_limits("exposure_us") == ControlLimits(*sensor.exposure_range_us, writable=True)
    assert d.control_limits("gain_db") == ControlLimits(*sensor.gain_range_db, writable=True)
    assert d.control_limits("frame_rate") == ControlLimits(0.0, MAX_FPS, writable=True)
    assert d.get_control("exposure_us") == sensor.nominal_exposure_us
    assert d.get_control("gain_db") == 0.0
    d.set_control("exposure_us", 2500)
    d.set_control("gain_db", 3.5)
    assert d.get_control("exposure_us") == 2500.0 and d.get_control("gain_db") == 3.5
    for name, value, words in (
        ("exposure_us", 5.0, r"exposure_us 5\.0 is outside its range \[10, 1e\+06\] us"),
        ("exposure_us", 2e6, r"exposure_us 2000000\.0 is outside"),
        ("gain_db", 30.0, r"gain_db 30\.0 is outside its range \[0, 24\] dB"),
        ("gain_db", -1, r"gain_db -1 is outside"),
        ("gain_db", float("nan"), r"gain_db nan"),
        ("exposure_us", "long", r"exposure_us 'long'"),
        ("exposure_us", True, r"exposure_us True"),
        ("frame_rate", 5000.0, r"frame_rate 5000\.0 is outside its range \[0, 1000\] fps"),
    ):
        with pytest.raises(UnsupportedControl, match=words):
            d.set_control(name, value)
    assert d.get_control("exposure_us") == 2500.0 and d.get_control("gain_db") == 3.5
    with pytest.raises(UnsupportedControl, match="exposure_us 1\\.0 is outside"):
        SimDriver(scene(), exposure_us=1.0)
    with pytest.raises(UnsupportedControl):
        d.set_control("black_level", 3)


def test_a_control_takes_effect_on_the_next_frame_and_each_frame_keeps_its_own(clock):
    s = scene()
    with SimDriver(s, fps=30, exposure_us=400.0) as d:
        d.start()
        first = d.read(1.0)
        d.set_control("exposure_us", 800.0)
        d.set_control("gain_db", 6.0)
        second = d.read(1.0)
        d.set_control("gain_db", 0.0)
        third = d.read(1.0)
    assert (first.exposure_us, first.gain_db) == (400.0, 0.0)
    assert (second.exposure_us, second.gain_db) == (800.0, 6.0)
    assert (third.exposure_us, third.gain_db) == (800.0, 0.0)
    m = [f.pixels.astype(np.float64).mean() for f in (first, second, third)]
    assert m[1] / m[0] == pytest.approx(2.0 * 10 ** (6 / 20), rel=0.01)
    assert m[2] / m[0] == pytest.approx(2.0, rel=0.01)


def test_light_schedule_steps_at_the_stream_time_of_the_frames(clock):
    levels = [[0.0, 1.0], [0.25, 0.5], [0.5, 2.0]]
    s = scene(
        [{"name": "light_schedule", "levels": levels}],
        fps=20,
    )
    with SimDriver(s, exposure_us=500.0) as d:
        d.start()
        frames = [d.read(1.0) for _ in range(14)]
    times = [f.truth["stream_time_s"] for f in frames]
    assert times == [k / 20 for k in range(14)]
    want = [1.0 if t < 0.25 else 0.5 if t < 0.5 else 2.0 for t in times]
    assert [f.truth["light_level"] for f in frames] == want
    assert want[4] == 1.0 and want[5] == 0.5 and want[9] == 0.5 and want[10] == 2.0  # steps at frames 5, 10
    base = frames[0].pixels.astype(np.float64).mean()
    for f, level in zip(frames, want, strict=True):
        assert f.pixels.astype(np.float64).mean() / base == pytest.approx(level, rel=0.01)


def test_light_schedule_at_rate_zero_follows_the_time_since_the_start(clock):
    s = scene([{"name": "light_schedule", "levels": [[1.0, 0.5]]}])
    with SimDriver(s, fps=0) as d:
        d.start()
        before = d.read(1.0)
        clock.now += 1.0
        after = d.read(1.0)
    assert before.truth["light_level"] == 1.0 and after.truth["light_level"] == 0.5
    assert after.truth["stream_time_s"] == pytest.approx(1.0)


def test_the_effects_split_between_the_shadow_each_frame_and_the_sensor():
    effects = [
        {"name": "binary_mask"},
        {"name": "vignetting"},
        {"name": "ambient_light", "fraction": 0.2},
        {"name": "exposure_drift", "sigma": 0.05},
        {"name": "flicker", "depth": 0.3},
        {"name": "light_schedule", "levels": [[0.0, 1.0]]},
        {"name": "shot_noise", "photons": 1000},
        {"name": "read_noise", "electrons": 4},
        {"name": "gaussian_noise", "snr_db": 10},
        {"name": "saturation"},
        {"name": "quantize", "bits": 10},
        {"name": "black_level", "adu": 10},
    ]
    plan = LightPlan.of(effects)
    assert plan.names() == {
        "static": ["vignetting", "ambient_light"],
        "per_frame": ["flicker"],
        "gains": ["exposure_drift", "light_schedule"],
        "replaced": ["shot_noise", "read_noise", "gaussian_noise", "saturation", "quantize", "black_level"],
    }
    # a fixed light effect after flicker depends on the flickering light: applied per frame
    late = LightPlan.of([{"name": "flicker", "depth": 0.3}, {"name": "ambient_light", "fraction": 0.2}])
    assert late.names()["static"] == [] and late.names()["per_frame"] == ["flicker", "ambient_light"]
    # every frame-stage effect is in exactly one part; a new one needs a decision here
    frame_effects = {n for n, e in EFFECTS.items() if e.stage == "frame"}
    assert frame_effects == {*SENSOR_EFFECTS, *STATIC_LIGHT, *LIGHT_GAINS, "flicker"}
    assert sum(len(v) for v in plan.names().values()) == len(effects) - 1  # binary_mask is optics


def test_the_scene_noise_and_adc_effects_do_not_change_the_frames():
    noisy = scene([{"name": "gaussian_noise", "snr_db": -10}, {"name": "quantize", "bits": 4}])
    with SimDriver(noisy, fps=0) as a, SimDriver(scene(), fps=0) as b:
        a.start()
        b.start()
        for _ in range(2):
            assert np.array_equal(a.read(1.0).pixels, b.read(1.0).pixels)


def test_fixed_light_effects_are_applied_to_the_shadow():
    plain, lit = scene(), scene([{"name": "vignetting"}, {"name": "ambient_light", "fraction": 0.5}])
    sensor = SensorModel(read_noise_electrons=0.0)
    with SimDriver(plain, fps=0, sensor=sensor) as a, SimDriver(lit, fps=0, sensor=sensor) as b:
        a.start()
        b.start()
        pa, pb = a.read(1.0).pixels.astype(np.float64), b.read(1.0).pixels.astype(np.float64)
    clean, _ = render_clean(plain)
    # the ambient light adds half the mean signal, and the exposure reference rises with it
    reference = clean.max() + 0.5 * clean.mean()
    assert pb.mean() / pa.mean() == pytest.approx(1.5 * clean.max() / reference, rel=0.02)
    # vignetting darkens the corners against the centre
    ratio = (pb[:8, :8].mean() / pb[28:36, 28:36].mean()) / (pa[:8, :8].mean() / pa[28:36, 28:36].mean())
    assert ratio < 1.0


def test_flicker_uses_each_frames_exposure_and_stream_time(clock):
    flicker = {"name": "flicker", "depth": 0.5, "mains_hz": 50.0, "line_time_us": 100.0}
    s = scene([flicker])
    # a deep well: a whole flicker period's exposure stays below it
    sensor = SensorModel(
        full_well_electrons=1e6, electrons_per_us=40.0, read_noise_electrons=0.0, bit_depth=16
    )
    base_light = light(s)
    with SimDriver(s, fps=30, exposure_us=200.0, sensor=sensor) as d:
        d.start()
        frames = [d.read(1.0) for _ in range(2)]
        d.set_control("exposure_us", 10000.0)  # one flicker period at 100 Hz: averaged out
        steady = d.read(1.0)
    for f in frames:
        gain = flicker_gain(
            64,
            mains_hz=50.0,
            depth=0.5,
            harmonics=[],
            harmonic_phases_deg=[],
            line_time_us=100.0,
            exposure_us=200.0,
            start_s=f.truth["stream_time_s"],
            phase_deg=0.0,
        )
        rows = f.pixels.astype(np.float64).sum(axis=1) / base_light.sum(axis=1)
        assert rows / rows.mean() == pytest.approx(gain / gain.mean(), rel=0.02)
    assert not np.allclose(frames[0].pixels, frames[1].pixels, rtol=0.1)  # the frames' times differ
    rows = steady.pixels.astype(np.float64).sum(axis=1) / base_light.sum(axis=1)
    assert np.ptp(rows / rows.mean()) < 0.02


def test_exposure_drift_is_a_per_frame_gain():
    sigma = 0.1
    s = scene([{"name": "exposure_drift", "sigma": sigma}])
    with SimDriver(s, fps=0) as d:
        d.start()
        frames = [d.read(1.0) for _ in range(4)]
    for i, f in enumerate(frames):
        ctx = {"frame_index": i, "drift_seed": s.seed}
        want = EFFECTS["exposure_drift"].fn(np.ones((1, 1)), None, ctx, sigma=sigma)[0, 0]
        assert f.truth["light_level"] == pytest.approx(want)
    assert len({f.truth["light_level"] for f in frames}) == 4


def test_sensor_model_defaults_leave_room_both_ways_and_bad_ones_are_refused():
    sensor = SensorModel()
    assert 1000.0 <= sensor.nominal_exposure_us <= 2000.0
    brightest = sensor.electrons_per_us * sensor.nominal_exposure_us / sensor.full_well_electrons
    assert brightest == pytest.approx(0.8)
    assert SensorModel(bit_depth=8).pixel_format == "Mono8" and SensorModel(bit_depth=8).dtype is np.uint8
    for bad, words in (
        ({"full_well_electrons": 0}, "full_well_electrons"),
        ({"read_noise_electrons": -1}, "read_noise_electrons"),
        ({"bit_depth": 17}, "bit_depth"),
        ({"electrons_per_us": float("inf")}, "electrons_per_us"),
        ({"exposure_range_us": (0.0, 10.0)}, "exposure_range_us"),
        ({"exposure_range_us": (10.0, 100.0)}, "nominal exposure"),
        ({"gain_range_db": (10.0, 0.0)}, "gain_range_db"),
    ):
        with pytest.raises(ValueError, match=words):
            SensorModel(**bad)
