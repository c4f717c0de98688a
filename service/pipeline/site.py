"""One site's pipeline: wind samples in, estimates, loads, probabilities and alert transitions out.

One :class:`SitePipeline` per site, driven only by the samples' own timestamps (event time):
the estimator publishes an estimate each cadence; each sufficient estimate reruns the modal
random response at that wind state (:func:`compute_loads`, the one loads step, for one site or
a burst of many); exceedance probabilities over the exposure time feed the alert rules. It does
no I/O: the monitor (``moorwatch.service.pipeline.monitor``) runs it for the live service and
for replay alike, and hands its events to the sinks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from moorwatch.model.alerts import AlertBank, AlertRule, Transition
from moorwatch.model.analysis import Method, analyze, load_columns
from moorwatch.model.assembly import Structure
from moorwatch.model.exceedance import (
    exceedance_probabilities,
    expected_maxima,
    point_probabilities,
    two_sided_exceedance_probabilities,
)
from moorwatch.model.moments import SpectralMoments
from moorwatch.model.table import ResponseTable
from moorwatch.model.turbulence import PAPER_SCALES_M, WindState
from moorwatch.model.wind import Fed, QualityConfig, SampleBatch, WindEstimate, WindEstimator
from moorwatch.service.pipeline.errors import ConfigError
from moorwatch.service.pipeline.events import Events, alert_message, estimate_message
from moorwatch.service.pipeline.protocol import AlertMessage, ComponentLoad, LoadsMessage

#: 'table': the response through :class:`moorwatch.model.table.ResponseTable`; 'exact': a rerun
ResponseMode = Literal["table", "exact"]
#: 'paper': the paper's integral scales; 'estimated': the estimator's L_u with the paper's ratios
Scales = Literal["paper", "estimated"]


@dataclass(frozen=True)
class AlertThresholds:
    """Probability thresholds (within the exposure time) and hold times (s)."""

    overload_warning: float = 0.01
    overload_critical: float = 0.10
    slack_warning: float = 0.05
    slack_critical: float = 0.30
    for_s: float = 10.0
    clear_s: float = 60.0
    hysteresis: float = 0.5


@dataclass(frozen=True)
class SiteSettings:
    """Everything one site's pipeline needs. ``limits``: component -> allowable magnitude
    (N or N m; overload is |load| beyond it); components that are tension-only also get slack
    rules. ``scales``: 'paper' uses the paper's 170/98/53 m integral scales, 'estimated' the
    estimator's L_u (with the paper's L_v/L_u and L_w/L_u ratios). ``response``: 'table' reuses
    the response through :class:`moorwatch.model.table.ResponseTable` (within about 1e-4 of an exact
    rerun; it runs the exact analysis wherever the table does not apply), 'exact' reruns
    :func:`moorwatch.model.analysis.analyze` at every update. ``grid_points``, ``peak_points``: the
    frequency grid of both (four times analyze's default: with twice it, line_2's RMS of the
    recalibrated model near 29.8 m/s moved by 8e-4 from one speed to the next, and a 4-sigma
    probability by 1.3 %; with four times, 2e-5)."""

    site: str
    structure: Structure
    limits: dict[str, float]
    rate_hz: float = 20.0
    heading_deg: float = 0.0
    window_s: float = 600.0
    cadence_s: float = 1.0
    exposure_s: float = 600.0
    k_design: float = 3.0
    method: Method = "complex"
    scales: Scales = "paper"
    response: ResponseMode = "table"
    grid_points: int = 640
    peak_points: int = 100
    thresholds: AlertThresholds = field(default_factory=AlertThresholds)
    quality: QualityConfig = field(default_factory=QualityConfig)


def table_key(s: SiteSettings) -> tuple:
    """Sites whose keys are equal can share one response table."""
    return (id(s.structure), s.method, s.k_design, s.grid_points, s.peak_points)


def response_table(s: SiteSettings) -> ResponseTable:
    return ResponseTable(s.structure, s.method, PAPER_SCALES_M, s.k_design, grid_points=s.grid_points,
                         peak_points=s.peak_points)


class LoadJob(NamedTuple):
    """One update whose loads are wanted: the site's pipeline and its estimate."""

    pipeline: SitePipeline
    estimate: WindEstimate


