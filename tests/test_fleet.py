"""Instances sharing sites over Zenoh, as real processes: two routers meshed as two hosts would
be, three `moorwatch serve --instance` processes, 50 sites at 20 Hz in real time; one instance
SIGKILLed, a fourth joining. What a consumer sees is checked against the pure pipeline fed the
same samples."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.model.timebase import NS
from moorwatch.service.live import get_replies, zenoh_config
from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.protocol import batch_payload
from moorwatch.service.pipeline.sites import build_pipelines
from tests.test_alertmanager import alertmanager  # noqa: F401 (the fixture)

pytestmark = pytest.mark.timeout(400)

ROOT = Path(__file__).resolve().parents[1]
N_SITES = 50
WINDOW_S = 8.0
SITES = [f"site-{i:02d}" for i in range(N_SITES)]
# gusty enough to fire and clear alerts all along (hold times 0 in the configuration)
GUSTS = Scenario("gusts", (Segment(60.0, 14.0, 24.0, 0.16, 0.18), Segment(60.0, 24.0, 12.0, 0.18, 0.12),
                           Segment(60.0, 12.0, 24.0, 0.12, 0.18)))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(tmp: Path, name: str, endpoint: str) -> Path:
    lines = []
    for s in SITES:
        lines += ["[[sites]]", f'id = "{s}"', f"window_s = {WINDOW_S}", "[sites.alerts]", "for_s = 0.0",
                  "clear_s = 0.0"]
    lines += ["[zenoh]", f'endpoints = ["{endpoint}"]', "[mcap]", f'path = "{tmp / "logs" / "moorwatch.mcap"}"',
              "[fleet]", "enabled = true", "replicas = 2"]
    path = tmp / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _start(cfg: Path, instance: str, tmp: Path) -> subprocess.Popen:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    err = open(tmp / f"{instance}.log", "w")  # the process's stderr, for the assertion messages
    return subprocess.Popen([sys.executable, "-m", "moorwatch.service.cli", "serve", "--config", str(cfg),
                             "--instance", instance], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=err, text=True)


def _started(proc: subprocess.Popen, instance: str, tmp: Path) -> None:
    line = proc.stdout.readline()
    assert f"instance {instance}" in line, (line, (tmp / f"{instance}.log").read_text()[-2000:])


def _fleet(session: zenoh.Session) -> dict[str, dict]:
    return {v["instance"]: v for v in get_replies(session, "moorwatch/@fleet/*/status", 2.0).values()}


def _wait(pred, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


class _Watcher:
    """A consumer: every loads, estimate, alert and monitor message, with when it arrived."""

    def __init__(self, session: zenoh.Session):
        self.loads: dict[str, list[tuple[int, float, dict]]] = {s: [] for s in SITES}
        self.estimates: dict[str, list[dict]] = {s: [] for s in SITES}
        self.alerts: dict[str, list[tuple]] = {s: [] for s in SITES}
        self.monitor: list[dict] = []
        self.subs = [
            session.declare_subscriber("moorwatch/*/loads", self._loads),
            session.declare_subscriber("moorwatch/*/estimate", self._estimate),
            session.declare_subscriber("moorwatch/*/alerts", self._alert),
            session.declare_subscriber("moorwatch/@fleet/*/monitor",
                                       lambda s: self.monitor.append(json.loads(s.payload.to_bytes()))),
        ]

    def _loads(self, s):
        m = json.loads(s.payload.to_bytes())
        self.loads[m["site"]].append((m["time_ns"], time.time(), m))

    def _estimate(self, s):
        m = json.loads(s.payload.to_bytes())
        self.estimates[m["site"]].append(m)

    def _alert(self, s):
        m = json.loads(s.payload.to_bytes())
        if not m.get("current"):
            self.alerts[m["site"]].append((m["identity"], m["time_ns"], m["from_state"], m["to_state"]))

    def close(self):
        for s in self.subs:
            s.undeclare()


def _publish(endpoint: str, blocks: dict, stop: threading.Event, sent: list[int]) -> None:
    """Every site's one-second blocks in real time (stamped from now), as 50 loggers would."""
    with zenoh.open(zenoh_config("client", [endpoint])) as tx:
        pubs = {s: tx.declare_publisher(f"moorwatch/{s}/wind", congestion_control=zenoh.CongestionControl.BLOCK)
                for s in SITES}
        t0 = time.time()
        for k in range(len(blocks[SITES[0]])):
            if stop.is_set():
                break
            delay = t0 + k + 1 - time.time()
            if delay > 0:
                time.sleep(delay)
            for s in SITES:
                pubs[s].put(batch_payload(blocks[s][k]))
            sent[0] = k + 1


