"""The Rerun dashboard: time series of the wind, loads and probabilities, alerts, the model in 3D.

Everything goes to an explicit ``rerun.RecordingStream`` (never the global one), on the
timeline ``event_time`` (the samples' own time). Entities per site: ``/<site>/wind/*`` (U, TI,
sigmas), ``/<site>/rms/<component>``, ``/<site>/probability/{overload,slack}/<component>``,
``/<site>/linear_valid/<component>`` (1 while the linear model holds, 0 where a line goes slack),
``/<site>/alerts`` (text log) and ``/<site>/model`` (the structure from its model file).
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from moorwatch.model.assembly import Structure
from moorwatch.model.timebase import NS
from moorwatch.service.pipeline.events import Events


def open_recording(app_id: str, mode: str, url: str | None = None, path: str | None = None) -> rr.RecordingStream:
    """A recording of its own (never the global one) sent the way the configuration says:
    ``mode`` 'spawn' (a local viewer), 'connect' (a viewer at ``url``, Rerun's default when
    None) or 'save' (an .rrd file at ``path``)."""
    rec = rr.RecordingStream(app_id)
    if mode == "spawn":
        rec.spawn()
    elif mode == "connect":
        rec.connect_grpc(url) if url else rec.connect_grpc()
    elif mode == "save":
        rec.save(path or f"{app_id}.rrd")
    else:
        raise ValueError(f"rerun mode {mode!r}: expected spawn, connect or save")  # the configuration checked it
    return rec


def blueprint(sites: list[str]) -> rrb.Blueprint:
    tabs = []
    for s in sites:
        tabs.append(rrb.Horizontal(
            rrb.Vertical(rrb.TimeSeriesView(origin=f"/{s}/wind", name=f"{s}: wind"),
                         rrb.TimeSeriesView(origin=f"/{s}/probability", name=f"{s}: probabilities"),
                         rrb.TimeSeriesView(origin=f"/{s}/rms", name=f"{s}: load RMS"),
                         rrb.TimeSeriesView(origin=f"/{s}/linear_valid",
                                            name=f"{s}: linear model valid (1 yes, 0 slack)")),
            rrb.Vertical(rrb.Spatial3DView(origin=f"/{s}/model", name=f"{s}: model"),
                         rrb.TextLogView(origin=f"/{s}/alerts", name=f"{s}: alerts")),
            name=s))
    return rrb.Blueprint(rrb.Tabs(*tabs))


def model_strips(structure: Structure) -> list[np.ndarray]:
    """Line segments of every beam, truss and rigid link, paper frame (m), Z down."""
    spec = structure.spec
    pos = spec.node_positions()
    segs = [b.nodes for b in spec.beams] + [t.nodes for t in spec.trusses]
    for rb in spec.rigid_bodies:
        segs += [(rb.master, s) for s in rb.slaves]
    return [np.array([pos[a], pos[b]]) for a, b in segs]


def hull_outline(structure: Structure, n: int = 48) -> list[np.ndarray]:
    d = structure.spec.display
    if d is None:
        return []
    nose = np.array(structure.spec.node_positions()[d.hull_nose])
    a, r = d.hull_length_m / 2, d.hull_diameter_m / 2
    t = np.linspace(0, np.pi, n)
    x = nose[0] + a * (1 - np.cos(t))
    rad = r * np.sin(t)
    rings = [np.column_stack([x, rad * np.cos(phi), rad * np.sin(phi)]) for phi in np.linspace(0, 2 * np.pi, 9)[:-1]]
    return rings


class RerunSink:
    """The dashboard. Time series are buffered and sent as columns on :meth:`flush` (the live
    service flushes every second) or every ``max_rows`` values; alerts and rejections go at once."""

    def __init__(self, rec: rr.RecordingStream, structures: dict[str, Structure], max_rows: int = 20_000):
        self.rec = rec
        self.max_rows = max_rows
        self._cols: dict[str, tuple[list[int], list[float]]] = {}
        self._rows = 0
        rec.send_blueprint(blueprint(sorted(structures)))
        for site, st in structures.items():
            rec.log(f"/{site}/model/structure", rr.LineStrips3D(model_strips(st), colors=[[80, 160, 255]]), static=True)
            outline = hull_outline(st)
            if outline:
                rec.log(f"/{site}/model/hull", rr.LineStrips3D(outline, colors=[[200, 200, 200]]), static=True)

    def samples(self, site, samples, recv_ns) -> None:
        pass  # raw samples stay in the MCAP log

    def rejected(self, site, reason, detail, time_ns, payload, recv_ns, position=None, count=1) -> None:
        self.rec.set_time("event_time", timestamp=(time_ns or recv_ns) / NS)
        self.rec.log(f"/{site}/rejected", rr.TextLog(f"{reason}: {detail}", level=rr.TextLogLevel.DEBUG))

    def _scalar(self, entity: str, time_ns: int, value: float) -> None:
        col = self._cols.get(entity)
        if col is None:
            col = self._cols[entity] = ([], [])
        col[0].append(time_ns)
        col[1].append(value)
        self._rows += 1

    def events(self, site: str, ev: Events, recv_ns: int) -> None:
        rec = self.rec
        for e in ev.estimates:
            for name, val in (("U_m_s", e.mean_speed_m_s), ("TI", e.turbulence_intensity),
                              ("sigma_u_m_s", e.sigma_u_m_s), ("sigma_v_m_s", e.sigma_v_m_s),
                              ("sigma_w_m_s", e.sigma_w_m_s), ("availability", e.availability)):
                if val is not None:
                    self._scalar(f"/{site}/wind/{name}", e.time_ns, val)
        for ld in ev.loads:
            for c in ld.components:
                self._scalar(f"/{site}/rms/{c.component}", ld.time_ns, c.rms)
                self._scalar(f"/{site}/linear_valid/{c.component}", ld.time_ns, float(c.linear_valid))
                if c.p_overload is not None:
                    self._scalar(f"/{site}/probability/overload/{c.component}", ld.time_ns, c.p_overload)
                if c.p_slack is not None:
                    self._scalar(f"/{site}/probability/slack/{c.component}", ld.time_ns, c.p_slack)
        for a in ev.alerts:
            rec.set_time("event_time", timestamp=a.time_ns / NS)
            level = rr.TextLogLevel.ERROR if (a.to_state == "firing" and a.severity == "critical") else (
                rr.TextLogLevel.WARN if a.to_state in ("firing", "no_data") else rr.TextLogLevel.INFO)
            marks = "".join(f" [{m}]" for m, on in (("inhibited by critical", a.inhibited), ("silenced", a.silenced),
                                                    (f"acknowledged by {a.acknowledged_by}", a.acknowledged_by))
                            if on)
            rec.log(f"/{site}/alerts", rr.TextLog(f"{a.identity}: {a.from_state} -> {a.to_state}{marks}: "
                                                  f"{a.summary or a.probability}", level=level))
        if self._rows >= self.max_rows:
            self._send()

    def _send(self) -> None:
        """The buffered time series as columns: one send_columns per entity (hundreds of times
        faster than a log call per row, which cost a replay 1.5 ms per update)."""
        for entity, (times, values) in self._cols.items():
            if times:
                self.rec.send_columns(entity, indexes=[rr.TimeColumn("event_time", timestamp=np.array(times) / NS)],
                                      columns=rr.Scalars.columns(scalars=np.array(values, float)))
        self._cols.clear()
        self._rows = 0

    def flush(self) -> None:
        self._send()
        self.rec.flush()

    def close(self) -> None:
        """Flush and end the sinks, so that a saved .rrd gets its footer."""
        self._send()
        self.rec.flush()
        self.rec.disconnect()
