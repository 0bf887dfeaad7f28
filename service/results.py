"""Result journal and fan-out to streaming clients.

Every result gets a monotonically increasing id and is written to SQLite (WAL mode, synchronous
FULL) *before* it is broadcast, so a client that reconnects with the last id it saw gets
exactly what it missed, even across a restart of the service.

Each streaming client has its own bounded queue, filled from the worker thread through the
event loop; a client whose queue overflows is marked and disconnected by its own sender, so
it never slows the worker or the other clients.

Payloads are sensitive: :func:`payload_hash` is what logs carry.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import sqlite3
import threading
import time
from collections import deque
from collections.abc import Iterable
from pathlib import Path
from typing import Any


def payload_hash(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:12]


class JournalError(RuntimeError):
    """The journal cannot be written (full disk, read-only file, corrupt database)."""


class Journal:
    """Append-only SQLite journal of result records (JSON objects)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS results (id INTEGER PRIMARY KEY AUTOINCREMENT, "
                "created_s REAL NOT NULL, record TEXT NOT NULL)"
            )
        except (OSError, sqlite3.Error) as exc:
            raise JournalError(f"{self.path}: cannot open the journal: {exc}") from None

    def append(self, record: dict[str, Any]) -> dict[str, Any]:
        """Store ``record`` and return it with its ``id`` (and ``created_s``)."""
        created = time.time()
        with self._lock:
            try:
                cur = self._db.execute(
                    "INSERT INTO results (created_s, record) VALUES (?, ?)", (created, json.dumps(record))
                )
            except sqlite3.Error as exc:
                raise JournalError(f"{self.path}: cannot write a result: {exc}") from None
        return {"id": int(cur.lastrowid or 0), "created_s": created, **record}

    def _rows(self, sql: str, args: Iterable[Any]) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._db.execute(sql, tuple(args)).fetchall()
        return [{"id": r[0], "created_s": r[1], **json.loads(r[2])} for r in rows]

    def after(self, after_id: int, limit: int = 100) -> list[dict[str, Any]]:
        return self._rows(
            "SELECT id, created_s, record FROM results WHERE id > ? ORDER BY id LIMIT ?", (after_id, limit)
        )

    def get(self, result_id: int) -> dict[str, Any] | None:
        rows = self._rows("SELECT id, created_s, record FROM results WHERE id = ?", (result_id,))
        return rows[0] if rows else None

    def latest(self) -> dict[str, Any] | None:
        rows = self._rows("SELECT id, created_s, record FROM results ORDER BY id DESC LIMIT 1", ())
        return rows[0] if rows else None

    def last_id(self) -> int:
        latest = self.latest()
        return 0 if latest is None else int(latest["id"])

    # -- outbox cursors: consumers that resume from the journal (the NATS publisher) ----------
    def _outbox_tables(self) -> None:
        """Created on first use, so a journal that never had a consumer stays as it was."""
        self._db.execute(
            "CREATE TABLE IF NOT EXISTS cursors (name TEXT PRIMARY KEY, last_id INTEGER NOT NULL)"
        )
        self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")

    def cursor(self, name: str) -> int:
        """The last result id consumer ``name`` has durably handed on (0: none yet)."""
        with self._lock:
            try:
                self._outbox_tables()
                row = self._db.execute("SELECT last_id FROM cursors WHERE name = ?", (name,)).fetchone()
            except sqlite3.Error as exc:
                raise JournalError(f"{self.path}: cannot read cursor {name!r}: {exc}") from None
        return 0 if row is None else int(row[0])

    def set_cursor(self, name: str, last_id: int) -> None:
        with self._lock:
            try:
                self._outbox_tables()
                self._db.execute(
                    "INSERT INTO cursors (name, last_id) VALUES (?, ?) "
                    "ON CONFLICT(name) DO UPDATE SET last_id = excluded.last_id",
                    (name, int(last_id)),
                )
            except sqlite3.Error as exc:
                raise JournalError(f"{self.path}: cannot write cursor {name!r}: {exc}") from None

    def installation_id(self) -> str:
        """A random id made once per journal: with a result id it names a result uniquely
        across kiosks (a new journal restarts result ids, so it gets a new installation id)."""
        import uuid

        with self._lock:
            try:
                self._outbox_tables()
                self._db.execute(
                    "INSERT OR IGNORE INTO meta (key, value) VALUES ('installation_id', ?)",
                    (uuid.uuid4().hex,),
                )
                row = self._db.execute("SELECT value FROM meta WHERE key = 'installation_id'").fetchone()
            except sqlite3.Error as exc:
                raise JournalError(f"{self.path}: cannot read the installation id: {exc}") from None
        return str(row[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()


class RepeatTracker:
    """Says whether a payload is new or a repeat within ``window_s`` (a kiosk must not act
    twice on the same code); keyed by hash, so no payload text is kept."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._seen: dict[str, float] = {}

    def check(self, text: str, now: float) -> bool:
        """True when ``text`` is new (not seen within the window); records the sighting."""
        key = payload_hash(text)
        last = self._seen.get(key)
        self._seen[key] = now
        if len(self._seen) > 10_000:  # forget what is long outside the window
            cutoff = now - self.window_s
            self._seen = {k: t for k, t in self._seen.items() if t >= cutoff}
        return last is None or now - last > self.window_s


class Subscriber:
    """One streaming client's bounded buffer; used only on the event loop's thread."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.items: deque[dict[str, Any]] = deque()
        self.ready = asyncio.Event()
        self.overflowed = False

    def offer(self, record: dict[str, Any]) -> bool:
        if self.overflowed:
            return False
        if len(self.items) >= self.size:
            self.overflowed = True  # its sender closes it; nobody waits for it
        else:
            self.items.append(record)
        self.ready.set()
        return not self.overflowed

    async def next_batch(self) -> list[dict[str, Any]]:
        """Wait for results; an empty list means the client overflowed and must go."""
        while not self.items and not self.overflowed:
            self.ready.clear()
            await self.ready.wait()
        if self.overflowed:
            return []
        batch = list(self.items)
        self.items.clear()
        return batch


class Broadcaster:
    """Fan-out of journaled results to per-client bounded buffers on one event loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop, queue_size: int) -> None:
        self.loop = loop
        self.queue_size = queue_size
        self.subscribers: set[Subscriber] = set()
        self.overflows = 0
        self.refused = 0  # subscriptions refused at max_stream_clients (counted by the routes)

    def subscribe(self) -> Subscriber:
        sub = Subscriber(self.queue_size)
        self.subscribers.add(sub)
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        self.subscribers.discard(sub)

    def _deliver(self, record: dict[str, Any]) -> None:
        for sub in list(self.subscribers):
            was = sub.overflowed
            if not sub.offer(record) and not was:
                self.overflows += 1

    def publish(self, record: dict[str, Any]) -> None:
        """Thread-safe: called from the worker thread."""
        self.loop.call_soon_threadsafe(self._deliver, record)
