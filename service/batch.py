"""``fzascan batch``: recordings and frame folders re-scanned on Dask.

Weeks of recordings must be re-scanned when the method improves; Dask spreads the frames
over a ``LocalCluster`` of single-threaded worker processes (one per core by default) or
over an existing cluster by its scheduler's address. Each task reads its frame on the worker
(so only paths and results cross the network; the paths must be readable there) and runs
exactly what ``fzascan scan`` runs, with one FFT thread per worker process: the parallelism
is across frames, which scales better than the FFT's threads within a frame.

Output: one JSON line per frame, ``fzascan scan --json``'s line plus ``recording`` (the
recording folder, or null for a loose frame file) and ``frame_index`` (its index in the
manifest or folder), in input order. Results come back in any order and wait in a small
buffer until every earlier frame is written; at most a few tasks per worker are in flight,
so memory stays flat for any number of frames.

Resumable: frames that already have a line in the output file (result or error) are
skipped; a line cut short by an interrupted run is removed first. A frame that fails (an
unreadable file, an invalid frame, a worker that died) gets an ``error`` line and the batch
goes on; the exit status is then 2, as with ``fzascan scan``.

With truth in the manifests, the summary gives recognition (every true code decoded) and
the distance error, over every frame of the sources that has truth (resumed ones included).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

from fzascan.drivers.recording import MANIFEST, RecordingError, read_recording
from fzascan.pipeline.optics import CameraModel
from fzascan.pipeline.scan import ScanOptions

from . import progress as _progress

FRAME_SUFFIXES = (".png", ".tif", ".tiff", ".npy")
#: tasks in flight per worker thread: enough to keep each busy while results travel back
IN_FLIGHT_PER_WORKER = 4


#: Dask settings of the local workers. Dask starts workers with ``MALLOC_TRIM_THRESHOLD_``
#: set, which also freezes glibc's mmap threshold at 128 kB: every frame-sized array is then a
#: fresh mmap whose pages fault in zeroed, and a worker spent 356 ms of CPU per paper-sim frame
#: where the same scan in a plain process spends 253 (one worker each, same machine). A scan's
#: memory is frame-sized and steady, so there is nothing to trim. The statistical profiler
#: (a stack sample every 10 ms) is off for the same reason.
LOCAL_WORKER_CONFIG = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
}


class BatchError(ValueError):
    """A batch that cannot start (bad sources, an unreachable scheduler, an unusable output)."""


@dataclasses.dataclass(frozen=True)
class FrameTask:
    """One frame to scan: where it is, where it came from, and what is true about it."""

    file: str  # as ``fzascan scan`` would print it
    read_path: str  # absolute, for workers with another working directory
    camera: CameraModel
    recording: str | None = None
    frame_index: int | None = None
    truth: Mapping[str, Any] | None = None

    @property
    def key(self) -> tuple[str | None, int | None, str]:
        return (self.recording, self.frame_index, self.file)


def line_key(line: Mapping[str, Any]) -> tuple[str | None, int | None, str]:
    return (line.get("recording"), line.get("frame_index"), str(line.get("file")))


def expand_sources(
    sources: Sequence[str], camera: CameraModel | None, default_camera: CameraModel
) -> tuple[list[FrameTask], list[str]]:
    """The frames of ``sources`` in input order, and one error line per source that is not
    usable. A folder with a manifest is a recording (its camera unless ``camera`` is given,
    its truth); a folder without one gives its frame files in name order; anything else is a
    frame file (a missing one fails as a frame, with its error line)."""
    tasks: list[FrameTask] = []
    errors: list[str] = []
    for source in sources:
        path = Path(source)
        if path.is_dir() and (path / MANIFEST).exists():
            try:
                rec = read_recording(path)
            except RecordingError as exc:
                errors.append(str(exc))
                continue
            for i, entry in enumerate(rec.frames):
                file = os.path.join(source, entry.file)
                tasks.append(
                    FrameTask(file, os.path.abspath(file), camera or rec.camera, source, i, entry.truth)
                )
        elif path.is_dir():
            files = sorted(
                p.name for p in path.iterdir() if p.suffix.lower() in FRAME_SUFFIXES and p.is_file()
            )
            if not files:
                errors.append(f"{source}: neither a recording ({MANIFEST}) nor a folder of frame files")
            for i, name in enumerate(files):
                file = os.path.join(source, name)
                tasks.append(FrameTask(file, os.path.abspath(file), camera or default_camera, source, i))
        else:
            tasks.append(FrameTask(source, os.path.abspath(source), camera or default_camera))
    return tasks, errors


def scan_task(task: FrameTask, options: ScanOptions) -> dict[str, Any]:
    """Runs on a Dask worker: ``fzascan scan --json``'s line for one frame, or its error line."""
    from fzascan.drivers.frame_files import FrameFileError, read_frame
    from fzascan.pipeline.operators import set_thread_fft_workers
    from fzascan.pipeline.scan import InvalidFrameError, scan

    from .schema import scan_line

    set_thread_fft_workers(1)  # one core per worker process: frames in parallel, not FFTs
    where = {"recording": task.recording, "frame_index": task.frame_index}
    try:
        result = scan(read_frame(task.read_path), task.camera, options)
    except (FrameFileError, InvalidFrameError) as exc:
        return {"file": task.file, **where, "error": str(exc)}
    except Exception as exc:  # a bug on one frame must not end the batch
        return {"file": task.file, **where, "error": f"scan failed: {type(exc).__name__}: {exc}"}
    return {**scan_line(task.file, result), **where}


