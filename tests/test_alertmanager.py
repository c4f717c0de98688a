"""Routing to a real Prometheus Alertmanager (Debian's prometheus-alertmanager), started by the
test on loopback: alerts of a storm appear in its API, critical inhibits warning there by the
route of docs/operations.md, and the resolves arrive at a webhook receiver when the storm ends."""

from __future__ import annotations

import http.server
import json
import shutil
import socket
import subprocess
import threading
import time
import urllib.request

import pytest

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.service.alertmanager import AlertmanagerSink, alert_payload
from moorwatch.service.pipeline.config import SiteConfig
from moorwatch.service.pipeline.site import SitePipeline
from moorwatch.service.pipeline.sites import site_settings
from tests.recent import RECENT_T0

BINARY = shutil.which("prometheus-alertmanager") or shutil.which("alertmanager")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Hook(http.server.BaseHTTPRequestHandler):
    received: list = []

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"]))
        type(self).received.append({**json.loads(body), "path": self.path})
        self.send_response(200)
        self.end_headers()

    def log_message(self, *args):
        pass


@pytest.fixture()
def alertmanager(tmp_path):
    if BINARY is None:
        pytest.skip("no Alertmanager binary (Debian package prometheus-alertmanager; .ci/run installs it)")
    hook = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Hook)
    _Hook.received = []
    threading.Thread(target=hook.serve_forever, daemon=True).start()
    port = _port()
    cfg = tmp_path / "alertmanager.yml"
    # the route of docs/operations.md ("Alerting"), its receivers pointed at the test's webhook
    # and its group timings shortened
    hook_url = f"http://127.0.0.1:{hook.server_port}"
    cfg.write_text(f"""
route:
  receiver: crew
  group_by: [site, component, kind]
  group_wait: 0s
  group_interval: 1s
  repeat_interval: 4h
  routes:
    - matchers: ['alertname=~"moorwatch_.*"', 'severity="critical"']
      receiver: pager
receivers:
  - name: crew
    webhook_configs: [{{url: "{hook_url}/crew", send_resolved: true}}]
  - name: pager
    webhook_configs: [{{url: "{hook_url}/pager", send_resolved: true}}]
inhibit_rules:
  - source_matchers: ['severity="critical"']
    target_matchers: ['severity="warning"']
    equal: [site, component, kind]
""")
    proc = subprocess.Popen([BINARY, f"--config.file={cfg}", f"--storage.path={tmp_path / 'data'}",
                             f"--web.listen-address=127.0.0.1:{port}", "--cluster.listen-address="],
                            stdout=subprocess.DEVNULL, stderr=(tmp_path / "alertmanager.log").open("wb"))
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                with urllib.request.urlopen(url + "/-/ready", timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                log = (tmp_path / "alertmanager.log").read_text(errors="replace")
                raise RuntimeError(f"alertmanager did not start: {log[-2000:]}")
            time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        hook.shutdown()
        hook.server_close()


def _alerts(url: str) -> list[dict]:
    with urllib.request.urlopen(url + "/api/v2/alerts", timeout=5) as r:
        return json.loads(r.read())


def _wait(pred, timeout_s: float = 20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(0.2)
    return pred()


# calm at 6 m/s, where every line of the default model is beyond 4.1 RMS of slack (at 8 m/s the
# forward lines' margin is 2.4, under the slack warning's 3: see tests/test_rules.py)
STORM = Scenario(name="am-storm", description="calm, a storm, calm",
                 segments=(Segment(120.0, 6.0, None, 0.10), Segment(180.0, 30.0, None, 0.20),
                           Segment(300.0, 6.0, None, 0.10)))


@pytest.mark.timeout(120)
def test_alerts_reach_alertmanager_are_inhibited_and_resolve(alertmanager):
    pipe = SitePipeline(site_settings(SiteConfig(id="am-site", window_s=60.0)))
    blocks = scenario_blocks(STORM, 20.0, 3, RECENT_T0)
    sink = AlertmanagerSink(alertmanager, resend_s=30.0)
    try:
        storm_end = 120 + 180  # one-second blocks: the calm and the storm
        for b in blocks[:storm_end]:
            sink.events("am-site", pipe.feed(b), 0)
        sink.flush()
        firing = {a.identity: a for a in sink.active.values()}
        assert firing, "the storm fired no alert"
        got = _wait(lambda: (lambda xs: xs if len(xs) >= len(firing) else None)(_alerts(alertmanager)))
        assert got and len(got) == len(firing)
        by_key = {(a["labels"]["component"], a["labels"]["kind"], a["labels"]["severity"]): a for a in got}
        for a in got:
            lab = a["labels"]
            assert lab["alertname"] == f"moorwatch_{lab['kind']}" and lab["site"] == "am-site"
            assert a["annotations"]["summary"].startswith("am-site: P(")
            assert "linear model" in a["annotations"]["validity"]
            crit = by_key.get((lab["component"], lab["kind"], "critical"))
            if lab["severity"] == "warning" and crit is not None:
                # the route's inhibit rule keeps the condition to its highest severity
                assert a["status"]["state"] == "suppressed" and a["status"]["inhibitedBy"], a
            else:
                assert a["status"]["state"] == "active", a
        assert any(k[2] == "critical" for k in by_key)
        for b in blocks[storm_end:]:
            sink.events("am-site", pipe.feed(b), 0)
        sink.flush()
        assert not sink.active, "the calm did not clear every alert"
        assert _wait(lambda: not _alerts(alertmanager)), "Alertmanager still lists alerts after they cleared"
        resolved = _wait(lambda: {(a["labels"]["component"], a["labels"]["kind"]) for n in _Hook.received
                                  for a in n["alerts"] if a["status"] == "resolved"}
                         >= {(c, k) for c, k, _ in by_key} or None)
        assert resolved, f"resolves did not reach the receiver: {_Hook.received}"
        # critical pages, warning goes to the crew
        for n in _Hook.received:
            for a in n["alerts"]:
                assert n["path"] == ("/pager" if a["labels"]["severity"] == "critical" else "/crew"), n
    finally:
        sink.close()
    assert sink.errors == 0 and sink.posts >= 2


@pytest.mark.timeout(60)
def test_a_failed_post_is_counted_and_sent_again(tmp_path):
    pipe = SitePipeline(site_settings(SiteConfig(id="am-site", window_s=60.0)))
    blocks = scenario_blocks(STORM, 20.0, 3, RECENT_T0)
    sink = AlertmanagerSink(f"http://127.0.0.1:{_port()}", resend_s=0.2, timeout_s=0.5)  # nobody listens
    try:
        for b in blocks[:300]:
            sink.events("am-site", pipe.feed(b), 0)
        sink.flush()
        assert _wait(lambda: sink.errors >= 2, 10), "the sink did not retry"
        assert sink.active and sink.posts == 0
    finally:
        sink.close()


def test_the_payload_carries_labels_annotations_and_times():
    from moorwatch.service.pipeline.protocol import AlertMessage

    a = AlertMessage(site="s", identity="s/line_1/slack/critical", component="line_1", kind="slack",
                     severity="critical", from_state="pending", to_state="firing", time_ns=1_800_000_010_000_000_000,
                     probability=0.05, peak_probability=0.06, started_ns=1_800_000_000_000_000_000, ended_ns=None,
                     condition="s/line_1/slack", basis="now", band=(0.03, 0.08), linear_valid=False,
                     validity="static tension 900 N is below 3 RMS", summary="s: P(line_1 slack) = 0.05",
                     labels={"team": "crew-a"}, runbook="https://example.org/runbook")
    p = alert_payload(a, 1_800_000_100_000_000_000)
    assert p["labels"] == {"team": "crew-a", "alertname": "moorwatch_slack", "site": "s", "component": "line_1",
                           "kind": "slack", "severity": "critical"}
    assert p["startsAt"] == "2027-01-15T08:00:00.000Z" and p["endsAt"] == "2027-01-15T08:01:40.000Z"
    assert p["annotations"]["validity"] == "outside the linear model: static tension 900 N is below 3 RMS"
    assert p["annotations"]["band"] == "0.03 to 0.08" and p["annotations"]["runbook"].startswith("https://")
