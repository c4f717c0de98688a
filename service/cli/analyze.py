"""`moorwatch analyze`: tables, JSON and plots of an analysis (outside the solver)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from moorwatch.model.analysis import AnalysisResult
from moorwatch.model.assembly import Structure


def _num(x: float) -> float | None:
    """JSON-safe float: NaN and infinities become null."""
    return float(x) if math.isfinite(x) else None


def result_to_dict(result: AnalysisResult, n_modes: int = 10) -> dict[str, Any]:
    """The analysis in the documented JSON shape (see README): wind, method, the lowest
    ``n_modes`` modes and every load's statistics."""
    modes = result.modes
    return {
        "wind_m_s": result.wind.mean_speed_m_s,
        "turbulence_rms_m_s": result.wind.sigma_u_m_s,
        "sigma_v_m_s": result.wind.sigmas_m_s[1],
        "sigma_w_m_s": result.wind.sigmas_m_s[2],
        "length_scales_m": list(result.wind.scales_m),
        "method": result.method,
        "k_design": result.k_design,
        "n_modes_used": result.n_modes_used,
        "bearing_equivalent_damping_n_m_s_rad": _num(result.bearing_equivalent_damping_n_m_s_rad),
        "bearing_rate_rms_rad_s": _num(result.bearing_rate_rms_rad_s),
        "modes": [
            {"number": i + 1, "description": modes.descriptions[i],
             "omega_rad_s": float(modes.omega_rad_s[i]), "frequency_hz": float(modes.frequency_hz[i]),
             "damping_ratio": _num(float(modes.damping_ratio[i]))}
            for i in range(min(n_modes, modes.omega_rad_s.size))
        ],
        "loads": [
            {"component": ld.component, "unit": ld.unit, "static": ld.static, "rms": ld.rms,
             "design": ld.design, "upcrossing_rate_hz": ld.upcrossing_rate_hz,
             "m0": ld.m0, "m1": ld.m1, "m2": ld.m2, "m4": ld.m4,
             "bandwidth_epsilon": ld.bandwidth_epsilon, "vanmarcke_q": ld.vanmarcke_q,
             "tension_only": ld.tension_only, "static_over_rms": _num(ld.static_over_rms),
             "linear_valid": ld.linear_valid}
            for ld in result.loads
        ],
    }


def render_tables(result: AnalysisResult, n_modes: int = 10):
    """Rich tables: Table 2 (modes) and Table 3 (loads)."""
    from rich.table import Table

    t2 = Table(title=f"Table 2: modes at U = {result.wind.mean_speed_m_s:g} m/s")
    for col in ("Mode", "Description", "omega rad/s", "f Hz", "Damping ratio"):
        t2.add_column(col, justify="left" if col == "Description" else "right")
    m = result.modes
    for i in range(min(n_modes, m.omega_rad_s.size)):
        z = m.damping_ratio[i]
        t2.add_row(str(i + 1), m.descriptions[i], f"{m.omega_rad_s[i]:.3g}", f"{m.frequency_hz[i]:.3g}",
                   "-" if not np.isfinite(z) else f"{z:.3g}")
    t3 = Table(title=(f"Table 3: loads, U = {result.wind.mean_speed_m_s:g} m/s, sigma_u = "
                      f"{result.wind.sigma_u_m_s:g} m/s, design = static + {result.k_design:g} RMS "
                      f"({result.method} method)"))
    for col in ("Component", "Unit", "Static", "RMS", "Design", "Up-crossings Hz", "Static/RMS", "Linear"):
        t3.add_column(col, justify="left" if col in ("Component", "Unit") else "right")
    for ld in result.loads:
        ratio = f"{ld.static_over_rms:.2f}" if ld.tension_only and math.isfinite(ld.static_over_rms) else ""
        valid = "" if not ld.tension_only else ("yes" if ld.linear_valid else "[red]slack[/red]")
        t3.add_row(ld.component, ld.unit, f"{ld.static:.0f}", f"{ld.rms:.0f}", f"{ld.design:.0f}",
                   f"{ld.upcrossing_rate_hz:.3f}", ratio, valid)
    return t2, t3


