"""Routing alerts the way operations teams already do: a sink that posts to a Prometheus
Alertmanager's v2 API (``POST /api/v2/alerts``).

Each alert rule (site, component, kind, severity) is one Alertmanager alert, identified by its
labels: ``alertname`` (``moorwatch_overload`` or ``moorwatch_slack``), ``site``, ``component``,
``kind``, ``severity`` and the rule's own labels. It is posted when it fires (``startsAt`` the
episode's start), posted again every ``resend_s`` while it is active (with ``endsAt`` four resends
ahead, so that an Alertmanager that stops hearing from moorwatch resolves it by itself), and posted
with ``endsAt`` = the time it cleared when it clears. Annotations: ``summary``, ``probability``,
``band``, ``validity`` (whether the linear model holds, and why not), ``basis``, ``runbook``.
Warning and critical are both posted; the Alertmanager's ``inhibit_rules`` keep a condition to
its highest severity (docs/operations.md, "Alerting", has the route).

The HTTP calls run on the sink's own thread, so the pipeline never waits for the network; a
failed post is counted (``errors``), logged, and its alerts are posted again at the next resend
(a resolve is kept until it is delivered).
"""

from __future__ import annotations

import json
import logging
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from datetime import UTC, datetime

from moorwatch.model.alerts import cleared, fired
from moorwatch.model.timebase import NS
from moorwatch.service.pipeline.protocol import AlertMessage

log = logging.getLogger("moorwatch.service")


