"""Turbulence: the wind state, Dryden and von Karman spectra, gust force spectra, synthesis.

Spectra here are one-sided over angular frequency omega in [0, inf) (rad/s), in (m/s)^2 per
(rad/s), so that the integral of S over 0..inf is sigma^2 (the paper's Eq. 6 with one-sided S).
u is along the mean wind (the hull's +X when it has weathervaned: the wind blows from nose to
tail), v lateral (+Y, port), w vertical (+Z, down); the three are uncorrelated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

from moorwatch.model.errors import AnalysisInputError

Array = NDArray[np.float64]

#: The paper's scale lengths for heights up to 18.3 m (m), from its references 5 and 6.
PAPER_SCALES_M = (170.0, 98.0, 53.0)
#: The paper's RMS ratios sigma_v/sigma_u and sigma_w/sigma_u for 0 to 18.3 m height.
PAPER_SIGMA_RATIOS = (1.70 / 2.33, 1.25 / 2.33)

FT = 0.3048
#: von Karman's constant a = Gamma(1/3) / (sqrt(pi) Gamma(5/6)) = 1.33898..., for which the
#: spectra below integrate to sigma^2 exactly; MIL-F-8785C prints it rounded as 1.339.
VON_KARMAN_A = math.gamma(1.0 / 3.0) / (math.sqrt(math.pi) * math.gamma(5.0 / 6.0))


@dataclass(frozen=True)
class WindState:
    """A stationary wind: mean speed U (m/s) and the RMS (m/s) and integral length scales (m)
    of the u, v and w turbulence components in the mean-wind frame.

    ``sigma_v_m_s`` and ``sigma_w_m_s`` default to the paper's ratios of ``sigma_u_m_s``; the
    scales default to the paper's 170, 98 and 53 m.
    """

    mean_speed_m_s: float
    sigma_u_m_s: float
    sigma_v_m_s: float | None = None
    sigma_w_m_s: float | None = None
    length_u_m: float = PAPER_SCALES_M[0]
    length_v_m: float = PAPER_SCALES_M[1]
    length_w_m: float = PAPER_SCALES_M[2]

    def __post_init__(self) -> None:
        inf = math.inf  # the usual case in one chained test (NaN fails every comparison)
        sv, sw = self.sigma_v_m_s, self.sigma_w_m_s
        if (0.0 < self.mean_speed_m_s < inf and 0.0 <= self.sigma_u_m_s < inf and 0.0 < self.length_u_m < inf
                and 0.0 < self.length_v_m < inf and 0.0 < self.length_w_m < inf
                and (sv is None or 0.0 <= sv < inf) and (sw is None or 0.0 <= sw < inf)):
            return
        checks = {
            "mean_speed_m_s": (self.mean_speed_m_s, "> 0"),
            "sigma_u_m_s": (self.sigma_u_m_s, ">= 0"),
            "length_u_m": (self.length_u_m, "> 0"),
            "length_v_m": (self.length_v_m, "> 0"),
            "length_w_m": (self.length_w_m, "> 0"),
        }
        if self.sigma_v_m_s is not None:
            checks["sigma_v_m_s"] = (self.sigma_v_m_s, ">= 0")
        if self.sigma_w_m_s is not None:
            checks["sigma_w_m_s"] = (self.sigma_w_m_s, ">= 0")
        for name, (value, rule) in checks.items():
            ok = math.isfinite(value) and (value > 0 if rule == "> 0" else value >= 0)
            if not ok:
                raise AnalysisInputError(f"wind state {name} = {value!r}: expected a finite number {rule}")

    @property
    def sigmas_m_s(self) -> tuple[float, float, float]:
        """(sigma_u, sigma_v, sigma_w) in m/s, with the paper's ratios filled in."""
        sv = self.sigma_v_m_s if self.sigma_v_m_s is not None else PAPER_SIGMA_RATIOS[0] * self.sigma_u_m_s
        sw = self.sigma_w_m_s if self.sigma_w_m_s is not None else PAPER_SIGMA_RATIOS[1] * self.sigma_u_m_s
        return (self.sigma_u_m_s, sv, sw)

    @property
    def scales_m(self) -> tuple[float, float, float]:
        return (self.length_u_m, self.length_v_m, self.length_w_m)

    def with_speed(self, mean_speed_m_s: float, sigma_u_m_s: float | None = None) -> WindState:
        """This state at another mean speed (m/s) and, given, another sigma_u (m/s); the rest
        kept (built directly: half the cost of dataclasses.replace)."""
        return WindState(mean_speed_m_s, self.sigma_u_m_s if sigma_u_m_s is None else sigma_u_m_s, self.sigma_v_m_s,
                         self.sigma_w_m_s, self.length_u_m, self.length_v_m, self.length_w_m)

    @classmethod
    def mil_f_8785c(cls, mean_speed_m_s: float, sigma_u_m_s: float, height_m: float) -> WindState:
        """Low-altitude (h < 1000 ft) Dryden parameters of MIL-F-8785C, Sec. 3.7.2.3 (the paper's
        reference 6), scaled to a measured sigma_u: L_w = h, L_u = L_v = h/(0.177 + 0.000823 h)^1.2
        and sigma_u/sigma_w = sigma_v/sigma_w = 1/(0.177 + 0.000823 h)^0.4, h in ft."""
        if not (math.isfinite(height_m) and 0.0 < height_m <= 1000 * FT):
            raise AnalysisInputError(f"height_m = {height_m!r}: expected 0 < h <= 304.8 m (1000 ft)")
        h_ft = max(height_m / FT, 10.0)  # the formulas are not meant below ~10 ft
        a = 0.177 + 0.000823 * h_ft
        l_uv = h_ft / a**1.2 * FT
        sigma_w = sigma_u_m_s * a**0.4
        return cls(mean_speed_m_s, sigma_u_m_s, sigma_u_m_s, sigma_w, l_uv, l_uv, h_ft * FT)


