"""The report's plots (matplotlib, headless), per site, all on one clock: UTC from the log's
own timestamps (event time).

- ``<site>-wind.png``: mean wind speed, the three turbulence sigmas, turbulence intensity and
  availability, one panel per unit;
- ``<site>-loads.png``: small multiples, one row per component: its load RMS (in its own
  unit) and the probabilities its alert rules read, on a log scale with the rules' labelled
  thresholds;
- ``<site>-probability-vs-wind.png``: the same probabilities against mean wind speed, one
  panel per component;
- ``<site>-alerts.png``: the alert episodes, one row per alert, on the same time axis.

Components whose series are equal throughout (a symmetric pair, such as line_1 and line_4 of
the symmetric default model) share one panel titled ``line_1 = line_4``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from moorwatch.model.timebase import NS
from moorwatch.replay.stats import LogStats, SiteStats

#: one style per kind of probability, the same in every panel and plot
KIND_STYLE = {"overload": {"color": "#b2182b", "ls": "-", "lw": 1.3},
              "slack": {"color": "#2166ac", "ls": "--", "lw": 1.3}}
#: one style per severity of a threshold line
SEVERITY_STYLE = {"warning": {"color": "#e08214", "ls": ":", "lw": 1.0},
                  "critical": {"color": "#b2182b", "ls": "-.", "lw": 1.0}}
P_FLOOR = 1e-8  # the bottom of every probability axis


def _datetimes(t_ns: np.ndarray) -> np.ndarray:
    return np.asarray(t_ns, dtype=np.int64).astype("datetime64[ns]")


def _time_axis(ax, s: SiteStats) -> None:
    import matplotlib.dates as mdates

    loc = mdates.AutoDateLocator()
    ax.xaxis.set_major_locator(loc)
    ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(loc))
    if s.first_ns is not None and s.last_ns is not None and s.last_ns > s.first_ns:
        ax.set_xlim(_datetimes(np.array([s.first_ns, s.last_ns])))


def groups(s: SiteStats) -> list[list[str]]:
    """The site's components, those whose RMS and probability series are equal throughout
    merged into one group (in output order where the log's loads give it)."""
    comps = list(dict.fromkeys(c for c, _ in s.highest)) or sorted(
        {n.split("/", 1)[1] for b in s.bins.sums.values() for n in b if n.startswith("rms/")})
    order = s.components or comps
    comps = [c for c in order if c in set(comps)] + [c for c in comps if c not in set(order)]

    def series(c: str) -> list[tuple[np.ndarray, np.ndarray]]:
        return [s.bins.series(name, kind) for name, kind in
                ((f"rms/{c}", "mean"), (f"read_overload/{c}", "max"), (f"read_slack/{c}", "max"))]

    def equal(a: list, b: list) -> bool:
        return any(t.size for t, _ in a) and all(
            ta.shape == tb.shape and np.array_equal(ta, tb) and np.allclose(va, vb, rtol=1e-6, atol=1e-300)
            for (ta, va), (tb, vb) in zip(a, b, strict=True))

    out: list[list[str]] = []
    sigs: list[list] = []
    for c in comps:
        mine = series(c)
        for g, other in zip(out, sigs, strict=True):
            if equal(mine, other):
                g.append(c)
                break
        else:
            out.append([c])
            sigs.append(mine)
    return out


def _thresholds(ax, rule: tuple[float, float, str] | None, kind: str, label_side: bool) -> None:
    if rule is None:
        return
    for value, sev in zip(rule[:2], ("warning", "critical"), strict=True):
        ax.axhline(value, **SEVERITY_STYLE[sev])
        if label_side:
            ax.annotate(f"{kind} {sev} {value:g}", (1.0, value), xycoords=("axes fraction", "data"),
                        xytext=(3, 0), textcoords="offset points", fontsize=6, va="center",
                        color=SEVERITY_STYLE[sev]["color"], annotation_clip=False)


def _basis_label(rule) -> str:
    return "" if rule is None else (" (within the exposure)" if rule[2] == "exposure" else " (now)")


def wind_state(s: SiteStats) -> str:
    if s.peak_wind is None:
        return "no sufficient estimate"
    return f"peak mean wind {s.peak_wind[0]:.1f} m/s"


def plots(stats: LogStats, out: Path) -> list[Path]:
    """The PNG plots of every site with estimates or loads, written into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for s in stats.sites.values():
        if not (s.estimates or s.loads):
            continue  # a site seen only in rejections (an unknown site) has nothing to plot
        files.append(_wind(plt, s, out, (stats.settings.get(s.site) or {}).get("window_s")))
        files.append(_loads(plt, stats, s, out))
        files.append(_p_vs_u(plt, stats, s, out))
        files.append(_alerts(plt, s, out))
    return files


def _wind(plt, s: SiteStats, out: Path, window_s: float | None) -> Path:
    fig, axes = plt.subplots(4, 1, figsize=(10, 8), sharex=True, layout="constrained",
                             gridspec_kw={"height_ratios": [3, 2, 2, 1.3]})
    t, u = s.bins.series("U")
    axes[0].plot(_datetimes(t), u, color="k", lw=1.2,
                 label=f"U (mean over the {window_s:g} s window)" if window_s else "U (window mean)")
    if s.peak_wind is not None:
        axes[0].plot(_datetimes(np.array([s.peak_wind[1]])), [s.peak_wind[0]], "v", color="#b2182b",
                     label=f"peak {s.peak_wind[0]:.1f} m/s")
    axes[0].set_ylabel("mean speed (m/s)")
    axes[0].legend(loc="upper left", fontsize=7, frameon=False)
    for name, color, ls in (("sigma_u", "#1b7837", "-"), ("sigma_v", "#762a83", "--"), ("sigma_w", "#e08214", ":")):
        tt, v = s.bins.series(name)
        axes[1].plot(_datetimes(tt), v, color=color, ls=ls, lw=1.2, label=name)
    axes[1].set_ylabel("turbulence RMS (m/s)")
    axes[1].legend(loc="upper left", fontsize=7, ncol=3, frameon=False)
    tt, ti = s.bins.series("TI")
    axes[2].plot(_datetimes(tt), ti, color="#2166ac", lw=1.2)
    axes[2].set_ylabel("intensity sigma_u/U (-)")
    tt, av = s.bins.series("availability")
    axes[3].plot(_datetimes(tt), 100 * av, color="0.3", lw=1.0)
    axes[3].set_ylabel("availability (%)")
    axes[3].set_ylim(0, 105)
    axes[3].set_xlabel("time (UTC)")
    for ax in axes:
        ax.grid(alpha=0.3)
        _time_axis(ax, s)
    fig.suptitle(f"{s.site}: wind and turbulence (estimates over the window; {wind_state(s)})")
    return _save(fig, out / f"{s.site}-wind.png")


def _loads(plt, stats: LogStats, s: SiteStats, out: Path) -> Path:
    gs = groups(s)
    units = (stats.settings.get(s.site) or {}).get("units", {})
    fig, axes = plt.subplots(max(len(gs), 1), 2, figsize=(12, 1.9 * max(len(gs), 1) + 1.2), sharex=True,
                             squeeze=False, layout="constrained")
    for row, g in enumerate(gs):
        c = g[0]
        name = " = ".join(g)
        ar, ap = axes[row]
        tt, v = s.bins.series(f"rms/{c}")
        ar.plot(_datetimes(tt), v, color="k", lw=1.1)
        ar.set_ylabel(f"RMS ({units.get(c, 'N or N m')})", fontsize=7)
        ar.set_title(name, fontsize=8, loc="left")
        for kind in ("overload", "slack"):
            rule = stats.rule_for(s.site, c, kind)
            tt, v = s.bins.series(f"read_{kind}/{c}", "max")
            if v.size:
                ap.plot(_datetimes(tt), np.maximum(v, P_FLOOR), label=f"P({kind}){_basis_label(rule)}",
                        **KIND_STYLE[kind])
                _thresholds(ap, rule, kind, True)
        ap.set_yscale("log")
        ap.set_ylim(P_FLOOR, 1.5)
        ap.set_title(f"{name}: probabilities the alert rules read (highest per bin)", fontsize=8, loc="left")
        if ap.lines:
            ap.legend(loc="lower left", fontsize=6, frameon=False, ncol=2)
        for ax in (ar, ap):
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
            _time_axis(ax, s)
    axes[-1][0].set_xlabel("time (UTC)")
    axes[-1][1].set_xlabel("time (UTC)")
    fig.suptitle(f"{s.site}: load RMS and probabilities by component ({wind_state(s)})")
    return _save(fig, out / f"{s.site}-loads.png")


def _p_vs_u(plt, stats: LogStats, s: SiteStats, out: Path) -> Path:
    gs = groups(s)
    ncol = 3
    nrow = max(1, math.ceil(len(gs) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(12, 2.6 * nrow + 0.8), sharex=True, sharey=True, squeeze=False,
                             layout="constrained")
    for i, g in enumerate(gs):
        ax = axes[i // ncol][i % ncol]
        c = g[0]
        for kind in ("overload", "slack"):
            pv = s.p_vs_u.get((c, kind))
            if pv:
                us = sorted(pv)
                ax.plot(us, [max(pv[u], P_FLOOR) for u in us], marker=".", ms=3, label=f"P({kind})",
                        **KIND_STYLE[kind])
        ax.set_title(" = ".join(g), fontsize=8)
        ax.set_yscale("log")
        ax.set_ylim(P_FLOOR, 1.5)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        if ax.lines:
            ax.legend(fontsize=6, frameon=False, loc="lower right")
    for j in range(len(gs), nrow * ncol):
        axes[j // ncol][j % ncol].set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("mean wind speed (m/s)", fontsize=8)
    for row in axes:
        row[0].set_ylabel("highest P within the exposure", fontsize=7)
    fig.suptitle(f"{s.site}: probability of overload and slack against mean wind speed ({wind_state(s)})")
    return _save(fig, out / f"{s.site}-probability-vs-wind.png")


def _alerts(plt, s: SiteStats, out: Path) -> Path:
    import matplotlib.dates as mdates
    from matplotlib.patches import Patch

    eps = sorted(s.episodes, key=lambda e: (e["identity"], e["started_ns"]))
    names = sorted({e["identity"] for e in eps})
    fig, ax = plt.subplots(figsize=(10, max(2.5, 0.28 * len(names) + 1.4)), layout="constrained")
    colors = {"critical": "#b2182b", "warning": "#e08214"}
    for row, name in enumerate(names):
        for e in (x for x in eps if x["identity"] == name):
            start = mdates.date2num(_datetimes(np.array([e["started_ns"]]))[0])
            width = e["duration_s"] * NS / (86400 * NS)  # matplotlib's date unit is the day
            ax.broken_barh([(start, width)], (row - 0.4, 0.8), color=colors.get(e["severity"], "0.5"),
                           hatch="//" if e["ended_ns"] is None else None)
    ax.set_yticks(range(len(names)), [n.split("/", 1)[-1] for n in names], fontsize=7)
    ax.set_ylim(-0.7, max(len(names), 1) - 0.3)
    _time_axis(ax, s)
    ax.set_xlabel("time (UTC)")
    ax.grid(axis="x", alpha=0.3)
    ax.legend(handles=[Patch(color=colors["warning"], label="warning"),
                       Patch(color=colors["critical"], label="critical"),
                       Patch(facecolor="white", edgecolor="k", hatch="//", label="still firing at the end")],
              fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    ax.set_title(f"{s.site}: alert episodes" + ("" if names else ": none fired"))
    return _save(fig, out / f"{s.site}-alerts.png")


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
