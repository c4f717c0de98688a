"""The probability bands' coverage by simulation: synthetic records of a known wind state, each
600 s window through the estimator and the loads step; the probability at the true wind state
falls inside the window's 5 to 95 % band about 90 % of the time (docs/operations.md,
"Alerting")."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from moorwatch.model.synthesis import sonic_record, split
from moorwatch.model.turbulence import PAPER_SCALES_M, WindState
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.site import LoadJob, SitePipeline, compute_loads
from moorwatch.service.pipeline.sites import site_settings

T0 = 1_800_000_000 * 10**9
NAMES = ("p_overload", "p_slack", "p_overload_now", "p_slack_now")


def _coverage(true: WindState, records: int, per_record: int = 10, window_s: float = 600.0):
    """Per (component, probability): the true probability and whether each window's band held it.
    Each record is ``per_record`` windows long, so that the windows' means vary as they do in a
    longer record (a record of one window, periodic, would have its mean exactly)."""
    cfg = load_config(None, sites=[{"id": "s", "window_s": window_s, "cadence_s": 60.0,
                                    "max_future_s": float("inf")}])
    settings = site_settings(cfg.sites[0])
    inside: dict[tuple[str, str], list[bool]] = {}
    truth: dict[tuple[str, str], float] = {}
    su, sv, sw = true.sigmas_m_s
    for r in range(records):
        batch, _ = sonic_record(true, 270.0, 20.0, window_s * per_record, np.random.default_rng(100 + r),
                                start_ns=T0)
        blocks = split(batch)
        for k in range(per_record):
            pipe = SitePipeline(settings)
            est = []
            for b in blocks[int(k * window_s): int((k + 1) * window_s)]:
                est += pipe.estimate(b).estimates
            end = T0 + round((k + 1) * window_s * 1e9)
            est += pipe.estimator.advance(end + round(pipe.estimator.quality.lateness_s * 1e9))  # its own update
            e = est[-1]
            assert e.time_ns == end
            assert e.sufficient and e.availability > 0.99
            (got,) = compute_loads([LoadJob(pipe, e)])
            at_true = dataclasses.replace(e, mean_speed_m_s=true.mean_speed_m_s, sigma_u_m_s=su, sigma_v_m_s=sv,
                                          sigma_w_m_s=sw)
            (ref,) = compute_loads([LoadJob(pipe, at_true)])
            for c, t in zip(got.message.components, ref.message.components, strict=True):
                for name in NAMES:
                    p_true = getattr(t, name)
                    if p_true is None:
                        continue
                    lo, hi = getattr(c, f"{name}_band")
                    inside.setdefault((c.component, name), []).append(lo <= p_true <= hi)
                    truth[(c.component, name)] = p_true
    return truth, inside


@pytest.mark.parametrize("speed, sigma_u, records", [(20.0, 1.5, 10), (12.0, 1.8, 10)])
def test_the_true_probability_falls_inside_the_band_about_90_percent_of_the_time(speed, sigma_u, records):
    truth, inside = _coverage(WindState(speed, sigma_u, None, None, *PAPER_SCALES_M), records)
    checked = {k: float(np.mean(v)) for k, v in inside.items() if 1e-6 < truth[k] < 0.999}
    assert len(checked) >= 5, truth
    n = records * 10
    # 100 windows: a 90 % band's coverage has a standard error of 3 %; 0.80 is more than three below
    for key, cov in checked.items():
        assert 0.80 <= cov <= 0.98, (key, truth[key], cov, n)
    mean = float(np.mean(list(checked.values())))
    assert 0.84 <= mean <= 0.95, checked
