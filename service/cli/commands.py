"""The long-running commands: serve, router, simulate, demo, recover."""

from __future__ import annotations

import gc
import socket
import threading
import time
from pathlib import Path

from moorwatch.model.alerts import Conditions, cleared, fired
from moorwatch.model.timebase import NS
from moorwatch.replay.errors import LogError
from moorwatch.service.cli.signals import stop_on_signals
from moorwatch.service.live import build_service, open_session, open_with_retry, zenoh_config
from moorwatch.service.pipeline.config import ServiceConfig, SiteConfig, load_config
from moorwatch.service.pipeline.errors import ConfigError
from moorwatch.service.pipeline.sinks import AlertLogSink, McapSink, MemorySink


def log_metadata(cfg: ServiceConfig) -> dict[str, dict[str, str]]:
    """The MCAP metadata records of a run: ``configuration`` (the configuration as JSON) and
    ``models`` (each site's model file text by its ``model`` entry, '' for the embedded one), so
    that a replay reruns the same model even where the file is gone."""
    from moorwatch.service.pipeline.modelfile import model_text

    models = {sc.model or "": model_text(sc.model) for sc in cfg.sites}
    return {"configuration": {"json": cfg.model_dump_json()}, "models": models}


def instance_path(path: str, cfg: ServiceConfig) -> str:
    """``path`` as this instance writes it: in a fleet, with the instance's id before the suffix
    (``logs/moorwatch.mcap`` -> ``logs/moorwatch.<instance>.mcap``), so that instances sharing a
    configuration and a disk write files of their own."""
    if not cfg.fleet.enabled:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}.{cfg.fleet.instance_id()}{p.suffix}"))


def _sinks(cfg: ServiceConfig, settings: dict, extra: list | None = None) -> list:
    """The configured sinks; ``settings``: each site's SiteSettings (the Rerun view draws its rules)."""
    sinks: list = list(extra or [])
    if cfg.mcap.path:
        sinks.append(McapSink(instance_path(cfg.mcap.path, cfg), metadata=log_metadata(cfg),
                              rotate_bytes=int(cfg.mcap.rotate_mb * 1e6) if cfg.mcap.rotate_mb else None,
                              rotate_s=cfg.mcap.rotate_s, log_time=cfg.mcap.log_time,
                              structures={s: st.structure for s, st in settings.items()},
                              background=cfg.mcap.background))
    if cfg.rerun.mode != "off":
        from moorwatch.service.rerun_sink import RerunSink, open_recording

        rec = open_recording("moorwatch", cfg.rerun.mode, cfg.rerun.url,
                             instance_path(cfg.rerun.path or "moorwatch.rrd", cfg))
        sinks.append(RerunSink(rec, settings, stream=cfg.rerun.mode != "save"))
    return sinks


def _as_instance(cfg: ServiceConfig, instance: str | None, metrics_offset: int) -> ServiceConfig:
    """``cfg`` for fleet instance ``instance`` (None: as it is), its metrics port moved up by
    ``metrics_offset`` (instances on one host)."""
    from pydantic import ValidationError

    from moorwatch.service.pipeline.config import FleetConfig, MetricsConfig, explain

    if instance is None:
        return cfg
    try:
        fleet = FleetConfig(**{**cfg.fleet.model_dump(), "enabled": True, "instance": instance})
    except ValidationError as exc:
        raise ConfigError(f"--instance {instance!r}: {explain(exc, FleetConfig)}") from exc
    metrics = cfg.metrics
    if metrics.listen and metrics_offset:
        host, port = metrics.address()
        if port:
            metrics = MetricsConfig(listen=f"{host}:{port + metrics_offset}")
    return cfg.model_copy(update={"fleet": fleet, "metrics": metrics})


