"""Normal modes of the constrained system and their descriptions.

Modes solve (K - w^2 M) phi = 0 (the paper's Eq. 3) by ``scipy.linalg.eigh(K, M)``, the
symmetric-definite solver; shapes are mass-normalised, Phi^T M Phi = I, so Phi^T K Phi =
diag(w^2). Modal damping ratios are zeta_i = phi_i^T C phi_i / (2 w_i) (the diagonal of the
modal damping matrix; the coupled methods use the whole matrix).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from moorwatch.model import dense
from moorwatch.model.assembly import Structure
from moorwatch.model.elements import rigid_link
from moorwatch.model.errors import ModelError, UnconstrainedError

Array = NDArray[np.float64]

# A mode is of zero stiffness below this fraction of sum |K_ij phi_i phi_j|: zero to rounding. The
# quotient phi^T K phi is evaluated with an error of at most n eps times that sum (1.2e-14 for
# n = 109); 1e-12 leaves a factor of about 80 for the shape's own error. A looser bound took real
# modes for rigid ones: 1e-9 the default model's 0.18 rad/s weathervane mode up to 6.2 m/s (an
# early calibration; found by the response table's comparison with the exact rerun), 2e-10 the
# session-10 calibration's at 0.3 to 0.9 m/s (1.2e-10 to 2e-10 there, and 1.1e-10 with the
# weathercock spring off: the lines' linear geometric stiffness, omega^2 = 9.7e-4 rad^2/s^2),
# where the subspace and the dense solver's shapes then disagreed, their sums of terms differing
# by their rounding noise. The weathervane is rigid only where nothing holds it.
ZERO_TOL = 1e-12

#: LAPACK's generalized symmetric eigensolvers: divide and conquer (fast) or QR
EigenDriver = Literal["gvd", "gv"]

# Subspace iteration (:func:`low_modes_of`) stops when every wanted pair's inverse-iteration
# residual ||x - (lam + s) (K + s M)^-1 M x||_M / ||x||_M is below this (relative to each mode,
# low ones included). On the default model from 0.3 to 60 m/s the dense solver plus one
# refinement step gives 2e-10 to 6e-8; from the start basis (27 vectors) one iteration gives 6e-9
# at 20 m/s and 3e-8 to 2e-7 elsewhere, two give 4e-10 to 9e-9, three 2e-11 to 5e-10 (the floor
# that K's conditioning leaves is near 1e-10). The RMS of every output stays 0.0045 % from the
# direct solve, as with the dense solver (benchmarks/bench_model.py).
SUBSPACE_TOL = 1e-8
SUBSPACE_MAX_ITER = 12


@dataclass(frozen=True)
class Modes:
    """Normal modes, lowest first. ``omega_rad_s`` (m,) in rad/s (0 for the rigid weathervane
    rotation); ``shapes`` (n, m) mass-normalised in free coordinates; ``damping_ratio`` (m,)
    (NaN for a zero-frequency mode); ``modal_damping`` (m, m) = Phi^T C Phi (1/s);
    ``descriptions`` (m,) from where each mode's energy sits."""

    omega_rad_s: Array
    shapes: Array
    damping_ratio: Array
    modal_damping: Array
    descriptions: tuple[str, ...]
    rigid: Array  # (m,) bool: zero-frequency mode

    @property
    def frequency_hz(self) -> Array:
        return self.omega_rad_s / (2 * np.pi)


def solve_modes(k: Array, m: Array, driver: EigenDriver = "gvd") -> tuple[Array, Array]:
    """Eigenvalues w^2 (ascending, (n,)) and mass-normalised shapes (n, n) of (K, M).
    ``driver``: LAPACK's divide and conquer 'gvd' (fast) or QR 'gv' (more accurate high modes,
    which matter when every mode is summed). Raises :class:`ModelError` when M is not positive
    definite."""
    # a symmetric diagonal scaling (congruence by 1/sqrt(M_ii)) leaves the eigenpairs unchanged
    # and evens out the magnitudes of stiff and soft, heavy and light DOFs
    dm = np.diag(m)
    sc = 1.0 / np.sqrt(np.where(dm > 0, dm, 1.0))
    try:
        lam, psi = scipy.linalg.eigh(sc[:, None] * k * sc[None, :], sc[:, None] * m * sc[None, :],
                                     driver=driver, check_finite=False)
    except (np.linalg.LinAlgError, scipy.linalg.LinAlgError) as exc:
        raise ModelError(f"the mass matrix is not positive definite: {exc}") from exc
    return lam, sc[:, None] * psi


