"""The scan's record, declared once: what a scan of one frame reports.

The models here are the only declaration of the record's shape. The pipeline's results build
them (:meth:`pipeline.scan.ScanResult.record`, and the ``record`` method of each part it is
made of: :class:`pipeline.autofocus.FocusResult`, :class:`pipeline.noise.NoiseEstimate`,
:class:`pipeline.flicker.FlickerEstimate`, :class:`pipeline.retry.RetryOutcome`, the codes
of :mod:`pipeline.decode` and :mod:`pipeline.multicode`), so a field the pipeline fills and
the declaration lacks, or a value of the wrong type, fails where it is made; their
``to_dict()`` is :func:`dump` of that model, nothing shaped by hand. The shadow fit
(:class:`pipeline.refine.Refinement`) is read into :class:`DistanceRefinement` from its
``to_dict()`` (:func:`refinement`).

The service's models (``service/schema.py``) are these classes, imported, not copies: its
``Result`` extends :class:`ScanRecord` with the journal id, the frame, the live state and
the latency; ``ScanLine`` and ``BatchLine`` with where a frame came from. The JSON Schemas in
``docs/`` and ``/openapi.json`` are generated from them.

:func:`dump` leaves out the optional fields a scan did not set (a code's ``new`` and
``in_zone``, which only the service fills; ``backprop_codes`` unless asked for; ``retry``
unless the ladder ran; the focus ``curve`` where it was left out), so each record holds
exactly the keys it always held; the fields are declared in the order a record lists them.
Every model refuses fields it does not declare. Fields added after the first release of the
journal have defaults, so records journaled before them still read back.
"""

from __future__ import annotations

from typing import Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field

#: Where a result's ``distance_mm`` comes from: "refined" (this frame's shadow fit), "focus"
#: (this frame's focus search), "tracked" (an earlier frame's measurement of the same code, in
#: a live stream) or "none" (a blank frame: no measurement).
DistanceSource = Literal["refined", "focus", "tracked", "none"]
#: How a frame was scanned: "full" (:func:`pipeline.scan.scan`, and the live stream's full
#: path) or one of the live stream's cheaper paths (pipeline.live).
ScanPath = Literal["full", "blank", "tracked", "bp", "early"]
#: Where a code's focus comes from (pipeline.multicode.CodeFocus), and its distance
#: (pipeline.multicode.CodeDepth).
CodeFocusSource = Literal["region", "residual", "frame"]
CodeDistanceSource = Literal["refined", "focus"]
LivePath = ScanPath


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


def dump(record: BaseModel) -> dict[str, Any]:
    """``record`` as JSON-ready values (lists for tuples), the fields it was not given left out."""
    return record.model_dump(mode="json", exclude_unset=True)


class Code(_Record):
    """One decoded QR code; corners in the reconstruction's pixels (display orientation)."""

    text: str
    decoder: str = Field(description="the decoder that read it: zbar, wechat, opencv or zxing")
    corners: list[tuple[float, float]]
    confirmed_by: list[str] = Field(description="the other decoders that read the same text")
    # a frame measured per code (several codes, or one focused apart from the frame:
    # pipeline.multicode); null otherwise: the code is at the frame's distance_mm
    distance_mm: float | None = Field(None, description="this code's own distance; null: the frame's")
    distance_source: CodeDistanceSource | None = Field(
        None,
        description="refined: the code's shadow fit, the other codes' shadows removed; focus: its own focus",
    )
    focus: CodeFocus | None = Field(None, description="the code's own focus search")
    distance_refinement: DistanceRefinement | None = Field(
        None, description="the code's shadow fit (null when no fit was made)"
    )
    in_zone: bool | None = Field(
        None,
        description="within FZASCAN_ZONE_MM (always true without a zone), by the code's own distance "
        "where it has one; a code outside is never new; in a live frame of several codes whose own "
        "distances are still being measured, false (and not new) until they arrive",
    )
    new: bool | None = Field(
        None, description="not seen within the repeat window (service results only; never for a scan line)"
    )


class CodeFocus(_Record):
    """Where a code's own focus search put it (pipeline.multicode)."""

    distance_mm: float
    source: CodeFocusSource = Field(
        description="region: the sharpness of the code's region over the frame's back propagations; "
        "residual: the focus of the frame with the other codes' shadows removed, where the code was "
        "found; frame: the frame's own (a region too small to score)"
    )
    metric: str
    score: float | None = Field(
        description="the metric at that plane, normalised over the search's coarse grid (1: its sharpest)"
    )
    planes_evaluated: int


class FocusCurve(_Record):
    distance_mm: list[float]
    score: list[float | None]


