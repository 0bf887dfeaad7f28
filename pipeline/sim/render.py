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
from collections.abc import Callable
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
    ScreenConfig,
    apply_frame_effects,
    motion_offsets,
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
    *,
    margin: int,
    offset_mm: tuple[float, float] = (0.0, 0.0),
    ocfg: ObjectConfig | None = None,
) -> FloatArray:
    """The object's pinhole image on the sensor grid extended by ``margin`` pixels (every
    strip of a tilted object together).

    ``offset_mm`` ([x, y] on the sensor) moves the image, as an offset mask centre does; it
    is the mask's offset times the magnification at the object's distance.
    """
    strips = object_strips(
        obj, camera, margin=margin, mask_centre_mm=_mask_centre(obj, camera, offset_mm), ocfg=ocfg
    )
    image = strips[0][1]
    for _, more in strips[1:]:
        image = image + more
    return image


def _mask_centre(
    obj: SceneObject, camera: CameraModel, offset_mm: tuple[float, float]
) -> tuple[float, float]:
    """The mask centre on the sensor from the image offset ``offset_mm`` at the object's distance."""
    m = camera.magnification(obj.distance_mm)
    return (offset_mm[0] / m, offset_mm[1] / m)


def object_strips(
    obj: SceneObject,
    camera: CameraModel,
    *,
    margin: int,
    mask_centre_mm: tuple[float, float] = (0.0, 0.0),
    ocfg: ObjectConfig | None = None,
) -> list[tuple[float, FloatArray]]:
    """The object's pinhole image as ``(distance_mm, image)`` strips, each to be convolved
    with the shadow at its own distance; their sum is the whole pinhole image.

    An object facing the camera (rotated by a multiple of 90 degrees or not at all) is one
    strip at its distance, rasterised exactly (:func:`~pipeline.sim.qr.rasterize_cells`). A
    rotated or tilted one is ray-traced: each pixel's :data:`SUPERSAMPLE` x :data:`SUPERSAMPLE`
    sample points are traced through the mask centre to the object's plane, so the
    perspective foreshortening of a tilted object is exact, and each sample goes to the
    strip of its depth (:func:`strip_count` strips of equal depth span). ``mask_centre_mm``
    is the mask centre's offset on the sensor, [x, y]. On a screen the cells are the display's
    light (:meth:`~pipeline.sim.effects.ScreenConfig.emission`; its glare is
    :func:`glare_strips`'s).
    """
    ocfg = ObjectConfig() if ocfg is None else ocfg
    cells = object_cells(obj)
    if ocfg.screen is not None:
        cells = ocfg.screen.emission(cells, viewing_cosine(obj))
    blur_mm = ocfg.blur_mm(obj.side_mm, cells.shape[1])
    if not obj.posed:
        return [
            (
                obj.distance_mm,
                _facing_image(
                    obj,
                    cells,
                    camera,
                    margin=margin,
                    mask_centre_mm=mask_centre_mm,
                    ocfg=ocfg,
                    blur_mm=blur_mm,
                ),
            )
        ]
    pose = ObjectPose.of(obj, cells.shape)
    z_near, z_far = pose.depth_range_mm()
    n = strip_count(z_near, z_far_mm=z_far, camera=camera, margin=margin)
    offsets = motion_offsets(
        blur_mm, angle_deg=ocfg.blur_angle_deg, scale=camera.image_scale(z_near), pitch_mm=camera.pitch_mm
    )
    images = _ray_traced(
        pose,
        cells,
        camera,
        margin=margin,
        mask_centre_mm=mask_centre_mm,
        ocfg=ocfg,
        offsets=offsets,
        strips=(z_near, z_far, n),
    )
    step = (z_far - z_near) / n
    return [(z_near + (k + 0.5) * step, images[k]) for k in range(n)]


