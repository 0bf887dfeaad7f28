"""Several codes at several depths: every code with its own distance (pipeline.multicode)."""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import get_args

import numpy as np
import pytest

from fzascan.bench.hard import frames_motion
from fzascan.pipeline.autofocus import FocusResult
from fzascan.pipeline.backprop import BackPropagator
from fzascan.pipeline.decode import Code
from fzascan.pipeline.multicode import (
    CodeDistanceSource,
    CodeFocus,
    CodeFocusSource,
    PlaneStack,
    RegionPlanes,
    code_focus,
    code_region,
    code_shadow,
    measure_code_depths,
    unexplained_share,
)
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.refine import code_object, refine_distance
from fzascan.pipeline.scan import ScanOptions, focus_prepared, prepare, scan
from fzascan.pipeline.sim import Scene, SceneObject, render
from fzascan.service.schema import Code as CodeRecord
from fzascan.service.schema import CodeFocus as CodeFocusRecord
from fzascan.service.schema import ScanRecord
from tests.conftest import NOISY, qr_frame

CAM = PRESETS["paper-sim"]
NEAR_MM, FAR_MM = 180.0, 300.0
#: within this of each code's own distance: no one distance a frame can be (180 vs 300 mm)
TOLERANCE = 0.03


@functools.lru_cache(maxsize=4)
def two_codes(near_mm: float = NEAR_MM, far_mm: float = FAR_MM, seed: int = 31) -> tuple[np.ndarray, Scene]:
    objects = (
        SceneObject("qr", near_mm, 120.0, (-70.0, 0.0), payload="NEAR-CODE", version=2),
        SceneObject("qr", far_mm, 120.0, (70.0, 5.0), payload="FAR-CODE", version=2, ecc="Q"),
    )
    scene = Scene(CAM, objects, NOISY, seed)
    frame, _ = render(scene)
    frame.setflags(write=False)
    return frame, scene


def test_the_premise_no_one_distance_is_within_tolerance_of_both_codes():
    # the nearest a single distance gets to both is their harmonic-style midpoint
    middle = 2 * NEAR_MM * FAR_MM / (NEAR_MM + FAR_MM)
    assert abs(middle - NEAR_MM) / NEAR_MM > TOLERANCE and abs(middle - FAR_MM) / FAR_MM > TOLERANCE


@functools.lru_cache(maxsize=1)
def _scanned() -> dict:
    frame, _ = two_codes()
    return scan(frame, CAM, ScanOptions(keep_images=False)).to_dict()


def test_each_code_has_its_own_distance():
    record = _scanned()
    codes = {c["text"]: c for c in record["codes"]}
    assert set(codes) == {"NEAR-CODE", "FAR-CODE"}
    for text, truth in (("NEAR-CODE", NEAR_MM), ("FAR-CODE", FAR_MM)):
        code = codes[text]
        assert abs(code["distance_mm"] - truth) / truth < TOLERANCE, (text, code["distance_mm"])
        assert code["distance_source"] in ("refined", "focus")
        assert code["focus"]["source"] == "region"
        assert abs(code["focus"]["distance_mm"] - truth) / truth < 0.1
    published = {k: v for k, v in record.items() if k != "sequence"}  # as uploads publish it
    ScanRecord.model_validate(published)  # the declared record takes the per-code fields


def test_the_frame_distance_is_the_nearest_codes():
    record = _scanned()
    nearest = min(record["codes"], key=lambda c: c["distance_mm"])
    assert nearest["text"] == "NEAR-CODE"
    assert record["distance_mm"] == nearest["distance_mm"]
    assert record["distance_source"] == nearest["distance_source"]
    assert record["quality"]["distance_refinement"] == nearest["distance_refinement"]


def test_two_codes_at_one_depth_each_get_it():
    frame, _ = two_codes(250.0, 250.0, seed=32)
    record = scan(frame, CAM, ScanOptions(keep_images=False)).to_dict()
    codes = {c["text"]: c["distance_mm"] for c in record["codes"]}
    assert set(codes) == {"NEAR-CODE", "FAR-CODE"}
    assert all(abs(z - 250.0) / 250.0 < TOLERANCE for z in codes.values()), codes


def test_the_per_code_fit_is_what_places_the_codes():
    # one distance a frame (the path off) cannot place both codes within the tolerance
    frame, _ = two_codes()
    one = scan(frame, CAM, ScanOptions(keep_images=False, per_code_depth=False)).to_dict()
    assert all(c["distance_mm"] is None and c["focus"] is None for c in one["codes"])
    errors = [abs(one["distance_mm"] - z) / z for z in (NEAR_MM, FAR_MM)]
    assert max(errors) > TOLERANCE


