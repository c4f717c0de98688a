"""Replaying an untrusted log: a crafted recorded configuration reads no file, costs bounded
memory and time, and a failed replay writes nothing; the report survives odd names."""

from __future__ import annotations

import json

import pytest

from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
from moorwatch.replay.errors import LogError
from moorwatch.replay.report import write_report
from moorwatch.replay.run import replay
from moorwatch.service.cli.main import main
from moorwatch.service.pipeline.protocol import SonicSample
from moorwatch.service.pipeline.sinks import McapSink

T0 = 1_800_000_000 * 10**9


def _log(path, site: dict, models: dict | None = None, seconds: float = 20.0) -> None:
    """A moorwatch log whose recorded configuration has one site ``site`` (raw JSON, unvalidated,
    as a crafted file would hold it) and some wind."""
    conf = {"sites": [{"id": "s", **site}], "mcap": {"path": None}}
    meta = {"configuration": {"json": json.dumps(conf)}}
    if models is not None:
        meta["models"] = models
    sink = McapSink(path, metadata=meta)
    for b in scenario_blocks(Scenario("u", (Segment(seconds, 12.0, None, 0.1),)), 20.0, 1, T0):
        samples = [SonicSample(time_ns=int(t), u_m_s=float(u), v_m_s=float(v), w_m_s=float(w))
                   for t, u, v, w in zip(b.time_ns, b.u_m_s, b.v_m_s, b.w_m_s, strict=True)]
        sink.samples("s", samples, int(b.time_ns[-1]) + 10**8)
    sink.close()


@pytest.mark.parametrize("model", ["/etc/passwd", "/dev/zero"])
def test_a_model_file_named_in_a_log_is_never_read(tmp_path, capsys, model):
    path = tmp_path / "crafted.mcap"
    _log(path, {"model": model}, models={})
    with pytest.raises(LogError, match="never read from disk"):
        replay([path], [])
    out = tmp_path / "out.mcap"
    assert main(["replay", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "never read from disk" in err and "root:" not in err
    assert not out.exists()  # nothing written on failure


@pytest.mark.parametrize("site, needle", [({"window_s": 1e9}, "window_s"), ({"cadence_s": 1e-4}, "cadence_s"),
                                          ({"window_s": 3600, "rate_hz": 1000}, "window_s x rate_hz")])
def test_a_recorded_configuration_is_bounded(tmp_path, site, needle):
    path = tmp_path / "crafted.mcap"
    _log(path, site)
    with pytest.raises(LogError, match=f"recorded configuration is not valid.*{needle}"):
        replay([path], [])


def test_the_report_survives_a_component_name_with_a_slash(tmp_path):
    path = tmp_path / "odd.mcap"
    sink = McapSink(path)
    load = {"v": 1, "site": "s", "time_ns": T0, "exposure_s": 600.0, "wind_m_s": 12.0, "sigma_u_m_s": 1.0,
            "sigma_v_m_s": 0.8, "sigma_w_m_s": 0.5, "method": "complex",
            "components": [{"component": "line/1", "unit": "N", "static": 1.0, "rms": 1.0, "design": 4.0,
                            "upcrossing_rate_hz": 0.1, "limit": 10.0, "p_overload": 0.5, "p_slack": 0.2,
                            "p_overload_now": 0.1, "p_slack_now": 0.1, "expected_max": 3.0, "linear_valid": True}]}
    sink._write("/s/loads", "moorwatch.Loads", {}, json.dumps(load).encode(), T0, T0)
    sink.close()
    out = write_report(path, tmp_path / "report")
    assert "line/1" in (out / "report.html").read_text()
