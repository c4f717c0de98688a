"""What the dashboards show, from the demo's real files: the MCAP log as Foxglove reads it (schema
names, field titles with units, log time on the samples' clock, the 3D scene, the shipped
layout against the log) and the .rrd in the real Rerun web viewer (a screenshot, looked at)."""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from moorwatch.service.pipeline.scene import STATE_RGB

ROOT = Path(__file__).resolve().parents[1]
NS = 1_000_000_000
pytestmark = pytest.mark.timeout(300)


def _messages(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        msgs = [(ch.topic, m.log_time, m.publish_time, json.loads(m.data)) for _, ch, m in reader.iter_messages()]
    return schemas, msgs


def test_every_channel_names_its_schema_as_its_title_and_every_field_has_a_title_and_description(demo_log):
    path, _ = demo_log
    schemas, _ = _messages(path)

    def props(d):
        if isinstance(d, dict):
            yield from d.get("properties", {}).items()
            for v in d.values():
                yield from props(v)
        elif isinstance(d, list):
            for v in d:
                yield from props(v)

    for topic, sch in schemas.items():
        body = json.loads(sch.data)
        assert body["title"] == sch.name, topic  # one name for a message in the log, its schema and the docs
        if sch.name.startswith("moorwatch.") and sch.name not in ("moorwatch.WindRecord", "moorwatch.Rejected"):
            for name, p in props(body):
                assert p.get("title") and p.get("description"), (topic, name)
                auto = name.replace("_", " ").title()  # pydantic's automatic title: "Time Ns", "U M S"
                assert p["title"] != auto or " " not in auto, (topic, name, p["title"])
    est = json.loads(schemas["/demo-site/estimate"].data)["properties"]
    assert est["mean_speed_m_s"]["title"] == "Mean wind speed (m/s)"
    assert est["time_ns"]["title"] == "Time (ns, UTC)"


def test_the_demo_log_plays_on_the_samples_clock(demo_log):
    """log_time = event time in the demo's log (the choice documented in docs/operations.md),
    so that its 37 minutes span 37 minutes on Foxglove's timeline, not the 15 s they took."""
    path, _ = demo_log
    _, msgs = _messages(path)
    assert all(lt == pt for _, lt, pt, _ in msgs)
    wind = [d for t, _, _, d in msgs if t.endswith("/wind")]
    span = (wind[-1]["samples"][-1]["time_ns"] - wind[0]["samples"][0]["time_ns"]) / NS
    lts = [lt for _, lt, _, _ in msgs]
    assert (max(lts) - min(lts)) / NS == pytest.approx(span, rel=0.01) and span > 1800


def test_the_scene_draws_the_structure_once_then_each_element_as_its_state_changes(demo_log):
    path, _ = demo_log
    _, msgs = _messages(path)
    scenes = [(lt, d) for t, lt, _, d in msgs if t == "/demo-site/scene"]
    first = scenes[0][1]
    ids = {e["id"] for e in first["entities"]}
    assert {"structure", "hull_0", "element/line_1", "element/line_4", "element/spring_line",
            "element/nose_structure"} <= ids
    assert all(e["frame_id"] == "demo-site" for e in first["entities"])
    # the paper's Z-down frame turned to Foxglove's Z up: a half turn about X
    assert first["entities"][0]["lines"][0]["pose"]["orientation"] == {"x": 1.0, "y": 0.0, "z": 0.0, "w": 0.0}
    rgb = {tuple(c): s for s, c in STATE_RGB.items()}
    seen: dict[str, set] = {}
    for _, d in scenes[1:]:
        assert not {e["id"] for e in d["entities"]} & {"structure", "hull_0"}  # only the changes after the first
        for e in d["entities"]:
            c = e["lines"][0]["color"]
            seen.setdefault(e["id"], set()).add(rgb[tuple(round(v * 255) for v in (c["r"], c["g"], c["b"]))])
    # the storm took the nose to critical and a line to warning or critical, and both back
    assert "critical" in seen["element/nose_structure"] and "normal" in seen["element/nose_structure"]
    assert seen["element/line_1"] & {"warning", "critical"}
    # each alert transition to firing of a component is followed by its element's colour change
    alerts = [(lt, d) for t, lt, _, d in msgs if t == "/demo-site/alerts" and d["to_state"] == "firing"
              and d["severity"] == "critical" and d["component"] == "nose_lateral"]
    assert alerts
    t_fire = alerts[0][0]
    after = [d for lt, d in scenes if lt >= t_fire]
    assert any(e["id"] == "element/nose_structure" and rgb[tuple(round(v * 255) for v in (
        e["lines"][0]["color"]["r"], e["lines"][0]["color"]["g"], e["lines"][0]["color"]["b"]))] == "critical"
        for d in after for e in d["entities"])


def _resolve(schema: dict, defs: dict, path: list[str]) -> bool:
    node = schema
    for part in path:
        if "$ref" in node:
            node = defs[node["$ref"].split("/")[-1]]
        if "anyOf" in node:
            node = next(x for x in node["anyOf"] if x.get("type") != "null")
        if node.get("type") == "array":
            node = node["items"]
            if "$ref" in node:
                node = defs[node["$ref"].split("/")[-1]]
        if part not in node.get("properties", {}):
            return False
        node = node["properties"][part]
    return True


def test_the_shipped_foxglove_layout_is_current_and_reads_fields_the_log_has(demo_log):
    from moorwatch.service.cli.main import main

    shipped = ROOT / "docs" / "foxglove" / "moorwatch-demo-layout.json"
    out = Path(demo_log[0]).with_name("layout.json")
    assert main(["layout", "--site", "demo-site", "--out", str(out)]) == 0
    assert json.loads(out.read_text()) == json.loads(shipped.read_text())
    lay = json.loads(shipped.read_text())
    schemas, _ = _messages(demo_log[0])
    n = 0
    for panel_id, cfg in lay["configById"].items():
        for p in cfg.get("paths", []):
            topic, rest = p["value"].split(".", 1)
            body = json.loads(schemas[topic].data)
            fields = [re.sub(r"\[:\]\{.*?\}$|\[:\]$", "", x) for x in rest.split(".")]
            assert _resolve(body, body.get("$defs", {}), fields), (panel_id, p["value"])
            n += 1
        for topic in [cfg.get("topicToRender"), cfg.get("topicPath"), *cfg.get("topics", {})]:
            assert topic is None or topic in schemas, (panel_id, topic)
    assert n >= 25  # the wind, both probabilities and the RMS of every component
    # every panel of the layout tree is configured, and every configured panel is placed
    placed = re.findall(r'"([A-Za-z0-9]+![A-Za-z0-9_]+)"', json.dumps(lay["layout"]))
    assert sorted(placed) == sorted(lay["configById"])


@pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="Debian's chromium is not installed "
                    "(apt-get install chromium): the Rerun web viewer cannot be screenshot")
