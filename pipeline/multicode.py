"""Several codes at several depths in one frame: each code focused, decoded and fitted on its own.

Every point of the scene casts the whole zone pattern over the whole sensor, so two codes at
different distances are not two regions of the frame: each is everywhere, and the frame's
focus search finds one plane for both, usually between them, which the shadow fit of one
code cannot leave (the other code's shadow is most of what it does not explain). The scan
then gives each code the distance of none. Here, after the frame's scan:

1. **Region focus.** Each decoded code's region (its corners widened by
   :data:`REGION_EXPAND`, in the reconstruction's display orientation) is scored on the
   back-propagated planes alone, with the frame's metric and search (pipeline.autofocus: a
   coarse grid in ``s = (1 + d/z)^2`` and bounded Brent), against noise alone seen through
   the same window when the frame's search corrects for noise. The planes are the frame's
   back propagations, computed once for every region (:class:`PlaneStack`).
2. **Own reconstruction.** Each code is reconstructed (ADMM) at its region's focus (reused
   between codes within :data:`SAME_PLANE` of each other or of the frame's focus) and decoded
   there; its module grid (pipeline.qrgrid) is located in that image, where it is sharpest.
3. **Shadow fit with the others accounted for.** The modelled shadow of every code (its
   grid at its focus, pipeline.refine's model, :func:`code_shadow`) is fitted to the frame
   jointly by least squares in amplitude; each code's distance is then fitted
   (:func:`pipeline.refine.refine_distance`) to the frame minus the other codes' fitted
   shadows. The others' shadows at their region focus are close enough: a second round,
   from the fitted distances, changed nothing measurable, so there is one.
4. **Codes no plane decoded.** Where the fitted shadows still leave more than
   :data:`UNEXPLAINED_SHARE` of the frame's signal unexplained, the residual (frame minus
   every fitted shadow) is focused, reconstructed and decoded like a frame; a code found
   there joins the fit (at most :data:`MAX_CODES` codes).

The per-code path runs only when more than one code decoded, or when the one decoded code's
region focuses elsewhere than the frame (by more than :data:`FOCUS_DISAGREEMENT`) or its
shadow fit leaves the frame largely unexplained; a frame of one code whose fit explains it
is left exactly as the frame's scan made it, without a plane more.

Each code then has its own distance (:class:`CodeDepth`); the frame's is the nearest code's.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.fft

from .admm import normalise_measurement, reconstruct
from .autofocus import FocusResult, NoiseTrend, autofocus
from .backprop import BackPropagator
from .decode import Code, confirm, decode, to_gray8
from .operators import irfft2, rfft2
from .optics import CameraModel, transfer_function
from .options import ScanOptions
from .prepared import PreparedFrame
from .record import Code as CodeRecord
from .record import CodeDistanceSource as CodeDistanceSource
from .record import CodeFocus as CodeFocusRecord
from .record import CodeFocusSource as CodeFocusSource
from .record import dump, refinement
from .refine import Refinement, code_object, distance_uncertainty_mm, refine_distance

FloatArray = npt.NDArray[np.floating[Any]]
# Where a code's focus comes from (see :class:`CodeFocus`), and its distance
# (:class:`CodeDepth`): CodeFocusSource and CodeDistanceSource, declared with the record
# (pipeline.record) and re-exported here.

#: A code's region: its corners widened about their centre by this factor (the quiet zone
#: and the blur of a plane slightly out of focus stay inside; a neighbouring code does not).
REGION_EXPAND = 1.3
#: Smallest region side (pixels) a focus is searched on.
MIN_REGION_PX = 24
#: Relative distance within which one reconstruction serves two codes (or the frame's).
SAME_PLANE = 0.01
#: Relative difference between a code's region focus and the frame's focus beyond which the
#: code is taken to lie elsewhere (a frame of one code agrees with itself to well within it).
FOCUS_DISAGREEMENT = 0.04
#: Share of the frame's signal (its variance above noise) the fitted shadows may leave
#: unexplained before the residual is searched for another code: above what one code's fit
#: leaves of a frame of one code, below what it leaves of a frame of two.
UNEXPLAINED_SHARE = 0.2
#: Most codes one frame is searched for.
MAX_CODES = 4


@dataclasses.dataclass(frozen=True)
class CodeFocus:
    """Where a code's own focus search put it: ``source`` "region" (the sharpness of the
    code's region over the frame's back propagations), "residual" (the focus search on the
    frame with the other codes' shadows removed, where the code was found) or "frame" (the
    frame's own search, for a region too small to score); ``score`` the focus metric at that
    plane normalised over the region's coarse grid (1: as sharp as its sharpest plane)."""

    distance_mm: float
    source: CodeFocusSource
    metric: str
    score: float
    planes_evaluated: int

    def record(self) -> CodeFocusRecord:
        """A code's ``focus`` in the record (pipeline.record.CodeFocus)."""
        return CodeFocusRecord(
            distance_mm=self.distance_mm,
            source=self.source,
            metric=self.metric,
            score=round(self.score, 4) if math.isfinite(self.score) else None,
            planes_evaluated=self.planes_evaluated,
        )

    def to_dict(self) -> dict[str, Any]:
        return dump(self.record())


@dataclasses.dataclass(frozen=True)
class CodeDepth:
    """One code's distance: its shadow fit's (``distance_source`` "refined") or, where the fit
    failed or ran to its bound, its own focus's ("focus")."""

    text: str
    distance_mm: float
    distance_source: CodeDistanceSource
    focus: CodeFocus
    refinement: Refinement | None
    #: the standard uncertainty of ``distance_mm`` (pipeline.refine.distance_uncertainty_mm);
    #: the frame's result carries the nearest code's
    distance_uncertainty_mm: float | None = None

    def record(self, code: Code) -> CodeRecord:
        """``code``'s entry in the scan's record (pipeline.record.Code) with this, its own
        distance; a code not measured on its own has those fields null
        (:meth:`pipeline.decode.Code.record`), so every surface sends the same keys."""
        return code.record(
            distance_mm=self.distance_mm,
            distance_source=self.distance_source,
            focus=self.focus.record(),
            distance_refinement=refinement(self.refinement),
        )


@dataclasses.dataclass(frozen=True)
class CodeDepths:
    """What the per-code path found: the frame's codes (those the frame's scan decoded, then
    any found in the residual), each code's depth by text, and the nearest code's."""

    codes: list[Code]
    depths: dict[str, CodeDepth]

    @property
    def nearest(self) -> CodeDepth:
        return min(self.depths.values(), key=lambda d: d.distance_mm)


class PlaneStack:
    """The frame's back propagations in display orientation (rotated by 180 degrees, as the
    scan's images), each distance computed once for every region that asks."""

    def __init__(self, propagator: BackPropagator) -> None:
        self.propagator = propagator
        self.planes: dict[float, FloatArray] = {}

    def plane(self, distance_mm: float) -> FloatArray:
        key = float(distance_mm)
        if key not in self.planes:
            self.planes[key] = np.rot90(self.propagator.refocus(key), 2)
        return self.planes[key]


class RegionPlanes(BackPropagator):
    """A region of a :class:`PlaneStack`'s planes, for the focus search: what
    pipeline.autofocus asks of a back propagation (``camera``, ``shape``, ``refocus``)."""

    def __init__(self, stack: PlaneStack, box: tuple[int, int, int, int]) -> None:
        # no transform of its own: the stack's frame was transformed once
        self.stack = stack
        self.box = box
        self.camera = stack.propagator.camera
        self.dtype = stack.propagator.dtype
        self.spectrum = stack.propagator.spectrum
        r0, r1, c0, c1 = box
        self.shape = (r1 - r0, c1 - c0)

    def refocus(self, distance_mm: float) -> FloatArray:
        r0, r1, c0, c1 = self.box
        return np.ascontiguousarray(self.stack.plane(distance_mm)[r0:r1, c0:c1])


def code_region(
    code: Code, shape: tuple[int, int], expand: float = REGION_EXPAND
) -> tuple[int, int, int, int] | None:
    """``(row0, row1, col0, col1)`` of the code's corners widened by ``expand`` about their
    centre, clipped to ``shape``; ``None`` without four finite corners or when a side is
    under :data:`MIN_REGION_PX`."""
    corners = np.asarray(code.corners, dtype=np.float64)
    if corners.ndim != 2 or corners.shape[0] < 3 or not np.all(np.isfinite(corners)):
        return None
    centre = corners.mean(axis=0)
    quad = centre + (corners - centre) * expand
    (x_lo, y_lo), (x_hi, y_hi) = quad.min(axis=0), quad.max(axis=0)
    c0, r0 = max(math.floor(x_lo), 0), max(math.floor(y_lo), 0)
    c1, r1 = min(math.ceil(x_hi) + 1, shape[1]), min(math.ceil(y_hi) + 1, shape[0])
    if r1 - r0 < MIN_REGION_PX or c1 - c0 < MIN_REGION_PX:
        return None
    return r0, r1, c0, c1


def region_focus(
    prep: PreparedFrame,
    options: ScanOptions,
    *,
    stack: PlaneStack,
    noise_stack: PlaneStack | None,
    code: Code,
    frame_focus: FocusResult,
) -> CodeFocus:
    """The focus of ``code``'s region: the frame's search on the region of its planes (against
    noise alone through the same window when the frame's search corrects for noise); the
    frame's focus for a region too small to score."""
    box = code_region(code, stack.propagator.shape)
    if box is None:
        return CodeFocus(frame_focus.distance_mm, "frame", frame_focus.metric, math.nan, 0)
    region = RegionPlanes(stack, box)
    reference = None
    if prep.corrected is not None and noise_stack is not None:
        reference = NoiseTrend(
            RegionPlanes(noise_stack, box), metric=options.metric, z_range_mm=options.z_range_mm
        )
    focus = autofocus(
        region,
        strategy=options.focus,
        metric=options.metric,
        z_range_mm=options.z_range_mm,
        step_mm=options.sweep_step_mm,
        reference=reference,
    )
    return code_focus(focus, "region")


def code_focus(focus: FocusResult, source: CodeFocusSource) -> CodeFocus:
    """A focus search's outcome as a code's focus record, its score read off the curve."""
    at = np.flatnonzero(focus.distances_mm == focus.distance_mm)
    score = float(focus.scores[at[0]]) if at.size else math.nan
    return CodeFocus(focus.distance_mm, source, focus.metric, score, focus.planes_evaluated)


def code_shadow(
    objects: Sequence[FloatArray], *, scale: float, camera: CameraModel, distance_mm: float
) -> FloatArray:
    """The shadow on the sensor of a code drawn as pipeline.refine draws it (``objects[0]``
    plus ``scale`` times its scale derivative ``objects[1]``, display orientation), about its
    mean: the same padded linear convolution as the shadow fit's model."""
    obj = np.asarray(objects[0], dtype=np.float32)
    if len(objects) > 1 and scale:
        obj = obj + np.float32(scale) * np.asarray(objects[1], dtype=np.float32)
    rows, cols = obj.shape
    padded = (scipy.fft.next_fast_len(2 * rows, real=True), scipy.fft.next_fast_len(2 * cols, real=True))
    r0, c0 = rows // 2, cols // 2
    canvas = np.zeros(padded, dtype=np.float32)
    canvas[r0 : r0 + rows, c0 : c0 + cols] = np.rot90(obj, 2)  # back to the sensor's orientation
    g = transfer_function(camera.with_shape(padded), distance_mm, padded, dtype=np.float32, include_dc=False)
    model = np.asarray(irfft2(rfft2(canvas) * g, padded)[r0 : r0 + rows, c0 : c0 + cols], dtype=np.float64)
    return model - model.mean()


@dataclasses.dataclass
class _Candidate:
    """A code being measured: the code, the image it is fitted from, its focus, its fit."""

    code: Code
    image: FloatArray  # display orientation
    focus: CodeFocus
    refinement: Refinement | None = None
    objects: list[FloatArray] | None = None

    @property
    def distance_mm(self) -> float:
        if self.refinement is not None and self.refinement.accepted:
            return self.refinement.distance_mm
        return self.focus.distance_mm

    def depth(self, snr_db: float) -> CodeDepth:
        """The code's depth; ``snr_db`` the frame's, for the focus's bound where the fit failed."""
        refined = self.refinement is not None and self.refinement.accepted
        z = self.distance_mm
        return CodeDepth(
            self.code.text,
            z,
            "refined" if refined else "focus",
            self.focus,
            self.refinement,
            distance_uncertainty_mm(z, refinement=self.refinement, snr_db=snr_db),
        )


def unexplained_share(residual_norm2: float, *, frame_norm2: float, pixels: int, sigma: float) -> float:
    """``(||r||^2 - N sigma^2) / (||b||^2 - N sigma^2)``: the share of the frame's signal (its
    energy about its mean above white noise of ``sigma`` over ``N`` pixels) that a model
    leaves in the residual ``r``; 0 for a frame without signal above noise."""
    noise = pixels * (sigma * sigma if math.isfinite(sigma) else 0.0)
    signal = frame_norm2 - noise
    if not signal > 0:
        return 0.0
    return min(max((residual_norm2 - noise) / signal, 0.0), 1.0)


def _norm2(a: FloatArray) -> float:
    return float(np.sum(np.square(a, dtype=np.float64)))


class _Measurement:
    """The per-code measurement of one prepared frame (see the module docstring)."""

    def __init__(self, prep: PreparedFrame, options: ScanOptions, frame_focus: FocusResult) -> None:
        self.prep = prep
        self.options = options
        self.frame_focus = frame_focus
        self.stack = PlaneStack(prep.propagator)
        reference = prep.reference
        self.noise_stack = None if reference is None or prep.corrected is None else PlaneStack(reference)
        self.b: FloatArray = np.asarray(prep.data, dtype=np.float64) - float(
            np.mean(prep.data, dtype=np.float64)
        )
        self.images: list[tuple[float, FloatArray]] = []  # reconstructions by distance

    def image_at(self, distance_mm: float) -> FloatArray:
        """The frame reconstructed at ``distance_mm`` (display orientation), reused within
        :data:`SAME_PLANE`."""
        for z, image in self.images:
            if abs(z - distance_mm) <= SAME_PLANE * distance_mm:
                return image
        prep = self.prep
        solved = reconstruct(
            prep.data,
            prep.camera,
            distance_mm,
            params=prep.admm_params(self.options),
            spectrum=prep.normalised,
        )
        image = np.rot90(solved.x, 2)
        self.images.append((distance_mm, image))
        return image

    def own_code(self, code: Code, focus: CodeFocus, frame_image: FloatArray) -> tuple[Code, FloatArray]:
        """The code as decoded in its own reconstruction, and that image; the frame's
        decoding and image when its own plane does not read it (or is the frame's)."""
        image = self.image_at(focus.distance_mm)
        if image is frame_image:
            return code, frame_image
        for found in decode(to_gray8(image), self.options.decoders):
            if found.text == code.text:
                return found, image
        return code, frame_image

    def objects(self, c: _Candidate) -> list[FloatArray] | None:
        if c.objects is None:
            made = code_object(c.image, c.code)
            c.objects = None if made is None else made[0]
        return c.objects

    def shadows(self, candidates: Sequence[_Candidate]) -> list[FloatArray | None]:
        cam = self.prep.camera
        out: list[FloatArray | None] = []
        for c in candidates:
            objects = self.objects(c)
            scale = 0.0 if c.refinement is None else c.refinement.object_scale
            out.append(
                None
                if objects is None
                else code_shadow(objects, scale=scale, camera=cam, distance_mm=c.distance_mm)
            )
        return out

    def others_removed(self, candidates: Sequence[_Candidate]) -> tuple[list[FloatArray], FloatArray]:
        """For each candidate, the frame minus the other candidates' jointly fitted shadows;
        and the frame minus all of them."""
        shadows = self.shadows(candidates)
        known = [k for k, s in enumerate(shadows) if s is not None]
        fitted = [np.zeros_like(self.b) for _ in candidates]
        if known:
            basis = np.stack([np.asarray(shadows[k]).ravel() for k in known], axis=1)
            coef, *_ = np.linalg.lstsq(basis, self.b.ravel(), rcond=None)
            for k, a in zip(known, coef, strict=True):
                fitted[k] = float(a) * np.asarray(shadows[k])
        total = np.sum(fitted, axis=0) if fitted else np.zeros_like(self.b)
        return [self.b - (total - f) for f in fitted], self.b - total

    def fit(self, candidates: list[_Candidate]) -> float:
        """Each candidate's shadow fit against the frame without the other candidates'
        shadows (modelled at their current distances); the energy every fitted shadow leaves
        in the frame. That is what each fit leaves of its frame without the others,
        ``||b_k||^2 (1 - correlation^2)`` (the mean of the candidates'), where every fit
        succeeded; the residual's own energy otherwise."""
        prep = self.prep
        without, _ = self.others_removed(candidates)
        left = []
        for c, frame in zip(candidates, without, strict=True):
            fit = None
            if self.options.refine_distance:
                # within the span of the code's own focus, not beyond it: a code that focuses
                # apart from the frame (blurred by motion, say) has a fit that runs to its
                # bound, and the frame's answer is then kept
                fit = refine_distance(
                    frame.astype(np.float32),
                    prep.camera,
                    reconstruction=c.image,
                    code=c.code,
                    start_mm=c.distance_mm,
                    extensions=0,
                    noise_sigma=prep.noise.sigma,
                )
            if fit is not None:
                c.refinement = fit
                left.append(_norm2(frame) * (1.0 - fit.correlation**2))
        if len(left) == len(candidates):
            return float(np.mean(left))
        return _norm2(self.residual(candidates))

    def residual(self, candidates: Sequence[_Candidate]) -> FloatArray:
        """The frame minus every candidate's jointly fitted shadow."""
        return self.others_removed(candidates)[1]

    def search_residual(self, residual: FloatArray, known: set[str]) -> _Candidate | None:
        """A code the frame holds beyond ``known``: the residual focused, reconstructed and
        decoded as a frame."""
        prep, options = self.prep, self.options
        work = residual.astype(np.float32)
        propagator = BackPropagator(work, prep.camera)
        focus = autofocus(
            propagator,
            strategy=options.focus,
            metric=options.metric,
            z_range_mm=options.z_range_mm,
            step_mm=options.sweep_step_mm,
        )
        z = focus.distance_mm
        spectrum = normalise_measurement(work)
        solved = reconstruct(work, prep.camera, z, params=prep.admm_params(options), spectrum=spectrum)
        image = np.rot90(solved.x, 2)
        gray = to_gray8(image)
        for code in decode(gray, options.decoders):
            if code.text not in known:
                if options.confirm:
                    code = confirm(gray, [code], options.decoders)[0]
                return _Candidate(code, image, code_focus(focus, "residual"))
        return None


def measure_code_depths(
    prep: PreparedFrame,
    options: ScanOptions,
    *,
    frame_focus: FocusResult,
    codes: Sequence[Code],
    frame_image: FloatArray,
    refinement: Refinement | None,
) -> CodeDepths | None:
    """Each code's own distance (see the module docstring), or ``None`` when the frame's
    scan already holds the answer: no code, or one code whose region focuses with the frame
    and whose shadow fit explains the frame.

    ``frame_image`` is the frame's reconstruction at ``frame_focus`` (display orientation),
    from which ``codes`` were decoded; ``refinement`` the frame's shadow fit of ``codes[0]``.
    """
    if not codes:
        return None
    data = np.asarray(prep.data, dtype=np.float64)
    b_norm2 = _norm2(data - data.mean())
    sigma = prep.noise.sigma
    if len(codes) == 1 and refinement is not None and refinement.accepted:
        # the fit's squared correlation is the share of the frame's energy its model explains
        left = b_norm2 * (1.0 - refinement.correlation**2)
        if unexplained_share(left, frame_norm2=b_norm2, pixels=data.size, sigma=sigma) <= UNEXPLAINED_SHARE:
            return None
    m = _Measurement(prep, options, frame_focus)
    m.images.append((frame_focus.distance_mm, frame_image))
    candidates = []
    for code in codes[:MAX_CODES]:
        focus = region_focus(
            prep, options, stack=m.stack, noise_stack=m.noise_stack, code=code, frame_focus=frame_focus
        )
        own, image = m.own_code(code, focus, frame_image)
        candidates.append(_Candidate(own, image, focus))
    first = candidates[0].focus.distance_mm
    disagrees = abs(first - frame_focus.distance_mm) > FOCUS_DISAGREEMENT * frame_focus.distance_mm
    left = m.fit(candidates)
    while (
        len(candidates) < MAX_CODES
        and unexplained_share(left, frame_norm2=b_norm2, pixels=data.size, sigma=sigma) > UNEXPLAINED_SHARE
    ):
        found = m.search_residual(m.residual(candidates), {c.code.text for c in candidates})
        if found is None:
            break
        candidates.append(found)
        left = m.fit(candidates)
    if len(candidates) == 1 and not disagrees:
        return None  # one code, where the frame focused it: the frame's scan stands
    if len(candidates) == 1:
        # one code focused elsewhere: its own distance replaces the frame's only when its own
        # fit is accepted and explains the frame better (a code blurred by motion focuses
        # elsewhere, and its own fit runs to the bound of its span)
        own_fit = candidates[0].refinement
        frame_fit = refinement if refinement is not None and refinement.accepted else None
        if own_fit is None or not own_fit.accepted:
            return None
        if frame_fit is not None and own_fit.correlation <= frame_fit.correlation:
            return None
    known = {c.text for c in codes}
    out_codes = [*codes, *(c.code for c in candidates if c.code.text not in known)]
    return CodeDepths(out_codes, {c.code.text: c.depth(prep.noise.snr_db) for c in candidates})
