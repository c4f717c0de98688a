"""Benchmark: replaying a 24-hour, 20 Hz single-site log, beside reading and decoding it raw.

Generates a day of synthetic sonic wind (a diurnal cycle from 6 to 22 m/s, 10 to 18 %
turbulence, recorded as the service records it: one-second blocks on /<site>/wind, with the
configuration and model in the metadata), then measures, each in a fresh process so that each
peak resident memory is its own:
  raw      the mcap reader's iter_messages over the whole file plus json.loads of every message;
  replay   `replay` with no output sink (estimates, loads, probabilities and alerts computed);
  replay+  the same writing the replay's own MCAP log (the `--out` case).
"peak RSS MB" is the replaying process's; "child MB" the peak of the replay's front process
(the scan and the estimators on the other core: moorwatch.replay.front), where one ran; "all
RSS" and "all PSS" the peaks of the sums over the phase's processes (the replay and its
children, sampled every 0.1 s) of their resident memory and of their proportional share of it
(PSS: a shared library's pages counted once, divided among the processes that map them).
Then the shortcut's accuracy: a slice replayed with the response table and with the exact
rerun at every update, compared component by component.

``--case foreign``: a log of another recorder instead, one sample per message on /anemometer
(ROS-like JSON, fields mapped by --fields), replayed with --topic; ``--case sites``: a log of
``--sites`` sites (default 20) at once, whose figure is the aggregate rate (site-seconds per
wall second); with ``--against LOG`` (a one-site log, e.g. the own case's ``--keep``) the two
replays alternate ``--rounds`` times in fresh processes, each's rate (accepted samples / 20 Hz
per wall second) beside the other's in the same run. ``--baseline DIR`` runs every phase a
second time with the code of another checkout (its own .venv), printed beside. ``--study N``:
a study of N copies of the generated own log (``moorwatch study``) one after another in one
process (the baseline), then on a Dask LocalCluster of 1 and of 2 workers, side by side.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_replay.py [--hours 24] [--check-minutes 20]
        [--case own|foreign|sites] [--sites 20] [--baseline /tmp/before] [--study 4 --hours 2]
        [--case sites --against /tmp/day.mcap --rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

T0 = 1_800_000_000 * 10**9
SITE = "bench"


def generate(path: Path, hours: float) -> dict:
    import numpy as np

    from moorwatch.model.synthesis import SensorPose, scenario_from_dict, scenario_record, split
    from moorwatch.service.cli.commands import log_metadata
    from moorwatch.service.pipeline.config import load_config
    from moorwatch.service.pipeline.protocol import SonicSample
    from moorwatch.service.pipeline.sinks import McapSink

    q = hours * 3600 / 4
    sc = scenario_from_dict({"name": "day", "segments": [
        {"duration_s": q, "speed_m_s": 6.0, "speed_end_m_s": 14.0, "intensity": 0.10, "intensity_end": 0.14},
        {"duration_s": q, "speed_m_s": 14.0, "speed_end_m_s": 22.0, "intensity": 0.14, "intensity_end": 0.18},
        {"duration_s": q, "speed_m_s": 22.0, "speed_end_m_s": 10.0, "intensity": 0.18, "intensity_end": 0.12},
        {"duration_s": q, "speed_m_s": 10.0, "speed_end_m_s": 6.0, "intensity": 0.12, "intensity_end": 0.10}]})
    cfg = load_config(None, sites=[{"id": SITE}], mcap={"path": None})
    sink = McapSink(path, metadata=log_metadata(cfg), flush_s=1e9, chunk_size=1024 * 1024)
    batch, _, _ = scenario_record(sc, 20.0, np.random.default_rng(24), SensorPose(0.0, 2.0, -1.0), T0)
    n = 0
    for b in split(batch):
        samples = [SonicSample(time_ns=int(t), u_m_s=float(u), v_m_s=float(v), w_m_s=float(w))
                   for t, u, v, w in zip(b.time_ns, b.u_m_s, b.v_m_s, b.w_m_s, strict=True)]
        sink.samples(SITE, samples, int(b.time_ns[-1]) + 50_000_000)
        n += len(samples)
    sink.close()
    return {"samples": n, "bytes": path.stat().st_size, "event_s": hours * 3600}


def generate_foreign(path: Path, hours: float) -> dict:
    """One sample per message on /anemometer, as another recorder writes it (a steady 14 m/s
    at 12 % turbulence)."""
    import numpy as np
    from mcap.writer import CompressionType, Writer

    from moorwatch.model.synthesis import SensorPose, scenario_from_dict, scenario_record

    sc = scenario_from_dict({"name": "steady", "segments": [
        {"duration_s": hours * 3600, "speed_m_s": 14.0, "intensity": 0.12}]})
    batch, _, _ = scenario_record(sc, 20.0, np.random.default_rng(3), SensorPose(0.0, 2.0, -1.0), T0)
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="ros2ish", library="bench_replay")
        ch = w.register_channel("/anemometer", "json", w.register_schema("acme/Sonic", "jsonschema", b"{}"))
        for t, u, v, x in zip(batch.time_ns.tolist(), batch.u_m_s.tolist(), batch.v_m_s.tolist(),
                              batch.w_m_s.tolist(), strict=True):
            msg = {"header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "sonic"},
                   "Ux": u, "Uy": v, "Uz": x}
            w.add_message(ch, log_time=t + 5_000_000, data=json.dumps(msg).encode(), publish_time=t)
        w.finish()
    return {"samples": len(batch), "bytes": path.stat().st_size, "event_s": hours * 3600}


def generate_sites(path: Path, hours: float, n_sites: int) -> dict:
    """``n_sites`` sites' one-second blocks, interleaved second by second as one service logs
    them (each site its own seeded record, 8 to 20 m/s)."""
    import numpy as np

    from moorwatch.model.synthesis import SensorPose, scenario_from_dict, scenario_record, split
    from moorwatch.service.cli.commands import log_metadata
    from moorwatch.service.pipeline.config import load_config
    from moorwatch.service.pipeline.protocol import SonicSample
    from moorwatch.service.pipeline.sinks import McapSink

    names = [f"site-{k:02d}" for k in range(n_sites)]
    cfg = load_config(None, sites=[{"id": s} for s in names], mcap={"path": None})
    sink = McapSink(path, metadata=log_metadata(cfg), flush_s=1e9, chunk_size=1024 * 1024)
    per_site = []
    for k in range(n_sites):
        u0 = 8.0 + 12.0 * k / max(n_sites - 1, 1)
        sc = scenario_from_dict({"name": "s", "segments": [
            {"duration_s": hours * 3600, "speed_m_s": u0, "speed_end_m_s": u0 * 0.8, "intensity": 0.14}]})
        batch, _, _ = scenario_record(sc, 20.0, np.random.default_rng(100 + k), SensorPose(0.0, 2.0, -1.0), T0)
        per_site.append(list(split(batch)))
    n = 0
    for i in range(min(len(b) for b in per_site)):
        for name, blocks in zip(names, per_site, strict=True):
            b = blocks[i]
            samples = [SonicSample(time_ns=int(t), u_m_s=float(u), v_m_s=float(v), w_m_s=float(w))
                       for t, u, v, w in zip(b.time_ns, b.u_m_s, b.v_m_s, b.w_m_s, strict=True)]
            sink.samples(name, samples, int(b.time_ns[-1]) + 50_000_000)
            n += len(samples)
    sink.close()
    return {"samples": n, "bytes": path.stat().st_size, "event_s": hours * 3600 * n_sites}


FOREIGN_FIELDS = "u=Ux,v=Uy,w=Uz,time=header.stamp"


def phase(name: str, log: str, out: str | None) -> dict:
    t0 = time.perf_counter()
    if name == "replay-foreign":
        from moorwatch.replay.run import replay
        from moorwatch.replay.sources import FieldMapping
        from moorwatch.service.pipeline.config import load_config

        cfg = load_config(None, sites=[{"id": SITE}], mcap={"path": None})
        r = replay([log], [], cfg, topic="/anemometer", mapping=FieldMapping.parse(FOREIGN_FIELDS), sites=[SITE])
        res = {"samples": r.samples, "loads": r.loads, "alerts": r.alerts,
               "front_rss_mb": getattr(r, "front_peak_rss_mb", None)}
    elif name == "raw":
        from mcap.reader import make_reader

        n = 0
        with open(log, "rb") as f:
            for _, _, m in make_reader(f).iter_messages():
                d = json.loads(m.data)
                n += len(d["samples"]) if "samples" in d else 1  # a block, or another recorder's one sample
        res = {"samples": n}
    else:
        from moorwatch.replay.run import replay
        from moorwatch.service.pipeline.sinks import McapSink

        sinks = []
        if out:  # as `replay --out` writes it (in a child process or in this one, as that code decides)
            try:
                from moorwatch.replay.run import out_in_child
            except ImportError:  # a baseline from before the choice: a child process where it has one
                def out_in_child(paths, speed):
                    return True
            try:
                sinks = [McapSink(out, background=out_in_child([log], None))]
            except TypeError:  # a baseline from before background writing
                sinks = [McapSink(out)]
        r = replay([log], sinks)
        res = {"samples": r.samples, "loads": r.loads, "alerts": r.alerts,
               "front_rss_mb": getattr(r, "front_peak_rss_mb", None)}
    res["wall_s"] = time.perf_counter() - t0
    res["maxrss_mb"] = peak_rss_mb()
    return res


def peak_rss_mb() -> float:
    """This process's peak resident memory: VmHWM (getrusage's ru_maxrss is inherited across
    fork and exec on Linux, so a child started by a big parent would report the parent's)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants (/proc's children lists)."""
    out = [pid]
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            for child in Path(f"/proc/{pid}/task/{task}/children").read_text().split():
                out += _tree(int(child))
    except OSError:
        pass
    return out


def _resident_mb(pid: int) -> tuple[float, float]:
    """A process's resident memory and its proportional share (PSS: each shared page divided
    among the processes that map it), MB; zeros once it has gone."""
    rss = pss = 0.0
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Rss:"):
                rss = int(line.split()[1]) / 1024
            elif line.startswith("Pss:"):
                pss = int(line.split()[1]) / 1024
    except OSError:
        pass
    return rss, pss


def run_phase(name: str, log: Path, out: Path | None = None, code: Path | None = None) -> dict:
    """One phase in a fresh process: this checkout's code, or that of ``code`` (its .venv).
    Every 0.1 s the phase's process tree (the replay, its front's child, a writer's child) is
    sampled: ``tree_rss_mb`` is the largest sum of their resident memory (shared libraries
    counted in each), ``tree_pss_mb`` of their proportional shares (counted once: what the
    machine holds for them)."""
    python = str(code / ".venv" / "bin" / "python") if code else sys.executable
    cmd = [python, __file__, "--phase", name, "--log", str(log)] + (["--out", str(out)] if out else [])
    with tempfile.TemporaryFile("w+") as so, tempfile.TemporaryFile("w+") as se:
        p = subprocess.Popen(cmd, stdout=so, stderr=se, text=True, cwd=code or ROOT)
        rss = pss = 0.0
        while p.poll() is None:
            both = [_resident_mb(pid) for pid in _tree(p.pid)]
            rss, pss = max(rss, sum(r for r, _ in both)), max(pss, sum(q for _, q in both))
            time.sleep(0.1)
        so.seek(0)
        se.seek(0)
        if p.returncode:
            raise subprocess.CalledProcessError(p.returncode, cmd, so.read(), se.read())
        res = json.loads(so.read().strip().splitlines()[-1])
    return {**res, "tree_rss_mb": rss, "tree_pss_mb": pss}


def check(log: Path, minutes: float) -> dict:
    """The shortcut against the exact rerun over the first ``minutes`` after the window fills."""
    import dataclasses

    from moorwatch.replay.reader import Scan
    from moorwatch.replay.run import recorded_config
    from moorwatch.replay.sources import WindInput, moorwatch_inputs
    from moorwatch.service.pipeline.inputs import to_batch
    from moorwatch.service.pipeline.site import SitePipeline
    from moorwatch.service.pipeline.sites import site_settings

    cfg, _ = recorded_config(log)
    st = site_settings(cfg.sites[0])
    fast, exact = SitePipeline(st), SitePipeline(dataclasses.replace(st, response="exact"))
    end = T0 + int((600 + minutes * 60) * 1e9)
    worst = {"rms": 0.0, "static": 0.0, "p": 0.0}
    n = 0
    t0 = time.perf_counter()
    for item in moorwatch_inputs(Scan(log)):
        if not isinstance(item, WindInput):
            continue
        if item.samples[0].time_ns >= end:
            break
        b = to_batch(item.samples)
        for x, y in zip(fast.feed(b).loads, exact.feed(b).loads, strict=True):
            n += 1
            for cx, cy in zip(x.components, y.components, strict=True):
                worst["rms"] = max(worst["rms"], abs(cx.rms / cy.rms - 1))
                worst["static"] = max(worst["static"], abs(cx.static - cy.static) / max(abs(cy.static), cy.rms))
                for px, py in ((cx.p_overload, cy.p_overload), (cx.p_slack, cy.p_slack)):
                    if py is not None and py > 1e-6:
                        worst["p"] = max(worst["p"], abs(px / py - 1))
    return {"updates": n, "wall_s": time.perf_counter() - t0, **worst}


def study_bench(log: Path, copies: int, hours: float, tmp: Path) -> None:
    """``--study``: the same study one after another here, then on 1 and 2 Dask workers."""
    import shutil

    from moorwatch.replay.study import plan, run_study

    logs = []
    for i in range(copies):
        p = tmp / f"study-{i}.mcap"
        shutil.copy(log, p)
        logs.append(p)
    print(f"study: {copies} logs of {hours:g} h at 20 Hz, one site each ({copies * hours:g} event hours)")
    print(f"{'':34s} {'wall s':>8s} {'event h per wall s':>19s} {'vs one after another':>21s}")
    base = ref = None
    for name, workers in (("one after another (this process)", 0), ("Dask, 1 worker", 1), ("Dask, 2 workers", 2)):
        out = tmp / f"study-out-{workers}"
        t0 = time.perf_counter()
        study, _ = run_study(plan(logs, out), None, workers=workers)
        wall = time.perf_counter() - t0
        got = json.dumps(study).replace(str(out), "")  # the same study, whatever folder it wrote to
        ref, base = ref or got, base or wall
        print(f"{name:34s} {wall:8.1f} {copies * hours / wall:19.2f} {base / wall:20.2f}x"
              f"{'' if got == ref else '  (study DIFFERS)'}", flush=True)


def alternate(sites_log: Path, one_log: Path, rounds: int, n_sites: int) -> None:
    """``--against``: the many-site log and a one-site log replayed in turn, ``rounds`` times,
    each in a fresh process; the rate of each is site-seconds of event time (accepted samples
    at 20 Hz) per wall second, and the ratio is of the two medians."""
    import statistics

    print(f"alternating with a one-site log ({one_log}), {rounds} rounds, site-seconds per wall second:")
    rates: dict[str, list[float]] = {"sites": [], "one": []}
    for k in range(rounds):
        for name, log in (("sites", sites_log), ("one", one_log)):
            r = run_phase("replay", log)
            rates[name].append(r["samples"] / 20.0 / r["wall_s"])
        print(f"  round {k + 1}: {n_sites} sites {rates['sites'][-1]:8,.0f}   one site {rates['one'][-1]:8,.0f}",
              flush=True)
    a, b = statistics.median(rates["sites"]), statistics.median(rates["one"])
    print(f"  median: {n_sites} sites {a:,.0f}, one site {b:,.0f}: {a / b:.2f} of one site's rate")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=None, help="event hours (default 24, foreign 3, sites 1)")
    ap.add_argument("--case", choices=("own", "foreign", "sites"), default="own")
    ap.add_argument("--sites", type=int, default=20, help="sites of --case sites")
    ap.add_argument("--check-minutes", type=float, default=20.0)
    ap.add_argument("--baseline", type=Path, help="another checkout whose code runs each phase too")
    ap.add_argument("--keep", type=Path, help="keep the generated log here (and reuse it if present)")
    ap.add_argument("--study", type=int, metavar="N", help="a study of N copies of the own log on Dask")
    ap.add_argument("--against", type=Path, help="--case sites: a one-site log replayed in alternation")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds of --against (default 3)")
    ap.add_argument("--phase", help=argparse.SUPPRESS)
    ap.add_argument("--log", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.phase:
        print(json.dumps(phase(args.phase, args.log, args.out)))
        return
    hours = args.hours if args.hours is not None else {"own": 24.0, "foreign": 3.0, "sites": 1.0}[args.case]
    if args.study:
        with tempfile.TemporaryDirectory() as tmp:
            log = args.keep or Path(tmp) / "own.mcap"
            if not log.exists():
                generate(log, args.hours or 2.0)
            study_bench(log, args.study, args.hours or 2.0, Path(tmp))
        return
    with tempfile.TemporaryDirectory() as tmp:
        log = args.keep or Path(tmp) / f"{args.case}.mcap"
        t0 = time.perf_counter()
        if log.exists():
            gen = {"bytes": log.stat().st_size,
                   "event_s": hours * 3600 * (args.sites if args.case == "sites" else 1)}
        elif args.case == "foreign":
            gen = generate_foreign(log, hours)
        elif args.case == "sites":
            gen = generate_sites(log, hours, args.sites)
        else:
            gen = generate(log, hours)
        t_gen = time.perf_counter() - t0
        if args.case == "foreign":
            plan = [("raw read+decode", "raw", None), ("replay --topic", "replay-foreign", None)]
        else:
            plan = [("raw read+decode", "raw", None), ("replay", "replay", None),
                    ("replay --out", "replay", Path(tmp) / "out.mcap")]
        codes = [("this", None)] + ([("baseline", args.baseline)] if args.baseline else [])
        rows = [(f"{name} ({who})" if args.baseline else name, run_phase(ph, log, out, code))
                for name, ph, out in plan for who, code in codes]
        what = {"own": "one site", "foreign": "one sample per message on /anemometer",
                "sites": f"{args.sites} sites"}[args.case]
        print(f"log: {hours:g} h at 20 Hz, {what}, {rows[0][1]['samples']} samples, {gen['bytes'] / 1e6:.1f} MB "
              f"(generated in {t_gen:.0f} s)")
        rate = "site-s per s" if args.case == "sites" else "x real time"
        print(f"{'':28s} {'wall s':>8s} {rate:>12s} {'vs raw':>7s} {'peak RSS MB':>12s} {'child MB':>9s} "
              f"{'all RSS':>8s} {'all PSS':>8s} {'samples':>9s} {'loads':>7s} {'alerts':>7s}")
        raw = rows[0][1]["wall_s"]
        for name, r in rows:
            child = f"{r['front_rss_mb']:9.0f}" if r.get("front_rss_mb") else f"{'-':>9s}"
            print(f"{name:28s} {r['wall_s']:8.1f} {gen['event_s'] / r['wall_s']:12,.0f} {r['wall_s'] / raw:7.1f} "
                  f"{r['maxrss_mb']:12.0f} {child} {r['tree_rss_mb']:8.0f} {r['tree_pss_mb']:8.0f} "
                  f"{r['samples']:9d} {r.get('loads', 0):7d} {r.get('alerts', 0):7d}")
        if args.case == "sites" and args.against:
            alternate(log, args.against, args.rounds, args.sites)
        if args.case == "own" and args.check_minutes > 0:
            c = check(log, args.check_minutes)
            print(f"shortcut vs exact rerun over {c['updates']} updates ({c['wall_s']:.0f} s): largest relative "
                  f"difference RMS {c['rms']:.2e}, static {c['static']:.2e}, probabilities (> 1e-6) {c['p']:.2e}")


if __name__ == "__main__":
    main()
