"""Metrics and health for the service: a Prometheus ``/metrics`` endpoint (prometheus-client) and
``/healthz``, served on one loopback (or configured) address by a thread of their own.

:class:`MetricsSink` is a sink like the others: it turns what the pipeline writes into
per-site gauges (the wind, the turbulence, each load's RMS, each probability and its band's
upper end, whether the linear model holds, each alert's state) and counters (samples accepted,
inputs rejected by reason, alert transitions). What only the service knows (messages received,
dropped, sink errors) is read from it at each scrape (``extra``).

``/healthz`` answers 200 while every configured site has had an estimate within its window
(event time reaches the service as wall-clock arrivals: the check is on the wall clock of the
last estimate) and 503 naming the sites that have not; a site gets one window from the start.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, Counter, Gauge, make_wsgi_app
from prometheus_client.core import CounterMetricFamily
from prometheus_client.registry import Collector

#: alert states as numbers (moorwatch_alert_state)
STATE_CODES = {"normal": 0, "pending": 1, "firing": 2, "recovering": 3, "no_data": -1}


class _Extra(Collector):
    def __init__(self, read: Callable[[], dict[str, float]]):
        self.read = read

    def collect(self):
        for name, value in self.read().items():
            fam = CounterMetricFamily(f"moorwatch_{name}", f"moorwatch service: {name.replace('_', ' ')}")
            fam.add_metric([], value)
            yield fam


class MetricsSink:
    """Prometheus metrics of every site (see the module docstring). ``windows_s``: site ->
    its window (s), the sites ``/healthz`` checks; ``extra``: returns service-wide counters by
    name (``received``, ``dropped``, ``sink_errors``), read at each scrape."""

    def __init__(self, windows_s: dict[str, float], extra: Callable[[], dict[str, float]] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.registry = r = CollectorRegistry()
        self.windows_s = dict(windows_s)
        self.clock = clock
        self.started = clock()
        self.last_estimate: dict[str, float] = {}
        site = ["site"]
        self.wind = Gauge("moorwatch_wind_speed_m_s", "estimated mean wind speed (m/s)", site, registry=r)
        self.ti = Gauge("moorwatch_turbulence_intensity", "estimated turbulence intensity sigma_u/U", site, registry=r)
        self.sigma = Gauge("moorwatch_sigma_m_s", "estimated turbulence RMS per component (m/s)",
                           ["site", "axis"], registry=r)
        self.availability = Gauge("moorwatch_availability", "accepted samples over those expected in the window",
                                  site, registry=r)
        self.sufficient = Gauge("moorwatch_estimate_sufficient", "1 when the estimate is used for loads", site,
                                registry=r)
        comp = ["site", "component"]
        self.rms = Gauge("moorwatch_load_rms", "load RMS (N or N m)", comp, registry=r)
        self.static = Gauge("moorwatch_load_static", "static load (N or N m)", comp, registry=r)
        self.valid = Gauge("moorwatch_linear_valid", "1 while the linear model holds for the component", comp,
                           registry=r)
        prob = ["site", "component", "kind", "basis"]
        self.p = Gauge("moorwatch_probability", "probability of overload or slack (central value)", prob, registry=r)
        self.p_upper = Gauge("moorwatch_probability_upper", "the 95 % end of the probability's band", prob,
                             registry=r)
        self.accepted = Counter("moorwatch_samples_accepted", "samples accepted", site, registry=r)
        self.rejected = Counter("moorwatch_rejected", "inputs rejected, by reason", ["site", "reason"], registry=r)
        rule = ["site", "component", "kind", "severity"]
        self.transitions = Counter("moorwatch_alert_transitions", "alert state changes",
                                   [*rule, "to_state"], registry=r)
        self.state = Gauge("moorwatch_alert_state", "alert state: 0 normal, 1 pending, 2 firing, 3 recovering, "
                           "-1 no data", rule, registry=r)
        if extra is not None:
            r.register(_Extra(extra))

    wants_samples = False  # their count only

    # ---- the sink interface ------------------------------------------------------------------
    def samples(self, site, samples, recv_ns) -> None:
        if samples:
            self.accepted.labels(site).inc(len(samples))

    def rejected(self, site, reason, detail, time_ns, payload, recv_ns, position=None, count=1) -> None:
        self.rejected.labels(site, reason).inc(count)

    def events(self, site, ev, recv_ns) -> None:
        if ev.estimates:
            e = ev.estimates[-1].data  # the plain values (no validation needed to read them)
            self.last_estimate[site] = self.clock()
            for g, v in ((self.wind, e["mean_speed_m_s"]), (self.ti, e["turbulence_intensity"]),
                         (self.availability, e["availability"])):
                g.labels(site).set(float("nan") if v is None else v)
            self.sufficient.labels(site).set(1.0 if e["sufficient"] else 0.0)
            for axis, v in (("u", e["sigma_u_m_s"]), ("v", e["sigma_v_m_s"]), ("w", e["sigma_w_m_s"])):
                self.sigma.labels(site, axis).set(float("nan") if v is None else v)
        if ev.loads:
            for c in ev.loads[-1].data["components"]:  # the plain values (no validation needed to read them)
                n = c["component"]
                self.rms.labels(site, n).set(c["rms"])
                self.static.labels(site, n).set(c["static"])
                self.valid.labels(site, n).set(1.0 if c["linear_valid"] else 0.0)
                for kind, basis, p, band in (("overload", "exposure", c["p_overload"], c["p_overload_band"]),
                                             ("slack", "exposure", c["p_slack"], c["p_slack_band"]),
                                             ("overload", "now", c["p_overload_now"], c["p_overload_now_band"]),
                                             ("slack", "now", c["p_slack_now"], c["p_slack_now_band"])):
                    if p is not None:
                        self.p.labels(site, n, kind, basis).set(p)
                        if band is not None:
                            self.p_upper.labels(site, n, kind, basis).set(band[1])
        for a in ev.alerts:
            labels = (site, a.component, a.kind, a.severity)
            self.state.labels(*labels).set(STATE_CODES[a.to_state])
            if a.from_state != a.to_state:
                self.transitions.labels(*labels, a.to_state).inc()

    def resync(self, site: str, alerts: list) -> None:
        """The site's alert states were replaced (a fleet's new holder): each rule's state gauge."""
        for a in alerts:
            self.state.labels(site, a.component, a.kind, a.severity).set(STATE_CODES[a.to_state])

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass

    # ---- health ----------------------------------------------------------------------------------
    def health(self) -> tuple[bool, dict]:
        """(healthy, per-site detail): each site has had an estimate within its window (or the
        service has not yet run for one window)."""
        now = self.clock()
        out = {}
        ok = True
        for site, window in self.windows_s.items():
            last = self.last_estimate.get(site)
            age = None if last is None else now - last
            fine = (age is not None and age <= window) or (last is None and now - self.started <= window)
            ok &= fine
            out[site] = {"ok": fine, "last_estimate_age_s": age, "window_s": window}
        return ok, out


class _Quiet(WSGIRequestHandler):
    def log_message(self, format, *args) -> None:
        pass


class MetricsServer:
    """``/metrics`` and ``/healthz`` of ``sink`` on ``host:port`` (port 0: any free one, then
    :attr:`port`), on a daemon thread until :meth:`close`."""

    def __init__(self, sink: MetricsSink, host: str = "127.0.0.1", port: int = 9464):
        metrics = make_wsgi_app(sink.registry)

        def app(environ, start_response):
            if environ.get("PATH_INFO") == "/healthz":
                ok, detail = sink.health()
                body = json.dumps({"ok": ok, "sites": detail}).encode()
                start_response("200 OK" if ok else "503 Service Unavailable",
                               [("Content-Type", "application/json"), ("Content-Length", str(len(body)))])
                return [body]
            return metrics(environ, start_response)

        self.server: WSGIServer = make_server(host, port, app, handler_class=_Quiet)
        self.port = self.server.server_port
        self.thread = threading.Thread(target=self.server.serve_forever, name="metrics", daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=5)