def check_constrained(structure: Structure, lam: Array, phi: Array, k: Array | None = None,
                      sizes: Array | None = None) -> Array:
    """Which modes have zero stiffness; raises :class:`UnconstrainedError` unless each is the
    rigid rotation about the bearing axis, and :class:`ModelError` for negative stiffness.

    A mode is of zero stiffness when its strain energy phi^T K phi is rounding noise against
    the size of the terms that make it up, sum |K_ij phi_i phi_j| (relative ``ZERO_TOL``): a
    test independent of the stiffest DOF of the model. The candidates for that test, and the
    bound below which an eigenvalue is negative rather than rounding, are set against the
    largest eigenvalue of the system (max K_ii / M_ii estimates it when ``k`` is given), so that
    they do not depend on how many of its modes ``lam`` holds. ``sizes`` (r,): those sums when
    the caller has them (:func:`term_sizes`)."""
    scale = float(np.max(np.abs(lam), initial=0.0))
    if k is not None:
        dm = np.diag(structure.m)
        scale = max(scale, float(np.max(np.diag(k)[dm > 0] / dm[dm > 0], initial=0.0)))
    scale = max(scale, 1e-30)
    rigid = np.zeros(lam.size, bool)
    cand = np.flatnonzero(lam < 1e-6 * scale)
    if k is None:
        rigid[cand] = lam[cand] < 1e-12 * scale
    elif cand.size:
        size = sizes[cand] if sizes is not None else term_sizes(k, phi[:, cand])
        rigid[cand] = lam[cand] <= ZERO_TOL * size
    m = structure.m
    r = structure.rigid_yaw
    r_norm = structure.rigid_yaw_mass
    for i in np.flatnonzero(rigid):
        share = float((phi[:, i] @ m @ r) ** 2 / r_norm) if r_norm > 0 else 0.0
        if lam[i] < -1e-6 * scale:
            raise ModelError(
                f"mode {i + 1} has negative stiffness (omega^2 = {lam[i]:.3g} rad^2/s^2): the "
                "prestressed structure is unstable (check compressive pretensions)"
            )
        if share < 0.99:
            top = np.argsort(-np.abs(phi[:, i]))[:4]
            names = ", ".join(structure.free_labels[j] for j in top)
            raise UnconstrainedError(
                f"the system is unconstrained: mode {i + 1} has zero stiffness and moves {names}; "
                "expected supports that leave at most the weathervane rotation about the bearing free"
            )
    return rigid


def refine_low_modes(k: Array, m: Array, lam: Array, phi: Array, count: int) -> tuple[Array, Array]:
    """Sharpen the lowest ``count`` eigenpairs by one step of shifted inverse iteration and a
    Rayleigh-Ritz solve in their subspace: Y = (K + M)^-1 M Phi_low, then eigh(Y^T K Y, Y^T M Y).

    A dense solver's eigenvectors carry errors of order eps * lambda_max / gap; with stiff, light
    DOFs (lambda_max / lambda_1 ~ 1e9 here) that is 1e-7. One step divides the error in each
    high direction by (lambda_high + 1)/(lambda_low + 1). The higher modes are then made
    M-orthogonal to the refined ones again, so the full set stays a basis."""
    if count <= 0:
        return lam, phi
    low = phi[:, :count]
    try:
        chol = dense.cholesky(k + m)
    except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
        return lam, phi
    y = dense.cho_solve(chol, m @ low)
    lr, vr = scipy.linalg.eigh(y.T @ k @ y, y.T @ m @ y, driver="gv", check_finite=False)
    new_low = y @ vr
    # keep the signs of the original shapes
    sign = np.sign(np.sum(new_low * (m @ low), axis=0))
    new_low *= np.where(sign == 0, 1.0, sign)
    out = phi.copy()
    out[:, :count] = new_low
    high = out[:, count:]
    high -= new_low @ (new_low.T @ (m @ high))
    high /= np.sqrt(np.einsum("ij,ij->j", high, m @ high))
    lam_out = lam.copy()
    lam_out[:count] = lr
    return lam_out, out