def dryden_longitudinal(omega_rad_s: Array, sigma_m_s: float, length_m: float, speed_m_s: float) -> Array:
    """Dryden longitudinal spectrum, Eq. (7): S_u = (2 L sigma^2 / (pi U)) / (1 + (L w/U)^2).
    One-sided, (m/s)^2/(rad/s), shape of ``omega_rad_s``."""
    x = length_m * np.asarray(omega_rad_s, float) / speed_m_s
    return 2.0 * length_m * sigma_m_s**2 / (math.pi * speed_m_s) / (1.0 + x * x)  # Eq. (7), u row


def dryden_transverse(omega_rad_s: Array, sigma_m_s: float, length_m: float, speed_m_s: float) -> Array:
    """Dryden lateral/vertical spectrum, Eq. (7) rows v and w:
    S = (L sigma^2/(pi U)) (1 + 3 (L w/U)^2) / (1 + (L w/U)^2)^2, one-sided, (m/s)^2/(rad/s).

    The paper prints the factor 2/(U pi) for all three rows; with it the v and w rows integrate
    to 2 sigma^2. MIL-F-8785C's form, used here, has L/pi for v and w and integrates to sigma^2.
    """
    x = length_m * np.asarray(omega_rad_s, float) / speed_m_s
    return length_m * sigma_m_s**2 / (math.pi * speed_m_s) * (1.0 + 3.0 * x * x) / (1.0 + x * x) ** 2


def von_karman_longitudinal(omega_rad_s: Array, sigma_m_s: float, length_m: float, speed_m_s: float) -> Array:
    """von Karman longitudinal spectrum (MIL-F-8785C): S = (2 L sigma^2/(pi U)) /
    (1 + (a L w/U)^2)^(5/6), a = 1.339 (exactly :data:`VON_KARMAN_A`); one-sided, (m/s)^2/(rad/s)."""
    x = VON_KARMAN_A * length_m * np.asarray(omega_rad_s, float) / speed_m_s
    return 2.0 * length_m * sigma_m_s**2 / (math.pi * speed_m_s) / (1.0 + x * x) ** (5.0 / 6.0)


