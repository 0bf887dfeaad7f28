"""``fzascan batch``: re-scan recordings and frame folders on Dask, as ``scan`` would."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from fzascan.pipeline.optics import PRESETS

from .common import EXIT_BAD_INPUT, CliError, add_scan_options, camera_model, non_negative_int, scan_options


def add_parsers(sub: Any) -> None:
    sb = sub.add_parser("batch", help="scan recordings and frame folders on Dask (JSON lines, resumable)")
    sb.add_argument(
        "sources", nargs="+", metavar="SOURCE", help="recording folder, folder of frames or frame"
    )
    sb.add_argument("--out", type=Path, required=True, help="JSON lines; frames already in it are skipped")
    sb.add_argument("--camera", help="preset or camera JSON (default: the manifest's, else paper-sim)")
    sb.add_argument("--workers", type=non_negative_int, help="local worker processes (default: one per core)")
    sb.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786")
    add_scan_options(sb)
    sb.set_defaults(run=cmd_batch)


def cmd_batch(args: argparse.Namespace) -> int:
    from fzascan.service.batch import BatchError, expand_sources, make_client, pending, run_batch, summarise

    if args.workers is not None and args.scheduler is not None:
        raise CliError("--workers is for the local cluster; an existing scheduler has its own")
    if args.workers == 0:
        raise CliError("--workers must be at least 1")
    options = dataclasses.replace(scan_options(args), keep_images=False)  # none travel back
    camera = camera_model(args.camera) if args.camera else None
    tasks, source_errors = expand_sources(args.sources, camera, PRESETS["paper-sim"])
    for message in source_errors:
        print(f"fzascan: {message}", file=sys.stderr)
    try:
        # nothing left to scan (a finished batch run again): no cluster to start
        client, cluster = (
            make_client(args.workers, args.scheduler) if pending(tasks, args.out) else (None, None)
        )
        try:
            run = run_batch(
                tasks,
                options,
                out=args.out,
                client=client,
                on_error=lambda line: print(f"fzascan: {line['file']}: {line['error']}", file=sys.stderr),
            )
        finally:
            if client is not None:
                client.close()
            if cluster is not None:
                cluster.close()
        summary = summarise(tasks, args.out)
    except BatchError as exc:
        raise CliError(str(exc)) from None
    rate = run.scanned / run.scan_s if run.scan_s > 0 else 0.0
    print(
        f"{args.out}: {run.scanned} frames scanned ({run.skipped} already there, {run.errors} errors) "
        f"on {run.workers} workers in {run.scan_s:.1f} s ({rate:.2f} frames/s)",
        flush=True,
    )
    if summary is not None:
        d = summary["distance_error_pct"]
        dist = (
            "no distance"
            if d is None
            else f"distance error mean {d['mean']:.2f} %, median {d['median']:.2f} %, max {d['max']:.2f} %"
        )
        print(
            f"truth: {summary['frames_with_truth']} frames, recognition {summary['recognition_pct']:.1f} %, {dist}"
        )
    return EXIT_BAD_INPUT if run.errors or source_errors else 0
