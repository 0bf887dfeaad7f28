"""Scanning uploaded frames (``POST /scan``) with bounded work.

An upload is checked in three steps, each before anything larger than the body is allocated:

1. **Declared size.** The size every accepted format declares in its header is read and
   refused above the pixel cap: PNG from its IHDR chunk, which must be the first chunk (a
   chunk placed before it, or a second IHDR before the image data, would let the decoder see
   another size than the one checked); TIFF from every page's ImageWidth/ImageLength tags,
   walking the whole IFD chain (a frame is one page, so a second page is refused too);
   ``.npy`` from its header's shape and dtype. Decoding then happens in memory and the
   decoder's own header size must agree with the one checked.
2. **A bounded pool.** Scans run in their own worker processes (:class:`UploadPool`, pebble's
   process pool): at most ``workers`` at a time plus ``queue`` waiting; more answer 503 with
   ``Retry-After``. Processes, not threads, because a scan cannot be interrupted inside numpy
   and numba: a scan over its time budget, or one whose client has gone, is stopped by ending
   its process (pebble then starts a fresh one). It also keeps uploads off the live worker's
   GIL and off the event loop's thread pool.
3. **No server detail in errors.** Frames are decoded from memory, never from a temporary
   file, so no message can name a server path.
"""

from __future__ import annotations

import asyncio
import io
import logging
import math
import multiprocessing
import struct
import threading
from concurrent.futures import CancelledError
from typing import Any

import numpy as np
import numpy.typing as npt

from fzascan.drivers.frame_files import png_pixels
from fzascan.pipeline.optics import CameraModel
from fzascan.pipeline.scan import InvalidFrameError, ScanOptions, scan

MAX_SIDE = 8192  # pixels per side; more than any sensor here


class UploadRefused(Exception):
    """An upload refused with an HTTP status and a one-line reason (no server detail)."""

    def __init__(self, status: int, message: str, retry_after_s: float | None = None) -> None:
        super().__init__(status, message, retry_after_s)
        self.status = status
        self.message = message
        self.retry_after_s = retry_after_s


