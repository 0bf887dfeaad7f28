"""Pixel unpacking: camera buffers (bytes) to 2-D integer arrays (compiled loops, cached on disk by
numba as :mod:`fzascan.pipeline.kernels` says).

Supported (GenICam PFNC names; aliases in :data:`ALIASES`):

``Mono8``                 one byte per pixel
``Mono10``/``Mono12``/``Mono16``  little-endian 16-bit words, value LSB-aligned
``Mono12Msb``             12-bit values MSB-aligned in 16-bit words (as The Imaging Source
                          cameras send them): shifted down by 4
``Mono12Packed``          GigE Vision packing, 2 pixels in 3 bytes: ``b0 = p0[11:4]``,
                          ``b1 = p1[3:0] << 4 | p0[3:0]``, ``b2 = p1[11:4]``
``Mono12p``               PFNC LSB-first packing: ``p0 = b0 | (b1 & 0xF) << 8``,
                          ``p1 = b1 >> 4 | b2 << 4``
``Bayer??8``/``Bayer??16`` a colour sensor's mosaic, reduced on purpose to one mono plane
                          by 2 x 2 binning (sum of the four sites of each cell, uint16
                          for 8-bit mosaics, uint32 for 16-bit ones): the FZA
                          reconstruction wants intensity, and the cell is the Bayer sensor's
                          natural mono pixel

Rows may be padded (``stride_bytes``). :func:`subtract_black` removes the black level in a
wide integer type, clipping at zero. Every conversion is tested with known bytes.

Copies: a camera buffer goes back to its stream as soon as it is unpacked, so each format
makes exactly one pass that writes the frame's own array, read straight from the buffer
through a strided view (no intermediate copy, no temporaries): the 12-bit packings by a
compiled loop (:func:`_unpack12`, numba, cached on disk like :mod:`pipeline.kernels`), the
16-bit formats by one ``astype``/shift. ``bench/capture.py`` measures it on full frames.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
import numpy.typing as npt

IntArray = npt.NDArray[np.integer[Any]]

BITS = {
    "Mono8": 8,
    "Mono10": 10,
    "Mono12": 12,
    "Mono16": 16,
    "Mono12Msb": 12,
    "Mono12Packed": 12,
    "Mono12p": 12,
}
BAYER = {f"Bayer{p}{b}": b for p in ("RG", "GR", "GB", "BG") for b in (8, 16)}
ALIASES = {"GREY": "Mono8", "Y16": "Mono16", "Y12": "Mono12"}


class PixelFormatError(ValueError):
    """A buffer that does not hold what its format and size say."""


def canonical(pixel_format: str) -> str:
    name = ALIASES.get(pixel_format, pixel_format)
    if name not in BITS and name not in BAYER:
        known = ", ".join([*BITS, *BAYER])
        raise PixelFormatError(f"unsupported pixel format {pixel_format!r}; known: {known}")
    return name


def bits_per_pixel(pixel_format: str) -> int:
    """Significant bits of the unpacked values (a Bayer plane's 2 x 2 sum has two more)."""
    name = canonical(pixel_format)
    return BITS[name] if name in BITS else BAYER[name] + 2


def packed_row_bytes(pixel_format: str, width: int) -> int:
    name = canonical(pixel_format)
    if name in ("Mono12Packed", "Mono12p"):
        return (width * 3 + 1) // 2
    if name == "Mono8" or (name in BAYER and BAYER[name] == 8):
        return width
    return 2 * width


def _rows(
    buffer: bytes | memoryview | npt.NDArray[Any], *, height: int, row_bytes: int, stride: int
) -> npt.NDArray[np.uint8]:
    data = np.frombuffer(buffer, dtype=np.uint8)
    if stride < row_bytes:
        raise PixelFormatError(f"stride {stride} is smaller than a row of {row_bytes} bytes")
    need = stride * (height - 1) + row_bytes if height > 0 else 0
    if data.size < need:
        raise PixelFormatError(f"buffer of {data.size} bytes is short of the {need} bytes the image needs")
    if data.size < stride * height:
        data = np.concatenate([data, np.zeros(stride * height - data.size, np.uint8)])
    return data[: stride * height].reshape(height, stride)[:, :row_bytes]


@numba.njit(cache=True, nogil=True)
def _unpack12(rows: Any, out: Any, pfnc: bool) -> None:  # pragma: no cover - compiled
    """Two 12-bit pixels from each 3 bytes of ``rows`` (uint8, ``(h, >= ceil(1.5 w))``, any
    strides) into ``out`` (uint16, ``(h, w)``): PFNC ``Mono12p`` when ``pfnc`` (LSB first),
    else GigE Vision ``Mono12Packed``; an odd width's last pixel uses the first 2 bytes of
    the last triple."""
    height, width = out.shape
    pairs = width // 2
    for y in range(height):
        r = rows[y]
        o = out[y]
        for i in range(pairs):
            b0 = np.uint16(r[3 * i])
            b1 = np.uint16(r[3 * i + 1])
            b2 = np.uint16(r[3 * i + 2])
            if pfnc:
                o[2 * i] = b0 | ((b1 & 0x0F) << 8)
                o[2 * i + 1] = (b1 >> 4) | (b2 << 4)
            else:
                o[2 * i] = (b0 << 4) | (b1 & 0x0F)
                o[2 * i + 1] = (b2 << 4) | (b1 >> 4)
        if width % 2:
            b0 = np.uint16(r[3 * pairs])
            b1 = np.uint16(r[3 * pairs + 1])
            o[width - 1] = (b0 | ((b1 & 0x0F) << 8)) if pfnc else ((b0 << 4) | (b1 & 0x0F))


@numba.njit(cache=True, nogil=True)
def _bayer_cells(mosaic: Any, out: Any) -> None:  # pragma: no cover - compiled
    """``out[i, j]`` = the sum of the mosaic's 2 x 2 cell ``(2i, 2j)``, in one pass over the
    mosaic with no temporary (numpy's ``reshape(...).sum(axis=(1, 3))`` widens and copies the
    whole frame first)."""
    h2, w2 = out.shape
    for i in range(h2):
        r0 = mosaic[2 * i]
        r1 = mosaic[2 * i + 1]
        for j in range(w2):
            out[i, j] = (
                np.uint32(r0[2 * j])
                + np.uint32(r0[2 * j + 1])
                + np.uint32(r1[2 * j])
                + np.uint32(r1[2 * j + 1])
            )


def unpack(
    buffer: bytes | memoryview | npt.NDArray[Any],
    *,
    width: int,
    height: int,
    pixel_format: str,
    stride_bytes: int | None = None,
) -> IntArray:
    """Decode a buffer into a new ``(height, width)`` array (``(height//2, width//2)`` for
    Bayer) that shares no memory with ``buffer``."""
    if width < 1 or height < 1:
        raise PixelFormatError(f"image size must be positive, got {width} x {height}")
    name = canonical(pixel_format)
    row_bytes = packed_row_bytes(name, width)
    rows = _rows(buffer, height=height, row_bytes=row_bytes, stride=stride_bytes or row_bytes)
    if name == "Mono8":
        return rows.copy()
    if name in ("Mono10", "Mono12", "Mono16", "Mono12Msb"):
        words = _words(rows, height, width)
        if name == "Mono12Msb":
            return words >> 4  # the one pass: shift into a new array
        out = words.astype(np.uint16, copy=True)
        top = (1 << BITS[name]) - 1
        if name != "Mono16" and out.max(initial=0) > top:
            raise PixelFormatError(f"{name} data has values above {top}: MSB-aligned? try Mono12Msb")
        return out
    if name in ("Mono12Packed", "Mono12p"):
        out12 = np.empty((height, width), dtype=np.uint16)
        _unpack12(rows, out12, name == "Mono12p")
        return out12
    # Bayer: 2 x 2 sum of the mosaic in a wide type
    mosaic = rows if BAYER[name] == 8 else _words(rows, height, width)
    h2, w2 = height // 2, width // 2
    if h2 == 0 or w2 == 0:
        raise PixelFormatError(f"a Bayer image needs at least 2 x 2 pixels, got {width} x {height}")
    # an 8-bit cell sums to at most 1020: uint16, which the scan bins without a float copy
    cells = np.empty((h2, w2), dtype=np.uint16 if BAYER[name] == 8 else np.uint32)
    _bayer_cells(mosaic, cells)
    return cells


def _words(rows: npt.NDArray[np.uint8], height: int, width: int) -> npt.NDArray[np.uint16]:
    """The rows as little-endian 16-bit words: a view of the buffer (each row is contiguous,
    so numpy reinterprets the last axis in place, padded rows included)."""
    return rows.view("<u2").reshape(height, width)


def subtract_black(pixels: IntArray, black_level: int) -> IntArray:
    """``max(pixels - black_level, 0)`` computed in int32, so nothing wraps around."""
    if black_level < 0:
        raise ValueError(f"black level must be >= 0, got {black_level}")
    if black_level == 0:
        return pixels
    out = pixels.astype(np.int32) - np.int32(black_level)
    np.maximum(out, 0, out=out)
    return out


def low_nibble_histogram(pixels: IntArray) -> npt.NDArray[np.int64]:
    """Counts of ``value & 0xF``: 12-bit data MSB-aligned in 16 bits has only 0 there
    (see deploy/README.md)."""
    return np.bincount((np.asarray(pixels).ravel() & 0xF).astype(np.int64), minlength=16)
