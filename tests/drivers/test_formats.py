"""Every pixel conversion against bytes worked out by hand."""

import numpy as np
import pytest

from drivers.formats import PixelFormatError, bits_per_pixel, low_nibble_histogram, subtract_black, unpack


def test_mono8_with_row_padding():
    buf = bytes([1, 2, 3, 99, 4, 5, 6, 99])  # 3 pixels + 1 padding byte per row
    np.testing.assert_array_equal(unpack(buf, 3, 2, "Mono8", stride_bytes=4), [[1, 2, 3], [4, 5, 6]])


def test_mono16_lsb_and_mono12_range():
    buf = bytes([0x34, 0x12, 0xFF, 0x0F])  # little-endian 0x1234, 0x0FFF
    np.testing.assert_array_equal(unpack(buf, 2, 1, "Mono16"), [[0x1234, 0x0FFF]])
    np.testing.assert_array_equal(unpack(bytes([0xFF, 0x0F, 0x01, 0x00]), 2, 1, "Mono12"), [[4095, 1]])
    with pytest.raises(PixelFormatError, match="MSB-aligned"):
        unpack(buf, 2, 1, "Mono12")


def test_mono12_msb_aligned_in_16_bits():
    # 12-bit 0xABC sent as 0xABC0, 0x001 as 0x0010
    buf = bytes([0xC0, 0xAB, 0x10, 0x00])
    np.testing.assert_array_equal(unpack(buf, 2, 1, "Mono12Msb"), [[0xABC, 0x001]])


def test_mono12_packed_gige_order():
    # p0 = 0xABC, p1 = 0x123: b0 = p0[11:4] = 0xAB, b1 = p1[3:0]<<4 | p0[3:0] = 0x3C, b2 = p1[11:4] = 0x12
    np.testing.assert_array_equal(unpack(bytes([0xAB, 0x3C, 0x12]), 2, 1, "Mono12Packed"), [[0xABC, 0x123]])


def test_mono12p_pfnc_order():
    # p0 = 0xABC, p1 = 0x123: b0 = p0[7:0] = 0xBC, b1 = p1[3:0]<<4 | p0[11:8] = 0x3A, b2 = p1[11:4] = 0x12
    np.testing.assert_array_equal(unpack(bytes([0xBC, 0x3A, 0x12]), 2, 1, "Mono12p"), [[0xABC, 0x123]])


def test_packed_odd_width_and_padding():
    # 3 pixels take 5 bytes (the last half-triple is padded), rows padded to 6 bytes
    row = bytes([0xAB, 0x3C, 0x12, 0xFF, 0x0E])
    buf = row + b"\x00" + row + b"\x00"
    out = unpack(buf, 3, 2, "Mono12Packed", stride_bytes=6)
    np.testing.assert_array_equal(out, [[0xABC, 0x123, 0xFFE], [0xABC, 0x123, 0xFFE]])


@pytest.mark.parametrize("fmt", ["BayerRG8", "BayerGB8"])
def test_bayer8_reduces_to_a_2x2_sum(fmt):
    mosaic = np.array([[1, 2, 3, 4], [5, 6, 7, 8]], dtype=np.uint8)
    out = unpack(mosaic.tobytes(), 4, 2, fmt)
    np.testing.assert_array_equal(out, [[1 + 2 + 5 + 6, 3 + 4 + 7 + 8]])
    assert bits_per_pixel(fmt) == 10


def test_bayer16_sums_in_a_wide_type():
    mosaic = np.full((2, 2), 65535, dtype="<u2")
    out = unpack(mosaic.tobytes(), 2, 2, "BayerRG16")
    assert out.dtype == np.uint32 and out[0, 0] == 4 * 65535


def test_short_buffers_and_bad_formats():
    with pytest.raises(PixelFormatError, match="short"):
        unpack(b"\x00" * 5, 3, 2, "Mono8")
    with pytest.raises(PixelFormatError, match="unsupported pixel format"):
        unpack(b"\x00" * 6, 3, 2, "RGB8")
    with pytest.raises(PixelFormatError, match="stride"):
        unpack(b"\x00" * 6, 3, 2, "Mono8", stride_bytes=2)
    with pytest.raises(PixelFormatError, match="positive"):
        unpack(b"", 0, 2, "Mono8")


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
