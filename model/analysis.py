"""The modal random response at a wind state: static solution, modes, spectra, statistics.

``analyze(structure, wind)`` runs the paper's method end to end:
1. the static solution under buoyancy, weight, pretension and the steady aerodynamic forces
   (growing with U^2), with the lines' geometric stiffness taken from their static tensions;
2. K(U) and C(U) (weathercock spring, aerodynamic dampers, bearing viscous damping, Coulomb
   friction by stochastic linearisation, c_eq = sqrt(2/pi) T_c / sigma of the bearing rate);
3. modes (Eq. 3) and modal damping;
4. Dryden velocity spectra (Eq. 7) turned into force spectra at the centre of pressure (Eq. 9);
5. output spectra S_y = |H|^2 S_x (Eq. 5) by the chosen method, and their moments (Eq. 6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from moorwatch.model import dense
from moorwatch.model import response as rsp
from moorwatch.model.assembly import Structure, assemble
from moorwatch.model.errors import AnalysisInputError, ModelError
from moorwatch.model.methods import Method
from moorwatch.model.modes import Modes, check_constrained, low_modes_of, modes_of, solve_modes, with_added_damper
from moorwatch.model.moments import SpectralMoments, moment_powers, quadrature_weights, spectral_moments
from moorwatch.model.spec import ModelSpec
from moorwatch.model.turbulence import WindState, force_spectra, gust_force_gains

Array = NDArray[np.float64]
METHODS: tuple[str, ...] = ("complex", "coupled", "uncoupled", "direct")


def prepare(spec: ModelSpec, *, tension_ladder: bool = True) -> Structure:
    """Assemble a model once; the result is reused by every :func:`analyze` call.
    ``tension_ladder``: start the static iterations from the ladder of static tensions
    (:func:`tension_start`; :attr:`Structure.tension_ladder`), for a structure analysed at many
    wind states; False for one analysed at one or two."""
    return assemble(spec, tension_ladder)


@dataclass(frozen=True)
class StaticSolution:
    """Static state at mean speed U. ``displacement`` (n,) in free coordinates (m, rad);
    ``tensions_n`` (t,) the trusses' static tensions (N, pretension included);
    ``outputs`` (o,) every named output's static value (N or N m)."""

    speed_m_s: float
    displacement: Array
    tensions_n: Array
    outputs: Array
    iterations: int


@dataclass(frozen=True)
class LoadResult:
    """Statistics of one output at a wind state.

    ``static`` (N or N m, the paper's sign convention); ``rms`` = sqrt(m0) of the dynamic part;
    ``design`` = static + k rms in the direction of the static value (static - k rms for a
    negative static value; +k rms when the static value is zero); spectral moments m0..m4 with
    w in rad/s; ``upcrossing_rate_hz`` Rice's rate of the mean level; ``static_over_rms`` the
    slack margin of a tension-only output in RMS units; ``linear_valid`` False when a
    tension-only output's design minimum static - k rms falls below zero (the line would go
    slack, outside the linear model)."""

    component: str
    unit: str
    static: float
    rms: float
    design: float
    m0: float
    m1: float
    m2: float
    m4: float
    upcrossing_rate_hz: float
    bandwidth_epsilon: float
    vanmarcke_q: float
    tension_only: bool
    static_over_rms: float
    linear_valid: bool


@dataclass(frozen=True)
class AnalysisResult:
    """Everything one analysis produced. Spectra are one-sided per rad/s on ``omega_rad_s``
    (n_w,): ``force_spectra`` (3, n_w) N^2/(rad/s) for X, Y, Z at the centre of pressure;
    ``output_spectra`` (o, n_w) in output units^2/(rad/s); ``displacement_spectra`` (3, n_w) of
    the centre of buoyancy along X, Y, Z in m^2/(rad/s). ``modes`` holds every mode of the
    constrained system with damping that includes the linearised friction; ``n_modes_used`` how
    many the modal methods kept."""

    wind: WindState
    method: Method
    k_design: float
    static: StaticSolution
    modes: Modes
    n_modes_used: int
    omega_rad_s: Array
    force_spectra: Array
    output_spectra: Array
    displacement_spectra: Array
    moments: SpectralMoments
    loads: tuple[LoadResult, ...]
    bearing_equivalent_damping_n_m_s_rad: float
    bearing_rate_rms_rad_s: float
    input_moments: InputMoments | None = None

    def load(self, component: str) -> LoadResult:
        for item in self.loads:
            if item.component == component:
                return item
        raise KeyError(f"no output named {component!r}; known: {[x.component for x in self.loads]}")


