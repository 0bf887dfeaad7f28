"""The kiosk page in headless Chromium against a real server (Debian's chromium package)."""

from __future__ import annotations

import shutil
import subprocess

import httpx
import pytest

from tests.service.conftest import PAYLOADS, live, settings_for, wait_for

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: skipped locally without Chromium; under CI=true the skip fails (tests/skips.py)
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="test dependency: command 'chromium' is not installed"
)
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1000,800",
    "--virtual-time-budget=6000",
]


def latest_texts(server) -> list[str]:
    response = httpx.get(server.url + "/results/latest", timeout=5)
    if response.status_code != 200:
        return []
    return [c["text"] for c in response.json()["codes"]]


@needs_chromium
def test_kiosk_page_shows_the_last_code_live(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=3.0)) as server:
        # the latest result must be the last frame's (earlier frames may be dropped when a
        # scan is slower than the replay: the mailbox keeps the newest, as on a kiosk)
        wait_for(lambda: latest_texts(server) == [PAYLOADS[-1]], timeout=60)
        base = [CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}"]
        # headless Chromium's virtual time budget can run out before the websocket's first
        # message on a loaded machine: a second page load, not a weaker check
        for _ in range(2):
            dom = subprocess.run(
                [*base, "--dump-dom", server.url + "/"], capture_output=True, text=True, timeout=90
            ).stdout
            if f'id="payload" class="payload">{PAYLOADS[-1]}<' in dom:
                break
        shot = tmp_path / "kiosk.png"
        subprocess.run([*base, f"--screenshot={shot}", server.url + "/"], capture_output=True, timeout=90)
    assert f'id="payload" class="payload">{PAYLOADS[-1]}<' in dom
    assert 'class="conn conn-open"' in dom and ">live<" in dom
    assert 'class="state state-new">new<' in dom
    assert 'id="distance">' in dom and " mm<" in dom
    assert shot.stat().st_size > 10_000 and shot.read_bytes().startswith(b"\x89PNG")
