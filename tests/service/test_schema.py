"""The declared outputs (service/schema.py, on the scan's record of pipeline/record.py): the
scan's record is declared once, in the pipeline, and the service's models are those classes;
every surface sends what it declares, and the JSON Schemas in docs/ are the code's and hold
for what each command really writes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import jsonschema
import pydantic
import pytest

from fzascan.cli import main
from fzascan.drivers.base import Frame
from fzascan.pipeline import record as pipeline_record
from fzascan.pipeline.live import LiveOptions, scan_live
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.service import schema
from fzascan.service.batch import FrameTask, scan_task
from fzascan.service.schema import (
    SCHEMAS,
    BatchLine,
    BatchOutput,
    FleetMessage,
    Health,
    Result,
    ScanLine,
    ScanRecord,
    dump,
    json_schema,
    scan_line,
    schema_path,
)
from fzascan.service.worker import Captured, Taken, build_record
from tests.conftest import qr_frame
from tests.service.conftest import PAYLOADS, health, live, settings_for, wait_for
from tests.service.test_cli import SAMPLE
from tests.service.test_fleet import broker, done, fleet_settings, stream_messages  # noqa: F401 (a fixture)
from tests.service.test_service import collect

ROOT = Path(__file__).resolve().parents[2]


def validator(name: str) -> jsonschema.protocols.Validator:
    """A validator of the JSON Schema in ``docs/<name>.schema.json``, as a client reads it."""
    schema = json.loads(schema_path(name).read_text())
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def valid(name: str, documents: list) -> None:
    """Every document valid against the published schema ``name``; at least one given."""
    assert documents
    check = validator(name)
    for doc in documents:
        errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in check.iter_errors(doc)]
        assert not errors, errors[:5]


@pytest.mark.parametrize("name", sorted(SCHEMAS))
def test_each_schema_file_in_docs_is_the_code_s(name):
    """Regenerate with ``python -m fzascan.service.schema --write`` after changing a model."""
    assert schema_path(name).read_text() == dump(json_schema(name))


def models(module: object) -> dict[str, type[pydantic.BaseModel]]:
    """The project's public pydantic models a module holds (its own or imported), by name."""
    return {
        name: value
        for name, value in vars(module).items()
        if isinstance(value, type)
        and issubclass(value, pydantic.BaseModel)
        and value.__module__.startswith("fzascan.")
        and not name.startswith("_")
    }


def test_the_service_s_scan_record_is_the_pipeline_s_not_a_copy():
    declared = models(pipeline_record)
    assert {
        "ScanRecord",
        "Code",
        "CodeFocus",
        "Focus",
        "FocusCurve",
        "Quality",
        "Noise",
        "Flicker",
        "DistanceRefinement",
        "Retry",
        "RetryAttempt",
    } <= set(declared)
    for name, model in declared.items():
        assert getattr(schema, name) is model, name  # the same class, re-exported
        assert model.__module__ == pipeline_record.__name__
    for name in ("DistanceSource", "ScanPath", "LivePath", "CodeFocusSource", "CodeDistanceSource"):
        assert getattr(schema, name) is getattr(pipeline_record, name), name
    # the service declares only its extensions: none of its own models is one of the scan's
    own = {n for n, m in models(schema).items() if m.__module__ == schema.__name__}
    assert own and not own & set(declared)
    for extension in (Result, ScanLine, BatchLine, FleetMessage):
        assert issubclass(extension, pipeline_record.ScanRecord)
    assert set(Result.model_fields) - set(ScanRecord.model_fields) == {
        "id",
        "created_s",
        "frame",
        "live",
        "latency_ms",
        "truth",
    }


def exactly(out: dict, model: type[pydantic.BaseModel]) -> None:
    """``out`` is valid for ``model`` and holds exactly what the model reads back: the same
    keys with the same values."""
    assert pipeline_record.dump(model.model_validate(out)) == out


