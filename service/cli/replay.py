"""The `moorwatch replay`, `compare` and `report` commands."""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

from moorwatch.model.timebase import NS
from moorwatch.replay.run import check_recorded_models, out_in_child, recorded_config, replay, replay_metadata
from moorwatch.replay.sources import FieldMapping, WindInput
from moorwatch.service.cli.errors import UsageError


def parse_time(text: str | None) -> int | None:
    """'2026-12-12T03:00:00Z' (ISO 8601, UTC when no zone is given) or seconds since the Unix
    epoch -> ns; None stays None."""
    if text is None:
        return None
    try:
        return round(float(text) * NS)
    except ValueError:
        pass
    try:
        d = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise UsageError(f"time {text!r}: expected ISO 8601 (2026-12-12T03:00:00Z) or seconds since the epoch") \
            from None
    if d.tzinfo is None:
        d = d.replace(tzinfo=UTC)
    return round(d.timestamp() * NS)


def _progress_bar():
    """rich's progress bar on a terminal and its update callback; (a null context, None)
    elsewhere, where rich would draw nothing (and its import is 6 MB of a replay's memory)."""
    if not sys.stderr.isatty():
        return contextlib.nullcontext(), None
    from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("replay"), BarColumn(), TaskProgressColumn(), TextColumn("{task.fields[rate]}"),
                   TextColumn("event {task.fields[event]}"), TimeRemainingColumn(), transient=False)
    task = bar.add_task("replay", total=1, rate="", event="-")
    t0 = time.perf_counter()
    first: list[int] = []

    def update(done: int, total: int, last_ns: int | None) -> None:
        if last_ns is not None and not first:
            first.append(last_ns)
        span = (last_ns - first[0]) / NS if last_ns is not None and first else 0.0
        wall = max(time.perf_counter() - t0, 1e-9)
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(last_ns / NS)) if last_ns else "-"
        bar.update(task, completed=done, total=max(total, 1), rate=f"{span / wall:,.0f}x real time", event=when)

    return bar, update


def split_rerun_words(words: list[str] | None, logs: list[str]) -> tuple[list[str] | None, list[str]]:
    """`--rerun` takes one to two words and is greedy: `--rerun spawn LOG.mcap` hands the log to
    it. Give back to the logs whatever its mode does not take (connect's URL is optional: a word
    ending in .mcap is a log)."""
    if not words:
        return words, logs
    mode, rest = words[0], list(words[1:])
    takes = {"spawn": 0, "off": 0, "save": 1}.get(mode)
    if takes is None and mode == "connect":
        takes = 1 if rest and not rest[0].endswith(".mcap") else 0
    if takes is None:
        return words, logs
    return [mode, *rest[:takes]], [*rest[takes:], *logs]


def run_replay(args) -> int:
    from moorwatch.service.pipeline.config import load_config
    from moorwatch.service.pipeline.sinks import McapSink

    args.rerun, args.logs = split_rerun_words(args.rerun, list(args.logs))
    if not args.logs:
        raise UsageError("replay: expected at least one LOG.mcap")
    files = [str(f) for f in args.logs]
    mapping = FieldMapping.parse(args.fields, args.time_unit) if (args.fields or args.topic) else None
    cfg = load_config(args.config) if args.config else None
    start, end = parse_time(args.start), parse_time(args.end)
    speed = None if args.speed == "max" else float(args.speed)
    if speed is not None and not speed > 0:
        raise UsageError(f"--speed {args.speed!r}: expected 'max' or a factor > 0")
    if args.publish:
        return _publish(files, args, mapping, start, end, speed)
    rec_cfg, models = (None, {}) if args.topic else recorded_config(files[0])
    if cfg is None and rec_cfg is not None:
        check_recorded_models(files[0], rec_cfg, models)  # before anything is written
    eff = cfg or rec_cfg
    sinks: list = []
    settings: dict = {}
    if eff is not None and (args.out or args.rerun):
        from moorwatch.replay.run import recorded_structures
        from moorwatch.service.pipeline.sites import site_settings

        cache = recorded_structures(files[0], eff, models) if cfg is None else {}
        settings = {sc.id: site_settings(sc, cache) for sc in eff.sites}
    if args.out:
        if eff is None:
            from moorwatch.service.pipeline.config import ServiceConfig, SiteConfig

            eff = ServiceConfig(sites=[SiteConfig(id=args.site[0] if args.site else "replay")])
        sinks.append(McapSink(args.out, metadata=replay_metadata(eff, models, files), log_time="event",
                              structures={s: st.structure for s, st in settings.items()},
                              background=out_in_child(files, speed)))
    if args.rerun:
        from moorwatch.service.pipeline.config import rerun_override
        from moorwatch.service.rerun_sink import RerunSink, open_recording

        ov = rerun_override(args.rerun)
        if ov["mode"] != "off":
            rec = open_recording("moorwatch-replay", ov["mode"], ov.get("url"), ov.get("path"))
            sinks.append(RerunSink(rec, settings, stream=ov["mode"] != "save"))
    bar, update = _progress_bar()
    try:
        with bar:
            res = replay(files, sinks, cfg, sites=args.site, start_ns=start, end_ns=end, speed=speed,
                         compare=args.compare, topic=args.topic, mapping=mapping, progress=update)
    except BaseException:
        for s in sinks:  # nothing written on failure
            if isinstance(s, McapSink):
                s.discard()
        raise
    _print_result(res, args.out)
    if args.compare and res.comparison and not res.comparison["reproduced"]:
        return 1
    return 0


