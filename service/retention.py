"""Journal retention: a background thread that trims the journal by age and by size.

It runs at start and then every ``interval_s``, off the worker's and the event loop's threads;
:meth:`~service.results.Journal.trim` deletes in small batches, each its own transaction, so a
result the worker journals meanwhile waits for one batch at most. What it did and what the
journal holds are in ``/health`` (``retention``).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from .results import Journal, JournalError

log = logging.getLogger("fzascan.retention")


class Retention:
    def __init__(
        self, journal: Journal, *, max_age_days: float | None, max_mb: float | None, interval_s: float
    ) -> None:
        self.journal = journal
        self.max_age_days = max_age_days
        self.max_mb = max_mb
        self.interval_s = interval_s
        self.deleted_by_age = 0
        self.deleted_by_size = 0
        self.passes = 0
        self.last_pass_s: float | None = None
        self.last_error: str | None = None
        self.summary: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fzascan-retention", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)

    def run_once(self) -> None:
        max_age_s = None if self.max_age_days is None else self.max_age_days * 86_400.0
        max_bytes = None if self.max_mb is None else int(self.max_mb * 1024 * 1024)
        try:
            done = self.journal.trim(max_age_s=max_age_s, max_bytes=max_bytes, stop=self._stop)
            self.summary = self.journal.summary()
        except JournalError as exc:
            self.last_error = str(exc)
            log.error("journal retention failed: %s", exc)
            return
        except Exception as exc:  # the thread must survive to try again next interval
            self.last_error = f"{type(exc).__name__}: {exc}"
            log.exception("journal retention failed")
            return
        self.deleted_by_age += done["by_age"]
        self.deleted_by_size += done["by_size"]
        self.passes += 1
        self.last_pass_s = time.time()
        if done["by_age"] or done["by_size"]:
            log.info("journal retention: %d results past age, %d for size", done["by_age"], done["by_size"])

    def _run(self) -> None:
        while not self._stop.is_set():
            self.run_once()
            self._stop.wait(self.interval_s)

    def stats(self) -> dict[str, Any]:
        oldest = self.summary.get("oldest_created_s")
        return {
            "max_age_days": self.max_age_days,
            "max_mb": self.max_mb,
            "interval_s": self.interval_s,
            "passes": self.passes,
            "deleted_by_age": self.deleted_by_age,
            "deleted_by_size": self.deleted_by_size,
            "rows": self.summary.get("rows"),
            "oldest_age_s": None if oldest is None else time.time() - oldest,
            "data_mb": None if "data_bytes" not in self.summary else self.summary["data_bytes"] / 2**20,
            "last_error": self.last_error,
        }