def render_sweep(results: list[AnalysisResult]):
    """A rich table of design values (static +- RMS) over wind speeds."""
    from rich.table import Table

    names = [ld.component for ld in results[0].loads]
    t = Table(title="Loads over wind speed: static / RMS / design")
    t.add_column("U m/s", justify="right")
    t.add_column("sigma_u", justify="right")
    for n in names:
        t.add_column(n, justify="right")
    for r in results:
        t.add_row(f"{r.wind.mean_speed_m_s:g}", f"{r.wind.sigma_u_m_s:.3g}",
                  *[f"{ld.static:.0f} / {ld.rms:.0f} / {ld.design:.0f}" for ld in r.loads])
    return t


def _hull_outline(structure: Structure, n: int = 60) -> tuple[np.ndarray, np.ndarray] | None:
    """The hull's closed outline in a plane through its axis: x (2n,) and the offset from the
    axis (2n,), m (:func:`moorwatch.service.pipeline.scene.hull_profile`, both sides)."""
    from moorwatch.service.pipeline.scene import hull_profile

    prof = hull_profile(structure, n)
    if prof is None:
        return None
    x, r = prof
    return np.concatenate([x, x[::-1]]), np.concatenate([r, -r[::-1]])


def wind_title(result: AnalysisResult) -> str:
    """The wind state of an analysis, for a plot's title."""
    w = result.wind
    su, sv, sw = w.sigmas_m_s
    return (f"U = {w.mean_speed_m_s:g} m/s, sigma_u/v/w = {su:.3g}/{sv:.3g}/{sw:.3g}"
            f" m/s, L_u/v/w = {w.length_u_m:.0f}/{w.length_v_m:.0f}/{w.length_w_m:.0f} m")


def _merge_equal(curves: list[tuple[str, np.ndarray]]) -> list[tuple[str, np.ndarray]]:
    """Curves equal to another (a symmetric pair) drawn once, labelled ``a = b``."""
    out: list[list] = []
    for label, y in curves:
        for c in out:
            if c[1].shape == y.shape and np.allclose(c[1], y, rtol=1e-6, atol=0.0):  # round-off: ~5e-9
                c[0] += f" = {label}"
                break
        else:
            out.append([label, y])
    return [(a, b) for a, b in out]


