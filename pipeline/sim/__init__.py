"""Scene simulator: frames of an FZA camera from a scene description.

A :class:`~pipeline.sim.scene.Scene` names its objects, their distances and an explicit list
of effects; :func:`~pipeline.sim.render.render` applies exactly those effects and nothing
else. With no effects the frame is the linear geometric model (pinhole image convolved with
the Gabor zone-plate shadow), in floating point.

An object faces the camera unless its scene says otherwise: ``rotation_deg`` turns it in its
plane, ``tilt_deg`` / ``tilt_axis_deg`` tilt its plane (it is then rendered as strips, each
convolved with the shadow at its own distance). The truth of a render says, per object, how
much of it is in view (``in_view_fraction``) and over which distances it lies.
"""

from .effects import EFFECTS, validate_effects
from .qr import qr_modules
from .render import render, render_clean
from .scene import Scene, SceneObject, qr_scene

__all__ = [
    "EFFECTS",
    "Scene",
    "SceneObject",
    "qr_modules",
    "qr_scene",
    "render",
    "render_clean",
    "validate_effects",
]
