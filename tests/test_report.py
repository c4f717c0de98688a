"""`moorwatch report` on the demo's own log: its numbers against the log, read independently,
and every plot and the page produced."""

from __future__ import annotations

import json

import matplotlib.image as mpimg
import pytest
from mcap.reader import make_reader

from moorwatch.replay.report import write_report
from moorwatch.replay.stats import _Bins

pytestmark = pytest.mark.timeout(300)
NS = 1_000_000_000


def test_the_report_of_the_demo_log_matches_the_log(demo_log, tmp_path):
    path, summary = demo_log
    dest = write_report(path, tmp_path / "report")
    rep = json.loads((dest / "report.json").read_text())["sites"]["demo-site"]

    msgs: dict[str, list] = {}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages():
            msgs.setdefault(ch.topic.split("/")[-1], []).append(json.loads(m.data))
    times = [s["time_ns"] for w in msgs["wind"] for s in w["samples"]]
    assert rep["accepted"] == len(times) > 0
    assert rep["duration_s"] == pytest.approx((max(times) - min(times)) / NS)
    est = msgs["estimate"]
    assert rep["estimates"] == len(est)
    assert rep["mean_availability"] == pytest.approx(sum(e["availability"] for e in est) / len(est))
    assert sum(rep["wind_speed_histogram"]["counts"]) == sum(1 for e in est if e["sufficient"])
    fired = sum(1 for a in msgs["alerts"] if a["from_state"] == "pending" and a["to_state"] == "firing")
    assert rep["alerts_fired"] == fired == summary["alerts_fired"] > 0
    assert rep["alerts_cleared"] == summary["alerts_cleared"] > 0
    # one alert per condition: the report and the demo count the same conditions
    assert rep["conditions_fired"] == summary["fired"] > 0
    assert rep["conditions_cleared"] == summary["cleared"] > 0
    assert [(f["condition"], f["severity"]) for f in rep["firing_at_end"]] == [tuple(x) for x in
                                                                               summary["firing_at_end"]]
    loads = msgs["loads"]
    th = rep["thresholds"]
    for comp in ("line_1", "line_2", "nose_axial", "boom_torque"):
        ps = [(m["time_ns"], c["p_overload"]) for m in loads for c in m["components"] if c["component"] == comp]
        assert rep["highest"][f"{comp}/overload"]["p"] == pytest.approx(max(p for _, p in ps))
        above = sum(min((t1 - t0) / NS, 60.0) for (t0, _), (t1, p) in zip(ps[:-1], ps[1:], strict=True)
                    if p >= th[f"{comp}/overload"]["warning"])
        assert rep["time_above_s"].get(f"{comp}/overload/warning", 0.0) == pytest.approx(above)
    # each episode lasts from its start to its end
    for ep in rep["episodes"]:
        if ep["ended_ns"]:
            assert ep["duration_s"] == pytest.approx((ep["ended_ns"] - ep["started_ns"]) / NS)

    pngs = sorted(p.name for p in dest.glob("*.png"))
    assert pngs == ["demo-site-alerts.png", "demo-site-loads.png", "demo-site-probability-vs-wind.png",
                    "demo-site-wind.png"]
    for p in dest.glob("*.png"):
        img = mpimg.imread(p)
        assert img.shape[0] > 300 and img.shape[1] > 500
        assert img[..., :3].std() > 0.05  # not a blank canvas
    page = (dest / "report.html").read_text()
    assert page.count("<img") == 4 and page.count("data:image/png;base64,") == 4
    assert "demo-site" in page and "Alert episodes" in page
    # the configuration the log recorded, its limits in their units, and a summary in UTC on top
    st = rep["settings"]
    assert st["window_s"] == 300.0 and st["model_name"] == "aerostat_50m"
    assert st["limits"]["boom_torque"] == 300_000.0 and st["units"]["boom_torque"] == "N m"
    assert "300,000 N m" in page and "All times are UTC" in page
    est_u = [(e["mean_speed_m_s"], e["time_ns"]) for e in est if e["sufficient"]]
    assert rep["peak_wind"] == {"m_s": max(est_u)[0], "time_ns": max(est_u)[1]}
    assert page.index("Summary") < page.index("Configuration") < page.index("Alert episodes")
    assert f"Mean wind peaked at {max(est_u)[0]:.1f} m/s" in page


