"""Turbulence spectra and synthesis against closed forms and independent integration."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from moorwatch.model.errors import AnalysisInputError
from moorwatch.model.turbulence import (
    WindState,
    dryden_longitudinal,
    dryden_transverse,
    fft_omegas,
    force_spectra,
    gaussian_series,
    gust_force_gains,
    von_karman_longitudinal,
    von_karman_transverse,
)

SPECTRA = [dryden_longitudinal, dryden_transverse, von_karman_longitudinal, von_karman_transverse]


def quad_0_inf(fn) -> float:
    # independent of the project's grid: adaptive quadrature on omega = tan(t)
    val, _ = scipy.integrate.quad(lambda t: fn(math.tan(t)) / math.cos(t) ** 2, 0.0, math.pi / 2,
                                  limit=400, epsabs=0, epsrel=1e-11)
    return val


@settings(max_examples=25, deadline=None)
@given(sigma=st.floats(0.05, 8.0), length=st.floats(5.0, 800.0), speed=st.floats(1.0, 60.0),
       which=st.integers(0, 3))
def test_every_spectrum_integrates_to_sigma_squared(sigma, length, speed, which):
    fn = SPECTRA[which]
    total = quad_0_inf(lambda w: float(fn(np.array([w]), sigma, length, speed)[0]))
    assert total == pytest.approx(sigma**2, rel=1e-7)


def test_dryden_matches_equation_7_by_hand():
    # Eq. (7), u row at U = 20 m/s, L = 170 m, sigma = 1.5 m/s, omega = 0.1 rad/s
    w, s, lu, u = 0.1, 1.5, 170.0, 20.0
    expected_u = 2 * lu * s**2 / (math.pi * u) / (1 + (lu * w / u) ** 2)
    assert dryden_longitudinal(np.array([w]), s, lu, u)[0] == pytest.approx(expected_u, rel=1e-14)
    x = 98.0 * w / u
    expected_v = 98.0 * s**2 / (math.pi * u) * (1 + 3 * x * x) / (1 + x * x) ** 2
    assert dryden_transverse(np.array([w]), s, 98.0, u)[0] == pytest.approx(expected_v, rel=1e-14)


def test_paper_sigma_ratios_and_scales_are_the_defaults():
    wind = WindState(20.0, 2.33)
    assert wind.sigmas_m_s == pytest.approx((2.33, 1.70, 1.25))
    assert wind.scales_m == (170.0, 98.0, 53.0)


def test_mil_f_8785c_low_altitude_formulas():
    # at h = 50 ft: L_w = 50 ft, L_u = 50/(0.177 + 0.000823*50)^1.2 ft, sigma_w = sigma_u (..)^0.4
    h = 50 * 0.3048
    wind = WindState.mil_f_8785c(15.0, 2.0, h)
    a = 0.177 + 0.000823 * 50
    assert wind.length_w_m == pytest.approx(h)
    assert wind.length_u_m == pytest.approx(50 / a**1.2 * 0.3048)
    assert wind.sigma_w_m_s == pytest.approx(2.0 * a**0.4)
    with pytest.raises(AnalysisInputError, match="height_m"):
        WindState.mil_f_8785c(15.0, 2.0, 400.0)


@pytest.mark.parametrize("field,value", [("mean_speed_m_s", 0.0), ("sigma_u_m_s", -1.0),
                                         ("mean_speed_m_s", float("nan")), ("length_u_m", 0.0)])
def test_bad_wind_state_names_the_field(field, value):
    kw = {"mean_speed_m_s": 20.0, "sigma_u_m_s": 1.5, field: value}
    with pytest.raises(AnalysisInputError, match=field):
        WindState(**kw)


def test_force_spectra_are_equation_9():
    g = gust_force_gains(20.0, 1.225, 337.0, 0.02, 1.3, 1.4)
    # consistent Eq. (8): X' = rho S U X0 u, Y' = rho S U Y_b v / 2, Z' = rho S U Z_a w / 2
    assert g == pytest.approx([1.225 * 337 * 20 * 0.02, 0.5 * 1.225 * 337 * 20 * 1.3, 0.5 * 1.225 * 337 * 20 * 1.4])
    # each force spectrum integrates to its gain squared times its component's variance (the
    # Dryden spectra integrate to sigma^2 over 0..inf; the grid's tails hold under 1e-4 of it)
    w = np.geomspace(1e-6, 1e5, 200_001)
    phi = force_spectra(w, WindState(20.0, 1.5, 1.2, 0.9), g)
    assert phi.shape == (3, w.size)
    np.testing.assert_allclose(np.trapezoid(phi, w, axis=1), g**2 * np.array([1.5, 1.2, 0.9]) ** 2, rtol=1e-3)


def test_synthesised_series_has_the_target_variance_and_spectrum():
    rng = np.random.default_rng(7)
    n, dt = 2**16, 0.1
    w = fft_omegas(n, dt)
    target = dryden_longitudinal(w, 1.5, 170.0, 20.0)
    x = gaussian_series(np.tile(target, (8, 1)), w, n, dt, rng)
    assert x.shape == (8, n)
    # variance: sum of the bins (the series is periodic and exact in distribution)
    expected_var = float(np.sum(target[1:-1]) * (w[1] - w[0]))
    assert np.var(x) == pytest.approx(expected_var, rel=0.03)
    # spectrum by Welch (one-sided per Hz -> per rad/s) against the target in a mid band
    f, pxx = scipy.signal.welch(x, fs=1 / dt, nperseg=4096, axis=-1)
    est = pxx.mean(axis=0) / (2 * math.pi)
    band = (f > 0.01) & (f < 1.0)
    ratio = est[band] / dryden_longitudinal(2 * math.pi * f[band], 1.5, 170.0, 20.0)
    assert np.median(ratio) == pytest.approx(1.0, abs=0.05)
