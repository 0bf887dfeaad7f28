"""Back propagation (BP): refocus an FZA frame to any object distance.

The paper refocuses with ``H = i exp(-i pi r1'^2 rho^2)``. For a real frame and a radially
symmetric ``H``, the real part of the back propagation is the frame filtered by
``Re H = sin(pi r1'^2 rho^2)``, which is (up to the gain ``r1'^2 / 2`` and the DC term) the
FZA's own real transfer function: BP is the adjoint of the forward model. The in-focus image
is ``O/2`` plus the defocused twin image ``O * cos(2 pi r1'^2 rho^2)``, which ADMM later removes.

:class:`BackPropagator` takes the frame's half spectrum once; each distance then costs one
multiply and one inverse real FFT. The filter is normalised to unit peak gain so that
planes at different distances are comparable by any sharpness metric.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from . import kernels
from .operators import irfft2, rfft2
from .optics import CameraModel, fringe_gain, fringe_transfer_function, transfer_factors

FloatArray = npt.NDArray[np.floating[Any]]

_NO_CONTRAST = np.zeros((0, 0), dtype=np.float32)  # filtered_spectrum's "no band"


class BackPropagator:
    """Back propagation of one frame to many distances, reusing the frame's FFT.

    Parameters
    ----------
    frame: 2-D real array (any scale; the pedestal is irrelevant, the filter has no DC).
    camera: the camera model; its pitch is used, the frame's own shape is the grid.
    dtype: working precision (float32 is ample for refocusing).
    """

    def __init__(self, frame: FloatArray, camera: CameraModel, dtype: npt.DTypeLike = np.float32) -> None:
        frame = np.asarray(frame)
        if frame.ndim != 2:
            raise ValueError(f"frame must be 2-D, got shape {frame.shape}")
        self.camera = camera
        self.shape: tuple[int, int] = (int(frame.shape[0]), int(frame.shape[1]))
        self.dtype = np.dtype(dtype)
        # The pedestal is removed before the transform: the filter ignores it anyway, and a
        # float32 FFT of a large pedestal would leak its rounding error into every bin.
        work = frame.astype(self.dtype, copy=True)
        work -= work.mean(dtype=np.float64)
        self.spectrum = rfft2(work)
        self.spectrum[0, 0] = 0.0

    def filter(self, distance_mm: float) -> FloatArray:
        """The BP filter at ``distance_mm``: :func:`pipeline.optics.fringe_transfer_function`.

        For a camera with an illumination band it is the diffraction-aware transfer
        function: BP is then the matched filter of the true shadow, and the band's low-pass,
        applied a second time, keeps out the noise at frequencies the diffracted fringes no
        longer carry (which misfocuses the geometric filter at low light; bench.realistic
        compares the two)."""
        return fringe_transfer_function(self.camera, distance_mm, shape=self.shape, dtype=self.dtype)

    def refocus(self, distance_mm: float) -> FloatArray:
        """The real BP image at ``distance_mm`` (same shape as the frame): the spectrum times
        :meth:`filter`, formed from the filter's 1-D factors in one compiled pass."""
        f = transfer_factors(self.camera, distance_mm, self.shape)
        scale = np.asarray(0.5 / fringe_gain(self.camera, distance_mm), dtype=self.dtype)[()]
        contrast = _NO_CONTRAST if f.contrast is None else f.contrast.astype(self.dtype, copy=False)
        product = np.empty_like(self.spectrum)
        kernels.filtered_spectrum(
            self.spectrum,
            f.cy.real.astype(self.dtype),
            f.cy.imag.astype(self.dtype),
            f.cx.real.astype(self.dtype),
            f.cx.imag.astype(self.dtype),
            contrast,
            scale,
            product,
        )
        return irfft2(product, self.shape, overwrite=True)