def test_without_the_shadow_fit_no_code_is_measured_on_its_own():
    """Per-code distances are shadow fits: a scan asked not to fit (``fzascan scan
    --no-distance-fit``) measures none, on one code or two, and pays nothing for the path."""
    frame, _ = two_codes()
    both = scan(frame, CAM, ScanOptions(keep_images=False, refine_distance=False))
    assert {c.text for c in both.codes} == {"NEAR-CODE", "FAR-CODE"}
    assert both.code_depths is None and "per_code" not in both.timings_ms
    one = scan(qr_frame(260.0, 4, "M", "ONE-CODE", seed=11), CAM, ScanOptions(refine_distance=False))
    assert one.code_depths is None and "per_code" not in one.timings_ms
    assert one.distance_mm == one.focus.distance_mm


def test_a_code_blurred_by_motion_keeps_the_frames_distance():
    """A code smeared over two modules focuses away from the frame's distance and its own fit
    runs to the bound of its span: its own distance (68 % off, before this guard) must not
    replace the frame's."""
    spec = next(frames_motion(2.0, 1, 1))
    frame, _ = render(spec.scene)
    ((payload, truth_mm),) = spec.codes
    result = scan(frame, spec.camera, ScanOptions(keep_images=False))
    assert [c.text for c in result.codes] == [payload]
    assert result.code_depths is None
    assert abs(result.distance_mm - truth_mm) / truth_mm < 0.1


def _strip(record: dict) -> dict:
    out = dict(record)
    out.pop("timings_ms")
    return out


@pytest.mark.parametrize(("z", "version"), [(170.0, 2), (260.0, 4), (335.0, 1)])
def test_a_single_code_frame_is_unchanged(z, version):
    frame = qr_frame(z, version, "M", "ONE-CODE", seed=11)
    with_path = scan(frame, CAM, ScanOptions(keep_images=False))
    without = scan(frame, CAM, ScanOptions(keep_images=False, per_code_depth=False))
    assert with_path.code_depths is None
    assert _strip(with_path.to_dict()) == _strip(without.to_dict())
    assert [c.text for c in with_path.codes] == ["ONE-CODE"]


def test_a_code_no_plane_decoded_is_found_in_the_residual():
    # as if the frame's decoders had read only the near code: the far one's shadow is what
    # the fit leaves, and the residual's own focus and reconstruction read it
    frame, _ = two_codes()
    options = ScanOptions(keep_images=False)
    prep = prepare(frame, CAM, options)
    focus = focus_prepared(prep, options, None)
    full = scan(frame, CAM, dataclasses.replace(options, per_code_depth=False, keep_images=True))
    assert full.reconstruction is not None
    near = [c for c in full.codes if c.text == "NEAR-CODE"]
    assert near
    fit = refine_distance(
        prep.data, prep.camera, reconstruction=full.reconstruction, code=near[0], start_mm=focus.distance_mm
    )
    measured = measure_code_depths(
        prep, options, frame_focus=focus, codes=near, frame_image=full.reconstruction, refinement=fit
    )
    assert measured is not None
    assert [c.text for c in measured.codes] == ["NEAR-CODE", "FAR-CODE"]
    far = measured.depths["FAR-CODE"]
    assert far.focus.source == "residual"
    assert abs(far.distance_mm - FAR_MM) / FAR_MM < TOLERANCE
    assert abs(measured.depths["NEAR-CODE"].distance_mm - NEAR_MM) / NEAR_MM < TOLERANCE


def test_no_codes_or_an_explained_single_code_leave_the_scan_alone():
    frame = qr_frame(250.0, 3, "M", "ALONE", seed=12)
    options = ScanOptions(keep_images=True)
    prep = prepare(frame, CAM, options)
    focus = focus_prepared(prep, options, None)
    result = scan(frame, CAM, dataclasses.replace(options, per_code_depth=False))
    assert result.reconstruction is not None
    assert (
        measure_code_depths(
            prep, options, frame_focus=focus, codes=[], frame_image=result.reconstruction, refinement=None
        )
        is None
    )
    fit = refine_distance(
        prep.data,
        prep.camera,
        reconstruction=result.reconstruction,
        code=result.codes[0],
        start_mm=focus.distance_mm,
    )
    assert (
        measure_code_depths(
            prep,
            options,
            frame_focus=focus,
            codes=result.codes,
            frame_image=result.reconstruction,
            refinement=fit,
        )
        is None
    )


