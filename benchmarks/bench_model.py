"""Benchmark: one complete re-analysis at a new wind speed, per method, beside the direct solve.

Each run does the static solution, K(U) and C(U), modes, the response (with the Coulomb
friction linearisation) and the moments of all outputs, at a wind speed it has not seen.
Prints the median and p90 time per method, the speed-up over the direct solve measured in the
same run, and the largest relative RMS difference from the direct solve over all outputs.
``--baseline DIR`` runs the same measurements with another checkout's code (its own .venv) in
the same run, alternating with this code's, and prints each beside the other; with it each
speed's time is the best of ``--rounds`` runs of each code (the median is then over speeds).
Then both codes' default method once more in one process, speed by speed in turn (the other
checkout's ``model/`` loaded as a package of its own beside this one, on this interpreter's
numpy and scipy): the machine's slow and fast spells then fall on both alike, and their ratio
holds to about half a percent where whole runs in turn differ by several.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_model.py [--repeats N] [--baseline DIR]
"""

from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MODAL = ("complex", "coupled", "uncoupled")


def speeds_of(repeats: int) -> list[float]:
    return [15.0 + 10.0 * i / max(repeats - 1, 1) for i in range(repeats)]


def measure(repeats: int, methods: tuple[str, ...]) -> dict:
    """Times (s) of each method over the speeds, the RMS of every output at every speed, and the
    live pipeline's grid costs (ms): what one code gives; run in the code's own interpreter."""
    from moorwatch.model.analysis import analyze, prepare
    from moorwatch.model.turbulence import WindState
    from moorwatch.service.pipeline.modelfile import load_model

    structure = prepare(load_model(None))
    out: dict = {"n": structure.n, "methods": {}}
    for method in methods:
        analyze(structure, WindState(19.9, 1.5), method, describe_modes=0)  # warm-up
        times, rms = [], []
        for u in speeds_of(repeats):
            t0 = time.perf_counter()
            res = analyze(structure, WindState(u, 0.075 * u), method, describe_modes=0)
            times.append(time.perf_counter() - t0)
            rms.append([ld.rms for ld in res.loads])
        out["methods"][method] = {"times": times, "rms": rms, "modes": res.n_modes_used}
    out["grid"] = service_grid(structure, speeds_of(repeats))
    return out


def service_grid(structure, speeds: list[float]) -> dict:
    """The live pipeline's costs on its own grid (SiteSettings' grid_points and peak_points):
    an exact analysis, a response-table node, and a table query between computed nodes (ms)."""
    from moorwatch.model.analysis import analyze
    from moorwatch.model.table import ResponseTable
    from moorwatch.model.turbulence import WindState
    from moorwatch.service.pipeline.site import SiteSettings

    gp, pp = SiteSettings.grid_points, SiteSettings.peak_points

    def median_ms(fn, items) -> float:
        times = []
        for x in items:
            t0 = time.perf_counter()
            fn(x)
            times.append(time.perf_counter() - t0)
        return 1e3 * statistics.median(times)

    exact = median_ms(lambda u: analyze(structure, WindState(u, 0.075 * u), describe_modes=0, grid_points=gp,
                                        peak_points=pp), speeds[:20])
    table = ResponseTable(structure, grid_points=gp, peak_points=pp)
    node = median_ms(table._node, range(400, 460, 3))
    for u in speeds:
        table.evaluate(WindState(u, 0.075 * u))  # its nodes computed, so that the queries below only query
    query = median_ms(lambda u: table.evaluate(WindState(u * 1.0003, 0.075 * u)), speeds * 5)
    return {"grid": f"{gp} + {pp} per mode", "exact": exact, "node": node, "query": query}


def load_core_of(root: Path) -> str:
    """``root``'s ``model/`` (the numerical core: it imports nothing of the package outside
    it) copied into a temporary directory as the package <name>.model, a name of its own for
    each call, its imports of ``moorwatch.model`` renamed to match, that directory put first on
    ``sys.path``: the other code's core importable in this process beside this code's. Returns
    the package name."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_model_"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    name = tmp.name  # unique: a second load would otherwise find the first one's modules
    shutil.copytree(root / "model", tmp / name / "model")
    (tmp / name / "__init__.py").write_text("")
    for f in (tmp / name).rglob("*.py"):
        f.write_text(f.read_text().replace("moorwatch.model", f"{name}.model"))
    sys.path.insert(0, str(tmp))
    return name


def interleaved(root: Path, repeats: int, rounds: int) -> tuple[float, float]:
    """The default method's median time (s) over the speeds, each speed's best of ``rounds``,
    of this code and of ``root``'s core, both in this process: each speed analysed by one code
    and then the other (the order swapped every round), each code on its own structure of the
    same model file (``model/data/aerostat_50m.toml`` of this checkout, parsed by each code)."""
    import importlib

    text = (Path(__file__).resolve().parents[1] / "model" / "data" / "aerostat_50m.toml").read_text()
    codes = []
    for pkg in ("moorwatch", load_core_of(root)):
        an = importlib.import_module(f"{pkg}.model.analysis")
        tb = importlib.import_module(f"{pkg}.model.turbulence")
        sp = importlib.import_module(f"{pkg}.model.spec")
        structure = an.prepare(sp.parse_model_toml(text, "aerostat_50m"))
        an.analyze(structure, tb.WindState(19.9, 1.5), "complex", describe_modes=0)  # warm-up
        codes.append((an, tb, structure))
    speeds = speeds_of(repeats)
    best = [[math.inf] * len(speeds) for _ in codes]
    for r in range(rounds):
        order = list(enumerate(codes)) if r % 2 == 0 else list(enumerate(codes))[::-1]
        for j, u in enumerate(speeds):
            for i, (an, tb, structure) in order:
                wind = tb.WindState(u, 0.075 * u)
                t0 = time.perf_counter()
                an.analyze(structure, wind, "complex", describe_modes=0)
                best[i][j] = min(best[i][j], time.perf_counter() - t0)
    this, other = (statistics.median(b) for b in best)
    return this, other


def run_worker(script: str | Path, root: Path | None, args: list[str]) -> dict:
    """``script --worker args`` in a fresh process of ``root``'s interpreter (its .venv; this
    checkout's when None), in ``root``: the JSON of its last line of output."""
    py = (root / ".venv" / "bin" / "python") if root else Path(sys.executable)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    got = subprocess.run([str(py), str(Path(script).resolve()), "--worker", *args],
                         capture_output=True, text=True, env=env, check=True, cwd=root or Path.cwd())
    return json.loads(got.stdout.strip().splitlines()[-1])


