"""The report's plots (matplotlib, headless): per site the wind, the probabilities against
time and against wind speed."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from moorwatch.model.timebase import NS
from moorwatch.replay.stats import LogStats


def plots(stats: LogStats, out: Path) -> list[Path]:
    """The PNG plots of every site with estimates or loads, written into ``out``."""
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
        # the thresholds of the rules that read these probabilities (basis 'exposure')
        lines: set[tuple[float, str]] = set()
        for v in th.values():
            if v["basis"] == "exposure":
                lines |= {(v["warning"], "warning"), (v["critical"], "critical")}
        for value, sev in sorted(lines):
            a2.axhline(value, color="C1" if sev == "warning" else "C3", lw=0.6, ls=":")
            a2.annotate(f"{sev} {value:g}", (0.0, value), xycoords=("axes fraction", "data"), fontsize=6,
                        color="grey", va="bottom")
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