def sniff(body: bytes) -> str | None:
    """The format a body's magic bytes name: ``.png``, ``.tiff``, ``.npy`` or None."""
    if body.startswith(b"\x89PNG\r\n\x1a\n"):
        return ".png"
    if body[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return ".tiff"
    if body.startswith(b"\x93NUMPY"):
        return ".npy"
    return None


# -- declared sizes ------------------------------------------------------------------------
def _png_shape(body: bytes) -> tuple[int, int]:
    """(rows, columns) from IHDR, which must be the first chunk and the only one before IDAT."""
    if len(body) < 33 or body[12:16] != b"IHDR" or struct.unpack(">I", body[8:12])[0] != 13:
        raise UploadRefused(400, "not a valid PNG: its first chunk must be IHDR")
    width, height = struct.unpack(">II", body[16:24])
    pos = 33  # 8 signature + 4 length + 4 type + 13 data + 4 CRC
    while pos + 8 <= len(body):
        length = struct.unpack(">I", body[pos : pos + 4])[0]
        kind = body[pos + 4 : pos + 8]
        if kind == b"IHDR":
            raise UploadRefused(400, "not a valid PNG: more than one IHDR chunk")
        if kind in (b"IDAT", b"IEND"):
            break
        pos += 12 + length
    return height, width


def _tiff_shapes(body: bytes, max_pages: int = 1) -> list[tuple[int, int, int]]:
    """(rows, columns, samples per pixel) of every page, from the IFD chain's tags.

    Classic TIFF (magic 42: 2-byte entry counts, 12-byte entries, 4-byte offsets) and BigTIFF
    (43: 8-byte counts, 20-byte entries, 8-byte offsets). A loop in the chain, an offset out
    of the body or more than ``max_pages`` pages is refused."""
    if len(body) < 8:
        raise UploadRefused(400, "not a valid TIFF: truncated header")
    e = "<" if body[:2] == b"II" else ">"
    magic = struct.unpack(e + "H", body[2:4])[0]
    big = magic == 43
    if big:
        if len(body) < 16:
            raise UploadRefused(400, "not a valid TIFF: truncated header")
        offset = struct.unpack(e + "Q", body[8:16])[0]
        count_fmt, count_size, entry_size, off_fmt, off_size = "Q", 8, 20, "Q", 8
    else:
        offset = struct.unpack(e + "I", body[4:8])[0]
        count_fmt, count_size, entry_size, off_fmt, off_size = "H", 2, 12, "I", 4
    value_size = off_size
    # type -> (struct code, bytes): SHORT, LONG, LONG8 (BigTIFF)
    kinds = {3: ("H", 2), 4: ("I", 4), 16: ("Q", 8)}
    pages: list[tuple[int, int, int]] = []
    seen: set[int] = set()
    while offset:
        if offset in seen or offset + count_size > len(body):
            raise UploadRefused(400, "not a valid TIFF: bad page offset")
        if len(pages) >= max_pages:
            raise UploadRefused(400, f"a frame TIFF has at most {max_pages} page(s)")
        seen.add(offset)
        n = struct.unpack(e + count_fmt, body[offset : offset + count_size])[0]
        start = offset + count_size
        end = start + n * entry_size
        if end + off_size > len(body):
            raise UploadRefused(400, "not a valid TIFF: truncated page directory")
        tags: dict[int, int] = {}
        for i in range(n):
            entry = body[start + i * entry_size : start + (i + 1) * entry_size]
            tag, kind = struct.unpack(e + "HH", entry[:4])
            if tag not in (256, 257, 277) or kind not in kinds:
                continue
            code, size = kinds[kind]
            if size > value_size:
                continue
            value = entry[4 + (8 if big else 4) :]
            tags[tag] = struct.unpack(e + code, value[:size])[0]
        if 256 not in tags or 257 not in tags:
            raise UploadRefused(400, "not a valid TIFF: a page without ImageWidth/ImageLength")
        pages.append((tags[257], tags[256], tags.get(277, 1)))
        offset = struct.unpack(e + off_fmt, body[end : end + off_size])[0]
    if not pages:
        raise UploadRefused(400, "not a valid TIFF: no page")
    return pages


def _npy_header(body: bytes) -> tuple[tuple[int, ...], np.dtype[Any]]:
    try:
        f = io.BytesIO(body)
        version = np.lib.format.read_magic(f)
        reader = (
            np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        )
        shape, _, dtype = reader(f)
    except (ValueError, OSError, SyntaxError):
        raise UploadRefused(400, "not a valid .npy file") from None
    return tuple(shape), dtype


def check_declared(body: bytes, suffix: str, max_pixels: int) -> tuple[int, int]:
    """The frame's (rows, columns) as its header declares them; refuses what exceeds the
    caps (``max_pixels`` in all, :data:`MAX_SIDE` per side) before any decoder runs."""
    if suffix == ".png":
        shape = _png_shape(body)
    elif suffix == ".tiff":
        rows, cols, samples = _tiff_shapes(body)[0]
        if samples != 1:
            raise UploadRefused(400, f"a frame is single-channel; this TIFF has {samples} samples per pixel")
        shape = (rows, cols)
    else:
        dims, dtype = _npy_header(body)
        if len(dims) != 2:
            raise UploadRefused(400, f"array of shape {dims}; a frame is 2-D")
        if dtype.kind not in "uif" or dtype.itemsize > 8:
            raise UploadRefused(400, f"a frame holds integers or floats, not {dtype}")
        shape = (int(dims[0]), int(dims[1]))
    rows, cols = shape
    if not (0 < rows <= MAX_SIDE and 0 < cols <= MAX_SIDE) or rows * cols > max_pixels:
        raise UploadRefused(
            413, f"frame of {cols} x {rows} pixels; at most {max_pixels} pixels and {MAX_SIDE} per side"
        )
    return rows, cols


# -- decoding (in the pool's process) ------------------------------------------------------
def decode(body: bytes, suffix: str, shape: tuple[int, int]) -> npt.NDArray[Any]:
    """Decode a checked upload from memory; the decoder must see the size that was checked."""
    try:
        if suffix == ".npy":
            arr = np.load(io.BytesIO(body), allow_pickle=False)
        elif suffix == ".tiff":
            import tifffile

            with tifffile.TiffFile(io.BytesIO(body)) as tif:
                page = tif.pages.first
                if tuple(page.shape[:2]) != shape:
                    raise UploadRefused(400, "the TIFF's page is not the size its tags declare")
                arr = page.asarray()
        else:
            arr = _decode_png(body, shape)
    except UploadRefused:
        raise
    except Exception as exc:  # the decoders raise many types for corrupt data
        raise UploadRefused(400, f"cannot decode frame: {type(exc).__name__}") from None
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise UploadRefused(400, f"frame must be single-channel 2-D, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise UploadRefused(400, f"frame must hold numbers, got dtype {arr.dtype}")
    return arr


def _decode_png(body: bytes, shape: tuple[int, int]) -> npt.NDArray[Any]:
    from PIL import Image

    with Image.open(io.BytesIO(body), formats=["PNG"]) as im:
        if (im.height, im.width) != shape:  # before load(): nothing allocated yet
            raise UploadRefused(400, "the PNG's image is not the size its IHDR declares")
        im.load()
        pixels = png_pixels(im)
    if pixels is None:
        raise UploadRefused(400, f"frame PNG must be 8- or 16-bit greyscale, got mode {im.mode}")
    return pixels


def scan_upload(
    body: bytes, *, suffix: str, shape: tuple[int, int], camera: CameraModel, options: ScanOptions
) -> dict[str, Any]:
    """Decode and scan one upload (runs in a pool process); the result as the REST API gives it."""
    _follow_live()
    frame = decode(body, suffix, shape)
    try:
        out = scan(frame, camera, options).to_dict()
    except InvalidFrameError as exc:
        raise UploadRefused(400, str(exc)) from None
    return out


UPLOAD_NICENESS = 10  # uploads yield the cores to the live camera's scans while it shows a code

#: A live frame scanned on any path but the blank one within this many seconds means the
#: camera shows something to scan.
LIVE_HOLD_S = 1.0

# set in each pool process by its initializer
_live_busy: Any = None
_base_nice = 0
_can_lower = False


def _threads_nice(value: int) -> None:
    """Set the niceness of every thread of this process (Linux's niceness is per thread, and
    the scan's helper threads and FFT workers are made by the thread that first needs them)."""
    import os

    try:
        tids = os.listdir("/proc/self/task")
    except OSError:  # no /proc: the priority is the process's (not Linux)
        os.setpriority(os.PRIO_PROCESS, 0, value)
        return
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, int(tid), value)
        except ProcessLookupError:  # the thread ended between the listing and the call
            continue


def _follow_live() -> None:
    """This process's niceness for the next scan: :data:`UPLOAD_NICENESS` above the service
    while the live camera shows something to scan, the service's own while it shows nothing.
    Lowering it again needs the right to (root, ``CAP_SYS_NICE``, or ``RLIMIT_NICE``, e.g.
    systemd's ``LimitNICE=``); a process without it keeps :data:`UPLOAD_NICENESS` throughout."""
    if not _can_lower:
        return
    _threads_nice(_base_nice + (UPLOAD_NICENESS if _live_busy is not None and _live_busy.value else 0))


def _init_upload_process(live_busy: Any, warmed: Any, camera: CameraModel | None, options: Any) -> None:
    """Each pool process loads the compiled kernels and scans one simulated frame at the
    camera's size (FFT plans, caches, the decoders' models), so the first upload pays for
    none of it, then counts itself in ``warmed``. Its priority follows the live camera
    (:func:`_follow_live`), the warm-up's too; where it cannot be lowered again it stays at
    :data:`UPLOAD_NICENESS` (an upload flood must not starve the live stream)."""
    import os

    global _live_busy, _base_nice, _can_lower
    _live_busy = live_busy
    _base_nice = os.getpriority(os.PRIO_PROCESS, 0)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, _base_nice + 1)
        os.setpriority(os.PRIO_PROCESS, 0, _base_nice)
        _can_lower = True
    except OSError:  # PermissionError: no right to lower it again
        _can_lower = False
    if _can_lower:
        _follow_live()  # the warm-up yields to the live stream as a scan would
    else:
        _threads_nice(_base_nice + UPLOAD_NICENESS)
    try:
        _warm_up(camera, options)
    except Exception:  # the first upload pays for what was not warmed; the pool still serves
        logging.getLogger("fzascan.uploads").exception("upload pool warm-up failed")
    if not _can_lower:
        _threads_nice(_base_nice + UPLOAD_NICENESS)  # the threads the warm-up made too
    with warmed.get_lock():
        warmed.value += 1


