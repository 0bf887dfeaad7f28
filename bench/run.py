"""``fzascan bench``: the registry's protocols run, reported and plotted as one program.

    fzascan bench [--quick] [--protocol NAME ...] [--out DIR] [--seed N] [--images-per-kind N]
                  [--workers N | --serial] [--list]

Every protocol by default (``bench.registry``), in the registry's order; ``--quick`` takes
each protocol's quick size. Protocols' frames go through ``fzascan batch``'s engine
(``bench.engine``: a Dask LocalCluster of ``--workers`` single-threaded processes, one per
core by default); ``--serial`` runs them in this process. Writes ``results.json`` (every
number, the machine and its load, the seed, each protocol's size and wall time),
``report.md`` (the tables, then each protocol's wall time) and the protocols' plots into
``--out``. Progress goes to stderr: a bar on a terminal, plain lines when piped.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from fzascan.bench.common import machine
from fzascan.bench.engine import Engine
from fzascan.bench.registry import Context, Protocol, protocols


def report(results: dict[str, Any], registry: dict[str, Protocol] | None = None) -> str:
    """``report.md``: the header, each protocol's section present in ``results``, wall times."""
    registry = registry or protocols()
    m = results["machine"]
    lines = [
        "# fzascan benchmark report",
        "",
        f"Machine: {m['processor']}, {m['cpus']} cores, Python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}; "
        f"seed {results['seed']}; {'quick' if results['quick'] else 'full'} run, {results['wall_s']:.0f} s. "
        "Times are medians; compare them as ratios within this run."
        + (f" Frames ran on {results['engine']}." if results.get("engine") else ""),
    ]
    for name, p in registry.items():
        if name in results:
            lines += ["", *p.report(results[name])]
    runs = results.get("protocols", {})
    if runs:
        lines += ["", "## Wall time per protocol", ""]
        lines += [
            "| protocol | frames | where | wall (s) | CPU of its frames' tasks (s) | CPU of this process (s) |",
            "|---|---|---|---|---|---|",
        ]
        for name, r in runs.items():
            lines.append(
                f"| {name} | {r['frames']} | {r['where']} | {r['wall_s']:.0f} "
                f"| {r.get('task_cpu_s', 0.0):.0f} | {r.get('process_cpu_s', 0.0):.0f} |"
            )
        if results.get("engine_start_s"):
            lines.append(f"| (engine start and warm-up) | | | {results['engine_start_s']:.0f} |")
        la = m.get("loadavg")
        if la:
            lines += ["", f"Load average at the start: {la[0]:.2f} (1 min), {la[1]:.2f} (5 min)."]
    return "\n".join(lines) + "\n"


def plots(results: dict[str, Any], out: Path, registry: dict[str, Protocol]) -> list[str]:
    written: list[str] = []
    for name, p in registry.items():
        if name in results and p.plot is not None:
            written += p.plot(results[name], out)
    return written


def sized(p: Protocol, quick: bool, images_per_kind: int | None) -> Any:
    size = p.size(quick)
    if images_per_kind is not None and "images" in {f.name for f in dataclasses.fields(size)}:
        size = dataclasses.replace(size, images=images_per_kind)
    return size


def build_parser(names: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fzascan bench",
        description="what accuracy costs in time: the benchmark protocols (tables, JSON, plots)",
    )
    parser.add_argument("--quick", action="store_true", help="every protocol at its quick size (minutes)")
    parser.add_argument("--out", type=Path, default=Path("bench-out/suite"))
    parser.add_argument("--protocol", choices=names, action="append", help="run only these (repeatable)")
    parser.add_argument("--images-per-kind", type=int, help="paper protocol: images per kind and distance")
    parser.add_argument("--seed", type=int, default=1)
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, help="batch engine worker processes (default: one per core)")
    where.add_argument("--serial", action="store_true", help="every frame in this process, no Dask")
    parser.add_argument("--list", action="store_true", help="list the protocols with their sizes and exit")
    return parser


def main(argv: list[str] | None = None, progress_stream: TextIO | None = None) -> int:
    registry = protocols()
    args = build_parser(list(registry)).parse_args(argv)
    stream = progress_stream or sys.stderr
    if args.list:
        for p in registry.values():
            print(f"{p.name:12s} quick {p.quick.frames:5d} frames, full {p.full.frames:5d}: {p.summary}")
        return 0
    if args.images_per_kind is not None and args.images_per_kind < 1:
        print("fzascan bench: --images-per-kind must be at least 1", file=sys.stderr)
        return 2
    chosen = [registry[n] for n in dict.fromkeys(args.protocol or registry)]
    serial = args.serial
    if not serial and any(p.engine for p in chosen):
        try:
            import distributed  # noqa: F401
        except ImportError:
            print(
                "fzascan bench: dask.distributed is not installed (pip install 'fzascan[bench]'); "
                "running every frame in this process",
                file=stream,
            )
            serial = True
    results: dict[str, Any] = {"machine": machine(), "seed": args.seed, "quick": args.quick, "protocols": {}}
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with Engine(args.workers, serial=serial) as engine:
        for i, p in enumerate(chosen):
            if not any(q.engine for q in chosen[i:]):
                # nothing left runs on the workers: the in-process protocols (live's real-time
                # replays) get the machine without them
                engine.close()
            size = sized(p, args.quick, args.images_per_kind)
            ctx = Context(p.name, args.seed, args.quick, args.out, engine, stream)
            print(f"{p.name}: {size.frames} frames ...", file=stream, flush=True)
            t, cpu = time.perf_counter(), time.process_time()
            start_before, tasks, task_cpu = engine.start_s, engine.tasks, engine.task_cpu_s
            results[p.name] = p.run(ctx, size)
            wall = time.perf_counter() - t - (engine.start_s - start_before)
            results["protocols"][p.name] = {
                "frames": size.frames,
                "size": dataclasses.asdict(size),
                "where": "engine" if p.engine and not serial else "this process",
                "wall_s": wall,
                # what the frames cost in CPU, which a loaded machine inflates far less than
                # the wall time: the estimate of an idle run's time is built from it
                "tasks": engine.tasks - tasks,
                "task_cpu_s": engine.task_cpu_s - task_cpu,
                "process_cpu_s": time.process_time() - cpu,
            }
            r = results["protocols"][p.name]
            print(
                f"{p.name}: {wall:.0f} s (CPU: tasks {r['task_cpu_s']:.0f} s over {r['tasks']}, "
                f"this process {r['process_cpu_s']:.0f} s)",
                file=stream,
                flush=True,
            )
            # after every protocol, so that an interrupted run keeps what it measured
            (args.out / "results.json").write_text(json.dumps(results, indent=1, default=float))
        results["engine"] = engine.description if any(p.engine for p in chosen) else None
        results["engine_start_s"] = engine.start_s
    results["wall_s"] = time.perf_counter() - t0
    results["machine"]["loadavg_end"] = list(os.getloadavg())
    (args.out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    results["plots"] = plots(results, args.out, registry)
    text = report(results, registry)
    (args.out / "report.md").write_text(text)
    print(text)
    print(f"wrote {args.out}/results.json, report.md" + "".join(f", {f}" for f in results["plots"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
