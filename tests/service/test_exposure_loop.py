"""The exposure loop on a stream: the sim driver's physical sensor under a light that steps
x20 up, x0.05 down and back, metered and re-exposed frame by frame through the driver."""

import numpy as np
import pytest

from fzascan.drivers.base import UnsupportedControl
from fzascan.drivers.sim import SimDriver
from fzascan.pipeline.sim import Scene
from fzascan.service.exposure import ExposureConfig, ExposureLoop, full_scale_of, meter

CAMERA = {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [128, 128]}
QR = {"kind": "qr", "payload": "LIGHT", "version": 1, "side_mm": 120, "distance_mm": 250}
FPS = 30.0
#: light relative to the scene's nominal one, from each time on (seconds of stream time)
STEPS = [(0.0, 1.0), (1.0, 20.0), (2.0, 1.0), (3.0, 0.05), (4.0, 1.0)]


def stepping_scene():
    effects = [{"name": "light_schedule", "levels": [list(s) for s in STEPS]}]
    return Scene.from_dict({"camera": CAMERA, "objects": [QR], "effects": effects, "seed": 3, "fps": FPS})


def run(driver, loop, frames):
    out = []
    for _ in range(frames):
        frame = driver.read(1.0)
        loop(frame, driver)
        stats = meter(frame.pixels, full_scale_of(frame.pixel_format))
        out.append((frame, stats, loop.state))
    return out


def test_the_loop_follows_x20_steps_of_the_light_within_five_frames(clock):
    config = ExposureConfig(max_exposure_us=50_000.0)
    with SimDriver(stepping_scene()) as driver:
        driver.start()
        loop = ExposureLoop(config, driver)
        seen = run(driver, loop, int(STEPS[-1][0] * FPS + 2 * FPS))
    exposures = np.array([f.exposure_us for f, _, _ in seen])
    assert np.isfinite(exposures).all() and (exposures > 0).all()  # every frame says its own
    low, high = config.target * (1 - config.dead_band), config.target * (1 + config.dead_band)
    for i, (t0, _) in enumerate(STEPS):
        first = round(t0 * FPS)
        end = round(STEPS[i + 1][0] * FPS) if i + 1 < len(STEPS) else len(seen)
        segment = seen[first:end]
        settled = next(k for k, (_, s, _) in enumerate(segment) if low <= s.level <= high and not s.clipped)
        assert settled <= 5, f"step at {t0} s took {settled} frames"
        after = segment[settled:]
        # no clipped shadow once settled, and no change of exposure at steady light
        assert all(s.clipped_fraction < 0.02 for _, s, _ in after)
        assert len({f.exposure_us for f, _, _ in after[2:]}) == 1
    # the light went up 20-fold: the exposure came down by about as much, and back
    bright = exposures[round(1.9 * FPS)]
    nominal = exposures[round(0.9 * FPS)]
    assert nominal / bright == pytest.approx(20.0, rel=0.2)
    state = seen[-1][2]
    assert state.status == "settled" and state.problem is None


def test_a_light_too_dim_for_the_cap_raises_the_gain(clock):
    scene = Scene.from_dict(
        {
            "camera": CAMERA,
            "objects": [QR],
            "effects": [{"name": "light_schedule", "levels": [[0.0, 0.05]]}],
            "seed": 3,
            "fps": FPS,
        }
    )
    config = ExposureConfig(max_exposure_us=4000.0)
    with SimDriver(scene) as driver:
        driver.start()
        loop = ExposureLoop(config, driver)
        seen = run(driver, loop, 20)
    last = seen[-1][0]
    assert last.exposure_us == pytest.approx(4000.0) and last.gain_db > 0
    assert seen[-1][1].level == pytest.approx(config.target, rel=config.dead_band)


class RefusingSim(SimDriver):
    """A camera that takes no exposure time (as one whose feature is locked would)."""

    def _set_control(self, name, value):
        if name == "exposure_us":
            raise UnsupportedControl(f"sim: {name} is read-only")
        super()._set_control(name, value)


def test_a_refused_exposure_leaves_a_clear_error_and_the_stream_going(clock):
    with RefusingSim(stepping_scene()) as driver:
        driver.start()
        loop = ExposureLoop(ExposureConfig(), driver)
        seen = run(driver, loop, 45)  # through the x20 step
    state = seen[-1][2]
    assert state.status == "error"
    assert "exposure_us" in state.problem and "read-only" in state.problem
    assert len(seen) == 45  # every frame was delivered and metered


