"""A missing test dependency skips locally and fails under ``CI=true``; a hardware test may
skip anywhere; ``-rfEs`` (the project's addopts) prints every skip's reason."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CASES = """
import pytest
from tests.skips import HARDWARE, require, require_command

def test_needs_a_module():
    require("fzascan_no_such_module")

def test_needs_a_command():
    require_command("fzascan-no-such-command")

@pytest.mark.hardware
def test_needs_a_device():
    pytest.skip("no such device here")

def test_runs():
    assert require("json").dumps(1) == "1"
"""

MODULE_LEVEL = """
from tests.skips import require
require("fzascan_no_such_module")

def test_never_collected():
    pass
"""


def run_pytest(tmp_path: Path, ci: str | None, source: str = CASES) -> subprocess.CompletedProcess[str]:
    (tmp_path / "test_cases.py").write_text(source)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    if ci is not None:
        env["CI"] = ci
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-p",
            "tests.skips",
            "-p",
            "no:cacheprovider",
            "-rfEs",
            "-q",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=120,
    )


def test_locally_a_missing_dependency_skips_with_its_reason(tmp_path):
    out = run_pytest(tmp_path, None)
    assert out.returncode == 0, out.stdout
    assert "1 passed, 3 skipped" in out.stdout, out.stdout
    for reason in (
        "test dependency 'fzascan_no_such_module' is not installed",
        "test dependency: command 'fzascan-no-such-command' is not installed",
        "no such device here",
    ):
        assert reason in out.stdout, out.stdout  # -rs: each skip's reason is printed


@pytest.mark.parametrize("ci", ["true", "1"])
def test_under_ci_a_missing_dependency_fails_and_only_hardware_skips(tmp_path, ci):
    out = run_pytest(tmp_path, ci)
    assert out.returncode == 1, out.stdout
    assert "2 failed, 1 passed, 1 skipped" in out.stdout, out.stdout
    assert "SKIPPED [1] test_cases.py" in out.stdout and "no such device here" in out.stdout
    assert "FAILED test_cases.py::test_needs_a_module" in out.stdout
    assert "FAILED test_cases.py::test_needs_a_command" in out.stdout
    assert "skipped under CI=true (test dependency 'fzascan_no_such_module' is not installed)" in out.stdout


def test_a_module_skipped_at_import_skips_locally_and_is_a_collection_error_under_ci(tmp_path):
    local = run_pytest(tmp_path, None, MODULE_LEVEL)
    assert local.returncode == 5 and "1 skipped" in local.stdout, local.stdout  # 5: no test ran
    ci = run_pytest(tmp_path, "true", MODULE_LEVEL)
    assert ci.returncode == 2 and "ERROR collecting test_cases.py" in ci.stdout, ci.stdout
    assert (
        "module skipped under CI=true (test dependency 'fzascan_no_such_module' is not installed)"
        in ci.stdout
    )
