"""Pixel unpacking: camera buffers (bytes) to 2-D integer arrays.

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
                          by 2 x 2 binning (sum of the four sites of each cell): the FZA
                          reconstruction wants intensity, and the cell is the Bayer sensor's
                          natural mono pixel

Rows may be padded (``stride_bytes``). :func:`subtract_black` removes the black level in a
wide integer type, clipping at zero. Every conversion is tested with known bytes.
"""

from __future__ import annotations

from typing import Any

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
    buffer: bytes | memoryview | npt.NDArray[Any], height: int, row_bytes: int, stride: int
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


def unpack(
    buffer: bytes | memoryview | npt.NDArray[Any],
    width: int,
    height: int,
    pixel_format: str,
    stride_bytes: int | None = None,
) -> IntArray:
    """Decode a buffer into a ``(height, width)`` array (``(height//2, width//2)`` for Bayer)."""
    if width < 1 or height < 1:
        raise PixelFormatError(f"image size must be positive, got {width} x {height}")
    name = canonical(pixel_format)
    row_bytes = packed_row_bytes(name, width)
    rows = _rows(buffer, height, row_bytes, stride_bytes or row_bytes)
    if name == "Mono8":
        return rows.copy()
    if name in ("Mono10", "Mono12", "Mono16", "Mono12Msb"):
        words = np.ascontiguousarray(rows).view("<u2").astype(np.uint16)
        if name == "Mono12Msb":
            return words >> 4
        top = (1 << BITS[name]) - 1
        if name != "Mono16" and words.max(initial=0) > top:
            raise PixelFormatError(f"{name} data has values above {top}: MSB-aligned? try Mono12Msb")
        return words
    if name in ("Mono12Packed", "Mono12p"):
        pad = (-rows.shape[1]) % 3
        triples = np.pad(rows, ((0, 0), (0, pad))).reshape(height, -1, 3).astype(np.uint16)
        b0, b1, b2 = triples[..., 0], triples[..., 1], triples[..., 2]
        if name == "Mono12Packed":
            p0 = (b0 << 4) | (b1 & 0x0F)
            p1 = (b2 << 4) | (b1 >> 4)
        else:
            p0 = b0 | ((b1 & 0x0F) << 8)
            p1 = (b1 >> 4) | (b2 << 4)
        out = np.empty((height, 2 * p0.shape[1]), dtype=np.uint16)
        out[:, 0::2], out[:, 1::2] = p0, p1
        return out[:, :width]
    # Bayer: 2 x 2 sum of the mosaic in a wide type
    mosaic = rows.copy() if BAYER[name] == 8 else np.ascontiguousarray(rows).view("<u2")
    h2, w2 = height // 2, width // 2
    if h2 == 0 or w2 == 0:
        raise PixelFormatError(f"a Bayer image needs at least 2 x 2 pixels, got {width} x {height}")
    cells = mosaic[: 2 * h2, : 2 * w2].astype(np.uint32).reshape(h2, 2, w2, 2)
    return cells.sum(axis=(1, 3), dtype=np.uint32)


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