def test_the_one_declaration_validates_real_outputs():
    camera = PRESETS["paper-sim"]
    pixels = qr_frame(250.0, 2, "M", "one declaration")
    options = ScanOptions(keep_images=False)
    # a scan of a simulated frame, and its scan line
    result = scan(pixels, camera, options)
    assert [c.text for c in result.codes] == ["one declaration"]
    out = result.to_dict()
    exactly(out, ScanRecord)
    assert json.dumps(pipeline_record.dump(ScanRecord.model_validate(out))) == json.dumps(
        out
    )  # and its order
    line = scan_line("frame.png", result)
    exactly(line, ScanLine)
    valid("scan-line", [line])
    # a live record: the live scan of the frame, as the worker builds and journals it
    scanned = scan_live(pixels, camera, options, live=LiveOptions(), track=None, moved=True).result
    frame = Frame(
        pixels, 7, 7.0, "unit", "Mono16", exposure_us=900.0, gain_db=3.0, truth={"distance_mm": 250.0}
    )
    taken = Taken(0, Captured(frame, 1000.5, 20.0), None, options)
    codes = len(scanned.codes)
    live_record = build_record(
        result=scanned, taken=taken, in_zone=[True] * codes, new=[True] * codes, latency_ms=12.5
    )
    assert codes and live_record["codes"][0]["new"] is True
    exactly(live_record, Result)
    valid("result", [live_record])
    # a batch line, as a batch worker makes it
    batch_line = scan_task(FrameTask(str(SAMPLE), str(SAMPLE), camera, "rec", 3), options)
    assert batch_line["codes"] and batch_line["frame_index"] == 3
    exactly(batch_line, BatchLine)
    valid("batch-line", [batch_line])


def test_the_schemas_tell_the_outputs_apart():
    """A positive control for the validations below: each schema refuses what it does not declare."""
    line = {"file": "x.png", "error": "no such file", "recording": None, "frame_index": None}
    valid("batch-line", [line])
    with pytest.raises(AssertionError):
        valid("batch-line", [{**line, "id": 3}])
    with pytest.raises(AssertionError):
        valid("result", [minimal_record() | {"distance_source": "guessed"}])
    with pytest.raises(AssertionError):
        valid("scan-line", [minimal_record()])  # a service result is not a scan line
    with pytest.raises(AssertionError):
        valid("fleet-message", [minimal_record()])  # a published message has its id


def minimal_record() -> dict:
    """The smallest record a first-release journal could hold (no live-scanning fields)."""
    return json.loads(
        '{"distance_mm": 200.0, "codes": [], "binning": 1, "window": [0, 0, 8, 8], "timings_ms": {},'
        ' "focus": {"distance_mm": 200.0, "strategy": "fast", "metric": "wtn", "planes_evaluated": 3,'
        ' "fallback": null, "noise_corrected": false, "signal_excess": null, "noise_explained": null},'
        ' "quality": {"noise": {"sigma": 1.0, "snr_db": 20.0, "method": "spectrum"}, "admm_status": null,'
        ' "admm_iterations": 0, "tau": 0.3, "warm_start": false, "objective": null, "primal_residual": null,'
        ' "dual_residual": null, "fringe_rms": 1.0, "distance_refinement": null},'
        ' "frame": {"sequence": 0, "camera_id": "c", "pixel_format": "Mono16", "exposure_us": null,'
        ' "gain_db": null}, "live": {"focus_hint_mm": null, "warm_start": false}}'
    )


def test_a_field_nobody_declared_is_refused():
    record = minimal_record()
    Result.model_validate(record)  # a record of the first release (no live fields) still reads
    valid("result", [record])
    with pytest.raises(pydantic.ValidationError, match="surprise"):
        Result.model_validate({**record, "surprise": 1})
    with pytest.raises(pydantic.ValidationError):
        Result.model_validate({**record, "distance_source": "guessed"})