def _warm_up(camera: CameraModel | None, options: Any) -> None:
    import dataclasses

    from fzascan.pipeline import kernels

    kernels.warm_up()
    if camera is None or options is None:
        return
    from .worker.warmup import warm_up_frame

    frame = warm_up_frame(camera, options)
    if frame is not None:  # rendered at the binned pitch
        scan(frame.pixels, frame.camera, dataclasses.replace(options, binning=1, keep_images=False))


def _started() -> int:
    """A task that does nothing: scheduling it starts the pool's processes."""
    import os

    return os.getpid()


class LiveActivity:
    """Whether the live camera shows something to scan: a frame scanned on any path but the
    blank one (``WorkerState.paths``) within :data:`LIVE_HOLD_S`."""

    def __init__(self, state: Any, hold_s: float = LIVE_HOLD_S) -> None:
        self.state = state
        self.hold_s = hold_s
        self._scanned = self._count()  # what was scanned before counts for nothing
        self._seen_s: float | None = None

    def _count(self) -> int:
        return sum(n for path, n in dict(self.state.paths).items() if path != "blank")

    def busy(self) -> bool:
        import time

        scanned = self._count()
        now = time.monotonic()
        if scanned != self._scanned:
            self._scanned, self._seen_s = scanned, now
        return self._seen_s is not None and now - self._seen_s <= self.hold_s


