"""The retry ladder: what a full scan tries, within a budget, when its focus decodes nothing.

A frame whose reconstruction at the found distance gives no code is not given up at once:
:func:`climb` tries a few cheap variations of the last stages, in order, and stops at the
first that reads a code the decoders agree on, or when the budget is spent. Rungs:

``tau``         ADMM at the same distance with the regularisation weight divided by
                :data:`TAU_FACTOR`: near, large codes seen through a mask the camera model
                does not know (a binary plate scanned with the Gabor model, a finite
                aperture) lose their finest modules to the TV prior at the default weight;
``smooth``      at low light only (fringe SNR below :data:`SMOOTH_BELOW_SNR_DB`): the
                reconstruction low-passed (:data:`SMOOTH_SIGMAS_PX`) for the decoders, whose
                binarisation otherwise sees the pixel-scale noise, not the modules;
``smooth-tau``  the same, on ADMM at the lowered weight (two reconstructions, so one
                decoder's read on each confirms a code), low-passed narrower too
                (:data:`SMOOTH_TAU_SIGMAS_PX`): the lowered weight keeps finer modules;
                both rungs' images are read enlarged as well (:data:`SMOOTH_UPSCALE`);
``backprop``    the decoders on the back propagation at the focused distance (one plane:
                no solver), which keeps some modules the solver smooths away;
``contrast``    the reconstruction with its local mean removed and its local contrast
                equalised (a Gaussian window, :data:`CONTRAST_SIGMA_PX`), for images whose
                brightness varies across the symbol;
``flatten``     the reconstruction less its Gaussian low-pass (:data:`FLATTEN_SIGMAS_PX`,
                an image each, no solver): a lamp's glare on a phone's glass adds a bright
                smooth spot over the modules that the decoders' binarisation cannot see past,
                and the reconstruction keeps the modules under it;
``peaks``       ADMM (at the lowered weight) at the focus curve's other local maxima, for
                frames whose focus search settled on the wrong peak;
``neighbours``  ADMM (at the lowered weight) a few per cent either side of the found
                distance;
``motion``      for a code that moved during the exposure: the motion's direction and
                length estimated from the reconstruction, then ADMM with that blur in the
                forward model, at a much lower weight and with more iterations
                (:mod:`pipeline.deblur`; each candidate costs
                :data:`pipeline.deblur.ITERATIONS_FACTOR` solver runs); its image is read
                enlarged too (:func:`read_views`). A reconstruction without a direction of
                weak gradients offers no candidate and costs only its structure tensor.

The default order (:data:`DEFAULT_RUNGS`: motion, tau, smooth, smooth-tau, neighbours,
flatten, backprop, peaks, contrast) is by frames recovered per millisecond on the hard scenes
(``python -m fzascan.bench.ladder`` measures each rung alone and the ladder as a whole).
``motion`` comes first because it offers an image only for a reconstruction blurred along a
line, where the other rungs rarely read anything; there, at the default budget, its one solve
takes all three solver runs, so the rungs after it run only if they need no solver. Elsewhere
it costs a structure tensor. ``smooth`` and ``smooth-tau`` offer images only below
:data:`SMOOTH_BELOW_SNR_DB` (low light).

**Confirmation.** A code found on a rung's image is returned only when a second decoder
reads the same text on the same image (the cross-check of :func:`pipeline.decode.confirm`,
made a condition here), or when one decoder reads it on one of the ladder's images and one
on another (two reconstructions of the frame agreeing on a Reed-Solomon-checked text): one
misreading of a texture is then not enough. Frames
whose focused plane noise alone explains (:attr:`pipeline.autofocus.FocusResult.noise_explained`)
or whose fringe SNR is below :data:`MIN_SNR_DB` skip the ladder: there is no shadow to read.

**Budget.** At most :attr:`RetryOptions.solver_runs` ADMM runs (default 3: about what the
frame's own scan cost once more; rungs without a solver still run after them), so what the
ladder does does not depend on the machine's load. A caller with a deadline adds a
wall-time cap, :attr:`RetryOptions.budget_ms`: a solver run then starts only when the time
spent plus the frame's own ADMM time fits it. The live path (:mod:`pipeline.live`) does not
climb: it keeps its frame budget.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from . import deblur
from .admm import ADMMParams, reconstruct
from .autofocus import FocusResult
from .decode import DECODERS, Code, to_gray8, zxing_available
from .options import DEFAULT_RUNGS as DEFAULT_RUNGS
from .options import RetryOptions as RetryOptions
from .options import ScanOptions
from .prepared import PreparedFrame
from .record import Retry, RetryAttempt, dump

FloatArray = npt.NDArray[np.floating[Any]]

#: The ``tau`` rung divides the scan's regularisation weight by this.
TAU_FACTOR = 3.0
#: The ``contrast`` rung's window: Gaussian sigma, in pixels of the scanned grid.
CONTRAST_SIGMA_PX = 24.0
#: The ``neighbours`` rung's relative distance offsets.
NEIGHBOUR_OFFSETS = (-0.02, 0.02)
#: The ``peaks`` rung: at most this many other local maxima, at least this far (relative)
#: from the found distance.
MAX_PEAKS = 2
PEAK_SEPARATION = 0.03
#: Below this fringe SNR (dB) a frame counts as blank and skips the ladder: the live path's
#: blank threshold (pipeline.live.LiveOptions.blank_snr_db); bench.ladder's 5e4-photon frames
#: sit at -8 to -2 dB, a uniform-noise frame at -17.
MIN_SNR_DB = -12.0
#: Decoders in the order the ladder reads with: cheapest on an image without a code first.
READ_ORDER = ("zxing", "zbar", "opencv", "wechat")


@dataclasses.dataclass(frozen=True)
class Candidate:
    """An image a rung offers the decoders, in display orientation, and where it was made;
    ``upscale`` > 1 has the decoders read it enlarged that many times too (one image: two
    decoders must still agree, on either view)."""

    image: FloatArray
    distance_mm: float
    tau: float | None = None  # the solver's weight, None for an image without a solver run
    upscale: int = 1


@dataclasses.dataclass(frozen=True)
class Rung:
    """A rung: ``runs`` is what each candidate costs, in solver runs of the scan's own size
    (0: none); with ``shared`` only the first does, the others being views of its solve."""

    name: str
    runs: int
    make: Callable[[_Context], Iterator[Candidate]]
    shared: bool = False

    @property
    def solver(self) -> bool:
        return self.runs > 0

    def cost(self, images: int) -> int:
        """What the candidate after ``images`` earlier ones costs, in solver runs."""
        return 0 if self.shared and images > 0 else self.runs


@dataclasses.dataclass(frozen=True)
class _Context:
    prep: PreparedFrame
    focus: FocusResult
    admm: ADMMParams
    recon: FloatArray


def _solve(ctx: _Context, z: float, tau: float) -> Candidate:
    params = dataclasses.replace(ctx.admm, tau=tau)
    prep = ctx.prep
    result = reconstruct(prep.data, prep.camera, z, params=params, spectrum=prep.normalised)
    return Candidate(np.rot90(result.x, 2), z, tau)


def _tau(ctx: _Context) -> Iterator[Candidate]:
    yield _solve(ctx, ctx.focus.distance_mm, ctx.admm.tau / TAU_FACTOR)


def _backprop(ctx: _Context) -> Iterator[Candidate]:
    z = ctx.focus.distance_mm
    yield Candidate(np.rot90(ctx.prep.propagator.refocus(z), 2), z)


def local_contrast(image: FloatArray, sigma_px: float = CONTRAST_SIGMA_PX) -> FloatArray:
    """``(x - local mean) / local standard deviation`` over a Gaussian window; a flat image
    gives zeros (never NaN)."""
    x = np.asarray(image, dtype=np.float64)
    scale = float(np.max(np.abs(x))) if x.size else 0.0
    x = (x / scale if scale > 0 and math.isfinite(scale) else np.zeros_like(x)).astype(np.float32)
    mean = cv2.GaussianBlur(x, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    dev = x - mean
    var = cv2.GaussianBlur(dev * dev, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    floor = np.float32(1e-6 * float(np.mean(var)) + np.finfo(np.float32).tiny)
    return np.asarray(dev / np.sqrt(np.maximum(var, 0.0) + floor), dtype=np.float32)


def _contrast(ctx: _Context) -> Iterator[Candidate]:
    yield Candidate(local_contrast(ctx.recon), ctx.focus.distance_mm)


#: The ``smooth`` rungs run only on frames below this fringe SNR (dB): at low light
#: (bench.lowlight's frames, -8 to -2 dB) the reconstruction keeps a code's modules but buries
#: them in pixel-scale noise the decoders' binarisation cannot see past.
SMOOTH_BELOW_SNR_DB = 0.0
#: The ``smooth`` rungs' Gaussian sigmas, in pixels of the scanned grid, one image each: the
#: decoders read such images erratically from one sigma to the next, and a text one decoder
#: reads on two of them is confirmed (see "Confirmation").
SMOOTH_SIGMAS_PX = (1.5, 2.5)
#: The ``smooth-tau`` rung's sigmas: ADMM at the lowered weight keeps modules of 4 to 5
#: pixels (a version-6 code beyond 250 mm on bench.hard's low-light frames) that the
#: ``smooth`` sigmas blur away and a narrower low-pass keeps; the finer one comes last, so
#: the images that read before are read first.
SMOOTH_TAU_SIGMAS_PX = (*SMOOTH_SIGMAS_PX, 1.0)
#: The ``smooth`` rungs' images are read enlarged this many times too (:func:`read_views`,
#: only where the image itself gives no confirmed read): at low light the decoders' finder
#: search and binarisation lose low-passed codes of 41 modules (version 6, 4 to 8 pixels a
#: module on bench.hard's low-light frames) that they read enlarged.
SMOOTH_UPSCALE = 2


def smoothed(image: FloatArray, sigma_px: float = SMOOTH_SIGMAS_PX[0]) -> FloatArray:
    """``image`` through a Gaussian low-pass of ``sigma_px`` (reflected edges); finite in,
    finite out."""
    x = np.ascontiguousarray(image, dtype=np.float32)
    return np.asarray(cv2.GaussianBlur(x, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT), dtype=np.float32)


#: The ``flatten`` rung's Gaussian sigmas, in pixels of the scanned grid: wider than a
#: module's edge, narrower than a glare spot; two images, so that one decoder's read on each
#: confirms a code.
FLATTEN_SIGMAS_PX = (3.0, 6.0)


def flattened(image: FloatArray, sigma_px: float = FLATTEN_SIGMAS_PX[0]) -> FloatArray:
    """``image`` less its Gaussian low-pass of ``sigma_px`` (reflected edges): a smooth
    background (a glare spot) gone, the modules' edges kept; finite in, finite out."""
    x = np.ascontiguousarray(image, dtype=np.float32)
    return np.asarray(x - smoothed(x, sigma_px), dtype=np.float32)