def write_plots(structure: Structure, result: AnalysisResult, out_dir: str | Path, n_shapes: int = 6) -> list[Path]:
    """PNG pictures: the lowest mode shapes (the paper's Figures 2 to 4) and the spectra
    (Figures 5 to 8), each titled with the wind state. Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    spec = structure.spec
    pos = spec.node_positions()
    ids = structure.node_ids
    xyz = np.array([pos[i] for i in ids])
    segs = [b.nodes for b in spec.beams] + [t.nodes for t in spec.trusses]
    for rb in spec.rigid_bodies:
        segs += [(rb.master, s) for s in rb.slaves]
    idx = {nid: i for i, nid in enumerate(ids)}
    outline = _hull_outline(structure)

    modes = result.modes
    n_shapes = min(n_shapes, modes.omega_rad_s.size)
    fig, axes = plt.subplots(n_shapes, 2, figsize=(12, 2.6 * n_shapes + 0.8), squeeze=False, layout="constrained")
    span = float(np.ptp(xyz, axis=0).max())
    for k in range(n_shapes):
        u = (structure.transform @ modes.shapes[:, k]).reshape(-1, 6)[:, :3]
        umax = max(float(np.abs(u).max()), 1e-30)
        scale = 0.12 * span / umax
        d = xyz + scale * u
        for col, (j, label) in enumerate(((2, "Z (down) m"), (1, "Y (port) m"))):
            ax = axes[k, col]
            if outline is not None:
                ox, orr = outline
                ax.plot(ox, orr + xyz[idx[spec.display.hull_nose], j], color="0.85", lw=1)
            for a, b in segs:
                ax.plot(xyz[[idx[a], idx[b]], 0], xyz[[idx[a], idx[b]], j], color="0.7", lw=0.8)
                ax.plot(d[[idx[a], idx[b]], 0], d[[idx[a], idx[b]], j], color="C0", lw=1.4)
            ax.set_aspect("equal")
            if j == 2:
                ax.invert_yaxis()
            ax.set_ylabel(label)
            ax.set_title(f"Mode {k + 1}: {modes.descriptions[k]}, {modes.omega_rad_s[k]:.3g} rad/s, "
                         f"zeta {modes.damping_ratio[k]:.3f} ({'side' if j == 2 else 'top'} view; drawn x "
                         f"{scale:.3g}: largest displacement {0.12 * span:.1f} m)", fontsize=8)
        axes[k, 0].set_xlabel("X (aft) m")
    fig.legend(handles=[Line2D([], [], color="0.7", lw=0.8, label="undeformed"),
                        Line2D([], [], color="C0", lw=1.4, label="mode shape (scaled as stated)"),
                        Line2D([], [], color="0.85", lw=1, label="hull outline")], loc="outside lower center",
               ncol=3, fontsize=8)
    fig.suptitle(f"Mode shapes ({result.method} modes) at {wind_title(result)}", fontsize=10)
    path = out / "mode_shapes.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    written.append(path)

    w = result.omega_rad_s

    def spectra_plot(name: str, title: str, curves: list[tuple[str, np.ndarray]], ylabel: str) -> None:
        fig, ax = plt.subplots(figsize=(8, 5), layout="constrained")
        styles = ["-", "--", "-.", ":"]
        for i, (label, s) in enumerate(_merge_equal(curves)):
            ax.loglog(w, np.maximum(s, 1e-30), label=label, color=f"C{i % 10}", ls=styles[(i // 10) % 4], lw=1.3)
        ax.set_xlabel("omega (rad/s)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title}\n{wind_title(result)}", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
        top = max(float(np.max(s)) for _, s in curves)
        ax.set_ylim(top * 1e-8, top * 3)
        p = out / name
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)

    spectra_plot("force_spectra.png", "Gust force spectra at the centre of pressure (Fig. 5)",
                 [(f"Phi_{c}", result.force_spectra[i]) for i, c in enumerate("XYZ")], "N^2/(rad/s)")
    spectra_plot("displacement_spectra.png", "Displacement spectra at the volumetric centre (Fig. 6)",
                 [(f"{c}", result.displacement_spectra[i]) for i, c in enumerate("XYZ")], "m^2/(rad/s)")
    names = [ld.component for ld in result.loads]
    nose = [(n, result.output_spectra[i]) for i, n in enumerate(names)
            if not result.loads[i].tension_only and result.loads[i].unit == "N"]
    torque = [(n, result.output_spectra[i]) for i, n in enumerate(names) if result.loads[i].unit == "N m"]
    lines = [(n, result.output_spectra[i]) for i, n in enumerate(names) if result.loads[i].tension_only]
    if nose:
        spectra_plot("nose_force_spectra.png", "Nose force spectra (Fig. 7)", nose, "N^2/(rad/s)")
    if torque:
        spectra_plot("boom_torque_spectra.png", "Torque spectra (Fig. 7)", torque, "(N m)^2/(rad/s)")
    if lines:
        spectra_plot("line_force_spectra.png", "Line force spectra (Fig. 8)", lines, "N^2/(rad/s)")
    return written


def write_sweep_plots(structure: Structure, results: list[AnalysisResult], out_dir: str | Path,
                      exposure_s: float = 600.0) -> list[Path]:
    """``sweep.png``: over the sweep's mean wind speeds, per component (small multiples) its
    static load, RMS and design value (in its unit) and, with the model file's limits, the
    probabilities its alert rules read (the built-in defaults and the model file's
    ``[monitoring]``, as a site gets them: overload within ``exposure_s``, a line's slack now, by
    the pipeline's own :func:`component_probabilities`) on a log scale with their thresholds.
    Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from moorwatch.model.moments import SpectralMoments
    from moorwatch.service.pipeline.site import component_probabilities, default_rules

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    u = np.array([r.wind.mean_speed_m_s for r in results])
    order = np.argsort(u)
    u = u[order]
    res = [results[i] for i in order]
    names = [ld.component for ld in res[0].loads]
    static = np.array([[ld.static for ld in r.loads] for r in res])
    mom = SpectralMoments(*(np.array([[getattr(ld, m) for ld in r.loads] for r in res])
                            for m in ("m0", "m1", "m2", "m4")))
    lim_map = structure.spec.monitoring.limits or {}
    limits = np.array([np.inf if lim_map.get(n) in (None, "none") else float(lim_map[n]) for n in names])
    has = np.isfinite(limits)
    line = np.array([ld.tension_only for ld in res[0].loads])
    probs = dict(zip(("overload/exposure", "slack/exposure", "overload/now", "slack/now"), component_probabilities(
        static, mom, has, np.where(has, limits, 1.0), line, exposure_s), strict=True))
    # the alert rules this model file gives a site (the built-in defaults, then its [monitoring])
    rules = {(r.component, r.kind): r for r in default_rules(
        "analyze", structure, {n: (float(v) if np.isfinite(v) else None) for n, v in zip(names, limits, strict=True)})
        if r.enabled}
    ncol = 3
    nrow = int(np.ceil(len(names) / ncol))
    fig, axes = plt.subplots(2 * nrow, ncol, figsize=(13, 4.2 * nrow + 1), squeeze=False, sharex=True,
                             layout="constrained")
    style = {"overload": {"color": "#b2182b", "ls": "-"}, "slack": {"color": "#2166ac", "ls": "--"}}
    sev_color = {"warning": "#e08214", "critical": "#b2182b"}
    for i, n in enumerate(names):
        a = axes[2 * (i // ncol)][i % ncol]
        b = axes[2 * (i // ncol) + 1][i % ncol]
        unit = res[0].loads[i].unit
        a.plot(u, static[:, i], color="0.3", lw=1.2, label="static")
        a.plot(u, np.sqrt(mom.m0[:, i]), color="#2166ac", lw=1.2, label="RMS")
        a.plot(u, [r.loads[i].design for r in res], color="#b2182b", lw=1.2, ls="--",
               label="design (static + k RMS)")
        if has[i]:
            a.axhline(limits[i], color="k", lw=0.8, ls=":", label=f"limit {limits[i]:,.0f} {unit}")
        a.set_title(n, fontsize=9)
        a.set_ylabel(unit, fontsize=8)
        a.grid(alpha=0.3)
        a.legend(fontsize=6, frameon=False)
        for kind in ("overload", "slack"):
            r = rules.get((n, kind))
            if r is None:
                continue
            reads = f"in {exposure_s:g} s" if r.basis == "exposure" else "now"
            b.semilogy(u, np.maximum(probs[f"{kind}/{r.basis}"][:, i], 1e-12), lw=1.3, label=f"P({kind}) {reads}",
                       **style[kind])
            for sev, value in (("warning", r.warning), ("critical", r.critical)):
                b.axhline(value, color=sev_color[sev], lw=0.7, ls=":")
                b.annotate(f"{kind} {sev} {value:g}", (u[0], value), fontsize=6, color=sev_color[sev], va="bottom")
        b.set_ylim(1e-8, 1.5)
        b.grid(alpha=0.3)
        b.legend(fontsize=6, frameon=False, loc="lower right")
        b.set_xlabel("mean wind speed (m/s)", fontsize=8)
    for j in range(len(names), nrow * ncol):
        axes[2 * (j // ncol)][j % ncol].set_visible(False)
        axes[2 * (j // ncol) + 1][j % ncol].set_visible(False)
    w = res[0].wind
    fig.suptitle(f"Loads and probabilities over mean wind speed (sigma_u = {w.sigma_u_m_s:.3g} m/s at "
                 f"{w.mean_speed_m_s:g} m/s; the model file's limits and alert rules)", fontsize=10)
    path = out / "sweep.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]