def _print_result(res, out: str | None) -> None:
    span = res.event_span_s
    print(f"replayed {len(res.files)} file(s): {res.samples} samples over {span:.0f} s of event time in "
          f"{res.wall_s:.1f} s ({res.speed_factor:,.0f}x real time)")
    print(f"accepted {res.accepted}, rejected {sum(res.rejected.values())} {res.rejected or ''}; "
          f"{res.estimates} estimates, {res.loads} loads, {res.alerts} alert transitions")
    for f, why in res.truncated.items():
        print(f"{f}: the log was not finished (its writer died): read up to its last complete chunk ({why})")
    if res.comparison is not None:
        c = res.comparison
        verdict = ("identical to the recorded outputs" if c["identical"] else
                   "the recorded outputs within another CPU's rounding (docs/operations.md, \"Replay\"): largest "
                   f"relative difference {c['max_rel_diff']:.3g}" if c["reproduced"] else
                   "DIFFERENT from the recorded outputs")
        print(f"comparison: {verdict}: matched {c['matched']}, within rounding {c['close']}, mismatched "
              f"{c['mismatched']}, missing {c['missing']}, extra {c['extra']}")
        for ex in c["examples"]:
            print(f"  {ex}")
    if out:
        print(f"wrote {out}")


def _publish(files, args, mapping, start, end, speed) -> int:
    """Put the recorded samples back onto Zenoh as a live feed, at ``speed``."""
    from moorwatch.replay.front import in_range, iter_inputs
    from moorwatch.replay.reader import Scan
    from moorwatch.replay.run import Pacer
    from moorwatch.service.cli.signals import stop_on_signals
    from moorwatch.service.live import blocking_publisher, open_with_retry, zenoh_config

    stop = stop_on_signals() if threading.current_thread() is threading.main_thread() else threading.Event()
    session = open_with_retry(zenoh_config("client", args.endpoint or ["tcp/127.0.0.1:7447"],
                                           config_file=args.zenoh_config), stop)
    if session is None:
        return 0
    n = 0
    try:
        pubs: dict = {}
        scans: list[Scan] = []
        pacer = Pacer(speed)
        for item in iter_inputs([Path(f) for f in files], scans, args.topic, (args.site or [None])[0], mapping):
            if stop.is_set():
                break
            if not isinstance(item, WindInput) or (args.site and item.site not in args.site):
                continue
            samples = [s for s in item.samples if in_range(s.time_ns, start, end)]
            if not samples:
                continue
            pacer.due(item.recv_ns, stop.wait)
            if item.site not in pubs:
                pubs[item.site] = blocking_publisher(session, f"{args.prefix}/{item.site}/wind")
            body = {"v": 1, "samples": [s.model_dump(exclude_none=True) for s in samples]}
            pubs[item.site].put(json.dumps(body).encode())
            n += 1
        for p in pubs.values():
            p.undeclare()
    finally:
        session.close()
    print(f"published {n} messages to {args.prefix}/<site>/wind")
    return 0


def run_compare(args) -> int:
    from moorwatch.replay.report import compare_logs

    text, _ = compare_logs(args.a, args.b)
    print(text)
    return 0


def run_report(args) -> int:
    from moorwatch.replay.report import write_report

    out = write_report(args.log, args.out)
    print(f"wrote {out / 'report.html'} and its plots in {out}")
    return 0


def run_study(args) -> int:
    """``moorwatch study``: the logs replayed through a what-if configuration on a Dask cluster
    (a LocalCluster here by default), merged into one comparison (``study.txt``, ``study.json``)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from moorwatch.replay.study import plan, write_study
    from moorwatch.replay.study import run_study as run
    from moorwatch.service.pipeline.config import load_config

    if not args.logs:
        raise UsageError("study: expected at least one LOG.mcap")
    if args.workers < 0:
        raise UsageError(f"study --workers {args.workers}: expected 0 (one after another, here) or more")
    cfg = load_config(args.config) if args.config else None
    out = Path(args.out)
    tasks = plan(args.logs, out, args.split, cfg)
    where = args.scheduler or (f"a local Dask cluster of {args.workers} workers" if args.workers else "this process")
    print(f"study: {len(tasks)} replays of {len(args.logs)} log(s) on {where}", flush=True)
    bar = Progress(TextColumn("study"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[last]}"),
                   TimeElapsedColumn(), disable=not sys.stderr.isatty())
    tid = bar.add_task("study", total=len(tasks), last="")
    with bar:
        study, timing = run(tasks, cfg, workers=args.workers, scheduler=args.scheduler,
                            progress=lambda done, total, name: bar.update(tid, completed=done, last=name))
    files = write_study(study, timing, out)
    print((out / "study.txt").read_text(), end="")
    print(f"study: {len(tasks)} replays in {timing['wall_s']:.1f} s; wrote {', '.join(str(f) for f in files)} "
          f"and the what-if logs in {out}")
    return 0
