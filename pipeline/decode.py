"""QR decoding of reconstructions through the established decoders.

Decoders, by name: ``zbar`` (pyzbar), ``wechat`` (OpenCV contrib's ``wechat_qrcode``
detector, without its CNN model files: traditional detection and the ZXing-derived decoder),
``opencv`` (``cv2.QRCodeDetector``, several codes per image) and ``zxing`` (zxing-cpp, the
maintained successor of the ZXing decoder the paper used; optional extra ``fzascan[zxing]``).
They are tried in the configured order; by default decoding stops at the first decoder that
finds a code, and codes are deduplicated by their text.

Each :class:`Code` carries its text, the decoder that read it and its corner points in the
image's pixel coordinates (x, y). Payloads are sensitive: nothing here logs them.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from .record import Code as CodeRecord
from .record import CodeDistanceSource, CodeFocus, DistanceRefinement, dump

FloatArray = npt.NDArray[np.floating[Any]]
GrayImage = npt.NDArray[np.uint8]


@dataclasses.dataclass(frozen=True)
class Code:
    """A decoded symbol; ``confirmed_by`` names the other decoders that read the same text
    (see :func:`confirm`): independent agreement is the decode's confidence."""

    text: str
    decoder: str
    corners: tuple[tuple[float, float], ...] = ()
    confirmed_by: tuple[str, ...] = ()
    #: the symbol's QR version, where the decoder reports it (zxing-cpp does); not published
    version: int | None = dataclasses.field(default=None, compare=False)

    def record(
        self,
        *,
        distance_mm: float | None = None,
        distance_source: CodeDistanceSource | None = None,
        focus: CodeFocus | None = None,
        distance_refinement: DistanceRefinement | None = None,
    ) -> CodeRecord:
        """The code's entry in a scan's record (pipeline.record.Code): with its own distance
        where the frame was measured per code (pipeline.multicode.CodeDepth.record), else
        those fields null (the code is at the frame's distance)."""
        return CodeRecord(
            text=self.text,
            decoder=self.decoder,
            corners=list(self.corners),
            confirmed_by=list(self.confirmed_by),
            distance_mm=distance_mm,
            distance_source=distance_source,
            focus=focus,
            distance_refinement=distance_refinement,
        )

    def to_dict(self) -> dict[str, Any]:
        """What the decoder read (the record's code without its own-distance fields)."""
        return dump(
            CodeRecord(
                text=self.text,
                decoder=self.decoder,
                corners=list(self.corners),
                confirmed_by=list(self.confirmed_by),
            )
        )


#: Below this many values :func:`tail_percentiles` is numpy's percentile itself.
_TAIL_MIN_VALUES = 1 << 14