# -- the pool --------------------------------------------------------------------------------
class UploadPool:
    """At most ``workers`` upload scans at a time in their own processes, ``queue`` more
    waiting; each scan gets ``timeout_s`` once it starts.

    :meth:`start` (the service's lifespan) starts the processes and has each warm up on a
    simulated frame of the camera; :attr:`ready` says when all of them have. Without it the
    pool is created on first use, cold. ``live`` (the worker's state) says whether the
    camera shows something to scan (:class:`LiveActivity`): each scan's process yields the
    cores to the live stream then, and runs at the service's priority otherwise."""

    def __init__(self, workers: int, *, queue: int, timeout_s: float, live: Any = None) -> None:
        self.workers = workers
        self.capacity = workers + queue
        self.timeout_s = timeout_s
        self.in_flight = 0
        self.scheduled = 0  # scans handed to the pool's processes
        self.refused_busy = 0
        self.timed_out = 0
        self.abandoned = 0
        self.activity = None if live is None else LiveActivity(live)
        self._context = multiprocessing.get_context("spawn")
        self._live_busy = self._context.RawValue("b", 0)
        self._warmed = self._context.Value("i", 0)
        self._warm_with: tuple[CameraModel | None, ScanOptions | None] = (None, None)
        self._started = False
        self._pool: Any = None
        self._lock = threading.Lock()
        self._closed = threading.Event()

    def start(self, camera: CameraModel, options: ScanOptions) -> None:
        """Start the pool's processes now, each warming up on a frame of ``camera`` scanned
        with ``options``, in the background (:attr:`ready` says when they are done)."""
        self._warm_with = (camera, options)
        self._started = True
        self._get_pool().schedule(_started)  # the first task starts every process

    @property
    def ready(self) -> bool:
        """Every process has warmed up, or the pool was never started (it starts cold, on
        first use)."""
        return not self._started or self._warmed.value >= self.workers

    def _get_pool(self) -> Any:
        with self._lock:
            if self._pool is None:
                from pebble import ProcessPool

                # spawn: the service has threads (worker, uvicorn) that a fork would copy mid-state
                self._pool = ProcessPool(
                    max_workers=self.workers,
                    initializer=_init_upload_process,
                    initargs=(self._live_busy, self._warmed, *self._warm_with),
                    context=self._context,
                )
                if self.activity is not None:  # the live camera watched as long as the pool runs
                    threading.Thread(
                        target=self._watch_live, name="fzascan-uploads-live", daemon=True
                    ).start()
            return self._pool

    def _watch_live(self, interval_s: float = 0.2) -> None:
        """Keep the processes' shared flag on what the live camera shows."""
        assert self.activity is not None
        while not self._closed.wait(interval_s):
            self._live_busy.value = self.activity.busy()

    def retry_after_s(self) -> int:
        return max(1, math.ceil(self.timeout_s / 2))

    async def run(
        self,
        body: bytes,
        *,
        suffix: str,
        shape: tuple[int, int],
        camera: CameraModel,
        options: ScanOptions,
        client_gone: Any,
        poll_s: float = 0.25,
    ) -> dict[str, Any]:
        """Scan in the pool; ``client_gone`` is an async callable polled every ``poll_s``: when it
        says the client has gone, the scan's process is ended."""
        if self.in_flight >= self.capacity:
            self.refused_busy += 1
            raise UploadRefused(503, "upload pool full; retry later", self.retry_after_s())
        self.in_flight += 1
        try:
            pool = await asyncio.to_thread(self._get_pool) if self._pool is None else self._pool
            if self.activity is not None:
                self._live_busy.value = self.activity.busy()
            future = pool.schedule(
                scan_upload,
                args=(body,),
                kwargs={"suffix": suffix, "shape": shape, "camera": camera, "options": options},
                timeout=self.timeout_s,
            )
            self.scheduled += 1
            waiter = asyncio.wrap_future(future)
            while True:
                done, _ = await asyncio.wait({waiter}, timeout=poll_s)
                if done:
                    break
                if await client_gone():
                    self.abandoned += 1
                    future.cancel()  # pebble ends the process running it
                    raise UploadRefused(499, "client went away")
            try:
                return waiter.result()
            except TimeoutError:
                self.timed_out += 1
                raise UploadRefused(
                    503, f"scan exceeded its time budget of {self.timeout_s:g} s", self.retry_after_s()
                ) from None
            except CancelledError:
                raise UploadRefused(503, "scan cancelled", self.retry_after_s()) from None
            except UploadRefused:
                raise
            except Exception as exc:  # a crash in the scan's process (killed, out of memory)
                raise UploadRefused(500, f"scan failed: {type(exc).__name__}") from None
        finally:
            self.in_flight -= 1

    def stats(self) -> dict[str, Any]:
        return {
            "workers": self.workers,
            "capacity": self.capacity,
            "in_flight": self.in_flight,
            "scheduled": self.scheduled,
            "refused_busy": self.refused_busy,
            "timed_out": self.timed_out,
            "abandoned": self.abandoned,
            "timeout_s": self.timeout_s,
        }

    def close(self, timeout_s: float = 2.0) -> None:
        """End the pool's processes without waiting for running scans beyond ``timeout_s``."""
        self._closed.set()
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.stop()
            pool.join(timeout_s)
