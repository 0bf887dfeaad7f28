"""The FZA camera's image formation, evaluated on the sensor with only the named effects.

Each object's pinhole image (demagnified by d/z and inverted) is convolved with the mask's
shadow as a *linear* convolution restricted to the sensor: object pixels outside the field
still cast fringes onto it.

The shadow of a Gabor plate is ``1/2 + 1/2 Re(c(x) c(y))`` with the 1-D chirp
``c(x) = exp(i pi x^2 / r1'^2)``; a binary plate adds its odd harmonics, each again a
separable chirp. With only such terms the convolution is two dense matrix products per term
with Toeplitz chirp matrices, ``Re(C_y O C_x^T)``, over the rows and columns the object
covers: exact, with no padding or wrap-around. Pixel integration keeps it separable (each
chirp is box-averaged over the pixel with Fresnel integrals). A finite aperture or broadband
diffraction breaks separability; then the kernel is built on the grid of all offsets and
the convolution is done by FFT (``scipy.signal.fftconvolve``, mode ``valid``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.fft
import scipy.signal
import scipy.special

from ..optics import CameraModel, diffraction_contrast
from .effects import (
    ObjectConfig,
    OpticsConfig,
    apply_frame_effects,
    blur_image,
    object_config,
    optics_config,
)
from .qr import overlap_matrix, overlap_matrix_intervals, qr_modules, rasterize_cells
from .scene import Scene, SceneObject

FloatArray = npt.NDArray[np.floating[Any]]
ComplexArray = npt.NDArray[np.complex128]

#: Odd harmonics of a binary mask kept by default (up to the 9th).
DEFAULT_BINARY_HARMONICS = 5


def _edges(n: int, pitch: float, extra: int = 0) -> FloatArray:
    return (np.arange(-extra, n + extra + 1, dtype=np.float64) - n / 2) * pitch


def object_cells(obj: SceneObject) -> FloatArray:
    """Brightness per cell (1 white, 0 black) in scene orientation."""
    if obj.kind == "qr":
        assert obj.payload is not None
        return 1.0 - qr_modules(obj.payload, obj.version, obj.ecc).astype(np.float64)
    assert obj.image is not None
    return np.clip(np.asarray(obj.image, dtype=np.float64), 0.0, None)


def pinhole_image(
    obj: SceneObject,
    camera: CameraModel,
    margin: int,
    offset_mm: tuple[float, float] = (0.0, 0.0),
    ocfg: ObjectConfig | None = None,
) -> FloatArray:
    """The object's pinhole image on the sensor grid extended by ``margin`` pixels.

    ``offset_mm`` ([x, y] on the sensor) moves the image, as an offset mask centre does.
    """
    ocfg = ObjectConfig() if ocfg is None else ocfg
    rows, cols = camera.shape
    p = camera.pitch_mm
    scale = camera.image_scale(obj.distance_mm)
    cells = object_cells(obj)[::-1, ::-1]  # the pinhole inverts the scene
    cell_mm = obj.side_mm * scale / cells.shape[1]
    center = (-obj.center_mm[1] * scale + offset_mm[1], -obj.center_mm[0] * scale + offset_mm[0])
    ey, ex = _edges(rows, p, margin), _edges(cols, p, margin)
    if ocfg.display_pitch_mm is None:
        image = rasterize_cells(cells, cell_mm, center, ey, ex)
    else:
        image = _display_image(
            cells, cell_mm, center, ocfg.display_pitch_mm * scale, ocfg.display_fill, ey, ex
        )
    if ocfg.blur_length_mm > 0:
        image = blur_image(image, ocfg.blur_length_mm * scale / p, ocfg.blur_angle_deg)
    return image


def _display_image(
    cells: FloatArray,
    cell_mm: float,
    center: tuple[float, float],
    pixel_mm: float,
    fill: float,
    ey: FloatArray,
    ex: FloatArray,
) -> FloatArray:
    """Cells shown by a monitor: each monitor pixel takes the cell under its centre and is
    lit over a centred square of ``fill`` of its area."""
    rows, cols = cells.shape
    lit = pixel_mm * math.sqrt(fill)

    def axis(n_cells: int, c: float, edges: FloatArray) -> tuple[FloatArray, npt.NDArray[np.intp]]:
        n_px = max(1, round(n_cells * cell_mm / pixel_mm))
        centres = c + (np.arange(n_px) + 0.5 - n_px / 2) * pixel_mm
        idx = np.clip(((centres - c) / cell_mm + n_cells / 2).astype(np.intp), 0, n_cells - 1)
        return overlap_matrix_intervals(edges, centres - lit / 2, centres + lit / 2), idx

    wy, iy = axis(rows, center[0], ey)
    wx, ix = axis(cols, center[1], ex)
    return wy @ cells[np.ix_(iy, ix)] @ wx.T


# -- shadow kernel terms -------------------------------------------------------------------
def shadow_terms(a2: float, ocfg: OpticsConfig) -> list[tuple[float, float]]:
    """``(weight, a_k^2)`` of the fringe terms ``weight * cos(pi r^2 / a_k^2)``."""
    if ocfg.mask == "gabor":
        return [(0.5, a2)]
    count = ocfg.harmonics or DEFAULT_BINARY_HARMONICS
    # 1/2 + 1/2 sign(cos t) = 1/2 + (2/pi) sum_k (-1)^k cos((2k+1) t) / (2k+1)
    return [((2.0 / math.pi) * (-1) ** k / (2 * k + 1), a2 / (2 * k + 1)) for k in range(count)]


def chirp_vector(offsets_mm: FloatArray, a2: float, width_mm: float | None) -> ComplexArray:
    """``exp(i pi o^2 / a2)`` at the offsets, or its mean over ``[o - w/2, o + w/2]``
    (pixel integration) through the Fresnel integrals."""
    if width_mm is None:
        return np.exp(1j * np.pi * offsets_mm * offsets_mm / a2)
    k = math.sqrt(2.0 / a2)  # t -> u = t sqrt(2/a2) turns pi t^2/a2 into pi u^2/2
    s1, c1 = scipy.special.fresnel((offsets_mm - width_mm / 2) * k)
    s2, c2 = scipy.special.fresnel((offsets_mm + width_mm / 2) * k)
    return ((c2 - c1) + 1j * (s2 - s1)) / (k * width_mm)


def _band_filter(a_shape: tuple[int, int], pitch: float, length_mm: float, ocfg: OpticsConfig) -> FloatArray:
    """Band average of ``cos(pi lambda L rho^2)`` on an rFFT grid."""
    assert ocfg.band_nm is not None
    fy = np.fft.fftfreq(a_shape[0], d=pitch)[:, None]
    fx = np.fft.rfftfreq(a_shape[1], d=pitch)[None, :]
    return diffraction_contrast(fy * fy + fx * fx, ocfg.band_nm, ocfg.band_step_nm, length_mm)


def shadow_convolution(
    image: FloatArray,
    camera: CameraModel,
    distance_mm: float,
    margin: int,
    ocfg: OpticsConfig | None = None,
) -> FloatArray:
    """Linear convolution of an extended-grid image with the mask's shadow, on the sensor.

    ``camera`` must carry the true mask distance (a ``distance_error`` is applied by the caller).
    """
    ocfg = OpticsConfig() if ocfg is None else ocfg
    rows, cols = camera.shape
    nz_r = np.flatnonzero(np.any(image != 0, axis=1))
    nz_c = np.flatnonzero(np.any(image != 0, axis=0))
    if nz_r.size == 0:
        return np.zeros((rows, cols))
    r0, r1 = int(nz_r[0]), int(nz_r[-1]) + 1
    c0, c1 = int(nz_c[0]), int(nz_c[-1]) + 1
    sub = image[r0:r1, c0:c1]
    p = camera.pitch_mm
    a2 = camera.shadow_zone_radius_mm(distance_mm) ** 2
    width = p * ocfg.fill_factor if ocfg.pixel_integration else None
    terms = shadow_terms(a2, ocfg)

    if ocfg.aperture_radius_mm is None and ocfg.band_nm is None:
        # separable: per term, Re(C_y sub C_x^T) with Toeplitz chirp matrices
        oy = (np.arange(rows)[:, None] - (np.arange(r0, r1) - margin)[None, :]) * p
        ox = (np.arange(cols)[:, None] - (np.arange(c0, c1) - margin)[None, :]) * p
        frame = np.full((rows, cols), 0.5 * float(sub.sum()))
        for weight, a2k in terms:
            cy = chirp_vector(oy, a2k, width)
            cx = chirp_vector(ox, a2k, width)
            frame += weight * np.real(cy @ sub @ cx.T)
        return frame

    # general: the kernel on the grid of all offsets, then an FFT convolution
    ky = (np.arange(-(r1 - 1 - margin), rows - (r0 - margin))) * p
    kx = (np.arange(-(c1 - 1 - margin), cols - (c0 - margin))) * p
    kernel = np.full((ky.size, kx.size), 0.5)
    for weight, a2k in terms:
        cy, cx = chirp_vector(ky, a2k, width), chirp_vector(kx, a2k, width)
        kernel += weight * (np.multiply.outer(cy.real, cx.real) - np.multiply.outer(cy.imag, cx.imag))
    if ocfg.aperture_radius_mm is not None:
        radius = ocfg.aperture_radius_mm * camera.magnification(distance_mm)
        kernel *= (ky[:, None] ** 2 + kx[None, :] ** 2) <= radius * radius
    if ocfg.band_nm is not None:
        d = camera.mask_distance_mm
        pad = (
            scipy.fft.next_fast_len(2 * ky.size, real=True),
            scipy.fft.next_fast_len(2 * kx.size, real=True),
        )
        spec = scipy.fft.rfft2(kernel, s=pad, workers=-1)
        spec *= _band_filter(pad, p, d * camera.magnification(distance_mm), ocfg)
        kernel = scipy.fft.irfft2(spec, s=pad, workers=-1)[: ky.size, : kx.size]
    return scipy.signal.fftconvolve(sub, kernel, mode="valid")


def _margin(scene: Scene, camera: CameraModel) -> int:
    """Pixels beyond the sensor edge that any object reaches (at most one sensor size)."""
    need = 0.0
    for obj in scene.objects:
        scale = camera.image_scale(obj.distance_mm)
        half = 0.5 * obj.side_mm * scale
        cy, cx = abs(obj.center_mm[1]) * scale, abs(obj.center_mm[0]) * scale
        need = max(
            need,
            cy + half - 0.5 * camera.shape[0] * camera.pitch_mm,
            cx + half - 0.5 * camera.shape[1] * camera.pitch_mm,
        )
    return int(min(max(math.ceil(need / camera.pitch_mm) + 2, 0), max(camera.shape)))


def true_camera(scene: Scene) -> tuple[CameraModel, OpticsConfig]:
    """The camera as it really is (mask distance with its error) and the optics config."""
    ocfg = optics_config(scene.effects)
    cam = scene.camera
    if ocfg.distance_error:
        cam = dataclasses.replace(cam, mask_distance_mm=cam.mask_distance_mm * (1.0 + ocfg.distance_error))
    return cam, ocfg


def render_clean(scene: Scene) -> tuple[FloatArray, FloatArray]:
    """The frame before any frame-stage effect, and the objects' pinhole image on the sensor."""
    cam, ocfg = true_camera(scene)
    ocfg_obj = object_config(scene.effects)
    margin = _margin(scene, cam)
    rows, cols = cam.shape
    frame = np.zeros((rows, cols))
    truth = np.zeros((rows, cols))
    ox, oy = ocfg.mask_offset_mm
    for obj in scene.objects:
        m = cam.magnification(obj.distance_mm)
        img = pinhole_image(obj, cam, margin, (ox * m, oy * m), ocfg_obj)
        frame += shadow_convolution(img, cam, obj.distance_mm, margin, ocfg)
        truth += img[margin : margin + rows, margin : margin + cols]
    return frame, truth


def render(scene: Scene, frame_index: int = 0) -> tuple[FloatArray, dict[str, Any]]:
    """A frame of the scene with exactly the scene's effects, and its ground truth.

    ``frame_index`` numbers frames of a recording: it reseeds the noise and drives
    ``exposure_drift``.
    """
    frame, object_image = render_clean(scene)
    cam, ocfg = true_camera(scene)
    rng = np.random.default_rng([scene.seed, frame_index])
    ctx: dict[str, Any] = {
        "camera": scene.camera,
        "mask_distance_mm": cam.mask_distance_mm,
        "mask_offset_mm": ocfg.mask_offset_mm,
        "frame_index": frame_index,
        "drift_seed": scene.seed,
    }
    frame = apply_frame_effects(frame, scene.effects, rng, ctx)
    truth = {
        "distances_mm": [o.distance_mm for o in scene.objects],
        "codes": [o.payload for o in scene.objects if o.kind == "qr"],
        "object_image": object_image,
    }
    return frame, truth


__all__ = [
    "chirp_vector",
    "overlap_matrix",
    "pinhole_image",
    "render",
    "render_clean",
    "shadow_convolution",
    "shadow_terms",
]
