"""The live benchmark's tables: each recording's measures against :data:`TARGETS`, the cold
scans, the notes and where the wall time went (:func:`report_lines`), and the two-code
recording's table (:func:`two_codes_lines`).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from typing import Any

from fzascan.bench.live_recording import (
    FULL_PAPER_SIM_REPEATS,
    QUICK_RECORDINGS,
    SCRIPT,
    SPECS,
    TWO_CODES_MM,
    TWO_CODES_SCRIPT_S,
    TWO_CODES_SIDE_MM,
)

TARGETS = {
    "entry_to_result_ms": 150.0,
    "results_per_s": 20.0,
    "latency_p50_ms": 100.0,
    "cold_scan_ms": 100.0,
    "dfm_results_per_s": 10.0,
    "dfm_entry_to_result_ms": 300.0,
    # the DFM at its 8-bit rate, 60 fps
    "dfm60_results_per_s": 45.0,
    "dfm60_entry_to_result_ms": 120.0,
}

#: Each recording's targets: (first result, results per second) keys of :data:`TARGETS`; a
#: recording not named here (a repeat's label ``paper-sim#2`` goes by its name) has
#: paper-sim's, or the dfm's if its name starts with ``dfm``.
RECORDING_TARGETS = {
    "paper-sim": ("entry_to_result_ms", "results_per_s"),
    "dfm": ("dfm_entry_to_result_ms", "dfm_results_per_s"),
    "dfm-60": ("dfm60_entry_to_result_ms", "dfm60_results_per_s"),
}


def targets_of(label: str) -> tuple[float, float]:
    """The first-result (ms) and results-per-second targets of recording ``label``."""
    name = label.split("#")[0]
    default = "dfm" if name.startswith("dfm") else "paper-sim"
    entry, rate = RECORDING_TARGETS.get(name, RECORDING_TARGETS[default])
    return TARGETS[entry], TARGETS[rate]


def _recording_text(name: str) -> str:
    spec = SPECS[name]
    return f"{name} ({spec.fps:g} fps, {spec.bits}-bit)"


def _and(parts: Sequence[str]) -> str:
    return " and ".join(parts) if len(parts) < 3 else ", ".join(parts[:-1]) + " and " + parts[-1]


def runs_text() -> str:
    """What a quick and a full run replay: ``quick: paper-sim (30 fps, 12-bit) and ...``."""
    quick = [_recording_text(n) for n in QUICK_RECORDINGS]
    full = [
        f"{n} ({SPECS[n].fps:g} fps, {SPECS[n].bits}-bit)" if n not in QUICK_RECORDINGS else n for n in SPECS
    ]
    full = [f"{p} with {FULL_PAPER_SIM_REPEATS} seeds" if p == "paper-sim" else p for p in full]
    return f"quick: {_and(quick)} once each, on the quick script; full: {_and(full)}"


def _f(v: Any, fmt: str = ".0f", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:{fmt}}{unit}"


def _stages_text(stages: dict[str, float]) -> str:
    names = {"focus": "focus", "admm": "ADMM", "decode": "decode", "refine": "distance fit"}
    parts = [f"{names.get(k, k)} {v:.0f}" for k, v in stages.items() if k != "total" and v >= 1.0]
    return ", ".join(parts)


def table_lines(results: dict[str, Any]) -> list[str]:
    lines = ["| measure | value | target |", "|---|---|---|"]
    for label, r in results["recordings"].items():
        if "error" in r:
            lines.append(f"| {label} | {r['error']} | |")
            continue
        spec = r["recording"]["spec"]
        fps, bits = spec.get("fps", 30.0), spec.get("bits", 12)
        shape = "x".join(str(s) for s in reversed(r["recording"]["shape"]))
        head = f"**{label}** ({shape}, {r['recording']['frames']} frames at {fps:g} fps, {bits}-bit)"
        each = ", ".join(
            f"{e['label']} {_f(e['time_to_first_result_ms'])}"
            + (" (client late)" if e["client_connected_late"] else "")
            for e in r["entries"]
        )
        t_entry, t_rate = targets_of(label)
        lat = r["latency_ms"]
        mark = "" if r["latency_source"] == "frame.captured_s" else " *"
        d = r["distance_error_pct"]
        lines += [
            f"| {head}: code entering the view to its first result at the client, median (each) | "
            f"{_f(r['entry_to_first_result_ms_median'], unit=' ms')} ({each}){mark} | <= {t_entry:.0f} ms |",
            f"| {label}: results per second while a code is in view (of which decoded it) | "
            f"{_f(r['results_per_s_in_view'], '.1f')} ({_f(r['decoded_per_s_in_view'], '.1f')}) | >= {t_rate:.0f} |",
            f"| {label}: capture-to-client latency p50 / p95 | {_f(lat['p50'])} / {_f(lat['p95'], unit=' ms')}{mark} | "
            f"<= {TARGETS['latency_p50_ms']:.0f} ms (p50) |",
            f"| {label}: frames of the {fps:g} fps stream scanned (dropped) | {_f(r['frames_scanned_pct'], '.0f', ' %')} "
            f"({r['frames_dropped']} of {r['frames_delivered']}) | as many as the targets need |",
            f"| {label}: distance error of decoded results, mean abs / signed median / max | "
            f"{_f(d['mean_abs'], '.2f')} / {_f(d['median_signed'], '+.2f')} / {_f(d['max_abs'], '.2f', ' %')} "
            f"({d['decoded_results']} results) | as bench.core |",
            f"| {label}: codes missed / decoded wrong (scan errors) | {r['codes_missed']} / {r['decoded_wrong']} "
            f"({r['scan_errors']}) | 0 / 0 (0) |",
            f"| {label}: server CPU (whole machine busy) | {_f(r['server_cpu_cores'], '.2f')} cores "
            f"({_f(r['machine_cpu_cores_busy'], '.2f')} of {os.cpu_count()}) | both cores |",
            f"| {label}: scan time per result, median (by path: median x results) | "
            f"{_f(r['scan_ms_median'].get('total'), unit=' ms')} ("
            + ", ".join(f"{p} {_f(v['scan_ms_median'])} x {v['results']}" for p, v in r["paths"].items())
            + ") | |",
        ]
    c = results.get("cold_scan")
    if c:
        lines.append(
            f"| `fzascan scan` of one 512 x 512 frame, no hint (median over {c['frames']} frames) | "
            f"{c['total_ms_median']:.0f} ms ({_stages_text(c['stages_ms_median'])}; recognition "
            f"{c['recognition_pct']:.0f} %) | <= {TARGETS['cold_scan_ms']:.0f} ms |"
        )
    c = results.get("cold_scan_dfm")
    if c:
        lines.append(
            f"| full DFM frame (3072 x 2048), no hint (median over {c['frames']} frames of the "
            f"{c.get('recording', 'dfm')} recording) | "
            f"{c['total_ms_median']:.0f} ms ({_stages_text(c['stages_ms_median'])}) | |"
        )
    return lines


def script_text(segments: Sequence[dict[str, Any]]) -> str:
    """``blank 1 s, A 200 mm 1.5 s, A 200 -> 300 mm 1.5 s, ...`` from a recording's segments."""
    parts = []
    for seg in segments:
        if seg.get("code") is None:
            parts.append(f"blank {seg['duration_s']:g} s")
        elif seg.get("z_end_mm") not in (None, seg["z_start_mm"]):
            parts.append(
                f"{seg['code']} {seg['z_start_mm']:g} -> {seg['z_end_mm']:g} mm {seg['duration_s']:g} s"
            )
        else:
            parts.append(f"{seg['code']} {seg['z_start_mm']:g} mm {seg['duration_s']:g} s")
    return ", ".join(parts)


