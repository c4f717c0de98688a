"""Alert rules as configuration: layers of settings resolved into one rule per condition.

A *condition* is one (component, kind) of a site: ``overload`` (|load| beyond the component's
limit) or ``slack`` (a tension-only line below zero tension). Each enabled condition has two
severities, warning and critical, with their own probability thresholds; critical inhibits
warning (one alert per condition, at its highest severity: :func:`inhibited`).

Settings come in layers, each a sequence of :class:`RuleSettings` matched by component (a name
or ``*``) and kind (``overload``, ``slack`` or ``*``); a later match overrides an earlier one
field by field. The layers, in order: the built-in defaults (:data:`BUILTIN`), the model file's
``[[monitoring.rules]]``, then the site's own (the service configuration). Limits resolve the
same way: the model file's ``[monitoring.limits]``, then the site's ``limits``; every component
must end with a limit (N or N m) or an explicit ``"none"`` (:func:`resolve_limits`).

``basis`` says which probability a rule reads: ``exposure`` (the first-passage probability
within the exposure time, the default for overload) or ``now`` (the point-in-time probability,
the fraction of time beyond the threshold: the paper's static/RMS margin, ``Phi(-margin)``);
``bound`` whether it reads the central value or the upper end of its 5 to 95 % band.
"""

from __future__ import annotations

import difflib
import math
import string
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from moorwatch.model.errors import AnalysisInputError

Basis = Literal["exposure", "now"]
Bound = Literal["central", "upper"]
Kind = Literal["overload", "slack"]
KINDS: tuple[Kind, ...] = ("overload", "slack")

#: labels moorwatch sets itself on every alert (a rule may not set them)
RESERVED_LABELS = frozenset({"alertname", "site", "component", "kind", "severity"})
#: the placeholders a summary may use (``str.format`` fields)
SUMMARY_FIELDS = frozenset({"site", "component", "kind", "severity", "probability", "band_low", "band_high",
                            "basis", "exposure_s", "limit", "unit"})


class RuleSettings(BaseModel):
    """One layer's settings for the rules it matches; a field left out (None) is inherited.

    ``warning``, ``critical``: probability thresholds in (0, 1), warning below critical;
    ``for_s``: how long (s of event time) the probability must stay at or above a threshold
    before the alert fires; ``clear_s``: how long below ``threshold * hysteresis`` before it
    clears; ``labels``: extra labels for routing (Alertmanager); ``summary``: a one-line text
    with ``{placeholders}`` from :data:`SUMMARY_FIELDS`; ``runbook``: a URL or text."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    component: str = Field("*", min_length=1, description="an output name, or * for every component")
    kind: Literal["overload", "slack", "*"] = "*"
    enabled: bool | None = None
    warning: float | None = Field(None, gt=0, lt=1)
    critical: float | None = Field(None, gt=0, lt=1)
    basis: Basis | None = None
    bound: Bound | None = None
    for_s: float | None = Field(None, ge=0, le=86_400)
    clear_s: float | None = Field(None, ge=0, le=86_400)
    hysteresis: float | None = Field(None, gt=0, le=1)
    labels: dict[str, str] | None = None
    summary: str | None = Field(None, max_length=500)
    runbook: str | None = Field(None, max_length=500)
    note: str | None = Field(None, max_length=1000, description="why the rule is set so (shown in status)")

    @field_validator("labels")
    @classmethod
    def _labels(cls, v: dict[str, str] | None) -> dict[str, str] | None:
        for name in v or {}:
            if not (name[:1].isalpha() or name[:1] == "_") or not all(c.isalnum() or c == "_" for c in name):
                raise ValueError(f"label name {name!r}: expected letters, digits and _ (not starting with a digit)")
            if name in RESERVED_LABELS:
                raise ValueError(f"label {name!r} is set by moorwatch itself; expected none of "
                                 f"{sorted(RESERVED_LABELS)}")
        return v

    @field_validator("summary")
    @classmethod
    def _summary(cls, v: str | None) -> str | None:
        if v is None:
            return v
        try:
            names = {f for _, f, _, _ in string.Formatter().parse(v) if f is not None}
        except ValueError as exc:
            raise ValueError(f"summary {v!r} is not a valid template: {exc}") from exc
        unknown = sorted(n for n in names if n.split(".")[0].split("[")[0] not in SUMMARY_FIELDS)
        if unknown:
            raise ValueError(f"summary names {unknown}: expected placeholders among {sorted(SUMMARY_FIELDS)}")
        return v


Limit = float | Literal["none"]


class Monitoring(BaseModel):
    """A model file's ``[monitoring]`` section: the allowables per output (N or N m, or
    ``"none"``: not monitored for overload, said explicitly) and the default alert rules."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    limits: dict[str, Limit] = {}
    rules: tuple[RuleSettings, ...] = ()

    @field_validator("limits")
    @classmethod
    def _positive(cls, v: dict[str, Limit]) -> dict[str, Limit]:
        return check_limits(v)


