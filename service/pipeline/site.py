"""One site's pipeline: wind samples in, estimates, loads, probabilities and alert transitions out.

One :class:`SitePipeline` per site, driven only by the samples' own timestamps (event time):
the estimator publishes an estimate each cadence; each sufficient estimate reruns the modal
random response at that wind state (:func:`compute_loads`, the one loads step, for one site or
a burst of many); exceedance probabilities over the exposure time feed the alert rules. It does
no I/O: the monitor (``moorwatch.service.pipeline.monitor``) runs it for the live service and
for replay alike, and hands its events to the sinks.
"""

from __future__ import annotations

import functools
import itertools
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
import pydantic_core
from numpy.typing import NDArray
from scipy.special import ndtr, ndtri

from moorwatch.model.alerts import AlertBank, AlertRule, Transition
from moorwatch.model.analysis import LoadColumns, Method, analyze, load_columns, zero_by_symmetry
from moorwatch.model.assembly import Structure
from moorwatch.model.errors import AnalysisInputError
from moorwatch.model.exceedance import expected_maxima, limit_and_slack_probabilities
from moorwatch.model.moments import SpectralMoments
from moorwatch.model.rules import ConditionRule, RuleSettings, inhibited, resolve_rules
from moorwatch.model.table import ResponseTable
from moorwatch.model.turbulence import PAPER_SCALES_M, WindState
from moorwatch.model.wind import Fed, QualityConfig, SampleBatch, WindEstimate, WindEstimator
from moorwatch.service.pipeline.errors import ConfigError
from moorwatch.service.pipeline.events import Events, alert_message, estimate_message
from moorwatch.service.pipeline.protocol import (
    VERSION,
    AlertMessage,
    ComponentLoad,
    EstimateRecord,
    LoadsMessage,
    LoadsRecord,
    SilenceMessage,
)

#: 'table': the response through :class:`moorwatch.model.table.ResponseTable`; 'exact': a rerun
ResponseMode = Literal["table", "exact"]
#: 'paper': the paper's integral scales; 'estimated': the estimator's L_u with the paper's ratios
Scales = Literal["paper", "estimated"]

#: z of the probability band's ends: 5 and 95 % of a normal variable
BAND_Z = 1.6448536269514722


@dataclass(frozen=True)
class SiteSettings:
    """Everything one site's pipeline needs. ``limits``: component -> allowable magnitude
    (N or N m; overload is |load| beyond it), None or absent: not monitored for overload (see
    :func:`moorwatch.model.rules.resolve_limits`); ``rules``: the resolved rule of each
    condition (:func:`moorwatch.model.rules.resolve_rules`; empty: :func:`default_rules`).
    ``scales``: 'paper' uses the paper's 170/98/53 m integral scales, 'estimated' the
    estimator's L_u (with the paper's L_v/L_u and L_w/L_u ratios). ``response``: 'table' reuses
    the response through :class:`moorwatch.model.table.ResponseTable` (within about 1e-4 of an exact
    rerun; it runs the exact analysis wherever the table does not apply), 'exact' reruns
    :func:`moorwatch.model.analysis.analyze` at every update. ``grid_points``, ``peak_points``: the
    frequency grid of both, twice analyze's default (about 1,050 points): from 5 to 40 m/s every
    RMS within 3.3e-5 and every crossing rate within 1.2e-4 of a grid eight times finer (analyze's
    default: 5.1e-4 and 1.9e-3), and from 29 to 30.6 m/s in 0.02 m/s steps the RMS's logarithm
    smooth to 1.5e-6 in its second difference (benchmarks/bench_grid.py). (Before the grid was
    made smooth and put on the poles, 640 + 100 points per mode were needed for 4.7e-5: twice
    analyze's default then let line_2's RMS jump by 8e-4 from one speed to the next near 29.8
    m/s.)"""

    site: str
    structure: Structure
    limits: dict[str, float | None]
    rate_hz: float = 20.0
    heading_deg: float = 0.0
    window_s: float = 600.0
    cadence_s: float = 1.0
    exposure_s: float = 600.0
    k_design: float = 3.0
    method: Method = "complex"
    scales: Scales = "paper"
    response: ResponseMode = "table"
    grid_points: int = 320
    peak_points: int = 50
    rules: tuple[ConditionRule, ...] = ()
    quality: QualityConfig = field(default_factory=QualityConfig)
    #: the band's z: 1.645 for 5 to 95 %
    band_z: float = BAND_Z


def default_rules(site: str, structure: Structure, limits: dict[str, float | None],
                  *layers: tuple[str, tuple[RuleSettings, ...]]) -> tuple[ConditionRule, ...]:
    """The rules of a site: the built-in defaults, the model file's ``[[monitoring.rules]]``,
    then ``layers`` (the site's own). Raises :class:`ConfigError` (see
    :func:`moorwatch.model.rules.resolve_rules`)."""
    try:
        return tuple(resolve_rules(site, structure.output_names, structure.output_tension_only.tolist(), limits,
                                   [("model file", structure.spec.monitoring.rules), *layers]))
    except AnalysisInputError as exc:
        raise ConfigError(f"site {site!r}: {exc}") from exc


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


#: the order of the probabilities in :attr:`SiteLoads.probabilities`, each (o,)
PROBABILITY_BLOCKS = (("overload", "exposure"), ("slack", "exposure"), ("overload", "now"), ("slack", "now"))


