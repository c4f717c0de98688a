"""The layers as imports: no cycles among the project's modules, and replay and the pipeline
import without Zenoh (and without Rerun), as docs/architecture.md says."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("model", "service", "replay")  # installed as moorwatch.model, moorwatch.service, moorwatch.replay


def _modules() -> dict[str, Path]:
    """Every project module by its import name (moorwatch.<folder>.<...>) -> its file."""
    mods = {}
    for folder in FOLDERS:
        for f in (ROOT / folder).rglob("*.py"):
            parts = ["moorwatch", *f.relative_to(ROOT).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            mods[".".join(parts)] = f
    return mods


def _graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (module level and inside functions)."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, f in mods.items():
        for node in ast.walk(ast.parse(f.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            # a submodule's import of its own package is Python's (the package is always first)
            graph[m] |= {n for n in names if n in mods and n != m and not m.startswith(n + ".")}
    return graph


def test_the_project_has_no_import_cycles():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycle = stack[stack.index(n):] + [n]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_the_numerical_core_imports_nothing_above_it():
    graph = _graph()
    for m, deps in graph.items():
        if m.startswith("moorwatch.model"):
            assert all(d.startswith("moorwatch.model") for d in deps), (m, deps)


def test_zenoh_is_imported_only_by_the_live_service_its_fleet_and_the_simulator():
    for m, f in _modules().items():
        tree = ast.parse(f.read_text())
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        if any(x.split(".")[0] == "zenoh" for x in names):
            assert m in ("moorwatch.service.live", "moorwatch.service.fleet", "moorwatch.service.simulate"), m


def test_the_background_mcap_writer_starts_on_mcap_alone():
    """The child process of a background MCAP log imports its module only: no project module,
    and none of numpy, scipy, pydantic (it starts in a fraction of a second, not the second the
    model's imports take)."""
    import subprocess
    import sys

    code = ("import sys; import moorwatch.service.pipeline.mcapfile; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numpy', 'scipy', 'pydantic', 'zenoh') "
            "or (m.startswith('moorwatch.') and m.count('.') > 2)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['moorwatch.service.pipeline.mcapfile']"
    assert _graph()["moorwatch.service.pipeline.mcapfile"] == set()


def test_the_replay_front_process_imports_no_scipy():
    """The replay's front process (the scan, the records' validation, every site's estimator)
    imports none of scipy: scipy.fft alone is 25 MB of resident memory and 0.19 s, which the
    replay's two processes together cannot spare under issue 15's 150 MB."""
    code = (
        "import sys\n"
        "import numpy as np\n"
        "import moorwatch.replay.front\n"
        "from moorwatch.model.wind import NS, SampleBatch, WindEstimator\n"
        "est = WindEstimator('s', 20.0, window_s=60.0, scale_every_s=30.0)\n"
        "rng, t0, scales = np.random.default_rng(1), 1_800_000_000 * NS, 0\n"
        "for k in range(240):  # four minutes of one-second blocks: estimates and integral scales\n"
        "    t = t0 + (k * 20 + np.arange(20)) * (NS // 20)\n"
        "    u = 10.0 + np.cumsum(rng.standard_normal(20)) * 0.1\n"
        "    v, w = rng.standard_normal(20) * 0.3, rng.standard_normal(20) * 0.2\n"
        "    fed = est.feed(SampleBatch(t.astype(np.int64), u, v, w))\n"
        "    scales += sum(e.integral_time_s is not None for e in fed.estimates)\n"
        "print(scales > 0, sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True []"


def test_every_package_is_installed_under_the_one_import_name():
    """pyproject.toml lists every folder with an __init__.py as moorwatch.<folder path>, so that
    a wheel holds them all and nothing else."""
    import tomllib

    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = {".".join(["moorwatch", *f.parent.relative_to(ROOT).parts])
             for folder in FOLDERS for f in (ROOT / folder).rglob("__init__.py")}
    assert set(tool["packages"]) == found
    assert tool["package-dir"] == {f"moorwatch.{f}": f for f in FOLDERS}


def test_the_bare_folder_names_are_not_importable_once_installed(tmp_path):
    """Outside the source tree, only moorwatch.* imports: the project adds no generic top-level
    names (model, service, replay) to the environment."""
    code = ("import importlib.util\n"
            "import moorwatch.model, moorwatch.service, moorwatch.replay, moorwatch.service.cli.main\n"
            "from moorwatch.service.pipeline.modelfile import default_model_text\n"
            "assert 'gross_lift_n' in default_model_text()  # the embedded model, found by the installed name\n"
            "print([n for n in ('model', 'service', 'replay') if importlib.util.find_spec(n) is not None])\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_replay_and_the_pipeline_import_with_zenoh_and_rerun_unimportable():
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('zenoh', 'rerun'):\n"
        "            raise ImportError(f'{name} is blocked for this test')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import moorwatch.replay.run, moorwatch.replay.report, moorwatch.replay.sources\n"
        "import moorwatch.service.pipeline.site, moorwatch.service.pipeline.monitor\n"
        "import moorwatch.service.pipeline.sinks, moorwatch.service.pipeline.protocol\n"
        "from moorwatch.service.pipeline.sites import build_pipelines\n"
        "from moorwatch.service.pipeline.config import load_config\n"
        "pipes = build_pipelines(load_config(None, sites=[{'id': 's'}]))\n"
        "assert list(pipes) == ['s']\n"
        "assert 'zenoh' not in sys.modules and 'rerun' not in sys.modules\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_the_replay_command_imports_neither_zenoh_nor_rich_off_a_terminal(tmp_path):
    """`moorwatch replay` (and --out) runs without Zenoh's import (3.6 MB of resident memory;
    the live commands' module is not imported for it), without pydantic-settings' (14 MB with
    asyncio: a log's recorded configuration reads nothing from the environment) and, where
    stderr is no terminal, without rich's (6 MB), whose progress bar would draw nothing there."""
    log, out_log = str(ROOT / "tests" / "data" / "golden.mcap"), str(tmp_path / "o.mcap")
    code = (
        "import sys\n"
        "from moorwatch.service.cli.main import main\n"
        f"rc = main(['replay', {log!r}, '--out', {out_log!r}])\n"
        "print(rc, sorted({m.split('.')[0] for m in sys.modules} & {'zenoh', 'rich', 'rerun', 'pydantic_settings'}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "0 []"
    assert (tmp_path / "o.mcap").stat().st_size > 0
