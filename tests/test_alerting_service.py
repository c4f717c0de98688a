"""`moorwatch serve` as an operations team runs it: a real process with /metrics and /healthz,
structured alert lines on stderr, and `moorwatch status` reading its Zenoh status queryables."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import zenoh
from recent import RECENT_T0

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.service.live import zenoh_config
from moorwatch.service.pipeline.protocol import batch_payload
from tests.test_live import free_port

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[1]
STORM = Scenario(name="s", description="calm then a storm",
                 segments=(Segment(90.0, 8.0, None, 0.10), Segment(150.0, 30.0, None, 0.20)))


def _get(url: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def test_serve_exposes_metrics_health_status_and_alert_lines(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mport = free_port()
    cfg = tmp_path / "serve.toml"
    cfg.write_text(f'[[sites]]\nid = "site-a"\nwindow_s = 60.0\n[[sites]]\nid = "site-quiet"\nwindow_s = 60.0\n'
                   f'[zenoh]\nendpoints = ["{endpoint}"]\n[mcap]\npath = "{tmp_path / "s.mcap"}"\n'
                   f'[metrics]\nlisten = "127.0.0.1:{mport}"\n')
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    proc = subprocess.Popen([sys.executable, "-m", "moorwatch.service.cli", "serve", "--config", str(cfg)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    reader = threading.Thread(target=lambda: err_lines.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        assert "serving" in proc.stdout.readline()
        status, body = _get(f"http://127.0.0.1:{mport}/healthz")
        assert status == 200 and json.loads(body)["ok"]  # within the first window: not yet unhealthy
        blocks = scenario_blocks(STORM, 20.0, 4, RECENT_T0)
        with zenoh.open(zenoh_config("client", [endpoint])) as tx:
            time.sleep(0.5)
            for b in blocks:
                tx.put("moorwatch/site-a/wind", batch_payload(b))
                time.sleep(0.002)
        metrics = ""
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            _, metrics = _get(f"http://127.0.0.1:{mport}/metrics")
            if f"moorwatch_messages_received_total {float(len(blocks))}" in metrics:
                break
            time.sleep(0.5)
        assert f"moorwatch_messages_received_total {float(len(blocks))}" in metrics
        time.sleep(1.5)  # the logs' sinks (metrics among them) are written once the queue is empty
        _, metrics = _get(f"http://127.0.0.1:{mport}/metrics")
        assert 'moorwatch_probability{basis="exposure",component="line_1",kind="overload",site="site-a"}' in metrics
        assert 'moorwatch_probability_upper{basis="now",component="line_2",kind="slack",site="site-a"}' in metrics
        assert 'moorwatch_alert_transitions_total{component=' in metrics
        assert "moorwatch_messages_received_total" in metrics
        out = subprocess.run([sys.executable, "-m", "moorwatch.service.cli", "status", "--endpoint", endpoint,
                              "--json"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        st = json.loads(out.stdout)
        site = st["sites"]["moorwatch/site-a/status"]
        accepted = site["counts"]["accepted"]
        assert accepted > 0.95 * len(blocks) * 20  # a storm's spikes are rejected, the rest accepted
        assert f'moorwatch_samples_accepted_total{{site="site-a"}} {float(accepted)}' in metrics
        assert sum(v for k, v in site["counts"].items() if k.startswith("rejected.")) == len(blocks) * 20 - accepted
        assert site["firing"], "the storm fired no condition"
        assert {f["severity"] for f in site["firing"]} <= {"warning", "critical"}
        assert len({f["condition"] for f in site["firing"]}) == len(site["firing"])  # one per condition
        assert site["monitoring"]["unmonitored"] == []
        assert any(r["condition"] == "site-a/spring_line/slack" and not r["enabled"] and r["note"]
                   for r in site["monitoring"]["rules"])
        text = subprocess.run([sys.executable, "-m", "moorwatch.service.cli", "status", "--endpoint", endpoint],
                              cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert text.returncode == 0 and "site-a" in text.stdout and "site-quiet" in text.stdout
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        router.close()
    reader.join(timeout=5)
    alerts = [json.loads(ln.split("moorwatch.alerts ", 1)[1]) for ln in err_lines if "moorwatch.alerts " in ln]
    fired = [a for a in alerts if a["event"] == "fired"]
    assert fired and all(a["site"] == "site-a" and a["probability"] is not None for a in fired)
    assert {a["condition"] for a in fired} == {f["condition"] for f in site["firing"]}


def test_status_says_when_no_service_answers():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config("router", listen=[endpoint])):
        out = subprocess.run([sys.executable, "-m", "moorwatch.service.cli", "status", "--endpoint", endpoint,
                              "--timeout", "1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "no service answered" in out.stdout