def check_limits(v: Mapping[str, Limit]) -> dict[str, Limit]:
    """Each limit a finite number > 0 (N or N m), or ``"none"``."""
    for name, lim in v.items():
        if lim != "none" and not (isinstance(lim, int | float) and math.isfinite(lim) and lim > 0):
            raise ValueError(f"limit of {name!r} = {lim!r}: expected a number > 0 (N or N m) or 'none'")
    return dict(v)


#: the settings every rule starts from, before the model file's and the site's layers
BUILTIN: tuple[RuleSettings, ...] = (
    RuleSettings(enabled=True, basis="exposure", bound="central", for_s=10.0, clear_s=60.0, hysteresis=0.5,
                 labels={}, summary=None, runbook=None, note=None),
    RuleSettings(kind="overload", warning=0.01, critical=0.10),
    RuleSettings(kind="slack", warning=0.05, critical=0.30),
)


@dataclass(frozen=True)
class ConditionRule:
    """The resolved rule of one condition (site, component, kind); see the module docstring.
    ``labels`` as sorted (name, value) pairs."""

    site: str
    component: str
    kind: Kind
    enabled: bool
    warning: float
    critical: float
    basis: Basis
    bound: Bound
    for_s: float
    clear_s: float
    hysteresis: float
    labels: tuple[tuple[str, str], ...] = ()
    summary: str | None = None
    runbook: str | None = None
    note: str | None = None

    @property
    def identity(self) -> str:
        """The condition's stable identity: site/component/kind."""
        return f"{self.site}/{self.component}/{self.kind}"