def test_one_clock_for_every_plot_and_peaks_of_episodes_still_firing(demo_log, tmp_path):
    """A log cut in the storm (a replay with --end): the series are on the samples' own UTC
    clock, the alert bars start where the alerts say, and an episode still firing at the end
    has the highest probability its rule read to the end of the log, not the one it fired at."""
    import numpy as np

    from moorwatch.replay.stats import LogStats
    from moorwatch.service.cli.main import main

    path, _ = demo_log
    whole = LogStats([path]).sites["demo-site"]
    start, end = whole.first_ns, whole.last_ns  # event time (the demo's log_time is its compressed wall clock)
    cut = tmp_path / "cut.mcap"
    stop_ns = start + int(0.55 * (end - start))
    assert main(["replay", str(path), "--end", str(stop_ns / NS), "--out", str(cut)]) == 0
    stats = LogStats([cut])
    site = stats.sites["demo-site"]
    t, _ = site.bins.series("U")
    ests = []
    with open(cut, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["/demo-site/estimate", "/demo-site/loads"]):
            ests.append((ch.topic, json.loads(m.data)))
    est_t = [d["time_ns"] for tp, d in ests if tp.endswith("estimate") and d["sufficient"]]
    # each bin's middle lies within the sufficient estimates' own times (absolute, not from zero)
    assert min(est_t) - site.bins.width_ns <= t.min() and t.max() <= max(est_t) + site.bins.width_ns
    still = [ep for ep in stats.summary()["sites"]["demo-site"]["episodes"] if ep["ended_ns"] is None]
    assert still, "a log cut in the storm ends with alerts firing"
    rules = stats.rules_for("demo-site")
    for ep in still:
        w, c, basis = rules[(ep["component"], ep["kind"])]
        key = f"p_{ep['kind']}" + ("" if basis == "exposure" else "_now")
        read = [x[key] for tp, d in ests if tp.endswith("loads") and d["time_ns"] >= ep["started_ns"]
                for x in d["components"] if x["component"] == ep["component"]]
        assert ep["peak"] == pytest.approx(max(read))
        assert np.isfinite(ep["peak"]) and ep["peak"] >= w
    page = (write_report(cut, tmp_path / "rep") / "report.html").read_text()
    assert "still firing at the end:" in page


def test_time_series_bins_stay_bounded():
    b = _Bins(max_bins=100)
    for i in range(100_000):
        b.add(i * 10 * NS, {"U": float(i % 7)}, {"p": float(i)})
    assert len(b.sums) <= 100 and len(b.maxs) <= 100
    t, v = b.series("p", "max")
    assert v[-1] == 99_999.0
    _, u = b.series("U")
    assert u.mean() == pytest.approx(3.0, rel=0.01)


def test_the_shipped_example_configurations_load_and_the_what_if_replays_the_demo(demo_log, tmp_path):
    """docs/examples/site.toml loads with its sites' rules resolved; whatif.toml replays the demo's
    log with --out, and compare reads both logs (the README's commands)."""
    from pathlib import Path

    from moorwatch.service.cli.main import main
    from moorwatch.service.pipeline.config import load_config
    from moorwatch.service.pipeline.sites import site_settings

    examples = Path(__file__).resolve().parents[1] / "docs" / "examples"
    cfg = load_config(examples / "site.toml")
    a = site_settings(cfg.sites[0])
    assert a.limits["line_1"] == 45_000.0 and a.limits["boom_torque"] is None
    assert next(r for r in a.rules if r.component == "nose_lateral" and r.kind == "overload").bound == "upper"
    assert cfg.alertmanager.url and cfg.metrics.address() == ("127.0.0.1", 9464)
    path, _ = demo_log
    out = tmp_path / "whatif.mcap"
    assert main(["replay", str(path), "--config", str(examples / "whatif.toml"), "--out", str(out)]) == 0
    assert main(["compare", str(path), str(out)]) == 0