class SiteLoads(NamedTuple):
    """The loads of one update: its message and what the alert rules read, ``probabilities``
    (8 o,): the central values, then the band's upper ends, each in the blocks of
    :data:`PROBABILITY_BLOCKS` (overload within the exposure, slack within the exposure,
    overload now, slack now), each block per component in the model's order (0 without a
    limit, or where the component is not a line)."""

    message: LoadsRecord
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
        self.component_index = {n: i for i, n in enumerate(names)}
        tension = dict(zip(names, s.structure.output_tension_only.tolist(), strict=True))
        o = len(names)
        self.conditions = s.rules or default_rules(s.site, s.structure, s.limits)
        rules: list[AlertRule] = []
        index: list[int] = []
        for c in self.conditions:
            if not c.enabled:
                continue
            if c.component not in tension:
                raise ConfigError(f"site {s.site!r}: a rule names component {c.component!r}, which the model does "
                                  f"not have; expected one of {names}")
            at = (PROBABILITY_BLOCKS.index((c.kind, c.basis)) * o + names.index(c.component)
                  + (4 * o if c.bound == "upper" else 0))
            for sev, thr in (("warning", c.warning), ("critical", c.critical)):
                rules.append(AlertRule(s.site, c.component, c.kind, sev, thr, c.for_s, c.clear_s, c.hysteresis,
                                       condition=c))
                index.append(at)
        # each warning's critical sibling (rules come in pairs), for the inhibition
        self._critical_of = {rules[j].identity: j + 1 for j in range(0, len(rules), 2)}
        self.rule_index = np.array(index, dtype=np.intp)
        self.limits = np.array([math.nan if s.limits.get(n) is None else s.limits[n] for n in names])
        self.has_limit = np.isfinite(self.limits)
        self.tension = np.array([tension[n] for n in names])
        self.bank = AlertBank(rules)
        #: silences and acknowledgements in force, by id (:meth:`apply_silence`)
        self.silences: dict[str, SilenceMessage] = {}
        self.alerts_version = 0  # counts the updates that changed an alert state (for status caches)
        self.last_loads: LoadsRecord | None = None
        self.last_estimate: EstimateRecord | None = None

    @functools.cached_property
    def loads_template(self) -> tuple[bytes, Callable]:
        """This site's loads message as a ``bytes %`` template and the getter of its arguments
        (:meth:`LoadsBatch.json`), made once: the settings, limits and lines do not change."""
        return _loads_template(self)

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
        for e in estimates:
            msg = estimate_message(e)
            self.last_estimate = msg
            ev.estimates.append(msg)
            if not self.needs_loads(e):
                ev.alerts += self._alert_messages(self.bank.update(None, e.time_ns), None)
                continue
            lmsg, probs = next(it)
            self.last_loads = lmsg
            ev.loads.append(lmsg)
            ev.alerts += self._alert_messages(self.bank.update(probs[self.rule_index], e.time_ns), lmsg)
        if self.silences and estimates:
            self._prune(estimates[-1].time_ns)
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

    def _alert_messages(self, transitions: list[Transition], loads: LoadsRecord | None) -> list[AlertMessage]:
        """The messages of an update's transitions, each with the condition's inhibition (a
        warning whose critical is active), the component's validity and the band of the
        probability the rule reads (from ``loads``, None with no data)."""
        if not transitions:
            return []
        site = self.settings.site
        states = self.bank.states
        out = []
        # criticals first: where a condition's warning and critical change in the same update, a
        # reader of the stream in order sees the critical before the warning it inhibits (or
        # stops inhibiting); otherwise in the bank's order
        for t in sorted(transitions, key=lambda t: t.rule.severity != "critical"):
            crit = self._critical_of.get(t.identity)
            inh = crit is not None and inhibited(t.rule.severity, states[crit].state)
            comp = loads.component(t.rule.component) if loads is not None else None
            msg = alert_message(site, t, comp, self.settings.exposure_s, inhibited=inh)
            out.append(self._silenced(msg) if self.silences else msg)
        return out

    # ---- silences and acknowledgements -----------------------------------------------------
    def apply_silence(self, m: SilenceMessage) -> None:
        """Take a silence, an acknowledgement or an expiry (as the monitor accepted it: the same
        message replay applies again). An expiry ends its id at once."""
        if m.action == "expire":
            self.silences.pop(m.id, None)
            return
        self.silences[m.id] = m

    def _silenced(self, a: AlertMessage) -> AlertMessage:
        """``a`` with the silence and acknowledgement that hold at its event time."""
        changes: dict = {}
        t = a.time_ns
        for m in self.silences.values():
            if not (m.starts_ns <= t < m.ends_ns and m.component in ("*", a.component) and m.kind in ("*", a.kind)
                    and m.severity in ("*", a.severity)):
                continue
            if m.action == "silence" and "silenced" not in changes:
                changes.update(silenced=True, silence_id=m.id, silenced_until_ns=m.ends_ns)
            elif m.action == "acknowledge" and "acknowledged_by" not in changes:
                changes["acknowledged_by"] = m.by
        return a.model_copy(update=changes) if changes else a

    def _prune(self, t: int) -> None:
        """Drop what has ended by event time ``t``: silences past their end, acknowledgements
        past theirs or of a condition that is no longer active."""
        active = {f["condition"] for f in self.firing_conditions()}
        site = self.settings.site
        for k, m in list(self.silences.items()):
            if t >= m.ends_ns or (m.action == "acknowledge" and f"{site}/{m.component}/{m.kind}" not in active):
                del self.silences[k]

    def silences_status(self) -> list[dict]:
        """The silences and acknowledgements in force (for status)."""
        return [m.model_dump() for m in self.silences.values()]

    def rules_status(self) -> dict:
        """What status shows of the site's monitoring: each component's limit (None: not monitored
        for overload, said explicitly), and each condition's rule (enabled or not, and why)."""
        s = self.settings
        return {"limits": {n: s.limits.get(n) for n in self.components},
                "unmonitored": [n for n in self.components if s.limits.get(n) is None],
                "rules": [{"condition": c.identity, "enabled": c.enabled, "warning": c.warning, "critical": c.critical,
                           "basis": c.basis, "bound": c.bound, "for_s": c.for_s, "clear_s": c.clear_s,
                           "note": c.note} for c in self.conditions]}

    def firing_conditions(self) -> list[dict]:
        """The conditions active now, each at its highest severity (critical inhibits warning)."""
        out = []
        states = self.bank.states
        for j in range(0, len(self.bank.rules), 2):
            w, c = states[j].state, states[j + 1].state
            sev = "critical" if c in ("firing", "recovering") else ("warning" if w in ("firing", "recovering")
                                                                    else None)
            if sev is not None:
                r = self.bank.rules[j]
                out.append({"condition": f"{r.site}/{r.component}/{r.kind}", "severity": sev,
                            "since_ns": states[j].fired_ns, "peak_probability": max(states[j].peak_probability,
                                                                                   states[j + 1].peak_probability)})
        return out

    def current_alerts(self) -> list[AlertMessage]:
        """The present state of every rule, for late joiners."""
        out = []
        comps = {c["component"]: c for c in self.last_loads.data["components"]} if self.last_loads is not None else {}
        states = self.bank.states
        for rule, st in zip(self.bank.rules, states, strict=True):
            tr = Transition(rule.identity, rule, st.state, st.state, st.since_ns or 0, None, st.peak_probability,
                            st.started_ns, None, st.episode)
            crit = self._critical_of.get(rule.identity)
            inh = crit is not None and inhibited(rule.severity, states[crit].state)
            out.append(alert_message(self.settings.site, tr, comps.get(rule.component), self.settings.exposure_s,
                                     current=True, inhibited=inh))
        return out