def _sim_service(tmp_path, effects):
    """The app on the sim driver showing :data:`QR` under ``effects`` at 20 fps, as a test
    client (its lifespan runs when it is entered)."""
    import json
    import warnings

    from fzascan.service.app import create_app
    from fzascan.service.settings import Settings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Using `httpx` with `starlette.testclient`")
        from fastapi.testclient import TestClient

    scene = tmp_path / "scene.json"
    scene.write_text(
        json.dumps({"camera": CAMERA, "objects": [QR], "effects": effects, "seed": 3, "fps": 20})
    )
    settings = Settings(
        driver="sim",
        source=scene,
        camera="paper-sim",
        journal_path=tmp_path / "journal.sqlite",
        web=False,
        allowed_hosts=["testserver"],
    )
    return TestClient(create_app(settings))


def test_the_service_runs_the_loop_on_a_sim_camera_and_switches_its_mode(tmp_path):
    from tests.service.conftest import wait_for

    with _sim_service(tmp_path, []) as client:
        # the loop meters the camera's frames and reports them; auto is the cameras' default
        wait_for(lambda: client.get("/health").json()["exposure"]["frames"] >= 3, timeout=60)
        exposure = client.get("/health").json()["exposure"]
        assert exposure["mode"] == "auto" and exposure["exposure_us"] > 0 and exposure["level"] > 0
        metrics = client.get("/metrics").text
        assert "fzascan_exposure_us " in metrics and "fzascan_clipped_fraction " in metrics
        r = client.put(
            "/config",
            content='{"exposure": "manual", "exposure_max_us": 2000}',
            headers={"content-type": "application/json"},
        )
        assert r.status_code == 200 and r.json()["exposure"] == "manual"
        assert r.json()["exposure_max_us"] == 2000
        wait_for(lambda: client.get("/health").json()["exposure"]["state"] == "off", timeout=30)
        assert client.app.state.ctx.exposure.state.mode == "manual"


def test_a_detected_mains_lamp_makes_the_exposure_whole_flicker_periods(clock):
    # dim enough that the nominal exposure is over one 10 ms period of a 100 Hz lamp
    effects = [
        {"name": "light_schedule", "levels": [[0.0, 0.1]]},
        {"name": "flicker", "depth": 0.3, "mains_hz": 50.0, "line_time_us": 60.0},
    ]
    scene = Scene.from_dict({"camera": CAMERA, "objects": [QR], "effects": effects, "seed": 3, "fps": FPS})
    config = ExposureConfig(max_exposure_us=50_000.0)  # mains "auto": only what scans detect
    with SimDriver(scene) as driver:
        driver.start()
        loop = ExposureLoop(config, driver)
        free = run(driver, loop, 10)[-1][0].exposure_us
        assert free % 10_000.0 > 100.0  # without a detection: any exposure
        for _ in range(20):  # the scans report the lamp in every frame's record
            loop.flicker_seen(50.0)
            run(driver, loop, 1)
        seen = run(driver, loop, 10)
    exposure = seen[-1][0].exposure_us
    assert exposure >= 10_000.0 and exposure / 10_000.0 == pytest.approx(round(exposure / 10_000.0), abs=0.01)
    assert seen[-1][2].flicker_hz == 100.0
    assert seen[-1][1].level == pytest.approx(config.target, rel=config.dead_band)


def test_the_loop_says_which_frames_it_moves_away_from_and_asks_for_accumulation_at_low_light(clock):
    config = ExposureConfig(max_exposure_us=4000.0)
    with SimDriver(stepping_scene()) as driver:
        driver.start()
        loop = ExposureLoop(config, driver)
        lights = [loop(driver.read(1.0), driver) for _ in range(int(STEPS[-1][0] * FPS + FPS))]
    assert [x.sequence for x in lights] == list(range(len(lights)))
    for i, (t0, level) in enumerate(STEPS):
        first = round(t0 * FPS)
        end = round(STEPS[i + 1][0] * FPS) if i + 1 < len(STEPS) else len(lights)
        segment = lights[first:end]
        if i > 0:  # the step's first frame is off by x20: the loop moves away from it
            assert segment[0].unusable in ("clipped", "off-band")
        assert not any(x.unusable for x in segment[6:])  # settled: every frame is scanned
        # x0.05 at the 4 ms cap: the gain makes up the level, eight frames the photons
        assert segment[-1].accumulate_frames == (8 if level < 0.1 else 1)


def test_the_service_skips_and_counts_the_frames_the_loop_moves_away_from(tmp_path):
    from tests.service.conftest import wait_for

    # x20 the nominal light from the start: the first frames clip until the loop steps down
    effects = [{"name": "light_schedule", "levels": [[0.0, 20.0]]}]
    with _sim_service(tmp_path, effects) as client:
        line = 'fzascan_frames_skipped_total{reason="clipped"}'
        wait_for(lambda: line in client.get("/metrics").text, timeout=60)
        wait_for(lambda: client.get("/health").json()["exposure"]["state"] == "settled", timeout=60)
        worker = client.app.state.ctx.worker
        assert worker.state.frames_skipped.get("clipped", 0) >= 1
        assert worker.state.scan_errors == 0
