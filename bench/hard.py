"""Hard scenes: recognition and per-code distance error where the paper's frames
are easy.

    .venv/bin/python -m fzascan.bench.hard [--quick] [--out DIR] [--seed N] [--kind NAME ...]

One row per scene kind, on frames of this benchmark's own seeds (``--seed``, default 1601,
used nowhere else), every frame through :func:`pipeline.scan.scan` with default options:

mismatched-mask   the binary zone plate with a finite 4.5 mm aperture, 8-bit, 20 dB against
                  the fringe signal, scanned with the ``paper-sim`` (Gabor) camera model;
                  200 mm codes, QR v1-6, 150-350 mm (32 frames; quick 4)
low-light         ``bench.realistic``'s optics (binary mask, 440-700 nm, monitor pixels,
                  ambient light, true d 2 % longer than the model's, mask 50 um off centre,
                  12-bit) at 5e4 photons full scale, scanned with the "aware" camera model
                  (mask and band known, nominal d); one frame (32; quick 4); ``bench.lowlight``
                  says, for the same frames, where each lost one is lost
low-light-acc4    the same scenes, the mean of four frames as the service's accumulator
                  (``pipeline.accumulate.FrameAccumulator``, 4 frames) gives it
two-codes         two 120 mm codes (QR v1-3) side by side at 160-340 mm, one at least 25 %
                  farther (32 frames; quick 4): recognition and distance per code
rotation          codes turned in their plane by 0, 30, 45, 90, 135, 200, 270, 315 degrees
tilt-10/20/30     codes tilted about an in-plane axis at a random angle (centres at 200-350 mm)
partial-view      codes shifted so that 5 / 15 / 25 % of their width (quiet zone included)
                  is outside the field of view (the truth's ``in_view_fraction``)
motion-1/1.5/2    codes moving 1, 1.5 or 2 modules during the exposure, in a random direction
screen-5/20/50/100  a phone's code on its self-lit screen (the ``screen`` effect: pixel grid,
                  black level, the room's light at the code's full-brightness signal) at 5, 20,
                  50 or 100 % of the backlight's brightness
screen-glare-5/10/15  the same at 50 % with a lamp's glare spot over 5, 10 or 15 % of the
                  code (peak as bright as the screen's full white, at a random place on it)
screen-tilt       the same at 50 %, the phone tilted by 20-30 degrees about a random axis

Rows from ``rotation`` on are the paper's conditions (Gabor plate, 25 dB, 12-bit, 200 mm
codes, QR v1-6, 150-350 mm) plus that one effect, so the row shows what the effect costs.

The screen rows are a phone held at a kiosk: 50 mm codes (quiet zone included) of QR v1-4 at
100-150 mm, a Gabor plate, 12-bit. The field of view there is 200-300 mm wide, so the phone
is in it whole, and the scan's distance search starts at 100 mm; farther, a 50 mm code's
modules shrink below the two sensor pixels or so the reconstruction resolves (a v4 at
160 mm already fails without any effect). The noise is the sensor's shot noise, its photon
budget set for the room with the screen at full brightness (the exposure fixed there): the
paper's 25 dB against the fringe signal of that frame (rendered per scene on the worker), so
a dimmer screen gives fewer photons over the same room light and the 100 % row is the paper's
condition.

A code's distance is its own where the scan measured the frame per code
(``ScanResult.code_depths``), otherwise the frame's; a code that is not decoded is scored with the frame's distance too (what a client
is told), so the distance error is per code over every code of the row. Wrong codes (a text
that is not in the frame) are counted. Time per frame is the scan's ``timings_ms.total``. The last
column decodes each frame's ideal pinhole image (the render's noise-free truth, with the
scene's pose, motion and view): the most a reconstruction could give, so a row below it
names the pipeline and a row at it the scene itself.
Prints a table (with the issue's targets) and writes ``results.json``.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import json
import math
import statistics
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from fzascan.pipeline.accumulate import FrameAccumulator
from fzascan.pipeline.decode import decode
from fzascan.pipeline.optics import PRESETS, CameraModel
from fzascan.pipeline.scan import ScanOptions, ScanResult, scan
from fzascan.pipeline.sim import EFFECTS, Scene, SceneObject, render

from . import realistic
from .common import NOISE, machine, percent
from .registry import Context, Protocol

MISMATCHED: list[dict[str, Any]] = [
    {"name": "binary_mask"},
    {"name": "finite_aperture", "radius_mm": 4.5},
    {"name": "gaussian_noise", "snr_db": 20},
    {"name": "quantize", "bits": 8},
]
ROTATIONS_DEG = (0.0, 30.0, 45.0, 90.0, 135.0, 200.0, 270.0, 315.0)
TILTS_DEG = (10.0, 20.0, 30.0)
OUTSIDE_FRACTIONS = (0.05, 0.15, 0.25)
MOTION_MODULES = (1.0, 1.5, 2.0)
ACCUMULATED_FRAMES = 4
SCREEN_BRIGHTNESS = (0.05, 0.2, 0.5, 1.0)
SCREEN_GLARE_AREAS = (0.05, 0.10, 0.15)
#: The glare rows' and the tilt row's brightness.
SCREEN_DIM = 0.5
SCREEN_TILT_DEG = (20.0, 30.0)
#: A phone's code at a kiosk: its width (quiet zone included), versions and distances.
SCREEN_SIDE_MM = 50.0
SCREEN_VERSIONS = (1, 2, 3, 4)
SCREEN_Z_RANGE_MM = (100, 150)
#: The fringe signal against the shot noise of the frame with the screen at full brightness.
SCREEN_SNR_AT_FULL_DB = 25.0
#: The glare spot's peak, relative to the screen's full-brightness white, and how far its
#: centre may be from the code's, per axis in code widths.
SCREEN_GLARE_INTENSITY = 1.0
SCREEN_GLARE_REACH = 0.25
#: Tilted 200 mm codes from 200 mm on: nearer, a 30 degree tilt brings the near edge so close
#: that it leaves the field of view (which is the partial-view row's effect, not this one's)
TILT_Z_RANGE_MM = (200, 350)

TARGETS = {
    "mismatched-mask": ">= 99 %, <= 1 %",
    "low-light": ">= 90 %, <= 3 %",
    "low-light-acc4": ">= 99 %",
    "two-codes": ">= 98 % per code, <= 1 % mean",
    "rotation": ">= 99 %",
    "tilt": ">= 95 % (up to 30 deg)",
    "partial-view": "(none set)",
    "motion": ">= 90 % (2 modules)",
    "screen": ">= 98 % (brightness >= 20 %)",
    "screen-glare": ">= 90 % (glare <= 10 %)",
    "screen-tilt": "(none set)",
}


@dataclasses.dataclass(frozen=True)
class FrameSpec:
    """A frame to render and scan (on the engine's workers: parameters, not pixels): the
    scene, the camera model to scan it with, the codes in it and their distances, and how
    many frames the service's accumulator averages (1: one frame)."""

    kind: str
    scene: Scene
    camera: CameraModel
    codes: tuple[tuple[str, float], ...]
    detail: dict[str, Any]
    accumulate: int = 1
    #: where set, the scene's ``shot_noise`` photons are set on the worker so that its frame with
    #: the screen at full brightness and no glare is at this ratio (dB) to the fringe signal
    photons_at_full_db: float | None = None


def _payload(tag: str, i: int, rng: np.random.Generator) -> str:
    return f"H{tag}{i:02d}-{int(rng.integers(10_000)):04d}"  # alphanumeric: fits a version 1-H


def _one_code(
    tag: str,
    i: int,
    *,
    rng: np.random.Generator,
    effects: list[dict[str, Any]],
    seed: int,
    z_range_mm: tuple[int, int] = (150, 350),
    **pose: Any,
) -> tuple[Scene, str, float]:
    version = 1 + i % 6
    ecc = "LMQH"[(i // 6) % 4]
    z = float(rng.integers(z_range_mm[0], z_range_mm[1] + 1))
    payload = _payload(tag, i, rng)
    obj = SceneObject(
        kind="qr", distance_mm=z, side_mm=200.0, payload=payload, version=version, ecc=ecc, **pose
    )
    return Scene(camera=PRESETS["paper-sim"], objects=(obj,), effects=tuple(effects), seed=seed), payload, z


def _frame(
    kind: str, scene: Scene, camera: CameraModel, *, codes: list[tuple[str, float]], **detail: Any
) -> FrameSpec:
    return FrameSpec(kind, scene, camera, tuple(codes), detail)


def _truth_detail(truth: dict[str, Any], codes: list[tuple[str, float]]) -> dict[str, Any]:
    """What the render's truth says: each object's share in view, and whether each code reads
    from the ideal pinhole image (noise-free, every effect on the object included, turned
    upright as the scan turns its reconstruction): the most any reconstruction could give."""
    ideal = {c.text for c in decode(np.rot90(truth["object_image"], 2))}
    return {
        "in_view_fraction": [round(o["in_view_fraction"], 4) for o in truth["objects"]],
        "ideal_decoded": [payload in ideal for payload, _ in codes],
    }


def frames_mismatched(n: int, seed: int) -> Iterator[FrameSpec]:
    rng = np.random.default_rng([seed, 1])
    for i in range(n):
        scene, payload, z = _one_code("A", i, rng=rng, effects=MISMATCHED, seed=seed * 1000 + 100 + i)
        yield _frame("mismatched-mask", scene, PRESETS["paper-sim"], codes=[(payload, z)])


def _low_light_scenes(n: int, seed: int, photons: float = 5e4) -> Iterator[tuple[Scene, str, float]]:
    """bench.realistic's optics with shot noise at ``photons`` full scale (5e4: its low-light
    condition); the codes and their distances do not depend on ``photons``."""
    effects = [
        {**e, "photons": photons} if e["name"] == "shot_noise" else e for e in realistic.effects("shot-5e4")
    ]
    rng = np.random.default_rng([seed, 2])
    for i in range(n):
        yield _one_code("B", i, rng=rng, effects=effects, seed=seed * 1000 + 200 + i)


def frames_low_light(n: int, seed: int, photons: float = 5e4) -> Iterator[FrameSpec]:
    aware = realistic.cameras()["aware"]
    for scene, payload, z in _low_light_scenes(n, seed, photons):
        yield _frame("low-light", scene, aware, codes=[(payload, z)])


def frames_low_light_accumulated(n: int, seed: int) -> Iterator[FrameSpec]:
    aware = realistic.cameras()["aware"]
    for scene, payload, z in _low_light_scenes(n, seed):
        yield FrameSpec("low-light-acc4", scene, aware, ((payload, z),), {}, ACCUMULATED_FRAMES)


def frames_two_codes(n: int, seed: int) -> Iterator[FrameSpec]:
    rng = np.random.default_rng([seed, 3])
    cam = PRESETS["paper-sim"]
    half_sensor = 0.5 * cam.shape[1] * cam.pitch_mm
    for i in range(n):
        near = float(rng.integers(160, 273))
        far = float(rng.integers(math.ceil(1.25 * near), 341))
        sides = (-1.0, 1.0) if rng.random() < 0.5 else (1.0, -1.0)
        objs, codes = [], []
        for k, (z, side) in enumerate(zip((near, far), sides, strict=True)):
            payload = _payload("C", 2 * i + k, rng)
            # each code's image centred half way to the sensor's edge (x is mirrored on the sensor)
            x = -side * 0.5 * half_sensor * z / cam.mask_distance_mm
            version = 1 + (2 * i + k) % 3
            objs.append(
                SceneObject(
                    kind="qr",
                    distance_mm=z,
                    side_mm=120.0,
                    center_mm=(x, 0.0),
                    payload=payload,
                    version=version,
                )
            )
            codes.append((payload, z))
        scene = Scene(camera=cam, objects=tuple(objs), effects=tuple(NOISE), seed=seed * 1000 + 300 + i)
        yield _frame("two-codes", scene, cam, codes=codes, near_mm=near, far_mm=far)


def frames_rotation(per_angle: int, seed: int) -> Iterator[FrameSpec]:
    rng = np.random.default_rng([seed, 4])
    for a, angle in enumerate(ROTATIONS_DEG):
        for j in range(per_angle):
            i = a * per_angle + j
            scene, payload, z = _one_code(
                "D", i, rng=rng, effects=NOISE, seed=seed * 1000 + 400 + i, rotation_deg=angle
            )
            yield _frame("rotation", scene, PRESETS["paper-sim"], codes=[(payload, z)], rotation_deg=angle)


def frames_tilt(tilt: float, n: int, seed: int) -> Iterator[FrameSpec]:
    rng = np.random.default_rng([seed, 5, int(tilt)])
    for i in range(n):
        axis = float(rng.uniform(0.0, 180.0))
        scene, payload, z = _one_code(
            "E",
            i,
            rng=rng,
            effects=NOISE,
            seed=seed * 1000 + 500 + 50 * int(tilt) + i,
            z_range_mm=TILT_Z_RANGE_MM,
            tilt_deg=tilt,
            tilt_axis_deg=axis,
        )
        yield _frame(
            f"tilt-{tilt:.0f}",
            scene,
            PRESETS["paper-sim"],
            codes=[(payload, z)],
            tilt_deg=tilt,
            tilt_axis_deg=round(axis, 1),
        )


def frames_partial(outside: float, n: int, seed: int) -> Iterator[FrameSpec]:
    rng = np.random.default_rng([seed, 6, int(100 * outside)])
    cam = PRESETS["paper-sim"]
    for i in range(n):
        scene, payload, z = _one_code(
            "F", i, rng=rng, effects=NOISE, seed=seed * 1000 + 600 + int(1000 * outside) + i
        )
        obj = scene.objects[0]
        # the code's image reaches `outside` of its width beyond a random edge of the sensor
        width = obj.side_mm * cam.image_scale(z)
        offset = 0.5 * cam.shape[1] * cam.pitch_mm - width * (0.5 - outside)
        direction = [(1, 0), (0, 1), (-1, 0), (0, -1)][int(rng.integers(4))]
        along = float(rng.uniform(-0.2, 0.2)) * width  # a little along the edge, staying in view
        sensor = (direction[0] * offset + direction[1] * along, direction[1] * offset + direction[0] * along)
        center = (-sensor[0] / cam.image_scale(z), -sensor[1] / cam.image_scale(z))
        scene = dataclasses.replace(scene, objects=(dataclasses.replace(obj, center_mm=center),))
        yield _frame(
            f"partial-view-{100 * outside:.0f}",
            scene,
            cam,
            codes=[(payload, z)],
            outside_width_fraction=outside,
        )


def frames_motion(modules: float, n: int, seed: int) -> Iterator[FrameSpec]:
    rng = np.random.default_rng([seed, 7, int(modules * 10)])
    for i in range(n):
        angle = float(rng.uniform(0.0, 360.0))
        blur = {"name": "motion_blur", "length_modules": modules, "angle_deg": angle}
        scene, payload, z = _one_code(
            "G", i, rng=rng, effects=[blur, *NOISE], seed=seed * 1000 + 700 + int(10 * modules) + i
        )
        yield _frame(
            f"motion-{modules:g}",
            scene,
            PRESETS["paper-sim"],
            codes=[(payload, z)],
            motion_modules=modules,
            angle_deg=round(angle, 1),
        )


#: The screen rows' sensor: shot noise (its photons replaced per scene, see
#: :func:`screen_photons`) and a 12-bit ADC.
SCREEN_NOISE: list[dict[str, Any]] = [
    {"name": "shot_noise", "photons": 1e6},
    {"name": "quantize", "bits": 12},
]


def screen_photons(scene: Scene, snr_db: float) -> float:
    """The shot noise's photons at full scale for an exposure set for the room with the
    screen at full brightness: those that put the scene's frame with its screen at full
    brightness, no glare and no noise at ``snr_db`` against its fringe signal (the frame's
    variance about its mean, as ``gaussian_noise`` measures it). A pixel's shot-noise variance
    is its signal times full scale over the photons, so the frame's is its mean times that."""
    bright = tuple(
        {**e, "brightness": 1.0, "glare_area": 0.0} if e["name"] == "screen" else e
        for e in scene.effects
        if EFFECTS[e["name"]].stage != "frame"
    )
    frame, truth = render(dataclasses.replace(scene, effects=bright))
    full_scale = float(truth["screen"]["full_scale"])
    return 10.0 ** (snr_db / 10.0) * float(np.mean(frame)) * full_scale / float(np.var(frame))


def _screen_code(
    tag: str, i: int, *, rng: np.random.Generator, screen: dict[str, Any], seed: int, **pose: Any
) -> tuple[Scene, str, float]:
    """A phone's code (:data:`SCREEN_SIDE_MM`, QR :data:`SCREEN_VERSIONS` in turn, ECC cycling)
    at a random distance in :data:`SCREEN_Z_RANGE_MM`, shown through ``screen``."""
    version = SCREEN_VERSIONS[i % len(SCREEN_VERSIONS)]
    ecc = "LMQH"[(i // len(SCREEN_VERSIONS)) % 4]
    z = float(rng.integers(SCREEN_Z_RANGE_MM[0], SCREEN_Z_RANGE_MM[1] + 1))
    payload = _payload(tag, i, rng)
    obj = SceneObject(
        kind="qr", distance_mm=z, side_mm=SCREEN_SIDE_MM, payload=payload, version=version, ecc=ecc, **pose
    )
    effects = (screen, *SCREEN_NOISE)
    return Scene(camera=PRESETS["paper-sim"], objects=(obj,), effects=effects, seed=seed), payload, z


def _screen_frame(kind: str, scene: Scene, codes: list[tuple[str, float]], **detail: Any) -> FrameSpec:
    return FrameSpec(
        kind, scene, PRESETS["paper-sim"], tuple(codes), detail, photons_at_full_db=SCREEN_SNR_AT_FULL_DB
    )


def frames_screen(brightness: float, n: int, seed: int) -> Iterator[FrameSpec]:
    """The same codes, distances and noise seeds at every brightness (the rows pair up)."""
    rng = np.random.default_rng([seed, 8])
    for i in range(n):
        screen = {"name": "screen", "brightness": brightness}
        scene, payload, z = _screen_code("S", i, rng=rng, screen=screen, seed=seed * 1000 + 800 + i)
        yield _screen_frame(f"screen-{100 * brightness:.0f}", scene, [(payload, z)], brightness=brightness)


def frames_screen_glare(area: float, n: int, seed: int) -> Iterator[FrameSpec]:
    """The same codes, distances, glare places and noise seeds at every glare area."""
    rng = np.random.default_rng([seed, 9])
    for i in range(n):
        centre = [round(float(c), 3) for c in rng.uniform(-SCREEN_GLARE_REACH, SCREEN_GLARE_REACH, 2)]
        screen = {
            "name": "screen",
            "brightness": SCREEN_DIM,
            "glare_area": area,
            "glare_center": centre,
            "glare_intensity": SCREEN_GLARE_INTENSITY,
        }
        scene, payload, z = _screen_code("T", i, rng=rng, screen=screen, seed=seed * 1000 + 850 + i)
        yield _screen_frame(
            f"screen-glare-{100 * area:.0f}", scene, [(payload, z)], glare_area=area, glare_center=centre
        )


def frames_screen_tilt(n: int, seed: int) -> Iterator[FrameSpec]:
    rng = np.random.default_rng([seed, 10])
    for i in range(n):
        tilt = float(rng.uniform(*SCREEN_TILT_DEG))
        axis = float(rng.uniform(0.0, 180.0))
        screen = {"name": "screen", "brightness": SCREEN_DIM}
        scene, payload, z = _screen_code(
            "U", i, rng=rng, screen=screen, seed=seed * 1000 + 900 + i, tilt_deg=tilt, tilt_axis_deg=axis
        )
        yield _screen_frame(
            "screen-tilt", scene, [(payload, z)], tilt_deg=round(tilt, 1), tilt_axis_deg=round(axis, 1)
        )


@dataclasses.dataclass(frozen=True)
class Kind:
    name: str
    group: str
    frames: Callable[[bool, int], Iterator[FrameSpec]]


def kinds() -> list[Kind]:
    def sized(
        full: int, quick: int, fn: Callable[[int, int], Iterator[FrameSpec]]
    ) -> Callable[[bool, int], Iterator[FrameSpec]]:
        return lambda q, seed: fn(quick if q else full, seed)

    out = [
        Kind("mismatched-mask", "mismatched-mask", sized(32, 4, frames_mismatched)),
        Kind("low-light", "low-light", sized(32, 4, frames_low_light)),
        Kind("low-light-acc4", "low-light-acc4", sized(32, 4, frames_low_light_accumulated)),
        Kind("two-codes", "two-codes", sized(32, 4, frames_two_codes)),
        Kind("rotation", "rotation", sized(4, 1, frames_rotation)),
    ]
    for tilt in TILTS_DEG:
        out.append(Kind(f"tilt-{tilt:.0f}", "tilt", sized(12, 2, functools.partial(frames_tilt, tilt))))
    for frac in OUTSIDE_FRACTIONS:
        out.append(
            Kind(
                f"partial-view-{100 * frac:.0f}",
                "partial-view",
                sized(8, 2, functools.partial(frames_partial, frac)),
            )
        )
    for modules in MOTION_MODULES:
        out.append(
            Kind(
                f"motion-{modules:g}",
                "motion",
                sized(16, 2, functools.partial(frames_motion, modules)),
            )
        )
    for brightness in SCREEN_BRIGHTNESS:
        out.append(
            Kind(
                f"screen-{100 * brightness:.0f}",
                "screen",
                sized(20, 2, functools.partial(frames_screen, brightness)),
            )
        )
    for area in SCREEN_GLARE_AREAS:
        out.append(
            Kind(
                f"screen-glare-{100 * area:.0f}",
                "screen-glare",
                sized(20, 2, functools.partial(frames_screen_glare, area)),
            )
        )
    out.append(Kind("screen-tilt", "screen-tilt", sized(20, 2, frames_screen_tilt)))
    return out


def code_distance(result: ScanResult, text: str) -> tuple[float, str]:
    """The distance the scan gives the code ``text``: its own where the frame was measured per
    code (``result.code_depths``, or a ``distance_mm`` on the code itself), else the frame's;
    and which it was."""
    depths = getattr(result, "code_depths", None) or {}
    if text in depths and math.isfinite(depths[text].distance_mm):
        return float(depths[text].distance_mm), "code"
    for code in result.codes:
        own = getattr(code, "distance_mm", None)
        if code.text == text and own is not None and math.isfinite(own):
            return float(own), "code"
    return float(result.distance_mm), "frame"


def hard_frame(spec: FrameSpec) -> dict[str, Any]:
    """Render one frame (the accumulator's mean where the spec asks for it), scan it and score
    each of its codes; module level, so that it runs on the engine's workers."""
    scene, budget = spec.scene, {}
    if spec.photons_at_full_db is not None:
        photons = screen_photons(scene, spec.photons_at_full_db)
        effects = tuple({**e, "photons": photons} if e["name"] == "shot_noise" else e for e in scene.effects)
        scene, budget = dataclasses.replace(scene, effects=effects), {"photons": photons}
    acc = FrameAccumulator(spec.accumulate)
    for k in range(spec.accumulate):
        pixels, truth = render(scene, frame_index=k)
        stack = acc.add(pixels)
    detail = dict(spec.detail, **budget, **_truth_detail(truth, list(spec.codes)))
    if spec.accumulate > 1:
        detail.update(accumulated=stack.frames, reset=stack.reset)
    result = scan(np.asarray(stack.frame), spec.camera, ScanOptions(keep_images=False))
    texts = [c.text for c in result.codes]
    truth_texts = {p for p, _ in spec.codes}
    codes = []
    for payload, z in spec.codes:
        found, source = code_distance(result, payload)
        codes.append(
            {
                "truth_mm": z,
                "decoded": payload in texts,
                "found_mm": found,
                "distance_from": source,
                "error_pct": 100.0 * abs(found - z) / z,
            }
        )
    return {
        **detail,
        "codes": codes,
        "wrong_codes": sum(t not in truth_texts for t in texts),
        "frame_distance_mm": result.distance_mm,
        "distance_source": result.distance_source,
        "scan_ms": result.timings_ms["total"],
        "retry_rung": None if result.retry is None else result.retry.rung,
    }


def summarise(kind: Kind, rows: list[dict[str, Any]]) -> dict[str, Any]:
    per_code = [c for r in rows for c in r["codes"]]
    ideal = [ok for r in rows for ok in r["ideal_decoded"]]
    errors = [c["error_pct"] for c in per_code]
    return {
        "kind": kind.name,
        "group": kind.group,
        "frames": len(rows),
        "codes": len(per_code),
        "recognition_pct": percent([c["decoded"] for c in per_code]),
        "ideal_image_pct": percent(ideal),
        "frames_all_decoded_pct": percent([all(c["decoded"] for c in r["codes"]) for r in rows]),
        "distance_error_pct": {"mean": float(np.mean(errors)), "max": float(np.max(errors))},
        "distance_from_code_pct": percent([c["distance_from"] == "code" for c in per_code]),
        "wrong_codes": sum(r["wrong_codes"] for r in rows),
        "scan_ms_median": statistics.median(r["scan_ms"] for r in rows),
        # frames the retry ladder read, by the rung that read them
        "read_by_rung": dict(collections.Counter(r["retry_rung"] for r in rows if r.get("retry_rung"))),
        "target": TARGETS[kind.group],
        "rows": rows,
    }


Mapper = Callable[[Callable[[FrameSpec], dict[str, Any]], list[FrameSpec]], list[dict[str, Any]]]


def _serial(fn: Callable[[FrameSpec], dict[str, Any]], items: list[FrameSpec]) -> list[dict[str, Any]]:
    return [fn(item) for item in items]


def run_kind(kind: Kind, *, quick: bool, seed: int, mapper: Mapper = _serial) -> dict[str, Any]:
    return summarise(kind, mapper(hard_frame, list(kind.frames(quick, seed))))


def chosen(only: tuple[str, ...] = ()) -> list[Kind]:
    return [k for k in kinds() if not only or k.name in only or k.group in only]


def run_kinds(
    *, quick: bool, seed: int, only: tuple[str, ...] = (), mapper: Mapper = _serial
) -> dict[str, Any]:
    """Every chosen kind's frames in one map (so the engine keeps its workers busy), then a
    summary per kind."""
    selected = chosen(only)
    specs = [spec for kind in selected for spec in kind.frames(quick, seed)]
    rows = mapper(hard_frame, specs)
    results: dict[str, Any] = {"kinds": {}}
    for kind in selected:
        mine = [r for spec, r in zip(specs, rows, strict=True) if spec.kind == kind.name]
        results["kinds"][kind.name] = summarise(kind, mine)
    return results


@dataclasses.dataclass(frozen=True)
class HardSize:
    """``quick``: a few frames per kind; the full size is 32 frames for the issue's rows."""

    quick: bool

    @property
    def frames(self) -> int:
        return sum(1 for kind in kinds() for _ in kind.frames(self.quick, 0))


def run(ctx: Context, size: HardSize) -> dict[str, Any]:
    """The protocol ``hard`` of ``fzascan bench``: every kind's frames on the engine."""
    return run_kinds(quick=size.quick, seed=ctx.seed, mapper=lambda fn, items: ctx.map(fn, items))


def report(section: dict[str, Any]) -> list[str]:
    return ["## Hard scenes (bench.hard)", "", *report_lines(section)]


def report_lines(results: dict[str, Any]) -> list[str]:
    """The markdown table of a run."""
    lines = [
        "| scene | frames | codes | recognition % | distance error mean / max % (per code) "
        "| own distance % | wrong codes | scan ms median | target | ideal image % |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, k in results["kinds"].items():
        e = k["distance_error_pct"]
        lines.append(
            f"| {name} | {k['frames']} | {k['codes']} | {k['recognition_pct']:.1f} "
            f"| {e['mean']:.2f} / {e['max']:.1f} | {k['distance_from_code_pct']:.0f} | {k['wrong_codes']} "
            f"| {k['scan_ms_median']:.0f} | {k['target']} | {k['ideal_image_pct']:.0f} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few frames per kind (minutes)")
    parser.add_argument("--out", type=Path, default=Path("bench-out/hard"))
    parser.add_argument("--seed", type=int, default=1601)
    parser.add_argument("--kind", action="append", help="only these kinds or groups (repeatable)")
    args = parser.parse_args(argv)
    known = {k.name for k in kinds()} | {k.group for k in kinds()}
    for name in args.kind or ():
        if name not in known:
            parser.error(f"unknown kind {name!r}; known: {', '.join(sorted(known))}")
    t = time.perf_counter()
    with threadpool_limits(limits=1, user_api="blas"):
        results = run_kinds(quick=args.quick, seed=args.seed, only=tuple(args.kind or ()))
    results.update(machine=machine(), seed=args.seed, quick=args.quick, seconds=time.perf_counter() - t)
    print("\n".join(["", *report(results)]))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    print(f"\nwrote {args.out / 'results.json'} ({results['seconds']:.0f} s)")
    return 0


PROTOCOLS = (
    Protocol(
        "hard",
        "the hard scenes: mismatched mask, low light, two codes, rotation, tilt, partial view, "
        "motion, phone screens",
        run,
        report,
        quick=HardSize(quick=True),
        full=HardSize(quick=False),
    ),
)


if __name__ == "__main__":
    raise SystemExit(main())
