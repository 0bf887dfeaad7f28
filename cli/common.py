"""What every subcommand shares: its one-line errors, the exit status, and the arguments that
name a camera, a scene or the scan settings."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fzascan.drivers.factory import CameraError, load_camera
from fzascan.drivers.sim import SceneError, load_scene
from fzascan.pipeline.admm import ADMMParams
from fzascan.pipeline.decode import DECODERS, DEFAULT_ORDER
from fzascan.pipeline.optics import CameraModel
from fzascan.pipeline.scan import ScanOptions

EXIT_BAD_INPUT = 2


class CliError(Exception):
    """A usage or input problem reported as one line, exit status 2."""


def camera_model(spec: str) -> CameraModel:
    """A preset's name or a camera JSON file, as a :class:`CameraModel`."""
    try:
        return load_camera(spec)
    except CameraError as exc:
        raise CliError(str(exc)) from None


def scene_file(path: Path) -> Any:
    try:
        return load_scene(path)
    except SceneError as exc:
        raise CliError(str(exc)) from None


def non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError("must be >= 0")
    return value


def add_scan_options(sp: argparse.ArgumentParser) -> None:
    """The scan settings ``scan`` and ``batch`` share (``batch`` must scan as ``scan`` does)."""
    sp.add_argument("--z-range-mm", nargs=2, type=float, metavar=("MIN", "MAX"), default=(100.0, 400.0))
    sp.add_argument("--focus", choices=("fast", "sweep"), default="fast")
    sp.add_argument("--metric", default="wtn", help="focus metric (default: wtn)")
    sp.add_argument("--iterations", type=non_negative_int, default=20, help="ADMM iterations")
    sp.add_argument("--tau", type=float, default=0.3, help="TV weight on the normalised frame")
    sp.add_argument("--binning", default="auto", help="'auto' or an integer factor")
    sp.add_argument(
        "--decoders",
        default=",".join(DEFAULT_ORDER),
        help=f"comma-separated order from {', '.join(DECODERS)}",
    )
    sp.add_argument(
        "--no-distance-fit",
        action="store_true",
        help="keep the focus search's distance (skip fitting the decoded code's shadow)",
    )
    sp.add_argument(
        "--no-cross-check",
        action="store_true",
        help="do not run the other decoders on a decoded image (confirmed_by stays empty)",
    )


def scan_options(args: argparse.Namespace) -> ScanOptions:
    """The :class:`ScanOptions` of :func:`add_scan_options`' arguments."""
    binning: int | str = args.binning
    if binning != "auto":
        try:
            binning = int(binning)
        except ValueError:
            raise CliError(f"--binning must be 'auto' or an integer, got {args.binning!r}") from None
    try:
        return ScanOptions(
            z_range_mm=(float(args.z_range_mm[0]), float(args.z_range_mm[1])),
            focus=args.focus,
            metric=args.metric,
            admm=ADMMParams(tau=args.tau, iterations=args.iterations),
            decoders=tuple(d.strip() for d in args.decoders.split(",") if d.strip()),
            binning=binning,
            refine_distance=not args.no_distance_fit,
            confirm=not args.no_cross_check,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