def read_done(out: Path) -> set[tuple[str | None, int | None, str]]:
    """Keys of the frames ``out`` already has; a last line cut short is removed."""
    if not out.exists():
        return set()
    try:
        data = out.read_bytes()
    except OSError as exc:
        raise BatchError(f"{out}: cannot read: {exc.strerror or exc}") from None
    end = data.rfind(b"\n") + 1
    if end < len(data):  # an interrupted write: rewrite that frame
        with open(out, "r+b") as f:
            f.truncate(end)
    done = set()
    for number, raw in enumerate(data[:end].splitlines(), 1):
        if not raw.strip():
            continue
        try:
            line = json.loads(raw)
        except ValueError:
            raise BatchError(f"{out}:{number}: not a batch output line; refusing to append to it") from None
        if not isinstance(line, dict) or "file" not in line:
            raise BatchError(f"{out}:{number}: not a batch output line; refusing to append to it")
        done.add(line_key(line))
    return done


def pending(tasks: Sequence[FrameTask], out: Path) -> list[FrameTask]:
    """The tasks without a line in ``out`` yet, in input order."""
    done = read_done(out)
    return [t for t in tasks if t.key not in done]


class Progress(_progress.Progress):
    """The batch's progress (``service.progress``): frames, with the errors so far."""

    def __init__(self, total: int, stream: TextIO) -> None:
        super().__init__(total, stream=stream, label="fzascan batch")


@dataclasses.dataclass
class BatchRun:
    frames: int  # in the sources
    skipped: int  # already in the output
    scanned: int
    errors: int
    scan_s: float  # from the first submission to the last line written (cluster start excluded)
    workers: int


def make_client(workers: int | None, scheduler: str | None) -> tuple[Any, Any]:
    """A Dask client and the cluster it owns (None for an existing scheduler)."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as exc:
            raise BatchError(f"scheduler {scheduler}: {exc}") from None
    import dask

    n = workers or os.cpu_count() or 1
    with dask.config.set(LOCAL_WORKER_CONFIG):  # read by the nannies as they spawn the workers
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            # the scheduler serves /metrics and /health even without a dashboard, by default on
            # port 8787 (another cluster on the machine moves it, with a warning): any free
            # loopback port instead
            scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
            silence_logs=logging.WARNING,
        )
    return Client(cluster), cluster


def completed_in_window(
    client: Any, fn: Callable[..., Any], items: Sequence[Any], *args: Any, priority: int = 0
) -> Iterator[tuple[int, Any]]:
    """Submit ``fn(item, *args)`` for every item on ``client``, with at most
    :data:`IN_FLIGHT_PER_WORKER` tasks per worker thread in flight, and yield ``(index,
    future)`` as each completes (the next item is submitted before it is yielded); the caller
    reads and releases the future. ``priority`` is Dask's: where several callers share the
    cluster, the scheduler hands out the higher one's queued tasks first."""
    from distributed import as_completed

    nthreads = client.nthreads()  # worker -> threads; an operator's workers may have several
    window = IN_FLIGHT_PER_WORKER * max(1, len(nthreads), sum(nthreads.values()))
    queue = iter(enumerate(items))
    position: dict[Any, int] = {}
    ac = as_completed()

    def submit_next() -> None:
        item = next(queue, None)
        if item is not None:
            fut = client.submit(fn, item[1], *args, pure=False, priority=priority)
            position[fut] = item[0]
            ac.add(fut)

    for _ in range(window):
        submit_next()
    for fut in ac:
        submit_next()
        yield position.pop(fut), fut


