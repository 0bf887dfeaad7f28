"""The exposure loop against a simulated camera: counts = light x exposure x gain, clipped at
full scale, with shot noise, and a one-frame control latency (a change reaches the second
frame after it). Frames are driven one by one; nothing here waits on a clock."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ConfigDict, ValidationError

from fzascan.drivers.base import ControlLimits, Frame
from fzascan.service.exposure import (
    CameraLimits,
    Controls,
    ExposureConfig,
    ExposureController,
    ExposureState,
    FrameStats,
    effective_mode,
    exposed_controls,
    full_scale_of,
    meter,
)
from fzascan.service.settings import ExposureMaxUs, ExposureModeSetting, MainsHzSetting, Settings

FULL = 4095
BLACK = 0.0
ELECTRONS_PER_COUNT = 3.7  # at 0 dB: a 15 ke- full well over 12 bits
LIMITS = CameraLimits(exposure_us=ControlLimits(10.0, 30e6), gain_db=ControlLimits(0.0, 48.0))
CONFIG = ExposureConfig()
TARGET = CONFIG.target
BAND = CONFIG.dead_band


def shadow(shape: tuple[int, int] = (64, 96)) -> np.ndarray:
    """A lensless frame's look: vignetted zone-plate fringes over a background, its 99.9th
    percentile at 1."""
    y, x = np.mgrid[: shape[0], : shape[1]]
    r2 = ((y - shape[0] / 2) ** 2 + (x - shape[1] / 2) ** 2) / (0.5 * max(shape)) ** 2
    pattern = (0.35 + 0.65 * 0.5 * (1 + np.cos(40.0 * r2))) * (1.0 - 0.5 * r2)
    return pattern / np.percentile(pattern, 99.9)


class Camera:
    """The sensor: ``light`` counts per microsecond at 0 dB where the shadow peaks."""

    def __init__(
        self,
        light: float,
        start: Controls | None = None,
        *,
        seed: int = 0,
        latency: int = 1,
        refuse_gain_above: float | None = None,
        ignore_exposure: bool = False,
    ) -> None:
        self.light = light
        self.controls = Controls(1000.0, 0.0) if start is None else start
        self.accumulate = 1
        self.rng = np.random.default_rng(seed)
        self.latency = latency
        self.pattern = shadow()
        self.queue: list[tuple[int, Controls]] = []
        self.index = 0
        self.refuse_gain_above = refuse_gain_above
        self.ignore_exposure = ignore_exposure

    def set(self, request: Controls, changed: tuple[str, ...]) -> None:
        """A change asked after frame ``index - 1``: the next frame is being exposed already."""
        self.accumulate = request.accumulate_frames
        if "gain_db" in changed and self.refuse_gain_above is not None:
            if request.gain_db > self.refuse_gain_above:
                raise ValueError(f"Gain {request.gain_db:.2f} out of range")
        base = self.queue[-1][1] if self.queue else self.controls
        set_exposure = "exposure_us" in changed and not self.ignore_exposure
        new = Controls(
            request.exposure_us if set_exposure else base.exposure_us,
            request.gain_db if "gain_db" in changed else base.gain_db,
        )
        self.queue.append((self.index + self.latency, new))

    def capture(self) -> tuple[np.ndarray, Controls]:
        for due, c in list(self.queue):
            if due <= self.index:
                self.controls = c
                self.queue.remove((due, c))
        gain = 10 ** (self.controls.gain_db / 20)
        counts = self.light * self.pattern * self.controls.exposure_us * gain
        electrons = np.minimum(counts * ELECTRONS_PER_COUNT / gain, 1e9)
        noisy = self.rng.poisson(electrons) * gain / ELECTRONS_PER_COUNT + BLACK
        pixels = np.clip(np.round(noisy), 0, FULL).astype(np.uint16)
        self.index += 1
        return pixels, Controls(self.controls.exposure_us, self.controls.gain_db, self.accumulate)


@dataclasses.dataclass
class Step:
    stats: FrameStats
    exposed: Controls
    request: Controls | None
    state: ExposureState


def drive(
    controller: ExposureController,
    camera: Camera,
    frames: int,
    state: ExposureState | None = None,
    *,
    flicker_hz: float | None = None,
) -> tuple[ExposureState, list[Step]]:
    """The capture loop: meter, update, apply (reporting a refusal back)."""
    state = controller.initial(camera.controls) if state is None else state
    steps = []
    for _ in range(frames):
        pixels, exposed = camera.capture()
        stats = meter(pixels, FULL)
        state, request = controller.update(state, stats, exposed, flicker_hz=flicker_hz)
        if request is not None:
            assert state.changed and set(state.changed) <= {"exposure_us", "gain_db", "accumulate_frames"}
            try:
                camera.set(request, state.changed)
            except ValueError as exc:
                state = controller.refused(state, control="gain_db", value=request.gain_db, reason=str(exc))
        steps.append(Step(stats, exposed, request, state))
    return state, steps


def in_band(stats: FrameStats) -> bool:
    return TARGET * (1 - BAND) <= stats.level <= TARGET * (1 + BAND) and stats.clipped_fraction == 0


def settled_at(steps: list[Step]) -> int:
    """The first frame in band after which nothing is asked any more."""
    last_request = max((i for i, s in enumerate(steps) if s.request is not None), default=-1)
    for i, s in enumerate(steps):
        if i > last_request and in_band(s.stats):
            return i
    raise AssertionError("never settled: " + ", ".join(f"{s.stats.level:.2f}" for s in steps))


def assert_within_limits(steps: list[Step], config: ExposureConfig = CONFIG) -> None:
    for s in steps:
        r = s.request
        if r is None:
            continue
        assert LIMITS.exposure_us.clamp(r.exposure_us) == r.exposure_us
        assert r.exposure_us <= config.max_exposure_us
        assert 0.0 <= r.gain_db <= min(config.max_gain_db, 48.0)
        assert r.accumulate_frames in (1, 2, 4, 8)


# -- metering -------------------------------------------------------------------------------


def test_meter_reports_the_high_percentile_the_clipped_share_and_the_mean():
    pixels = np.arange(100 * 100, dtype=np.uint16).reshape(100, 100) % 4096
    pixels[0, :20] = FULL  # 20 clipped pixels
    stats = meter(pixels, FULL)
    sample = pixels.ravel()
    assert stats.samples == sample.size
    assert stats.clipped_fraction == pytest.approx(np.mean(sample >= 0.99 * FULL))
    assert stats.mean == pytest.approx(sample.mean())
    assert abs(stats.high - np.percentile(sample, 99.9)) <= 2
    assert stats.quantiles == tuple(sorted(stats.quantiles))
    assert stats.level == pytest.approx(stats.high / FULL)


def test_meter_subsamples_a_full_frame_with_steps_that_avoid_the_fringes_period():
    rng = np.random.default_rng(1)
    pixels = rng.integers(0, 3000, (2048, 3072), dtype=np.uint16)
    stats = meter(pixels, FULL, max_samples=1 << 16)
    assert 0.5 * (1 << 16) <= stats.samples <= 1 << 16
    assert abs(stats.high - np.percentile(pixels, 99.9)) < 30
    assert stats.clipped_fraction == 0.0


@pytest.mark.parametrize(
    "pixels, decision",
    [
        (np.zeros((64, 64), np.uint16), "up-hard"),
        (np.full((64, 64), FULL, np.uint16), "down-hard"),
        (np.full((1, 1), 1234, np.uint16), "up"),
        (np.full((40, 30), 2000, np.uint16), "up"),
        (np.full((40, 30), 3358, np.uint16), "none"),
        (np.zeros((0, 5), np.uint16), "none"),
        (np.full((8, 8), np.nan), "up-hard"),
        (np.array([[np.nan, np.inf], [-np.inf, 5.0]]), "down"),
    ],
    ids=["zero", "saturated", "1x1", "flat", "flat-at-target", "empty", "nan", "non-finite"],
)
def test_degenerate_frames_give_defined_statistics_and_decisions(pixels, decision):
    stats = meter(pixels, FULL)
    assert all(math.isfinite(v) for v in (stats.high, stats.mean, stats.clipped_fraction, *stats.quantiles))
    assert 0.0 <= stats.clipped_fraction <= 1.0
    controller = ExposureController(CONFIG, LIMITS)
    exposed = Controls(1000.0, 0.0)
    state, request = controller.update(controller.initial(exposed), stats, exposed)
    assert state.status != "error"
    assert all(not isinstance(v, float) or math.isfinite(v) for v in state.to_dict().values())
    if decision == "none":
        assert request is None
        return
    assert request is not None
    assert_within_limits([Step(stats, exposed, request, state)])
    ratio = request.brightness / exposed.brightness
    expected = {"up-hard": ratio >= 8, "up": 1 < ratio < 8, "down-hard": ratio <= 1 / 4, "down": ratio < 1}
    assert expected[decision], ratio


def test_full_scale_of_the_pixel_formats():
    assert full_scale_of("Mono12p") == 4095 and full_scale_of("Mono8") == 255
    assert full_scale_of("Y16") == 65535 and full_scale_of("BayerRG8") == 4 * 255


# -- settling -------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_light_steps_settle_within_five_frames_without_clipping_afterwards(seed):
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(2.0, Controls(300.0, 0.0), seed=seed)
    state, steps = drive(controller, camera, 20)
    settled_at(steps)
    for factor in (20.0, 0.05, 0.05, 20.0):  # up, down, down again into gain, back up
        camera.light *= factor
        state, steps = drive(controller, camera, 30, state)
        at = settled_at(steps)
        assert at <= 4, f"light x{factor}: settled at frame {at}"
        assert all(s.stats.clipped_fraction == 0 for s in steps[at:])
        assert state.status == "settled" and state.problem is None
        assert_within_limits(steps)


def test_a_bright_step_is_never_answered_twice_from_frames_of_the_old_exposure():
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(2.0, Controls(1650.0, 0.0))
    state, _ = drive(controller, camera, 10)
    camera.light *= 20
    state, steps = drive(controller, camera, 8, state)
    for i, s in enumerate(steps):
        if s.request is not None:
            # the frame after a change was exposed before it: it must not trigger another
            assert steps[i + 1].request is None
            assert steps[i + 1].exposed != s.request


def changes_per_window(steps: list[Step], window: int = 3) -> int:
    """The most changes asked within any ``window`` consecutive frames."""
    asked = [s.request is not None for s in steps]
    return max(sum(asked[i : i + window]) for i in range(len(asked) - window + 1))


@pytest.mark.parametrize("light", [0.5, 2.0, 30.0])
def test_steady_light_changes_nothing_once_settled(light):
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(light, Controls(1000.0, 0.0), seed=7)
    state, steps = drive(controller, camera, 10)  # from a cold start: a step or two
    assert sum(s.request is not None for s in steps) <= 2
    assert settled_at(steps) <= 4
    state, steps = drive(controller, camera, 100, state)
    assert not any(s.request for s in steps)
    assert all(in_band(s.stats) for s in steps)
    assert state.status == "settled"


def test_a_light_that_jitters_about_the_band_edge_changes_at_most_once_per_three_frames():
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(2.0, Controls(1000.0, 0.0), seed=14)
    state, _ = drive(controller, camera, 10)
    jitter = np.random.default_rng(15).lognormal(0.0, 0.06, 100)
    steps = []
    for factor in jitter:
        camera.light = 2.0 * factor
        state, more = drive(controller, camera, 1, state)
        steps += more
    assert changes_per_window(steps) <= 1
    assert 0 < sum(s.request is not None for s in steps) <= 100 // 3


def test_a_small_drift_out_of_the_band_waits_three_frames():
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(2.0, Controls(1000.0, 0.0), seed=3)
    state, steps = drive(controller, camera, 15)
    camera.light *= 1.25  # out of the band, within a large step
    state, steps = drive(controller, camera, 12, state)
    changes = [i for i, s in enumerate(steps) if s.request is not None]
    assert len(changes) == 1
    settled_at(steps)


# -- the order of the controls ------------------------------------------------------------------


def test_gain_rises_only_once_exposure_is_at_its_cap():
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(3.0, Controls(500.0, 0.0), seed=4)
    state, all_steps = drive(controller, camera, 10)
    for _ in range(12):
        camera.light *= 0.7
        state, steps = drive(controller, camera, 8, state)
        all_steps += steps
    requests = [s.request for s in all_steps if s.request is not None]
    assert any(r.gain_db > 0 for r in requests)
    for r in requests:
        if r.gain_db > 0:
            assert r.exposure_us == pytest.approx(CONFIG.max_exposure_us)
        if r.accumulate_frames > 1:  # the photons the gain does not make up
            assert r.exposure_us == pytest.approx(CONFIG.max_exposure_us)
            assert r.accumulate_frames <= 2 * 10 ** (r.gain_db / 20) + 1e-9
    assert_within_limits(all_steps)


# at the cap and 0 dB the peak is light x 4000 counts: the target (3358) is short by a factor
# 1.6, 3 and 6 at these lights, which the gain makes up in level but not in photons
@pytest.mark.parametrize("light, frames", [(0.5247, 2), (0.2798, 4), (0.1399, 8)])
def test_accumulation_makes_up_the_photons_the_gain_does_not(light, frames):
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(light, Controls(1000.0, 0.0), seed=5)
    state, steps = drive(controller, camera, 20)
    for s in steps:
        if s.request is not None and s.request.accumulate_frames > 1:
            assert s.request.exposure_us == pytest.approx(CONFIG.max_exposure_us)
    assert state.current is not None and state.current.accumulate_frames == frames
    assert state.current.gain_db == pytest.approx(20 * np.log10(3358 / (light * 4000)), abs=1.0)
    assert state.status == "settled" and state.problem is None  # the gain reaches the level
    assert not any(s.request for s in steps[8:])


def test_a_darker_scene_than_eight_frames_make_up_is_limited_at_eight():
    controller = ExposureController(CONFIG, LIMITS)
    state, _ = drive(controller, Camera(0.0002, Controls(1000.0, 0.0)), 20)
    assert state.current is not None and state.current.accumulate_frames == 8
    assert state.status == "limited"


def test_more_light_gives_the_accumulation_back_before_anything_else():
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(0.2798, Controls(1000.0, 0.0), seed=6)
    state, _ = drive(controller, camera, 20)
    assert state.current is not None and state.current.accumulate_frames == 4
    camera.light *= 6
    state, steps = drive(controller, camera, 20, state)
    assert state.current is not None and state.current.accumulate_frames == 1
    assert settled_at(steps) <= 4


def test_too_bright_for_the_shortest_exposure_is_limited():
    controller = ExposureController(CONFIG, LIMITS)
    state, steps = drive(controller, Camera(1000.0, Controls(1000.0, 0.0)), 20)
    assert state.current is not None and state.current.exposure_us == 10.0
    assert state.current.gain_db == 0.0
    assert state.status == "limited" and state.problem is not None and "too bright" in state.problem
    assert not any(s.request for s in steps[10:])


# -- flicker ----------------------------------------------------------------------------------


def test_exposure_is_whole_flicker_periods_when_the_cap_allows():
    config = ExposureConfig(max_exposure_us=40_000.0, mains_hz=50)
    controller = ExposureController(config, LIMITS)
    camera = Camera(0.15, Controls(1000.0, 0.0), seed=8)  # wants about 22 ms at 0 dB
    state, steps = drive(controller, camera, 15)
    assert state.current is not None
    requests = [s.request for s in steps if s.request is not None]
    for r in requests:
        if r.exposure_us >= 10_000.0:
            periods = r.exposure_us / 10_000.0
            assert periods == pytest.approx(round(periods), abs=1e-9)
    assert state.current.exposure_us == pytest.approx(20_000.0)
    assert state.current.gain_db > 0  # makes up what whole periods left
    settled_at(steps)


def test_exposure_is_free_when_the_cap_is_shorter_than_a_flicker_period():
    controller = ExposureController(ExposureConfig(max_exposure_us=4000.0, mains_hz=50), LIMITS)
    state, steps = drive(controller, Camera(1.2, Controls(1000.0, 0.0), seed=9), 15)
    assert state.current is not None
    assert 2000.0 < state.current.exposure_us < 4000.0
    settled_at(steps)


def test_a_detected_flicker_is_followed_in_auto_and_kept_while_it_is_averaged_away():
    controller = ExposureController(ExposureConfig(max_exposure_us=30_000.0), LIMITS)
    camera = Camera(0.2, Controls(1000.0, 0.0), seed=10)  # wants about 17 ms
    state, _ = drive(controller, camera, 10)
    assert state.current is not None and state.current.exposure_us != pytest.approx(2 * 1e6 / 120)
    state, _ = drive(controller, camera, 6, state, flicker_hz=120.0)
    assert state.current is not None
    assert state.current.exposure_us == pytest.approx(2 * 1e6 / 120)  # two periods of 8.333 ms
    # whole periods average the flicker away: the detector sees none, and it is kept
    state, steps = drive(controller, camera, 10, state)
    assert not any(s.request for s in steps) and state.flicker_hz == 120.0


# -- limits and errors -------------------------------------------------------------------------


def test_requests_are_clamped_to_the_camera_limits_and_a_read_only_gain_is_never_asked():
    limits = CameraLimits(
        exposure_us=ControlLimits(50.0, 3000.0), gain_db=ControlLimits(0.0, 6.0, writable=False)
    )
    controller = ExposureController(CONFIG, limits)
    camera = Camera(0.3, Controls(1000.0, 2.0), seed=11)
    state, steps = drive(controller, camera, 20)
    for s in steps:
        if s.request is not None:
            assert 50.0 <= s.request.exposure_us <= 3000.0
            assert s.request.gain_db == 2.0 and "gain_db" not in s.state.changed
    assert state.current is not None and state.current.exposure_us == 3000.0
    camera.light = 500.0
    state, steps = drive(controller, camera, 20, state)
    assert state.current is not None and state.current.exposure_us == 50.0
    assert state.status == "limited"


def test_a_refused_value_leaves_a_clear_error_naming_the_control_and_is_not_asked_again():
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(0.1, Controls(1000.0, 0.0), refuse_gain_above=10.0)  # needs about 18 dB
    state, steps = drive(controller, camera, 30)
    assert state.status == "error"
    assert state.problem is not None and "gain_db" in state.problem and "out of range" in state.problem
    refused = [s for s in steps if s.request is not None and s.request.gain_db > 10.0]
    assert len(refused) == 1  # asked once, then the error stands
    report = state.to_dict()
    assert report["state"] == "error" and report["problem"] == state.problem
    # a change of light that needs something else is tried, and clears the error once it lands
    camera.light = 2.0
    state, steps = drive(controller, camera, 20, state)
    assert state.status == "settled" and state.problem is None


def test_a_camera_that_ignores_a_request_is_reported_not_waited_on_forever():
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(10.0, Controls(1000.0, 0.0), ignore_exposure=True)
    state, steps = drive(controller, camera, 30)
    assert state.status == "error"
    assert state.problem is not None and "exposure_us" in state.problem
    assert state.requested is None
    assert sum(s.request is not None for s in steps) <= 3


def test_an_exception_inside_the_loop_becomes_an_error_state():
    controller = ExposureController(CONFIG, LIMITS)
    bogus: Any = object()
    state, request = controller.update(controller.initial(), bogus, Controls(1000.0))
    assert request is None and state.status == "error" and state.problem
    state, _ = drive(controller, Camera(2.0), 6, state)
    assert state.status == "settled"


def test_frames_without_exposure_metadata_are_counted_through_the_latency():
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(2.0, Controls(500.0, 0.0), seed=12)
    state = controller.initial(camera.controls)
    requests = 0
    for _ in range(20):
        pixels, _ = camera.capture()
        state, request = controller.update(state, meter(pixels, FULL), None)
        if request is not None:
            requests += 1
            camera.set(request, state.changed)
    assert requests <= 2 and state.status == "settled"
    no_controls = controller.initial()
    state, request = controller.update(no_controls, meter(camera.capture()[0], FULL), None)
    assert request is None and state.status == "error" and "no exposure" in (state.problem or "")
    state, _ = drive(controller, camera, 6, state)  # frames that say again: the error is gone
    assert state.status == "settled" and state.problem is None


def test_exposed_controls_come_from_the_frame():
    state = ExposureState(current=Controls(1000.0, 3.0, 4))
    pixels = np.zeros((4, 4), np.uint16)
    frame = Frame(pixels, 0, 0.0, "cam", "Mono16", exposure_us=2000.0, gain_db=None)
    assert exposed_controls(frame, state) == Controls(2000.0, 3.0, 4)
    assert exposed_controls(Frame(pixels, 0, 0.0, "cam", "Mono16"), state) is None


# -- modes and settings -------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["manual", "camera"])
def test_manual_and_camera_modes_only_report(mode):
    controller = ExposureController(ExposureConfig(mode=mode), LIMITS)
    state, steps = drive(controller, Camera(40.0, Controls(1000.0, 0.0)), 10)
    assert not any(s.request for s in steps)
    assert state.status == "off" and state.to_dict()["mode"] == mode
    assert state.clipped_fraction is not None and state.clipped_fraction > 0.99


def test_a_source_without_exposure_control_is_manual():
    assert effective_mode("auto", frozenset({"frame_rate"})) == "manual"
    assert effective_mode("camera", frozenset({"frame_rate"})) == "manual"
    assert effective_mode("auto", frozenset({"exposure_us", "gain_db"})) == "auto"


def test_the_exposure_settings_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("FZASCAN_SOURCE", str(tmp_path))
    settings = Settings()
    assert (settings.exposure, settings.exposure_max_us, settings.mains_hz) == ("auto", 4000.0, "auto")
    assert settings.exposure_config() == ExposureConfig()
    monkeypatch.setenv("FZASCAN_EXPOSURE", "camera")
    monkeypatch.setenv("FZASCAN_EXPOSURE_MAX_US", "12000")
    monkeypatch.setenv("FZASCAN_MAINS_HZ", "60")
    config = Settings().exposure_config()
    assert (config.mode, config.max_exposure_us, config.mains_hz) == ("camera", 12000.0, 60)


@pytest.mark.parametrize(
    "name, value",
    [
        ("EXPOSURE", "off"),
        ("EXPOSURE_MAX_US", "0"),
        ("EXPOSURE_MAX_US", "-5"),
        ("EXPOSURE_MAX_US", "nan"),
        ("EXPOSURE_MAX_US", "1e9"),
        ("MAINS_HZ", "55"),
        ("MAINS_HZ", "yes"),
    ],
)
def test_invalid_exposure_settings_are_refused_naming_the_setting(monkeypatch, tmp_path, name, value):
    monkeypatch.setenv("FZASCAN_SOURCE", str(tmp_path))
    monkeypatch.setenv(f"FZASCAN_{name}", value)
    with pytest.raises(ValidationError, match=name.lower()):
        Settings()


def test_the_exposure_types_bound_a_live_change_too():
    class Change(BaseModel):
        model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
        exposure: ExposureModeSetting
        exposure_max_us: ExposureMaxUs
        mains_hz: MainsHzSetting

    ok = Change.model_validate_json('{"exposure": "manual", "exposure_max_us": 8000, "mains_hz": 50}')
    assert (ok.exposure, ok.exposure_max_us, ok.mains_hz) == ("manual", 8000.0, 50)
    for bad in ('"exposure": "dim"', '"exposure_max_us": 5', '"exposure_max_us": 1e12', '"mains_hz": 100'):
        body = {"exposure": "auto", "exposure_max_us": 4000, "mains_hz": "auto"}
        key, value = bad.split(": ")
        body[key.strip('"')] = json.loads(value)
        with pytest.raises(ValidationError, match=key.strip('"')):
            Change.model_validate(body)


def test_a_cap_lowered_or_a_mode_switched_at_run_time_takes_effect_on_the_next_frame():
    camera = Camera(0.5, Controls(1000.0, 0.0), seed=13)
    state, _ = drive(ExposureController(CONFIG, LIMITS), camera, 12)
    assert state.current is not None and state.current.exposure_us == 4000.0
    lower = ExposureController(ExposureConfig(max_exposure_us=2000.0), LIMITS)
    state, steps = drive(lower, camera, 10, state)
    assert steps[0].request is not None and steps[0].request.exposure_us == 2000.0
    assert state.current is not None and state.current.exposure_us == 2000.0
    assert state.status == "settled" and in_band(steps[-1].stats)
    manual = ExposureController(ExposureConfig(mode="manual"), LIMITS)
    camera.light *= 5
    state, steps = drive(manual, camera, 5, state)
    assert not any(s.request for s in steps) and state.status == "off" and state.mode == "manual"


# -- any light -----------------------------------------------------------------------------------


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    log_light=st.floats(min_value=-3.0, max_value=2.5),
    log_exposure=st.floats(min_value=1.5, max_value=5.0),
    gain=st.floats(min_value=0.0, max_value=24.0),
    seed=st.integers(0, 1000),
)
def test_any_light_settles_within_bounds(log_light, log_exposure, gain, seed):
    controller = ExposureController(CONFIG, LIMITS)
    camera = Camera(10**log_light, Controls(10**log_exposure, gain), seed=seed)
    state, steps = drive(controller, camera, 16)
    assert_within_limits(steps)
    assert state.status in ("settled", "limited")
    assert not any(s.request for s in steps[10:])  # from up to 10^5 times too much light
    last = steps[-1].stats
    if state.status == "settled":
        assert in_band(last)
    assert last.clipped_fraction < 1e-3


# -- frames the loop is moving away from --------------------------------------------------------


def flat(level: float, seed: int = 0) -> FrameStats:
    pixels = level * FULL + np.random.default_rng(seed).normal(0.0, 2.0, (64, 64))
    return meter(np.clip(pixels, 0, FULL).astype(np.uint16), FULL)


def test_a_frame_the_loop_is_moving_away_from_is_unusable_while_its_request_is_pending():
    controller = ExposureController(CONFIG, LIMITS)
    before = controller.initial(Controls(1000.0, 0.0))
    clipped = flat(1.0)
    moving, request = controller.update(before, clipped, Controls(1000.0, 0.0))
    assert request is not None and moving.requested is not None
    assert controller.unusable(moving, clipped) == "clipped"
    assert controller.unusable(moving, flat(TARGET / (CONFIG.skip_factor * 1.5))) == "off-band"
    assert controller.unusable(moving, flat(TARGET / 1.5)) is None  # off, but worth a scan
    # nothing pending (settled, or limited: the loop cannot better it): every frame is scanned
    assert controller.unusable(before, clipped) is None
    manual = ExposureController(dataclasses.replace(CONFIG, mode="manual"), LIMITS)
    assert manual.unusable(moving, clipped) is None
    with pytest.raises(ValueError):
        ExposureConfig(skip_factor=1.2)
