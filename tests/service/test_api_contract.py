"""The OpenAPI document is the server's contract: schemathesis, with every check and every
phase (coverage, fuzzing, the stateful phase following the document's links), against a real
``fzascan serve`` on loopback, once without a token and once with one: zero failures, so no
5xx, no status or body the document does not declare, nothing it refuses accepted and
nothing it allows refused.

``GET /events`` (server-sent events) is left out: it streams for as long as the client
reads, which a request-per-case tester cannot end; its refusals are in test_routes.py and its
records in test_schema.py. The websocket is not an OpenAPI operation. ``POST /scan``'s frames
come from :mod:`tests.service.schemathesis_hooks` (a schema can say "bytes", not "a PNG").
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import urllib.request
from pathlib import Path
from xml.etree import ElementTree

import pytest

from fzascan.bench import harness

RECORDING = harness.ROOT / "service" / "samples" / "recording"
TOKEN = "contract-test-token-0123456789"
MAX_EXAMPLES = 25  # per operation and phase: about 40 s a run on two cores
STREAMING = "/events"


def schemathesis(url: str, report: Path, *headers: str) -> subprocess.CompletedProcess[str]:
    st = Path(sys.executable).with_name("st")
    cmd = [str(st), "run", f"{url}/openapi.json", "--checks", "all"]
    cmd += ["--phases", "examples,coverage,fuzzing,stateful", "--max-examples", str(MAX_EXAMPLES)]
    cmd += ["--exclude-path", STREAMING, "--workers", "1", "--request-timeout", "60"]
    cmd += ["--generation-database", "none", "--no-color", "--report", "junit"]
    cmd += ["--report-junit-path", str(report)]
    for header in headers:
        cmd += ["-H", header]
    # the hooks (POST /scan's frames) are imported from the checkout
    env = {
        **os.environ,
        "PYTHONPATH": str(harness.ROOT),
        "SCHEMATHESIS_HOOKS": "tests.service.schemathesis_hooks",
    }
    return subprocess.run(
        cmd, cwd=report.parent, env=env, capture_output=True, text=True, timeout=600, check=False
    )


@pytest.mark.parametrize("token", [None, TOKEN], ids=["without-token", "with-token"])
def test_the_server_keeps_its_openapi_contract(tmp_path, token):
    settings = {
        "FZASCAN_REPLAY_LOOP": "false",  # three frames, then the camera idles: the cores are the tester's
        "FZASCAN_REPLAY_LOSSLESS": "true",
        "FZASCAN_UPLOAD_TIMEOUT_S": "120",
    }
    if token is not None:
        settings["FZASCAN_TOKEN"] = token
    env = harness.serve_env(tmp_path / "journal.sqlite3", **settings)
    frames = len(list(RECORDING.glob("*.png")))
    auth = [] if token is None else [f"Authorization: Bearer {token}"]
    with (tmp_path / "serve.log").open("wb") as log:
        with harness.serve(
            RECORDING, env, driver="replay", ready=lambda h: h["last_result_id"] >= frames, log=log
        ) as server:
            with urllib.request.urlopen(f"{server.url}/openapi.json", timeout=10) as r:
                doc = json.loads(r.read())
            run = schemathesis(server.url, tmp_path / "junit.xml", *auth)
            alive = server.proc.poll() is None
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-20_000:]
    assert alive, (tmp_path / "serve.log").read_text()[-5000:]
    operations = {f"{m.upper()} {p}" for p, ops in doc["paths"].items() for m in ops if p != STREAMING}
    tested = {case.get("name") for case in ElementTree.parse(tmp_path / "junit.xml").iter("testcase")}
    assert operations <= tested, sorted(operations - tested)
    assert "No issues found" in out and "Stateful" in out, out[-5000:]
    # the document describes the service as it runs: the bearer scheme only where a token is
    schemes = doc.get("components", {}).get("securitySchemes", {})
    assert (schemes.get("HTTPBearer", {}).get("scheme") == "bearer") == (token is not None)
