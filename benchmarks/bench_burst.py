"""Benchmark: the worker's CPU per site update for a synchronised burst, in-process.

A burst of ``--sites`` one-second wind messages (20 Hz) through ``Monitor.handle_many`` as the
live service's worker takes them (parse, estimators, the loads of all updates together, alerts,
and every message encoded once, as the Zenoh output and the MCAP log need), after the windows
have filled; beside it, in the same run, the floor: parsing and validating the same messages
alone (``parse_wind``). CPU time (``time.process_time``), the median over ``--bursts`` bursts.
The garbage collector runs as in ``moorwatch serve``: what exists once the windows have filled is
frozen out of its passes (serve freezes at start-up), and it waits while a burst is handled
(serve's worker turns it off for a burst and on when idle); ``--gc default`` leaves it alone.
Between bursts the response tables are filled around the speeds in use (``ResponseTable.warm``
until it has nothing left), outside the timing, as serve's worker does in its idle time: a wind
that drifts into new speeds (one site's does) then computes no table node inside an update.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_burst.py [--sites 200] [--bursts 35] [--stages]
        [--mcap] [--idle-ms 0 [--idle-spin]] [--baseline DIR [--rounds 3]]

``--idle-ms T``: this thread sleeps T ms before each burst (after the parse alone, before
``handle_many``), as serve's worker waits between messages that come alone (staggered loggers:
at 100 sites a message every 10 ms). A burst of one site then runs from the state an idle core
leaves (caches refilled by other work, the core woken), as a site's own update does in serve;
without it, bursts follow each other in a loop with the code and data hot. ``--idle-spin``: the
thread waits those T ms in a busy loop instead of asleep (a worker that polls its queue).

``--mcap``: the worker writes the MCAP log as ``serve`` does too (its default sink: every record
encoded by the worker and handed to the writer's child process, the scene of every site's
structure kept up to date), so that the figure is serve's worker's whole cost per update (a
baseline from before the writer's child process: its MCAP sink as its serve ran it, in the
worker's process).

Printed per site update: the median burst's CPU and the lowest (the machine's interference only
ever adds). ``--baseline DIR``: the same measurement with another checkout's code (its own
.venv), this code and that alternately in fresh processes, ``--rounds`` times each, each
figure the best of its code's runs beside the other's.

``--stages``: then the same bursts again with each stage of the worker timed (wrappers around the
pipeline's own functions, wall clock on this one thread), writing a real MCAP log as well, and a
Zenoh put of every output measured apart (a router, a publisher and a subscriber in this
process): where the time of a site update goes (parse, estimator, loads, loads messages, alerts,
the rest of the messages, encode, MCAP, put, and the monitor's bookkeeping).
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from moorwatch.model.synthesis import SensorPose, sonic_record, split
from moorwatch.model.turbulence import WindState
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.monitor import Monitor
from moorwatch.service.pipeline.protocol import batch_payload, parse_wind
from moorwatch.service.pipeline.sinks import NullSink

T0 = 1_800_000_000 * 10**9


class Encoded(NullSink):
    """Encodes every output once, as the Zenoh output and the MCAP log do."""

    def events(self, site, ev, recv_ns):
        for m in (*ev.estimates, *ev.loads, *ev.alerts):
            ev.encoded(m)


def warm(mon) -> None:
    """Fill every site's response table around the speeds in use, as serve does when idle."""
    for table in {id(p.table): p.table for p in mon.pipelines.values() if p.table is not None}.values():
        while table.warm():
            pass