def _flatten(ctx: _Context) -> Iterator[Candidate]:
    for sigma in FLATTEN_SIGMAS_PX:
        yield Candidate(flattened(ctx.recon, sigma), ctx.focus.distance_mm, ctx.admm.tau)


def _smooth(ctx: _Context) -> Iterator[Candidate]:
    """The focused reconstruction low-passed for the decoders (low light only,
    :data:`SMOOTH_BELOW_SNR_DB`; no solver run)."""
    if ctx.prep.noise.snr_db < SMOOTH_BELOW_SNR_DB:
        for sigma in SMOOTH_SIGMAS_PX:
            yield Candidate(smoothed(ctx.recon, sigma), ctx.focus.distance_mm, ctx.admm.tau, SMOOTH_UPSCALE)


def _smooth_tau(ctx: _Context) -> Iterator[Candidate]:
    """ADMM at the lowered weight at the focused distance, low-passed for the decoders (low
    light only). One solver run, which all its images share (:attr:`Rung.shared`)."""
    if ctx.prep.noise.snr_db < SMOOTH_BELOW_SNR_DB:
        solved = _solve(ctx, ctx.focus.distance_mm, ctx.admm.tau / TAU_FACTOR)
        for sigma in SMOOTH_TAU_SIGMAS_PX:
            yield dataclasses.replace(solved, image=smoothed(solved.image, sigma), upscale=SMOOTH_UPSCALE)


