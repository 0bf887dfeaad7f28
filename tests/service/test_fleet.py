"""Results to NATS JetStream, against a real ``nats-server -js`` on 127.0.0.1.

The broker runs in a temporary store directory on a free port, started (and killed, and
restarted on the same port and store) by the fixture; the service is a real uvicorn.
"""

from __future__ import annotations

import asyncio
import json
import logging
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from fzascan.bench.harness import free_port
from fzascan.service.fleet import (
    CURSOR,
    FleetConfig,
    FleetPublisher,
    redact_url,
    results_subject,
    subject_token,
)
from fzascan.service.results import Journal
from fzascan.service.settings import Settings
from tests.service.conftest import PAYLOADS, health, live, settings_for, wait_for
from tests.skips import require, require_command

nats = require("nats")
ROOT = Path(__file__).resolve().parents[2]


def nats_server() -> str:
    """The ``nats-server`` command, or the test skipped (a failure under CI)."""
    return require_command(
        "nats-server",
        path="/usr/sbin:/usr/local/bin",
        reason="test dependency: nats-server is not installed (.ci/setup installs Debian's)",
    )


class Broker:
    """One ``nats-server -js`` process on loopback; ``kill`` and ``start`` keep port and store."""

    def __init__(self, store: Path, *extra: str) -> None:
        self.port = free_port()
        self.store = store
        self.extra = extra
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"nats://127.0.0.1:{self.port}"

    def start(self) -> Broker:
        self.proc = subprocess.Popen(
            [
                nats_server(),
                "-js",
                "-a",
                "127.0.0.1",
                "-p",
                str(self.port),
                "-sd",
                str(self.store),
                *self.extra,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 15
        while True:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5) as s:
                    if s.recv(4).startswith(b"INFO"):
                        return self
            except OSError:
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError("nats-server did not start")
            time.sleep(0.05)

    def kill(self) -> None:
        """SIGKILL: the broker gets no chance to say goodbye."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture
def broker(tmp_path):
    nats_server()
    b = Broker(tmp_path / "nats-store").start()
    try:
        yield b
    finally:
        b.stop()


def stream_messages(url: str, stream: str = "FZASCAN", **auth) -> list[tuple[str, dict, dict]]:
    """Every message stored in ``stream``: (subject, headers, record), in stream order."""

    async def read() -> list[tuple[str, dict, dict]]:
        nc = await nats.connect(url, **auth)
        try:
            js = nc.jetstream()
            info = await js.stream_info(stream)
            out = []
            for seq in range(info.state.first_seq, info.state.last_seq + 1):
                msg = await js.get_msg(stream, seq)
                out.append((msg.subject, dict(msg.headers or {}), json.loads(msg.data)))
            return out
        finally:
            await nc.close()

    return asyncio.run(read())


def stream_config(url: str, stream: str = "FZASCAN"):
    async def read():
        nc = await nats.connect(url)
        try:
            return (await nc.jetstream().stream_info(stream)).config
        finally:
            await nc.close()

    return asyncio.run(read())


def publisher(journal: Journal, url: str, **kw) -> FleetPublisher:
    cfg = {
        "servers": (url,),
        "stream": "FZASCAN",
        "subject": results_subject("test-site", "cam"),
        "reconnect_wait_s": 0.2,
        "ack_timeout_s": 1.0,
    }
    cfg.update(kw)
    return FleetPublisher(journal, FleetConfig(**cfg))


def fill(journal: Journal, n: int, fleet: FleetPublisher | None = None) -> list[int]:
    ids = []
    for i in range(n):
        ids.append(journal.append({"codes": [], "n": i})["id"])
        if fleet is not None:
            fleet.notify()
    return ids


# -- subjects and secrets -------------------------------------------------------------------
def test_subject_tokens_cannot_add_levels_or_wildcards():
    assert subject_token("kiosk 7.north") == "kiosk-7-north"
    assert subject_token("a.b*c>d/e#f+g") == "a-b-c-d-e-f-g"
    assert subject_token("replay:/tmp/rec") == "replay-tmp-rec"
    assert subject_token("...") == "unknown" and subject_token("Fake_1") == "Fake_1"
    assert results_subject("site.a", "cam>") == "fzascan.site-a.cam.results"


def test_urls_and_errors_lose_their_credentials():
    assert redact_url("nats://fz:hunter2@broker:4222") == "nats://***@broker:4222"
    cfg = FleetConfig(
        servers=("nats://x",), stream="S", subject="s", user="fz", password="pw-SECRET", token="tk-SECRET"
    )
    assert "SECRET" not in cfg.scrub("auth failed for pw-SECRET / tk-SECRET at nats://fz:pw-SECRET@h")
    assert "SECRET" not in repr(cfg)


def test_nats_settings_are_checked(tmp_path, recording):
    with pytest.raises(ValueError, match="nats_user and nats_password"):
        settings_for(recording, tmp_path, nats_url="nats://127.0.0.1:1", nats_user="fz")
    with pytest.raises(ValueError, match="nats_creds"):
        settings_for(recording, tmp_path, nats_url="nats://127.0.0.1:1", nats_creds=tmp_path / "none.creds")
    with pytest.raises(ValueError, match="stream name"):
        settings_for(recording, tmp_path, nats_url="nats://127.0.0.1:1", nats_stream="A.B")
    assert settings_for(recording, tmp_path).nats_url is None  # off by default


# -- the service end to end -----------------------------------------------------------------
def fleet_settings(recording: Path, tmp_path: Path, url: str, **kw) -> Settings:
    base = {
        "nats_url": url,
        "site": "kiosk 7.north",
        "nats_reconnect_wait_s": 0.2,
        "nats_ack_timeout_s": 1.0,
        "replay_lossless": True,
        "replay_fps": 0,
        "accumulate_frames": 1,
    }
    base.update(kw)
    return settings_for(recording, tmp_path, **base)


def done(server, results: int) -> dict | None:
    """Health once ``results`` are journaled and every one is acknowledged."""
    h = health(server)
    return h if h["last_result_id"] == results and h["fleet"]["lag_results"] == 0 else None


def test_every_result_reaches_the_stream_once_in_order_and_a_restart_resumes(recording, tmp_path, broker):
    settings = fleet_settings(recording, tmp_path, broker.url)
    subject = f"fzascan.kiosk-7-north.{subject_token('replay:' + str(recording))}.results"
    with live(settings) as server:
        h = wait_for(lambda: done(server, len(PAYLOADS)), timeout=90)
        metrics = httpx.get(server.url + "/metrics", timeout=10).text
    assert h["fleet"]["state"] == "connected" and h["fleet"]["subject"] == subject
    assert h["fleet"]["published"] == len(PAYLOADS) and h["fleet"]["duplicates"] == 0
    assert "fzascan_nats_connected 1.0" in metrics and "fzascan_nats_publish_lag_results 0.0" in metrics

    stored = stream_messages(broker.url)
    installation = Journal(settings.journal_path).installation_id()
    assert [r["id"] for _, _, r in stored] == list(range(1, len(PAYLOADS) + 1))
    rows = Journal(settings.journal_path).after(0, 1000)  # what REST and the websocket send
    assert [r for _, _, r in stored] == rows
    assert [[c["text"] for c in r["codes"]] for _, _, r in stored] == [[p] for p in PAYLOADS]
    assert all(s == subject and h["Nats-Msg-Id"] == f"{installation}:{r['id']}" for s, h, r in stored)
    config = stream_config(broker.url)
    assert config.subjects == ["fzascan.>"] and config.storage == "file" and config.retention == "limits"
    assert Journal(settings.journal_path).cursor(CURSOR) == len(PAYLOADS)

    # restarted: the replay scans the recording again; only the new results are sent
    with live(settings) as server:
        h = wait_for(lambda: done(server, 2 * len(PAYLOADS)), timeout=90)
    assert h["fleet"]["cursor"] == 2 * len(PAYLOADS)
    assert h["fleet"]["published"] == len(PAYLOADS) and h["fleet"]["duplicates"] == 0
    assert [r["id"] for _, _, r in stream_messages(broker.url)] == list(range(1, 2 * len(PAYLOADS) + 1))

    # an operator's first check: fzascan tail prints them as JSON lines, --after like the websocket
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "fzascan.cli",
            "tail",
            "--nats",
            broker.url,
            "--after",
            "9",
            "--count",
            "3",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        check=True,
    )
    assert [json.loads(line)["id"] for line in out.stdout.splitlines()] == [10, 11, 12]


def test_broker_killed_mid_stream_the_worker_goes_on_and_nothing_is_lost(recording, tmp_path, broker):
    # a live replay the worker keeps (lossless): with the broker gone for good until it is
    # restarted, every frame still becomes a journaled result, counted, none published
    settings = fleet_settings(recording, tmp_path, broker.url, replay_fps=2.0, replay_loop=True)
    outage = 2 * len(PAYLOADS)  # results journaled while the broker is down: the whole recording twice

    def journaled(server) -> int:
        return health(server)["last_result_id"]

    with live(settings) as server:
        wait_for(
            lambda: (h := health(server))["fleet"]["cursor"] >= 2 and h["fleet"]["lag_results"] == 0,
            timeout=60,
        )
        acked_before = health(server)["fleet"]["cursor"]
        broker.kill()
        wait_for(lambda: health(server)["fleet"]["state"] in ("disconnected", "error"), timeout=30)
        n1, cursor_down = journaled(server), health(server)["fleet"]["cursor"]
        during = wait_for(lambda: (h := health(server))["last_result_id"] >= n1 + outage and h, timeout=120)
        broker.start()
        wait_for(
            lambda: (h := health(server))["fleet"]["state"] == "connected" and h["fleet"]["lag_results"] == 0
        )
        after = health(server)
    assert acked_before >= 2
    # the worker did not wait for the broker: results went on being journaled, none dropped,
    # and every one of them waited in the journal (nothing was published, nothing lost)
    assert during["fleet"]["cursor"] == cursor_down and during["worker"]["frames_dropped"] == 0
    assert during["fleet"]["lag_results"] == during["last_result_id"] - cursor_down >= outage
    assert after["fleet"]["reconnects"] >= 1 and after["fleet"]["cursor"] >= n1 + 2
    cursor = Journal(settings.journal_path).cursor(CURSOR)  # saved when the service stopped
    ids = [r["id"] for _, _, r in stream_messages(broker.url)]
    assert cursor >= after["fleet"]["cursor"] and ids == list(range(1, cursor + 1))  # all, once, in order


# -- the publisher on its own ---------------------------------------------------------------
def test_publisher_survives_repeated_kills_without_loss_or_duplicates(tmp_path, broker):
    journal = Journal(tmp_path / "j.sqlite3")
    fleet = publisher(journal, broker.url)
    fleet.start()
    stop = threading.Event()

    def produce() -> None:  # results keep coming at about 100 a second, whatever the broker does
        while not stop.is_set():
            fill(journal, 1, fleet)
            time.sleep(0.01)

    producer = threading.Thread(target=produce)
    producer.start()
    try:
        for _ in range(3):
            target = fleet.state.published + 20  # publishing again after the last restart
            wait_for(lambda t=target: fleet.state.published >= t, timeout=20)
            broker.kill()
            wait_for(lambda: fleet.state.state in ("disconnected", "error"), timeout=20)
            broker.start()
        target = fleet.state.published + 20  # publishing again after the last restart
        wait_for(lambda: fleet.state.published >= target, timeout=20)
    finally:
        stop.set()
        producer.join()
    wait_for(lambda: fleet.lag()[0] == 0, timeout=30)
    fleet.stop()
    last = journal.last_id()
    ids = [r["id"] for _, _, r in stream_messages(broker.url)]
    # every result once, in order, across three kills; at least the 4 x 20 publishes waited for
    assert ids == list(range(1, last + 1)) and last >= 80
    assert fleet.state.reconnects >= 3 and journal.cursor(CURSOR) == last


def test_restart_publishes_only_after_the_cursor(tmp_path, broker):
    journal = Journal(tmp_path / "j.sqlite3")
    fleet = publisher(journal, broker.url)
    fill(journal, 10)
    fleet.start()
    wait_for(lambda: fleet.lag()[0] == 0)
    fleet.stop()
    assert journal.cursor(CURSOR) == 10
    fill(journal, 5)  # journaled while the service was down
    again = publisher(journal, broker.url)
    assert again.state.cursor == 10
    again.start()
    wait_for(lambda: again.lag()[0] == 0)
    again.stop()
    assert again.state.published == 5 and again.state.duplicates == 0  # nothing sent twice
    assert [r["id"] for _, _, r in stream_messages(broker.url)] == list(range(1, 16))


PROBE_SUBJECT = "fzascan.probe.window"


def wait_past_duplicate_window(url: str, stream: str = "FZASCAN", timeout_s: float = 30.0) -> None:
    """Return once the stream's duplicate window has passed for every message stored so far:
    a probe (on a subject of its own) published after them is no longer taken for a
    duplicate when published again under its id."""

    async def probe() -> None:
        nc = await nats.connect(url)
        try:
            js = nc.jetstream()
            await js.publish(PROBE_SUBJECT, b"{}", stream=stream, headers={"Nats-Msg-Id": "window-probe"})
            deadline = time.monotonic() + timeout_s
            while True:
                ack = await js.publish(
                    PROBE_SUBJECT, b"{}", stream=stream, headers={"Nats-Msg-Id": "window-probe"}
                )
                if not ack.duplicate:
                    return
                assert time.monotonic() < deadline, "the duplicate window never passed"
                await asyncio.sleep(0.02)
        finally:
            await nc.close()

    asyncio.run(probe())


def test_acknowledgement_lost_is_not_stored_twice_even_outside_the_duplicate_window(tmp_path, broker):
    # the cursor lags what the stream holds (a crash before the cursor was saved); with a
    # 100 ms duplicate window (the least JetStream takes) only the subject's last message can tell what is already stored
    journal = Journal(tmp_path / "j.sqlite3")
    fill(journal, 8)
    first = publisher(journal, broker.url, duplicate_window_s=0.1)
    first.start()
    wait_for(lambda: first.lag()[0] == 0)
    first.stop()
    journal.set_cursor(CURSOR, 3)
    wait_past_duplicate_window(broker.url)  # JetStream no longer knows these ids
    again = publisher(journal, broker.url)
    again.start()
    fill(journal, 2, again)
    wait_for(lambda: again.lag()[0] == 0)
    again.stop()
    stored = [r["id"] for s, _, r in stream_messages(broker.url) if s != PROBE_SUBJECT]
    assert stored == list(range(1, 11))
    # ids 4-8 were skipped by the publisher itself, not deduplicated by JetStream
    assert again.state.published == 2 and again.state.duplicates == 0


def test_an_operator_created_stream_is_used_as_it_is(tmp_path, broker):
    async def create() -> None:
        from nats.js import api

        nc = await nats.connect(broker.url)
        js = nc.jetstream()
        await js.add_stream(
            name="PAYMENTS", subjects=["fzascan.shop-1.>"], storage=api.StorageType.MEMORY, max_msgs=1000
        )
        await nc.close()

    asyncio.run(create())
    journal = Journal(tmp_path / "j.sqlite3")
    fill(journal, 4)
    fleet = publisher(journal, broker.url, stream="PAYMENTS", subject=results_subject("shop-1", "cam"))
    fleet.start()
    wait_for(lambda: fleet.lag()[0] == 0)
    fleet.stop()
    config = stream_config(broker.url, "PAYMENTS")
    assert config.subjects == ["fzascan.shop-1.>"] and config.storage == "memory"  # untouched
    assert not fleet.state.stream_created
    assert [r["id"] for _, _, r in stream_messages(broker.url, "PAYMENTS")] == [1, 2, 3, 4]


def test_credentials_are_used_and_kept_out_of_logs_and_health(tmp_path, caplog):
    nats_server()
    secret = "s3cret-Pa55word"
    b = Broker(tmp_path / "store", "--user", "kiosk", "--pass", secret).start()
    try:
        journal = Journal(tmp_path / "j.sqlite3")
        fill(journal, 3)
        caplog.set_level(logging.DEBUG)
        wrong = publisher(journal, f"nats://kiosk:wrong-{secret}@127.0.0.1:{b.port}")
        wrong.start()
        # the server says "Authorization Violation" and hangs up; a retry may see only the reset
        wait_for(lambda: "uthoriz" in (wrong.state.last_error or ""), timeout=20)
        wrong_health = json.dumps(wrong.health())
        wrong.stop()
        assert wrong.state.published == 0

        right = publisher(journal, b.url, user="kiosk", password=secret)
        right.start()
        wait_for(lambda: right.lag()[0] == 0, timeout=15)
        right_health = json.dumps(right.health())
        right.stop()
        assert [r["id"] for _, _, r in stream_messages(b.url, user="kiosk", password=secret)] == [1, 2, 3]
    finally:
        b.stop()
    logged = caplog.text
    assert secret not in logged and secret not in wrong_health and secret not in right_health
    assert "127.0.0.1" in logged  # the logs still say where it publishes


def test_an_nkey_user_is_admitted_by_its_seed_file_and_another_key_is_refused(tmp_path, caplog):
    """NKey authentication against a real broker: the seed file signs the server's nonce; a
    seed the broker does not know is refused, and neither seed reaches logs or health."""
    nats_server()
    nkeys = require("nkeys")

    def user_seed(name: str) -> tuple[Path, str]:
        seed = nkeys.encode_seed(secrets.token_bytes(32), nkeys.PREFIX_BYTE_USER)
        path = tmp_path / f"{name}.nk"
        path.write_bytes(seed + b"\n")
        return path, nkeys.from_seed(bytearray(seed)).public_key.decode()

    known, public = user_seed("kiosk")
    stranger, _ = user_seed("stranger")
    conf = tmp_path / "nkey.conf"
    conf.write_text(f"authorization {{ users = [ {{ nkey: {public} }} ] }}\n")
    b = Broker(tmp_path / "store", "-c", str(conf)).start()
    try:
        journal = Journal(tmp_path / "j.sqlite3")
        fill(journal, 3)
        caplog.set_level(logging.DEBUG)
        wrong = publisher(journal, b.url, nkey_seed_file=str(stranger))
        wrong.start()
        wait_for(lambda: "uthoriz" in (wrong.state.last_error or ""), timeout=20)
        wrong_health = json.dumps(wrong.health())
        wrong.stop()
        assert wrong.state.published == 0

        right = publisher(journal, b.url, nkey_seed_file=str(known))
        right.start()
        wait_for(lambda: right.lag()[0] == 0, timeout=15)
        right_health = json.dumps(right.health())
        right.stop()
        stored = stream_messages(b.url, nkeys_seed=str(known))
        assert [r["id"] for _, _, r in stored] == [1, 2, 3]
    finally:
        b.stop()
    for seed_file in (known, stranger):
        seed = seed_file.read_text().strip()
        assert seed not in caplog.text and seed not in wrong_health and seed not in right_health


def test_no_broker_at_all_costs_the_worker_nothing(tmp_path):
    # a "broker" that accepts the connection and never says a word: a publisher that waited
    # on the network would hang there; notify returns at once, results pile up in the journal
    journal = Journal(tmp_path / "j.sqlite3")
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)  # the kernel completes the handshakes; nobody ever reads or writes
        fleet = publisher(journal, f"nats://127.0.0.1:{silent.getsockname()[1]}")
        fleet.start()
        try:
            wait_for(lambda: fleet.state.state == "connecting", timeout=20)  # it is trying
            filler = threading.Thread(target=fill, args=(journal, 200, fleet), daemon=True)
            filler.start()
            filler.join(60)  # 200 journal appends and wake-ups; a network wait would never end
            assert not filler.is_alive(), "notify waited for the broker"
            h = fleet.health()
        finally:
            fleet.stop()
    assert h["state"] in ("connecting", "disconnected") and h["lag_results"] == 200 and h["cursor"] == 0
    assert fleet.state.published == 0


def test_mqtt_clients_get_the_results_through_the_brokers_mqtt_listener(tmp_path):
    # the README's MQTT route: nats-server's own MQTT 3.1.1 listener, a paho-mqtt subscriber
    mqtt = require("paho.mqtt.client")
    nats_server()
    mqtt_port = free_port()
    conf = tmp_path / "nats.conf"
    conf.write_text(f"server_name: fzascan-test\nmqtt {{ listen: 127.0.0.1:{mqtt_port} }}\n")
    b = Broker(tmp_path / "store", "-c", str(conf)).start()
    got: list[tuple[str, dict]] = []
    subscribed = threading.Event()
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="home-assistant")
    client.on_subscribe = lambda *a: subscribed.set()
    client.on_message = lambda c, u, msg: got.append((msg.topic, json.loads(msg.payload)))
    try:
        client.connect("127.0.0.1", mqtt_port)  # the listeners are up once NATS's is
        client.loop_start()
        client.subscribe("fzascan/+/+/results", qos=1)
        assert subscribed.wait(10)
        journal = Journal(tmp_path / "j.sqlite3")
        fleet = publisher(journal, b.url, subject=results_subject("shop-1", "door"))
        fleet.start()
        fill(journal, 3, fleet)
        wait_for(lambda: len(got) == 3, timeout=20)
        fleet.stop()
    finally:
        client.loop_stop()
        client.disconnect()
        b.stop()
    assert [t for t, _ in got] == ["fzascan/shop-1/door/results"] * 3
    assert [r["id"] for _, r in got] == [1, 2, 3]


def test_a_result_larger_than_the_brokers_max_payload_is_reported_by_id_and_the_rest_go_on(tmp_path, caplog):
    nats_server()
    conf = tmp_path / "nats.conf"
    conf.write_text("max_payload: 4096\n")
    b = Broker(tmp_path / "store", "-c", str(conf)).start()
    try:
        journal = Journal(tmp_path / "j.sqlite3")
        journal.append({"codes": [], "n": 0})
        journal.append({"codes": [], "n": 1, "curve": ["x" * 10] * 1000})  # ~14 kB
        journal.append({"codes": [], "n": 2})
        fleet = publisher(journal, b.url)
        fleet.start()
        wait_for(lambda: fleet.lag()[0] == 0, timeout=20)
        fleet.stop()
        ids = [r["id"] for _, _, r in stream_messages(b.url)]
    finally:
        b.stop()
    assert ids == [1, 3] and fleet.state.rejected == 1 and fleet.state.published == 2
    assert "result 2 " in caplog.text and "max_payload" in caplog.text  # said, by id


def test_tail_without_a_broker_is_one_line_without_the_password():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "fzascan.cli",
            "tail",
            "--nats",
            f"nats://op:pw-SECRET@127.0.0.1:{free_port()}",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.startswith("fzascan: tail: ") and len(out.stderr.splitlines()) == 1
    assert "SECRET" not in out.stderr


def test_tls_broker_is_trusted_through_the_ca_file_only(tmp_path):
    import ssl

    nats_server()
    openssl = require_command("openssl")

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], cwd=tmp_path, check=True, capture_output=True, timeout=60)

    run(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=fzascan test CA",
    )
    run(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "srv.key",
        "-out",
        "srv.csr",
        "-subj",
        "/CN=127.0.0.1",
    )
    (tmp_path / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    run(
        "x509",
        "-req",
        "-in",
        "srv.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "srv.pem",
        "-days",
        "2",
        "-extfile",
        "san.ext",
    )
    b = Broker(
        tmp_path / "store",
        "--tls",
        "--tlscert",
        str(tmp_path / "srv.pem"),
        "--tlskey",
        str(tmp_path / "srv.key"),
    )
    b.start()
    url = f"tls://127.0.0.1:{b.port}"
    try:
        journal = Journal(tmp_path / "j.sqlite3")
        fill(journal, 2)
        untrusted = publisher(journal, url)  # the system's CAs do not know this broker
        untrusted.start()
        wait_for(lambda: "CERTIFICATE_VERIFY_FAILED" in (untrusted.state.last_error or ""), timeout=20)
        untrusted.stop()
        assert untrusted.state.published == 0
        trusted = publisher(journal, url, tls_ca_file=str(tmp_path / "ca.pem"))
        trusted.start()
        wait_for(lambda: trusted.lag()[0] == 0, timeout=15)
        trusted.stop()
        context = ssl.create_default_context(cafile=str(tmp_path / "ca.pem"))
        assert [r["id"] for _, _, r in stream_messages(url, tls=context)] == [1, 2]
    finally:
        b.stop()
