"""The analysis's low modes by subspace iteration against the dense solver (independent method)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import scipy.linalg

from moorwatch.model.analysis import damping_at, prepare, static_solution
from moorwatch.model.modes import _count_below, low_modes_of, modes_of, subspace_modes
from moorwatch.model.spec import parse_model_dict


def _compare(structure, k, c, omega_max=200.0, rtol=3e-8):
    low, chol = low_modes_of(structure, k, c, omega_max, n_describe=12)
    full = modes_of(structure, k, c, n_describe=12, refine_below_rad_s=omega_max)
    r = low.omega_rad_s.size
    assert r >= int(np.count_nonzero(full.omega_rad_s < omega_max)) and r < structure.n
    # the same frequencies to rounding: in light wind the weathervane mode's omega^2 is 1e-10 or
    # less of the sum of its quotient's terms, so both solvers evaluate that quotient in long
    # double (modes.sharpen_quotients; see the check below)
    np.testing.assert_allclose(low.omega_rad_s, full.omega_rad_s[:r], rtol=rtol, atol=1e-12)
    # the same mass-normalised shapes up to sign, the same damping and descriptions
    for i in range(r):
        a, b = low.shapes[:, i], full.shapes[:, i]
        sign = np.sign(a @ structure.m @ b)
        assert np.max(np.abs(a - sign * b)) <= 1e-6 * np.max(np.abs(b))
    np.testing.assert_allclose(low.damping_ratio[:r], full.damping_ratio[:r], rtol=1e-7)
    assert low.descriptions[:12] == full.descriptions[:12]
    np.testing.assert_allclose(low.shapes.T @ structure.m @ low.shapes, np.eye(r), atol=1e-10)
    return low, chol


@pytest.mark.parametrize("speed", [0.3, 3.0, 20.0, 45.0])
def test_subspace_modes_equal_the_dense_solvers(default_structure, speed):
    s = default_structure
    _, k = static_solution(s, speed)
    # at 0.3 m/s the weathervane mode's omega^2 is 1e-10 or less of the sum of the terms of its
    # quotient phi^T K phi (the rigid-mode test's measure): evaluated in double, the subspace's
    # frequency and the dense solver's differed by 7.5e-8 (1.8e-7 on session 13's candidate
    # calibration, f = 3e-11: 0.006 to 0.12 eps / f from 0.3 to 45 m/s); with the quotients that
    # cancel evaluated in long double, every mode at every speed here agrees within 4e-10
    low, chol = _compare(s, k, damping_at(s, speed), rtol=1e-8)
    assert chol is not None  # K is positive definite with the weathercock spring on
    _lowest_to_long_double(s, k, low, 0.0, rel=1e-8)


def _lowest_to_long_double(s, k, low, shift, iterations=8, rel=3e-8):
    """The lowest mode against inverse iteration in extended precision from its own shape (each
    solve refined with long-double residuals): its Rayleigh quotient agrees to 1e-9 (the shape
    is the eigenvector) and its frequency to ``rel`` (the double-precision floor above)."""
    kl, ml = k.astype(np.longdouble) + shift * s.m.astype(np.longdouble), s.m.astype(np.longdouble)
    fac = scipy.linalg.cho_factor(k + shift * s.m)
    x = low.shapes[:, 0].astype(np.longdouble)
    for _ in range(iterations):
        b = ml @ x
        y = scipy.linalg.cho_solve(fac, b.astype(float)).astype(np.longdouble)
        for _ in range(3):
            y = y + scipy.linalg.cho_solve(fac, (b - kl @ y).astype(float)).astype(np.longdouble)
        x = y / np.sqrt(y @ ml @ y)
    ref = float(np.sqrt(x @ kl @ x - shift))
    v = low.shapes[:, 0].astype(np.longdouble)
    assert float(np.sqrt((v @ kl @ v) / (v @ ml @ v) - shift)) == pytest.approx(ref, rel=1e-9)
    assert low.omega_rad_s[0] == pytest.approx(ref, rel=rel)


def test_a_free_weathervane_is_found_with_a_shift(default_dict):
    """Without the weathercock spring K is singular (the rotation about the bearing is held only by
    the lines' spurious geometric stiffness or not at all): the iteration shifts and still finds
    every mode the dense solver does."""
    d = copy.deepcopy(default_dict)
    d["aero"]["weathercock_spring"] = False
    s = prepare(parse_model_dict(d))
    _, k = static_solution(s, 20.0)
    low, _ = _compare(s, k, damping_at(s, 20.0), rtol=1e-8)
    assert low.descriptions[0] == "Weathervane"
    # omega^2 about 1e-3 rad^2/s^2, 1e-10 or less of its quotient's terms: evaluated in double,
    # x^T K x in two orders differed by 1e-7 and the solvers by up to 4.9e-7; in long double,
    # within 3e-10 (for a mode that is the lines' spurious stiffness, not physics)
    _lowest_to_long_double(s, k, low, 1.0, iterations=60, rel=1e-8)


def test_sylvester_count_equals_the_eigenvalue_count(default_structure):
    s = default_structure
    _, k = static_solution(s, 20.0)
    lam = np.linalg.eigvalsh(np.linalg.solve(np.linalg.cholesky(s.m), np.linalg.solve(np.linalg.cholesky(s.m), k).T))
    for w in (0.5, 1.0, 3.0, 50.0, 200.0, 1000.0, 5000.0):  # 1000 and 5000: 2x2 pivots too
        assert _count_below(k, s.m, w**2) == int(np.count_nonzero(lam < w**2))
    rng = np.random.default_rng(0)  # and random symmetric indefinite matrices (many 2x2 pivots)
    for _ in range(200):
        n = int(rng.integers(2, 30))
        a = rng.normal(size=(n, n))
        a = a + a.T
        assert _count_below(a, np.eye(n), 0.0) == int(np.count_nonzero(np.linalg.eigvalsh(a) < 0))


def test_a_cut_off_beyond_the_basis_falls_back_to_every_mode(default_structure):
    """More modes below the cut-off than the start basis holds: no subspace answer, and the
    analysis's modes come from the dense solver (all n)."""
    s = default_structure
    _, k = static_solution(s, 20.0)
    assert subspace_modes(k, s.m, s.mode_basis, 5000.0) is None
    modes, chol = low_modes_of(s, k, damping_at(s, 20.0), 5000.0, 0)
    assert modes.omega_rad_s.size == s.n and chol is None


def test_the_analysis_reports_the_modes_asked_for(default_structure):
    """The result holds at least report_modes modes even where the subspace's are fewer: the
    dense solver's then, with the same response (the modes below the cut-off are the same, each
    converged to an inverse-iteration residual of SUBSPACE_TOL, 1e-8, or better: the two
    responses agree to that order, not to the bit; 1.3e-9 on an AMD EPYC's kernels, under 1e-9
    where this test was first run)."""
    from moorwatch.model.analysis import analyze
    from moorwatch.model.modes import SUBSPACE_TOL
    from moorwatch.model.turbulence import WindState

    low = analyze(default_structure, WindState(20.0, 1.5), describe_modes=0)
    many = analyze(default_structure, WindState(20.0, 1.5), describe_modes=0, report_modes=40)
    assert low.modes.omega_rad_s.size < 40 <= many.modes.omega_rad_s.size
    assert low.n_modes_used == many.n_modes_used
    for a, b in zip(low.loads, many.loads, strict=True):
        assert b.rms == pytest.approx(a.rms, rel=10 * SUBSPACE_TOL) and b.static == a.static


def test_the_direct_lapack_calls_give_scipys_results_bit_for_bit_and_name_a_matrix_that_is_not_positive():
    """model.dense calls the LAPACK routines scipy's wrappers call, with the same arguments."""
    from moorwatch.model import dense

    rng = np.random.default_rng(7)
    for n in (1, 5, 109):
        a = rng.normal(size=(n, n))
        k = a @ a.T + n * np.eye(n)
        c = rng.normal(size=(n, n))
        b = c @ c.T + np.eye(n)
        rhs = rng.normal(size=(n, 3))
        ours, theirs = dense.cholesky(k), scipy.linalg.cho_factor(k, check_finite=False)
        assert ours[1] == theirs[1] and np.array_equal(np.triu(ours[0]), np.triu(theirs[0]))
        assert np.array_equal(dense.cho_solve(ours, rhs), scipy.linalg.cho_solve(theirs, rhs))
        assert np.array_equal(dense.cho_solve(ours, rhs[:, 0]), scipy.linalg.cho_solve(theirs, rhs[:, 0]))
        lam, vec = dense.eigh_generalized(k, b)
        lam_s, vec_s = scipy.linalg.eigh(k, b, check_finite=False)
        assert np.array_equal(lam, lam_s) and np.array_equal(vec, vec_s)
    with pytest.raises(np.linalg.LinAlgError, match="2-th leading minor not positive definite"):
        dense.cholesky(np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(np.linalg.LinAlgError, match="dsygvd"):
        dense.eigh_generalized(np.eye(2), np.diag([1.0, -1.0]))