@dataclass(frozen=True)
class InputMoments:
    """Each gust input's share of the spectral moments, for reuse at other turbulence levels.

    ``m`` (4, 3, o + 1): the moments m0, m1, m2, m4 (rows) of every output and, in the last
    column, of the bearing's rotation, produced by each of the u, v, w force inputs alone (the
    second axis) at the analysed wind state; for uncorrelated inputs the total is their sum
    (Eq. 5), and each share scales with that input's sigma^2 at fixed U and scales (Eq. 7, 9).
    ``dm_dc`` (4, 3, o + 1): their derivative with respect to an added bearing damper c
    (N m s/rad) at the analysed c, from dH/dc = -i w H[:, b] H[b, :] (Sherman-Morrison's first
    order). Units: output units^2 times s^-k for m_k; per (N m s/rad) for ``dm_dc``."""

    m: Array
    dm_dc: Array


@dataclass(frozen=True)
class LoadColumns:
    """The numbers of :class:`LoadResult` for every output at once, arrays (o,) each, in the
    model's output order: ``static``, ``rms``, ``design`` (output units), ``upcrossing_rate_hz``
    (Hz), ``static_over_rms`` and the boolean ``linear_valid``."""

    static: Array
    rms: Array
    design: Array
    upcrossing_rate_hz: Array
    static_over_rms: Array
    linear_valid: NDArray[np.bool_]


#: a static output within this share of its RMS (plus 1 N or N m) is the rounding noise of a
#: zero by symmetry (the lateral rows of a symmetric model, 1e-9 N against a kN RMS)
STATIC_NOISE = 1e-9


def zero_by_symmetry(static_outputs: Array, rms: Array) -> Array:
    """The static outputs (any shape) with the rounding noise of a zero by symmetry set to 0:
    values with |static| <= ``STATIC_NOISE`` (|rms| + 1) (output units; ``rms`` broadcast
    against them). Without it such a value (1e-9 N on the nose's lateral force) changes its
    every digit with the order of a sum, and a replay of the same wind would not reproduce it."""
    st = np.asarray(static_outputs, float)
    return np.where(np.abs(st) <= STATIC_NOISE * (np.abs(rms) + 1.0), 0.0, st)


