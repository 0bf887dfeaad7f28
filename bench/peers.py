"""Peers run on the same frames, each in a virtual environment of its own.

PyHoloscope (PyPI ``pyholoscope``) and LenslessPiCam (PyPI ``lensless``) need
``opencv-python``, which clashes with ``opencv-contrib-python-headless``, and ``lensless``
pins numpy 1.26.4 on Python 3.11: so neither is ever imported here. Each gets a venv, created
once and cached (``$FZASCAN_PEER_CACHE`` or ``~/.cache/fzascan-bench/peers``), and a small
script under ``bench/peer_scripts/`` that reads frames and parameters from a job file and
writes results as files. A peer that cannot be set up is reported with the reason.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

SCRIPTS = Path(__file__).with_name("peer_scripts")
PEERS = {
    "pyholoscope": {"requirements": ["pyholoscope==1.1.3"], "script": "pyholoscope_focus.py"},
    "lensless": {"requirements": ["lensless==1.0.8"], "script": "lensless_admm.py"},
}


class PeerUnavailable(RuntimeError):
    """The peer's environment could not be created or its script failed."""


def cache_dir() -> Path:
    return Path(os.environ.get("FZASCAN_PEER_CACHE", Path.home() / ".cache" / "fzascan-bench" / "peers"))


def ensure_env(name: str, timeout_s: float = 900) -> Path:
    """The peer venv's python, creating and installing it on first use."""
    spec = PEERS[name]
    root = cache_dir() / name
    python = root / "bin" / "python"
    marker = root / ".fzascan-installed"
    wanted = " ".join(spec["requirements"])
    if python.exists() and marker.exists() and marker.read_text() == wanted:
        return python
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            [sys.executable, "-m", "venv", "--clear", str(root)], check=True, capture_output=True, timeout=120
        )
        subprocess.run(
            [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", *spec["requirements"]],
            check=True,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    except subprocess.CalledProcessError as exc:
        tail = (exc.stderr or exc.stdout or "").strip().splitlines()[-1:] or [str(exc)]
        raise PeerUnavailable(f"{name}: could not install {wanted}: {tail[0]}") from None
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise PeerUnavailable(f"{name}: could not create its environment: {exc}") from None
    marker.write_text(wanted)
    return python


def run(name: str, job: dict[str, Any], workdir: Path, timeout_s: float = 1800) -> dict[str, Any]:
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
