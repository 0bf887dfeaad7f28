"""The peers' venv cache (``bench.peers``): built once outside any benchmark output, reused by
the next run, rebuilt for a changed requirement list. Real venvs, filled by real pip from
local wheels (no network): a probe package whose version says which requirement was installed."""

from __future__ import annotations

import base64
import hashlib
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from fzascan.bench import peers


def probe_wheel(folder: Path, version: str) -> Path:
    """A minimal pure-Python wheel of the package ``fzpeerprobe`` (``VERSION == version``)."""
    dist = f"fzpeerprobe-{version}.dist-info"
    files = {
        "fzpeerprobe.py": f"VERSION = {version!r}\n",
        f"{dist}/METADATA": f"Metadata-Version: 2.1\nName: fzpeerprobe\nVersion: {version}\n",
        f"{dist}/WHEEL": "Wheel-Version: 1.0\nGenerator: tests\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
    }
    record = []
    for name, text in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(text.encode()).digest()).rstrip(b"=").decode()
        record.append(f"{name},sha256={digest},{len(text.encode())}")
    record.append(f"{dist}/RECORD,,")
    files[f"{dist}/RECORD"] = "\n".join(record) + "\n"
    path = folder / f"fzpeerprobe-{version}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w") as whl:
        for name, text in files.items():
            whl.writestr(name, text)
    return path


#: the real ``subprocess.run``, for this module's own commands (the spy below records ``bench.peers``')
RUN = subprocess.run


def installed_version(python: Path) -> str:
    return RUN(
        [str(python), "-c", "import fzpeerprobe; print(fzpeerprobe.VERSION)"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A cache holding one built venv (probe 1.0), shared by the tests that only read it;
    the probe wheels 1.0 and 2.0 beside it."""
    folder = tmp_path_factory.mktemp("peers")
    wheels = {v: probe_wheel(folder, v) for v in ("1.0", "2.0")}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FZASCAN_PEER_CACHE", str(folder / "cache"))
        python = peers.ensure_env("pyholoscope", [str(wheels["1.0"])])
    return folder / "cache", wheels, python


@pytest.fixture
def cache(built, monkeypatch):
    monkeypatch.setenv("FZASCAN_PEER_CACHE", str(built[0]))
    return built


@pytest.fixture
def subprocesses(monkeypatch):
    """The commands ``bench.peers`` runs (each still run for real)."""
    calls: list[list[str]] = []

    def spy(cmd, *args, **kwargs):
        calls.append([str(c) for c in cmd])
        return RUN(cmd, *args, **kwargs)

    monkeypatch.setattr(peers.subprocess, "run", spy)
    return calls


def test_the_cache_is_outside_the_output_under_xdg_cache_home(tmp_path, monkeypatch):
    monkeypatch.delenv("FZASCAN_PEER_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert peers.cache_dir() == tmp_path / "xdg" / "fzascan" / "peers"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert peers.cache_dir() == Path.home() / ".cache" / "fzascan" / "peers"
    # one folder per peer and requirement set, the same for the same list in any order
    a = peers.env_dir("lensless", ["a==1", "b==2"])
    assert a == peers.env_dir("lensless", ["b==2", "a==1"])
    assert a != peers.env_dir("lensless", ["a==1", "b==3"]) and a.name.startswith("lensless-")
    assert peers.env_dir("lensless") == peers.env_dir("lensless", peers.PEERS["lensless"]["requirements"])


def test_a_second_run_reuses_the_env(cache, subprocesses):
    root, wheels, python = cache
    assert python.is_relative_to(root) and installed_version(python) == "1.0"
    assert peers.ensure_env("pyholoscope", [str(wheels["1.0"])]) == python
    assert subprocesses == []  # no venv made, nothing installed


def test_a_changed_requirement_list_rebuilds_it(cache, subprocesses):
    root, wheels, first = cache
    second = peers.ensure_env("pyholoscope", [str(wheels["2.0"])])
    assert second != first and second.is_relative_to(root) and installed_version(second) == "2.0"
    assert any("venv" in c for c in subprocesses) and any(str(wheels["2.0"]) in c for c in subprocesses)
    # the first list keeps its own folder: going back installs nothing
    subprocesses.clear()
    assert peers.ensure_env("pyholoscope", [str(wheels["1.0"])]) == first and subprocesses == []
    assert installed_version(first) == "1.0"


def test_an_interrupted_build_is_built_again(cache, subprocesses):
    _, wheels, _ = cache
    # what a run killed during pip install leaves: the venv, no marker
    root = peers.env_dir("lensless", [str(wheels["1.0"])])
    RUN([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True)
    assert peers.ensure_env("lensless", [str(wheels["1.0"])]) == root / "bin" / "python"
    assert any("install" in c for c in subprocesses) and installed_version(root / "bin" / "python") == "1.0"
    assert (root / peers.MARKER).exists()


def test_a_failed_install_is_reported_and_not_taken_for_a_built_env(tmp_path, cache):
    missing = tmp_path / "fzpeerprobe-9.0-py3-none-any.whl"
    with pytest.raises(peers.PeerUnavailable, match="could not install"):
        peers.ensure_env("lensless", [str(missing)])
    assert not (peers.env_dir("lensless", [str(missing)]) / peers.MARKER).exists()
