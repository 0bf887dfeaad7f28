"""The published result record, declared once.

What a scan of one frame reports (:class:`ScanRecord`, the pipeline's
:meth:`pipeline.scan.ScanResult.to_dict`) and what the service publishes for a frame of its
camera (:class:`Result`: the scan plus the journal id, the frame, its latency and the live
state). The worker validates every record against :class:`Result` before it journals it;
REST answers are :class:`Result`s (``response_model``), so ``/openapi.json`` documents them;
the websocket, server-sent events and NATS send the journaled record unchanged.
``fzascan scan --json`` prints a :class:`ScanLine` per file (:func:`scan_line`, which the
CLI and ``fzascan batch`` share), ``fzascan batch`` a :class:`BatchLine`; NATS carries a
:class:`FleetMessage`, ``/health`` answers a :class:`Health`, and every refusal's body is an
:class:`Error`.

Every model refuses fields it does not declare, so a field added to the record without being
declared here fails the tests. The JSON Schemas in ``docs/`` (``result``, ``scan-line``,
``batch-line``, ``fleet-message``, ``health``: :data:`SCHEMAS`) are generated from these
models (``python -m fzascan.service.schema --write``) and a test fails when a file and the
code disagree.

Fields added after the first release of the journal (the live scanning fields) have
defaults, so records journaled before them still read back.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, RootModel

from fzascan.pipeline.multicode import CodeDistanceSource, CodeFocusSource
from fzascan.pipeline.scan import DistanceSource, ScanPath

DOCS = Path(__file__).resolve().parents[1] / "docs"


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Code(_Record):
    """One decoded QR code; corners in the reconstruction's pixels (display orientation)."""

    text: str
    decoder: str = Field(description="the decoder that read it: zbar, wechat, opencv or zxing")
    corners: list[tuple[float, float]]
    confirmed_by: list[str] = Field(description="the other decoders that read the same text")
    new: bool | None = Field(
        None, description="not seen within the repeat window (service results only; never for a scan line)"
    )
    in_zone: bool | None = Field(
        None,
        description="within FZASCAN_ZONE_MM (always true without a zone), by the code's own distance "
        "where it has one; a code outside is never new; in a live frame of several codes whose own "
        "distances are still being measured, false (and not new) until they arrive",
    )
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


# the pipeline's own types: one declaration of what a distance stems from and how a frame was scanned
LivePath = ScanPath


