"""First-passage probabilities over 600 s on the default model's own load spectra, against a
Monte Carlo of Gaussian records synthesised from those spectra (an independent method: the
records are counted, the formulas are not used)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from moorwatch.model.analysis import analyze
from moorwatch.model.exceedance import exceedance_probabilities, two_sided_exceedance_probabilities
from moorwatch.model.turbulence import WindState, fft_omegas, gaussian_series

EXPOSURE_S = 600.0
DT_S = 0.05  # Nyquist 63 rad/s: the load spectra are negligible beyond
N_SAMPLES = 2**16  # records of 3277 s, five 600 s windows each
RECORDS = 480  # 2400 windows per output
LEVELS = (3.0, 3.5, 4.0, 4.5, 5.0)


@pytest.fixture(scope="module")
def simulated(default_structure):
    """Per output: the moments of the discretised spectrum and each window's max and min."""
    res = analyze(default_structure, WindState(20.0, 1.5), describe_modes=0)
    w = fft_omegas(N_SAMPLES, DT_S)
    per = int(EXPOSURE_S / DT_S)
    rng = np.random.default_rng(20261215)
    out = {}
    for name in ("line_2", "nose_lateral", "spring_line", "nose_axial"):
        i = default_structure.output_names.index(name)
        # the model's spectrum on the FFT bins (log-log interpolation; flat below the grid)
        s = np.exp(np.interp(np.log(np.maximum(w, 1e-12)), np.log(res.omega_rad_s),
                             np.log(np.maximum(res.output_spectra[i], 1e-300))))
        s[0] = s[-1] = 0.0
        dw = w[1] - w[0]
        m0, m1, m2 = (float(np.sum(s * w**k) * dw) for k in (0, 1, 2))  # what the records carry
        maxima, minima = [], []
        for _ in range(RECORDS // 40):
            x = gaussian_series(np.broadcast_to(s, (40, w.size)), w, N_SAMPLES, DT_S, rng)
            x = x[:, : (N_SAMPLES // per) * per].reshape(-1, per)
            maxima.append(x.max(axis=1))
            minima.append(x.min(axis=1))
        q = math.sqrt(max(0.0, 1.0 - m1 * m1 / (m0 * m2)))  # Vanmarcke's bandwidth
        out[name] = (m0, m1, m2, np.concatenate(maxima), np.concatenate(minima), q)
    return out


def _agree(p: float, mc: float, n: int, q: float) -> bool:
    """Within 10 %, or within three Monte Carlo standard errors where those are wider. A load of
    bandwidth q > 0.75 is one whose crossing rate comes from structural modes that carry almost
    none of its variance (ripple on slow excursions): its up-crossings come in clumps that q does
    not see, the formulas tend to Poisson's and are conservative, by up to 45 % at 3.5 to 4 sigma
    on the default model (the limit stated in docs/model.md); that is what is checked for it."""
    se = math.sqrt(max(mc * (1.0 - mc), 1.0 / n) / n)
    tol = max(0.10 * mc, 3.0 * se)
    if q > 0.75:
        return mc - 3.0 * se <= p <= 1.45 * mc + 3.0 * se
    return abs(p - mc) <= tol


@pytest.mark.parametrize("name", ["line_2", "nose_lateral", "spring_line", "nose_axial"])
@pytest.mark.parametrize("k", LEVELS)
def test_two_sided_band_first_passage_matches_monte_carlo(simulated, name, k):
    m0, m1, m2, mx, mn, q = simulated[name]
    a = k * math.sqrt(m0)
    mc = float(np.mean((mx > a) | (mn < -a)))
    p = float(two_sided_exceedance_probabilities(0.0, m0, m1, m2, a, -a, EXPOSURE_S))
    assert _agree(p, mc, mx.size, q), (p, mc, q)


@pytest.mark.parametrize("name", ["line_2", "nose_lateral", "spring_line", "nose_axial"])
@pytest.mark.parametrize("k", LEVELS)
def test_one_sided_first_passage_matches_monte_carlo(simulated, name, k):
    m0, m1, m2, mx, _, q = simulated[name]
    a = k * math.sqrt(m0)
    mc = float(np.mean(mx > a))
    p = float(exceedance_probabilities(0.0, m0, m1, m2, a, EXPOSURE_S))
    assert _agree(p, mc, mx.size, q), (p, mc, q)


def test_which_loads_are_broad_band(simulated):
    """The split the checks above rely on, stated: the nose's axial force is moderately narrow
    (q < 0.75, so it is held to 10 %); line_2, the nose's lateral force and the spring line are
    broad (their m2 comes from the boom and tower modes above 12 rad/s; the spring line's q is
    0.78 on the session-10 calibration, 0.7 on the one before, where it was held to 10 %)."""
    q = {name: v[5] for name, v in simulated.items()}
    assert q["nose_axial"] < 0.75
    assert q["line_2"] > 0.75 and q["nose_lateral"] > 0.75 and q["spring_line"] > 0.75


def test_the_union_bound_overstates_a_symmetric_band(simulated):
    """The reason for the two-sided form: adding the two one-sided probabilities counts each
    clump of crossings twice (line_2 at +-3.5 sigma: about 0.86 against 0.65)."""
    m0, m1, m2, mx, mn, _ = simulated["line_2"]
    a = 3.5 * math.sqrt(m0)
    mc = float(np.mean((mx > a) | (mn < -a)))
    union = 2.0 * float(exceedance_probabilities(0.0, m0, m1, m2, a, EXPOSURE_S))
    assert union > 1.15 * mc
