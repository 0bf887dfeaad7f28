"""bench.live end to end on a tiny recording: a real ``fzascan serve`` subprocess, a real
websocket client. Its figures are not asserted (it is no timed test): only that the harness
measured real things and that its bookkeeping is right."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from fzascan.bench import live
from fzascan.bench.common import NOISE, machine
from fzascan.bench.live_report import targets_of
from fzascan.bench.run import report
from fzascan.drivers.replay import ReplayDriver
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import qr_scene, render

TINY = live.RecordingSpec(
    "tiny",
    "paper-sim",
    200.0,
    ".png",
    # the lead-in covers the service's start (kernels loaded while the replay runs, today)
    segments=(live.Segment(3.0), live.Segment(2.0, "A", 220.0, version=2), live.Segment(2.0, "B", 280.0)),
    fps=15.0,
)


def test_noise_is_the_simulators():
    """The recordings' float32 noise path is gaussian_noise then quantize of the simulator."""
    assert NOISE == [
        {"name": "gaussian_noise", "snr_db": live.SNR_DB},
        {"name": "quantize", "bits": live.BITS},
    ]
    adu, sigma = live.clean_adu("paper-sim", "LIVE-T", 240.0, version=3, side_mm=200.0)
    ref = render(qr_scene("LIVE-T", 240.0, version=3, effects=NOISE, seed=77))[0]
    mine = live.noisy_frame(adu, sigma, np.random.default_rng(78))
    assert mine.dtype == np.uint16 and mine.max() <= 2**live.BITS - 1
    # same clean frame in ADU, same noise level (quantisation included)
    assert abs(float(np.mean(ref - adu))) < 0.05 and abs(float(np.mean(mine - adu))) < 0.05
    assert abs(np.std(mine - adu) / np.std(ref - adu) - 1) < 0.02


def test_noise_at_8_bits_is_the_simulators():
    """An 8-bit recording's frames: the simulator's gaussian_noise then quantize at 8 bits, uint8."""
    effects = [{"name": "gaussian_noise", "snr_db": live.SNR_DB}, {"name": "quantize", "bits": 8}]
    adu, sigma = live.clean_adu("paper-sim", "LIVE-T", 240.0, version=3, side_mm=200.0, bits=8)
    adu12, sigma12 = live.clean_adu("paper-sim", "LIVE-T", 240.0, version=3, side_mm=200.0)
    # the same scene at 2^8 - 1 instead of 2^12 - 1: the same full scale share and SNR
    assert abs(float(adu.max()) / 255 - float(adu12.max()) / 4095) < 1e-6
    assert abs(sigma / float(np.std(adu)) - sigma12 / float(np.std(adu12))) < 1e-6
    ref = render(qr_scene("LIVE-T", 240.0, version=3, effects=effects, seed=77))[0]
    mine = live.noisy_frame(adu, sigma, np.random.default_rng(78), bits=8)
    assert mine.dtype == np.uint8 and ref.max() <= 255
    assert abs(float(np.mean(ref - adu))) < 0.05 and abs(float(np.mean(mine - adu))) < 0.05
    assert abs(np.std(mine - adu) / np.std(ref - adu) - 1) < 0.02


def test_an_8_bit_recording_replays_as_mono8_and_scans(tmp_path):
    """An 8-bit spec's recording: uint8 .npy frames, the manifest's camera at 8 bits, the
    replay delivering Mono8 frames that the pipeline reads, as the 12-bit one's."""
    spec = live.RecordingSpec(
        "tiny-8",
        "paper-sim",
        200.0,
        ".npy",
        segments=(live.Segment(0.1), live.Segment(0.1, "A", 240.0, version=2)),
        fps=20.0,
        bits=8,
    )
    assert spec.key(5) != dataclasses.replace(spec, bits=12).key(5)
    path, info = live.make_recording(spec, 5, tmp_path)
    assert info["spec"]["bits"] == 8 and info["frames"] == 4 and info["bytes"] < 4 * (512 * 512 + 1024)
    with ReplayDriver(path, fps=0) as driver:
        assert driver.camera.bit_depth == 8
        driver.start()
        frames = [driver.read(1.0) for _ in range(4)]
    assert {f.pixel_format for f in frames} == {"Mono8"}
    assert all(f.pixels.dtype == np.uint8 and f.pixels.shape == (512, 512) for f in frames)
    code = frames[-1]
    assert code.truth is not None and code.truth["codes"] == [live.payload_of("A", 5)]
    r = scan(code.pixels, driver.camera, ScanOptions())
    assert [c.text for c in r.codes] == code.truth["codes"]
    assert abs(r.distance_mm - 240.0) / 240.0 < 0.03


def test_each_recording_has_its_targets():
    t = live.TARGETS
    assert targets_of("dfm-60") == (t["dfm60_entry_to_result_ms"], t["dfm60_results_per_s"])
    assert targets_of("dfm") == (t["dfm_entry_to_result_ms"], t["dfm_results_per_s"])
    assert targets_of("paper-sim#2") == (t["entry_to_result_ms"], t["results_per_s"])
    assert (t["dfm60_results_per_s"], t["dfm60_entry_to_result_ms"]) == (45.0, 120.0)
    assert (live.SPECS["dfm-60"].fps, live.SPECS["dfm-60"].bits) == (60.0, 8)


def test_entries_follow_the_truth():
    truths = [
        {"t_s": i / 10, "codes": c, "labels": c} for i, c in enumerate([[], ["x"], ["x"], [], ["y"], ["z"]])
    ]
    truths[1]["distance_mm"] = 200.0
    entries = live.entries_of(truths)
    assert [(e["payload"], e["enter"], e["exit"]) for e in entries] == [("x", 1, 3), ("y", 4, 5), ("z", 5, 6)]
    assert entries[0]["t_enter_s"] == 0.1 and entries[0]["z_enter_mm"] == 200.0


