"""Process-wide settings: applied while a worker runs, restored when it stops."""

from __future__ import annotations

import sys

import pytest

from fzascan.pipeline import operators
from fzascan.service.results import Journal
from fzascan.service.worker import GIL_SWITCH_S, Worker, WorkerOptions
from fzascan.service.worker.tuning import ProcessTuning

from .conftest import CAM, OPTIONS, ListDriver


@pytest.fixture
def switch_interval():
    """The interpreter's switch interval at Python's default for the test, put back after."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(0.005)
    yield 0.005
    sys.setswitchinterval(before)


def test_a_worker_lowers_the_switch_interval_while_it_runs_and_stop_restores_it(tmp_path, switch_interval):
    worker = Worker(
        driver=ListDriver([], end=False),
        camera=CAM,
        scan_options=OPTIONS,
        journal=Journal(tmp_path / "j.sqlite3"),
        publish=lambda record: None,
        worker_options=WorkerOptions(warm_up=False),
    )
    worker.start()
    try:
        assert sys.getswitchinterval() == pytest.approx(GIL_SWITCH_S)
    finally:
        worker.stop()
    assert sys.getswitchinterval() == pytest.approx(switch_interval)
    worker.stop()  # a second stop changes nothing
    assert sys.getswitchinterval() == pytest.approx(switch_interval)


def test_tuning_restores_the_fft_backend_and_the_switch_interval(switch_interval):
    pytest.importorskip("mkl_fft")  # two backends to switch between
    before = operators.FFT_BACKEND
    other = "pocketfft" if before == "mkl" else "mkl"
    tuning = ProcessTuning(switch_interval_s=0.002, fft_backend=other)
    tuning.apply()
    try:
        assert sys.getswitchinterval() == pytest.approx(0.002) and tuning.applied
        assert operators.FFT_BACKEND == other
    finally:
        tuning.restore()
    assert sys.getswitchinterval() == pytest.approx(switch_interval)
    assert operators.FFT_BACKEND == before and not tuning.applied


def test_tuning_never_raises_the_switch_interval_nor_undoes_a_later_change(switch_interval):
    low = ProcessTuning(switch_interval_s=0.5)  # higher than the current: left alone
    low.apply()
    assert sys.getswitchinterval() == pytest.approx(switch_interval) and not low.applied
    low.restore()
    tuning = ProcessTuning(switch_interval_s=0.001)
    tuning.apply()
    sys.setswitchinterval(0.003)  # someone else's change after ours
    tuning.restore()
    assert sys.getswitchinterval() == pytest.approx(0.003)