def load_columns(structure: Structure, static_outputs: Array, mom: SpectralMoments, k_design: float) -> LoadColumns:
    """Static (o,), RMS = sqrt(m0) (Eq. 6), design = static + k RMS away from zero, Rice's
    up-crossing rate, static/RMS and the linear-validity flag of every output (see
    :class:`LoadResult`), vectorised: what :func:`load_results` reports, number for number.
    A static value that is zero by symmetry (rounding noise, :func:`zero_by_symmetry`) is
    reported as 0 and its design value is +k RMS."""
    rms = mom.rms
    st = zero_by_symmetry(static_outputs, rms)
    sign = np.where(st < 0.0, -1.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(rms > 0, st / rms, math.inf)
    valid = ~structure.output_tension_only | (st - k_design * rms > 0.0)
    return LoadColumns(st, rms, st + sign * k_design * rms, mom.upcrossing_rate_hz, ratio, valid)


def load_results(structure: Structure, static_outputs: Array, mom: SpectralMoments,
                 k_design: float) -> tuple[LoadResult, ...]:
    """Each output's :class:`LoadResult` from its static value (o,) and moments (o,) each."""
    cols = load_columns(structure, static_outputs, mom, k_design)
    rows = zip(structure.output_names, structure.output_units, cols.static.tolist(), cols.rms.tolist(),
               cols.design.tolist(), mom.m0.tolist(), mom.m1.tolist(), mom.m2.tolist(), mom.m4.tolist(),
               cols.upcrossing_rate_hz.tolist(), mom.bandwidth_epsilon.tolist(), mom.vanmarcke_q.tolist(),
               structure.output_tension_only.tolist(), cols.static_over_rms.tolist(), cols.linear_valid.tolist(),
               strict=True)
    return tuple(LoadResult(*row) for row in rows)


def stiffness_at(structure: Structure, speed_m_s: float, tensions_n: Array) -> Array:
    """K(U) = K_s + sum_i T_i G_i + U^2 W (N/m ...), shape (n, n), over the G_i's and W's
    nonzeros (:attr:`Structure.geometric_pattern`)."""
    k = structure.k_struct.copy()
    flat = k.reshape(-1)
    if tensions_n.size:
        idx, _, _, vals = structure.geometric_pattern
        flat[idx] += tensions_n @ vals
    wi, wv = structure.weathercock_pattern
    flat[wi] += speed_m_s**2 * wv
    return k


def damping_at(structure: Structure, speed_m_s: float, bearing_c_eq: float = 0.0) -> Array:
    """C(U) = C_s + U A + c_eq E, shape (n, n)."""
    c = structure.c_struct + speed_m_s * structure.aero_damping
    if bearing_c_eq:
        b = structure.bearing_vector
        c = c + bearing_c_eq * np.outer(b, b)
    return c


def _refine_static(chol, k0: Array, d_tension: Array, structure: Structure, f: Array, u: Array) -> Array | None:
    """One modified-Newton step for K(T) u = f with the factor ``chol`` of K0 = K(T0), the
    first of the static iteration, and K(T) u = K0 u + sum_i (T_i - T0_i) G_i u formed over the
    G_i's nonzeros (:attr:`Structure.geometric_pattern`), not as a matrix. With the tension
    update it contracts like the tension update alone (T/L against EA/L). None when the step
    is not finite."""
    ku = k0 @ u
    if d_tension.size:
        _, rows, cols, vals = structure.geometric_pattern
        ku += np.bincount(rows, weights=(d_tension @ vals) * u[cols], minlength=u.size)
    du = dense.cho_solve(chol, f - ku)
    return u + du if np.all(np.isfinite(du)) else None


def _free_weathervane(k: Array, structure: Structure) -> bool:
    """Whether the model has a bearing whose rigid rotation is free in ``k`` (no weathercock
    spring)."""
    r = structure.rigid_yaw
    return bool(r.any() and np.linalg.norm(k @ r) <= 1e-9 * np.linalg.norm(k) * np.linalg.norm(r))


def _solve_static(k: Array, f: Array, structure: Structure) -> Array:
    r = structure.rigid_yaw
    if _free_weathervane(k, structure):  # no weathercock spring: solve M-orthogonally to it
        if abs(f @ r) > 1e-9 * (np.linalg.norm(f) * np.linalg.norm(r) + 1e-300):
            raise ModelError(
                f"the static load turns the model about the bearing (moment {f @ r:.4g} N m) "
                "and nothing resists it: expected a symmetric static load or a weathercock spring"
            )
        mr = structure.m @ r
        k = k + (np.linalg.norm(k) / (mr @ mr)) * np.outer(mr, mr)
    try:
        return scipy.linalg.solve(k, f, assume_a="sym", check_finite=False)
    except (np.linalg.LinAlgError, scipy.linalg.LinAlgError) as exc:
        lam, phi = solve_modes(k, structure.m)
        check_constrained(structure, lam, phi, k)  # names the free DOFs of a mechanism
        raise ModelError(f"the static stiffness matrix is singular: {exc}") from exc


# The static iteration at speed U starts from the static tensions at four speeds of a fixed
# ladder, i TENSION_NODE_STEP_M_S (the two below U and the two above, or the lowest four), by
# Lagrange's cubic in U^2 (the aerodynamic loads grow with U^2): 3.4e-11 of the tensions from
# 0.3 to 59 m/s on the default model, where the pretensions are 0.5 off above 15 m/s; within
# the iteration's tolerance (1e-10), so that its first step ends it (five to seven from the
# pretensions), and the start's K(T) and its factor serve the modes too. The nodes are solved
# once per structure, from the pretensions, when first needed (Structure.static_tension_nodes;
# 20 ms for all of them to 60 m/s); any start converges to the same state, to the tolerance.
TENSION_NODE_STEP_M_S = 1.25


def _tension_node(structure: Structure, i: int) -> Array | None:
    """The static tensions (t,) N at node i (speed i ``TENSION_NODE_STEP_M_S``), solved from the
    pretensions once per structure; None where that static solution fails."""
    nodes = structure.static_tension_nodes
    if i not in nodes:
        try:
            nodes[i] = static_solution(structure, i * TENSION_NODE_STEP_M_S, start=structure.pretension_n)[0].tensions_n
        except (ModelError, np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            nodes[i] = None
    return nodes[i]


def tension_start(structure: Structure, speed_m_s: float) -> Array:
    """Where :func:`static_solution` starts its iteration at ``speed_m_s`` (m/s): the static
    tensions (t,) N of the four nodes around it (see ``TENSION_NODE_STEP_M_S``) interpolated
    by Lagrange's cubic in U^2; the pretensions where a node has none or the structure has no
    ladder (:attr:`Structure.tension_ladder`). A new array."""
    u = abs(speed_m_s)
    if not (structure.tension_ladder and structure.pretension_n.size and math.isfinite(u)):
        return structure.pretension_n.copy()
    first = max(int(u // TENSION_NODE_STEP_M_S) - 1, 0)
    idx = range(first, first + 4)
    ys = [_tension_node(structure, i) for i in idx]
    if any(y is None for y in ys):
        return structure.pretension_n.copy()
    xs = [(i * TENSION_NODE_STEP_M_S) ** 2 for i in idx]
    x = u * u
    weights = [math.prod([(x - xs[b]) / (xs[a] - xs[b]) for b in range(4) if b != a]) for a in range(4)]
    return np.dot(weights, ys)


def static_solution(structure: Structure, speed_m_s: float, max_iter: int = 50,
                    start: Array | None = None) -> tuple[StaticSolution, Array]:
    """Static state and the tangent stiffness K(U) at it.

    Loads: weight (+Z), gross lift (-Z at the centre of buoyancy), pretension, and the steady
    aerodynamic forces q S (cx0, cz0) and moment q S L cm0 at the centre of pressure,
    q = rho U^2/2. The lines' tensions T = T0 + (EA/L) n . du set their geometric stiffness;
    the pair is iterated to a fixed point (a few iterations: T/L is small against EA/L), from
    the tensions ``start`` (t,) N, by default :func:`tension_start`'s. Where the start is
    already the fixed point (the first step's tensions within the tolerance of it), the state
    is the start's tensions and the displacement that solves K(start) u = f exactly."""
    sol, k, _ = _static_state(structure, speed_m_s, max_iter, start)
    return sol, k


def _static_state(structure: Structure, speed_m_s: float, max_iter: int = 50,
                  start: Array | None = None) -> tuple[StaticSolution, Array, tuple | None]:
    """:func:`static_solution`, and the Cholesky factor of its K(U) where it has one (None
    otherwise): the factor of the start's stiffness when the start was the fixed point."""
    rho = structure.spec.aero.air_density_kg_m3
    q = 0.5 * rho * speed_m_s**2
    f = structure.load_static_fixed + q * structure.load_per_q
    tensions = tension_start(structure, speed_m_s) if start is None else np.array(start, float)
    t0 = tensions
    k0 = stiffness_at(structure, speed_m_s, t0)
    try:  # one factorisation (K is positive definite for a constrained, tensioned model)
        chol = None if _free_weathervane(k0, structure) else dense.cholesky(k0)
    except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
        chol = None
    u = dense.cho_solve(chol, f) if chol is not None else _solve_static(k0, f, structure)
    it = 0
    for it in range(1, max_iter + 1):
        new = structure.pretension_n + structure.truss_rows @ u
        # (the arrays' own max: np.max's wrapper costs more than these few tensions' reduction)
        done = not new.size or np.abs(new - tensions).max() <= 1e-10 * (1.0 + np.abs(new).max())
        if done and it == 1:  # the start is the fixed point: K(start) u = f holds exactly
            outputs = structure.output_offset + structure.output_rows @ u
            return StaticSolution(speed_m_s, u, tensions, outputs, it), k0, chol
        tensions = new
        if done:
            break
        # modified Newton while it contracts as it should (a few iterations), else exact solves
        u = _refine_static(chol, k0, tensions - t0, structure, f, u) \
            if chol is not None and it <= 10 else None
        if u is None:  # no first factor, or it is too far from K(T): solve afresh
            u = _solve_static(stiffness_at(structure, speed_m_s, tensions), f, structure)
    k = stiffness_at(structure, speed_m_s, tensions)
    outputs = structure.output_offset + structure.output_rows @ u
    return StaticSolution(speed_m_s, u, tensions, outputs, it), k, None


def coulomb_gain(torque_n_m: float) -> float:
    """c_eq sigma = sqrt(2/pi) T_c (N m): the product that stochastic linearisation of Coulomb
    friction T_c sign(theta') holds fixed (see :func:`equivalent_coulomb_damping`); the
    analysis and the response table solve c_eq = coulomb_gain / sigma(c_eq) with it."""
    return math.sqrt(2.0 / math.pi) * torque_n_m


def equivalent_coulomb_damping(torque_n_m: float, rate_rms_rad_s: float) -> float:
    """Stochastic linearisation of Coulomb friction T_c sign(theta'): for a Gaussian rate of
    RMS sigma, c_eq = E[theta' T_c sign(theta')]/E[theta'^2] = sqrt(2/pi) T_c / sigma
    (Caughey 1963; Roberts and Spanos, 'Random Vibration and Statistical Linearization', 5.3).
    N m s/rad; infinite for sigma = 0."""
    if rate_rms_rad_s <= 0.0:
        return math.inf
    return coulomb_gain(torque_n_m) / rate_rms_rad_s


def _frf(method: str, k: Array, m: Array, c: Array, modes: Modes, keep: Array, p: Array, q: Array,
         w: Array, residual: Array | None, complex_modes: tuple | None = None,
         modal_damping: Array | None = None) -> Array:
    """The response H (n_w, n_out, n_in) by ``method``; ``complex_modes`` and ``modal_damping``
    (Phi^T C Phi of the kept modes) when the caller has them for this ``c``."""
    if method == "direct":
        return rsp.direct_frf(k, m, c, p, q, w)
    phi = modes.shapes[:, keep]
    cm = modal_damping if modal_damping is not None else phi.T @ c @ phi
    om = modes.omega_rad_s[keep]
    if method == "complex":
        return rsp.complex_modal_frf(om, cm, phi, p, q, w, residual, complex_modes)
    fn = {"coupled": rsp.coupled_modal_frf, "uncoupled": rsp.uncoupled_modal_frf}[method]
    return fn(om, cm, phi, p, q, w, residual)


def _grid_peaks(method: str, modes: Modes, keep: Array) -> tuple[Array, Array, tuple | None, Array | None]:
    """Where the frequency grid resolves peaks (rad/s, and relative half-widths): at the poles
    of the damped modal system (:func:`moorwatch.model.response.pole_peaks`), where the response
    peaks; for 'uncoupled', whose modes are uncoupled by construction, at each mode with its
    diagonal damping. With strongly non-proportional damping the two differ: a pole of
    half-width 0.05 rad/s can sit between two modes of damping ratios 0.23 and 0.65 (the default
    model at 30 m/s, docs/model.md step 7). Also returns the complex modes and the modal damping
    Phi^T C Phi of the kept modes (from ``modes.modal_damping``, every mode's) when found (None
    for 'uncoupled'), for :func:`_frf`."""
    om = modes.omega_rad_s[keep]
    if method == "uncoupled" or om.size == 0:
        return om, modes.damping_ratio[keep], None, None
    cm = modes.modal_damping[np.ix_(keep, keep)]
    eig = rsp.complex_modes(om, cm)
    w, z = rsp.pole_peaks(eig[0])
    return w, z, eig, cm


def analyze(structure: Structure, wind: WindState, method: Method = "complex", *,
            n_modes: int | Literal["all"] | None = None, omega_max_rad_s: float = 200.0,
            omega_min_rad_s: float = 1e-3, grid_points: int = 160, peak_points: int = 25,
            k_design: float = 3.0, spectrum: str | None = None, coulomb: bool = True,
            residual_correction: bool = True, describe_modes: int = 16, report_modes: int = 10,
            input_moments: bool = False) -> AnalysisResult:
    """Analyse ``structure`` at ``wind``.

    ``method``: 'complex' (default; coupled modal by complex modes), 'coupled', 'uncoupled'
    (the paper's) or 'direct'. ``n_modes``: modes kept by the modal methods, default those below
    ``omega_max_rad_s``; 'all' keeps every mode. The frequency grid spans [omega_min, omega_max]
    rad/s with the density of ``grid_points`` log-spaced points plus that of ``peak_points``
    around each pole of the damped modes (:func:`moorwatch.model.response.frequency_grid`).
    ``k_design``: the design factor (3 in the paper). ``spectrum``: a kind of
    :data:`moorwatch.model.turbulence.SPECTRUM_KINDS`, default the model's ``aero.spectrum``.
    ``coulomb``: linearise the bearing's Coulomb friction (else it is ignored). ``residual_correction``: add the static
    contribution of modes left out (not for 'uncoupled', which follows the paper).
    ``input_moments``: also return each gust input's share of the moments and its derivative
    with respect to a bearing damper (:class:`InputMoments`; not for 'uncoupled').
    The result's ``modes`` hold at least max(``report_modes``, ``describe_modes``) modes (every
    mode of a smaller model), the lowest ``describe_modes`` described; with ``n_modes`` None they
    come from subspace iteration and hold those below ``omega_max_rad_s`` and a few more.
    """
    if method not in METHODS:
        raise AnalysisInputError(f"method {method!r}: expected one of {', '.join(METHODS)}")
    if not (math.isfinite(k_design) and k_design > 0):
        raise AnalysisInputError(f"k_design = {k_design!r}: expected a finite number > 0")
    if not (0 < omega_min_rad_s < omega_max_rad_s):
        raise AnalysisInputError(
            f"frequency range [{omega_min_rad_s}, {omega_max_rad_s}] rad/s: expected 0 < min < max"
        )
    spec = structure.spec
    u0 = wind.mean_speed_m_s
    static, k, k_chol = _static_state(structure, u0)
    c0 = damping_at(structure, u0)
    if n_modes is None:  # the modes below omega_max only: subspace iteration (Eq. 3)
        modes0, k_chol = low_modes_of(structure, k, c0, omega_max_rad_s, describe_modes, k_chol)
        if modes0.omega_rad_s.size < min(structure.n, max(report_modes, describe_modes)):
            modes0 = modes_of(structure, k, c0, describe_modes, refine_below_rad_s=omega_max_rad_s)
            k_chol = None
    else:  # every mode summed ('all'): QR eigenvectors, whose high modes are more accurate
        modes0 = modes_of(structure, k, c0, describe_modes, refine_below_rad_s=omega_max_rad_s,
                          driver="gv" if n_modes == "all" else "gvd")
    n_all = structure.n
    if n_modes == "all":
        keep = np.arange(n_all)
    elif n_modes is None:
        keep = np.flatnonzero(modes0.omega_rad_s < omega_max_rad_s)
    else:
        if not (isinstance(n_modes, int) and 1 <= n_modes):
            raise AnalysisInputError(f"n_modes = {n_modes!r}: expected a positive integer, 'all' or None")
        keep = np.arange(min(n_modes, modes0.omega_rad_s.size))
    peak_w, peak_z, cmodes, cm0 = _grid_peaks(method, modes0, keep)
    w = rsp.frequency_grid(peak_w, peak_z, omega_min_rad_s, omega_max_rad_s, grid_points, peak_points)
    ae = spec.aero
    gains = gust_force_gains(u0, ae.air_density_kg_m3, ae.reference_area_m2, ae.cx0, ae.y_beta, ae.z_alpha)
    phi_in = force_spectra(w, wind, gains, spectrum or ae.spectrum, np.asarray(ae.gust_inertia_kg, float),
                           ae.gust_averaging_length_m)  # Eq. (9)
    quad = quadrature_weights(w)
    rate_weights = w**2 * quad  # integral of w^2 S: the variance of the bearing rate
    n_out = len(structure.output_names)
    b = structure.bearing_vector
    has_bearing = bool(b.any())
    p, q = structure.response_io
    out_b, in_b = n_out, 3
    residual = None
    truncated = keep.size < n_all
    if (residual_correction and truncated and method in ("complex", "coupled")
            and not modes0.rigid.any()):
        residual = rsp.static_residual(k, modes0.shapes[:, keep], modes0.omega_rad_s[keep], p, q, k_chol)

    torque = spec.bearing.coulomb_torque_n_m if (spec.bearing is not None and coulomb) else 0.0
    if method == "uncoupled":
        def response(c_eq: float) -> Array:
            return _frf(method, k, structure.m, damping_at(structure, u0, c_eq), modes0, keep, p, q, w, None)
        h0 = response(0.0)
    else:
        h0 = _frf(method, k, structure.m, c0, modes0, keep, p, q, w, residual, cmodes, cm0)

        def response(c_eq: float) -> Array:
            return rsp.with_bearing_friction(h0, w, c_eq, out_b, in_b)

    friction = torque > 0.0 and has_bearing
    fused = method != "uncoupled" and not input_moments  # Eq. (5) from the damper's sums, no H formed
    if method != "uncoupled" and (fused or friction):
        # the bearing row of with_bearing_friction is H0[b, i] / (1 + i w c H0[b, b]): one
        # denominator for every input, so the rate's variance (Eq. 5, 6 with w^2) is
        # sum_w (w^2 dw sum_i |H0[b, i]|^2 S_i) / |1 + i w c H0[b, b]|^2, its numerator fixed
        parts = rsp.damper_spectra(h0, w, phi_in, out_b, in_b)
        rate_num = parts.damper * rate_weights
        iw_hbb = 1j * w * parts.damper_load

    def rate_rms(c_eq: float) -> float:
        """RMS of the bearing's angular velocity (rad/s) with friction damper c_eq."""
        if method == "uncoupled":
            hb = response(c_eq)[:, out_b, :3]
            s = np.einsum("wi,iw->w", hb.real**2 + hb.imag**2, phi_in)
            return float(math.sqrt(max(float(s @ rate_weights), 0.0)))
        z = 1.0 + c_eq * iw_hbb
        return float(math.sqrt(max(float(rate_num @ (1.0 / (z.real**2 + z.imag**2))), 0.0)))

    c_eq = 0.0
    if friction:
        sigma0 = rate_rms(0.0)
        if sigma0 > 0.0:
            a = coulomb_gain(torque)  # c_eq = a / sigma(c_eq)

            def g(x: float) -> float:  # root of log c - log(c_eq(sigma(c)))
                return x - math.log(a / max(rate_rms(math.exp(x)), 1e-300))

            lo = math.log(a / sigma0)
            hi = lo + 1.0
            while g(hi) < 0.0:
                hi += 2.0
                if hi > lo + 60:
                    raise ModelError("the bearing friction linearisation did not converge")
            import scipy.optimize  # here, not at the top: 0.15 s of imports a replay or serve seldom needs

            c_eq = math.exp(scipy.optimize.brentq(g, lo, hi, xtol=1e-11))
    if fused:  # Eq. (5) with the damper, from sums over H0 taken once
        spectra = parts.spectra(c_eq)
    else:
        h = response(c_eq) if c_eq else h0
        spectra = rsp.output_spectra(h[:, :, :3], phi_in)  # Eq. (5)
    mom = spectral_moments(spectra, w, quad)  # Eq. (6): rms = sqrt(m0)
    rate = float(math.sqrt(max(mom.m2[out_b], 0.0)))
    modes = with_added_damper(modes0, c_eq, structure.bearing_vector) if c_eq else modes0  # C(U) + c_eq b b^T

    sel = slice(0, n_out)
    mom_out = SpectralMoments(mom.m0[sel], mom.m1[sel], mom.m2[sel], mom.m4[sel])
    loads = load_results(structure, static.outputs, mom_out, k_design)
    shares = None
    if input_moments:
        if method == "uncoupled":
            raise AnalysisInputError("input_moments: not available for the 'uncoupled' method")
        shares = _input_moments(h, w, c_eq, phi_in, quad, out_b, in_b)
    return AnalysisResult(
        wind=wind, method=method, k_design=k_design, static=static, modes=modes,
        n_modes_used=int(n_all if method == "direct" else keep.size), omega_rad_s=w,
        force_spectra=phi_in, output_spectra=spectra[sel], displacement_spectra=spectra[n_out + 1 :],
        moments=mom_out,
        loads=loads, bearing_equivalent_damping_n_m_s_rad=c_eq, bearing_rate_rms_rad_s=rate,
        input_moments=shares,
    )


def _input_moments(h: NDArray[np.complex128], w: Array, c_eq: float, phi_in: Array, quad: Array, out_b: int,
                   in_b: int) -> InputMoments:
    """Per-input moments of the outputs and the bearing row (see :class:`InputMoments`).

    Each moment is linear in its spectrum (Eq. 6 on the grid, as :func:`spectral_moments`): m_k
    = sum_w P_wk s(w), P_wk = w^k q_w on the grid plus the flat part below it at w_0. So the
    per-input moments are m[k, i, y] = sum_w |H_yi(w)|^2 S_i(w) P_wk (Eq. 5 term by term) and
    their derivatives 2 Re sum_w conj(H_yi) dH_yi/dc S_i P_wk, with dH_yi/dc = -i w H_yb H_bi /
    (1 + i w c H_bb)^2 (the derivative of Sherman-Morrison): one product over the grid per
    input, no per-input spectra formed."""
    rows = slice(0, out_b + 1)  # the outputs, then the bearing rotation
    powers, low = moment_powers(w, quad)
    powers[0] += low  # the flat part below the grid, on the first point's spectrum
    weights = phi_in[:, :, None] * powers[None]  # (3, n_w, 4): S_i P_wk
    denom = 1.0 + 1j * w * c_eq * h[:, out_b, in_b]
    a = (-1j * w / denom**2)[:, None] * h[:, rows, in_b]  # (n_w, o + 1): dH_yi/dc = a_y H_bi
    n_rows = out_b + 1
    m = np.empty((4, 3, n_rows))
    dm = np.empty_like(m)
    for i in range(3):
        x = h[:, rows, i]  # (n_w, o + 1)
        m[:, i, :] = ((x.real**2 + x.imag**2).T @ weights[i]).T
        dm[:, i, :] = 2.0 * ((x.conj() * a).T @ (h[:, out_b, i][:, None] * weights[i])).real.T
    return InputMoments(m, dm)
