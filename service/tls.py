"""TLS on the service's own port: HTTPS and WSS from ``FZASCAN_TLS_CERT`` and
``FZASCAN_TLS_KEY``, client certificates from ``FZASCAN_TLS_CLIENT_CA``, reloaded on SIGHUP.

- **At start** :class:`ServerTls` reads both PEM files and refuses, in one line naming the
  setting, a file it cannot read, one without a certificate or key in it, an encrypted key, a
  key that is not the certificate's, and a certificate that has expired or is not valid yet.
  The certificate file may hold the chain after the server's own certificate.
- **The context** is one ``ssl.SSLContext`` (TLS 1.2 at least) that uvicorn serves with:
  :meth:`ServerTls.uvicorn_options` hands it over through ``uvicorn.Config``'s
  ``ssl_context_factory``.
- **SIGHUP** (:meth:`ServerTls.listen_for_reload`, installed by the app's lifespan) reads and
  checks the files again and loads them into that same context: connections made after it get
  the renewed certificate, open ones keep theirs. What is loaded is what was checked: both
  files are read once and OpenSSL loads those bytes (from memory files, so the key is not
  copied to a disk). A reload that fails keeps the certificate being served, is logged, and
  stays a ``/health`` problem until a reload succeeds.
- **Client certificates.** With ``FZASCAN_TLS_CLIENT_CA`` every connection must present a
  certificate that CA signed (``CERT_REQUIRED``); for any other the server ends the handshake
  by closing the connection (asyncio sends no TLS alert, so a client sees the connection
  closed, not a reason). A verified certificate stands in for the bearer token
  (:func:`service.security.client_certificate`). The CA bundle is read at start only.
- **Plain HTTP beyond loopback** (:func:`plain_beyond_loopback`): the token and every result
  would cross the network in clear; the service warns at start and ``/health`` lists it
  (``FZASCAN_REQUIRE_TLS`` refuses to start instead: :mod:`service.settings`).

:func:`read_certificates`, :func:`read_key` and :func:`key_matches` are also what
``fzascan doctor`` checks the configured files with.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import datetime as dt
import logging
import os
import signal
import ssl
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.types import PrivateKeyTypes

from .settings import Settings, is_loopback

log = logging.getLogger("fzascan.service.tls")

CERT = "FZASCAN_TLS_CERT"
KEY = "FZASCAN_TLS_KEY"
CLIENT_CA = "FZASCAN_TLS_CLIENT_CA"


class TlsError(ValueError):
    """A TLS file the service cannot serve with; the message names the setting and the file."""

    def __init__(self, setting: str, path: Path | str, problem: str) -> None:
        super().__init__(f"{setting}: {path}: {problem}")
        self.setting = setting


def _read(path: Path, setting: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise TlsError(setting, path, f"cannot read it ({exc.strerror or exc})") from None


def read_certificates(path: Path, setting: str = CERT) -> list[x509.Certificate]:
    """The PEM certificates in ``path``, the first the server's own (a chain may follow)."""
    data = _read(path, setting)
    try:
        certs = x509.load_pem_x509_certificates(data)
    except ValueError:
        raise TlsError(setting, path, "no PEM certificate in it") from None
    return certs


def read_key(path: Path, setting: str = KEY) -> PrivateKeyTypes:
    """The PEM private key in ``path`` (unencrypted: the service reads it unattended)."""
    data = _read(path, setting)
    try:
        return serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise TlsError(
            setting, path, "the key is encrypted; give it unencrypted, readable by the service only"
        ) from None
    except (ValueError, UnsupportedAlgorithm):
        raise TlsError(setting, path, "no PEM private key in it") from None


def _public(key: Any) -> bytes:
    return bytes(
        key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    )


def key_matches(cert: x509.Certificate, key: PrivateKeyTypes) -> bool:
    """Whether ``key`` is the private half of ``cert``'s public key."""
    return _public(cert.public_key()) == _public(key.public_key())


def names(cert: x509.Certificate) -> list[str]:
    """The certificate's subject alternative names (DNS names and IP addresses) as text."""
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [str(n) for n in san.get_values_for_type(x509.DNSName)] + [
        str(a) for a in san.get_values_for_type(x509.IPAddress)
    ]


@dataclasses.dataclass(frozen=True)
class CertInfo:
    """What the log and ``/health`` say of the certificate being served."""

    serial: int
    subject: str
    not_before: dt.datetime
    not_after: dt.datetime
    names: tuple[str, ...]

    @classmethod
    def of(cls, cert: x509.Certificate) -> CertInfo:
        return cls(
            cert.serial_number,
            cert.subject.rfc4514_string(),
            cert.not_valid_before_utc,
            cert.not_valid_after_utc,
            tuple(names(cert)),
        )

    def describe(self) -> str:
        return (
            f"serial {self.serial:x}, {self.subject or 'no subject'}, "
            f"names {', '.join(self.names) or 'none'}, valid until {self.not_after:%Y-%m-%d %H:%M} UTC"
        )


def validity_problem(cert: x509.Certificate, now: dt.datetime) -> str | None:
    """Why ``cert`` is not valid at ``now`` (expired, not valid yet), or None."""
    if now > cert.not_valid_after_utc:
        return f"the certificate expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC"
    if now < cert.not_valid_before_utc:
        return f"the certificate is not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC"
    return None


def plain_beyond_loopback(settings: Settings) -> str | None:
    """The problem of serving plain HTTP on an address other machines reach, or None."""
    if is_loopback(settings.host):
        return None
    return (
        f"plain HTTP on {settings.host!r}, beyond loopback: the token and every result cross the "
        f"network in clear (set {CERT} and {KEY})"
    )


