"""Test dependencies and skips: a machine without a test's dependency skips it, CI fails it.

Locally a missing module, command or device skips the tests that need it, with the reason.
Under ``CI=true`` every skip is a failure naming that reason (a broken install must not pass
as green), except a test marked ``hardware``: one that needs a device no CI machine has.
``tests/conftest.py`` installs the two hooks; the helpers are what tests call.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Generator
from types import ModuleType
from typing import Any

import pytest

#: the marker of a test that needs a device no CI machine has: it may skip under CI too
HARDWARE = "hardware"


def under_ci() -> bool:
    """True where ``CI`` says so (``true``, ``1`` or ``yes``, as CI services set it)."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def missing(reason: str) -> None:
    """Skip the calling test (or module, at import) for ``reason``; under CI the hook below
    turns that skip into a failure."""
    pytest.skip(reason, allow_module_level=True)


def require(module: str, reason: str | None = None) -> ModuleType:
    """``module`` imported, or the calling test (or module, at import) skipped: a missing
    test dependency, which fails under CI."""
    return pytest.importorskip(module, reason=reason or f"test dependency {module!r} is not installed")


def require_command(name: str, path: str | None = None, reason: str | None = None) -> str:
    """The path of command ``name`` (looked up on ``PATH``, then on ``path``), or the calling
    test skipped: a missing test dependency, which fails under CI."""
    found = shutil.which(name) or (shutil.which(name, path=path) if path else None)
    if found is None:
        missing(reason or f"test dependency: command {name!r} is not installed")
    assert found is not None
    return found


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        f"{HARDWARE}: needs a device no CI machine has (the one test kind that may skip under CI=true)",
    )


def require_aravis() -> ModuleType:
    """Aravis 0.8 through GObject introspection, GigE Vision discovery disabled before any
    other Aravis call (it would broadcast on every interface), or the caller skipped: a
    missing test dependency, which fails under CI."""
    gi = require("gi")
    try:
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ValueError, ImportError):
        missing("test dependency: the Aravis 0.8 typelib is not installed")
    Aravis.disable_interface("GigEVision")
    return Aravis  # type: ignore[no-any-return]


def _as_failure(report: Any, what: str) -> None:
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    reason = reason.removeprefix("Skipped: ")
    report.outcome = "failed"
    report.longrepr = f"{what} skipped under CI=true ({reason}); install it or mark the test {HARDWARE!r}"


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None, Any, Any]:
    report = yield
    if report.skipped and under_ci() and not hasattr(report, "wasxfail"):
        if item.get_closest_marker(HARDWARE) is None:
            _as_failure(report, "test")
    return report


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> Generator[None, Any, Any]:
    report = yield
    if report.skipped and under_ci():
        _as_failure(report, "module")
    return report