class SiteLoads(NamedTuple):
    """The loads of one update: its message and what the alert rules read, ``probabilities``
    (2 o,) over the window's exposure: per component the overload probability (0 without a
    limit), then per component the slack probability (0 where the component is not a line)."""

    message: LoadsMessage
    probabilities: NDArray[np.float64]


class SitePipeline:
    """Estimator, response, exceedance and alerts for one site (see the module docstring).

    Per component (arrays (o,) in the model's output order, :attr:`components`): ``limits``
    (N or N m; NaN without one), ``has_limit``, ``tension`` (tension-only: a line, with slack
    rules); ``rule_index`` (rules,) maps each alert rule to its entry of
    :attr:`SiteLoads.probabilities`."""

    def __init__(self, settings: SiteSettings, table: ResponseTable | None = None):
        """``table``: a response table to share with other sites of the same model, method,
        scales and design factor (see :func:`response_table`); made here when None."""
        self.settings = s = settings
        if s.response not in ("table", "exact"):
            raise ConfigError(f"site {s.site!r}: response = {s.response!r}: expected 'table' or 'exact'")
        self.table = None
        if s.response == "table" and s.scales == "paper" and s.method != "uncoupled":
            self.table = table if table is not None else response_table(s)
        self.estimator = WindEstimator(s.site, s.rate_hz, s.heading_deg, s.window_s, s.cadence_s,
                                       quality=s.quality)
        names = list(s.structure.output_names)
        unknown = sorted(set(s.limits) - set(names))
        if unknown:
            raise ConfigError(f"site {s.site!r}: limits name components {unknown} that the model does not "
                              f"have; expected some of {names}")
        self.components = names
        tension = dict(zip(names, s.structure.output_tension_only.tolist(), strict=True))
        th = s.thresholds
        rules: list[AlertRule] = []
        index: list[int] = []
        for i, n in enumerate(names):
            if n in s.limits:
                for sev, thr in (("warning", th.overload_warning), ("critical", th.overload_critical)):
                    rules.append(AlertRule(s.site, n, "overload", sev, thr, th.for_s, th.clear_s, th.hysteresis))
                    index.append(i)
            if tension[n]:
                for sev, thr in (("warning", th.slack_warning), ("critical", th.slack_critical)):
                    rules.append(AlertRule(s.site, n, "slack", sev, thr, th.for_s, th.clear_s, th.hysteresis))
                    index.append(len(names) + i)
        self.rule_index = np.array(index, dtype=np.intp)
        self.limits = np.array([s.limits.get(n, math.nan) for n in names])
        self.has_limit = np.isfinite(self.limits)
        self.tension = np.array([tension[n] for n in names])
        # the same as lists, for the messages' per-component loop
        self._has_list, self._tension_list = self.has_limit.tolist(), self.tension.tolist()
        self._limit_list = self.limits.tolist()
        self.bank = AlertBank(rules)
        self.alerts_version = 0  # counts the updates that changed an alert state (for status caches)
        self.last_loads: LoadsMessage | None = None
        self.last_estimate = None

    # ---- the steps -----------------------------------------------------------------------
    def estimate(self, batch: SampleBatch, received_ns: int | None = None) -> Fed:
        """Step 1: the estimator takes ``batch``, received at ``received_ns`` (wall clock, ns;
        samples stamped more than ``quality.max_future_s`` after it are rejected as 'future');
        the estimates it published and each sample's verdict."""
        return self.estimator.feed(batch, received_ns)

    def needs_loads(self, e: WindEstimate) -> bool:
        """Step 2 applies: an insufficient or calm estimate is never used for probabilities
        (alerts go no_data)."""
        return bool(e.sufficient and e.mean_speed_m_s > 0.5)

    def complete(self, estimates: list[WindEstimate], loads: list[SiteLoads]) -> Events:
        """Step 3: the events of ``estimates`` (in order): their messages, loads and alert
        transitions. ``loads``: the :func:`compute_loads` results of those that
        :meth:`needs_loads`, in order."""
        ev = Events()
        it = iter(loads)
        site = self.settings.site
        for e in estimates:
            msg = estimate_message(e)
            self.last_estimate = msg
            ev.estimates.append(msg)
            if not self.needs_loads(e):
                ev.alerts += [alert_message(site, t) for t in self.bank.update(None, e.time_ns)]
                continue
            lmsg, probs = next(it)
            self.last_loads = lmsg
            ev.loads.append(lmsg)
            ev.alerts += [alert_message(site, t) for t in self.bank.update(probs[self.rule_index], e.time_ns)]
        if ev.alerts:
            self.alerts_version += 1
        return ev

    def feed(self, batch: SampleBatch) -> Events:
        """The three steps for this site alone (what the monitor does for a burst of sites)."""
        estimates = self.estimate(batch).estimates
        return self.complete(estimates, compute_loads([LoadJob(self, e) for e in estimates if self.needs_loads(e)]))

    def advance(self, time_ns: int) -> Events:
        """Event time has reached ``time_ns`` with no further samples (end of a log)."""
        estimates = self.estimator.advance(time_ns)
        return self.complete(estimates, compute_loads([LoadJob(self, e) for e in estimates if self.needs_loads(e)]))

    # ---- pieces ----------------------------------------------------------------------------
    def wind_state(self, e: WindEstimate) -> WindState:
        """The wind state the response is computed at: the estimate's mean speed and sigmas, and
        the integral scales by :attr:`SiteSettings.scales`."""
        if self.settings.scales == "estimated" and e.length_scale_u_m:
            lu = e.length_scale_u_m
            lv, lw = lu * PAPER_SCALES_M[1] / PAPER_SCALES_M[0], lu * PAPER_SCALES_M[2] / PAPER_SCALES_M[0]
        else:
            lu, lv, lw = PAPER_SCALES_M
        return WindState(e.mean_speed_m_s, e.sigma_u_m_s, e.sigma_v_m_s, e.sigma_w_m_s, lu, lv, lw)

    def loads_message(self, e: WindEstimate, wind: WindState, row: dict[str, list]) -> LoadsMessage:
        """The loads message of one update from its row of :func:`compute_loads`'s arrays (as
        lists)."""
        s = self.settings
        comps = []
        has, line = self._has_list, self._tension_list
        # validated (pydantic's validator in Rust costs less than its Python model_construct)
        for i, (name, unit, st, rms, des, ups, lim, po, ps, no, ns, em, ok) in enumerate(zip(
                self.components, s.structure.output_units, row["static"], row["rms"], row["design"], row["ups"],
                self._limit_list, row["p_over"], row["p_slack"], row["now_over"], row["now_slack"], row["emax"],
                row["valid"], strict=True)):
            comps.append(ComponentLoad(
                component=name, unit=unit, static=st, rms=rms, design=des, upcrossing_rate_hz=ups,
                limit=lim if has[i] else None, p_overload=po if has[i] else None, p_slack=ps if line[i] else None,
                p_overload_now=no if has[i] else None, p_slack_now=ns if line[i] else None, expected_max=em,
                linear_valid=ok))
        sv = wind.sigmas_m_s
        return LoadsMessage(v=1, site=s.site, time_ns=e.time_ns, exposure_s=s.exposure_s,
                            wind_m_s=wind.mean_speed_m_s, sigma_u_m_s=sv[0], sigma_v_m_s=sv[1], sigma_w_m_s=sv[2],
                            method=s.method, components=comps)

    def current_alerts(self) -> list[AlertMessage]:
        """The present state of every rule, for late joiners."""
        out = []
        for rule, st in zip(self.bank.rules, self.bank.states, strict=True):
            tr = Transition(rule.identity, rule, st.state, st.state, st.since_ns or 0, None, st.peak_probability,
                            st.started_ns, None, st.episode)
            out.append(alert_message(self.settings.site, tr, current=True))
        return out