def report_lines(results: dict[str, Any]) -> list[str]:
    recorded = [
        r["recording"]["spec"]["segments"] for r in results["recordings"].values() if "recording" in r
    ]
    script = script_text(recorded[0] if recorded else [dataclasses.asdict(s) for s in SCRIPT])
    lines = [
        "Scripted recordings replayed in real time through `fzascan serve --driver replay --no-web` "
        f"(live mode, no loop, default settings) to a websocket client; {script}; 25 dB against the "
        "fringe signal, quantised to each recording's ADC (its bits in its rows). "
        f"Recordings of a run: {runs_text()}.",
        "",
        *table_lines(results),
    ]
    notes = []
    for label, r in results["recordings"].items():
        if "error" in r:
            continue
        lead = r["client_connected_after_first_capture_s"]
        if r.get("scan_errors"):
            notes.append(
                f"{label}: the service reported {r['scan_errors']} scan errors, the last: {r['last_error']}"
            )
        if r["latency_source"] != "frame.captured_s":
            notes.append(f"{label}: * results carry no `frame.captured_s`: {r['clock']}")
        notes.append(
            f"{label}: load average {r['loadavg_start_end'][0]:.1f} -> {r['loadavg_start_end'][1]:.1f}; "
            f"server start to first capture {r['server_start_to_first_capture_s']:.1f} s; client connected "
            f"{abs(lead):.2f} s {'after' if lead > 0 else 'before'} the first capture; "
            f"statuses seen {', '.join(r['statuses_seen'])}; {r['end_reason']}"
        )
    if notes:
        lines += ["", *[f"- {n}" for n in notes]]
    steps = results.get("steps_s")
    if steps:
        lines += [
            "",
            f"Wall time {results['wall_s']:.0f} s: "
            + "; ".join(f"{k} {v:.1f} s" for k, v in steps.items())
            + ".",
        ]
    return lines


