"""What a log says, in numbers: :class:`LogStats` reads a log once (linear scan, constant memory:
the time series are kept in bins whose width doubles whenever there are more than ``max_bins``)
and gathers duration and availability, the distributions of mean wind speed and turbulence
intensity, the alert episodes with their durations, the highest probability per component and
the time spent above each alert threshold, and the probabilities against wind speed."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from moorwatch.model.alerts import Conditions, cleared, fired
from moorwatch.model.timebase import NS
from moorwatch.replay.errors import LogError
from moorwatch.replay.reader import Scan, read_metadata

U_EDGES = np.arange(0.0, 41.0, 1.0)
TI_EDGES = np.arange(0.0, 0.52, 0.02)


@dataclass
class _Bins:
    """Time series in bins of ``width_ns`` (doubled to stay under ``max_bins``): per bin the
    mean of each named value and the max of each named maximum."""

    max_bins: int = 2000
    width_ns: int = 10 * NS
    t0: int | None = None
    sums: dict = field(default_factory=dict)  # bin -> {name: [sum, n]}
    maxs: dict = field(default_factory=dict)  # bin -> {name: max}

    def add(self, t: int, means: dict[str, float], maxima: dict[str, float]) -> None:
        if self.t0 is None:
            self.t0 = t
        b = (t - self.t0) // self.width_ns
        while b >= self.max_bins:
            self._halve()
            b = (t - self.t0) // self.width_ns
        s = self.sums.setdefault(b, {})
        for k, v in means.items():
            if v is not None and math.isfinite(v):
                acc = s.setdefault(k, [0.0, 0])
                acc[0] += v
                acc[1] += 1
        m = self.maxs.setdefault(b, {})
        for k, v in maxima.items():
            if v is not None and math.isfinite(v):
                m[k] = max(m.get(k, -math.inf), v)

    def _halve(self) -> None:
        sums, maxs = {}, {}
        for b, s in self.sums.items():
            d = sums.setdefault(b // 2, {})
            for k, (a, n) in s.items():
                acc = d.setdefault(k, [0.0, 0])
                acc[0] += a
                acc[1] += n
        for b, m in self.maxs.items():
            d = maxs.setdefault(b // 2, {})
            for k, v in m.items():
                d[k] = max(d.get(k, -math.inf), v)
        self.sums, self.maxs = sums, maxs
        self.width_ns *= 2

    def series(self, name: str, kind: str = "mean") -> tuple[np.ndarray, np.ndarray]:
        """(times of the bins' middles in ns since the Unix epoch, UTC; values) of one named
        series: every plot of a report shares this one clock."""
        src = self.sums if kind == "mean" else self.maxs
        keys = sorted(b for b in src if name in src[b])
        t0 = self.t0 or 0
        t = np.array([t0 + (b + 0.5) * self.width_ns for b in keys], dtype=np.int64)
        if kind == "mean":
            v = np.array([src[b][name][0] / src[b][name][1] for b in keys])
        else:
            v = np.array([src[b][name] for b in keys])
        return t, v


@dataclass
class SiteStats:
    site: str
    first_ns: int | None = None
    last_ns: int | None = None
    accepted: int = 0
    rejected: Counter = field(default_factory=Counter)
    estimates: int = 0
    sufficient: int = 0
    availability_sum: float = 0.0
    u_hist: np.ndarray = field(default_factory=lambda: np.zeros(U_EDGES.size - 1))
    ti_hist: np.ndarray = field(default_factory=lambda: np.zeros(TI_EDGES.size - 1))
    loads: int = 0
    components: list = field(default_factory=list)  # the loads' components, in the model's output order
    peak_wind: tuple[float, int] | None = None  # (highest mean wind speed m/s, its time ns)
    highest: dict = field(default_factory=dict)  # (component, kind) -> (p, time_ns, wind, linear_valid)
    above_s: dict = field(default_factory=dict)  # (component, kind, severity) -> seconds
    nonlinear_s: dict = field(default_factory=dict)  # component -> seconds outside the linear model
    p_vs_u: dict = field(default_factory=dict)  # (component, kind) -> {u bin: max p}
    episodes: list = field(default_factory=list)  # dicts: identity, started, ended, duration_s, peak
    fired: int = 0
    cleared: int = 0
    conditions: Conditions = field(default_factory=Conditions)
    bins: _Bins = field(default_factory=_Bins)
    _last_loads_ns: int | None = None
    _open: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) / NS

    @property
    def availability(self) -> float:
        return self.availability_sum / self.estimates if self.estimates else 0.0


#: (warning, critical, basis) of a condition without a recorded rule: the built-in defaults
_BUILTIN_RULE = {"overload": (0.01, 0.10, "exposure"), "slack": (0.05, 0.30, "exposure")}


def _recorded(meta: dict) -> tuple[dict[str, dict[tuple[str, str], tuple[float, float, str]]], dict[str, dict]]:
    """Per site, from the log's recorded configuration and model texts: each condition's
    (warning, critical, basis) as the recording resolved them (conditions whose rule is disabled
    are absent), and the settings the report shows (model, window, exposure, limits in N or
    N m, ...). An odd log (no configuration, a model that does not parse) gives no site: the
    built-in defaults apply and the report says the configuration is unknown."""
    from moorwatch.replay.run import structures_from
    from moorwatch.service.pipeline.config import ServiceConfig
    from moorwatch.service.pipeline.sites import site_settings

    rules: dict[str, dict[tuple[str, str], tuple[float, float, str]]] = {}
    settings: dict[str, dict] = {}
    try:
        cfg = ServiceConfig.model_validate_json(meta["configuration"]["json"])
        structures = structures_from(meta.get("models") or {"": ""})
        for sc in cfg.sites:
            st = site_settings(sc, structures)
            rules[sc.id] = {(r.component, r.kind): (r.warning, r.critical, r.basis) for r in st.rules if r.enabled}
            settings[sc.id] = {
                "model": sc.model or "embedded default (aerostat_50m)", "model_name": st.structure.spec.model.name,
                "rate_hz": st.rate_hz, "heading_deg": st.heading_deg, "window_s": st.window_s,
                "cadence_s": st.cadence_s, "exposure_s": st.exposure_s, "k_design": st.k_design,
                "method": st.method, "scales": st.scales, "response": st.response,
                "limits": {c: st.limits.get(c) for c in st.structure.output_names},
                "units": dict(zip(st.structure.output_names, st.structure.output_units, strict=True)),
            }
    except Exception:  # noqa: BLE001 - a report of an odd log still renders, with the defaults
        return {}, {}
    return rules, settings


class LogStats:
    """Everything :func:`write_report` shows, from one scan of ``paths`` (see the module docstring)."""

    def __init__(self, paths: list[str | Path]):
        self.paths = [Path(p) for p in paths]
        self.sites: dict[str, SiteStats] = {}
        self.truncated: list[str] = []
        for p in self.paths:
            if not p.is_file():
                raise LogError(f"log {str(p)!r} does not exist")
        self.meta: dict = read_metadata(self.paths[0])
        self.rules, self.settings = _recorded(self.meta)
        for p in self.paths:
            scan = Scan(p)
            for rec in scan:
                parts = rec.topic.strip("/").split("/")
                if len(parts) != 2:
                    continue
                self._record(parts[0], parts[1], rec)
            if scan.truncated:
                self.truncated.append(str(p))
        if not self.sites:
            raise LogError(f"log(s) {', '.join(map(str, self.paths))}: no moorwatch channels (/<site>/...) found")
        for s in self.sites.values():
            for ep in s._open.values():
                s.episodes.append({**ep, "ended_ns": None, "duration_s": (s.last_ns - ep["started_ns"]) / NS})

    def _site(self, site: str) -> SiteStats:
        if site not in self.sites:
            self.sites[site] = SiteStats(site)
        return self.sites[site]

    def _record(self, site: str, kind: str, rec) -> None:
        if kind == "wind":
            s = self._site(site)
            d = rec.json()
            times = [x["time_ns"] for x in d["samples"]]
            s.accepted += len(times)
            lo, hi = min(times), max(times)
            s.first_ns = lo if s.first_ns is None else min(s.first_ns, lo)
            s.last_ns = hi if s.last_ns is None else max(s.last_ns, hi)
        elif kind == "rejected":
            d = rec.json()
            self._site(site).rejected[d.get("reason", "?")] += int(d.get("count", 1))
        elif kind == "estimate":
            s = self._site(site)
            d = rec.json()
            s.estimates += 1
            s.availability_sum += d["availability"]
            if d["sufficient"]:
                s.sufficient += 1
                u, ti = d["mean_speed_m_s"], d["turbulence_intensity"]
                if u is not None and (s.peak_wind is None or u > s.peak_wind[0]):
                    s.peak_wind = (u, d["time_ns"])
                if u is not None:
                    s.u_hist += np.histogram([min(u, U_EDGES[-1] - 1e-9)], U_EDGES)[0]
                if ti is not None:
                    s.ti_hist += np.histogram([min(ti, TI_EDGES[-1] - 1e-9)], TI_EDGES)[0]
                s.bins.add(d["time_ns"], {"U": u, "TI": ti, "sigma_u": d["sigma_u_m_s"], "sigma_v": d["sigma_v_m_s"],
                                          "sigma_w": d["sigma_w_m_s"], "availability": d["availability"]}, {})
        elif kind == "loads":
            self._loads(self._site(site), rec.json())
        elif kind == "alerts":
            self._alert(self._site(site), rec.json())

    def _loads(self, s: SiteStats, d: dict) -> None:
        s.loads += 1
        if not s.components:
            s.components = [c["component"] for c in d["components"]]
        t = d["time_ns"]
        dt = 0.0 if s._last_loads_ns is None else min((t - s._last_loads_ns) / NS, 60.0)
        s._last_loads_ns = t
        means, maxima = {}, {}
        ubin = math.floor(d["wind_m_s"] * 2) / 2
        for c in d["components"]:
            means[f"rms/{c['component']}"] = c["rms"]
            valid = c.get("linear_valid", True)
            if not valid:
                s.nonlinear_s[c["component"]] = s.nonlinear_s.get(c["component"], 0.0) + dt
            for kind in ("overload", "slack"):
                p = c.get(f"p_{kind}")
                if p is None:
                    continue
                key = (c["component"], kind)
                if p > s.highest.get(key, (-1.0,))[0]:
                    s.highest[key] = (p, t, d["wind_m_s"], valid)
                maxima[f"p_{kind}/{c['component']}"] = p
                pv = s.p_vs_u.setdefault(key, {})
                pv[ubin] = max(pv.get(ubin, 0.0), p)
                rule = self.rule_for(s.site, c["component"], kind)
                if rule is None:
                    continue  # the rule is disabled
                pr = p if rule[2] == "exposure" else c.get(f"p_{kind}_now")
                if pr is not None:
                    maxima[f"read_{kind}/{c['component']}"] = pr  # what the rule reads, against its thresholds
                    for ep in s._open.values():  # an episode still firing: its peak so far
                        if ep["component"] == c["component"] and ep["kind"] == kind:
                            ep["peak"] = max(ep["peak"], pr)
                for sev, limit in zip(("warning", "critical"), rule[:2], strict=True):
                    if pr is not None and pr >= limit:
                        s.above_s[(c["component"], kind, sev)] = s.above_s.get((c["component"], kind, sev), 0.0) + dt
        s.bins.add(t, means, maxima)

    def rules_for(self, site: str) -> dict[tuple[str, str], tuple[float, float, str]] | None:
        """A site's recorded rules: (component, kind) -> (warning, critical, basis); None where
        the log does not say (the built-in defaults apply)."""
        return self.rules.get(site)

    def rule_for(self, site: str, component: str, kind: str) -> tuple[float, float, str] | None:
        """The (warning, critical, basis) of one condition as the log recorded it (the built-in
        defaults where the log does not say); None where its rule is disabled."""
        rules = self.rules_for(site)
        return rules.get((component, kind)) if rules is not None else _BUILTIN_RULE[kind]

    def thresholds_for(self, site: str) -> dict[str, dict[str, float | str]]:
        """A site's thresholds as plain data: 'component/kind' -> warning, critical, basis."""
        rules = self.rules_for(site)
        if rules is None:
            return {f"*/{k}": {"warning": w, "critical": c, "basis": b} for k, (w, c, b) in _BUILTIN_RULE.items()}
        return {f"{c}/{k}": {"warning": w, "critical": cr, "basis": b} for (c, k), (w, cr, b) in sorted(rules.items())}

    def _alert(self, s: SiteStats, d: dict) -> None:
        ident = d["identity"]
        cond = d.get("condition") or ident.rsplit("/", 1)[0]
        s.conditions.update(cond, d["severity"], d["from_state"], d["to_state"])
        if fired(d["from_state"], d["to_state"]):
            s.fired += 1
            s._open[ident] = {"identity": ident, "component": d["component"], "kind": d["kind"],
                              "severity": d["severity"], "started_ns": d.get("started_ns") or d["time_ns"],
                              "peak": d.get("peak_probability") or 0.0, "linear_valid": d.get("linear_valid")}
        elif cleared(d["from_state"], d["to_state"]):
            s.cleared += 1
            ep = s._open.pop(ident, None)
            if ep is not None:
                end = d.get("ended_ns") or d["time_ns"]
                s.episodes.append({**ep, "ended_ns": end, "duration_s": (end - ep["started_ns"]) / NS,
                                   "peak": max(ep["peak"], d.get("peak_probability") or 0.0)})
        elif ident in s._open and d.get("peak_probability"):
            s._open[ident]["peak"] = max(s._open[ident]["peak"], d["peak_probability"])

    def summary(self) -> dict:
        """The report's numbers as plain data (also written as report.json)."""
        out = {"files": [str(p) for p in self.paths], "truncated": self.truncated, "sites": {}}
        for s in self.sites.values():
            out["sites"][s.site] = {
                "first_ns": s.first_ns, "last_ns": s.last_ns, "duration_s": s.duration_s,
                "accepted": s.accepted, "rejected": dict(s.rejected), "estimates": s.estimates,
                "sufficient_fraction": s.sufficient / s.estimates if s.estimates else 0.0,
                "mean_availability": s.availability, "loads": s.loads,
                "peak_wind": None if s.peak_wind is None else {"m_s": s.peak_wind[0], "time_ns": s.peak_wind[1]},
                "settings": self.settings.get(s.site),
                "wind_speed_histogram": {"edges_m_s": U_EDGES.tolist(), "counts": s.u_hist.astype(int).tolist()},
                "turbulence_intensity_histogram": {"edges": TI_EDGES.round(2).tolist(),
                                                   "counts": s.ti_hist.astype(int).tolist()},
                "alerts_fired": s.fired, "alerts_cleared": s.cleared,
                "conditions_fired": s.conditions.fired, "conditions_reached_critical": s.conditions.escalated,
                "conditions_cleared": s.conditions.cleared,
                "firing_at_end": [{"condition": c, "severity": sev} for c, sev in s.conditions.firing()],
                "episodes": sorted(s.episodes, key=lambda e: e["started_ns"]),
                "highest": {f"{c}/{k}": {"p": p, "time_ns": t, "wind_m_s": u, "linear_valid": ok}
                            for (c, k), (p, t, u, ok) in sorted(s.highest.items())},
                "time_outside_linear_model_s": dict(sorted(s.nonlinear_s.items())),
                "time_above_s": {f"{c}/{k}/{sev}": v for (c, k, sev), v in sorted(s.above_s.items())},
                "thresholds": self.thresholds_for(s.site),
            }
        return out