def _responses(pipes: list[SitePipeline], winds: list[WindState], moved: Moved | None) -> tuple[NDArray, NDArray]:
    """Static (k, n, o) and moments (k, n, 4, o) m0, m1, m2, m4 of each pipe's structure at its
    wind (k = 0) and at each of its moved states (``moved``, k = 1.., from :func:`_moved`).

    The response at the wind and at the moved mean speed (k = 1) comes from the pipe's response
    table where it applies, else the exact analysis. The moved sigmas (k = 2..4) from the
    response at the wind, exactly: a moved sigma_j adds ((sigma_j'/sigma_j)^2 - 1) times gust
    input j's share of the moments (each share goes as sigma_j^2, Eq. 9; the share carries the
    bearing friction's damper at the wind, to first order). Moved scales (``scales =
    'estimated'``) rerun the analysis."""
    if moved is None:
        static0, mom0 = _response_at(pipes, winds, None)
        return static0[None], mom0[None]
    n, o = len(pipes), len(pipes[0].settings.structure.output_names)
    static, mom = np.zeros((1 + moved.count, n, o)), np.zeros((1 + moved.count, n, 4, o))
    shares = np.zeros((2 * n, 4, 3, o))
    at_speed = [w.with_speed(float(u)) for u, w in zip(moved.speed_m_s, winds, strict=True)]
    # the winds and the moved speeds in one call (row by row the same numbers as in two: one
    # table query's fixed cost instead of two), the shares of the first n rows only
    both = _response_at(pipes + pipes, winds + at_speed, shares, n)
    static[:2], mom[:2] = both[0].reshape(2, n, o), both[1].reshape(2, n, 4, o)
    shares = shares[:n]
    s0 = np.array([w.sigmas_m_s for w in winds]).T  # (3, n)
    g = np.where(s0 > 0, (moved.sigmas_m_s / np.where(s0 > 0, s0, 1.0)) ** 2 - 1.0, 0.0)  # (3, n)
    static[2:5] = static[0]
    mom[2:5] = mom[0] + g[:, :, None, None] * np.moveaxis(shares, 2, 0)  # the three inputs at once
    if moved.scales is not None:
        static[5], mom[5] = static[0], mom[0]  # a site whose scales are the paper's: nothing moves
        est = [j for j, p in enumerate(pipes) if p.settings.scales == "estimated"]
        if est:  # the table holds the paper's scales only: the exact analysis answers these
            static[5, est], mom[5, est] = _response_at([pipes[j] for j in est], [moved.scales[j] for j in est], None)
    return static, mom


