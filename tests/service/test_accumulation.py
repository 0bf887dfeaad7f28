"""Frame accumulation in the worker: a still code is averaged, a moved code restarts it."""

import dataclasses

import numpy as np

from fzascan.drivers.base import Frame
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions
from fzascan.pipeline.sim import qr_scene, render
from fzascan.service.results import Journal
from fzascan.service.worker import Worker, WorkerOptions

EFFECTS = [{"name": "gaussian_noise", "snr_db": 10}, {"name": "quantize", "bits": 12}]


class NoDriver:
    """The worker's capture side is not started here: frames go to ``process`` directly."""

    camera_id = "test"


def frame(seq: int, payload: str, center=(0.0, 0.0)) -> Frame:
    scene = qr_scene(payload, 250.0, version=2, effects=EFFECTS, seed=seq)
    scene = dataclasses.replace(scene, objects=(dataclasses.replace(scene.objects[0], center_mm=center),))
    pixels = render(scene)[0].astype(np.uint16)
    return Frame(pixels, seq, float(seq), "test", "Mono16")


def test_still_frames_are_averaged_and_motion_restarts(tmp_path):
    published = []
    worker = Worker(
        driver=NoDriver(),  # type: ignore[arg-type]
        camera=PRESETS["paper-sim"],
        scan_options=ScanOptions(keep_images=False, confirm=False),
        journal=Journal(tmp_path / "j.sqlite3"),
        publish=published.append,
        worker_options=WorkerOptions(accumulate_frames=3),
    )
    frames = [frame(i, "STILL") for i in range(4)] + [frame(4, "MOVED", center=(3.0, 0.0))]
    records = [worker.process(f) for f in frames]
    live = [r["live"] for r in records]
    assert [x["accumulated_frames"] for x in live] == [1, 2, 3, 3, 1]
    assert [x["accumulation_reset"] for x in live] == [None, None, None, None, "motion"]
    assert all(x["motion"] < 1.5 for x in live[1:4]) and live[4]["motion"] > 1.5
    assert [c["text"] for c in records[3]["codes"]] == ["STILL"]
    assert [c["text"] for c in records[4]["codes"]] == ["MOVED"]
    # the averaged frame is less noisy: its estimated SNR is higher than the first frame's
    assert records[3]["quality"]["noise"]["snr_db"] > records[0]["quality"]["noise"]["snr_db"] + 3.0