def _count_below(k: Array, m: Array, shift: float) -> int | None:
    """Sylvester's inertia: the number of eigenvalues of (K, M) below ``shift`` (rad^2/s^2) is
    the number of negative eigenvalues of D in K - shift M = L D L^T (LAPACK's Bunch-Kaufman
    ``dsytrf``; D has 1x1 and 2x2 blocks, a 2x2 block where ``ipiv`` is negative). None when the
    factorisation fails."""
    lu, ipiv, info = scipy.linalg.lapack.dsytrf(k - shift * m, lower=1)
    if info < 0:
        return None
    n = lu.shape[0]
    d = np.diag(lu)
    in_block = np.zeros(n, bool)
    neg = 0
    i_list = np.flatnonzero(ipiv < 0).tolist()  # 2x2 blocks (rare): a pair of negative pivots
    j = 0
    while j < len(i_list):
        i = i_list[j]
        if i + 1 < n:  # the 2x2 block (i, i+1): one negative eigenvalue when det < 0, two when trace < 0 too
            a, b, c = d[i], lu[i + 1, i], d[i + 1]
            det = a * c - b * b
            neg += 1 if det < 0 else (2 if a + c < 0 else 0)
            in_block[i:i + 2] = True
        j += 2 if j + 1 < len(i_list) and i_list[j + 1] == i + 1 else 1
    return neg + int(np.count_nonzero((d < 0) & ~in_block))


def subspace_modes(k: Array, m: Array, start: Array, omega_max_rad_s: float, tol: float = SUBSPACE_TOL,
                   max_iter: int = SUBSPACE_MAX_ITER, k_chol: tuple | None = None
                   ) -> tuple[Array, Array, tuple | None] | None:
    """The modes of (K, M) below ``omega_max_rad_s`` (and any further ones of the subspace as
    well converged) by subspace iteration with Rayleigh-Ritz (Bathe, 'Finite Element
    Procedures', 11.6): from X = ``start`` (n, q), Y = (K + s M)^-1 M X, then the Ritz pairs
    eigh(Y^T K Y, Y^T M Y) (Y^T K Y = Y^T M X - s Y^T M Y) and X = Y Q, until every pair
    below the cut-off has an inverse-iteration residual under ``tol`` (see ``SUBSPACE_TOL``:
    the check costs nothing, it is the next iteration's solve). s = 0 when K is positive
    definite, else s = 1 rad^2/s^2 (a free weathervane rotation). The count below the cut-off
    is checked by Sylvester's inertia (:func:`_count_below`), so that no mode the start basis
    misses is lost.

    ``k_chol``: the Cholesky factor of K (:func:`moorwatch.model.dense.cholesky`) when the
    caller has it.

    Returns (lam (r,) ascending in rad^2/s^2, phi (n, r) mass-normalised, the Cholesky factor of
    K or None), or None when the subspace cannot hold every mode below the cut-off or does not
    converge (use :func:`solve_modes` then)."""
    q = start.shape[1]
    shift = 0.0
    chol = k_chol
    if chol is None:
        try:
            chol = dense.cholesky(k)
        except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            chol = None
    fac = chol
    if fac is None:
        shift = 1.0
        try:
            fac = dense.cholesky(k + shift * m)
        except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            return None
    wanted = _count_below(k, m, omega_max_rad_s**2)
    if wanted is None or wanted >= q:
        return None
    x = start
    lam = None
    for it in range(max_iter + 1):
        mx = m @ x
        y = dense.cho_solve(fac, mx)
        if lam is not None and int(np.count_nonzero(lam < omega_max_rad_s**2)) >= wanted:
            # the last Ritz pairs' residuals, with the solve the next step needs anyway
            r = x - y * (lam + shift)
            res = np.sqrt(np.einsum("ij,ij->j", r, m @ r) / np.einsum("ij,ij->j", x, mx))
            ok = res <= tol
            if ok[:wanted].all():
                n_ok = q if ok.all() else int(np.argmin(ok))
                # the frequencies from the Rayleigh quotients x^T K x (x M-normalised): the Ritz
                # values of Y^T M X carry the solve's rounding, 6e-8 on the weathervane mode in
                # light wind (1e-9 from the quotients, as the dense solver and long double give)
                xs = x[:, :n_ok]
                rq = np.einsum("ij,ij->j", xs, k @ xs) / np.einsum("ij,ij->j", xs, mx[:, :n_ok])
                return rq, xs, chol
        if it == max_iter:
            break
        my = m @ y
        mr = y.T @ my
        kr = y.T @ mx - shift * mr if shift else y.T @ mx
        try:
            lam, qv = dense.eigh_generalized(kr, mr)
        except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            return None
        x = y @ qv
    return None


