"""Replay: recorded wind through exactly the pipeline and sinks of the live service.

:func:`replay` reads one or more logs by a linear scan (constant memory, unfinished logs up to
their last complete chunk), rebuilds the inputs the service received (``moorwatch.replay.sources``) and
feeds them to a :class:`moorwatch.service.pipeline.monitor.Monitor` built from the recorded configuration and
model texts, or from another configuration (a what-if). The replay is driven by event time
only; ``speed`` paces it against the wall clock for a live-looking feed. With ``compare`` the
replayed estimates, loads and alert transitions are checked, message by message, against the
ones the log recorded (:class:`Comparison`).
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from scipy.special import ndtri

from moorwatch.model.analysis import prepare
from moorwatch.model.spec import parse_model_toml
from moorwatch.model.timebase import NS
from moorwatch.replay.errors import LogError
from moorwatch.replay.front import (
    FRONT_MIN_BYTES,
    Front,
    batched,
    events,
    position,
    quiet_collector,
    restore_collector,
)
from moorwatch.replay.reader import Scan, read_metadata
from moorwatch.replay.sources import FieldMapping, RecordedOutput
from moorwatch.service.pipeline.config import ServiceConfig, SiteConfig, explain
from moorwatch.service.pipeline.errors import ConfigError
from moorwatch.service.pipeline.events import Events
from moorwatch.service.pipeline.inputs import SiteInput
from moorwatch.service.pipeline.monitor import Monitor
from moorwatch.service.pipeline.sinks import NullSink
from moorwatch.service.pipeline.sites import build_pipelines


def replay_metadata(cfg: ServiceConfig, models: dict[str, str], sources: list[str]) -> dict[str, dict[str, str]]:
    """A replay's MCAP metadata: its configuration, each site's model text (the recorded one
    where the log has it, else the file's) and the logs it replayed."""
    from moorwatch.service.pipeline.modelfile import model_text

    texts = {}
    for sc in cfg.sites:
        key = sc.model or ""
        texts[key] = models[key] if key in models else model_text(sc.model)
    return {"configuration": {"json": cfg.model_dump_json()}, "models": texts,
            "replay": {"sources": json.dumps(sources)}}


def recorded_config(path: str | Path) -> tuple[ServiceConfig | None, dict[str, str]]:
    """The configuration and the model texts (by model entry) a moorwatch log recorded."""
    meta = read_metadata(path)
    cfg = None
    if "configuration" in meta:
        try:
            cfg = ServiceConfig.model_validate_json(meta["configuration"]["json"])
        except ValidationError as exc:
            raise LogError(f"log {str(path)!r}: its recorded configuration is not valid: {explain(exc)}") from exc
        except KeyError as exc:
            raise LogError(f"log {str(path)!r}: its configuration record has no {exc}") from exc
    return cfg, dict(meta.get("models", {}))


def structures_from(models: dict[str, str]) -> dict:
    """Assembled structures by model entry ('' = the embedded default) from recorded texts."""
    out = {}
    for key, text in models.items():
        out[key or None] = prepare(parse_model_toml(text, f"<recorded model {key or 'embedded'}>"))
    return out


def recorded_structures(path: str | Path, cfg: ServiceConfig, models: dict[str, str]) -> dict:
    """:func:`structures_from` the recorded texts, for every site of ``cfg`` (the log's own
    configuration); see :func:`check_recorded_models`."""
    check_recorded_models(path, cfg, models)
    return structures_from(models)


def check_recorded_models(path: str | Path, cfg: ServiceConfig, models: dict[str, str]) -> None:
    """A log is untrusted input: the model files its configuration names are never read from
    disk, only the texts it recorded; raises :class:`LogError` when one is missing."""
    missing = sorted({sc.model for sc in cfg.sites if sc.model is not None and sc.model not in models})
    if missing:
        raise LogError(f"log {str(path)!r}: its configuration names model file(s) {missing} but it holds no "
                       "text of them; a log's model files are never read from disk: give --config to replay "
                       "with model files")


# ---- comparison with the recorded outputs -------------------------------------------------
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def disagreements(x: Any, y: Any, path: str = "") -> list[str]:
    """Where a recorded output (x, a message's JSON value) and a replayed one (y) differ beyond
    what another CPU's rounding explains; [] where they agree within it.

    The analysis's iterations (the friction's root to 1e-11 in log c, the subspace's residuals
    to 1e-8) converge to about 1e-9 of an RMS, not to the bit: with OpenBLAS's SandyBridge
    kernels and numpy without AVX2 and FMA the golden log's RMS values moved by up to 4.2e-9, a
    static of 0.01 N by 6e-9 N. So: numbers within 1e-7 relative or 1e-6 absolute (SI units);
    probabilities (fields p_*, 'probability', 'band') within 1e-7 relative in probit space z =
    Phi^-1(P), since a tail probability moves by r^2 times its RMS's relative change (4e-9 in an
    RMS is 5e-6 in a probability at 35 sigma, 1.2e-7 in its z), or above 1/2 within 1e-12
    absolute (a P near 1 is held to eps: 1 - 1e-14 has no digits left for its probit, which moves by 6e-4 per
    eps at 7.7 sigma); the numbers within text (3 significant figures) by one unit in the last
    figure. Everything else exactly (keys, lengths, strings, booleans, states)."""
    prob = any(part.startswith("p_") or part in ("probability", "band") for part in path.split("."))
    if isinstance(x, dict) and isinstance(y, dict):
        if set(x) != set(y):
            return [f"{path}: fields {sorted(set(x) ^ set(y))}"]
        return [d for k in x for d in disagreements(x[k], y[k], f"{path}.{k}")]
    if isinstance(x, list) and isinstance(y, list):
        if len(x) != len(y):
            return [f"{path}: {len(x)} against {len(y)} items"]
        return [d for u, v in zip(x, y, strict=True) for d in disagreements(u, v, path)]
    if (isinstance(x, float | int) and isinstance(y, float | int) and not isinstance(x, bool)
            and not isinstance(y, bool)):
        if x == y:
            return []
        if prob:
            zx, zy = (float(ndtri(min(max(v, 1e-300), 1.0 - 1e-16))) for v in (x, y))
            ok = abs(zx - zy) <= 1e-7 * max(1.0, abs(zx)) or (abs(x - y) <= 1e-12 and min(x, y) > 0.5)
        else:
            ok = abs(x - y) <= 1e-7 * max(abs(x), abs(y)) + 1e-6
        return [] if ok else [f"{path}: {x!r} against {y!r}"]
    if isinstance(x, str) and isinstance(y, str) and x != y:
        nx, ny = _NUMBER.findall(x), _NUMBER.findall(y)
        if _NUMBER.sub("#", x) == _NUMBER.sub("#", y) and len(nx) == len(ny) and all(
                _last_figure(float(a), float(b)) for a, b in zip(nx, ny, strict=True)):
            return []
        return [f"{path}: {x!r} against {y!r}"]
    return [] if x == y else [f"{path}: {x!r} against {y!r}"]


def _last_figure(a: float, b: float) -> bool:
    """Two numbers printed to 3 significant figures that differ by at most one in the last."""
    if a == b:
        return True
    if a == 0 or not (math.isfinite(a) and math.isfinite(b)):
        return False
    return abs(a - b) <= 1.01 * 10 ** (math.floor(math.log10(abs(a))) - 2)


@dataclass
class Comparison:
    """Replayed against recorded outputs, per site and kind, in order (constant memory while
    the two stay in step). ``matched`` (the same JSON), ``close`` (different only within another
    CPU's rounding: :func:`disagreements`), ``mismatched`` (beyond it), ``missing`` (recorded,
    not replayed) and ``extra`` (replayed, not recorded) count messages; ``examples`` keeps the
    first few differences (beyond rounding first)."""

    matched: Counter = field(default_factory=Counter)
    close: Counter = field(default_factory=Counter)
    mismatched: Counter = field(default_factory=Counter)
    missing: Counter = field(default_factory=Counter)
    extra: Counter = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)
    max_rel_diff: float = 0.0
    _rec: dict = field(default_factory=dict)
    _rep: dict = field(default_factory=dict)

    @property
    def identical(self) -> bool:
        """Every recorded output came back, the same to the bit (the same machine's replay)."""
        return self.reproduced and not sum(self.close.values())

    @property
    def reproduced(self) -> bool:
        """Every recorded output came back, the same within another CPU's rounding."""
        return not (sum(self.mismatched.values()) or sum(self.missing.values()) or sum(self.extra.values()))

    def recorded(self, out: RecordedOutput) -> None:
        self._rec.setdefault((out.site, out.kind), deque()).append(json.loads(out.data))
        self._match(out.site, out.kind)

    def replayed(self, site: str, ev: Events) -> None:
        for kind, msgs in (("estimate", ev.estimates), ("loads", ev.loads), ("alerts", ev.alerts)):
            if msgs:
                q = self._rep.setdefault((site, kind), deque())
                q.extend(json.loads(ev.encoded(m)) for m in msgs)  # the JSON a log gets
                self._match(site, kind)

    def _match(self, site: str, kind: str) -> None:
        a, b = self._rec.get((site, kind)), self._rep.get((site, kind))
        while a and b:
            x, y = a.popleft(), b.popleft()
            if x == y:
                self.matched[kind] += 1
                continue
            rel = _max_rel_diff(x, y)
            self.max_rel_diff = max(self.max_rel_diff, rel)
            beyond = disagreements(x, y)
            (self.mismatched if beyond else self.close)[kind] += 1
            if beyond and len(self.examples) < 5:
                self.examples.append(f"{site} {kind} at {x.get('time_ns')}: {'; '.join(beyond[:3])} "
                                     f"(largest relative difference {rel:.3g})")

    def finish(self) -> None:
        for (_, kind), q in self._rec.items():
            self.missing[kind] += len(q)
        for (_, kind), q in self._rep.items():
            self.extra[kind] += len(q)

    def summary(self) -> dict:
        return {"identical": self.identical, "reproduced": self.reproduced, "matched": dict(self.matched),
                "close": dict(self.close), "mismatched": dict(self.mismatched),
                "missing": dict(self.missing), "extra": dict(self.extra), "examples": self.examples,
                "max_rel_diff": self.max_rel_diff}


