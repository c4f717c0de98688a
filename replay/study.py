"""Studies: many logs replayed through a what-if configuration, fanned out over a Dask cluster,
their summaries merged into one comparison against what the logs recorded.

A study is a list of :class:`StudyTask` (one per log file, or per log file and site: the sites of
a log are independent in the pipeline, so the split changes nothing in the numbers). Each task
(:func:`run_task`, plain Python: it runs the same in this process or on a Dask worker) replays
its log through :func:`moorwatch.replay.run.replay` into a what-if log of its own, then reads
that log and the recorded one with :class:`moorwatch.replay.stats.LogStats`. :func:`merge`
puts the tasks' results together in task order, so that the merged study is the same whatever
ran where and in what order (tested: a 2-worker ``LocalCluster`` against one after another).

:func:`run_study` runs the tasks one after another (``workers=0``), on a ``LocalCluster`` of
``workers`` processes, or on the cluster whose scheduler is at ``scheduler``. Dask is imported
only there.
"""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from moorwatch.replay.errors import LogError
from moorwatch.replay.run import recorded_config, replay, replay_metadata
from moorwatch.replay.stats import LogStats
from moorwatch.service.pipeline.config import ServiceConfig


class StudyError(LogError):
    """A study that could not run: which task, on which worker, and why."""


@dataclass(frozen=True)
class StudyTask:
    """One replay of a study: ``log`` (path), ``site`` (None: every site the configuration has),
    ``out`` (the what-if log it writes)."""

    log: str
    site: str | None
    out: str

    @property
    def name(self) -> str:
        return Path(self.log).name + (f" [{self.site}]" if self.site else "")


def plan(logs: list[str | Path], out_dir: str | Path, split: str = "file",
         config: ServiceConfig | None = None) -> list[StudyTask]:
    """The tasks of a study of ``logs``, what-if logs under ``out_dir``. ``split``: 'file' (one
    task per log) or 'site' (one per log and site: the sites the configuration has, else those
    the log recorded)."""
    if split not in ("file", "site"):
        raise StudyError(f"study split {split!r}: expected 'file' or 'site'")
    out = Path(out_dir)
    tasks: list[StudyTask] = []
    seen: set[str] = set()
    for log in logs:
        p = Path(log)
        if not p.is_file():
            raise StudyError(f"study: log {str(p)!r} does not exist")
        stem = p.stem
        while stem in seen:  # two logs of one name from different folders
            stem += "_"
        seen.add(stem)
        if split == "file":
            tasks.append(StudyTask(str(p), None, str(out / f"{stem}.whatif.mcap")))
            continue
        cfg = config or recorded_config(p)[0]
        if cfg is None:
            raise StudyError(f"study: log {str(p)!r} has no recorded configuration: give --config")
        tasks += [StudyTask(str(p), s.id, str(out / f"{stem}.{s.id}.whatif.mcap")) for s in cfg.sites]
    return tasks


def run_task(task: StudyTask, config_json: str | None, front: bool | None = None) -> dict:
    """One task: its replay (``config_json``: the what-if configuration as JSON; None: the one
    recorded in the log) into its what-if log, and both logs' summaries (restricted to the
    task's site). Returns plain data; the wall time is kept apart (``timing``) since it is the
    only part that depends on where the task ran. ``front``: the replay's (None: its default,
    a child process on the other core for a long log; a Dask worker passes False, since the
    cluster's workers already hold the cores)."""
    from moorwatch.service.pipeline.sinks import McapSink

    cfg = ServiceConfig.model_validate_json(config_json) if config_json else None
    rec_cfg, models = recorded_config(task.log)
    eff = cfg or rec_cfg
    if eff is None:
        raise StudyError(f"log {task.log!r} has no recorded configuration: give the study a configuration")
    if task.site is not None:
        eff = eff.model_copy(update={"sites": [s for s in eff.sites if s.id == task.site]})
    Path(task.out).parent.mkdir(parents=True, exist_ok=True)
    sink = McapSink(task.out, metadata=replay_metadata(eff, models, [task.log]), log_time="event")
    t0 = time.perf_counter()
    try:
        res = replay([task.log], [sink], cfg, sites=[task.site] if task.site else None, front=front)
    except BaseException:
        sink.discard()
        raise
    wall = time.perf_counter() - t0
    whatif = LogStats([task.out]).summary()["sites"]
    recorded = LogStats([task.log]).summary()["sites"]
    sites = sorted(whatif) if task.site is None else [task.site]
    return {"task": asdict(task), "name": task.name,
            "replay": {"samples": res.samples, "accepted": res.accepted, "rejected": res.rejected,
                       "estimates": res.estimates, "loads": res.loads, "alerts": res.alerts,
                       "first_ns": res.first_ns, "last_ns": res.last_ns, "truncated": res.truncated},
            "sites": {s: {"recorded": _brief(recorded.get(s)), "whatif": _brief(whatif.get(s))} for s in sites},
            "timing": {"wall_s": wall}}


