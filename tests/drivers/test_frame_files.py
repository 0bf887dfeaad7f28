import numpy as np
import pytest
import tifffile
from PIL import Image

from fzascan.drivers.frame_files import FrameFileError, read_frame, write_frame


def test_png16_round_trip(tmp_path):
    frame = np.random.default_rng(0).integers(0, 4096, (30, 40)).astype(np.uint16)
    write_frame(tmp_path / "f.png", frame)
    got = read_frame(tmp_path / "f.png")
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, frame)


def test_png8_tiff_and_npy(tmp_path):
    frame8 = np.random.default_rng(1).integers(0, 256, (20, 10)).astype(np.uint8)
    Image.fromarray(frame8).save(tmp_path / "f8.png")
    np.testing.assert_array_equal(read_frame(tmp_path / "f8.png"), frame8)
    tifffile.imwrite(tmp_path / "f.tif", frame8.astype(np.uint16) * 16)
    np.testing.assert_array_equal(read_frame(tmp_path / "f.tif"), frame8.astype(np.uint16) * 16)
    np.save(tmp_path / "f.npy", frame8.astype(np.float32))
    assert read_frame(tmp_path / "f.npy").dtype == np.float32


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\nnot really"), "cannot decode"),
        (lambda p: Image.new("RGB", (4, 4)).save(p), "greyscale"),
        (lambda p: p.write_text("hello"), "cannot decode"),
    ],
)
def test_bad_png_files(tmp_path, make, message):
    path = tmp_path / "bad.png"
    make(path)
    with pytest.raises(FrameFileError, match=message):
        read_frame(path)


def test_other_failures(tmp_path):
    with pytest.raises(FrameFileError, match="no such file"):
        read_frame(tmp_path / "missing.png")
    with pytest.raises(FrameFileError, match="directory"):
        read_frame(tmp_path)
    (tmp_path / "f.jpg").write_bytes(b"x")
    with pytest.raises(FrameFileError, match="unsupported"):
        read_frame(tmp_path / "f.jpg")
    np.save(tmp_path / "cube.npy", np.zeros((2, 3, 4)))
    with pytest.raises(FrameFileError, match="single-channel"):
        read_frame(tmp_path / "cube.npy")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(FrameFileError, match="cannot decode"):
        read_frame(tmp_path / "obj.npy")
    with pytest.raises(FrameFileError, match="0..65535"):
        write_frame(tmp_path / "neg.png", -np.ones((3, 3)))
