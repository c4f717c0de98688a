"""Spectral moments and the statistics derived from them.

Defined once: for a one-sided spectrum S(w) over angular frequency w (rad/s),
m_k = integral_0^inf w^k S(w) dw, so m0 = variance, m2 = variance of the derivative (per s^2).
Integrals use Simpson's rule on the (non-uniform) grid (the weights of
``scipy.integrate.simpson``, computed once per grid: a 1e-6 relative error on a single resonance
with ~30 points across it, where the trapezoidal rule gives 1e-3) plus the flat part below the
grid's first point, S(w_0) w_0^(k+1)/(k+1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def rice_rate_hz(m0, m2) -> Array:
    """Rice's (1944) mean rate of up-crossings of the mean level, nu0 = sqrt(m2/m0)/(2 pi), in Hz;
    0 where m0 <= 0 (no fluctuation). m0 in y^2, m2 in y^2/s^2 (one-sided over rad/s); arrays
    broadcast, element-wise. The one definition: the moments, the exceedance probabilities and
    the pipeline's peak factors all call it."""
    m0, m2 = np.asarray(m0, float), np.asarray(m2, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(m0 > 0, np.sqrt(m2 / m0) / (2.0 * math.pi), 0.0)


def vanmarcke_q(m0, m1, m2) -> Array:
    """Vanmarcke's (1972) bandwidth q = sqrt(1 - m1^2/(m0 m2)), 0 narrow-band, 1 broad; 1 where
    m0 m2 <= 0 (no fluctuation or no rate: nothing to clump, counted broad, which leaves the
    exceedance rates Poisson's). Arrays broadcast, element-wise; the one definition."""
    m0, m1, m2 = np.asarray(m0, float), np.asarray(m1, float), np.asarray(m2, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(m0 * m2 > 0, m1 * m1 / (m0 * m2), 0.0)
    return np.sqrt(np.clip(1.0 - r, 0.0, 1.0))


@dataclass(frozen=True)
class SpectralMoments:
    """Moments of one or many spectra; each field has the spectra's leading shape.
    Units: m0 [y^2], m1 [y^2/s], m2 [y^2/s^2], m4 [y^2/s^4] for an output y."""

    m0: Array
    m1: Array
    m2: Array
    m4: Array

    @property
    def rms(self) -> Array:
        """Standard deviation sqrt(m0), the paper's RMS (Eq. 6)."""
        return np.sqrt(self.m0)

    @property
    def upcrossing_rate_hz(self) -> Array:
        """Rice's mean rate of up-crossings of the mean level (:func:`rice_rate_hz`), in Hz."""
        return rice_rate_hz(self.m0, self.m2)

    @property
    def bandwidth_epsilon(self) -> Array:
        """Cartwright and Longuet-Higgins' epsilon = sqrt(1 - m2^2/(m0 m4)), 0 narrow, 1 broad."""
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(self.m0 * self.m4 > 0, self.m2**2 / (self.m0 * self.m4), 1.0)
        return np.sqrt(np.clip(1.0 - r, 0.0, 1.0))

    @property
    def vanmarcke_q(self) -> Array:
        """Vanmarcke's bandwidth (:func:`vanmarcke_q`), 0 narrow, 1 broad."""
        return vanmarcke_q(self.m0, self.m1, self.m2)


def quadrature_weights(omega_rad_s: Array) -> Array:
    """Weights q (n_w,) with sum(q * f) equal to ``scipy.integrate.simpson(f, x=omega)`` plus
    the flat part below the first point, f(w_0) w_0, so that every moment of every spectrum is
    one matrix product. Composite Simpson on consecutive pairs of unequal intervals; with an odd
    number of intervals the last one takes Cartwright's correction, as scipy does (tested equal
    to scipy to rounding)."""
    x = np.asarray(omega_rad_s, float)
    n = x.size
    q = np.zeros(n)
    if n == 1:
        q[0] = x[0]
        return q
    if n == 2:
        q += 0.5 * (x[1] - x[0])
        q[0] += x[0]
        return q
    h = np.diff(x)
    last = n - 1 if (n - 1) % 2 == 0 else n - 2  # points 0..last are covered by pairs
    h0 = h[0:last:2]
    h1 = h[1:last:2]
    hs = h0 + h1
    # each a strided slice of distinct points: the additions of np.add.at, in its order
    q[0:last:2] += hs / 6.0 * (2.0 - h1 / h0)
    q[1:last:2] += hs**3 / (6.0 * h0 * h1)
    q[2:last + 1:2] += hs / 6.0 * (2.0 - h0 / h1)
    if last == n - 2:  # one interval left: Cartwright's correction (scipy.integrate.simpson)
        a, b = h[-2], h[-1]
        q[-1] += (2 * b * b + 3 * a * b) / (6 * (a + b))
        q[-2] += (b * b + 3 * a * b) / (6 * a)
        q[-3] -= b**3 / (6 * a * (a + b))
    q[0] += x[0]
    return q


def integrate(values: Array, omega_rad_s: Array, weights: Array | None = None) -> Array:
    """Integral over 0..inf of one-sided ``values`` (..., n_w) on the grid ``omega_rad_s``:
    Simpson's rule over the grid plus the flat part below its first point (``weights`` from
    :func:`quadrature_weights`, if already computed)."""
    q = quadrature_weights(omega_rad_s) if weights is None else weights
    return np.asarray(values, float) @ q


def spectral_moments(spectra: Array, omega_rad_s: Array, weights: Array | None = None) -> SpectralMoments:
    """m0, m1, m2, m4 of one-sided ``spectra`` (..., n_w) per rad/s on ``omega_rad_s`` (n_w,).
    Below the first grid point the spectrum is taken flat: that part adds S(w_0) w_0^(k+1)/(k+1)."""
    s = np.asarray(spectra, float)
    powers, low = moment_powers(np.asarray(omega_rad_s, float), weights)
    mom = s @ powers
    mom = mom + s[..., :1] * low
    return SpectralMoments(mom[..., 0], mom[..., 1], mom[..., 2], mom[..., 3])


def moment_powers(omega_rad_s: Array, weights: Array | None = None) -> tuple[Array, Array]:
    """What makes m0, m1, m2, m4 linear in a spectrum S (n_w,) on ``omega_rad_s`` (n_w,) rad/s:
    m_k = S @ powers[:, k] + S[0] low[k], ``powers`` (n_w, 4) = w^k times Simpson's weights on the
    grid (``weights`` from :func:`quadrature_weights`, if already computed), ``low`` (4,) = w_0^(k+1)
    / (k+1), the flat part below the grid's first point with its exact power of w_0."""
    w = omega_rad_s
    q_grid = (quadrature_weights(w) if weights is None else weights).copy()
    q_grid[0] -= w[0]  # the flat part is ``low``'s, with its exact power of w_0
    powers = np.column_stack([w**k * q_grid for k in (0, 1, 2, 4)])  # (n_w, 4)
    return powers, np.array([w[0] ** (k + 1) / (k + 1) for k in (0, 1, 2, 4)])
