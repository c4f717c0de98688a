"""Probabilities of exceedance of a stationary Gaussian load process over an exposure time.

A load y(t) = mean + x(t), x zero-mean Gaussian with one-sided spectral moments m0, m1, m2
(w in rad/s, see :mod:`moorwatch.model.moments`); sigma = sqrt(m0). Levels are in the load's units;
times in s; rates in Hz (1/s). An upper limit is exceeded when y up-crosses it; a line goes
slack when its tension down-crosses zero (a lower limit). All probabilities lie in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
import scipy.special
from numpy.typing import NDArray

from moorwatch.model.errors import AnalysisInputError
from moorwatch.model.moments import rice_rate_hz, vanmarcke_q

Method = Literal["poisson", "vanmarcke"]
EULER_GAMMA = 0.5772156649015329
#: Exponent b of Vanmarcke's effective bandwidth q_e = q^b: his (1975) empirical 1.2. (On the
#: default model's spectra b = 1 is a few per cent closer for q 0.25 to 0.7, but 30 % off for a
#: lightly damped oscillator, q < 0.2, where 1.2 is within 10 %: tests/test_exceedance.py.)
BANDWIDTH_EXPONENT = 1.2


def _check(name: str, value: float, positive: bool = False) -> None:
    if not math.isfinite(value) or (value <= 0 if positive else value < 0):
        raise AnalysisInputError(f"{name} = {value!r}: expected a finite number {'> 0' if positive else '>= 0'}")


@dataclass(frozen=True)
class Process:
    """A Gaussian load: ``mean`` (the static value), spectral moments ``m0``, ``m1``, ``m2`` of
    its fluctuation (units^2, units^2/s, units^2/s^2, one-sided over rad/s)."""

    mean: float
    m0: float
    m1: float
    m2: float

    def __post_init__(self) -> None:
        if not math.isfinite(self.mean):
            raise AnalysisInputError(f"mean = {self.mean!r}: expected a finite number")
        for name in ("m0", "m1", "m2"):
            _check(name, getattr(self, name))

    @property
    def sigma(self) -> float:
        return math.sqrt(self.m0)

    @property
    def nu0_hz(self) -> float:
        """Rice's mean-level up-crossing rate (:func:`moorwatch.model.moments.rice_rate_hz`), Hz."""
        return float(rice_rate_hz(self.m0, self.m2))

    @property
    def vanmarcke_q(self) -> float:
        """Vanmarcke's bandwidth (:func:`moorwatch.model.moments.vanmarcke_q`), 0 narrow-band, 1 broad."""
        return float(vanmarcke_q(self.m0, self.m1, self.m2))


def _reduced_level(p: Process, level: float, upper: bool) -> float:
    """r = (level - mean)/sigma for an upper limit, (mean - level)/sigma for a lower one."""
    if p.m0 <= 0:
        return math.inf if (level > p.mean if upper else level < p.mean) else -math.inf
    return (level - p.mean) / p.sigma if upper else (p.mean - level) / p.sigma


def crossing_rate_hz(p: Process, level: float, upper: bool = True) -> float:
    """Rice's formula: the mean rate (Hz) of up-crossings of an upper ``level`` (or of
    down-crossings of a lower one), nu_a = nu0 exp(-r^2/2), r = |level - mean|/sigma."""
    r = _reduced_level(p, level, upper)
    if math.isinf(r):  # no fluctuation: no crossings
        return 0.0
    return p.nu0_hz * math.exp(-0.5 * r * r)  # Rice (1944), Eq. 3.3-11


def point_probabilities(mean, m0, level, upper: bool = True) -> NDArray[np.float64]:
    """Probability that a Gaussian load (``mean``, variance ``m0``; arrays that broadcast) is
    beyond ``level`` at a given instant: 1 - Phi(r), r = (level - mean)/sigma above an upper
    level, (mean - level)/sigma below a lower one; with no fluctuation (m0 = 0) 0 or 1 by
    which side the mean is on (1 when it is exactly at the level). Element-wise; the one
    definition (the pipeline's point-in-time probabilities and :func:`point_probability`).
    With level = 0 and upper=False this is the paper's slack-line probability from static/RMS."""
    mean, m0, level = np.asarray(mean, float), np.asarray(m0, float), np.asarray(level, float)
    live = m0 > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.sqrt(m0)
        if upper:
            r = np.where(live, (level - mean) / sigma, np.where(level > mean, np.inf, -np.inf))
        else:
            r = np.where(live, (mean - level) / sigma, np.where(level < mean, np.inf, -np.inf))
    return scipy.special.ndtr(-r)


