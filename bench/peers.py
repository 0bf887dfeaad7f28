"""Peers run on the same frames, each in a virtual environment of its own.

PyHoloscope (PyPI ``pyholoscope``) and LenslessPiCam (PyPI ``lensless``) need
``opencv-python``, which clashes with ``opencv-contrib-python-headless``, and ``lensless``
pins numpy 1.26.4 on Python 3.11: so neither is ever imported here. Each gets a venv and a
small script under ``bench/peer_scripts/`` that reads frames and parameters from a job file
and writes results as files. A peer that cannot be set up is reported with the reason.

The venvs live outside any benchmark output, in ``$FZASCAN_PEER_CACHE`` or
``$XDG_CACHE_HOME/fzascan/peers`` (``~/.cache/fzascan/peers``), one folder per peer and
requirement set: ``<name>-<hash>``, the hash of the requirement list and the interpreter
(version, platform, base executable) that built it. A run whose folder exists and is complete
uses it as it is; a changed requirement list, or another Python, gets a folder of its own, so
switching back does not reinstall either. Two benchmark runs at once build a venv once: the
build holds an exclusive lock on ``<folder>.lock``. A folder is complete when its marker
(``.fzascan-installed``, the requirement list written last) is there; an interrupted install
leaves none and is built anew. The venv is made without pip of its own and filled by this
interpreter's pip (``pip --python``): seconds instead of the half minute ``ensurepip`` takes.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import importlib.util
import json
import os
import platform
import shutil
import subprocess
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

SCRIPTS = Path(__file__).with_name("peer_scripts")
PEERS = {
    "pyholoscope": {"requirements": ["pyholoscope==1.1.3"], "script": "pyholoscope_focus.py"},
    "lensless": {"requirements": ["lensless==1.0.8"], "script": "lensless_admm.py"},
}
MARKER = ".fzascan-installed"


class PeerUnavailable(RuntimeError):
    """The peer's environment could not be created or its script failed."""


def cache_dir() -> Path:
    """Where the peers' venvs are kept (never inside a benchmark's output folder)."""
    if os.environ.get("FZASCAN_PEER_CACHE"):
        return Path(os.environ["FZASCAN_PEER_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fzascan" / "peers"


def env_key(requirements: Sequence[str]) -> str:
    """The hash naming a venv: its requirement list (order-insensitive) and the interpreter
    that builds it (a venv links to its base Python and holds wheels built for its version)."""
    spec = {
        "requirements": sorted(requirements),
        "python": list(sys.version_info[:3]),
        "platform": platform.platform(),
        "base": getattr(sys, "_base_executable", sys.executable),
    }
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def env_dir(name: str, requirements: Sequence[str] | None = None) -> Path:
    """The folder of peer ``name``'s venv for ``requirements`` (default: its own)."""
    reqs = list(PEERS[name]["requirements"] if requirements is None else requirements)
    return cache_dir() / f"{name}-{env_key(reqs)}"


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _complete(root: Path, wanted: str) -> bool:
    python, marker = root / "bin" / "python", root / MARKER
    return python.exists() and marker.exists() and marker.read_text() == wanted


def ensure_env(name: str, requirements: Sequence[str] | None = None, timeout_s: float = 900) -> Path:
    """The python of peer ``name``'s venv, built and installed on first use and reused after.

    ``requirements`` (default: the peer's own, :data:`PEERS`) are pip requirement strings or
    paths to wheels."""
    reqs = list(PEERS[name]["requirements"] if requirements is None else requirements)
    root = env_dir(name, reqs)
    python = root / "bin" / "python"
    wanted = "\n".join(reqs)
    if _complete(root, wanted):
        return python
    with _locked(root.with_name(root.name + ".lock")):
        if _complete(root, wanted):  # another run built it while this one waited
            return python
        own_pip = importlib.util.find_spec("pip") is None
        try:
            shutil.rmtree(root, ignore_errors=True)
            subprocess.run(
                [sys.executable, "-m", "venv", *([] if own_pip else ["--without-pip"]), str(root)],
                check=True,
                capture_output=True,
                timeout=300,
            )
            pip = (
                [str(python), "-m", "pip"]
                if own_pip
                else [sys.executable, "-m", "pip", "--python", str(python)]
            )
            if reqs:
                subprocess.run(
                    [*pip, "install", "-q", "--disable-pip-version-check", *reqs],
                    check=True,
                    capture_output=True,
                    text=True,
                    timeout=timeout_s,
                )
        except subprocess.CalledProcessError as exc:
            tail = (exc.stderr or exc.stdout or "").strip().splitlines()[-1:] or [str(exc)]
            raise PeerUnavailable(f"{name}: could not install {' '.join(reqs)}: {tail[0]}") from None
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise PeerUnavailable(f"{name}: could not create its environment: {exc}") from None
        (root / MARKER).write_text(wanted)  # last: a folder without it is an unfinished build
    return python


def run(name: str, job: dict[str, Any], workdir: Path, *, timeout_s: float = 1800) -> dict[str, Any]:
    python = ensure_env(name)
    job_file, out_file = workdir / f"{name}-job.json", workdir / f"{name}-out.json"
    job_file.write_text(json.dumps(job))
    try:
        subprocess.run(
            [str(python), str(SCRIPTS / str(PEERS[name]["script"])), str(job_file), str(out_file)],
            check=True,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    except subprocess.CalledProcessError as exc:
        tail = (exc.stderr or "").strip().splitlines()[-1:] or [str(exc)]
        raise PeerUnavailable(f"{name}: its script failed: {tail[0]}") from None
    except subprocess.TimeoutExpired:
        raise PeerUnavailable(f"{name}: its script ran past {timeout_s} s") from None
    return json.loads(out_file.read_text())
