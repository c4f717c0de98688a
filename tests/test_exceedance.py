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
    exceedance_probabilities,
    exceedance_probability,
    expected_maximum,
    point_probability,
    slack_probability,
    two_sided_exceedance_probabilities,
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


@pytest.mark.parametrize("method", ["poisson", "vanmarcke"])
@pytest.mark.parametrize("r", [0.5, 3.0, 8.0, 12.0, 20.0, 30.0])
def test_small_probabilities_and_their_complements_keep_their_digits(method, r):
    """P = 1 - A exp(-eta T) and its complement 1 - P = A exp(-eta T) against the same formulas
    in 400-digit arithmetic (mpmath), one- and two-sided, to 1e-12 relative: far in the tail
    (P down to 1e-190) and near certainty (1 - P down to 1e-300), where 1 - (1 - x) in double
    precision would round P to a multiple of 1.1e-16 and leave 1 - P no digits at all."""
    import mpmath

    mpmath.mp.dps = 400  # 1 - surv keeps 200 digits beyond a P of 1e-196
    m0, m1, m2, exposure = 4.0, 1.0, 0.5, 600.0
    sigma, nu0 = 2.0, math.sqrt(m2 / m0) / (2 * math.pi)
    q = math.sqrt(1.0 - m1 * m1 / (m0 * m2))
    from moorwatch.model.exceedance import BANDWIDTH_EXPONENT

    def rate(rr):  # the single barrier's rate, as exceedance_probabilities and its docstring give it
        e = mpmath.exp(-rr * rr / 2)
        if method == "poisson":
            return nu0 * e
        clump = 1 - mpmath.exp(-mpmath.sqrt(2 * mpmath.pi) * mpmath.mpf(q) ** BANDWIDTH_EXPONENT * rr)
        return min(nu0 * e * clump / (1 - e), mpmath.mpf(nu0))

    for level, upper in ((r * sigma, True), (-r * sigma, True)):  # beyond the level, and already past it
        rr = mpmath.mpf(level) / sigma
        a = mpmath.ncdf(rr)
        eta = rate(rr) if rr > 0 else mpmath.mpf(nu0)
        surv = a * mpmath.exp(-eta * exposure)
        p = exceedance_probabilities(0.0, m0, m1, m2, level, exposure, upper, method)
        s = exceedance_probabilities(0.0, m0, m1, m2, level, exposure, upper, method, survival=True)
        assert float(p) == pytest.approx(float(1 - surv), rel=1e-12, abs=1e-300)
        assert float(s) == pytest.approx(float(surv), rel=1e-12, abs=1e-300)
    if method == "poisson":  # two-sided: the band [-r sigma, r sigma], Rice's rates of both barriers added
        rr = mpmath.mpf(r)
        inside = 2 * mpmath.ncdf(rr) - 1
        surv = inside * mpmath.exp(-2 * nu0 * mpmath.exp(-rr * rr / 2) * exposure)
        p = two_sided_exceedance_probabilities(0.0, m0, m1, m2, r * sigma, -r * sigma, exposure, "poisson")
        s = two_sided_exceedance_probabilities(0.0, m0, m1, m2, r * sigma, -r * sigma, exposure, "poisson",
                                               survival=True)
        assert float(p) == pytest.approx(float(1 - surv), rel=1e-12, abs=1e-300)
        assert float(s) == pytest.approx(float(surv), rel=1e-12, abs=1e-300)
        # the mean beyond the upper barrier: inside from the two far tails
        s_out = two_sided_exceedance_probabilities(3 * r * sigma, m0, m1, m2, r * sigma, -r * sigma, exposure,
                                                   "poisson", survival=True)
        ru, rl = mpmath.mpf(-2 * r), mpmath.mpf(4 * r)
        inside = mpmath.ncdf(ru) - mpmath.ncdf(-rl)
        eta = nu0 * (mpmath.exp(-ru * ru / 2) + mpmath.exp(-rl * rl / 2))
        assert float(s_out) == pytest.approx(float(inside * mpmath.exp(-eta * exposure)), rel=1e-10, abs=1e-300)


