"""One frame in, one :class:`ScanResult` out: bin, autofocus, reconstruct, decode.

Stages and their costs are timed separately. The frame is binned towards the resolution
limit set by the zone plate's finest zone (``binning="auto"``), which is where most of the
speed on the full-resolution sensor comes from: beyond ``b = r1'^2 / (N p^2)`` the zone
pattern itself would alias on the binned grid, so finer pixels carry no more resolution.

The reconstruction is rotated by 180 degrees before decoding and display, because the
pinhole geometry inverts the scene on the sensor.

The types the scan shares with its stages (:class:`ScanOptions`, :class:`RetryOptions`,
:class:`PreparedFrame`, :class:`StageTimer`) live below it and them, in
:mod:`pipeline.options` and :mod:`pipeline.prepared`, and are re-exported here.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.fft
from threadpoolctl import ThreadpoolController

from . import kernels
from .admm import ADMMParams, ADMMResult, ADMMStatus, reconstruct
from .autofocus import FocusResult, NoisePlanes, autofocus, excess_over_noise
from .backprop import BackPropagator
from .decode import Code, confirm, decode, to_gray8
from .flicker import FlickerEstimate, FlickerOptions, remove_flicker
from .memory import retain_freed_memory
from .multicode import CodeDepth, measure_code_depths
from .noise import NoiseEstimate, estimate_noise
from .optics import CameraModel
from .options import DEFAULT_RUNGS as DEFAULT_RUNGS
from .options import RetryOptions as RetryOptions
from .options import ScanOptions as ScanOptions
from .prepared import MIN_SIGNAL_SHARE as MIN_SIGNAL_SHARE
from .prepared import NOISE_CORRECTED_FOCUS_DB as NOISE_CORRECTED_FOCUS_DB
from .prepared import PreparedFrame as PreparedFrame
from .prepared import StageTimer as StageTimer
from .prepared import noise_reference as noise_reference
from .prepared import noise_trend as noise_trend
from .prepared import signal_share as signal_share
from .record import Code as CodeRecord
from .record import DistanceSource as DistanceSource
from .record import Quality as QualityRecord
from .record import ScanPath as ScanPath
from .record import ScanRecord, dump, refinement
from .refine import Refinement, distance_uncertainty_mm, refine_distance
from .retry import RetryOutcome, climb, other_peaks

FloatArray = npt.NDArray[np.floating[Any]]

# Where a result's ``distance_mm`` comes from (DistanceSource) and how a frame was scanned
# (ScanPath): declared with the record (pipeline.record) and re-exported here.


#: Relative change of distance within which a previous reconstruction warm-starts ADMM.
WARM_START_TOLERANCE = 0.02


class InvalidFrameError(ValueError):
    """The frame cannot be scanned (wrong dimensionality, empty, non-finite values)."""


@dataclasses.dataclass(frozen=True)
class Quality:
    """How far a scan's result can be trusted: the frame's noise estimate, the solver's
    stopping reason and its last iteration's statistics (``None`` where ADMM did not run),
    the ``tau`` it ran with and whether it was warm-started, the frame's fringe RMS, and the
    shadow fit of the decoded code (``None`` when none ran or it found no object)."""

    noise: NoiseEstimate
    admm_status: ADMMStatus | None
    admm_iterations: int
    tau: float
    warm_start: bool
    objective: float | None
    primal_residual: float | None
    dual_residual: float | None
    fringe_rms: float
    distance_refinement: Refinement | None = None
    #: the rolling-shutter flicker divided out of the frame (``None``: none was found)
    flicker: FlickerEstimate | None = None

    def record(self) -> QualityRecord:
        """The record's ``quality`` (pipeline.record.Quality)."""
        return QualityRecord(
            noise=self.noise.record(),
            admm_status=self.admm_status,
            admm_iterations=self.admm_iterations,
            tau=self.tau,
            warm_start=self.warm_start,
            objective=self.objective,
            primal_residual=self.primal_residual,
            dual_residual=self.dual_residual,
            fringe_rms=self.fringe_rms,
            distance_refinement=refinement(self.distance_refinement),
            flicker=None if self.flicker is None else self.flicker.record(),
        )

    def to_dict(self) -> dict[str, Any]:
        return dump(self.record())


