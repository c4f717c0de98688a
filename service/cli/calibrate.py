"""`moorwatch calibrate`: fit a model file's declared free parameters to measured targets.

The engineer with their own aerostat gives a model file (TOML, as the default model), a
parameters file (``[[parameters]]``: name, initial, lower, upper, scale, prior, prior_sigma and the
``set`` paths in the model file the value goes to) and a targets file (``[wind]``; ``[[modes]]``
measured frequencies, damping ratios and descriptions; ``[[static]]`` loads; ``[[rms]]`` loads at
a stated wind state; each with a tolerance). The fit is :func:`moorwatch.model.calibration.fit`; the
calibrated model file is written out with the fitted values in place, and a fit report (target
against fitted, parameters with their uncertainty and what the targets leave free) is printed
and, with ``--report``, written as JSON.
"""

from __future__ import annotations

import json
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from moorwatch.model.calibration import (
    CalibrationError,
    FitResult,
    Identifiability,
    Problem,
    fit,
    identifiability,
    parse_parameters,
    parse_targets,
    path_builder,
    random_search,
)
from moorwatch.model.errors import ModelError


def _read(path: str, what: str) -> str:
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{what} {path!r}: no such file; expected a TOML file")
    try:
        return p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{what} {path!r}: cannot be read ({exc})") from exc


def load_problem(model_path: str, parameters_path: str, targets_path: str) -> Problem:
    """The calibration problem of three files (raises :class:`CalibrationError` or
    :class:`ModelError` naming the file, item and value)."""
    text = _read(model_path, "model file")
    try:
        base = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"{model_path}: not valid TOML: {exc}") from exc
    params = parse_parameters(_read(parameters_path, "parameters file"), parameters_path)
    targets = parse_targets(_read(targets_path, "targets file"), targets_path)
    return Problem(path_builder(base, params), params, targets, model_path)


def fit_rows(problem: Problem, result: FitResult) -> list[dict[str, Any]]:
    """Each target against the fitted model: kind, what, target, fitted, tolerance, within."""
    ev = problem.evaluate(result.values)
    t = problem.targets
    rows: list[dict[str, Any]] = []
    for m, om, ze, desc in zip(t.modes, ev.omega_rad_s, ev.damping_ratio, ev.descriptions, strict=True):
        rows.append({"kind": "mode", "what": f"mode {m.number} omega, rad/s", "target": m.omega_rad_s,
                     "fitted": float(om), "tolerance": f"{100 * m.omega_tolerance:.0f} %",
                     "within": bool(abs(math.log(om / m.omega_rad_s)) <= math.log1p(m.omega_tolerance))})
        if m.damping_ratio is not None:
            rows.append({"kind": "mode", "what": f"mode {m.number} damping ratio", "target": m.damping_ratio,
                         "fitted": float(ze), "tolerance": f"{m.damping_tolerance:.3g}",
                         "within": bool(abs(ze - m.damping_ratio) <= m.damping_tolerance)})  # type: ignore[operator]
        if m.description:
            rows.append({"kind": "mode", "what": f"mode {m.number} description", "target": m.description,
                         "fitted": desc, "tolerance": "", "within": desc == m.description})
    for s, v in zip(t.static, ev.static, strict=True):
        rows.append({"kind": "static", "what": f"{s.output} static", "target": s.value, "fitted": float(v),
                     "tolerance": f"{s.tolerance:.4g}", "within": bool(abs(v - s.value) <= s.tolerance)})
    for s, v in zip(t.rms, ev.rms, strict=True):
        rows.append({"kind": "rms", "what": f"{s.output} RMS", "target": s.value, "fitted": float(v),
                     "tolerance": f"{100 * s.tolerance:.0f} %",
                     "within": bool(abs(math.log(v / s.value)) <= math.log1p(s.tolerance))})
    return rows


def _spread(p, ident: Identifiability, i: int) -> str:
    """A parameter's one-sigma spread as text: a factor for a log-scaled one ('unbounded' past
    e^5, where the targets and prior say nothing), a +- for a linear one."""
    if p.scale == "log":
        return "unbounded" if ident.relative_sd[i] > 5.0 else f"x/ {math.exp(ident.relative_sd[i]):.3g}"
    return f"+- {ident.relative_sd[i]:.3g}"


def parameter_rows(problem: Problem, result: FitResult, ident: Identifiability) -> list[dict[str, Any]]:
    rows = []
    for i, p in enumerate(problem.parameters):
        v = result.values[p.name]
        spread = _spread(p, ident, i)
        at_bound = math.isclose(v, p.lower, rel_tol=1e-6) or math.isclose(v, p.upper, rel_tol=1e-6)
        rows.append({"name": p.name, "fitted": v, "unit": p.unit, "sd": spread, "initial": p.initial,
                     "prior": p.prior_centre, "data_share": float(ident.data_share[i]), "at_bound": at_bound,
                     "identified": bool(ident.identified[i]),
                     "edge": ident.edge[i] if ident.edge else ""})
    return rows


