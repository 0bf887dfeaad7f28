"""Every pixel conversion against bytes worked out by hand."""

import numpy as np
import pytest

from fzascan.drivers.formats import (
    PixelFormatError,
    bits_per_pixel,
    low_nibble_histogram,
    subtract_black,
    unpack,
)


def test_mono8_with_row_padding():
    buf = bytes([1, 2, 3, 99, 4, 5, 6, 99])  # 3 pixels + 1 padding byte per row
    np.testing.assert_array_equal(
        unpack(buf, width=3, height=2, pixel_format="Mono8", stride_bytes=4), [[1, 2, 3], [4, 5, 6]]
    )


def test_mono16_lsb_and_mono12_range():
    buf = bytes([0x34, 0x12, 0xFF, 0x0F])  # little-endian 0x1234, 0x0FFF
    np.testing.assert_array_equal(unpack(buf, width=2, height=1, pixel_format="Mono16"), [[0x1234, 0x0FFF]])
    np.testing.assert_array_equal(
        unpack(bytes([0xFF, 0x0F, 0x01, 0x00]), width=2, height=1, pixel_format="Mono12"), [[4095, 1]]
    )
    with pytest.raises(PixelFormatError, match="MSB-aligned"):
        unpack(buf, width=2, height=1, pixel_format="Mono12")


def test_mono12_msb_aligned_in_16_bits():
    # 12-bit 0xABC sent as 0xABC0, 0x001 as 0x0010
    buf = bytes([0xC0, 0xAB, 0x10, 0x00])
    np.testing.assert_array_equal(unpack(buf, width=2, height=1, pixel_format="Mono12Msb"), [[0xABC, 0x001]])


def test_mono12_packed_gige_order():
    # p0 = 0xABC, p1 = 0x123: b0 = p0[11:4] = 0xAB, b1 = p1[3:0]<<4 | p0[3:0] = 0x3C, b2 = p1[11:4] = 0x12
    np.testing.assert_array_equal(
        unpack(bytes([0xAB, 0x3C, 0x12]), width=2, height=1, pixel_format="Mono12Packed"), [[0xABC, 0x123]]
    )


def test_mono12p_pfnc_order():
    # p0 = 0xABC, p1 = 0x123: b0 = p0[7:0] = 0xBC, b1 = p1[3:0]<<4 | p0[11:8] = 0x3A, b2 = p1[11:4] = 0x12
    np.testing.assert_array_equal(
        unpack(bytes([0xBC, 0x3A, 0x12]), width=2, height=1, pixel_format="Mono12p"), [[0xABC, 0x123]]
    )


def test_packed_odd_width_and_padding():
    # 3 pixels take 5 bytes (the last half-triple is padded), rows padded to 6 bytes
    row = bytes([0xAB, 0x3C, 0x12, 0xFF, 0x0E])
    buf = row + b"\x00" + row + b"\x00"
    out = unpack(buf, width=3, height=2, pixel_format="Mono12Packed", stride_bytes=6)
    np.testing.assert_array_equal(out, [[0xABC, 0x123, 0xFFE], [0xABC, 0x123, 0xFFE]])


@pytest.mark.parametrize("fmt", ["BayerRG8", "BayerGB8"])
def test_bayer8_reduces_to_a_2x2_sum(fmt):
    mosaic = np.array([[1, 2, 3, 4], [5, 6, 7, 8]], dtype=np.uint8)
    out = unpack(mosaic.tobytes(), width=4, height=2, pixel_format=fmt)
    np.testing.assert_array_equal(out, [[1 + 2 + 5 + 6, 3 + 4 + 7 + 8]])
    assert bits_per_pixel(fmt) == 10
    full = unpack(np.full(16, 255, np.uint8).tobytes(), width=4, height=4, pixel_format=fmt)
    assert full.dtype == np.uint16 and int(full.max()) == 4 * 255  # no wrap-around in 16 bits


def test_bayer16_sums_in_a_wide_type():
    mosaic = np.full((2, 2), 65535, dtype="<u2")
    out = unpack(mosaic.tobytes(), width=2, height=2, pixel_format="BayerRG16")
    assert out.dtype == np.uint32 and out[0, 0] == 4 * 65535


