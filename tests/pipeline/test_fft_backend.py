"""The FFT backend switch of pipeline.operators: MKL and pocketfft give the same transforms
and the same scan; an unknown backend is refused; per-thread worker counts stay per thread."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from fzascan.pipeline import operators
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from tests.conftest import qr_frame
from tests.skips import require

mkl = require("mkl_fft", reason="test dependency 'mkl_fft' is not installed (x86_64 only)")


@pytest.fixture
def restore_backend():
    before = operators.FFT_BACKEND
    yield
    operators.set_fft_backend(before)


def test_backends_agree_on_every_transform_the_pipeline_makes(restore_backend):
    rng = np.random.default_rng(5)
    x = rng.standard_normal((96, 130)).astype(np.float32)
    out = {}
    for name in ("pocketfft", "mkl"):
        assert operators.set_fft_backend(name) == name
        spec = operators.rfft2(x)
        full = operators.ifft(np.fft.fft2(x).astype(np.complex64), axis=0)
        out[name] = (spec, operators.irfft2(spec, x.shape), full, operators.irfft(spec, n=130, axis=1))
        assert spec.dtype == np.complex64 and out[name][1].dtype == np.float32
    for a, b in zip(out["pocketfft"], out["mkl"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4 * float(np.abs(a).max()))
    np.testing.assert_allclose(out["mkl"][1], x, atol=1e-5)


def test_unknown_backend_is_refused_and_auto_prefers_mkl(restore_backend):
    with pytest.raises(ValueError, match="unknown FFT backend"):
        operators.set_fft_backend("fftw")
    assert operators.set_fft_backend("auto") == "mkl"


def test_a_scan_reads_the_same_code_at_the_same_distance_with_either_backend(restore_backend):
    frame = qr_frame(230.0, 3, "M", "BACKEND", seed=21)
    results = {}
    for name in ("pocketfft", "mkl"):
        operators.set_fft_backend(name)
        results[name] = scan(frame, PRESETS["paper-sim"], ScanOptions(keep_images=False))
    a, b = results["pocketfft"], results["mkl"]
    assert [c.text for c in a.codes] == [c.text for c in b.codes] == ["BACKEND"]
    assert abs(a.distance_mm - b.distance_mm) / a.distance_mm < 1e-3


def test_worker_counts_are_per_thread():
    seen = {}

    def probe(n):
        operators.set_thread_fft_workers(n)
        seen[n] = operators.fft_workers()

    threads = [threading.Thread(target=probe, args=(n,)) for n in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen == {1: 1, 2: 2}
    assert operators.fft_workers() == operators.FFT_WORKERS  # this thread set none
