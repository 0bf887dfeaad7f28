"""What ``/health`` concludes from the worker's counters: ``ok``, or ``degraded`` with reasons.

The worker's own state says whether frames arrive; these checks find the failures it cannot
see from inside a thread:

- **no results**: frames arrive (one within ``stale_s``) but no result has come for
  ``stale_s`` (since start when there was none): a scan that never ends, or one that fails
  every frame in a way no counter shows.
- **scan errors growing**: ``scan_errors`` rose by ``error_burst`` or more over the last
  ``window_s``. The counter is sampled at each health check (one sample a second at most);
  the baseline is the newest sample at least ``window_s`` old, else the oldest kept.
- **a thread died**: any worker thread that no longer runs, except the capture thread once a
  recording has ended (it returns then) and everything after a stop.

Each check is a small function of (worker, now) returning a reason or None, so more can be
added (the driver's buffer statistics, say) without touching the others.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

Check = Callable[[Any, float], "str | None"]


class HealthWatch:
    """Checks of the worker's health between ``/health`` calls (see the module docstring)."""

    def __init__(self, stale_s: float = 30.0, window_s: float = 60.0, error_burst: int = 5) -> None:
        self.stale_s = stale_s
        self.window_s = window_s
        self.error_burst = error_burst
        self.started_s = time.monotonic()
        self._errors: deque[tuple[float, int]] = deque([(self.started_s, 0)])
        self.checks: list[Check] = [self.no_results, self.errors_growing, self.dead_threads]

    def no_results(self, worker: Any, now: float) -> str | None:
        w = worker.state
        if w.state != "running" or w.last_frame_s is None or now - w.last_frame_s > self.stale_s:
            return None
        since = now - (w.last_result_s if w.last_result_s is not None else self.started_s)
        if since > self.stale_s:
            return f"frames arrive but no result for {since:.0f} s"
        return None

    def errors_growing(self, worker: Any, now: float) -> str | None:
        errors = int(worker.state.scan_errors)
        if now - self._errors[-1][0] >= 1.0 or errors < self._errors[-1][1]:
            self._errors.append((now, errors))
        while len(self._errors) > 1 and now - self._errors[1][0] >= self.window_s:
            self._errors.popleft()  # keep one baseline at least window_s old
        grown = errors - self._errors[0][1]
        if grown >= self.error_burst:
            return f"{grown} scan errors in the last {max(now - self._errors[0][0], 0):.0f} s"
        return None

    def dead_threads(self, worker: Any, now: float) -> str | None:
        state = worker.state.state
        if state == "stopped":
            return None
        dead = [
            name
            for name, alive in worker.threads_alive().items()
            if not alive and not (name == "fzascan-capture" and state == "ended")
        ]
        return f"worker thread(s) died: {', '.join(sorted(dead))}" if dead else None

    def problems(self, worker: Any, now: float | None = None) -> list[str]:
        now = time.monotonic() if now is None else now
        return [reason for check in self.checks if (reason := check(worker, now)) is not None]


class LimitsCollector:
    """Prometheus view of the service's limits at work: uploads refused, timed out or
    abandoned, streaming subscribers refused, journal retention, health problems."""

    def __init__(self, ctx: Any) -> None:
        self.ctx = ctx

    def collect(self) -> Any:
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        c = self.ctx
        up = c.uploads.stats()
        uploads = CounterMetricFamily("fzascan_uploads", "Uploads by outcome at the pool", labels=["outcome"])
        for outcome in ("scheduled", "refused_busy", "timed_out", "abandoned"):
            uploads.add_metric([outcome], up[outcome])
        yield uploads
        yield GaugeMetricFamily(
            "fzascan_uploads_in_flight", "Uploads being scanned or waiting", value=up["in_flight"]
        )
        yield CounterMetricFamily(
            "fzascan_stream_refused",
            "Streaming subscriptions refused at the cap",
            value=c.broadcaster.refused,
        )
        ret = c.retention.stats()
        deleted = CounterMetricFamily(
            "fzascan_journal_deleted", "Results deleted by retention", labels=["reason"]
        )
        deleted.add_metric(["age"], ret["deleted_by_age"])
        deleted.add_metric(["size"], ret["deleted_by_size"])
        yield deleted
        if ret["data_mb"] is not None:
            yield GaugeMetricFamily(
                "fzascan_journal_bytes", "Journal data in use", value=ret["data_mb"] * 2**20
            )
        problems = c.health.problems(c.worker)
        yield GaugeMetricFamily("fzascan_health_problems", "Reasons /health is degraded", value=len(problems))
