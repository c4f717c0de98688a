"""The `moorwatch` command line."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

# the core's matrices are small: one BLAS thread is faster than two fighting over 2 cores
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from moorwatch.model.errors import ModelError
from moorwatch.model.turbulence import SPECTRUM_KINDS
from moorwatch.replay.errors import LogError
from moorwatch.service.cli.errors import UsageError
from moorwatch.service.pipeline.config import rerun_override
from moorwatch.service.pipeline.errors import ConfigError


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number > 0")
    return v


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number >= 0")
    return v


def parse_sweep(text: str) -> list[float]:
    """'START:STOP:STEP' (m/s, STOP included) -> speeds."""
    try:
        start, stop, step = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sweep {text!r}: expected START:STOP:STEP in m/s") from None
    if not (start > 0 and stop >= start and step > 0) or not all(map(math.isfinite, (start, stop, step))):
        raise argparse.ArgumentTypeError(f"--sweep {text!r}: expected 0 < START <= STOP and STEP > 0")
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    if n > 500:
        raise argparse.ArgumentTypeError(f"--sweep {text!r}: {n} speeds, expected at most 500")
    return [start + i * step for i in range(n)]


def _scales(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--scales {text!r}: expected LU,LV,LW in m") from None
    if len(vals) != 3 or not all(v > 0 and math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"--scales {text!r}: expected three lengths > 0 m")
    return vals  # type: ignore[return-value]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("moorwatch")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "(not installed)"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="moorwatch", description="Gust-load monitoring of moored aerostats.")
    ap.add_argument("--version", action="version", version=f"moorwatch {_version()}")
    sub = ap.add_subparsers(dest="command", required=True)
    an = sub.add_parser("analyze", help="modal random response at one wind state (the paper's Tables 2 and 3)")
    an.add_argument("--model", help="model file (TOML); default: the embedded aerostat_50m")
    an.add_argument("--wind", type=_positive, default=20.0, help="mean wind speed U, m/s (default 20)")
    an.add_argument("--turbulence", type=_non_negative, default=1.5, help="sigma_u, m/s (default 1.5)")
    an.add_argument("--sigma-v", type=_non_negative, help="sigma_v, m/s (default: the paper's 1.70/2.33 sigma_u)")
    an.add_argument("--sigma-w", type=_non_negative, help="sigma_w, m/s (default: the paper's 1.25/2.33 sigma_u)")
    an.add_argument("--scales", type=_scales, help="LU,LV,LW integral scales, m (default 170,98,53)")
    an.add_argument("--height", type=_positive,
                    help="use MIL-F-8785C low-altitude scales and sigma ratios at this height, m")
    an.add_argument("--intensity", type=_non_negative,
                    help="turbulence intensity sigma_u/U; with --sweep keeps it constant (overrides --turbulence)")
    an.add_argument("--spectrum", choices=SPECTRUM_KINDS, default=None,
                    help="turbulence spectrum (default: the model file's aero.spectrum, 'dryden')")
    an.add_argument("--method", choices=("complex", "coupled", "uncoupled", "direct"), default="complex",
                    help="response method (default complex: coupled modal by complex modes)")
    an.add_argument("--n-modes", type=int, help="modes kept by modal methods (default: all below 200 rad/s)")
    an.add_argument("--k-design", type=_positive, default=3.0, help="design factor k: static + k RMS (default 3)")
    an.add_argument("--modes", type=int, default=10, help="modes listed (default 10)")
    an.add_argument("--sweep", type=parse_sweep, help="START:STOP:STEP wind speeds, m/s")
    an.add_argument("--plots", metavar="DIR", help="write PNG plots of mode shapes and spectra to DIR")
    an.add_argument("--json", action="store_true", help="print JSON instead of tables")

    sv = sub.add_parser("serve", help="the live service: Zenoh in, probabilities and alerts out, MCAP, Rerun")
    sv.add_argument("--config", help="configuration file (TOML); environment MOORWATCH_* overrides it")
    sv.add_argument("--rerun", nargs="+", metavar="MODE", help="spawn | connect URL | save FILE | off "
                    "(overrides the configuration's [rerun])")
    sv.add_argument("--workers", type=int, metavar="N", help="run N instances of a fleet on this host, one "
                    "process each, sharing the sites ([fleet]; ids <instance>-0 ..)")
    sv.add_argument("--instance", metavar="ID", help="run as this instance of a fleet ([fleet] enabled with this "
                    "id; ids are unique among the live instances)")
    sv.add_argument("--metrics-offset", type=int, default=0, metavar="K",
                    help="serve metrics on the configured port + K (instances on one host; default 0)")

    ro = sub.add_parser("router", help="a Zenoh router, on loopback by default")
    ro.add_argument("--listen", action="append", help="endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    ro.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh json5 file (TLS, users, access control: "
                    "docs/zenoh/router-acl.json5); replaces --listen")

    si = sub.add_parser("simulate", help="publish synthetic sonic samples (a stand-in for a sensor)")
    si.add_argument("--site", required=True, help="the site id to publish as (<prefix>/<site>/wind)")
    si.add_argument("--scenario", default="storm", help="storm (default), steady, or a scenario TOML file")
    si.add_argument("--rate", type=_positive, default=20.0, help="sample rate, Hz")
    si.add_argument("--speed", default="1", help="event time per wall time, or 'max'")
    si.add_argument("--endpoint", action="append", help="router endpoint (default tcp/127.0.0.1:7447)")
    si.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh json5 file (TLS, credentials); replaces --endpoint")
    si.add_argument("--prefix", default="moorwatch", help="the key prefix (default moorwatch)")
    si.add_argument("--seed", type=int, default=1, help="the synthetic turbulence's seed (default 1)")

    st = sub.add_parser("status", help="ask running services for their status over Zenoh (sites, health, alerts)")
    st.add_argument("--endpoint", action="append", help="router endpoint (default tcp/127.0.0.1:7447)")
    st.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh json5 file (TLS, credentials); replaces --endpoint")
    st.add_argument("--prefix", default="moorwatch", help="the services' key prefix (default moorwatch)")
    st.add_argument("--timeout", type=_positive, default=3.0, help="seconds to wait for replies (default 3)")
    st.add_argument("--json", action="store_true", help="print the replies as JSON")

    sl = sub.add_parser("silence", help="silence, acknowledge or expire a site's alerts in a running service",
                        description="Silenced alerts are computed, published and logged as ever, marked silenced, "
                                    "and not routed to the Alertmanager; an acknowledgement marks one condition's "
                                    "alerts with who took it, until it clears. Both are time-bounded (at most 7 days), "
                                    "shown in status, logged to MCAP and applied again by replay.")
    sl.add_argument("--site", required=True, help="the site whose alerts it acts on")
    sl.add_argument("--component", default="*", help="an output name, or * (default)")
    sl.add_argument("--kind", default="*", choices=["overload", "slack", "*"], help="which kind (default all)")
    sl.add_argument("--severity", default="*", choices=["warning", "critical", "*"],
                    help="which severity (default both)")
    sl.add_argument("--by", required=True, help="who (a name the crew can call)")
    sl.add_argument("--reason", default="", help="why (required for a silence)")
    how = sl.add_mutually_exclusive_group()
    how.add_argument("--for", dest="duration", type=parse_duration, help="how long: 90s, 30m, 2h, 1d")
    how.add_argument("--until", help="until when: ISO 8601 (UTC when no zone is given) or seconds since the epoch")
    act = sl.add_mutually_exclusive_group()
    act.add_argument("--ack", action="store_true", help="acknowledge the condition (--component and --kind) instead")
    act.add_argument("--expire", metavar="ID", help="end the silence or acknowledgement ID now")
    sl.add_argument("--endpoint", action="append", help="router endpoint (default tcp/127.0.0.1:7447)")
    sl.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh json5 file (TLS, credentials); replaces --endpoint")
    sl.add_argument("--prefix", default="moorwatch", help="the services' key prefix (default moorwatch)")
    sl.add_argument("--timeout", type=_positive, default=3.0, help="seconds to wait for the service's reply")

    de = sub.add_parser("demo", help="router, simulated storm and service in one process; ends by itself")
    de.add_argument("--out", default="demo-output", help="folder of the MCAP log and .rrd (default demo-output)")
    de.add_argument("--speed", type=_positive, default=25.0, help="times real time (default 25)")

    rc = sub.add_parser("recover", help="copy a cut-off MCAP log into a complete file")
    rc.add_argument("file", metavar="LOG.mcap", help="the MCAP file cut off or damaged")
    rc.add_argument("--out", metavar="FILE.mcap", help="where to write the copy (default <log>.recovered.mcap)")

    rp = sub.add_parser("replay", help="recorded wind through the same pipeline and sinks as serve",
                        description="Replay MCAP logs through the live pipeline. With the configuration recorded in "
                                    "the log it reproduces the recorded outputs exactly (--compare checks it); with "
                                    "--config another one it gives the what-if outputs.")
    rp.add_argument("logs", nargs="*", metavar="LOG.mcap", help="the log(s), replayed in the order given")
    rp.add_argument("--config", help="a service configuration (TOML); default the one recorded in the log")
    rp.add_argument("--site", action="append", help="only this site (repeatable); names a foreign log's site")
    rp.add_argument("--start", help="event time to start at: ISO 8601 (UTC) or seconds since the epoch")
    rp.add_argument("--end", help="event time to end before")
    rp.add_argument("--speed", default="max", help="'max' (default) or event seconds per wall second")
    rp.add_argument("--out", metavar="FILE.mcap", help="write the replay's log here")
    rp.add_argument("--rerun", nargs="+", metavar="MODE", help="spawn | connect [URL] | save FILE | off")
    rp.add_argument("--publish", action="store_true", help="put the recorded samples back onto Zenoh instead")
    rp.add_argument("--endpoint", action="append", help="Zenoh endpoint for --publish (tcp/127.0.0.1:7447)")
    rp.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh json5 file for --publish (TLS, credentials); "
                    "replaces --endpoint")
    rp.add_argument("--prefix", default="moorwatch", help="key prefix for --publish")
    rp.add_argument("--compare", action="store_true",
                    help="check the outputs against those recorded in the log; exit 1 if they differ")
    rp.add_argument("--topic", help="a foreign log: the topic of its JSON wind messages")
    rp.add_argument("--fields", help="a foreign log's field paths, e.g. u=Ux,v=Uy,w=Uz,time=header.stamp")
    rp.add_argument("--time-unit", default="auto", help="a foreign log's integer times: auto, ns, us, ms or s")

    sy = sub.add_parser("study", help="many logs through a what-if configuration on a Dask cluster, compared",
                        description="Replay each log (or each log and site) through a what-if configuration, as "
                                    "tasks on a Dask cluster (a LocalCluster on this machine unless --scheduler), "
                                    "then merge their summaries into one comparison against what the logs "
                                    "recorded: study.txt and study.json, and a what-if log per task, in --out.")
    sy.add_argument("logs", nargs="*", metavar="LOG.mcap", help="the logs of the study")
    sy.add_argument("--config", help="the what-if configuration (TOML); default each log's recorded one")
    sy.add_argument("--out", default="study", help="folder of the results and what-if logs (default study)")
    sy.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tcp://10.0.0.5:8786")
    sy.add_argument("--workers", type=int, default=2, help="workers of the local cluster (default 2; 0: one "
                    "after another in this process)")
    sy.add_argument("--split", choices=["file", "site"], default="file",
                    help="one task per log file (default) or per log file and site")

    cp = sub.add_parser("compare", help="two logs side by side (a run and its what-if replay)")
    cp.add_argument("a", metavar="A.mcap", help="a log (the recording, say)")
    cp.add_argument("b", metavar="B.mcap", help="another log (its what-if replay, say)")

    ca = sub.add_parser("calibrate", help="fit a model file's declared parameters to measured modes and loads",
                        description="Fit the free parameters a parameters file declares (bounds, scale, prior, "
                                    "where each goes in the model file) to a targets file (measured modes, static "
                                    "loads, RMS loads at a wind state, each with a tolerance) by bounded, "
                                    "regularised least squares, then write the calibrated model file.")
    ca.add_argument("model", metavar="MODEL.toml", help="the model file to calibrate")
    ca.add_argument("--parameters", required=True, metavar="PARAMS.toml", help="the free parameters ([[parameters]])")
    ca.add_argument("--targets", required=True, metavar="TARGETS.toml",
                    help="what to fit ([wind], [[modes]], [[static]], [[rms]])")
    ca.add_argument("--out", required=True, metavar="CALIBRATED.toml", help="where to write the calibrated model")
    ca.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    ca.add_argument("--report", metavar="FIT.json", help="also write the fit report as JSON")
    ca.add_argument("--global-search", action="store_true",
                    help="a seeded differential evolution over the bounds before the least squares")
    ca.add_argument("--seed", type=int, default=1, help="the global search's seed (default 1)")
    ca.add_argument("--popsize", type=int, default=8, help="the global search's population per parameter")
    ca.add_argument("--generations", type=int, default=50, help="the global search's generations at most")
    ca.add_argument("--max-evaluations", type=int, default=200, help="least-squares iterations at most (200)")
    ca.add_argument("--search", type=int, default=0, metavar="N",
                    help="then a seeded random search of N trials (--seed) from the least squares' point, kept "
                         "where each lowers the cost: for mode descriptions, whose residuals least squares "
                         "cannot follow across near modes")
    ca.add_argument("--description-weight", type=float, default=1.0,
                    help="with --search: the weight of the mode descriptions' residuals (default 1)")

    rr_ = sub.add_parser("report", help="a log's wind, alerts and probabilities: PNG plots and an HTML page")
    rr_.add_argument("log", nargs="+", metavar="LOG.mcap", help="the log(s) of one run, in order")
    rr_.add_argument("--out", help="folder (default <log>-report beside the log)")

    la = sub.add_parser("layout", help="a Foxglove layout (JSON) for a site's log: plots, 3D scene, alert log")
    la.add_argument("--site", required=True, help="the site's id, as its topics (/<site>/...) name it")
    la.add_argument("--model", metavar="MODEL.toml", help="its model file (default the embedded aerostat_50m)")
    la.add_argument("--out", metavar="LAYOUT.json", help="where to write it (default: standard output)")
    return ap


def _layout(args: argparse.Namespace) -> int:
    import json
    import re

    from moorwatch.model.analysis import prepare
    from moorwatch.service.foxglove_layout import layout
    from moorwatch.service.pipeline.modelfile import load_model

    if not re.fullmatch(r"[A-Za-z0-9_.-]+", args.site):
        raise UsageError(f"--site {args.site!r}: expected a site id (letters, digits, _ . -)")
    text = json.dumps(layout(args.site, prepare(load_model(args.model))), indent=2) + "\n"
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}: open it in Foxglove (Layouts, Import from file) with the site's log")
    else:
        print(text, end="")
    return 0


def parse_duration(text: str) -> float:
    """'90s', '30m', '2h', '1d' or plain seconds -> seconds (> 0)."""
    units = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}
    t = text.strip().lower()
    try:
        value = float(t[:-1]) * units[t[-1]] if t and t[-1] in units else float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a duration such as 90s, 30m, 2h or 1d") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a duration > 0")
    return value


def _wind_state(args: argparse.Namespace, speed: float):
    from moorwatch.model.turbulence import WindState

    sigma_u = args.turbulence if args.intensity is None else args.intensity * speed
    if args.height is not None:
        return WindState.mil_f_8785c(speed, sigma_u, args.height)
    lu, lv, lw = args.scales or (170.0, 98.0, 53.0)
    return WindState(speed, sigma_u, args.sigma_v, args.sigma_w, lu, lv, lw)


def cmd_analyze(args: argparse.Namespace) -> int:
    from rich.console import Console

    from moorwatch.model.analysis import analyze, prepare
    from moorwatch.service.cli.analyze import (
        render_sweep,
        render_tables,
        result_to_dict,
        write_plots,
        write_sweep_plots,
    )
    from moorwatch.service.pipeline.modelfile import load_model

    if args.plots and Path(args.plots).exists() and not Path(args.plots).is_dir():
        raise UsageError(f"--plots {args.plots!r} is a file: expected a directory (made if missing)")
    structure = prepare(load_model(args.model))
    kw = {"method": args.method, "n_modes": args.n_modes, "k_design": args.k_design, "spectrum": args.spectrum,
          "describe_modes": max(args.modes, 6)}
    speeds = args.sweep or [args.wind]
    results = [analyze(structure, _wind_state(args, u), **kw) for u in speeds]
    # a pipe or a file gets full-width tables, not 80 columns
    console = Console() if sys.stdout.isatty() else Console(width=200)
    if args.json:
        payload = [result_to_dict(r, args.modes) for r in results]
        print(json.dumps(payload if args.sweep else payload[0], indent=2))
    elif args.sweep:
        console.print(render_sweep(results))
    else:
        for t in render_tables(results[0], args.modes):
            console.print(t)
        invalid = [ld.component for ld in results[0].loads if not ld.linear_valid]
        if invalid:
            console.print(f"[yellow]outside the linear model (line may go slack): {', '.join(invalid)}[/yellow]")
    if args.plots:
        files = write_plots(structure, results[-1], args.plots)
        if args.sweep:
            files += write_sweep_plots(structure, results, args.plots)
        print("wrote " + ", ".join(str(f) for f in files), file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "analyze":
            return cmd_analyze(args)
        if args.command == "calibrate":
            from moorwatch.service.cli.calibrate import run

            return run(args)
        if args.command in ("replay", "compare", "report", "study"):
            from moorwatch.service.cli import replay as rc

            return {"replay": rc.run_replay, "compare": rc.run_compare, "report": rc.run_report,
                    "study": rc.run_study}[args.command](args)
        from moorwatch.service.cli import commands  # the live ones: Zenoh's import (a replay needs none)

        if args.command == "serve":
            if args.workers is not None:
                if args.workers < 1:
                    raise ConfigError(f"--workers {args.workers}: expected at least 1")
                rerun_override(args.rerun)  # checked before any instance starts
                return commands.serve_workers(args.config, args.workers, args.rerun, args.instance)
            return commands.serve(args.config, rerun_override(args.rerun), args.instance, args.metrics_offset)
        if args.command == "router":
            return commands.router(args.listen or ["tcp/127.0.0.1:7447"], args.zenoh_config)
        if args.command == "simulate":
            speed = None if args.speed == "max" else _positive(args.speed)
            return commands.simulate(args.site, args.scenario, args.rate, speed,
                                     args.endpoint or ["tcp/127.0.0.1:7447"], args.prefix, args.seed,
                                     args.zenoh_config)
        if args.command == "status":
            return commands.status(args.endpoint or ["tcp/127.0.0.1:7447"], args.prefix, args.timeout, args.json,
                                   args.zenoh_config)
        if args.command == "silence":
            from moorwatch.service.cli.replay import parse_time

            action = "expire" if args.expire else ("acknowledge" if args.ack else "silence")
            req = {"action": action, "component": args.component, "kind": args.kind, "severity": args.severity,
                   "by": args.by, "reason": args.reason}
            if args.expire:
                req["id"] = args.expire
            if args.duration is not None:
                req["duration_s"] = args.duration
            if args.until is not None:
                req["until_ns"] = parse_time(args.until)
            return commands.silence(args.endpoint or ["tcp/127.0.0.1:7447"], args.prefix, args.site, req,
                                    args.timeout, args.zenoh_config)
        if args.command == "demo":
            commands.demo(args.out, args.speed)
            return 0
        if args.command == "layout":
            return _layout(args)
        if args.command == "recover":
            n, dst = commands.recover(args.file, args.out)
            print(f"recovered {n} messages into {dst}")
            return 0
    except (ModelError, ConfigError, LogError, UsageError) as exc:  # a user's input; anything else is a bug
        print(f"moorwatch: error: {exc}", file=sys.stderr)
        return 2
    return 1


#: commands that hold Zenoh sessions until a signal: their process ends by os._exit once
#: everything is closed (see :func:`entry`)
_ZENOH_DAEMONS = ("serve", "router")


def entry() -> None:
    """The ``moorwatch`` command (and ``python -m moorwatch.service.cli``): :func:`main`, then
    the process ends. ``serve`` and ``router`` end by ``os._exit`` once :func:`main` has
    returned: by then their Zenoh sessions are closed, their logs finished and their log lines
    written, and what is left to the interpreter's shutdown is only Zenoh's own native threads.
    One of them calling into Python while the interpreter finalises is ended by
    ``pthread_exit``, whose unwinding the native frames do not let through: glibc then aborts
    the process ("FATAL: exception not rethrown", SIGABRT), which tests/test_fleet.py saw twice
    in about a dozen full runs, after a SIGTERM."""
    argv = sys.argv[1:]
    code = main(argv)
    if argv[:1] and argv[0] in _ZENOH_DAEMONS:
        try:
            sys.stdout.flush()  # stderr is line-buffered, and may be a pipe nobody reads: left alone
        except (OSError, ValueError):
            pass
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    entry()