def two_codes_lines(r: dict[str, Any]) -> list[str]:
    """The two-code recording's table."""
    if "error" in r:
        return [f"two-codes: {r['error']}"]
    p = r["per_code"]
    near, far = TWO_CODES_MM
    lat = r["latency_ms"]
    return [
        f"Two {TWO_CODES_SIDE_MM:.0f} mm codes side by side at {near:.0f} and {far:.0f} mm "
        f"(paper-sim 512 x 512, 25 dB, 12-bit; blank {TWO_CODES_SCRIPT_S[0]} s, both codes "
        f"{TWO_CODES_SCRIPT_S[1]} s, blank {TWO_CODES_SCRIPT_S[2]} s at 30 fps), replayed live:",
        "",
        "| measure | value |",
        "|---|---|",
        f"| codes entering the view to their first result at the client | {_f(p['entry_to_first_result_ms'], unit=' ms')} |",
        f"| ... to the first result with every code's own distance | {_f(p['entry_to_own_distances_ms'], unit=' ms')} |",
        f"| results per second while the codes are in view | {_f(r['results_per_s_in_view'], '.1f')} |",
        f"| in-view results with every code decoded / with every code's own distance | "
        f"{_f(p['every_code_decoded_pct'], '.0f', ' %')} / {_f(p['every_code_own_distance_pct'], '.0f', ' %')} |",
        f"| results keeping every code's own distance once it arrived | {_f(p['own_distance_kept_pct'], '.0f', ' %')} |",
        f"| per-code distance error, own distance, mean / max | "
        f"{_f(p['own_distance_error_pct']['mean_abs'], '.2f')} / {_f(p['own_distance_error_pct']['max_abs'], '.2f', ' %')} |",
        f"| per-code error had each code taken the frame's distance (every result), mean / max | "
        f"{_f(p['frame_distance_error_pct_per_code']['mean_abs'], '.1f')} / "
        f"{_f(p['frame_distance_error_pct_per_code']['max_abs'], '.1f', ' %')} |",
        f"| capture-to-client latency p50 / p95 | {_f(lat['p50'])} / {_f(lat['p95'], unit=' ms')} |",
        f"| codes missed / decoded wrong | {r['codes_missed']} / {r['decoded_wrong']} |",
        "| results by path | " + ", ".join(f"{k} {v['results']}" for k, v in r["paths"].items()) + " |",
        "",
        f"- load average {r['loadavg_start_end'][0]:.1f} -> {r['loadavg_start_end'][1]:.1f}; {r['end_reason']}",
    ]
