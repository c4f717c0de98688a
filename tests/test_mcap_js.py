"""The MCAP log opens in the independent @mcap/core reader (TypeScript, from the npm registry)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader

from moorwatch.service.pipeline.sinks import McapSink
from tests.test_sinks import run_pipeline

JS = Path(__file__).resolve().parent / "js"
pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def reader_dir():
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node and npm are needed for the @mcap/core reader")
    if not (JS / "node_modules" / "@mcap" / "core").exists():
        # versions pinned in tests/js/package.json; no lock file is written
        subprocess.run(["npm", "install", "--no-package-lock", "--no-audit", "--no-fund", "--silent"], cwd=JS,
                       check=True, timeout=240)
    return JS


def test_log_reads_the_same_in_the_typescript_reader(tmp_path, reader_dir):
    path = tmp_path / "js.mcap"
    sink = McapSink(path)
    run_pipeline([sink])
    sink.rejected("s1", "malformed_json", "not JSON", None, b"{x", 5)
    sink.close()
    out = subprocess.run(["node", str(reader_dir / "count_mcap.mjs"), str(path)], capture_output=True, text=True,
                         check=True, timeout=60)
    js_counts = json.loads(out.stdout)
    py_counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for _, ch, _m in make_reader(f).iter_messages():
            py_counts[ch.topic] = py_counts.get(ch.topic, 0) + 1
    assert js_counts == py_counts and sum(py_counts.values()) > 100
