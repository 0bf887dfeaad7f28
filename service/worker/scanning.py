"""One taken frame through the live paths (:func:`pipeline.live.scan_live`) to its outcome.

:func:`scan_taken` never raises for a frame: a frame that cannot be scanned, or a scan that
fails, gives an :class:`Outcome` with its ``error``, which the outbox passes on in frame order
like any result (the error is counted in the health state when it is published). A frame
taken as skipped (the exposure loop called it unusable) is not scanned: its outcome says why
(``skipped``), and the publisher counts it by that reason.
"""

from __future__ import annotations

import dataclasses
import logging

from fzascan.pipeline.live import LiveOptions, LiveScan, scan_live
from fzascan.pipeline.scan import InvalidFrameError

from .intake import Taken

log = logging.getLogger("fzascan.worker")


@dataclasses.dataclass(frozen=True)
class Outcome:
    """A taken frame's scan (``None`` when it failed or was skipped), why it failed
    (``error``) or why it was not scanned (``skipped``)."""

    taken: Taken
    scan: LiveScan | None = None
    error: str | None = None
    skipped: str | None = None


def scan_taken(taken: Taken, live: LiveOptions) -> Outcome:
    """Scan ``taken`` on the cheapest live path that answers (none for a skipped frame)."""
    if taken.skipped is not None and taken.error is None:
        return Outcome(taken, skipped=taken.skipped)
    if taken.error is not None or taken.pixels is None or taken.camera is None:
        return Outcome(taken, error=taken.error or "frame not taken")
    sequence = taken.captured.frame.sequence
    stack = taken.stack
    # a first frame, a restarted accumulation, no motion test, or a track of the scene before
    # a change whose frames are still being scanned: the scene may have moved
    moved = stack is None or stack.motion is None or stack.reset is not None or taken.track_stale
    try:
        scan = scan_live(
            taken.pixels,
            taken.camera,
            taken.options,
            live=live,
            track=taken.track,
            moved=moved,
            sequence=sequence,
        )
    except InvalidFrameError as exc:
        return Outcome(taken, error=f"frame {sequence}: {exc}")
    except Exception as exc:  # keep serving; the fault is in /health
        log.exception("scan failed for frame %s", sequence)
        return Outcome(taken, error=f"scan failed: {type(exc).__name__}: {exc}")
    scan.result.binning = taken.binning  # the binning done at take time (frame pixels)
    return Outcome(taken, scan=scan)