def other_peaks(
    focus: FocusResult,
    *,
    limit: int = MAX_PEAKS,
    separation: float = PEAK_SEPARATION,
    min_share: float | None = None,
) -> list[float]:
    """The evaluated focus curve's local maxima other than the found distance, best first;
    with ``min_share``, only those scoring at least that share of the found plane's score."""
    zs, scores = np.asarray(focus.distances_mm, float), np.asarray(focus.scores, float)
    z0 = focus.distance_mm
    n = len(scores)
    floor = -math.inf if min_share is None else min_share * float(scores[int(np.argmin(np.abs(zs - z0)))])
    found = []
    for i in range(n):
        if not (math.isfinite(scores[i]) and scores[i] >= floor):
            continue
        left = i == 0 or not scores[i - 1] > scores[i]
        right = i == n - 1 or not scores[i + 1] > scores[i]
        if left and right and abs(zs[i] - z0) > separation * z0:
            found.append((float(scores[i]), float(zs[i])))
    return [z for _, z in sorted(found, reverse=True)[:limit]]


def _peaks(ctx: _Context) -> Iterator[Candidate]:
    for z in other_peaks(ctx.focus):
        yield _solve(ctx, z, ctx.admm.tau / TAU_FACTOR)


def _neighbours(ctx: _Context) -> Iterator[Candidate]:
    z0 = ctx.focus.distance_mm
    lo, hi = ctx.prep.z_range_mm
    for offset in NEIGHBOUR_OFFSETS:
        z = z0 * (1.0 + offset)
        if lo <= z <= hi:
            yield _solve(ctx, z, ctx.admm.tau / TAU_FACTOR)