def von_karman_transverse(omega_rad_s: Array, sigma_m_s: float, length_m: float, speed_m_s: float) -> Array:
    """von Karman lateral/vertical spectrum (MIL-F-8785C): S = (L sigma^2/(pi U))
    (1 + 8/3 (a L w/U)^2) / (1 + (a L w/U)^2)^(11/6), a as above; one-sided, (m/s)^2/(rad/s)."""
    x = VON_KARMAN_A * length_m * np.asarray(omega_rad_s, float) / speed_m_s
    return (length_m * sigma_m_s**2 / (math.pi * speed_m_s)
            * (1.0 + 8.0 / 3.0 * x * x) / (1.0 + x * x) ** (11.0 / 6.0))


def dryden_transverse_hdbk(omega_rad_s: Array, sigma_m_s: float, length_m: float, speed_m_s: float) -> Array:
    """The second consistent repair of Eq. (7)'s v and w rows: the printed factor 2 L/(pi U) kept,
    with MIL-HDBK-1797's shape S = (2 L sigma^2/(pi U)) (1 + 12 (L w/U)^2) / (1 + 4 (L w/U)^2)^2,
    which integrates to sigma^2. It is :func:`dryden_transverse` with the scale doubled (MIL-HDBK-1797
    writes L_v = 2 L_v of MIL-F-8785C): the paper's 98 and 53 m read as MIL-F-8785C scales (the
    default) or as MIL-HDBK-1797 ones (this). One-sided, (m/s)^2/(rad/s)."""
    x = length_m * np.asarray(omega_rad_s, float) / speed_m_s
    return (2.0 * length_m * sigma_m_s**2 / (math.pi * speed_m_s)
            * (1.0 + 12.0 * x * x) / (1.0 + 4.0 * x * x) ** 2)  # Eq. (7), v and w rows, second repair


#: Spectrum kinds: 'dryden' (Eq. 7 with MIL-F-8785C's L/pi on v and w, the default repair),
#: 'dryden_hdbk' (Eq. 7 with its printed 2L/pi and MIL-HDBK-1797's shape), 'von_karman'.
#: the turbulence spectra: the paper's Dryden (Eq. 7 as repaired), MIL-HDBK-1797's Dryden, von Karman
SpectrumKind = Literal["dryden", "dryden_hdbk", "von_karman"]
SPECTRUM_KINDS: tuple[str, ...] = get_args(SpectrumKind)


def velocity_spectra(omega_rad_s: Array, wind: WindState, kind: SpectrumKind = "dryden") -> Array:
    """(3, n) array of S_u, S_v, S_w at ``omega_rad_s`` (rad/s); ``kind`` one of
    :data:`SPECTRUM_KINDS`."""
    if kind == "dryden":
        lon, tra = dryden_longitudinal, dryden_transverse
    elif kind == "dryden_hdbk":
        lon, tra = dryden_longitudinal, dryden_transverse_hdbk
    elif kind == "von_karman":
        lon, tra = von_karman_longitudinal, von_karman_transverse
    else:
        raise AnalysisInputError(f"spectrum kind {kind!r}: expected one of {', '.join(SPECTRUM_KINDS)}")
    su, sv, sw = wind.sigmas_m_s
    lu, lv, lw = wind.scales_m
    u = wind.mean_speed_m_s
    return np.vstack([lon(omega_rad_s, su, lu, u), tra(omega_rad_s, sv, lv, u), tra(omega_rad_s, sw, lw, u)])


def gust_force_gains(speed_m_s: float, air_density_kg_m3: float, reference_area_m2: float,
                     cx0: float, y_beta: float, z_alpha: float) -> Array:
    """(3,) gains (N per m/s) from gust velocity u, v, w to force X', Y', Z' at the centre of
    pressure: Eq. (8) in its dimensionally consistent form, X' = rho S U X0 u,
    Y' = (1/2) rho S U Y_beta v, Z' = (1/2) rho S U Z_alpha w."""
    h = 0.5 * air_density_kg_m3 * reference_area_m2 * speed_m_s  # (1/2) rho S u0, Eq. (8)
    return np.array([2.0 * h * cx0, h * y_beta, h * z_alpha])


