"""The scene's light over time: the ``light_schedule`` effect and the scene's ``fps``."""

import math

import numpy as np
import pytest

from fzascan.pipeline.sim import EFFECTS, Scene, render, validate_effects
from fzascan.pipeline.sim.effects import DEFAULT_FRAME_RATE_HZ, MAX_SCHEDULE_STEPS, light_level

SMALL = {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [64, 64]}
QR = {"kind": "qr", "payload": "L", "version": 1, "ecc": "L", "side_mm": 60, "distance_mm": 250}


def scene(effects=(), **extra):
    return Scene.from_dict({"camera": SMALL, "objects": [QR], "effects": list(effects), "seed": 2, **extra})


def schedule(levels):
    return {"name": "light_schedule", "levels": levels}


def test_light_level_is_stepwise_and_nominal_before_the_first_step():
    levels = [[0.5, 2.0], [1.0, 0.25], [3.0, 1.5]]
    assert light_level(levels, 0.0) == 1.0
    assert light_level(levels, 0.4999) == 1.0
    assert light_level(levels, 0.5) == 2.0  # a step holds from its own time
    assert light_level(levels, 0.9999) == 2.0
    assert light_level(levels, 1.0) == 0.25
    assert light_level(levels, 2.9) == 0.25
    assert light_level(levels, 3.0) == 1.5
    assert light_level(levels, 1e9) == 1.5
    assert light_level([[0, 3]], 0.0) == 3.0


def test_the_effect_scales_the_frame_by_the_level_at_the_frame_time():
    fn = EFFECTS["light_schedule"].fn
    frame = np.full((4, 5), 2.0)
    levels = [[0.0, 1.0], [1.0, 0.5]]
    # a stream's time wins over the frame index
    assert np.all(fn(frame, None, {"time_s": 1.0, "frame_index": 0}, levels=levels) == 1.0)
    assert np.all(fn(frame, None, {"time_s": 0.99, "frame_index": 500}, levels=levels) == 2.0)
    # else frame i at i / fps
    assert np.all(fn(frame, None, {"frame_index": 9, "fps": 10.0}, levels=levels) == 2.0)
    assert np.all(fn(frame, None, {"frame_index": 10, "fps": 10.0}, levels=levels) == 1.0)
    # with no rate given, at the default rate
    n = int(DEFAULT_FRAME_RATE_HZ)
    assert np.all(fn(frame, None, {"frame_index": n - 1}, levels=levels) == 2.0)
    assert np.all(fn(frame, None, {"frame_index": n}, levels=levels) == 1.0)


def test_render_changes_the_light_at_the_frame_of_each_step():
    n = int(DEFAULT_FRAME_RATE_HZ)  # frames at the default rate: the step at 1 s is frame n
    lit, _ = render(scene([schedule([[0.0, 1.0], [1.0, 0.4], [2.0, 1.0]])]), frame_index=n - 1)
    dim, _ = render(scene([schedule([[0.0, 1.0], [1.0, 0.4], [2.0, 1.0]])]), frame_index=n)
    back, _ = render(scene([schedule([[0.0, 1.0], [1.0, 0.4], [2.0, 1.0]])]), frame_index=2 * n)
    plain, _ = render(scene(), frame_index=0)
    assert np.array_equal(lit, plain) and np.array_equal(back, plain)
    np.testing.assert_allclose(dim, 0.4 * plain, rtol=1e-12)


def test_the_schedule_leaves_the_exposure_reference_alone():
    """A dimmer scene at the same exposure has fewer photons: its shot noise is larger
    against its signal, as a fixed exposure's is."""
    photons = 400.0
    noise = [{"name": "shot_noise", "photons": photons}]
    bright, _ = render(scene(noise), frame_index=3)
    dim, _ = render(scene([schedule([[0.0, 0.25]]), *noise]), frame_index=3)
    clean, _ = render(scene(), frame_index=3)
    # the frame in units of the clean maximum's photons: Poisson counts of (level x photons x light)
    for frame, level in ((bright, 1.0), (dim, 0.25)):
        counts = frame * photons / clean.max()
        assert counts.mean() == pytest.approx(level * photons * clean.mean() / clean.max(), rel=0.01)
        assert np.var(counts - level * photons * clean / clean.max()) == pytest.approx(counts.mean(), rel=0.1)


@pytest.mark.parametrize(
    ("levels", "words"),
    [
        ([], "must be a list of 1 to"),
        ("0 1", "must be a list of 1 to"),
        (5, "must be a list of 1 to"),
        ([[0.0, 1.0]] * (MAX_SCHEDULE_STEPS + 1), "must be a list of 1 to"),
        ([[0.0]], r"step 0 \(\[0\.0\]\) must be a pair \[t_s, level\]"),
        ([[0.0, 1.0, 2.0]], "step 0 .* must be a pair"),
        ([0.5], r"step 0 \(0\.5\) must be a pair"),
        ([[0.0, "1"]], "step 0 .* must be a pair"),
        ([[True, 1.0]], "step 0 .* must be a pair"),
        ([[0.0, math.nan]], "step 0 .* must be a pair .* finite"),
        ([[0.0, 1.0], [math.inf, 1.0]], "step 1 .* must be a pair .* finite"),
        ([[-0.5, 1.0]], r"step 0 \(\[-0\.5, 1\.0\]\): its time must be >= 0"),
        ([[0.0, 1.0], [1.0, 2.0], [1.0, 3.0]], r"step 2 \(\[1\.0, 3\.0\]\): times must increase strictly"),
        ([[0.0, 1.0], [2.0, 2.0], [1.0, 3.0]], "step 2 .* times must increase strictly .* at 2.0 s"),
        ([[0.0, 0.0]], "step 0 .* its level must be positive"),
        ([[0.0, 1.0], [1.0, -2.0]], "step 1 .* its level must be positive"),
    ],
)
def test_a_malformed_schedule_is_refused_naming_the_field(levels, words):
    with pytest.raises(ValueError, match=r"effect 'light_schedule' parameter 'levels' " + words):
        validate_effects([schedule(levels)])
    with pytest.raises(ValueError, match="'light_schedule' parameter 'levels'"):
        scene([schedule(levels)])


def test_a_schedule_without_levels_or_with_unknown_keys_is_refused():
    with pytest.raises(ValueError, match="effect 'light_schedule' needs parameter 'levels'"):
        validate_effects([{"name": "light_schedule"}])
    with pytest.raises(ValueError, match="effect 'light_schedule' has unknown parameters: level"):
        validate_effects([{"name": "light_schedule", "levels": [[0, 1]], "level": 2}])
    validate_effects([schedule([[0, 1], [0.5, 2], [7, 0.1]])])  # ints and floats alike
    validate_effects([schedule(((1.0, 0.5),))])  # tuples as lists


def test_scene_fps_round_trips_and_is_validated():
    s = scene(fps=24)
    assert s.fps == 24.0
    assert Scene.from_dict(s.to_dict()).fps == 24.0
    assert scene().fps is None and "fps" not in scene().to_dict()
    for bad in (0, -1, math.inf, math.nan, "30", True, [30]):
        with pytest.raises(ValueError, match="scene fps must be a positive number"):
            scene(fps=bad)
    with pytest.raises(ValueError, match="scene fps"):
        Scene(camera=scene().camera, objects=scene().objects, fps=0.0)
