"""Studies on Dask (moorwatch.replay.study, `moorwatch study`): the same merged study on a
2-worker LocalCluster as one replay after another, a what-if that changes the alerts, and clear
errors for a log that is not one and for a scheduler that is not there."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from moorwatch.replay.run import recorded_config
from moorwatch.replay.study import StudyError, plan, run_study

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "golden.mcap"


@pytest.fixture()
def logs(tmp_path):
    out = []
    for name in ("day1", "day2"):
        p = tmp_path / "logs" / f"{name}.mcap"
        p.parent.mkdir(exist_ok=True)
        shutil.copy(GOLDEN, p)
        out.append(p)
    return out


def _whatif():
    """The recorded configuration with every limit three times higher (a stronger hull, say)."""
    from moorwatch.service.pipeline.sites import site_settings

    cfg, models = recorded_config(GOLDEN)
    sites = []
    for sc in cfg.sites:
        limits = site_settings(sc).limits
        sites.append(sc.model_copy(update={"limits": {c: 3 * v for c, v in limits.items() if v is not None}}))
    return cfg.model_copy(update={"sites": sites})


def _outputs(path: Path) -> list[tuple[str, bytes]]:
    with open(path, "rb") as f:
        return [(c.topic, m.data) for _, c, m in make_reader(f).iter_messages()
                if c.topic.endswith(("/loads", "/alerts", "/estimate"))]


def _relative(study: dict, root: Path) -> dict:
    return json.loads(json.dumps(study).replace(str(root), "<out>"))


def test_a_local_cluster_gives_the_study_of_one_replay_after_another(logs, tmp_path):
    cfg = _whatif()
    serial, _ = run_study(plan(logs, tmp_path / "serial", "site", cfg), cfg, workers=0)
    seen = []
    dask, timing = run_study(plan(logs, tmp_path / "dask", "site", cfg), cfg, workers=2,
                             progress=lambda done, total, name: seen.append((done, total)))
    assert _relative(serial, tmp_path / "serial") == _relative(dask, tmp_path / "dask")
    assert seen[-1] == (2, 2) and len(timing["tasks"]) == 2
    assert all(t["worker"].startswith("tcp://127.0.0.1:") for t in timing["tasks"])
    # and their what-if logs hold the same outputs, byte for byte
    for a, b in zip(sorted((tmp_path / "serial").glob("*.mcap")), sorted((tmp_path / "dask").glob("*.mcap")),
                    strict=True):
        assert a.name == b.name and _outputs(a) == _outputs(b) and _outputs(a)
    # the stronger structure fires fewer alerts than the recording, over both logs
    s = serial["sites"]["golden"]
    assert s["logs"] == 2
    assert s["whatif"]["alerts_fired"] < s["recorded"]["alerts_fired"]


def test_the_study_command_writes_its_comparison(logs, tmp_path):
    out = tmp_path / "study"
    r = subprocess.run([sys.executable, "-m", "moorwatch.service.cli", "study", *map(str, logs), "--out", str(out),
                        "--workers", "0"], cwd=ROOT, capture_output=True, text=True, timeout=200)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "golden: 2 log(s)" in r.stdout and "highest P what-if" in r.stdout
    data = json.loads((out / "study.json").read_text())
    assert [t["name"] for t in data["study"]["tasks"]] == ["day1.mcap", "day2.mcap"]
    # the recorded configuration replayed: the what-if is the recording
    g = data["study"]["sites"]["golden"]
    assert g["whatif"]["alerts_fired"] == g["recorded"]["alerts_fired"] > 0
    assert g["whatif"]["highest"] == g["recorded"]["highest"]
    assert sorted(p.name for p in out.glob("*.whatif.mcap")) == ["day1.whatif.mcap", "day2.whatif.mcap"]
    # and its page, with the site's plot embedded
    page = (out / "study.html").read_text()
    assert "<h2>golden</h2>" in page and "data:image/png;base64," in page and "day2.whatif.mcap" in page
    assert (out / "study-golden.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_failing_replay_is_named_with_its_worker(logs, tmp_path):
    bad = tmp_path / "logs" / "broken.mcap"
    bad.write_bytes(GOLDEN.read_bytes()[:200])  # the magic and the header, then nothing
    with pytest.raises(StudyError, match=r"broken\.mcap.*failed on a Dask worker tcp://127\.0\.0\.1:\d+"):
        run_study(plan([logs[0], bad], tmp_path / "out"), None, workers=2)
    with pytest.raises(StudyError, match=r"broken\.mcap failed"):
        run_study(plan([bad], tmp_path / "out"), None, workers=0)


def test_bad_study_inputs_are_clear_errors(tmp_path):
    with pytest.raises(StudyError, match=r"log '.*nowhere\.mcap' does not exist"):
        plan([tmp_path / "nowhere.mcap"], tmp_path)
    with pytest.raises(StudyError, match=r"no Dask scheduler answered at 'tcp://127\.0\.0\.1:9'"):
        run_study(plan([GOLDEN], tmp_path / "out"), None, scheduler="tcp://127.0.0.1:9", connect_timeout_s=1.0)