def test_analysis_of_known_messages():
    """Time zero, entries, latency, rates and wrong reads from messages made by hand."""
    fps, t0 = 10.0, 1000.0
    codes = [[], ["x"], ["x"], ["x"], [], ["y"]]
    truths = [
        {"frame_index": i, "t_s": i / fps, "codes": c, "labels": c, "distance_mm": 200.0 if c else None}
        for i, c in enumerate(codes)
    ]

    def message(index: int, read: list[str], lag_s: float, recv_after_s: float, distance_mm: float) -> tuple:
        captured = t0 + index / fps + lag_s
        record = {
            "id": index + 1,
            "created_s": captured + 0.01,
            "codes": [{"text": t} for t in read],
            "distance_mm": distance_mm,
            "distance_source": "focus",
            "frame": {"captured_s": captured},
            "timings_ms": {"total": 5.0},
            "live": {"path": "full"},
            "truth": truths[index],
        }
        return captured + recv_after_s, record

    cap = live.Capture(connected_s=t0 - 1.0, spawned_s=t0 - 3.0)
    cap.messages = [
        message(0, [], 0.0, 0.02, 250.0),
        message(2, ["x"], 0.01, 0.05, 202.0),  # x entered at frame 1: first read 0.16 s later
        message(3, ["x"], 0.0, 0.05, 198.0),
        message(4, ["x"], 0.0, 0.05, 250.0),  # x has left: a wrong read
        message(5, [], 0.0, 0.03, 210.0),  # y never read: missed
    ]
    cap.health = {"worker": {"frames_dropped": 1}, "driver": {"delivered": 6}}
    r = live.analyse(cap, truths, fps=fps, recording_duration_s=0.6)
    assert r["clock"] == "frame.captured_s" and r["results_received"] == r["results_live"] == 5
    x, y = r["entries"]
    assert (x["label"], x["enter"], x["exit"], y["label"], y["enter"]) == ("x", 1, 4, "y", 5)
    assert abs(x["time_to_first_result_ms"] - 160.0) < 1e-6 and y["time_to_first_result_ms"] is None
    assert r["codes_missed"] == 1 and r["decoded_wrong"] == 1
    assert abs(x["results_per_s"] - 2 / 0.3) < 1e-9 and x["results_decoded"] == 2
    assert abs(r["latency_ms"]["p50"] - 50.0) < 1e-6 and abs(r["capture_lag_ms_p50_max"][1] - 10.0) < 1e-6
    assert abs(r["frames_scanned_pct"] - 100 * 5 / 6) < 1e-9
    errors = sorted(e["error_pct"] for e in r["distance_errors"] if e["decoded"])
    assert errors == [-1.0, 1.0] and r["distance_error_pct"]["mean_abs"] == 1.0
    assert [m["read"] for m in r["timeline"]] == [[], ["x"], ["x"], ["x"], []]


def test_live_benchmark_end_to_end(tmp_path):
    r = live.run_recording(TINY, 4242, tmp_path / "recordings")
    frames = round(7.0 * TINY.fps)
    assert r["recording"]["frames"] == frames and not r["recording"]["cached"]
    assert r["service"]["env"]["FZASCAN_REPLAY_LOSSLESS"] == "false"
    assert r["results_received"] > 0 and r["results_live"] > 0, r.get("error")
    # the scripted codes were read, by the real service, and nothing else was
    assert [e["label"] for e in r["entries"]] == ["A", "B"]
    assert r["codes_missed"] == 0 and r["decoded_wrong"] == 0 and r["scan_errors"] == 0, r["last_error"]
    for e in r["entries"]:
        assert math.isfinite(e["time_to_first_result_ms"]) and e["time_to_first_result_ms"] > 0
        assert e["results_decoded"] >= 1 and e["decoded_per_s"] > 0
    assert math.isfinite(r["entry_to_first_result_ms_median"])
    for q in ("p50", "p95"):
        assert math.isfinite(r["latency_ms"][q]) and r["latency_ms"][q] > 0
    assert r["latency_ms"]["p95"] >= r["latency_ms"]["p50"]
    assert r["frames_recorded"] == r["frames_delivered"] == frames
    assert 0 < r["frames_scanned_pct"] <= 100
    assert r["frames_dropped"] + r["results_received"] <= frames
    assert r["health_final"]["status"] == "ended"
    rows = r["distance_errors"]
    assert rows and all(math.isfinite(x["error_pct"]) for x in rows)
    assert {x["truth_mm"] for x in rows} <= {220.0, 280.0}
    assert math.isfinite(r["distance_error_pct"]["mean_abs"])
    assert math.isfinite(r["server_cpu_cores"]) and r["server_cpu_cores"] > 0
    assert r["scan_ms_median"]["total"] > 0
    # the second time the recording comes from the cache
    assert live.make_recording(TINY, 4242, tmp_path / "recordings")[1]["cached"]
    # JSON and the suite's report take it
    results = {"machine": machine(), "seed": 1, "quick": True, "wall_s": 1.0}
    results["live"] = json.loads(json.dumps({"recordings": {"tiny": r}}))
    text = report(results)
    assert (
        "## Live scanning, end to end" in text
        and "| tiny: codes missed / decoded wrong (scan errors) | 0 / 0 (0) |" in text
        and f"**tiny** (512x512, {frames} frames at 15 fps, 12-bit)" in text
        and "| tiny: frames of the 15 fps stream scanned (dropped) |" in text
    )
