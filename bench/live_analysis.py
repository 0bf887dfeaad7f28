"""The live benchmark's figures from what a replay gave (:class:`~fzascan.bench.live_client.Capture`)
and the recording's truth: time from a code entering the view to its first result, results per
second in view, latency, distance errors, paths, CPU (:func:`analyse`); each code's own
distance while several are in view (:func:`per_code_figures`); and the cold ``fzascan scan``
figure (:func:`cold_scans`, :func:`cold_scans_recording`).
"""

from __future__ import annotations

import hashlib
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fzascan.bench.common import NOISE
from fzascan.bench.live_client import Capture
from fzascan.drivers.frame_files import read_frame
from fzascan.drivers.recording import read_recording
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import qr_scene, render


def _pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def _median(values: Sequence[float]) -> float:
    return float(statistics.median(values)) if values else math.nan


def entries_of(truths: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every run of frames in which a payload is in view: its first frame and the first after."""
    entries: list[dict[str, Any]] = []
    open_: dict[str, dict[str, Any]] = {}
    for i, t in enumerate(truths):
        codes = dict(zip(t.get("codes", []), t.get("labels", t.get("codes", [])), strict=False))
        for payload in list(open_):
            if payload not in codes:
                open_.pop(payload)["exit"] = i
        for payload, label in codes.items():
            if payload not in open_:
                e = {"payload": payload, "label": label, "enter": i, "exit": len(truths)}
                e["t_enter_s"] = t["t_s"]
                e["z_enter_mm"] = t.get("distance_mm")
                open_[payload] = e
                entries.append(e)
    return entries


def analyse(
    cap: Capture, truths: Sequence[dict[str, Any]], *, fps: float, recording_duration_s: float
) -> dict[str, Any]:
    """The live figures from one replay's messages and the recording's truth."""
    msgs = []
    for received, rec in cap.messages:
        truth = rec.get("truth") or {}
        index = truth.get("frame_index")
        if not isinstance(index, int) or not 0 <= index < len(truths):
            continue  # not a frame of this recording
        captured = (rec.get("frame") or {}).get("captured_s")
        msgs.append(
            {
                "recv_s": received,
                "index": index,
                "t_s": truths[index]["t_s"],
                "captured_s": captured if isinstance(captured, (int, float)) else None,
                "created_s": rec.get("created_s"),
                "texts": [c.get("text") for c in rec.get("codes", [])],
                "distance_mm": rec.get("distance_mm"),
                "distance_source": rec.get("distance_source"),
                "latency_ms": rec.get("latency_ms"),
                "scan_ms": (rec.get("timings_ms") or {}).get("total"),
                "timings_ms": rec.get("timings_ms") or {},
                "path": str((rec.get("live") or {}).get("path", "scan")),
                "id": rec.get("id"),
            }
        )
    if not msgs:
        return {"results_received": 0, "error": f"no result of this recording arrived ({cap.end_reason})"}
    with_capture = [m for m in msgs if m["captured_s"] is not None]
    if with_capture:
        t0 = min(m["captured_s"] - m["t_s"] for m in with_capture)
        clock = "frame.captured_s"
    else:
        t0 = min(m["created_s"] - m["t_s"] - (m["scan_ms"] or 0.0) / 1e3 for m in msgs)
        clock = "estimated from created_s - timings_ms.total"
    for m in msgs:
        captured = m["captured_s"] if m["captured_s"] is not None else t0 + m["t_s"]
        m["capture_lag_ms"] = 1e3 * (captured - (t0 + m["t_s"]))
        m["latency_client_ms"] = 1e3 * (m["recv_s"] - captured)
        m["live"] = m["created_s"] is None or m["created_s"] >= cap.connected_s
    live = [m for m in msgs if m["live"]]

    entries = entries_of(truths)
    labels = {e["payload"]: e["label"] for e in entries}
    for e in entries:
        hits = [m for m in msgs if m["index"] >= e["enter"] and e["payload"] in m["texts"]]
        first = min(hits, key=lambda m: m["recv_s"], default=None)
        enter_wall = t0 + e["t_enter_s"]
        e["client_connected_late"] = bool(cap.connected_s > enter_wall)
        e["time_to_first_result_ms"] = None if first is None else 1e3 * (first["recv_s"] - enter_wall)
        e["first_result_frame"] = None if first is None else first["index"]
        e["first_result_in_view"] = None if first is None else first["index"] < e["exit"]
        z_first = None if first is None else truths[first["index"]].get("distance_mm")
        e["first_result_distance_error_pct"] = (
            100.0 * (first["distance_mm"] - z_first) / z_first
            if first is not None and z_first and isinstance(first["distance_mm"], (int, float))
            else None
        )
        in_view = [m for m in msgs if e["enter"] <= m["index"] < e["exit"]]
        seconds = (e["exit"] - e["enter"]) / fps
        e["in_view_s"] = seconds
        e["results"] = len(in_view)
        e["results_decoded"] = sum(e["payload"] in m["texts"] for m in in_view)
        e["results_per_s"] = len(in_view) / seconds
        e["decoded_per_s"] = e["results_decoded"] / seconds
    timed = [
        e["time_to_first_result_ms"]
        for e in entries
        if e["time_to_first_result_ms"] is not None and not e["client_connected_late"]
    ]
    in_view_s = sum(e["in_view_s"] for e in entries)
    in_view_msgs = [m for m in msgs if truths[m["index"]].get("codes")]

    wrong = []
    for m in msgs:
        for text in m["texts"]:
            if text not in truths[m["index"]].get("codes", []):
                wrong.append(
                    {"frame": m["index"], "text_sha256": hashlib.sha256(str(text).encode()).hexdigest()[:12]}
                )
    distance_rows = []
    for m in in_view_msgs:
        z_true = truths[m["index"]].get("distance_mm")
        if z_true and isinstance(m["distance_mm"], (int, float)):
            distance_rows.append(
                {
                    "frame": m["index"],
                    "decoded": bool(set(m["texts"]) & set(truths[m["index"]]["codes"])),
                    "distance_mm": m["distance_mm"],
                    "truth_mm": z_true,
                    "error_pct": 100.0 * (m["distance_mm"] - z_true) / z_true,
                    "distance_source": m["distance_source"],
                }
            )
    decoded_err = [r["error_pct"] for r in distance_rows if r["decoded"]]
    by_source: dict[str, list[float]] = {}
    for r in distance_rows:
        if r["decoded"]:
            by_source.setdefault(str(r["distance_source"]), []).append(abs(r["error_pct"]))

    h = cap.health or {}
    worker = h.get("worker", {})
    driver = h.get("driver", {})
    delivered = driver.get("delivered") or worker.get("frames_captured") or len(truths)
    lat = [m["latency_client_ms"] for m in live]
    journaled = [m["latency_ms"] for m in live if isinstance(m["latency_ms"], (int, float))]
    span = [s for s in cap.samples if t0 <= s[0] <= t0 + recording_duration_s]
    if len(span) >= 2:
        wall = span[-1][0] - span[0][0]
        server_cores = (span[-1][1] - span[0][1]) / wall
        machine_cores = (span[-1][2] - span[0][2]) / wall
    else:
        server_cores = machine_cores = math.nan
    stages = sorted({k for m in msgs for k in m["timings_ms"]})
    paths: dict[str, list[dict[str, Any]]] = {}
    for m in msgs:
        paths.setdefault(m["path"], []).append(m)
    return {
        "results_received": len(msgs),
        "results_live": len(live),
        "results_backlog": len(msgs) - len(live),
        "clock": clock,
        "client_connected_after_first_capture_s": cap.connected_s - t0,
        "server_start_to_first_capture_s": t0 - cap.spawned_s,
        "capture_lag_ms_p50_max": [
            _median([m["capture_lag_ms"] for m in msgs]),
            max(m["capture_lag_ms"] for m in msgs),
        ],
        "entries": [{k: v for k, v in e.items() if k != "payload"} for e in entries],
        "entry_to_first_result_ms_median": _median(timed),
        "entries_timed": len(timed),
        "codes_missed": sum(e["time_to_first_result_ms"] is None for e in entries),
        "decoded_wrong": len(wrong),
        "wrong": wrong,
        "results_per_s_in_view": len(in_view_msgs) / in_view_s if in_view_s else math.nan,
        "decoded_per_s_in_view": sum(e["results_decoded"] for e in entries) / in_view_s
        if in_view_s
        else math.nan,
        "in_view_results_decoded_pct": 100.0
        * sum(e["results_decoded"] for e in entries)
        / max(1, len(in_view_msgs)),
        "latency_ms": {"p50": _pct(lat, 50), "p95": _pct(lat, 95), "max": max(lat, default=math.nan)},
        "latency_source": "frame.captured_s" if with_capture else "replay schedule (no frame.captured_s)",
        "latency_journaled_ms_p50": _median(journaled) if journaled else None,
        "frames_recorded": len(truths),
        "frames_delivered": delivered,
        "frames_scanned_pct": 100.0 * len(msgs) / delivered if delivered else math.nan,
        "frames_dropped": worker.get("frames_dropped"),
        "driver_dropped": driver.get("dropped"),
        "scan_errors": worker.get("scan_errors"),
        "last_error": worker.get("last_error"),
        "health_final": {
            "status": h.get("status"),
            **{k: worker.get(k) for k in ("frames_captured", "frames_scanned")},
        },
        "statuses_seen": sorted(cap.statuses, key=lambda s: cap.statuses[s]),
        # when /health first said each status, seconds after the first capture (0.2 s polls)
        "status_first_seen_after_t0_s": {k: round(v - t0, 3) for k, v in cap.statuses.items()},
        "distance_errors": distance_rows,
        # every result in receive order: frame, seconds after time zero, path, what it read
        "timeline": [
            {
                "frame": m["index"],
                "recv_after_t0_s": round(m["recv_s"] - t0, 4),
                "latency_ms": round(m["latency_client_ms"], 1),
                "scan_ms": m["scan_ms"],
                "path": m["path"],
                "read": [labels.get(t, "?") for t in m["texts"]],
                "truth": truths[m["index"]].get("labels", []),
                "distance_mm": m["distance_mm"],
                "distance_source": m["distance_source"],
            }
            for m in sorted(msgs, key=lambda m: m["recv_s"])
        ],
        "distance_error_pct": {
            "decoded_results": len(decoded_err),
            "mean_abs": float(np.mean(np.abs(decoded_err))) if decoded_err else math.nan,
            "median_signed": _median(decoded_err),
            "max_abs": float(np.max(np.abs(decoded_err))) if decoded_err else math.nan,
            "by_source_mean_abs": {k: float(np.mean(v)) for k, v in by_source.items()},
        },
        "scan_ms_median": {
            s: _median([m["timings_ms"][s] for m in msgs if s in m["timings_ms"]]) for s in stages
        },
        "scan_stage_results_pct": {
            s: 100.0 * sum(s in m["timings_ms"] for m in msgs) / len(msgs) for s in stages
        },
        "paths": {
            p: {
                "results": len(ms),
                "in_view": sum(bool(truths[m["index"]].get("codes")) for m in ms),
                "scan_ms_median": _median([m["scan_ms"] for m in ms if m["scan_ms"] is not None]),
            }
            for p, ms in sorted(paths.items(), key=lambda kv: -len(kv[1]))
        },
        "server_cpu_cores": server_cores,
        "machine_cpu_cores_busy": machine_cores,
        "loadavg_start_end": [cap.loadavg_start[0], cap.loadavg_end[0]],
        "end_reason": cap.end_reason,
    }


# -- cold scans ------------------------------------------------------------------------------
def _stage_medians(rows: list[dict[str, float]]) -> dict[str, float]:
    keys = sorted({k for r in rows for k in r})
    return {k: _median([r[k] for r in rows if k in r]) for k in keys}


def cold_scans(frames: int, seed: int) -> dict[str, Any]:
    """``fzascan scan``'s figure: fresh 512 x 512 frames, no hint, after one warm-up scan."""
    cam = PRESETS["paper-sim"]
    options = ScanOptions()  # the command's defaults
    warm = render(
        qr_scene(
            "LIVE-WARM",
            250.0,
            version=3,
            effects=NOISE,
            seed=seed,
        )
    )[0]
    scan(warm, cam, options)
    rows, ok, err = [], [], []
    for i in range(frames):
        z = 150.0 + 200.0 * ((i * 7) % frames) / max(1, frames - 1)
        version = 1 + i % 6
        payload = f"COLD-{i}-{seed % 1000}"
        frame = render(
            qr_scene(
                payload,
                z,
                version=version,
                effects=NOISE,
                seed=seed + 1 + i,
            )
        )[0]
        r = scan(frame, cam, options)
        rows.append(r.timings_ms)
        ok.append(payload in [c.text for c in r.codes])
        err.append(abs(r.distance_mm - z) / z)
    total = [r["total"] for r in rows]
    return {
        "frames": frames,
        "shape": list(cam.shape),
        "total_ms_median": _median(total),
        "total_ms_min_max": [min(total), max(total)],
        "stages_ms_median": _stage_medians(rows),
        "recognition_pct": 100.0 * float(np.mean(ok)),
        "distance_error_mean_pct": 100.0 * float(np.mean(err)),
    }


def cold_scans_recording(recording: Path, truths: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Cold scans of one frame per distinct code position of a recording (no hint)."""
    rec = read_recording(recording)
    picks: list[int] = []
    seen: set[tuple[Any, ...]] = set()
    for i, t in enumerate(truths):
        key = (tuple(t.get("codes", [])), t.get("segment"))
        if t.get("codes") and key not in seen:
            seen.add(key)
            picks.append(i + 3)  # a few frames into the segment
    options = ScanOptions()
    scan(read_frame(rec.root / rec.frames[0].file), rec.camera, options)  # warm-up (blank)
    rows, ok = [], []
    for i in picks:
        r = scan(rec.read(i), rec.camera, options)
        rows.append(r.timings_ms)
        ok.append(set(truths[i]["codes"]) <= {c.text for c in r.codes})
    total = [r["total"] for r in rows]
    return {
        "frames": len(rows),
        "shape": list(rec.camera.shape),
        "total_ms_median": _median(total),
        "total_ms_min_max": [min(total), max(total)],
        "stages_ms_median": _stage_medians(rows),
        "recognition_pct": 100.0 * float(np.mean(ok)),
    }


def per_code_figures(cap: Capture, truths: Sequence[dict[str, Any]], t0: float) -> dict[str, Any]:
    """What each code's results say while several codes are in view: how soon every code
    carries its own distance, how often, and its error against the code's own truth (and
    what the frame's one distance would have given each code instead)."""
    rows: list[dict[str, Any]] = []
    for received, rec in cap.messages:
        index = (rec.get("truth") or {}).get("frame_index")
        if not isinstance(index, int) or not 0 <= index < len(truths) or len(truths[index]["codes"]) < 2:
            continue
        truth = dict(zip(truths[index]["codes"], truths[index]["distances_mm"], strict=True))
        codes = {c.get("text"): c for c in rec.get("codes", [])}
        own = {t: codes[t].get("distance_mm") for t in truth if t in codes}
        rows.append(
            {
                "recv_after_t0_s": received - t0,
                "decoded": sorted(t for t in truth if t in codes),
                "own_pct": {
                    t: 100.0 * (d - truth[t]) / truth[t]
                    for t, d in own.items()
                    if isinstance(d, (int, float))
                },
                "frame_pct": {
                    t: 100.0 * (float(rec["distance_mm"]) - truth[t]) / truth[t]
                    for t in codes
                    if t in truth and isinstance(rec.get("distance_mm"), (int, float))
                },
                "path": str((rec.get("live") or {}).get("path", "scan")),
            }
        )
    n_codes = max((len(t["codes"]) for t in truths), default=0)
    both = [r for r in rows if len(r["decoded"]) == n_codes]
    measured = [r for r in rows if len(r["own_pct"]) == n_codes]
    first = min(measured, key=lambda r: r["recv_after_t0_s"], default=None)
    entry_s = next((t["t_s"] for t in truths if len(t["codes"]) >= 2), math.nan)
    after = [r for r in rows if first is not None and r["recv_after_t0_s"] >= first["recv_after_t0_s"]]
    own_err = [abs(e) for r in measured for e in r["own_pct"].values()]
    # what the frame's one distance gives each decoded code, over every in-view result
    one_err = [abs(e) for r in rows for e in r["frame_pct"].values()]
    return {
        "results_in_view": len(rows),
        "every_code_decoded_pct": 100.0 * len(both) / len(rows) if rows else math.nan,
        "every_code_own_distance_pct": 100.0 * len(measured) / len(rows) if rows else math.nan,
        # after the per-code distances first arrived: how many results keep them
        "own_distance_kept_pct": 100.0 * sum(len(r["own_pct"]) == n_codes for r in after) / len(after)
        if after
        else math.nan,
        "entry_to_first_result_ms": 1e3
        * (min((r["recv_after_t0_s"] for r in rows), default=math.nan) - entry_s),
        "entry_to_own_distances_ms": math.nan
        if first is None
        else 1e3 * (first["recv_after_t0_s"] - entry_s),
        "own_distance_error_pct": {
            "mean_abs": float(np.mean(own_err)) if own_err else math.nan,
            "max_abs": float(np.max(own_err)) if own_err else math.nan,
        },
        "frame_distance_error_pct_per_code": {
            "mean_abs": float(np.mean(one_err)) if one_err else math.nan,
            "max_abs": float(np.max(one_err)) if one_err else math.nan,
        },
        "paths_measured": sorted({r["path"] for r in measured}),
    }
