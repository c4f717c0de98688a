"""Frequency response: closed forms, independent methods and convergence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from moorwatch.model import response as rsp
from moorwatch.model.analysis import analyze, damping_at, prepare, static_solution
from moorwatch.model.modes import modes_of
from moorwatch.model.moments import spectral_moments
from moorwatch.model.turbulence import WindState
from tests.conftest import spec_of

WIND = WindState(20.0, 1.5)


def test_single_dof_under_white_noise_matches_closed_form(chain):
    # m x'' + c x' + k x = f, one-sided white force spectrum S0 per rad/s:
    # sigma_x^2 = pi S0 / (2 k c)   (integral over 0..inf of |H|^2 = pi/(2 k c))
    m, k, c, s0 = 3.0, 1200.0, 6.0, 2.5
    s = prepare(spec_of(chain(masses_kg=(m,), springs_n_m=(k,), damping=[(0, c)])))
    lam = np.array([k / m])
    phi = np.array([[1 / math.sqrt(m)]])
    cm = phi.T @ s.c_struct @ phi
    w = rsp.frequency_grid(np.sqrt(lam), np.diag(cm) / (2 * np.sqrt(lam)), 1e-3, 1e4, 400, 61)
    p = np.ones((1, 1))
    q = np.ones((1, 1))
    white = np.full((1, w.size), s0)
    expected = math.pi * s0 / (2 * k * c)
    for fn in (rsp.uncoupled_modal_frf, rsp.coupled_modal_frf, rsp.complex_modal_frf):
        h = fn(np.sqrt(lam), cm, phi, p, q, w)
        var = spectral_moments(rsp.output_spectra(h, white), w).m0[0]
        assert var == pytest.approx(expected, rel=2e-4)
    h = rsp.direct_frf(s.k_struct, s.m, s.c_struct, p, q, w)
    assert spectral_moments(rsp.output_spectra(h, white), w).m0[0] == pytest.approx(expected, rel=2e-4)
    # velocity: m2 = pi S0 / (2 m c)
    assert spectral_moments(rsp.output_spectra(h, white), w).m2[0] == pytest.approx(
        math.pi * s0 / (2 * m * c), rel=2e-3)


def test_complex_modes_with_overdamped_and_light_modes_equal_direct_solve(chain):
    """An overdamped mode (two real poles) beside a lightly damped one (a conjugate pair): the
    complex-mode sum's real-pole terms and its conjugate-pair terms, each against the direct
    solve and the coupled modal method, over a grid through both."""
    s = prepare(spec_of(chain(masses_kg=(2.0, 1.0), springs_n_m=(800.0, 300.0, 0.0),
                              damping=[(0, 400.0), (1, 0.4)])))
    lam, phi = np.linalg.eigh(np.linalg.inv(np.linalg.cholesky(s.m)) @ s.k_struct
                              @ np.linalg.inv(np.linalg.cholesky(s.m)).T)
    phi = np.linalg.solve(np.linalg.cholesky(s.m).T, phi)  # M-normalised
    cm = phi.T @ s.c_struct @ phi
    mu, _ = rsp.complex_modes(np.sqrt(lam), cm)
    assert np.count_nonzero(mu.imag == 0) == 2 and np.count_nonzero(mu.imag > 0) == 1
    w = np.geomspace(1e-2, 1e3, 400)
    p = np.eye(2)
    q = np.vstack([np.eye(2), s.output_rows])
    h_dir = rsp.direct_frf(s.k_struct, s.m, s.c_struct, p, q, w)
    h_cpl = rsp.coupled_modal_frf(np.sqrt(lam), cm, phi, p, q, w)
    h_cx = rsp.complex_modal_frf(np.sqrt(lam), cm, phi, p, q, w)
    scale = np.abs(h_dir).max(axis=(0, 1), keepdims=True)
    assert np.max(np.abs(h_cx - h_dir) / scale) < 1e-10
    assert np.max(np.abs(h_cx - h_cpl) / scale) < 1e-10


@pytest.fixture(scope="module")
def system(default_structure):
    s = default_structure
    _, k = static_solution(s, 20.0)
    c = damping_at(s, 20.0, 3.0e5)
    modes = modes_of(s, k, c, n_describe=0)
    p = np.column_stack([s.gust_inputs, s.bearing_vector])
    q = np.vstack([s.output_rows, s.displacement_rows])
    return s, k, c, modes, p, q


def test_response_at_zero_frequency_is_the_static_flexibility(system):
    s, k, c, modes, p, q = system
    flex = q @ np.linalg.solve(k, p)
    w = np.array([1e-7])
    keep = modes.omega_rad_s < 200.0
    phi, om = modes.shapes[:, keep], modes.omega_rad_s[keep]
    cm = phi.T @ c @ phi
    res = rsp.static_residual(k, phi, om, p, q)
    scale = np.abs(flex).max()
    for fn in (rsp.coupled_modal_frf, rsp.complex_modal_frf, rsp.uncoupled_modal_frf):
        h = fn(om, cm, phi, p, q, w, res)[0]
        np.testing.assert_allclose(h.real, flex, atol=1e-6 * scale)
    h = rsp.direct_frf(k, s.m, c, p, q, w)[0]
    np.testing.assert_allclose(h.real, flex, atol=1e-6 * scale)


def test_coupled_modal_with_all_modes_equals_direct_solve(system):
    s, k, c, modes, p, _ = system
    q = s.output_rows  # loads per unit load: N/N or N m/N
    w = rsp.frequency_grid(modes.omega_rad_s[:30], modes.damping_ratio[:30])
    h_dir = rsp.direct_frf(k, s.m, c, p, q, w)
    h_cpl = rsp.coupled_modal_frf(modes.omega_rad_s, modes.modal_damping, modes.shapes, p, q, w)
    h_cx = rsp.complex_modal_frf(modes.omega_rad_s, modes.modal_damping, modes.shapes, p, q, w)
    # norm-wise per input: relative to the largest response to that input (pairs that vanish by
    # symmetry, lateral loads under X forces, are rounding noise of that size)
    scale = np.abs(h_dir).max(axis=(0, 1), keepdims=True)
    assert np.max(np.abs(h_cpl - h_dir) / scale) < 1e-8
    assert np.max(np.abs(h_cx - h_dir) / scale) < 1e-8


def test_analysis_rms_coupled_all_modes_equals_direct(default_structure):
    direct = analyze(default_structure, WIND, "direct", describe_modes=0)
    coupled = analyze(default_structure, WIND, "coupled", n_modes="all", describe_modes=0)
    # The issue asks 1e-8: 1.8e-9 on the boom torque, 1.6e-9 on the forward lines. (Session 1 had
    # 2.5e-8 and blamed the eigenvectors; it was the direct solve, whose refinement took its
    # residual against the rounded dynamic stiffness: see the extended-precision test below.)
    for a, b in zip(direct.loads, coupled.loads, strict=True):
        assert b.rms == pytest.approx(a.rms, rel=1e-8, abs=1e-9)
        assert b.static == a.static
    # the friction root c = sqrt(2/pi) T_c / sigma(c) amplifies sigma's 1e-9 difference ~20x
    assert coupled.bearing_equivalent_damping_n_m_s_rad == pytest.approx(
        direct.bearing_equivalent_damping_n_m_s_rad, rel=1e-7)


def test_default_method_is_within_half_a_percent_of_direct(default_structure):
    direct = analyze(default_structure, WIND, "direct", describe_modes=0)
    fast = analyze(default_structure, WIND, describe_modes=0)
    for a, b in zip(direct.loads, fast.loads, strict=True):
        assert b.rms == pytest.approx(a.rms, rel=5e-3)


@pytest.mark.parametrize("speed", [5.0, 20.0, 27.0])
def test_rms_converges_with_the_frequency_grid(default_structure, speed):
    """At 27 m/s the grid that sat at the undamped modes was 0.95 % off the boom torque's RMS:
    the response peaked at a pole between two heavily damped modes (docs/model.md, step 7)."""
    wind = WindState(speed, 0.075 * speed)
    base = analyze(default_structure, wind, describe_modes=0)
    # six times the points over the same band (the band's upper end is a model choice: the
    # force spectra fall as omega^-2, so m2 of a quasi-static load grows with it, docs/model.md)
    fine = analyze(default_structure, wind, describe_modes=0, grid_points=960, peak_points=150,
                   omega_min_rad_s=1e-4, n_modes=base.n_modes_used)
    for a, b in zip(fine.loads, base.loads, strict=True):
        assert b.rms == pytest.approx(a.rms, rel=1e-3)
        assert b.upcrossing_rate_hz == pytest.approx(a.upcrossing_rate_hz, rel=1e-2)


def test_the_grid_spacing_changes_smoothly_and_simpsons_weights_stay_positive():
    """Peaks light and heavy, two nearly coincident, one at the band's edge: neighbouring
    intervals within a factor 2 (where Simpson's pair weights stay positive), the ends exact, and
    at each light peak a spacing of at most b_i / (k_i (1 - b_i / R_i)) (its half-width over the
    points per unit of asinh, the density's own value there, R_i its reach) within 15 % (N(w) is
    integrated by trapezoids on auxiliary points about one spacing apart: 9 % coarser at a peak
    of the density) and not below half that."""
    from moorwatch.model.moments import quadrature_weights

    w = np.array([0.03, 0.6, 1.1, 28.4, 28.9, 150.0, 199.0, 500.0])
    z = np.array([0.9, 0.5, 2.0, 5e-5, 0.003, 0.02, 1e-4, 0.01])
    lo, hi, n_base, n_peak, span = 1e-3, 200.0, 160, 25, 12.0
    g = rsp.frequency_grid(w, z, lo, hi, n_base, n_peak, span)
    h = np.diff(g)
    assert g[0] == lo and g[-1] == hi and np.all(h > 0)
    assert np.max(np.maximum(h[1:] / h[:-1], h[:-1] / h[1:])) < 2.0
    assert np.all(quadrature_weights(g) > 0)
    for wi, zi in zip(w[3:5], z[3:5], strict=True):  # the light peaks: their own density rules there
        b = zi * wi
        reach = max(span * b, 0.05 * wi)
        own = b / ((n_peak - 1) / (2 * math.asinh(reach / b)) * (1 - b / reach))
        near = np.searchsorted(g, wi)
        assert 0.5 * own < h[near - 1] <= own * 1.15
    # no peaks: the log base alone, n_base points
    base = rsp.frequency_grid(np.array([]), np.array([]), lo, hi, n_base, n_peak)
    np.testing.assert_allclose(base, np.geomspace(lo, hi, n_base), rtol=1e-12)


def test_pole_peaks_of_single_dof_systems_are_their_damped_frequencies():
    """m = 1, c = 2 zeta w_n: poles -zeta w_n +- i w_n sqrt(1 - zeta^2); a peak at the damped
    frequency of half-width zeta w_n; an overdamped mode (zeta > 1) none."""
    wn = np.array([2.0, 5.0, 9.0])
    zeta = np.array([0.05, 0.6, 1.5])
    mu, _ = rsp.complex_modes(wn, np.diag(2 * zeta * wn))
    w, z = rsp.pole_peaks(mu)
    order = np.argsort(w)
    np.testing.assert_allclose(w[order], wn[:2] * np.sqrt(1 - zeta[:2] ** 2), rtol=1e-12)
    np.testing.assert_allclose((z * w)[order], zeta[:2] * wn[:2], rtol=1e-12)


def test_friction_by_sherman_morrison_equals_damping_in_the_matrix(system):
    s, k, c0, modes, p, q = system
    c_eq = 4.2e5
    b = s.bearing_vector
    qb = np.vstack([q, b])
    w = np.geomspace(0.01, 50, 200)
    c_plain = c0 - 3.0e5 * np.outer(b, b)
    h0 = rsp.direct_frf(k, s.m, c_plain, p, qb, w)
    h_sm = rsp.with_bearing_friction(h0, w, c_eq, qb.shape[0] - 1, 3)
    h_ref = rsp.direct_frf(k, s.m, c_plain + c_eq * np.outer(b, b), p, qb, w)
    scale = np.abs(h_ref).max(axis=(0, 1), keepdims=True)
    # exact algebra; both sides here are direct solves, each with a forward error of about
    # cond(K - w^2 M + i w C) eps = 1e8 x 1e-16 near the weathervane modes (iterative
    # refinement does not reduce it: /tmp checks gave 1.2e-8 to 2.7e-8), so 1e-7 is the bound
    assert np.max(np.abs(h_sm - h_ref) / scale) < 1e-7


def test_damper_spectra_from_sums_equal_the_spectra_of_h_formed(system, default_structure):
    """Eq. (5) with the bearing damper from three sums over H0 (DamperSpectra: A - 2 Re(d B) +
    |d|^2 D) against the spectra of H formed by Sherman-Morrison, from no damper to one that
    clamps the bearing: within the rounding of the three terms' sizes at every frequency (a few
    eps: 9e-16 of them measured), and the moments within 1e-13 from no damper to a thousand
    times the analysis's own (25 N m s/rad at 20 m/s). A clamping damper (1e12) cancels the
    terms: 4e-9 on m0 there, which the bound on the terms' sizes still holds."""
    from moorwatch.model.turbulence import force_spectra, gust_force_gains

    s, k, c, modes, p, q = system
    b = s.bearing_vector
    qb = np.vstack([q, b])
    keep = modes.omega_rad_s < 200.0
    phi, om = modes.shapes[:, keep], modes.omega_rad_s[keep]
    cm = phi.T @ c @ phi
    w = rsp.frequency_grid(om, np.diag(cm) / (2 * om))
    h0 = rsp.complex_modal_frf(om, cm, phi, p, qb, w, rsp.static_residual(k, phi, om, p, qb))
    ae = s.spec.aero
    gains = gust_force_gains(20.0, ae.air_density_kg_m3, ae.reference_area_m2, ae.cx0, ae.y_beta, ae.z_alpha)
    sp = force_spectra(w, WIND, gains, ae.spectrum, np.asarray(ae.gust_inertia_kg, float), ae.gust_averaging_length_m)
    ob = qb.shape[0] - 1
    parts = rsp.damper_spectra(h0, w, sp, ob, 3)
    c_live = analyze(default_structure, WIND, describe_modes=0).bearing_equivalent_damping_n_m_s_rad
    assert c_live > 0
    for c_eq in (0.0, 1e3, c_live, 10 * c_live, 1e9, 1e12):
        ref = rsp.output_spectra(rsp.with_bearing_friction(h0, w, c_eq, ob, 3)[:, :, :3], sp)
        got = parts.spectra(c_eq)
        iwc = 1j * w * c_eq
        d = h0[:, :, 3].T * (iwc / (1.0 + iwc * h0[:, ob, 3]))
        size = parts.plain + 2 * np.abs(d * parts.cross) + np.abs(d) ** 2 * parts.damper
        assert np.all(np.abs(got - ref) <= 5e-15 * size + 1e-300), c_eq
        if c_eq <= 1e3 * c_live:
            m_got, m_ref = spectral_moments(got, w).m0, spectral_moments(ref, w).m0
            np.testing.assert_allclose(m_got, m_ref, rtol=1e-13, atol=1e-13 * m_ref.max())