def _brief(s: dict | None) -> dict | None:
    """What a study compares of one site's summary."""
    if s is None:
        return None
    keys = ("first_ns", "last_ns", "duration_s", "accepted", "loads", "alerts_fired", "alerts_cleared",
            "conditions_fired", "conditions_reached_critical", "firing_at_end", "highest", "time_above_s",
            "time_outside_linear_model_s", "peak_wind", "thresholds")
    return {k: s.get(k) for k in keys}


def merge(results: list[dict]) -> dict:
    """The tasks' results as one study, in task order: every task's rows, and per site over all
    its logs the alerts fired, the highest probability of each component and kind, and the time
    above each threshold, recorded against what-if."""
    sites: dict[str, dict] = {}
    for r in results:
        for site, both in r["sites"].items():
            acc = sites.setdefault(site, {"logs": 0, "recorded": _empty(), "whatif": _empty()})
            acc["logs"] += 1
            for side in ("recorded", "whatif"):
                _add(acc[side], both.get(side))
    return {"tasks": [{k: r[k] for k in ("name", "task", "replay", "sites")} for r in results], "sites": sites}


def _empty() -> dict:
    return {"duration_s": 0.0, "alerts_fired": 0, "conditions_fired": 0, "conditions_reached_critical": 0,
            "highest": {}, "time_above_s": {}}


def _add(acc: dict, s: dict | None) -> None:
    if s is None:
        return
    acc["duration_s"] += s.get("duration_s") or 0.0
    for k in ("alerts_fired", "conditions_fired", "conditions_reached_critical"):
        acc[k] += s.get(k) or 0
    for k, h in (s.get("highest") or {}).items():
        if h.get("p") is not None and (k not in acc["highest"] or h["p"] > acc["highest"][k]["p"]):
            acc["highest"][k] = h
    for k, v in (s.get("time_above_s") or {}).items():
        acc["time_above_s"][k] = acc["time_above_s"].get(k, 0.0) + v


def run_study(tasks: list[StudyTask], config: ServiceConfig | None = None, *, workers: int = 2,
              scheduler: str | None = None, connect_timeout_s: float = 10.0,
              progress: Callable[[int, int, str], None] | None = None) -> tuple[dict, dict]:
    """Run ``tasks`` (see the module docstring) and merge them: returns (the merged study, the
    timing: per task its wall time and worker, and the whole run's). ``workers`` 0 runs them one
    after another here; else on a ``LocalCluster`` of that many single-threaded processes, or on
    the cluster at ``scheduler`` (``tcp://host:8786``; given up after ``connect_timeout_s``
    seconds). ``progress(done, total, name)`` after
    each task. A task that fails raises :class:`StudyError` naming the log, the worker and the
    reason; the other tasks are cancelled."""
    cfg_json = config.model_dump_json() if config is not None else None
    t0 = time.perf_counter()
    results: list[dict | None] = [None] * len(tasks)
    where: list[str] = ["here"] * len(tasks)
    if workers == 0 and scheduler is None:
        for i, t in enumerate(tasks):
            try:
                results[i] = run_task(t, cfg_json)
            except Exception as exc:
                raise StudyError(f"study: the replay of {t.name} failed: {type(exc).__name__}: {exc}") from exc
            if progress:
                progress(i + 1, len(tasks), t.name)
    else:
        _on_cluster(tasks, cfg_json, workers, scheduler, connect_timeout_s, results, where, progress)
    done = [r for r in results if r is not None]
    timing = {"wall_s": time.perf_counter() - t0, "workers": workers if scheduler is None else scheduler,
              "tasks": [{"name": r["name"], "wall_s": r["timing"]["wall_s"], "worker": w}
                        for r, w in zip(done, where, strict=True)]}
    return merge(done), timing