@contextlib.contextmanager
def _pem_files(*contents: bytes) -> Iterator[list[str]]:
    """Paths that read as ``contents`` (``load_cert_chain`` takes paths only): memory files
    where Linux has them, so the key is never written to a disk; else files in a private
    temporary directory."""
    if hasattr(os, "memfd_create") and os.path.isdir("/proc/self/fd"):
        fds: list[int] = []
        try:
            for data in contents:
                fds.append(os.memfd_create("fzascan-tls", os.MFD_CLOEXEC))
                with os.fdopen(os.dup(fds[-1]), "wb") as f:
                    f.write(data)
            yield [f"/proc/self/fd/{fd}" for fd in fds]  # each open reads from the start
        finally:
            for fd in fds:
                os.close(fd)
    else:
        with tempfile.TemporaryDirectory(prefix="fzascan-tls-") as tmp:  # mode 0700
            paths = []
            for i, data in enumerate(contents):
                path = os.path.join(tmp, f"{i}.pem")
                with os.fdopen(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "wb") as f:
                    f.write(data)
                paths.append(path)
            yield paths


class ServerTls:
    """The certificate the service serves and the ``SSLContext`` that serves it (see the
    module docstring); ``clock`` gives the time its validity is checked at."""

    def __init__(
        self,
        cert: Path,
        *,
        key: Path,
        client_ca: Path | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.cert_path, self.key_path, self.client_ca = Path(cert), Path(key), client_ca
        self.clock = clock
        self.context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        self.context.minimum_version = ssl.TLSVersion.TLSv1_2
        self.context.set_alpn_protocols(["http/1.1"])
        if client_ca is not None:
            read_certificates(Path(client_ca), CLIENT_CA)  # a clear error for a bad bundle
            try:
                self.context.load_verify_locations(cafile=str(client_ca))
            except (OSError, ssl.SSLError) as exc:
                raise TlsError(CLIENT_CA, client_ca, f"cannot load it ({exc})") from None
            self.context.verify_mode = ssl.CERT_REQUIRED
        self.failure: str | None = None
        self.info = self._load()

    @classmethod
    def from_settings(cls, settings: Settings) -> ServerTls | None:
        """The TLS ``settings`` ask for (``tls_cert``, ``tls_key``, ``tls_client_ca``), or None."""
        if settings.tls_cert is None or settings.tls_key is None:
            return None
        return cls(settings.tls_cert, key=settings.tls_key, client_ca=settings.tls_client_ca)

    def _now(self) -> dt.datetime:
        return dt.datetime.fromtimestamp(self.clock(), dt.UTC)

    def _load(self) -> CertInfo:
        """Read and check both files, then load exactly those bytes into the context."""
        cert_pem = _read(self.cert_path, CERT)
        key_pem = _read(self.key_path, KEY)
        certs = read_certificates(self.cert_path)
        key = read_key(self.key_path)
        if not key_matches(certs[0], key):
            raise TlsError(
                KEY, self.key_path, f"it is not the key of the certificate in {CERT} ({self.cert_path})"
            )
        problem = validity_problem(certs[0], self._now())
        if problem is not None:
            raise TlsError(CERT, self.cert_path, problem)
        with _pem_files(cert_pem, key_pem) as (cert_copy, key_copy):
            try:
                # a scratch context first: a failed load leaves the served one as it was
                ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(cert_copy, key_copy)
                self.context.load_cert_chain(cert_copy, key_copy)
            except ssl.SSLError as exc:
                raise TlsError(CERT, self.cert_path, f"OpenSSL cannot load it with {KEY}: {exc}") from None
        return CertInfo.of(certs[0])

    def reload(self) -> bool:
        """Load the files again (SIGHUP); a failure keeps the certificate being served."""
        try:
            info = self._load()
        except TlsError as exc:
            stamp = f"{self._now():%Y-%m-%d %H:%M:%S} UTC"
            self.failure = f"TLS reload at {stamp} failed, still serving serial {self.info.serial:x}: {exc}"
            log.error("%s", self.failure)
            return False
        self.info, self.failure = info, None
        log.info("TLS certificate reloaded: %s", info.describe())
        return True

    def problem(self) -> str | None:
        """What ``/health`` lists: a failed reload, or a served certificate that has expired."""
        found = [self.failure] if self.failure else []
        if self._now() > self.info.not_after:
            found.append(
                f"the TLS certificate being served expired on {self.info.not_after:%Y-%m-%d %H:%M} UTC"
            )
        return "; ".join(found) or None

    def listen_for_reload(self, loop: asyncio.AbstractEventLoop) -> bool:
        """Reload on SIGHUP from ``loop``; False where signals cannot reach it (a loop off the
        main thread, a platform without SIGHUP)."""
        return on_sighup(loop, self.reload)

    def uvicorn_options(self) -> dict[str, Any]:
        """Keyword arguments for ``uvicorn.Config``: serve with this context."""

        def factory(config: Any, default: Callable[[], ssl.SSLContext]) -> ssl.SSLContext:
            return self.context

        return {"ssl_context_factory": factory}


def on_sighup(loop: asyncio.AbstractEventLoop, handler: Callable[[], object]) -> bool:
    """Run ``handler`` on SIGHUP from ``loop``; False where signals cannot reach it (a loop off
    the main thread, a platform without SIGHUP)."""
    sighup = getattr(signal, "SIGHUP", None)
    if sighup is None:
        return False
    try:
        loop.add_signal_handler(sighup, handler)
    except (RuntimeError, ValueError, NotImplementedError):
        return False
    return True