def test_quadrature_weights_equal_scipy_simpson():
    import scipy.integrate

    from moorwatch.model.moments import quadrature_weights

    rng = np.random.default_rng(0)
    for n in (3, 4, 5, 10, 11, 200, 201):
        w = np.sort(rng.uniform(0.01, 30.0, n))
        f = np.exp(-w) * (1 + np.sin(3 * w))
        want = scipy.integrate.simpson(f, x=w) + f[0] * w[0]
        assert quadrature_weights(w) @ f == pytest.approx(want, rel=1e-12)


def test_direct_solve_against_a_30_digit_solve(system):
    """Near the lateral modes the default model's dynamic stiffness, diagonally scaled as the
    direct solve scales it, has a condition number kappa of about 5e8: a double solve is off by
    2.5e-8 there. Refined with residuals in numpy's long double (unit roundoff u = 1.1e-19), the
    solve must agree with one in 30-digit arithmetic (mpmath) to kappa u of each input's largest
    output (the limiting accuracy of refinement with residuals in that precision; 5.6e-11 at
    0.85 rad/s, where it is 1.3e-11 off; the calibration before session 14 had kappa 2.4e8 and
    the refined solve within 1e-11), and do at least 100 times better than the unrefined one.
    (An elimination in long double was the reference before; on an earlier calibration it was
    itself off by 1.2e-11 at 0.85 rad/s, where the refined solve was off by 4e-12: 40-digit
    check, session 3.)"""
    import mpmath

    s, k, c, modes, p, _ = system
    q = s.output_rows
    mpmath.mp.dps = 30
    d = np.diag(k)
    sc = np.where(d > 0, np.exp2(np.round(-0.5 * np.log2(np.where(d > 0, d, 1.0)))), 1.0)
    for w in (0.85, 1.11, 14.3):
        wm = mpmath.mpf(w)
        a = mpmath.matrix([[mpmath.mpc(mpmath.mpf(float(k[i, j])) - wm**2 * mpmath.mpf(float(s.m[i, j])),
                                       wm * mpmath.mpf(float(c[i, j]))) for j in range(k.shape[1])]
                           for i in range(k.shape[0])])
        qm = mpmath.matrix(q.tolist())
        ref = np.array([[complex(v) for v in qm * mpmath.lu_solve(a, mpmath.matrix(p[:, i].tolist()))]
                        for i in range(p.shape[1])]).T  # (outputs, inputs)

        def err(h):
            return float(np.max(np.abs(h - ref) / np.abs(ref).max(axis=0, keepdims=True)))  # noqa: B023

        kappa = np.linalg.cond(sc[:, None] * (k - w**2 * s.m + 1j * w * c) * sc[None, :])
        refined = err(rsp.direct_frf(k, s.m, c, p, q, np.array([w]))[0])
        assert refined < max(kappa * np.finfo(np.longdouble).eps, 1e-14)
        assert refined * 100 < err(rsp.direct_frf(k, s.m, c, p, q, np.array([w]), refine=0)[0])