def _on_worker(task: StudyTask, config_json: str | None) -> dict:
    """:func:`run_task` on a Dask worker: its result with the worker's address, or the error
    and the worker (so that the study can say where it failed; an erred future has no worker)."""
    from distributed import get_worker

    addr = get_worker().address
    try:
        return {"result": run_task(task, config_json, front=False), "worker": addr}
    except Exception as exc:  # noqa: BLE001 (any failure of a task is reported, with its worker, by the study)
        return {"error": f"{type(exc).__name__}: {exc}", "worker": addr}


def _on_cluster(tasks, cfg_json, workers, scheduler, connect_timeout_s, results, where, progress) -> None:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:  # a dependency of moorwatch: only a broken install lacks it
        raise StudyError(f"study: dask.distributed is not importable ({exc})") from exc
    import dask

    cluster = None
    try:
        if scheduler is None:
            # the workers' statistical profiler samples the running task's stack every 10 ms: a
            # third of a pure-Python replay's time on this machine (bench_replay.py --study)
            dask.config.set({"distributed.worker.profile.enabled": False})
            # processes, one thread each: the replays are numpy and Python, held by the GIL otherwise
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=f"{connect_timeout_s}s")
            except (OSError, TimeoutError) as exc:
                raise StudyError(f"study: no Dask scheduler answered at {scheduler!r}: {exc}") from exc
        with client:
            futures = {client.submit(_on_worker, t, cfg_json, key=f"moorwatch-study-{i}-{t.name}", pure=False): i
                       for i, t in enumerate(tasks)}
            done = 0
            for fut in as_completed(futures):
                i = futures[fut]
                if fut.status != "finished":  # the worker itself failed (died, or could not run it)
                    exc = fut.exception()
                    why = "".join(traceback.format_exception(exc)).strip().splitlines()[-1] if exc else "?"
                    got = {"error": why, "worker": "?"}
                else:
                    got = fut.result()
                if "error" in got:
                    for f in futures:
                        f.cancel()
                    raise StudyError(f"study: the replay of {tasks[i].name} failed on a Dask worker {got['worker']}: "
                                     f"{got['error']}")
                results[i], where[i] = got["result"], got["worker"]
                done += 1
                if progress:
                    progress(done, len(tasks), tasks[i].name)
    finally:
        if cluster is not None:
            cluster.close()


def study_text(study: dict) -> str:
    """The merged study as text tables: per site, recorded against what-if over all its logs;
    then one row per task."""
    import io

    from rich.console import Console
    from rich.table import Table

    console = Console(record=True, width=140, file=io.StringIO())
    for site, s in sorted(study["sites"].items()):
        a, b = s["recorded"], s["whatif"]
        t = Table(title=f"{site}: {s['logs']} log(s), {a['duration_s'] / 3600:.2f} h recorded | what-if")
        for col in ("component / kind", "highest P recorded", "highest P what-if", "above warning recorded (s)",
                    "above warning what-if (s)"):
            t.add_column(col, justify="right")
        for k in sorted(set(a["highest"]) | set(b["highest"])):
            pa, pb = a["highest"].get(k, {}).get("p"), b["highest"].get(k, {}).get("p")
            wa, wb = a["time_above_s"].get(f"{k}/warning", 0.0), b["time_above_s"].get(f"{k}/warning", 0.0)
            t.add_row(k, "-" if pa is None else f"{pa:.3g}", "-" if pb is None else f"{pb:.3g}", f"{wa:.0f}",
                      f"{wb:.0f}")
        t.add_row("alerts fired", str(a["alerts_fired"]), str(b["alerts_fired"]), "", "")
        t.add_row("conditions fired (reached critical)",
                  *(f"{x['conditions_fired']} ({x['conditions_reached_critical']})" for x in (a, b)), "", "")
        console.print(t)
    t = Table("task", "samples", "accepted", "loads", "alert transitions", "what-if log", title="tasks")
    for r in study["tasks"]:
        x = r["replay"]
        t.add_row(r["name"], str(x["samples"]), str(x["accepted"]), str(x["loads"]), str(x["alerts"]),
                  Path(r["task"]["out"]).name)
    console.print(t)
    return console.export_text()


