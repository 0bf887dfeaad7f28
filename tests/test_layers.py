"""The layers of the code, read from its imports with ``ast``: every ``import`` and ``from ...
import`` statement counts, at module level, inside a function and under ``TYPE_CHECKING``.

Bottom to top: ``pipeline`` (numerics), ``drivers`` (cameras), ``service`` (the FastAPI
service and its worker), ``bench`` (benchmarks), ``cli`` (the console script). A layer imports
only the layers below it, nothing imports ``cli``, and the modules of ``pipeline`` and of
``service`` import one another without a circle.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("pipeline", "drivers", "service", "bench", "cli")


def module_name(path: Path) -> str:
    """``fzascan.service.api.health`` for ``service/api/health.py`` (``__init__`` is its package)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["fzascan", *parts])


def sources(layer: str) -> Iterator[Path]:
    yield from sorted((ROOT / layer).rglob("*.py"))


def imports_of(text: str, module: str, is_package: bool = False) -> set[str]:
    """Every module the source ``text`` of ``module`` names in an import (``from a import b``
    names ``a`` and ``a.b``: ``b`` may be a module), relative imports resolved against its
    package."""
    package = module if is_package else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module or ""
            out.add(target)
            out.update(f"{target}.{alias.name}" for alias in node.names if alias.name != "*")
    return out


def imported(path: Path) -> set[str]:
    return imports_of(path.read_text(), module_name(path), path.name == "__init__.py")


def graph(layer: str) -> dict[str, set[str]]:
    """The modules of ``layer`` and which of them each imports (packages count as modules)."""
    modules = {module_name(p): p for p in sources(layer)}
    return {name: {m for m in imported(path) if m in modules and m != name} for name, path in modules.items()}


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(found)


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "fzascan" and parts[1] in LAYERS else None


@pytest.mark.parametrize("layer", LAYERS)
def test_a_layer_imports_only_the_layers_below_it(layer: str) -> None:
    above = set(LAYERS[LAYERS.index(layer) + 1 :])
    wrong = sorted(
        f"{module_name(path)} imports {m}"
        for path in sources(layer)
        for m in imported(path)
        if layer_of(m) in above
    )
    assert wrong == []


def test_nothing_imports_the_cli() -> None:
    others = [p for layer in LAYERS if layer != "cli" for p in sources(layer)]
    others += sorted((ROOT / "tests").rglob("*.py"))
    wrong = sorted(
        f"{p.relative_to(ROOT)} imports {m}"
        for p in others
        if p.resolve() != Path(__file__).resolve()
        for m in imported(p)
        if layer_of(m) == "cli" and not _tests_of_the_cli(p)
    )
    assert wrong == []


def _tests_of_the_cli(path: Path) -> bool:
    """Tests may drive the console script's ``main``; no code below it may."""
    return path.is_relative_to(ROOT / "tests")


@pytest.mark.parametrize("layer", ["service", "pipeline"])
def test_no_import_circle_within(layer: str) -> None:
    assert cycles(graph(layer)) == []


def test_the_checker_sees_a_circle_and_every_kind_of_import() -> None:
    """A positive control: a circle, and imports at function level, under ``TYPE_CHECKING``
    and relative ones, as the layer rules read them."""
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    text = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from fzascan.bench import live\n"
        "def f():\n    from .api import health\n    from .. import cli\n"
    )
    names = imports_of(text, "fzascan.service.m")
    assert {"fzascan.bench.live", "fzascan.service.api.health", "fzascan.cli"} <= names
    assert {layer_of(m) for m in names} >= {"bench", "service", "cli"}
