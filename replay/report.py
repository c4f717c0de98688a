"""`moorwatch report` and `moorwatch compare`: what a log says, as a self-contained page (the
numbers of :class:`moorwatch.replay.stats.LogStats`, the plots of :mod:`moorwatch.replay.plots`)
and as two runs side by side."""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

from moorwatch.model.timebase import NS
from moorwatch.replay.plots import plots as _plots
from moorwatch.replay.stats import LogStats

__all__ = ["LogStats", "compare_logs", "write_report"]


def _when(ns: int | None) -> str:
    """A time as the report writes it: UTC, to the second."""
    import time

    return "-" if ns is None else time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(ns / NS))


def _span(seconds: float) -> str:
    return f"{seconds / 3600:.2f} h" if seconds >= 7200 else f"{seconds / 60:.1f} min" if seconds >= 120 else \
        f"{seconds:.0f} s"


def headline(site: str, s: dict) -> list[str]:
    """What happened at a site, in sentences, for the top of the report: the span, the peak
    wind, the conditions fired and still firing, the highest probabilities and the model's
    validity. Times are UTC."""
    out = [f"{_when(s['first_ns'])} to {_when(s['last_ns'])} UTC ({_span(s['duration_s'])}): "
           f"{s['accepted']} samples accepted, {sum(s['rejected'].values())} inputs rejected, "
           f"mean availability {100 * s['mean_availability']:.1f} %."]
    if s.get("peak_wind"):
        out.append(f"Mean wind peaked at {s['peak_wind']['m_s']:.1f} m/s at {_when(s['peak_wind']['time_ns'])}.")
    else:
        out.append("No estimate was sufficient: no loads were computed.")
    if s["conditions_fired"]:
        still = ", ".join(f"{f['condition'].split('/', 1)[-1]} ({f['severity']})" for f in s["firing_at_end"])
        out.append(f"{s['conditions_fired']} alert conditions fired ({s['conditions_reached_critical']} reached "
                   f"critical); {s['conditions_cleared']} cleared; "
                   + (f"<b>still firing at the end: {still}</b>." if still else "none still firing at the end."))
    else:
        out.append("No alert fired.")
    for kind in ("overload", "slack"):
        top = sorted(((k, v) for k, v in s["highest"].items() if k.endswith("/" + kind)), key=lambda kv: -kv[1]["p"])
        if top:
            out.append(f"Highest P({kind}) within the exposure: " + "; ".join(
                f"{k.rsplit('/', 1)[0]} {v['p']:.3g} at {_when(v['time_ns'])} ({v['wind_m_s']:.1f} m/s)"
                for k, v in top[:3]) + ".")
    outside = s.get("time_outside_linear_model_s", {})
    if outside:
        worst = max(outside.items(), key=lambda kv: kv[1])
        out.append(f"Outside the linear model (a line's static tension below 3 RMS) for part of the log: "
                   f"{', '.join(outside)}; longest {worst[0]} for {_span(worst[1])}. Probabilities there are "
                   "indications, not predictions.")
    else:
        out.append("The linear model held throughout.")
    return out


def _configuration(s: dict) -> list[str]:
    esc = html.escape
    st = s.get("settings")
    if not st:
        return ["<h3>Configuration</h3><p>The log records no configuration this version can read: the "
                "built-in alert thresholds are shown and applied.</p>"]
    rows = [("model", f"{st['model']} ({st['model_name']})"), ("sample rate", f"{st['rate_hz']:g} Hz"),
            ("heading of the mast's zero", f"{st['heading_deg']:g} deg"),
            ("estimation window", f"{st['window_s']:g} s, an update every {st['cadence_s']:g} s"),
            ("exposure of the probabilities", f"{st['exposure_s']:g} s"), ("design factor", f"{st['k_design']:g}"),
            ("response", f"{st['response']} ({st['method']} method), turbulence scales {st['scales']}")]
    parts = ["<h3>Configuration (as recorded in the log)</h3><table>"]
    parts += [f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in rows]
    parts.append("</table><h3>Limits (overload is |load| beyond them)</h3><table><tr><th>component</th>"
                 "<th>limit</th></tr>")
    for c, lim in st["limits"].items():
        unit = st["units"].get(c, "")
        parts.append(f"<tr><td>{esc(c)}</td><td>{'not monitored' if lim is None else f'{lim:,.0f} {unit}'}</td></tr>")
    parts.append("</table>")
    return parts


