"""Alert rules as configuration: limits that cannot vanish, rules per component and kind,
inhibition (one alert per condition), validity and probability bands in every alert."""

from __future__ import annotations

import math

import pytest

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.errors import ConfigError
from moorwatch.service.pipeline.modelfile import default_model_text
from moorwatch.service.pipeline.site import SitePipeline
from moorwatch.service.pipeline.sites import site_settings

# the calm at 6 m/s: there every line of the default model is beyond 4.1 RMS of slack (at 8 m/s and
# 10 % the forward lines' margin static/RMS is 2.4 on the session-14 calibration, under the slack
# warning's own threshold 3: not calm for them)
STORM = Scenario(name="s", description="calm, storm, calm",
                 segments=(Segment(90.0, 6.0, None, 0.10), Segment(150.0, 30.0, None, 0.20),
                           Segment(200.0, 6.0, None, 0.10)))


def _settings(tmp_path=None, model_text: str | None = None, **site):
    site = {"id": "s", "window_s": 60.0, **site}
    if model_text is not None:
        path = tmp_path / "model.toml"
        path.write_text(model_text)
        site["model"] = str(path)
    return site_settings(load_config(None, sites=[site]).sites[0])


def _without_monitoring() -> str:
    text = default_model_text()
    return text[:text.index("[monitoring.limits]")]


def test_a_partial_site_limits_table_overrides_only_what_it_names():
    st = _settings(limits={"line_1": 45_000.0})
    assert st.limits["line_1"] == 45_000.0
    assert st.limits["line_2"] == 40_000.0 and st.limits["boom_torque"] == 300_000.0  # the model file's
    conds = {(r.component, r.kind) for r in st.rules}
    assert ("line_2", "overload") in conds and ("nose_lateral", "overload") in conds


def test_a_component_without_a_limit_is_a_start_up_error(tmp_path):
    with pytest.raises(ConfigError, match=r"components without a limit: \[.*'nose_axial'.*\]; give each a limit"):
        _settings(tmp_path, _without_monitoring(), limits={"line_1": 40_000.0})


def test_none_switches_overload_off_explicitly_and_status_lists_it():
    st = _settings(limits={"boom_torque": "none"})
    assert st.limits["boom_torque"] is None
    assert ("boom_torque", "overload") not in {(r.component, r.kind) for r in st.rules}
    pipe = SitePipeline(st)
    assert pipe.rules_status()["unmonitored"] == ["boom_torque"]


@pytest.mark.parametrize("limits, match", [
    ({"line_9": 1.0}, r"'line_9', which the model does not have \(did you mean 'line_\d'\?\)"),
    ({"line_1": -5.0}, r"limit of 'line_1' = -5.0: expected a number > 0 \(N or N m\) or 'none'"),
    ({"line_1": "off"}, r"limits.line_1"),
])
def test_bad_limits_name_the_component_and_what_was_expected(limits, match):
    with pytest.raises(ConfigError, match=match):
        _settings(limits=limits)


def test_warning_above_critical_is_refused_naming_both_sources():
    with pytest.raises(ConfigError, match=r"rule s/line_2/overload: warning = 0\.2 \(site 's' rules\[1\]\) is not "
                                          r"below critical = 0\.1 \(built-in defaults\)"):
        _settings(rules=[{"component": "line_2", "kind": "overload", "warning": 0.2}])
    with pytest.raises(ConfigError, match=r"warning = 0\.5 \(site 's' alerts rules\[1\]\)"):
        _settings(alerts={"overload_warning": 0.5})


@pytest.mark.parametrize("rule, match", [
    ({"component": "line_7", "kind": "slack"}, r"'line_7' is not an output of the model \(did you mean 'line_\d'\?\)"),
    ({"component": "nose_axial", "kind": "slack"}, r"'nose_axial' is not tension-only"),
    ({"labels": {"severity": "low"}}, r"label 'severity' is set by moorwatch itself"),
    ({"labels": {"9team": "x"}}, r"label name '9team'"),
    ({"summary": "P = {prob}"}, r"summary names \['prob'\]"),
    ({"warning": 1.5}, r"rules\[1\].warning: Input should be less than 1"),
    ({"colour": "red"}, r"rules\[1\].colour: Extra inputs are not permitted \(got .red.\); expected one of"),
])
def test_bad_rules_are_clear_errors(rule, match):
    with pytest.raises(ConfigError, match=match):
        _settings(rules=[rule])


def test_rules_layer_in_order_and_a_rule_can_be_disabled():
    st = _settings(rules=[{"kind": "overload", "for_s": 30.0, "labels": {"team": "crew-a"}},
                          {"component": "line_1", "kind": "overload", "enabled": False},
                          {"component": "line_2", "kind": "overload", "critical": 0.5,
                           "summary": "{site} {component}"}])
    by = {(r.component, r.kind): r for r in st.rules}
    assert not by[("line_1", "overload")].enabled
    assert by[("line_2", "overload")].critical == 0.5 and by[("line_2", "overload")].warning == 0.01
    assert by[("line_3", "overload")].for_s == 30.0 and dict(by[("line_3", "overload")].labels) == {"team": "crew-a"}
    # the model file's defaults: slack on the point-in-time probability, the spring line's off (with why)
    assert by[("line_3", "slack")].basis == "now" and by[("line_3", "slack")].warning == 0.00135
    assert not by[("spring_line", "slack")].enabled and "slack by design" in by[("spring_line", "slack")].note
    pipe = SitePipeline(st)
    assert not any(r.component == "line_1" and r.kind == "overload" for r in pipe.bank.rules)
    assert len(pipe.bank.rules) == 2 * sum(r.enabled for r in st.rules)