def _max_rel_diff(x: Any, y: Any) -> float:
    """The largest relative difference between the numbers of two JSON values of one shape
    (inf where the shapes or the non-numbers differ)."""
    if isinstance(x, dict) and isinstance(y, dict):
        if x.keys() != y.keys():
            return math.inf
        return max((_max_rel_diff(x[k], y[k]) for k in x), default=0.0)
    if isinstance(x, list) and isinstance(y, list):
        if len(x) != len(y):
            return math.inf
        return max((_max_rel_diff(a, b) for a, b in zip(x, y, strict=True)), default=0.0)
    if isinstance(x, int | float) and isinstance(y, int | float) and not isinstance(x, bool):
        if x == y:
            return 0.0
        return abs(x - y) / max(abs(x), abs(y))
    return 0.0 if x == y else math.inf


class _CompareSink(NullSink):
    def __init__(self, comparison: Comparison):
        self.c = comparison

    def events(self, site, ev, recv_ns) -> None:
        self.c.replayed(site, ev)


# ---- the replay ------------------------------------------------------------------------------
@dataclass
class ReplayResult:
    files: list[str]
    truncated: dict[str, str]
    inputs: int
    samples: int
    accepted: int
    rejected: dict[str, int]
    estimates: int
    loads: int
    alerts: int
    first_ns: int | None
    last_ns: int | None
    wall_s: float
    comparison: dict | None = None
    #: the peak resident memory (MB) of the front's child process, where it ran (moorwatch.replay.front)
    front_peak_rss_mb: float | None = None

    @property
    def event_span_s(self) -> float:
        return 0.0 if self.first_ns is None or self.last_ns is None else (self.last_ns - self.first_ns) / NS

    @property
    def speed_factor(self) -> float:
        return self.event_span_s / self.wall_s if self.wall_s > 0 else float("inf")


