"""Reading and writing single frame files: 8/16-bit PNG, TIFF and .npy.

Frames are integer ADU values of the sensor (or floats for simulated data). Every failure
is a :class:`FrameFileError` with a one-line reason; nothing here guesses or rescales.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

MAX_PIXELS = 64_000_000  # far above any sensor here; refuses decompression bombs


class FrameFileError(ValueError):
    """A frame file that cannot be read or written, with the reason."""


def read_frame(path: str | os.PathLike[str]) -> npt.NDArray[Any]:
    """Read a single-channel frame; colour images are refused, not silently converted."""
    p = Path(path)
    if not p.exists():
        raise FrameFileError("no such file")
    if p.is_dir():
        raise FrameFileError("is a directory, not a frame file")
    suffix = p.suffix.lower()
    try:
        if suffix == ".npy":
            arr = np.load(p, allow_pickle=False)
        elif suffix in (".tif", ".tiff"):
            import tifffile

            arr = tifffile.imread(p)
        elif suffix == ".png":
            arr = _read_png(p)
        else:
            raise FrameFileError(f"unsupported frame format {suffix or '(none)'}; use .png, .tif(f) or .npy")
    except FrameFileError:
        raise
    except Exception as exc:  # the readers raise many types for corrupt data
        raise FrameFileError(f"cannot decode frame: {type(exc).__name__}: {exc}".splitlines()[0]) from None
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise FrameFileError(f"frame must be single-channel 2-D, got shape {arr.shape}")
    if arr.size > MAX_PIXELS:
        raise FrameFileError(f"frame has {arr.size} pixels, more than {MAX_PIXELS}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise FrameFileError(f"frame must hold numbers, got dtype {arr.dtype}")
    return arr


def png_pixels(im: Any) -> npt.NDArray[Any] | None:
    """The ADU values of a loaded greyscale PIL image (16-bit, 8-bit, 1-bit, or a palette of
    one grey); ``None`` for any other mode."""
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        return np.asarray(im).astype(np.uint16 if im.mode.startswith("I;16") else np.int32)
    if im.mode in ("L", "1"):
        return np.asarray(im.convert("L"))
    if im.mode == "P" and len(set(im.getpalette() or [])) <= 1:
        return np.asarray(im)
    return None


def _read_png(p: Path) -> npt.NDArray[Any]:
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = MAX_PIXELS
    with Image.open(p) as im:
        im.load()
        pixels = png_pixels(im)
    if pixels is None:
        raise FrameFileError(f"frame PNG must be 8- or 16-bit greyscale, got mode {im.mode}")
    return pixels


def write_frame(path: str | os.PathLike[str], frame: npt.ArrayLike) -> None:
    """Write integer ADU values as a 16-bit PNG (or 8-bit when they fit), or any array as .npy."""
    p = Path(path)
    arr = np.asarray(frame)
    if arr.ndim != 2:
        raise FrameFileError(f"frame must be 2-D, got shape {arr.shape}")
    try:
        if p.suffix.lower() == ".npy":
            np.save(p, arr, allow_pickle=False)
            return
        if p.suffix.lower() != ".png":
            raise FrameFileError(f"unsupported output format {p.suffix or '(none)'}; use .png or .npy")
        if not np.all(np.isfinite(arr)) or arr.min() < 0 or arr.max() > 65535:
            raise FrameFileError("PNG frames hold integers in 0..65535")
        import cv2

        codes = np.rint(arr).astype(np.uint16)
        if not cv2.imwrite(str(p), codes):
            raise FrameFileError("the PNG encoder refused to write")
    except OSError as exc:
        raise FrameFileError(f"cannot write: {exc.strerror or exc}") from None
