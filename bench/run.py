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
import concurrent.futures
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from fzascan.bench.common import machine
from fzascan.bench.engine import Engine, EngineCancelled, Usage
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
            where = r["where"] + (
                f", pipelined, ended at {r['finished_s']:.0f} s" if r.get("pipelined") else ""
            )
            lines.append(
                f"| {name} | {r['frames']} | {where} | {r['wall_s']:.0f} "
                f"| {r.get('task_cpu_s', 0.0):.0f} | {r.get('process_cpu_s', 0.0):.0f} |"
            )
        if results.get("engine_start_s"):
            lines.append(f"| (engine start and warm-up) | | | {results['engine_start_s']:.0f} |")
        if any(r.get("pipelined") for r in runs.values()):
            lines += [
                "",
                "The engine's protocols ran first, as one pipeline (a later protocol's frames fill the "
                "workers while an earlier one has none queued); the wall time of each is what it added "
                "to the pipeline, from the end of the protocol that ended before it, and its own CPU "
                "is its thread's. The others ran after it, one at a time, without the workers.",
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


def _record(
    p: Protocol, *, size: Any, serial: bool, wall_s: float, usage: Usage, cpu_s: float
) -> dict[str, Any]:
    return {
        "frames": size.frames,
        "size": dataclasses.asdict(size),
        "where": "engine" if p.engine and not serial else "this process",
        "wall_s": wall_s,
        # what the frames cost in CPU, which a loaded machine inflates far less than the wall
        # time: the estimate of an idle run's time is built from it
        "tasks": usage.tasks,
        "task_cpu_s": usage.cpu_s,
        "process_cpu_s": cpu_s,
    }


def _print_done(name: str, r: dict[str, Any], *, own: str, stream: TextIO) -> None:
    print(
        f"{name}: {r['wall_s']:.0f} s (CPU: tasks {r['task_cpu_s']:.0f} s over {r['tasks']}, "
        f"{own} {r['process_cpu_s']:.0f} s)",
        file=stream,
        flush=True,
    )


def _pipeline(
    chosen: list[Protocol],
    args: argparse.Namespace,
    engine: Engine,
    *,
    stream: TextIO,
    results: dict[str, Any],
    save: Callable[[], None],
) -> None:
    """The engine's protocols as one pipeline: each runs in a thread of its own from the
    start, and the earlier a protocol is in the registry the higher its tasks' priority, so
    the workers take a later protocol's frames only while an earlier one has none queued
    (its last frames, or a step that waits on its own results) and no worker idles between
    protocols. A task's time is still one core's with the other busy with another frame.

    A protocol's ``wall_s`` is what it added to the pipeline: from the previous protocol's
    end (in the order they ended) to its own; these add up to the pipeline's wall time.
    ``started_s`` and ``finished_s`` are from the pipeline's start, and ``process_cpu_s`` is
    its own thread's CPU. The first protocol that fails cancels the others' work and its
    error ends the run."""
    n = len(chosen)

    def one(i: int, p: Protocol) -> tuple[Any, dict[str, Any], Usage, float, float, float]:
        size = sized(p, args.quick, args.images_per_kind)
        usage = Usage()
        ctx = Context(p.name, args.seed, args.quick, args.out, engine, stream, n - i, usage, i)
        print(f"{p.name}: {size.frames} frames ...", file=stream, flush=True)
        started, cpu = time.perf_counter(), time.thread_time()
        section = p.run(ctx, size)
        return size, section, usage, started, time.perf_counter(), time.thread_time() - cpu

    t0 = last = time.perf_counter()
    error: BaseException | None = None
    with concurrent.futures.ThreadPoolExecutor(n, thread_name_prefix="bench") as pool:
        futures = {pool.submit(one, i, p): p for i, p in enumerate(chosen)}
        try:
            for fut in concurrent.futures.as_completed(futures):
                p = futures[fut]
                try:
                    size, section, usage, started, finished, cpu = fut.result()
                except EngineCancelled:
                    continue
                except Exception as exc:
                    if error is None:
                        error = exc
                        engine.cancel()
                    continue
                # two protocols ending together may be seen in either order
                r = _record(
                    p, size=size, serial=False, wall_s=max(0.0, finished - last), usage=usage, cpu_s=cpu
                )
                r.update(started_s=started - t0, finished_s=finished - t0, pipelined=True)
                last = max(last, finished)
                results[p.name], results["protocols"][p.name] = section, r
                _print_done(p.name, r, own="its thread", stream=stream)
                save()
        except BaseException:  # an interrupt: the threads stop at their next result
            engine.cancel()
            raise
    if error is not None:
        raise error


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

    def save() -> None:
        # after every protocol (always from this thread), so that an interrupted run keeps
        # what it measured
        (args.out / "results.json").write_text(json.dumps(results, indent=1, default=float))

    on_engine = [p for p in chosen if p.engine and not serial]
    t0 = time.perf_counter()
    with Engine(args.workers, serial=serial) as engine:
        if on_engine:
            engine.start()  # its start and warm-up are counted apart from every protocol
            _pipeline(on_engine, args, engine, stream=stream, results=results, save=save)
        # nothing left runs on the workers: the in-process protocols (timing floors, peers,
        # live's real-time replays) get the machine without them
        engine.close()
        for p in chosen:
            if p in on_engine:
                continue
            size = sized(p, args.quick, args.images_per_kind)
            usage = Usage()
            ctx = Context(p.name, args.seed, args.quick, args.out, engine, stream, usage=usage)
            print(f"{p.name}: {size.frames} frames ...", file=stream, flush=True)
            t, cpu = time.perf_counter(), time.process_time()
            results[p.name] = p.run(ctx, size)
            r = _record(
                p,
                size=size,
                serial=serial,
                wall_s=time.perf_counter() - t,
                usage=usage,
                cpu_s=time.process_time() - cpu,
            )
            results["protocols"][p.name] = r
            _print_done(p.name, r, own="this process", stream=stream)
            save()
        results["engine"] = engine.description if any(p.engine for p in chosen) else None
        results["engine_start_s"] = engine.start_s
    # the registry's order, whichever finished first
    results["protocols"] = {p.name: results["protocols"][p.name] for p in chosen}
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
