"""The README's commands, as shown, on a fresh copy of the demo's output: every `moorwatch` (and
`cp`) line of its ```sh blocks is run in order in a folder laid out as the repository (docs/,
model/, demo-output/), with another recorder's log as `other.mcap`. `make demo` and `make test`
are CI itself."""

from __future__ import annotations

import re
import shlex
import shutil
from pathlib import Path

import pytest

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.service.cli.main import main
from tests.test_replay import T0, _foreign_log

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(600)


def readme_commands(text: str) -> list[list[str]]:
    """The command lines of the README's ```sh blocks (continuations joined, comments cut)."""
    out = []
    for block in re.findall(r"```sh\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words and words[0] != "make":
                out.append(words)
    return out


def test_the_readme_lists_the_commands_this_test_runs():
    cmds = readme_commands((ROOT / "README.md").read_text())
    assert len(cmds) >= 12
    assert {c[0] for c in cmds} == {".venv/bin/moorwatch", "cp"}
    assert {c[1] for c in cmds if c[0] != "cp"} >= {"replay", "compare", "report", "analyze", "calibrate"}


def test_every_readme_command_runs_as_shown(demo_log, tmp_path, monkeypatch, capsys):
    work = tmp_path / "repo"
    work.mkdir()
    for name in ("docs", "model"):
        (work / name).symlink_to(ROOT / name)
    shutil.copytree(Path(demo_log[0]).parent, work / "demo-output")
    blocks = scenario_blocks(Scenario("f", (Segment(240.0, 12.0, None, 0.1),)), 20.0, 4, T0)
    _foreign_log(work / "other.mcap", blocks, bad=0)
    monkeypatch.chdir(work)
    cmds = readme_commands((ROOT / "README.md").read_text())
    # the README's analyze block names my_aerostat.toml, which its calibrate block copies: copy first
    for c in [c for c in cmds if c[0] == "cp"] + [c for c in cmds if c[0] != "cp"]:
        if c[0] == "cp":
            shutil.copy(c[1], c[2])
            continue
        code = main(c[1:])
        out, err = capsys.readouterr()
        assert code == 0, (" ".join(c), out[-2000:], err[-2000:])
        if c[1:3] == ["replay", "demo-output/moorwatch-demo.mcap"] and "--compare" in c:
            assert "IDENTICAL" in out.upper()
    assert (work / "demo-output" / "moorwatch-demo-report" / "report.html").is_file()
    assert (work / "whatif.mcap").is_file() and (work / "out" / "mode_shapes.png").is_file()
    import matplotlib.image as mpimg

    img = mpimg.imread(work / "sweep" / "sweep.png")  # loads and probabilities over wind speed
    assert img.shape[0] > 900 and img[..., :3].std() > 0.05
    assert (work / "demo-layout.json").is_file()
    assert (work / "my_aerostat.calibrated.toml").is_file() and (work / "fit.json").is_file()