def point_probabilities_both(mean, m0, level) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(above, below): :func:`point_probabilities` of ``level`` as an upper and as a lower
    level, to the bit, from one reduced level: below's r is above's negated (a - b and b - a,
    and their quotients by sigma, are exact negatives in IEEE arithmetic) but where there is
    no fluctuation and the mean is at the level (or NaN), where both are -inf."""
    mean, m0, level = np.asarray(mean, float), np.asarray(m0, float), np.asarray(level, float)
    live = m0 > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        above_mean, below_mean = level > mean, level < mean
        r = np.where(live, (level - mean) / np.sqrt(m0), np.where(above_mean, np.inf, -np.inf))
        r_low = np.where(live | above_mean | below_mean, -r, -np.inf)
    return scipy.special.ndtr(-r), scipy.special.ndtr(-r_low)


def point_probability(p: Process, level: float, upper: bool = True) -> float:
    """:func:`point_probabilities` of one process."""
    return float(point_probabilities(p.mean, p.m0, level, upper))


def _exposure_and_method(exposure_s, method: Method) -> np.ndarray:
    """The exposures as an array (s), checked finite and >= 0, and the method checked."""
    ex = np.asarray(exposure_s, float)
    if not (np.isfinite(ex).all() and (ex >= 0).all()):
        raise AnalysisInputError(f"exposure_s = {exposure_s!r}: expected finite numbers >= 0")
    if method not in ("poisson", "vanmarcke"):
        raise AnalysisInputError(f"method {method!r}: expected 'poisson' or 'vanmarcke'")
    return ex


def exceedance_probabilities(mean, m0, m1, m2, level, exposure_s, upper=True,
                             method: Method = "vanmarcke", survival: bool | Literal["both"] = False, *,
                             nu0_hz=None, q=None):
    """Vectorised :func:`exceedance_probability` over arrays (broadcast together) of means,
    moments, levels, exposures (s) and ``upper`` flags: one call for every output of a model,
    or of many sites. Element-wise only: an element's value does not depend on the others.
    ``survival``: 1 - P instead (no crossing), computed as Phi(r) exp(-eta T) so that it keeps
    its digits where P is within a few eps of 1; "both": (P, 1 - P) from one evaluation.
    ``nu0_hz``, ``q``: ``rice_rate_hz(m0, m2)`` and ``vanmarcke_q(m0, m1, m2)`` of the
    broadcast moments when the caller has them (several calls on the same moments)."""
    ex = _exposure_and_method(exposure_s, method)
    arrays = [np.asarray(a, float) for a in (mean, m0, m1, m2, level)]
    up = np.asarray(upper, bool)
    shape = np.broadcast_shapes(*(x.shape for x in arrays), up.shape)
    mean, m0, m1, m2, level = (x if x.shape == shape else np.broadcast_to(x, shape) for x in arrays)
    up = up if up.shape == shape else np.broadcast_to(up, shape)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        dist = np.where(up, level - mean, mean - level)
        r = dist / np.sqrt(m0)  # +-inf (or nan) where there is no fluctuation: handled last
        nu0 = rice_rate_hz(m0, m2) if nu0_hz is None else nu0_hz
        if method == "poisson":
            eta = nu0 * np.exp(-0.5 * r * r)  # Rice (1944)
        else:  # Vanmarcke (1975), single barrier, q_e = q^b, bounded by the mean-crossing rate
            q = vanmarcke_q(m0, m1, m2) if q is None else q
            eta = _single_barrier_rate(r, nu0, q**BANDWIDTH_EXPONENT)[0]
        # a level on the near side of the mean: the mean-crossing rate (see exceedance_probability)
        eta = np.where(r > 0, eta, nu0)
        t = -eta * ex
        p, q = _one_sided(scipy.special.ndtr(-r) if survival is not True else None, scipy.special.ndtr(r),
                          -np.expm1(t) if survival is not True else None, np.exp(t) if survival else None)
    if not (m0 > 0).all():  # no fluctuation somewhere: crossed only if already at or beyond the level
        p, q = _still(p, q, m0, ~(dist > 0))
    return _pick(p, q, survival)


#: sqrt(pi/2): Vanmarcke's x = sqrt(pi/2) q_e r, so that his clump factor is 1 - exp(-2 x)
_SQRT_HALF_PI = math.sqrt(0.5 * math.pi)


def _single_barrier_rate(r, nu0, qe) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Vanmarcke's (1975) single-barrier rate (Hz) at reduced levels ``r`` > 0 (arrays that
    broadcast with ``nu0`` Hz and ``qe`` = q^b), nu0 exp(-r^2/2) (1 - exp(-2 x)) / (1 -
    exp(-r^2/2)) with x = sqrt(pi/2) q_e r, bounded by nu0 (fmin: at r -> 0+ the ratio is 0/0,
    nan, and the bound applies); and x. Element-wise: the one definition, for the one- and the
    two-sided probabilities (2 x is the double sqrt(2 pi) q_e r to the bit, sqrt(2 pi) being
    exactly twice sqrt(pi/2) in floating point and scaling by 2 exact)."""
    half = 0.5 * r * r
    x = _SQRT_HALF_PI * qe * r
    return np.fmin(nu0 * np.exp(-half) * -np.expm1(-2.0 * x) / -np.expm1(-half), nu0), x