def _response_at(pipes: list[SitePipeline], winds: list[WindState], shares: NDArray | None,
                 shared_rows: int | None = None) -> tuple[NDArray, NDArray]:
    """Static (n, o) and moments (n, 4, o) of each pipe at its wind: its response table where it
    applies, else the exact analysis; ``shares`` (n, 4, 3, o), when given, filled with each gust
    input's share of the moments in its first ``shared_rows`` rows (default all; the exact
    analysis computes them for those rows only, the table for every row)."""
    n, o = len(pipes), len(pipes[0].settings.structure.output_names)
    if shares is None:
        shared_rows = 0
    elif shared_rows is None:
        shared_rows = n
    static, mom = np.zeros((n, o)), np.zeros((n, 4, o))
    done = np.zeros(n, bool)
    tables: dict[int, list[int]] = {}
    for j, p in enumerate(pipes):
        if p.table is not None:
            tables.setdefault(id(p.table), []).append(j)
    for js in tables.values():
        got = pipes[js[0]].table.evaluate_many([winds[j] for j in js])  # type: ignore[union-attr]
        static[js], mom[js], done[js] = got.static, got.moments, got.ok
        if shares is not None:
            shares[js] = got.shares
    for j in np.flatnonzero(~done).tolist():  # no table, or outside it: the exact analysis
        s = pipes[j].settings
        res = analyze(s.structure, winds[j], s.method, k_design=s.k_design, describe_modes=0,
                      grid_points=s.grid_points, peak_points=s.peak_points, input_moments=j < shared_rows)
        m = res.moments
        static[j], mom[j] = res.static.outputs, (m.m0, m.m1, m.m2, m.m4)
        if j < shared_rows:
            shares[j] = res.input_moments.m[:, :, :o]
    return static, mom


def component_probabilities(static, moments: SpectralMoments, has, limits, line, exposure,
                            survival: bool = False) -> tuple:
    """The published probabilities of ``o`` components at ``n`` wind states: ``static`` (n, o)
    in N or N m, ``moments`` of the dynamic parts (n, o), ``has`` (o,) bool: a limit is set,
    ``limits`` (o,) N or N m (> 0), ``line`` (o,) bool: tension-only, ``exposure`` s. Returns
    (p_over, p_slack, now_over, now_slack), each (n, o): overload is |load| beyond the limit
    (two-sided, within the exposure), slack a line's tension below zero (within the exposure);
    the ``now`` ones are point-in-time. NaN without a limit (overload) or where the component is
    not a line (slack). ``survival``: (those four, their four complements 1 - P), the
    complements computed so that they keep their digits where P is within a few eps of 1 (for
    the bands' probit transform), from the same evaluation."""
    # every probability from one evaluation (limit_and_slack_probabilities: the numbers of the
    # separate exceedance and point-in-time functions, to the bit): overload, |load| beyond the
    # limit, the band [-limit, limit] left at least once (two-sided); slack, tension < 0
    pr = limit_and_slack_probabilities(static, moments.m0, moments.m1, moments.m2, limits, exposure)
    now_over = np.where(has, pr.above_limit + pr.below_minus_limit, np.nan)
    probs = (np.where(has, pr.over, np.nan), np.where(line, pr.slack, np.nan), now_over,
             np.where(line, pr.below_zero, np.nan))
    if not survival:
        return probs
    # within the limits now: the two one-sided tails taken from the far side of the mean
    c_now_over = np.where(has, np.clip(np.where(static >= 0, pr.below_limit - pr.below_minus_limit,
                                                pr.above_minus_limit - pr.above_limit), 0.0, 1.0), np.nan)
    return probs, (np.where(has, pr.not_over, np.nan), np.where(line, pr.not_slack, np.nan), c_now_over,
                   np.where(line, pr.above_zero, np.nan))


#: the Dryden lateral and vertical autocorrelations' integral of rho^2 in units of their
#: integral time: rho(t) = exp(-t/T) (1 - t/(2T)) gives 5/16 (the longitudinal exp(-t/T): 1/2)
_RHO2_TRANSVERSE = 0.3125


def estimate_uncertainties(e: WindEstimate, window_s: float, scales_m: tuple[float, float, float],
                           estimated_scales: bool) -> tuple[float, float, float, float, float]:
    """The standard uncertainties of a window's estimate: of U (m/s) and the relative ones of
    sigma_u, sigma_v, sigma_w and (``estimated_scales``) of the integral scales, from the number
    of independent samples in the window ``window_s`` (s). With the integral time T of u:
    sd(U) = sigma_u sqrt(2 T / W); delta_u = sqrt(T / 2W) (the estimator's
    ``sigma_u_rel_uncertainty``); delta_v, delta_w = sqrt(5/16 T_j / W) with T_j = T L_j / L_u
    (the Dryden transverse correlation); delta_L = the estimator's. Zeros where the estimator
    has no integral time."""
    t = e.integral_time_s
    if not t or not (t > 0) or not math.isfinite(t):
        return 0.0, 0.0, 0.0, 0.0, 0.0
    lu, lv, lw = scales_m
    sd_u = e.sigma_u_m_s * math.sqrt(2.0 * t / window_s)
    du = e.sigma_u_rel_uncertainty or 0.0  # the estimator's sqrt(T / 2W)
    dv = math.sqrt(_RHO2_TRANSVERSE * t * lv / lu / window_s)
    dw = math.sqrt(_RHO2_TRANSVERSE * t * lw / lu / window_s)
    dl = (e.length_scale_rel_uncertainty or 0.0) if estimated_scales else 0.0
    return sd_u, du, dv, dw, dl