class _Clock:
    """Inclusive wall time per stage, from wrappers around the functions that do the stages."""

    def __init__(self):
        self.t: dict[str, float] = {}

    def wrap(self, owner, name: str, stage: str) -> None:
        fn = getattr(owner, name)

        def timed(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                self.t[stage] = self.t.get(stage, 0.0) + time.perf_counter() - t0

        setattr(owner, name, timed)


def idle(seconds: float, spin: bool) -> None:
    """Wait ``seconds``: asleep, or (``spin``) in a busy loop on this thread."""
    if not spin:
        time.sleep(seconds)
        return
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def waits(args) -> str:
    """The waits before each burst (``--idle-ms``, ``--idle-spin``) for a heading, or ''."""
    return f", {args.idle_ms:g} ms {'busy' if args.idle_spin else 'idle'} before each" if args.idle_ms else ""


def stages(mon, burst, first: int, bursts: int, n: int, tmp: Path, serve_gc: bool, idle_s: float = 0.0,
           spin: bool = False) -> None:
    """The per-stage profile of ``--stages`` (see the module docstring)."""
    import zenoh

    from moorwatch.model.alerts import AlertBank
    from moorwatch.model.wind import WindEstimator
    from moorwatch.service.live import zenoh_config
    from moorwatch.service.pipeline import inputs as inputs_mod
    from moorwatch.service.pipeline import monitor as monitor_mod
    from moorwatch.service.pipeline import site as site_mod
    from moorwatch.service.pipeline.sinks import McapSink

    clock = _Clock()
    clock.wrap(monitor_mod, "parse_wind", "parse")
    clock.wrap(inputs_mod, "to_batch", "to_batch")
    if hasattr(monitor_mod, "estimate_inputs"):  # step 1 whole (its sites together, or one by one), to_batch in it
        clock.wrap(monitor_mod, "estimate_inputs", "step 1")
    else:  # a baseline's, message by message
        clock.wrap(WindEstimator, "feed", "estimator")
    clock.wrap(monitor_mod, "compute_loads", "loads")
    if hasattr(site_mod, "loads_records"):  # the messages of a call's updates together
        clock.wrap(site_mod, "loads_records", "loads messages")
    else:  # a baseline's, one update at a time
        clock.wrap(site_mod.SitePipeline, "loads_message", "loads messages")
    clock.wrap(site_mod.SitePipeline, "complete", "complete")
    clock.wrap(AlertBank, "update", "alerts")
    own = [s for s in mon.sinks if isinstance(s, McapSink)]  # --mcap's, else one for the stages
    if own:
        mcap = own[0]
    else:
        try:  # as serve writes it (mcap.background = true: a child process writes the file)
            mcap = McapSink(tmp / "stages.mcap", background=True)
        except TypeError:  # a baseline from before background writing
            mcap = McapSink(tmp / "stages.mcap")
    clock.wrap(mcap, "samples", "MCAP")
    clock.wrap(mcap, "events", "MCAP ")
    enc = mon.sinks[0]
    clock.wrap(enc, "events", "encode")
    if not own:
        mon.sinks.append(mcap)
        mon._logs.append(mcap)
    whole = 0.0
    outputs: list[bytes] = []
    for k in range(first, first + bursts):
        items = burst(k)
        if idle_s:
            idle(idle_s, spin)
        if serve_gc:  # serve's regime (see the docstring)
            gc.disable()
        t0 = time.perf_counter()
        res = mon.handle_many(items)
        whole += time.perf_counter() - t0
        if serve_gc:
            gc.enable()
        warm(mon)
        for r in res:
            outputs += [r.events.encoded(m) for m in (*r.events.estimates, *r.events.loads, *r.events.alerts)]
    if not own:
        mcap.close()
    # the Zenoh puts of the same outputs (one publisher per site and kind in the service; one here)
    port = 17000 + os.getpid() % 20000
    ep = f"tcp/127.0.0.1:{port}"
    got = [0]
    with zenoh.open(zenoh_config("router", listen=[ep])), zenoh.open(zenoh_config("client", [ep])) as tx, \
            zenoh.open(zenoh_config("client", [ep])) as rx:
        sub = rx.declare_subscriber("bench/*/loads", lambda s: got.__setitem__(0, got[0] + 1))
        pub = tx.declare_publisher("bench/s0/loads", congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)
        t0 = time.perf_counter()
        for body in outputs:
            pub.put(body)
        put = time.perf_counter() - t0
        time.sleep(0.5)
        sub.undeclare()
        pub.undeclare()
    t = clock.t
    if "step 1" in t:  # to_batch runs inside step 1
        t["estimator"] = t.pop("step 1") - t.get("to_batch", 0.0)
    rows = [("parse and validate", t["parse"]), ("samples to arrays (to_batch)", t["to_batch"]),
            ("estimator", t["estimator"]),
            ("loads (response, exceedance)", t["loads"] - t["loads messages"]),
            ("loads messages", t["loads messages"]), ("alert state machines", t["alerts"]),
            ("estimate and alert messages", t["complete"] - t["alerts"]), ("encode (JSON)", t["encode"]),
            ("MCAP log", t["MCAP"] + t["MCAP "])]
    inside = sum(t[k] for k in ("parse", "to_batch", "estimator", "loads", "complete", "encode", "MCAP", "MCAP "))
    rows.append(("the monitor's bookkeeping", whole - inside))
    updates = n * bursts
    print(f"stages of {bursts} bursts of {n} sites (wall, this thread), per site update:")
    for name, v in rows:
        print(f"  {name:32s} {1e6 * v / updates:7.1f} us  {100 * v / whole:5.1f} %")
    print(f"  {'handle_many in all':32s} {1e6 * whole / updates:7.1f} us")
    print(f"  {'Zenoh put of its outputs':32s} {1e6 * put / updates:7.1f} us  ({len(outputs) / updates:.1f} messages "
          f"per update, {got[0]} received; not in handle_many: the Zenoh output does it, before the logs)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sites", type=int, default=200)
    ap.add_argument("--bursts", type=int, default=35)
    ap.add_argument("--stages", action="store_true", help="then time each stage of the worker")
    ap.add_argument("--mcap", action="store_true", help="with serve's MCAP log (and its scene) as a sink")
    ap.add_argument("--gc", choices=("serve", "default"), default="serve",
                    help="the garbage collector as moorwatch serve runs it (default), or left alone")
    ap.add_argument("--idle-ms", type=float, default=0.0,
                    help="sleep this long (ms) before each burst, as serve's worker is idle between lone messages")
    ap.add_argument("--idle-spin", action="store_true", help="wait --idle-ms in a busy loop instead of asleep")
    ap.add_argument("--baseline", type=Path, help="another checkout (with its .venv) to run beside this code")
    ap.add_argument("--rounds", type=int, default=3, help="runs of each code, alternating (with --baseline)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.baseline is None:
        measure(args)
        return
    from bench_model import run_worker  # the same fresh-process worker as the model benchmark

    flags = ["--sites", str(args.sites), "--bursts", str(args.bursts), "--gc", args.gc, *(["--mcap"] * args.mcap),
             "--idle-ms", str(args.idle_ms), *(["--idle-spin"] * args.idle_spin)]
    runs: dict[str, list[dict]] = {"this": [], "baseline": []}
    for _ in range(args.rounds):
        for name, root in (("this", None), ("baseline", args.baseline)):
            runs[name].append(run_worker(__file__, root, flags))
    print(f"burst of {args.sites} sites, {args.bursts} bursts per run{waits(args)}, {args.rounds} alternating runs "
          "of each code; CPU per site update (us), the best run's:")
    print(f"{'code':<9} {'median':>8} {'lowest':>8} {'parse alone':>12}")
    best = {}
    for name, rs in runs.items():
        best[name] = {k: min(r[k] for r in rs) for k in ("median_us", "lowest_us", "parse_us")}
        b = best[name]
        print(f"{name:<9} {b['median_us']:8.0f} {b['lowest_us']:8.0f} {b['parse_us']:12.0f}")
    print(f"this / baseline: median {best['this']['median_us'] / best['baseline']['median_us']:.3f}, "
          f"lowest {best['this']['lowest_us'] / best['baseline']['lowest_us']:.3f}")


def measure(args) -> None:
    """The bursts in this process (see the module docstring); with ``--worker`` the figures as
    one line of JSON."""
    import json

    from moorwatch.service.pipeline.sites import build_pipelines

    n, fill = args.sites, 35
    cfg = load_config(None, sites=[{"id": f"s{i}", "window_s": 30.0, "max_future_s": float("inf")}
                                   for i in range(n)])
    pipes = build_pipelines(cfg)
    sinks: list = [Encoded()]
    mcap_dir = None
    if args.mcap:  # as serve writes it: a child process writes the file, the scene of every site's structure
        import tempfile

        from moorwatch.service.pipeline.sinks import McapSink

        mcap_dir = tempfile.TemporaryDirectory()
        path, structures = Path(mcap_dir.name) / "burst.mcap", {s: p.settings.structure for s, p in pipes.items()}
        try:
            sinks.append(McapSink(path, background=True, structures=structures))
        except TypeError:  # a baseline from before background writing: its serve wrote the log in the worker
            sinks.append(McapSink(path, structures=structures))
    mon = Monitor(pipes, sinks)
    rng = np.random.default_rng(1)
    total = fill + args.bursts * (2 if args.stages else 1)
    blocks = {f"s{i}": split(sonic_record(WindState(14.0 + 0.02 * i, 1.5), 270.0, 20.0, total, rng,
                                          SensorPose(0.0), T0)[0]) for i in range(n)}

    def burst(k):
        return [(f"moorwatch/{s}/wind", batch_payload(b[k]), int(b[k].time_ns[-1])) for s, b in blocks.items()]

    for k in range(fill):  # the windows fill
        mon.handle_many(burst(k))
        warm(mon)
    serve_gc = args.gc == "serve"
    if serve_gc:
        gc.collect()
        gc.freeze()
    whole, floor = [], []
    for k in range(fill, fill + args.bursts):
        items = burst(k)
        if serve_gc:
            gc.disable()
        t = time.process_time()
        for _, payload, _ in items:
            parse_wind(payload)
        floor.append(time.process_time() - t)
        if args.idle_ms:
            idle(1e-3 * args.idle_ms, args.idle_spin)
        t = time.process_time()
        mon.handle_many(items)
        whole.append(time.process_time() - t)
        if serve_gc:
            gc.enable()
        warm(mon)
    med = float(np.median(whole))
    fl = float(np.median(floor))
    if args.worker:
        print(json.dumps({"median_us": 1e6 * med / n, "lowest_us": 1e6 * min(whole) / n, "parse_us": 1e6 * fl / n}))
    else:
        report(args, mon, burst, fill, n, med, fl, whole, serve_gc)
    if mcap_dir is not None:
        sinks[-1].close()
        mcap_dir.cleanup()


def report(args, mon, burst, fill: int, n: int, med: float, fl: float, whole: list[float], serve_gc: bool) -> None:
    """The figures of :func:`measure`, printed, then ``--stages``."""
    print(f"burst of {n} sites, median of {args.bursts}{waits(args)} (CPU):")
    print(f"  Monitor.handle_many   {1e3 * med:7.1f} ms   {1e6 * med / n:5.0f} us per site update "
          f"(the lowest burst {1e6 * min(whole) / n:.0f} us)")
    print(f"  parse_wind alone      {1e3 * fl:7.1f} ms   {1e6 * fl / n:5.0f} us per site update   "
          f"(whole / parse: {med / fl:.1f})")
    if args.stages:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            stages(mon, burst, fill + args.bursts, args.bursts, n, Path(tmp), serve_gc, 1e-3 * args.idle_ms,
                   args.idle_spin)


if __name__ == "__main__":
    main()
