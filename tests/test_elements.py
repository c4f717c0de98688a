"""Element matrices and assembly against closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from moorwatch.model.analysis import damping_at, prepare, static_solution
from moorwatch.model.elements import beam_mass_local, beam_stiffness_local, truss_stiffness
from moorwatch.model.modes import modes_of, solve_modes
from tests.conftest import spec_of

BARE_AERO = {"reference_area_m2": 1.0, "reference_length_m": 1.0, "gross_lift_n": 0.0, "cx0": 0.0,
             "y_beta": 0.0, "z_alpha": 0.0, "weathercock_spring": False}


def cantilever(n_el=20, length=10.0, ei_y=2.0e6, ei_z=5.0e6, gj=1.0e6, mass=30.0):
    e, g = 2.0e11, 8.0e10
    nodes = [{"id": f"n{i}", "xyz_m": [length * i / n_el, 0.0, 0.0]} for i in range(n_el + 1)]
    beams = [{"id": f"b{i}", "nodes": [f"n{i}", f"n{i + 1}"], "e_pa": e, "g_pa": g, "area_m2": 0.01,
              "iy_m4": ei_y / e, "iz_m4": ei_z / e, "j_m4": gj / g, "orientation": [0.0, 1.0, 0.0],
              "mass_per_length_kg_m": mass} for i in range(n_el)]
    d = {"model": {"name": "cantilever"}, "nodes": nodes, "beams": beams,
         "masses": [{"id": "tipdummy", "node": f"n{n_el}", "mass_kg": 1e-9}],
         "supports": [{"node": "n0", "fixed": ["x", "y", "z", "rx", "ry", "rz"]}],
         "aero": {**BARE_AERO, "center_of_pressure": f"n{n_el}", "center_of_buoyancy": f"n{n_el}"},
         "outputs": [{"name": "root_moment", "kind": "section", "element": "b0", "node": "n0",
                      "component": "moment_y", "unit": "N m"}]}
    return prepare(spec_of(d))


def test_cantilever_static_tip_deflection_is_pl3_over_3ei():
    s = cantilever()
    p = np.zeros(s.n)
    iz = s.free_labels.index("n20.z")
    iy = s.free_labels.index("n20.y")
    p[iz] = 1000.0
    p[iy] = 1000.0
    u = np.linalg.solve(s.k_struct, p)
    assert u[iz] == pytest.approx(1000.0 * 10.0**3 / (3 * 2.0e6), rel=1e-10)
    assert u[iy] == pytest.approx(1000.0 * 10.0**3 / (3 * 5.0e6), rel=1e-10)
    # the root's internal moment about y balances the tip load times the length
    assert abs(float(s.output_rows[0] @ u)) == pytest.approx(1000.0 * 10.0, rel=1e-9)


def test_cantilever_frequencies_match_euler_bernoulli():
    s = cantilever()
    lam, _ = solve_modes(s.k_struct, s.m)
    w = np.sqrt(lam)
    beta_l = np.array([1.8751040687, 4.6940911330])
    for ei in (2.0e6, 5.0e6):
        exact = beta_l**2 * np.sqrt(ei / (30.0 * 10.0**4))
        for we in exact:
            assert np.min(np.abs(w - we) / we) < 2e-4
    # first torsion mode of a fixed-free shaft: (pi/2L) sqrt(GJ/(rho Ip))
    ip_per_len = 30.0 * (2.0e6 / 2.0e11 + 5.0e6 / 2.0e11) / 0.01
    wt = np.pi / (2 * 10.0) * np.sqrt(1.0e6 / ip_per_len)
    assert np.min(np.abs(w - wt) / wt) < 2e-3


def test_beam_matrices_are_symmetric_and_rigid_motion_is_strain_free():
    k = beam_stiffness_local(3.0, 2e11, 8e10, 0.01, 2e-5, 3e-5, 1e-5)
    m = beam_mass_local(3.0, 50.0, 5e-3)
    np.testing.assert_allclose(k, k.T)
    np.testing.assert_allclose(m, m.T)
    assert np.all(np.linalg.eigvalsh(m) > 0)
    # rigid rotation about z through node i: v = x theta, theta_z = theta
    rigid = np.zeros(12)
    rigid[5] = rigid[11] = 1.0
    rigid[7] = 3.0
    np.testing.assert_allclose(k @ rigid, 0.0, atol=1e-3)
    # total translational mass is m L
    ones = np.zeros(12)
    ones[[1, 7]] = 1.0
    assert ones @ m @ ones == pytest.approx(150.0)


def nonlinear_truss_force(xi, xj, length0, ea, t0):
    d = xj - xi
    l_now = np.linalg.norm(d)
    tension = t0 + ea * (l_now - length0) / length0
    fj = -tension * d / l_now  # force on node j from the element
    return np.concatenate([-fj, fj])


@pytest.mark.parametrize("t0", [0.0, 1500.0, 2.0e4])
def test_truss_tangent_stiffness_matches_finite_differences(t0):
    xi = np.array([0.3, -1.0, 15.0])
    xj = np.array([12.0, 5.5, 5.0])
    ea = 2.0e6
    length0 = np.linalg.norm(xj - xi)
    k = truss_stiffness(xi, xj, ea, t0)
    x0 = np.concatenate([xi, xj])
    h = 1e-6
    fd = np.zeros((6, 6))
    for c in range(6):
        xp, xm = x0.copy(), x0.copy()
        xp[c] += h
        xm[c] -= h
        fp = nonlinear_truss_force(xp[:3], xp[3:], length0, ea, t0)
        fm = nonlinear_truss_force(xm[:3], xm[3:], length0, ea, t0)
        fd[:, c] = -(fp - fm) / (2 * h)  # stiffness = -d(force on nodes)/dx
    kt = k[np.ix_([0, 1, 2, 6, 7, 8], [0, 1, 2, 6, 7, 8])]
    assert np.max(np.abs(kt - fd)) <= 0.02 * np.max(np.abs(fd))
    # the geometric part alone (T/L normal to the line) is what the pretension adds
    if t0:
        kg = truss_stiffness(xi, xj, 0.0, t0)[np.ix_([0, 1, 2], [0, 1, 2])]
        n = (xj - xi) / length0
        perp = np.cross(n, [0.0, 0.0, 1.0])
        perp /= np.linalg.norm(perp)
        assert perp @ kg @ perp == pytest.approx(t0 / length0, rel=1e-12)


def test_two_dof_chain_frequencies_are_k_over_m_and_3k_over_m(chain):
    k, m = 4.0e3, 2.0
    s = prepare(spec_of(chain(masses_kg=(m, m), springs_n_m=(k, k, k))))
    lam, phi = solve_modes(s.k_struct, s.m)
    np.testing.assert_allclose(lam, [k / m, 3 * k / m], rtol=1e-12)
    np.testing.assert_allclose(phi.T @ s.m @ phi, np.eye(2), atol=1e-12)


def test_default_model_matrices_and_modes_are_consistent(default_structure):
    s = default_structure
    static, k = static_solution(s, 20.0)
    np.testing.assert_allclose(s.m, s.m.T, rtol=0, atol=1e-9 * np.abs(s.m).max())
    np.testing.assert_allclose(k, k.T, rtol=0, atol=1e-9 * np.abs(k).max())
    modes = modes_of(s, k, damping_at(s, 20.0), n_describe=0)
    phi = modes.shapes
    np.testing.assert_allclose(phi.T @ s.m @ phi, np.eye(s.n), atol=1e-9)
    kk = phi.T @ k @ phi
    # eigh's error is a few eps times the largest eigenvalue, for every mode
    np.testing.assert_allclose(np.diag(kk), modes.omega_rad_s**2, rtol=1e-8,
                               atol=1e-10 * modes.omega_rad_s.max() ** 2)
    off = kk - np.diag(np.diag(kk))
    assert np.abs(off).max() <= 1e-8 * modes.omega_rad_s.max() ** 2
    assert np.all(np.diff(modes.omega_rad_s) >= 0)
