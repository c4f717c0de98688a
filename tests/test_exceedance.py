"""Exceedance probabilities: Rice's rate and first passage against Monte Carlo; invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from moorwatch.model.errors import AnalysisInputError
from moorwatch.model.exceedance import (
    Process,
    crossing_rate_hz,
    design_level,
    exceedance_probability,
    expected_maximum,
    point_probability,
    slack_probability,
)
from moorwatch.model.moments import spectral_moments
from moorwatch.model.turbulence import fft_omegas, gaussian_series


def simulate(spectrum_fn, dt, n, reps, seed):
    w = fft_omegas(n, dt)
    s = spectrum_fn(w)
    x = gaussian_series(np.broadcast_to(s, (reps, w.size)), w, n, dt, np.random.default_rng(seed))
    wf = np.linspace(1e-6, w[-1], 400_000)
    mom = spectral_moments(spectrum_fn(wf)[None, :], wf)
    return x, Process(0.0, float(mom.m0[0]), float(mom.m1[0]), float(mom.m2[0]))


def broad(w):  # low-pass, like a gust force: flat to 2 rad/s
    return np.where(w < 2.0, 1.0, 0.0) + 0.0 * w


def narrow(w):  # a lightly damped oscillator under white noise: zeta = 0.02, wn = 3 rad/s
    wn, z = 3.0, 0.02
    return 1.0 / ((wn**2 - w**2) ** 2 + (2 * z * wn * w) ** 2)


@pytest.mark.parametrize("shape", ["broad", "narrow"])
def test_rice_crossing_rate_matches_monte_carlo(shape):
    fn = broad if shape == "broad" else narrow
    dt, n, reps = 0.05, 2**16, 16
    x, p = simulate(fn, dt, n, reps, 11)
    for r in (0.0, 1.0, 2.0):
        level = r * p.sigma
        ups = np.count_nonzero((x[:, :-1] < level) & (x[:, 1:] >= level))
        rate = ups / (reps * n * dt)
        assert rate == pytest.approx(crossing_rate_hz(p, level), rel=0.10)


@pytest.mark.parametrize("shape,method,tol", [("broad", "poisson", 0.15), ("broad", "vanmarcke", 0.15),
                                               ("narrow", "vanmarcke", 0.25)])
def test_first_passage_probability_against_monte_carlo(shape, method, tol):
    fn = broad if shape == "broad" else narrow
    dt, n, reps = 0.05, 2**16, 16
    x, p = simulate(fn, dt, n, reps, 12)
    exposure = 60.0
    seg = int(exposure / dt)
    chunks = x[:, : (n // seg) * seg].reshape(-1, seg)  # many 60 s exposures
    for r in (2.0, 2.5):
        level = r * p.sigma
        observed = float(np.mean(chunks.max(axis=1) >= level))
        predicted = exceedance_probability(p, level, exposure, method=method)
        assert predicted == pytest.approx(observed, rel=tol, abs=0.01)


def test_vanmarcke_corrects_poisson_for_narrow_band_clumping():
    dt, n, reps = 0.05, 2**16, 16
    x, p = simulate(narrow, dt, n, reps, 13)
    assert p.vanmarcke_q < 0.2
    level, exposure = 2.0 * p.sigma, 60.0
    seg = int(exposure / dt)
    observed = float(np.mean(x[:, : (n // seg) * seg].reshape(-1, seg).max(axis=1) >= level))
    v = exceedance_probability(p, level, exposure, method="vanmarcke")
    po = exceedance_probability(p, level, exposure, method="poisson")
    assert abs(v - observed) < abs(po - observed)


def test_slack_is_a_down_crossing_of_zero():
    p = Process(1500.0, 500.0**2, 0.0, (2 * math.pi * 0.3) ** 2 * 500.0**2)
    assert point_probability(p, 0.0, upper=False) == pytest.approx(0.5 * math.erfc(3.0 / math.sqrt(2)))
    assert slack_probability(p, 600.0, "poisson") == pytest.approx(
        1 - (1 - point_probability(p, 0.0, upper=False)) * math.exp(-0.3 * math.exp(-4.5) * 600.0))


def test_davenport_expected_maximum_and_design_level():
    p = Process(100.0, 4.0, 0.0, 4.0 * (2 * math.pi * 0.5) ** 2)
    n = 0.5 * 600.0
    g = math.sqrt(2 * math.log(n)) + 0.5772156649 / math.sqrt(2 * math.log(n))
    assert expected_maximum(p, 600.0) == pytest.approx(100.0 + g * 2.0)
    a = design_level(p, 0.01, 600.0, method="poisson")
    assert exceedance_probability(p, a, 600.0, method="poisson") == pytest.approx(0.01, rel=1e-6)


def test_bad_inputs_are_named():
    with pytest.raises(AnalysisInputError, match="m0"):
        Process(0.0, -1.0, 0.0, 1.0)
    with pytest.raises(AnalysisInputError, match="exposure_s"):
        exceedance_probability(Process(0.0, 1.0, 0.1, 1.0), 1.0, float("nan"))


processes = st.builds(
    lambda mean, sigma, nu, q: Process(mean, sigma**2, 2 * math.pi * nu * sigma**2 * math.sqrt(1 - q * q),
                                       (2 * math.pi * nu) ** 2 * sigma**2),
    st.floats(-1e4, 1e4), st.floats(1e-3, 1e4), st.floats(1e-3, 5.0), st.floats(0.0, 1.0))


@settings(max_examples=200, deadline=None)
@given(p=processes, level=st.floats(-3e4, 3e4), t1=st.floats(0.0, 3600.0), dt=st.floats(0.0, 3600.0),
       dl=st.floats(0.0, 1e4), method=st.sampled_from(["poisson", "vanmarcke"]), upper=st.booleans())
def test_probabilities_are_bounded_and_monotone(p, level, t1, dt, dl, method, upper):
    a = exceedance_probability(p, level, t1, upper, method)
    assert 0.0 <= a <= 1.0
    assert exceedance_probability(p, level, t1 + dt, upper, method) >= a - 1e-12  # never falls with T
    farther = level + dl if upper else level - dl
    assert exceedance_probability(p, farther, t1, upper, method) <= a + 1e-12  # never rises with the limit
    assert 0.0 <= point_probability(p, level, upper) <= 1.0
    assert a >= point_probability(p, level, upper) - 1e-12


def test_crossing_rates_of_the_default_models_loads_match_monte_carlo(default_structure):
    """Gaussian series with the default model's own output spectra (nose and line loads at the
    paper's wind): Rice's rates from the model's moments against counted crossings."""
    from moorwatch.model.analysis import analyze
    from moorwatch.model.turbulence import WindState

    res = analyze(default_structure, WindState(20.0, 1.5), describe_modes=0)
    dt, n, reps = 0.02, 2**17, 4
    w = fft_omegas(n, dt)
    rng = np.random.default_rng(21)
    for name in ("nose_vertical", "line_2", "nose_lateral"):
        i = [ld.component for ld in res.loads].index(name)
        spec = np.interp(w, res.omega_rad_s, res.output_spectra[i], left=res.output_spectra[i][0], right=0.0)
        x = gaussian_series(np.broadcast_to(spec, (reps, w.size)), w, n, dt, rng)
        ld = res.load(name)
        p = Process(0.0, ld.m0, ld.m1, ld.m2)
        for r in (0.0, 1.5):
            level = r * p.sigma
            ups = np.count_nonzero((x[:, :-1] < level) & (x[:, 1:] >= level)) / (reps * n * dt)
            assert ups == pytest.approx(crossing_rate_hz(p, level), rel=0.10), (name, r)


