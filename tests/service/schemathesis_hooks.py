"""Schemathesis hooks for the API contract test (``SCHEMATHESIS_HOOKS``): what ``POST /scan``'s
binary bodies are.

The OpenAPI document can say that a body of ``image/png`` is bytes, not that the bytes are a
PNG of a greyscale frame; these strategies give the tester real frames of each upload type
(small, so every scan is quick), so a schema-valid upload is one the server accepts. Frames of
every size from one pixel, 8- and 16-bit, random or constant pixels.
"""

from __future__ import annotations

import io

import cv2
import numpy as np
import schemathesis
import tifffile
from hypothesis import strategies as st

MAX_SIDE = 48  # pixels: far below the service's max_upload_pixels


@st.composite
def _pixels(draw: st.DrawFn) -> np.ndarray:
    rows = draw(st.integers(1, MAX_SIDE))
    cols = draw(st.integers(1, MAX_SIDE))
    dtype = draw(st.sampled_from([np.uint8, np.uint16]))
    top = int(np.iinfo(dtype).max)
    if draw(st.booleans()):
        return np.full((rows, cols), draw(st.integers(0, top)), dtype=dtype)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return rng.integers(0, top, size=(rows, cols), dtype=dtype, endpoint=True)


def png(pixels: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", pixels)
    assert ok
    return bytes(data.tobytes())


def tiff(pixels: np.ndarray) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, pixels)
    return buf.getvalue()


def npy(pixels: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, pixels, allow_pickle=False)
    return buf.getvalue()


ENCODERS = {"image/png": png, "image/tiff": tiff, "application/x-npy": npy}

for _media_type, _encode in ENCODERS.items():
    schemathesis.openapi.media_type(_media_type, _pixels().map(_encode))
# sniffed by its magic bytes: any of the three
schemathesis.openapi.media_type(
    "application/octet-stream",
    st.tuples(_pixels(), st.sampled_from(list(ENCODERS.values()))).map(lambda p: p[1](p[0])),
)