def test_every_surface_sends_the_declared_record(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=4.0, replay_lossless=True)) as server:
        ws = collect(server, len(PAYLOADS))
        wait_for(lambda: health(server)["last_result_id"] >= len(PAYLOADS))
        page = httpx.get(server.url + "/results?after=0&limit=100").json()
        latest = httpx.get(server.url + "/results/latest").json()
        one = httpx.get(server.url + "/results/2").json()
        sse = []
        with httpx.stream("GET", server.url + "/events?after=0", timeout=10) as resp:
            for line in resp.iter_lines():
                if line.startswith("data: "):
                    sse.append(json.loads(line[6:]))
                if len(sse) == len(PAYLOADS):
                    break
        upload = httpx.post(
            server.url + "/scan",
            content=SAMPLE.read_bytes(),
            headers={"content-type": "image/png"},
            timeout=60,
        )
        focus = httpx.get(server.url + "/focus/latest").json()
        openapi = httpx.get(server.url + "/openapi.json").json()
        h = health(server)
    records = [*ws, *page["results"], latest, one, *sse]
    for record in records:
        Result.model_validate(record)
    valid("result", records)
    Health.model_validate(h)
    valid("health", [h])
    assert upload.status_code == 200, upload.text
    scanned = ScanRecord.model_validate(upload.json())
    assert scanned.codes and scanned.distance_source == "refined"
    assert [r["id"] for r in ws] == [r["id"] for r in sse] == list(range(1, len(PAYLOADS) + 1))
    assert h["worker"]["schema_errors"] == 0 and h["fleet"] is None
    # the websocket and SSE send the journaled record itself; REST the same, as declared
    assert ws[1]["codes"] == one["codes"] and ws[1]["frame"] == one["frame"]
    assert focus["planes_evaluated"] >= 1 and focus["curve"]["distance_mm"]
    schemas = openapi["components"]["schemas"]
    assert {
        "Result",
        "ResultPage",
        "Code",
        "Focus",
        "Quality",
        "FrameInfo",
        "LiveInfo",
        "Health",
        "Error",
    } <= set(schemas)
    paths = openapi["paths"]
    ok = paths["/results/{result_id}"]["get"]["responses"]["200"]["content"]["application/json"]
    assert ok["schema"]["$ref"].endswith("/Result")
    for path, answer in (("/health", "Health"), ("/focus/latest", "Focus")):
        ok = paths[path]["get"]["responses"]["200"]["content"]["application/json"]
        assert ok["schema"]["$ref"].endswith(f"/{answer}")


def test_scan_lines_are_declared_too(capsys):
    assert main(["scan", str(SAMPLE), "--json"]) == 0
    line = json.loads(capsys.readouterr().out)
    ScanLine.model_validate(line)
    valid("scan-line", [line])
    BatchLine.model_validate({**line, "recording": None, "frame_index": None})
    with pytest.raises(pydantic.ValidationError):
        ScanLine.model_validate({**line, "id": 3})  # a scan line is not a service result
    assert line["codes"] and "sequence" not in line


def test_batch_lines_are_declared(recording, tmp_path):
    out = tmp_path / "lines.jsonl"
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n....")
    sources = [str(recording / "000000.png"), str(SAMPLE), str(corrupt)]
    run = subprocess.run(
        [sys.executable, "-m", "fzascan.cli", "batch", *sources, "--out", str(out), "--workers", "1"],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=ROOT,
        check=False,
    )
    assert run.returncode == 2, run.stderr  # the corrupt frame failed; the batch went on
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert len(lines) == len(sources)
    valid("batch-line", lines)
    for line in lines:
        BatchOutput.model_validate(line)
    assert [("error" in line) for line in lines] == [False, False, True]
    assert lines[0]["codes"] and lines[1]["codes"]


def test_fleet_messages_and_the_fleet_s_health_are_declared(recording, tmp_path, broker):  # noqa: F811
    with live(fleet_settings(recording, tmp_path, broker.url)) as server:
        h = wait_for(lambda: done(server, len(PAYLOADS)), timeout=90)
    stored = stream_messages(broker.url)
    messages = [record for _, _, record in stored]
    assert [m["id"] for m in messages] == list(range(1, len(PAYLOADS) + 1))
    valid("fleet-message", messages)
    valid("health", [h])
    assert h["fleet"]["state"] == "connected" and h["fleet"]["published"] == len(PAYLOADS)
