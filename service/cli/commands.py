"""The long-running commands: serve, router, simulate, demo, recover."""

from __future__ import annotations

import gc
import socket
import threading
import time
from pathlib import Path

from moorwatch.model.alerts import cleared, fired
from moorwatch.model.timebase import NS
from moorwatch.replay.errors import LogError
from moorwatch.service.cli.signals import stop_on_signals
from moorwatch.service.live import build_service, open_session, open_with_retry, zenoh_config
from moorwatch.service.pipeline.config import ServiceConfig, SiteConfig, load_config
from moorwatch.service.pipeline.sinks import McapSink, MemorySink


def log_metadata(cfg: ServiceConfig) -> dict[str, dict[str, str]]:
    """The MCAP metadata records of a run: ``configuration`` (the configuration as JSON) and
    ``models`` (each site's model file text by its ``model`` entry, '' for the embedded one), so
    that a replay reruns the same model even where the file is gone."""
    from moorwatch.service.pipeline.modelfile import model_text

    models = {sc.model or "": model_text(sc.model) for sc in cfg.sites}
    return {"configuration": {"json": cfg.model_dump_json()}, "models": models}


def _sinks(cfg: ServiceConfig, structures: dict, extra: list | None = None) -> list:
    sinks: list = list(extra or [])
    if cfg.mcap.path:
        sinks.append(McapSink(cfg.mcap.path, metadata=log_metadata(cfg),
                              rotate_bytes=int(cfg.mcap.rotate_mb * 1e6) if cfg.mcap.rotate_mb else None,
                              rotate_s=cfg.mcap.rotate_s))
    if cfg.rerun.mode != "off":
        from moorwatch.service.rerun_sink import RerunSink, open_recording

        rec = open_recording("moorwatch", cfg.rerun.mode, cfg.rerun.url, cfg.rerun.path or "moorwatch.rrd")
        sinks.append(RerunSink(rec, structures))
    return sinks


def serve(config_path: str | None, rerun: dict | None = None) -> int:
    cfg = load_config(config_path, **({"rerun": rerun} if rerun else {}))
    stop = stop_on_signals()
    z = cfg.zenoh
    session = open_with_retry(zenoh_config(z.mode, z.endpoints, config_file=z.config_file), stop)
    if session is None:
        return 0
    try:
        from moorwatch.service.pipeline.sites import site_settings

        structures = {sc.id: site_settings(sc).structure for sc in cfg.sites}
        service = build_service(cfg, session, _sinks(cfg, structures))
        # what exists now (modules, models, pipelines) lives as long as the process: out of the
        # garbage collector's full passes, which otherwise scan it all, 35 ms each at 200 sites,
        # in the middle of a burst (what is allocated later is still collected)
        gc.collect()
        gc.freeze()
        print(f"moorwatch: serving {', '.join(s.id for s in cfg.sites)} on {z.prefix}/*/wind; Ctrl-C to stop",
              flush=True)
        try:
            stop.wait()
        finally:
            service.close()
    finally:
        session.close()
    return 0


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
                      mcap={"path": str(mcap_path)}, rerun={"mode": "save", "path": str(rrd_path)})
    console = Console()
    storm = scenario_by_name("storm")
    memory = MemorySink()
    with open_session("router", listen=[endpoint]), open_session("client", [endpoint]) as svc_session, \
            open_session("client", [endpoint]) as sim_session:
        settings = site_settings(cfg.sites[0])
        rec = open_recording("moorwatch-demo", "save", path=str(rrd_path))
        sinks = [memory, McapSink(mcap_path, metadata=log_metadata(cfg)),
                 RerunSink(rec, {site: settings.structure})]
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
            with Live(_table(pipe, service), console=console, refresh_per_second=4) as lv:
                while not done.wait(0.25):
                    lv.update(_table(pipe, service))
                service.wait_idle()
                lv.update(_table(pipe, service))
        else:
            last = 0.0
            while not done.wait(0.25):
                if time.monotonic() - last > 10:
                    console.print(_table(pipe, service))
                    last = time.monotonic()
            service.wait_idle()
            console.print(_table(pipe, service))
        time.sleep(0.5)
        service.close()
    summary = _summary(memory)
    console.print(f"alerts fired: {summary['fired']}, cleared: {summary['cleared']}")
    for (comp, kind), p in sorted(summary["highest"].items()):
        console.print(f"  highest P({kind}) of {comp} within {cfg.sites[0].exposure_s:.0f} s: {p:.3g}")
    console.print(f"MCAP log: {mcap_path} (open it in Foxglove)")
    console.print(f"Rerun recording: {rrd_path} (view it with `.venv/bin/rerun {rrd_path}`)")
    console.print(f"Replay it through the same pipeline: `.venv/bin/moorwatch replay {mcap_path} --compare`; "
                  f"a report: `.venv/bin/moorwatch report {mcap_path}`")
    return summary


def _summary(mem: MemorySink) -> dict:
    n_fired = sum(1 for a in mem.alerts if fired(a.from_state, a.to_state))
    n_cleared = sum(1 for a in mem.alerts if cleared(a.from_state, a.to_state))
    highest: dict[tuple[str, str], float] = {}
    for ld in mem.loads:
        for c in ld.components:
            for kind, p in (("overload", c.p_overload), ("slack", c.p_slack)):
                if p is not None:
                    highest[(c.component, kind)] = max(highest.get((c.component, kind), 0.0), p)
    return {"fired": n_fired, "cleared": n_cleared, "highest": highest, "estimates": len(mem.estimates),
            "loads": len(mem.loads), "alerts": [a.model_dump() for a in mem.alerts]}


def _table(pipe, service):
    from rich.table import Table

    t = Table(title="moorwatch: live", expand=False)
    for col in ("event time (UTC)", "U m/s", "TI", "top P(overload)", "top P(slack)", "firing", "samples", "rejected"):
        t.add_column(col, justify="right")
    e, ld = pipe.last_estimate, pipe.last_loads
    when = time.strftime("%H:%M:%S", time.gmtime(e.time_ns / NS)) if e else "-"
    u = f"{e.mean_speed_m_s:.1f}" if e and e.mean_speed_m_s else "-"
    ti = f"{e.turbulence_intensity:.3f}" if e and e.turbulence_intensity else "-"
    po = ps = "-"
    if ld:
        over = max(((c.p_overload or 0.0), c.component) for c in ld.components)
        slack = max(((c.p_slack or 0.0), c.component) for c in ld.components)
        po, ps = f"{over[0]:.3g} {over[1]}", f"{slack[0]:.3g} {slack[1]}"
    firing = sum(1 for s in pipe.bank.states if s.state in ("firing", "recovering"))
    nodata = " (no data)" if e is not None and not e.sufficient else ""
    t.add_row(when + nodata, u, ti, po, ps, str(firing), str(service.monitor.counts.accepted),
              str(sum(service.monitor.rejections.values())))
    return t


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