def run_code(root: Path | None, repeats: int) -> dict:
    """:func:`measure` in a fresh process of ``root``'s interpreter (this checkout's when None)."""
    return run_worker(__file__, root, ["--repeats", str(repeats)])


def merge(runs: list[dict]) -> dict:
    """Several runs of one code: per method and speed the best of the runs (a shared machine's
    interference only ever adds time), grid costs by the best of the runs' medians."""
    first = runs[0]
    out = {"n": first["n"], "methods": {}, "grid": dict(first["grid"])}
    for m in first["methods"]:
        out["methods"][m] = {"times": [min(ts) for ts in zip(*(r["methods"][m]["times"] for r in runs), strict=True)],
                             "rms": first["methods"][m]["rms"], "modes": first["methods"][m]["modes"]}
    for key in ("exact", "node", "query"):
        out["grid"][key] = min(r["grid"][key] for r in runs)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--direct-repeats", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=3, help="runs of each code, alternating (with --baseline)")
    ap.add_argument("--baseline", type=Path, help="another checkout (with its .venv) to run beside this code")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(measure(args.repeats, MODAL)))
        return

    from moorwatch.model.analysis import analyze, prepare
    from moorwatch.model.turbulence import WindState
    from moorwatch.service.pipeline.modelfile import load_model

    structure = prepare(load_model(None))
    speeds = speeds_of(args.repeats)
    ref_speeds = speeds[:: max(1, len(speeds) // args.direct_repeats)]
    direct_times, reference = [], {}
    for u in ref_speeds:
        t0 = time.perf_counter()
        reference[u] = [ld.rms for ld in analyze(structure, WindState(u, 0.075 * u), "direct", describe_modes=0).loads]
        direct_times.append(time.perf_counter() - t0)
    codes = [("this", None)] + ([("baseline", args.baseline)] if args.baseline else [])
    runs: dict[str, list[dict]] = {name: [] for name, _ in codes}
    for _ in range(args.rounds if args.baseline else 1):
        for name, root in codes:
            runs[name].append(run_code(root, args.repeats))
    merged = {name: merge(r) for name, r in runs.items()}
    base = statistics.median(direct_times)
    print(f"model: aerostat_50m, {structure.n} free DOFs; {args.repeats} wind speeds 15-25 m/s, TI 7.5 %"
          + (f"; {args.rounds} alternating runs of each code" if args.baseline else ""))
    print(f"{'code':<9} {'method':<10} {'median ms':>10} {'p90 ms':>8} {'speed-up vs direct':>19} "
          f"{'max RMS diff':>13} {'modes':>6}")
    print(f"{'this':<9} {'direct':<10} {base * 1e3:10.2f} {sorted(direct_times)[-1] * 1e3:8.2f} {1.0:19.1f} "
          f"{0.0:12.4f}% {structure.n:6d}")
    for method in MODAL:
        for name, _ in codes:
            r = merged[name]["methods"][method]
            t = sorted(r["times"])
            worst = max(abs(b - a) / a for i, u in enumerate(speeds) if u in reference
                        for a, b in zip(reference[u], r["rms"][i], strict=True))
            med = statistics.median(t)
            print(f"{name:<9} {method:<10} {med * 1e3:10.2f} {t[int(0.9 * (len(t) - 1))] * 1e3:8.2f} "
                  f"{base / med:19.1f} {worst * 100:12.4f}% {r['modes']:6d}")
    for name, _ in codes:
        g = merged[name]["grid"]
        print(f"{name:<9} service grid ({g['grid']}): exact analysis {g['exact']:.2f} ms, table node "
              f"{g['node']:.2f} ms, table query {g['query']:.3f} ms (medians)")
    if args.baseline:
        a = statistics.median(merged["this"]["methods"]["complex"]["times"])
        b = statistics.median(merged["baseline"]["methods"]["complex"]["times"])
        print(f"complex: this / baseline = {a / b:.3f}")
        rounds = max(2 * args.rounds, 10)
        x, y = interleaved(args.baseline, args.repeats, rounds)
        print(f"complex, both in one process, speed by speed in turn ({rounds} rounds, each speed's best): "
              f"this {x * 1e3:.2f} ms, baseline {y * 1e3:.2f} ms, this / baseline = {x / y:.3f}")


if __name__ == "__main__":
    main()
