"""``fzascan bench``: the registry's protocols run, reported and plotted as one program.

    fzascan bench [--quick] [--protocol NAME ...] [--out DIR] [--seed N] [--images-per-kind N]
                  [--workers N | --serial] [--in-turn] [--list]

Every protocol by default (``bench.registry``), in the registry's order; ``--quick`` takes
each protocol's quick size. Protocols' frames go through ``fzascan batch``'s engine
(``bench.engine``: a Dask LocalCluster of ``--workers`` single-threaded processes, one per
core by default); ``--serial`` runs them in this process. The protocols on the engine run at
once, their tasks sharing its workers (``--in-turn``: one after another), then those that time
in this process, alone. Writes ``results.json`` (every
number, the machine and its load, the seed, each protocol's size and wall time),
``report.md`` (the tables, then each protocol's wall time) and the protocols' plots into
``--out``. Progress goes to stderr: a bar on a terminal, plain lines when piped.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import os
import sys
import threading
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
        if results.get("at_once_wall_s"):
            lines += [
                "",
                'The protocols marked "at once" shared the engine\'s workers at the same time: each wall'
                f" runs from its own start to its end and they overlap; together they took {results['at_once_wall_s']:.0f} s"
                " (`--in-turn` runs them one after another).",
            ]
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
    parser.add_argument(
        "--in-turn",
        action="store_true",
        help="run the engine's protocols one after another (each its own wall time), not at once",
    )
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
    lock = threading.Lock()

    def save() -> None:  # after every protocol, so that an interrupted run keeps what it measured
        (args.out / "results.json").write_text(json.dumps(results, indent=1, default=float))

    def run_one(p: Protocol, engine: Engine, position: int, together: bool) -> None:
        size = sized(p, args.quick, args.images_per_kind)
        ctx = Context(p.name, args.seed, args.quick, args.out, engine, stream, position=position)
        print(f"{p.name}: {size.frames} frames ...", file=stream, flush=True)
        # protocols at once: this thread's CPU; in turn: the process's (servers' threads too)
        clock = time.thread_time if together else time.process_time
        t, cpu, start_before = time.perf_counter(), clock(), engine.start_s
        section = p.run(ctx, size)
        wall = time.perf_counter() - t - (engine.start_s - start_before)
        with lock:
            results[p.name] = section
            results["protocols"][p.name] = r = {
                "frames": size.frames,
                "size": dataclasses.asdict(size),
                "where": ("engine, at once" if together else "engine")
                if p.engine and not serial
                else "this process",
                "wall_s": wall,
                # what the frames cost in CPU, which a loaded machine inflates far less than
                # the wall time: the estimate of an idle run's time is built from it
                "tasks": ctx.tally.tasks,
                "task_cpu_s": ctx.tally.task_cpu_s,
                "process_cpu_s": clock() - cpu,
            }
            print(
                f"{p.name}: {wall:.0f} s (CPU: tasks {r['task_cpu_s']:.0f} s over {r['tasks']}, "
                f"this process {r['process_cpu_s']:.0f} s)",
                file=stream,
                flush=True,
            )
            save()

    # The engine's protocols run at once, so that one protocol's last frames do not leave a
    # worker idle (their tasks share the workers, which run one frame each at a time, as in
    # turn); then, alone on the machine, the protocols that time in this process.
    on_engine = [p for p in chosen if p.engine and not serial]
    together = len(on_engine) > 1 and not args.in_turn
    t0 = time.perf_counter()
    with Engine(args.workers, serial=serial) as engine:
        if together:
            engine.start()
            t1 = time.perf_counter()
            with concurrent.futures.ThreadPoolExecutor(len(on_engine), thread_name_prefix="bench") as pool:
                futures = [pool.submit(run_one, p, engine, i, True) for i, p in enumerate(on_engine)]
                for fut in futures:
                    fut.result()  # a protocol's error fails the run, as in turn
            results["at_once_wall_s"] = time.perf_counter() - t1
        for p in chosen:
            if not (together and p in on_engine):
                run_one(p, engine, 0, False)
        results["protocols"] = {p.name: results["protocols"][p.name] for p in chosen}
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
