"""What the wheel carries, checked against the tree without building it (``.ci/wheel`` builds
and installs it): every folder of Python files is one of pyproject's ``packages``, every
listed package is a folder, and every file the code finds through ``Path(__file__)`` (the
kiosk page, the samples, the peers' scripts) is packaged.

A module's paths are read with ``ast``: each module-level assignment and each expression
built on ``Path(__file__)`` (``.resolve()``, ``.parents[n]``, ``.with_name(...)``, ``/``) is
evaluated with this checkout's ``__file__``, names assigned before it included
(``ROOT = Path(__file__).resolve().parents[1]`` then ``ROOT / "service" / "samples"``).
"""

from __future__ import annotations

import ast
import subprocess
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: Top-level folders with Python files that are not part of the package: the test suite and
#: the documentation's own build scripts.
NOT_PACKAGED = {"tests", "docs"}
#: A path outside every package may point only here: the checkout's documentation, which
#: developer commands write (``python -m fzascan.service.schema --write``), never read by the
#: installed package.
CHECKOUT_ONLY = ("docs",)


def setuptools_config() -> dict[str, Any]:
    config: dict[str, Any] = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    return config


def folder(package: str, package_dir: Mapping[str, str]) -> Path:
    """The folder of ``package`` (``fzascan.service.web`` -> ``service/web``)."""
    head, *rest = package.split(".")
    return ROOT.joinpath(package_dir.get(head, head), *rest).resolve()


def package_of(path: Path, package_dir: Mapping[str, str]) -> str:
    """The package a folder of the checkout would be (``service/web`` -> ``fzascan.service.web``)."""
    (name, base), *_ = package_dir.items()
    return ".".join([name, *path.resolve().relative_to(ROOT.joinpath(base).resolve()).parts])


def checkout_files() -> list[Path]:
    """The checkout's files, tracked or not, without what git ignores (the venv, caches, outputs)."""
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=ROOT,
        check=True,
        capture_output=True,
    ).stdout.decode()
    return [ROOT / f for f in out.split("\0") if f and (ROOT / f).is_file()]


def python_folders(files: Sequence[Path]) -> set[Path]:
    return {
        f.parent
        for f in files
        if f.suffix == ".py" and f.relative_to(ROOT).parts[0] not in NOT_PACKAGED and f.parent != ROOT
    }


def packaged(config: Mapping[str, Any], files: Sequence[Path]) -> set[Path]:
    """The files of ``files`` a build with ``config`` puts in the wheel: the listed packages'
    modules and what their ``package-data`` globs match (as setuptools reads them)."""
    package_dir = config.get("package-dir", {})
    folders = {folder(p, package_dir): p for p in config["packages"]}
    data = config.get("package-data", {})
    out = {f for f in files if f.suffix == ".py" and f.parent in folders}
    for package, patterns in data.items():
        base = folder(package, package_dir)
        if base not in folders:
            continue
        for pattern in patterns:
            out.update(p.resolve() for p in base.glob(pattern) if p.is_file())
    return out & {f.resolve() for f in files}


def paths_of(module: Path) -> Iterator[Path]:
    """Every path ``module`` builds from its own ``__file__``, evaluated for this checkout."""
    tree = ast.parse(module.read_text(), str(module))
    names: dict[str, Any] = {"Path": Path, "__file__": str(module), "__builtins__": {}}
    exprs: list[ast.expr] = []
    for node in tree.body:  # module-level names, in order: later ones may use earlier ones
        if isinstance(node, (ast.Assign, ast.AnnAssign)) and node.value is not None:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            try:
                value = eval(compile(ast.Expression(node.value), str(module), "eval"), names)
            except Exception:
                continue
            for t in targets:
                if isinstance(t, ast.Name):
                    names[t.id] = value
            if isinstance(value, Path):
                yield value.resolve()
    # expressions on __file__ anywhere (in functions too): the outermost path-building one
    parents: dict[ast.AST, ast.AST] = {}
    for node in ast.walk(tree):
        for child in ast.iter_child_nodes(node):
            parents[child] = node
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and node.id == "__file__":
            top: ast.AST = node
            while isinstance(parents.get(top), (ast.Call, ast.Attribute, ast.Subscript, ast.BinOp)):
                top = parents[top]
            if isinstance(top, ast.expr):
                exprs.append(top)
    for expr in exprs:
        try:
            value = eval(compile(ast.Expression(expr), str(module), "eval"), names)
        except Exception:
            continue
        if isinstance(value, Path):
            yield value.resolve()