def _html(stats: LogStats, plots: list[Path]) -> str:
    summ = stats.summary()
    esc = html.escape
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>moorwatch report</title>",
             "<style>body{font-family:sans-serif;margin:2em;max-width:1150px}table{border-collapse:collapse}"
             "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}th{background:#eee}"
             "img{max-width:100%}.summary{background:#f6f6f0;border:1px solid #ccc;padding:0.5em 1.5em}"
             "</style></head><body>",
             f"<h1>moorwatch report</h1><p>{esc(', '.join(summ['files']))}. All times are UTC, from the "
             "samples' own timestamps.</p>"]
    if stats.truncated:
        parts.append(f"<p><b>Not finished by its writer (read to the last complete chunk):</b> "
                     f"{esc(', '.join(stats.truncated))}</p>")
    for site, s in summ["sites"].items():
        parts.append(f"<h2>Site {esc(site)}</h2><div class='summary'><h3>Summary</h3><ul>")
        parts += [f"<li>{line}</li>" for line in headline(site, s)]
        parts.append("</ul></div>")
        for p in plots:
            if p.name == f"{site}-wind.png" or p.name == f"{site}-alerts.png":
                parts.append(_img(p))
        parts += _configuration(s)
        parts.append("<h3>Alert rules</h3><table><tr><th>condition</th><th>warning</th><th>critical</th>"
                     "<th>reads</th></tr>")
        for key, r in s["thresholds"].items():
            reads = "P within the exposure" if r["basis"] == "exposure" else "P now (fraction of time)"
            parts.append(f"<tr><td>{esc(key)}</td><td>{r['warning']:g}</td><td>{r['critical']:g}</td>"
                         f"<td>{reads}</td></tr>")
        parts.append("</table><h3>Highest probabilities and time above the thresholds</h3><table><tr>"
                     "<th>component</th><th>kind</th><th>highest P</th><th>at (UTC)</th><th>wind m/s</th>"
                     "<th>linear model then</th>"
                     "<th>time above warning</th><th>time above critical</th></tr>")
        for key, h in s["highest"].items():
            c, k = key.rsplit("/", 1)  # a component name may hold a slash; a kind never does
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
                         "<th>share of the log's span</th></tr>")
            total = max(s["duration_s"], 1e-9)
            for comp, secs in outside.items():
                parts.append(f"<tr><td>{esc(comp)}</td><td>{secs:.0f} s</td><td>{100 * secs / total:.1f} %</td></tr>")
            parts.append("</table>")
        parts.append("<h3>Alert episodes</h3><p>The peak is the highest probability the rule read over the "
                     "episode (to the end of the log for one still firing).</p><table><tr><th>alert</th>"
                     "<th>started (UTC)</th><th>ended (UTC)</th><th>duration</th><th>peak P</th></tr>")
        for ep in s["episodes"]:
            parts.append(f"<tr><td>{esc(ep['identity'])}</td><td>{_when(ep['started_ns'])}</td>"
                         f"<td>{_when(ep['ended_ns']) if ep['ended_ns'] else '<b>still firing</b>'}</td>"
                         f"<td>{ep['duration_s']:.0f} s</td><td>{ep['peak']:.3g}</td></tr>")
        parts.append("</table>")
        for p in plots:
            if p.name.startswith(f"{site}-") and p.name not in (f"{site}-wind.png", f"{site}-alerts.png"):
                parts.append(_img(p))
        parts.append("<h3>Wind speed and turbulence intensity (sufficient estimates)</h3><table><tr><th>U m/s</th>")
        uh = s["wind_speed_histogram"]
        nz = [i for i, c in enumerate(uh["counts"]) if c]
        parts.append("".join(f"<th>{uh['edges_m_s'][i]:.0f}-{uh['edges_m_s'][i + 1]:.0f}</th>" for i in nz))
        parts.append("</tr><tr><td>count</td>" + "".join(f"<td>{uh['counts'][i]}</td>" for i in nz) + "</tr></table>")
        th = s["turbulence_intensity_histogram"]
        nz = [i for i, c in enumerate(th["counts"]) if c]
        parts.append("<table><tr><th>TI</th>" + "".join(f"<th>{th['edges'][i]:.2f}-{th['edges'][i + 1]:.2f}</th>"
                                                         for i in nz))
        parts.append("</tr><tr><td>count</td>" + "".join(f"<td>{th['counts'][i]}</td>" for i in nz) + "</tr></table>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _img(p: Path) -> str:
    data = base64.b64encode(p.read_bytes()).decode()
    return f"<h3>{html.escape(p.stem)}</h3><img alt='{html.escape(p.stem)}' src='data:image/png;base64,{data}'>"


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