@dataclasses.dataclass
class ScanResult:
    """What a scan found in one frame.

    ``distance_mm`` is the distance refined by fitting the decoded code's shadow
    (``quality.distance_refinement``, when accepted) or the focus search's
    (``focus.distance_mm``; ``quality.distance_refinement`` not accepted says that a fit ran
    and failed); ``distance_uncertainty_mm`` its standard uncertainty
    (:func:`pipeline.refine.distance_uncertainty_mm`: the fit's own, or the focus search's
    conservative bound; ``None`` for a blank frame); ``codes`` the decoded QR codes (corners in the
    coordinates of ``reconstruction``); ``quality`` the noise, the solver and the shadow fit;
    ``timings_ms`` per stage. Images are kept for previews unless disabled.
    """

    sequence: int | None
    distance_mm: float
    codes: list[Code]
    focus: FocusResult
    quality: Quality
    timings_ms: dict[str, float]
    binning: int
    window: tuple[int, int, int, int] = (0, 0, 0, 0)  # (row, col, rows, cols) scanned, binned pixels
    backprop_codes: list[Code] | None = None
    backprop: FloatArray | None = dataclasses.field(default=None, repr=False)
    reconstruction: FloatArray | None = dataclasses.field(default=None, repr=False)
    distance_source: DistanceSource = "focus"
    path: ScanPath = "full"
    #: the retry ladder's record when the focused reconstruction decoded nothing (pipeline.retry)
    retry: RetryOutcome | None = None
    #: each code's own distance by text, where the frame was measured per code
    #: (pipeline.multicode; ``distance_mm`` is then the nearest code's)
    code_depths: dict[str, CodeDepth] | None = None
    #: the standard uncertainty of ``distance_mm`` (see above)
    distance_uncertainty_mm: float | None = None

    def record(self, *, include_curve: bool = True) -> ScanRecord:
        """The scan's record (:class:`pipeline.record.ScanRecord`; the frame's ``sequence`` is
        not part of it: the service publishes it in its ``frame`` block); ``include_curve=False``
        leaves out the focus curve. ``backprop_codes`` and ``retry`` are given only where the
        scan has them, so the record has no such keys otherwise."""
        optional: dict[str, Any] = {}
        if self.backprop_codes is not None:
            optional["backprop_codes"] = [c.record() for c in self.backprop_codes]
        if self.retry is not None:
            optional["retry"] = self.retry.record()
        return ScanRecord(
            distance_mm=self.distance_mm,
            distance_source=self.distance_source,
            distance_uncertainty_mm=self.distance_uncertainty_mm,
            path=self.path,
            codes=[self._code_record(c) for c in self.codes],
            focus=self.focus.record(include_curve=include_curve),
            quality=self.quality.record(),
            binning=self.binning,
            window=self.window,
            timings_ms=self.timings_ms,
            **optional,
        )

    def to_dict(self, *, include_curve: bool = True) -> dict[str, Any]:
        """:meth:`record` as JSON-ready values (pipeline.record.dump)."""
        return dump(self.record(include_curve=include_curve))

    def _code_record(self, code: Code) -> CodeRecord:
        """The code's entry, with its own distance where the frame was measured per code."""
        depth = None if self.code_depths is None else self.code_depths.get(code.text)
        return code.record() if depth is None else depth.record(code)