def _one_sided(below, above, grow, keep):
    """A single barrier's (P, 1 - P) from Phi(-r) (``below``), Phi(r) (``above``) and, each
    where wanted (else None), ``grow`` = 1 - exp(-eta T) and ``keep`` = exp(-eta T):
    1 - Phi(r) exp(-eta T) written as Phi(-r) + Phi(r) (1 - exp(-eta T)), so that a small
    probability keeps its digits (1 - (1 - p) rounds every p below 1.1e-16 to a multiple of it,
    and a band taken in probit space from such a p jumps from 1e-300 to 1)."""
    return (None if grow is None else below + above * grow), (None if keep is None else above * keep)


def _still(p, q, m0, beyond):
    """(P, 1 - P), each where wanted (else None), with a constant load's where there is no
    fluctuation (m0 <= 0): the level or band is crossed only if the load is already ``beyond``
    it (bool, broadcasting with m0), P 1 there and 0 elsewhere."""
    live = m0 > 0
    return (None if p is None else np.where(live, p, np.where(beyond, 1.0, 0.0)),
            None if q is None else np.where(live, q, np.where(beyond, 0.0, 1.0)))


def _two_barrier_rate(r_u, r_l, x_u, x_l, single_u, single_l, nu0, q):
    """The double-barrier rate (Hz) of :func:`two_sided_exceedance_probabilities` from each
    barrier's reduced level, x and single-barrier rate (:func:`_single_barrier_rate`): each
    single rate divided by 1 + exp(-x_b) s_b (1 - q)^2, the mean-crossing rate on the near side
    of the mean, the two added."""
    one = (1.0 - q) ** 2  # how much the up- and down-crossings share one envelope

    def rate(r, other, x, single):
        reach = one * np.exp(-0.5 * np.maximum(other * other - r * r, 0.0))
        return np.where(r > 0, single / (1.0 + np.exp(-x) * reach), nu0)

    return rate(r_u, r_l, x_u, single_u) + rate(r_l, r_u, x_l, single_l)


def _two_sided(r_u, r_l, tail_u, tail_l, cdf_u, cdf_l, grow, keep):
    """The band's (P, 1 - P) from the reduced levels, the tails beyond each barrier
    Phi(-r_u), Phi(-r_l), and (for 1 - P) Phi(r_u), Phi(r_l); ``grow`` = 1 - exp(-eta T) and
    ``keep`` = exp(-eta T) each where wanted (else None). 1 - A exp(-eta T) with A = 1 -
    outside, as outside + A (1 - exp(-eta T)): a small probability keeps its digits (see
    :func:`_one_sided`); 1 - P = A exp(-eta T) with A itself from the two tails where the
    mean is beyond a barrier (A small, no 1 - x)."""
    outside = np.clip(tail_u + tail_l, 0.0, 1.0)
    p = None if grow is None else outside + (1.0 - outside) * grow
    q = None
    if keep is not None:
        inside = np.where(r_u < 0, cdf_u - tail_l, np.where(r_l < 0, cdf_l - tail_u, 1.0 - outside))
        q = np.clip(inside, 0.0, 1.0) * keep
    return p, q


def _pick(p, q, survival):
    """P, 1 - P or both (``survival`` False, True, "both"), clipped to [0, 1]."""
    if survival == "both":
        return np.clip(p, 0.0, 1.0), np.clip(q, 0.0, 1.0)
    return np.clip(q if survival else p, 0.0, 1.0)


