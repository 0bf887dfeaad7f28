"""``fzascan batch`` on a real Dask cluster: a LocalCluster, and a ``dask scheduler`` with two
``dask worker`` processes on loopback. Results must equal ``fzascan scan``'s frame by frame."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fzascan.bench.harness import free_port
from fzascan.drivers.frame_files import write_frame
from fzascan.service.batch import FrameTask, read_done, summarise
from tests.conftest import qr_frame
from tests.service.conftest import PAYLOADS
from tests.skips import require, require_command

require("distributed")
ROOT = Path(__file__).resolve().parents[2]
DASK = Path(sys.executable).with_name("dask")
TIMEOUT_S = 240


def fzascan(*args: str, check: bool = False) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fzascan.cli", *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        cwd=ROOT,
        check=check,
    )


def lines(path: Path) -> list[dict]:
    return [json.loads(s) for s in path.read_text().splitlines()]


def comparable(line: dict) -> dict:
    """A result line without what differs between runs (stage timings)."""
    return {k: v for k, v in line.items() if k not in ("timings_ms", "recording", "frame_index")}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, recording) -> dict:
    """A recording (with truth), a loose frame file, a corrupt one and a missing one, and
    what ``fzascan scan --json`` says of every frame."""
    root = tmp_path_factory.mktemp("batch")
    loose = root / "loose.png"
    write_frame(loose, qr_frame(250.0, 2, "M", "LOOSE-1"))
    corrupt = root / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n....")
    frames = [str(recording / f"{i:06d}.png") for i in range(len(PAYLOADS))]
    out = fzascan("scan", *frames, str(loose), "--json", check=True)
    serial = [json.loads(s) for s in out.stdout.splitlines()]
    return {
        "sources": [str(recording), str(loose), str(corrupt), str(root / "missing.png")],
        "serial": serial,
        "recording": str(recording),
    }


def check_against_scan(out: Path, inputs: dict) -> list[dict]:
    got = lines(out)
    n = len(PAYLOADS)
    assert len(got) == n + 3
    # input order; the recording's frames carry the recording and their index
    assert [(g["recording"], g["frame_index"]) for g in got[:n]] == [
        (inputs["recording"], i) for i in range(n)
    ]
    assert [comparable(g) for g in got[: n + 1]] == [comparable(s) for s in inputs["serial"]]
    assert [c["text"] for g in got[:n] for c in g["codes"]] == PAYLOADS
    assert got[n]["recording"] is None and got[n]["codes"][0]["text"] == "LOOSE-1"
    assert "cannot decode frame" in got[n + 1]["error"] and got[n + 2]["error"] == "no such file"
    return got


def test_local_cluster_equals_scan_and_reports_truth(inputs, tmp_path):
    out = tmp_path / "results.jsonl"
    run = fzascan("batch", *inputs["sources"], "--out", str(out), "--workers", "2", "--camera", "paper-sim")
    assert run.returncode == 2, run.stderr  # two frames failed; the batch went on
    check_against_scan(out, inputs)
    assert "on 2 workers" in run.stdout
    assert f"truth: {len(PAYLOADS)} frames, recognition 100.0 %" in run.stdout
    assert run.stderr.count("fzascan: ") == 2  # one line per failed frame
    assert f"{len(PAYLOADS) + 3}/{len(PAYLOADS) + 3} frames" in run.stderr  # piped: plain progress


def test_resume_skips_what_is_there_and_rewrites_a_cut_line(inputs, tmp_path):
    out = tmp_path / "results.jsonl"
    first = fzascan("batch", inputs["recording"], "--out", str(out), "--workers", "2")
    assert first.returncode == 0, first.stderr
    full = out.read_text().splitlines()
    # as if the run had been killed while writing its fourth line
    out.write_text("\n".join(full[:3]) + "\n" + full[3][:40])
    again = fzascan("batch", inputs["recording"], "--out", str(out), "--workers", "2")
    assert again.returncode == 0, again.stderr
    assert f"{len(PAYLOADS) - 3} frames scanned (3 already there" in again.stdout
    resumed = lines(out)
    assert [r["frame_index"] for r in resumed] == list(range(len(PAYLOADS)))
    assert [comparable(r) for r in resumed] == [comparable(json.loads(s)) for s in full]
    # nothing left to do: nothing scanned, nothing appended
    third = fzascan("batch", inputs["recording"], "--out", str(out), "--workers", "1")
    assert "0 frames scanned" in third.stdout and out.read_text().count("\n") == len(PAYLOADS)


def test_an_output_that_is_not_ours_is_refused(tmp_path, inputs):
    out = tmp_path / "notes.txt"
    out.write_text("shopping list\n")
    run = fzascan("batch", inputs["recording"], "--out", str(out), "--workers", "1")
    assert run.returncode == 2 and "not a batch output line" in run.stderr
    assert out.read_text() == "shopping list\n"


@pytest.fixture
def dask_cluster(tmp_path):
    """``dask scheduler`` and two single-threaded ``dask worker`` processes on 127.0.0.1."""
    dask = str(DASK) if DASK.exists() else require_command("dask")
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            cwd=tmp_path,
            env=env,
        )
    ]
    try:
        for _ in range(2):
            procs.append(
                subprocess.Popen(
                    [dask, "worker", address, "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    cwd=tmp_path,  # another working directory: paths must not depend on it
                    env=env,
                )
            )
        from distributed import Client

        deadline = time.monotonic() + 60
        with Client(address, timeout="60s") as client:
            while len(client.nthreads()) < 2:
                assert time.monotonic() < deadline, "the dask workers did not register"
                time.sleep(0.2)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


def test_existing_scheduler_with_two_workers_equals_scan(inputs, tmp_path, dask_cluster):
    out = tmp_path / "results.jsonl"
    rel = os.path.relpath(inputs["recording"], ROOT)  # relative to the client, not the workers
    sources = [rel, *inputs["sources"][1:]]
    run = fzascan("batch", *sources, "--out", str(out), "--scheduler", dask_cluster, "--camera", "paper-sim")
    assert run.returncode == 2, run.stderr
    assert "on 2 workers" in run.stdout
    got = lines(out)
    n = len(PAYLOADS)
    assert [g["recording"] for g in got[:n]] == [rel] * n
    assert [comparable(g) for g in got[:n]] == [
        {**comparable(s), "file": os.path.join(rel, Path(s["file"]).name)} for s in inputs["serial"][:n]
    ]
    assert comparable(got[n]) == comparable(inputs["serial"][n])
    assert "error" in got[n + 1] and "error" in got[n + 2]


def test_summary_counts_recognition_and_distance_from_the_lines(tmp_path):
    from fzascan.pipeline.optics import PRESETS

    cam = PRESETS["paper-sim"]
    tasks = [
        FrameTask("a", "/a", cam, "r", 0, {"distance_mm": 200.0, "codes": ["X"]}),
        FrameTask("b", "/b", cam, "r", 1, {"distance_mm": 300.0, "codes": ["Y"]}),
        FrameTask("c", "/c", cam, "r", 2, {"distance_mm": 250.0, "codes": ["Z"]}),
        FrameTask("d", "/d", cam),  # no truth
    ]
    out = tmp_path / "o.jsonl"
    rows = [
        {"file": "a", "recording": "r", "frame_index": 0, "distance_mm": 202.0, "codes": [{"text": "X"}]},
        {"file": "b", "recording": "r", "frame_index": 1, "distance_mm": 291.0, "codes": []},
        {"file": "c", "recording": "r", "frame_index": 2, "error": "no such file"},
        {"file": "d", "recording": None, "frame_index": None, "distance_mm": 1.0, "codes": []},
    ]
    out.write_text("".join(json.dumps(r) + "\n" for r in rows))
    s = summarise(tasks, out)
    assert s["frames_with_truth"] == 3 and s["failed"] == 1
    assert s["recognition_pct"] == pytest.approx(100 / 3)
    assert s["distance_error_pct"]["mean"] == pytest.approx(2.0) and s["distance_error_pct"][
        "max"
    ] == pytest.approx(3.0)
    assert read_done(out) == {("r", 0, "a"), ("r", 1, "b"), ("r", 2, "c"), (None, None, "d")}
    assert np.isfinite(s["distance_error_pct"]["median"])


def test_progress_is_a_bar_on_a_terminal_and_plain_lines_when_piped():
    import fcntl
    import io
    import select
    import struct
    import termios

    from fzascan.service.batch import Progress

    piped = io.StringIO()
    p = Progress(20, piped)
    for _ in range(20):
        p.update(errors=0)
    p.close()
    assert piped.getvalue().splitlines()[-1] == "fzascan batch: 20/20 frames, 0 errors"
    assert len(piped.getvalue().splitlines()) == 10  # a line per tenth, no bar
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # a 100-column terminal
    with open(slave, "w") as tty, open(master, "rb", buffering=0) as screen:
        bar = Progress(5, tty)
        for _ in range(5):
            bar.update(errors=1)
        bar.close()
        tty.flush()
        chunks = []
        while select.select([screen], [], [], 0.2)[0]:
            chunks.append(screen.read(65536))
        drawn = b"".join(chunks).decode()
    assert "5/5" in drawn and "\r" in drawn and "frame" in drawn and "fzascan batch:" not in drawn