def test_a_band_near_certainty_does_not_move_with_the_last_bit_of_the_arithmetic():
    """The pipeline's 5 to 95 % bands (``_bands``: the central and moved states' probabilities in
    probit space) for a line whose slack is near certain: P = 1 - 1.6e-7 at the central state
    and 1 - 3e-16 at a moved one. Changes of 1e-12 to 2e-10 in the RMS, what another CPU's
    rounding does, move the band by about that much. Before the probit was taken from the
    complement, the moved P's eps-steps (1 - 2.2e-16 or 1 - 3.3e-16) made the lower edge jump
    between 0.511 and 0.565 over the same sweep; a replayed log's band moved from 0.215 to 0.249."""
    from moorwatch.model.moments import SpectralMoments
    from moorwatch.service.pipeline.site import _bands, component_probabilities

    class _Pipe:  # what _bands reads of a pipeline
        class settings:
            band_z = 1.6448536269514722

    edges = []
    for k in range(200):
        # five states (central, then four moved), one line: mean tension 390 N, sigma 200 to 251 N
        sig = np.array([[200.0], [250.7308894], [200.0], [210.0], [200.0]]) * (1.0 + k * 1e-12)
        m0 = sig**2
        mom = SpectralMoments(m0, 0.8 * m0, m0, m0)  # 1 rad/s, q = 0.6
        args = (np.full((5, 1), 390.0), mom, np.array([False]), np.array([0.0]), np.array([True]),
                np.full((5, 1), 600.0))
        every, spare = component_probabilities(*args, survival=True)
        assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(every, component_probabilities(*args),
                                                                          strict=True))
        lo, hi = _bands([_Pipe()], every, 1, spare)
        p = every[1]
        assert 1 - 1e-6 < p[0, 0] < 1 - 1e-8 and 1 - 1e-15 < p[1, 0] < 1  # the case the docstring names
        assert lo[1][0, 0] < p[0, 0] <= hi[1][0, 0]
        edges.append((lo[1][0, 0], hi[1][0, 0]))
    edges = np.array(edges)
    assert np.abs(np.diff(edges, axis=0)).max() < 1e-9


def test_both_sides_and_shared_rates_are_the_separate_calls_to_the_bit():
    """point_probabilities_both gives point_probabilities above and below bit for bit (no
    fluctuation, the mean at the level, NaN, a zero level among 20,000 random ones); the
    exceedance functions given their rates (nu0_hz, q: what the pipeline computes once for
    both calls) give what they compute themselves."""
    from moorwatch.model.exceedance import point_probabilities, point_probabilities_both
    from moorwatch.model.moments import rice_rate_hz, vanmarcke_q

    rng = np.random.default_rng(3)
    n = 20_000
    mean, m0, level = rng.normal(0, 1e4, n), np.abs(rng.normal(0, 1e7, n)), rng.normal(0, 1e4, n)
    m0[::7] = 0.0
    level[::11] = mean[::11]
    level[::13] = 0.0
    m0[::19] = 1e-300
    mean[5], m0[6], level[8], m0[9] = np.nan, np.nan, np.nan, -1.0
    above, below = point_probabilities_both(mean, m0, level)
    assert np.array_equal(above, point_probabilities(mean, m0, level, True), equal_nan=True)
    assert np.array_equal(below, point_probabilities(mean, m0, level, False), equal_nan=True)
    m2 = m0 * rng.uniform(0.1, 10.0, n)
    m1 = np.sqrt(np.abs(m0 * m2)) * rng.uniform(0.0, 1.0, n)
    rates = {"nu0_hz": rice_rate_hz(m0, m2), "q": vanmarcke_q(m0, m1, m2)}
    lim = np.abs(level) + 1.0
    for survival in (False, True, "both"):
        got = two_sided_exceedance_probabilities(mean, m0, m1, m2, lim, -lim, 600.0, survival=survival, **rates)
        want = two_sided_exceedance_probabilities(mean, m0, m1, m2, lim, -lim, 600.0, survival=survival)
        assert np.array_equal(got, want, equal_nan=True)
        got = exceedance_probabilities(mean, m0, m1, m2, 0.0, 600.0, False, survival=survival, **rates)
        want = exceedance_probabilities(mean, m0, m1, m2, 0.0, 600.0, False, survival=survival)
        assert np.array_equal(got, want, equal_nan=True)


