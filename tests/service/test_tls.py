"""TLS on the service's own port, against a real ``fzascan serve`` (the bundled recording,
replayed) with certificates made by ``openssl``: HTTPS and WSS clients that trust the CA read
results; clients that trust another CA, plain HTTP on the TLS port, missing or foreign client
certificates fail; a client certificate stands in for the token; SIGHUP serves a renewed
certificate to new connections; files the service cannot serve with are refused at start."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import ssl
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import websockets
from cryptography import x509

from fzascan.bench import harness
from fzascan.cli import main
from fzascan.service.settings import Settings
from tests.service.conftest import live, settings_for, wait_for
from tests.service.pki import Issued, Pki, client_context

ROOT = Path(__file__).resolve().parents[2]
RECORDING = ROOT / "service" / "samples" / "recording"
TOKEN = "tls-token-0123456789abcdef"


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Pki:
    return Pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def ca(pki) -> Issued:
    return pki.ca("kiosk-ca")


@pytest.fixture(scope="module")
def other_ca(pki) -> Issued:
    return pki.ca("other-ca")


@contextlib.contextmanager
def tls_serve(root: Path, tls: ssl.SSLContext, **settings: str) -> Iterator[harness.Server]:
    """``fzascan serve`` replaying the bundled recording with ``settings``, once ``/health``
    answers over HTTPS to the client ``tls``; its log in ``root``/serve.log."""
    root.mkdir(parents=True, exist_ok=True)
    env = harness.serve_env(root / "journal.sqlite3", **settings)
    with (root / "serve.log").open("wb") as log:
        server = harness.start(RECORDING, env, "--no-web", driver="replay", log=log)
        try:
            try:
                harness.wait_healthy(
                    server.port, proc=server.proc, ready=lambda h: h["last_result_id"] >= 1, tls=tls
                )
            except RuntimeError as exc:
                raise AssertionError(f"{exc}: {(root / 'serve.log').read_text()[-3000:]}") from None
            yield server
        finally:
            harness.stop(server.proc)


def https(server: harness.Server) -> str:
    return f"https://{harness.LOOPBACK}:{server.port}"


def served_serial(port: int, tls: ssl.SSLContext) -> int:
    """The serial number of the certificate a new connection to ``port`` is served."""
    with (
        socket.create_connection((harness.LOOPBACK, port), timeout=10) as sock,
        tls.wrap_socket(sock, server_hostname=harness.LOOPBACK) as conn,
    ):
        der = conn.getpeercert(binary_form=True)
    assert der is not None
    return int(x509.load_der_x509_certificate(der).serial_number)


async def _ws_results(url: str, tls: ssl.SSLContext, n: int, **kw) -> list[dict]:
    async with websockets.connect(url, ssl=tls, open_timeout=20, max_size=2**26, **kw) as ws:
        return [json.loads(await asyncio.wait_for(ws.recv(), 60)) for _ in range(n)]


def ws_results(server: harness.Server, tls: ssl.SSLContext, n: int = 2, **kw) -> list[dict]:
    url = f"wss://{harness.LOOPBACK}:{server.port}/ws/results?after=0"
    return asyncio.run(_ws_results(url, tls, n, **kw))


# -- HTTPS and WSS ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def server(pki, ca, tmp_path_factory) -> Iterator[harness.Server]:
    """TLS without client certificates, FZASCAN_REQUIRE_TLS set (it serves: it has TLS)."""
    cert = pki.issue(ca, "server")
    root = tmp_path_factory.mktemp("serve-tls")
    with tls_serve(
        root,
        client_context(ca),
        FZASCAN_TLS_CERT=str(cert.cert),
        FZASCAN_TLS_KEY=str(cert.key),
        FZASCAN_REQUIRE_TLS="true",
    ) as s:
        yield s


def test_https_and_wss_clients_that_trust_the_ca_read_results(server, ca):
    with httpx.Client(verify=client_context(ca), timeout=10) as client:
        health = client.get(https(server) + "/health").json()
        assert health["problems"] == [] and health["last_result_id"] >= 1
        page = client.get(https(server) + "/results?after=0")
    assert page.status_code == 200
    results = page.json()["results"]
    assert results and all(r["codes"] for r in results)
    streamed = ws_results(server, client_context(ca))
    assert len(streamed) == 2 and streamed[0]["id"] == results[0]["id"]
    assert streamed[0]["codes"][0]["text"] == results[0]["codes"][0]["text"]


def test_a_client_that_trusts_another_ca_fails_verification(server, other_ca):
    with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
        httpx.get(https(server) + "/health", verify=client_context(other_ca), timeout=10)
    with pytest.raises(ssl.SSLCertVerificationError):
        ws_results(server, client_context(other_ca))


def test_plain_http_to_the_tls_port_gets_no_answer(server, ca):
    with pytest.raises(httpx.RemoteProtocolError, match="without sending a response"):
        httpx.get(f"http://{harness.LOOPBACK}:{server.port}/health", timeout=10)
    with pytest.raises(websockets.InvalidMessage, match="did not receive a valid HTTP response"):
        asyncio.run(_plain_ws(f"ws://{harness.LOOPBACK}:{server.port}/ws/results"))
    # the port still serves TLS
    assert httpx.get(https(server) + "/health", verify=client_context(ca), timeout=10).status_code == 200


async def _plain_ws(url: str) -> None:
    async with websockets.connect(url, open_timeout=20):
        pass


# -- client certificates -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def mutual(pki, ca, tmp_path_factory) -> Iterator[harness.Server]:
    """Client certificates signed by ``ca`` required; a token set as well."""
    cert = pki.issue(ca, "server-mutual")
    kiosk = pki.issue(ca, "kiosk-terminal", names=(), client=True)
    root = tmp_path_factory.mktemp("serve-mutual")
    with tls_serve(
        root,
        client_context(ca, kiosk),
        FZASCAN_TLS_CERT=str(cert.cert),
        FZASCAN_TLS_KEY=str(cert.key),
        FZASCAN_TLS_CLIENT_CA=str(ca.cert),
        FZASCAN_TOKEN=TOKEN,
    ) as s:
        yield s


def refused(server: harness.Server, ca: Issued, client: Issued | None) -> None:
    """A client that trusts ``ca`` and presents ``client`` gets no answer at all. The server
    ends the handshake by closing the connection (asyncio sends no TLS alert): a TLS 1.2
    client sees its handshake fail; under TLS 1.3 the client's side of the handshake is over
    before the server has checked its certificate, so it sees the connection closed instead
    of an answer."""
    tls12 = client_context(ca, client)
    tls12.maximum_version = ssl.TLSVersion.TLSv1_2
    with pytest.raises(httpx.ConnectError, match="EOF"):
        httpx.get(https(server) + "/health", verify=tls12, timeout=10)
    with pytest.raises(httpx.RemoteProtocolError, match="without sending a response"):
        httpx.get(https(server) + "/health", verify=client_context(ca, client), timeout=10)
    with pytest.raises(websockets.InvalidMessage, match="did not receive a valid HTTP response"):
        ws_results(server, client_context(ca, client), n=1)


def test_a_client_without_a_certificate_is_refused_at_the_handshake(mutual, ca):
    refused(mutual, ca, None)


def test_a_client_certificate_from_another_ca_is_refused(mutual, pki, ca, other_ca):
    refused(mutual, ca, pki.issue(other_ca, "stranger", names=(), client=True))
    # and a server certificate of the right CA is no client certificate
    refused(mutual, ca, pki.issue(ca, "not-a-client", client=False))


def test_the_kiosk_certificate_stands_in_for_the_token(mutual, pki, ca):
    terminal = pki.issue(ca, "terminal-2", names=(), client=True)
    tls = client_context(ca, terminal)
    with httpx.Client(verify=tls, timeout=10) as client:
        assert client.get(https(mutual) + "/health").json()["problems"] == []
        page = client.get(https(mutual) + "/results?after=0")  # no Authorization header
    assert page.status_code == 200 and page.json()["results"]
    streamed = ws_results(mutual, tls)  # no token in any form
    assert len(streamed) == 2 and streamed[0]["id"] == page.json()["results"][0]["id"]


# -- reload on SIGHUP ------------------------------------------------------------------------
def _install(source: Issued, target: Issued) -> None:
    """Replace ``target``'s files with ``source``'s, each in one rename."""
    for src, dst in ((source.cert, target.cert), (source.key, target.key)):
        tmp = dst.with_suffix(".new")
        tmp.write_bytes(src.read_bytes())
        os.replace(tmp, dst)


def test_sighup_serves_a_renewed_certificate_to_new_connections(pki, ca, tmp_path):
    first = pki.issue(ca, "reload-first")
    served = Issued(tmp_path / "served.pem", tmp_path / "served.key", first.serial)
    _install(first, served)
    tls = client_context(ca)
    with tls_serve(
        tmp_path / "serve", tls, FZASCAN_TLS_CERT=str(served.cert), FZASCAN_TLS_KEY=str(served.key)
    ) as server:
        assert served_serial(server.port, tls) == first.serial
        renewed = pki.issue(ca, "reload-renewed")
        assert renewed.serial != first.serial
        _install(renewed, served)
        assert served_serial(server.port, tls) == first.serial  # nothing read before the signal
        server.proc.send_signal(signal.SIGHUP)
        wait_for(lambda: served_serial(server.port, tls) == renewed.serial)

        def problems() -> list[str]:
            return harness.get_health(server.port, tls=tls)["problems"]  # type: ignore[index]

        # a renewal gone wrong (a truncated file): the renewed certificate stays served
        served.cert.write_text(renewed.cert.read_text()[:100])
        server.proc.send_signal(signal.SIGHUP)
        failed = wait_for(lambda: [p for p in problems() if "TLS reload" in p])
        assert "FZASCAN_TLS_CERT" in failed[0] and f"{renewed.serial:x}" in failed[0]
        assert served_serial(server.port, tls) == renewed.serial
        # repaired: served, and the problem is gone
        again = pki.issue(ca, "reload-again")
        _install(again, served)
        server.proc.send_signal(signal.SIGHUP)
        wait_for(lambda: served_serial(server.port, tls) == again.serial)
        assert problems() == []
        assert server.proc.poll() is None
    log = (tmp_path / "serve" / "serve.log").read_text()
    assert log.count("TLS certificate reloaded") == 2 and "TLS reload at" in log


def test_sighup_without_tls_is_logged_and_the_service_keeps_serving(tmp_path):
    """`systemctl reload` (the unit's ExecReload sends SIGHUP) must not end a plain service."""
    root = tmp_path / "plain"
    root.mkdir()
    env = harness.serve_env(root / "journal.sqlite3")
    with (root / "serve.log").open("wb") as log:
        server = harness.start(RECORDING, env, "--no-web", driver="replay", log=log)
        try:
            first = harness.wait_healthy(
                server.port, proc=server.proc, ready=lambda h: h["last_result_id"] >= 1
            )
            server.proc.send_signal(signal.SIGHUP)
            wait_for(lambda: "SIGHUP: no TLS files to read again" in (root / "serve.log").read_text())
            later = harness.wait_healthy(
                server.port, proc=server.proc, ready=lambda h: h["last_result_id"] > first["last_result_id"]
            )
            assert server.proc.poll() is None and later["last_result_id"] > first["last_result_id"]
        finally:
            harness.stop(server.proc)


# -- refused at start --------------------------------------------------------------------------
def _serve_error(monkeypatch, capsys, tmp_path, *extra: str, **env: str) -> str:
    for name in list(os.environ):
        if name.startswith("FZASCAN_"):
            monkeypatch.delenv(name)
    monkeypatch.setenv("FZASCAN_JOURNAL_PATH", str(tmp_path / "journal.sqlite3"))
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    capsys.readouterr()
    assert main(["serve", "--driver", "replay", "--source", str(RECORDING), "--no-web", *extra]) == 2
    err: str = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    return err


def test_files_the_service_cannot_serve_with_are_refused_at_start(pki, ca, monkeypatch, capsys, tmp_path):
    good = pki.issue(ca, "start-good")
    expired = pki.issue(ca, "start-expired", days=-1)
    other = pki.issue(ca, "start-other")
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a certificate\n")
    cases = [
        ({"FZASCAN_TLS_CERT": expired.cert, "FZASCAN_TLS_KEY": expired.key}, "FZASCAN_TLS_CERT", "expired"),
        ({"FZASCAN_TLS_CERT": good.cert, "FZASCAN_TLS_KEY": other.key}, "FZASCAN_TLS_KEY", "not the key"),
        ({"FZASCAN_TLS_CERT": tmp_path / "absent.pem", "FZASCAN_TLS_KEY": good.key}, "FZASCAN_TLS_CERT", "cannot read"),
        ({"FZASCAN_TLS_CERT": garbage, "FZASCAN_TLS_KEY": good.key}, "FZASCAN_TLS_CERT", "no PEM certificate"),
        ({"FZASCAN_TLS_CERT": good.cert, "FZASCAN_TLS_KEY": good.cert}, "FZASCAN_TLS_KEY", "no PEM private key"),
        (
            {"FZASCAN_TLS_CERT": good.cert, "FZASCAN_TLS_KEY": good.key, "FZASCAN_TLS_CLIENT_CA": garbage},
            "FZASCAN_TLS_CLIENT_CA",
            "no PEM certificate",
        ),
        ({"FZASCAN_TLS_CERT": good.cert}, "FZASCAN_TLS_KEY", "go together"),
    ]  # fmt: skip
    for env, setting, why in cases:
        err = _serve_error(monkeypatch, capsys, tmp_path, **{k: str(v) for k, v in env.items()})
        assert setting in err and why in err, (env, err)


# -- plain HTTP beyond loopback ----------------------------------------------------------------
def test_plain_http_beyond_loopback_is_a_health_problem_and_warned_about(recording, tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="fzascan.service")
    # the settings of a service bound to every interface, served on loopback by the test
    s = settings_for(recording, tmp_path, replay_fps=0, host="0.0.0.0", token=TOKEN)
    with live(s) as srv:
        health = httpx.get(srv.url + "/health", timeout=10).json()
    plain = [p for p in health["problems"] if p.startswith("plain HTTP")]
    assert plain and "'0.0.0.0'" in plain[0] and "FZASCAN_TLS_CERT" in plain[0]
    assert any(r.levelno == logging.WARNING and r.getMessage() == plain[0] for r in caplog.records)
    with live(settings_for(recording, tmp_path, replay_fps=0)) as srv:  # loopback: no problem
        assert httpx.get(srv.url + "/health", timeout=10).json()["problems"] == []


def test_require_tls_refuses_to_start_without_a_certificate(
    recording, pki, ca, monkeypatch, capsys, tmp_path
):
    err = _serve_error(
        monkeypatch, capsys, tmp_path, "--host", "0.0.0.0", FZASCAN_TOKEN=TOKEN, FZASCAN_REQUIRE_TLS="true"
    )
    assert "FZASCAN_REQUIRE_TLS" in err
    monkeypatch.delenv("FZASCAN_TOKEN")
    monkeypatch.delenv("FZASCAN_REQUIRE_TLS")
    with pytest.raises(ValueError, match="FZASCAN_REQUIRE_TLS"):
        Settings(driver="replay", source=recording, host="0.0.0.0", token=TOKEN, require_tls=True)
    # beyond loopback, client certificates stand in for the token
    cert = pki.issue(ca, "settings-only")
    Settings(
        driver="replay",
        source=recording,
        host="0.0.0.0",
        tls_cert=cert.cert,
        tls_key=cert.key,
        tls_client_ca=ca.cert,
        require_tls=True,
    )
    with pytest.raises(ValueError, match="FZASCAN_TOKEN"):
        Settings(driver="replay", source=recording, host="0.0.0.0", tls_cert=cert.cert, tls_key=cert.key)