def tail_percentiles(
    values: npt.NDArray[np.floating[Any]], low_pct: float, high_pct: float
) -> tuple[float, float]:
    """``np.percentile(values, [low_pct, high_pct])`` (linear method) of finite values, bit for
    bit, for percentiles in the tails: the order statistics are selected among the values
    beyond thresholds read off a strided sample, not by partitioning every value (which, with
    numpy's extra pass for NaNs, costs several milliseconds on a 512 x 512 image, for every
    decode). Where a threshold does not bracket its statistic, the whole array is partitioned:
    exact either way. The values are numpy float64 scalars, as numpy's are (arithmetic with
    them promotes a float32 image to float64, where a Python float would not)."""
    flat = np.ravel(values)
    n = flat.size
    if n < _TAIL_MIN_VALUES or not (0.0 <= low_pct <= high_pct <= 100.0):
        lo, hi = np.percentile(flat, [low_pct, high_pct])
        return np.float64(lo), np.float64(hi)
    # numpy's linear method: virtual index (n - 1) q, its neighbours, gamma between them
    q = np.true_divide(np.asarray([low_pct, high_pct], dtype=np.float64), 100)
    virtual = (n - 1) * q
    prev = np.floor(virtual)
    nxt = prev + 1
    top = virtual >= n - 1
    prev[top] = n - 1
    nxt[top] = n - 1
    nxt = np.minimum(nxt, n - 1)
    gamma = virtual - np.where(top, -1.0, prev)  # as numpy: its index there is -1 (the max)
    prev_i, next_i = prev.astype(np.intp), nxt.astype(np.intp)
    stride = max(1, n // 4096)
    sample = np.sort(flat[::stride])
    m = sample.size
    # sample thresholds with a margin of twice the expected count, plus a few samples
    k_lo = min(m - 1, int(2 * (next_i[0] + 1) / n * m) + 4)
    k_hi = max(0, m - 1 - int(2 * (n - prev_i[1]) / n * m) - 4)
    t_lo, t_hi = sample[k_lo], sample[k_hi]
    below = flat[flat <= t_lo]
    above = flat[flat >= t_hi]
    stats = np.empty(4, dtype=flat.dtype)  # prev_lo, next_lo, prev_hi, next_hi
    start = n - above.size  # the index of above's smallest value in the sorted whole
    if next_i[0] < below.size and prev_i[1] >= start:
        below.partition([prev_i[0], next_i[0]])
        above.partition([prev_i[1] - start, next_i[1] - start])
        stats[:] = (below[prev_i[0]], below[next_i[0]], above[prev_i[1] - start], above[next_i[1] - start])
    else:  # a threshold that does not bracket: the whole array
        part = np.partition(flat, np.unique(np.concatenate([prev_i, next_i])))
        stats[:] = (part[prev_i[0]], part[next_i[0]], part[prev_i[1]], part[next_i[1]])
    # numpy's interpolation, in the array's dtype for the difference, as np.percentile does it
    a, b = stats[[0, 2]], stats[[1, 3]]
    diff = b - a
    out = np.add(a, diff * gamma)
    np.subtract(b, diff * (1 - gamma), out=out, where=gamma >= 0.5, casting="unsafe")
    return out[0], out[1]


def to_gray8(image: npt.ArrayLike, low_pct: float = 0.5, high_pct: float = 99.5) -> GrayImage:
    """Stretch a real image to 8 bits between two percentiles; non-finite values and a flat
    image give mid-grey rather than an error."""
    img = np.asarray(image, dtype=np.float32)
    finite = np.isfinite(img)
    if not finite.all():
        img = np.where(finite, img, np.float32(np.median(img[finite])) if finite.any() else 0.0)
    if img.size == 0:
        return np.zeros(img.shape, dtype=np.uint8)
    lo, hi = tail_percentiles(img, low_pct, high_pct)
    if not hi > lo:
        return np.full(img.shape, 128, dtype=np.uint8)
    out = (img - lo) * np.float32(255.0 / (hi - lo))
    return np.clip(out, 0, 255).astype(np.uint8)


def _text(data: bytes) -> str:
    return data.decode("utf-8", errors="replace")


def decode_zbar(gray: GrayImage) -> list[Code]:
    from pyzbar import pyzbar

    out = []
    for sym in pyzbar.decode(gray, symbols=[pyzbar.ZBarSymbol.QRCODE]):
        corners = tuple((float(p.x), float(p.y)) for p in sym.polygon)
        out.append(Code(_text(sym.data), "zbar", corners))
    return out


#: OpenCV's detector objects keep state between calls and are not safe to share between
#: threads: each thread that decodes builds its own, once.
_thread_decoders = threading.local()


def _thread_detector(name: str, make: Callable[[], Any]) -> Any:
    """This thread's OpenCV detector ``name``, built by ``make`` on first use."""
    detector = getattr(_thread_decoders, name, None)
    if detector is None:
        detector = make()
        setattr(_thread_decoders, name, detector)
    return detector


def _opencv_codes(texts: Sequence[str], points: Any, decoder: str) -> list[Code]:
    """The codes an OpenCV detector read: its texts (empty where it found a symbol but could
    not read it) with their corner points."""
    out = []
    for text, pts in zip(texts, points, strict=False):
        if text:
            corners = tuple((float(x), float(y)) for x, y in np.asarray(pts).reshape(-1, 2))
            out.append(Code(text, decoder, corners))
    return out


def decode_wechat(gray: GrayImage) -> list[Code]:
    texts, points = _thread_detector("wechat", cv2.wechat_qrcode.WeChatQRCode).detectAndDecode(gray)
    return _opencv_codes(texts, points, "wechat")


def decode_opencv(gray: GrayImage) -> list[Code]:
    ok, texts, points, _ = _thread_detector("opencv", cv2.QRCodeDetector).detectAndDecodeMulti(gray)
    if not ok or points is None:
        return []
    return _opencv_codes(texts, points, "opencv")


def decode_zxing(gray: GrayImage) -> list[Code]:
    import zxingcpp

    out = []
    for res in zxingcpp.read_barcodes(gray, formats=zxingcpp.BarcodeFormat.QRCode):  # type: ignore[arg-type]
        if not res.valid:
            continue
        pos = res.position
        corners = tuple(
            (float(p.x), float(p.y)) for p in (pos.top_left, pos.top_right, pos.bottom_right, pos.bottom_left)
        )
        version = str(getattr(res, "extra", {}).get("Version", ""))
        out.append(Code(res.text, "zxing", corners, version=int(version) if version.isdigit() else None))
    return out


def zxing_available() -> bool:
    try:
        import zxingcpp  # noqa: F401
    except ImportError:
        return False
    return True


DECODERS: dict[str, Callable[[GrayImage], list[Code]]] = {
    "zbar": decode_zbar,
    "wechat": decode_wechat,
    "opencv": decode_opencv,
    "zxing": decode_zxing,
}

DEFAULT_ORDER: tuple[str, ...] = ("zbar", "wechat", "opencv")


def check_decoders(names: Sequence[str]) -> tuple[str, ...]:
    """Validate a decoder order; ``zxing`` needs the optional zxing-cpp package."""
    names = tuple(names)
    if not names:
        raise ValueError("at least one decoder must be configured")
    for name in names:
        if name not in DECODERS:
            raise ValueError(f"unknown decoder {name!r}; known: {', '.join(DECODERS)}")
        if name == "zxing" and not zxing_available():
            raise ValueError("decoder 'zxing' needs the zxing-cpp package (pip install 'fzascan[zxing]')")
    return names


#: Variants of the image tried, in order, when the image itself gives no code: a code shown
#: in negative (light modules on dark), and a mirrored one (seen through glass from behind,
#: or a sensor read out flipped). Corner points are mapped back to the original image.
FALLBACKS: tuple[str, ...] = ("invert", "mirror")

#: The variants a decoder is not shown, because it reads them by itself on the image as it is
#: and the view has never added a read of its own: WeChat reads a mirrored symbol (ISO 18004
#: lets a reader accept one), zxing-cpp a negative. Every other view stays, although the
#: decoder may read the variant too: on a marginal image (a glare spot, a back propagation)
#: the view is another binarisation, and it reads a code the image as it is does not. On an
#: image without a code WeChat's detector costs 30-50 times its time on a code, so its views
#: are what a frame that reads nothing pays most for.
READS_ITSELF: dict[str, frozenset[str]] = {
    "wechat": frozenset({"mirror"}),
    "zxing": frozenset({"invert"}),
}


def _variant(gray: GrayImage, name: str) -> GrayImage:
    if name == "invert":
        return np.ascontiguousarray(255 - gray)
    if name == "mirror":
        return np.ascontiguousarray(gray[:, ::-1])
    raise ValueError(f"unknown decode fallback {name!r}; known: {', '.join(FALLBACKS)}")


def _unmirror(code: Code, width: int) -> Code:
    corners = tuple((width - 1 - x, y) for x, y in code.corners)
    return dataclasses.replace(code, corners=corners)


def decode(
    image: FloatArray | GrayImage,
    decoders: Sequence[str] = DEFAULT_ORDER,
    *,
    stop_at_first: bool = True,
    fallbacks: Sequence[str] = FALLBACKS,
) -> list[Code]:
    """Decode every QR code a real image (any range) or an 8-bit image shows.

    Decoders run in order (all of them with ``stop_at_first=False``); only when none finds
    a code are the ``fallbacks`` variants of the image tried, each by the decoders that do
    not read it by themselves (:data:`READS_ITSELF`).
    """
    arr = np.asarray(image)
    gray: GrayImage = np.ascontiguousarray(arr if arr.dtype == np.uint8 else to_gray8(arr))
    if gray.ndim != 2 or min(gray.shape) < 21:  # a version 1 symbol has 21 modules
        return []
    for variant in ("", *fallbacks):
        names = [n for n in decoders if variant not in READS_ITSELF.get(n, frozenset())]
        if not names:
            continue
        img = gray if not variant else _variant(gray, variant)
        found: dict[str, Code] = {}
        for name in names:
            for code in DECODERS[name](img):
                if variant == "mirror":
                    code = _unmirror(code, gray.shape[1])
                found.setdefault(code.text, code)
            if found and stop_at_first:
                break
        if found:
            return list(found.values())
    return []


def confirm(image: FloatArray | GrayImage, codes: Sequence[Code], decoders: Sequence[str]) -> list[Code]:
    """Run the configured decoders that did not read ``codes`` on the same image and record
    which of them read the same texts. Costs decodes only when something was decoded."""
    if not codes:
        return []
    arr = np.asarray(image)
    gray: GrayImage = np.ascontiguousarray(arr if arr.dtype == np.uint8 else to_gray8(arr))
    readers: dict[str, set[str]] = {c.text: {c.decoder} for c in codes}
    for name in decoders:
        if all(name in r for r in readers.values()):
            continue
        for found in DECODERS[name](gray):
            if found.text in readers:
                readers[found.text].add(name)
    return [dataclasses.replace(c, confirmed_by=tuple(sorted(readers[c.text] - {c.decoder}))) for c in codes]