def test_limit_and_slack_probabilities_are_the_separate_calls_to_the_bit():
    """limit_and_slack_probabilities (the pipeline's one evaluation of a component's overload,
    slack and point-in-time probabilities) gives what two_sided_exceedance_probabilities (the
    band [-limit, limit]), exceedance_probabilities (below zero) and point_probabilities_both
    (at limit, -limit and 0) give, bit for bit, over 40,000 random loads with the edge cases
    among them: no fluctuation, m0 of 1e-300, a mean of 0 and -0, at the limit, NaN, a zero
    limit, zero rates and exposures, a narrow-band process (q = 0); once with every element
    fluctuating (the usual call, whose point-in-time values come from the exceedance's own
    tails) and once with the rest."""
    from moorwatch.model.exceedance import LimitProbabilities, limit_and_slack_probabilities, point_probabilities_both
    from moorwatch.model.moments import rice_rate_hz, vanmarcke_q

    rng = np.random.default_rng(11)
    n = 40_000
    mean, m0 = rng.normal(0, 1e4, n), np.abs(rng.normal(0, 1e7, n))
    lim = np.abs(rng.normal(0, 1e4, n)) + rng.choice([0.0, 1.0, 1e-3], n)
    m0[::7] = 0.0
    m0[::19] = 1e-300
    mean[::23], mean[::29] = 0.0, -0.0
    mean[::31] = lim[::31]
    lim[::41] = 0.0
    mean[5], m0[6], lim[8], m0[9] = np.nan, np.nan, np.nan, -1.0
    m2 = m0 * rng.uniform(0.1, 10.0, n)
    m2[::37] = 0.0
    m1 = np.sqrt(np.abs(m0 * m2)) * rng.uniform(0.0, 1.0, n)
    m1[::43] = np.sqrt(np.abs(m0 * m2))[::43]  # q = 0
    exposure = rng.choice([0.0, 1.0, 600.0, 3600.0], n)
    for rows in (np.flatnonzero(m0 > 0), np.arange(n)):
        mu, a0, a1, a2, lv, ex = mean[rows], m0[rows], m1[rows], m2[rows], lim[rows], exposure[rows]
        got = limit_and_slack_probabilities(mu, a0, a1, a2, lv, ex)
        rates = {"nu0_hz": rice_rate_hz(a0, a2), "q": vanmarcke_q(a0, a1, a2)}
        assert all(np.array_equal(x, y, equal_nan=True)
                   for x, y in zip(got, limit_and_slack_probabilities(mu, a0, a1, a2, lv, ex, **rates), strict=True))
        over = two_sided_exceedance_probabilities(mu, a0, a1, a2, lv, -lv, ex, survival="both")
        slack = exceedance_probabilities(mu, a0, a1, a2, 0.0, ex, False, survival="both")
        (a_hi, a_lo, a_0), (b_hi, b_lo, b_0) = point_probabilities_both(mu, a0, np.array([lv, -lv, np.zeros_like(lv)]))
        want = LimitProbabilities(*over, *slack, a_hi, b_hi, a_lo, b_lo, a_0, b_0)
        for name, x, y in zip(LimitProbabilities._fields, got, want, strict=True):
            assert np.array_equal(x, y, equal_nan=True), name
