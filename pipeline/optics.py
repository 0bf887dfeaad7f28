"""Camera model of an FZA lensless camera and its geometric transfer function.

A scene point at distance ``z`` in front of a Fresnel zone aperture (FZA) that sits a
distance ``d`` before the sensor casts the mask's shadow magnified by ``1 + d/z``. For a
Gabor zone plate of zone radius ``r1`` the shadow is

    T(r) = 1/2 + 1/2 cos(pi r^2 / r1'^2),     r1' = (1 + d/z) r1,

and the frame is the convolution of the (inverted, demagnified) scene with T. Everything a
reconstruction needs from the optics is the discrete transfer function of that convolution
on the sensor grid, which is what this module builds.

Sampling
--------
The zone pattern is a chirp: its local spatial frequency at radius r is r / r1'^2. Its
Fourier transform is again a chirp, ``r1'^2 sin(pi r1'^2 rho^2)`` (plus the DC term), whose
phase changes by ``2 pi r1'^2 rho d_rho`` between frequency samples. With N samples of pitch
p along an axis:

* the spatial pattern is free of aliasing when its frequency at the frame edge,
  ``N p / (2 r1'^2)``, stays below Nyquist ``1 / (2 p)``, i.e. ``N <= r1'^2 / p^2``;
* the analytic spectrum is free of aliasing when ``N >= r1'^2 / p^2``.

Both presets (and most practical working sizes) have ``N < r1'^2 / p^2``: there the analytic
chirp is aliased and the right discrete transfer function is the DFT of the sampled zone
pattern (which is exactly the circular convolution the camera performs on the pixel grid).
The pattern is separable, ``exp(i pi (x^2 + y^2) / r1'^2) = c(x) c(y)``, so the choice is made
per axis and only two 1-D transforms are needed for any frame shape, square or not. At
``N = r1'^2 / p^2`` (N even) both constructions agree exactly (a discrete Gauss sum), which the
tests check.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

MaskKind = Literal["gabor", "binary"]


@dataclasses.dataclass(frozen=True)
class CameraModel:
    """Geometry of an FZA camera. Lengths in millimetres.

    Attributes
    ----------
    pitch_mm: pixel pitch of the (possibly binned) sensor.
    zone_radius_mm: r1, radius of the first zone of the mask.
    mask_distance_mm: d, distance from the mask to the sensor.
    shape: sensor shape (rows, columns).
    bit_depth: bits per pixel of the raw data.
    mask: ``"gabor"`` (sinusoidal zone plate, the paper's model) or ``"binary"``
        (the fabricated FZP; the reconstruction still uses the Gabor model).
    name: preset name or a free label.
    wavelength_band_nm: the illumination band; when given, the transfer function includes
        the mask's broadband Fresnel diffraction over d (:func:`diffraction_contrast`),
        sampled every ``wavelength_step_nm``. Without it, the paper's geometric model.
    line_time_us: the rolling shutter's row-to-row time, where known (flicker periods).
    """

    pitch_mm: float
    zone_radius_mm: float
    mask_distance_mm: float
    shape: tuple[int, int] = (512, 512)
    bit_depth: int = 12
    mask: MaskKind = "gabor"
    name: str = "custom"
    wavelength_band_nm: tuple[float, float] | None = None
    wavelength_step_nm: float = 10.0
    #: the rolling shutter's time from one sensor row's exposure to the next's, where known;
    #: with the mains frequency it fixes the period of a lamp's flicker bands
    #: (pipeline.flicker). Not optics: the operator caches keyed by the camera ignore it.
    line_time_us: float | None = dataclasses.field(default=None, compare=False)

    def __post_init__(self) -> None:
        for field in ("pitch_mm", "zone_radius_mm", "mask_distance_mm"):
            value = getattr(self, field)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"camera {field} must be a positive finite number, got {value!r}")
        if len(self.shape) != 2 or any(int(n) < 1 for n in self.shape):
            raise ValueError(f"camera shape must be two positive integers, got {self.shape!r}")
        object.__setattr__(self, "shape", (int(self.shape[0]), int(self.shape[1])))
        if not (1 <= int(self.bit_depth) <= 32):
            raise ValueError(f"camera bit_depth must be in 1..32, got {self.bit_depth!r}")
        if self.mask not in ("gabor", "binary"):
            raise ValueError(f"camera mask must be 'gabor' or 'binary', got {self.mask!r}")
        if self.wavelength_band_nm is not None:
            band = tuple(float(v) for v in self.wavelength_band_nm)
            if len(band) != 2 or not (0 < band[0] <= band[1] < 1e5):
                raise ValueError(
                    f"camera wavelength_band_nm must be [min, max] in nm, got {self.wavelength_band_nm!r}"
                )
            object.__setattr__(self, "wavelength_band_nm", band)
        if not (math.isfinite(self.wavelength_step_nm) and self.wavelength_step_nm > 0):
            raise ValueError(f"camera wavelength_step_nm must be positive, got {self.wavelength_step_nm!r}")
        lt = self.line_time_us
        if lt is not None and (
            isinstance(lt, bool) or not (isinstance(lt, (int, float)) and math.isfinite(lt) and lt > 0)
        ):
            raise ValueError(f"camera line_time_us must be a positive number, got {lt!r}")

    # -- geometry ---------------------------------------------------------------------------
    def magnification(self, distance_mm: float) -> float:
        """Shadow magnification ``1 + d/z`` of the mask for a point at ``distance_mm``."""
        _check_distance(distance_mm)
        return 1.0 + self.mask_distance_mm / distance_mm

    def shadow_zone_radius_mm(self, distance_mm: float) -> float:
        """r1' = (1 + d/z) r1, the zone radius of the shadow on the sensor."""
        return self.magnification(distance_mm) * self.zone_radius_mm

    def distance_from_shadow_radius(self, shadow_radius_mm: float) -> float:
        """Inverse of :meth:`shadow_zone_radius_mm`: the z whose shadow has radius r1'."""
        ratio = shadow_radius_mm / self.zone_radius_mm
        if ratio <= 1.0:
            return math.inf
        return self.mask_distance_mm / (ratio - 1.0)

    def image_scale(self, distance_mm: float) -> float:
        """Pinhole demagnification d/z: object millimetres to sensor millimetres."""
        _check_distance(distance_mm)
        return self.mask_distance_mm / distance_mm

    def sampling_ratio(self, distance_mm: float) -> float:
        """``r1'^2 / p^2``: the frame size at which both domains are exactly sampled."""
        return self.shadow_zone_radius_mm(distance_mm) ** 2 / self.pitch_mm**2

    def spatially_sampled(self, distance_mm: float, n: int | None = None) -> bool:
        """True when the zone pattern over ``n`` pixels (default: the larger side) is
        free of aliasing, i.e. ``n <= r1'^2 / p^2``."""
        n = max(self.shape) if n is None else n
        return n <= self.sampling_ratio(distance_mm)

    def finest_zone_period_mm(self, distance_mm: float) -> float:
        """Period of the zone pattern's finest fringe on the sensor (at the frame corner)."""
        half_diagonal = 0.5 * self.pitch_mm * math.hypot(*self.shape)
        return self.shadow_zone_radius_mm(distance_mm) ** 2 / half_diagonal

    def binned(self, factor: int) -> CameraModel:
        """The same camera read out with ``factor x factor`` binning (frame cropped to a
        multiple of the factor)."""
        if factor < 1:
            raise ValueError(f"binning factor must be >= 1, got {factor}")
        if factor == 1:
            return self
        rows, cols = self.shape
        return dataclasses.replace(
            self,
            pitch_mm=self.pitch_mm * factor,
            shape=(max(rows // factor, 1), max(cols // factor, 1)),
            name=f"{self.name}/bin{factor}",
        )

    def with_shape(self, shape: tuple[int, int]) -> CameraModel:
        return dataclasses.replace(self, shape=(int(shape[0]), int(shape[1])))

    # -- serialisation ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "pitch_mm": self.pitch_mm,
            "zone_radius_mm": self.zone_radius_mm,
            "mask_distance_mm": self.mask_distance_mm,
            "shape": list(self.shape),
            "bit_depth": self.bit_depth,
            "mask": self.mask,
            **(
                {
                    "wavelength_band_nm": list(self.wavelength_band_nm),
                    "wavelength_step_nm": self.wavelength_step_nm,
                }
                if self.wavelength_band_nm is not None
                else {}
            ),
            **({"line_time_us": self.line_time_us} if self.line_time_us is not None else {}),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CameraModel:
        """Build a camera from a mapping with at least ``pitch_mm``, ``zone_radius_mm`` and
        ``mask_distance_mm``; unknown keys are an error (they are usually typos)."""
        if not isinstance(data, Mapping):
            raise ValueError("camera description must be a JSON object")
        required = ("pitch_mm", "zone_radius_mm", "mask_distance_mm")
        missing = [k for k in required if k not in data]
        if missing:
            raise ValueError(f"camera description lacks {', '.join(missing)}")
        known = {
            "name",
            "shape",
            "bit_depth",
            "mask",
            "wavelength_band_nm",
            "wavelength_step_nm",
            "line_time_us",
            *required,
        }
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"camera description has unknown keys: {', '.join(unknown)}")
        kwargs: dict[str, Any] = {k: data[k] for k in required}
        for k in required:
            if isinstance(kwargs[k], bool) or not isinstance(kwargs[k], (int, float)):
                raise ValueError(f"camera {k} must be a number, got {kwargs[k]!r}")
            kwargs[k] = float(kwargs[k])
        if "shape" in data:
            shape = data["shape"]
            if not (isinstance(shape, (list, tuple)) and len(shape) == 2):
                raise ValueError(f"camera shape must be [rows, columns], got {shape!r}")
            kwargs["shape"] = (int(shape[0]), int(shape[1]))
        if "bit_depth" in data:
            kwargs["bit_depth"] = int(data["bit_depth"])
        if "mask" in data:
            kwargs["mask"] = data["mask"]
        if data.get("wavelength_band_nm") is not None:
            band = data["wavelength_band_nm"]
            if not (isinstance(band, (list, tuple)) and len(band) == 2):
                raise ValueError(f"camera wavelength_band_nm must be [min, max], got {band!r}")
            kwargs["wavelength_band_nm"] = (float(band[0]), float(band[1]))
        if "wavelength_step_nm" in data:
            kwargs["wavelength_step_nm"] = float(data["wavelength_step_nm"])
        if data.get("line_time_us") is not None:
            kwargs["line_time_us"] = data["line_time_us"]
        kwargs["name"] = str(data.get("name", "custom"))
        return cls(**kwargs)


PRESETS: dict[str, CameraModel] = {
    # The paper's simulation: 10 um pixels, 512 x 512.
    "paper-sim": CameraModel(
        pitch_mm=0.010,
        zone_radius_mm=0.3,
        mask_distance_mm=2.5,
        shape=(512, 512),
        bit_depth=12,
        name="paper-sim",
    ),
    # The Imaging Source DFM 37UX178 (Sony IMX178): 2.4 um pixels, 3072 x 2048, 12-bit.
    "dfm37ux178": CameraModel(
        pitch_mm=0.0024,
        zone_radius_mm=0.3,
        mask_distance_mm=2.5,
        shape=(2048, 3072),
        bit_depth=12,
        name="dfm37ux178",
    ),
}


def get_camera(name_or_mapping: str | Mapping[str, Any] | CameraModel) -> CameraModel:
    """A preset by name, a camera from a mapping, or the camera itself."""
    if isinstance(name_or_mapping, CameraModel):
        return name_or_mapping
    if isinstance(name_or_mapping, str):
        try:
            return PRESETS[name_or_mapping]
        except KeyError:
            raise ValueError(
                f"unknown camera preset {name_or_mapping!r}; known: {', '.join(sorted(PRESETS))}"
            ) from None
    return CameraModel.from_dict(name_or_mapping)


def _check_distance(distance_mm: float) -> None:
    if not (math.isfinite(distance_mm) and distance_mm > 0):
        raise ValueError(f"object distance must be a positive finite number, got {distance_mm!r}")


# -- transfer function ----------------------------------------------------------------------
def chirp_spectrum_1d(n: int, pitch_mm: float, shadow_radius_mm: float) -> npt.NDArray[np.complex128]:
    """DFT (length ``n``, numpy order) of the 1-D chirp ``exp(i pi x^2 / r1'^2)`` sampled on a
    circular grid centred on index 0, built in the domain that is adequately sampled.

    Spatial domain when ``n <= r1'^2 / p^2`` (the pattern itself is sampled finely enough:
    its DFT is the exact circular kernel), otherwise the analytic continuous transform
    ``r1' e^{i pi/4} exp(-i pi r1'^2 u^2) / p`` sampled at ``u = k / (n p)``.
    """
    a2 = shadow_radius_mm**2
    if n <= a2 / pitch_mm**2:
        idx = np.arange(n)
        x = np.where(idx <= n // 2, idx, idx - n) * pitch_mm
        return np.fft.fft(np.exp(1j * np.pi * x * x / a2))
    u = np.fft.fftfreq(n, d=pitch_mm)
    return (math.sqrt(a2) / pitch_mm) * np.exp(1j * np.pi / 4) * np.exp(-1j * np.pi * a2 * u * u)


def band_contrast(
    rho2: npt.NDArray[np.floating[Any]],
    band_nm: tuple[float, float],
    *,
    step_nm: float,
    length_mm: float = 1.0,
) -> npt.NDArray[np.float64]:
    """The model of broadband diffraction: the band average of ``cos(pi lambda L rho^2)``,
    the fringe contrast left at spatial frequency ``rho`` (``rho2 = rho^2``, cycles^2/mm^2)
    after Fresnel diffraction of the mask over ``L = d (1 + d/z)``, for wavelengths
    ``band_nm`` sampled every ``step_nm``, evaluated at every point of ``rho2`` (float64).

    Everything that models the band, the simulator's frames and the cameras' transfer
    functions, evaluates this function; they differ only in how they tabulate it
    (:func:`diffraction_contrast`, :func:`_contrast_table`)."""
    lams = np.arange(band_nm[0], band_nm[1] + 1e-9, step_nm) * 1e-6  # nm -> mm
    x = np.asarray(rho2, dtype=np.float64)
    total = np.zeros(x.shape)
    for lam in lams:  # one wavelength at a time: no (wavelengths x points) temporary
        total += np.cos(np.pi * length_mm * lam * x)
    return total / len(lams)


def diffraction_contrast(
    rho2: npt.NDArray[np.floating[Any]], band_nm: tuple[float, float], *, step_nm: float, length_mm: float
) -> npt.NDArray[np.float64]:
    """:func:`band_contrast` on an arbitrary grid of ``rho^2`` for one ``L``, linearly
    interpolated in a table over the grid's own range (the simulator's evaluation: one
    kernel per object, where accuracy matters more than the cost of a fresh table)."""
    flat = np.asarray(rho2, dtype=np.float64).ravel()
    top = float(flat.max()) if flat.size else 0.0
    table_x = np.linspace(0.0, top, 4097)
    table = band_contrast(table_x, band_nm, step_nm=step_nm, length_mm=length_mm)
    return np.interp(flat, table_x, table).reshape(np.shape(rho2))


@dataclasses.dataclass(frozen=True)
class TransferFactors:
    """The transfer function's fringe part as its factors: ``G = 1/2 Re(cy cx) * contrast``,
    an outer product of two 1-D chirp spectra (``cy`` over the rows, ``cx`` over the half
    spectrum's columns) times the band's fringe contrast (``None`` without a band). A sum
    ``sum(A * G)`` over the half spectrum is then two matrix-vector products, without ``G``."""

    cy: npt.NDArray[np.complex128]
    cx: npt.NDArray[np.complex128]
    contrast: npt.NDArray[np.float32] | None


def transfer_factors(
    camera: CameraModel, distance_mm: float, shape: tuple[int, int] | None = None, *, diffraction: bool = True
) -> TransferFactors:
    """The factors of :func:`transfer_function`'s fringe part (``include_dc=False``)."""
    rows, cols = camera.shape if shape is None else shape
    a = camera.shadow_zone_radius_mm(distance_mm)
    cy = chirp_spectrum_1d(rows, camera.pitch_mm, a)
    cx = chirp_spectrum_1d(cols, camera.pitch_mm, a)[: cols // 2 + 1]
    contrast = None
    if diffraction and camera.wavelength_band_nm is not None:
        # a camera with an illumination band: the shadow's fringes lose contrast with
        # frequency as the mask diffracts (see diffraction_contrast)
        length = camera.mask_distance_mm * camera.magnification(distance_mm)
        contrast = _contrast_on_grid(
            rows,
            cols=cols,
            pitch_mm=camera.pitch_mm,
            band_nm=camera.wavelength_band_nm,
            step_nm=camera.wavelength_step_nm,
            length_mm=length,
        )
    return TransferFactors(cy, cx, contrast)


def transfer_function(
    camera: CameraModel,
    distance_mm: float,
    shape: tuple[int, int] | None = None,
    *,
    dtype: npt.DTypeLike = np.float32,
    include_dc: bool = True,
    diffraction: bool = True,
) -> npt.NDArray[np.floating[Any]]:
    """Real rFFT-domain transfer function ``G`` of the Gabor FZA at ``distance_mm``.

    ``irfft2(G * rfft2(o))`` is the circular convolution of ``o`` with the sampled shadow
    ``T = 1/2 + 1/2 cos(pi r^2 / r1'^2)`` (sum over pixels, no area factor). ``G`` is real
    because T is real and even. Shape ``(rows, cols // 2 + 1)``.

    With ``include_dc=False`` the constant 1/2 of T is dropped; the fringe part alone is
    ``1/2 Re(C_y C_x)``, of peak magnitude about ``r1'^2 / (2 p^2)``.
    """
    rows, cols = camera.shape if shape is None else shape
    f = transfer_factors(camera, distance_mm, (rows, cols), diffraction=diffraction)
    # Re(cy cx) = Re cy Re cx - Im cy Im cx, as two real outer products in the target dtype.
    g = np.multiply.outer(f.cy.real.astype(dtype), f.cx.real.astype(dtype))
    g -= np.multiply.outer(f.cy.imag.astype(dtype), f.cx.imag.astype(dtype))
    g *= 0.5
    if f.contrast is not None:
        g *= f.contrast.astype(g.dtype, copy=False)
    if include_dc:
        g[0, 0] += 0.5 * rows * cols
    return g


#: Samples of the contrast table over [0, 2 d rho_max^2] (phase steps of ~2e-3 rad at 700 nm
#: on a 10 um grid; the nearest sample's error is below 1e-3).
_TABLE_SAMPLES = 1 << 15


@functools.lru_cache(maxsize=4)
def _rho2_grid(rows: int, cols: int, pitch_mm: float) -> npt.NDArray[np.float64]:
    fy = np.fft.fftfreq(rows, d=pitch_mm)[:, None]
    fx = np.fft.rfftfreq(cols, d=pitch_mm)[None, :]
    out = fy * fy + fx * fx
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=8)
def _contrast_table(band_nm: tuple[float, float], step_nm: float, top: float) -> npt.NDArray[np.float32]:
    """:func:`band_contrast` as a function of ``t = L rho^2`` on ``[0, top]`` (``L = 1``), the
    reconstruction's tabulation: one table serves every distance of a camera, where the
    transfer function is rebuilt for every focus plane and a fresh table per plane would
    cost more than the plane itself."""
    out = band_contrast(np.linspace(0.0, top, _TABLE_SAMPLES), band_nm, step_nm=step_nm).astype(np.float32)
    out.flags.writeable = False
    return out


def _contrast_on_grid(
    rows: int, *, cols: int, pitch_mm: float, band_nm: tuple[float, float], step_nm: float, length_mm: float
) -> npt.NDArray[np.float32]:
    """The band's fringe contrast on the half-spectrum grid for ``L = length_mm``: one table
    per camera (``t = L rho^2`` covers every distance beyond d, where L < 2 d), then a
    nearest-sample lookup per plane, which costs a fraction of interpolating a fresh table.
    The nearest sample is within 1e-3 of :func:`band_contrast` (see ``_TABLE_SAMPLES``)."""
    rho2 = _rho2_grid(rows, cols, pitch_mm)
    top = 2.0 * length_mm * float(rho2.max()) if length_mm > 0 else 1.0
    # quantise the table's range so that nearby distances share one table
    top = 2.0 ** math.ceil(math.log2(max(top, 1e-12)))
    table = _contrast_table(tuple(band_nm), float(step_nm), top)  # type: ignore[arg-type]
    idx = np.rint(rho2 * (length_mm * (_TABLE_SAMPLES - 1) / top)).astype(np.intp)
    return table[np.minimum(idx, _TABLE_SAMPLES - 1)]


def fringe_gain(camera: CameraModel, distance_mm: float) -> float:
    """Peak gain ``r1'^2 / (2 p^2)`` of the fringe part of the transfer function."""
    return camera.shadow_zone_radius_mm(distance_mm) ** 2 / (2.0 * camera.pitch_mm**2)


def fringe_transfer_function(
    camera: CameraModel,
    distance_mm: float,
    *,
    shape: tuple[int, int] | None = None,
    dtype: npt.DTypeLike = np.float32,
) -> npt.NDArray[np.floating[Any]]:
    """The fringe part of :func:`transfer_function` (DC removed) at unit peak gain, divided
    by :func:`fringe_gain`, with its DC bin zero (the sampled fringe has a small mean; the
    pedestal carries neither focus nor the object). The back propagation filters with it
    (pipeline.backprop) and ADMM's forward model is it (pipeline.admm), so one ``tau`` and
    one focus metric scale serve every distance and frame size."""
    g = transfer_function(camera, distance_mm, shape, dtype=dtype, include_dc=False)
    g *= np.asarray(1.0 / fringe_gain(camera, distance_mm), dtype=g.dtype)
    g[0, 0] = 0.0
    return g


def zone_pattern(
    camera: CameraModel, distance_mm: float, shape: tuple[int, int] | None = None
) -> npt.NDArray[np.float64]:
    """The sampled shadow T on a grid centred in the frame (for display and tests)."""
    rows, cols = camera.shape if shape is None else shape
    a2 = camera.shadow_zone_radius_mm(distance_mm) ** 2
    y = (np.arange(rows) - rows // 2) * camera.pitch_mm
    x = (np.arange(cols) - cols // 2) * camera.pitch_mm
    r2 = y[:, None] ** 2 + x[None, :] ** 2
    return 0.5 + 0.5 * np.cos(np.pi * r2 / a2)
