"""Calibration of the mask geometry from frames of a target at known distances.

Autofocus measures the shadow's zone radius ``r1'``, not the distance: ``z`` follows from
``r1' = (1 + d/z) r1``, so an error in the assumed mask distance ``d`` (or in ``r1``) biases
every distance found. The relation is linear in ``1/z``,

    r1'(z) = r1 + (r1 d) / z,

so frames at two or more known distances determine both: a least-squares line through
``(1/z_i, r1'_i)`` has intercept ``r1`` and slope ``r1 d``. The residuals of the fit say how
well the model holds.

The mask's lateral offset ``m`` moves the shadow of a point at lateral position ``X`` to
``m (1 + d/z) - X d/z`` on the sensor: reconstructions are translated by it, which costs
nothing in decoding (the model is shift-invariant) but misplaces the code. With the target
centred on the optical axis (``X = 0``), the centre ``c`` of the decoded code in the
reconstruction (sensor orientation, about the pixel grid's centre ``(N - 1) / 2``) gives
``m = c / (1 + d/z)``; the median over the frames that decode is reported.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from .optics import CameraModel


@dataclasses.dataclass(frozen=True)
class Calibration:
    camera: CameraModel
    zone_radius_mm: float
    mask_distance_mm: float
    shadow_radii_mm: tuple[float, ...]
    residuals_mm: tuple[float, ...]
    distance_errors_before: tuple[float, ...]
    distance_errors_after: tuple[float, ...]
    mask_offset_mm: tuple[float, float] | None = None  # (x, y); None when no frame decoded
    frames_fitted: tuple[int, ...] = ()  # the frames the fit used (see _frames_to_fit)

    def to_dict(self) -> dict[str, Any]:
        return {
            "zone_radius_mm": self.zone_radius_mm,
            "mask_distance_mm": self.mask_distance_mm,
            "shadow_radii_mm": list(self.shadow_radii_mm),
            "fit_residuals_mm": list(self.residuals_mm),
            "relative_distance_errors_before": list(self.distance_errors_before),
            "relative_distance_errors_after": list(self.distance_errors_after),
            "mask_offset_mm": None if self.mask_offset_mm is None else list(self.mask_offset_mm),
            "frames_fitted": list(self.frames_fitted),
        }


@dataclasses.dataclass(frozen=True)
class FrameMeasurement:
    """What one scan of a calibration frame says: the shadow zone radius r1' at the distance
    the scan reports, the decoded code's centre in pixels of the sensor's orientation, about
    the pixel grid's centre, at the scan's binning (``None`` if no code decoded), and whether
    that distance comes from the shadow fit of the decoded code (pipeline.refine)."""

    shadow_radius_mm: float
    code_centre_px: tuple[float, float] | None
    binning: int
    refined: bool = False  # the distance is the decoded code's shadow fit, not the focus search's


def measure_frame(
    frame: npt.ArrayLike, camera: CameraModel, z_range_mm: tuple[float, float]
) -> FrameMeasurement:
    """Scan ``frame`` once. The distance is the scan's own (fitted from the decoded code's
    shadow, or the W-T-N focus search's, noise-corrected, where no code decoded), so the
    fitted d absorbs exactly the bias the scan has."""
    from .scan import ScanOptions, scan  # scan imports this module's neighbours; keep it light

    result = scan(frame, camera, ScanOptions(z_range_mm=z_range_mm, keep_images=False, confirm=False))
    radius = camera.shadow_zone_radius_mm(result.distance_mm)
    fit = result.quality.distance_refinement
    refined = fit is not None and fit.accepted
    if not result.codes or not result.codes[0].corners:
        return FrameMeasurement(radius, None, result.binning, refined)
    shape = np.asarray(frame).shape
    rows, cols = shape[0] // result.binning, shape[1] // result.binning
    r0, c0, w_rows, w_cols = result.window
    col, row = np.asarray(result.codes[0].corners, dtype=np.float64).mean(axis=0)
    # the decoded image is rotated by 180 degrees from the sensor's orientation, and covers
    # the scan's window of the binned frame
    centre = (c0 + (w_cols - 1) - col - (cols - 1) / 2, r0 + (w_rows - 1) - row - (rows - 1) / 2)
    return FrameMeasurement(radius, centre, result.binning, refined)


def mask_offset(
    measurement: FrameMeasurement, camera: CameraModel, distance_mm: float
) -> tuple[float, float] | None:
    """Mask offset ``(x, y)`` in mm from an on-axis code at ``distance_mm`` (see the module
    docstring), or ``None`` if no code decoded."""
    if measurement.code_centre_px is None:
        return None
    scale = camera.pitch_mm * measurement.binning / camera.magnification(distance_mm)
    x_px, y_px = measurement.code_centre_px
    return (x_px * scale, y_px * scale)


def calibrate(
    frames: Sequence[npt.ArrayLike],
    distances_mm: Sequence[float],
    camera: CameraModel,
    *,
    z_range_mm: tuple[float, float] = (80.0, 500.0),
    fit_zone_radius: bool = False,
) -> Calibration:
    """Estimate the mask distance (and, with ``fit_zone_radius``, r1 too) from frames of a
    target at known distances. With ``r1`` fixed (the mask's design value, usually known to
    lithographic precision) one distance suffices; fitting both needs two or more."""
    if len(frames) != len(distances_mm) or not frames:
        raise ValueError("calibration needs as many known distances as frames, at least one")
    z = np.asarray(distances_mm, dtype=np.float64)
    if not np.all(np.isfinite(z) & (z > 0)):
        raise ValueError("known distances must be positive numbers")
    if fit_zone_radius and len(np.unique(z)) < 2:
        raise ValueError("fitting r1 as well needs frames at two or more different distances")
    measured = [measure_frame(f, camera, z_range_mm) for f in frames]
    radii = np.array([m.shadow_radius_mm for m in measured])
    inv_z = 1.0 / z
    used = _frames_to_fit(measured, z, fit_zone_radius)
    if fit_zone_radius:
        slope, intercept = np.polyfit(inv_z[used], radii[used], 1)
        r1 = float(intercept)
        d = float(slope / intercept)
    else:
        r1 = camera.zone_radius_mm
        # least squares of radii - r1 = (r1 d) / z with r1 fixed
        d = float(np.dot(inv_z[used], radii[used] - r1) / (r1 * np.dot(inv_z[used], inv_z[used])))
    if not (math.isfinite(d) and d > 0 and math.isfinite(r1) and r1 > 0):
        raise ValueError(f"the fit is not physical (d = {d:.4g} mm, r1 = {r1:.4g} mm): check the distances")
    fitted = dataclasses.replace(
        camera, zone_radius_mm=r1, mask_distance_mm=d, name=f"{camera.name}/calibrated"
    )
    residuals = radii - (r1 + r1 * d * inv_z)
    before = [abs(camera.distance_from_shadow_radius(a) - zi) / zi for a, zi in zip(radii, z, strict=True)]
    after = [abs(fitted.distance_from_shadow_radius(a) - zi) / zi for a, zi in zip(radii, z, strict=True)]
    offsets = [mask_offset(m, fitted, float(zi)) for m, zi in zip(measured, z, strict=True)]
    found = np.array([o for o in offsets if o is not None])
    offset = None if found.size == 0 else (float(np.median(found[:, 0])), float(np.median(found[:, 1])))
    return Calibration(
        camera=fitted,
        zone_radius_mm=r1,
        mask_distance_mm=d,
        shadow_radii_mm=tuple(float(a) for a in radii),
        residuals_mm=tuple(float(r) for r in residuals),
        distance_errors_before=tuple(float(e) for e in before),
        distance_errors_after=tuple(float(e) for e in after),
        mask_offset_mm=offset,
        frames_fitted=tuple(int(i) for i in used),
    )


def _frames_to_fit(
    measured: Sequence[FrameMeasurement], z: npt.NDArray[np.float64], fit_zone_radius: bool
) -> npt.NDArray[np.intp]:
    """The frames whose distance is the decoded code's shadow fit, when they suffice for the
    fit (one frame; two distances with ``fit_zone_radius``), else all frames. A focus search
    scatters by several times the fit's error from frame to frame, so the frames that did not
    decode (at low light, many) would pull d away from what the decoded ones agree on."""
    refined = np.flatnonzero([m.refined for m in measured])
    enough = refined.size >= 1 and (not fit_zone_radius or np.unique(z[refined]).size >= 2)
    return refined if enough else np.arange(len(measured))
