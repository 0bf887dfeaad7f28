"""Every journaled result to NATS JetStream: the journal is the outbox.

A kiosk's results must reach a backend even when the kiosk or the broker was offline, and a
payment event must be acted on once. The publisher therefore never takes results from the
worker; it reads the journal after a persisted cursor (the last result JetStream
acknowledged), in id order, on its own thread and event loop. The worker only *wakes* it
(:meth:`FleetPublisher.notify`, a non-blocking call), so a slow or absent broker never slows
scanning; results journaled meanwhile are published on reconnect, then the publisher goes on
live.

Exactly once, in order:

- every message carries ``Nats-Msg-Id: <installation id>:<result id>``; JetStream stores a
  re-sent id once within the stream's duplicate window;
- on every (re)connect the publisher reads the stream's last message on its subject and, if
  that is one of its own results beyond the cursor (acknowledged, but the acknowledgement
  lost with the connection), moves the cursor past it, which covers outages longer than the
  duplicate window;
- results are published one at a time, each acknowledged before the next, so the stream holds
  them in id order whatever fails in between.

The cursor is written to the journal after each batch (at most :data:`BATCH` results), so a
crash re-sends at most one batch, which the two rules above store once.

Subjects are ``fzascan.<site>.<camera>.results``; tokens are reduced to ``[A-Za-z0-9_-]`` so
a host name or camera id cannot add subject levels or wildcards (and MQTT clients of the
same server see ``fzascan/<site>/<camera>/results``). Credentials never reach the logs:
URLs are shown without their user part and errors are scrubbed of every configured secret.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import re
import socket
import ssl
import threading
import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any

from .results import Journal, JournalError

if TYPE_CHECKING:
    from prometheus_client import CollectorRegistry

    from .settings import Settings

log = logging.getLogger("fzascan.fleet")

CURSOR = "nats"  # the journal's cursor row for this publisher
BATCH = 100  # results read from the journal at a time (and published before the cursor is saved)
STREAM_SUBJECTS = ("fzascan.>",)
_TOKEN_BAD = re.compile(r"[^A-Za-z0-9_-]+")
_URL_USERINFO = re.compile(r"(//)[^/@\s]*@")


def subject_token(text: str) -> str:
    """``text`` as one subject token: runs of anything but letters, digits, ``_`` and ``-``
    (dots, wildcards, spaces, slashes, ``#`` and ``+`` for MQTT) become one ``-``."""
    token = _TOKEN_BAD.sub("-", text).strip("-")
    return token or "unknown"


def results_subject(site: str, camera: str) -> str:
    return f"fzascan.{subject_token(site)}.{subject_token(camera)}.results"


def redact_url(url: str) -> str:
    """A server URL without its ``user:password@`` part."""
    return _URL_USERINFO.sub(r"\1***@", url)


@dataclasses.dataclass(frozen=True)
class FleetConfig:
    """What the publisher needs, from :class:`~service.settings.Settings`."""

    servers: tuple[str, ...]
    stream: str
    subject: str
    retention: str = "limits"
    max_age_s: float | None = None
    duplicate_window_s: float = 120.0
    reconnect_wait_s: float = 2.0
    ack_timeout_s: float = 5.0
    user: str | None = None
    password: str | None = dataclasses.field(default=None, repr=False)
    token: str | None = dataclasses.field(default=None, repr=False)
    nkey_seed_file: str | None = None
    creds_file: str | None = None
    tls_ca_file: str | None = None
    tls_cert_file: str | None = None
    tls_key_file: str | None = None

    @classmethod
    def from_settings(cls, settings: Settings, camera_id: str) -> FleetConfig:
        assert settings.nats_url is not None
        site = settings.site or socket.gethostname()
        camera = settings.camera_name or camera_id

        def path(p: object) -> str | None:
            return None if p is None else str(p)

        return cls(
            servers=tuple(s.strip() for s in settings.nats_url.split(",") if s.strip()),
            stream=settings.nats_stream,
            subject=results_subject(site, camera),
            retention=settings.nats_retention,
            max_age_s=settings.nats_max_age_s,
            duplicate_window_s=settings.nats_duplicate_window_s,
            reconnect_wait_s=settings.nats_reconnect_wait_s,
            ack_timeout_s=settings.nats_ack_timeout_s,
            user=settings.nats_user,
            password=None if settings.nats_password is None else settings.nats_password.get_secret_value(),
            token=None if settings.nats_token is None else settings.nats_token.get_secret_value(),
            nkey_seed_file=path(settings.nats_nkey_seed),
            creds_file=path(settings.nats_creds),
            tls_ca_file=path(settings.nats_tls_ca),
            tls_cert_file=path(settings.nats_tls_cert),
            tls_key_file=path(settings.nats_tls_key),
        )

    def secrets(self) -> list[str]:
        return [s for s in (self.password, self.token) if s]

    def scrub(self, text: str) -> str:
        """``text`` (an error message) with URL credentials and every configured secret masked."""
        text = redact_url(text)
        for secret in self.secrets():
            text = text.replace(secret, "***")
        return text

    def connect_options(self) -> dict[str, Any]:
        """Keyword arguments for ``nats.connect`` (authentication and TLS)."""
        opts: dict[str, Any] = {"servers": list(self.servers)}
        if self.user is not None:
            opts["user"], opts["password"] = self.user, self.password
        if self.token is not None:
            opts["token"] = self.token
        if self.nkey_seed_file is not None:
            opts["nkeys_seed"] = self.nkey_seed_file
        if self.creds_file is not None:
            opts["user_credentials"] = self.creds_file
        if self.tls_ca_file is not None or self.tls_cert_file is not None:
            context = ssl.create_default_context(cafile=self.tls_ca_file)
            if self.tls_cert_file is not None:
                context.load_cert_chain(self.tls_cert_file, self.tls_key_file)
            opts["tls"] = context
        return opts


class FleetError(ValueError):
    """The fleet publisher cannot be set up (its settings name unusable files)."""


@dataclasses.dataclass
class FleetState:
    state: str = "starting"  # starting | connecting | connected | disconnected | error | stopped
    server: str | None = None
    cursor: int = 0
    published: int = 0  # acknowledged and stored
    duplicates: int = 0  # acknowledged as already stored (a re-send after a lost acknowledgement)
    rejected: int = 0  # refused by the broker for good (larger than its max_payload), logged by id
    errors: int = 0
    reconnects: int = 0
    stream_created: bool = False
    last_error: str | None = None
    last_ack_s: float | None = None


class FleetPublisher:
    """Publishes the journal after its cursor to JetStream, on its own thread and loop."""

    def __init__(self, journal: Journal, config: FleetConfig) -> None:
        self.journal = journal
        self.config = config
        try:  # a missing or unreadable credentials or TLS file stops the start, with its name
            self._connect_options = config.connect_options()
        except (OSError, ssl.SSLError) as exc:
            raise FleetError(f"NATS TLS set-up: {config.scrub(str(exc))}") from None
        self.installation_id = journal.installation_id()
        self.state = FleetState(cursor=journal.cursor(CURSOR))
        self._saved_cursor = self.state.cursor
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._wake: asyncio.Event | None = None
        self._stopping: asyncio.Event | None = None
        self._reconnected: asyncio.Event | None = None
        self._need_setup = True

    # -- the worker's side: never blocks -----------------------------------------------------
    def notify(self, record: dict[str, Any] | None = None) -> None:
        """A result was journaled: wake the publisher (thread-safe, returns at once)."""
        loop, wake = self._loop, self._wake
        if loop is None or wake is None:
            return  # not started yet: it reads the journal when it starts
        with contextlib.suppress(RuntimeError):  # the loop closed: stopping
            loop.call_soon_threadsafe(wake.set)

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="fzascan-nats", daemon=True)
        self._thread.start()
        self._started.wait(5.0)
        log.info(
            "publishing results to %s, stream %s, subject %s, after result %d",
            ", ".join(redact_url(s) for s in self.config.servers),
            self.config.stream,
            self.config.subject,
            self.state.cursor,
        )

    def stop(self, timeout_s: float = 5.0) -> None:
        loop, stopping = self._loop, self._stopping
        if loop is not None and stopping is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._signal_stop)
        if self._thread is not None:
            self._thread.join(timeout_s + 2.0)
        self.state.state = "stopped"

    def _signal_stop(self) -> None:
        for event in (self._stopping, self._wake, self._reconnected):
            if event is not None:
                event.set()

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(self._main())
        finally:
            self._loop = None
            loop.close()

    async def _main(self) -> None:
        self._wake = asyncio.Event()
        self._stopping = asyncio.Event()
        self._reconnected = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        self._started.set()
        stop = asyncio.create_task(self._stopping.wait())
        while True:
            runner = asyncio.create_task(self._serve())
            await asyncio.wait({runner, stop}, return_when=asyncio.FIRST_COMPLETED)
            if self._stopping.is_set():
                break
            exc = runner.exception() if not runner.cancelled() else None
            if exc is not None:  # an unforeseen fault must not end publishing for good
                self._error("publisher", exc)
                log.error("publisher fault", exc_info=exc)
            self.state.state = "error"
            await self._sleep(self.config.reconnect_wait_s)
            if self._stopping.is_set():
                break
        if not runner.done() and self.state.state == "connected":
            # let a publish in flight finish (a connect that waits for a broker is cancelled)
            with contextlib.suppress(TimeoutError, asyncio.CancelledError):
                await asyncio.wait_for(asyncio.shield(runner), 1.0 + self.config.ack_timeout_s)
        if not runner.done():
            runner.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await runner
        stop.cancel()
        self._save_cursor()

    # -- the publishing loop -----------------------------------------------------------------
    async def _sleep(self, seconds: float) -> None:
        """Sleep, cut short by stop."""
        assert self._stopping is not None
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._stopping.wait(), seconds)

    async def _wait_event(self, event: asyncio.Event, seconds: float) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(event.wait(), seconds)

    def _error(self, what: str, exc: BaseException) -> None:
        self.state.errors += 1
        self.state.last_error = self.config.scrub(f"{what}: {type(exc).__name__}: {exc}")
        log.warning("%s", self.state.last_error)

    async def _serve(self) -> None:
        import nats

        assert self._stopping is not None
        cfg = self.config

        async def on_error(exc: Exception) -> None:
            self.state.last_error = cfg.scrub(f"{type(exc).__name__}: {exc}")

        async def on_disconnected() -> None:
            if not self._stopping or not self._stopping.is_set():
                self.state.state = "disconnected"
                log.warning("broker disconnected; results stay in the journal until it is back")

        async def on_reconnected() -> None:
            self.state.reconnects += 1
            self.state.state = "connected"
            self._need_setup = True
            log.info("broker reconnected (%s)", self._server_name(nc))
            assert self._reconnected is not None and self._wake is not None
            self._reconnected.set()
            self._wake.set()

        self.state.state = "connecting"
        nc = await nats.connect(
            **self._connect_options,
            name=f"fzascan {cfg.subject}",
            allow_reconnect=True,
            max_reconnect_attempts=-1,  # a kiosk waits for its broker forever
            reconnect_time_wait=cfg.reconnect_wait_s,
            connect_timeout=max(1.0, min(5.0, cfg.ack_timeout_s)),
            error_cb=on_error,
            disconnected_cb=on_disconnected,
            reconnected_cb=on_reconnected,
        )
        try:
            self.state.state = "connected"
            self.state.server = self._server_name(nc)
            log.info("broker connected (%s)", self.state.server)
            await self._pump(nc)
        finally:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(nc.close(), 2.0)

    @staticmethod
    def _server_name(nc: Any) -> str | None:
        url = getattr(nc, "connected_url", None)
        return None if url is None else redact_url(url.geturl())

    async def _pump(self, nc: Any) -> None:
        import nats.errors

        assert self._stopping is not None and self._wake is not None and self._reconnected is not None
        js = nc.jetstream(timeout=self.config.ack_timeout_s)
        while not self._stopping.is_set():
            if not nc.is_connected:
                self._reconnected.clear()
                await self._wait_event(self._reconnected, 1.0)
                continue
            try:
                if self._need_setup:
                    await self._setup(js)
                    self._need_setup = False
                self._wake.clear()  # before reading, so a result journaled meanwhile wakes us
                rows = self.journal.after(self.state.cursor, BATCH)
                if not rows:
                    self._save_cursor()
                    await self._wait_event(self._wake, 1.0)
                    continue
                for row in rows:
                    if self._stopping.is_set():
                        break
                    await self._publish(js, row)
            except JournalError as exc:
                self._error("journal", exc)
                await self._sleep(self.config.reconnect_wait_s)
            except (TimeoutError, nats.errors.Error, OSError) as exc:
                self._error(f"publish after result {self.state.cursor}", exc)
                if nc.is_connected:
                    self.state.state = "error"
                self._need_setup = True
                await self._sleep(self.config.reconnect_wait_s)
            finally:
                self._save_cursor()

    async def _publish(self, js: Any, row: dict[str, Any]) -> None:
        import nats.errors

        result_id = int(row["id"])
        data = json.dumps(row).encode()
        headers = {"Nats-Msg-Id": f"{self.installation_id}:{result_id}"}
        try:
            ack = await js.publish(
                self.config.subject,
                data,
                timeout=self.config.ack_timeout_s,
                stream=self.config.stream,
                headers=headers,
            )
        except nats.errors.MaxPayloadError as exc:
            # no retry can ever store it: say so by id (never by payload) and go on
            self.state.rejected += 1
            self._error(f"result {result_id} not published ({len(data)} bytes)", exc)
            log.error(
                "result %d (%d bytes) exceeds the broker's max_payload; not published", result_id, len(data)
            )
        else:
            if ack.duplicate:
                self.state.duplicates += 1
            else:
                self.state.published += 1
            self.state.last_ack_s = time.time()
        self.state.cursor = result_id
        self.state.state = "connected"

    async def _setup(self, js: Any) -> None:
        """Make sure the stream exists, then move the cursor past results already stored."""
        from nats.js import api
        from nats.js.errors import BadRequestError, NotFoundError

        cfg = self.config
        try:
            await js.stream_info(cfg.stream)
        except NotFoundError:
            stream = api.StreamConfig(
                name=cfg.stream,
                subjects=list(STREAM_SUBJECTS),
                storage=api.StorageType.FILE,
                retention=api.RetentionPolicy(cfg.retention),
                max_age=cfg.max_age_s,
                duplicate_window=cfg.duplicate_window_s,
            )
            try:
                await js.add_stream(stream)
                self.state.stream_created = True
                log.info(
                    "created stream %s (subjects %s, %s retention)",
                    cfg.stream,
                    ", ".join(STREAM_SUBJECTS),
                    cfg.retention,
                )
            except BadRequestError as exc:  # created meanwhile by another kiosk, or subjects overlap
                log.warning("stream %s not created: %s", cfg.stream, cfg.scrub(str(exc)))
        # An operator's account may deny stream inspection: any other error is left to the
        # publishes to report.
        await self._reconcile(js)

    async def _reconcile(self, js: Any) -> None:
        """A result stored whose acknowledgement was lost (the connection dropped) is past the
        cursor: the subject's last message says so, whatever the duplicate window."""
        import nats.errors

        try:
            last = await js.get_last_msg(self.config.stream, self.config.subject)
        except (TimeoutError, nats.errors.Error):
            return  # nothing stored on the subject yet, or not allowed to look
        msg_id = (last.headers or {}).get("Nats-Msg-Id", "")
        installation, _, result = str(msg_id).partition(":")
        if installation != self.installation_id or not result.isdigit():
            return
        stored = int(result)
        if self.state.cursor < stored <= self.journal.last_id():
            log.info("results %d-%d already in the stream; cursor moved", self.state.cursor + 1, stored)
            self.state.cursor = stored

    def _save_cursor(self) -> None:
        if self.state.cursor == self._saved_cursor:
            return
        try:
            self.journal.set_cursor(CURSOR, self.state.cursor)
            self._saved_cursor = self.state.cursor
        except JournalError as exc:
            self._error("saving the cursor", exc)

    # -- observability -----------------------------------------------------------------------
    def lag(self) -> tuple[int, float | None]:
        """Results journaled but not yet acknowledged, and the age of the oldest one in s."""
        try:
            pending = self.journal.after(self.state.cursor, 1)
            last = self.journal.last_id()
        except JournalError:
            return 0, None
        if not pending:
            return 0, 0.0
        return max(0, last - self.state.cursor), max(0.0, time.time() - float(pending[0]["created_s"]))

    def health(self) -> dict[str, Any]:
        lag_results, lag_s = self.lag()
        s = self.state
        return {
            "state": s.state,
            "server": s.server,
            "stream": self.config.stream,
            "subject": self.config.subject,
            "cursor": s.cursor,
            "lag_results": lag_results,
            "lag_s": lag_s,
            "published": s.published,
            "duplicates": s.duplicates,
            "rejected": s.rejected,
            "errors": s.errors,
            "reconnects": s.reconnects,
            "last_error": s.last_error,
            "since_last_ack_s": None if s.last_ack_s is None else time.time() - s.last_ack_s,
        }

    def register_metrics(self, registry: CollectorRegistry) -> None:
        """Gauges read at scrape time, so they cost nothing between scrapes."""
        from prometheus_client import Gauge

        def gauge(name: str, doc: str, value: Callable[[], float]) -> None:
            Gauge(name, doc, registry=registry).set_function(value)

        gauge(
            "fzascan_nats_connected",
            "1 while the NATS broker is connected",
            lambda: float(self.state.state == "connected"),
        )
        gauge(
            "fzascan_nats_publish_lag_results",
            "Results journaled but not acknowledged by JetStream",
            lambda: float(self.lag()[0]),
        )
        gauge(
            "fzascan_nats_publish_lag_seconds",
            "Age of the oldest result not acknowledged",
            lambda: float(self.lag()[1] or 0.0),
        )
        gauge(
            "fzascan_nats_published",
            "Results acknowledged by JetStream since start",
            lambda: float(self.state.published),
        )
        gauge("fzascan_nats_errors", "Publish errors since start", lambda: float(self.state.errors))


