"""The second core of a cold scan.

A scan that has the machine to itself (``fzascan scan``, ``POST /scan``, a benchmark's
serial loop) runs one frame at a time, and its stages are sequential: the focus search's
planes, ADMM's iterations, the shadow fit's distances. Where a stage has independent pieces
(the focus search's coarse planes, the halves of ADMM's elementwise passes, the fit's three
Gram nodes), :func:`helper` gives it a second thread to run half of them on; the compiled
kernels and the FFTs release the GIL, so the halves run on two cores.

A scan that shares the machine must not: the live service's scan threads and the batch
engine's worker processes already put one frame on each core, and say so by giving their
thread one FFT worker (:func:`pipeline.operators.set_thread_fft_workers`). :func:`helper`
reads that same setting, so no caller passes a second flag; on a one-core machine there is
no helper either. The pieces are the same computations either way, and a stage that sums
over its pieces sums them in one order with and without the helper, so one core and two give
the same bits (``fzascan batch`` on single-threaded workers equals ``fzascan scan``).
"""

from __future__ import annotations

import concurrent.futures
import functools
import os
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from .operators import fft_workers, set_thread_fft_workers

T = TypeVar("T")


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@functools.cache
def _executor() -> concurrent.futures.ThreadPoolExecutor:
    return concurrent.futures.ThreadPoolExecutor(
        max_workers=1,
        thread_name_prefix="fzascan-core",
        initializer=set_thread_fft_workers,
        initargs=(1,),  # its half of a stage is one core's work
    )


def helper() -> concurrent.futures.ThreadPoolExecutor | None:
    """The second core's thread for the calling scan, or None when the calling thread
    works on one core (its FFT worker count is 1) or the machine has one."""
    if fft_workers() == 1 or _cores() < 2:
        return None
    return _executor()


def map_split(
    fn: Callable[[Any], T], items: Sequence[Any], pool: concurrent.futures.Executor | None
) -> list[T]:
    """``[fn(x) for x in items]``, every second item on ``pool``'s thread when there is one."""
    if pool is None or len(items) < 2:
        return [fn(x) for x in items]
    futures = {i: pool.submit(fn, items[i]) for i in range(1, len(items), 2)}
    here = {i: fn(items[i]) for i in range(0, len(items), 2)}
    return [here[i] if i in here else futures[i].result() for i in range(len(items))]
