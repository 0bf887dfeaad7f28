"""The live benchmark's recordings: scripted scenes of the simulator, rendered once without
noise per distinct scene and written frame by frame with noise of each frame's own.

:data:`SCRIPT` (and the quick run's :data:`QUICK_SCRIPT`) is a sequence of :class:`Segment`;
a :class:`RecordingSpec` says which camera and symbol size play it; :func:`make_recording`
writes (or finds in its cache) the recording ``fzascan serve --driver replay`` reads, every
frame's truth carrying ``frame_index`` and ``t_s``. :func:`make_two_code_recording` is the one
with two codes side by side at two depths.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fzascan.bench.common import NOISE
from fzascan.drivers.frame_files import write_frame
from fzascan.drivers.recording import FORMAT, MANIFEST, read_recording
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.sim import Scene, SceneObject, qr_scene, render_clean

GENERATOR_VERSION = 1  # bump when the frames a spec makes change: the cache key includes it
SNR_DB = 25.0  # bench.core's NOISE: Gaussian at 25 dB against the fringe signal, 12-bit
BITS = 12  # the ADC of a recording unless its spec says otherwise
EXPOSURE = 0.9  # quantize's default: full scale at 90 % of the code range


@dataclasses.dataclass(frozen=True)
class Segment:
    """A stretch of the script: ``code`` None is a blank scene; a code moves linearly from
    ``z_start_mm`` to ``z_end_mm``."""

    duration_s: float
    code: str | None = None
    z_start_mm: float = 0.0
    z_end_mm: float | None = None
    version: int = 3

    @property
    def moving(self) -> bool:
        return self.code is not None and self.z_end_mm is not None and self.z_end_mm != self.z_start_mm


SCRIPT: tuple[Segment, ...] = (
    Segment(1.0),
    Segment(1.5, "A", 200.0, version=3),
    Segment(1.5, "A", 200.0, 300.0, version=3),
    Segment(0.5),
    Segment(1.5, "B", 320.0, version=2),
    Segment(1.5, "C", 160.0, version=4),
)


@dataclasses.dataclass(frozen=True)
class RecordingSpec:
    """A recording: the camera preset, the symbols' side, the frame files' kind, the script,
    the frame rate and the ADC's bits (8: ``uint8`` frames, which the replay delivers as
    ``Mono8``, and the manifest's camera says ``bit_depth`` 8; more: ``uint16``, ``Mono16``)."""

    name: str
    camera: str
    side_mm: float
    file_suffix: str  # ".png" or ".npy"
    segments: tuple[Segment, ...] = SCRIPT
    fps: float = 30.0
    move_step_frames: int = 1  # a moving code is rendered anew every this many frames
    bits: int = BITS

    def __post_init__(self) -> None:
        if not 1 <= self.bits <= 16:
            raise ValueError(f"a recording's ADC has 1..16 bits, got {self.bits}")

    def key(self, seed: int) -> str:
        # the ADC's bits come in with the fields (a 12-bit spec keys as before they were one)
        spec = {**dataclasses.asdict(self), "seed": seed, "snr_db": SNR_DB, "generator": GENERATOR_VERSION}
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]


#: The quick run's script: every event of :data:`SCRIPT` (the blank lead-in, a code entering,
#: moving 200 -> 300 mm at the same speed, leaving, a code replaced by another), the codes
#: staying 1 s instead of 1.5 s (6 s, 180 frames): enough for several results of each at
#: camera rate, and a quarter less to replay, and to render on the full sensor.
QUICK_SCRIPT: tuple[Segment, ...] = (
    Segment(1.0),
    Segment(1.0, "A", 200.0, version=3),
    Segment(1.5, "A", 200.0, 300.0, version=3),
    Segment(0.5),
    Segment(1.0, "B", 320.0, version=2),
    Segment(1.0, "C", 160.0, version=4),
)