def two_sided_exceedance_probabilities(mean, m0, m1, m2, upper_level, lower_level, exposure_s,
                                       method: Method = "vanmarcke", survival: bool | Literal["both"] = False, *,
                                       nu0_hz=None, q=None):
    """Probability that the load leaves the band [``lower_level``, ``upper_level``] at least once
    within ``exposure_s`` (s): an overload of |load| beyond a limit is the band [-limit, limit].
    Arrays broadcast together, element-wise only (as :func:`exceedance_probabilities`).

    With r_u = (upper - mean)/sigma and r_l = (mean - lower)/sigma, P = 1 - A exp(-eta T), A =
    Phi(r_u) + Phi(r_l) - 1 the probability of starting inside the band. 'poisson': eta = nu0
    (exp(-r_u^2/2) + exp(-r_l^2/2)), Rice's rates of the two barriers added. 'vanmarcke': each
    barrier's single-barrier rate eta_b (see :func:`exceedance_probability`, with x_b =
    sqrt(pi/2) q_e r_b, q_e = q^b (:data:`BANDWIDTH_EXPONENT`), so that its clump factor is
    1 - exp(-2 x_b)) divided by 1 + exp(-x_b) s_b (1 - q)^2. Here s_b =
    exp(-max(0, r_o^2 - r_b^2)/2) is the chance that an envelope excursion beyond barrier b also
    reaches the other barrier o (a Rayleigh envelope's tail ratio), and (1 - q)^2 how much a
    process is one envelope: for a narrow-band process (q -> 0) and a symmetric band (s_b = 1)
    this is exactly Vanmarcke's (1975) double-barrier rate 2 nu0 exp(-r^2/2)
    (1 - exp(-sqrt(pi/2) q_e r)) / (1 - exp(-r^2/2)); for a band whose far side is out of reach
    (s_b -> 0), or a broad-band process whose up- and down-crossings come from different
    excursions (q -> 1), it is the two single-barrier rates added. (Vanmarcke's form alone was
    11 to 23 % low at 3.5 to 4 sigma for the default model's loads of q 0.35 to 0.5, against a
    Monte Carlo; with the (1 - q)^2 within 10 % or three standard errors.) The union bound (the
    two one-sided probabilities added) counts each clump of a narrow-band process twice: for
    line_2 at +-3.5 sigma over 600 s it gave 0.86 against 0.65 by Monte Carlo
    (tests/test_exceedance_monte_carlo.py). ``survival``: 1 - P instead (the band never left),
    A exp(-eta T), which keeps its digits where P is within a few eps of 1; "both": (P, 1 - P)
    from one evaluation. ``nu0_hz``, ``q``: as :func:`exceedance_probabilities` takes them."""
    ex = _exposure_and_method(exposure_s, method)
    mean, m0, m1, m2, hi, lo = np.broadcast_arrays(*(np.asarray(a, float) for a in
                                                     (mean, m0, m1, m2, upper_level, lower_level)))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        sigma = np.sqrt(m0)
        r_u, r_l = (hi - mean) / sigma, (mean - lo) / sigma
        nu0 = rice_rate_hz(m0, m2) if nu0_hz is None else nu0_hz  # Rice's mean-crossing rate, Hz
        if method == "poisson":
            eta = nu0 * (np.exp(-0.5 * r_u * r_u) + np.exp(-0.5 * r_l * r_l))
        else:
            q = vanmarcke_q(m0, m1, m2) if q is None else q
            qe = q**BANDWIDTH_EXPONENT
            (single_u, x_u), (single_l, x_l) = _single_barrier_rate(r_u, nu0, qe), _single_barrier_rate(r_l, nu0, qe)
            eta = _two_barrier_rate(r_u, r_l, x_u, x_l, single_u, single_l, nu0, q)
        tail_u, tail_l = scipy.special.ndtr(-r_u), scipy.special.ndtr(-r_l)  # beyond each barrier
        t = -eta * ex
        cdf_u, cdf_l = (scipy.special.ndtr(r_u), scipy.special.ndtr(r_l)) if survival else (None, None)
        p, q = _two_sided(r_u, r_l, tail_u, tail_l, cdf_u, cdf_l, -np.expm1(t) if survival is not True else None,
                          np.exp(t) if survival else None)
    if not (m0 > 0).all():  # no fluctuation somewhere: left only if already outside the band
        p, q = _still(p, q, m0, ~((mean < hi) & (mean > lo)))
    return _pick(p, q, survival)


