"""The refine scheduler: which shadow-fit job runs on the ``fzascan-refine`` thread, and when.

A new measurement's live scan returns a job (:attr:`pipeline.live.LiveScan.refine`: the shadow
fit, the decoders' cross-check and, for several codes, each code's own distance); only the
newest waits (:meth:`RefineScheduler.submit` replaces an older one). A job is

- **superseded** (:func:`pipeline.live.superseded`, beside the rules that apply an outcome
  to the track) when a newer measurement replaced the one it fits (the code moved, or left):
  its outcome would be discarded, so it is dropped unrun and counted (``refinements_dropped``).
  The per-code distances of several codes are never superseded: a newer measurement of the
  same still scene takes them.
- **due** (:func:`due`) once a later frame re-read the code where it was measured: while a
  code moves, every frame is measured afresh and a fit of any one of them would be stale
  before it lands. Several codes' own distances are due at once: their results wait for them
  to be placed in the zone.

The thread runs at a lower scheduling priority (:data:`REFINE_NICE`), so on a busy machine it
takes what the scan threads leave and never delays a frame. A job's outcome lands on the
track (:meth:`TrackState.land`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import threading
from collections.abc import Callable

from fzascan.pipeline.live import Refined, Track, superseded

from .state import WorkerState
from .track import TrackState

log = logging.getLogger("fzascan.worker")

#: Niceness the refinement thread adds to its own (Linux schedules threads one by one): the
#: scan threads keep the cores while frames arrive; the refinement runs in what they leave.
REFINE_NICE = 10


def lower_thread_priority(by: int) -> bool:
    """Make the calling thread ``by`` steps nicer (Linux: a thread is its own scheduling
    entity; elsewhere this would change the whole process, so it is not done there); whether
    it was done."""
    if not sys.platform.startswith("linux"):
        return False
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + by)
    except OSError:
        return False
    return True


@dataclasses.dataclass(frozen=True)
class RefineJob:
    """A refinement to run: the work, the measurement (track) it refines, and the sequence of
    the frame it was measured on."""

    run: Callable[[], Refined]
    measured: Track
    sequence: int | None


def due(measured: Track, tracked_on: int | None) -> bool:
    """Whether ``measured``'s job should run now: once a later frame re-read the code where it
    was measured (``tracked_on``, the measurement the newest tracked frame re-read); several
    codes' own distances at once."""
    return len(measured.texts) > 1 or tracked_on == measured.distance_sequence


class RefineScheduler:
    """The one waiting refinement job, and the rules for running or dropping it."""

    def __init__(self, *, tracks: TrackState, state: WorkerState) -> None:
        self.tracks = tracks
        self.state = state
        self._cond = threading.Condition()
        self._waiting: RefineJob | None = None

    def submit(self, job: RefineJob) -> None:
        """Make ``job`` the waiting one (an older waiting job is replaced: only the newest waits)."""
        with self._cond:
            self._waiting = job
            self._cond.notify_all()

    def poke(self) -> None:
        """A frame re-read the track: the waiting job may be due now."""
        with self._cond:
            self._cond.notify_all()

    def next_job(self, timeout_s: float) -> RefineJob | None:
        """The waiting job once it is due or superseded (taken out), waiting up to
        ``timeout_s`` for that; ``None`` otherwise."""
        with self._cond:
            if not self._ready():
                self._cond.wait(timeout_s)  # woken by a new job, a tracked frame or a stop
                if not self._ready():
                    return None
            job, self._waiting = self._waiting, None
            return job

    def take_waiting(self) -> RefineJob | None:
        """The waiting job, due or not (taken out): for a caller that runs it at once."""
        with self._cond:
            job, self._waiting = self._waiting, None
            return job

    def run(self, job: RefineJob) -> None:
        """Run ``job`` and land its outcome on the track, or drop it unrun when superseded."""
        if superseded(job.measured, self.tracks.current()):
            with self.state.lock:
                self.state.refinements_dropped += 1
            return
        try:
            refined = job.run()
        except Exception:
            log.exception("distance refinement of frame %s failed", job.sequence)
            return
        self.tracks.land(job.measured, refined, job.sequence)
        if refined.refinement is not None:
            with self.state.lock:
                self.state.refinements += 1

    def wake(self) -> None:
        """End a wait in :meth:`next_job` now (a stop)."""
        with self._cond:
            self._cond.notify_all()

    def _ready(self) -> bool:
        job = self._waiting
        if job is None:
            return False
        return superseded(job.measured, self.tracks.current()) or due(job.measured, self.tracks.tracked_on())