@dataclass(frozen=True, slots=True)
class Moved:
    """Each update's wind state moved by one standard uncertainty of each uncertain input
    (:func:`_moved`): ``speed_m_s`` (n,) the mean speed U + sd(U); ``sigmas_m_s`` (3, n) sigma_u,
    sigma_v, sigma_w each times (1 + its relative uncertainty), the others left; ``scales`` the
    states with the integral scales moved (where any site of the call estimates them), else
    None."""

    speed_m_s: NDArray[np.float64]
    sigmas_m_s: NDArray[np.float64]
    scales: list[WindState] | None

    @property
    def count(self) -> int:
        """How many moved states each update has."""
        return 4 if self.scales is None else 5


def _moved(pipes: list[SitePipeline], estimates: list[WindEstimate], winds: list[WindState]) -> Moved:
    """Each update's wind state moved by one standard uncertainty of each uncertain input of its
    estimate (:func:`estimate_uncertainties`): U, sigma_u, sigma_v, sigma_w, and the scales
    where any site of the call estimates them."""
    estimated = any(p.settings.scales == "estimated" for p in pipes)
    n = len(pipes)
    speed = np.empty(n)
    sig = np.empty((3, n))
    scales: list[WindState] | None = [] if estimated else None
    for j, (p, e, w) in enumerate(zip(pipes, estimates, winds, strict=True)):
        s = p.settings
        sd_u, du, dv, dw, dl = estimate_uncertainties(e, s.window_s, w.scales_m, s.scales == "estimated")
        su, sv, sw = w.sigmas_m_s
        speed[j] = w.mean_speed_m_s + sd_u
        sig[0, j], sig[1, j], sig[2, j] = su * (1 + du), sv * (1 + dv), sw * (1 + dw)
        if scales is not None:
            lu, lv, lw = w.scales_m
            scales.append(WindState(w.mean_speed_m_s, su, sv, sw, lu * (1 + dl), lv * (1 + dl), lw * (1 + dl)))
    return Moved(speed, sig, scales)


def _bands(pipes: list[SitePipeline], every: tuple, n: int, spare: tuple) -> tuple[list, list]:
    """The 5 to 95 % band of every probability from ``every`` (the four probability arrays of
    :func:`component_probabilities` over the central states, rows 0..n-1, then each block of n moved
    states of :func:`_moved`) and ``spare``, their complements (``survival=True``): in probit
    space z = Phi^-1(P) the inputs' effects add in quadrature (independent errors, first
    order), and the band is Phi(z -/+ z_band sd_z). Above P = 1/2, z = -Phi^-1(1 - P) from the
    complement: a P within a few eps of 1 has no digits left for its own probit, and a band
    from it would move with the last bit of the arithmetic."""
    zb = np.array([p.settings.band_z for p in pipes])[:, None]
    # the four probabilities stacked (4, states, o): each operation once, element-wise
    x, c_x = np.array(every), np.array(spare)  # (4, states, o): np.array, a third of np.stack's cost
    with np.errstate(invalid="ignore"):
        upper = x > 0.5  # each element's probit once, from the side that keeps its digits
        z = ndtri(np.clip(np.where(upper, c_x, x), _P_FLOOR, 1.0))
        z = np.where(upper, -z, z)
    z = np.clip(z, -_Z_CAP, _Z_CAP).reshape(len(every), -1, n, x.shape[2])
    d = z[:, 1:] - z[:, :1]
    sd = np.sqrt((d * d).sum(axis=1))
    z0, c = z[:, 0], x[:, :n]
    # the central value inside its band (at the floor and ceiling the probit clips it)
    gone = np.isnan(c)
    lo = np.where(gone, np.nan, np.fmin(ndtr(z0 - zb * sd), c))
    hi = np.where(gone, np.nan, np.fmax(ndtr(z0 + zb * sd), c))
    return list(lo), list(hi)


#: probabilities and their complements are clipped to at least _P_FLOOR before the probit
#: transform, which is then within +-_Z_CAP (= -Phi^-1(_P_FLOOR))
_P_FLOOR = 1e-300
_Z_CAP = float(-ndtri(_P_FLOOR))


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
        n = len(pipes)
        estimates = [jobs[i].estimate for i in idx]
        # the wind states: each update's own, then the same moved by one standard uncertainty per
        # input (_moved): all in one response call and one probability call
        moved = _moved(pipes, estimates, winds)
        k_states = 1 + moved.count
        by_state_static, by_state_mom = _responses(pipes, winds, moved)
        # statics that are zero by symmetry as 0 (as load_columns reports them), for every state
        by_state_static = zero_by_symmetry(by_state_static, np.sqrt(np.maximum(by_state_mom[..., 0, :], 0.0)))
        all_static, all_mom = by_state_static.reshape(k_states * n, -1), by_state_mom.reshape(k_states * n, 4, -1)
        static, mom = all_static[:n], all_mom[:n]
        k_design = np.array([p.settings.k_design for p in pipes])[:, None]
        exposure = np.array([p.settings.exposure_s for p in pipes])[:, None]
        moments = SpectralMoments(mom[:, 0], mom[:, 1], mom[:, 2], mom[:, 3])
        cols = load_columns(structure, static, moments, k_design)
        has = np.array([p.has_limit for p in pipes])  # (n, o); np.array, not np.stack: a third of its cost
        given = np.array([p.limits for p in pipes])  # (n, o) as configured (NaN where none is set)
        limits = np.where(has, given, 0.0)
        line = pipes[0].tension
        args = (all_static, SpectralMoments(all_mom[:, 0], all_mom[:, 1], all_mom[:, 2], all_mom[:, 3]),
                np.concatenate([has] * k_states), np.concatenate([limits] * k_states), line,
                np.concatenate([exposure] * k_states))  # each (k_states n, .): np.tile's copies, at half its cost
        every, spare = component_probabilities(*args, survival=True)
        central = tuple(x[:n] for x in every)
        band_lo, band_hi = _bands(pipes, every, n, spare)
        emax = expected_maxima(static, moments.m0, moments.m2, exposure)
        # what the alert rules read (SiteLoads.probabilities): the central values, then the upper ends
        probs = np.concatenate([*central, *band_hi], axis=1)  # probabilities: NaN or within [0, 1]
        probs[np.isnan(probs)] = 0.0
        records = loads_records(pipes, estimates, winds, static, cols, central, band_lo, band_hi, emax, has, given)
        for k, i in enumerate(idx):
            out[i] = SiteLoads(records[k], probs[k])
    return out


