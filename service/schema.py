"""The service's outputs, built on the scan's record, which is declared once, in
:mod:`pipeline.record`.

What a scan of one frame reports (:class:`ScanRecord` and its parts: :class:`Code`,
:class:`Focus`, :class:`Quality`, :class:`Noise`, :class:`Flicker`, :class:`Retry`,
:class:`CodeFocus`, :class:`DistanceRefinement`, ...) is the pipeline's declaration, imported
and re-exported here: ``service.schema.ScanRecord`` *is* ``pipeline.record.ScanRecord``, and
the pipeline's results build it (:meth:`pipeline.scan.ScanResult.record`). This module adds
only what the service itself publishes: for a frame of its camera a :class:`Result` (the
scan plus the journal id, the frame, its latency and the live state), which
:func:`service.worker.record.build_record` shapes and the worker validates before it
journals it; REST answers are :class:`Result`s (``response_model``), so ``/openapi.json``
documents them; the websocket, server-sent events and NATS send the journaled record
unchanged. ``fzascan scan --json`` prints a :class:`ScanLine` per file (:func:`scan_line`,
which the CLI and ``fzascan batch`` share), ``fzascan batch`` a :class:`BatchLine`; NATS
carries a :class:`FleetMessage`, ``/health`` answers a :class:`Health`, and every refusal's
body is an :class:`Error`.

Every model refuses fields it does not declare, so a field added to the record without being
declared fails where it is made. The JSON Schemas in ``docs/`` (``result``, ``scan-line``,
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

# the scan's record is the pipeline's (pipeline.record); these names are that declaration,
# re-exported, so service.schema.X is the same class as pipeline.record.X
from fzascan.pipeline.record import (
    Code,
    CodeDistanceSource,
    CodeFocus,
    CodeFocusSource,
    DistanceRefinement,
    DistanceSource,
    Flicker,
    Focus,
    FocusCurve,
    LivePath,
    Noise,
    Quality,
    Retry,
    RetryAttempt,
    ScanPath,
    ScanRecord,
)

__all__ = [
    "SCHEMAS",
    "BatchFailure",
    "BatchLine",
    "BatchOutput",
    "Code",
    "CodeDistanceSource",
    "CodeFocus",
    "CodeFocusSource",
    "DistanceRefinement",
    "DistanceSource",
    "DriverHealth",
    "Error",
    "ExposureHealth",
    "FleetHealth",
    "FleetMessage",
    "Flicker",
    "Focus",
    "FocusCurve",
    "FrameInfo",
    "Health",
    "LiveInfo",
    "LivePath",
    "Noise",
    "Quality",
    "Result",
    "ResultPage",
    "RetentionHealth",
    "Retry",
    "RetryAttempt",
    "ScanLine",
    "ScanPath",
    "ScanRecord",
    "UploadsHealth",
    "WorkerHealth",
    "WorkerState",
    "dump",
    "json_schema",
    "main",
    "result_schema",
    "scan_line",
    "schema_path",
]

DOCS = Path(__file__).resolve().parents[1] / "docs"


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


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