def test_stiffness_and_static_products_over_the_nonzeros_equal_the_dense_sums(default_structure):
    """K(U) = K_s + sum_i T_i G_i + U^2 W and the static iteration's K(T) u, taken over the G_i's
    and W's nonzeros (Structure.geometric_pattern), against the dense sums over every entry."""
    from moorwatch.model import dense
    from moorwatch.model.analysis import _refine_static, stiffness_at

    s = default_structure
    rng = np.random.default_rng(3)
    t = s.pretension_n * (1.0 + 0.3 * rng.random(s.pretension_n.size))
    dense_k = s.k_struct + np.tensordot(t, s.geometric, axes=1) + 17.0**2 * s.weathercock
    np.testing.assert_allclose(stiffness_at(s, 17.0, t), dense_k, rtol=0, atol=1e-15 * np.abs(dense_k).max())
    k0 = stiffness_at(s, 17.0, s.pretension_n)
    chol = dense.cholesky(k0)
    u, f = rng.normal(size=s.n), rng.normal(size=s.n)
    dt = t - s.pretension_n
    k_t = k0 + np.tensordot(dt, s.geometric, axes=1)
    du = _refine_static(chol, k0, dt, s, f, u) - u
    # the step solves K0 du = f - K(T) u: its residual against the dense K(T) u is rounding of
    # the terms' sizes (K is ill-conditioned, 1e9: compare residuals, not the steps themselves)
    size = np.abs(k0) @ np.abs(du) + np.abs(f) + np.abs(k_t) @ np.abs(u)
    assert np.all(np.abs(k0 @ du - (f - k_t @ u)) <= 1e-14 * size)  # 7.6e-16 measured; 5.6e-5 without G