def low_modes_of(structure: Structure, k: Array, c: Array, omega_max_rad_s: float = 200.0,
                 n_describe: int = 16, k_chol: tuple | None = None) -> tuple[Modes, tuple | None]:
    """The modes below ``omega_max_rad_s`` (and further converged ones of the subspace) by
    :func:`subspace_modes` from the structure's start basis (``Structure.mode_basis``), as
    :func:`modes_of` gives them (the same frequencies to 3e-8, tests/test_modes.py), without the
    full eigensolution; falls back to :func:`modes_of` (every mode) where the subspace does not
    hold them.
    Returns the modes and the Cholesky factor of ``k`` (None when K is singular or when it fell
    back), for a static solve with the same K. ``k_chol``: that factor when the caller has it
    (the static solution's)."""
    got = subspace_modes(k, structure.m, structure.mode_basis, omega_max_rad_s, k_chol=k_chol)
    if got is None:
        return modes_of(structure, k, c, n_describe, refine_below_rad_s=omega_max_rad_s), None
    lam, phi, chol = got
    return _modes(structure, k, c, lam, phi, n_describe), chol


# A mode's quotient phi^T K phi is re-evaluated in extended precision where it is below this
# fraction f of sum |K_ij phi_i phi_j|. Evaluated in double, the frequency's rounding was
# measured at 0.006 to 0.12 eps / f (the weathervane mode from 0.3 to 45 m/s; 1.6e-7 at
# f = 3e-11), so below 1e-8 it would pass 2.6e-9; above, the long double's cost (about 0.05 ms a
# mode) buys nothing the loads could show. In practice: the weathervane mode in light to
# moderate wind.
CANCEL_TOL = 1e-8


def term_sizes(k: Array, phi: Array) -> Array:
    """sum_ij |K_ij phi_i phi_j| (r,) of each column of ``phi`` (n, r): the size of the terms
    whose sum is its quotient's numerator phi^T K phi, in one product."""
    a = np.abs(phi)
    return np.einsum("ij,ij->j", a, np.abs(k) @ a)


def sharpen_quotients(k: Array, m: Array, lam: Array, phi: Array, sizes: Array | None = None,
                      pattern: NDArray[np.intp] | None = None) -> Array:
    """The eigenvalues ``lam`` (r,) rad^2/s^2 of the mass-normalised ``phi`` (n, r), with those
    whose Rayleigh quotient phi^T K phi / phi^T M phi cancels (below ``CANCEL_TOL`` of the sum
    of its terms' sizes) recomputed with numpy's long double. The quotient's error is second
    order in the shape's but first order in the rounding of its sum: in light wind the
    weathervane mode's omega^2 is 3e-11 of the sum, and double evaluation left 1.6e-7 on its
    frequency (tests/test_modes.py checks it to 1e-8 against inverse iteration in long double).
    ``sizes``: :func:`term_sizes` of ``phi`` when the caller has them; ``pattern``: ascending
    flat indices that hold every nonzero of ``k`` (:attr:`Structure.stiffness_pattern`), used
    when ``k`` has none outside them (the sum over it then adds only exact zeros besides K's
    own terms, in their order: the same bits)."""
    if sizes is None:
        sizes = term_sizes(k, phi)
    sel = np.flatnonzero(np.abs(lam) < CANCEL_TOL * sizes)
    if sel.size == 0:
        return lam
    # the sum over K's nonzeros only (a banded element matrix: about a sixteenth of its entries)
    flat = k.ravel()
    if pattern is not None and np.count_nonzero(flat[pattern]) == np.count_nonzero(flat):
        idx = pattern
    else:
        idx = np.flatnonzero(flat)
    r, c = np.divmod(idx, k.shape[1])
    kv = k.ravel()[idx].astype(np.longdouble)
    out = lam.copy()
    for j in sel:
        x = phi[:, j]
        xl = x.astype(np.longdouble)
        out[j] = float(np.dot(kv * np.take(xl, r), np.take(xl, c)) / (x @ (m @ x)))  # mass: no cancellation
    return out