def _facing_image(
    obj: SceneObject,
    cells: FloatArray,
    camera: CameraModel,
    *,
    margin: int,
    mask_centre_mm: tuple[float, float],
    ocfg: ObjectConfig,
    blur_mm: float,
) -> FloatArray:
    """Exact box integration of an object facing the camera, averaged over its motion."""
    rows, cols = camera.shape
    p = camera.pitch_mm
    scale = camera.image_scale(obj.distance_mm)
    m = camera.magnification(obj.distance_mm)
    cell_mm = obj.side_mm * scale / cells.shape[1]
    turned = np.rot90(cells, round(obj.rotation_deg / 90.0) % 4)
    turned = turned[::-1, ::-1]  # the pinhole inverts the scene
    ey, ex = _edges(rows, p, margin), _edges(cols, p, margin)
    offsets = motion_offsets(blur_mm, angle_deg=ocfg.blur_angle_deg, scale=scale, pitch_mm=p)
    image: FloatArray | None = None
    for dx, dy in offsets:
        cx, cy = obj.center_mm[0] + dx, obj.center_mm[1] + dy
        center = (-cy * scale + mask_centre_mm[1] * m, -cx * scale + mask_centre_mm[0] * m)
        if ocfg.display_pitch_mm is None:
            one = rasterize_cells(
                turned, cell_mm=cell_mm, center_mm=center, pixel_edges_y=ey, pixel_edges_x=ex
            )
        else:
            one = _display_image(
                turned,
                cell_mm=cell_mm,
                center=center,
                pixel_mm=ocfg.display_pitch_mm * scale,
                fill=ocfg.display_fill,
                ey=ey,
                ex=ex,
            )
        image = one if image is None else image + one
    assert image is not None
    return image if len(offsets) == 1 else image / len(offsets)


#: Sample points per pixel and axis of a ray-traced (rotated or tilted) object.
SUPERSAMPLE = 8
#: Largest error, in sensor pixels, of a strip's shadow against the shadow at the true
#: distance of each of its points (the zone-plate scale error times the farthest offset).
STRIP_SCALE_TOLERANCE_PX = 0.1
#: Most strips of one tilted object.
MAX_STRIPS = 512
#: Sample points traced at once (memory bound of the ray tracer).
_CHUNK_SAMPLES = 1 << 21


def strip_count(z_near_mm: float, *, z_far_mm: float, camera: CameraModel, margin: int) -> int:
    """Strips of equal depth span for an object between ``z_near_mm`` and ``z_far_mm``.

    A strip's shadow is drawn at its centre's distance; a point ``dz`` away from it casts a
    shadow of zone radius ``r1' = r1 (1 + d/z)`` larger by ``d dz / (z (z + d))`` relative,
    which moves the shadow's fringe at offset ``r`` by ``r`` times that. With ``r`` at most
    the diagonal of the sensor with its margin, the strips are made thin enough for that error
    to stay below :data:`STRIP_SCALE_TOLERANCE_PX` at the nearest distance (the worst).
    """
    span = z_far_mm - z_near_mm
    if not span > 0:
        return 1
    d, p = camera.mask_distance_mm, camera.pitch_mm
    rows, cols = camera.shape
    r_max = p * math.hypot(rows + margin, cols + margin)
    half = STRIP_SCALE_TOLERANCE_PX * p * z_near_mm * (z_near_mm + d) / (d * r_max)
    return int(min(MAX_STRIPS, max(1, math.ceil(span / (2.0 * half)))))


@dataclasses.dataclass(frozen=True)
class ObjectPose:
    """An object's plane in 3-D: its centre ``[x, y, z]`` (x, y as the scene is seen, y down;
    z the distance from the mask) and the directions of its cells' columns (``e_u``) and rows
    (``e_v``); ``width_mm`` and ``height_mm`` its extent along them."""

    center: FloatArray
    e_u: FloatArray
    e_v: FloatArray
    width_mm: float
    height_mm: float

    @classmethod
    def of(cls, obj: SceneObject, cells_shape: tuple[int, ...]) -> ObjectPose:
        th, ph, ta = (math.radians(v) for v in (obj.rotation_deg, obj.tilt_axis_deg, obj.tilt_deg))
        axis = np.array([math.cos(ph), -math.sin(ph)])  # counterclockwise as seen (y down)
        across = np.array([math.sin(ph), math.cos(ph)])  # the axis's right: recedes for tilt > 0

        def lift(w: FloatArray) -> FloatArray:
            s, t = float(w @ axis), float(w @ across)
            return np.array([*(s * axis + t * math.cos(ta) * across), t * math.sin(ta)])

        e_u = lift(np.array([math.cos(th), -math.sin(th)]))
        e_v = lift(np.array([math.sin(th), math.cos(th)]))
        center = np.array([obj.center_mm[0], obj.center_mm[1], obj.distance_mm])
        width = obj.side_mm
        return cls(center, e_u, e_v, width, width * cells_shape[0] / cells_shape[1])

    def corners(self, displacement: tuple[float, float] = (0.0, 0.0)) -> FloatArray:
        """The outline's four corners in 3-D (in order around it), moved by ``displacement``."""
        c = self.center + np.array([displacement[0], displacement[1], 0.0])
        hw, hh = 0.5 * self.width_mm, 0.5 * self.height_mm
        return np.array([c + su * hw * self.e_u + sv * hh * self.e_v for su, sv in SQUARE])

    def depth_range_mm(self) -> tuple[float, float]:
        z = self.corners()[:, 2]
        return float(z.min()), float(z.max())