def _motion(ctx: _Context) -> Iterator[Candidate]:
    estimate = deblur.estimate_motion(ctx.recon)
    if estimate is None:
        return
    z = ctx.focus.distance_mm
    params = dataclasses.replace(
        ctx.admm,
        tau=ctx.admm.tau / deblur.TAU_FACTOR,
        iterations=ctx.admm.iterations * deblur.ITERATIONS_FACTOR,
    )
    start = np.ascontiguousarray(np.rot90(ctx.recon, 2))  # the solver's orientation
    for length_px, angle_deg in estimate.motions:
        x = deblur.reconstruct_deblurred(
            ctx.prep.normalised[0],
            ctx.prep.camera,
            distance_mm=z,
            length_px=length_px,
            angle_deg=angle_deg,
            params=params,
            x0=start,
        ).x
        yield Candidate(np.rot90(x, 2), z, params.tau, deblur.UPSCALE)


RUNGS: dict[str, Rung] = {
    r.name: r
    for r in (
        Rung("tau", 1, _tau),
        Rung("smooth", 0, _smooth),
        Rung("flatten", 0, _flatten),
        Rung("smooth-tau", 1, _smooth_tau, shared=True),
        Rung("backprop", 0, _backprop),
        Rung("contrast", 0, _contrast),
        Rung("peaks", 1, _peaks),
        Rung("neighbours", 1, _neighbours),
        Rung("motion", deblur.ITERATIONS_FACTOR, _motion),
    )
}


