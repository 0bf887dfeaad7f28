"""Shared fixtures: simulated frames from the scene simulator, and a clock for the drivers;
the hooks that fail a skipped test under ``CI=true`` (``tests/skips.py``)."""

from __future__ import annotations

import functools
import types

import numpy as np
import pytest

from fzascan.pipeline.sim import qr_scene, render
from tests.skips import (  # noqa: F401  (the hooks)
    pytest_configure,
    pytest_make_collect_report,
    pytest_runtest_makereport,
)

NOISY = ({"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12})


@functools.lru_cache(maxsize=64)
def qr_frame(
    distance_mm: float,
    version: int = 3,
    ecc: str = "M",
    payload: str = "FZA-TEST",
    noisy: bool = True,
    camera: str = "paper-sim",
    side_mm: float = 200.0,
    seed: int = 1,
) -> np.ndarray:
    scene = qr_scene(
        payload,
        distance_mm,
        version=version,
        ecc=ecc,
        side_mm=side_mm,
        camera=camera,
        effects=NOISY if noisy else (),
        seed=seed,
    )
    frame, _ = render(scene)
    frame.setflags(write=False)
    return frame


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True)
def numpy_errors_raise():
    """Floating-point errors (overflow, invalid, divide) raise in every test: a hard case
    must be handled by design, not by luck of a NaN that nobody looks at."""
    with np.errstate(all="raise", under="ignore"):
        yield


class FakeClock:
    """``time`` for the driver modules: sleeping advances the clock at once, and every due
    time the driver waited for is kept."""

    def __init__(self) -> None:
        self.now = 1000.0
        self.waits: list[float] = []

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.now += seconds
            self.waits.append(self.now)


@pytest.fixture
def clock(monkeypatch):
    """The simulated and base drivers read this clock (no test waits on a wall clock)."""
    from fzascan.drivers import base as driver_base
    from fzascan.drivers import sim as sim_driver

    fake = FakeClock()
    stub = types.SimpleNamespace(monotonic=fake.monotonic, sleep=fake.sleep)
    monkeypatch.setattr(sim_driver, "time", stub)
    monkeypatch.setattr(driver_base, "time", stub)
    return fake