class ScanRecord(_Record):
    """What one frame's scan found (pipeline.scan.ScanResult.to_dict)."""

    distance_mm: float = Field(description="the object distance; see distance_source")
    distance_uncertainty_mm: float | None = Field(
        None,
        description="the standard uncertainty of distance_mm: refined, the shadow fit's own (noise, "
        "model error and the grid's scale, from the fit's linearisation); focus, a conservative bound (a share of the "
        "distance, wider at low light, widened to the focus curve's comparable peaks and to where a "
        "fit that was not accepted ended, quality.distance_refinement); tracked, the track's; "
        "null: no measurement (a blank frame)",
    )
    distance_source: DistanceSource = Field(
        "focus",
        description="refined: this frame's shadow fit; focus: this frame's focus search; "
        "tracked: an earlier frame's measurement of the same code; none: no measurement "
        "(a blank frame)",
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


class ScanLine(ScanRecord):
    """A line of ``fzascan scan --json``."""

    file: str


class BatchLine(ScanLine):
    """A line of ``fzascan batch``: the scan line, and where the frame came from."""

    recording: str | None = None
    frame_index: int | None = None


class BatchFailure(_Record):
    """A line of ``fzascan batch`` for a frame that gave no scan: why, and where it came from."""

    file: str
    recording: str | None
    frame_index: int | None
    error: str = Field(description="what failed: the frame file, the scan, or the task on its worker")


class BatchOutput(RootModel[BatchLine | BatchFailure]):
    """A line of ``fzascan batch``: a :class:`BatchLine`, or a :class:`BatchFailure`."""


class FrameInfo(_Record):
    sequence: int
    camera_id: str
    pixel_format: str
    exposure_us: float | None
    gain_db: float | None
    captured_s: float | None = Field(
        None, description="wall clock (Unix seconds) when the driver delivered it"
    )


class LiveInfo(_Record):
    path: LivePath = "full"
    focus_hint_mm: float | None = Field(description="the distance the focus search started near")
    warm_start: bool
    accumulated_frames: int | None = None
    motion: float | None = None
    accumulation_reset: str | None = None


class Result(ScanRecord):
    """A result the service published for one frame of its camera."""

    id: int | None = Field(None, description="journal id, monotonic; null only if journaling failed")
    created_s: float | None = Field(None, description="wall clock when it was journaled")
    frame: FrameInfo
    live: LiveInfo
    latency_ms: float | None = Field(None, description="from the frame's capture to its journal write")
    truth: dict[str, Any] | None = Field(None, description="a recording's ground truth, when it has one")


class ResultPage(_Record):
    results: list[Result]
    last_id: int


class FleetMessage(Result):
    """The message :mod:`service.fleet` publishes to NATS JetStream for each journaled result:
    the journaled record itself (its ``id`` and ``created_s`` always set), with the header
    ``Nats-Msg-Id: <installation id>:<id>``."""

    id: int = Field(description="journal id, monotonic")
    created_s: float = Field(description="wall clock when it was journaled")


class Error(_Record):
    """Every refusal's body: 4xx and 5xx answers carry what was wrong, in one sentence."""

    error: str


# -- /health ---------------------------------------------------------------------------------
WorkerState = Literal["starting", "running", "degraded", "ended", "stopped"]


class DriverHealth(_Record):
    """The camera driver's counters (drivers.base.DriverStats) and its id."""

    id: str
    gone: bool = Field(description="the camera disappeared and is not coming back")
    delivered: int
    dropped: int
    incomplete: int
    timeouts: int
    disconnects: int
    reconnects: int
    completed: int
    failed: int
    underruns: int
    starved: int
    unpack_ms: float | None
    link_mbps: float | None
    fps: float
    last_error: str | None


class WorkerHealth(_Record):
    state: WorkerState
    frames_captured: int
    frames_dropped: int
    frames_scanned: int
    scan_errors: int
    schema_errors: int
    journal_errors: int
    last_error: str | None
    lag_s: float | None = Field(description="from the last scanned frame's capture to its result")
    last_scan_ms: float | None
    paths: dict[str, int] = Field(description="frames scanned per live path")
    refinements: int
    refinements_dropped: int
    since_last_result_s: float | None


class ExposureHealth(_Record):
    """The exposure loop (service.exposure); a source that cannot be re-exposed (a replay)
    has only ``mode`` and ``state`` (``off``)."""

    mode: Literal["auto", "manual", "camera"]
    state: Literal["settling", "settled", "limited", "error", "off"]
    problem: str | None = None
    exposure_us: float | None = None
    gain_db: float | None = None
    accumulate_frames: int | None = None
    level: float | None = None
    clipped_fraction: float | None = None
    flicker_hz: float | None = None
    pending: bool | None = None
    frames: int | None = None
    requests: int | None = None


class UploadsHealth(_Record):
    workers: int
    capacity: int
    in_flight: int
    scheduled: int
    refused_busy: int
    timed_out: int
    abandoned: int
    timeout_s: float


class RetentionHealth(_Record):
    max_age_days: float | None
    max_mb: float | None
    interval_s: float
    passes: int
    deleted_by_age: int
    deleted_by_size: int
    rows: int | None
    oldest_age_s: float | None
    data_mb: float | None
    last_error: str | None


class FleetHealth(_Record):
    """The NATS JetStream publisher (service.fleet)."""

    state: Literal["starting", "connecting", "connected", "disconnected", "error", "stopped"]
    server: str | None
    stream: str
    subject: str
    cursor: int = Field(description="the last result id JetStream acknowledged")
    lag_results: int
    lag_s: float | None
    published: int
    duplicates: int
    rejected: int
    errors: int
    reconnects: int
    last_error: str | None
    since_last_ack_s: float | None


class Health(_Record):
    """``GET /health``: ``status`` is ``starting``, ``ok``, ``degraded`` (with ``problems``) or
    the worker's state when it is not running."""

    status: Literal["starting", "ok", "degraded", "ended", "stopped"]
    problems: list[str]
    driver: DriverHealth
    worker: WorkerHealth
    exposure: ExposureHealth
    uploads: UploadsHealth
    retention: RetentionHealth
    clients: int = Field(description="streaming clients connected")
    client_overflows: int
    last_result_id: int = Field(description="the id of the last result journaled (0: none yet)")
    fleet: FleetHealth | None = Field(description="the NATS publisher; null: none configured")


def scan_line(file: str, result: Any) -> dict[str, Any]:
    """The :class:`ScanLine` of ``file`` scanned as ``result`` (a :class:`pipeline.scan.ScanResult`):
    ``fzascan scan --json`` prints it, ``fzascan batch`` extends it to a :class:`BatchLine`."""
    return {"file": file, **result.to_dict(include_curve=False)}


#: every machine-readable output, by the name of its JSON Schema in ``docs/``
#: (``docs/<name>.schema.json``)
SCHEMAS: dict[str, type[BaseModel]] = {
    "result": Result,  # REST, the websocket and server-sent events
    "scan-line": ScanLine,  # fzascan scan --json
    "batch-line": BatchOutput,  # fzascan batch
    "fleet-message": FleetMessage,  # NATS JetStream
    "health": Health,  # GET /health
}


def schema_path(name: str) -> Path:
    return DOCS / f"{name}.schema.json"


def json_schema(name: str) -> dict[str, Any]:
    """The JSON Schema of the output ``name`` (a key of :data:`SCHEMAS`)."""
    model = SCHEMAS[name]
    schema = model.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


def result_schema() -> dict[str, Any]:
    """The JSON Schema of :class:`Result` (the record every stream and endpoint sends)."""
    return json_schema("result")


def dump(schema: dict[str, Any]) -> str:
    """A JSON Schema as the files in ``docs/`` hold it."""
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m fzascan.service.schema",
        description="the JSON Schemas of fzascan's machine-readable outputs",
    )
    parser.add_argument(
        "name", nargs="?", choices=sorted(SCHEMAS), default="result", help="the schema to print"
    )
    parser.add_argument(
        "--write", action="store_true", help=f"write every schema to {DOCS}/<name>.schema.json"
    )
    args = parser.parse_args(argv)
    if args.write:
        for name in SCHEMAS:
            schema_path(name).write_text(dump(json_schema(name)))
    else:
        sys.stdout.write(dump(json_schema(args.name)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