def _run(st, blocks):
    pipe = SitePipeline(st)
    alerts, loads = [], []
    for b in blocks:
        ev = pipe.feed(b)
        alerts += ev.alerts
        loads += ev.loads
    return pipe, alerts, loads


@pytest.fixture(scope="module")
def storm_run():
    st = site_settings(load_config(None, sites=[{"id": "s", "window_s": 60.0}]).sites[0])
    blocks = scenario_blocks(STORM, 20.0, 11, 1_800_000_000 * 10**9)
    pipe, alerts, loads = _run(st, blocks[:240])
    firing = pipe.firing_conditions()
    current = pipe.current_alerts()
    _, alerts2, loads2 = _run(st, blocks)
    return firing, alerts, current, alerts2, loads2


def test_critical_inhibits_warning_one_alert_per_condition(storm_run):
    firing, alerts, current, _, _ = storm_run
    assert firing and len({f["condition"] for f in firing}) == len(firing)
    crit_active: set[str] = set()
    for a in alerts:
        if a.severity == "critical":
            if a.to_state in ("firing", "recovering"):
                crit_active.add(a.condition)
            elif a.to_state == "normal":
                crit_active.discard(a.condition)
        else:
            assert a.inhibited == (a.condition in crit_active), a
        assert a.condition == a.identity.rsplit("/", 1)[0]
    assert {f["condition"] for f in firing if f["severity"] == "critical"} == crit_active
    # the present state: a warning whose critical is active is inhibited, and only such a warning
    inhibited = {a.condition for a in current if a.inhibited}
    assert inhibited and inhibited <= crit_active
    assert all(a.severity == "warning" for a in current if a.inhibited)
    warned = {a.condition for a in current if a.severity == "warning" and a.to_state == "firing"}
    assert inhibited == warned & crit_active


def test_every_alert_carries_validity_band_and_summary(storm_run):
    _, alerts, _, _, _ = storm_run
    fired = [a for a in alerts if a.from_state == "pending" and a.to_state == "firing"]
    assert fired
    for a in fired:
        assert a.linear_valid is not None and a.band is not None and a.summary.startswith("s: P(")
        assert a.band[0] <= a.probability <= a.band[1]
        if not a.linear_valid:
            assert "outside the linear model" in a.summary and a.validity
    assert any(not a.linear_valid for a in fired)


def test_bands_hold_the_central_value_and_every_alert_clears_in_the_calm(storm_run):
    _, _, _, alerts, loads = storm_run
    for ld in loads[::10]:
        for c in ld.components:
            for p, band in ((c.p_overload, c.p_overload_band), (c.p_slack, c.p_slack_band),
                            (c.p_overload_now, c.p_overload_now_band), (c.p_slack_now, c.p_slack_now_band)):
                if p is None:
                    assert band is None
                    continue
                assert band[0] <= p <= band[1] and 0.0 <= band[0] and band[1] <= 1.0
            assert (c.validity is None) == c.linear_valid
    active: set[str] = set()
    for a in alerts:
        if a.from_state == "pending" and a.to_state == "firing":
            active.add(a.identity)
        elif a.from_state == "recovering" and a.to_state == "normal":
            active.discard(a.identity)
    assert not active, f"still firing after the calm: {sorted(active)}"


def test_a_rule_on_the_upper_bound_fires_no_later_than_on_the_central_value():
    blocks = scenario_blocks(STORM, 20.0, 11, 1_800_000_000 * 10**9)[:240]

    def first_fired(bound):
        st = site_settings(load_config(None, sites=[{"id": "s", "window_s": 60.0, "rules": [
            {"kind": "*", "bound": bound}]}]).sites[0])
        _, alerts, _ = _run(st, blocks)
        out = {}
        for a in alerts:
            if a.from_state == "pending" and a.to_state == "firing":
                out.setdefault(a.identity, a.time_ns)
        return out

    central, upper = first_fired("central"), first_fired("upper")
    assert set(central) <= set(upper)
    assert all(upper[k] <= central[k] for k in central)
    assert any(upper[k] < central[k] for k in central)


