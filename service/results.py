"""Result journal and fan-out to streaming clients.

Every result gets a monotonically increasing id and is written to SQLite (WAL mode, synchronous
FULL) *before* it is broadcast, so a client that reconnects with the last id it saw gets
exactly what it missed, even across a restart of the service.

Each streaming client has its own bounded queue, filled from the worker thread through the
event loop; a client whose queue overflows is marked and disconnected by its own sender, so
it never slows the worker or the other clients.

Payloads are sensitive: :func:`payload_hash` is what logs carry, an HMAC keyed by a
per-installation secret kept beside the journal (:func:`load_payload_key`): an unsalted hash of
a short payload is reversed by guessing (the bundled recording's 8 payloads fell to 3 200
guesses). The journal is trimmed by age and size (:meth:`Journal.trim`), in small batches so
the worker's writes never wait long.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import json
import math
import os
import secrets
import sqlite3
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

# until the service loads the installation's key, a random one per process: hashes then
# correlate only within one run, and are never a plain (guessable) SHA-256
_payload_key = secrets.token_bytes(32)


def payload_hash(text: str) -> str:
    """16 hex digits of HMAC-SHA256(installation key, payload): the same payload gives the same
    name in every log line and across restarts, and nobody without the key can test guesses."""
    digest = hmac.new(_payload_key, text.encode("utf-8", "surrogatepass"), hashlib.sha256)
    return digest.hexdigest()[:16]


def set_payload_key(key: bytes) -> None:
    global _payload_key
    _payload_key = bytes(key)


def load_payload_key(journal_path: str | Path) -> bytes:
    """The installation's payload key: ``<journal>.key`` beside the journal (32 random bytes,
    hex, mode 0600), created on first use. An unreadable key file stops the service: a new key
    would silently rename every payload in the logs."""
    path = Path(journal_path)
    path = path.with_name(path.name + ".key")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            return bytes.fromhex(path.read_text().strip())
        with os.fdopen(fd, "w") as f:
            key = secrets.token_bytes(32)
            f.write(key.hex() + "\n")
        return key
    except (OSError, ValueError) as exc:
        raise JournalError(f"{path}: cannot read or create the payload key: {exc}") from None


class JournalError(RuntimeError):
    """The journal cannot be written (full disk, read-only file, corrupt database)."""


class Journal:
    """Append-only SQLite journal of result records (JSON objects)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self.commits = 0  # write transactions of results committed (each one fsync)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS results (id INTEGER PRIMARY KEY AUTOINCREMENT, "
                "created_s REAL NOT NULL, record TEXT NOT NULL)"
            )
            # retention by age and the repeat state's restore read by time
            self._db.execute("CREATE INDEX IF NOT EXISTS results_created ON results (created_s)")
        except (OSError, sqlite3.Error) as exc:
            raise JournalError(f"{self.path}: cannot open the journal: {exc}") from None

    def append(self, record: dict[str, Any]) -> dict[str, Any]:
        """Store ``record`` and return it with its ``id`` (and ``created_s``)."""
        return self.append_many([record])[0]

    def append_many(self, records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
        """Store ``records`` in one transaction and return them with their ids, in order.

        Synchronous FULL makes every commit an fsync (10-100 ms on a kiosk's SD card): the
        publisher journals the results of one wake-up together, so a burst costs one fsync,
        not one per result. All or none: a failure rolls the group back (``JournalError``)."""
        if not records:
            return []
        stored: list[dict[str, Any]] = []
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    for record in records:
                        created = time.time()
                        cur = self._db.execute(
                            "INSERT INTO results (created_s, record) VALUES (?, ?)",
                            (created, json.dumps(record)),
                        )
                        stored.append({"id": int(cur.lastrowid or 0), "created_s": created, **record})
                    self._commit()
                except BaseException:
                    with contextlib.suppress(sqlite3.Error):
                        self._db.execute("ROLLBACK")
                    raise
            except sqlite3.Error as exc:
                raise JournalError(f"{self.path}: cannot write a result: {exc}") from None
        return stored

    def _commit(self) -> None:
        """End the open write transaction: the fsync a group of results shares (called with
        the lock held); :attr:`commits` counts them."""
        self._db.execute("COMMIT")
        self.commits += 1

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

    def payloads_since(self, created_s: float) -> list[tuple[float, str]]:
        """(time, text) of every decoded code journaled at or after ``created_s`` (codes
        reported outside the kiosk's zone were not sightings and are left out). SQLite's
        JSON functions pick the texts out, so a long window does not parse every record; a
        record SQLite calls invalid JSON (Python's ``NaN`` in an old record) is parsed here."""
        fast = (
            "SELECT r.created_s, json_extract(c.value, '$.text') FROM results AS r, "
            "json_each(CASE WHEN json_valid(r.record) THEN r.record ELSE '{}' END, '$.codes') AS c "
            "WHERE r.created_s >= ? AND coalesce(json_extract(c.value, '$.in_zone'), 1) != 0 ORDER BY r.id"
        )
        slow = "SELECT created_s, record FROM results WHERE created_s >= ? AND NOT json_valid(record)"
        with self._lock:
            try:
                rows = self._db.execute(fast, (created_s,)).fetchall()
                odd = self._db.execute(slow, (created_s,)).fetchall()
            except sqlite3.Error as exc:
                raise JournalError(f"{self.path}: cannot read recent payloads: {exc}") from None
        out = [(float(t), text) for t, text in rows if isinstance(text, str)]
        for t, record in odd:
            try:
                codes = json.loads(record).get("codes") or []
            except (ValueError, AttributeError):
                continue  # not a result record at all: nothing to remember
            out += [
                (float(t), c["text"])
                for c in codes
                if isinstance(c, dict)
                and isinstance(c.get("text"), str)
                and c.get("in_zone", True) is not False
            ]
        return out

    # -- retention ------------------------------------------------------------------------------
    def data_bytes(self) -> int:
        """Bytes of the database's pages in use (freed pages are reused, not counted)."""
        with self._lock:
            try:
                pages = self._db.execute("PRAGMA page_count").fetchone()[0]
                free = self._db.execute("PRAGMA freelist_count").fetchone()[0]
                size = self._db.execute("PRAGMA page_size").fetchone()[0]
            except sqlite3.Error as exc:
                raise JournalError(f"{self.path}: cannot read the journal's size: {exc}") from None
        return int((pages - free) * size)

    def _delete_batch(self, where: str, args: tuple[Any, ...], batch: int) -> int:
        """Delete up to ``batch`` of the oldest rows matching ``where``, never the newest row
        (so the last id survives any trim); the lock is held for one batch only."""
        with self._lock:
            try:
                cur = self._db.execute(
                    "DELETE FROM results WHERE id IN (SELECT id FROM results WHERE "
                    f"{where} AND id < (SELECT MAX(id) FROM results) ORDER BY id LIMIT ?)",
                    (*args, batch),
                )
            except sqlite3.Error as exc:
                raise JournalError(f"{self.path}: cannot trim the journal: {exc}") from None
        return max(cur.rowcount, 0)

    def _unpublished_floor(self) -> int:
        """The lowest id a journal consumer (the outbox cursors) has handed on; rows above it
        are kept by the age limit (the size limit still applies: a full disk is worse)."""
        with self._lock:
            try:
                has = self._db.execute(
                    "SELECT 1 FROM sqlite_master WHERE type='table' AND name='cursors'"
                ).fetchone()
                row = self._db.execute("SELECT MIN(last_id) FROM cursors").fetchone() if has else None
            except sqlite3.Error as exc:
                raise JournalError(f"{self.path}: cannot read the journal's cursors: {exc}") from None
        return 2**63 - 1 if row is None or row[0] is None else int(row[0])

    def trim(
        self,
        *,
        max_age_s: float | None,
        max_bytes: int | None,
        batch: int = 200,
        stop: threading.Event | None = None,
    ) -> dict[str, int]:
        """Delete results older than ``max_age_s`` and then the oldest until the data fits in
        ``max_bytes``, ``batch`` rows per transaction (``stop`` ends it between batches); how
        many went for each reason."""
        by_age = by_size = 0

        def go_on() -> bool:
            return stop is None or not stop.is_set()

        if max_age_s is not None:
            cutoff, floor = time.time() - max_age_s, self._unpublished_floor()
            while (
                go_on() and (n := self._delete_batch("created_s < ? AND id <= ?", (cutoff, floor), batch)) > 0
            ):
                by_age += n
        if max_bytes is not None:
            while go_on() and self.data_bytes() > max_bytes and (n := self._delete_batch("1", (), batch)) > 0:
                by_size += n
        return {"by_age": by_age, "by_size": by_size}

    def summary(self) -> dict[str, Any]:
        """Rows, the oldest row's time and the data size (a full count: for the retention pass,
        not for every request)."""
        with self._lock:
            try:
                rows, oldest = self._db.execute("SELECT COUNT(*), MIN(created_s) FROM results").fetchone()
            except sqlite3.Error as exc:
                raise JournalError(f"{self.path}: cannot summarise the journal: {exc}") from None
        return {"rows": int(rows), "oldest_created_s": oldest, "data_bytes": self.data_bytes()}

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

    @classmethod
    def from_journal(cls, journal: Journal, window_s: float) -> RepeatTracker:
        """A tracker that remembers every payload journaled within the last ``window_s``, so a
        restart (even after ``kill -9``) does not call a code seen moments ago new. Journal
        times are wall-clock; they are mapped onto this process's monotonic clock."""
        tracker = cls(window_s)
        offset = time.monotonic() - time.time()
        for created_s, text in journal.payloads_since(time.time() - window_s):
            key = payload_hash(text)
            tracker._seen[key] = max(tracker._seen.get(key, -math.inf), created_s + offset)
        return tracker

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
