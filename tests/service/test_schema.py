"""The declared result record (service/schema.py): every surface sends what it declares."""

from __future__ import annotations

import json

import httpx
import pydantic
import pytest

from fzascan.cli import main
from fzascan.service.schema import SCHEMA_PATH, BatchLine, Result, ScanLine, ScanRecord, _dump, result_schema
from tests.service.conftest import PAYLOADS, health, live, settings_for, wait_for
from tests.service.test_cli import SAMPLE
from tests.service.test_service import collect


def test_the_schema_file_in_docs_is_the_code_s():
    """Regenerate with ``python -m fzascan.service.schema --write`` after changing the record."""
    assert SCHEMA_PATH.read_text() == _dump(result_schema())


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
        openapi = httpx.get(server.url + "/openapi.json").json()
        h = health(server)
    for record in [*ws, *page["results"], latest, one, *sse]:
        Result.model_validate(record)
    assert upload.status_code == 200, upload.text
    scanned = ScanRecord.model_validate(upload.json())
    assert scanned.codes and scanned.distance_source == "refined"
    assert [r["id"] for r in ws] == [r["id"] for r in sse] == list(range(1, len(PAYLOADS) + 1))
    assert h["worker"]["schema_errors"] == 0
    # the websocket and SSE send the journaled record itself; REST the same, as declared
    assert ws[1]["codes"] == one["codes"] and ws[1]["frame"] == one["frame"]
    schemas = openapi["components"]["schemas"]
    assert {"Result", "ResultPage", "Code", "Focus", "Quality", "FrameInfo", "LiveInfo"} <= set(schemas)
    ok = openapi["paths"]["/results/{result_id}"]["get"]["responses"]["200"]["content"]["application/json"]
    assert ok["schema"]["$ref"].endswith("/Result")


def test_scan_lines_are_declared_too(capsys):
    assert main(["scan", str(SAMPLE), "--json"]) == 0
    line = json.loads(capsys.readouterr().out)
    ScanLine.model_validate(line)
    BatchLine.model_validate({**line, "recording": None, "frame_index": None})
    with pytest.raises(pydantic.ValidationError):
        ScanLine.model_validate({**line, "id": 3})  # a scan line is not a service result
