"""The Rerun dashboard: time series of the wind, loads and probabilities, alerts and rejections,
and the model in 3D coloured by its load and alert state.

Everything goes to an explicit ``rerun.RecordingStream`` (never the global one), on the
timeline ``event_time`` (the samples' own time). Entities per site, one view per unit:

- ``/<site>/wind/speed/{U,sigma_u,sigma_v,sigma_w}`` (m/s) and
  ``/<site>/wind/ratio/{TI,availability}`` (dimensionless);
- ``/<site>/probability/<kind>/<component>``: log10 of the probability the component's alert
  rule reads (its basis: within the exposure or now), floored at -12, with
  ``/<site>/probability/<kind>/threshold/<severity>_<value>`` the rules' thresholds as lines;
- ``/<site>/rms/N/<component>`` and ``/<site>/rms/N_m/<component>``: load RMS by unit;
- ``/<site>/linear_valid/<component>``: 1 while the linear model holds, 0 where a line is slack;
- ``/<site>/alerts`` and ``/<site>/rejected``: text logs;
- ``/<site>/model``: the structure in the paper's frame (X aft, Z down: ``ViewCoordinates``
  RIGHT_HAND_Z_DOWN, so the mast stands below the hull as built), the hull, and
  ``/<site>/model/state/<element>`` each monitored element coloured by its state
  (:mod:`moorwatch.service.pipeline.scene`).
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from moorwatch.model.timebase import NS
from moorwatch.service.pipeline.events import Events
from moorwatch.service.pipeline.scene import HULL_RGB, STATE_RGB, SceneState, element_segments, hull_outline
from moorwatch.service.pipeline.site import SiteSettings

LOG10_FLOOR = -12.0
#: distinct colours for components (ColorBrewer's Dark2 and Set1, colour-blind-aware first)
PALETTE = [(27, 158, 119), (217, 95, 2), (117, 112, 179), (231, 41, 138), (102, 166, 30), (230, 171, 2),
           (166, 118, 29), (55, 126, 184), (228, 26, 28), (77, 77, 77), (152, 78, 163), (255, 127, 0)]
SEVERITY_RGB = {"warning": STATE_RGB["warning"], "critical": STATE_RGB["critical"]}
WIND_SERIES = {"U_m_s": ("U mean speed (m/s)", (20, 20, 20), "speed"),
               "sigma_u_m_s": ("sigma_u (m/s)", (27, 120, 55), "speed"),
               "sigma_v_m_s": ("sigma_v (m/s)", (118, 42, 131), "speed"),
               "sigma_w_m_s": ("sigma_w (m/s)", (224, 130, 20), "speed"),
               "TI": ("turbulence intensity (-)", (33, 102, 172), "ratio"),
               "availability": ("availability (-)", (120, 120, 120), "ratio")}
#: the views' default time range: the hour before the time cursor (the data shown and the axis)
_HOUR = (rrb.TimeRangeBoundary.cursor_relative(seconds=-3600.0), rrb.TimeRangeBoundary.cursor_relative(seconds=0.0))
RECENT = rrb.VisibleTimeRange("event_time", start=_HOUR[0], end=_HOUR[1])


def _series_view(origin: str, name: str, **kw) -> rrb.TimeSeriesView:
    """A time series view of the last hour, its legend in a corner out of the way."""
    return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=RECENT,
                              axis_x=rrb.TimeAxis(view_range=rrb.TimeRange(start=_HOUR[0], end=_HOUR[1])),
                              plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop), **kw)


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


def _unit_dir(unit: str) -> str:
    return unit.replace(" ", "_")


def blueprint(sites: dict[str, SiteSettings]) -> rrb.Blueprint:
    """One tab per site: wind (m/s), turbulence intensity and availability, log10 of the
    overload and slack probabilities with their thresholds, load RMS by unit, the 3D model and
    the alert and rejection logs."""
    tabs = []
    p_axis = rrb.ScalarAxis(range=(-8.0, 0.2), zoom_lock=False)
    for s, st in sites.items():
        units = sorted(set(st.structure.output_units))
        basis = {r.kind: r.basis for r in st.rules if r.enabled}
        rms = [_series_view(f"/{s}/rms/{_unit_dir(u)}", f"{s}: load RMS ({u})") for u in units]
        probs = [_series_view(
            f"/{s}/probability/{k}",
            f"{s}: log10 P({k}) {'within the exposure' if basis.get(k, 'exposure') == 'exposure' else 'now'}",
            axis_y=p_axis) for k in ("overload", "slack")]
        tabs.append(rrb.Horizontal(
            rrb.Vertical(_series_view(f"/{s}/wind/speed", f"{s}: wind (m/s)"),
                         _series_view(f"/{s}/wind/ratio", f"{s}: TI and availability (-)",
                                      axis_y=rrb.ScalarAxis(range=(0.0, 1.05))),
                         *probs, *rms),
            rrb.Vertical(rrb.Spatial3DView(origin=f"/{s}/model", name=f"{s}: model (green normal, purple slack, "
                                           "orange warning, red critical)"),
                         rrb.TextLogView(origin=f"/{s}/alerts", name=f"{s}: alerts"),
                         rrb.TextLogView(origin=f"/{s}/rejected", name=f"{s}: rejected inputs"),
                         row_shares=[3, 2, 1]),
            column_shares=[3, 2], name=s))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=True)


class RerunSink:
    """The dashboard. ``sites``: each site's settings (its structure and its alert rules).
    Time series and text logs are buffered and sent as columns, one chunk per entity: on
    :meth:`flush` (the live service flushes every second) when ``stream`` (a live viewer), else
    (a saved .rrd) only every ``max_rows`` values and on :meth:`close`, so that a saved file
    holds a few chunks per entity instead of one per second."""

    wants_samples = False  # raw samples stay in the MCAP log

    def __init__(self, rec: rr.RecordingStream, sites: dict[str, SiteSettings], max_rows: int = 200_000,
                 stream: bool = True):
        self.rec = rec
        self.max_rows = max_rows
        self.stream = stream
        self._cols: dict[str, tuple[list[int], list[float]]] = {}
        self._texts: dict[str, tuple[list[int], list[str], list[str]]] = {}
        self._rows = 0
        self._scene = {s: SceneState.of(st.structure) for s, st in sites.items()}
        self._segments = {s: element_segments(st.structure) for s, st in sites.items()}
        self._rules = {s: {(r.component, r.kind): r for r in st.rules if r.enabled} for s, st in sites.items()}
        self._units = {s: dict(zip(st.structure.output_names, st.structure.output_units, strict=True))
                       for s, st in sites.items()}
        #: each site's distinct (kind, severity, threshold) lines, drawn at every loads update
        self._lines = {s: sorted({(r.kind, sev, v) for r in self._rules[s].values()
                                  for sev, v in (("warning", r.warning), ("critical", r.critical))})
                       for s in sites}
        rec.send_blueprint(blueprint(sites))
        for site, st in sites.items():
            self._static_styles(site, st)
            rec.log(f"/{site}/model", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
            segs = self._segments[site]
            rec.log(f"/{site}/model/structure", rr.LineStrips3D([x for v in segs.values() for x in v],
                                                                 colors=[STATE_RGB["structure"]], radii=0.08),
                    static=True)
            outline = hull_outline(st.structure)
            if outline:
                rec.log(f"/{site}/model/hull", rr.LineStrips3D(outline, colors=[HULL_RGB], radii=0.04), static=True)

    def _static_styles(self, site: str, st: SiteSettings) -> None:
        """Names, colours and widths of every series (static, once)."""
        rec = self.rec
        for name, (label, rgb, group) in WIND_SERIES.items():
            rec.log(f"/{site}/wind/{group}/{name}", rr.SeriesLines(names=label, colors=[rgb], widths=1.5), static=True)
        for i, (comp, unit) in enumerate(zip(st.structure.output_names, st.structure.output_units, strict=True)):
            rgb = PALETTE[i % len(PALETTE)]
            rec.log(f"/{site}/rms/{_unit_dir(unit)}/{comp}", rr.SeriesLines(names=comp, colors=[rgb], widths=1.5),
                    static=True)
            rec.log(f"/{site}/linear_valid/{comp}", rr.SeriesLines(names=comp, colors=[rgb]), static=True)
            for kind in ("overload", "slack"):
                if (comp, kind) in self._rules[site]:
                    rec.log(f"/{site}/probability/{kind}/{comp}", rr.SeriesLines(names=comp, colors=[rgb], widths=1.5),
                            static=True)
        for (kind, sev, value) in self._lines[site]:
            rec.log(self._threshold_entity(site, kind, sev, value),
                    rr.SeriesLines(names=f"{sev} {value:g}", colors=[SEVERITY_RGB[sev]], widths=1.0), static=True)

    @staticmethod
    def _threshold_entity(site: str, kind: str, sev: str, value: float) -> str:
        return f"/{site}/probability/{kind}/threshold/{sev}_{value:g}".replace(".", "_")

    def samples(self, site, samples, recv_ns) -> None:
        pass  # raw samples stay in the MCAP log

    def _text(self, entity: str, time_ns: int, text: str, level: str) -> None:
        col = self._texts.get(entity)
        if col is None:
            col = self._texts[entity] = ([], [], [])
        col[0].append(time_ns)
        col[1].append(text)
        col[2].append(level)
        self._rows += 1

    def rejected(self, site, reason, detail, time_ns, payload, recv_ns, position=None, count=1) -> None:
        more = f" ({count} rejections)" if count != 1 else ""
        self._text(f"/{site}/rejected", time_ns or recv_ns, f"{reason}: {detail}{more}", rr.TextLogLevel.DEBUG)

    def _scalar(self, entity: str, time_ns: int, value: float) -> None:
        col = self._cols.get(entity)
        if col is None:
            col = self._cols[entity] = ([], [])
        col[0].append(time_ns)
        col[1].append(value)
        self._rows += 1

    def events(self, site: str, ev: Events, recv_ns: int) -> None:
        for e in ev.estimates:
            for name, val in (("U_m_s", e.mean_speed_m_s), ("TI", e.turbulence_intensity),
                              ("sigma_u_m_s", e.sigma_u_m_s), ("sigma_v_m_s", e.sigma_v_m_s),
                              ("sigma_w_m_s", e.sigma_w_m_s), ("availability", e.availability)):
                if val is not None:
                    self._scalar(f"/{site}/wind/{WIND_SERIES[name][2]}/{name}", e.time_ns, val)
        rules = self._rules.get(site, {})
        units = self._units.get(site, {})
        thresholds = self._lines.get(site, [])
        for ld in (r.message for r in ev.loads):
            for c in ld.components:
                self._scalar(f"/{site}/rms/{_unit_dir(units.get(c.component, c.unit))}/{c.component}", ld.time_ns,
                             c.rms)
                self._scalar(f"/{site}/linear_valid/{c.component}", ld.time_ns, float(c.linear_valid))
                for kind in ("overload", "slack"):
                    r = rules.get((c.component, kind))
                    if r is None:
                        continue
                    p = getattr(c, f"p_{kind}" if r.basis == "exposure" else f"p_{kind}_now")
                    if p is not None:
                        self._scalar(f"/{site}/probability/{kind}/{c.component}", ld.time_ns,
                                     max(math.log10(p), LOG10_FLOOR) if p > 0 else LOG10_FLOOR)
            for kind, sev, value in thresholds:
                self._scalar(self._threshold_entity(site, kind, sev, value), ld.time_ns, math.log10(value))
        for a in ev.alerts:
            level = rr.TextLogLevel.ERROR if (a.to_state == "firing" and a.severity == "critical") else (
                rr.TextLogLevel.WARN if a.to_state in ("firing", "no_data") else rr.TextLogLevel.INFO)
            marks = "".join(f" [{m}]" for m, on in (("inhibited by critical", a.inhibited), ("silenced", a.silenced),
                                                    (f"acknowledged by {a.acknowledged_by}", a.acknowledged_by))
                            if on)
            self._text(f"/{site}/alerts", a.time_ns, f"{a.identity}: {a.from_state} -> {a.to_state}{marks}: "
                                                     f"{a.summary or a.probability}", level)
        scene = self._scene.get(site)
        if scene is not None and (ev.alerts or ev.loads):
            changed = scene.update(ev)
            if changed:
                t = (ev.loads[-1].time_ns if ev.loads else ev.alerts[-1].time_ns)
                self.rec.set_time("event_time", timestamp=t / NS)
                for el, state in changed.items():
                    self.rec.log(f"/{site}/model/state/{el}",
                                 rr.LineStrips3D(self._segments[site][el], colors=[STATE_RGB[state]], radii=0.25,
                                                 labels=[f"{el}: {state}"], show_labels=state != "normal"))
        if self._rows >= self.max_rows:
            self._send()

    def _send(self) -> None:
        """The buffered series and logs as columns: one send_columns per entity (hundreds of
        times faster than a log call per row, which cost a replay 1.5 ms per update)."""
        for entity, (times, values) in self._cols.items():
            if times:
                self.rec.send_columns(entity, indexes=[rr.TimeColumn("event_time", timestamp=np.array(times) / NS)],
                                      columns=rr.Scalars.columns(scalars=np.array(values, float)))
        for entity, (times, texts, levels) in self._texts.items():
            if times:
                self.rec.send_columns(entity, indexes=[rr.TimeColumn("event_time", timestamp=np.array(times) / NS)],
                                      columns=rr.TextLog.columns(text=texts, level=levels))
        self._cols.clear()
        self._texts.clear()
        self._rows = 0

    def flush(self) -> None:
        if self.stream:
            self._send()
        self.rec.flush()

    def close(self) -> None:
        """Flush and end the sinks, so that a saved .rrd gets its footer."""
        self._send()
        self.rec.flush()
        self.rec.disconnect()