async def follow(
    config: FleetConfig,
    subject: str,
    on_record: Callable[[dict[str, Any]], Awaitable[bool] | bool],
    *,
    after_id: int = 0,
    new_only: bool = False,
) -> None:
    """Deliver the stream's results on ``subject`` (wildcards allowed) to ``on_record``, in
    stream order, through an ordered consumer; results with ``id <= after_id`` are skipped
    (the websocket's ``after``). Returns when ``on_record`` returns False."""
    import nats
    from nats.js import api

    # a broker that is not there at the start is an error at once; once connected, a broker
    # restart is waited for (nats-py reads the option at each reconnect)
    async def quiet(exc: Exception) -> None:  # the caller reports the failure, scrubbed, once
        log.debug("%s", config.scrub(f"{type(exc).__name__}: {exc}"))

    nc = await nats.connect(
        **config.connect_options(),
        name="fzascan tail",
        max_reconnect_attempts=1,
        reconnect_time_wait=0.5,
        error_cb=quiet,
    )
    nc.options["max_reconnect_attempts"] = -1
    try:
        js = nc.jetstream(timeout=config.ack_timeout_s)
        policy = api.DeliverPolicy.NEW if new_only else api.DeliverPolicy.ALL
        sub = await js.subscribe(subject, stream=config.stream, ordered_consumer=True, deliver_policy=policy)
        async for msg in sub.messages:
            try:
                record = json.loads(msg.data)
            except ValueError:
                continue  # not one of ours
            if isinstance(record, dict) and int(record.get("id") or 0) <= after_id:
                continue
            more = on_record(record)
            if isinstance(more, Awaitable):
                more = await more
            if more is False:
                break
        await sub.unsubscribe()
    finally:
        await nc.close()
