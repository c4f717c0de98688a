"""The response table against the exact rerun: moments, statics and probabilities (issue 5: any
shortcut stays within 0.5 % of an exact rerun; it measures about 1e-4)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from moorwatch.model.analysis import analyze, prepare
from moorwatch.model.synthesis import scenario_blocks, scenario_from_dict
from moorwatch.model.table import ResponseTable
from moorwatch.model.turbulence import WindState
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.site import SitePipeline
from moorwatch.service.pipeline.sites import site_settings
from tests.conftest import spec_of

pytestmark = pytest.mark.timeout(300)
T0 = 1_800_000_000 * 10**9


def test_moments_are_the_sum_of_the_inputs_shares(default_structure):
    res = analyze(default_structure, WindState(17.0, 2.1, 1.3, 0.9), coulomb=False, input_moments=True,
                  describe_modes=0)
    m = res.input_moments.m
    for k, field in enumerate(("m0", "m1", "m2", "m4")):
        np.testing.assert_allclose(m[k, :, :-1].sum(axis=0), getattr(res.moments, field), rtol=1e-12)
    # the bearing rotation's m2 is the variance of its rate
    assert np.sqrt(m[2, :, -1].sum()) == pytest.approx(res.bearing_rate_rms_rad_s, rel=1e-12)


def test_damper_derivative_against_a_finite_difference(default_dict):
    """d m / d c from the table's Sherman-Morrison derivative against two exact analyses with a
    larger viscous bearing damper (the bearing's viscous damping adds to C exactly like c_eq)."""
    base = default_dict
    dc = 5.0
    base["bearing"]["coulomb_torque_n_m"] = 0.0
    lo = prepare(spec_of(base))
    base["bearing"]["viscous_n_m_s_rad"] += dc
    hi = prepare(spec_of(base))
    wind = WindState(20.0, 1.5)
    a = analyze(lo, wind, describe_modes=0, input_moments=True)
    b = analyze(hi, wind, describe_modes=0)
    fd = (b.moments.m0 - a.moments.m0) / dc
    der = a.input_moments.dm_dc[0, :, :-1].sum(axis=0)
    big = np.abs(fd) > 1e-6 * np.abs(a.moments.m0)
    np.testing.assert_allclose(der[big], fd[big], rtol=2e-2)


@pytest.mark.parametrize("speed", [3.3, 9.1, 20.0, 26.7, 34.0])
@pytest.mark.parametrize("intensity", [0.03, 0.12, 0.25])
def test_table_against_the_exact_rerun(default_structure, speed, intensity):
    table = ResponseTable(default_structure)
    wind = WindState(speed, intensity * speed, 0.7 * intensity * speed, 0.45 * intensity * speed)
    got = table.evaluate(wind)
    if got is None:  # the friction's first-order correction would move a moment by over 1 %
        assert table.fallbacks == 1 and speed < 20.0  # light wind: the exact analysis answers
        return
    ref = analyze(default_structure, wind, describe_modes=0)
    for g, r in zip(got.loads, ref.loads, strict=True):
        assert g.rms == pytest.approx(r.rms, rel=1e-3)
        assert g.static == pytest.approx(r.static, rel=1e-3, abs=1e-3 * max(1.0, r.rms))
        assert g.upcrossing_rate_hz == pytest.approx(r.upcrossing_rate_hz, rel=1e-3)
        assert g.m4 == pytest.approx(r.m4, rel=1e-3)
    # the damper itself comes from the rate variance to first order in c (0.45 % off at 3.3 m/s and
    # 3 % turbulence, where friction is strongest); what it does to the loads is held to 1e-3 above
    assert got.bearing_c_eq == pytest.approx(ref.bearing_equivalent_damping_n_m_s_rad, rel=1e-2)


def test_heavy_friction_and_other_scales_fall_back(default_dict):
    default_dict["bearing"]["coulomb_torque_n_m"] = 2000.0
    table = ResponseTable(prepare(spec_of(default_dict)))
    assert table.evaluate(WindState(20.0, 1.5)) is None
    assert table.fallbacks == 1
    assert ResponseTable(prepare(spec_of(default_dict | {"bearing": {**default_dict["bearing"],
                                                                     "coulomb_torque_n_m": 0.0}}))
                         ).evaluate(WindState(20.0, 1.5, length_u_m=300.0)) is None


RAMP = scenario_from_dict({"name": "ramp", "segments": [
    {"duration_s": 150, "speed_m_s": 6.0, "intensity": 0.08},
    {"duration_s": 450, "speed_m_s": 6.0, "speed_end_m_s": 31.0, "intensity": 0.08, "intensity_end": 0.22},
    {"duration_s": 150, "speed_m_s": 31.0, "speed_end_m_s": 26.0, "intensity": 0.22}]})


def test_pipeline_with_the_table_matches_the_exact_pipeline():
    """A ramp from calm to past the thresholds: every load's RMS and static within 1e-3, every probability within 0.5 %
    (relative, where it exceeds 1e-6) of the pipeline that reruns the analysis at each update,
    and the same alert transitions at the same times."""
    cfg = load_config(None, sites=[{"id": "s", "window_s": 120.0, "rate_hz": 5.0}])
    st = site_settings(cfg.sites[0])
    runs = {}
    for mode in ("table", "exact"):
        pipe = SitePipeline(dataclasses.replace(st, response=mode))
        loads, alerts = [], []
        for b in scenario_blocks(RAMP, 5.0, 11, T0):
            ev = pipe.feed(b)
            loads += ev.loads
            alerts += [(a.identity, a.to_state, a.time_ns) for a in ev.alerts]
        runs[mode] = (loads, alerts)
    (lt, at), (le, ae) = runs["table"], runs["exact"]
    assert len(lt) == len(le) > 600
    worst = 0.0
    for x, y in zip(lt, le, strict=True):
        assert x.time_ns == y.time_ns
        for cx, cy in zip(x.components, y.components, strict=True):
            assert cx.rms == pytest.approx(cy.rms, rel=1e-3)
            assert cx.static == pytest.approx(cy.static, rel=1e-3, abs=1e-3 * cy.rms)
            for px, py in ((cx.p_overload, cy.p_overload), (cx.p_slack, cy.p_slack)):
                if py is not None and py > 1e-6:
                    worst = max(worst, abs(px / py - 1.0))
    assert worst < 5e-3
    assert at == ae


def test_warming_fills_the_neighbourhood_of_the_speeds_in_use_and_changes_nothing(default_structure):
    from moorwatch.model.table import WARM_REACH

    cold, warm = ResponseTable(default_structure), ResponseTable(default_structure)
    wind = WindState(12.3, 1.1)
    first = warm.evaluate(wind)
    assert warm.nodes_computed == 2 and warm.warming
    n = 0
    while warm.warm():
        n += 1
    assert not warm.warming and n == 2 * WARM_REACH  # the reach on both sides of both nodes, less the two
    j = first.nodes[0]
    for k in range(j - WARM_REACH, j + 1 + WARM_REACH + 1):
        assert k in warm._nodes
    # a query in the warmed range computes no node, and the numbers are those of a cold table
    before = warm.nodes_computed
    for u in (11.5, 12.3, 13.1):
        a, b = warm.evaluate(WindState(u, 1.1)), cold.evaluate(WindState(u, 1.1))
        assert a.static.tobytes() == b.static.tobytes() and a.moments.m0.tobytes() == b.moments.m0.tobytes()
    assert warm.nodes_computed == before


def _friction_damper_scalar(a2: float, r0: float, r1: float) -> float | None:
    """The reference: the scalar Newton iteration row by row (what the table ran per row)."""
    import math

    if not (r0 > 0.0):
        return None
    c = math.sqrt(a2 / r0)
    for _ in range(50):
        f = c * c * (r0 + c * r1) - a2
        df = 2.0 * c * r0 + 3.0 * c * c * r1
        if df <= 0.0:
            return None
        step = f / df
        c -= step
        if c <= 0.0:
            return None
        if abs(step) <= 1e-13 * c:
            break
    if r0 + c * r1 <= 0.5 * r0:
        return None
    return c


def test_friction_dampers_are_the_scalar_iteration_to_the_bit():
    """Every row of the vectorised Newton iteration against the scalar one: the same c to the
    bit, or not found where the scalar gives none: rows that converge in a few steps, whose
    friction halves the variance, whose slope turns negative, with r0 zero, negative or NaN,
    and however many rows share the call (one, or all): up to eight take the iteration in Python
    floats, more the array's, and the two agree to the bit on every row."""
    from moorwatch.model.table import friction_dampers

    rng = np.random.default_rng(7)
    m = 4000
    r0 = 10.0 ** rng.uniform(-6, 2, m) * rng.choice([1.0, 1.0, 1.0, 0.0, -1.0], m)
    r1 = r0 * rng.uniform(-3, 3, m) * 10.0 ** rng.uniform(-3, 1, m)
    r0[:5] = [np.nan, 0.0, -1.0, 1e-300, 1.0]
    r1[4] = np.nan
    a2 = 0.37
    c, found = friction_dampers(a2, r0, r1)
    for i in range(m):
        want = _friction_damper_scalar(a2, float(r0[i]), float(r1[i]))
        assert found[i] == (want is not None), i
        if want is not None:
            assert c[i] == want or (np.isnan(want) and np.isnan(c[i])), i
            one, ok1 = friction_dampers(a2, r0[i:i + 1], r1[i:i + 1])
            assert ok1[0] and (one[0] == c[i] or np.isnan(c[i]))
    kinds = {"found": found.sum(), "none": (~found).sum()}
    assert kinds["found"] > 1000 and kinds["none"] > 500
    # a few rows (a site's own update) take the iteration in Python floats: the array's bits,
    # its c as well where nothing is found, in calls of 1 to 8 rows
    from moorwatch.model.table import _SCALAR_ROWS, _friction_dampers_array

    assert _SCALAR_ROWS == 8
    for k in range(0, m, 7):
        sl = slice(k, k + 1 + k % 8)
        c_few, f_few = friction_dampers(a2, r0[sl], r1[sl])
        c_arr, f_arr = _friction_dampers_array(a2, r0[sl], r1[sl])
        assert np.array_equal(f_few, f_arr) and np.array_equal(f_few, found[sl]), k
        assert np.array_equal(c_few, c_arr, equal_nan=True), k