def _suggest(name: str, names: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(names), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def resolve_limits(names: Sequence[str], layers: Sequence[tuple[str, Mapping[str, Limit] | None]]
                   ) -> dict[str, float | None]:
    """Each component's limit (N or N m; None: ``"none"``, not monitored for overload), the
    later of ``layers`` ((source, limits) pairs) overriding the earlier per component. Raises
    :class:`AnalysisInputError` naming a component the model does not have, or the components
    that end without a limit."""
    out: dict[str, Limit] = {}
    for source, limits in layers:
        for name, lim in check_limits(limits or {}).items():
            if name not in names:
                raise AnalysisInputError(f"{source}: limits name component {name!r}, which the model does not "
                                         f"have{_suggest(name, names)}; expected some of {list(names)}")
            out[name] = lim
    missing = [n for n in names if n not in out]
    if missing:
        raise AnalysisInputError(
            f"components without a limit: {missing}; give each a limit (N or N m) or 'none' (no overload "
            f"monitoring), in the site's limits or the model file's [monitoring.limits]")
    return {n: (None if out[n] == "none" else float(out[n])) for n in names}


def check_targets(settings: Sequence[RuleSettings], line: Mapping[str, bool], source: str) -> None:
    """Each setting names an output of the model (or ``*``), and a slack setting a line;
    ``line``: output name -> tension-only. Raises :class:`AnalysisInputError` naming
    ``source rules[i]``."""
    names = list(line)
    for i, r in enumerate(settings):
        where = f"{source} rules[{i + 1}]"
        if r.component != "*" and r.component not in line:
            raise AnalysisInputError(f"{where}: component {r.component!r} is not an output of the model"
                                     f"{_suggest(r.component, names)}; expected one of {names} or '*'")
        if r.component != "*" and r.kind == "slack" and not line[r.component]:
            raise AnalysisInputError(f"{where}: component {r.component!r} is not tension-only: it has no "
                                     "slack rule; expected kind 'overload'")


def resolve_rules(site: str, names: Sequence[str], tension_only: Sequence[bool],
                  limits: Mapping[str, float | None],
                  layers: Sequence[tuple[str, Sequence[RuleSettings]]]) -> list[ConditionRule]:
    """Every condition's rule, in the model's output order, overload before slack: an overload
    condition for each component with a limit, a slack condition for each tension-only one.
    ``layers``: (source, settings) pairs applied after :data:`BUILTIN`, in order. Raises
    :class:`AnalysisInputError` for a setting that names a component the model does not have,
    a slack rule for a component that is not a line, or a resolved warning not below critical."""
    line = dict(zip(names, tension_only, strict=True))
    for source, settings in layers:
        check_targets(settings, line, source)
    all_layers = [("built-in defaults", BUILTIN), *layers]
    out: list[ConditionRule] = []
    for name in names:
        for kind in KINDS:
            if kind == "overload" and limits.get(name) is None:
                continue
            if kind == "slack" and not line[name]:
                continue
            merged: dict = {}
            sources: dict[str, str] = {}
            for source, settings in all_layers:
                for i, r in enumerate(settings):
                    if r.component in ("*", name) and r.kind in ("*", kind):
                        for f, v in r.model_dump(exclude={"component", "kind"}, exclude_none=True).items():
                            merged[f] = v
                            sources[f] = f"{source} rules[{i + 1}]" if source != "built-in defaults" else source
            if not merged["warning"] < merged["critical"]:
                raise AnalysisInputError(
                    f"rule {site}/{name}/{kind}: warning = {merged['warning']} ({sources['warning']}) is not below "
                    f"critical = {merged['critical']} ({sources['critical']}); expected warning < critical")
            labels = tuple(sorted(merged.pop("labels").items()))
            out.append(ConditionRule(site=site, component=name, kind=kind, labels=labels, **merged))
    return out


def inhibited(severity: str, critical_state: str) -> bool:
    """Whether a warning is inhibited: its condition's critical alert is firing (or recovering),
    so that the condition is shown once, at its highest severity."""
    return severity == "warning" and critical_state in ("firing", "recovering")


def summary_text(rule: ConditionRule, severity: str, probability: float | None, band: tuple[float, float] | None,
                 exposure_s: float, limit: float | None, unit: str) -> str:
    """The alert's one-line summary: the rule's template filled in, or a default one."""
    if probability is None:
        return f"{rule.site}: {rule.component} {rule.kind}: no data (no sufficient estimate)"
    p = probability
    lo, hi = band if band is not None else (math.nan, math.nan)
    fields = {"site": rule.site, "component": rule.component, "kind": rule.kind, "severity": severity,
              "probability": p, "band_low": lo, "band_high": hi, "basis": rule.basis, "exposure_s": exposure_s,
              "limit": math.nan if limit is None else limit, "unit": unit}
    if rule.summary:
        try:
            return rule.summary.format(**fields)
        except (ValueError, KeyError, IndexError, AttributeError, TypeError) as exc:
            return f"{rule.summary} (could not be filled in: {exc})"
    lim = f"its limit of {limit:.0f} {unit}" if limit is not None else "its limit"
    what = f"{rule.component} beyond {lim}" if rule.kind == "overload" else f"{rule.component} slack (below zero)"
    when = f"within {exposure_s:.0f} s" if rule.basis == "exposure" else "at any instant (fraction of time)"
    band_txt = f" (5-95 % band {lo:.3g} to {hi:.3g})" if band is not None else ""
    return f"{rule.site}: P({what}) {when} = {p:.3g}{band_txt}"