def needed(files: Sequence[Path], config: Mapping[str, Any]) -> dict[Path, str]:
    """The files the package's code points at, each with the module that points at it: a file
    named, or every file under a folder named (not the module's own folder or one above it,
    such as the checkout's root: those hold the code, whose modules the packages list)."""
    package_dir = config.get("package-dir", {})
    roots = {folder(p, package_dir) for p in config["packages"]}
    tracked = sorted({f.resolve() for f in files})
    out: dict[Path, str] = {}
    for module in (f for f in tracked if f.suffix == ".py" and f.parent in roots):
        for path in paths_of(module):
            if path.is_dir():
                if module.parent.is_relative_to(path):
                    continue
                found = [f for f in tracked if f.is_relative_to(path)]
            else:
                found = [path]  # also one that does not exist: the wheel cannot carry it either
            for f in found:
                out.setdefault(f, str(module.relative_to(ROOT)))
    return out


def test_every_folder_of_python_files_is_a_listed_package() -> None:
    config = setuptools_config()
    package_dir = config.get("package-dir", {})
    files = checkout_files()
    listed = set(config["packages"])
    unlisted = {package_of(d, package_dir) for d in python_folders(files)} - listed
    assert not unlisted, (
        f"folders of Python files missing from [tool.setuptools] packages: {sorted(unlisted)}"
    )
    absent = sorted(p for p in listed if not folder(p, package_dir).is_dir())
    assert not absent, f"listed packages with no folder: {absent}"


def test_every_file_the_code_finds_by_its_own_path_is_packaged() -> None:
    config = setuptools_config()
    files = checkout_files()
    wheel = packaged(config, files)
    missing = []
    for f, module in sorted(needed(files, config).items()):
        rel = f.relative_to(ROOT) if f.is_relative_to(ROOT) else f
        if f in wheel or (f.is_relative_to(ROOT) and rel.parts[0] in CHECKOUT_ONLY):
            continue
        missing.append(f"{rel} (from {module})")
    assert not missing, f"files the code opens that the wheel would not carry: {missing}"


def test_the_checks_see_what_the_code_needs() -> None:
    """Positive controls: the kiosk page, the samples and the peers' scripts are among the files
    the code points at, and a configuration without the page's package data misses it."""
    config = setuptools_config()
    files = checkout_files()
    wants = {f.relative_to(ROOT).as_posix() for f in needed(files, config) if f.is_relative_to(ROOT)}
    assert {
        "service/web/index.html",
        "service/samples/paper-sim-qr.png",
        "service/samples/recording/manifest.json",
        "bench/peer_scripts/lensless_admm.py",
    } <= wants
    web = ROOT / "service" / "web" / "index.html"
    assert web in packaged(config, files)
    without = {**config, "package-data": {k: v for k, v in config["package-data"].items() if "web" not in k}}
    assert web not in packaged(without, files)
    scripts = ROOT / "bench" / "peer_scripts" / "lensless_admm.py"
    unlisted = {**config, "packages": [p for p in config["packages"] if "peer_scripts" not in p]}
    assert scripts not in packaged(unlisted, files)
    assert package_of(scripts.parent, config["package-dir"]) == "fzascan.bench.peer_scripts"
    # a new folder of modules, and a module of the test suite, as the folder check reads them
    new = [ROOT / "service" / "newpart" / "x.py", ROOT / "tests" / "service" / "test_x.py"]
    found = {package_of(d, config["package-dir"]) for d in python_folders(new)}
    assert found == {"fzascan.service.newpart"} and not found <= set(config["packages"])


def test_the_container_image_copies_every_top_level_package() -> None:
    """The Dockerfile installs from a copy of the checkout: a top-level package folder it does
    not copy is missing from the image (the console script then fails to import)."""
    config = setuptools_config()
    package_dir = config.get("package-dir", {})
    tops = {folder(p, package_dir).relative_to(ROOT).parts[0] for p in config["packages"]}
    copied = set()
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        words = line.split()
        if words[:1] == ["COPY"] and not any(w.startswith("--from") for w in words):
            copied.update(w.rstrip("/") for w in words[1:-1])
    assert tops and not tops - copied, f"the Dockerfile copies no {sorted(tops - copied)}"