def test_short_buffers_and_bad_formats():
    with pytest.raises(PixelFormatError, match="short"):
        unpack(b"\x00" * 5, width=3, height=2, pixel_format="Mono8")
    with pytest.raises(PixelFormatError, match="unsupported pixel format"):
        unpack(b"\x00" * 6, width=3, height=2, pixel_format="RGB8")
    with pytest.raises(PixelFormatError, match="stride"):
        unpack(b"\x00" * 6, width=3, height=2, pixel_format="Mono8", stride_bytes=2)
    with pytest.raises(PixelFormatError, match="positive"):
        unpack(b"", width=0, height=2, pixel_format="Mono8")


def test_black_level_in_a_wide_type():
    px = np.array([[0, 10, 65535]], dtype=np.uint16)
    out = subtract_black(px, 64)
    assert out.dtype == np.int32
    np.testing.assert_array_equal(out, [[0, 0, 65471]])
    assert subtract_black(px, 0) is px
    with pytest.raises(ValueError):
        subtract_black(px, -1)


def test_low_nibble_histogram_tells_msb_alignment():
    msb = np.arange(0, 4096, dtype=np.uint16) << 4
    assert low_nibble_histogram(msb)[1:].sum() == 0
    assert low_nibble_histogram(np.arange(4096, dtype=np.uint16))[1:].sum() > 0


def _pack12(pixels: np.ndarray, pfnc: bool, stride: int) -> bytes:
    """Pack 12-bit rows by the formats' definitions (per pixel pair, in Python)."""
    out = bytearray()
    for row in pixels.tolist():
        if len(row) % 2:
            row = [*row, 0]
        line = bytearray()
        for p0, p1 in zip(row[0::2], row[1::2], strict=True):
            if pfnc:
                line += bytes([p0 & 0xFF, (p0 >> 8) | ((p1 & 0xF) << 4), p1 >> 4])
            else:
                line += bytes([p0 >> 4, ((p1 & 0xF) << 4) | (p0 & 0xF), p1 >> 4])
        out += line + bytes(stride - len(line))
    return bytes(out)


@pytest.mark.parametrize("fmt", ["Mono12p", "Mono12Packed"])
@pytest.mark.parametrize("width", [2, 7, 64])
def test_12_bit_packings_round_trip_random_frames(fmt, width):
    rng = np.random.default_rng(width)
    pixels = rng.integers(0, 4096, size=(5, width), dtype=np.uint16)
    stride = (width * 3 + 1) // 2 + 3  # padded rows
    buf = _pack12(pixels, fmt == "Mono12p", stride)
    # the last row's padding may be missing from a buffer
    out = unpack(buf[: len(buf) - 3], width=width, height=5, pixel_format=fmt, stride_bytes=stride)
    np.testing.assert_array_equal(out, pixels)
    assert out.dtype == np.uint16 and out.flags.c_contiguous


@pytest.mark.parametrize("fmt", ["Mono8", "Mono12Msb", "Mono16", "Mono12p", "BayerRG16"])
def test_unpacked_frames_own_their_memory(fmt):
    """The camera's buffer is recycled at once: nothing delivered may alias it."""
    buf = np.zeros(4 * 12 * 4, dtype=np.uint8)
    out = unpack(buf, width=12, height=4, pixel_format=fmt)
    assert not np.shares_memory(out, buf)
    buf[:] = 0xFF
    assert int(np.asarray(out).max()) == 0


def test_sixteen_bit_rows_at_odd_strides():
    # 2 pixels of 16 bits + 1 padding byte: the second row starts on an odd address
    buf = bytes([0x34, 0x12, 0x02, 0x00, 0xEE, 0x78, 0x56, 0x04, 0x00, 0xEE])
    np.testing.assert_array_equal(
        unpack(buf, width=2, height=2, pixel_format="Mono16", stride_bytes=5), [[0x1234, 2], [0x5678, 4]]
    )
    np.testing.assert_array_equal(
        unpack(
            bytes([0x40, 0x00, 0x80, 0x00, 0xEE, 0xF0, 0xFF, 0x10, 0x00, 0xEE]),
            width=2,
            height=2,
            pixel_format="Mono12Msb",
            stride_bytes=5,
        ),
        [[4, 8], [0xFFF, 1]],
    )
