"""Warm-up: every scan thread scans a simulated frame before the driver starts.

Compiled kernels (numba's disk cache, loaded once per process), FFT plans, the transfer
function's caches and each thread's own decoder objects are made before the first real frame,
so ``/health`` says ``starting`` until then and no frame waits behind a cold cache. The frame
has one code, the size the scans see (the camera's frame binned as at take time) and is
rendered at the binned pitch directly: a full sensor frame would cost far more to simulate,
only to be binned. A failure here is logged and never stops the service: the first frames pay
for what was not warmed.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import NamedTuple

import numpy as np

from fzascan.pipeline import kernels
from fzascan.pipeline.live import LiveOptions, scan_live
from fzascan.pipeline.optics import CameraModel
from fzascan.pipeline.scan import ScanOptions

from .intake import binning_factor

log = logging.getLogger("fzascan.worker")


class WarmFrame(NamedTuple):
    """The warm-up frame's pixels and the camera at their (binned) pitch."""

    pixels: np.ndarray
    camera: CameraModel


def warm_up_kernels() -> None:
    """Load (or compile) the numba kernels once per process."""
    try:
        kernels.warm_up()
    except Exception:  # the first frames pay for it instead; capture must still start
        log.exception("kernel warm-up failed")


def warm_up_frame(camera: CameraModel, options: ScanOptions) -> WarmFrame | None:
    """A simulated frame with one code, at the size and pitch a frame of ``camera`` is scanned
    at under ``options``; ``None`` for a camera the simulator cannot model."""
    from fzascan.pipeline.sim import qr_scene, render

    try:
        binned = camera.binned(binning_factor(camera, camera.shape, options))
        z = float(np.sqrt(np.prod(options.z_range_mm)))
        effects = [{"name": "gaussian_noise", "snr_db": 25}]
        scene = qr_scene("FZASCAN WARM-UP", z, version=2, camera=binned, effects=effects, seed=1)
        return WarmFrame(np.asarray(render(scene)[0], dtype=np.float32), binned)
    except Exception:  # a camera the simulator cannot model: warm up on the first frames
        log.exception("no warm-up frame for camera %s", camera.name)
        return None


def warm_up_thread(frame: WarmFrame | None, options: ScanOptions, live: LiveOptions) -> None:
    """Scan ``frame`` in the calling thread through every live path: the full one (all
    decoders) and its refinement job, the tracked one, then the early or bp one."""
    if frame is None:
        return
    options = dataclasses.replace(options, binning=1)  # rendered at the binned pitch
    try:
        cold = dataclasses.replace(live, backprop_first=False, early_iterations=0)
        first = scan_live(frame.pixels, frame.camera, options, live=cold, track=None, moved=True)
        if first.refine is not None:
            first.refine()
        if first.track is not None:
            scan_live(frame.pixels, frame.camera, options, live=live, track=first.track, moved=False)
        scan_live(frame.pixels, frame.camera, options, live=live, track=None, moved=True)
    except Exception:
        log.exception("warm-up scan failed")