def test_the_rerun_view_as_a_user_sees_it(demo_log, tmp_path):
    """The demo's .rrd in the real web viewer: the tab shows its views (wind, probabilities,
    load RMS by unit, the 3D model, alerts, rejections), with the thresholds' colours and the
    model's state colours on screen. (docs/img/rerun-demo.png is one such picture.)"""
    pytest.importorskip("playwright", reason="playwright is not installed (pip install '.[test]')")
    if shutil.which("rerun", path=str(Path(sys.executable).parent)) is None:
        pytest.skip("the rerun command of rerun-sdk is not beside this python")
    sys.path.insert(0, str(ROOT / "scripts"))
    import matplotlib.image as mpimg
    import numpy as np
    from screenshot_rerun import screenshot

    def pixels(img, rgb, tol=30):
        return int((np.abs(img - np.array(rgb)).max(axis=-1) <= tol).sum())

    def shown(path):
        img = (mpimg.imread(path)[..., :3] * 255).astype(int)
        # the threshold lines (orange warning, red critical) and the model's normal and slack colours
        return (img.std() > 20 and pixels(img, STATE_RGB["warning"]) > 200 and pixels(img, STATE_RGB["critical"]) > 200
                and pixels(img, STATE_RGB["normal"]) > 200 and pixels(img, STATE_RGB["slack"]) > 50)

    rrd = Path(demo_log[0]).with_suffix(".rrd")
    shot = screenshot(rrd, tmp_path / "rerun.png", wait_s=90.0, ready=shown)
    img = mpimg.imread(shot)
    assert img.shape[0] >= 900 and img.shape[1] >= 1500
    assert shown(shot)
    # the viewer's server (a wrapper and the binary it starts) is gone, not left running
    left = []
    for cmd in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            text = cmd.read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if "--serve-web" in text and str(rrd) in text:
            left.append(text)
    assert not left, left


def test_the_scenes_element_states_are_those_of_the_alerts_and_validity_so_far():
    """SceneState.update (which skips the elements when neither an alert nor a component's
    validity moved) against the states recomputed from scratch after every update, over a
    random sequence of alert transitions (both severities, several kinds per component) and
    loads with lines going in and out of the linear model: the same states, and each update
    reports exactly the elements whose state changed."""
    from types import SimpleNamespace

    import numpy as np

    from moorwatch.service.pipeline.config import load_config
    from moorwatch.service.pipeline.events import Events
    from moorwatch.service.pipeline.protocol import LoadsRecord
    from moorwatch.service.pipeline.scene import SceneState, monitored_elements
    from moorwatch.service.pipeline.sites import build_pipelines

    structure = next(iter(build_pipelines(load_config(None)).values())).settings.structure
    elements = monitored_elements(structure)
    comps = sorted({c for cs in elements.values() for c in cs})
    rng = np.random.default_rng(4)
    scene, firing, valid = SceneState.of(structure), {}, {}
    rank = {"normal": 0, "slack": 1, "warning": 2, "critical": 3}

    def expected() -> dict[str, str]:
        def state(c: str) -> str:
            sev = [s for ident, s in firing.items() if ident.split("/")[1] == c]
            return "critical" if "critical" in sev else "warning" if sev else (
                "normal" if valid.get(c, True) else "slack")
        return {el: max((state(c) for c in cs), key=rank.__getitem__) for el, cs in elements.items()}

    before: dict[str, str] = {}
    for _ in range(400):
        alerts = []
        for _ in range(int(rng.integers(0, 3)) if rng.random() < 0.3 else 0):
            c, kind, sev = rng.choice(comps), rng.choice(["overload", "slack"]), rng.choice(["warning", "critical"])
            to = rng.choice(["pending", "firing", "recovering", "normal", "no_data"])
            alerts.append(SimpleNamespace(identity=f"s/{c}/{kind}/{sev}", severity=str(sev), to_state=str(to)))
            if to in ("firing", "recovering"):
                firing[alerts[-1].identity] = str(sev)
            else:
                firing.pop(alerts[-1].identity, None)
        loads = []
        if rng.random() < 0.8:
            if rng.random() < 0.2:
                valid = {c: bool(rng.random() < 0.8) for c in comps}
            loads = [LoadsRecord({"site": "s", "time_ns": 1, "components": [
                {"component": c, "linear_valid": valid.get(c, True)} for c in comps]})]
        changed = scene.update(Events(loads=loads, alerts=alerts))
        want = expected()
        assert scene.states == want
        assert changed == {el: st for el, st in want.items() if before.get(el) != st}
        before = want
