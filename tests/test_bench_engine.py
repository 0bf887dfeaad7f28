"""The benchmark's frames on ``fzascan batch``'s engine (a real Dask LocalCluster of two
single-threaded worker processes, on loopback) give what the serial path gives: the same
codes, the same distances."""

from __future__ import annotations

import dataclasses
import io
import json
import threading
from typing import Any

import pytest

from fzascan.bench import run as bench_run
from fzascan.bench.common import make_scene
from fzascan.bench.core import core_frame
from fzascan.bench.engine import Engine, Progress
from fzascan.bench.registry import Context, Protocol
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import render

pytest.importorskip("distributed")

FRAMES = [(1, "L", 170, 5), (3, "Q", 260, 5), (6, "H", 340, 5)]


def scan_codes(item: tuple[int, str, int, int]) -> dict[str, Any]:
    """The product scan of one frame: its codes, distances and binning (no times)."""
    version, ecc, z, seed = item
    frame, _ = render(make_scene("paper-sim", float(z), version, ecc, 200.0, seed)[0])
    r = scan(frame, PRESETS["paper-sim"], ScanOptions(keep_images=False))
    return {
        "codes": [c.text for c in r.codes],
        "distance_mm": r.distance_mm,
        "focus_mm": r.focus.distance_mm,
        "planes": r.focus.planes_evaluated,
    }


def _without_times(row: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in row.items() if k not in ("scan_ms", "timings_ms")}


def test_engine_results_equal_the_serial_scan():
    serial = Engine(serial=True).map(scan_codes, FRAMES)
    core_serial = Engine(serial=True).map(core_frame, FRAMES)
    stream = io.StringIO()
    with Engine(workers=2) as engine:
        parallel = engine.map(scan_codes, FRAMES, Progress("t", len(FRAMES), "frame", stream))
        core_parallel = engine.map(core_frame, FRAMES)
        assert engine.start_s > 0 and "2 single-threaded" in engine.description
    assert all(row["codes"] for row in serial), serial  # the frames decode: the comparison means something
    assert parallel == serial  # same codes, same distances, in input order
    assert [_without_times(r) for r in core_parallel] == [_without_times(r) for r in core_serial]
    assert stream.getvalue().splitlines()[-1].startswith("t: 3/3 frames")


def test_engine_refuses_no_workers():
    with pytest.raises(ValueError, match="at least 1"):
        Engine(workers=0)


def _square(x: int) -> int:
    return x * x


def _toy(name: str, values: list[int], engine: bool = True) -> Protocol:
    """A protocol whose run squares ``values`` on the engine (or, ``engine`` False, here)."""

    def run(ctx: Context, size: Any) -> dict[str, Any]:
        if not engine:
            return {"squares": [_square(v) for v in values], "threads": threading.active_count()}
        return {"squares": ctx.map(_square, values), "thread": threading.current_thread().name}

    @dataclasses.dataclass(frozen=True)
    class Size:
        frames: int = len(values)

    return Protocol(name, "toy", run, lambda section: [f"## {name}", ""], Size(), Size(), engine=engine)


def test_the_engines_protocols_run_at_once_each_counted_alone(tmp_path, monkeypatch):
    registry = {
        "a": _toy("a", list(range(6))),
        "here": _toy("here", [5], engine=False),
        "b": _toy("b", list(range(10, 13))),
    }
    monkeypatch.setattr(bench_run, "protocols", lambda: registry)
    stream = io.StringIO()
    assert bench_run.main(["--out", str(tmp_path), "--workers", "2"], progress_stream=stream) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["a"]["squares"] == [x * x for x in range(6)]
    assert results["b"]["squares"] == [x * x for x in range(10, 13)]
    assert results["a"]["thread"] != results["b"]["thread"]  # each on a thread of its own
    runs = results["protocols"]
    assert list(runs) == ["a", "here", "b"]  # the registry's order
    assert (runs["a"]["tasks"], runs["b"]["tasks"], runs["here"]["tasks"]) == (6, 3, 0)
    assert runs["a"]["where"] == runs["b"]["where"] == "engine, at once"
    assert runs["here"]["where"] == "this process"
    assert results["at_once_wall_s"] > 0
    assert "together they took" in (tmp_path / "report.md").read_text()

    out = tmp_path / "in-turn"
    assert bench_run.main(["--out", str(out), "--workers", "2", "--in-turn"], progress_stream=stream) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["a"]["squares"] == results["a"]["squares"] and "at_once_wall_s" not in again
    assert again["protocols"]["a"]["where"] == "engine" and again["protocols"]["b"]["tasks"] == 3