def compute_loads(jobs: list[LoadJob]) -> list[SiteLoads]:
    """The loads of each update, in order: the modal random response at the estimate's wind
    state (the site's response table, else :func:`moorwatch.model.analysis.analyze`), then over
    the exposure the exceedance probabilities (overload: |load| beyond the limit, the two-sided
    first passage out of [-limit, limit]; slack: tension below zero), the point-in-time
    probabilities (:func:`moorwatch.model.exceedance.point_probabilities`) and the expected
    maxima (:func:`moorwatch.model.exceedance.expected_maxima`).

    The updates of one model go through each step together, as arrays (updates, outputs), by
    element-wise operations only: a site's numbers are the same to the bit whether it is
    computed alone (replay, one message at a time) or in a burst with others (the live
    service), which tests/test_pipeline.py checks."""
    out: list = [None] * len(jobs)
    groups: dict[int, list[int]] = {}
    for i, job in enumerate(jobs):
        groups.setdefault(id(job.pipeline.settings.structure), []).append(i)
    for idx in groups.values():
        pipes = [jobs[i].pipeline for i in idx]
        winds = [p.wind_state(jobs[i].estimate) for p, i in zip(pipes, idx, strict=True)]
        structure = pipes[0].settings.structure
        n, o = len(idx), len(structure.output_names)
        static, mom = np.zeros((n, o)), np.zeros((n, 4, o))
        done = np.zeros(n, bool)
        tables: dict[int, list[int]] = {}
        for k, p in enumerate(pipes):
            if p.table is not None:
                tables.setdefault(id(p.table), []).append(k)
        for ks in tables.values():
            got = pipes[ks[0]].table.evaluate_many([winds[k] for k in ks])  # type: ignore[union-attr]
            static[ks], mom[ks], done[ks] = got.static, got.moments, got.ok
        for k in np.flatnonzero(~done):  # no table, or outside it: the exact analysis
            s = pipes[k].settings
            res = analyze(s.structure, winds[k], s.method, k_design=s.k_design, describe_modes=0,
                          grid_points=s.grid_points, peak_points=s.peak_points)
            m = res.moments
            static[k], mom[k] = res.static.outputs, (m.m0, m.m1, m.m2, m.m4)
        k_design = np.array([p.settings.k_design for p in pipes])[:, None]
        exposure = np.array([p.settings.exposure_s for p in pipes])[:, None]
        moments = SpectralMoments(mom[:, 0], mom[:, 1], mom[:, 2], mom[:, 3])
        cols = load_columns(structure, static, moments, k_design)
        m0, m1, m2 = moments.m0, moments.m1, moments.m2
        has = np.stack([p.has_limit for p in pipes])
        limits = np.where(has, np.stack([p.limits for p in pipes]), 0.0)
        # overload: |load| beyond the limit, the band [-limit, limit] left at least once (two-sided)
        p_over = np.where(has, two_sided_exceedance_probabilities(static, m0, m1, m2, limits, -limits, exposure),
                          np.nan)
        p_low = exceedance_probabilities(static, m0, m1, m2, 0.0, exposure, False)  # tension below zero
        p_slack = np.where(pipes[0].tension, p_low, np.nan)
        now_over = point_probabilities(static, m0, limits, True) + point_probabilities(static, m0, -limits, False)
        now_slack = point_probabilities(static, m0, 0.0, False)
        emax = expected_maxima(static, m0, m2, exposure)
        lists = {"static": static.tolist(), "rms": cols.rms.tolist(), "design": cols.design.tolist(),
                 "ups": cols.upcrossing_rate_hz.tolist(), "valid": cols.linear_valid.tolist(),
                 "p_over": p_over.tolist(), "p_slack": p_slack.tolist(), "now_over": now_over.tolist(),
                 "now_slack": now_slack.tolist(), "emax": emax.tolist()}
        # what the alert rules read (SiteLoads.probabilities): overloads first, then slack
        probs = np.nan_to_num(np.concatenate([p_over, p_slack], axis=1), nan=0.0)
        for k, (p, i) in enumerate(zip(pipes, idx, strict=True)):
            row = {key: val[k] for key, val in lists.items()}
            out[i] = SiteLoads(p.loads_message(jobs[i].estimate, winds[k], row), probs[k])
    return out