def run_batch(
    tasks: Sequence[FrameTask],
    options: ScanOptions,
    *,
    out: Path,
    client: Any | None,
    progress_stream: TextIO | None = None,
    on_error: Callable[[dict[str, Any]], None] | None = None,
) -> BatchRun:
    """Scan ``tasks`` on ``client``'s cluster and append their lines to ``out`` in input order."""
    todo = pending(tasks, out)
    if not todo:
        return BatchRun(len(tasks), len(tasks), 0, 0, 0.0, 0)
    assert client is not None, "frames to scan need a Dask client"
    workers = max(1, len(client.nthreads()))
    progress = Progress(len(todo), progress_stream or sys.stderr)
    errors = 0
    t0 = time.perf_counter()
    try:
        f = open(out, "a", encoding="utf-8")
    except OSError as exc:
        raise BatchError(f"{out}: cannot write: {exc.strerror or exc}") from None
    with f:
        finished: dict[int, dict[str, Any]] = {}
        next_out = 0
        for pos, fut in completed_in_window(client, scan_task, todo, options):
            try:
                line = fut.result()
            except Exception as exc:  # the worker died on it (KilledWorker) or could not run it
                task = todo[pos]
                line = {
                    "file": task.file,
                    "recording": task.recording,
                    "frame_index": task.frame_index,
                    "error": f"task failed: {type(exc).__name__}: {exc}",
                }
            fut.release()
            finished[pos] = line
            while next_out in finished:
                line = finished.pop(next_out)
                f.write(json.dumps(line) + "\n")
                f.flush()
                if "error" in line:
                    errors += 1
                    if on_error is not None:
                        on_error(line)
                progress.update(errors=errors)
                next_out += 1
    progress.close()
    return BatchRun(len(tasks), len(tasks) - len(todo), len(todo), errors, time.perf_counter() - t0, workers)


def summarise(tasks: Iterable[FrameTask], out: Path) -> dict[str, Any] | None:
    """Recognition and distance error over the frames with truth, from the lines in ``out``."""
    lines = {}
    with open(out, encoding="utf-8") as f:
        for raw in f:
            if raw.strip():
                line = json.loads(raw)
                lines[line_key(line)] = line
    recognised, errors_pct, with_truth, failed = 0, [], 0, 0
    for task in tasks:
        truth = task.truth
        line = lines.get(task.key)
        if truth is None or line is None:
            continue
        with_truth += 1
        if "error" in line:
            failed += 1
            continue
        texts = {c["text"] for c in line.get("codes", [])}
        true_codes = list(truth.get("codes") or [])
        if true_codes and set(true_codes) <= texts:
            recognised += 1
        true_z = truth.get("distance_mm")
        found_z = line.get("distance_mm")
        if (
            isinstance(true_z, (int, float))
            and true_z > 0
            and isinstance(found_z, float)
            and math.isfinite(found_z)
        ):
            errors_pct.append(100.0 * abs(found_z - true_z) / true_z)
    if not with_truth:
        return None
    return {
        "frames_with_truth": with_truth,
        "failed": failed,
        "recognition_pct": 100.0 * recognised / with_truth,
        "distance_error_pct": None
        if not errors_pct
        else {
            "mean": statistics.fmean(errors_pct),
            "median": statistics.median(errors_pct),
            "max": max(errors_pct),
            "frames": len(errors_pct),
        },
    }