def serve(config_path: str | None, rerun: dict | None = None, instance: str | None = None,
          metrics_offset: int = 0) -> int:
    """The live service until a signal. The configuration, every site's model, limits and rules
    are checked before the router is dialled: a broken one is an error at once. ``instance``:
    run as that instance of a fleet (``[fleet]`` enabled with that id)."""
    from moorwatch.service.pipeline.sites import site_settings

    cfg = _as_instance(load_config(config_path, **({"rerun": rerun} if rerun else {})), instance, metrics_offset)
    cache: dict = {}
    settings = {sc.id: site_settings(sc, cache) for sc in cfg.sites}
    metrics_addr = cfg.metrics.address() if cfg.metrics.listen else None
    logs = _log_alerts()
    stop = stop_on_signals()
    z = cfg.zenoh
    lease = cfg.fleet.lease_s if cfg.fleet.enabled else None
    session = open_with_retry(zenoh_config(z.mode, z.endpoints, config_file=z.config_file, lease_s=lease), stop)
    if session is None:
        logs.close()
        return 0
    server = None
    try:
        extra: list = [AlertLogSink()]
        if cfg.alertmanager.url:
            from moorwatch.service.alertmanager import AlertmanagerSink

            extra.append(AlertmanagerSink(cfg.alertmanager.url, cfg.alertmanager.resend_s,
                                          cfg.alertmanager.timeout_s))
        holder: dict = {}
        if metrics_addr is not None:
            from moorwatch.service.metrics import MetricsServer, MetricsSink

            metrics = MetricsSink({sc.id: sc.window_s for sc in cfg.sites}, extra=lambda: _service_counts(holder))
            extra.append(metrics)
            server = MetricsServer(metrics, *metrics_addr)
        service = build_service(cfg, session, _sinks(cfg, settings, extra))
        holder["service"] = service
        # what exists now (modules, models, pipelines) lives as long as the process: out of the
        # garbage collector's full passes, which otherwise scan it all, 35 ms each at 200 sites,
        # in the middle of a burst (what is allocated later is still collected)
        gc.collect()
        gc.freeze()
        if cfg.fleet.enabled:
            print(f"moorwatch: instance {cfg.fleet.instance_id()} of the fleet on {z.prefix}/@fleet, sharing "
                  f"{len(cfg.sites)} sites with {cfg.fleet.replicas} holders each; Ctrl-C to stop", flush=True)
        else:
            print(f"moorwatch: serving {', '.join(s.id for s in cfg.sites)} on {z.prefix}/*/wind; Ctrl-C to stop",
                  flush=True)
        if cfg.alertmanager.url:
            print(f"moorwatch: alerts to the Alertmanager at {cfg.alertmanager.url}", flush=True)
        if server is not None:
            print(f"moorwatch: metrics at http://{metrics_addr[0]}:{server.port}/metrics and /healthz", flush=True)
        try:
            stop.wait()
        finally:
            service.close()
    finally:
        if server is not None:
            server.close()
        session.close()
        logs.close()
    return 0


def serve_workers(config_path: str | None, workers: int, rerun_words: list[str] | None = None,
                  base: str | None = None) -> int:
    """``serve --workers N``: N instances of a fleet on this host, each its own process (one core
    each), ids ``<base>-0`` .. ``<base>-N-1`` (base: ``[fleet] instance``, else the host name),
    metrics ports counted up from the configured one. An instance that dies is started again
    (after 1 s, then up to 30 s between tries); a signal stops them all."""
    import subprocess
    import sys

    cfg = load_config(config_path)  # checked here once: a broken file is an error before any start
    base = base or cfg.fleet.instance_id()
    stop = stop_on_signals()

    def start(i: int) -> subprocess.Popen:
        cmd = [sys.executable, "-m", "moorwatch.service.cli", "serve", "--instance", f"{base}-{i}",
               "--metrics-offset", str(i)]
        if config_path:
            cmd += ["--config", config_path]
        if rerun_words:
            cmd += ["--rerun", *rerun_words]
        return subprocess.Popen(cmd)

    procs = {i: start(i) for i in range(workers)}
    wait = dict.fromkeys(procs, 1.0)
    due: dict[int, float] = {}
    print(f"moorwatch: {workers} instances {base}-0..{workers - 1} started; Ctrl-C to stop", flush=True)
    try:
        while not stop.wait(0.2):
            for i, p in procs.items():
                if i in due:
                    if time.monotonic() >= due.pop(i):
                        procs[i] = start(i)
                    continue
                rc = p.poll()
                if rc is not None:
                    print(f"moorwatch: instance {base}-{i} exited ({rc}); starting it again in {wait[i]:.0f} s",
                          flush=True)
                    due[i] = time.monotonic() + wait[i]
                    wait[i] = min(30.0, wait[i] * 2)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    return 0


