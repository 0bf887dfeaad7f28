"""Where a protocol's frames run: ``fzascan batch``'s engine, or this process.

The batch engine (``service.batch.make_client``) is a Dask ``LocalCluster`` of single-threaded
worker processes, one per core, with the worker settings that keep a scan as fast there as in
a plain process (``service.batch.LOCAL_WORKER_CONFIG``). A protocol hands :meth:`Engine.map` a
module-level function and its items (a frame's parameters: the frame is rendered on the
worker, so only parameters and small results cross between processes); as in ``fzascan
batch`` each task runs with one FFT thread and single-threaded BLAS, at most
``IN_FLIGHT_PER_WORKER`` tasks per worker are in flight, and results come back in input
order. Each worker scans one frame before the first task, so numba's compiled loops are loaded
and a protocol's first frames are not timed cold.

``serial`` runs the same functions one after the other in this process (FFTs on every core,
as ``fzascan scan``); the results are the same (``tests/test_bench_engine.py``).

A time measured inside a task is one core's time with the other core busy with another
frame, which is how a kiosk's two scan threads run; protocols that time against a floor or
in real time measure in this process instead (``Protocol.engine`` False).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, TextIO, TypeVar

T = TypeVar("T")
R = TypeVar("R")


class Progress:
    """A tqdm bar on a terminal; piped (not a TTY), a plain line at every tenth of the work."""

    def __init__(
        self, name: str, *, total: int, unit: str, stream: TextIO, position: int | None = None
    ) -> None:
        self.name, self.total, self.unit, self.stream = name, total, unit, stream
        self.done = 0
        self._next_tenth = 1
        self._t0 = time.perf_counter()
        self._bar: Any = None
        if total and stream.isatty():
            from tqdm import tqdm

            # ``position``: the bar's line, where several protocols' bars are shown at once
            self._bar = tqdm(
                total=total,
                desc=name,
                unit=unit,
                file=stream,
                dynamic_ncols=True,
                leave=False,
                position=position,
            )

    def update(self, n: int = 1) -> None:
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
        elif self.total and self.done * 10 >= self._next_tenth * self.total:
            self._next_tenth = self.done * 10 // self.total + 1
            print(
                f"{self.name}: {self.done}/{self.total} {self.unit}s, {time.perf_counter() - self._t0:.0f} s",
                file=self.stream,
                flush=True,
            )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class EngineCancelled(RuntimeError):
    """A ``map`` stopped by :meth:`Engine.cancel` (another protocol of the run failed)."""


@dataclasses.dataclass
class Usage:
    """The tasks one caller of :meth:`Engine.map` ran and their CPU seconds (each task's own
    thread's), kept apart from other callers' when protocols share the engine at once."""

    tasks: int = 0
    cpu_s: float = 0.0


def _warm_up() -> None:
    """One scan on a worker before its first task (numba's loops, FFT plans, decoders)."""
    from fzascan.bench.common import make_scene
    from fzascan.pipeline.optics import PRESETS
    from fzascan.pipeline.scan import ScanOptions, scan
    from fzascan.pipeline.sim import render

    _run_one(
        lambda: scan(
            render(make_scene("paper-sim", z=250.0, version=3, ecc="M", side_mm=200.0, seed=7)[0])[0],
            PRESETS["paper-sim"],
            ScanOptions(keep_images=False),
        )
    )


def _run_one(fn: Callable[[], R]) -> R:
    """As ``service.batch.scan_task``: one FFT thread, single-threaded BLAS, in this worker."""
    from fzascan.pipeline.operators import set_thread_fft_workers
    from fzascan.pipeline.scan import single_threaded_blas

    single_threaded_blas()
    set_thread_fft_workers(1)  # one core per worker process: frames in parallel, not FFTs
    return fn()


def _task(item: T, fn: Callable[[T], R]) -> tuple[R, float]:
    """``fn(item)`` and the CPU seconds of the thread that ran it (the task's own cost, which
    other processes on a shared machine disturb far less than its wall time)."""
    c0 = time.thread_time()
    result = _run_one(lambda: fn(item))
    return result, time.thread_time() - c0


class Engine:
    """``map`` over the batch engine's workers (``workers`` processes; None: one per core), or
    in this process with ``serial``. The cluster starts on the first ``map`` and stops on
    :meth:`close` (or at the end of a ``with`` block)."""

    def __init__(self, workers: int | None = None, serial: bool = False) -> None:
        if workers is not None and workers < 1:
            raise ValueError(f"workers must be at least 1, not {workers}")
        self.workers, self.serial = workers, serial
        self._client: Any = None
        self._cluster: Any = None
        self._lock = threading.Lock()  # callers in several threads: one cluster
        self._cancelled = threading.Event()
        self.start_s = 0.0  # cluster start and warm-up, not counted in any protocol's time
        self._ran_workers: int | None = None  # the cluster's size, kept after it is closed

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def description(self) -> str:
        if self.serial:
            return "this process (serial)"
        n = len(self._client.nthreads()) if self._client is not None else self._ran_workers or self.workers
        return f"Dask LocalCluster, {n or 'one per core'} single-threaded worker processes"

    def start(self) -> None:
        """Start the cluster and warm its workers now (``map`` does it on first use); nothing
        with ``serial``."""
        if not self.serial:
            self._ensure_client()

    def _ensure_client(self) -> Any:
        with self._lock:
            if self._client is None:
                from fzascan.service.batch import make_client

                t0 = time.perf_counter()
                self._client, self._cluster = make_client(self.workers, None)
                self._client.run(_warm_up)
                self.start_s += time.perf_counter() - t0
            return self._client

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        *,
        progress: Progress | None = None,
        priority: int = 0,
        usage: Usage | None = None,
    ) -> list[R]:
        """``[fn(item) for item in items]``, in input order. On the cluster, ``priority``
        orders the queued tasks of callers that share it (higher first); ``usage``, if given,
        also counts this call's tasks and their CPU."""
        try:
            if self.serial:
                out = []
                for item in items:
                    c0 = time.thread_time()
                    out.append(fn(item))
                    self._count(time.thread_time() - c0, usage)
                    if progress is not None:
                        progress.update()
                return out
            return self._map_dask(fn, items, progress=progress, priority=priority, usage=usage)
        finally:
            if progress is not None:
                progress.close()

    def _map_dask(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        *,
        progress: Progress | None,
        priority: int,
        usage: Usage | None,
    ) -> list[R]:
        from fzascan.service.batch import completed_in_window

        client = self._ensure_client()
        results: dict[int, R] = {}
        for pos, fut in completed_in_window(client, _task, items, fn, priority=priority):
            if self._cancelled.is_set():
                fut.release()
                raise EngineCancelled("another caller of the engine failed")
            try:
                results[pos], cpu_s = fut.result()  # a protocol's bug fails the run, as in serial
            finally:
                fut.release()
            self._count(cpu_s, usage)
            if progress is not None:
                progress.update()
        return [results[i] for i in range(len(items))]

    @staticmethod
    def _count(cpu_s: float, usage: Usage | None) -> None:
        if usage is not None:  # a caller's own: only its thread updates it
            usage.tasks += 1
            usage.cpu_s += cpu_s

    def cancel(self) -> None:
        """Make every ``map`` on the cluster, now or later, raise :class:`EngineCancelled`
        at its next result (its tasks in flight finish on the workers)."""
        self._cancelled.set()

    def close(self) -> None:
        """Stop the cluster (a later ``map`` starts a new one)."""
        if self._client is not None:
            self._ran_workers = len(self._client.nthreads())
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None
