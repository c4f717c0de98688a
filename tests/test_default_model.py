"""The default model against the paper: Table 2 and the static column of Table 3."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from moorwatch.model.analysis import analyze, prepare
from moorwatch.model.spec import parse_model_dict
from moorwatch.model.turbulence import WindState

TABLE2 = [("Weathervane", 0.58, 0.43), ("Lateral", 1.1, 0.23), ("Axial", 2.6, 0.12), ("Pitch", 3.9, 0.036),
          ("Yaw", 6.9, 0.29), ("Pitch", 8.7, 0.14), ("Boom bend", 11.0, 0.015),
          ("Roll & boom twist", 14.0, 0.02), ("Boom twist", 18.0, 0.002), ("Tower bend", 31.0, 0.003)]
STATIC = {"nose_axial": -1593.0, "nose_vertical": 4494.0, "nose_lateral": 0.0, "line_1": 1526.0,
          "line_2": 1738.0, "line_3": 1790.0, "line_4": 1616.0, "spring_line": 203.0, "boom_torque": 0.0}
# the six RMS values of Table 3 the reference gives (line_1, line_4 and boom_torque are held back)
RMS = {"nose_axial": 1488.0, "nose_vertical": 1262.0, "nose_lateral": 7479.0, "line_2": 1279.0,
       "line_3": 1287.0, "spring_line": 2581.0}


@pytest.fixture(scope="module")
def result(default_structure):
    return analyze(default_structure, WindState(20.0, 1.5))


@pytest.mark.parametrize("i", range(10))
def test_mode_frequency_and_damping_match_table_2(result, i):
    desc, omega, zeta = TABLE2[i]
    tol = 0.10 if i < 6 else 0.20
    assert result.modes.omega_rad_s[i] == pytest.approx(omega, rel=tol)
    z = result.modes.damping_ratio[i]
    assert abs(z - zeta) <= max(0.3 * zeta, 0.02)


# Modes 3 and 4 as the paper describes them: Table 2 names them "Axial" and "Pitch", and its text
# says both are "axial in which the nose is compressed or stretched, and the aerostat pitches"
# (Figure 3, of mode 3, is captioned "Pitch"): Table 2's name for the larger share of each, the
# text's other motion for the second (model/data/aerostat_50m.targets.toml says the same).
DESCRIPTIONS = [d for d, _, _ in TABLE2]
DESCRIPTIONS[2], DESCRIPTIONS[3] = "Axial & pitch", "Pitch & axial"


@pytest.mark.parametrize("i", range(10))
def test_mode_descriptions_follow_the_papers_order(result, i):
    assert result.modes.descriptions[i] == DESCRIPTIONS[i]


@pytest.mark.parametrize("name", list(STATIC))
def test_static_column_of_table_3(result, name):
    got = result.load(name).static
    want = STATIC[name]
    if abs(want) > 1000:
        assert got == pytest.approx(want, rel=0.15)
    elif name == "spring_line":
        assert abs(got - want) <= 150.0
    else:  # lateral rows vanish by symmetry
        assert abs(got) < 1e-6 * max(abs(v) for v in STATIC.values())


@pytest.mark.parametrize("name", list(RMS))
def test_rms_column_of_table_3(result, name):
    assert result.load(name).rms == pytest.approx(RMS[name], rel=0.10)


def test_loads_are_positive_definite_statistics(result):
    for ld in result.loads:
        assert ld.rms > 0 and math.isfinite(ld.rms)
        assert ld.upcrossing_rate_hz > 0
        assert 0 <= ld.bandwidth_epsilon <= 1 and 0 <= ld.vanmarcke_q <= 1


def test_without_weathercock_spring_the_weathervane_mode_is_the_lines_spurious_stiffness(default_dict):
    """The paper's alternative (no weathercock spring, a zero-frequency weathervane mode). The
    rigid rotation about the bearing is then held only by the lines' linear geometric stiffness,
    which a finite rotation would not stretch (the linear theory does not see that the lines'
    ends turn together): omega^2 is at most that spurious energy's Rayleigh quotient
    r^T K_G r / r^T M r (the lowest eigenvalue is the minimum of the quotient), and above zero."""
    from moorwatch.model.analysis import static_solution, stiffness_at
    from moorwatch.model.modes import ZERO_TOL, refine_low_modes, solve_modes

    d = copy.deepcopy(default_dict)
    d["aero"]["weathercock_spring"] = False
    s = prepare(parse_model_dict(d))
    res = analyze(s, WindState(20.0, 1.5))
    static, _ = static_solution(s, 20.0)
    r = s.rigid_yaw
    kg = np.tensordot(static.tensions_n, s.geometric, axes=1)
    spurious = float(r @ kg @ r) / float(r @ s.m @ r)
    # the eigenvalue itself (the dense solver's, refined as modes_of does, before the rigid-mode
    # test) obeys the Rayleigh bound
    static_k = stiffness_at(s, 20.0, static.tensions_n)
    lam, phi = solve_modes(static_k, s.m)
    lam, phi = refine_low_modes(static_k, s.m, lam, phi, 5)
    assert 0.0 < lam[0] <= spurious * (1 + 1e-9)
    if res.modes.rigid[0]:
        # a free weathervane, the paper's alternative ("a zero frequency rigid body mode"): the
        # spurious energy is within ZERO_TOL of the terms that make it up (modes.ZERO_TOL)
        a = np.abs(phi[:, 0])
        assert res.modes.omega_rad_s[0] == 0.0 and lam[0] <= ZERO_TOL * float(a @ np.abs(static_k) @ a)
    else:
        assert res.modes.omega_rad_s[0] ** 2 == pytest.approx(lam[0], rel=1e-6)
    assert np.sqrt(lam[0]) < 0.1 * TABLE2[0][1]
    assert res.modes.descriptions[0] == "Weathervane"
    for ld in res.loads:
        assert math.isfinite(ld.rms) and math.isfinite(ld.static)
    # statics do not depend on the spring (the static load is symmetric)
    ref = analyze(prepare(parse_model_dict(default_dict)), WindState(20.0, 1.5))
    for a, b in zip(ref.loads, res.loads, strict=True):
        assert b.static == pytest.approx(a.static, rel=1e-9, abs=1e-6)


def test_loads_grow_with_wind_and_turbulence(default_structure):
    low = analyze(default_structure, WindState(10.0, 0.75), describe_modes=0)
    high = analyze(default_structure, WindState(20.0, 1.5), describe_modes=0)
    # drag grows as U^2 and pulls the hull aft: the nose pulls it forward harder (at 10 m/s the
    # raked lines' pull forward can outweigh the drag: the nose may even push aft)
    assert high.load("nose_axial").static < low.load("nose_axial").static
    for name in ("nose_vertical", "line_1", "line_2"):
        assert high.load(name).rms > low.load(name).rms


def test_slack_lines_are_flagged_outside_the_linear_model(default_structure):
    """A line is outside the linear model (a line that pushes as well as pulls) where it is slack
    more than Phi(-3) = 0.135 % of the time, by the point-in-time probability of its Gaussian
    tension (model.exceedance, not the flag's own formula); components that are not lines never
    are; a storm flags every line a light wind flags, and more. (The default model's spring
    line is in compression statically in light wind, so it is flagged at 10 m/s already.)"""
    from moorwatch.model.exceedance import Process, point_probability

    names = default_structure.output_names
    phi_minus_3 = 0.5 * math.erfc(3.0 / math.sqrt(2.0))
    flagged = {}
    for wind in (WindState(10.0, 0.75), WindState(30.0, 6.0)):
        res = analyze(default_structure, wind, describe_modes=0)
        for name, ld in zip(names, res.loads, strict=True):
            slack_now = point_probability(Process(ld.static, ld.m0, ld.m1, ld.m2), 0.0, upper=False)
            assert (not ld.linear_valid) == (ld.tension_only and slack_now > phi_minus_3), (wind, name)
        flagged[wind.mean_speed_m_s] = {n for n, ld in zip(names, res.loads, strict=True) if not ld.linear_valid}
    assert flagged[10.0] < flagged[30.0] and "line_1" in flagged[30.0]


@pytest.mark.parametrize("speed", [3.0, 6.2, 10.0])
def test_weathercock_mode_stays_elastic_in_light_wind(default_structure, speed):
    """With the weathercock spring the first mode is a real oscillation whose omega^2 grows
    with U^2 (the spring ~ q), not a free weathervane taken for rigid (a 1e-9 zero test did
    that up to 6.2 m/s)."""
    from moorwatch.model.analysis import static_solution
    from moorwatch.model.modes import modes_of

    _, k = static_solution(default_structure, speed)
    modes = modes_of(default_structure, k, default_structure.c_struct, 0)
    _, k20 = static_solution(default_structure, 20.0)
    w20 = modes_of(default_structure, k20, default_structure.c_struct, 0).omega_rad_s[0]
    assert not modes.rigid[0]
    # well above the spurious omega^2 the lines' geometric stiffness adds (the rigid rotation's
    # Rayleigh quotient r^T K_G r / r^T M r, 1e-3 rad^2/s^2), and below 20 m/s's
    st, _ = static_solution(default_structure, speed)
    r = default_structure.rigid_yaw
    spurious = float(r @ np.tensordot(st.tensions_n, default_structure.geometric, axes=1) @ r) / float(
        r @ default_structure.m @ r)
    assert 4 * spurious < modes.omega_rad_s[0] ** 2 < w20**2


def test_statics_that_vanish_by_symmetry_are_reported_as_zero_not_as_rounding_noise(result, default_structure):
    """The symmetric model's lateral statics are rounding noise (about 1e-9 N) whose digits follow
    the order of a sum; the analysis reports them as 0, so that replays reproduce them exactly."""
    from moorwatch.model.analysis import zero_by_symmetry

    raw = result.static.outputs
    names = default_structure.output_names
    for name in ("nose_lateral", "boom_torque"):
        i = names.index(name)
        assert abs(raw[i]) < 1e-6 and result.load(name).static == 0.0
        assert result.load(name).design == pytest.approx(3.0 * result.load(name).rms, rel=1e-15)
    # genuine statics are kept, whatever their sign; noise is judged against each output's RMS
    got = zero_by_symmetry(np.array([-5e-10, 5e-10, -2e-6, 3.0]), np.array([1.0, 0.0, 1e3, 0.0]))
    np.testing.assert_array_equal(got, [0.0, 0.0, -2e-6, 3.0])