class _LogThread:
    """The service's log lines go to stderr from a thread of their own through a bounded queue:
    a stderr that nobody reads (a full pipe) never stalls the pipeline; lines beyond the queue
    are dropped and counted (:attr:`dropped`). The thread writes with ``os.write`` on fd 2 and
    holds no lock while it waits, so that a process whose stderr is stuck still exits (a
    logging handler blocked in its write would hold its lock, and logging's shutdown would wait
    for it forever)."""

    def __init__(self, size: int = 10_000):
        import logging
        import queue

        self.q: queue.Queue = queue.Queue(maxsize=size)
        self.dropped = 0
        self.fmt = logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s")
        outer = self

        class Handler(logging.Handler):
            def emit(self, record):
                try:
                    outer.q.put_nowait(outer.fmt.format(record) + "\n")  # formatted now, on this thread
                except queue.Full:
                    outer.dropped += 1

        self.handler = Handler()
        self.thread = threading.Thread(target=self._run, name="log", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        import os

        while True:
            line = self.q.get()
            if line is None:
                return
            data = line.encode(errors="replace")
            try:
                while data:
                    data = data[os.write(2, data):]
            except OSError:
                self.dropped += 1  # stderr closed: nothing to tell

    def close(self, timeout_s: float = 2.0) -> None:
        try:
            self.q.put(None, timeout=timeout_s)
        except Exception:  # noqa: BLE001 - a queue full of lines nobody reads: leave them
            return
        self.thread.join(timeout=timeout_s)


def _log_alerts() -> _LogThread:
    """Alert transitions as structured lines on stderr (logger ``moorwatch.alerts``, INFO; the
    service's other logs at WARNING), written by a :class:`_LogThread`."""
    import logging

    lt = _LogThread()
    root = logging.getLogger("moorwatch")
    root.setLevel(logging.WARNING)
    logging.getLogger("moorwatch.alerts").setLevel(logging.INFO)
    root.addHandler(lt.handler)
    root.propagate = False
    return lt


def _service_counts(holder: dict) -> dict[str, float]:
    svc = holder.get("service")
    if svc is None:
        return {}
    c = svc.monitor.counts
    return {"messages_received": c.received, "messages_dropped": c.dropped, "sink_errors": svc.monitor.sink_errors,
            "messages_missed": svc.missed}


def status(endpoints: list[str], prefix: str, timeout_s: float, as_json: bool, config_file: str | None = None) -> int:
    """Ask the services on ``prefix`` for their status (``<prefix>/status`` and every
    ``<prefix>/*/status``) and print it; exit code 1 when no service answered."""
    import json

    from rich.console import Console
    from rich.table import Table

    from moorwatch.service.live import get_replies

    with open_session("client", endpoints, config_file=config_file) as session:
        services = get_replies(session, f"{prefix}/status", timeout_s)
        sites = get_replies(session, f"{prefix}/*/status", timeout_s)
        fleet = get_replies(session, f"{prefix}/@fleet/*/status", timeout_s)
    if as_json:
        print(json.dumps({"services": services, "sites": sites, "instances": fleet}, indent=2))
        return 0 if services or fleet else 1
    console = Console()
    if fleet:
        _print_fleet(console, fleet)
    if not services:
        console.print(f"moorwatch: no service answered on {prefix}/status within {timeout_s:g} s "
                      f"(router {', '.join(endpoints)})")
        return 1
    for key, s in services.items():
        c = s.get("counts", {})
        rejected = sum(c.get("rejected", {}).values())
        console.print(f"[bold]{key}[/bold]: {s.get('health')}; received {c.get('received')}, accepted "
                      f"{c.get('accepted')}, dropped {c.get('dropped')}, rejected {rejected}, "
                      f"sink errors {c.get('sink_errors')}, missed {c.get('missed')}")
    t = Table("site", "health", "last sample (UTC)", "accepted", "firing", "not monitored for overload",
              *(["published by"] if fleet else []))
    now = time.time_ns()
    for key, s in sorted(sites.items()):
        last = s.get("last_sample_ns")
        when = "never" if last is None else f"{_utc(last)} ({(now - last) / NS:.0f} s ago)"
        firing = ", ".join(f"{f['condition'].split('/', 1)[-1]} ({f['severity']})" for f in s.get("firing", [])) \
            or "none"
        t.add_row(s.get("site", key), s.get("health", "?"), when, str(s.get("counts", {}).get("accepted", 0)), firing,
                  ", ".join(s.get("monitoring", {}).get("unmonitored", [])) or "-",
                  *([f"{s.get('instance', '?')} (of {', '.join(s.get('holders', []))})"] if fleet else []))
    console.print(t)
    return 0


def _print_fleet(console, fleet: dict[str, dict]) -> None:
    """The instances of a fleet: their roles, heartbeat, backlog and lag."""
    from rich.table import Table

    t = Table("instance", "up since (UTC)", "publishes", "replica of", "warming", "heartbeat", "backlog",
              "max lag s", "take-overs", "instances down", title="instances")
    now = time.time_ns()
    for _, v in sorted(fleet.items(), key=lambda kv: kv[1].get("instance", "")):
        roles = list((v.get("roles") or {}).values())
        beat = v.get("time_ns")
        t.add_row(v.get("instance", "?"), _utc(v["started_ns"]) if v.get("started_ns") else "?",
                  str(len(v.get("publishing", []))), str(roles.count("replica")), str(roles.count("warming")),
                  "starting" if v.get("starting") else (f"{(now - beat) / NS:.1f} s ago" if beat else "?"),
                  str(v.get("backlog", "?")), "-" if v.get("max_lag_s") is None else f"{v['max_lag_s']:.2f}",
                  str(v.get("takeovers", 0)), ", ".join(sorted(v.get("down") or {})) or "-")
    console.print(t)


def silence(endpoints: list[str], prefix: str, site: str, request: dict, timeout_s: float,
            config_file: str | None = None) -> int:
    """Send a silence request to the service running ``site`` (a query with the request on
    ``<prefix>/<site>/alerts``) and print its reply; exit code 0 when it was accepted."""
    import json

    with open_session("client", endpoints, config_file=config_file) as session:
        replies = list(session.get(f"{prefix}/{site}/alerts", payload=json.dumps(request).encode(),
                                   timeout=timeout_s))
    answers = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
    if not answers:
        print(f"moorwatch: no service running site {site!r} answered on {prefix}/{site}/alerts within "
              f"{timeout_s:g} s")
        return 1
    a = answers[0]
    if not a.get("accepted"):
        print(f"moorwatch: refused: {a.get('reason')}: {a.get('detail')}")
        return 1
    print(f"{a['action']} {a['id']} accepted: {a.get('detail', '')}")
    return 0


def _utc(time_ns: int) -> str:
    from datetime import UTC, datetime

    return datetime.fromtimestamp(time_ns / NS, tz=UTC).strftime("%Y-%m-%d %H:%M:%S")


def router(listen: list[str], config_file: str | None = None) -> int:
    """A Zenoh router until a signal: on ``listen``, or as ``config_file`` says (a json5 file)."""
    stop = stop_on_signals()
    with open_session("router", listen=listen, config_file=config_file):
        print(f"moorwatch router listening on {', '.join(listen)}; Ctrl-C to stop", flush=True)
        stop.wait()
    return 0


def simulate(site: str, scenario: str, rate_hz: float, speed: float | None, endpoints: list[str], prefix: str,
             seed: int, config_file: str | None = None) -> int:
    from moorwatch.model.synthesis import scenario_blocks
    from moorwatch.service.simulate import first_sample_ns, publish_blocks, scenario_by_name

    stop = stop_on_signals()
    sc = scenario_by_name(scenario)
    blocks = scenario_blocks(sc, rate_hz, seed, first_sample_ns(sc.duration_s, speed))
    session = open_with_retry(zenoh_config("client", endpoints, config_file=config_file), stop)
    if session is None:
        return 0
    try:
        print(f"moorwatch simulate: {sc.name} ({sc.duration_s:.0f} s of event time) to {prefix}/{site}/wind",
              flush=True)
        n = publish_blocks(session, f"{prefix}/{site}/wind", blocks, speed, stop)
        print(f"sent {n} blocks", flush=True)
    finally:
        session.close()
    return 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo(out_dir: str = "demo-output", speed: float = 25.0, seed: int = 7, live: bool = True) -> dict:
    """Router, simulator (the storm) and service in one process; MCAP and .rrd under out_dir."""
    from rich.console import Console
    from rich.live import Live

    from moorwatch.model.synthesis import scenario_blocks
    from moorwatch.service.pipeline.sites import site_settings
    from moorwatch.service.rerun_sink import RerunSink, open_recording
    from moorwatch.service.simulate import first_sample_ns, publish_blocks, scenario_by_name

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mcap_path, rrd_path = out / "moorwatch-demo.mcap", out / "moorwatch-demo.rrd"
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    site = "demo-site"
    cfg = load_config(None, sites=[SiteConfig(id=site, window_s=300.0)], zenoh={"endpoints": [endpoint]},
                      mcap={"path": str(mcap_path), "log_time": "event"},
                      rerun={"mode": "save", "path": str(rrd_path)})
    console = Console()
    storm = scenario_by_name("storm")
    memory = MemorySink()
    with open_session("router", listen=[endpoint]), open_session("client", [endpoint]) as svc_session, \
            open_session("client", [endpoint]) as sim_session:
        settings = site_settings(cfg.sites[0])
        rec = open_recording("moorwatch-demo", "save", path=str(rrd_path))
        sinks = [memory, McapSink(mcap_path, metadata=log_metadata(cfg), log_time=cfg.mcap.log_time,
                                 structures={site: settings.structure}),
                 RerunSink(rec, {site: settings}, stream=False)]
        service = build_service(cfg, svc_session, sinks)
        time.sleep(0.3)
        blocks = scenario_blocks(storm, 20.0, seed, first_sample_ns(storm.duration_s, speed))
        done = threading.Event()
        sender = threading.Thread(target=lambda: (publish_blocks(sim_session, f"moorwatch/{site}/wind", blocks,
                                                                 speed), done.set()), daemon=True)
        console.print(f"[bold]moorwatch demo[/bold]: the '{storm.name}' scenario, {storm.duration_s / 60:.0f} min "
                      f"of wind at {speed:g}x, router {endpoint}")
        sender.start()
        pipe = service.pipelines[site]
        if live and console.is_terminal:
            with Live(live_table(_rows(pipe, service)), console=console, refresh_per_second=4) as lv:
                while not done.wait(0.25):
                    lv.update(live_table(_rows(pipe, service)))
                service.wait_idle()
                lv.update(live_table(_rows(pipe, service)))
        else:  # not a terminal: a line every 10 s, never a redrawn frame
            last = 0.0
            while not done.wait(0.25):
                if time.monotonic() - last > 10:
                    print(live_line(_rows(pipe, service)), flush=True)
                    last = time.monotonic()
            service.wait_idle()
            print(live_line(_rows(pipe, service)), flush=True)
        time.sleep(0.5)
        service.close()
    summary = _summary(memory)
    still = ", ".join(f"{c.split('/', 1)[1]} ({sev})" for c, sev in summary["firing_at_end"]) or "none"
    console.print(f"alert conditions fired: {summary['fired']} ({summary['escalated']} reached critical), "
                  f"cleared: {summary['cleared']}; still firing at the end: {still}")
    for (comp, kind), p in sorted(summary["highest"].items()):
        console.print(f"  highest P({kind}) of {comp} within {cfg.sites[0].exposure_s:.0f} s: {p:.3g}")
    console.print(f"MCAP log: {mcap_path} (open it in Foxglove)")
    console.print(f"Rerun recording: {rrd_path} (view it with `.venv/bin/rerun {rrd_path}`)")
    console.print(f"Replay it through the same pipeline: `.venv/bin/moorwatch replay {mcap_path} --compare`; "
                  f"a report: `.venv/bin/moorwatch report {mcap_path}`")
    return summary


def _summary(mem: MemorySink) -> dict:
    """The demo's numbers: alert conditions (one per site/component/kind, at its highest severity:
    :class:`moorwatch.model.alerts.Conditions`) fired, reached critical, cleared and still firing."""
    cond = Conditions()
    for a in mem.alerts:
        cond.update(a.condition, a.severity, a.from_state, a.to_state)
    highest: dict[tuple[str, str], float] = {}
    for ld in mem.loads:
        for c in ld.components:
            for kind, p in (("overload", c.p_overload), ("slack", c.p_slack)):
                if p is not None:
                    highest[(c.component, kind)] = max(highest.get((c.component, kind), 0.0), p)
    return {"fired": cond.fired, "escalated": cond.escalated, "cleared": cond.cleared,
            "firing_at_end": cond.firing(),
            "alerts_fired": sum(1 for a in mem.alerts if fired(a.from_state, a.to_state)),
            "alerts_cleared": sum(1 for a in mem.alerts if cleared(a.from_state, a.to_state)),
            "highest": highest, "estimates": len(mem.estimates),
            "loads": len(mem.loads), "alerts": [a.model_dump() for a in mem.alerts]}


def live_rows(pipe, accepted: int, rejected: int) -> list[tuple[str, str]]:
    """What the demo's live view shows of a site's pipeline, as (label, value) rows: event time,
    wind, the highest probabilities with their components, the conditions firing (one per
    condition at its highest severity), the components outside the linear model, the counts."""
    e, ld = pipe.last_estimate, pipe.last_loads.message if pipe.last_loads is not None else None
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(e.time_ns / NS)) if e else "-"
    if e is not None and not e.sufficient:
        when += " (not enough data)"
    u = f"{e.mean_speed_m_s:.1f} m/s" if e and e.mean_speed_m_s else "-"
    ti = f"{e.turbulence_intensity:.3f}" if e and e.turbulence_intensity else "-"
    po = ps = "-"
    # the components whose rules are on (the spring line's slack rule is off by default: slack by design)
    watched = {(r.component, r.kind) for r in pipe.settings.rules if r.enabled}
    if ld:
        over = max((((c.p_overload or 0.0), c.component) for c in ld.components
                    if (c.component, "overload") in watched), default=None)
        slack = max((((c.p_slack_now or 0.0), c.component) for c in ld.components
                     if (c.component, "slack") in watched), default=None)
        po = "-" if over is None else f"{over[0]:.3g} ({over[1]})"
        ps = "-" if slack is None else f"{slack[0]:.3g} ({slack[1]})"
    conds = pipe.firing_conditions()
    firing = ", ".join(f"{c['condition'].split('/', 1)[-1]} ({c['severity']})" for c in conds) or "none"
    outside = ", ".join(c.component for c in ld.components if not c.linear_valid) if ld else ""
    return [("event time", when), ("mean wind U", u), ("turbulence intensity", ti),
            ("highest P(overload) within the exposure", po), ("highest P(slack) now", ps),
            (f"alerts firing ({len(conds)})", firing), ("outside the linear model", outside or "none"),
            ("samples accepted / inputs rejected", f"{accepted} / {rejected}")]


