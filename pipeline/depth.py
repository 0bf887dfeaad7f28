"""The depth variable of every search over the object distance.

Depth enters the camera model only through the shadow's zone radius
``r1' = (1 + d/z) r1``, so the focus search (pipeline.autofocus) and the shadow fit
(pipeline.refine) both search in

    s = (1 + d/z)^2,

the squared shadow magnification (``d`` the mask distance), in which a focus curve is close
to symmetric about its peak and a bounded Brent search converges in few steps. This module
holds the two conversions and the tolerance in ``s`` that gives a relative precision in
``z``.
"""

from __future__ import annotations

import math


def s_of_z(mask_distance_mm: float, distance_mm: float) -> float:
    """``s = (1 + d/z)^2`` of the object distance ``z``."""
    m = 1.0 + mask_distance_mm / distance_mm
    return m * m


def z_of_s(mask_distance_mm: float, s: float) -> float:
    """The object distance ``z = d / (sqrt(s) - 1)`` of the depth variable ``s``."""
    return mask_distance_mm / (math.sqrt(s) - 1.0)


def s_tolerance(s: float, relative_z: float) -> float:
    """The step in ``s`` at ``s`` that moves ``z`` by the fraction ``relative_z``:
    ``ds/s = 2 (d/z) / (1 + d/z) dz/z`` with ``1 + d/z = sqrt(s)``. It is the ``xatol`` a
    bounded Brent search in ``s`` is given for that precision in ``z``."""
    root = math.sqrt(s)
    return relative_z * 2.0 * (root - 1.0) / root * s