def _wind_times(path: Path) -> dict[str, set[int]]:
    out: dict[str, set[int]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith("/wind"):
                site = channel.topic.split("/")[1]
                out.setdefault(site, set()).update(s["time_ns"] for s in json.loads(message.data)["samples"])
    return out


def test_an_instance_killed_and_one_joining_lose_and_double_nothing(tmp_path):
    ep1, ep2 = f"tcp/127.0.0.1:{_free_port()}", f"tcp/127.0.0.1:{_free_port()}"
    procs: dict[str, subprocess.Popen] = {}
    stop = threading.Event()
    publisher = None
    with zenoh.open(zenoh_config("router", listen=[ep1])), \
            zenoh.open(zenoh_config("router", endpoints=[ep1], listen=[ep2])), \
            zenoh.open(zenoh_config("client", [ep2])) as watch_session:
        watcher = _Watcher(watch_session)
        try:
            host1, host2 = _config(tmp_path, "host1", ep1), _config(tmp_path, "host2", ep2)
            for name, cfg in (("i0", host1), ("i1", host1), ("i2", host2)):
                procs[name] = _start(cfg, name, tmp_path)
            for name, p in procs.items():
                _started(p, name, tmp_path)
            # settled: three instances, every site published by exactly one
            _wait(lambda: (len(f := _fleet(watch_session)) == 3
                           and sorted(s for v in f.values() for s in v["publishing"]) == SITES), 30, "the fleet")
            t0 = (time.time_ns() // NS) * NS
            blocks = {s: scenario_blocks(GUSTS, 20.0, seed=k, start_ns=t0) for k, s in enumerate(SITES)}
            sent = [0]
            publisher = threading.Thread(target=_publish, args=(ep1, blocks, stop, sent))
            publisher.start()
            time.sleep(WINDOW_S + 5)  # every window full
            fleet = _fleet(watch_session)
            victim = max(fleet, key=lambda i: len(fleet[i]["publishing"]))
            victims_sites = fleet[victim]["publishing"]
            t_kill = time.time()
            procs[victim].send_signal(signal.SIGKILL)
            procs[victim].wait()
            time.sleep(4)
            procs["i3"] = _start(host2, "i3", tmp_path)  # a newcomer, on the second host
            _started(procs["i3"], "i3", tmp_path)
            _wait(lambda: len(_fleet(watch_session).get("i3", {}).get("publishing", [])) > 0, WINDOW_S + 20,
                  "the newcomer to take sites")
            time.sleep(3)
            stop.set()
            publisher.join()
            n_sent = sent[0]
            time.sleep(3)
            final = _fleet(watch_session)
            shown = subprocess.run([sys.executable, "-m", "moorwatch.service.cli", "status", "--endpoint", ep2],
                                   cwd=ROOT, capture_output=True, text=True, timeout=60, env={**os.environ,
                                                                                            "COLUMNS": "200"})
            for name, p in procs.items():
                if name != victim:
                    p.send_signal(signal.SIGTERM)
            for name, p in procs.items():
                rc = p.wait(timeout=30)
                assert rc in (0, -signal.SIGKILL), (name, rc, (tmp_path / f"{name}.log").read_text()[-3000:])
        finally:
            stop.set()
            if publisher is not None:
                publisher.join()
            watcher.close()
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait()
    survivors = sorted(set(procs) - {victim})
    assert sorted(final) == survivors and sorted(s for v in final.values() for s in v["publishing"]) == SITES
    # `moorwatch status` lists the instances, what each publishes, and the one that went
    assert shown.returncode == 0, shown.stdout + shown.stderr
    rows = {line.split("│")[1].strip(): line for line in shown.stdout.splitlines()
            if line.count("│") > 5 and line.split("│")[1].strip() in procs}
    assert sorted(rows) == survivors, shown.stdout
    for name in survivors:
        assert f"│ {len(final[name]['publishing'])} " in rows[name].replace("  ", " "), rows[name]
        if name != "i3":  # every instance up at the time saw it go (the newcomer came after)
            assert victim in rows[name], (victim, rows[name])

    # every site's loads, once each and without a gap, from the first to the last update
    for s in SITES:
        times = [t for t, _, _ in watcher.loads[s]]
        assert len(times) == len(set(times)), f"{s}: a loads message published twice"
        assert times == sorted(times)
        assert all(b - a == NS for a, b in zip(times, times[1:], strict=False)), f"{s}: a gap in the loads"
    # the victim's sites went on within 2 s of the kill (their next loads were due within 1 s)
    for s in victims_sites:
        after = [r for _, r, _ in watcher.loads[s] if r > t_kill]
        assert after and after[0] - t_kill < 2.0, (s, after[:1], t_kill)

    # the same as the pure pipeline fed the same samples: loads to round-off, alerts exactly
    cfg = load_config(_config(tmp_path, "ref", ep1))
    refs = build_pipelines(cfg)  # one structure and response table for all, as each instance has
    for k, sc in enumerate(cfg.sites):
        ref = refs[sc.id]
        loads, alerts = {}, []
        for b in blocks[sc.id][:n_sent]:
            ev = ref.feed(b)
            loads.update({m.time_ns: m for m in ev.loads})
            alerts += [(a.identity, a.time_ns, a.from_state, a.to_state) for a in ev.alerts]
        got = watcher.alerts[sc.id]
        at = next((i for i, (x, y) in enumerate(zip(got, alerts, strict=False)) if x != y), min(len(got), len(alerts)))
        assert got == alerts, (f"{sc.id}: alert transitions differ from the pure pipeline's at {at} of {len(got)} "
                               f"and {len(alerts)}: {got[at - 2:at + 3]} against {alerts[at - 2:at + 3]}")
        assert len(watcher.loads[sc.id]) == len(loads)
        for t, _, m in watcher.loads[sc.id][:: 7 if k else 1]:
            want = loads[t]
            for c, w in zip(m["components"], want.components, strict=True):
                assert c["rms"] == pytest.approx(w.rms, rel=1e-9) and c["static"] == pytest.approx(w.static, rel=1e-9)
    assert any(a[3] == "firing" for s in SITES for a in watcher.alerts[s][50:]), "the scenario should fire"

    # no cold window ever reached a consumer after the start: every estimate from a full window
    for s in SITES:
        late = [e for e in watcher.estimates[s] if e["time_ns"] >= t0 + round((WINDOW_S + 2) * NS)]
        assert late and all(e["sufficient"] and e["availability"] > 0.99 for e in late), s

    # one monitor alert for the victim, from one survivor
    firing = [m for m in watcher.monitor if m["instance"] == victim and m["state"] == "firing"]
    assert len(firing) == 1 and firing[0]["raised_by"] in survivors
    assert sorted(firing[0]["sites"]) == sorted(victims_sites)

    # the survivors' logs hold every sample sent
    logged: dict[str, set[int]] = {}
    for name in survivors:
        for s, ts in _wind_times(tmp_path / "logs" / f"moorwatch.{name}.mcap").items():
            logged.setdefault(s, set()).update(ts)
    for s in SITES:
        want = {int(t) for b in blocks[s][:n_sent] for t in b.time_ns}
        assert want <= logged.get(s, set()), f"{s}: {len(want - logged.get(s, set()))} samples in no survivor's log"


def test_serve_workers_starts_instances_that_share_the_sites_and_stop_together(tmp_path):
    ep = f"tcp/127.0.0.1:{_free_port()}"
    cfg = _config(tmp_path, "host", ep)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    with zenoh.open(zenoh_config("router", listen=[ep])), zenoh.open(zenoh_config("client", [ep])) as s:
        proc = subprocess.Popen([sys.executable, "-m", "moorwatch.service.cli", "serve", "--config", str(cfg),
                                 "--workers", "2", "--instance", "w"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        try:
            assert "2 instances w-0..1 started" in proc.stdout.readline()
            _wait(lambda: (sorted(f := _fleet(s)) == ["w-0", "w-1"]
                           and sorted(x for v in f.values() for x in v["publishing"]) == SITES), 40, "both workers")
            f = _fleet(s)
            assert all(len(v["publishing"]) > 5 for v in f.values())  # shared, not one doing it all
        finally:
            proc.send_signal(signal.SIGTERM)
            out = proc.communicate(timeout=40)[0]
        assert proc.returncode == 0, out
        _wait(lambda: not _fleet(s), 10, "the workers to be gone")
    # each wrote a log of its own
    assert sorted(p.name for p in (tmp_path / "logs").glob("*.mcap")) == ["moorwatch.w-0.mcap", "moorwatch.w-1.mcap"]


def _labels(url: str) -> list[dict]:
    from tests.test_alertmanager import _alerts

    return [a["labels"] for a in _alerts(url)]


def test_the_alertmanager_hears_the_survivor_and_the_monitor_alert(alertmanager, tmp_path):  # noqa: F811
    """Two instances, one site, a real Alertmanager: the publisher SIGKILLed mid-storm; its
    active alerts stay active (posted by the survivor, nothing resolved by the silence), the
    monitor alert names it, and the storm's end resolves the site's alerts from the survivor."""
    from tests.recent import RECENT_T0
    from tests.test_alertmanager import STORM, _Hook

    ep = f"tcp/127.0.0.1:{_free_port()}"
    cfg = tmp_path / "am.toml"
    cfg.write_text(f'[[sites]]\nid = "am-site"\nwindow_s = 30.0\n[zenoh]\nendpoints = ["{ep}"]\n'
                   f'[mcap]\npath = "{tmp_path / "am.mcap"}"\n[alertmanager]\nurl = "{alertmanager}"\nresend_s = 1.0\n'
                   '[fleet]\nenabled = true\nheartbeat_s = 0.5\n')
    blocks = scenario_blocks(STORM, 20.0, 3, RECENT_T0)
    procs: dict[str, subprocess.Popen] = {}

    def site_alerts():
        return sorted((x["component"], x["kind"], x["severity"]) for x in _labels(alertmanager)
                      if x.get("site") == "am-site")

    with zenoh.open(zenoh_config("router", listen=[ep])), zenoh.open(zenoh_config("client", [ep])) as s:
        try:
            for name in ("a0", "a1"):
                procs[name] = _start(cfg, name, tmp_path)
            for name, p in procs.items():
                _started(p, name, tmp_path)
            _wait(lambda: len(f := _fleet(s)) == 2 and sorted(x for v in f.values() for x in v["publishing"])
                  == ["am-site"], 30, "the fleet")
            pub = s.declare_publisher("moorwatch/am-site/wind", congestion_control=zenoh.CongestionControl.BLOCK)
            for b in blocks[:200]:  # the calm and most of the storm, faster than real time
                pub.put(batch_payload(b))
                time.sleep(0.004)
            _wait(lambda: site_alerts(), 30, "the storm's alerts at the Alertmanager")
            _wait(lambda: all("am-site" in v["warm"] for v in _fleet(s).values()), 20, "a warm replica")
            # every block taken by both, and the Alertmanager's list settled (over a resend), so
            # that what the kill must keep is what the publisher had posted, not a moment of it
            _wait(lambda: all(v["backlog"] == 0 for v in _fleet(s).values()), 20, "both instances' backlogs")
            settled = []

            def steady() -> bool:
                settled.append(site_alerts())
                return len(settled) >= 2 and settled[-1] == settled[-2]

            _wait(lambda: steady() or time.sleep(1.0), 20, "the Alertmanager's alerts to settle")
            before = settled[-1]
            victim = next(i for i, v in _fleet(s).items() if v["publishing"])
            procs[victim].send_signal(signal.SIGKILL)
            procs[victim].wait()
            _wait(lambda: any(x.get("alertname") == "moorwatch_monitor" and x.get("instance") == victim
                              for x in _labels(alertmanager)), 15, "the monitor alert")
            time.sleep(2.5)  # over two resends: the survivor keeps them active
            assert site_alerts() == before
            for b in blocks[200:]:  # the end of the storm and the calm after it
                pub.put(batch_payload(b))
                time.sleep(0.004)
            _wait(lambda: not site_alerts(), 40, "the storm's alerts to resolve")

            def resolved():
                return {(a["labels"]["component"], a["labels"]["kind"], a["labels"]["severity"])
                        for n in list(_Hook.received) for a in n.get("alerts", [])
                        if a["status"] == "resolved" and a["labels"].get("site") == "am-site"}

            # the route inhibits a warning under its critical: those it notified, it notifies resolved
            # (at its next group interval, a moment after they leave its list of active alerts)
            critical = {x for x in before if x[2] == "critical"}
            _wait(lambda: critical <= resolved(), 15, f"resolves of {sorted(critical - resolved())} at the webhook")
            pub.undeclare()
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs.values():
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
