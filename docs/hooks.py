"""mkdocs hook: let mkdocstrings find the ``fzascan`` namespace in the checkout.

The checkout's root installs as ``fzascan`` (pyproject's ``package-dir``), which Python follows
through the editable install's import hook; griffe, like mypy, reads folders instead. So
``build/docs/fzascan/`` gets one link per installed top-level package (``pipeline`` ->
``../../../pipeline``, ...), read from pyproject's package list, and ``mkdocs.yml`` points the
handler's ``paths`` there. Only the packages: a link to the whole checkout would have griffe
walk the virtual environment and every output folder too.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
NAMESPACE = ROOT / "build" / "docs" / "fzascan"


def top_level_packages() -> list[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    names = project["tool"]["setuptools"]["packages"]
    return sorted({n.split(".")[1] for n in names if n.startswith("fzascan.")})


def on_startup(**_: Any) -> None:
    NAMESPACE.mkdir(parents=True, exist_ok=True)
    for name in top_level_packages():
        link = NAMESPACE / name
        target = Path(os.path.relpath(ROOT / name, NAMESPACE))
        if link.is_symlink() and Path(os.readlink(link)) == target:
            continue
        if link.is_symlink():
            link.unlink()
        link.symlink_to(target, target_is_directory=True)