def identifiability_table(problem: Problem, ident: Identifiability, values: dict[str, float] | None = None,
                          top: int = 3) -> str:
    """A markdown table: per parameter, its fitted value (with ``values``), its 1-sigma spread,
    the share of its information from the targets, whether the targets pin it, and the targets
    that constrain it most (largest |sensitivity|, tolerances per 1 %). Where the model cannot
    be built a step to one side of the fit (a constraint of its builder is active), the
    derivative is one-sided and the row says so."""
    lines = ["| parameter | fitted | 1-sigma spread | from the targets | constrained most by (tolerances per 1 %) |",
             "|---|---|---|---|---|"]
    for i, p in enumerate(problem.parameters):
        col = np.abs(ident.sensitivity[:, i])
        order = [j for j in np.argsort(-col)[:top] if col[j] > 1e-3]
        names = ", ".join(f"{ident.labels[j]} {ident.sensitivity[j, i]:+.2g}" for j in order) or "nothing"
        edge = ident.edge[i] if ident.edge else ""
        if edge == "both":
            names = "no derivative: the model cannot be built a step to either side"
        elif edge:
            side = "above" if edge == "upper" else "below"
            names = f"(one-sided: the model cannot be built a step {side} the fit) {names}"
        spread = _spread(p, ident, i)
        share = f"{100 * ident.data_share[i]:.0f} %" + ("" if ident.identified[i] else ", free")
        fitted = f"{values[p.name]:.4g}" if values else ""
        lines.append(f"| {p.name} | {fitted} | {spread} | {share} | {names} |")
    return "\n".join(lines)


def write_model(model: dict, out: Path, note: str) -> None:
    """The model dict as a TOML file with a comment line ``note`` on top."""
    import tomli_w

    out.write_text(f"# {note}\n" + tomli_w.dumps(model))


def run(args) -> int:
    """The `moorwatch calibrate` command (arguments from :mod:`moorwatch.service.cli.main`)."""
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
    from rich.table import Table

    console = Console(stderr=False)
    problem = load_problem(args.model, args.parameters, args.targets)
    out = Path(args.out)
    if out.exists() and not args.force:
        raise CalibrationError(f"--out {args.out!r}: the file exists; expected a new path (or --force)")
    if not out.parent.exists():
        raise CalibrationError(f"--out {args.out!r}: no directory {str(out.parent)!r}")
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=console,
                  transient=True, disable=not sys.stdout.isatty()) as bar:
        task = bar.add_task("calibrating", total=None)

        def progress(stage: str, n: int, best: float) -> None:
            bar.update(task, description=f"{stage}: {n} model evaluations, best cost {best:.4g}")

        result = fit(problem, global_search=args.global_search, seed=args.seed, popsize=args.popsize,
                     generations=args.generations, max_evaluations=args.max_evaluations, progress=progress)
        if args.search:  # from the least squares' point, for what it cannot follow (mode descriptions)
            result = random_search(problem, start_x=result.x, evaluations=args.search, seed=args.seed,
                                   description_weight=args.description_weight, progress=progress)
    ident = identifiability(problem, result)
    targets = fit_rows(problem, result)
    params = parameter_rows(problem, result, ident)
    t = Table(title=f"Targets against the calibrated model (cost {result.cost:.4g}, "
                    f"{result.evaluations} evaluations)")
    for col in ("target", "wanted", "fitted", "tolerance", "within"):
        t.add_column(col, justify="left" if col == "target" else "right")
    for r in targets:
        fmt = (lambda v: v) if isinstance(r["target"], str) else (lambda v: f"{v:.4g}")
        t.add_row(r["what"], fmt(r["target"]), fmt(r["fitted"]), r["tolerance"],
                  "yes" if r["within"] else "[red]no[/red]")
    console.print(t)
    pt = Table(title="Fitted parameters (1-sigma spread from the targets' tolerances and the priors)")
    for col in ("parameter", "fitted", "spread", "initial", "from the targets"):
        pt.add_column(col, justify="left" if col == "parameter" else "right")
    for r in params:
        flag = " (at a bound)" if r["at_bound"] else ""
        pt.add_row(r["name"], f"{r['fitted']:.4g}{flag}", r["sd"], f"{r['initial']:.4g}",
                   f"{100 * r['data_share']:.0f} %" + ("" if r["identified"] else " free"))
    console.print(pt)
    model = problem.build(result.values)
    problem.spec(result.values)  # the written model is valid
    write_model(model, out, f"Calibrated by moorwatch calibrate from {args.model} "
                               f"(parameters {args.parameters}, targets {args.targets}); cost {result.cost:.4g}")
    console.print(f"calibrated model written to {out}")
    if args.report:
        Path(args.report).write_text(json.dumps({"cost": result.cost, "evaluations": result.evaluations,
                                                 "status": result.status, "targets": targets,
                                                 "parameters": params}, indent=2) + "\n")
        console.print(f"fit report written to {args.report}")
    missed = [r["what"] for r in targets if not r["within"]]
    if missed:
        console.print(f"[yellow]outside their tolerance: {', '.join(missed)}[/yellow]")
    return 0