@settings(max_examples=200, deadline=None)
@given(mean=st.floats(-5e4, 5e4), sigma=st.floats(0.0, 2e4), rate=st.floats(1e-3, 5.0),
       limit=st.floats(1.0, 1e5), exposure=st.floats(1.0, 7200.0))
def test_point_probabilities_and_expected_maxima_against_their_closed_forms(mean, sigma, rate, limit, exposure):
    """The vectorised point-in-time probabilities (the pipeline's) against the normal tail by
    erfc, with the no-fluctuation limit (0 or 1 by the mean's side), and the expected maximum
    against Davenport's formula written out, for a process whose Rice rate is ``rate``."""
    from moorwatch.model.exceedance import expected_maxima, point_probabilities

    m0 = sigma**2
    m2 = (2 * math.pi * rate) ** 2 * m0
    over = point_probabilities([mean], [m0], [limit], True) + point_probabilities([mean], [m0], [-limit], False)
    slack = point_probabilities([mean], [m0], 0.0, False)
    if m0 > 0:
        s = math.sqrt(m0)  # the value the function squares back (sigma**2 may round below 1e-308)
        tail = lambda r: 0.5 * math.erfc(r / math.sqrt(2.0))  # noqa: E731
        want_over = tail((limit - mean) / s) + tail((mean + limit) / s)
        want_slack = tail(mean / s)
        n = rate * exposure
        g = math.sqrt(2 * math.log(n)) + 0.5772156649015329 / math.sqrt(2 * math.log(n)) if n > math.e else 1.0
        assert expected_maxima([mean], [m0], [m2], exposure)[0] == pytest.approx(mean + g * s, rel=1e-9, abs=1e-9)
    else:
        want_over = float(abs(mean) >= limit)  # a load exactly at the level counts as beyond it
        want_slack = float(mean <= 0)
        assert expected_maxima([mean], [m0], [m2], exposure)[0] == mean
    assert over[0] == pytest.approx(want_over, rel=1e-9, abs=1e-300)
    assert slack[0] == pytest.approx(want_slack, rel=1e-9, abs=1e-300)