SPECS = {
    "paper-sim": RecordingSpec("paper-sim", "paper-sim", 200.0, ".png"),
    # a full-sensor render costs ~1-2 s here: the moving code steps every 9 frames (0.3 s, ~17 mm)
    "dfm": RecordingSpec("dfm", "dfm37ux178", 180.0, ".npy", move_step_frames=9),
    # the camera's 8-bit rate: 60 fps of uint8 frames (6.3 MB each), the same scenes and noise
    # quantised to 8 bits; the moving code steps every 18 frames (0.3 s, as the dfm's)
    "dfm-60": RecordingSpec("dfm-60", "dfm37ux178", 180.0, ".npy", fps=60.0, move_step_frames=18, bits=8),
}

#: The recordings of a quick run: the DFM at its 8-bit 60 fps only (the open target; the
#: 30 fps 12-bit DFM is in the full run), so the quick run replays no more than before.
QUICK_RECORDINGS = ("paper-sim", "dfm-60")
#: A full run replays paper-sim this many times (each with a seed of its own), the others once.
FULL_PAPER_SIM_REPEATS = 3


def specs(quick: bool) -> dict[str, RecordingSpec]:
    """The recordings of a run: :data:`SPECS`; in a quick one :data:`QUICK_RECORDINGS` with
    :data:`QUICK_SCRIPT`."""
    if not quick:
        return SPECS
    return {name: spec_of(name, True) for name in QUICK_RECORDINGS}


def spec_of(name: str, quick: bool) -> RecordingSpec:
    """The recording ``name`` of :data:`SPECS` on a quick run's script or on the full one."""
    return dataclasses.replace(SPECS[name], segments=QUICK_SCRIPT) if quick else SPECS[name]


def payload_of(code: str, seed: int) -> str:
    return f"LIVE-{code}-{seed}"


# -- recordings ------------------------------------------------------------------------------
def noisy_frame(
    clean_adu: npt.NDArray[np.float32], sigma_adu: float, rng: np.random.Generator, *, bits: int = BITS
) -> np.ndarray:
    """``quantize(gaussian_noise(clean))`` in ADU: ``clip(rint(clean + sigma N(0, 1)), 0, 2^bits - 1)``,
    as ``uint8`` for an ADC of 8 bits or fewer, else ``uint16``."""
    noise = rng.standard_normal(clean_adu.shape, dtype=np.float32)
    noise *= np.float32(sigma_adu)
    noise += clean_adu
    np.rint(noise, out=noise)
    np.clip(noise, 0.0, float(2**bits - 1), out=noise)
    return noise.astype(np.uint8 if bits <= 8 else np.uint16)


def clean_adu(
    camera: str, payload: str, z_mm: float, *, version: int, side_mm: float, bits: int = BITS
) -> tuple[np.ndarray, float]:
    """The noise-free frame in ADU and the noise sigma in ADU, as ``gaussian_noise`` at
    :data:`SNR_DB` followed by ``quantize`` to ``bits`` would make them (full scale: the clean
    maximum, at :data:`EXPOSURE` of ``2^bits - 1``; the sigma is the same share of it at any bits)."""
    scene = qr_scene(payload, z_mm, version=version, side_mm=side_mm, camera=camera, effects=NOISE, seed=0)
    frame, _ = render_clean(scene)
    full = float(np.max(frame))
    scale = EXPOSURE * (2**bits - 1) / full
    sigma = math.sqrt(float(np.var(frame)) / 10.0 ** (SNR_DB / 10.0))
    return (frame * scale).astype(np.float32), sigma * scale


