"""Integral scales of the streamwise turbulence from a window's raw samples."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from moorwatch.model.timebase import NS
from moorwatch.model.wind.samples import Array


def next_fast_len(n: int) -> int:
    """The smallest 2^a 3^b 5^c >= ``n`` (n >= 1): a length whose real FFT pocketfft does fast,
    as ``scipy.fft.next_fast_len(n, real=True)`` gives it (tests/test_wind.py compares them).
    numpy's FFT (pocketfft too: the same transforms to the bit) instead of scipy's: importing
    scipy.fft costs 25 MB of resident memory and 0.19 s, in the replay's front process, which
    needs nothing else of scipy."""
    best = 1 << max(n - 1, 0).bit_length()  # the power of two
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            # the smallest power of two that takes p35 to n or beyond
            q = p35 << max(0, (-(-n // p35) - 1).bit_length())
            best = min(best, q)
            p35 *= 3
        p5 *= 5
    return best


def integral_scale(t: NDArray[np.int64], xyz: Array, rotation: Array, speed_m_s: float, rate_hz: float,
                   window_s: float) -> tuple[float | None, float | None, float | None]:
    """Integral time scale (s) of the streamwise fluctuation, its length scale U T (m, Taylor's
    hypothesis) and an approximate relative uncertainty.

    T = integral of the autocorrelation up to its first zero crossing, on a uniform grid at the
    nominal rate (gaps left empty and excluded pair by pair). Uncertainty ~ sqrt(2 T0 / W), T0
    the integration limit, W the record length: the random error of an average over W of a
    process with correlation time T0 (in the style of Lenschow, Mann and Kristensen 1994)."""
    if len(t) < 64 or speed_m_s <= 0:
        return (None, None, None)
    dt_ns = NS / rate_hz
    idx = np.round((t - t.min()) / dt_ns).astype(np.int64)
    m = int(idx.max()) + 1
    us = xyz @ rotation[0]
    x = np.zeros(m)
    have = np.zeros(m)
    x[idx] = us
    have[idx] = 1.0
    x -= (x * have).sum() / have.sum() * have
    maxlag = m // 2
    nfft = next_fast_len(m + maxlag)  # no wrap-around up to maxlag
    fx = np.fft.rfft(x, nfft)
    num = np.fft.irfft(fx * np.conj(fx), nfft)[:maxlag]
    if len(t) == m:  # no gaps: the number of pairs at lag k is m - k
        pairs = m - np.arange(maxlag, dtype=float)
    else:
        fh = np.fft.rfft(have, nfft)
        pairs = np.fft.irfft(fh * np.conj(fh), nfft)[:maxlag]
    acf = num / np.maximum(pairs, 1.0)
    acf = acf / acf[0]
    below = np.flatnonzero(acf <= 0.0)
    if below.size == 0:
        return (None, None, None)
    k0 = int(below[0])
    t_int = float(np.trapezoid(acf[: k0 + 1], dx=1.0 / rate_hz))
    if t_int <= 0:
        return (None, None, None)
    unc = math.sqrt(2.0 * (k0 / rate_hz) / window_s)
    return (t_int, t_int * speed_m_s, unc)