SQUARE = ((-1, -1), (1, -1), (1, 1), (-1, 1))


def project(points: FloatArray, camera: CameraModel, mask_centre_mm: tuple[float, float]) -> FloatArray:
    """Sensor positions ``[x, y]`` (mm from the sensor centre) of 3-D points seen through the
    mask centre: ``q = c - (P - c) d / z``."""
    c = np.asarray(mask_centre_mm, dtype=np.float64)
    d = camera.mask_distance_mm
    return c - (points[:, :2] - c) * (d / points[:, 2:3])


def _ray_traced(
    pose: ObjectPose,
    cells: FloatArray,
    camera: CameraModel,
    *,
    margin: int,
    mask_centre_mm: tuple[float, float],
    ocfg: ObjectConfig,
    offsets: FloatArray,
    strips: tuple[float, float, int],
    values: Callable[[FloatArray, FloatArray], FloatArray] | None = None,
) -> FloatArray:
    """Per-strip pinhole images ``(n, rows + 2 margin, cols + 2 margin)`` of a posed object:
    the mean over the pixel's sample points and the motion's time samples of the cell under
    each sample's ray (or of ``values(u, v)`` at the ray's object-plane point, mm from the
    centre along the columns and rows; 0 outside the object)."""
    rows, cols = camera.shape
    p, d = camera.pitch_mm, camera.mask_distance_mm
    z_near, z_far, n_strips = strips
    ext_r, ext_c = rows + 2 * margin, cols + 2 * margin
    full = np.zeros((n_strips, ext_r, ext_c))
    # the pixels the outline reaches at any time of the motion
    corners = np.concatenate(
        [project(pose.corners((dx, dy)), camera, mask_centre_mm) for dx, dy in offsets[[0, -1]]]
    )
    c_lo = max(0, math.floor(corners[:, 0].min() / p + cols / 2 + margin))
    c_hi = min(ext_c, math.ceil(corners[:, 0].max() / p + cols / 2 + margin) + 1)
    r_lo = max(0, math.floor(corners[:, 1].min() / p + rows / 2 + margin))
    r_hi = min(ext_r, math.ceil(corners[:, 1].max() / p + rows / 2 + margin) + 1)
    if r_hi <= r_lo or c_hi <= c_lo:
        return full
    box_r, box_c = r_hi - r_lo, c_hi - c_lo
    out = np.zeros(n_strips * box_r * box_c)
    S = SUPERSAMPLE
    sub = (np.arange(S) + 0.5) / S
    xs = ((np.arange(c_lo, c_hi)[:, None] - margin - cols / 2 + sub[None, :]) * p).ravel()
    col_px = np.repeat(np.arange(box_c), S)
    cell_mm = pose.width_mm / cells.shape[1]
    cm = np.asarray(mask_centre_mm, dtype=np.float64)
    e_u, e_v = pose.e_u, pose.e_v
    rows_per_chunk = max(S, (_CHUNK_SAMPLES // max(xs.size, 1)) // S * S)
    ys_all = ((np.arange(r_lo, r_hi)[:, None] - margin - rows / 2 + sub[None, :]) * p).ravel()
    row_px_all = np.repeat(np.arange(box_r), S)
    step = (z_far - z_near) / n_strips
    for start in range(0, ys_all.size, rows_per_chunk):
        ys = ys_all[start : start + rows_per_chunk]
        pix = (row_px_all[start : start + rows_per_chunk][:, None] * box_c + col_px[None, :]).ravel()
        gx = np.broadcast_to((cm[0] - xs[None, :]) / d, (ys.size, xs.size))
        gy = np.broadcast_to((cm[1] - ys[:, None]) / d, (ys.size, xs.size))
        a11, a21 = e_u[0] - e_u[2] * gx, e_u[1] - e_u[2] * gy
        a12, a22 = e_v[0] - e_v[2] * gx, e_v[1] - e_v[2] * gy
        det = a11 * a22 - a12 * a21
        safe = np.where(det == 0.0, 1.0, det)
        for dx, dy in offsets:
            c = pose.center + np.array([dx, dy, 0.0])
            b1 = cm[0] - c[0] + c[2] * gx
            b2 = cm[1] - c[1] + c[2] * gy
            u = (b1 * a22 - a12 * b2) / safe
            v = (a11 * b2 - a21 * b1) / safe
            z = c[2] + u * e_u[2] + v * e_v[2]
            # a sample's footprint in the object plane: its spacing on the sensor times z / d
            if values is None:
                value = _cell_values(
                    cells, u=u, v=v, cell_mm=cell_mm, ocfg=ocfg, footprint_mm=(p / S) * np.abs(z) / d
                )
            else:
                value = values(u, v)
            value[(det == 0.0) | ~(z > 0)] = 0.0
            strip = np.clip(((z - z_near) / step).astype(np.intp) if step > 0 else 0, 0, n_strips - 1)
            keep = value.ravel() != 0
            idx = (np.broadcast_to(strip, value.shape).ravel() * (box_r * box_c) + pix)[keep]
            out += np.bincount(idx, weights=value.ravel()[keep], minlength=out.size)
    full[:, r_lo:r_hi, c_lo:c_hi] = out.reshape(n_strips, box_r, box_c) / (S * S * len(offsets))
    return full


def _cell_values(
    cells: FloatArray,
    *,
    u: FloatArray,
    v: FloatArray,
    cell_mm: float,
    ocfg: ObjectConfig,
    footprint_mm: FloatArray | float = 0.0,
) -> FloatArray:
    """The brightness at object-plane points ``(u, v)`` (mm from the centre, scene
    orientation): the cell under each point; 0 outside the object.

    On a monitor, the cell under the monitor pixel's centre times the lit share of the sample's
    footprint (``footprint_mm`` wide in the object plane, per axis): monitor pixels are
    usually finer than a sample, so their lit squares are area-averaged over the footprint
    exactly rather than point-sampled (which would alias)."""
    nr, nc = cells.shape
    if ocfg.display_pitch_mm is None:
        j = np.floor(u / cell_mm + nc / 2)
        i = np.floor(v / cell_mm + nr / 2)
        inside = (i >= 0) & (i < nr) & (j >= 0) & (j < nc)
        ii = np.where(inside, i, 0).astype(np.intp)
        jj = np.where(inside, j, 0).astype(np.intp)
        return np.where(inside, cells[ii, jj], 0.0)
    pitch = ocfg.display_pitch_mm
    lit_w = math.sqrt(ocfg.display_fill)  # lit width per monitor pixel, in pixels
    half_w = 0.5 * np.asarray(footprint_mm) / pitch

    def axis(w: FloatArray, n_cells: int) -> tuple[FloatArray, npt.NDArray[np.intp]]:
        n_px = max(1, round(n_cells * cell_mm / pitch))
        t = w / pitch + n_px / 2  # in monitor pixels from the monitor's edge

        def lit_up_to(x: FloatArray) -> FloatArray:  # lit length of the monitor in [0, x]
            x = np.clip(x, 0.0, n_px)
            k = np.floor(x)
            return k * lit_w + np.clip(x - k - 0.5 * (1.0 - lit_w), 0.0, lit_w)

        wide = np.maximum(2.0 * half_w, 1e-12)
        share = (lit_up_to(t + half_w) - lit_up_to(t - half_w)) / wide
        if not np.any(half_w > 0):  # a point: lit or not
            k = np.floor(t)
            share = ((k >= 0) & (k < n_px) & (np.abs(t - k - 0.5) <= 0.5 * lit_w)).astype(np.float64)
        k = np.clip(np.floor(t), 0, n_px - 1)
        idx = np.clip(((k + 0.5 - n_px / 2) * pitch / cell_mm + n_cells / 2).astype(np.intp), 0, n_cells - 1)
        return share, idx

    share_x, jx = axis(u, nc)
    share_y, iy = axis(v, nr)
    return share_x * share_y * cells[iy, jx]


def _display_image(
    cells: FloatArray,
    *,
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


def viewing_cosine(obj: SceneObject) -> float:
    """The cosine of the viewing angle of the object's centre: the angle between the object's
    normal and the line from its centre to the camera (the mask, at the origin); 1 for an
    object on the axis facing the camera."""
    pose = ObjectPose.of(obj, (1, 1))  # the plane's directions do not depend on its cells
    normal = np.cross(pose.e_u, pose.e_v)
    return abs(float(normal @ pose.center)) / float(np.linalg.norm(normal) * np.linalg.norm(pose.center))


def glare_strips(
    obj: SceneObject,
    camera: CameraModel,
    *,
    margin: int,
    mask_centre_mm: tuple[float, float] = (0.0, 0.0),
    ocfg: ObjectConfig | None = None,
) -> list[tuple[float, FloatArray]]:
    """The glare spot on a screen's glass over the object
    (:class:`~pipeline.sim.effects.ScreenConfig`) as ``(distance_mm, image)`` strips at the
    distances of :func:`object_strips`' (added to them, they are what the camera sees); none
    without a screen or its glare.

    The spot is a Gaussian in the object's plane, cut at the object's outline. Facing the
    camera, its image is the Gaussian scaled by ``d / z`` and integrated over each pixel
    exactly (a product of error functions per axis); posed, it is ray-traced as the object's
    cells are. It is reflected light: the mean over a motion is not taken."""
    screen = None if ocfg is None else ocfg.screen
    if screen is None or not screen.glare:
        return []
    assert ocfg is not None
    cells_shape = obj.cells_shape()
    pose = ObjectPose.of(obj, cells_shape)
    sigma = screen.glare_sigma_mm(pose.width_mm, pose.height_mm)
    peak = screen.glare_intensity * ocfg.display_fill  # the full-brightness white's mean light
    gu, gv = screen.glare_center[0] * pose.width_mm, screen.glare_center[1] * pose.height_mm
    if not obj.posed:
        image = _facing_glare(
            pose, camera, margin=margin, mask_centre_mm=mask_centre_mm, spot=(gu, gv, sigma), peak=peak
        )
        return [(obj.distance_mm, image)]
    hw, hh = 0.5 * pose.width_mm, 0.5 * pose.height_mm

    def spot(u: FloatArray, v: FloatArray) -> FloatArray:
        inside = (np.abs(u) <= hw) & (np.abs(v) <= hh)
        return np.where(inside, peak * np.exp(-((u - gu) ** 2 + (v - gv) ** 2) / (2.0 * sigma * sigma)), 0.0)

    z_near, z_far = pose.depth_range_mm()
    n = strip_count(z_near, z_far_mm=z_far, camera=camera, margin=margin)
    still = np.zeros((1, 2))
    images = _ray_traced(
        pose,
        np.zeros(cells_shape),
        camera,
        margin=margin,
        mask_centre_mm=mask_centre_mm,
        ocfg=ocfg,
        offsets=still,
        strips=(z_near, z_far, n),
        values=spot,
    )
    step = (z_far - z_near) / n
    return [(z_near + (k + 0.5) * step, images[k]) for k in range(n)]


def _facing_glare(
    pose: ObjectPose,
    camera: CameraModel,
    *,
    margin: int,
    mask_centre_mm: tuple[float, float],
    spot: tuple[float, float, float],
    peak: float,
) -> FloatArray:
    """The glare spot ``spot`` (``u``, ``v`` of its centre and ``sigma``, mm in the object
    plane) of an object facing the camera, as each pixel's mean over its area within the
    object's outline."""
    gu, gv, sigma = spot
    rows, cols = camera.shape
    p = camera.pitch_mm
    centre = pose.center + gu * pose.e_u + gv * pose.e_v
    q = project(centre[None, :], camera, mask_centre_mm)[0]  # [x, y] on the sensor
    outline = project(pose.corners(), camera, mask_centre_mm)
    s = sigma * camera.image_scale(float(pose.center[2]))
    k = 1.0 / (math.sqrt(2.0) * s)

    def axis(edges: FloatArray, *, at: float, lo: float, hi: float) -> FloatArray:
        a, b = np.clip(edges[:-1], lo, hi), np.clip(edges[1:], lo, hi)
        # the integral of exp(-(t - at)^2 / 2 s^2) over [a, b], per pixel pitch
        return (scipy.special.erf((b - at) * k) - scipy.special.erf((a - at) * k)) * (
            s * math.sqrt(0.5 * math.pi) / p
        )

    wy = axis(
        _edges(rows, p, margin), at=float(q[1]), lo=float(outline[:, 1].min()), hi=float(outline[:, 1].max())
    )
    wx = axis(
        _edges(cols, p, margin), at=float(q[0]), lo=float(outline[:, 0].min()), hi=float(outline[:, 0].max())
    )
    return peak * np.outer(wy, wx)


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


def _band_filter(
    a_shape: tuple[int, int], *, pitch: float, length_mm: float, ocfg: OpticsConfig
) -> FloatArray:
    """Band average of ``cos(pi lambda L rho^2)`` on an rFFT grid."""
    assert ocfg.band_nm is not None
    fy = np.fft.fftfreq(a_shape[0], d=pitch)[:, None]
    fx = np.fft.rfftfreq(a_shape[1], d=pitch)[None, :]
    return diffraction_contrast(
        fy * fy + fx * fx, ocfg.band_nm, step_nm=ocfg.band_step_nm, length_mm=length_mm
    )


def shadow_convolution(
    image: FloatArray,
    camera: CameraModel,
    distance_mm: float,
    *,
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
        # separable: per term, Re(C_y sub C_x^T) with Toeplitz chirp matrices, in real
        # arithmetic: Re(C_y sub) Re(C_x)^T - Im(C_y sub) Im(C_x)^T, as two real products
        # (half the flops of the complex ones, and no imaginary part computed to be dropped)
        oy = (np.arange(rows)[:, None] - (np.arange(r0, r1) - margin)[None, :]) * p
        ox = (np.arange(cols)[:, None] - (np.arange(c0, c1) - margin)[None, :]) * p
        frame = np.full((rows, cols), 0.5 * float(sub.sum()))
        for weight, a2k in terms:
            cy = chirp_vector(oy, a2k, width)
            cx = chirp_vector(ox, a2k, width)
            left = np.concatenate([cy.real, cy.imag]) @ sub  # [Re; Im] of C_y sub
            left[rows:] *= -1.0
            right = np.concatenate([cx.real, cx.imag], axis=1).T
            frame += weight * (np.concatenate([left[:rows], left[rows:]], axis=1) @ right)
        return frame

    # general: the kernel on the grid of all offsets, then an FFT convolution
    blur = 0 if ocfg.band_nm is None else band_blur_px(camera, distance_mm, ocfg)
    ky = (np.arange(-(r1 - 1 - margin) - blur, rows + blur - (r0 - margin))) * p
    kx = (np.arange(-(c1 - 1 - margin) - blur, cols + blur - (c0 - margin))) * p
    # 1/2 + sum_k w_k Re(cy_k cx_k^T): one real product of rank twice the terms' count
    rows_of, cols_of = [], []
    for weight, a2k in terms:
        cy, cx = chirp_vector(ky, a2k, width), chirp_vector(kx, a2k, width)
        rows_of += [weight * cy.real, -weight * cy.imag]
        cols_of += [cx.real, cx.imag]
    kernel = np.stack(rows_of, axis=1) @ np.stack(cols_of)
    kernel += 0.5
    if ocfg.aperture_radius_mm is not None:
        radius = ocfg.aperture_radius_mm * camera.magnification(distance_mm)
        kernel *= (ky[:, None] ** 2 + kx[None, :] ** 2) <= radius * radius
    shadow = scipy.signal.fftconvolve(sub, kernel, mode="valid")
    if ocfg.band_nm is None:
        return shadow
    # the band's diffraction blurs the shadow on the sensor: the shadow is cast on the sensor
    # grown by the blur's reach on every side, blurred there, and the sensor cut out. (Blurring
    # the kernel on its own grid instead cuts its fringes off at the grid's edge, and the cut
    # rang into a band of the frame's edges as wide as the blur, by up to the fringes' own
    # amplitude.)
    pad = (
        scipy.fft.next_fast_len(shadow.shape[0], real=True),
        scipy.fft.next_fast_len(shadow.shape[1], real=True),
    )
    spec = scipy.fft.rfft2(shadow, s=pad, workers=-1)
    spec *= _band_filter(
        pad, pitch=p, length_mm=camera.mask_distance_mm * camera.magnification(distance_mm), ocfg=ocfg
    )
    return scipy.fft.irfft2(spec, s=pad, workers=-1)[blur : blur + rows, blur : blur + cols]


#: The margin :func:`shadow_convolution` gives the band's blur, in multiples of its reach at
#: the grid's highest frequency: a frame's edges then match the same pixels of a larger
#: sensor's frame (``tests/pipeline/test_sim_effects.py``).
BAND_BLUR_MARGIN = 2.0


def band_blur_px(camera: CameraModel, distance_mm: float, ocfg: OpticsConfig) -> int:
    """How far (pixels) the band's diffraction spreads the shadow, with the margin
    :data:`BAND_BLUR_MARGIN`: Fresnel diffraction over ``L`` moves frequency ``rho`` by
    ``lambda L rho``, at most ``lambda_max L sqrt(2) / (2 p)`` on the pixel grid's diagonal."""
    assert ocfg.band_nm is not None
    length = camera.mask_distance_mm * camera.magnification(distance_mm)
    reach = ocfg.band_nm[1] * 1e-6 * length * math.sqrt(2.0) / (2.0 * camera.pitch_mm)
    return math.ceil(BAND_BLUR_MARGIN * reach / camera.pitch_mm)


#: Farthest an object may reach beyond the sensor's edge, in sensor sizes: beyond it the
#: renderer would need an extended grid out of proportion (and the unbounded zone plate's
#: fringes there alias on the pixels); such a scene is refused rather than cropped.
MAX_MARGIN_SENSORS = 1


def _outline(
    obj: SceneObject, camera: CameraModel, *, ocfg_obj: ObjectConfig, mask_centre_mm: tuple[float, float]
) -> FloatArray:
    """The sensor positions ``[x, y]`` of the object's outline corners at both ends of its motion."""
    cells_shape = obj.cells_shape()
    pose = ObjectPose.of(obj, cells_shape)
    offsets = motion_offsets(
        ocfg_obj.blur_mm(obj.side_mm, cells_shape[1]),
        angle_deg=ocfg_obj.blur_angle_deg,
        scale=camera.image_scale(pose.depth_range_mm()[0]),
        pitch_mm=camera.pitch_mm,
    )
    return np.concatenate(
        [project(pose.corners((dx, dy)), camera, mask_centre_mm) for dx, dy in offsets[[0, -1]]]
    )


def _margin(
    scene: Scene, camera: CameraModel, *, ocfg_obj: ObjectConfig, mask_centre_mm: tuple[float, float]
) -> int:
    """Pixels beyond the sensor edge that any object's image reaches (its pose, its motion
    and the mask's offset included); :class:`ValueError` beyond :data:`MAX_MARGIN_SENSORS`."""
    rows, cols = camera.shape
    p = camera.pitch_mm
    need = 0.0
    for i, obj in enumerate(scene.objects):
        q = np.abs(_outline(obj, camera, ocfg_obj=ocfg_obj, mask_centre_mm=mask_centre_mm))
        reach = max(float(q[:, 1].max()) - 0.5 * rows * p, float(q[:, 0].max()) - 0.5 * cols * p)
        if reach > MAX_MARGIN_SENSORS * max(rows, cols) * p:
            raise ValueError(
                f"scene object {i} reaches {reach:.2f} mm beyond the sensor's edge on the sensor "
                f"(at most {MAX_MARGIN_SENSORS * max(rows, cols) * p:.2f} mm): move it towards the axis"
            )
        need = max(need, reach)
    return int(max(math.ceil(need / p) + 2, 0))


def in_view_fraction(
    obj: SceneObject, camera: CameraModel, mask_centre_mm: tuple[float, float] = (0.0, 0.0)
) -> float:
    """The fraction of the object's area whose pinhole image falls on the sensor: its outline
    (a quadrilateral, under perspective too) clipped to the sensor, by area."""
    pose = ObjectPose.of(obj, obj.cells_shape())
    poly = project(pose.corners(), camera, mask_centre_mm)
    hw, hh = 0.5 * camera.shape[1] * camera.pitch_mm, 0.5 * camera.shape[0] * camera.pitch_mm
    whole = _area(poly)
    if not whole > 0:
        return 0.0
    for axis, bound, sign in ((0, hw, 1.0), (0, -hw, -1.0), (1, hh, 1.0), (1, -hh, -1.0)):
        poly = _clip(poly, axis=axis, bound=bound, sign=sign)
        if len(poly) < 3:
            return 0.0
    return min(1.0, _area(poly) / whole)


def _area(poly: FloatArray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _clip(poly: FloatArray, *, axis: int, bound: float, sign: float) -> FloatArray:
    """Sutherland-Hodgman: the part of a polygon with ``sign * (p[axis] - bound) <= 0``."""
    out = []
    n = len(poly)
    for k in range(n):
        a, b = poly[k], poly[(k + 1) % n]
        fa, fb = sign * (a[axis] - bound), sign * (b[axis] - bound)
        if fa <= 0:
            out.append(a)
        if (fa < 0 < fb) or (fb < 0 < fa):
            out.append(a + (b - a) * (fa / (fa - fb)))
    return np.array(out).reshape(-1, 2)


def true_camera(scene: Scene) -> tuple[CameraModel, OpticsConfig]:
    """The camera as it really is (mask distance with its error) and the optics config."""
    ocfg = optics_config(scene.effects)
    cam = scene.camera
    if ocfg.distance_error:
        cam = dataclasses.replace(cam, mask_distance_mm=cam.mask_distance_mm * (1.0 + ocfg.distance_error))
    return cam, ocfg


def render_clean(scene: Scene) -> tuple[FloatArray, FloatArray]:
    """The frame before any frame-stage effect (on a ``screen``, its room light included), and
    the objects' pinhole image on the sensor."""
    frame, truth, _, _ = _render_objects(scene)
    return frame, truth


def _render_objects(
    scene: Scene,
) -> tuple[FloatArray, FloatArray, list[dict[str, Any]], dict[str, float] | None]:
    """The objects' frame, their pinhole image, a record per object, and on a screen what its
    light is (:func:`_screen_light`)."""
    cam, ocfg = true_camera(scene)
    ocfg_obj = object_config(scene.effects)
    centre = ocfg.mask_offset_mm
    margin = _margin(scene, cam, ocfg_obj=ocfg_obj, mask_centre_mm=centre)
    rows, cols = cam.shape
    frame = np.zeros((rows, cols))
    truth = np.zeros((rows, cols))
    glare = np.zeros((rows, cols)) if ocfg_obj.screen is not None and ocfg_obj.screen.glare else None
    records = []
    for obj in scene.objects:
        strips = object_strips(obj, cam, margin=margin, mask_centre_mm=centre, ocfg=ocfg_obj)
        for distance, img in strips:
            frame += shadow_convolution(img, cam, distance, margin=margin, ocfg=ocfg)
            truth += img[margin : margin + rows, margin : margin + cols]
        if glare is not None:
            for distance, img in glare_strips(obj, cam, margin=margin, mask_centre_mm=centre, ocfg=ocfg_obj):
                glare += shadow_convolution(img, cam, distance, margin=margin, ocfg=ocfg)
                truth += img[margin : margin + rows, margin : margin + cols]
        fraction = in_view_fraction(obj, cam, centre)
        records.append(
            {
                "kind": obj.kind,
                "payload": obj.payload,
                "distance_mm": obj.distance_mm,
                "depth_range_mm": [strips[0][0], strips[-1][0]] if len(strips) > 1 else [obj.distance_mm] * 2,
                "strips": len(strips),
                "in_view_fraction": fraction,
                "partial_view": fraction < 1.0,
            }
        )
        if ocfg_obj.screen is not None:
            records[-1]["viewing_angle_deg"] = math.degrees(math.acos(min(1.0, viewing_cosine(obj))))
    if ocfg_obj.screen is None:
        return frame, truth, records, None
    lit, light = _screen_light(frame, glare, ocfg_obj.screen)
    return lit, truth, records, light


def _screen_light(
    emitted: FloatArray, glare: FloatArray | None, screen: ScreenConfig
) -> tuple[FloatArray, dict[str, float]]:
    """A screen's frame: the display's light ``emitted`` (at its brightness), the glare's, and
    the room's, uniform at ``room_light`` times the mean of the display's frame at full
    brightness; and what the frame effects must know of it: ``full_scale``, the exposure
    reference, set for the room with the screen at full brightness and no glare (the maximum
    of that frame). The display's light is linear in its brightness, black level included."""
    full = emitted / screen.brightness
    room = screen.room_light * float(np.mean(full))
    frame = emitted + room if glare is None else emitted + glare + room
    light = {
        "brightness": screen.brightness,
        "room_light": room,
        "full_scale": float(np.max(full)) + room,
    }
    return frame, light


def render(scene: Scene, frame_index: int = 0) -> tuple[FloatArray, dict[str, Any]]:
    """A frame of the scene with exactly the scene's effects, and its ground truth.

    ``frame_index`` numbers frames of a recording: it reseeds the noise and drives
    ``exposure_drift``.
    """
    frame, object_image, objects, screen = _render_objects(scene)
    cam, ocfg = true_camera(scene)
    rng = np.random.default_rng([scene.seed, frame_index])
    ctx: dict[str, Any] = {
        "camera": scene.camera,
        "mask_distance_mm": cam.mask_distance_mm,
        "mask_offset_mm": ocfg.mask_offset_mm,
        "frame_index": frame_index,
        "drift_seed": scene.seed,
    }
    if screen is not None:  # the exposure set for the room with the screen at full brightness
        ctx["full_scale"] = screen["full_scale"]
    frame = apply_frame_effects(frame, scene.effects, rng=rng, ctx=ctx)
    truth = {
        "distances_mm": [o.distance_mm for o in scene.objects],
        "codes": [o.payload for o in scene.objects if o.kind == "qr"],
        "object_image": object_image,
        "objects": objects,
    }
    if screen is not None:
        truth["screen"] = screen
    return frame, truth


__all__ = [
    "BAND_BLUR_MARGIN",
    "ObjectPose",
    "band_blur_px",
    "chirp_vector",
    "glare_strips",
    "in_view_fraction",
    "object_strips",
    "overlap_matrix",
    "pinhole_image",
    "project",
    "render",
    "render_clean",
    "shadow_convolution",
    "shadow_terms",
    "strip_count",
    "viewing_cosine",
]
