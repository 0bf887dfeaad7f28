"""The retry ladder (pipeline/retry.py): what it reads, what it never invents, its budget."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from fzascan.pipeline.autofocus import FocusResult
from fzascan.pipeline.live import LiveOptions, scan_live
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.retry import (
    DEFAULT_RUNGS,
    RUNGS,
    RetryOptions,
    local_contrast,
    other_peaks,
    read_confirmed,
    read_views,
)
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import Scene, SceneObject, qr_scene, render
from fzascan.pipeline.sim.qr import qr_modules
from fzascan.service.schema import ScanRecord
from tests.conftest import qr_frame

CAM = PRESETS["paper-sim"]
#: bench.hard's mismatched mask: a binary plate with a finite aperture, scanned with the Gabor model
MISMATCHED = (
    {"name": "binary_mask"},
    {"name": "finite_aperture", "radius_mm": 4.5},
    {"name": "gaussian_noise", "snr_db": 20},
    {"name": "quantize", "bits": 8},
)
UNLIMITED = ScanOptions(retry=RetryOptions(solver_runs=99, budget_ms=math.inf))
OFF = ScanOptions(retry=RetryOptions(budget_ms=0.0))


@functools.lru_cache(maxsize=8)
def mismatched(payload: str, z: float, version: int, ecc: str, seed: int) -> np.ndarray:
    frame, _ = render(
        qr_scene(
            payload,
            z,
            version=version,
            ecc=ecc,
            effects=MISMATCHED,
            seed=seed,
        )
    )
    frame.setflags(write=False)
    return frame


# near, large codes of this scene that the focused reconstruction does not read (measured:
# 7 of 64 such frames, all 150-172 mm; these two are among them), and the rung that reads each
LOST = [("L5H159-10", 159.0, 5, "H", 1601010), ("L6H170-22", 170.0, 6, "H", 1601022)]
READ_BY = {"L5H159-10": "tau", "L6H170-22": "tau"}


def record(result) -> dict:
    out = result.to_dict()
    ScanRecord.model_validate(out)
    return out


@pytest.mark.parametrize("payload, z, version, ecc, seed", LOST)
def test_a_frame_the_focus_does_not_read_is_read_by_a_confirmed_rung(payload, z, version, ecc, seed):
    frame = mismatched(payload, z, version, ecc, seed)
    off = scan(frame, CAM, OFF)
    assert off.codes == [] and off.retry is None and "retry" not in record(off)
    on = scan(frame, CAM, UNLIMITED)
    assert [c.text for c in on.codes] == [payload]
    assert on.codes[0].confirmed_by, "a rung's code is returned only when a second decoder read it"
    rung = READ_BY[payload]
    assert on.retry is not None and on.retry.rung == rung
    assert record(on)["retry"]["rung"] == rung and record(on)["retry"]["attempts"][-1]["read"]
    assert "retry" in on.timings_ms
    # the shadow fit runs on the rung's code: the distance is the fitted one
    assert on.distance_source == "refined" and abs(on.distance_mm - z) / z < 0.01
    assert on.reconstruction is not None and np.all(np.isfinite(on.reconstruction))


def test_a_decoded_frame_never_climbs_and_gives_the_same_record():
    frame = qr_frame(240.0, 4, "Q", "no ladder")
    with_ladder, without = record(scan(frame, CAM, UNLIMITED)), record(scan(frame, CAM, OFF))
    assert "retry" not in with_ladder and "retry" not in with_ladder["timings_ms"]
    with_ladder.pop("timings_ms"), without.pop("timings_ms")
    assert with_ladder == without


def test_the_budget_stops_the_ladder():
    payload, z, version, ecc, seed = LOST[0]
    result = scan(
        mismatched(payload, z, version, ecc, seed), CAM, ScanOptions(retry=RetryOptions(budget_ms=1e-6))
    )
    assert result.codes == [] and result.retry is not None
    assert result.retry.stopped == "budget" and result.retry.attempts == [] and result.retry.rung is None
    assert record(result)["retry"]["budget_ms"] == 1e-6 and record(result)["retry"]["solver_runs"] == 0


def test_the_solver_run_budget_leaves_the_rungs_without_a_solver():
    payload, z, version, ecc, seed = LOST[0]
    frame = mismatched(payload, z, version, ecc, seed)
    result = scan(frame, CAM, ScanOptions(retry=RetryOptions(solver_runs=0)))
    assert result.retry is not None and result.retry.solver_runs == 0
    assert [a.rung for a in result.retry.attempts] == ["flatten", "backprop", "contrast"]
    assert result.retry.stopped == "solver-runs" and result.codes == []
    # the default: three solver runs at most, the first of which reads this frame
    default = scan(frame, CAM).retry
    assert default is not None and default.rung == "tau" and default.solver_runs == 1


NOISE = ({"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12})
WITHOUT_MOTION = ScanOptions(
    retry=RetryOptions(
        solver_runs=99, budget_ms=math.inf, rungs=tuple(r for r in DEFAULT_RUNGS if r != "motion")
    )
)


@functools.lru_cache(maxsize=2)
def moving(payload: str, z: float, version: int, angle_deg: float) -> np.ndarray:
    blur = {"name": "motion_blur", "length_modules": 2.0, "angle_deg": angle_deg}
    frame, _ = render(
        qr_scene(
            payload,
            z,
            version=version,
            effects=(blur, *NOISE),
            seed=7,
        )
    )
    frame.setflags(write=False)
    return frame


def test_a_code_moving_two_modules_is_read_by_the_motion_rung_alone():
    # found among bench.hard's motion-2 frames of its tuning seed (7): every other rung,
    # without a limit, reads nothing on it
    frame = moving("MOVING-205", 205.0, 2, 67.6)
    assert scan(frame, CAM, WITHOUT_MOTION).codes == []
    result = scan(frame, CAM)  # the default ladder and budget
    assert [c.text for c in result.codes] == ["MOVING-205"] and result.codes[0].confirmed_by
    assert result.retry is not None and result.retry.rung == "motion"
    assert result.retry.solver_runs == 3  # one deblurring solve of three times the iterations
    assert record(result)["retry"]["attempts"][0]["rung"] == "motion"
    assert abs(result.distance_mm - 205.0) / 205.0 < 0.03
    assert result.reconstruction is not None and np.all(np.isfinite(result.reconstruction))


def test_the_motion_rung_needs_three_solver_runs_of_the_budget():
    frame = moving("MOVING-205", 205.0, 2, 67.6)
    result = scan(frame, CAM, ScanOptions(retry=RetryOptions(solver_runs=2)))
    assert result.retry is not None and "motion" not in [a.rung for a in result.retry.attempts]
    assert result.retry.solver_runs <= 2


def test_the_live_path_does_not_climb():
    payload, z, version, ecc, seed = LOST[0]
    live = scan_live(
        mismatched(payload, z, version, ecc, seed), CAM, UNLIMITED, live=LiveOptions(), track=None, moved=True
    )
    assert live.result.codes == [] and live.result.retry is None


SMALL = dataclasses.replace(CAM, shape=(256, 256))


def codeless(kind: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if kind == "blank":
        return np.zeros(SMALL.shape)
    if kind == "flat":
        return np.full(SMALL.shape, 3000.0)
    if kind == "noise":
        return np.clip(2000 + 300 * rng.standard_normal(SMALL.shape), 0, 4095)
    # through the simulator: QR-like random cells (no finder patterns), the same moving two
    # cells during the exposure, or a smooth texture
    image = (rng.random((29, 29)) > 0.5).astype(float) if kind != "smooth" else rng.random((10, 10))
    obj = SceneObject(kind="image", distance_mm=float(rng.integers(150, 351)), side_mm=160.0, image=image)
    effects = MISMATCHED if seed % 2 else NOISE
    if kind == "moving":
        effects = ({"name": "motion_blur", "length_modules": 2.0, "angle_deg": 40.0 * seed}, *NOISE)
    return render(Scene(camera=SMALL, objects=(obj,), effects=effects, seed=seed))[0]


@pytest.mark.parametrize(
    "kind, seed",
    [
        ("blank", 0),
        ("flat", 0),
        *[(k, s) for k in ("noise", "modules", "moving", "smooth") for s in (1, 2, 3)],
    ],
)
def test_no_code_from_a_frame_without_one(kind, seed):
    result = scan(codeless(kind, seed), SMALL, UNLIMITED)
    assert result.codes == []
    assert result.retry is not None  # the frame decoded nothing, so the ladder had its turn
    if kind == "noise":
        assert result.retry.skipped in ("blank", "noise-explained") and result.retry.attempts == []
    if kind in ("modules", "moving", "smooth"):
        # a textured frame is no noise: every rung ran on it, and none was believed
        assert result.retry.skipped is None and result.retry.stopped is None
        assert {a.rung for a in result.retry.attempts} >= {"tau", "backprop", "contrast"}
        assert not any(a.read for a in result.retry.attempts)
    if kind == "moving":  # the motion rung made its deblurred image, and it was not believed
        assert [a.images for a in result.retry.attempts if a.rung == "motion"] == [1]


def symbol_image(payload: str, px: int = 6) -> np.ndarray:
    return np.kron(1.0 - qr_modules(payload, 2, "M"), np.ones((px, px)))


def test_a_code_one_decoder_alone_reads_is_not_returned():
    image = symbol_image("two readers")
    codes, lone = read_confirmed(image, ("zbar", "opencv"))
    assert [c.text for c in codes] == ["two readers"] and lone == []
    assert codes[0].decoder == "zbar" and codes[0].confirmed_by == ("opencv",)
    codes, lone = read_confirmed(image, ("zbar",))
    assert codes == [] and [c.text for c in lone] == ["two readers"]
    assert read_confirmed(np.zeros((10, 10)), ("zbar", "opencv")) == ([], [])


def test_the_enlarged_view_confirms_only_with_a_second_decoder():
    image = symbol_image("small modules", px=3)
    codes, lone = read_views(image, ("zbar", "opencv"), upscale=2)
    assert [c.text for c in codes] == ["small modules"] and lone == []
    h, w = image.shape
    assert all(0 <= x <= w and 0 <= y <= h for x, y in codes[0].corners)  # the image's pixels
    # one decoder on both views is one reading, not two
    codes, lone = read_views(image, ("zbar",), upscale=2)
    assert codes == [] and [c.text for c in lone] == ["small modules"]
    assert read_views(image, ("zbar", "opencv"), upscale=1) == read_confirmed(image, ("zbar", "opencv"))
    assert read_views(np.zeros((10, 10)), ("zbar", "opencv"), upscale=2) == ([], [])


@pytest.mark.parametrize(
    "image", [np.zeros((64, 64)), np.full((64, 64), 7.0), np.zeros((3, 5)), np.eye(33) * 1e30]
)
def test_local_contrast_of_degenerate_images_is_finite(image):
    out = local_contrast(image)
    assert out.shape == image.shape and np.all(np.isfinite(out))


def test_local_contrast_equalises_a_brightness_ramp():
    modules = symbol_image("ramp")
    ramp = np.linspace(0.2, 5.0, modules.shape[1])[None, :]
    out = local_contrast(modules * ramp)
    left, right = out[:, : out.shape[1] // 3], out[:, -out.shape[1] // 3 :]
    assert 0.5 < np.std(left) / np.std(right) < 2.0  # the raw image's ratio is about 10


def test_other_peaks_are_the_curve_s_other_local_maxima_best_first():
    zs = np.array([100.0, 150.0, 200.0, 250.0, 300.0, 350.0, 400.0])
    scores = np.array([0.1, 0.5, 0.2, 1.0, 0.3, 0.7, np.nan])
    focus = FocusResult(250.0, zs, scores, 7, "fast", "wtn")
    assert other_peaks(focus) == [350.0, 150.0]
    assert other_peaks(focus, limit=1) == [350.0]
    # the peak within 3 % of the found distance is the found one
    assert other_peaks(dataclasses.replace(focus, distance_mm=345.0)) == [250.0, 150.0]


def test_options_are_checked():
    assert RetryOptions().enabled and set(DEFAULT_RUNGS) == set(RUNGS)
    assert not RetryOptions(budget_ms=0).enabled and not RetryOptions(rungs=()).enabled
    with pytest.raises(ValueError, match="unknown retry rung"):
        RetryOptions(rungs=("tau", "prayer"))
    with pytest.raises(ValueError, match="repeat"):
        RetryOptions(rungs=("tau", "tau"))
    for bad in (-1.0, math.nan):
        with pytest.raises(ValueError, match="budget"):
            RetryOptions(budget_ms=bad)


def test_flattening_removes_a_smooth_background_and_keeps_the_modules():
    from fzascan.pipeline.retry import flattened

    modules = np.kron(qr_modules("FLAT", 2, "M").astype(np.float32), np.ones((6, 6), np.float32))
    y, x = np.mgrid[: modules.shape[0], : modules.shape[1]].astype(np.float32)
    glare = 3.0 * np.exp(-((x - 60.0) ** 2 + (y - 80.0) ** 2) / (2 * 40.0**2))  # brighter than white
    plain, lit = flattened(modules, 3.0), flattened(modules + glare, 3.0)
    inner = (slice(12, -12), slice(12, -12))
    assert np.abs(lit - plain)[inner].max() < 0.05 * np.abs(plain).max()
    assert np.all(np.isfinite(flattened(np.zeros((30, 30), np.float32))))


def test_a_code_under_a_glare_spot_is_read_by_the_flatten_rung():
    from fzascan.bench import hard

    spec = next(hard.frames_screen_glare(0.10, 1, 4242))  # a 10 % spot the focus does not read past
    photons = hard.screen_photons(spec.scene, spec.photons_at_full_db)
    effects = tuple({**e, "photons": photons} if e["name"] == "shot_noise" else e for e in spec.scene.effects)
    frame, _ = render(dataclasses.replace(spec.scene, effects=effects))
    payload = spec.codes[0][0]
    without = RetryOptions(rungs=tuple(r for r in DEFAULT_RUNGS if r != "flatten"))
    assert payload not in [c.text for c in scan(frame, CAM, ScanOptions(retry=without)).codes]
    read = scan(frame, CAM)
    assert [c.text for c in read.codes] == [payload] and read.retry is not None
    assert read.retry.rung == "flatten"
