"""``fzascan doctor``'s TLS checks on certificates made by ``openssl``: plain HTTP beyond
loopback, expiry (a failure once expired, a warning within 14 days), the names against the
bind address (this machine's names when bound to every interface) and the key."""

from __future__ import annotations

import dataclasses
import json
import re
import time
from pathlib import Path

import pytest

from fzascan.cli import main
from fzascan.service import doctor
from fzascan.service.doctor import Host
from tests.service.pki import Issued, Pki
from tests.service.test_doctor import machine

TLS_NAMES = [
    "TLS on the service's port",
    "TLS certificate expiry",
    "TLS certificate names",
    "TLS certificate key",
]


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Pki:
    return Pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def ca(pki) -> Issued:
    return pki.ca("doctor-ca")


def service(cert: Issued | None = None, host: str = "127.0.0.1", **more: object) -> dict[str, str]:
    env = {"FZASCAN_HOST": host}
    if cert is not None:
        env |= {"FZASCAN_TLS_CERT": str(cert.cert), "FZASCAN_TLS_KEY": str(cert.key)}
    return env | {k: str(v) for k, v in more.items()}


def on(env: dict[str, str], hostnames: tuple[str, ...] = ("kiosk-7", "kiosk-7.shop.example")) -> Host:
    """A machine whose service has the settings ``env``, now, with these names."""
    return Host(environ=lambda: env, hostnames=lambda: list(hostnames), wall_time=time.time)


def tls_results(host: Host) -> dict[str, doctor.Result]:
    return {r.name: r for r in (check(host) for check in doctor.TLS_CHECKS)}


def test_a_service_served_right_passes_the_tls_checks_after_the_others(tmp_path, pki, ca):
    cert = pki.issue(ca, "right", names=("IP:127.0.0.1", "DNS:localhost"), days=365)
    env = service(cert, FZASCAN_TLS_CLIENT_CA=ca.cert)
    host = machine(tmp_path, environ=lambda: env, wall_time=time.time)
    results = doctor.run(host)
    assert [r.name for r in results[-len(doctor.TLS_CHECKS) :]] == TLS_NAMES
    assert len(results) == len(doctor.CHECKS) + len(doctor.TLS_CHECKS)
    assert all(r.status == "ok" for r in results), doctor.render(results)
    by = {r.name: r for r in results}
    assert "client certificates from CN=doctor-ca required" in by["TLS on the service's port"].detail
    assert "127.0.0.1 is among its names" in by["TLS certificate names"].detail
    assert doctor.exit_status(results) == 0


def test_no_tls_checks_on_loopback_without_a_certificate(tmp_path):
    results = doctor.run(machine(tmp_path, environ=lambda: service()))
    assert len(results) == len(doctor.CHECKS) and not any(r.name.startswith("TLS") for r in results)


def test_plain_http_beyond_loopback_fails(pki, ca):
    got = tls_results(on(service(host="0.0.0.0", FZASCAN_TOKEN="t" * 20)))
    served = got["TLS on the service's port"]
    assert served.status == "fail" and "cross the network in clear" in served.detail
    assert "FZASCAN_TLS_CERT" in served.fix
    assert [got[n].status for n in TLS_NAMES[1:]] == ["skip"] * 3


def test_an_expired_certificate_fails_and_one_about_to_expire_warns(pki, ca, tmp_path):
    expired = tls_results(on(service(pki.issue(ca, "expired", days=-1))))["TLS certificate expiry"]
    assert expired.status == "fail" and "expired on" in expired.detail and "HUP" in expired.fix
    soon_host = on(service(pki.issue(ca, "soon", days=7)))
    soon = tls_results(soon_host)["TLS certificate expiry"]
    assert soon.status == "warn" and re.search(r"expires on \S+ \S+ UTC, in [67] days", soon.detail)
    assert soon.passed
    # a warning is shown with its fix, and does not fail the exit status
    results = doctor.run(
        dataclasses.replace(machine(tmp_path), environ=soon_host.environ, wall_time=time.time)
    )
    assert doctor.exit_status(results) == 0
    text = doctor.render(results)
    assert "WARN  TLS certificate expiry" in text and "systemctl kill -s HUP fzascan" in text
    later = tls_results(on(service(pki.issue(ca, "later", days=60))))["TLS certificate expiry"]
    assert later.status == "ok" and re.search(r"valid until .* \((59|60) days\)", later.detail)


