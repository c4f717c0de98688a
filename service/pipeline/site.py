"""The pipeline: wind samples in, estimates, loads, probabilities and alert transitions out.

One :class:`SitePipeline` per site, driven only by the samples' own timestamps (event time):
the estimator publishes an estimate each cadence; each sufficient estimate reruns the modal
random response at that wind state; exceedance probabilities over the exposure time feed the
alert rules. It does no I/O: the live service feeds it from Zenoh and replay from MCAP, and both
hand its events to the same sinks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.special

from moorwatch.model.alerts import AlertBank, AlertRule, Transition
from moorwatch.model.analysis import analyze, load_columns
from moorwatch.model.assembly import Structure
from moorwatch.model.exceedance import (
    davenport_peak_factor,
    exceedance_probabilities,
    two_sided_exceedance_probabilities,
)
from moorwatch.model.moments import SpectralMoments, rice_rate_hz
from moorwatch.model.table import ResponseTable
from moorwatch.model.turbulence import PAPER_SCALES_M, WindState
from moorwatch.model.wind import QualityConfig, SampleBatch, WindEstimate, WindEstimator
from moorwatch.service.pipeline.protocol import AlertMessage, ComponentLoad, EstimateMessage, LoadsMessage, none_if_nan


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
    method: str = "complex"
    scales: str = "paper"
    response: str = "table"
    grid_points: int = 640
    peak_points: int = 100
    thresholds: AlertThresholds = field(default_factory=AlertThresholds)
    quality: QualityConfig = field(default_factory=QualityConfig)


@dataclass
class Events:
    """What one call produced, in event-time order within each list."""

    estimates: list[EstimateMessage] = field(default_factory=list)
    loads: list[LoadsMessage] = field(default_factory=list)
    alerts: list[AlertMessage] = field(default_factory=list)
    _json: dict[int, bytes] = field(default_factory=dict, repr=False, compare=False)

    def extend(self, other: Events) -> None:
        self.estimates += other.estimates
        self.loads += other.loads
        self.alerts += other.alerts

    def encoded(self, msg: EstimateMessage | LoadsMessage | AlertMessage) -> bytes:
        """A message's JSON, encoded once for every sink that sends it (MCAP, Zenoh)."""
        key = id(msg)
        out = self._json.get(key)
        if out is None:
            out = self._json[key] = msg.model_dump_json().encode()
        return out


def alert_message(site: str, tr: Transition, current: bool = False) -> AlertMessage:
    r = tr.rule
    return AlertMessage(site=site, identity=tr.identity, component=r.component, kind=r.kind, severity=r.severity,
                        from_state=tr.from_state, to_state=tr.to_state, time_ns=tr.time_ns,
                        probability=tr.probability, peak_probability=tr.peak_probability,
                        started_ns=tr.started_ns, ended_ns=tr.ended_ns, current=current)


def estimate_message(e: WindEstimate) -> EstimateMessage:
    return EstimateMessage(
        site=e.site, time_ns=e.time_ns, window_start_ns=e.start_ns, mean_speed_m_s=none_if_nan(e.mean_speed_m_s),
        direction_deg=none_if_nan(e.direction_deg), sigma_u_m_s=none_if_nan(e.sigma_u_m_s),
        sigma_v_m_s=none_if_nan(e.sigma_v_m_s), sigma_w_m_s=none_if_nan(e.sigma_w_m_s),
        turbulence_intensity=none_if_nan(e.turbulence_intensity), count=e.count, availability=e.availability,
        integral_time_s=e.integral_time_s, length_scale_u_m=e.length_scale_u_m,
        length_scale_rel_uncertainty=e.length_scale_rel_uncertainty,
        sigma_u_rel_uncertainty=e.sigma_u_rel_uncertainty, sufficient=e.sufficient, flags=list(e.flags))


def table_key(s: SiteSettings) -> tuple:
    """Sites whose keys are equal can share one response table."""
    return (id(s.structure), s.method, s.k_design, s.grid_points, s.peak_points)


def response_table(s: SiteSettings) -> ResponseTable:
    return ResponseTable(s.structure, s.method, PAPER_SCALES_M, s.k_design, grid_points=s.grid_points,
                         peak_points=s.peak_points)


