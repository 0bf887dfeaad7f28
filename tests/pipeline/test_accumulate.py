import dataclasses

import numpy as np
import pytest

from fzascan.pipeline.accumulate import FrameAccumulator, motion_statistic
from fzascan.pipeline.noise import estimate_noise
from fzascan.pipeline.operators import rfft2
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.sim import qr_scene, render

CAM = PRESETS["paper-sim"]


def frames(snr_db: float, seeds, **change):
    effects = [{"name": "gaussian_noise", "snr_db": snr_db}, {"name": "quantize", "bits": 12}]
    out = []
    for seed in seeds:
        scene = qr_scene("STILL", 250.0, version=3, effects=effects, seed=seed)
        if change:
            scene = dataclasses.replace(scene, objects=(dataclasses.replace(scene.objects[0], **change),))
        out.append(render(scene)[0])
    return out


def test_motion_statistic_is_one_for_white_noise_at_any_level(rng):
    for sigma in (1e-3, 1.0, 1e4):
        assert motion_statistic(sigma * rng.standard_normal((300, 410))) == pytest.approx(1.0, abs=0.06)
    assert motion_statistic(np.zeros((64, 64))) == 0.0


@pytest.mark.parametrize("snr_db", [25.0, 3.0])
def test_still_frames_accumulate_and_a_moved_code_resets(snr_db):
    still = frames(snr_db, range(1, 7))
    moved = frames(snr_db, [9], center_mm=(2.0, 0.0))[0]
    acc = FrameAccumulator(max_frames=4)
    counts = [acc.add(f).frames for f in still]
    assert counts == [1, 2, 3, 4, 4, 4]
    out = acc.add(moved)
    assert out.reset == "motion" and out.frames == 1 and out.motion > 1.5
    np.testing.assert_array_equal(out.frame, moved.astype(np.float32))
    with pytest.raises(ValueError):
        out.frame[0, 0] = 1  # read-only


def test_accumulating_raises_the_estimated_snr_by_the_frame_count():
    still = frames(10.0, range(1, 5))
    acc = FrameAccumulator(max_frames=4)
    for f in still:
        mean = acc.add(f).frame
    one = estimate_noise(rfft2(still[0] - still[0].mean()), still[0].shape, CAM)
    four = estimate_noise(rfft2(mean - mean.mean()), mean.shape, CAM)
    assert four.sigma == pytest.approx(one.sigma / 2, rel=0.1)  # sigma / sqrt(4)
    assert four.snr_db - one.snr_db == pytest.approx(10 * np.log10(4), abs=1.0)


def test_a_distance_change_is_motion_and_a_level_change_is_not():
    base = frames(25.0, [1])[0]
    nearer = frames(25.0, [2], distance_mm=255.0)[0]
    acc = FrameAccumulator(max_frames=3)
    acc.add(base)
    assert acc.add(base + 40.0 + np.random.default_rng(3).normal(0, 1e-3, base.shape)).reset is None
    assert acc.add(nearer).reset == "motion"


def test_shape_change_resets_and_one_frame_turns_accumulation_off():
    acc = FrameAccumulator(max_frames=4)
    acc.add(np.zeros((32, 32)))
    assert acc.add(np.zeros((32, 40))).reset == "frame shape changed"
    off = FrameAccumulator(max_frames=1)
    assert [off.add(np.ones((8, 8))).frames for _ in range(3)] == [1, 1, 1]
    with pytest.raises(ValueError):
        FrameAccumulator(max_frames=0)
    with pytest.raises(ValueError):
        FrameAccumulator(threshold=1.0)


def test_non_finite_frames_do_not_poison_the_mean():
    acc = FrameAccumulator(max_frames=4)
    acc.add(np.ones((64, 64)))
    bad = np.ones((64, 64))
    bad[3, 3] = np.nan
    assert acc.add(bad).reset == "motion"  # scan refuses this frame itself
    good = acc.add(np.ones((64, 64)))
    assert good.reset == "motion" and np.all(np.isfinite(good.frame))


def test_a_relit_still_code_is_folded_in_at_the_means_level_and_a_moved_one_is_not():
    still = frames(25.0, range(1, 4))
    moved = frames(25.0, [9], center_mm=(2.0, 0.0))[0]
    acc = FrameAccumulator(max_frames=4)
    acc.add(still[0])
    level = float(acc.add(still[1]).frame.mean())
    relit = acc.add(20.0 * still[2])  # the light stepped x20, the code did not move
    assert relit.reset is None and relit.frames == 3 and relit.motion < 1.5
    assert relit.light == pytest.approx(20.0, rel=0.02)
    assert float(relit.frame.mean()) == pytest.approx(level, rel=0.01)
    assert acc.add(20.0 * moved).reset == "motion"


def _share(before, after, new):
    """How much of ``new - before`` the mean took in."""
    d = (new - before).ravel().astype(np.float64)
    return float(np.dot((after - before).ravel(), d) / np.dot(d, d))


def test_a_noisier_frame_of_a_still_code_weighs_less_and_a_cleaner_one_more():
    clean = frames(25.0, range(1, 5))
    noisy = frames(0.0, range(5, 7))
    acc = FrameAccumulator(max_frames=4)
    for f in clean:
        before = np.array(acc.add(f).frame)
    after = np.array(acc.add(noisy[0]).frame)
    assert _share(before, after, noisy[0]) < 0.05  # equal weights would take in 1/4
    acc = FrameAccumulator(max_frames=4)
    for f in noisy:
        before = np.array(acc.add(f).frame)
    after = np.array(acc.add(clean[0]).frame)
    assert _share(before, after, clean[0]) > 0.9  # equal weights: 1/3


def test_resizing_keeps_the_mean_and_counts_on_to_the_new_depth():
    still = frames(10.0, range(1, 9))
    acc = FrameAccumulator(max_frames=2)
    assert [acc.add(f).frames for f in still[:3]] == [1, 2, 2]
    acc.resize(4)
    assert [acc.add(f).frames for f in still[3:6]] == [3, 4, 4]
    acc.resize(2)
    out = acc.add(still[6])
    assert out.frames == 2 and out.reset is None
    acc.resize(1)
    assert acc.add(still[7]).frames == 1
    with pytest.raises(ValueError):
        acc.resize(0)
