"""Shared fixtures: the default model and small hand-made models."""

from __future__ import annotations

import copy
import os
import tomllib

# one BLAS thread, as the moorwatch command sets it (service/cli/main.py): the service subprocesses the
# tests start and this process then round alike, and replays compare bit for bit
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest

from moorwatch.model.analysis import prepare
from moorwatch.model.spec import parse_model_dict
from moorwatch.service.pipeline.modelfile import default_model_text, load_model

# Test kinds (markers, registered in pyproject.toml): `make check` runs the unit tests, `make test`
# (CI) every kind. A module's kind is set here, in one place, so that a newcomer sees the split:
# - integration: real Zenoh sessions and routers on loopback, real MCAP and .rrd files, the
#   TypeScript reader, TLS certificates;
# - system: real time or whole processes (the minute-long load test, SIGKILL and SIGTERM of a
#   running service, the whole demo);
# - slow: unit tests that take over about five seconds (extended-precision and Monte Carlo
#   checks), left out of `make check` as well;
# - unit: everything else (pure functions and in-process pipelines).
INTEGRATION = {"test_live", "test_security", "test_replay", "test_mcap_js", "test_sinks", "test_config", "test_study",
               "test_untrusted_logs", "test_alertmanager", "test_silences", "test_replay_front"}
SYSTEM = {"test_load", "test_robustness", "test_report", "test_alerting_service", "test_views", "test_fleet",
          "test_readme"}
SLOW_UNIT = {"test_exceedance_monte_carlo", "test_monte_carlo", "test_band_coverage"}
SLOW_TESTS = {"test_direct_solve_against_a_30_digit_solve", "test_pipeline_with_the_table_matches_the_exact_pipeline"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        if module in SYSTEM:
            item.add_marker(pytest.mark.system)
        elif module in INTEGRATION:
            item.add_marker(pytest.mark.integration)
        elif module in SLOW_UNIT or item.originalname in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
        else:
            item.add_marker(pytest.mark.unit)



@pytest.fixture(scope="session")
def demo_log(tmp_path_factory):
    """The whole demo, once per session (router, simulator and service, 150 times real time):
    (the MCAP log's path, the demo's summary); its .rrd lies beside the log."""
    from moorwatch.service.cli.commands import demo

    out = tmp_path_factory.mktemp("demo")
    summary = demo(str(out), speed=150.0, live=False)
    return out / "moorwatch-demo.mcap", summary


@pytest.fixture(scope="session")
def default_spec():
    return load_model(None)


@pytest.fixture(scope="session")
def default_structure(default_spec):
    return prepare(default_spec)


@pytest.fixture()
def default_dict():
    return tomllib.loads(default_model_text())


FREE_X_ONLY = ["y", "z", "rx", "ry", "rz"]


def chain_dict(masses_kg=(1.0, 1.0), springs_n_m=(1.0, 1.0, 0.0), damping=()) -> dict:
    """Masses on a line along X joined by springs: ground - k0 - m0 - k1 - m1 (- k2 - ground).
    Only the x translations are free. ``damping``: (node index, c) dampers to ground."""
    n = len(masses_kg)
    d = {
        "model": {"name": "chain"},
        "nodes": [{"id": f"n{i}", "xyz_m": [float(i), 0.0, 0.0]} for i in range(n)],
        "masses": [{"id": f"m{i}", "node": f"n{i}", "mass_kg": m} for i, m in enumerate(masses_kg)],
        "supports": [{"node": f"n{i}", "fixed": FREE_X_ONLY} for i in range(n)],
        "springs": [],
        "dampers": [{"id": f"c{i}", "node": f"n{i}", "dof": "x", "damping": c} for i, c in damping],
        "aero": {"reference_area_m2": 1.0, "reference_length_m": 1.0, "center_of_pressure": "n0",
                 "center_of_buoyancy": "n0", "gross_lift_n": 0.0, "cx0": 0.0, "y_beta": 0.0,
                 "z_alpha": 0.0, "weathercock_spring": False},
        "outputs": [],
    }
    ks = list(springs_n_m)
    if ks[0]:
        d["springs"].append({"id": "k0", "node": "n0", "dof": "x", "stiffness": ks[0]})
    for i in range(1, n):
        if ks[i]:
            d["springs"].append({"id": f"k{i}", "node": f"n{i}", "node_j": f"n{i - 1}", "dof": "x",
                                 "stiffness": ks[i]})
    if len(ks) > n and ks[n]:
        d["springs"].append({"id": f"k{n}", "node": f"n{n - 1}", "dof": "x", "stiffness": ks[n]})
    d["outputs"] = [{"name": s["id"], "kind": "spring", "element": s["id"]} for s in d["springs"]]
    return d


@pytest.fixture()
def chain():
    return chain_dict


def spec_of(d: dict):
    return parse_model_dict(copy.deepcopy(d), "test")
