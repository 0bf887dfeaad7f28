"""A cold scan's second core (pipeline.cores): the same answer as one core, used only by a
thread that has the machine to itself."""

import concurrent.futures
import threading

import numpy as np
import pytest

from fzascan.pipeline import cores
from fzascan.pipeline.operators import set_thread_fft_workers
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from tests.conftest import qr_frame

CAM = PRESETS["paper-sim"]


def _in_thread(fn, workers):
    """``fn()`` on a fresh thread whose FFT worker count is ``workers``."""

    def run():
        set_thread_fft_workers(workers)
        return fn()

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        return pool.submit(run).result()


def test_a_thread_on_one_core_gets_no_helper():
    assert _in_thread(cores.helper, 1) is None
    helper = _in_thread(cores.helper, None)
    assert (helper is not None) == (cores._cores() > 1)


def test_map_split_keeps_order_and_runs_every_second_item_on_the_pool():
    threads = {}

    def fn(x):
        threads[x] = threading.current_thread().name
        return x * x

    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="other") as pool:
        assert cores.map_split(fn, list(range(7)), pool) == [x * x for x in range(7)]
    assert all(threads[x].startswith("other") == (x % 2 == 1) for x in range(7))
    assert cores.map_split(fn, [3], pool=None) == [9]
    with concurrent.futures.ThreadPoolExecutor(1) as pool, pytest.raises(ZeroDivisionError):
        cores.map_split(lambda x: 1 / x, [1, 0], pool)


@pytest.mark.skipif(cores._cores() < 2, reason="one core: no helper to compare with")
def test_a_scan_on_two_cores_gives_the_one_core_answer():
    frame = qr_frame(230.0, 3, "M", "two cores")
    options = ScanOptions(keep_images=True)
    one = _in_thread(lambda: scan(frame, CAM, options), 1)
    two = _in_thread(lambda: scan(frame, CAM, options), None)
    assert [c.text for c in one.codes] == [c.text for c in two.codes] == ["two cores"]
    assert one.focus.distances_mm.tolist() == two.focus.distances_mm.tolist()  # the same planes
    np.testing.assert_allclose(two.focus.scores, one.focus.scores, rtol=0, atol=0)
    # ADMM's halves add their partial sums in one order on one core and two: the same bits
    assert one.quality.to_dict() == two.quality.to_dict()
    np.testing.assert_array_equal(two.reconstruction, one.reconstruction)
    assert two.distance_mm == one.distance_mm