def check_frame(frame: npt.ArrayLike) -> npt.NDArray[Any]:
    """The frame as a 2-D real array, no copy (a trailing channel axis of one is dropped), or
    :class:`InvalidFrameError` saying why it cannot be scanned. Integer frames (what cameras
    give) are finite by construction; float frames are checked here."""
    arr = np.asarray(frame)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise InvalidFrameError(f"frame must be a 2-D array, got shape {arr.shape}")
    if arr.size == 0:
        raise InvalidFrameError("frame is empty")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_) or np.iscomplexobj(arr):
        raise InvalidFrameError(f"frame must hold real numbers, got dtype {arr.dtype}")
    if arr.dtype == np.bool_:
        arr = arr.view(np.uint8)
    if np.issubdtype(arr.dtype, np.floating):
        finite = np.isfinite(arr.astype(np.float32, copy=False))
        if not finite.all():
            bad = int(np.count_nonzero(~finite))
            raise InvalidFrameError(f"frame has {bad} non-finite pixel values (NaN, inf or overflow)")
    return arr


def auto_binning(camera: CameraModel, shape: tuple[int, int], z_max_mm: float) -> int:
    """Largest bin factor that keeps the zone pattern of the farthest plane sampled:
    ``b <= r1'^2(z_max) / (N p^2)`` with N the frame's larger side."""
    ratio = camera.sampling_ratio(z_max_mm) / max(shape)
    return max(1, math.floor(ratio))


def bin_frame(frame: npt.NDArray[Any], factor: int) -> FloatArray:
    """Mean over ``factor x factor`` blocks as float32 (the frame cropped to a multiple of
    the factor), in one compiled pass from any real dtype (:func:`pipeline.kernels.block_mean`)."""
    arr = np.asarray(frame)
    rows, cols = arr.shape[0] // factor, arr.shape[1] // factor
    if factor <= 1 or rows == 0 or cols == 0:
        return np.asarray(arr, dtype=np.float32)
    if arr.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        arr = arr.astype(np.float64)
    out = np.empty((rows, cols), dtype=np.float32)
    kernels.block_mean(arr, factor, out)
    return out


#: Largest share of a side :func:`fast_window` gives up for an FFT-friendly size.
FAST_WINDOW_LOSS = 0.03