def loads_records(pipes: list[SitePipeline], estimates: list[WindEstimate], winds: list[WindState], static: NDArray,
                  cols: LoadColumns, central: tuple, band_lo: list, band_hi: list, emax: NDArray,
                  has: NDArray[np.bool_], limits: NDArray) -> list[LoadsRecord]:
    """The loads message of each of ``n`` updates of one model (:func:`compute_loads`'s
    arrays, each (n, o): ``static`` N or N m, ``cols`` the RMS, design values, up-crossing
    rates and validity, ``central`` the four probabilities, ``band_lo``/``band_hi`` their
    bands, ``emax`` the expected maxima, ``has`` where a limit is set, ``limits`` each
    pipeline's :attr:`SitePipeline.limits`), as records whose plain values are made when first
    read (:class:`LoadsBatch`)."""
    batch = LoadsBatch(pipes, estimates, winds, static, cols, central, band_lo, band_hi, emax, has, limits)
    return [LoadsRecord(site=p.settings.site, time_ns=e.time_ns, source=functools.partial(batch.data, k),
                        encoder=functools.partial(batch.json, k), validity=functools.partial(batch.validity, k),
                        component=functools.partial(batch.component, k))
            for k, (p, e) in enumerate(zip(pipes, estimates, strict=True))]


def _validity(static: float, rms: float, unit: str, k_design: float) -> str:
    """Why the linear model does not hold for a component (its ``validity``)."""
    return (f"static tension {static:.0f} {unit} is below {k_design:g} RMS ({k_design * rms:.0f} {unit}): the "
            "line may go slack, where the linear model does not hold")


#: the probabilities of :func:`component_probabilities`, in its order (the bands of _bands likewise)
_CENTRAL = ("p_overload", "p_slack", "p_overload_now", "p_slack_now")
#: a row of :meth:`LoadsBatch.json`'s numbers: the message's own, then each component's (a band
#: takes two, its ends)
_HEAD = ("exposure_s", "wind_m_s", "sigma_u_m_s", "sigma_v_m_s", "sigma_w_m_s")
_NUMBERS = ("static", "rms", "design", "upcrossing_rate_hz", "limit", *_CENTRAL, "expected_max",
            *(c + "_band" for c in _CENTRAL))
_WIDTH = {key: 2 if key.endswith("_band") else 1 for key in _NUMBERS}
# each one's place among a component's numbers
_AT = dict(zip(_NUMBERS, itertools.accumulate([_WIDTH[k] for k in _NUMBERS[:-1]], initial=0), strict=True))
_PER_COMPONENT = sum(_WIDTH.values())
#: a component's fields that are None where it has no limit or is no line (as LoadsBatch._columns masks them)
_NEEDS_LIMIT = frozenset(("limit", "p_overload", "p_overload_now", "p_overload_band", "p_overload_now_band"))
_NEEDS_LINE = frozenset(("p_slack", "p_slack_now", "p_slack_band", "p_slack_now_band"))


def _loads_template(p: SitePipeline) -> tuple[bytes, Callable]:
    """The site's loads message as a ``bytes %`` template, its keys in LoadsMessage's and
    ComponentLoad's field order (their model_fields), its strings, and null where a
    component's field is None by its limits (no limit, no line); and the getter that picks its
    arguments, in order, from a row of :meth:`LoadsBatch.json`'s numbers followed by the time
    and each component's linear_valid and validity."""
    s = p.settings
    names, units = p.components, s.structure.output_units
    has, line = p.has_limit.tolist(), p.tension.tolist()
    extra = len(_HEAD) + len(names) * _PER_COMPONENT  # the row's time, then linear_valid and validity

    def lit(x: Any) -> bytes:  # a JSON literal, safe in a % template
        return pydantic_core.to_json(x).replace(b"%", b"%%")

    pick: list[int] = []

    def component(i: int) -> bytes:
        base = len(_HEAD) + i * _PER_COMPONENT
        fields = []
        for key in ComponentLoad.model_fields:
            if key in ("component", "unit"):
                value = lit(names[i] if key == "component" else units[i])
            elif key in ("linear_valid", "validity"):
                value = b"%s"
                pick.append(extra + 1 + 2 * i + (key == "validity"))
            elif (key in _NEEDS_LIMIT and not has[i]) or (key in _NEEDS_LINE and not line[i]):
                value = b"null"
            elif key.endswith("_band"):
                value = b"[%s,%s]"
                pick.extend((base + _AT[key], base + _AT[key] + 1))
            else:
                value = b"%s"
                pick.append(base + _AT[key])
            fields.append(lit(key) + b":" + value)
        return b"{" + b",".join(fields) + b"}"

    fields = []
    for key in LoadsMessage.model_fields:
        if key in ("v", "site", "method"):
            value = lit({"v": VERSION, "site": s.site, "method": s.method}[key])
        elif key == "components":
            value = b"[" + b",".join(component(i) for i in range(len(names))) + b"]"
        else:
            value = b"%s"
            pick.append(extra if key == "time_ns" else _HEAD.index(key))
        fields.append(lit(key) + b":" + value)
    return b"{" + b",".join(fields) + b"}", operator.itemgetter(*pick)


