"""The ``fzascan`` console script: thin subcommands over the pipeline, the drivers, the service
and the benchmarks. It is the top layer: it imports them, and nothing imports it.

Each subcommand parses its flags, calls the layer that does the work and prints the outcome;
long ones (``record``, ``calibrate``, ``batch``) show a bar on a terminal and plain lines when
piped. One module per command group: :mod:`.frames` (``scan``, ``simulate``, ``record``,
``calibrate``), :mod:`.service` (``serve``, ``devices``, ``doctor``, ``tail``), :mod:`.batch`;
``bench`` parses its own options (:mod:`fzascan.bench.run`).

``fzascan scan FRAME...``      scan frame files and print what was decoded
``fzascan simulate SCENE.json`` render a frame of a scene with exactly its effects
``fzascan record --driver ...``  write a recording (sim, aravis, v4l2 or replay)
``fzascan devices``             list the cameras each driver can see
``fzascan serve``               the live service (REST, websocket, SSE, kiosk page)
``fzascan bench``               what accuracy costs in time (``fzascan bench --help``)
``fzascan calibrate``           the mask distance from frames at known distances
``fzascan doctor``              check the camera install (udev, usbfs, link, formats, ...)
``fzascan tail``                follow results from NATS JetStream
``fzascan batch``               re-scan recordings on Dask

Exit status: 0 when every input was processed (a frame without a code is a normal result),
2 when any input could not be read or was invalid (each gets a one-line error on stderr and
the others are still processed).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version

from . import batch, frames, service
from .common import EXIT_BAD_INPUT, CliError

__all__ = ["EXIT_BAD_INPUT", "CliError", "build_parser", "main", "package_version"]


def package_version() -> str:
    """The installed distribution's version."""
    try:
        return version("fzascan")
    except PackageNotFoundError:  # imported from a checkout that was never installed
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fzascan", description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--version", action="version", version=f"fzascan {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    frames.add_parsers(sub)
    service.add_parsers(sub)
    sub.add_parser(
        "bench", help="what accuracy costs in time (tables, JSON, plots); see 'fzascan bench --help'"
    )
    batch.add_parsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bench"]:  # its own options, parsed by bench.run from the protocol registry
        from fzascan.bench.run import main as bench_main

        return bench_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        status: int = args.run(args)
        return status
    except CliError as exc:
        print(f"fzascan: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130