def fast_window(shape: tuple[int, int], max_loss: float = FAST_WINDOW_LOSS) -> tuple[int, int, int, int]:
    """The centred window ``(row, col, rows, cols)`` whose sides are the largest sizes that
    the FFT factors into 2, 3 and 5 within ``max_loss`` of the frame's (else the side is kept).
    Every FFT of a scan runs on it: a side with a large prime factor (the DFM's full sensor
    binned 5x is 409 x 614; 409 and 307 are primes) makes every transform several times
    slower than the nearby 405 x 600, for at most ``max_loss`` of the frame's edge."""
    out = []
    for n in shape:
        k = n
        while k > 1 and scipy.fft.next_fast_len(k, real=True) != k:
            k -= 1
        if n - k > max_loss * n:
            k = n
        out.append(((n - k) // 2, k))
    (r0, rows), (c0, cols) = out
    return r0, c0, rows, cols


@functools.lru_cache(maxsize=1)
def single_threaded_blas() -> None:
    """Limit BLAS to one thread in this process, once (later calls change nothing).

    Its operands in a scan are small (NoG's pooled SVD) or memory-bound, and OpenBLAS's
    spinning threads make a scan many times slower when another process or thread competes
    for the cores. The limit is process-wide state, so it is set
    once and kept, never entered and restored around each scan: two overlapping scans
    would race, one restoring the other's limit while it runs."""
    ThreadpoolController().limit(limits=1, user_api="blas")


@functools.cache
def _side_thread() -> concurrent.futures.ThreadPoolExecutor:
    """The thread a scan's decoders' cross-check runs on beside its shadow fit (one per
    process: the decoders release the GIL, and a cold scan has the second core for them)."""
    return concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="fzascan-confirm")


def scan(
    frame: npt.ArrayLike,
    camera: CameraModel,
    options: ScanOptions | None = None,
    *,
    sequence: int | None = None,
    hint_mm: float | None = None,
    x0: FloatArray | None = None,
    x0_distance_mm: float | None = None,
) -> ScanResult:
    """Scan one frame. ``hint_mm`` starts the focus search near a previous distance and
    ``x0`` warm-starts the reconstruction (both for live streams); with
    ``x0_distance_mm`` (the distance ``x0`` was reconstructed at) it is used only when the
    focused distance is within :data:`WARM_START_TOLERANCE` of it.

    The first scan limits the process's BLAS to one thread (:func:`single_threaded_blas`) and
    has it keep the memory scans free (:func:`pipeline.memory.retain_freed_memory`); the FFTs
    use the calling thread's worker count (:func:`pipeline.operators.fft_workers`).
    """
    single_threaded_blas()
    retain_freed_memory()
    return _scan(
        frame,
        camera,
        options or ScanOptions(),
        sequence=sequence,
        hint_mm=hint_mm,
        x0=x0,
        x0_distance_mm=x0_distance_mm,
    )


def flicker_options(camera: CameraModel, options: ScanOptions) -> FlickerOptions:
    """The flicker estimate's options, with the camera's line time where they give none."""
    flicker = options.flicker
    if flicker.line_time_us is None and camera.line_time_us is not None:
        flicker = dataclasses.replace(flicker, line_time_us=camera.line_time_us)
    return flicker


def prepare(frame: npt.ArrayLike, camera: CameraModel, options: ScanOptions) -> PreparedFrame:
    """Validate, bin, remove flicker, window and transform a frame, and estimate its noise."""
    timer = StageTimer()
    data = check_frame(frame)
    shape = (int(data.shape[0]), int(data.shape[1]))
    factor = (
        auto_binning(camera, shape, options.z_range_mm[1])
        if options.binning == "auto"
        else int(options.binning)
    )
    factor = max(1, min(factor, min(shape)))
    data = bin_frame(data, factor)
    timer.lap("bin")
    data, flicker = remove_flicker(data, binning=factor, options=flicker_options(camera, options))
    timer.lap("flicker")
    r0, c0, rows, cols = fast_window(data.shape)
    data = data[r0 : r0 + rows, c0 : c0 + cols]
    cam = camera.binned(factor).with_shape(data.shape)
    propagator = BackPropagator(data, cam)
    noise = estimate_noise(propagator.spectrum, propagator.shape, cam, frame=data)
    timer.lap("fft")
    return PreparedFrame(
        data,
        cam,
        factor,
        (r0, c0, rows, cols),
        propagator,
        noise,
        options.metric,
        options.z_range_mm,
        timer,
        flicker,
    )


def focus_prepared(prep: PreparedFrame, options: ScanOptions, hint_mm: float | None) -> FocusResult:
    """The focus search on a prepared frame, with the focused plane's excess over noise."""
    planes, reference = prep.focus_planes
    focus = autofocus(
        planes,
        strategy=options.focus,
        metric=options.metric,
        z_range_mm=options.z_range_mm,
        step_mm=options.sweep_step_mm,
        hint_mm=hint_mm if options.focus == "fast" else None,
        reference=reference,
    )
    if focus.signal_excess is None and prep.reference is not None and focus.peak_metrics is not None:
        # one plane of noise alone at the focused distance (the frame's plane is in peak_metrics)
        noise_values = NoisePlanes(prep.reference, options.metric).values(focus.distance_mm)
        focus = dataclasses.replace(focus, signal_excess=excess_over_noise(focus.peak_metrics, noise_values))
    prep.timer.lap("focus")
    return focus


def _scan(
    frame: npt.ArrayLike,
    camera: CameraModel,
    options: ScanOptions,
    *,
    sequence: int | None,
    hint_mm: float | None,
    x0: FloatArray | None,
    x0_distance_mm: float | None,
) -> ScanResult:
    prep = prepare(frame, camera, options)
    focus = focus_prepared(prep, options, hint_mm)
    z = focus.distance_mm
    data, cam = prep.data, prep.camera

    spectrum = prep.normalised
    warm = x0 if x0 is not None and x0.shape == data.shape else None
    if warm is not None and x0_distance_mm is not None and abs(z - x0_distance_mm) > WARM_START_TOLERANCE * z:
        warm = None  # the object moved: a cold start is better than a wrong image
    admm = prep.admm_params(options)
    result = reconstruct(data, cam, z, params=admm, x0=warm, spectrum=spectrum)
    prep.timer.lap("admm")

    recon = np.rot90(result.x, 2)
    gray = to_gray8(recon)
    codes = decode(gray, options.decoders)
    retry = None
    if not codes and options.retry.enabled:
        prep.timer.lap("decode")
        retry = climb(
            prep, options, focus=focus, admm=admm, recon=recon, solver_ms=prep.timer.timings_ms["admm"]
        )
        if retry.codes and retry.image is not None and retry.distance_mm is not None:
            # the rung's codes are confirmed already; the fit runs on the rung's image
            codes, recon, z = retry.codes, retry.image, retry.distance_mm
            gray = to_gray8(recon)
        prep.timer.lap("retry")
    cross_check = options.confirm and retry is None
    refinement = None
    # several codes: each is fitted on its own below (pipeline.multicode), none to the frame alone
    if options.refine_distance and codes and not (options.per_code_depth and len(codes) > 1):
        # the cross-check only annotates the codes the fit starts from: it runs beside the fit
        checked = _side_thread().submit(confirm, gray, codes, options.decoders) if cross_check else None
        prep.timer.lap("decode")
        sigma = prep.noise.sigma
        refinement = refine_distance(
            data, cam, reconstruction=recon, code=codes[0], start_mm=z, gray=gray, noise_sigma=sigma
        )
        if refinement is not None and not refinement.accepted:
            refinement = _refine_from_other_peaks(
                data,
                cam,
                recon=recon,
                code=codes[0],
                gray=gray,
                focus=focus,
                rejected=refinement,
                noise_sigma=sigma,
            )
        if (
            refinement is not None
            and refinement.accepted
            and abs(refinement.distance_mm - z) > REFIT_SHIFT * z
        ):
            refinement = _refit_where_fitted(
                prep, cam, admm=admm, code=codes[0], fitted=refinement, decoders=options.decoders
            )
        if refinement is not None and refinement.accepted:
            z = refinement.distance_mm
        if checked is not None:
            codes = checked.result()
        prep.timer.lap("refine")
    else:
        if cross_check:
            codes = confirm(gray, codes, options.decoders)
        prep.timer.lap("decode")

    code_depths = None
    # each code's distance is its own shadow fit's: a scan without the fit has none to give
    if options.per_code_depth and options.refine_distance and codes:
        measured = measure_code_depths(
            prep, options, frame_focus=focus, codes=codes, frame_image=recon, refinement=refinement
        )
        if measured is not None:  # the frame's distance is the nearest code's
            codes, code_depths = measured.codes, measured.depths
            z, refinement = measured.nearest.distance_mm, measured.nearest.refinement
        prep.timer.lap("per_code")

    bp_image: FloatArray | None = None
    bp_codes: list[Code] | None = None
    if options.keep_images or options.decode_backprop:
        bp_image = np.rot90(prep.propagator.refocus(z), 2)
    if options.decode_backprop:
        assert bp_image is not None
        bp_codes = decode(bp_image, options.decoders)
        prep.timer.lap("decode_backprop")

    quality = solver_quality(
        prep, result=result, admm=admm, warm=warm is not None, fringe_rms=spectrum[1], refinement=refinement
    )
    # a code's own focus (per-code depths) has no curve of the frame's to take peaks from
    peaks = other_peaks(focus, min_share=COMPARABLE_PEAK) if code_depths is None else []
    uncertainty = distance_uncertainty_mm(z, refinement=refinement, snr_db=prep.noise.snr_db, peaks_mm=peaks)
    return ScanResult(
        sequence=sequence,
        distance_mm=z,
        codes=codes,
        focus=focus,
        quality=quality,
        timings_ms=prep.timer.total(),
        binning=prep.binning,
        window=prep.window,
        backprop_codes=bp_codes,
        backprop=bp_image if options.keep_images else None,
        reconstruction=np.ascontiguousarray(recon) if options.keep_images else None,
        distance_source="refined" if refinement is not None and refinement.accepted else "focus",
        retry=retry,
        code_depths=code_depths,
        distance_uncertainty_mm=uncertainty,
    )


#: A focus peak of at least this share of the found peak's score counts as one of about its
#: height, where a fit that runs into its bound starts again.
COMPARABLE_PEAK = 0.95


#: A fit that moved the distance by more than this (relative) from where the code's image was
#: reconstructed is fitted again on an image reconstructed where it landed.
REFIT_SHIFT = 0.08


def _refit_where_fitted(
    prep: PreparedFrame,
    camera: CameraModel,
    *,
    admm: ADMMParams,
    code: Code,
    fitted: Refinement,
    decoders: tuple[str, ...],
) -> Refinement:
    """The shadow fit again, from an image reconstructed at the distance the first fit found.
    The object the fit draws is the code's module grid located on the image it was decoded
    from; one reconstructed far from the code's distance (a low-light focus can be a fifth
    off) blurs the grid's edges, and the fit then settles short of the true distance. The
    second fit is kept where the same text decodes there and it is accepted."""
    again = reconstruct(prep.data, camera, fitted.distance_mm, params=admm, spectrum=prep.normalised)
    image = np.rot90(again.x, 2)
    gray = to_gray8(image)
    found = [c for c in decode(gray, decoders) if c.text == code.text]
    if not found:
        return fitted
    second = refine_distance(
        prep.data,
        camera,
        reconstruction=image,
        code=found[0],
        start_mm=fitted.distance_mm,
        gray=gray,
        noise_sigma=prep.noise.sigma,
    )
    return second if second is not None and second.accepted else fitted


def _refine_from_other_peaks(
    data: FloatArray,
    camera: CameraModel,
    *,
    recon: FloatArray,
    code: Code,
    gray: npt.NDArray[np.uint8],
    focus: FocusResult,
    rejected: Refinement,
    noise_sigma: float | None = None,
) -> Refinement:
    """A shadow fit that ran into its search's bound from the focus found started in the wrong
    basin: a focus curve with two peaks of about one height (a motion-blurred code's, say) can
    put the focus on the far one, where the code still reads. The fit starts again from the
    curve's other peaks within :data:`COMPARABLE_PEAK` of the found one's score (a wrong camera
    model's curve has weak side peaks, from which a fit can end inside its span far off); the
    first that ends inside its span, at a correlation no lower than the rejected fit's, is
    taken (the rejected fit's correlation at its bound is a floor of what lies beyond it). A
    frame whose fit is accepted at once never comes here."""
    for start_mm in other_peaks(focus, min_share=COMPARABLE_PEAK):
        again = refine_distance(
            data,
            camera,
            reconstruction=recon,
            code=code,
            start_mm=start_mm,
            gray=gray,
            noise_sigma=noise_sigma,
        )
        if again is not None and again.accepted and again.correlation >= rejected.correlation:
            return again
    return rejected


def solver_quality(
    prep: PreparedFrame,
    *,
    result: ADMMResult | None,
    admm: ADMMParams,
    warm: bool,
    fringe_rms: float,
    refinement: Refinement | None = None,
) -> Quality:
    """The :class:`Quality` of a scan: noise estimate, the solver's last iteration (``result``
    ``None``: ADMM did not run) and the shadow fit."""
    last = None if result is None or not result.history else result.history[-1]
    return Quality(
        noise=prep.noise,
        admm_status=None if result is None else result.status,
        admm_iterations=0 if result is None else result.iterations,
        tau=admm.tau,
        warm_start=warm,
        objective=None if last is None else last.objective,
        primal_residual=None if last is None else last.primal_residual,
        dual_residual=None if last is None else last.dual_residual,
        fringe_rms=fringe_rms,
        distance_refinement=refinement,
        flicker=prep.flicker,
    )