def _modes(structure: Structure, k: Array, c: Array, lam: Array, phi: Array, n_describe: int) -> Modes:
    """:class:`Modes` from eigenpairs (``lam`` (r,) rad^2/s^2, ``phi`` (n, r) mass-normalised):
    the cancelling quotients sharpened (:func:`sharpen_quotients`), the rigid ones found, the
    lowest ``n_describe`` described, the damping ``c`` projected."""
    sizes = term_sizes(k, phi)
    lam = sharpen_quotients(k, structure.m, lam, phi, sizes, structure.stiffness_pattern)
    rigid = check_constrained(structure, lam, phi, k, sizes)
    omega = np.sqrt(np.clip(lam, 0.0, None))
    omega[rigid] = 0.0
    desc = tuple(describe_mode(structure, phi[:, i], bool(rigid[i])) if i < n_describe else ""
                 for i in range(phi.shape[1]))
    return with_damping(Modes(omega, phi, np.zeros_like(omega), np.zeros((0, 0)), desc, rigid), c)


def modes_of(structure: Structure, k: Array, c: Array, n_describe: int = 16,
             refine_below_rad_s: float | None = 200.0, driver: EigenDriver = "gvd") -> Modes:
    """Modes of the system with stiffness ``k`` and damping ``c`` (both (n, n), free coords).
    The lowest ``n_describe`` modes get a description, the others an empty string. Modes below
    ``refine_below_rad_s`` are refined (see :func:`refine_low_modes`).

    Raises :class:`UnconstrainedError` when a zero-frequency mode is not the rigid rotation
    about the bearing axis, and :class:`ModelError` when a mode has negative stiffness."""
    lam, phi = solve_modes(k, structure.m, driver)
    if refine_below_rad_s is not None:
        count = int(np.count_nonzero(lam < refine_below_rad_s**2))
        lam, phi = refine_low_modes(k, structure.m, lam, phi, count)
    return _modes(structure, k, c, lam, phi, n_describe)


def with_damping(modes: Modes, c: Array) -> Modes:
    """The same modes with modal damping Phi^T C Phi and ratios recomputed for damping ``c``."""
    return _with_modal_damping(modes, modes.shapes.T @ c @ modes.shapes)


def with_added_damper(modes: Modes, c_add: float, vector: Array) -> Modes:
    """The same modes with a damper ``c_add`` added along ``vector`` (n,) (C + c b b^T, the
    bearing's linearised friction): Phi^T C Phi grows by the rank-one c (Phi^T b)(Phi^T b)^T,
    which costs a matrix-vector product instead of :func:`with_damping`'s two matrix products."""
    pb = modes.shapes.T @ vector
    return _with_modal_damping(modes, modes.modal_damping + c_add * np.outer(pb, pb))


def _with_modal_damping(modes: Modes, cm: Array) -> Modes:
    """``modes`` with modal damping ``cm`` (m, m) and ratios zeta_i = cm_ii / (2 omega_i)."""
    om = modes.omega_rad_s
    with np.errstate(divide="ignore", invalid="ignore"):
        zeta = np.where(modes.rigid, np.nan, np.diag(cm) / (2.0 * np.where(modes.rigid, 1.0, om)))
    return Modes(om, modes.shapes, zeta, cm, modes.descriptions, modes.rigid)