class Focus(_Record):
    """The focus search: where it found the sharpest plane and how."""

    distance_mm: float
    strategy: str = Field(description="fast, fast-hint, fast->sweep, sweep, tracked or blank")
    metric: str
    planes_evaluated: int
    fallback: str | None
    noise_corrected: bool
    signal_excess: dict[str, float | None] | None = Field(
        description="per base metric, how far the focused plane's sharpness exceeds noise alone"
    )
    noise_explained: bool | None
    curve: FocusCurve | None = None


class Noise(_Record):
    sigma: float | None = Field(description="noise standard deviation, ADU")
    snr_db: float | None = Field(description="fringe signal over noise")
    method: str


class DistanceRefinement(_Record):
    """The fit of the decoded code's shadow to the frame (pipeline.refine)."""

    distance_mm: float
    start_mm: float
    evaluations: int
    correlation: float
    accepted: bool
    object: str
    object_scale: float


class _Reported(Protocol):
    def to_dict(self) -> dict[str, Any]: ...


def refinement(fit: _Reported | None) -> DistanceRefinement | None:
    """The record of a shadow fit (a :class:`pipeline.refine.Refinement`; ``None``: no fit),
    read from what the fit reports (pipeline.refine imports nothing of the record)."""
    return None if fit is None else DistanceRefinement(**fit.to_dict())


class Flicker(_Record):
    """The rolling-shutter flicker divided out of the frame (pipeline.flicker)."""

    depth: float = Field(description="the fundamental's amplitude relative to the mean row (0.1: 0.9-1.1)")
    period_rows: float = Field(description="the bands' period in sensor rows")
    phase_rad: float = Field(
        description="the fundamental's phase at sensor row 0 (A sin(2 pi y / P + phase))"
    )
    harmonics: list[float] = Field(
        description="amplitudes of harmonics 2, 3, ... relative to the fundamental"
    )
    peak_to_peak: float = Field(description="the range of the row gain that was divided out")
    mains_hz: float | None = Field(
        description="the mains frequency the period matches; null: line time unknown"
    )
    null_depth: float = Field(description="the amplitude the scene alone reaches (its column means)")


class Quality(_Record):
    noise: Noise
    admm_status: str | None = Field(description="the solver's stopping reason; null when ADMM did not run")
    admm_iterations: int
    tau: float
    warm_start: bool
    objective: float | None
    primal_residual: float | None
    dual_residual: float | None
    fringe_rms: float
    distance_refinement: DistanceRefinement | None
    flicker: Flicker | None = Field(None, description="the flicker divided out; null: none found")


class RetryAttempt(_Record):
    rung: str
    ms: float
    images: int = Field(description="images the rung offered the decoders")
    read: bool = Field(description="whether two decoders agreed on a code in one of them")
    unconfirmed: int = Field(description="texts a single decoder read, not returned")
    confirmation: str | None = Field(
        None, description="decoders: two decoders on one image; images: the same text on two images"
    )


class Retry(_Record):
    """The retry ladder (pipeline.retry), present when the focused reconstruction read nothing."""

    rung: str | None = Field(description="the rung whose image gave the codes; null: none did")
    budget_ms: float | None = Field(description="the ladder's wall-time cap; null: none")
    solver_runs: int = Field(description="ADMM runs the ladder made")
    skipped: str | None = Field(description="why the ladder did not run (noise-explained, blank)")
    stopped: str | None = Field(
        description="why it stopped before its last rung: budget (wall time) or solver-runs"
    )
    attempts: list[RetryAttempt]


class ScanRecord(_Record):
    """What one frame's scan found (pipeline.scan.ScanResult.to_dict)."""

    distance_mm: float = Field(description="the object distance; see distance_source")
    distance_source: DistanceSource = Field(
        "focus",
        description="refined: this frame's shadow fit; focus: this frame's focus search; "
        "tracked: an earlier frame's measurement of the same code; none: no measurement "
        "(a blank frame)",
    )
    distance_uncertainty_mm: float | None = Field(
        None,
        description="the standard uncertainty of distance_mm: refined, the shadow fit's own (noise, "
        "model error and the grid's scale, from the fit's linearisation); focus, a conservative bound (a share of the "
        "distance, wider at low light, widened to the focus curve's comparable peaks and to where a "
        "fit that was not accepted ended, quality.distance_refinement); tracked, the track's; "
        "null: no measurement (a blank frame)",
    )
    path: LivePath = Field("full", description="how the frame was scanned (pipeline.live)")
    codes: list[Code]
    focus: Focus
    quality: Quality
    binning: int = Field(description="frame pixels per scanned pixel along a side")
    window: tuple[int, int, int, int] = Field(description="(row, col, rows, cols) scanned, binned pixels")
    timings_ms: dict[str, float] = Field(description="per stage, and total")
    backprop_codes: list[Code] | None = Field(
        None, description="codes read on the back propagation, if asked"
    )
    retry: Retry | None = Field(None, description="the retry ladder, when the focus decoded nothing")