class _Counter(NullSink):
    def __init__(self) -> None:
        self.estimates = self.loads = self.alerts = 0

    def events(self, site, ev, recv_ns) -> None:
        self.estimates += len(ev.estimates)
        self.loads += len(ev.loads)
        self.alerts += len(ev.alerts)


#: wind inputs fed to the monitor together in an unpaced replay: the estimator still takes them
#: one by one, in order, but the loads of all their updates are one vectorised step and the
#: sinks see the same records in the same order (the outputs are those of one at a time:
#: tests/test_replay.py compares them)
BATCH = 128


def front_in_child(paths: list[str | Path], speed: float | None) -> bool:
    """Whether :func:`replay` runs its front (the scan and the estimators) in a child process
    by default: an unpaced replay of logs of at least ``FRONT_MIN_BYTES`` in all."""
    total = 0
    for p in paths:
        try:
            total += Path(p).stat().st_size
        except OSError:
            pass  # replay() reports it
    return speed is None and total >= FRONT_MIN_BYTES


def out_in_child(paths: list[str | Path], speed: float | None) -> bool:
    """Whether a replay's own MCAP log (``replay --out``) is written by a child process of its
    own (:class:`~moorwatch.service.pipeline.sinks.McapSink`'s ``background``): only where a
    core is free for it. A long replay keeps two busy (its front's child and the loads); on two
    cores a writer's process beside them competes with both for the same CPU (the day's replay
    with ``--out`` on 0aa425c: 20.3 to 21.8 s with it, 19.8 to 23.1 s in process, alternating)
    and holds 27 MB more resident memory (181 against 154 MB in the three and the two processes;
    docs/performance.md, "Replay", has the current figures). The log is the same either way."""
    return usable_cores() > (2 if front_in_child(paths, speed) else 1)