class LimitProbabilities(NamedTuple):
    """:func:`limit_and_slack_probabilities`'s arrays, each of the broadcast shape."""

    #: |load| beyond the limit at least once within the exposure (two-sided), and 1 - that
    over: NDArray[np.float64]
    not_over: NDArray[np.float64]
    #: the load below zero at least once within the exposure (a line's slack), and 1 - that
    slack: NDArray[np.float64]
    not_slack: NDArray[np.float64]
    #: point-in-time: beyond +limit, below +limit, beyond -limit (above it), below -limit,
    #: above zero and below zero
    above_limit: NDArray[np.float64]
    below_limit: NDArray[np.float64]
    above_minus_limit: NDArray[np.float64]
    below_minus_limit: NDArray[np.float64]
    above_zero: NDArray[np.float64]
    below_zero: NDArray[np.float64]


def limit_and_slack_probabilities(mean, m0, m1, m2, limit, exposure_s, *, nu0_hz=None, q=None) -> LimitProbabilities:
    """Every probability a load with a limit (|load| <= ``limit``) and a floor (a line's tension
    >= 0) is published with, from one evaluation ('vanmarcke'): what
    ``two_sided_exceedance_probabilities(mean, m0, m1, m2, limit, -limit, exposure_s,
    survival="both")``, ``exceedance_probabilities(mean, m0, m1, m2, 0.0, exposure_s, False,
    survival="both")`` and ``point_probabilities_both(mean, m0, level)`` at the levels limit,
    -limit and 0 give, to the bit (tests/test_exceedance.py), with the three barriers' reduced
    levels through each function once. Arrays broadcast together (``limit`` >= 0 in the load's
    units, ``exposure_s`` s), element-wise only; ``nu0_hz``, ``q`` as
    :func:`exceedance_probabilities` takes them."""
    ex = _exposure_and_method(exposure_s, "vanmarcke")
    mean, m0, m1, m2, hi = np.broadcast_arrays(*(np.asarray(a, float) for a in (mean, m0, m1, m2, limit)))
    lo = -hi
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # the reduced levels of the upper and lower barriers of the band and of the floor, (3, ...):
        # (hi - mean)/sigma and (mean - lo)/sigma as the two-sided function's, (mean - 0)/sigma
        # as the one-sided function's (mean - 0.0 is mean, bit for bit)
        r = np.array([hi - mean, mean - lo, mean]) / np.sqrt(m0)
        nu0 = rice_rate_hz(m0, m2) if nu0_hz is None else nu0_hz
        q = vanmarcke_q(m0, m1, m2) if q is None else q
        single, x = _single_barrier_rate(r, nu0, q**BANDWIDTH_EXPONENT)
        eta_band = _two_barrier_rate(r[0], r[1], x[0], x[1], single[0], single[1], nu0, q)
        eta_floor = np.where(r[2] > 0, single[2], nu0)
        t = -np.array([eta_band, eta_floor]) * ex
        grow, keep = -np.expm1(t), np.exp(t)
        below, above = scipy.special.ndtr(-r), scipy.special.ndtr(r)  # Phi(-r), Phi(r) of each barrier
        p_band, q_band = _two_sided(r[0], r[1], below[0], below[1], above[0], above[1], grow[0], keep[0])
        p_floor, q_floor = _one_sided(below[2], above[2], grow[1], keep[1])
    live = bool((m0 > 0).all())
    if not live:  # as the two functions take a constant load: beyond the band, at or below the floor
        p_band, q_band = _still(p_band, q_band, m0, ~((mean < hi) & (mean > lo)))
        p_floor, q_floor = _still(p_floor, q_floor, m0, ~(mean > 0))
    over, not_over, slack, not_slack = np.clip(np.array([p_band, q_band, p_floor, q_floor]), 0.0, 1.0)
    if live:
        # point_probabilities_both's r at a level is (level - mean)/sigma: r[0] at +limit, and at
        # -limit and 0 the negatives of r[1] and r[2] (but a zero's sign, where Phi(+-0) = 1/2)
        pts = (below[0], above[0], above[1], below[1], above[2], below[2])
    else:  # no fluctuation somewhere: point_probabilities_both's own cases
        (a_hi, a_lo, a_0), (b_hi, b_lo, b_0) = point_probabilities_both(mean, m0, np.array([hi, lo, np.zeros_like(hi)]))
        pts = (a_hi, b_hi, a_lo, b_lo, a_0, b_0)
    return LimitProbabilities(over, not_over, slack, not_slack, *pts)


