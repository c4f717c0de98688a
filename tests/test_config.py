"""Service configuration: defaults, TOML, environment, and clear errors."""

from __future__ import annotations

import pytest

from moorwatch.service.pipeline.config import load_config
from moorwatch.service.pipeline.errors import ConfigError


def test_defaults_and_toml_and_environment(tmp_path, monkeypatch):
    cfg = load_config(None)
    assert cfg.sites[0].id == "site-a" and cfg.zenoh.prefix == "moorwatch"
    f = tmp_path / "c.toml"
    f.write_text('[[sites]]\nid = "north"\nrate_hz = 10\n[sites.limits]\nline_1 = 50000\n'
                 '[zenoh]\nendpoints = ["tcp/127.0.0.1:9999"]\n')
    cfg = load_config(f)
    assert cfg.sites[0].id == "north" and cfg.sites[0].limits == {"line_1": 50000.0}
    monkeypatch.setenv("MOORWATCH_ZENOH__PREFIX", "fleet")
    assert load_config(f).zenoh.prefix == "fleet"


def test_the_environment_wins_over_the_file_and_a_commands_options_over_both(tmp_path, monkeypatch):
    """docs/operations.md: a MOORWATCH_ variable wins over the file (the file's other keys of
    the same table stay); a command's own options (load_config's overrides) over both."""
    f = tmp_path / "c.toml"
    f.write_text('[zenoh]\nprefix = "from-file"\nmode = "peer"\n[[sites]]\nid = "north"\n')
    monkeypatch.setenv("MOORWATCH_ZENOH__PREFIX", "from-env")
    cfg = load_config(f)
    assert (cfg.zenoh.prefix, cfg.zenoh.mode, cfg.sites[0].id) == ("from-env", "peer", "north")
    cfg = load_config(f, zenoh={"prefix": "from-option"})
    assert (cfg.zenoh.prefix, cfg.zenoh.mode) == ("from-option", "peer")
    monkeypatch.setenv("MOORWATCH_SITES", '[{"id": "south"}, {"id": "east"}]')  # a list: replaced whole
    assert [s.id for s in load_config(f).sites] == ["south", "east"]


@pytest.mark.parametrize("name,value,needle", [
    ("MOORWATCH_ZENOH__MODE", "router2", r"zenoh.mode: .*'client' or 'peer' \(got 'router2'\)"),
    ("MOORWATCH_SITES", "[not json", "MOORWATCH_ variables: .*\"sites\""),
])
def test_a_bad_environment_variable_names_the_field(monkeypatch, name, value, needle):
    monkeypatch.setenv(name, value)
    with pytest.raises(ConfigError, match=needle):
        load_config(None)


def test_a_configuration_read_back_from_a_log_takes_nothing_from_the_environment(monkeypatch):
    """A replay reruns the configuration its log recorded (ServiceConfig's JSON), not the
    replaying machine's MOORWATCH_ variables."""
    from moorwatch.service.pipeline.config import ServiceConfig

    text = load_config(None, zenoh={"prefix": "recorded"}).model_dump_json()
    monkeypatch.setenv("MOORWATCH_ZENOH__PREFIX", "here")
    assert ServiceConfig.model_validate_json(text).zenoh.prefix == "recorded"


@pytest.mark.parametrize("text,needle", [
    ('[zenoh]\nmode = "router2"\n', "zenoh.mode"),
    ('[[sites]]\nid = "a"\nrate_hz = -1\n', "rate_hz"),
    ('[[sites]]\nid = "a"\ncolour = "red"\n', "colour"),
    ('[typo]\nx = 1\n', "typo"),
    ('[[sites]]\nid = "a"\n[[sites]]\nid = "a"\n', "duplicate site"),
    ('[zenoh\n', "not valid TOML"),
])
def test_bad_configuration_names_the_field(tmp_path, text, needle):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=needle.replace("[", r"\[")):
        load_config(f)


def test_missing_file_is_an_error(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_published_json_schemas_are_current():
    import json
    from pathlib import Path

    from moorwatch.service.pipeline.protocol import schemas

    folder = Path(__file__).resolve().parents[1] / "docs" / "schemas"
    for name, sch in schemas().items():
        assert json.loads((folder / f"{name}.json").read_text()) == sch, name


def test_a_misspelt_key_gets_a_suggestion_and_positions_count_from_one(tmp_path):
    f = tmp_path / "typos.toml"
    f.write_text('[[sites]]\nid = "a"\n[[sites]]\nid = "b"\nwindow = 60\n[[sites.rules]]\nwarnig = 0.1\n'
                 '[zenoh]\nendpoint = []\n')
    with pytest.raises(ConfigError) as err:
        load_config(f)
    msg = str(err.value)
    assert "sites[2].window: Extra inputs are not permitted (got 60); did you mean 'window_s'?" in msg
    assert "sites[2].rules[1].warnig: Extra inputs are not permitted (got 0.1); did you mean 'warning'?" in msg
    assert "zenoh.endpoint: Extra inputs are not permitted (got []); did you mean 'endpoints'?" in msg