@pytest.mark.parametrize(
    ("names", "bind", "status", "says"),
    [
        (("IP:127.0.0.1",), "127.0.0.1", "ok", "127.0.0.1 is among its names"),
        (("IP:127.0.0.1", "DNS:localhost"), "10.20.30.40", "fail", "do not cover 10.20.30.40"),
        (("DNS:*.shop.example",), "kiosk-3.shop.example", "ok", "kiosk-3.shop.example is among"),
        (("DNS:*.shop.example",), "a.b.shop.example", "fail", "do not cover a.b.shop.example"),
        (("DNS:kiosk-7.shop.example",), "0.0.0.0", "ok", "covers kiosk-7.shop.example"),
        (("DNS:other.shop.example",), "0.0.0.0", "warn", "not this machine's kiosk-7, kiosk-7.shop.example"),
        ((), "127.0.0.1", "fail", "names (none) do not cover"),
    ],
)
def test_the_names_are_checked_against_the_bind_address(pki, ca, names, bind, status, says):
    cert = pki.issue(ca, f"names-{len(names)}-{bind}", names=names)
    result = tls_results(on(service(cert, host=bind, FZASCAN_TOKEN="t" * 20)))["TLS certificate names"]
    assert result.status == status and says in result.detail, result
    if status != "ok":
        assert "subjectAltName" in result.fix


def test_bound_to_every_interface_a_machine_without_a_name_is_warned_about(pki, ca):
    cert = pki.issue(ca, "nameless", names=("DNS:localhost",))
    result = tls_results(on(service(cert, host="::", FZASCAN_TOKEN="t" * 20), hostnames=()))
    assert result["TLS certificate names"].status == "warn"
    assert "no name beyond localhost" in result["TLS certificate names"].detail


def test_a_key_that_is_not_the_certificates_fails(pki, ca, tmp_path):
    cert, other = pki.issue(ca, "key-cert"), pki.issue(ca, "key-other")
    got = tls_results(on(service(cert, FZASCAN_TLS_KEY=other.key)))["TLS certificate key"]
    assert got.status == "fail" and "is not the key of the certificate" in got.detail
    assert tls_results(on(service(cert)))["TLS certificate key"].status == "ok"
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not PEM\n")
    got = tls_results(on(service(cert, FZASCAN_TLS_KEY=garbage)))["TLS certificate key"]
    assert got.status == "fail" and "no PEM private key" in got.detail
    unreadable = tls_results(on(service(cert, FZASCAN_TLS_CERT=tmp_path / "absent.pem")))
    assert all(
        unreadable[n].status == "fail" and "cannot read" in unreadable[n].detail for n in TLS_NAMES[1:]
    )


def test_a_client_ca_that_is_no_certificate_fails(pki, ca, tmp_path):
    garbage = tmp_path / "ca.pem"
    garbage.write_text("not PEM\n")
    got = tls_results(on(service(pki.issue(ca, "ca-bad"), FZASCAN_TLS_CLIENT_CA=garbage)))
    assert got["TLS on the service's port"].status == "fail"
    assert "FZASCAN_TLS_CLIENT_CA" in got["TLS on the service's port"].detail


def test_doctor_reads_the_services_settings_file(pki, ca, tmp_path, capsys, monkeypatch):
    for name in ("FZASCAN_HOST", "FZASCAN_TLS_CERT", "FZASCAN_TLS_KEY", "FZASCAN_TLS_CLIENT_CA"):
        monkeypatch.delenv(name, raising=False)
    cert = pki.issue(ca, "env-file", days=365)
    env_file = tmp_path / "fzascan.env"
    env_file.write_text(
        f"# the service's settings\nFZASCAN_HOST=127.0.0.1\nFZASCAN_TLS_CERT={cert.cert}\nFZASCAN_TLS_KEY={cert.key}\n"
    )
    main(["doctor", "--json", "--env-file", str(env_file)])
    checks = {c["name"]: c for c in json.loads(capsys.readouterr().out)}
    assert [checks[n]["status"] for n in TLS_NAMES] == ["ok"] * 4
    assert main(["doctor", "--env-file", str(tmp_path / "absent.env")]) == 2
    assert "absent.env" in capsys.readouterr().err


def test_the_doctor_host_reads_the_process_environment_by_default(monkeypatch, pki, ca):
    cert = pki.issue(ca, "process-env")
    monkeypatch.setenv("FZASCAN_TLS_CERT", str(cert.cert))
    monkeypatch.setenv("FZASCAN_TLS_KEY", str(Path(cert.key)))
    monkeypatch.setenv("FZASCAN_HOST", "127.0.0.1")
    assert doctor.TlsSetup.of(Host().environ()) == doctor.TlsSetup("127.0.0.1", cert.cert, cert.key, None)
