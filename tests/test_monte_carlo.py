"""Independent checks in the time domain: seeded synthetic turbulence integrated in time."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from moorwatch.model.analysis import analyze, damping_at, equivalent_coulomb_damping, static_solution
from moorwatch.model.turbulence import WindState, fft_omegas, gaussian_series, gust_force_gains, velocity_spectra

WIND = WindState(20.0, 1.5)


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of x' = A x + B f for f held over each step."""
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a
    big[:n, n:] = b
    e = scipy.linalg.expm(big * dt)
    return e[:n, :n], e[:n, n:]


def test_time_domain_monte_carlo_matches_frequency_domain_rms(default_structure):
    s = default_structure
    fd = analyze(s, WIND, describe_modes=0)
    _, k = static_solution(s, WIND.mean_speed_m_s)
    c = damping_at(s, WIND.mean_speed_m_s, fd.bearing_equivalent_damping_n_m_s_rad)
    n = s.n
    minv = np.linalg.inv(s.m)
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    a[n:, :n] = -minv @ k
    a[n:, n:] = -minv @ c
    b = np.zeros((2 * n, 3))
    b[n:] = minv @ s.gust_inputs
    dt = 0.05
    ad, bd = zoh(a, b, dt)
    # seeded Dryden u, v, w series (complex Gaussian amplitudes on FFT bins), R realisations
    n_steps, reps, skip = 2**15, 24, 2000
    w = fft_omegas(n_steps, dt)
    spec = velocity_spectra(np.maximum(w, 1e-12), WIND)
    rng = np.random.default_rng(20261212)
    uvw = gaussian_series(np.broadcast_to(spec, (reps, 3, w.size)), w, n_steps, dt, rng)  # (R, 3, N)
    ae = s.spec.aero
    gains = gust_force_gains(WIND.mean_speed_m_s, ae.air_density_kg_m3, ae.reference_area_m2, ae.cx0,
                             ae.y_beta, ae.z_alpha)
    forces = uvw * gains[None, :, None]
    x = np.zeros((2 * n, reps))
    q_out = s.output_rows
    acc = np.zeros(q_out.shape[0])
    count = 0
    for t in range(n_steps):
        x = ad @ x + bd @ forces[:, :, t].T
        if t >= skip:
            y = q_out @ x[:n]
            acc += np.sum(y * y, axis=1)
            count += reps
    rms_td = np.sqrt(acc / count)
    for i, load in enumerate(fd.loads):
        assert rms_td[i] == pytest.approx(load.rms, rel=0.05), load.component


def friction_oscillator_rate_rms(m, k, c, torque, s0, dt, n_steps, reps, rng):
    """Velocity RMS of m x'' + c x' + k x + T sign(x') = f, f white with one-sided spectrum S0
    (held over each step: variance S0 pi / dt), by a semi-implicit scheme with exact stick."""
    x = np.zeros(reps)
    v = np.zeros(reps)
    sig_f = math.sqrt(s0 * math.pi / dt)
    acc = 0.0
    count = 0
    for t in range(n_steps):
        f = sig_f * rng.standard_normal(reps)
        drive = f - k * x
        # implicit in the friction: solve m (v1 - v)/dt = drive - c v1 - T sign(v1)
        trial = (m * v + dt * drive) / (m + c * dt)
        kick = dt * torque / (m + c * dt)
        v = np.where(trial > kick, trial - kick, np.where(trial < -kick, trial + kick, 0.0))
        x = x + dt * v
        if t > n_steps // 10:
            acc += float(np.sum(v * v))
            count += reps
    return math.sqrt(acc / count)


def linearised_rate_rms(m, k, c, torque, s0):
    sigma = math.sqrt(math.pi * s0 / (2 * m * c))
    for _ in range(200):
        c_eq = equivalent_coulomb_damping(torque, sigma)
        sigma = 0.5 * sigma + 0.5 * math.sqrt(math.pi * s0 / (2 * m * (c + c_eq)))
    return sigma


@pytest.mark.parametrize("torque,reduction", [(0.25, 0.29), (0.5, 0.48)])
def test_coulomb_linearisation_matches_a_time_domain_friction_oscillator(torque, reduction):
    # friction that takes away up to half the rate RMS: linearisation within 3 %
    m, k, c, s0 = 1.0, (2 * math.pi * 0.4) ** 2, 0.1, 0.5
    rng = np.random.default_rng(5)
    sim = friction_oscillator_rate_rms(m, k, c, torque, s0, 0.004, 60_000, 200, rng)
    # linearised: sigma_v^2 = pi S0 / (2 m (c + c_eq(sigma_v))), solved by fixed point
    sigma = linearised_rate_rms(m, k, c, torque, s0)
    no_friction = math.sqrt(math.pi * s0 / (2 * m * c))
    assert 1 - sigma / no_friction == pytest.approx(reduction, abs=0.01)  # the friction matters
    assert sim == pytest.approx(sigma, rel=0.03)


def test_coulomb_linearisation_over_damps_when_friction_dominates():
    # friction taking away 83 % of the rate RMS: the Gaussian assumption over-estimates c_eq,
    # so the linearised rate RMS is low by about 8 % (documented in docs/model.md)
    m, k, c, s0, torque = 1.0, (2 * math.pi * 0.4) ** 2, 0.1, 0.5, 2.0
    rng = np.random.default_rng(5)
    sim = friction_oscillator_rate_rms(m, k, c, torque, s0, 0.004, 60_000, 200, rng)
    lin = linearised_rate_rms(m, k, c, torque, s0)
    assert 0.04 < sim / lin - 1 < 0.12
