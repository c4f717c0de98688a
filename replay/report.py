"""`moorwatch report` and `moorwatch compare`: what a log says, in numbers, plots and a page.

:class:`LogStats` reads a log once (linear scan, constant memory: the time series are kept in
bins whose width doubles whenever there are more than ``max_bins``) and gathers: duration and
availability, the distributions of mean wind speed and turbulence intensity, the alert
episodes with their durations, the highest probability per component and the time spent above
each alert threshold, and the probabilities against wind speed.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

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
        """(times in s since the first record, values) of one named series."""
        src = self.sums if kind == "mean" else self.maxs
        keys = sorted(b for b in src if name in src[b])
        t = np.array([(b + 0.5) * self.width_ns / NS for b in keys])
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
    highest: dict = field(default_factory=dict)  # (component, kind) -> (p, time_ns, wind, linear_valid)
    above_s: dict = field(default_factory=dict)  # (component, kind, severity) -> seconds
    nonlinear_s: dict = field(default_factory=dict)  # component -> seconds outside the linear model
    p_vs_u: dict = field(default_factory=dict)  # (component, kind) -> {u bin: max p}
    episodes: list = field(default_factory=list)  # dicts: identity, started, ended, duration_s, peak
    fired: int = 0
    cleared: int = 0
    bins: _Bins = field(default_factory=_Bins)
    _last_loads_ns: int | None = None
    _open: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) / NS

    @property
    def availability(self) -> float:
        return self.availability_sum / self.estimates if self.estimates else 0.0


def _thresholds(meta: dict) -> dict[str, dict[str, float]]:
    """Per site: the alert thresholds the recording used (defaults where none is recorded)."""
    from moorwatch.service.pipeline.config import AlertConfig, ServiceConfig

    out: dict[str, dict[str, float]] = {}
    cfg = None
    if "configuration" in meta:
        try:
            cfg = ServiceConfig.model_validate_json(meta["configuration"]["json"])
        except Exception:  # noqa: BLE001 - a report of an odd log still renders, with the defaults
            cfg = None
    sites = {s.id: s.alerts for s in cfg.sites} if cfg else {}
    default = AlertConfig()
    for site in sites or {}:
        out[site] = sites[site].model_dump()
    out["*"] = default.model_dump()
    return out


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
        self.thresholds = _thresholds(self.meta)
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
            self._site(site).rejected[rec.json().get("reason", "?")] += 1
        elif kind == "estimate":
            s = self._site(site)
            d = rec.json()
            s.estimates += 1
            s.availability_sum += d["availability"]
            if d["sufficient"]:
                s.sufficient += 1
                u, ti = d["mean_speed_m_s"], d["turbulence_intensity"]
                if u is not None:
                    s.u_hist += np.histogram([min(u, U_EDGES[-1] - 1e-9)], U_EDGES)[0]
                if ti is not None:
                    s.ti_hist += np.histogram([min(ti, TI_EDGES[-1] - 1e-9)], TI_EDGES)[0]
                s.bins.add(d["time_ns"], {"U": u, "TI": ti, "sigma_u": d["sigma_u_m_s"], "sigma_v": d["sigma_v_m_s"],
                                          "sigma_w": d["sigma_w_m_s"]}, {})
        elif kind == "loads":
            self._loads(self._site(site), rec.json())
        elif kind == "alerts":
            self._alert(self._site(site), rec.json())

    def _loads(self, s: SiteStats, d: dict) -> None:
        s.loads += 1
        t = d["time_ns"]
        dt = 0.0 if s._last_loads_ns is None else min((t - s._last_loads_ns) / NS, 60.0)
        s._last_loads_ns = t
        th = self.thresholds_for(s.site)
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
                for sev in ("warning", "critical"):
                    limit = th[f"{kind}_{sev}"]
                    if p >= limit:
                        s.above_s[(c["component"], kind, sev)] = s.above_s.get((c["component"], kind, sev), 0.0) + dt
        s.bins.add(t, means, maxima)

    def thresholds_for(self, site: str) -> dict[str, float]:
        return self.thresholds.get(site, self.thresholds["*"])

    def _alert(self, s: SiteStats, d: dict) -> None:
        ident = d["identity"]
        if d["to_state"] == "firing" and d["from_state"] == "pending":
            s.fired += 1
            s._open[ident] = {"identity": ident, "component": d["component"], "kind": d["kind"],
                              "severity": d["severity"], "started_ns": d.get("started_ns") or d["time_ns"],
                              "peak": d.get("peak_probability") or 0.0}
        elif d["to_state"] == "normal" and d["from_state"] == "recovering":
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
                "wind_speed_histogram": {"edges_m_s": U_EDGES.tolist(), "counts": s.u_hist.astype(int).tolist()},
                "turbulence_intensity_histogram": {"edges": TI_EDGES.round(2).tolist(),
                                                   "counts": s.ti_hist.astype(int).tolist()},
                "alerts_fired": s.fired, "alerts_cleared": s.cleared,
                "episodes": sorted(s.episodes, key=lambda e: e["started_ns"]),
                "highest": {f"{c}/{k}": {"p": p, "time_ns": t, "wind_m_s": u, "linear_valid": ok}
                            for (c, k), (p, t, u, ok) in sorted(s.highest.items())},
                "time_outside_linear_model_s": dict(sorted(s.nonlinear_s.items())),
                "time_above_s": {f"{c}/{k}/{sev}": v for (c, k, sev), v in sorted(s.above_s.items())},
                "thresholds": self.thresholds_for(s.site),
            }
        return out


# ---- plots and page ----------------------------------------------------------------------
def _plots(stats: LogStats, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for s in stats.sites.values():
        if not (s.estimates or s.loads):
            continue  # a site seen only in rejections (an unknown site) has nothing to plot
        th = stats.thresholds_for(s.site)
        hours = s.duration_s > 7200
        div, xlabel = (3600, "hours since the first sample") if hours else (60, "minutes since the first sample")
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
        t, u = s.bins.series("U")
        a1.plot(t / div, u, label="U")
        for name in ("sigma_u", "sigma_v", "sigma_w"):
            tt, v = s.bins.series(name)
            a1.plot(tt / div, v, label=name)
        a1.set_ylabel("m/s")
        a1.legend(loc="upper right", fontsize=8)
        tt, ti = s.bins.series("TI")
        a2.plot(tt / div, ti, color="C4")
        a2.set_ylabel("turbulence intensity")
        a2.set_xlabel(xlabel)
        fig.suptitle(f"{s.site}: wind and turbulence")
        files.append(_save(fig, out / f"{s.site}-wind.png"))

        fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
        comps = sorted({k[0] for k in s.highest} | {n.split("/", 1)[1] for b in s.bins.sums.values() for n in b
                                                     if n.startswith("rms/")})
        for c in comps:
            tt, v = s.bins.series(f"rms/{c}")
            if v.size:
                a1.plot(tt / div, v, label=c)
        a1.set_ylabel("RMS (N, N m)")
        a1.set_yscale("log")
        a1.legend(loc="upper right", fontsize=7, ncol=3)
        for (c, kind) in sorted(s.highest):
            tt, v = s.bins.series(f"p_{kind}/{c}", "max")
            if v.size:
                a2.plot(tt / div, np.maximum(v, 1e-12), label=f"{kind} {c}", ls="-" if kind == "overload" else "--")
        for key in ("overload_warning", "overload_critical", "slack_warning", "slack_critical"):
            a2.axhline(th[key], color="grey", lw=0.6, ls=":")
        a2.set_yscale("log")
        a2.set_ylim(1e-8, 1.5)
        a2.set_ylabel("probability within the exposure")
        a2.set_xlabel(xlabel)
        a2.legend(loc="lower right", fontsize=7, ncol=3)
        fig.suptitle(f"{s.site}: load RMS and probabilities")
        files.append(_save(fig, out / f"{s.site}-loads.png"))

        fig, ax = plt.subplots(figsize=(8, 5))
        for (c, kind), pv in sorted(s.p_vs_u.items()):
            us = sorted(pv)
            ax.plot(us, [max(pv[u], 1e-12) for u in us], marker=".", label=f"{kind} {c}",
                    ls="-" if kind == "overload" else "--")
        ax.set_yscale("log")
        ax.set_ylim(1e-8, 1.5)
        ax.set_xlabel("mean wind speed (m/s)")
        ax.set_ylabel("highest probability seen")
        ax.legend(fontsize=7, ncol=2)
        ax.set_title(f"{s.site}: probability of overload and slack against wind speed")
        files.append(_save(fig, out / f"{s.site}-probability-vs-wind.png"))

        # the alert timeline: one row per rule that fired, a bar per episode (red critical)
        eps = sorted(s.episodes, key=lambda e: (e["identity"], e["started_ns"]))
        names = sorted({e["identity"] for e in eps})
        fig, ax = plt.subplots(figsize=(10, max(2.5, 0.28 * len(names) + 1.2)))
        t0 = s.first_ns or 0
        for row, name in enumerate(names):
            for e in (x for x in eps if x["identity"] == name):
                start = (e["started_ns"] - t0) / NS / div
                ax.broken_barh([(start, e["duration_s"] / div)], (row - 0.4, 0.8),
                               color="C3" if e["severity"] == "critical" else "C1")
        ax.set_yticks(range(len(names)), [n.split("/", 1)[-1] for n in names], fontsize=7)
        ax.set_xlim(0, max(s.duration_s / div, 1e-9))
        ax.set_xlabel(xlabel)
        ax.set_title(f"{s.site}: alert episodes (orange warning, red critical)"
                     + ("" if names else ": none fired"))
        files.append(_save(fig, out / f"{s.site}-alerts.png"))
    return files


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _when(ns: int | None) -> str:
    import time

    return "-" if ns is None else time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(ns / NS))


def _html(stats: LogStats, plots: list[Path]) -> str:
    summ = stats.summary()
    esc = html.escape
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>moorwatch report</title>",
             "<style>body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse}"
             "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}th{background:#eee}"
             "img{max-width:100%}</style></head><body>",
             f"<h1>moorwatch report</h1><p>{esc(', '.join(summ['files']))}</p>"]
    if stats.truncated:
        parts.append(f"<p><b>Not finished by its writer (read to the last complete chunk):</b> "
                     f"{esc(', '.join(stats.truncated))}</p>")
    for site, s in summ["sites"].items():
        parts.append(f"<h2>Site {esc(site)}</h2><table>")
        rows = [("from", _when(s["first_ns"])), ("to", _when(s["last_ns"])),
                ("duration", f"{s['duration_s'] / 3600:.2f} h"), ("samples accepted", s["accepted"]),
                ("inputs rejected", f"{sum(s['rejected'].values())} {s['rejected'] or ''}"),
                ("estimates (sufficient)", f"{s['estimates']} ({100 * s['sufficient_fraction']:.1f} %)"),
                ("mean availability", f"{100 * s['mean_availability']:.1f} %"),
                ("alerts fired / cleared", f"{s['alerts_fired']} / {s['alerts_cleared']}")]
        parts += [f"<tr><th>{esc(k)}</th><td>{esc(str(v))}</td></tr>" for k, v in rows]
        parts.append("</table><h3>Highest probabilities and time above the thresholds</h3><table><tr>"
                     "<th>component</th><th>kind</th><th>highest P</th><th>at</th><th>wind m/s</th>"
                     "<th>linear model then</th>"
                     "<th>time above warning</th><th>time above critical</th></tr>")
        for key, h in s["highest"].items():
            c, k = key.split("/")
            w = s["time_above_s"].get(f"{c}/{k}/warning", 0.0)
            cr = s["time_above_s"].get(f"{c}/{k}/critical", 0.0)
            lin = "valid" if h.get("linear_valid", True) else "<b>outside (line slack)</b>"
            parts.append(f"<tr><td>{esc(c)}</td><td>{k}</td><td>{h['p']:.3g}</td><td>{_when(h['time_ns'])}</td>"
                         f"<td>{h['wind_m_s']:.1f}</td><td>{lin}</td><td>{w:.0f} s</td><td>{cr:.0f} s</td></tr>")
        parts.append("</table>")
        outside = s.get("time_outside_linear_model_s", {})
        if outside:
            parts.append("<h3>Time outside the linear model</h3><p>Where a line's static tension is less than "
                         "3 RMS it goes slack and the linear model no longer holds: its probabilities there are "
                         "indications, not predictions.</p><table><tr><th>component</th><th>time</th>"
                         "<th>share of the loads updates' time</th></tr>")
            total = max(s["duration_s"], 1e-9)
            for comp, secs in outside.items():
                parts.append(f"<tr><td>{esc(comp)}</td><td>{secs:.0f} s</td><td>{100 * secs / total:.1f} %</td></tr>")
            parts.append("</table>")
        parts.append("<h3>Alert episodes</h3><table><tr><th>alert</th><th>started</th><th>ended</th>"
                     "<th>duration</th><th>peak P</th></tr>")
        for ep in s["episodes"]:
            parts.append(f"<tr><td>{esc(ep['identity'])}</td><td>{_when(ep['started_ns'])}</td>"
                         f"<td>{_when(ep['ended_ns']) if ep['ended_ns'] else 'still firing'}</td>"
                         f"<td>{ep['duration_s']:.0f} s</td><td>{ep['peak']:.3g}</td></tr>")
        parts.append("</table><h3>Wind speed and turbulence intensity (estimates)</h3><table><tr><th>U m/s</th>")
        uh = s["wind_speed_histogram"]
        nz = [i for i, c in enumerate(uh["counts"]) if c]
        parts.append("".join(f"<th>{uh['edges_m_s'][i]:.0f}-{uh['edges_m_s'][i + 1]:.0f}</th>" for i in nz))
        parts.append("</tr><tr><td>count</td>" + "".join(f"<td>{uh['counts'][i]}</td>" for i in nz) + "</tr></table>")
        th = s["turbulence_intensity_histogram"]
        nz = [i for i, c in enumerate(th["counts"]) if c]
        parts.append("<table><tr><th>TI</th>" + "".join(f"<th>{th['edges'][i]:.2f}-{th['edges'][i + 1]:.2f}</th>"
                                                         for i in nz))
        parts.append("</tr><tr><td>count</td>" + "".join(f"<td>{th['counts'][i]}</td>" for i in nz) + "</tr></table>")
        for p in plots:
            if p.name.startswith(f"{site}-"):
                data = base64.b64encode(p.read_bytes()).decode()
                parts.append(f"<h3>{esc(p.stem)}</h3><img alt='{esc(p.stem)}' src='data:image/png;base64,{data}'>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(log: str | Path | list, out: str | Path | None = None) -> Path:
    """report.html (self-contained: the plots are embedded), report.json and the PNG plots in
    ``out`` (default: ``<log>-report/`` beside the log). Returns the folder."""
    logs = log if isinstance(log, list) else [log]
    first = Path(logs[0])
    dest = Path(out) if out else first.with_name(first.stem + "-report")
    dest.mkdir(parents=True, exist_ok=True)
    stats = LogStats(logs)
    plots = _plots(stats, dest)
    (dest / "report.json").write_text(json.dumps(stats.summary(), indent=2))
    (dest / "report.html").write_text(_html(stats, plots), encoding="utf-8")
    return dest


def compare_logs(a: str | Path, b: str | Path) -> tuple[str, dict]:
    """Two runs side by side (a recorded log and its what-if replay, say): per site and
    component the highest probabilities and the time above the warning threshold, and the
    alerts fired. Returns the text table and the data."""
    from rich.console import Console
    from rich.table import Table

    sa, sb = LogStats([a]).summary(), LogStats([b]).summary()
    data: dict = {}
    console = Console(record=True, width=140, file=io.StringIO())
    for site in sorted(set(sa["sites"]) | set(sb["sites"])):
        x, y = sa["sites"].get(site, {}), sb["sites"].get(site, {})
        t = Table(title=f"{site}: {Path(a).name} vs {Path(b).name}")
        for col in ("component / kind", "highest P (A)", "highest P (B)", "above warning A (s)",
                    "above warning B (s)"):
            t.add_column(col, justify="right")
        keys = sorted(set(x.get("highest", {})) | set(y.get("highest", {})))
        rows = {}
        for k in keys:
            pa = x.get("highest", {}).get(k, {}).get("p")
            pb = y.get("highest", {}).get(k, {}).get("p")
            wa = x.get("time_above_s", {}).get(f"{k}/warning", 0.0)
            wb = y.get("time_above_s", {}).get(f"{k}/warning", 0.0)
            rows[k] = {"a": pa, "b": pb, "above_a_s": wa, "above_b_s": wb}
            t.add_row(k, "-" if pa is None else f"{pa:.3g}", "-" if pb is None else f"{pb:.3g}", f"{wa:.0f}",
                      f"{wb:.0f}")
        t.add_row("alerts fired", str(x.get("alerts_fired", 0)), str(y.get("alerts_fired", 0)), "", "")
        data[site] = {"components": rows, "alerts_fired": (x.get("alerts_fired", 0), y.get("alerts_fired", 0))}
        console.print(t)
    return console.export_text(), data