def point_and_peak(mean: np.ndarray, m0: np.ndarray, m2: np.ndarray, limit: np.ndarray,
                   exposure_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per component (arrays (o,)): the point-in-time probability of |load| beyond ``limit``,
    1 - Phi(r_up) + Phi(-r_down) (:func:`moorwatch.model.exceedance.point_probability` both ways), that of
    tension below zero, Phi(-mean/sigma), and Davenport's expected maximum over the exposure,
    mean + g sigma (:func:`moorwatch.model.exceedance.davenport_peak_factor` of Rice's
    :func:`moorwatch.model.moments.rice_rate_hz` times the exposure), all vectorised."""
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.sqrt(m0)
        live = m0 > 0
        up = np.where(live, (limit - mean) / sigma, np.where(limit > mean, np.inf, -np.inf))
        dn = np.where(live, (mean + limit) / sigma, np.where(-limit < mean, np.inf, -np.inf))
        zero = np.where(live, mean / sigma, np.where(mean > 0, np.inf, -np.inf))
        over = scipy.special.ndtr(-up) + scipy.special.ndtr(-dn)
        slack = scipy.special.ndtr(-zero)
        peak = davenport_peak_factor(rice_rate_hz(m0, m2) * exposure_s)
    return over, slack, mean + peak * sigma


class SitePipeline:
    """Estimator, response, exceedance and alerts for one site (see the module docstring)."""

    def __init__(self, settings: SiteSettings, table: ResponseTable | None = None):
        """``table``: a response table to share with other sites of the same model, method,
        scales and design factor (see :func:`response_table`); made here when None."""
        self.settings = s = settings
        if s.response not in ("table", "exact"):
            raise ValueError(f"site {s.site!r}: response = {s.response!r}: expected 'table' or 'exact'")
        self.table = None
        if s.response == "table" and s.scales == "paper" and s.method != "uncoupled":
            self.table = table if table is not None else response_table(s)
        self.estimator = WindEstimator(s.site, s.rate_hz, s.heading_deg, s.window_s, s.cadence_s,
                                       quality=s.quality)
        names = list(s.structure.output_names)
        unknown = sorted(set(s.limits) - set(names))
        if unknown:
            raise ValueError(f"site {s.site!r}: limits name components {unknown} that the model does not "
                             f"have; expected some of {names}")
        self.components = names
        tension = dict(zip(names, s.structure.output_tension_only.tolist(), strict=True))
        th = s.thresholds
        rules: list[AlertRule] = []
        self._rule_index: list[int] = []  # index into the probability vector per rule
        self.limit_vec = np.array([s.limits.get(n, math.nan) for n in names])
        for i, n in enumerate(names):
            if n in s.limits:
                for sev, thr in (("warning", th.overload_warning), ("critical", th.overload_critical)):
                    rules.append(AlertRule(s.site, n, "overload", sev, thr, th.for_s, th.clear_s, th.hysteresis))
                    self._rule_index.append(i)
            if tension[n]:
                for sev, thr in (("warning", th.slack_warning), ("critical", th.slack_critical)):
                    rules.append(AlertRule(s.site, n, "slack", sev, thr, th.for_s, th.clear_s, th.hysteresis))
                    self._rule_index.append(len(names) + i)
        self.tension = np.array([tension[n] for n in names])
        # per update constants: the limits and the flags as lists
        has = np.isfinite(self.limit_vec)
        self._has_limit = has
        self._limit0 = np.where(has, self.limit_vec, 0.0)
        self._has_list, self._tension_list = has.tolist(), self.tension.tolist()
        self._limit_list = self.limit_vec.tolist()
        self.bank = AlertBank(rules)
        self.alerts_version = 0  # counts the updates that changed an alert state (for status caches)
        self.last_loads: LoadsMessage | None = None
        self.last_estimate: EstimateMessage | None = None

    # ---- inputs --------------------------------------------------------------------------
    def feed(self, batch: SampleBatch) -> Events:
        return self.complete(self.estimator.feed(batch))

    def advance(self, time_ns: int) -> Events:
        """Event time has reached ``time_ns`` with no further samples (end of a log)."""
        return self.complete(self.estimator.advance(time_ns))

    # ---- per estimate --------------------------------------------------------------------
    def needs_loads(self, e: WindEstimate) -> bool:
        """An insufficient or calm estimate is never used for probabilities (alerts go no_data)."""
        return bool(e.sufficient and e.mean_speed_m_s > 0.5)

    def complete(self, estimates: list[WindEstimate], loads: list | None = None) -> Events:
        """The events of ``estimates`` (in order): their messages, loads and alert transitions.
        ``loads``: the :func:`compute_loads` results of those that :meth:`needs_loads`, in
        order, when the caller computed them with other sites' (computed here when None)."""
        if loads is None:
            loads = compute_loads([(self, e) for e in estimates if self.needs_loads(e)])
        ev = Events()
        it = iter(loads)
        for e in estimates:
            msg = estimate_message(e)
            self.last_estimate = msg
            ev.estimates.append(msg)
            if not self.needs_loads(e):
                ev.alerts += [alert_message(self.settings.site, t) for t in self.bank.update(None, e.time_ns)]
                continue
            lmsg, probs = next(it)
            self.last_loads = lmsg
            ev.loads.append(lmsg)
            ev.alerts += [alert_message(self.settings.site, t)
                          for t in self.bank.update(probs[self._rule_index], e.time_ns)]
        if ev.alerts:
            self.alerts_version += 1
        return ev

    def wind_state(self, e: WindEstimate) -> WindState:
        su = e.sigma_u_m_s
        sv = e.sigma_v_m_s
        sw = e.sigma_w_m_s if e.sigma_w_m_s is not None else None
        if self.settings.scales == "estimated" and e.length_scale_u_m:
            lu = e.length_scale_u_m
            lv, lw = lu * PAPER_SCALES_M[1] / PAPER_SCALES_M[0], lu * PAPER_SCALES_M[2] / PAPER_SCALES_M[0]
        else:
            lu, lv, lw = PAPER_SCALES_M
        return WindState(e.mean_speed_m_s, su, sv, sw, lu, lv, lw)

    def _message(self, e: WindEstimate, wind: WindState, row: dict[str, list]) -> LoadsMessage:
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


def compute_loads(jobs: list[tuple[SitePipeline, WindEstimate]]) -> list[tuple[LoadsMessage, np.ndarray]]:
    """The loads message and the alert rules' probability vector of each (pipeline, estimate),
    in order: the modal random response at the estimate's wind state (the site's response
    table, else :func:`moorwatch.model.analysis.analyze`), then the exceedance probabilities over the
    exposure (overload: |load| beyond the limit, the two-sided first passage out of [-limit, limit];
    slack: tension below zero), the point-in-time probabilities and the expected maxima.

    The sites of one model go through each step together, as arrays (sites, outputs), by
    element-wise operations only: a site's numbers are the same to the bit whether it is
    computed alone (replay, one message at a time) or in a burst with others (the live
    service), which tests/test_pipeline.py checks."""
    out: list = [None] * len(jobs)
    groups: dict[int, list[int]] = {}
    for i, (pipe, _) in enumerate(jobs):
        groups.setdefault(id(pipe.settings.structure), []).append(i)
    for idx in groups.values():
        pipes = [jobs[i][0] for i in idx]
        winds = [p.wind_state(jobs[i][1]) for p, i in zip(pipes, idx, strict=True)]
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
            res = analyze(s.structure, winds[k], s.method, k_design=s.k_design, describe_modes=0,  # type: ignore[arg-type]
                          grid_points=s.grid_points, peak_points=s.peak_points)
            m = res.moments
            static[k], mom[k] = res.static.outputs, (m.m0, m.m1, m.m2, m.m4)
        k_design = np.array([p.settings.k_design for p in pipes])[:, None]
        exposure = np.array([p.settings.exposure_s for p in pipes])[:, None]
        moments = SpectralMoments(mom[:, 0], mom[:, 1], mom[:, 2], mom[:, 3])
        cols = load_columns(structure, static, moments, k_design)
        m0, m1, m2 = moments.m0, moments.m1, moments.m2
        limits = np.stack([p._limit0 for p in pipes])
        has = np.stack([p._has_limit for p in pipes])
        # overload: |load| beyond the limit, the band [-limit, limit] left at least once (two-sided)
        p_over = np.where(has, two_sided_exceedance_probabilities(static, m0, m1, m2, limits, -limits, exposure),
                          np.nan)
        p_low = exceedance_probabilities(static, m0, m1, m2, 0.0, exposure, False)  # tension below zero
        p_slack = np.where(pipes[0].tension, p_low, np.nan)
        now_over, now_slack, emax = point_and_peak(static, m0, m2, limits, exposure)
        lists = {"static": static.tolist(), "rms": cols.rms.tolist(), "design": cols.design.tolist(),
                 "ups": cols.upcrossing_rate_hz.tolist(), "valid": cols.linear_valid.tolist(),
                 "p_over": p_over.tolist(), "p_slack": p_slack.tolist(), "now_over": now_over.tolist(),
                 "now_slack": now_slack.tolist(), "emax": emax.tolist()}
        # what the alert rules read: one probability per (component, kind), overloads first, then
        # slack, as SitePipeline._rule_index expects
        probs = np.nan_to_num(np.concatenate([p_over, p_slack], axis=1), nan=0.0)
        for k, (p, i) in enumerate(zip(pipes, idx, strict=True)):
            out[i] = (p._message(jobs[i][1], winds[k], {key: val[k] for key, val in lists.items()}), probs[k])
    return out