@pytest.mark.parametrize("speed", [0.3, 7.1, 18.4, 33.3, 58.0])
def test_static_iteration_from_the_tension_ladder_reaches_the_fixed_point_of_the_pretension_start(
        default_structure, speed):
    """The static iteration starts from the tensions of the ladder's nodes interpolated in U^2
    (analysis.tension_start), not from the pretensions: the start is within 1e-10 of the converged
    tensions (3.4e-11 measured over 0.3 to 59 m/s), takes fewer steps, and ends where the pretension
    start ends (both to the iteration's 1e-10), at a state that solves K(T) u = f with
    T = T0 + R u (checked against the dense sums)."""
    from moorwatch.model.analysis import stiffness_at, tension_start

    s = default_structure
    st, _ = static_solution(s, speed)
    ref, _ = static_solution(s, speed, start=s.pretension_n)
    scale = 1.0 + np.abs(ref.tensions_n).max()
    assert np.abs(tension_start(s, speed) - ref.tensions_n).max() <= 1e-10 * scale
    assert st.iterations == 1 < ref.iterations  # the start is the fixed point: its first check ends it
    assert np.abs(st.tensions_n - ref.tensions_n).max() <= 1e-9 * scale
    np.testing.assert_allclose(st.outputs, ref.outputs, rtol=0, atol=1e-9 * np.abs(ref.outputs).max())
    # the fixed point itself: the tensions of the displacement, and equilibrium under them
    tensions_of_u = s.pretension_n + s.truss_rows @ st.displacement
    np.testing.assert_allclose(st.tensions_n, tensions_of_u, rtol=0, atol=1e-9 * scale)
    q = 0.5 * s.spec.aero.air_density_kg_m3 * speed**2
    f = s.load_static_fixed + q * s.load_per_q
    k = s.k_struct + np.tensordot(st.tensions_n, s.geometric, axes=1) + speed**2 * s.weathercock
    # norm-wise, 1e-16 measured (some rows hold only rounding: 1e-10 of 1e-8 N m on the boom tip's rx)
    assert np.abs(k @ st.displacement - f).max() <= 1e-14 * (np.abs(k) @ np.abs(st.displacement) + np.abs(f)).max()
    np.testing.assert_allclose(stiffness_at(s, speed, st.tensions_n), k, rtol=0, atol=1e-15 * np.abs(k).max())


