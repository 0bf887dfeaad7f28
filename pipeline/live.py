"""Live scanning: each frame of a stream reuses what the previous frames found.

A camera delivers 30-60 frames a second, mostly of the same scene: no code, or the same code
at the same distance. :func:`scan` pays the whole cold pipeline for every frame (a focus
search of a dozen planes or more, ADMM's iterations, every decoder, the shadow fit). Here each frame
takes the cheapest path that can give the full scan's answer, and falls back within the
same frame to the next one when it does not:

``blank``
    The frame's fringe band holds nothing above its own noise (the noise estimate every
    scan makes anyway, :mod:`pipeline.noise`, on the accumulated frame): there is no
    shadow to focus, so no code can decode. ``snr_db`` below :attr:`LiveOptions.blank_snr_db`
    ends the scan after the transform. A frame with any code that decodes has a fringe
    signal well above the noise floor, and the default threshold lies far below the SNR of
    the faintest frames that decode.
``tracked``
    A code decoded in an earlier frame and the scene has not moved since (the accumulator's
    motion test, :mod:`pipeline.accumulate`, and a three-plane focus check for motion in
    depth, :func:`still_in_focus`): ADMM at the track's distance, continued from the
    previous frame's solve (its iterate and its multipliers: the same problem up to the
    frame's noise), with :attr:`LiveOptions.tracked_iterations` iterations, and the
    fastest decoder (:func:`tracked_decoders`); a track with no solve to continue (its code
    was read on the back propagation) is solved cold for :attr:`LiveOptions.early_iterations`.
    Accepted only if it reads the tracked text; else the frame is measured afresh.
``bp``
    Focus search (near the track's distance when there is one), then the fastest decoder on
    the back propagation alone, before any ADMM: enough at moderate noise, and then the
    frame is done at the cost of the search.
``early``
    ADMM at the found focus stopped after :attr:`LiveOptions.early_iterations` iterations,
    whose image the fastest decoder already reads in most frames a code is sharp in. A
    frame it does not read resumes the same solve where it stopped (nothing is computed
    twice: the attempt costs one decode), and goes on as ``full``.
``full``
    ADMM at the found focus with every decoder, as :func:`scan`.

The shadow fit that refines the distance (:mod:`pipeline.refine`), the per-code measurement
of a frame of several codes at several depths (:mod:`pipeline.multicode`, as the full scan
makes it) and the decoders' cross-check (:func:`pipeline.decode.confirm`, which never changes
a text, only says who else read it) are not on this path: a frame's result carries the focus
search's distance or, when tracked, the best distance the track knows (``distance_source``
says which), and :func:`refine_job` gives that work, to be run off the critical path; its
outcome updates the track (:func:`refined_track`), so the same code's later results carry the
refined distance, each code of several its own (``code_depths``; the frame's is the nearest
code's), and ``confirmed_by``. A track of several codes is re-read at the frame's focus, where
the measurement read them all, and only while the frame still shows every one of them and no
other: a code that joins or leaves is measured afresh, never given another code's distance.
Nothing here holds a thread or a lock: the caller (the service's worker) decides where each
piece runs and serialises track updates.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from . import metrics as M
from .admm import ADMMResult, ADMMState, continued, reconstruct
from .autofocus import FocusResult, FocusStrategy, PlaneScorer
from .decode import Code, confirm, decode, to_gray8, zxing_available
from .memory import retain_freed_memory
from .multicode import CodeDepth, CodeDepths, measure_code_depths
from .optics import CameraModel
from .refine import Refinement, distance_uncertainty_mm, focus_uncertainty_mm, refine_distance
from .retry import other_peaks
from .scan import (
    COMPARABLE_PEAK,
    WARM_START_TOLERANCE,
    DistanceSource,
    FloatArray,
    PreparedFrame,
    Quality,
    ScanOptions,
    ScanPath,
    ScanResult,
    focus_prepared,
    prepare,
    single_threaded_blas,
    solver_quality,
)


@dataclasses.dataclass(frozen=True)
class LiveOptions:
    """``blank_snr_db``: fringe SNR below which a frame counts as blank (no shadow to
    focus); ``tracked_iterations``: ADMM iterations of a tracked frame (continuing the
    previous frame's solve);
    ``backprop_first``: try the fastest decoder on the back propagation before ADMM;
    ``early_iterations``: ADMM iterations after which a cold frame's image is first tried
    with the fastest decoder (0: off);
    ``depth_check``: relative step of the tracked path's three-plane focus check (0: off)."""

    blank_snr_db: float = -12.0
    tracked_iterations: int = 2
    backprop_first: bool = True
    early_iterations: int = 4
    depth_check: float = 0.02

    def __post_init__(self) -> None:
        if self.tracked_iterations < 1:
            raise ValueError(f"tracked_iterations must be >= 1, got {self.tracked_iterations}")
        if self.early_iterations < 0:
            raise ValueError(f"early_iterations must be >= 0, got {self.early_iterations}")
        if not 0.0 <= self.depth_check < 0.5:
            raise ValueError(f"depth_check must lie in [0, 0.5), got {self.depth_check}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Track:
    """What the stream's earlier frames found: the decoded texts, the distance to scan at
    (``distance_source`` "refined" once a shadow fit landed, else "focus"), the frame that
    distance was measured on, and the solve to continue from: the reconstruction (sensor
    orientation) and the solver's state (``admm_state``)."""

    texts: frozenset[str]
    distance_mm: float
    distance_source: Literal["refined", "focus"]
    distance_sequence: int | None
    focus_distance_mm: float
    recon: FloatArray | None = dataclasses.field(default=None, repr=False, compare=False)
    #: the solver state of the solve that gave ``recon`` (pipeline.admm.ADMMResult.state)
    admm_state: ADMMState | None = dataclasses.field(default=None, repr=False, compare=False)
    #: text -> the other decoders that read it (the cross-check, run off the critical path)
    confirmed_by: Mapping[str, tuple[str, ...]] = dataclasses.field(default_factory=dict, compare=False)
    #: text -> the code's own distance, where the measurement was made per code
    #: (pipeline.multicode, in the refinement job); ``distance_mm`` is then the nearest code's
    code_depths: Mapping[str, CodeDepth] = dataclasses.field(default_factory=dict, compare=False)
    #: the standard uncertainty of ``distance_mm`` (pipeline.refine.distance_uncertainty_mm:
    #: the fit's once one landed, the focus search's bound before), which tracked results carry
    distance_uncertainty_mm: float | None = None

    @property
    def scan_mm(self) -> float:
        """The distance a tracked frame is reconstructed at: the track's distance for one code;
        for several codes at their own distances the frame's focus, the plane at which the
        measured frame read all of them (no code's own plane shows the others sharp)."""
        return self.focus_distance_mm if len(self.code_depths) > 1 else self.distance_mm

    @property
    def known_texts(self) -> frozenset[str]:
        """The texts the measurement decoded and those its per-code job found besides."""
        return self.texts | frozenset(self.code_depths)

    def reads(self, texts: set[str]) -> bool:
        """Whether a tracked frame that read ``texts`` shows the tracked scene: every code the
        measurement decoded, and no code the track does not know (a code that joins them is
        measured afresh: it would otherwise take another code's distance)."""
        return self.texts <= texts <= self.known_texts

    def warm_start(self, shape: tuple[int, ...]) -> tuple[FloatArray, ADMMState] | None:
        """The solve to continue (iterate and multipliers) on a frame of ``shape``; ``None``
        without both (two iterations from the iterate alone read fewer frames than two that
        also continue the multipliers) or for another shape."""
        if self.recon is None or self.admm_state is None or self.recon.shape != tuple(shape):
            return None
        return self.recon, self.admm_state

    def with_solve(self, solved: ADMMResult) -> Track:
        """The track continuing from ``solved`` (a frame re-read at its distance)."""
        return dataclasses.replace(self, recon=solved.x, admm_state=solved.state)

    def with_code_depths(self, depths: Mapping[str, CodeDepth], **changes: Any) -> Track:
        """The track with every code's own distance; its own distance is the nearest code's."""
        nearest = min(depths.values(), key=lambda d: d.distance_mm)
        return dataclasses.replace(
            self,
            distance_mm=nearest.distance_mm,
            distance_source=nearest.distance_source,
            code_depths=dict(depths),
            distance_uncertainty_mm=nearest.distance_uncertainty_mm,
            **changes,
        )

    def with_refinement(self, refinement: Refinement, sequence: int | None) -> Track:
        """The track after a shadow fit of one of its frames (ignored unless accepted)."""
        if not refinement.accepted:
            return self
        return dataclasses.replace(
            self,
            distance_mm=refinement.distance_mm,
            distance_source="refined",
            distance_sequence=sequence,
            distance_uncertainty_mm=distance_uncertainty_mm(
                refinement.distance_mm, refinement=refinement, snr_db=math.nan
            ),
        )


@dataclasses.dataclass
class LiveScan:
    """One live frame's result and, when it decoded something new to the track, the state the
    caller should adopt (``track``; ``None`` means: drop the track) and the refinement work
    to run later (``refine``; returns the refinement of this frame's first code)."""

    result: ScanResult
    track: Track | None
    refine: Callable[[], Refined] | None = None


@dataclasses.dataclass(frozen=True, kw_only=True)
class Refined:
    """What a refinement job gives: the shadow fit (``None`` when the grid could not be
    located or the fit is off), the reconstruction it fitted against, in sensor orientation
    (a frame decoded on its back propagation has none until the job makes it), the
    frame's codes with the decoders' cross-check (``confirmed_by``), when the options ask
    for it, and each code's own distance where the frame was measured per code."""

    refinement: Refinement | None
    recon: FloatArray
    confirmed: tuple[Code, ...] = ()
    #: each code's own distance, where the frame was measured per code
    #: (:func:`pipeline.multicode.measure_code_depths`; ``refinement`` is then the nearest code's)
    depths: CodeDepths | None = None
    #: the solver state of the solve that gave ``recon``, where the job ran it
    admm_state: ADMMState | None = None


def _no_search(options: ScanOptions, z: float, strategy: FocusStrategy) -> FocusResult:
    """The focus record of a frame no search ran on (blank, or scanned at the track's plane)."""
    return FocusResult(
        distance_mm=z,
        distances_mm=np.array([z]),
        scores=np.array([0.0]),
        planes_evaluated=0,
        strategy=strategy,
        metric=options.metric,
    )


def _result(
    prep: PreparedFrame,
    options: ScanOptions,
    *,
    sequence: int | None,
    focus: FocusResult,
    path: ScanPath,
    distance_source: DistanceSource,
    codes: list[Code],
    quality: Quality,
    recon: FloatArray | None = None,
    bp: FloatArray | None = None,
    distance_uncertainty_mm: float | None = None,
) -> ScanResult:
    """The frame's result at ``focus.distance_mm``, the distance its path scanned at, and
    that distance's uncertainty."""
    return ScanResult(
        sequence=sequence,
        distance_mm=focus.distance_mm,
        codes=codes,
        focus=focus,
        quality=quality,
        timings_ms=prep.timer.total(),
        binning=prep.binning,
        window=prep.window,
        backprop=bp if options.keep_images else None,
        reconstruction=None if recon is None or not options.keep_images else np.ascontiguousarray(recon),
        distance_source=distance_source,
        path=path,
        distance_uncertainty_mm=distance_uncertainty_mm,
    )


def focus_uncertainty(prep: PreparedFrame, focus: FocusResult) -> float | None:
    """The uncertainty of a frame's distance where it is its focus search's: the search's
    conservative bound (pipeline.refine.focus_uncertainty_mm), widened to the curve's other
    peaks of about the found one's height, as :func:`pipeline.scan.scan` gives it."""
    peaks = other_peaks(focus, min_share=COMPARABLE_PEAK)
    return focus_uncertainty_mm(focus.distance_mm, snr_db=prep.noise.snr_db, peaks_mm=peaks)


def tracked_decoders(options: ScanOptions) -> tuple[str, ...]:
    """The decoders a tracked frame tries, in order: zxing-cpp first where it is installed
    (it reads a reconstruction in a tenth of zbar's time), then the configured first one."""
    primary = options.decoders[:1]
    if zxing_available() and "zxing" not in primary:
        return ("zxing", *primary)
    return primary


def still_in_focus(prep: PreparedFrame, metric: str, *, focus_mm: float, step: float) -> bool:
    """Whether the plane the track was focused at is still the sharpest of it and its two
    neighbours a relative ``step`` nearer and farther.

    The motion test on the frame difference sees a code move sideways, but hardly in depth:
    a depth change rescales the zone pattern by ``d/z`` of it (a 10 % move at 250 mm: 0.1 %),
    which only the frame's outer fringes show. Three back propagations do see it: the check
    compares the focus metric at the tracked focus with the planes beside it, the same
    normalised composite as the search. The tracked distance is then within about half a
    step of the code's, or the frame is focused afresh."""
    planes = [focus_mm / (1.0 + step), focus_mm, focus_mm * (1.0 + step)]
    scorer = PlaneScorer(prep.propagator, metric)
    curve = M.combine(metric, scorer.curve(planes))
    return bool(curve[1] >= curve[0] and curve[1] >= curve[2])


def refine_job(
    prep: PreparedFrame,
    options: ScanOptions,
    *,
    focus: FocusResult,
    codes: list[Code],
    recon: FloatArray | None,
    partial: ADMMResult | None = None,
) -> Callable[[], Refined] | None:
    """The work a new measurement leaves for later, as a callable to run off the critical
    path: the shadow fit of its first code (``options.refine_distance``), each code's own
    distance where the frame holds several codes or its one code focuses apart from the
    frame (``options.per_code_depth``, as :func:`pipeline.scan.scan` measures them:
    :func:`pipeline.multicode.measure_code_depths`; several codes are fitted there, each
    with the others' shadows removed, not to the frame alone), and the decoders'
    cross-check of its codes (``options.confirm``), which only adds confidence to a text
    already read. A frame decoded on its back propagation has no reconstruction yet: the job
    makes it (the fit locates the symbol's module grid in the ADMM image, not in the
    twin-image BP), and a frame decoded on an early stop of ADMM (``partial``) has the job
    resume that solve to the full iteration count. ``None`` when the options ask for none
    of it."""
    if not codes or not (options.refine_distance or options.confirm):
        return None
    data, cam = prep.data, prep.camera
    z = focus.distance_mm
    per_code = options.per_code_depth and options.refine_distance

    def run() -> Refined:
        image, state = recon, None
        if image is None or partial is not None:
            admm = prep.admm_params(options)
            x0, s0 = (None, None) if partial is None else (partial.x, partial.state)
            if partial is not None:
                admm = dataclasses.replace(admm, iterations=max(0, admm.iterations - partial.iterations))
            solved = reconstruct(
                data,
                cam,
                z,
                params=admm,
                x0=x0,
                state=s0,
                spectrum=prep.normalised,
                resume=partial is not None,
            )
            image, state = np.rot90(solved.x, 2), solved.state
        gray = to_gray8(image)
        fit = None
        if options.refine_distance and not (per_code and len(codes) > 1):
            fit = refine_distance(
                data,
                cam,
                reconstruction=image,
                code=codes[0],
                start_mm=z,
                gray=gray,
                noise_sigma=prep.noise.sigma,
            )
        checked = tuple(confirm(gray, codes, options.decoders)) if options.confirm else ()
        depths = (
            measure_code_depths(
                prep, options, frame_focus=focus, codes=codes, frame_image=image, refinement=fit
            )
            if per_code
            else None
        )
        if depths is not None:
            fit = depths.nearest.refinement
            known = {c.text for c in codes}
            # codes found in the residual come confirmed (pipeline.multicode)
            if options.confirm:
                checked = (*checked, *(c for c in depths.codes if c.text not in known))
        return Refined(
            refinement=fit, recon=np.rot90(image, 2), confirmed=checked, depths=depths, admm_state=state
        )

    return run


def _own_distances(result: ScanResult, codes: list[Code], depths: Mapping[str, CodeDepth]) -> bool:
    """Give the result's codes that have one their own distance from ``depths``, the frame the
    nearest's (and its uncertainty); whether any had one."""
    own = {c.text: depths[c.text] for c in codes if c.text in depths}
    if own:
        nearest = min(own.values(), key=lambda d: d.distance_mm)
        result.code_depths = own
        result.distance_mm = nearest.distance_mm
        result.distance_uncertainty_mm = nearest.distance_uncertainty_mm
    return bool(own)


def _decode_tracked(gray: npt.NDArray[np.uint8], options: ScanOptions, track: Track) -> list[Code]:
    """The tracked frame's codes: the fastest decoder first (:func:`tracked_decoders`); for a
    track of several codes the next ones only while a tracked text is still missing (one
    decoder may read one code of two and stop)."""
    decoders = tracked_decoders(options)
    if len(track.texts) < 2:
        return decode(gray, decoders, fallbacks=())
    found: dict[str, Code] = {}
    for name in decoders:
        for code in decode(gray, (name,), fallbacks=()):
            found.setdefault(code.text, code)
        if track.texts <= found.keys():
            break
    return list(found.values())


def scan_live(
    frame: npt.ArrayLike,
    camera: CameraModel,
    options: ScanOptions,
    *,
    live: LiveOptions,
    track: Track | None,
    moved: bool,
    sequence: int | None = None,
) -> LiveScan:
    """Scan one frame of a stream given the stream's ``track`` (``None``: nothing tracked) and
    whether the scene ``moved`` since the previous frame (see the module docstring)."""
    single_threaded_blas()
    retain_freed_memory()
    prep = prepare(frame, camera, options)
    noise = prep.noise
    if noise.snr_db < live.blank_snr_db:
        z = track.distance_mm if track is not None else float(np.sqrt(np.prod(options.z_range_mm)))
        quality = solver_quality(
            prep, result=None, admm=options.admm, warm=False, fringe_rms=noise.fringe_rms
        )
        focus = _no_search(options, z, "blank")
        blank = _result(
            prep,
            options,
            sequence=sequence,
            focus=focus,
            path="blank",
            distance_source="none",
            codes=[],
            quality=quality,
        )
        return LiveScan(blank, None)
    spectrum = prep.normalised

    if track is not None and not moved and live.depth_check > 0:
        moved = not still_in_focus(
            prep, options.metric, focus_mm=track.focus_distance_mm, step=live.depth_check
        )
        prep.timer.lap("focus")
    # what a tracked attempt read in this frame: a cold path must not report fewer codes
    seen: list[Code] = []
    if track is not None and not moved:
        z = track.scan_mm
        warm = track.warm_start(prep.data.shape)
        # without a solve to continue (a code read on its back propagation), a cold solve of
        # the early read's length: the tracked text is known, and no more is needed to read it
        cold_iterations = live.early_iterations if live.early_iterations > 0 else None
        admm = prep.admm_params(options, live.tracked_iterations if warm is not None else cold_iterations)
        x0, state = (None, None) if warm is None else warm
        solved = reconstruct(prep.data, prep.camera, z, params=admm, x0=x0, state=state, spectrum=spectrum)
        prep.timer.lap("admm")
        recon = np.rot90(solved.x, 2)
        codes = _decode_tracked(to_gray8(recon), options, track)
        prep.timer.lap("decode")
        if track.reads({c.text for c in codes}):
            codes = [dataclasses.replace(c, confirmed_by=track.confirmed_by.get(c.text, ())) for c in codes]
            quality = solver_quality(
                prep, result=solved, admm=admm, warm=warm is not None, fringe_rms=spectrum[1]
            )
            focus = _no_search(options, z, "tracked")
            result = _result(
                prep,
                options,
                sequence=sequence,
                focus=focus,
                path="tracked",
                distance_source="tracked",
                codes=codes,
                quality=quality,
                recon=recon,
                distance_uncertainty_mm=track.distance_uncertainty_mm,
            )
            _own_distances(result, codes, track.code_depths)  # each code keeps its own
            return LiveScan(result, track.with_solve(solved))
        seen = codes

    # the search's own peak from the track's measurement (the refined distance sits a few
    # per cent from it, and the hinted window is narrow)
    hint = None if track is None else track.focus_distance_mm
    focus = focus_prepared(prep, options, hint)
    z = focus.distance_mm
    # a scene of several codes measured afresh where it was focused before (no motion in
    # depth; sideways motion changes no distance) keeps its codes' own distances until this
    # frame's own job lands: a code of several read alone must not take the frame's focus,
    # which lies between them, nor the codes' results wait for a job again
    still = None
    if track is not None and track.code_depths:
        if abs(z - track.focus_distance_mm) <= WARM_START_TOLERANCE * track.focus_distance_mm:
            still = track
    fast = tracked_decoders(options)[:1]
    seen_texts = {c.text for c in seen}
    bp: FloatArray | None = None
    if live.backprop_first:
        bp = np.rot90(prep.propagator.refocus(z), 2)
        codes = decode(to_gray8(bp), fast, fallbacks=())
        prep.timer.lap("decode_backprop")
        # read them all, or the frame goes on: a code of several the back propagation missed
        # would be measured anew frame after frame, and its own distance never land
        if codes and seen_texts <= {c.text for c in codes}:
            quality = solver_quality(prep, result=None, admm=options.admm, warm=False, fringe_rms=spectrum[1])
            return _measured(
                prep,
                options,
                sequence=sequence,
                focus=focus,
                path="bp",
                codes=codes,
                quality=quality,
                recon=None,
                bp=bp,
                still=still,
            )

    warm = None
    if track is not None and abs(z - track.scan_mm) <= WARM_START_TOLERANCE * z:
        warm = track.warm_start(prep.data.shape)
    x0, state = (None, None) if warm is None else warm
    admm = prep.admm_params(options)
    early = live.early_iterations

    def solve(
        iterations: int, *, x0: FloatArray | None, state: ADMMState | None, resume: bool = False
    ) -> ADMMResult:
        params = dataclasses.replace(admm, iterations=iterations)
        return reconstruct(
            prep.data, prep.camera, z, params=params, x0=x0, state=state, spectrum=spectrum, resume=resume
        )

    if 0 < early < admm.iterations:
        part = solve(early, x0=x0, state=state)
        prep.timer.lap("admm")
        if part.status != "max_iterations":  # converged already, or stopped on a non-finite value
            solved = part
        else:
            recon = np.rot90(part.x, 2)
            codes = decode(to_gray8(recon), fast, fallbacks=())
            prep.timer.lap("decode_early")
            if codes and seen_texts <= {c.text for c in codes}:
                quality = solver_quality(
                    prep, result=part, admm=admm, warm=warm is not None, fringe_rms=spectrum[1]
                )
                return _measured(
                    prep,
                    options,
                    sequence=sequence,
                    focus=focus,
                    path="early",
                    codes=codes,
                    quality=quality,
                    recon=recon,
                    bp=bp,
                    still=still,
                    solved=part,
                )
            solved = continued(part, solve(admm.iterations - early, x0=part.x, state=part.state, resume=True))
    else:
        solved = solve(admm.iterations, x0=x0, state=state)
    prep.timer.lap("admm")
    recon = np.rot90(solved.x, 2)
    codes = decode(to_gray8(recon), options.decoders)
    if seen:  # read at the track's plane in this very frame
        texts = {c.text for c in codes}
        codes += [c for c in seen if c.text not in texts]
    prep.timer.lap("decode")
    quality = solver_quality(prep, result=solved, admm=admm, warm=warm is not None, fringe_rms=spectrum[1])
    return _measured(
        prep,
        options,
        sequence=sequence,
        focus=focus,
        path="full",
        codes=codes,
        quality=quality,
        recon=recon,
        bp=bp,
        still=still,
        solved=solved,
    )


def _measured(
    prep: PreparedFrame,
    options: ScanOptions,
    *,
    sequence: int | None,
    focus: FocusResult,
    path: Literal["bp", "early", "full"],
    codes: list[Code],
    quality: Quality,
    recon: FloatArray | None,
    bp: FloatArray | None,
    still: Track | None = None,
    solved: ADMMResult | None = None,
) -> LiveScan:
    """A frame measured afresh (``bp``, ``early`` or ``full``): its result at the focus
    search's distance, and, when it read a code, the track it starts (continuing from
    ``solved``, the solve that gave ``recon``) and the work left for later.
    ``still``: the track of several codes' own distances, when the frame focuses where that
    track's measurement did; codes it knows keep their distances (``distance_source``
    "tracked") until this frame's own job replaces them."""
    z = focus.distance_mm
    sigma = focus_uncertainty(prep, focus)
    result = _result(
        prep,
        options,
        sequence=sequence,
        focus=focus,
        path=path,
        distance_source="focus",
        codes=codes,
        quality=quality,
        recon=recon,
        bp=bp,
        distance_uncertainty_mm=sigma,
    )
    if not codes:
        return LiveScan(result, None)
    sensor = None if recon is None else np.rot90(recon, 2)
    state = None if solved is None else solved.state
    texts = frozenset(c.text for c in codes)
    track = Track(
        texts=texts,
        distance_mm=z,
        distance_source="focus",
        distance_sequence=sequence,
        focus_distance_mm=z,
        recon=sensor,
        admm_state=state,
        distance_uncertainty_mm=sigma,
    )
    if still is not None and track.texts <= still.known_texts:
        if _own_distances(result, codes, still.code_depths):
            result.distance_source = "tracked"
            track = track.with_code_depths(still.code_depths, confirmed_by=still.confirmed_by)
    partial = solved if path == "early" else None
    job = refine_job(
        prep, options, focus=focus, codes=codes, recon=None if partial is not None else recon, partial=partial
    )
    return LiveScan(result, track, job)


def next_track(current: Track | None, live: LiveScan) -> Track | None:
    """The stream's track after a frame's live scan (frames taken in order): dropped when the
    frame showed no code, refreshed by a new measurement, and, when the frame re-read the
    tracked code, the current track (with what refinements taught it) with the new
    reconstruction to warm-start from."""
    if live.track is None:
        return None
    if live.result.path == "tracked" and current is not None and current.texts == live.track.texts:
        return dataclasses.replace(current, recon=live.track.recon, admm_state=live.track.admm_state)
    return live.track


def stems_from(current: Track | None, measured: Track) -> bool:
    """Whether ``current`` is still the track the measurement ``measured`` started: no newer
    measurement (the code moved, or left) replaced it since. A refinement job's outcome
    applies in full only then (:func:`refined_track`)."""
    return current is not None and current.distance_sequence == measured.distance_sequence


def superseded(measured: Track, current: Track | None) -> bool:
    """Whether the refinement job of ``measured`` can be dropped unrun, ``current`` being the
    stream's track now: a newer measurement replaced ``measured`` (:func:`stems_from`), so
    :func:`refined_track` would discard its fit. Never for a measurement of several codes:
    their own distances go to a newer measurement of the same still scene too."""
    if len(measured.texts) > 1:
        return False
    return not stems_from(current, measured)


def refined_track(
    current: Track | None, *, measured: Track, refined: Refined, sequence: int | None
) -> Track | None:
    """The track after the shadow fit of the frame whose measurement ``measured`` is: applied
    only while the track still stems from that measurement (a newer one, after the code
    moved, wins over an older frame's fit). A track without a reconstruction to warm-start
    from takes the job's. A job that measured the frame per code gives every code its own
    distance (``code_depths``) and the track the nearest code's; a newer measurement of the
    same still scene (its codes among the job's, its focus within
    :data:`WARM_START_TOLERANCE` of the job's frame) without distances of its own takes them
    too, while its own job runs: the job of several codes takes many frames, and a scene
    measured afresh now and then would otherwise wait for them again each time."""
    if current is None:
        return current
    if not stems_from(current, measured):
        depths = refined.depths
        if depths is None or len(depths.depths) < 2 or current.code_depths:
            return current
        if not current.texts <= depths.depths.keys():
            return current
        z = measured.focus_distance_mm
        if abs(current.focus_distance_mm - z) > WARM_START_TOLERANCE * z:
            return current  # moved in depth since: the job's distances are not the scene's
        return current.with_code_depths(depths.depths)
    if current.texts != measured.texts:
        return current
    if current.recon is None:
        current = dataclasses.replace(current, recon=refined.recon, admm_state=refined.admm_state)
    if refined.confirmed:
        current = dataclasses.replace(
            current, confirmed_by={c.text: c.confirmed_by for c in refined.confirmed}
        )
    if refined.depths is not None:  # measured per code: every code keeps its own distance
        return current.with_code_depths(refined.depths.depths, distance_sequence=sequence)
    return current if refined.refinement is None else current.with_refinement(refined.refinement, sequence)
