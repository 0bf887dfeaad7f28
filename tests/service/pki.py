"""Certificates made by the ``openssl`` command for the TLS tests: CAs, and server and client
certificates they sign (P-256 keys, subject alternative names, any validity in days, a
negative one for a certificate that has already expired)."""

from __future__ import annotations

import dataclasses
import secrets
import ssl
import subprocess
from collections.abc import Sequence
from pathlib import Path

from tests.skips import require_command

LOCAL_NAMES = ("IP:127.0.0.1", "DNS:localhost")


@dataclasses.dataclass(frozen=True)
class Issued:
    cert: Path
    key: Path
    serial: int


class Pki:
    """Certificates under ``root``, made by ``openssl``."""

    def __init__(self, root: Path) -> None:
        self.openssl = require_command("openssl")
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    def _run(self, *args: str | Path) -> None:
        done = subprocess.run([self.openssl, *map(str, args)], cwd=self.root, capture_output=True, text=True)
        assert done.returncode == 0, f"openssl {' '.join(map(str, args))}: {done.stderr}"

    def _key_args(self, key: Path) -> list[str | Path]:
        return ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", key]

    def ca(self, name: str, days: int = 365) -> Issued:
        """A self-signed CA."""
        cert, key = self.root / f"{name}.pem", self.root / f"{name}.key"
        serial = secrets.randbits(63)
        self._run(
            "req", "-x509", *self._key_args(key), "-out", cert, "-subj", f"/CN={name}",
            "-days", str(days), "-set_serial", str(serial),
            "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign",
        )  # fmt: skip
        return Issued(cert, key, serial)

    def issue(
        self,
        ca: Issued,
        name: str,
        names: Sequence[str] = LOCAL_NAMES,
        days: int = 30,
        client: bool = False,
    ) -> Issued:
        """A certificate ``ca`` signs: for a server (``names``: its subject alternative names)
        or, with ``client``, for a client; a new key and a random serial each time."""
        cert, key, csr = (self.root / f"{name}.{ext}" for ext in ("pem", "key", "csr"))
        ext = self.root / f"{name}.ext"
        lines = [
            "basicConstraints=critical,CA:FALSE",
            "keyUsage=critical,digitalSignature",
            f"extendedKeyUsage={'clientAuth' if client else 'serverAuth'}",
            "subjectKeyIdentifier=hash",
            "authorityKeyIdentifier=keyid",
        ]
        if names:
            lines.append("subjectAltName=" + ",".join(names))
        ext.write_text("\n".join(lines) + "\n")
        serial = secrets.randbits(63)
        self._run("req", "-new", *self._key_args(key), "-out", csr, "-subj", f"/CN={name}")
        self._run(
            "x509", "-req", "-in", csr, "-CA", ca.cert, "-CAkey", ca.key, "-days", str(days),
            "-set_serial", str(serial), "-extfile", ext, "-out", cert,
        )  # fmt: skip
        return Issued(cert, key, serial)


def client_context(ca: Issued, client: Issued | None = None) -> ssl.SSLContext:
    """A TLS client that trusts ``ca`` (and presents ``client``'s certificate)."""
    context = ssl.create_default_context(cafile=str(ca.cert))
    if client is not None:
        context.load_cert_chain(client.cert, client.key)
    return context
