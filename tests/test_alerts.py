"""Alert state machine: every transition, hysteresis, stale data, a stream that stops and restarts."""

from __future__ import annotations

import pytest

from moorwatch.model.alerts import NS, AlertRule, AlertState, step
from moorwatch.model.errors import AnalysisInputError

RULE = AlertRule("site-a", "line_1", "slack", "warning", threshold=0.1, for_s=10.0, clear_s=30.0, hysteresis=0.5)


def run(rule, inputs, state=None):
    """inputs: (seconds, probability or None). Returns final state and [(t_s, from, to)]."""
    state = state or AlertState()
    seen = []
    for t, p in inputs:
        state, tr = step(rule, state, p, int(t * NS))
        seen += [(t, x.from_state, x.to_state) for x in tr]
    return state, seen


def test_normal_pending_firing_recovering_normal():
    inputs = [(0, 0.0), (1, 0.2), (5, 0.3), (11, 0.25), (20, 0.04), (30, 0.03), (50, 0.02), (51, 0.0)]
    state, seen = run(RULE, inputs)
    assert seen == [(1, "normal", "pending"), (11, "pending", "firing"), (20, "firing", "recovering"),
                    (50, "recovering", "normal")]
    assert state.state == "normal"


def test_episode_identity_times_and_peak():
    state = AlertState()
    transitions = []
    for t, p in [(1, 0.2), (5, 0.6), (11, 0.3), (12, 0.9), (20, 0.01), (60, 0.01)]:
        state, tr = step(RULE, state, p, int(t * NS))
        transitions += tr
    fired = next(x for x in transitions if x.to_state == "firing")
    resolved = next(x for x in transitions if x.to_state == "normal")
    assert fired.identity == resolved.identity == "site-a/line_1/slack/warning"
    assert fired.started_ns == 1 * NS and fired.time_ns == 11 * NS
    assert resolved.ended_ns == 60 * NS and resolved.started_ns == 1 * NS
    assert resolved.peak_probability == 0.9
    assert fired.episode == resolved.episode == 1


def test_pending_that_does_not_hold_goes_back_to_normal():
    _, seen = run(RULE, [(0, 0.2), (5, 0.05), (20, 0.2), (25, 0.0)])
    assert seen == [(0, "normal", "pending"), (5, "pending", "normal"), (20, "normal", "pending"),
                    (25, "pending", "normal")]


def test_hysteresis_holds_off_flapping():
    # around the threshold 0.1 but above threshold * hysteresis = 0.05: stays firing
    inputs = [(0, 0.2), (10, 0.2)] + [(10 + k, 0.09 if k % 2 else 0.11) for k in range(1, 40)]
    state, seen = run(RULE, inputs)
    assert seen == [(0, "normal", "pending"), (10, "pending", "firing")]
    assert state.state == "firing"


def test_recovering_goes_back_to_firing_when_the_probability_returns():
    _, seen = run(RULE, [(0, 0.2), (10, 0.2), (15, 0.01), (20, 0.2), (25, 0.01), (60, 0.0)])
    assert [s[2] for s in seen] == ["pending", "firing", "recovering", "firing", "recovering", "normal"]


def test_stale_data_is_no_data_and_never_resolves():
    state, seen = run(RULE, [(0, 0.2), (10, 0.3), (15, None), (100, None), (400, None)])
    assert seen[-1] == (15, "firing", "no_data")
    assert state.state == "no_data" and state.before_no_data == "firing"
    # data returns low: recovering, and only clear_s later normal
    state, seen = run(RULE, [(500, 0.0), (520, 0.0), (531, 0.0)], state)
    assert seen == [(500, "no_data", "recovering"), (531, "recovering", "normal")]


def test_stream_that_stops_and_starts_again_while_high_keeps_the_episode():
    state, _ = run(RULE, [(0, 0.2), (10, 0.3)])
    episode = state.episode
    state, seen = run(RULE, [(20, None), (60, 0.4), (70, 0.4)], state)
    assert seen == [(20, "firing", "no_data"), (60, "no_data", "firing")]
    assert state.episode == episode and state.started_ns == 0


def test_no_data_from_normal_returns_to_normal_or_pending():
    _, seen = run(RULE, [(0, 0.0), (1, None), (5, 0.0)])
    assert seen == [(1, "normal", "no_data"), (5, "no_data", "normal")]
    _, seen = run(RULE, [(0, 0.0), (1, None), (5, 0.5), (15, 0.5)])
    assert seen == [(1, "normal", "no_data"), (5, "no_data", "pending"), (15, "pending", "firing")]


def test_zero_hold_times_fire_and_clear_at_once():
    rule = AlertRule("s", "nose_axial", "overload", "critical", threshold=0.01, for_s=0.0, clear_s=0.0)
    _, seen = run(rule, [(0, 0.02), (1, 0.001)])
    assert seen == [(0, "normal", "pending"), (0, "pending", "firing"), (1, "firing", "recovering"),
                    (1, "recovering", "normal")]


def test_severities_are_separate_rules_with_their_own_thresholds():
    warn = AlertRule("s", "line_2", "slack", "warning", threshold=0.05, for_s=0.0)
    crit = AlertRule("s", "line_2", "slack", "critical", threshold=0.5, for_s=0.0)
    ws, _ = run(warn, [(0, 0.2)])
    cs, _ = run(crit, [(0, 0.2)])
    assert ws.state == "firing" and cs.state == "normal"
    assert warn.identity != crit.identity


@pytest.mark.parametrize("kw", [{"threshold": 0.0}, {"threshold": 1.5}, {"hysteresis": 0.0},
                                {"for_s": -1.0}, {"clear_s": float("nan")}])
def test_bad_rules_are_rejected(kw):
    args = {"site": "s", "component": "c", "kind": "slack", "severity": "warning", "threshold": 0.1, **kw}
    with pytest.raises(AnalysisInputError):
        AlertRule(**args)


def test_bad_probability_is_rejected():
    with pytest.raises(AnalysisInputError, match="probability"):
        step(RULE, AlertState(), float("nan"), 0)


def test_alert_bank_equals_step_rule_by_rule():
    import numpy as np

    from moorwatch.model.alerts import AlertBank

    rules = [AlertRule("s", f"c{i}", "overload" if i % 2 else "slack", "warning", threshold=0.05 + 0.1 * (i % 3),
                       for_s=float(i % 4), clear_s=float(2 * (i % 3)), hysteresis=0.5) for i in range(12)]
    bank = AlertBank(rules)
    states = [AlertState() for _ in rules]
    rng = np.random.default_rng(3)
    level = rng.uniform(0, 0.4, len(rules))
    seen_bank, seen_step = [], []
    for k in range(600):
        t = k * NS
        if k % 97 in (40, 41, 42):
            probs = None
        else:
            level = np.clip(level + rng.normal(0, 0.05, len(rules)), 0, 1)
            probs = level.copy()
        seen_bank += [(x.identity, x.to_state, x.time_ns) for x in bank.update(probs, t)]
        for i, r in enumerate(rules):
            states[i], tr = step(r, states[i], None if probs is None else float(probs[i]), t)
            seen_step += [(x.identity, x.to_state, x.time_ns) for x in tr]
    assert sorted(seen_bank) == sorted(seen_step)
    assert len(seen_step) > 50
    assert bank.states == states
