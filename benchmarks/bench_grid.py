"""Benchmark: the frequency grid's accuracy, analyze's default and the live pipeline's, beside a baseline.

For the default model at 5 to 40 m/s (TI 7.5 %) every output's RMS and mean up-crossing rate on
analyze's default grid and on the live pipeline's (SiteSettings' grid_points and peak_points),
against this code's grid eight times finer (the reference); then, from 29 to 30.6 m/s in
0.02 m/s steps, how smoothly every RMS follows the speed on the live grid (the largest second
difference of its logarithm: a grid whose points jump as the modes move shows there). Prints
the points, the largest relative errors and the smoothness. ``--baseline DIR`` runs the same
measurements with another checkout's code (its own .venv) and prints them beside this code's,
against the same reference; that checkout must hold the same default model (it says so when not:
its errors would be against another model's reference).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_grid.py [--baseline DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_model import run_worker  # the same fresh-process worker as the model benchmark

SPEEDS = (5.0, 10.0, 20.0, 27.0, 30.0, 40.0)
SWEEP = [29.0 + 0.02 * i for i in range(81)]


def measure(reference: bool) -> dict:
    """RMS and rates (outputs,) per speed on each grid, and the live grid's RMS over SWEEP; with
    ``reference`` only the grid eight times finer than analyze's default."""
    from moorwatch.model.analysis import analyze, prepare
    from moorwatch.model.turbulence import WindState
    from moorwatch.service.pipeline.modelfile import default_model_text, load_model
    from moorwatch.service.pipeline.site import SiteSettings

    structure = prepare(load_model(None))
    grids = {"reference": (1280, 200)} if reference else {
        "default": (160, 25), "live": (SiteSettings.grid_points, SiteSettings.peak_points)}
    out: dict = {"names": list(structure.output_names), "grids": {},
                 "model": hashlib.sha256(default_model_text().encode()).hexdigest()}
    for name, (gp, pp) in grids.items():
        rows = {}
        for u in SPEEDS:
            res = analyze(structure, WindState(u, 0.075 * u), describe_modes=0, grid_points=gp, peak_points=pp)
            rows[str(u)] = {"rms": [ld.rms for ld in res.loads], "rate": [ld.upcrossing_rate_hz for ld in res.loads],
                            "points": int(res.omega_rad_s.size)}
        out["grids"][name] = {"points": f"{gp} + {pp} per peak", "speeds": rows}
    if not reference:
        gp, pp = grids["live"]
        out["sweep"] = [[ld.rms for ld in analyze(structure, WindState(u, 0.075 * u), describe_modes=0, grid_points=gp,
                                                  peak_points=pp).loads] for u in SWEEP]
    return out


def run_code(root: Path | None, reference: bool = False) -> dict:
    """:func:`measure` in a fresh process of ``root``'s interpreter (this checkout's when None)."""
    return run_worker(__file__, root, ["--reference"] if reference else [])


def report(name: str, got: dict, ref: dict) -> None:
    import numpy as np

    names = got["names"]
    for grid, g in got["grids"].items():
        worst_rms = worst_rate = 0.0
        where = ""
        points = []
        for u in SPEEDS:
            row, r = g["speeds"][str(u)], ref["grids"]["reference"]["speeds"][str(u)]
            e = np.abs(np.array(row["rms"]) / np.array(r["rms"]) - 1.0)
            er = np.abs(np.array(row["rate"]) / np.array(r["rate"]) - 1.0)
            points.append(row["points"])
            if e.max() > worst_rms:
                worst_rms, where = float(e.max()), f"{names[int(e.argmax())]} at {u:g} m/s"
            worst_rate = max(worst_rate, float(er.max()))
        print(f"{name:<9} {grid:<8} {g['points']:<18} {min(points):>5}-{max(points):<5} {worst_rms:10.1e} "
              f"{worst_rate:10.1e}  {where}")
    if "sweep" in got:
        lr = np.log(np.array(got["sweep"]))
        d2 = np.abs(lr[2:] - 2 * lr[1:-1] + lr[:-2])
        step = np.abs(np.diff(lr, axis=0)).mean()
        print(f"{name:<9} live grid, 29 to 30.6 m/s in 0.02 m/s steps: largest second difference of log RMS "
              f"{d2.max():.1e} ({names[int(d2.max(axis=0).argmax())]}); mean step {step:.1e}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline", type=Path, help="another checkout (with its .venv) to run beside this code")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--reference", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(measure(args.reference)))
        return
    ref = run_code(None, reference=True)
    print(f"default model; {len(SPEEDS)} speeds {SPEEDS[0]:g}-{SPEEDS[-1]:g} m/s, TI 7.5 %; against this code's grid "
          "1280 + 200 per peak")
    print(f"{'code':<9} {'grid':<8} {'points':<18} {'n points':<11} {'max RMS err':>10} {'max rate err':>10}  "
          "worst RMS")
    report("this", run_code(None), ref)
    if args.baseline:
        got = run_code(args.baseline)
        if got["model"] != ref["model"]:
            print("baseline: its default model differs from this code's; its errors against this reference "
                  "would measure the models' difference, not the grid (check out a commit with this model)")
        else:
            report("baseline", got, ref)


if __name__ == "__main__":
    main()