def exceedance_probability(p: Process, level: float, exposure_s: float, upper: bool = True,
                           method: Method = "vanmarcke") -> float:
    """Probability of at least one crossing of ``level`` within ``exposure_s``.

    'poisson': crossings as a Poisson stream at Rice's rate nu_a = nu0 exp(-r^2/2),
    P = 1 - Phi(r) exp(-nu_a T); a process that starts beyond the level counts as exceeded.
    'vanmarcke': Vanmarcke (1975, J. Appl. Mech. 42, 215-220), single barrier, with the
    effective bandwidth q_e = q^b (:data:`BANDWIDTH_EXPONENT`): the rate becomes
    nu_a (1 - exp(-sqrt(2 pi) q_e r)) / (1 - exp(-r^2/2)),
    which corrects for the clumping of crossings of a narrow-band process (q -> 0) and tends to
    Poisson for a broad one at high levels; it is bounded by the mean-crossing rate nu0 (the
    formula is meant for levels well above the mean). For a level on the near side of the mean
    (r <= 0) the rate is nu0: the process comes back across it at least as often as it crosses
    the mean, which keeps P continuous and monotone in the level.
    """
    _check("exposure_s", exposure_s)
    return float(exceedance_probabilities(p.mean, p.m0, p.m1, p.m2, level, exposure_s, upper, method))


def slack_probability(p: Process, exposure_s: float, method: Method = "vanmarcke") -> float:
    """Probability that a line's tension falls below zero at least once within ``exposure_s``."""
    return exceedance_probability(p, 0.0, exposure_s, upper=False, method=method)


def davenport_peak_factor(n) -> NDArray[np.float64]:
    """Davenport's (1964) peak factor g(n) = sqrt(2 ln n) + 0.5772/sqrt(2 ln n) for n = nu0 T
    mean-level up-crossings in the exposure, n > e; 1 otherwise (a short or slow record's largest
    value is taken as mean + sigma). Element-wise; the one definition."""
    n = np.asarray(n, float)
    big = n > math.e
    g = np.sqrt(2.0 * np.log(np.where(big, n, math.e)))
    return np.where(big, g + EULER_GAMMA / g, 1.0)


def expected_maxima(mean, m0, m2, exposure_s) -> NDArray[np.float64]:
    """Davenport's (1964) expected largest value over the exposure T (s): mean + g(nu0 T) sigma
    (:func:`davenport_peak_factor`, Rice's :func:`moorwatch.model.moments.rice_rate_hz`), for
    arrays that broadcast. Element-wise; the one definition."""
    mean, m0 = np.asarray(mean, float), np.asarray(m0, float)
    return mean + davenport_peak_factor(rice_rate_hz(m0, m2) * exposure_s) * np.sqrt(m0)


def expected_maximum(p: Process, exposure_s: float) -> float:
    """:func:`expected_maxima` of one process."""
    _check("exposure_s", exposure_s)
    return float(expected_maxima(p.mean, p.m0, p.m2, exposure_s))


def design_level(p: Process, probability: float, exposure_s: float, upper: bool = True,
                 method: Method = "vanmarcke") -> float:
    """The level whose crossing probability within ``exposure_s`` equals ``probability``
    (0 < probability < 1): an upper level (or a lower one with upper=False)."""
    if not (0.0 < probability < 1.0):
        raise AnalysisInputError(f"probability = {probability!r}: expected 0 < p < 1")
    _check("exposure_s", exposure_s, positive=True)
    if p.m0 <= 0:
        return p.mean
    sign = 1.0 if upper else -1.0

    def f(r: float) -> float:
        return exceedance_probability(p, p.mean + sign * r * p.sigma, exposure_s, upper, method) - probability

    lo, hi = -8.0, 1.0
    while f(hi) > 0:
        hi *= 2.0
        if hi > 1e3:
            raise AnalysisInputError("design_level: no level reaches that probability")
    if f(lo) < 0:
        return p.mean + sign * lo * p.sigma
    import scipy.optimize  # here, not at the top: 0.15 s of imports the live path never needs

    r = scipy.optimize.brentq(f, lo, hi, xtol=1e-12)
    return p.mean + sign * r * p.sigma


__all__ = [
    "Process",
    "crossing_rate_hz",
    "davenport_peak_factor",
    "design_level",
    "exceedance_probability",
    "expected_maxima",
    "expected_maximum",
    "point_probabilities",
    "point_probability",
    "slack_probability",
]
