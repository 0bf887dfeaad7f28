"""QR symbols as module matrices, and their exact area-sampled image on a pixel grid."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import segno

QUIET_ZONE_MODULES = 4
ECC_LEVELS = ("L", "M", "Q", "H")


def qr_modules(payload: str, version: int | None = None, ecc: str = "M") -> npt.NDArray[np.uint8]:
    """Module matrix (1 = dark) of a full QR symbol, quiet zone of 4 modules included.

    ``version`` fixes the symbol version (1..40); the ECC level is kept as given (no boost).
    Never a Micro QR symbol.
    """
    ecc = ecc.upper()
    if ecc not in ECC_LEVELS:
        raise ValueError(f"QR ecc must be one of {', '.join(ECC_LEVELS)}, got {ecc!r}")
    if version is not None and not (1 <= int(version) <= 40):
        raise ValueError(f"QR version must be in 1..40, got {version!r}")
    try:
        symbol = segno.make_qr(payload, version=version, error=ecc, boost_error=False)
    except segno.DataOverflowError as exc:
        raise ValueError(f"payload does not fit a version {version}-{ecc} QR symbol: {exc}") from None
    core = np.array(symbol.matrix, dtype=np.uint8)
    return np.pad(core, QUIET_ZONE_MODULES)


def overlap_matrix(
    pixel_edges: npt.NDArray[np.floating[Any]], cell_edges: npt.NDArray[np.floating[Any]]
) -> npt.NDArray[np.floating[Any]]:
    """``W[i, j]`` = fraction of pixel ``i`` covered by cell ``j`` (1-D, edges ascending)."""
    lo = np.maximum(pixel_edges[:-1, None], cell_edges[None, :-1])
    hi = np.minimum(pixel_edges[1:, None], cell_edges[None, 1:])
    width = np.diff(pixel_edges)[:, None]
    return np.clip(hi - lo, 0.0, None) / width


def overlap_matrix_intervals(
    pixel_edges: npt.NDArray[np.floating[Any]],
    lo: npt.NDArray[np.floating[Any]],
    hi: npt.NDArray[np.floating[Any]],
) -> npt.NDArray[np.floating[Any]]:
    """``W[i, j]`` = fraction of pixel ``i`` covered by the interval ``[lo[j], hi[j]]``."""
    a = np.maximum(pixel_edges[:-1, None], lo[None, :])
    b = np.minimum(pixel_edges[1:, None], hi[None, :])
    return np.clip(b - a, 0.0, None) / np.diff(pixel_edges)[:, None]


def rasterize_cells(
    cells: npt.NDArray[Any],
    *,
    cell_mm: float,
    center_mm: tuple[float, float],
    pixel_edges_y: npt.NDArray[np.floating[Any]],
    pixel_edges_x: npt.NDArray[np.floating[Any]],
) -> npt.NDArray[np.floating[Any]]:
    """Area-average a grid of square cells (values per cell) centred at ``center_mm`` onto
    pixels with the given edges: exact box integration, no supersampling."""
    rows, cols = cells.shape
    ey = center_mm[0] + (np.arange(rows + 1) - rows / 2) * cell_mm
    ex = center_mm[1] + (np.arange(cols + 1) - cols / 2) * cell_mm
    wy = overlap_matrix(pixel_edges_y, ey)
    wx = overlap_matrix(pixel_edges_x, ex)
    return wy @ np.asarray(cells, dtype=np.float64) @ wx.T