def test_tension_start_falls_back_to_the_pretensions_where_a_node_has_no_static_solution(default_structure):
    """A node whose static solution failed (None in Structure.static_tension_nodes) leaves the
    start at the pretensions, and the iteration still converges to the same state."""
    import dataclasses

    from moorwatch.model.analysis import TENSION_NODE_STEP_M_S, tension_start

    s = dataclasses.replace(default_structure)  # its own node cache
    s.static_tension_nodes[int(21.0 // TENSION_NODE_STEP_M_S) + 1] = None
    np.testing.assert_array_equal(tension_start(s, 21.0), s.pretension_n)
    got, _ = static_solution(s, 21.0)
    ref, _ = static_solution(default_structure, 21.0)
    np.testing.assert_allclose(got.outputs, ref.outputs, rtol=0, atol=1e-9 * np.abs(ref.outputs).max())


def test_a_structure_without_the_tension_ladder_starts_from_the_pretensions_and_solves_no_nodes():
    """prepare(spec, tension_ladder=False) (a calibration's candidate models, analysed at one
    or two wind states): the static iteration starts from the pretensions, solves no node of
    the ladder, and ends where the ladder's start ends, to the iteration's tolerance."""
    from moorwatch.model.analysis import tension_start
    from moorwatch.service.pipeline.modelfile import load_model

    spec = load_model(None)
    plain, ladder = prepare(spec, tension_ladder=False), prepare(spec)
    np.testing.assert_array_equal(tension_start(plain, 21.0), plain.pretension_n)
    got, _ = static_solution(plain, 21.0)
    ref, _ = static_solution(ladder, 21.0)
    assert plain.static_tension_nodes == {} and ladder.static_tension_nodes
    assert got.iterations > ref.iterations
    np.testing.assert_allclose(got.outputs, ref.outputs, rtol=0, atol=1e-9 * np.abs(ref.outputs).max())
