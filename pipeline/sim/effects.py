"""Named, parameterised effects applied to a clean frame, in the order a scene lists them.

Each effect is a function ``fn(frame, rng, **params) -> frame`` with a declared parameter
table; an effect that a scene does not name is never called, so it costs nothing. Unknown
names and bad parameters are refused with a message naming them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclasses.dataclass(frozen=True)
class Param:
    kind: type
    default: Any = None  # None: required
    check: Callable[[Any], bool] = lambda v: True
    rule: str = ""


@dataclasses.dataclass(frozen=True)
class Effect:
    fn: Callable[..., FloatArray]
    params: Mapping[str, Param]
    doc: str


EFFECTS: dict[str, Effect] = {}


def _effect(
    name: str, doc: str, **params: Param
) -> Callable[[Callable[..., FloatArray]], Callable[..., FloatArray]]:
    def register(fn: Callable[..., FloatArray]) -> Callable[..., FloatArray]:
        EFFECTS[name] = Effect(fn, params, doc)
        return fn

    return register


def _finite_positive(v: Any) -> bool:
    return math.isfinite(v) and v > 0


@_effect(
    "gaussian_noise",
    "white Gaussian noise at a signal-to-noise ratio (dB) against the fringe signal, "
    "i.e. the variance of the frame about its mean",
    snr_db=Param(float, check=math.isfinite, rule="a finite number"),
)
def gaussian_noise(frame: FloatArray, rng: np.random.Generator, snr_db: float) -> FloatArray:
    signal_var = float(np.var(frame))
    sigma = math.sqrt(signal_var / 10.0 ** (snr_db / 10.0)) if signal_var > 0 else 0.0
    return frame + rng.normal(0.0, sigma, frame.shape)


@_effect(
    "quantize",
    "ADC: scale so the frame's maximum sits at `exposure` of full scale, round to `bits`; "
    "`alignment` msb shifts the code to the top of a 16-bit container",
    bits=Param(int, check=lambda v: 1 <= v <= 16, rule="an integer in 1..16"),
    exposure=Param(float, default=0.9, check=lambda v: 0 < v <= 1, rule="in (0, 1]"),
    alignment=Param(str, default="lsb", check=lambda v: v in ("lsb", "msb"), rule="'lsb' or 'msb'"),
)
def quantize(
    frame: FloatArray, rng: np.random.Generator, bits: int, exposure: float = 0.9, alignment: str = "lsb"
) -> FloatArray:
    full = float(2**bits - 1)
    peak = float(np.max(frame)) if frame.size else 0.0
    scale = exposure * full / peak if peak > 0 else 0.0
    codes = np.clip(np.rint(frame * scale), 0.0, full)
    if alignment == "msb":
        codes *= float(2 ** (16 - bits))
    return codes


def validate_effect(effect: Any) -> None:
    """Raise ``ValueError`` naming the effect and parameter that is wrong."""
    if not isinstance(effect, Mapping) or "name" not in effect:
        raise ValueError(f"an effect must be an object with a 'name', got {effect!r}")
    name = effect["name"]
    if name not in EFFECTS:
        raise ValueError(f"unknown effect {name!r}; known: {', '.join(sorted(EFFECTS))}")
    spec = EFFECTS[name]
    unknown = sorted(set(effect) - {"name"} - set(spec.params))
    if unknown:
        raise ValueError(f"effect {name!r} has unknown parameters: {', '.join(unknown)}")
    for pname, param in spec.params.items():
        if pname not in effect:
            if param.default is None:
                raise ValueError(f"effect {name!r} needs parameter {pname!r}")
            continue
        value = effect[pname]
        ok_type = isinstance(value, param.kind) or (param.kind is float and isinstance(value, int))
        if isinstance(value, bool) or not ok_type or not param.check(value):
            raise ValueError(f"effect {name!r} parameter {pname!r} must be {param.rule}, got {value!r}")


def apply_effects(
    frame: FloatArray, effects: tuple[Mapping[str, Any], ...], rng: np.random.Generator
) -> FloatArray:
    for effect in effects:
        validate_effect(effect)
        spec = EFFECTS[effect["name"]]
        params = {k: v for k, v in effect.items() if k != "name"}
        frame = spec.fn(frame, rng, **params)
    return frame
