"""Frequency response of the linear system M u'' + C u' + K u = f (the paper's Eq. 1).

Every function returns the complex frequency response H (n_w, n_out, n_in) from the columns of
an input matrix P (n, n_in) of nodal loads to the rows of an output matrix Q (n_out, n) of
linear output combinations (displacement based), at angular frequencies ``omega_rad_s`` (rad/s,
all > 0). Convention: u(t) = Re(U e^{i w t}), so H = Q (K - w^2 M + i w C)^-1 P (Eq. 4).

Methods:
- :func:`direct_frf`: the direct solve per frequency, the reference.
- :func:`uncoupled_modal_frf`: the paper's uncoupled modal method, diagonal modal damping.
- :func:`coupled_modal_frf`: the full modal damping matrix, solved per frequency.
- :func:`complex_modal_frf`: the same coupled modal system diagonalised once in state space
  (complex modes), then summed per frequency: equal to the coupled method, much faster.
Modal methods may be truncated; ``residual`` (n_out, n_in) adds the static contribution of the
omitted modes (static correction), so that the response at w -> 0 is the static flexibility.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from moorwatch.model import dense

Array = NDArray[np.float64]
CArray = NDArray[np.complex128]


def frequency_grid(omega_modes_rad_s: Array, zeta_modes: Array, omega_min_rad_s: float = 1e-3,
                   omega_max_rad_s: float = 200.0, n_base: int = 240, n_peak: int = 41,
                   span: float = 12.0) -> Array:
    """A sorted grid (rad/s) over [omega_min, omega_max] that resolves every modal peak and
    whose spacing changes smoothly from point to point, so that Simpson's rule on it
    (:func:`moorwatch.model.moments.quadrature_weights`) keeps its order.

    The points are equally spaced in N(w), the integral of a point density (points per rad/s)

        rho(w) = (n_base - 1) / (w ln(omega_max / omega_min))
                 + sum_i k_i [ (b_i^2 + (w - w_i)^2)^-1/2 - (R_i^2 + (w - w_i)^2)^-1/2 ],

    a log-spaced base of about ``n_base`` points plus, around each peak w_i below omega_max
    (``omega_modes_rad_s``, with ``zeta_modes`` its relative half-width: a mode's frequency and
    damping ratio, or a pole's from :func:`pole_peaks`; b_i = max(zeta_i, 1e-7) w_i, capped at
    w_i, its half-power half-width), the density of ``n_peak`` points spread sinh-wise over
    +-R_i = +-max(``span`` b_i, 5 % of w_i): spacing about b_i / k_i at the peak, k_i =
    (n_peak - 1) / (2 asinh(R_i / b_i)), falling off beyond R_i as |w - w_i|^-3. Near peaks add
    their densities. Peaks at zero frequency add nothing. With no peaks the grid is
    ``n_base`` log-spaced points.

    Why not the union of a log grid and a cluster per mode: where the two interleave, adjacent
    intervals differed up to 160 times and Simpson's weights turned negative: on a lightly damped
    model, 0.17 % of an RMS (docs/model.md, step 7).
    """
    w = np.asarray(omega_modes_rad_s, float)
    z = np.asarray(zeta_modes, float)
    sel = (w > 0) & (w < omega_max_rad_s)
    w, z = w[sel], z[sel]
    b = np.maximum(np.minimum(np.where(np.isfinite(z), z, 1.0), 1.0), 1e-7) * w
    reach = np.maximum(span * b, 0.05 * w)
    a = np.arcsinh(reach / b)
    k = (n_peak - 1) / (2.0 * a)
    # the auxiliary points on which N(w) is integrated: a log grid and a sinh cluster per peak
    # (each feature of rho resolved), merged where closer than a relative 1e-9
    base = _log_grid(omega_min_rad_s, omega_max_rad_s, n_base)
    pts = w[:, None] + b[:, None] * np.sinh(a[:, None] * _unit_steps(n_peak))  # (peaks, n_peak)
    x = np.sort(np.concatenate([base, pts[(pts > omega_min_rad_s) & (pts < omega_max_rad_s)],
                                [omega_min_rad_s, omega_max_rad_s]]))
    x = x[np.concatenate([[True], np.diff(x) > 1e-9 * x[1:]])]
    # N(x): the base's part exactly, the peaks' by trapezoids on the auxiliary points
    n_of_x = (n_base - 1) * np.log(x / omega_min_rad_s) / np.log(omega_max_rad_s / omega_min_rad_s)
    if w.size:
        # (2, n_aux, peaks): d^2 + b^2 and d^2 + R^2, then each density term in place, in one
        # call per operation (np.divide(1, t): numpy's reciprocal is not vectorised, twice the time)
        t = np.empty((2, x.size, w.size))
        np.subtract.outer(x, w, out=t[1])
        np.square(t[1], out=t[1])
        np.add(t[1], b * b, out=t[0])
        t[1] += reach * reach
        np.sqrt(t, out=t)
        np.divide(1.0, t, out=t)
        rho = t[0] @ k - t[1] @ k
        n_of_x[1:] += np.cumsum(0.5 * (rho[1:] + rho[:-1]) * np.diff(x))
    n = max(int(np.ceil(n_of_x[-1] - 1e-9)), 2)
    grid = np.interp(np.linspace(0.0, n_of_x[-1], n + 1), n_of_x, x)
    grid[[0, -1]] = omega_min_rad_s, omega_max_rad_s  # the ends exact
    return grid


@functools.lru_cache(maxsize=16)
def _unit_steps(n: int) -> Array:
    """``np.linspace(-1, 1, n)`` (read-only: shared between calls)."""
    g = np.linspace(-1.0, 1.0, n)
    g.flags.writeable = False
    return g


@functools.lru_cache(maxsize=16)
def _log_grid(lo: float, hi: float, n: int) -> Array:
    """``n`` log-spaced points from ``lo`` to ``hi`` (read-only: shared between calls)."""
    g = np.exp(np.linspace(math.log(lo), math.log(hi), n))
    g.flags.writeable = False
    return g


def direct_frf(k: Array, m: Array, c: Array, p: Array, q: Array, omega_rad_s: Array,
               chunk: int = 64, refine: int = 1) -> CArray:
    """Direct solve of (K - w^2 M + i w C) U = P per frequency; H = Q U. Shapes: K, M, C (n, n);
    P (n, n_in); Q (n_out, n); result (n_w, n_out, n_in). ``refine`` steps of iterative
    refinement with residuals in extended precision (numpy's longdouble) recover the digits
    that the dynamic stiffness's conditioning costs."""
    w = np.asarray(omega_rad_s, float)
    out = np.empty((w.size, q.shape[0], p.shape[1]), complex)
    # symmetric diagonal scaling S D S by about 1/sqrt(K_ii): stiff and soft DOFs side by side.
    # Powers of two, so that the scaled matrices are exactly the given ones scaled: refinement
    # then converges to the solution of the problem as given, not of a rounded copy
    d = np.diag(k)
    sc = np.where(d > 0, np.exp2(np.round(-0.5 * np.log2(np.where(d > 0, d, 1.0)))), 1.0)
    ks, ms, cs = (sc[:, None] * a * sc[None, :] for a in (k, m, c))
    kc, mc, cc = (np.asarray(a, complex) for a in (ks, ms, cs))
    p = sc[:, None] * p
    q = q * sc[None, :]
    if refine:
        kl, ml, cl = (a.astype(np.longdouble) for a in (ks, ms, cs))
    for s in range(0, w.size, chunk):
        ww = w[s : s + chunk]
        dyn = kc[None] - (ww**2)[:, None, None] * mc[None] + 1j * ww[:, None, None] * cc[None]
        rhs = np.broadcast_to(p.astype(complex), (ww.size, *p.shape))
        lu = [scipy.linalg.lu_factor(d, check_finite=False) for d in dyn]
        u = np.stack([scipy.linalg.lu_solve(f, r, check_finite=False) for f, r in zip(lu, rhs, strict=True)])
        if refine:
            # the dynamic stiffness formed again in extended precision from the exact scaled
            # matrices (the double one is rounded: a residual against it would converge to its
            # solution, 5e-9 off on the default model's lateral paths)
            wl = ww.astype(np.longdouble)
            dyn_l = (kl[None] - (wl**2)[:, None, None] * ml[None]).astype(np.clongdouble) + \
                1j * (wl[:, None, None] * cl[None])
            rhs_l = rhs.astype(np.clongdouble)
        for _ in range(refine):
            # mixed-precision refinement: the residual in extended precision, the correction in
            # double; the forward error drops from cond(D) eps (1e-8 here) toward eps
            resid = (rhs_l - dyn_l @ u.astype(np.clongdouble)).astype(complex)
            u = u + np.stack([scipy.linalg.lu_solve(f, r, check_finite=False) for f, r in zip(lu, resid, strict=True)])
        out[s : s + chunk] = q @ u
    return out


def _modal_io(phi: Array, p: Array, q: Array) -> tuple[Array, Array]:
    return q @ phi, phi.T @ p  # (n_out, m), (m, n_in)


def uncoupled_modal_frf(omega_n: Array, modal_damping: Array, phi: Array, p: Array, q: Array,
                        omega_rad_s: Array, residual: Array | None = None) -> CArray:
    """The paper's uncoupled modal method: each mode a single-DOF system
    h_j = 1/(w_j^2 - w^2 + i w c_jj), c_jj = 2 zeta_j w_j the diagonal of Phi^T C Phi;
    H = sum_j (Q phi_j) h_j (phi_j^T P) (+ residual)."""
    qo, pi = _modal_io(phi, p, q)
    w = np.asarray(omega_rad_s, float)[:, None]
    h = 1.0 / (omega_n[None, :] ** 2 - w**2 + 1j * w * np.diag(modal_damping)[None, :])  # (n_w, m)
    g = (qo[:, :, None] * pi[None, :, :]).transpose(1, 0, 2).reshape(qo.shape[1], -1)  # (m, o*i)
    out = (h @ g).reshape(w.size, qo.shape[0], pi.shape[1])
    if residual is not None:
        out += residual[None]
    return out


def coupled_modal_frf(omega_n: Array, modal_damping: Array, phi: Array, p: Array, q: Array,
                      omega_rad_s: Array, residual: Array | None = None) -> CArray:
    """Coupled modal method: solve (Lambda - w^2 I + i w Phi^T C Phi) eta = Phi^T P per
    frequency (the full modal damping matrix); H = Q Phi eta (+ residual)."""
    qo, pi = _modal_io(phi, p, q)
    w = np.asarray(omega_rad_s, float)
    lam = np.diag(omega_n**2).astype(complex)
    eye = np.eye(omega_n.size)
    dyn = lam[None] - (w**2)[:, None, None] * eye[None] + 1j * w[:, None, None] * modal_damping[None]
    eta = np.linalg.solve(dyn, np.broadcast_to(pi.astype(complex), (w.size, *pi.shape)))
    out = qo @ eta
    if residual is not None:
        out += residual[None]
    return out


def complex_modes(omega_n: Array, modal_damping: Array) -> tuple[CArray, CArray]:
    """The complex modes of the coupled modal system: the eigenvalues mu (2m,) (1/s) of its
    first-order form A = [[0, I], [-Lambda, -Phi^T C Phi]] (``omega_n`` (m,) rad/s,
    ``modal_damping`` (m, m) 1/s), and the displacement halves Psi (m, K) of the eigenvectors
    of the poles :func:`complex_modal_frf` sums: one of each conjugate pair (the pole of positive
    imaginary part), then the real poles, each in LAPACK's order (:func:`summed_poles`). A pole
    mu = -s + i w_d puts a peak of half-width s (rad/s) at w_d in every response."""
    nm = omega_n.size
    a = np.zeros((2 * nm, 2 * nm))
    a[:nm, nm:] = np.eye(nm)
    a[nm:, :nm] = -np.diag(omega_n**2)
    a[nm:, nm:] = -modal_damping
    wr, wi, _, vr, info = scipy.linalg.lapack.dgeev(a, compute_vl=0)  # what numpy.linalg.eig calls, unwrapped
    if info != 0:
        raise np.linalg.LinAlgError(f"dgeev: info = {info} (the QR algorithm did not converge)")
    mu = wr + 1j * wi
    up, real = summed_poles(mu)
    # a conjugate pair's columns j, j + 1 hold Re v and Im v; only the displacement half is used
    psi = np.empty((nm, up.size + real.size), complex)
    psi.real[:, : up.size] = vr[:nm, up]
    psi.imag[:, : up.size] = vr[:nm, up + 1]
    psi.real[:, up.size :] = vr[:nm, real]
    psi.imag[:, up.size :] = 0.0
    return mu, psi


def summed_poles(mu: CArray) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The indices into ``mu`` of the poles :func:`complex_modal_frf` sums: those of positive
    imaginary part (one of each conjugate pair), and the real ones."""
    return np.flatnonzero(mu.imag > 0), np.flatnonzero(mu.imag == 0)


def pole_peaks(mu: CArray) -> tuple[Array, Array]:
    """Where the poles ``mu`` (1/s) put the response's peaks, as :func:`frequency_grid` takes
    them: (w_d (p,) rad/s, s / w_d (p,)) for each pole of positive imaginary part w_d, s = -Re mu
    its half-power half-width. Real poles (overdamped) put no peak, only a smooth knee."""
    up = mu[mu.imag > 0]
    return up.imag.copy(), -up.real / up.imag


def complex_modal_frf(omega_n: Array, modal_damping: Array, phi: Array, p: Array, q: Array,
                      omega_rad_s: Array, residual: Array | None = None,
                      modes: tuple[CArray, CArray] | None = None) -> CArray:
    """Coupled modal method by complex modes: the first-order form x' = A x + B f of the modal
    system, A = [[0, I], [-Lambda, -Phi^T C Phi]], is diagonalised once (A V = V diag(mu),
    :func:`complex_modes`' poles and displacement halves, or ``modes`` when the caller has
    them); then

        H(w) = sum_k g_k / (i w - mu_k)  (+ residual),  g_k = (Q Phi psi_k) (psi_k^T Phi^T P) / a_k,

    psi_k the displacement half of V's column k and a_k = psi_k^T (2 mu_k I + Phi^T C Phi)
    psi_k. Lambda and Phi^T C Phi are symmetric, so the left eigenvector of mu_k is
    [(mu_k I + Phi^T C Phi) psi_k; psi_k] and a_k its product with V's column: V^-1 B without
    a solve (Tisseur and Meerbergen, 'The quadratic eigenvalue problem', SIAM Review 2001,
    3.4). Equal to :func:`coupled_modal_frf` to rounding while no two poles nearly coincide.

    A is real, so its complex poles come in conjugate pairs with conjugate g_k, and each pair's
    two terms are one real-coefficient term over the pair's real quadratic,

        g/(i w - mu) + conj(g)/(i w - conj mu) = (2 Re(g) i w - 2 Re(g conj mu)) / d(w),
        d(w) = |mu|^2 - w^2 + 2 i w s,  s = -Re mu,

    (a real pole's g is real: g (-mu - i w) / (w^2 + mu^2)). So H is a real matrix of
    coefficients (n_out n_in, 2m) times a complex one of functions of w (2m, n_w), each
    function's 1/d formed in real arithmetic: one real product of half the complex one's
    operations. The residual (real) is one more column of coefficients, times the function 1.

    The result has the module's shape (n_w, n_out, n_in), with frequency the fastest-varying
    axis in memory (a transposed view): element-wise work over frequency, as the analysis
    does, then runs along contiguous memory."""
    qo, pi = _modal_io(phi, p, q)
    mu, psi = modes if modes is not None else complex_modes(omega_n, modal_damping)  # psi (m, K)
    up, real = summed_poles(mu)  # one pole of each conjugate pair, then the real ones: psi's columns
    sel = np.concatenate([up, real])
    a = 2.0 * mu[sel] * np.einsum("ij,ij->j", psi, psi) + np.einsum("ij,ij->j", psi, modal_damping @ psi)
    vin = (psi.T @ pi) / a[:, None]  # (K, n_in): V^-1 B by the left eigenvectors
    vout = qo @ psi  # (n_out, K)
    g = (vout[:, None, :] * vin.T[None, :, :]).reshape(-1, sel.size)  # (n_out n_in, K)
    nu, nr = up.size, real.size
    nk = 2 * nu + nr  # the functions of w, then a constant one for the residual
    mu_up, mu_re = mu[up], mu[real].real
    coef = np.empty((g.shape[0], nk + (residual is not None)))
    coef[:, :nu] = 2.0 * g[:, :nu].real  # times i w / d
    coef[:, nu : 2 * nu] = -2.0 * (g[:, :nu] * mu_up.conj()).real  # times 1 / d
    coef[:, 2 * nu : nk] = g[:, nu:].real  # times 1 / (i w - mu), a real pole
    w = np.asarray(omega_rad_s, float)
    fn = np.empty((coef.shape[1], w.size), complex)
    fv = fn.view(float)  # (K', 2 n_w): real and imaginary parts interleaved
    if residual is not None:  # its (real) columns times 1: added inside the product, not after
        coef[:, nk] = residual.reshape(-1)
        fv[nk, 0::2] = 1.0
        fv[nk, 1::2] = 0.0
    re = (mu_up.real**2 + mu_up.imag**2)[:, None] - w * w  # Re d (nu, n_w)
    im = (-2.0 * mu_up.real)[:, None] * w  # Im d
    den = re * re
    den += im * im
    np.divide(1.0, den, out=den)  # (not np.reciprocal: numpy does not vectorise it)
    re *= den  # Re(1/d) = Re d / |d|^2
    im *= den  # -Im(1/d)
    fv[nu : 2 * nu, 0::2] = re
    np.negative(im, out=fv[nu : 2 * nu, 1::2])
    np.multiply(im, w, out=fv[:nu, 0::2])  # i w / d = w (-Im(1/d)) + i w Re(1/d)
    np.multiply(re, w, out=fv[:nu, 1::2])
    if nr:
        dr = 1.0 / (w * w + (mu_re**2)[:, None])  # (nr, n_w)
        np.multiply(-mu_re[:, None], dr, out=fv[2 * nu : nk, 0::2])
        np.multiply(-w, dr, out=fv[2 * nu : nk, 1::2])
    out = (coef @ fv).view(complex).reshape(qo.shape[0], pi.shape[1], w.size)
    return out.transpose(2, 0, 1)


def static_residual(k: Array, phi: Array, omega_n: Array, p: Array, q: Array, k_chol: tuple | None = None) -> Array:
    """Static contribution of the modes left out of ``phi``: Q (K^-1 - sum_j phi_j phi_j^T /
    w_j^2) P, shape (n_out, n_in). ``k`` must be non-singular; ``k_chol`` its Cholesky factor
    (``scipy.linalg.cho_factor``) when one is at hand."""
    if k_chol is not None:
        full = q @ dense.cho_solve(k_chol, p)
    else:
        full = q @ scipy.linalg.solve(k, p, assume_a="sym", check_finite=False)
    kept = (q @ phi) @ ((phi.T @ p) / (omega_n**2)[:, None])
    return full - kept


def with_bearing_friction(h0: CArray, omega_rad_s: Array, c_eq: float, out_b: int, in_b: int) -> CArray:
    """Add a damper c_eq on one DOF (the bearing rotation) to a response H0 exactly, by the
    Sherman-Morrison formula. H0 must include that DOF as output row ``out_b`` and a unit load
    on it as input column ``in_b``:
    H = H0 - (i w c) H0[:, :, in_b] H0[out_b, :] / (1 + i w c H0[out_b, in_b])."""
    if c_eq == 0.0:
        return h0
    iwc = 1j * np.asarray(omega_rad_s, float) * c_eq
    col = h0[:, :, in_b] * (iwc / (1.0 + iwc * h0[:, out_b, in_b]))[:, None]  # (n_w, n_out): one product
    out = np.multiply(col[:, :, None], h0[:, out_b, None, :])
    return np.subtract(h0, out, out=out)  # into the product's array: one large temporary, not two


@dataclass(frozen=True)
class DamperSpectra:
    """The output spectra (Eq. 5) of H = H0 with a damper c on one DOF added
    (:func:`with_bearing_friction`), for any c, without forming H: with H_yi = H0_yi - d_y
    H0_bi, d_y = H0[y, in_b] i w c / (1 + i w c H0[b, in_b]),

        S_y = sum_i |H_yi|^2 S_i = A_y - 2 Re(d_y B_y) + |d_y|^2 D,

    A_y = sum_i |H0_yi|^2 S_i (the spectra without the damper), B_y = sum_i conj(H0_yi) H0_bi
    S_i and D = sum_i |H0_bi|^2 S_i, taken once from H0 (:func:`damper_spectra`); i runs over
    the inputs whose spectra are given, b is the damper's DOF as an output row. Each c then
    costs arrays of (n_out, n_w), not (n_w, n_out, n_in). Arrays over ``omega_rad_s`` (n_w,)
    rad/s; spectra in output units^2 per rad/s."""

    omega_rad_s: Array
    plain: Array  # A (n_out, n_w)
    cross: CArray  # B (n_out, n_w)
    damper_row: int  # b
    load_column: CArray  # H0[:, :, in_b].T (n_out, n_w): the response to a unit load on the damper's DOF
    damper_load: CArray  # H0[b, in_b] (n_w,)

    @property
    def damper(self) -> Array:
        """D (n_w,): the damper row's own spectrum without the damper (A's row b)."""
        return self.plain[self.damper_row]

    def spectra(self, c: float) -> Array:
        """S (n_out, n_w) with damper ``c`` (N m s/rad, or N s/m for a translation)."""
        if c == 0.0:
            return self.plain
        iwc = 1j * self.omega_rad_s * c
        d = self.load_column * (iwc / (1.0 + iwc * self.damper_load))
        dd = d.real**2 + d.imag**2
        dd *= self.damper
        x = d * self.cross
        dd -= 2.0 * x.real
        return np.add(self.plain, dd, out=dd)


def damper_spectra(h0: CArray, omega_rad_s: Array, input_spectra: Array, out_b: int, in_b: int) -> DamperSpectra:
    """:class:`DamperSpectra` of the response ``h0`` (n_w, n_out, n_in) to inputs of spectra
    ``input_spectra`` (n_s, n_w), uncorrelated, the first n_s columns of ``h0``; the damper's
    DOF is output row ``out_b`` and input column ``in_b`` (a unit load on it), as
    :func:`with_bearing_friction` takes them."""
    ns = input_spectra.shape[0]
    # over (n_out, n_in, n_w), frequency fastest: contiguous for complex_modal_frf's result
    hc = h0.transpose(1, 2, 0)
    hi = hc[:, :ns]
    mag = hi.real**2
    mag += hi.imag**2
    mag *= input_spectra
    x = hi.conj()
    x *= hc[out_b, :ns] * input_spectra
    return DamperSpectra(np.asarray(omega_rad_s, float), mag.sum(axis=1), x.sum(axis=1), out_b, hc[:, in_b],
                         hc[out_b, in_b])


def output_spectra(h: CArray, input_spectra: Array) -> Array:
    """Output spectra (n_out, n_w) for uncorrelated inputs: S_y = sum_i |H_yi|^2 S_i (Eq. 5).
    ``h`` (n_w, n_out, n_in), ``input_spectra`` (n_in, n_w)."""
    mag2 = np.abs(h)
    return np.einsum("woi,iw->ow", np.square(mag2, out=mag2), input_spectra)