@dataclasses.dataclass(frozen=True)
class Attempt:
    """One rung's try: how long it took, how many images it offered, whether a confirmed
    code came of it and how (``confirmation``: ``"decoders"``, two decoders on one image, or
    ``"images"``, the same text on two of the ladder's images); ``unconfirmed`` counts texts
    one decoder alone read on one image."""

    rung: str
    ms: float
    images: int
    read: bool
    unconfirmed: int
    confirmation: str | None = None

    def record(self) -> RetryAttempt:
        """The attempt in the record's ``retry.attempts`` (pipeline.record.RetryAttempt)."""
        return RetryAttempt(
            rung=self.rung,
            ms=self.ms,
            images=self.images,
            read=self.read,
            unconfirmed=self.unconfirmed,
            confirmation=self.confirmation,
        )

    def to_dict(self) -> dict[str, Any]:
        return dump(self.record())


@dataclasses.dataclass
class RetryOutcome:
    """What the ladder did for a frame: the rung that read the codes (``None``: none did),
    the codes and the image and distance they were read at, each rung's attempt, and why
    it did not run (``skipped``) or stopped early (``stopped``)."""

    budget_ms: float
    solver_runs: int = 0
    rung: str | None = None
    codes: list[Code] = dataclasses.field(default_factory=list)
    image: FloatArray | None = dataclasses.field(default=None, repr=False)
    distance_mm: float | None = None
    attempts: list[Attempt] = dataclasses.field(default_factory=list)
    skipped: str | None = None
    stopped: str | None = None

    def record(self) -> Retry:
        """The record's ``retry`` (pipeline.record.Retry)."""
        return Retry(
            rung=self.rung,
            budget_ms=self.budget_ms if math.isfinite(self.budget_ms) else None,
            solver_runs=self.solver_runs,
            skipped=self.skipped,
            stopped=self.stopped,
            attempts=[a.record() for a in self.attempts],
        )

    def to_dict(self) -> dict[str, Any]:
        return dump(self.record())


def readers(decoders: tuple[str, ...]) -> tuple[str, ...]:
    """The ladder's decoders: the scan's, and zxing-cpp where installed, cheapest first."""
    names = set(decoders) | ({"zxing"} if zxing_available() else set())
    return tuple(n for n in READ_ORDER if n in names)


def read_confirmed(image: FloatArray, names: tuple[str, ...]) -> tuple[list[Code], list[Code]]:
    """Codes two decoders read on ``image`` (the others named in ``confirmed_by``), and the
    codes only one decoder read. Decoders run in ``names``' order; once one reads a text the
    rest only confirm, and they stop at the first agreement."""
    gray = np.ascontiguousarray(to_gray8(image))
    if gray.ndim != 2 or min(gray.shape) < 21:
        return [], []
    readers_of: dict[str, set[str]] = {}
    first: dict[str, Code] = {}
    for name in names:
        for code in DECODERS[name](gray):
            first.setdefault(code.text, code)
            readers_of.setdefault(code.text, set()).add(name)
        if first and all(len(r) >= 2 for r in readers_of.values()):
            break
    confirmed = [
        dataclasses.replace(first[t], confirmed_by=tuple(sorted(r - {first[t].decoder})))
        for t, r in readers_of.items()
        if len(r) >= 2
    ]
    lone = [first[t] for t, r in readers_of.items() if len(r) < 2]
    return confirmed, lone


