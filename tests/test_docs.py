"""The documentation against the code: generated pages current, README commands and links real.

The site itself is built by ``mkdocs build --strict`` in ``.ci/run`` (every nav entry, link
and anchor resolved); these checks are the fast ones.
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import shlex
from pathlib import Path
from types import ModuleType

import pytest

from fzascan.bench.registry import protocols
from fzascan.bench.run import build_parser as bench_parser
from fzascan.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def load_generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gen_reference", ROOT / "docs" / "gen_reference.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_generated_pages_are_what_the_code_generates(capsys: pytest.CaptureFixture[str]) -> None:
    status = load_generator().main(["--check"])
    assert status == 0, capsys.readouterr().err


def test_the_check_fails_on_a_stale_page(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    gen = load_generator()
    page = tmp_path / "configuration.md"
    page.write_text(gen.configuration_page().replace("FZASCAN_PORT", "FZASCAN_PORT_OLD"))
    monkeypatch.setattr(gen, "pages", lambda: {page: gen.configuration_page})
    assert gen.main(["--check"]) == 1
    assert "FZASCAN_PORT_OLD" in page.read_text()  # check mode writes nothing
    assert gen.main([]) == 0
    assert gen.main(["--check"]) == 0


def test_configuration_reference_lists_every_setting() -> None:
    from fzascan.service.settings import Settings

    text = (ROOT / "docs" / "reference" / "configuration.md").read_text()
    for name in Settings.model_fields:
        assert f"`FZASCAN_{name.upper()}`" in text


def test_every_setting_says_what_it_does() -> None:
    from fzascan.service.settings import Settings

    bare = [name for name, field in Settings.model_fields.items() if not (field.description or "").strip()]
    assert not bare, f"settings without a description (the configuration reference's text): {bare}"


def test_readme_is_a_short_manual() -> None:
    lines = README.read_text().splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines"


def link_targets(text: str) -> list[str]:
    return [t for t in LINK.findall(text) if not re.match(r"^[a-z]+:", t) and not t.startswith("#")]


@pytest.mark.parametrize("target", link_targets(README.read_text()))
def test_readme_link_resolves(target: str) -> None:
    path = target.split("#", 1)[0]
    assert (ROOT / path).exists(), f"README.md links to {target}, which is not in the checkout"


def shell_commands(text: str) -> list[list[str]]:
    """Each simple command of the README's sh blocks, as words (comments dropped)."""
    commands = []
    for lang, body in FENCE.findall(text):
        if lang not in ("sh", "bash", "console"):
            continue
        for line in body.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            command: list[str] = []
            for w in [*words, "&&"]:
                if w in ("&&", "||", "|", ";", "&"):
                    if command:
                        commands.append(command)
                    command = []
                else:
                    command.append(w)
    return commands


def subparsers() -> dict[str, argparse.ArgumentParser]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    chosen: dict[str, argparse.ArgumentParser] = dict(sub.choices)
    chosen["bench"] = bench_parser(list(protocols()))
    return chosen


def checked_path(word: str) -> Path | None:
    """A word that names a file of the checkout: its first component is a top-level entry."""
    if word.startswith("-") or any(c in word for c in "*?<>$=:") or "/" not in word:
        return None
    first = word.split("/", 1)[0]
    return ROOT / word if first and (ROOT / first).exists() and first != ".venv" else None


COMMANDS = shell_commands(README.read_text())


def test_readme_has_the_two_commands() -> None:
    assert ["bash", ".ci/setup"] in COMMANDS
    assert [".venv/bin/python", "-m", "pytest"] in COMMANDS
    assert [
        ".venv/bin/fzascan",
        "serve",
        "--driver",
        "replay",
        "--source",
        "service/samples/recording",
    ] in COMMANDS


@pytest.mark.parametrize("words", COMMANDS, ids=[" ".join(c)[:60] for c in COMMANDS])
def test_readme_command_exists(words: list[str]) -> None:
    program = words[0]
    for word in words:
        path = checked_path(word)
        assert path is None or path.exists(), f"{word} is not in the checkout"
    if program.endswith("/fzascan") or program == "fzascan":
        args = words[1:]
        if args == ["--version"]:
            return
        parsers = subparsers()
        assert args and args[0] in parsers, f"fzascan has no command {args[:1]}"
        known = {s for a in parsers[args[0]]._actions for s in a.option_strings}
        for word in args[1:]:
            if word.startswith("--"):
                assert word.split("=", 1)[0] in known, f"fzascan {args[0]} has no option {word}"
    elif program.endswith("/python") and words[1:2] == ["-m"]:
        assert importlib.util.find_spec(words[2]) is not None, f"no module {words[2]}"
    elif program == "bash":
        assert (ROOT / words[1]).exists()
    else:
        assert program in {
            "curl",
            "sudo",
            "docker",
            "export",
            "journalctl",
            "systemctl",
        } or program.startswith(".venv/bin/"), f"unexpected program {program}"


def test_command_parsing_sees_the_options() -> None:
    words = shell_commands(
        "```sh\n.venv/bin/fzascan scan a.png --json  # one line\nbash .ci/setup && x\n```\n"
    )
    assert words == [[".venv/bin/fzascan", "scan", "a.png", "--json"], ["bash", ".ci/setup"], ["x"]]


def test_python_api_example_scans_the_sample(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    page = (ROOT / "docs" / "reference" / "python.md").read_text()
    examples = [body for lang, body in FENCE.findall(page) if lang == "python"]
    assert examples
    monkeypatch.chdir(ROOT)
    for body in examples:
        exec(compile(body, "docs/reference/python.md", "exec"), {})
    assert "fzascan sample v3-M 230mm" in capsys.readouterr().out
