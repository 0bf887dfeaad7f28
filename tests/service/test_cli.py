import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fzascan.cli import main
from fzascan.drivers.frame_files import write_frame
from tests.conftest import qr_frame
from tests.skips import require_aravis

SAMPLE = Path(__file__).resolve().parents[2] / "service" / "samples" / "paper-sim-qr.png"


def test_sample_frame_decodes_through_the_console_script():
    # the README's main command, as a user runs it
    out = subprocess.run(
        [sys.executable, "-m", "fzascan.cli", "scan", str(SAMPLE), "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    record = json.loads(out.stdout)
    assert [c["text"] for c in record["codes"]] == ["fzascan sample v3-M 230mm"]
    assert record["file"] == str(SAMPLE)
    assert abs(record["distance_mm"] - 230.0) < 7.0
    assert record["focus"]["strategy"] == "fast" and record["focus"]["planes_evaluated"] <= 16
    assert {"focus", "admm", "decode", "total"} <= set(record["timings_ms"])


def test_bad_inputs_are_one_line_errors_and_the_rest_is_scanned(tmp_path, capsys):
    good = tmp_path / "good.png"
    write_frame(good, qr_frame(200.0, 2, "M", "second"))
    (tmp_path / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n....")
    np.save(tmp_path / "nan.npy", np.full((16, 16), np.nan))
    rc = main(["scan", str(tmp_path / "corrupt.png"), str(tmp_path / "nan.npy"), str(good), "--json"])
    captured = capsys.readouterr()
    assert rc == 2
    errors = captured.err.strip().splitlines()
    assert len(errors) == 2 and "corrupt.png: cannot decode" in errors[0] and "nan.npy" in errors[1]
    assert "Traceback" not in captured.err
    records = [json.loads(line) for line in captured.out.strip().splitlines()]
    assert [r["codes"][0]["text"] for r in records] == ["second"]


def test_frame_without_code_is_a_normal_result(tmp_path, capsys):
    write_frame(tmp_path / "flat.png", np.full((64, 64), 100))
    assert main(["scan", str(tmp_path / "flat.png"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["codes"] == []


def test_save_dir_and_options(tmp_path, capsys):
    rc = main(
        [
            "scan",
            str(SAMPLE),
            "--focus",
            "sweep",
            "--iterations",
            "5",
            "--z-range-mm",
            "150",
            "350",
            "--save-dir",
            str(tmp_path),
        ]
    )
    assert rc == 0
    assert "paper-sim-qr.png" in capsys.readouterr().out
    for name in ("backprop", "recon", "focus"):
        assert (tmp_path / f"paper-sim-qr.{name}.png").stat().st_size > 1000


def test_the_distance_fit_and_the_cross_check_can_be_left_out(capsys):
    """What accuracy costs in time: without the shadow fit the distance is the focus
    search's, without the cross-check no other decoder is asked."""
    assert main(["scan", str(SAMPLE), "--json"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert main(["scan", str(SAMPLE), "--json", "--no-distance-fit", "--no-cross-check"]) == 0
    fast = json.loads(capsys.readouterr().out)
    assert [c["text"] for c in fast["codes"]] == [c["text"] for c in full["codes"]]
    assert full["distance_source"] == "refined" and "refine" in full["timings_ms"]
    assert fast["distance_source"] == "focus" and "refine" not in fast["timings_ms"]
    assert fast["distance_mm"] == pytest.approx(full["focus"]["distance_mm"])
    assert full["codes"][0]["confirmed_by"] and fast["codes"][0]["confirmed_by"] == []


def test_camera_json_file(tmp_path, capsys):
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5}))
    assert main(["scan", str(SAMPLE), "--camera", str(cam), "--json"]) == 0
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert main(["scan", str(SAMPLE), "--camera", str(bad)]) == 2
    assert main(["scan", str(SAMPLE), "--camera", "no-such-preset"]) == 2
    assert main(["scan", str(SAMPLE), "--decoders", "zbar,nope"]) == 2
    err = capsys.readouterr().err
    assert "invalid camera description" in err and "unknown decoder" in err


def test_simulate_writes_a_frame_and_truth(tmp_path):
    scene = tmp_path / "scene.json"
    scene.write_text(
        json.dumps(
            {
                "objects": [
                    {
                        "kind": "qr",
                        "payload": "S",
                        "version": 1,
                        "ecc": "L",
                        "side_mm": 150,
                        "distance_mm": 200,
                    }
                ],
                "effects": [{"name": "quantize", "bits": 12}],
            }
        )
    )
    out, truth = tmp_path / "f.png", tmp_path / "t.json"
    assert main(["simulate", str(scene), "-o", str(out), "--truth", str(truth)]) == 0
    meta = json.loads(truth.read_text())
    assert meta["codes"] == ["S"] and meta["distances_mm"] == [200.0]
    assert main(["scan", str(out), "--json"]) == 0
    scene.write_text(json.dumps({"objects": [], "effects": []}))
    assert main(["simulate", str(scene), "-o", str(out)]) == 2


def test_usage_errors_exit_2():
    with pytest.raises(SystemExit) as exc:
        main(["scan"])
    assert exc.value.code == 2


def test_record_sim_sweep_writes_a_recording_that_scans(tmp_path):
    from fzascan.drivers.recording import read_recording

    scene = tmp_path / "scene.json"
    scene.write_text(
        json.dumps(
            {
                "objects": [
                    {
                        "kind": "qr",
                        "payload": "REC",
                        "version": 2,
                        "ecc": "M",
                        "side_mm": 200,
                        "distance_mm": 250,
                    }
                ],
                "effects": [{"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12}],
                "seed": 5,
            }
        )
    )
    out = tmp_path / "rec"
    argv = ["record", "--driver", "sim", "--scene", str(scene), "--frames", "3", "--out", str(out)]
    assert main([*argv, "--sweep-distance", "180", "300", "--vary-payload"]) == 0
    rec = read_recording(out)
    assert [f.truth["distance_mm"] for f in rec.frames] == [180.0, 240.0, 300.0]
    assert [f.truth["codes"] for f in rec.frames] == [["REC #0"], ["REC #1"], ["REC #2"]]
    frame = rec.read(1)
    assert frame.dtype == np.uint16 and frame.max() <= 4095
    assert main(["scan", str(out / rec.frames[1].file), "--json"]) == 0
    assert main(argv) == 2  # the directory is not empty any more


def test_record_shows_progress_as_plain_lines_when_piped(tmp_path):
    scene = tmp_path / "scene.json"
    scene.write_text(
        json.dumps(
            {
                "camera": "paper-sim",
                "objects": [{"kind": "qr", "payload": "P", "side_mm": 200, "distance_mm": 250}],
                "effects": [{"name": "quantize", "bits": 12}],
            }
        )
    )
    rec = str(tmp_path / "rec")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "fzascan.cli",
            "record",
            "--scene",
            str(scene),
            "--frames",
            "3",
            "--out",
            rec,
        ],
        capture_output=True,  # stdout and stderr are pipes, not a terminal: no bar
        text=True,
        check=True,
    )
    assert out.stderr.splitlines() == [f"fzascan record: {i}/3 frames" for i in (1, 2, 3)]
    assert "\r" not in out.stderr
    assert out.stdout == f"{rec}: 3 frames\n"


def test_record_needs_quantized_frames(tmp_path, capsys):
    scene = tmp_path / "scene.json"
    scene.write_text(
        json.dumps({"objects": [{"kind": "qr", "payload": "R", "side_mm": 200, "distance_mm": 250}]})
    )
    assert main(["record", "--scene", str(scene), "--frames", "1", "--out", str(tmp_path / "r")]) == 2
    assert "quantize" in capsys.readouterr().err


def test_cli_on_every_hard_frame(tmp_path, capsys):
    from tests.pipeline.test_scan import DEGENERATE

    hard = dict(DEGENERATE)
    hard["nan"] = np.full((32, 32), np.nan)
    hard["inf"] = np.where(np.eye(16) > 0, np.inf, 1.0)
    hard["cube"] = np.zeros((4, 4, 3))
    codes = {}
    for name, frame in hard.items():
        path = tmp_path / f"{name}.npy"
        np.save(path, frame)
        rc = codes[name] = main(["scan", str(path), "--json"])
        out, err = capsys.readouterr()
        assert "Traceback" not in err
        if rc == 0:
            record = json.loads(out)
            assert "NaN" not in out and "Infinity" not in out, name
            assert record["codes"] == [] and np.isfinite(record["distance_mm"])
        else:
            assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1, name
            assert err.startswith(f"fzascan: {path}: "), err
    assert {n for n, rc in codes.items() if rc == 2} == {"nan", "inf", "cube"}


def test_record_from_the_fake_aravis_camera_replays(tmp_path, capsys):
    require_aravis()
    from fzascan.drivers.recording import read_recording
    from fzascan.drivers.replay import ReplayDriver

    out = tmp_path / "fake"
    rc = main(
        [
            "record",
            "--driver",
            "aravis",
            "--device",
            "Fake_1",
            "--frames",
            "10",
            "--exposure-us",
            "3000",
            "--out",
            str(out),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    rec = read_recording(out)
    assert len(rec) == 10 and rec.camera.pitch_mm == 0.0024
    printed = capsys.readouterr()
    assert printed.out.startswith(f"{out}: 10 frames (0 skipped) from ")
    assert printed.err.splitlines()[-1] == "fzascan record: 10/10 frames, 0 skipped"
    with ReplayDriver(out, fps=0) as d:
        d.start()
        assert [d.read(1.0).pixels.shape for _ in range(10)] == [rec.read(0).shape] * 10


def test_record_errors_are_one_line(tmp_path, capsys):
    assert main(["record", "--driver", "replay", "--frames", "2", "--out", str(tmp_path / "x")]) == 2
    assert (
        main(["record", "--driver", "replay", "--device", str(tmp_path), "--out", str(tmp_path / "y")]) == 2
    )
    assert main(["record", "--driver", "sim", "--out", str(tmp_path / "z")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 3 and "needs --device" in err[0] and "not a recording" in err[1] and "--scene" in err[2]
    )


def test_devices_lists_the_fake_camera_only_when_asked(capsys):
    require_aravis()
    assert main(["devices", "--fake"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert {"driver": "aravis", "id": "Fake_1"}.items() <= lines[0].items()


def test_serve_refuses_invalid_settings_naming_them(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("FZASCAN_SOURCE", raising=False)
    assert main(["serve", "--driver", "replay"]) == 2
    assert "FZASCAN_SOURCE" in capsys.readouterr().err
    rec = Path(__file__).resolve().parents[2] / "service" / "samples" / "recording"
    assert main(["serve", "--source", str(rec), "--host", "0.0.0.0"]) == 2
    assert "FZASCAN_TOKEN" in capsys.readouterr().err
    monkeypatch.setenv("FZASCAN_ADMM_ITERATIONS", "-3")
    assert main(["serve", "--source", str(rec)]) == 2
    assert "admm_iterations" in capsys.readouterr().err
    monkeypatch.delenv("FZASCAN_ADMM_ITERATIONS")
    monkeypatch.setenv("FZASCAN_DECODERS", "zbar,bogus")
    assert main(["serve", "--source", str(rec)]) == 2
    assert "unknown decoder" in capsys.readouterr().err


def test_calibrate_writes_a_camera_that_scan_accepts(tmp_path, capsys):
    from fzascan.pipeline.sim import qr_scene, render

    effects = [{"name": "mask_misalignment", "distance_error": 0.02}, {"name": "quantize", "bits": 12}]
    specs = []
    for z in (170, 230, 310):
        frame, _ = render(qr_scene("C", float(z), version=2, effects=effects, seed=z))
        write_frame(tmp_path / f"f{z}.png", frame)
        specs.append(f"{tmp_path / f'f{z}.png'}:{z}")
    out = tmp_path / "cam.json"
    assert main(["calibrate", *specs, "-o", str(out)]) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert captured.err.splitlines() == [f"fzascan calibrate: {i}/3 frames" for i in (1, 2, 3)]
    assert report["mask_distance_mm"] == pytest.approx(2.55, rel=0.01)
    assert json.loads(out.read_text())["mask_distance_mm"] == pytest.approx(report["mask_distance_mm"])
    after, before = report["relative_distance_errors_after"], report["relative_distance_errors_before"]
    assert sum(after) / 3 < sum(before) / 3 and sum(after) / 3 < 0.015
    assert main(["scan", str(tmp_path / "f230.png"), "--camera", str(out), "--json"]) == 0
    assert abs(json.loads(capsys.readouterr().out)["distance_mm"] - 230) / 230 < 0.03
    assert main(["calibrate", str(tmp_path / "f230.png"), "-o", str(out)]) == 2
    assert "FILE:DISTANCE_MM" in capsys.readouterr().err
