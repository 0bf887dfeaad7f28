"""The benchmark's protocols, found by name (``fzascan bench --protocol NAME``).

A protocol is one :class:`Protocol` object: what it runs, how its section of the report reads,
what it plots, and its quick and full sizes. A module declares its protocols in a module-level
tuple ``PROTOCOLS`` and is named in :data:`MODULES`; nothing registers itself at import time,
so the registry has no mutable state and its order (the order of a run) is the order written
here. ``docs/architecture.md`` ("Adding a benchmark protocol") says how to add one.

A size is a frozen dataclass of the protocol's own (distances, versions, repeats, ...) with a
``frames`` property: the frames, or timed repetitions, that a run of that size measures. The
quick size is the smallest that still gives every figure of the protocol's report; the full
size is the protocol's published one.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO, TypeVar
from typing import Protocol as _Typing

if TYPE_CHECKING:
    from fzascan.bench.engine import Engine, Progress, Usage

#: Modules whose ``PROTOCOLS`` tuples make the registry, in the order a run takes them.
MODULES: tuple[str, ...] = (
    "fzascan.bench.core",
    "fzascan.bench.suite",
    "fzascan.bench.realistic",
    "fzascan.bench.hard",
    "fzascan.bench.light",
    "fzascan.bench.journal",
    "fzascan.bench.live",
    "fzascan.bench.uploads",
    "fzascan.bench.coldscan",
)

T = TypeVar("T")
R = TypeVar("R")


class Size(_Typing):
    """What a protocol's quick and full sizes have in common."""

    @property
    def frames(self) -> int: ...


@dataclasses.dataclass(frozen=True)
class Context:
    """What a protocol's ``run`` gets besides its size: the seed, where to write, and the
    engine its frames go through (``map``) with a progress display.

    Protocols on the engine may share it at once (``fzascan bench`` runs them as one
    pipeline): ``priority`` orders their queued tasks (higher first), ``usage`` counts this
    protocol's own, and ``position`` is its progress bar's line on a terminal."""

    name: str
    seed: int
    quick: bool
    out: Path
    engine: Engine
    progress_stream: TextIO
    priority: int = 0
    usage: Usage | None = None
    position: int | None = None

    def map(self, fn: Callable[[T], R], items: Sequence[T], unit: str = "frame") -> list[R]:
        """``[fn(item) for item in items]`` on the engine (the batch engine's Dask workers, or
        this process with ``--serial``), in input order, with progress. ``fn`` must be a
        module-level function and the items picklable: they travel to worker processes."""
        return self.engine.map(
            fn, items, progress=self.progress(len(items), unit), priority=self.priority, usage=self.usage
        )

    def progress(self, total: int, unit: str = "step") -> Progress:
        """A progress display for work this process does itself (``update()`` once a unit)."""
        from fzascan.bench.engine import Progress

        return Progress(
            self.name, total=total, unit=unit, stream=self.progress_stream, position=self.position
        )


@dataclasses.dataclass(frozen=True)
class Protocol:
    """One benchmark protocol.

    ``run(ctx, size)`` measures and returns a JSON-able dict (its section of ``results.json``);
    ``report(section)`` gives its markdown lines (a ``## `` heading first); ``plot(section,
    out)`` writes figures into ``out`` and returns their file names. ``engine`` False says the
    protocol measures in this process (real-time replays, timing floors) and never calls
    ``ctx.map``.
    """

    name: str
    summary: str
    run: Callable[[Context, Any], dict[str, Any]]
    report: Callable[[dict[str, Any]], list[str]]
    quick: Any  # a Size
    full: Any  # a Size
    plot: Callable[[dict[str, Any], Path], list[str]] | None = None
    engine: bool = True

    def size(self, quick: bool) -> Any:
        return self.quick if quick else self.full


def protocols(modules: Iterable[str] = MODULES) -> dict[str, Protocol]:
    """Every protocol of ``modules`` by name, in their order."""
    found: dict[str, Protocol] = {}
    for module in modules:
        for p in importlib.import_module(module).PROTOCOLS:
            if not isinstance(p, Protocol):
                raise TypeError(f"{module}.PROTOCOLS holds {p!r}, not a bench.registry.Protocol")
            if p.name in found:
                raise ValueError(f"protocol {p.name!r} declared twice ({module})")
            found[p.name] = p
    return found
