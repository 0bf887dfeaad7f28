"""The published record of one scanned frame, built from the scan and the frame it was taken
as: pure functions, no clock, no state.

The record is the scan's (:meth:`pipeline.scan.ScanResult.to_dict`, the dump of the one
declaration in :mod:`pipeline.record`) with the service's part, shaped here and nowhere else:
each code's ``in_zone`` and ``new``, the ``frame`` as delivered, the ``live`` path with the
track it was given and the accumulation, the recording's ``truth`` and ``latency_ms``
(:class:`service.schema.Result`, which extends :class:`pipeline.record.ScanRecord`, declares
them; the worker validates every record against it). Whether a code is ``new`` is the repeat
tracker's answer, which the caller asks for the codes :func:`codes_in_zone` places in the zone
(a code outside it is no sighting).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fzascan.pipeline.scan import ScanOptions, ScanResult

from .intake import Taken


def codes_in_zone(
    result: ScanResult, options: ScanOptions, zone_mm: tuple[float, float] | None
) -> tuple[bool, ...]:
    """Whether each of ``result``'s codes lies in the zone: by its own distance where the frame
    was measured per code, else by the frame's. Several codes whose own distances are still
    being measured (the refinement job of a live measurement, :mod:`pipeline.live`) are all
    outside it: the frame's distance is none of theirs, so none is placed in the zone until
    its own distance arrives in a later result. Without a zone every code is in it."""
    if zone_mm is None:
        return tuple(True for _ in result.codes)
    pending = len(result.codes) > 1 and options.per_code_depth and options.refine_distance
    placed = []
    for code in result.codes:
        depth = None if result.code_depths is None else result.code_depths.get(code.text)
        if depth is None:
            placed.append(not pending and zone_mm[0] <= result.distance_mm <= zone_mm[1])
        else:
            placed.append(zone_mm[0] <= depth.distance_mm <= zone_mm[1])
    return tuple(placed)


def build_record(
    *, result: ScanResult, taken: Taken, in_zone: Sequence[bool], new: Sequence[bool], latency_ms: float
) -> dict[str, Any]:
    """The record of ``taken``'s frame scanned as ``result``: ``in_zone`` and ``new`` per code
    (in ``result.codes``' order), ``latency_ms`` from delivery to now."""
    if not len(in_zone) == len(new) == len(result.codes):
        raise ValueError("in_zone and new need one value per code")
    frame = taken.captured.frame
    body = result.to_dict(include_curve=True)
    for code, inside, fresh in zip(body["codes"], in_zone, new, strict=True):
        code["in_zone"] = bool(inside)
        code["new"] = bool(fresh) and bool(inside)  # a code outside the zone is never new
    body["frame"] = {
        "sequence": frame.sequence,
        "camera_id": frame.camera_id,
        "pixel_format": frame.pixel_format,
        "exposure_us": frame.exposure_us,
        "gain_db": frame.gain_db,
        "captured_s": taken.captured.wall_s,
    }
    track = taken.track
    body["live"] = {
        "path": result.path,
        "focus_hint_mm": None if track is None else track.focus_distance_mm,
        "warm_start": result.quality.warm_start,
    }
    if taken.stack is not None:
        body["live"].update(taken.stack.to_dict())
    if frame.truth is not None:
        body["truth"] = dict(frame.truth)
    body["latency_ms"] = latency_ms
    return body
