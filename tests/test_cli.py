"""`moorwatch analyze` as a user runs it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from moorwatch.service.cli.main import main
from moorwatch.service.pipeline.errors import ConfigError


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_analyze_json_has_the_documented_shape(capsys):
    code, out, _ = run(capsys, "analyze", "--json")
    assert code == 0
    data = json.loads(out)
    assert data["wind_m_s"] == 20.0 and data["turbulence_rms_m_s"] == 1.5 and data["method"] == "complex"
    assert [m["number"] for m in data["modes"]] == list(range(1, 11))
    for m in data["modes"]:
        assert {"number", "description", "omega_rad_s", "damping_ratio"} <= set(m)
    names = [ld["component"] for ld in data["loads"]]
    assert names == ["nose_axial", "nose_vertical", "nose_lateral", "line_1", "line_2", "line_3", "line_4",
                     "spring_line", "boom_torque"]
    for ld in data["loads"]:
        assert {"component", "unit", "static", "rms", "design", "upcrossing_rate_hz"} <= set(ld)
    assert data["loads"][-1]["unit"] == "N m"


def test_analyze_tables_and_plots(capsys, tmp_path):
    code, out, err = run(capsys, "analyze", "--wind", "15", "--turbulence", "1.2", "--plots", str(tmp_path))
    assert code == 0
    assert "Table 2" in out and "Table 3" in out and "Weathervane" in out and "nose_axial" in out
    for name in ("mode_shapes.png", "force_spectra.png", "displacement_spectra.png", "nose_force_spectra.png",
                 "boom_torque_spectra.png", "line_force_spectra.png"):
        f = tmp_path / name
        assert f.exists() and f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "sweep.png").exists()  # only a sweep draws over wind speed


def test_plot_titles_state_the_wind_and_equal_spectra_are_drawn_once():
    """The titles state the wind state; symmetric pairs of equal spectra are drawn once and
    named together (`analyze --sweep --plots` itself runs in tests/test_readme.py)."""
    from moorwatch.model.analysis import analyze, prepare
    from moorwatch.model.turbulence import WindState
    from moorwatch.service.cli.analyze import _merge_equal, wind_title
    from moorwatch.service.pipeline.modelfile import load_model

    r = analyze(prepare(load_model(None)), WindState(20.0, 1.5))
    assert wind_title(r) == "U = 20 m/s, sigma_u/v/w = 1.5/1.09/0.805 m/s, L_u/v/w = 170/98/53 m"
    names = [ld.component for ld in r.loads]
    merged = [label for label, _ in _merge_equal([(n, r.output_spectra[i]) for i, n in enumerate(names)])]
    assert "line_1 = line_4" in merged and "line_2 = line_3" in merged and "spring_line" in merged


def test_sweep_json_lists_each_speed(capsys):
    code, out, _ = run(capsys, "analyze", "--sweep", "10:20:5", "--intensity", "0.1", "--json")
    assert code == 0
    data = json.loads(out)
    assert [d["wind_m_s"] for d in data] == [10.0, 15.0, 20.0]
    assert [d["turbulence_rms_m_s"] for d in data] == pytest.approx([1.0, 1.5, 2.0])


def test_the_method_flag_reaches_the_analysis(capsys):
    """--method selects the response method: the default (complex modal) is within 0.5 % of the
    direct solve on every RMS (issue 2's criterion), and the paper's uncoupled method, which
    ignores the non-proportional damping, is not."""
    rms = {}
    for method in ("complex", "direct", "uncoupled"):
        _, out, _ = run(capsys, "analyze", "--json", "--method", method)
        data = json.loads(out)
        assert data["method"] == method
        rms[method] = np.array([ld["rms"] for ld in data["loads"]])
    assert np.abs(rms["complex"] / rms["direct"] - 1).max() < 0.005
    assert np.abs(rms["uncoupled"] / rms["direct"] - 1).max() > 0.05


def test_bad_model_file_is_a_clear_error(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[model]\nname = "x"\n')
    code, _, err = run(capsys, "analyze", "--model", str(bad))
    assert code == 2
    assert "bad.toml" in err and "nodes" in err


def test_bad_arguments_exit_with_usage(capsys):
    with pytest.raises(SystemExit) as info:
        main(["analyze", "--wind", "-3"])
    assert info.value.code == 2
    assert "expected a finite number > 0" in capsys.readouterr().err


def test_rerun_option_of_serve():
    from moorwatch.service.pipeline.config import rerun_override

    assert rerun_override(["save", "x.rrd"]) == {"mode": "save", "path": "x.rrd"}
    assert rerun_override(["connect"]) == {"mode": "connect", "url": None}
    assert rerun_override(["spawn"]) == {"mode": "spawn"}
    assert rerun_override(None) is None
    with pytest.raises(ConfigError, match="expected spawn"):
        rerun_override(["save"])


def test_scenario_files(tmp_path):
    from moorwatch.model.errors import AnalysisInputError
    from moorwatch.service.simulate import scenario_by_name

    f = tmp_path / "gusty.toml"
    f.write_text('name = "gusty"\n[[segments]]\nduration_s = 120\nspeed_m_s = 10\nspeed_end_m_s = 25\n'
                 'intensity = 0.12\n')
    sc = scenario_by_name(str(f))
    assert sc.name == "gusty" and sc.duration_s == 120.0 and sc.segments[0].speed_end_m_s == 25
    bad = tmp_path / "bad.toml"
    bad.write_text('[[segments]]\nduration_s = -5\nspeed_m_s = 10\n')
    with pytest.raises(AnalysisInputError, match="duration_s"):
        scenario_by_name(str(bad))
    with pytest.raises(ConfigError, match="expected one of"):
        scenario_by_name("hurricane")


def test_only_input_errors_become_one_line_messages(monkeypatch, capsys):
    """A user's bad input (a package's root error) is one line and exit code 2; anything else is
    a bug and keeps its traceback."""
    import moorwatch.service.cli.main as cli
    from moorwatch.model.errors import ModelError
    from moorwatch.replay.errors import LogError
    from moorwatch.service.cli.errors import UsageError

    for exc in (ModelError("model file 'x.toml': node 'n9' does not exist"), ConfigError("site 'a': bad"),
                LogError("log 'y.mcap' does not exist"), UsageError("--speed 'fast': expected 'max' or a factor")):
        monkeypatch.setattr(cli, "cmd_analyze", lambda args, exc=exc: (_ for _ in ()).throw(exc))
        assert cli.main(["analyze"]) == 2
        err = capsys.readouterr().err
        assert err == f"moorwatch: error: {exc}\n"
    monkeypatch.setattr(cli, "cmd_analyze", lambda args: {}["missing"])
    with pytest.raises(KeyError):
        cli.main(["analyze"])
    monkeypatch.setattr(cli, "cmd_analyze", lambda args: int("not a number"))
    with pytest.raises(ValueError):  # a ValueError from a bug is not a user's error
        cli.main(["analyze"])


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("moorwatch 0.")


@pytest.mark.parametrize("content, why", [(b"", "it is empty"), (b"abcdef", "it is 6 bytes long, shorter than"),
                                          (b"\x89notmcap-at-all", "InvalidMagic")])
@pytest.mark.parametrize("command", ["replay", "report", "recover"])
def test_a_file_that_is_not_mcap_is_a_one_line_error_saying_why(capsys, tmp_path, content, why, command):
    f = tmp_path / "x.mcap"
    f.write_bytes(content)
    code, out, err = run(capsys, command, str(f))
    assert code == 2 and err.startswith(f"moorwatch: error: log '{f}' is not an MCAP file: ") and why in err, err
    assert err.count("\n") == 1


def test_compare_of_a_file_that_is_not_mcap_is_a_one_line_error(capsys, tmp_path):
    (tmp_path / "a.mcap").write_bytes(b"abcdef")
    code, _, err = run(capsys, "compare", str(tmp_path / "a.mcap"), str(tmp_path / "a.mcap"))
    assert code == 2 and "shorter than MCAP's 8-byte magic" in err


def test_a_missing_or_broken_zenoh_config_file_is_an_error_before_any_network(capsys, tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "client", bogus: [ }')
    for path, why in ((tmp_path / "nope.json5", "does not exist: expected a Zenoh json5 file"),
                      (bad, "is not a valid Zenoh configuration: ")):
        cfg = tmp_path / "serve.toml"
        cfg.write_text(f'[zenoh]\nconfig_file = "{path}"\n')
        code, _, err = run(capsys, "serve", "--config", str(cfg))
        assert code == 2 and why in err and ".rs:" not in err, err
    code, _, err = run(capsys, "router", "--zenoh-config", str(tmp_path / "nope.json5"))
    assert code == 2 and "does not exist" in err


def test_analyze_plots_into_a_file_is_refused_before_the_analysis(capsys, tmp_path):
    f = tmp_path / "plots.png"
    f.write_bytes(b"")
    code, out, err = run(capsys, "analyze", "--plots", str(f))
    assert code == 2 and "is a file: expected a directory" in err and out == ""


def test_serve_checks_limits_and_rules_before_dialling_the_router(capsys, tmp_path):
    cfg = tmp_path / "serve.toml"
    cfg.write_text('[[sites]]\nid = "a"\n[[sites.rules]]\ncomponent = "line_9"\n'
                   '[zenoh]\nendpoints = ["tcp/127.0.0.1:9"]\n')  # nobody listens: it would wait
    code, _, err = run(capsys, "serve", "--config", str(cfg))
    assert code == 2 and "'line_9' is not an output of the model" in err


def test_the_demo_live_view_fits_80_columns_and_prints_lines_off_a_terminal():
    """The live table names every firing condition in full at 80 columns (it wraps, it does not
    cut), and off a terminal the demo prints one line per update, not whole frames."""
    import io

    from rich.console import Console

    from moorwatch.model.synthesis import Scenario, Segment, scenario_blocks
    from moorwatch.service.cli.commands import live_line, live_rows, live_table
    from moorwatch.service.pipeline.config import load_config
    from moorwatch.service.pipeline.site import SitePipeline
    from moorwatch.service.pipeline.sites import site_settings

    cfg = load_config(None, sites=[{"id": "s1", "window_s": 60.0}])
    pipe = SitePipeline(site_settings(cfg.sites[0]))
    for b in scenario_blocks(Scenario("storm", (Segment(240.0, 30.0, None, 0.2),)), 20.0, 3, 1_800_000_000 * 10**9):
        pipe.feed(b)
    rows = live_rows(pipe, 4800, 2)
    firing = dict(rows)[next(k for k, _ in rows if k.startswith("alerts firing"))]
    assert "nose_lateral/overload (critical)" in firing
    out = io.StringIO()
    Console(file=out, width=80, force_terminal=False).print(live_table(rows))
    text = out.getvalue()
    assert max(len(x) for x in text.splitlines()) <= 80
    flat = "".join(text.split())  # a wrapped value is still all there
    assert "".join(firing.split()) in flat.replace("│", "")
    line = live_line(rows)
    assert "\n" not in line and "event time: 2027-01-15" in line
    assert "samples accepted / inputs rejected: 4800 / 2" in line


def test_every_option_and_argument_of_every_command_has_help():
    import argparse

    from moorwatch.service.cli.main import build_parser

    missing = []

    def walk(p, path):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    walk(sp, [*path, name])
            elif not isinstance(a, argparse._HelpAction) and (not a.help or a.help == argparse.SUPPRESS) \
                    and a.dest not in ("phase",):
                missing.append((" ".join(path), a.option_strings or a.dest))

    walk(build_parser(), ["moorwatch"])
    assert not missing