def test_the_band_follows_its_formula_through_an_independent_response():
    """The band of docs/operations.md ("Alerting"), recomputed here with the exact analysis at the
    estimate moved by one standard uncertainty per input, against the pipeline's (the response
    table): U, sigma_u, sigma_v, sigma_w; effects added in quadrature in probit space."""
    from scipy.special import ndtr, ndtri

    from moorwatch.model.analysis import analyze
    from moorwatch.model.exceedance import two_sided_exceedance_probabilities
    from moorwatch.model.turbulence import PAPER_SCALES_M, WindState

    st = site_settings(load_config(None, sites=[{"id": "s", "window_s": 120.0}]).sites[0])
    blocks = scenario_blocks(Scenario(name="x", segments=(Segment(150.0, 20.0, None, 0.08),)), 20.0, 5,
                             1_800_000_000 * 10**9)
    pipe, _, loads = _run(st, blocks)
    ld, est = loads[-1], pipe.last_estimate
    t, w_s = est.integral_time_s, st.window_s
    lu, lv, lw = PAPER_SCALES_M
    sd_u = ld.sigma_u_m_s * math.sqrt(2 * t / w_s)
    deltas = (math.sqrt(t / (2 * w_s)), math.sqrt(5 / 16 * t * lv / lu / w_s), math.sqrt(5 / 16 * t * lw / lu / w_s))
    assert deltas[0] == pytest.approx(est.sigma_u_rel_uncertainty)
    i = list(st.structure.output_names).index("nose_lateral")
    sig = (ld.sigma_u_m_s, ld.sigma_v_m_s, ld.sigma_w_m_s)

    def p_at(u, s3):
        res = analyze(st.structure, WindState(u, *s3, *PAPER_SCALES_M), st.method, k_design=st.k_design,
                      describe_modes=0, grid_points=st.grid_points, peak_points=st.peak_points)
        m = res.moments
        return float(two_sided_exceedance_probabilities(res.static.outputs[i], m.m0[i], m.m1[i], m.m2[i], 30_000.0,
                                                        -30_000.0, 600.0))

    p0 = p_at(ld.wind_m_s, sig)
    moved = [p_at(ld.wind_m_s + sd_u, sig)] + [
        p_at(ld.wind_m_s, tuple(s * (1 + d) if k == j else s for k, s in enumerate(sig)))
        for j, d in enumerate(deltas)]
    sd_z = math.sqrt(sum((ndtri(p) - ndtri(p0)) ** 2 for p in moved))
    c = next(c for c in ld.components if c.component == "nose_lateral")
    assert 1e-4 < c.p_overload < 0.999  # a probability the band can show
    # the table against the exact analysis: within 1e-4 on the moments (docs/model.md), 1e-3 on a
    # probability this far in the tail; the band's ends the same: the pipeline reads the moved
    # mean speed from the table too, and the moved sigmas through the gust inputs' shares
    # (exact but for the bearing friction's damper, site._responses) where this test reruns the
    # analysis at each. (With U moved to first order, (U'/U)^2, the ends were 2.2 % off.)
    assert c.p_overload == pytest.approx(p0, rel=1e-3)
    assert c.p_overload_band[0] == pytest.approx(ndtr(ndtri(p0) - 1.6448536269514722 * sd_z), rel=1e-3)
    assert c.p_overload_band[1] == pytest.approx(ndtr(ndtri(p0) + 1.6448536269514722 * sd_z), rel=1e-3)


@pytest.mark.parametrize("old, new, match", [
    ('component = "spring_line"\nkind = "slack"', 'component = "nose_axial"\nkind = "slack"',
     r"monitoring rules\[3\]: component 'nose_axial' is not tension-only"),
    ("nose_axial = 30000.0", "nose_axle = 30000.0", r"monitoring.limits names 'nose_axle', which is not an output"),
    ("boom_torque = 300000.0", "boom_torque = -1.0", r"limit of 'boom_torque' = -1.0: expected a number > 0"),
])
def test_a_broken_monitoring_section_of_a_model_file_is_a_clear_error(old, new, match):
    from moorwatch.model.errors import ModelError
    from moorwatch.model.spec import parse_model_toml

    text = default_model_text()
    assert old in text
    with pytest.raises(ModelError, match=match):
        parse_model_toml(text.replace(old, new), "m.toml")


def test_the_exact_path_gives_the_bands_the_table_gives():
    """Where the response table does not apply (light wind, another scale) the band comes from
    the exact analysis at the wind (its per-input shares): against the table's bands (the
    table's shares): the same first-order moves from two responses."""
    blocks = scenario_blocks(Scenario(name="x", segments=(Segment(150.0, 20.0, None, 0.08),)), 20.0, 5,
                             1_800_000_000 * 10**9)
    out = {}
    for response in ("table", "exact"):
        st = site_settings(load_config(None, sites=[{"id": "s", "window_s": 120.0, "response": response}]).sites[0])
        _, _, loads = _run(st, blocks)
        out[response] = loads[-1]
    checked = 0
    for ct, ce in zip(out["table"].components, out["exact"].components, strict=True):
        for name in ("p_overload_band", "p_slack_band", "p_overload_now_band", "p_slack_now_band"):
            bt, be = getattr(ct, name), getattr(ce, name)
            if bt is None or not (1e-6 < bt[1] < 0.999):
                continue
            assert be[0] == pytest.approx(bt[0], rel=0.05) and be[1] == pytest.approx(bt[1], rel=0.05), (
                ct.component, name, bt, be)
            checked += 1
    assert checked >= 4