def force_spectra(omega_rad_s: Array, wind: WindState, gains_n_per_m_s: Array, kind: SpectrumKind = "dryden",
                  inertia_kg: Array | None = None, averaging_length_m: float = 0.0) -> Array:
    """(3, n) one-sided force spectra Phi_X, Phi_Y, Phi_Z in N^2/(rad/s): Eq. (9), the squared
    gains of Eq. (8) times the velocity spectra of Eq. (7).

    Two additions the paper does not make (off by default): ``inertia_kg`` (3,), the fluid
    inertia (rho V + apparent mass) on each axis, adds the force m dv/dt of an accelerating
    flow, in quadrature with the quasi-steady one: |g + i w m|^2 = g^2 + w^2 m^2;
    ``averaging_length_m`` > 0 averages a frozen gust convected at U over that length of hull,
    the admittance |chi|^2 = sinc^2(w l / (2 U)) (the gust's phase e^{i w x/U} averaged over
    0 < x < l)."""
    g2 = (np.asarray(gains_n_per_m_s, float) ** 2)[:, None]
    w = np.asarray(omega_rad_s, float)
    if inertia_kg is not None:
        g2 = g2 + (np.asarray(inertia_kg, float) ** 2)[:, None] * (w * w)[None, :]
    out = g2 * velocity_spectra(w, wind, kind)  # Eq. (9)
    if averaging_length_m > 0.0:
        out = out * np.sinc(w * averaging_length_m / (2.0 * math.pi * wind.mean_speed_m_s)) ** 2
    return out


def gaussian_series(spectrum: Array, omega_rad_s: Array, n_samples: int, dt_s: float,
                    rng: np.random.Generator) -> Array:
    """Seeded stationary Gaussian series (periodic, length ``n_samples``, step ``dt_s``) whose
    one-sided spectrum per rad/s is ``spectrum`` sampled at the FFT bins.

    ``spectrum`` is a callable-free pre-sampled array: pass ``omega_rad_s`` = the FFT bins
    2 pi k/(n dt), k = 0..n//2 (see :func:`fft_omegas`), and ``spectrum`` at them. Each bin gets
    a complex Gaussian amplitude, so the series is Gaussian with variance sum S(w_k) dw.
    Returns shape (n_samples,) or (..., n_samples) when ``spectrum`` has leading dimensions.
    """
    spectrum = np.asarray(spectrum, float)
    d_omega = 2.0 * math.pi / (n_samples * dt_s)
    if omega_rad_s.shape[-1] != n_samples // 2 + 1 or spectrum.shape[-1] != omega_rad_s.shape[-1]:
        raise AnalysisInputError(
            f"gaussian_series: spectrum has {spectrum.shape[-1]} bins, expected n//2+1 = {n_samples // 2 + 1}"
        )
    var_k = spectrum * d_omega  # variance carried by bin k
    var_k = var_k.copy()
    var_k[..., 0] = 0.0  # zero-mean series
    if n_samples % 2 == 0:
        var_k[..., -1] = 0.0
    shape = spectrum.shape
    z = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) * np.sqrt(var_k / 4.0)
    # x_t = sum_k 2 Re(z_k exp(i w_k t)); with Re z, Im z of variance var_k/4 each, every
    # term has variance var_k. irfft scales by 1/n.
    return np.fft.irfft(z * n_samples, n=n_samples, axis=-1)


def fft_omegas(n_samples: int, dt_s: float) -> Array:
    """The FFT bins 2 pi k/(n dt), k = 0..n//2, in rad/s."""
    return 2.0 * math.pi * np.fft.rfftfreq(n_samples, dt_s)
