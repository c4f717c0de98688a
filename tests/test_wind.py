"""The streaming wind estimator against synthesised sonic records with known truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
from wind_reference import batch_statistics

from moorwatch.model import synthesis as syn
from moorwatch.model.errors import AnalysisInputError
from moorwatch.model.turbulence import WindState, dryden_longitudinal
from moorwatch.model.wind import NS, SampleBatch, WindEstimator

RATE = 20.0


def window_variance(wind, window_s):
    def integrand(t):
        w = math.tan(t)
        x = w * window_s / 2
        sinc2 = (math.sin(x) / x) ** 2 if x > 1e-8 else 1.0
        return float(dryden_longitudinal(np.array([w]), wind.sigma_u_m_s, wind.length_u_m,
                                         wind.mean_speed_m_s)[0]) * (1 - sinc2) / math.cos(t) ** 2
    return scipy.integrate.quad(integrand, 0, math.pi / 2, limit=2000, epsrel=1e-6)[0]


def angle_diff(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


def run(batch, heading, **kw):
    est = WindEstimator("s", RATE, heading_deg=heading, **kw)
    out = []
    for blk in syn.split(batch):
        out += est.feed(blk).estimates
    return est, out


@pytest.mark.parametrize("speed", [5.0, 10.0, 20.0, 30.0])
def test_tilted_rotated_sensor_recovers_the_wind(speed):
    wind = WindState(speed, 0.1 * speed)
    pose = syn.SensorPose(heading_deg=47.0, pitch_deg=4.0, roll_deg=-3.0)
    rng = np.random.default_rng(int(speed))
    batch, true = syn.sonic_record(wind, 200.0, RATE, 3600.0, rng, pose)
    est, out = run(batch, pose.heading_deg)
    t = batch.time_ns
    full = [e for e in out if e.count == 12000]
    assert len(full) > 2000
    for e in full[::300]:
        # against the truth in the same window (wind frame, level): U and sigma_u exactly as a
        # rotation cannot change them; direction within 2 degrees; sigma_v, sigma_w mixed by tilt
        n, u_true, _, su_true, sv_true, sw_true = batch_statistics(t, true, e.start_ns, e.time_ns)
        assert e.count == n
        assert e.mean_speed_m_s == pytest.approx(u_true, rel=1e-9)
        assert e.sigma_u_m_s == pytest.approx(su_true, rel=0.02)
        assert angle_diff(e.direction_deg, 200.0) < 2.0
        assert e.sigma_v_m_s == pytest.approx(sv_true, rel=0.05)
        assert e.sigma_w_m_s == pytest.approx(sw_true, rel=0.05)
        assert e.sufficient and e.availability == pytest.approx(1.0)
    # against the wind state that made the record, averaged over the record. A 600 s window
    # cannot see the slowest eddies: its expected variance is the integral of S_u(w) times
    # 1 - sinc^2(w W / 2) (the window's mean removes the rest), 0.79 sigma_u^2 at 5 m/s.
    assert np.mean([e.mean_speed_m_s for e in full]) == pytest.approx(speed, rel=0.02)
    # (at 5 and 10 m/s an hour holds too few independent 600 s windows for this check)
    if speed >= 20.0:
        expected = math.sqrt(window_variance(wind, 600.0))
        assert np.sqrt(np.mean([e.sigma_u_m_s**2 for e in full])) == pytest.approx(expected, rel=0.10)
    assert abs(e.tilt_deg) < 6.0


def test_scale_lengths_over_long_records():
    wind = WindState(15.0, 1.5)
    rng = np.random.default_rng(3)
    batch, _ = syn.sonic_record(wind, 90.0, RATE, 4 * 3600.0, rng, syn.SensorPose(10.0, 2.0, 1.0))
    est, out = run(batch, 10.0, window_s=3600.0, scale_every_s=600.0)
    lengths = [e.length_scale_u_m for e in out if e.count == 72000 and e.length_scale_u_m]
    assert len(lengths) > 10
    assert np.median(lengths) == pytest.approx(170.0, rel=0.30)
    e = out[-1]
    assert 0 < e.length_scale_rel_uncertainty < 1 and 0 < e.sigma_u_rel_uncertainty < 0.2


def test_two_orientations_see_the_same_wind():
    wind = WindState(12.0, 1.2)
    rng = np.random.default_rng(4)
    fl = syn.turbulence(wind, RATE, 1200.0, rng)
    true = np.column_stack([12.0 + fl[0], fl[1], fl[2]])
    a = syn._to_sensor(true, np.full(len(true), 300.0), RATE, syn.SensorPose(0.0), 0, 290.0)
    b = syn._to_sensor(true, np.full(len(true), 300.0), RATE, syn.SensorPose(123.0), 0, 290.0)
    _, ea = run(a, 0.0)
    _, eb = run(b, 123.0)
    assert len(ea) == len(eb)
    for x, y in zip(ea[::50], eb[::50], strict=True):
        assert y.mean_speed_m_s == pytest.approx(x.mean_speed_m_s, rel=1e-9)
        assert y.direction_deg == pytest.approx(x.direction_deg, abs=1e-7)
        for f in ("sigma_u_m_s", "sigma_v_m_s", "sigma_w_m_s"):
            assert getattr(y, f) == pytest.approx(getattr(x, f), rel=1e-9)


def test_streaming_equals_batch_at_every_update():
    rng = np.random.default_rng(5)
    batch, _ = syn.sonic_record(WindState(18.0, 2.0), 45.0, RATE, 1500.0, rng, syn.SensorPose(20.0, 3.0, 2.0))
    est, out = run(batch, 20.0)
    assert sum(est.rejections.values()) == 0
    xyz = np.column_stack([batch.u_m_s, batch.v_m_s, batch.w_m_s])
    for e in out[5::7]:
        n, u, d, su, sv, sw = batch_statistics(batch.time_ns, xyz, e.start_ns, e.time_ns, 20.0)
        assert e.count == n
        assert e.mean_speed_m_s == pytest.approx(u, rel=1e-9)
        assert e.direction_deg == pytest.approx(d, rel=1e-9)
        for got, want in ((e.sigma_u_m_s, su), (e.sigma_v_m_s, sv), (e.sigma_w_m_s, sw)):
            assert got == pytest.approx(want, rel=1e-9)


def test_one_at_a_time_equals_batches():
    rng = np.random.default_rng(6)
    batch, _ = syn.sonic_record(WindState(10.0, 1.0), 0.0, RATE, 700.0, rng)
    batch, _ = syn.add_spikes(batch, 0.01, 8.0, rng)
    batch = syn.nan_bursts(batch, 3, 15, rng)
    _, out_b = run(batch, 0.0)
    est = WindEstimator("s", RATE)
    out_1 = []
    for i in range(len(batch)):
        out_1 += est.feed_one(int(batch.time_ns[i]), float(batch.u_m_s[i]), float(batch.v_m_s[i]),
                              float(batch.w_m_s[i]), float(batch.temperature_k[i]), 0, True)
    assert len(out_1) == len(out_b)
    for x, y in zip(out_1, out_b, strict=True):
        assert (x.time_ns, x.count) == (y.time_ns, y.count)
        assert x.sigma_u_m_s == pytest.approx(y.sigma_u_m_s, rel=1e-12)


def test_faults_are_rejected_counted_and_estimates_stay_in_bounds():
    wind = WindState(20.0, 2.0)
    rng = np.random.default_rng(7)
    clean, true = syn.sonic_record(wind, 250.0, RATE, 1800.0, rng, syn.SensorPose(30.0, 3.0, 0.0))
    b, spiked = syn.add_spikes(clean, 0.01, 12.0, rng)
    b = syn.drop(b, 0.10, rng)
    b = syn.nan_bursts(b, 5, 40, rng)
    b = syn.stuck(b, 20_000, 200)
    stuck_at = int(b.time_ns[20_000])  # about 1115 s (a tenth of the samples dropped before it)
    b = syn.flag_diagnostics(b, 0.002, rng)
    b = syn.duplicate(b, 0.01, rng)
    b = syn.reorder(b, 0.01, rng)
    est, out = run(b, 30.0)
    rej = est.rejections
    assert rej["spike"] >= 0.8 * len(spiked) * 0.9  # 10 % of the spikes were dropped
    assert rej["non_finite"] > 150 and rej["duplicate"] > 200 and rej["stuck"] > 150 and rej["diagnostic"] > 20
    assert est.accepted + sum(rej.values()) == len(b)  # every sample accounted for
    t = clean.time_ns
    for e in out[700::200]:
        _, u_true, _, su_true, _, _ = batch_statistics(t, true, e.start_ns, e.time_ns)
        if not e.sufficient:
            continue
        assert e.mean_speed_m_s == pytest.approx(u_true, rel=0.02)
        assert e.sigma_u_m_s == pytest.approx(su_true, rel=0.10)
        assert angle_diff(e.direction_deg, 250.0) < 2.0
    # the stuck run (samples 20,000 to 20,200, about 10 s) is flagged while a window holds it
    holding = [e for e in out if e.start_ns <= stuck_at + 10 * NS and e.time_ns > stuck_at + 20 * NS]
    assert holding and all("stuck_sensor_seen" in e.flags for e in holding)
    assert "stuck_sensor_seen" not in out[-1].flags  # the last window, [1200, 1800) s, holds none


def test_late_samples_beyond_tolerance_are_rejected_and_gaps_marked():
    rng = np.random.default_rng(8)
    b, _ = syn.sonic_record(WindState(10.0, 1.0), 0.0, RATE, 900.0, rng)
    jump = syn.clock_jump(b, 9000, -30 * NS)  # the clock steps back 30 s
    est, out = run(jump, 0.0)
    assert est.rejections["late"] > 500
    # a long dropout: availability falls and the estimate is marked insufficient
    keep = (b.time_ns < 300 * NS) | (b.time_ns > 600 * NS)
    gap = syn._take(b, np.flatnonzero(keep))
    est, out = run(gap, 0.0)
    low = [e for e in out if "low_availability" in e.flags]
    assert low and not any(e.sufficient for e in low)


def test_cup_and_vane_samples():
    t = np.arange(1200 * 2) * (NS // 2)
    rng = np.random.default_rng(9)
    speed = 10.0 + rng.normal(0, 1.0, t.size)
    d = 135.0 + rng.normal(0, 5.0, t.size)
    batch = SampleBatch.from_cup_and_vane(t, speed, d)
    est = WindEstimator("cup", 2.0)
    out = est.feed(batch).estimates
    e = out[-1]
    assert angle_diff(e.direction_deg, 135.0) < 1.0
    assert e.mean_speed_m_s == pytest.approx(10.0, rel=0.02)
    assert e.sigma_w_m_s is None


def test_bad_configuration_names_the_field():
    with pytest.raises(AnalysisInputError, match="rate_hz"):
        WindEstimator("s", 0.0)
    with pytest.raises(AnalysisInputError, match="whole number"):
        WindEstimator("s", 20.0, window_s=600.5)
    with pytest.raises(AnalysisInputError, match="u_m_s"):
        SampleBatch.of([1, 2], [1.0], [1.0, 2.0], [0.0, 0.0])
    assert math.isfinite(WindEstimator("s", 20.0).rate_hz)


def test_scale_recomputation_is_phased_by_site():
    """Integral scales are recomputed at the first update and then once a period at an offset
    set by the site's name: sites started together do not all recompute in one update."""
    wind = WindState(10.0, 1.0, 0.8, 0.5, 20.0, 12.0, 6.0)  # short scales: every window's ACF crosses zero
    rng = np.random.default_rng(8)
    batch, _ = syn.sonic_record(wind, 0.0, RATE, 300.0, rng, syn.SensorPose(0.0))
    changes = {}
    for site in ("alpha", "bravo"):
        est = WindEstimator(site, RATE, 0.0, window_s=60.0, scale_every_s=60.0)
        out = [e for blk in syn.split(batch) for e in est.feed(blk).estimates]
        every, phase = est.scale_every_ns, est.scale_phase_ns
        assert 0 <= phase < every and phase % est.cadence_ns == 0
        with_scale = [e for e in out if e.length_scale_u_m is not None]
        assert len(with_scale) > 0.7 * len(out)
        pairs = list(zip(with_scale[:-1], with_scale[1:], strict=True))
        at = [b.time_ns for a, b in pairs if b.length_scale_u_m != a.length_scale_u_m]
        expected = [b.time_ns for a, b in pairs if (b.time_ns - phase) // every != (a.time_ns - phase) // every]
        assert at == expected and len(at) >= 3
        changes[site] = at
    assert changes["alpha"][0] % (60 * 10**9) != changes["bravo"][0] % (60 * 10**9)


# ---- clocks gone wrong ----------------------------------------------------------------------
T0 = 1_800_000_000 * NS


def _blocks(seconds: int, start_ns: int = T0, seed: int = 3):
    rng = np.random.default_rng(seed)
    batch, _ = syn.sonic_record(WindState(12.0, 1.2), 270.0, RATE, seconds, rng, syn.SensorPose(0.0), start_ns)
    return syn.split(batch)


def _with_sample_at(b: SampleBatch, i: int, time_ns: int) -> SampleBatch:
    t = b.time_ns.copy()
    t[i] = time_ns
    return SampleBatch(t, b.u_m_s, b.v_m_s, b.w_m_s)


@pytest.mark.parametrize("ahead_ns", [3600 * NS, 2**63 - 1 - T0 - 100 * NS])
def test_a_sample_from_the_future_is_rejected_and_blinds_nothing(ahead_ns):
    """One sample stamped an hour (or int64's end) after its message was received is rejected
    as 'future' and moves no clock: every later good sample is accepted and the updates go on
    each second. Without the receive time there is no check (and the same sample would have
    made every later one 'late')."""
    est = WindEstimator("s", RATE, window_s=60.0)
    estimates, verdicts = [], []
    for k, b in enumerate(_blocks(120)):
        if k == 70:
            b = _with_sample_at(b, 5, int(b.time_ns[-1]) + ahead_ns)
        fed = est.feed(b, received_ns=int(b.time_ns[-1]) + 200_000_000)
        estimates += fed.estimates
        verdicts += fed.labels()
    assert est.rejections == {"future": 1}
    assert verdicts.count("future") == 1 and verdicts.count("") == 120 * 20 - 1
    times = [e.time_ns for e in estimates]
    assert np.all(np.diff(times) == NS) and times[-1] >= T0 + 118 * NS
    assert estimates[-1].sufficient


def test_a_sensor_clock_that_jumps_back_recovers_by_itself():
    """A clock reset an hour back makes every sample 'late'. After resync_s (30 s) of that the
    window starts afresh from the new clock: the site is sufficient again once a new window has
    filled, and says 'clock_reset' until then."""
    est = WindEstimator("s", RATE, window_s=60.0)
    for b in _blocks(100):
        est.feed(b)
    after: list = []
    for b in _blocks(150, T0 + 100 * NS - 3600 * NS, seed=4):
        after += est.feed(b).estimates
    assert est.clock_resets == 1
    assert 29 * 20 <= est.rejections["late"] <= 31 * 20
    flagged = [e for e in after if "clock_reset" in e.flags]
    assert flagged and all(e.time_ns < T0 - 3500 * NS + 100 * NS for e in flagged)
    assert after[-1].sufficient and "clock_reset" not in after[-1].flags
    assert after[-1].time_ns > T0 + 200 * NS - 3600 * NS


def test_the_stuck_flag_and_availability_say_what_the_window_holds():
    """'stuck_sensor_seen' while a stuck run lies within the window, not for ever after; more
    samples than the configured rate gives are flagged and counted as full availability."""
    est = WindEstimator("s", RATE, window_s=30.0)
    blocks = _blocks(100)
    for k, b in enumerate(blocks):
        if 10 <= k < 12:  # two seconds of one repeated value
            b = SampleBatch(b.time_ns, np.full(len(b), 9.0), np.full(len(b), 1.0), np.full(len(b), 0.5))
        out = est.feed(b).estimates
        if k == 20:
            assert "stuck_sensor_seen" in out[-1].flags
    assert est.stuck_seen > 0 and "stuck_sensor_seen" not in out[-1].flags
    fast = WindEstimator("f", RATE / 2, window_s=30.0)  # configured at 10 Hz, fed at 20 Hz
    for b in blocks[:40]:
        got = fast.feed(b).estimates
    assert got[-1].availability == 1.0 and "rate_above_configured" in got[-1].flags


def test_an_outage_is_kept_and_flagged_while_a_window_holds_it():
    est = WindEstimator("s", RATE, window_s=30.0)
    out = []
    for k, b in enumerate(_blocks(100)):
        if 40 <= k < 45:  # five seconds with nothing
            continue
        out += est.feed(b).estimates
    (a, b), = est.outages
    assert 4.9 * NS < b - a < 5.2 * NS and b == T0 + 45 * NS
    flagged = [e for e in out if "gap" in e.flags]
    assert flagged and all(e.start_ns < b and e.time_ns > a for e in flagged)
    assert "gap" not in out[-1].flags


def test_next_fast_len_is_scipys_for_real_transforms():
    """The integral scales' FFT length (numpy's FFT, so that the replay's front process need not
    import scipy) is scipy.fft.next_fast_len(n, real=True): the smallest 2^a 3^b 5^c >= n."""
    import scipy.fft

    from moorwatch.model.wind.scales import next_fast_len

    ns = [*range(1, 5000), *np.random.default_rng(3).integers(5000, 10**7, 400).tolist(), 2**40 + 1]
    assert [next_fast_len(n) for n in ns] == [scipy.fft.next_fast_len(n, real=True) for n in ns]


def test_the_integral_scale_is_the_direct_sums_autocorrelation():
    """The FFT's autocorrelation (zero-padded to next_fast_len, gaps excluded pair by pair) is the
    direct sum over pairs, on a record with gaps: the integral time from either the same to
    rounding."""
    from moorwatch.model.wind.scales import integral_scale

    rng = np.random.default_rng(5)
    m, rate = 3000, 20.0
    x = np.convolve(rng.standard_normal(m + 40), np.exp(-np.arange(40) / 8.0), "valid")[:m]
    have = np.ones(m, bool)
    have[700:760] = have[2000:2013] = False
    idx = np.flatnonzero(have)
    t = (idx * (NS / rate)).astype(np.int64)
    xyz = np.column_stack([x[idx], np.zeros(idx.size), np.zeros(idx.size)])
    got = integral_scale(t, xyz, np.eye(3), 10.0, rate, m / rate)
    # the reference: the mean over the samples present, each lag's products over the pairs present
    d = np.where(have, x - x[have].mean(), 0.0)
    h = have.astype(float)
    lags = np.arange(m // 2)
    acf = np.array([d[: m - k] @ d[k:] / max(h[: m - k] @ h[k:], 1.0) for k in lags])
    acf /= acf[0]
    k0 = int(np.flatnonzero(acf <= 0.0)[0])
    want = float(np.trapezoid(acf[: k0 + 1], dx=1.0 / rate))
    assert got[0] == pytest.approx(want, rel=1e-12)
    assert got[1] == pytest.approx(10.0 * want, rel=1e-12)