def rfc3339(time_ns: int) -> str:
    """An integer ns since the epoch as RFC 3339 UTC (what the Alertmanager API takes)."""
    return datetime.fromtimestamp(time_ns / NS, tz=UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def alert_payload(a: AlertMessage, ends_ns: int | None, generator_url: str | None = None) -> dict:
    """One Alertmanager alert from an alert message; ``ends_ns`` its endsAt (ns since the epoch)."""
    labels = {**a.labels, "alertname": f"moorwatch_{a.kind}", "site": a.site, "component": a.component,
              "kind": a.kind, "severity": a.severity}
    if a.linear_valid is None:
        validity = "no loads at this update (no data)"
    else:
        validity = "linear model holds" if a.linear_valid else f"outside the linear model: {a.validity}"
    ann = {"summary": a.summary or a.identity, "basis": a.basis, "validity": validity,
           "probability": "" if a.probability is None else f"{a.probability:.4g}",
           "peak_probability": f"{a.peak_probability:.4g}",
           "band": "" if a.band is None else f"{a.band[0]:.4g} to {a.band[1]:.4g}"}
    if a.runbook:
        ann["runbook"] = a.runbook
    out = {"labels": labels, "annotations": ann, "startsAt": rfc3339(a.started_ns or a.time_ns)}
    if ends_ns is not None:
        out["endsAt"] = rfc3339(ends_ns)
    if generator_url:
        out["generatorURL"] = generator_url
    return out


class AlertmanagerSink:
    """Posts alert transitions to an Alertmanager (see the module docstring). ``url``: its base
    URL (``http://127.0.0.1:9093``); ``resend_s``: wall-clock seconds between resends of the
    active alerts; ``timeout_s``: of one HTTP call."""

    def __init__(self, url: str, resend_s: float = 60.0, timeout_s: float = 5.0, generator_url: str | None = None):
        self.url = url.rstrip("/") + "/api/v2/alerts"
        self.resend_s = resend_s
        self.timeout_s = timeout_s
        self.generator_url = generator_url
        self.active: dict[str, AlertMessage] = {}  # identity -> its latest message, while firing
        self._resolved: dict[str, tuple[str, dict, float]] = {}  # identity -> site, payload, when; until delivered
        #: which sites' alerts are posted (a fleet's instance posts those it publishes; None: all).
        #: The others' transitions are still followed, so that a take-over posts what is active
        self.routed: Callable[[str], bool] | None = None
        self._monitor: dict[str, dict] = {}  # a fleet's monitor alerts, by identity: firing, or until delivered
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._dirty = False
        self.posts = 0
        self.errors = 0
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name="alertmanager", daemon=True)
        self._thread.start()

    wants_samples = False

    # ---- the sink interface ------------------------------------------------------------------
    def samples(self, site, samples, recv_ns) -> None:
        pass

    def rejected(self, site, reason, detail, time_ns, payload, recv_ns, position=None, count=1) -> None:
        pass

    def events(self, site, ev, recv_ns) -> None:
        if not ev.alerts:
            return
        with self._lock:
            for a in ev.alerts:
                if a.current:
                    continue
                if fired(a.from_state, a.to_state):
                    self.active[a.identity] = a
                    self._resolved.pop(a.identity, None)
                    self._dirty = True
                elif cleared(a.from_state, a.to_state):
                    self.active.pop(a.identity, None)
                    self._resolved[a.identity] = (a.site, alert_payload(a, a.ended_ns or a.time_ns, self.generator_url),
                                                  time.monotonic())
                    self._dirty = True
                elif a.identity in self.active:
                    self.active[a.identity] = a  # its latest probability, band and validity
        if self._dirty:
            self._wake.set()

    def resync(self, site: str, alerts: list[AlertMessage]) -> None:
        """The site's alert states were replaced (a fleet's new holder took the publisher's):
        ``alerts`` every rule's current state; the active ones are those firing or recovering."""
        with self._lock:
            for k in [k for k, a in self.active.items() if a.site == site]:
                del self.active[k]
            for a in alerts:
                if a.to_state in ("firing", "recovering"):
                    self.active[a.identity] = a

    def reroute(self) -> None:
        """The sites routed here changed (a take-over): post what is active for them now."""
        self._dirty = True
        self._wake.set()

    def monitor_alert(self, msg: dict) -> None:
        """A fleet's ``monitor`` alert (``moorwatch.service.fleet``): an instance gone (posted
        while firing, like any alert) or back (posted resolved once). Labels: ``alertname``
        ``moorwatch_monitor``, ``instance``, ``kind`` monitor, ``severity`` critical."""
        payload = {"labels": {"alertname": "moorwatch_monitor", "instance": msg["instance"], "kind": "monitor",
                              "severity": msg.get("severity", "critical")},
                   "annotations": {"summary": msg.get("summary", ""), "raised_by": str(msg.get("raised_by", "")),
                                   "sites": ", ".join(msg.get("sites", []))},
                   "startsAt": rfc3339(msg.get("started_ns") or msg["time_ns"])}
        if msg.get("state") != "firing":
            payload["endsAt"] = rfc3339(msg.get("ended_ns") or msg["time_ns"])
        if self.generator_url:
            payload["generatorURL"] = self.generator_url
        with self._lock:
            self._monitor[msg["identity"]] = payload
            self._dirty = True
        self._wake.set()

    def flush(self) -> None:
        """Post what is pending now (on the sink's thread); returns once it was tried."""
        self._wake.set()

    def close(self) -> None:
        """Deliver what is pending (resolves included), then stop the thread."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=self.timeout_s * 2 + 1)

    # ---- the thread ----------------------------------------------------------------------------
    def _batch(self) -> tuple[list[dict], list[str]]:
        now = time.time_ns()
        ends = now + round(4 * self.resend_s * NS)
        routed = self.routed or (lambda site: True)
        old = time.monotonic() - 4 * self.resend_s
        with self._lock:
            self._dirty = False
            # a silenced alert is not routed while its silence holds (moorwatch's silences are the
            # crew's, set over Zenoh; the Alertmanager's own silences work as ever)
            firing = [alert_payload(a, ends, self.generator_url) for a in self.active.values()
                      if routed(a.site)
                      and not (a.silenced and a.silenced_until_ns is not None and now < a.silenced_until_ns)]
            for k, (site, _, when) in list(self._resolved.items()):
                if not routed(site) and when < old:  # another instance's to post: long delivered
                    del self._resolved[k]
            resolved = [(k, p) for k, (site, p, _) in self._resolved.items() if routed(site)]
            monitors = []
            for k, p in list(self._monitor.items()):
                if "endsAt" in p:
                    resolved.append((("monitor", k), p))
                else:
                    monitors.append({**p, "endsAt": rfc3339(ends)})
        return firing + monitors + [p for _, p in resolved], [k for k, _ in resolved]

    def _run(self) -> None:
        last = 0.0
        while True:
            self._wake.wait(timeout=max(0.05, self.resend_s - (time.monotonic() - last)))
            self._wake.clear()
            stopping = self._stop.is_set()
            if self._dirty or time.monotonic() - last >= self.resend_s or stopping:
                batch, resolved = self._batch()
                if batch and self._post(batch):
                    with self._lock:
                        for k in resolved:
                            if isinstance(k, tuple):
                                self._monitor.pop(k[1], None)
                            else:
                                self._resolved.pop(k, None)
                last = time.monotonic()
            if stopping:
                return

    def _post(self, batch: list[dict]) -> bool:
        req = urllib.request.Request(self.url, data=json.dumps(batch).encode(), method="POST",
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                resp.read()
            self.posts += 1
            return True
        except (urllib.error.URLError, OSError, ValueError) as exc:
            self.errors += 1
            self.last_error = str(exc)
            log.warning("alertmanager %s: posting %d alerts failed (%s); they are posted again at the next resend",
                        self.url, len(batch), exc)
            return False