def read_views(image: FloatArray, names: tuple[str, ...], upscale: int = 1) -> tuple[list[Code], list[Code]]:
    """:func:`read_confirmed` on ``image`` and, for ``upscale`` > 1, on the image enlarged
    that many times (bicubic; corners mapped back to ``image``'s pixels): small modules that
    a deblurred reconstruction leaves a few pixels wide read better enlarged. Both views are
    one image, so a text counts as confirmed only when two different decoders read it, on
    the same view or one on each."""
    confirmed, lone = read_confirmed(image, names)
    if upscale <= 1 or confirmed:
        return confirmed, lone
    gray = to_gray8(image)
    big = cv2.resize(gray, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
    more, more_lone = read_confirmed(big.astype(np.float32), names)

    def mapped(code: Code) -> Code:
        return dataclasses.replace(code, corners=tuple((x / upscale, y / upscale) for x, y in code.corners))

    first = {c.text: c for c in lone}
    if more:
        return [mapped(c) for c in more], [c for t, c in first.items() if t not in {m.text for m in more}]
    for code in map(mapped, more_lone):
        other = first.get(code.text)
        if other is None:
            first[code.text] = code
        elif other.decoder != code.decoder:
            confirmed.append(dataclasses.replace(other, confirmed_by=(code.decoder,)))
    done = {c.text for c in confirmed}
    return confirmed, [c for t, c in first.items() if t not in done]


def climb(
    prep: PreparedFrame,
    options: ScanOptions,
    *,
    focus: FocusResult,
    admm: ADMMParams,
    recon: FloatArray,
    solver_ms: float,
) -> RetryOutcome:
    """Try the options' rungs in order on a frame whose reconstruction ``recon`` (display
    orientation, made with ``admm`` at ``focus.distance_mm``) gave no code; ``solver_ms``
    is what that solver run took (the estimate of each further one)."""
    retry = options.retry
    out = RetryOutcome(budget_ms=retry.budget_ms)
    if focus.noise_explained:
        out.skipped = "noise-explained"
        return out
    if prep.noise.snr_db < MIN_SNR_DB:
        out.skipped = "blank"
        return out
    ctx = _Context(prep, focus, admm, recon)
    names = readers(options.decoders)
    start = time.perf_counter()

    def spent() -> float:
        return (time.perf_counter() - start) * 1e3

    seen: dict[str, Code] = {}  # texts one decoder alone read, on an earlier image
    for rung_name in retry.rungs:
        rung = RUNGS[rung_name]
        t0 = time.perf_counter()
        images = unconfirmed = 0
        found: list[Code] = []
        how = None
        candidates = rung.make(ctx)
        while True:
            cost = rung.cost(images)
            if cost and out.solver_runs + cost > retry.solver_runs:
                out.stopped = "solver-runs"  # the next rungs without a solver still run
                break
            if spent() + solver_ms * cost > retry.budget_ms or spent() >= retry.budget_ms:
                out.stopped = "budget"
                break
            candidate = next(candidates, None)
            if candidate is None:
                break
            images += 1
            out.solver_runs += cost
            found, lone = read_views(candidate.image, names, candidate.upscale)
            how = "decoders" if found else None
            again = [c for c in lone if c.text in seen]
            if not found and again:
                found, how = _confirmed_again(again, seen), "images"
            seen.update((c.text, c) for c in lone if c.text not in seen)
            unconfirmed += len(lone) - len(again)
            if found:
                out.rung, out.codes = rung_name, found
                out.image, out.distance_mm = candidate.image, candidate.distance_mm
                break
        if images:
            ms = round((time.perf_counter() - t0) * 1e3, 3)
            out.attempts.append(Attempt(rung_name, ms, images, bool(found), unconfirmed, how))
        if found or out.stopped == "budget":
            break
    if out.codes and out.stopped == "solver-runs":
        out.stopped = None
    return out


def _confirmed_again(codes: list[Code], seen: dict[str, Code]) -> list[Code]:
    """Codes read by one decoder on this image and by one on an earlier image of the
    ladder, with the earlier image's decoder among ``confirmed_by`` when it differs."""
    return [
        dataclasses.replace(c, confirmed_by=tuple(sorted({seen[c.text].decoder} - {c.decoder})))
        for c in codes
    ]