def usable_cores() -> int:
    """The cores this process may run on: its CPU affinity where the system has one (Linux),
    else the machine's count (macOS, Windows)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)


class Pacer:
    """Paces a replay against the wall clock: ``speed`` recorded seconds per wall second (None:
    as fast as possible), by the inputs' recorded receive times (a sensor's clock, however
    wrong, cannot stall it). :meth:`wait` returns how long to wait before the input at t."""

    def __init__(self, speed: float | None):
        self.speed = speed
        self._origin: tuple[int, float] | None = None

    def wait(self, t_ns: int) -> float:
        if self.speed is None:
            return 0.0
        if self._origin is None:
            self._origin = (t_ns, time.perf_counter())
        return max(0.0, (t_ns - self._origin[0]) / NS / self.speed - (time.perf_counter() - self._origin[1]))

    def due(self, recv_ns: int, sleep: Callable[[float], object]) -> None:
        """Wait with ``sleep`` (seconds) until an input received at ``recv_ns`` is due."""
        ahead = self.wait(recv_ns)
        if ahead > 0:
            sleep(ahead)


def replay(paths: list[str | Path], sinks: list, config: ServiceConfig | None = None, *,
           sites: list[str] | None = None, start_ns: int | None = None, end_ns: int | None = None,
           speed: float | None = None, compare: bool = False, topic: str | None = None,
           mapping: FieldMapping | None = None,
           progress: Callable[[int, int, int | None], None] | None = None, front: bool | None = None) -> ReplayResult:
    """Replay ``paths`` in order through the pipeline into ``sinks`` (closed at the end).

    ``config``: None uses the configuration and models recorded in the first log (a foreign
    log then gets one default site named by ``sites[0]`` or 'replay'). ``sites``: only these.
    ``start_ns``/``end_ns``: only samples with start <= time < end (event time, ns). ``speed``:
    None as fast as possible, else event seconds per wall second. ``compare``: check the
    replay against the recorded outputs (meaningful with the recorded configuration).
    ``topic``/``mapping``: read a foreign log's JSON messages on ``topic``. ``progress(bytes
    done, bytes total, last event ns)`` is called as the scan advances. ``front``: the scan and
    the estimators in a child process (:mod:`moorwatch.replay.front`: the same outputs, on two
    cores); None: where the replay is unpaced and the logs are at least FRONT_MIN_BYTES."""
    files = [Path(p) for p in paths]
    for p in files:
        if not p.is_file():
            raise LogError(f"log {str(p)!r} does not exist")
    structures: dict = {}
    if config is None:
        cfg, models = (None, {}) if topic is not None else recorded_config(files[0])
        if cfg is None:
            if topic is None:
                raise LogError(f"log {str(files[0])!r} has no recorded configuration: give --config, or "
                                 "--topic and --fields for a log from another recorder")
            cfg = ServiceConfig(sites=[SiteConfig(id=(sites or ["replay"])[0])], mcap={"path": None})
        structures = recorded_structures(files[0], cfg, models)
    else:
        cfg = config
    if topic is not None and not sites:
        # a foreign log's samples belong to one site: the configuration's only one, or say which
        if len(cfg.sites) != 1:
            raise ConfigError(f"a log of another recorder (--topic) goes to one site: give --site, one of "
                              f"{[s.id for s in cfg.sites]}")
        sites = [cfg.sites[0].id]
    if sites:
        unknown = sorted(set(sites) - {s.id for s in cfg.sites})
        if unknown:
            raise ConfigError(f"--site {unknown}: not in the configuration; it has {[s.id for s in cfg.sites]}")
        cfg = cfg.model_copy(update={"sites": [s for s in cfg.sites if s.id in sites]})
    pipelines = build_pipelines(cfg, structures)
    counter = _Counter()
    comparison = Comparison() if compare else None
    all_sinks = [*sinks, counter] + ([_CompareSink(comparison)] if comparison else [])
    monitor = Monitor(pipelines, all_sinks, json.loads(cfg.model_dump_json()))
    wanted = set(pipelines)
    scans: list[Scan] = []
    total = sum(p.stat().st_size for p in files)
    n_inputs = n_samples = 0
    first = last = None
    wall0 = time.perf_counter()
    pacer = Pacer(speed)
    last_report = 0.0
    if front is None:
        front = front_in_child(files, speed)
    child = Front() if front else None

    def account(inputs: list[SiteInput], results: list) -> None:
        nonlocal n_samples, first, last
        for inp, result in zip(inputs, results, strict=True):
            if inp.site not in pipelines:
                continue
            n_samples += len(inp.samples)
            span = result.span  # the event span of the accepted samples (a wrong clock's do not stretch it)
            if span is not None:
                first = span[0] if first is None or span[0] < first else first
                last = span[1] if last is None or span[1] > last else last

    collector = quiet_collector()
    try:
        if child is not None:
            child.start(files=[str(p) for p in files], topic=topic, mapping=mapping, wanted=wanted, sites=sites,
                        start_ns=start_ns, end_ns=end_ns, recorded=comparison is not None,
                        estimators={s: p.estimator for s, p in pipelines.items()},
                        keep_samples=any(getattr(s, "wants_samples", True) for s in all_sinks), batch_max=BATCH)
            stream: Iterator[tuple] = iter(child)
        else:
            inline = events(files, scans, topic, mapping, wanted, sites, start_ns, end_ns, comparison is not None)
            stream = batched(inline, 1 if speed is not None else BATCH)
        for item in stream:
            kind = item[0]
            if kind == "batch":
                inputs = item[1]
                n_inputs += len(inputs)
                for inp in inputs:
                    pacer.due(inp.recv_ns, time.sleep)
                if child is not None:
                    account(inputs, monitor.feed_estimated(inputs, item[2]))
                else:
                    account(inputs, monitor.feed(inputs))
                if progress is not None and time.perf_counter() - last_report > 0.1:
                    last_report = time.perf_counter()
                    progress(item[3] if child is not None else position(scans, files), total, last)
            elif kind == "recorded":
                comparison.recorded(item[1])  # type: ignore[union-attr]
            elif kind == "silence":
                x = item[1]
                monitor.apply_silence(x.site, x.message, x.recv_ns)
            elif kind == "reject":
                x = item[1]
                n_inputs += 1
                monitor.record_rejected(x.site, x.reason, x.detail, x.time_ns, x.payload, x.recv_ns, x.count)
            else:  # 'empty': a wind input with no sample in the time range
                n_inputs += 1
        if child is not None:
            scans = child.scans
    finally:
        if child is not None:
            child.close()
        monitor.close()
        restore_collector(collector)
    if comparison is not None:
        comparison.finish()
    if progress is not None:
        progress(total, total, last)
    if n_samples == 0:
        what = f"topic {topic!r}" if topic else "the moorwatch wind channels (/<site>/wind)"
        seen = sorted(set().union(*(s.topics_seen for s in scans)))
        why = (f"{sum(s.messages for s in scans)} messages on {what} but no usable sample (rejected: "
               f"{dict(monitor.rejections)})" if any(s.messages for s in scans) else f"no messages on {what}")
        raise LogError(f"log(s) {', '.join(map(str, files))}: nothing usable: {why}; topics in the log: {seen}; "
                         "for another recorder's log give --topic and --fields (see `moorwatch replay --help`)")
    return ReplayResult(
        files=[str(p) for p in files], truncated={str(s.path): s.error or "" for s in scans if s.truncated},
        inputs=n_inputs, samples=n_samples, accepted=monitor.counts.accepted, rejected=dict(monitor.rejections),
        estimates=counter.estimates, loads=counter.loads, alerts=counter.alerts, first_ns=first, last_ns=last,
        wall_s=time.perf_counter() - wall0, comparison=comparison.summary() if comparison else None,
        front_peak_rss_mb=child.peak_rss_mb if child is not None else None)
