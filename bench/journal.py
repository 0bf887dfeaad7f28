"""The live stream against a slow disk: the worker's results per second when every journal
commit's fsync takes as long as a kiosk's SD card or eMMC makes it.

    fzascan bench [--quick] --protocol journal

A real :class:`~fzascan.service.worker.Worker` streams the bundled recording
(``service/samples/recording``, looped by the replay driver at 30 fps, newest frame wins, as
a camera) into a real SQLite journal (WAL, synchronous FULL: each commit an fsync) whose
commit is held for a fixed time before it runs, the way a slow card holds it. The publisher
journals the results of one wake-up in one transaction (group commit), so a slow commit
should cost batching, not rate. Per commit delay, over a fixed window after the first
result: results per second, commits per second and results per commit, the record's own
capture-to-publish latency (``latency_ms``) p50 / p95, and frames captured / dropped. The
rate at each delay is compared with the rate without a delay measured in the same run.
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from fzascan.bench.registry import Context, Protocol
from fzascan.drivers.replay import ReplayDriver
from fzascan.pipeline.scan import ScanOptions
from fzascan.service.results import Journal
from fzascan.service.worker import Worker, WorkerOptions

RECORDING = Path(__file__).resolve().parents[1] / "service" / "samples" / "recording"
FPS = 30.0
#: How long the worker may take to warm up and publish its first result.
FIRST_RESULT_TIMEOUT_S = 180.0


class SlowJournal(Journal):
    """A journal whose every commit first waits ``delay_s`` (with its lock held, as a slow
    fsync holds it): the disk of a kiosk's SD card."""

    def __init__(self, path: Path, delay_s: float) -> None:
        super().__init__(path)
        self.delay_s = delay_s

    def _commit(self) -> None:
        if self.delay_s > 0:
            time.sleep(self.delay_s)
        super()._commit()


@dataclasses.dataclass(frozen=True)
class JournalSize:
    """Commit delays (ms) and the measured window (s) at each."""

    delays_ms: tuple[float, ...]
    window_s: float

    @property
    def frames(self) -> int:
        return round(len(self.delays_ms) * self.window_s * FPS)


def stream(delay_ms: float, window_s: float) -> dict[str, Any]:
    """One worker on the looped recording with commits held ``delay_ms``: its figures over
    ``window_s`` from its first published result."""
    published: list[tuple[float, dict[str, Any]]] = []
    first = threading.Event()

    def publish(record: dict[str, Any]) -> None:
        published.append((time.monotonic(), record))
        first.set()

    with tempfile.TemporaryDirectory(prefix="fzascan-bench-journal-") as tmp:
        journal = SlowJournal(Path(tmp) / "journal.sqlite3", delay_ms / 1000.0)
        driver = ReplayDriver(RECORDING, fps=FPS, loop=True)
        driver.open()
        worker = Worker(
            driver=driver,
            camera=driver.recording.camera,
            scan_options=ScanOptions(keep_images=False),
            journal=journal,
            publish=publish,
            worker_options=WorkerOptions(),
        )
        try:
            worker.start()
            if not first.wait(FIRST_RESULT_TIMEOUT_S):
                raise RuntimeError(f"no result within {FIRST_RESULT_TIMEOUT_S:.0f} s")
            start = time.monotonic()
            with worker.state.lock:
                captured0, dropped0 = worker.state.frames_captured, worker.state.frames_dropped
            commits0 = journal.commits
            time.sleep(window_s)
            end = time.monotonic()
            with worker.state.lock:
                captured, dropped = worker.state.frames_captured, worker.state.frames_dropped
            commits = journal.commits - commits0
        finally:
            worker.stop()
            driver.close()
            journal.close()
    window = [r for t, r in published if start < t <= end]
    latency = sorted(float(r["latency_ms"]) for r in window)
    n = len(window)
    return {
        "commit_delay_ms": delay_ms,
        "window_s": round(end - start, 3),
        "results": n,
        "results_per_s": n / (end - start),
        "commits_per_s": commits / (end - start),
        "results_per_commit": n / commits if commits else None,
        "latency_ms_p50": statistics.median(latency) if latency else None,
        "latency_ms_p95": latency[min(n - 1, int(0.95 * n))] if latency else None,
        "frames_captured": captured - captured0,
        "frames_dropped": dropped - dropped0,
        "decoded_pct": 100.0 * sum(bool(r["codes"]) for r in window) / n if n else None,
    }


def run(ctx: Context, size: JournalSize) -> dict[str, Any]:
    progress = ctx.progress(len(size.delays_ms), "delay")
    rows = []
    for delay in size.delays_ms:
        rows.append(stream(delay, size.window_s))
        progress.update()
    progress.close()
    base = next((r["results_per_s"] for r in rows if r["commit_delay_ms"] == 0), None)
    for r in rows:
        r["rate_vs_no_delay"] = r["results_per_s"] / base if base else None
    return {"fps": FPS, "recording": "service/samples/recording", "rows": rows}


def _num(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def report(section: dict[str, Any]) -> list[str]:
    lines = [
        "## The live stream against a slow disk",
        "",
        f"A worker on the bundled recording looped at {section['fps']:g} fps (newest frame wins), "
        "journaling into SQLite (WAL, synchronous FULL) whose every commit is first held for the "
        "delay: the results of one publisher wake-up share a commit, so a slow fsync should cost "
        "batching, not rate. Rate ratios against no delay, in the same run.",
        "",
        "| commit delay (ms) | results/s | vs no delay | commits/s | results per commit | "
        "latency p50 / p95 (ms) | frames captured / dropped | decoded % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in section["rows"]:
        lines.append(
            f"| {r['commit_delay_ms']:g} | {r['results_per_s']:.1f} | {_num(r['rate_vs_no_delay'], '.2f')} | "
            f"{r['commits_per_s']:.1f} | {_num(r['results_per_commit'], '.2f')} | "
            f"{_num(r['latency_ms_p50'], '.0f')} / {_num(r['latency_ms_p95'], '.0f')} | "
            f"{r['frames_captured']} / {r['frames_dropped']} | {_num(r['decoded_pct'], '.0f')} |"
        )
    return lines


PROTOCOLS = (
    Protocol(
        "journal",
        "the live rate against a slow disk: journal commits held 0-100 ms",
        run,
        report,
        quick=JournalSize((0.0, 30.0), window_s=4.0),
        full=JournalSize((0.0, 10.0, 30.0, 100.0), window_s=10.0),
        engine=False,
    ),
)
