"""The layers as imports: no cycles among the project's modules, and replay and the pipeline
import without Zenoh (and without Rerun), as docs/architecture.md says."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("model", "service", "replay")


def _graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (module level and inside functions)."""
    mods = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).glob("*.py"):
            name = f"{pkg}.{f.stem}" if f.stem != "__init__" else pkg
            mods[name] = f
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
        if m.startswith("model"):
            assert all(d.startswith("model") for d in deps), (m, deps)


def test_replay_and_the_pipeline_import_with_zenoh_and_rerun_unimportable():
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('zenoh', 'rerun'):\n"
        "            raise ImportError(f'{name} is blocked for this test')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import replay.run, replay.report, replay.sources, service.sites, service.pipeline, service.monitor\n"
        "import service.sinks, service.config, service.protocol\n"
        "from service.sites import build_pipelines\n"
        "from service.config import load_config\n"
        "pipes = build_pipelines(load_config(None, sites=[{'id': 's'}]))\n"
        "assert list(pipes) == ['s']\n"
        "assert 'zenoh' not in sys.modules and 'rerun' not in sys.modules\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