def energy_shares(structure: Structure, phi: Array) -> dict[str, float]:
    """Where a mode's energy sits, as fractions: ``weathervane`` (kinetic energy in the rigid
    rotation about the bearing), hull kinetic energy by motion about the centre of buoyancy
    (``axial``, ``lateral``, ``vertical``, ``roll``, ``pitch``, ``yaw``) and, for the rest of the
    kinetic energy, the beams' strain energy by group and kind (``<group> bend``,
    ``<group> twist``, ``<group> axial``). Beams of group 'nose' (the hull's interface to the
    mast) share the strain energy but get no category: their deformation is the hull's motion."""
    m = structure.m
    total_ke = float(phi @ m @ phi)
    shares: dict[str, float] = {}
    r = structure.rigid_yaw
    rn = float(r @ m @ r)
    shares["weathervane"] = float((phi @ m @ r) ** 2 / (rn * total_ke)) if rn > 0 else 0.0
    h = structure.hull_master_q @ phi
    m6 = structure.hull_mass_6
    hull_ke = float(h @ m6 @ h) / total_ke if m6.any() else 0.0
    if m6.any():
        off = structure.hull_cb_offset_m
        link = rigid_link(off)
        inv = np.linalg.inv(link)
        h_cb = link @ h
        m_cb = inv.T @ m6 @ inv
        parts = np.array([m_cb[i, i] * h_cb[i] ** 2 for i in range(6)])
        if parts.sum() > 0:
            parts = parts / parts.sum() * hull_ke
        for name, val in zip(("axial", "lateral", "vertical", "roll", "pitch", "yaw"), parts, strict=True):
            shares[name] = float(val)
    rest = max(0.0, 1.0 - hull_ke)
    se: dict[str, float] = {}
    for group, tte, blocks in structure.beam_energy_blocks:
        ul = tte @ phi
        for kind, idx, sub in blocks:
            u = ul[idx]
            se[f"{group} {kind}"] = se.get(f"{group} {kind}", 0.0) + 0.5 * float(u @ sub @ u)
    total_se = sum(se.values())
    if total_se > 0:
        interface = {f"{b.group or b.id} {kind}" for b in structure.spec.beams if b.group == "nose"
                     for kind in ("axial", "twist", "bend")}
        for key, val in se.items():
            if key not in interface:  # the nose's deformation is the hull's motion, told above
                shares[key] = rest * val / total_se
    return shares


def description_shares(structure: Structure, phi: Array) -> dict[str, float]:
    """The categories :func:`describe_mode` ranks, with their shares of the mode's energy:
    ``weathervane``; the hull's ``axial``, ``pitch`` (heave and pitch), ``lateral`` or ``yaw``
    (sway and yaw together, named by the larger) and ``roll``; and every mooring-structure
    share such as ``boom bend`` (see :func:`energy_shares`)."""
    shares = energy_shares(structure, phi)
    cats: dict[str, float] = {"weathervane": shares.get("weathervane", 0.0)}
    if "axial" in shares:
        cats["axial"] = shares["axial"]
        cats["pitch"] = shares["vertical"] + shares["pitch"]
        lat = shares["lateral"] + shares["yaw"]
        cats["lateral" if shares["lateral"] >= shares["yaw"] else "yaw"] = lat
        cats["roll"] = shares["roll"]
    for key, val in shares.items():
        if " " in key:
            cats[key] = val
    return cats


def describe_mode(structure: Structure, phi: Array, rigid: bool = False) -> str:
    """A short description in the paper's vocabulary (Table 2): 'Weathervane' when most kinetic
    energy is the rigid rotation about the bearing; else the largest share: hull 'Axial', 'Pitch'
    (heave and pitch), 'Lateral' or 'Yaw' (sway and yaw, by the larger), 'Roll'; or a mooring
    structure share such as 'Boom bend'; a second share of at least 30 % is joined with '&'."""
    return describe_shares(description_shares(structure, phi), rigid)


def describe_shares(cats: dict[str, float], rigid: bool = False) -> str:
    """The description :func:`describe_mode` gives a mode whose :func:`description_shares` are
    ``cats`` (see there)."""
    cats = dict(cats)
    if rigid or cats.pop("weathervane") > 0.5:
        return "Weathervane"
    ranked = sorted(cats.items(), key=lambda kv: -kv[1])
    words = ranked[0][0]
    if len(ranked) > 1 and ranked[1][1] >= 0.3:
        words += " & " + ranked[1][0]
    return words[0].upper() + words[1:]
