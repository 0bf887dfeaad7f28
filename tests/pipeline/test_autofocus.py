import numpy as np
import pytest

from fzascan.pipeline.autofocus import autofocus, fast_search, sweep, sweep_distances
from fzascan.pipeline.backprop import BackPropagator
from fzascan.pipeline.optics import PRESETS
from tests.conftest import qr_frame

CAM = PRESETS["paper-sim"]


def test_sweep_grid_is_the_papers():
    zs = sweep_distances(100, 400, 5)
    assert len(zs) == 61 and zs[0] == 100 and zs[-1] == 400


@pytest.mark.parametrize("z, version", [(150.0, 2), (250.0, 4), (350.0, 1)])
def test_wtn_sweep_finds_the_distance(z, version):
    bp = BackPropagator(qr_frame(z, version), CAM)
    result = sweep(bp, metric="wtn")
    assert result.planes_evaluated == 61 and result.strategy == "sweep"
    assert abs(result.distance_mm - z) / z <= 0.025
    assert len(result.scores) == 61 and np.all(np.isfinite(result.scores))


@pytest.mark.parametrize("z, version", [(170.0, 3), (230.0, 5), (310.0, 6), (345.0, 2)])
def test_fast_search_is_cheap_and_close(z, version):
    bp = BackPropagator(qr_frame(z, version), CAM)
    result = fast_search(bp, metric="wtn")
    assert result.fallback is None and result.strategy == "fast"
    assert result.planes_evaluated <= 16
    assert abs(result.distance_mm - z) / z <= 0.03


def test_fast_search_falls_back_to_the_sweep_at_the_range_edge():
    bp = BackPropagator(qr_frame(120.0, 2), CAM)
    result = fast_search(bp, metric="wtn", z_range_mm=(150.0, 400.0))
    assert result.strategy == "fast->sweep" and result.fallback == "edge"
    assert result.distance_mm == 150.0


def test_flat_frame_falls_back_and_returns_a_defined_distance():
    bp = BackPropagator(np.full((64, 64), 100.0), CAM)
    result = fast_search(bp, metric="wtn")
    assert result.fallback == "flat"
    assert 100.0 <= result.distance_mm <= 400.0


def test_hint_narrows_the_search():
    bp = BackPropagator(qr_frame(250.0, 3), CAM)
    cold = fast_search(bp, metric="wtn")
    result = fast_search(BackPropagator(qr_frame(250.0, 3), CAM), metric="wtn", hint_mm=245.0)
    assert result.strategy == "fast-hint"
    assert abs(result.distance_mm - 250.0) / 250.0 <= 0.03
    # W-T-N normalises its two curves over the planes evaluated, so a narrower window can
    # move its peak a little; the hint saves planes
    assert abs(result.distance_mm - cold.distance_mm) / cold.distance_mm <= 0.01
    assert result.planes_evaluated < cold.planes_evaluated


def test_a_hint_the_code_has_left_widens_to_the_whole_range():
    bp = BackPropagator(qr_frame(320.0, 3), CAM)
    result = fast_search(bp, metric="wtn", hint_mm=200.0)
    assert result.strategy != "fast-hint"
    assert abs(result.distance_mm - 320.0) / 320.0 <= 0.03


def test_unknown_strategy_and_bad_range():
    bp = BackPropagator(np.zeros((8, 8)), CAM)
    with pytest.raises(ValueError, match="strategy"):
        autofocus(bp, strategy="guess")
    with pytest.raises(ValueError, match="range"):
        sweep(bp, metric="wtn", z_range_mm=(300.0, 200.0))
