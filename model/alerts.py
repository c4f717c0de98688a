"""Alert states: a pure state machine driven by event time.

One :class:`AlertRule` per (site, component, kind, severity): kind is 'overload' or 'slack',
severity 'warning' or 'critical', each with its own probability threshold. States:

    normal --p >= threshold--> pending --held for_s--> firing
    firing --p < threshold*hysteresis--> recovering --held clear_s--> normal (resolved)
    recovering --p >= threshold*hysteresis--> firing;  pending --p < threshold--> normal
    any state --no data / insufficient estimate--> no_data

``no_data`` is never read as resolved: an alert that was firing (or recovering) when the data
stopped comes back as firing if the probability is still high, else as recovering, and must
then stay low for clear_s before it resolves. :func:`step` takes a state and one input and
returns the new state and the transitions it made; times are integer ns of event time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from moorwatch.model.errors import AnalysisInputError
from moorwatch.model.rules import ConditionRule
from moorwatch.model.timebase import NS

StateName = Literal["normal", "pending", "firing", "recovering", "no_data"]
Kind = Literal["overload", "slack"]
Severity = Literal["warning", "critical"]


@dataclass(frozen=True)
class AlertRule:
    """When an alert fires: probability >= ``threshold`` held for ``for_s`` seconds; it clears
    after the probability stays below ``threshold * hysteresis`` for ``clear_s`` seconds."""

    site: str
    component: str
    kind: Kind
    severity: Severity
    threshold: float
    for_s: float = 10.0
    clear_s: float = 60.0
    hysteresis: float = 0.5
    #: the condition's resolved settings (labels, summary, basis, bound), when built from them
    condition: ConditionRule | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if not (0.0 < self.threshold <= 1.0):
            raise AnalysisInputError(f"alert threshold = {self.threshold!r}: expected 0 < threshold <= 1")
        if not (0.0 < self.hysteresis <= 1.0):
            raise AnalysisInputError(f"alert hysteresis = {self.hysteresis!r}: expected 0 < hysteresis <= 1")
        for name in ("for_s", "clear_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise AnalysisInputError(f"alert {name} = {v!r}: expected a finite number >= 0 s")

    @property
    def identity(self) -> str:
        """Stable identity, the same across restarts: site/component/kind/severity."""
        return f"{self.site}/{self.component}/{self.kind}/{self.severity}"


@dataclass(frozen=True)
class AlertState:
    """The state of one rule. ``since_ns``: when the current state began; ``started_ns``: when
    the present episode began (the first time the threshold was met), None in normal;
    ``peak_probability`` the episode's highest probability; ``before_no_data`` the state the
    rule was in when data stopped."""

    state: StateName = "normal"
    since_ns: int | None = None
    started_ns: int | None = None
    fired_ns: int | None = None
    peak_probability: float = 0.0
    before_no_data: StateName | None = None
    episode: int = 0


@dataclass(frozen=True)
class Transition:
    """One change of state. ``ended_ns`` is set when an alert resolves (firing episode over)."""

    identity: str
    rule: AlertRule
    from_state: StateName
    to_state: StateName
    time_ns: int
    probability: float | None
    peak_probability: float
    started_ns: int | None
    ended_ns: int | None = None
    episode: int = 0


def _with(s: AlertState, **changes) -> AlertState:
    """``dataclasses.replace`` without its introspection (this is on the hot path)."""
    return AlertState(changes.get("state", s.state), changes.get("since_ns", s.since_ns),
                      changes.get("started_ns", s.started_ns), changes.get("fired_ns", s.fired_ns),
                      changes.get("peak_probability", s.peak_probability),
                      changes.get("before_no_data", s.before_no_data), changes.get("episode", s.episode))


@dataclass
class _Acc:
    state: AlertState
    out: list[Transition] = field(default_factory=list)


def step(rule: AlertRule, state: AlertState, probability: float | None,
         time_ns: int) -> tuple[AlertState, list[Transition]]:
    """Advance one rule by one input at event time ``time_ns``. ``probability`` None means no
    usable data (samples stopped, or the estimate is insufficient)."""
    if probability is not None and not (math.isfinite(probability) and 0.0 <= probability <= 1.0):
        raise AnalysisInputError(f"alert input probability = {probability!r}: expected a number in [0, 1]")
    acc = _Acc(state)

    def go(to: StateName, **changes) -> None:
        old = acc.state
        new = _with(old, state=to, since_ns=time_ns, **changes)
        ended = time_ns if (to == "normal" and old.state == "recovering") else None
        acc.out.append(Transition(rule.identity, rule, old.state, to, time_ns, probability,
                                  new.peak_probability, new.started_ns, ended, new.episode))
        acc.state = new

    s = acc.state
    # the steady cases first: nothing changes, the same state comes back
    if probability is not None and 0.0 <= probability <= 1.0:
        if s.state == "normal" and probability < rule.threshold:
            return s, []
        if s.state == "firing" and rule.threshold * rule.hysteresis <= probability <= s.peak_probability:
            return s, []
        if (s.state == "pending" and rule.threshold <= probability <= s.peak_probability
                and s.since_ns is not None and time_ns - s.since_ns < round(rule.for_s * NS)):
            return s, []
        if (s.state == "recovering" and probability < rule.threshold * rule.hysteresis
                and probability <= s.peak_probability and s.since_ns is not None
                and time_ns - s.since_ns < round(rule.clear_s * NS)):
            return s, []
    if probability is None:
        if s.state != "no_data":
            go("no_data", before_no_data=s.state)
        return acc.state, acc.out

    hi = probability >= rule.threshold
    low = probability < rule.threshold * rule.hysteresis

    def held(secs: float) -> bool:
        return s.since_ns is not None and time_ns - s.since_ns >= round(secs * NS)

    if s.state == "no_data":
        was = s.before_no_data or "normal"
        active = was in ("firing", "recovering")
        if active:
            go("firing" if not low else "recovering", before_no_data=None,
               peak_probability=max(s.peak_probability, probability))
        elif hi:
            go("pending", before_no_data=None, started_ns=time_ns, peak_probability=probability,
               episode=s.episode + 1)
        else:
            go("normal", before_no_data=None, started_ns=None, peak_probability=0.0)
        if acc.state.state == "pending" and rule.for_s == 0:
            go("firing", fired_ns=time_ns)
        return acc.state, acc.out

    if s.state == "normal":
        if hi:
            go("pending", started_ns=time_ns, peak_probability=probability, episode=s.episode + 1)
            if rule.for_s == 0:
                go("firing", fired_ns=time_ns)
    elif s.state == "pending":
        peak = max(s.peak_probability, probability)
        if not hi:
            go("normal", started_ns=None, peak_probability=0.0)
        elif held(rule.for_s):
            go("firing", fired_ns=time_ns, peak_probability=peak)
        else:
            acc.state = _with(s, peak_probability=peak)
    elif s.state == "firing":
        peak = max(s.peak_probability, probability)
        if low:
            go("recovering", peak_probability=peak)
            if rule.clear_s == 0:
                go("normal", peak_probability=peak)
        else:
            acc.state = _with(s, peak_probability=peak)
    elif s.state == "recovering":
        peak = max(s.peak_probability, probability)
        if not low:
            go("firing", peak_probability=peak)
        elif held(rule.clear_s):
            go("normal", peak_probability=peak)
        else:
            acc.state = _with(s, peak_probability=peak)
    if acc.state.state == "normal" and acc.out and acc.out[-1].to_state == "normal":
        acc.state = _with(acc.state, started_ns=None, fired_ns=None, peak_probability=0.0)
    return acc.state, acc.out


def fired(from_state: str, to_state: str) -> bool:
    """A transition that starts an alert episode (pending -> firing)."""
    return from_state == "pending" and to_state == "firing"


def cleared(from_state: str, to_state: str) -> bool:
    """A transition that ends an alert episode (recovering -> normal)."""
    return from_state == "recovering" and to_state == "normal"


class AlertBank:
    """Every rule of a site, advanced together: :meth:`update` takes one probability per rule
    (or None for no data) and returns the transitions. Rules whose state cannot change at this
    input are skipped by a quick test (and a rise of the peak alone is recorded directly); the
    others go through :func:`step`: the behaviour is that of :func:`step` rule by rule
    (tested)."""

    def __init__(self, rules: list[AlertRule], states: list[AlertState] | None = None):
        self.rules = list(rules)
        self.states = list(states) if states is not None else [AlertState() for _ in self.rules]
        self._thr_l = [r.threshold for r in self.rules]
        self._low_l = [r.threshold * r.hysteresis for r in self.rules]
        self._for_l = [round(r.for_s * NS) for r in self.rules]
        self._clear_l = [round(r.clear_s * NS) for r in self.rules]

    def update(self, probabilities, time_ns: int) -> list[Transition]:
        """``probabilities``: a sequence aligned with the rules, or None when there is no data."""
        out: list[Transition] = []
        if probabilities is None:
            for i, r in enumerate(self.rules):
                self.states[i], tr = step(r, self.states[i], None, time_ns)
                out += tr
            return out
        p = np.asarray(probabilities, float)
        if p.shape != (len(self.rules),):
            raise AnalysisInputError(f"alert bank: {p.size} probabilities for {len(self.rules)} rules")
        for i, pi in enumerate(p.tolist()):
            s = self.states[i]
            st = s.state
            if 0.0 <= pi <= 1.0:  # the quiet cases, tested in plain Python (36 rules: ~10 us)
                thr, low = self._thr_l[i], self._low_l[i]
                if st == "normal" and pi < thr:
                    continue
                if pi <= s.peak_probability:
                    if st == "firing" and pi >= low:
                        continue
                    if st == "pending" and pi >= thr and time_ns - s.since_ns < self._for_l[i]:
                        continue
                    if st == "recovering" and pi < low and time_ns - s.since_ns < self._clear_l[i]:
                        continue
                elif (st == "firing" and pi >= low) or (
                        st == "pending" and pi >= thr and time_ns - s.since_ns < self._for_l[i]):
                    self.states[i] = _with(s, peak_probability=pi)  # only the peak rises
                    continue
            self.states[i], tr = step(self.rules[i], s, pi, time_ns)
            out += tr
        return out


class Conditions:
    """One alert per condition at its highest severity, from the per-severity transitions.

    A condition (site/component/kind) is *active* while any of its severities is firing or
    recovering (an episode: from ``fired`` to ``cleared``; a gap in the data does not end it).
    :meth:`update` takes one transition and says what it did to its condition: ``'fired'``
    (the condition became active), ``'escalated'`` (critical while warning was active),
    ``'de-escalated'`` (critical over, warning still active), ``'cleared'`` (no severity active
    any more) or None (nothing a consumer of conditions sees)."""

    def __init__(self) -> None:
        self.active: dict[str, set[str]] = {}
        self.fired = 0
        self.cleared = 0
        self.escalated = 0

    def update(self, condition: str, severity: str, from_state: str, to_state: str) -> str | None:
        act = self.active.setdefault(condition, set())
        if fired(from_state, to_state):
            was = set(act)
            act.add(severity)
            if not was:
                self.fired += 1
                if severity == "critical":
                    self.escalated += 1
                return "fired"
            if severity == "critical" and "critical" not in was:
                self.escalated += 1
                return "escalated"
            return None
        if cleared(from_state, to_state) and severity in act:
            act.discard(severity)
            if not act:
                self.cleared += 1
                return "cleared"
            if severity == "critical":
                return "de-escalated"
        return None

    def severity(self, condition: str) -> str | None:
        """The condition's highest active severity (None: not active)."""
        act = self.active.get(condition) or set()
        return "critical" if "critical" in act else ("warning" if act else None)

    def firing(self) -> list[tuple[str, str]]:
        """The active conditions and their severities, sorted."""
        return sorted((c, self.severity(c)) for c, a in self.active.items() if a)  # type: ignore[misc]
