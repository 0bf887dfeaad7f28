"""The scan's record, declared once (pipeline/record.py): what a scan reports is the dump of
the declaration's models, field for field and in their order, and a part the declaration
does not allow fails where the record is made."""

from __future__ import annotations

import dataclasses
import functools
import json
import math

import pydantic
import pytest

from fzascan.pipeline import multicode, record
from fzascan.pipeline import scan as scan_module
from fzascan.pipeline.decode import Code
from fzascan.pipeline.multicode import CodeDepth, CodeFocus
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.refine import Refinement
from fzascan.pipeline.retry import Attempt, RetryOutcome
from fzascan.pipeline.scan import ScanOptions, ScanResult, scan
from tests.conftest import qr_frame

CAM = PRESETS["paper-sim"]


@functools.lru_cache(maxsize=1)
def scanned() -> ScanResult:
    """A real scan of a simulated frame that reads its code and fits its shadow."""
    result = scan(qr_frame(250.0, 2, "M", "declared"), CAM, ScanOptions(keep_images=False, confirm=False))
    assert [c.text for c in result.codes] == ["declared"] and result.distance_source == "refined"
    return result


def read_back(out: dict, model: type[pydantic.BaseModel]) -> str:
    """``out`` validated by ``model`` and dumped again, as JSON (keys in their order)."""
    return json.dumps(record.dump(model.model_validate(out)))


def test_a_scan_s_record_is_the_dump_of_its_declaration():
    result = scanned()
    out = result.to_dict()
    built = result.record()
    assert isinstance(built, record.ScanRecord) and isinstance(built.quality, record.Quality)
    assert out == record.dump(built)
    # the declaration holds exactly the record: read back, it gives the same keys in the same
    # order with the same values
    assert read_back(out, record.ScanRecord) == json.dumps(out)
    # and declares its fields in the order a record lists them
    assert list(out) == [n for n in record.ScanRecord.model_fields if n in out]
    assert list(out["codes"][0]) == [n for n in record.Code.model_fields if n not in ("in_zone", "new")]
    assert list(out["quality"]) == list(record.Quality.model_fields)
    assert list(out["focus"]) == list(record.Focus.model_fields)
    assert out["window"] == list(result.window)  # JSON values: a list, not the tuple


def test_what_a_scan_did_not_set_is_not_in_its_record():
    result = scanned()
    assert result.retry is None and result.backprop_codes is None and result.quality.flicker is None
    out = result.to_dict(include_curve=False)
    assert "curve" not in out["focus"] and "curve" in result.to_dict()["focus"]
    assert "backprop_codes" not in out and "retry" not in out
    assert not {"in_zone", "new"} & set(out["codes"][0])  # the service's fields
    # the nulls a scan does report stay: a code at the frame's distance, no flicker
    assert out["codes"][0]["distance_mm"] is None and out["codes"][0]["focus"] is None
    assert out["quality"]["flicker"] is None


def test_the_optional_parts_are_recorded_where_a_scan_has_them():
    ladder = RetryOutcome(
        budget_ms=math.inf, solver_runs=1, rung="tau", attempts=[Attempt("tau", 12.5, 2, True, 1, "decoders")]
    )
    result = dataclasses.replace(scanned(), retry=ladder, backprop_codes=[Code("bp", "zbar", ((1, 2),) * 4)])
    out = result.to_dict()
    assert out["retry"] == {
        "rung": "tau",
        "budget_ms": None,  # no cap
        "solver_runs": 1,
        "skipped": None,
        "stopped": None,
        "attempts": [
            {
                "rung": "tau",
                "ms": 12.5,
                "images": 2,
                "read": True,
                "unconfirmed": 1,
                "confirmation": "decoders",
            }
        ],
    }
    (bp,) = out["backprop_codes"]
    assert bp["text"] == "bp" and bp["corners"][0] == [1.0, 2.0]
    assert bp["distance_mm"] is None and bp["distance_refinement"] is None  # at the frame's distance
    assert list(out)[-2:] == ["backprop_codes", "retry"]
    assert read_back(out, record.ScanRecord) == json.dumps(out)


def test_a_code_measured_on_its_own_records_its_distance():
    result = scanned()
    text = result.codes[0].text
    depth = CodeDepth(text, 180.0, "focus", CodeFocus(180.0, "region", "TOG", math.nan, 5), None)
    out = dataclasses.replace(result, code_depths={text: depth}).to_dict()
    (code,) = out["codes"]
    assert code["distance_mm"] == 180.0 and code["distance_source"] == "focus"
    assert code["focus"] == {
        "distance_mm": 180.0,
        "source": "region",
        "metric": "TOG",
        "score": None,  # not finite
        "planes_evaluated": 5,
    }
    assert code["distance_refinement"] is None


def test_the_pipeline_cannot_report_what_the_declaration_refuses():
    result = scanned()
    with pytest.raises(pydantic.ValidationError, match="path"):
        dataclasses.replace(result, path="sideways").to_dict()  # type: ignore[arg-type]
    with pytest.raises(pydantic.ValidationError, match="window"):
        dataclasses.replace(result, window=(0, 0, 8)).to_dict()  # type: ignore[arg-type]
    with pytest.raises(pydantic.ValidationError, match="surprise"):
        record.Noise(sigma=1.0, snr_db=20.0, method="spectrum", surprise=1)  # type: ignore[call-arg]


def test_the_shadow_fit_is_read_through_the_declaration(monkeypatch):
    result = scanned()
    fit = result.quality.distance_refinement
    assert isinstance(fit, Refinement) and fit.accepted
    assert result.to_dict()["quality"]["distance_refinement"] == fit.to_dict()
    reported = Refinement.to_dict
    monkeypatch.setattr(Refinement, "to_dict", lambda self: {**reported(self), "undeclared": 1})
    with pytest.raises(pydantic.ValidationError, match="undeclared"):
        result.to_dict()


def test_the_pipeline_s_fixed_sets_of_strings_are_the_declaration_s():
    assert scan_module.DistanceSource is record.DistanceSource
    assert scan_module.ScanPath is record.ScanPath is record.LivePath
    assert multicode.CodeFocusSource is record.CodeFocusSource
    assert multicode.CodeDistanceSource is record.CodeDistanceSource