class LoadsBatch:
    """The arrays of one :func:`compute_loads` call's updates (see :func:`loads_records`) and
    each update's message as plain values, :meth:`data`: a component's overload fields None
    without a limit, its slack fields None where it is no line, its validity the reason where
    the linear model does not hold. The masks and conversions are made from each update's rows
    of the arrays for the first few updates asked for (a burst's alerts read a few of hundreds),
    then over the whole batch at once (a sink that reads every update's); then one dict per
    component, the same values either way."""

    def __init__(self, pipes: list[SitePipeline], estimates: list[WindEstimate], winds: list[WindState],
                 static: NDArray, cols: LoadColumns, central: tuple, band_lo: list, band_hi: list, emax: NDArray,
                 has: NDArray[np.bool_], limits: NDArray):
        self.pipes, self.estimates, self.winds = pipes, estimates, winds
        self._arrays = (static, cols, central, band_lo, band_hi, emax, has, limits)
        self._lists: tuple | None = None
        self._asked = 0  # updates whose data was made row by row
        self._json: list[bytes] | None = None

    def _columns(self, rows: slice | int = slice(None)) -> tuple:
        """The numbers of updates ``rows`` (all, or one) as lists of plain values: per field
        (n, o) lists (one update: (1, o)); None where a component has no limit (its overload
        fields) or is no line (its slack fields); each band a list of (lo, hi) pairs."""
        static, cols, central, band_lo, band_hi, emax, has, limits = self._arrays
        if isinstance(rows, int):
            rows = slice(rows, rows + 1)
        over_mask = has[rows]
        line_mask = np.broadcast_to(self.pipes[0].tension, over_mask.shape)

        def masked(x: NDArray, mask: NDArray[np.bool_]) -> list[list]:  # (n, o) floats, None where not mask
            return np.where(mask, x[rows], None).tolist()

        def pairs(lo: NDArray, hi: NDArray, mask: NDArray[np.bool_]) -> list[list]:  # (lo, hi), None where not mask
            out = []
            for a, b, m in zip(lo[rows].tolist(), hi[rows].tolist(), mask.tolist(), strict=True):
                row = list(zip(a, b, strict=True))
                out.append(row if all(m) else [p if k else None for p, k in zip(row, m, strict=True)])
            return out

        limit = masked(limits, over_mask)
        p_over, now_over = masked(central[0], over_mask), masked(central[2], over_mask)
        p_slack, now_slack = masked(central[1], line_mask), masked(central[3], line_mask)
        bands = [pairs(band_lo[j], band_hi[j], over_mask if j % 2 == 0 else line_mask) for j in range(4)]
        return (static[rows].tolist(), cols.rms[rows].tolist(), cols.design[rows].tolist(),
                cols.upcrossing_rate_hz[rows].tolist(), limit, p_over, p_slack, now_over, now_slack,
                emax[rows].tolist(), cols.linear_valid[rows].tolist(), *bands)

    def component(self, k: int, name: str) -> dict:
        """Update k's component ``name`` as :meth:`data` holds it (the same plain values), from
        the arrays alone: what an alert message reads of its component (its band, limit, unit
        and validity), without the other components' dicts."""
        static, cols, central, band_lo, band_hi, emax, has, limits = self._arrays
        p = self.pipes[k]
        i = p.component_index[name]
        over, line = bool(has[k, i]), bool(p.tension[i])
        st, rms, ok = float(static[k, i]), float(cols.rms[k, i]), bool(cols.linear_valid[k, i])
        units = p.settings.structure.output_units

        def band(j: int) -> tuple[float, float] | None:
            return (float(band_lo[j][k, i]), float(band_hi[j][k, i])) if (over if j % 2 == 0 else line) else None

        return {"component": name, "unit": units[i], "static": st, "rms": rms, "design": float(cols.design[k, i]),
                "upcrossing_rate_hz": float(cols.upcrossing_rate_hz[k, i]),
                "limit": float(limits[k, i]) if over else None,
                "p_overload": float(central[0][k, i]) if over else None,
                "p_slack": float(central[1][k, i]) if line else None,
                "p_overload_now": float(central[2][k, i]) if over else None,
                "p_slack_now": float(central[3][k, i]) if line else None,
                "expected_max": float(emax[k, i]), "linear_valid": ok,
                "validity": None if ok else _validity(st, rms, units[i], p.settings.k_design),
                "p_overload_band": band(0), "p_slack_band": band(1), "p_overload_now_band": band(2),
                "p_slack_now_band": band(3)}

    def validity(self, k: int) -> dict[str, bool]:
        """Update k's ``linear_valid`` by component (what :meth:`data` holds), from the arrays."""
        return dict(zip(self.pipes[k].components, self._arrays[1].linear_valid[k].tolist(), strict=True))

    def data(self, k: int) -> dict:
        """Update k's loads message as plain values, in LoadsMessage's field order."""
        if self._lists is None and self._asked < 8:  # the first few: from their own rows
            self._asked += 1
            return self._row_data(k)
        if self._lists is None:  # many (a sink that reads every update's): the whole batch's at once
            self._lists = self._columns()
        return self._data_of(k, self._lists, k)

    def _row_data(self, k: int) -> dict:
        """:meth:`data` from update k's own rows (what it does for the first few asked for)."""
        return self._data_of(k, self._columns(k), 0)

    def _data_of(self, k: int, lists: tuple, r: int) -> dict:
        """Update k's plain values from :meth:`_columns` ``lists``, whose row r is its."""
        st, rms, des, ups, limit, p_over, p_slack, now_over, now_slack, emax, valid, b0, b1, b2, b3 = lists
        p, e, wind = self.pipes[k], self.estimates[k], self.winds[k]
        s = p.settings
        units = s.structure.output_units
        why: list[str | None] = [None] * len(units)
        if not all(valid[r]):
            for i, (ok, st_i, rms_i, unit) in enumerate(zip(valid[r], st[r], rms[r], units, strict=True)):
                if not ok:
                    why[i] = _validity(st_i, rms_i, unit, s.k_design)
        # a dict display per component (twice as fast as dict(zip(keys, values)))
        comps = [{"component": name, "unit": unit, "static": st_i, "rms": rms_i, "design": des_i,
                  "upcrossing_rate_hz": ups_i, "limit": lim, "p_overload": po, "p_slack": ps, "p_overload_now": no,
                  "p_slack_now": ns, "expected_max": em, "linear_valid": ok, "validity": wy, "p_overload_band": c0,
                  "p_slack_band": c1, "p_overload_now_band": c2, "p_slack_now_band": c3}
                 for name, unit, st_i, rms_i, des_i, ups_i, lim, po, ps, no, ns, em, ok, wy, c0, c1, c2, c3 in zip(
                     p.components, units, st[r], rms[r], des[r], ups[r], limit[r], p_over[r], p_slack[r], now_over[r],
                     now_slack[r], emax[r], valid[r], why, b0[r], b1[r], b2[r], b3[r], strict=True)]
        sv = wind.sigmas_m_s
        return {"v": 1, "site": s.site, "time_ns": e.time_ns, "exposure_s": float(s.exposure_s),
                "wind_m_s": float(wind.mean_speed_m_s), "sigma_u_m_s": float(sv[0]), "sigma_v_m_s": float(sv[1]),
                "sigma_w_m_s": float(sv[2]), "method": s.method, "components": comps}

    def json(self, k: int) -> bytes:
        """Update k's loads message as JSON: the bytes of ``pydantic_core.to_json(self.data(k),
        inf_nan_mode="null")`` (so of the validated message's ``model_dump_json``), made for the
        whole batch at once when first asked for, without the plain values: every number of
        the batch through one ``to_json`` call (the same serializer, so the same digits, NaN and
        infinities as null), each message filled into its site's template (the keys, the
        names and the nulls where a component has no limit or is no line) by ``bytes %``."""
        if self._json is None:
            self._json = self._encode()
        return self._json[k]

    def _encode(self) -> list[bytes]:
        static, cols, central, band_lo, band_hi, emax, _, limits = self._arrays
        n, o = static.shape
        if n == 0:
            return []
        head = np.array([[float(p.settings.exposure_s), float(w.mean_speed_m_s), *map(float, w.sigmas_m_s)]
                         for p, w in zip(self.pipes, self.winds, strict=True)])
        columns = {"static": static, "rms": cols.rms, "design": cols.design,
                   "upcrossing_rate_hz": cols.upcrossing_rate_hz, "limit": limits,
                   "expected_max": emax,
                   **dict(zip(_CENTRAL, central, strict=True)),
                   **{c + "_band": (lo, hi) for c, lo, hi in zip(_CENTRAL, band_lo, band_hi, strict=True)}}
        per = np.stack([a for key in _NUMBERS for a in (columns[key] if key.endswith("_band") else (columns[key],))],
                       axis=2).reshape(n, o * _PER_COMPONENT)
        text = pydantic_core.to_json(np.hstack([head, per]).tolist(), inf_nan_mode="null")
        rows = text[2:-2].split(b"],[")  # numbers and nulls only: no bracket or comma inside a value
        valid = cols.linear_valid.tolist()
        st, rms = static.tolist(), cols.rms.tolist()
        all_valid = [b"true", b"null"] * o
        out = []
        for k, (p, e) in enumerate(zip(self.pipes, self.estimates, strict=True)):
            template, pick = p.loads_template
            extra = [str(e.time_ns).encode()]
            if all(valid[k]):
                extra += all_valid
            else:
                s = p.settings
                for i, ok in enumerate(valid[k]):
                    extra += (b"true", b"null") if ok else (b"false", pydantic_core.to_json(
                        _validity(st[k][i], rms[k][i], s.structure.output_units[i], s.k_design)))
            out.append(template % pick(rows[k].split(b",") + extra))
        return out