def study_plot(study: dict, site: str, path: Path) -> Path:
    """One site's highest probability per component and kind over all its logs, recorded against
    what-if, as bars on a log scale (a bar at the floor: never above 1e-8)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from moorwatch.replay.plots import P_FLOOR

    s = study["sites"][site]
    keys = sorted(set(s["recorded"]["highest"]) | set(s["whatif"]["highest"]))
    y = np.arange(len(keys))
    fig, ax = plt.subplots(figsize=(8.5, 0.32 * len(keys) + 1.6), layout="constrained")
    for dy, side, colour in ((-0.2, "recorded", "#878787"), (0.2, "whatif", "#b2182b")):
        p = [max((s[side]["highest"].get(k) or {}).get("p") or 0.0, P_FLOOR) for k in keys]
        ax.barh(y + dy, p, height=0.38, color=colour,
                label="recorded" if side == "recorded" else "what-if")
    ax.set_xscale("log")
    ax.set_xlim(P_FLOOR, 1.5)
    ax.set_yticks(y, keys)
    ax.invert_yaxis()
    ax.set_xlabel("highest probability over the logs (the rule's basis)")
    ax.set_title(f"{site}: {s['logs']} log(s), {s['recorded']['duration_s'] / 3600:.2f} h; alerts fired "
                 f"{s['recorded']['alerts_fired']} recorded, {s['whatif']['alerts_fired']} what-if", fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax.grid(axis="x", alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def study_html(study: dict, plots: dict[str, Path]) -> str:
    """The study as one self-contained page: per site its plot and table, then the tasks."""
    import base64
    import html

    esc = html.escape
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>moorwatch study</title><style>"
             "body{font-family:sans-serif;margin:2em;max-width:1150px}table{border-collapse:collapse}"
             "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}th{background:#eee}img{max-width:100%}"
             "</style></head><body><h1>moorwatch study</h1>",
             f"<p>{len(study['tasks'])} replays, each through the what-if configuration, against what each log "
             "recorded. Probabilities are the highest the site's rules read over all its logs.</p>"]
    for site, s in sorted(study["sites"].items()):
        a, b = s["recorded"], s["whatif"]
        parts.append(f"<h2>{esc(site)}</h2>")
        if site in plots:
            data = base64.b64encode(plots[site].read_bytes()).decode()
            parts.append(f"<img alt='{esc(site)}' src='data:image/png;base64,{data}'>")
        parts.append("<table><tr><th>component / kind</th><th>highest P recorded</th><th>highest P what-if</th>"
                     "<th>above warning recorded</th><th>above warning what-if</th></tr>")
        for k in sorted(set(a["highest"]) | set(b["highest"])):
            pa, pb = a["highest"].get(k, {}).get("p"), b["highest"].get(k, {}).get("p")
            wa, wb = a["time_above_s"].get(f"{k}/warning", 0.0), b["time_above_s"].get(f"{k}/warning", 0.0)
            parts.append(f"<tr><td>{esc(k)}</td><td>{'-' if pa is None else f'{pa:.3g}'}</td>"
                         f"<td>{'-' if pb is None else f'{pb:.3g}'}</td><td>{wa:.0f} s</td><td>{wb:.0f} s</td></tr>")
        parts.append(f"<tr><td>alerts fired</td><td>{a['alerts_fired']}</td><td>{b['alerts_fired']}</td>"
                     "<td></td><td></td></tr></table>")
    parts.append("<h2>Tasks</h2><table><tr><th>task</th><th>samples</th><th>accepted</th><th>loads</th>"
                 "<th>alert transitions</th><th>what-if log</th></tr>")
    for r in study["tasks"]:
        x = r["replay"]
        parts.append(f"<tr><td>{esc(r['name'])}</td><td>{x['samples']}</td><td>{x['accepted']}</td>"
                     f"<td>{x['loads']}</td><td>{x['alerts']}</td><td>{esc(Path(r['task']['out']).name)}</td></tr>")
    parts.append("</table></body></html>")
    return "\n".join(parts)


def write_study(study: dict, timing: dict, out_dir: str | Path) -> list[Path]:
    """``study.json`` (the merged study and the timing apart), ``study.txt`` (:func:`study_text`),
    ``study.html`` (:func:`study_html`, with a plot per site, ``study-<site>.png``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.json").write_text(json.dumps({"study": study, "timing": timing}, indent=1) + "\n")
    (out / "study.txt").write_text(study_text(study))
    plots = {site: study_plot(study, site, out / f"study-{site}.png") for site, s in study["sites"].items()
             if s["recorded"]["highest"] or s["whatif"]["highest"]}  # a site of rejections alone has none
    (out / "study.html").write_text(study_html(study, plots))
    return [out / "study.json", out / "study.txt", out / "study.html", *plots.values()]
