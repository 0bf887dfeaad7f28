"""The linear geometric model of the FZA camera, evaluated exactly on the sensor.

Each object's pinhole image (demagnified by d/z, rotated by 180 degrees) is convolved with
the Gabor shadow ``T = 1/2 + 1/2 cos(pi r^2 / r1'^2)`` as a *linear* convolution restricted to
the sensor: object pixels outside the sensor's field still cast fringes onto it. Because the
chirp is separable, ``cos(pi (x^2 + y^2) / a^2) = Re(c(x) c(y))``, the convolution is two
dense matrix products with Toeplitz chirp matrices, ``Re(C_y O C_x^T)``, computed only over
the rows and columns the objects cover: exact, with no FFT padding or wrap-around.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from ..optics import CameraModel
from .effects import apply_effects
from .qr import qr_modules, rasterize_cells
from .scene import Scene, SceneObject

FloatArray = npt.NDArray[np.float64]


def _edges(n: int, pitch: float, extra: int = 0) -> FloatArray:
    return (np.arange(-extra, n + extra + 1, dtype=np.float64) - n / 2) * pitch


def object_cells(obj: SceneObject) -> FloatArray:
    """Brightness per cell (1 white, 0 black) in scene orientation."""
    if obj.kind == "qr":
        assert obj.payload is not None
        return 1.0 - qr_modules(obj.payload, obj.version, obj.ecc).astype(np.float64)
    assert obj.image is not None
    img = np.asarray(obj.image, dtype=np.float64)
    return np.clip(img, 0.0, None)


def pinhole_image(obj: SceneObject, camera: CameraModel, margin: int) -> FloatArray:
    """The object's pinhole image on the sensor grid extended by ``margin`` pixels."""
    rows, cols = camera.shape
    scale = camera.image_scale(obj.distance_mm)
    cells = object_cells(obj)[::-1, ::-1]  # the pinhole inverts the scene
    cell_mm = obj.side_mm * scale / cells.shape[1]
    center = (-obj.center_mm[1] * scale, -obj.center_mm[0] * scale)
    p = camera.pitch_mm
    return rasterize_cells(cells, cell_mm, center, _edges(rows, p, margin), _edges(cols, p, margin))


def _chirp_matrix(n_out: int, n_in: int, margin: int, pitch: float, a2: float) -> npt.NDArray[np.complex128]:
    out_pos = np.arange(n_out)
    in_pos = np.arange(n_in) - margin
    offset = (out_pos[:, None] - in_pos[None, :]) * pitch
    return np.exp(1j * math.pi * offset * offset / a2)


def shadow_convolution(image: FloatArray, camera: CameraModel, distance_mm: float, margin: int) -> FloatArray:
    """Linear convolution of an extended-grid image with the Gabor shadow, on the sensor."""
    rows, cols = camera.shape
    frame = np.zeros((rows, cols))
    nz_r = np.flatnonzero(np.any(image != 0, axis=1))
    nz_c = np.flatnonzero(np.any(image != 0, axis=0))
    if nz_r.size == 0:
        return frame
    r0, r1 = nz_r[0], nz_r[-1] + 1
    c0, c1 = nz_c[0], nz_c[-1] + 1
    sub = image[r0:r1, c0:c1]
    a2 = camera.shadow_zone_radius_mm(distance_mm) ** 2
    cy = _chirp_matrix(rows, r1 - r0, margin - r0, camera.pitch_mm, a2)
    cx = _chirp_matrix(cols, c1 - c0, margin - c0, camera.pitch_mm, a2)
    frame += 0.5 * float(sub.sum())
    frame += 0.5 * np.real(cy @ sub @ cx.T)
    return frame


def _margin(scene: Scene) -> int:
    """Pixels beyond the sensor edge that any object reaches (at most one sensor size)."""
    cam = scene.camera
    need = 0.0
    for obj in scene.objects:
        scale = cam.image_scale(obj.distance_mm)
        half = 0.5 * obj.side_mm * scale
        cy, cx = abs(obj.center_mm[1]) * scale, abs(obj.center_mm[0]) * scale
        need = max(
            need, cy + half - 0.5 * cam.shape[0] * cam.pitch_mm, cx + half - 0.5 * cam.shape[1] * cam.pitch_mm
        )
    return int(min(max(math.ceil(need / cam.pitch_mm) + 1, 0), max(cam.shape)))


def render_clean(scene: Scene) -> tuple[FloatArray, FloatArray]:
    """The linear model's frame (no effects) and the objects' pinhole image on the sensor."""
    cam = scene.camera
    margin = _margin(scene)
    rows, cols = cam.shape
    frame = np.zeros((rows, cols))
    truth = np.zeros((rows, cols))
    for obj in scene.objects:
        img = pinhole_image(obj, cam, margin)
        frame += shadow_convolution(img, cam, obj.distance_mm, margin)
        truth += img[margin : margin + rows, margin : margin + cols]
    return frame, truth


def render(scene: Scene) -> tuple[FloatArray, dict[str, Any]]:
    """A frame of the scene with exactly the scene's effects, and its ground truth."""
    frame, object_image = render_clean(scene)
    rng = np.random.default_rng(scene.seed)
    frame = apply_effects(frame, tuple(scene.effects), rng)
    truth = {
        "distances_mm": [o.distance_mm for o in scene.objects],
        "codes": [o.payload for o in scene.objects if o.kind == "qr"],
        "object_image": object_image,
    }
    return frame, truth