def plan(spec: RecordingSpec) -> list[dict[str, Any]]:
    """One entry per frame: time, segment, code and the distance its render shows."""
    frames: list[dict[str, Any]] = []
    for s_index, seg in enumerate(spec.segments):
        n = round(seg.duration_s * spec.fps)
        for j in range(n):
            z: float | None = None
            if seg.code is not None:
                z = seg.z_start_mm
                if seg.moving and seg.z_end_mm is not None and n > 1:
                    shown = spec.move_step_frames * (j // spec.move_step_frames)
                    z = seg.z_start_mm + (seg.z_end_mm - seg.z_start_mm) * shown / (n - 1)
            i = len(frames)
            frames.append(
                {"index": i, "t_s": i / spec.fps, "segment": s_index, "code": seg.code, "z_mm": z, "seg": seg}
            )
    return frames


def make_recording(spec: RecordingSpec, seed: int, cache_dir: Path) -> tuple[Path, dict[str, Any]]:
    """The recording of ``spec`` and ``seed`` (made, or found in ``cache_dir``) and how it was made."""
    dest = cache_dir / f"{spec.name}-{seed}-{spec.key(seed)}"
    if (dest / MANIFEST).exists() and (dest / "script.json").exists():
        with contextlib.suppress(ValueError, OSError):
            read_recording(dest)
            info = json.loads((dest / "script.json").read_text())
            info["cached"] = True
            return dest, info
    t0 = time.perf_counter()
    partial = dest.with_name(dest.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    frames = plan(spec)
    renders: dict[tuple[str, float], tuple[np.ndarray, float]] = {}
    for f in frames:
        if f["code"] is not None and (f["code"], f["z_mm"]) not in renders:
            renders[(f["code"], f["z_mm"])] = clean_adu(
                spec.camera,
                payload_of(f["code"], seed),
                f["z_mm"],
                version=f["seg"].version,
                side_mm=spec.side_mm,
                bits=spec.bits,
            )
    render_s = time.perf_counter() - t0
    first = next(iter(renders.values()))
    blank = (np.full_like(first[0], float(np.mean(first[0]))), first[1])

    def write(f: dict[str, Any]) -> str:
        # each frame's noise from its own generator (seed, index): the same bits in any order,
        # and numpy fills the arrays without the GIL, so frames are made on every core
        adu, sigma = blank if f["code"] is None else renders[(f["code"], f["z_mm"])]
        name = f"{f['index']:06d}{spec.file_suffix}"
        rng = np.random.default_rng([seed, f["index"]])
        write_frame(partial / name, noisy_frame(adu, sigma, rng, bits=spec.bits))
        return name

    with concurrent.futures.ThreadPoolExecutor(max(1, len(os.sched_getaffinity(0)))) as pool:
        names = list(pool.map(write, frames))
    entries = []
    for f, name in zip(frames, names, strict=True):
        code = f["code"]
        truth = {
            "frame_index": f["index"],
            "t_s": f["t_s"],
            "segment": f["segment"],
            "codes": [] if code is None else [payload_of(code, seed)],
            "labels": [] if code is None else [code],
            "distance_mm": f["z_mm"],
            "distances_mm": [] if code is None else [f["z_mm"]],
        }
        entries.append({"file": name, "timestamp_s": f["t_s"], "truth": truth})
    # the camera as it ran: an 8-bit recording's ADC says 8 bits
    camera = dataclasses.replace(PRESETS[spec.camera], bit_depth=spec.bits)
    manifest = {"format": FORMAT, "camera": camera.to_dict(), "frames": entries}
    (partial / MANIFEST).write_text(json.dumps(manifest, indent=1))
    info = {
        "spec": {**dataclasses.asdict(spec), "snr_db": SNR_DB},
        "seed": seed,
        "frames": len(entries),
        "duration_s": len(entries) / spec.fps,
        "shape": list(camera.shape),
        "distinct_renders": len(renders),
        "render_s": render_s,
        "generate_s": time.perf_counter() - t0,
        "bytes": sum(p.stat().st_size for p in partial.iterdir()),
    }
    (partial / "script.json").write_text(json.dumps(info, indent=1))
    shutil.rmtree(dest, ignore_errors=True)
    partial.rename(dest)
    read_recording(dest)  # the replay's own reader accepts it
    return dest, {**info, "cached": False}


# -- several codes at several depths ---------------------------------------------------------
#: The two-code recording: two 120 mm codes side by side (their centres 140 mm apart), the near
#: one on the left; a blank scene, both codes, a blank scene, at 30 fps.
TWO_CODES_MM = (180.0, 300.0)
TWO_CODES_SIDE_MM = 120.0
TWO_CODES_SCRIPT_S = (1.0, 10.0, 0.5)  # blank, both codes, blank
TWO_CODES_FPS = 30.0


def two_code_scene(seed: int) -> Scene:
    """The two codes' scene (payloads of this seed; the noise is added per frame)."""
    (near, far), side = TWO_CODES_MM, TWO_CODES_SIDE_MM
    objects = (
        SceneObject("qr", near, side, (-70.0, 0.0), payload=payload_of("NEAR", seed), version=2),
        SceneObject("qr", far, side, (70.0, 5.0), payload=payload_of("FAR", seed), version=2, ecc="Q"),
    )
    return Scene(PRESETS["paper-sim"], objects, tuple(NOISE), 0)


def make_two_code_recording(seed: int, cache_dir: Path) -> tuple[Path, dict[str, Any]]:
    """The two-code recording of ``seed`` (made, or found in ``cache_dir``): one clean render,
    every frame with noise of its own as :func:`make_recording` adds it (PNG frames)."""
    spec = {
        "codes_mm": TWO_CODES_MM,
        "side_mm": TWO_CODES_SIDE_MM,
        "script_s": TWO_CODES_SCRIPT_S,
        "fps": TWO_CODES_FPS,
        "seed": seed,
        "snr_db": SNR_DB,
        "bits": BITS,
        "generator": GENERATOR_VERSION,
    }
    key = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]
    dest = cache_dir / f"two-codes-{seed}-{key}"
    if (dest / MANIFEST).exists() and (dest / "script.json").exists():
        with contextlib.suppress(ValueError, OSError):
            read_recording(dest)
            return dest, {**json.loads((dest / "script.json").read_text()), "cached": True}
    t0 = time.perf_counter()
    partial = dest.with_name(dest.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    scene = two_code_scene(seed)
    clean, _ = render_clean(scene)
    scale = EXPOSURE * (2**BITS - 1) / float(np.max(clean))
    sigma = math.sqrt(float(np.var(clean)) / 10.0 ** (SNR_DB / 10.0)) * scale
    adu = (clean * scale).astype(np.float32)
    blank = np.full_like(adu, float(np.mean(adu)))
    payloads = [str(o.payload) for o in scene.objects]
    blank_s, codes_s, _ = TWO_CODES_SCRIPT_S
    n = round(sum(TWO_CODES_SCRIPT_S) * TWO_CODES_FPS)
    entries = []
    for i in range(n):
        t_s = i / TWO_CODES_FPS
        shown = blank_s <= t_s < blank_s + codes_s
        name = f"{i:06d}.png"
        write_frame(
            partial / name, noisy_frame(adu if shown else blank, sigma, np.random.default_rng([seed, i]))
        )
        truth = {
            "frame_index": i,
            "t_s": t_s,
            "codes": payloads if shown else [],
            "labels": ["NEAR", "FAR"] if shown else [],
            "distance_mm": min(TWO_CODES_MM) if shown else None,  # the frame's: the nearest code's
            "distances_mm": list(TWO_CODES_MM) if shown else [],
        }
        entries.append({"file": name, "timestamp_s": t_s, "truth": truth})
    camera = PRESETS["paper-sim"]
    manifest = {"format": FORMAT, "camera": camera.to_dict(), "frames": entries}
    (partial / MANIFEST).write_text(json.dumps(manifest, indent=1))
    info = {"spec": spec, "frames": n, "duration_s": n / TWO_CODES_FPS, "shape": list(camera.shape)}
    info["generate_s"] = time.perf_counter() - t0
    (partial / "script.json").write_text(json.dumps(info, indent=1))
    shutil.rmtree(dest, ignore_errors=True)
    partial.rename(dest)
    read_recording(dest)
    return dest, {**info, "cached": False}
