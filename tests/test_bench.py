"""The benchmark runs and reports (its figures are not asserted: it is no timed test); the
registry holds every protocol; progress is plain lines when not on a terminal."""

import io
import json

import pytest

from fzascan.bench.engine import Progress
from fzascan.bench.registry import MODULES, Protocol, protocols
from fzascan.bench.run import build_parser, report
from fzascan.bench.suite import _pareto
from fzascan.cli import main

#: every protocol ``fzascan bench`` had before the registry, and bench.core's (its speed is
#: the stages protocol's, its decoders the paper protocol's)
KNOWN = {
    "core",
    "dfm",
    "paper",
    "autofocus",
    "resolution",
    "effects",
    "stages",
    "peers",
    "realistic",
    "live",
    "hard",
}


def test_pareto_front():
    pts = [("a", 10.0, 90.0), ("b", 20.0, 95.0), ("c", 30.0, 94.0), ("d", 5.0, 50.0)]
    assert sorted(_pareto(pts, better_high=True)) == ["a", "b", "d"]
    assert sorted(_pareto([("x", 1.0, 2.0), ("y", 2.0, 1.0), ("z", 3.0, 3.0)], better_high=False)) == [
        "x",
        "y",
    ]


def test_registry_holds_every_protocol_with_smaller_quick_sizes():
    registry = protocols()
    assert set(registry) >= KNOWN
    for name, p in registry.items():
        assert isinstance(p, Protocol) and p.name == name
        assert callable(p.run) and callable(p.report) and (p.plot is None or callable(p.plot))
        assert isinstance(p.quick.frames, int) and p.quick.frames > 0, name
        assert p.quick.frames < p.full.frames, name
    assert registry["paper"].plot is not None and registry["autofocus"].plot is not None
    assert not registry["live"].engine and not registry["stages"].engine
    # the command line offers exactly the registry's protocols
    action = next(a for a in build_parser(list(registry))._actions if a.dest == "protocol")
    assert list(action.choices) == list(registry)


def test_registry_refuses_a_name_declared_twice():
    with pytest.raises(ValueError, match="declared twice"):
        protocols([MODULES[1], MODULES[1]])


def test_progress_is_plain_lines_when_not_a_tty():
    stream = io.StringIO()
    p = Progress("effects", total=20, unit="frame", stream=stream)
    for _ in range(20):
        p.update()
    p.close()
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue() and "\x1b" not in stream.getvalue()
    assert (
        len(lines) == 10
        and lines[0].startswith("effects: 2/20 frames")
        and lines[-1].startswith("effects: 20/20")
    )


def test_progress_is_a_bar_on_a_terminal():
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    stream = Terminal()
    p = Progress("effects", total=5, unit="frame", stream=stream)
    for _ in range(5):
        p.update()
    p.close()
    out = stream.getvalue()
    assert out.startswith("\reffects:") and "/5 [" in out and "frame/s" in out  # tqdm's bar, redrawn in place
    assert "effects: 5/5 frames" not in out


def test_fzascan_bench_stages_writes_results_and_report(tmp_path, capsys):
    assert main(["bench", "--quick", "--protocol", "stages", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    stages = results["stages"]
    assert stages["one_real_fft_ms"] > 0 and stages["admm_iteration_ms"] > stages["one_real_fft_ms"]
    assert set(stages["scan_stages_ms"]) >= {"focus", "admm", "decode", "total"}
    run = results["protocols"]["stages"]
    assert run["frames"] == 5 and run["where"] == "this process" and run["wall_s"] > 0
    assert results["engine"] is None  # no protocol of this run used it: no cluster started
    text = (tmp_path / "report.md").read_text()
    assert "## Stages against their FFT floor" in text and "one ADMM iteration" in text
    assert "## Wall time per protocol" in text and "| stages | 5 | this process |" in text
    assert report(results) == text
    captured = capsys.readouterr()
    assert "Stages against" in captured.out
    # piped (pytest's capture is no terminal): plain progress lines, no bar
    assert "stages: 7/7 steps" in captured.err and "\r" not in captured.err


def test_realistic_quick_shows_every_version_and_full_keeps_its_frames():
    from fzascan.bench.realistic import PROTOCOLS, SETUPS, VERSIONS

    p = PROTOCOLS[0]
    for setup in SETUPS:
        quick = p.quick.held_out(setup)
        assert {v for v, _, _ in quick} == set(VERSIONS), setup
        assert len({z for _, _, z in quick}) == len(p.quick.distances(setup))
        full = p.full.held_out(setup)  # every version at every distance, in the loop's order
        assert full == [(v, k, z) for v in VERSIONS for k, z in enumerate(p.full.distances(setup))]