def live_table(rows: list[tuple[str, str]]):
    """The rows as a two-column table: fits 80 columns, long values wrap instead of being cut."""
    from rich.table import Table

    t = Table(title="moorwatch: live", show_header=False, expand=False)
    t.add_column("", style="bold", no_wrap=True)
    t.add_column("", overflow="fold")
    for k, v in rows:
        t.add_row(k, v)
    return t


def live_line(rows: list[tuple[str, str]]) -> str:
    """The rows as one line of text (a log or a pipe gets lines, not redrawn frames)."""
    return "; ".join(f"{k}: {v}" for k, v in rows)


def _rows(pipe, service) -> list[tuple[str, str]]:
    return live_rows(pipe, service.monitor.counts.accepted, sum(service.monitor.rejections.values()))


def recover(path: str, out: str | None) -> tuple[int, Path]:
    """Copy every readable record of an MCAP file whose writer died, or whose disk filled up,
    into a new, finished file: up to a cut-off tail, past a corrupt chunk. The copy is written
    beside its destination and moved there only when complete, so a failure (the source is not
    MCAP, say: :class:`moorwatch.replay.errors.LogError`) leaves no file."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    from moorwatch.replay.reader import Scan

    src = Path(path)
    if not src.is_file():
        raise LogError(f"log {str(src)!r} does not exist")
    dst = Path(out) if out else src.with_name(src.stem + ".recovered" + src.suffix)
    part = dst.with_name(dst.name + ".partial")
    n = 0
    try:
        with open(part, "wb") as g:
            w = Writer(g, compression=CompressionType.ZSTD)
            w.start(profile="", library="moorwatch recover")
            schema_map: dict[int, int] = {}
            channel_map: dict[int, int] = {}
            for rec in Scan(src).records():
                if isinstance(rec, Schema):
                    schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    channel_map[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                             schema_map.get(rec.schema_id, 0), rec.metadata)
                elif isinstance(rec, Message) and rec.channel_id in channel_map:
                    w.add_message(channel_map[rec.channel_id], rec.log_time, rec.data, rec.publish_time,
                                  rec.sequence)
                    n += 1
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, rec.metadata)
            w.finish()
        part.replace(dst)
    finally:
        part.unlink(missing_ok=True)
    return n, dst


__all__ = ["ServiceConfig", "demo", "recover", "router", "serve", "simulate"]