def test_a_blank_frame_scans_without_codes_or_depths():
    flat = np.full((128, 160), 1000.0)
    for frame in (flat, np.zeros((128, 160))):
        result = scan(frame, CAM, ScanOptions(keep_images=False))
        assert result.codes == [] and result.code_depths is None
        assert np.isfinite(result.distance_mm)


def test_region_planes_are_the_frames_planes_cut_to_the_region():
    frame, _ = two_codes()
    propagator = BackPropagator(np.asarray(frame, np.float32), CAM)
    stack = PlaneStack(propagator)
    box = (100, 300, 40, 250)
    region = RegionPlanes(stack, box)
    assert region.shape == (200, 210)
    plane = np.rot90(propagator.refocus(200.0), 2)
    np.testing.assert_array_equal(region.refocus(200.0), plane[100:300, 40:250])
    assert list(stack.planes) == [200.0]  # the plane is kept for every other region


def test_code_region_clips_and_refuses_degenerate_corners():
    square = Code("X", "zbar", ((100.0, 100.0), (200.0, 100.0), (200.0, 200.0), (100.0, 200.0)))
    r0, r1, c0, c1 = code_region(square, (512, 512))  # type: ignore[misc]
    assert (r0, c0) == (85, 85) and (r1, c1) == (216, 216)
    edge = Code("X", "zbar", ((-50.0, 480.0), (60.0, 480.0), (60.0, 600.0), (-50.0, 600.0)))
    assert code_region(edge, (512, 512)) == (462, 512, 0, 78)
    assert code_region(Code("X", "zbar", ()), (512, 512)) is None
    nan = Code("X", "zbar", ((np.nan, 1.0), (2.0, 1.0), (2.0, 2.0), (1.0, 2.0)))
    assert code_region(nan, (512, 512)) is None
    tiny = Code("X", "zbar", ((10.0, 10.0), (15.0, 10.0), (15.0, 15.0), (10.0, 15.0)))
    assert code_region(tiny, (512, 512)) is None


def test_unexplained_share_is_bounded_and_zero_without_signal():
    assert unexplained_share(0.0, frame_norm2=0.0, pixels=100, sigma=1.0) == 0.0  # a flat frame
    assert (
        unexplained_share(50.0, frame_norm2=100.0, pixels=100, sigma=1.0) == 0.0
    )  # noise alone: nothing to explain
    assert unexplained_share(100.0, frame_norm2=300.0, pixels=100, sigma=1.0) == 0.0  # the residual is noise
    assert unexplained_share(200.0, frame_norm2=300.0, pixels=100, sigma=1.0) == pytest.approx(0.5)
    assert unexplained_share(500.0, frame_norm2=300.0, pixels=100, sigma=1.0) == 1.0
    assert unexplained_share(150.0, frame_norm2=300.0, pixels=100, sigma=float("nan")) == pytest.approx(0.5)


def test_a_codes_shadow_is_the_fits_model_of_it():
    # the shadow fitted to a one-code frame explains it as well as the shadow fit says
    frame = np.asarray(qr_frame(230.0, 3, "M", "SHADOW", seed=13), np.float64)
    result = scan(frame, CAM, ScanOptions(keep_images=True, per_code_depth=False))
    assert result.reconstruction is not None and result.codes
    fit = result.quality.distance_refinement
    made = code_object(result.reconstruction, result.codes[0])
    assert made is not None and fit is not None
    model = code_shadow(made[0], scale=fit.object_scale, camera=CAM, distance_mm=fit.distance_mm)
    b = frame - frame.mean()
    correlation = float(b.ravel() @ model.ravel()) / np.sqrt(
        float(b.ravel() @ b.ravel()) * float(model.ravel() @ model.ravel())
    )
    assert abs(model.mean()) < 1e-9 * np.abs(model).max()
    assert correlation == pytest.approx(fit.correlation, abs=2e-3)


def test_the_per_code_sources_are_the_declared_ones():
    declared_focus = get_args(CodeFocusRecord.model_fields["source"].annotation)
    assert set(get_args(CodeFocusSource)) == set(declared_focus)
    declared = get_args(CodeRecord.model_fields["distance_source"].annotation)
    literal = next(a for a in declared if get_args(a))
    assert set(get_args(CodeDistanceSource)) == set(get_args(literal))


def test_a_focus_without_a_score_is_published_as_null():
    focus = FocusResult(200.0, np.array([190.0, 210.0]), np.array([0.5, 0.4]), 2, "fast", "wtn")
    assert np.isnan(code_focus(focus, "region").score)  # the found plane is not on the curve
    assert CodeFocus(200.0, "frame", "wtn", math.nan, 0).to_dict()["score"] is None
