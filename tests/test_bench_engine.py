"""The benchmark's frames on ``fzascan batch``'s engine (a real Dask LocalCluster of two
single-threaded worker processes, on loopback) give what the serial path gives: the same
codes, the same distances."""

from __future__ import annotations

import dataclasses
import io
import json
from typing import Any

import pytest

from fzascan.bench.common import make_scene
from fzascan.bench.core import core_frame
from fzascan.bench.engine import Engine, Progress
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import render
from tests.skips import require

require("distributed")

FRAMES = [(1, "L", 170, 5), (3, "Q", 260, 5), (6, "H", 340, 5)]


def scan_codes(item: tuple[int, str, int, int]) -> dict[str, Any]:
    """The product scan of one frame: its codes, distances and binning (no times)."""
    version, ecc, z, seed = item
    frame, _ = render(
        make_scene("paper-sim", z=float(z), version=version, ecc=ecc, side_mm=200.0, seed=seed)[0]
    )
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
        parallel = engine.map(
            scan_codes, FRAMES, progress=Progress("t", total=len(FRAMES), unit="frame", stream=stream)
        )
        core_parallel = engine.map(core_frame, FRAMES)
        assert engine.start_s > 0 and "2 single-threaded" in engine.description
    assert all(row["codes"] for row in serial), serial  # the frames decode: the comparison means something
    assert parallel == serial  # same codes, same distances, in input order
    assert [_without_times(r) for r in core_parallel] == [_without_times(r) for r in core_serial]
    assert stream.getvalue().splitlines()[-1].startswith("t: 3/3 frames")


def test_engine_refuses_no_workers():
    with pytest.raises(ValueError, match="at least 1"):
        Engine(workers=0)


@dataclasses.dataclass(frozen=True)
class _Size:
    frames: int = 2


def test_the_engine_is_closed_before_protocols_that_need_it_no_more(tmp_path, monkeypatch):
    """Once no later protocol runs on the workers, the cluster is stopped, so the in-process
    protocols after it (live's real-time replays) have the machine to themselves; the run's
    record still names the engine it used."""
    import math

    from fzascan.bench import run as bench_run
    from fzascan.bench.registry import Protocol

    seen: dict[str, Any] = {}

    def on_engine(ctx, size):
        seen["roots"] = ctx.map(math.sqrt, [1.0, 4.0, 9.0])
        return {"ok": True}

    def in_process(ctx, size):
        seen["cluster_up"] = ctx.engine._client is not None
        return {"ok": True}

    registry = {
        "a": Protocol("a", "on the engine", on_engine, lambda r: ["## a"], _Size(), _Size()),
        "b": Protocol("b", "in this process", in_process, lambda r: ["## b"], _Size(), _Size(), engine=False),
    }
    monkeypatch.setattr(bench_run, "protocols", lambda: registry)
    assert bench_run.main(["--quick", "--workers", "1", "--out", str(tmp_path)], io.StringIO()) == 0
    assert seen == {"roots": [1.0, 2.0, 3.0], "cluster_up": False}
    results = json.loads((tmp_path / "results.json").read_text())
    assert "1 single-threaded" in results["engine"]


def _nap(seconds: float) -> float:
    """A task that sleeps, then says when it ended (epoch seconds)."""
    import time

    time.sleep(seconds)
    return time.time()


def test_engine_protocols_run_as_one_pipeline_in_priority_order(tmp_path, monkeypatch):
    """Every engine protocol starts at once, the earlier one's queued tasks first: with one
    worker, the later protocol's frames wait behind the earlier one's (but for what the worker
    took before the earlier one's arrived), each protocol's own tasks are counted apart, the
    walls add up to the pipeline's span, and the record keeps the registry's order."""
    from fzascan.bench import run as bench_run
    from fzascan.bench.registry import Protocol

    ends: dict[str, list[float]] = {}

    def slow(ctx, size):
        ends["slow"] = ctx.map(_nap, [0.4] * 4)
        return {"ok": True}

    def quick(ctx, size):
        ends["quick"] = ctx.map(_nap, [0.01] * 6)
        return {"ok": True}

    registry = {
        "slow": Protocol("slow", "first", slow, lambda r: ["## slow"], _Size(4), _Size(4)),
        "quick": Protocol("quick", "second", quick, lambda r: ["## quick"], _Size(6), _Size(6)),
    }
    monkeypatch.setattr(bench_run, "protocols", lambda: registry)
    assert bench_run.main(["--quick", "--workers", "1", "--out", str(tmp_path)], io.StringIO()) == 0
    # the worker holds at most two tasks at once: at most two of the second protocol's ran
    # before the first protocol's were queued, and the rest waited for all of the first's
    assert sum(t < max(ends["slow"]) for t in ends["quick"]) <= 2
    assert max(ends["quick"]) > max(ends["slow"])
    results = json.loads((tmp_path / "results.json").read_text())
    runs = results["protocols"]
    assert list(runs) == ["slow", "quick"]
    assert [runs[n]["tasks"] for n in runs] == [4, 6] and all(runs[n]["pipelined"] for n in runs)
    assert runs["slow"]["task_cpu_s"] < 0.2  # sleeping costs no CPU: each counted its own
    span = max(r["finished_s"] for r in runs.values())
    assert sum(r["wall_s"] for r in runs.values()) == pytest.approx(span)
    assert "ran first, as one pipeline" in (tmp_path / "report.md").read_text()


def _nap_counted(started: str, seconds: float) -> float:
    """:func:`_nap`, saying first (a line in file ``started``) that it started."""
    with open(started, "a") as f:
        f.write("nap\n")
    return _nap(seconds)


def test_a_failing_engine_protocol_stops_the_pipeline(tmp_path, monkeypatch):
    """A protocol's bug ends the run with its own error, without waiting for the others'
    frames: they stop at their next result."""
    import functools

    from fzascan.bench import run as bench_run
    from fzascan.bench.registry import Protocol

    started = tmp_path / "started"

    def long(ctx, size):
        ctx.map(functools.partial(_nap_counted, str(started)), [0.5] * 40)  # 20 s on one worker
        return {"ok": True}

    def broken(ctx, size):
        raise ValueError("a protocol's bug")

    registry = {
        "long": Protocol("long", "first", long, lambda r: ["## long"], _Size(40), _Size(40)),
        "broken": Protocol("broken", "second", broken, lambda r: ["## broken"], _Size(1), _Size(1)),
    }
    monkeypatch.setattr(bench_run, "protocols", lambda: registry)
    with pytest.raises(ValueError, match="a protocol's bug"):
        bench_run.main(["--quick", "--workers", "1", "--out", str(tmp_path)], io.StringIO())
    # a count, not a time: the engine keeps a window of tasks in flight on the one worker and
    # submits one more at each result; the run stops at the first, so few of the 40 ever ran
    from fzascan.service.batch import IN_FLIGHT_PER_WORKER

    started_naps = len(started.read_text().splitlines()) if started.exists() else 0
    assert 1 <= started_naps <= IN_FLIGHT_PER_WORKER + 1 < 40, started_naps
    assert not (tmp_path / "results.json").exists()  # nothing ended: nothing was recorded
