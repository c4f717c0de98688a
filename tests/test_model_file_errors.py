"""Every kind of broken model file gets an error naming the item, the value and what was expected."""

from __future__ import annotations

import copy

import pytest

from moorwatch.model.analysis import analyze, prepare
from moorwatch.model.errors import ModelError, UnconstrainedError
from moorwatch.model.spec import parse_model_dict, parse_model_toml
from moorwatch.model.turbulence import WindState
from moorwatch.service.pipeline.modelfile import load_model


def broken(d, fn):
    d = copy.deepcopy(d)
    fn(d)
    return d


def expect_error(d, *needles):
    with pytest.raises(ModelError) as info:
        parse_model_dict(d, "test.toml")
    msg = str(info.value)
    for n in needles:
        assert n in msg, msg
    return msg


def test_default_model_file_is_valid(default_dict):
    spec = parse_model_dict(default_dict)
    assert spec.model.name == "aerostat_50m"


def test_unknown_element_type(default_dict):
    d = broken(default_dict, lambda d: d.update(cables=[{"id": "c1"}]))
    expect_error(d, "cables", "Extra inputs are not permitted")


def test_unknown_field_in_an_element(default_dict):
    d = broken(default_dict, lambda d: d["trusses"][0].update(youngs_modulus=3))
    expect_error(d, "trusses[0] ('line_1').youngs_modulus", "Extra inputs")


def test_missing_node(default_dict):
    d = broken(default_dict, lambda d: d["trusses"][0].update(nodes=["nowhere", "line_1_hull"]))
    expect_error(d, "trusses 'line_1'", "'nowhere'", "not defined")


@pytest.mark.parametrize("path,value,needle", [
    (("masses", 0, "mass_kg"), -5.0, "greater than or equal to 0"),
    (("trusses", 0, "ea_n"), 0.0, "greater than 0"),
    (("beams", 0, "e_pa"), -1.0, "greater than 0"),
    (("beams", 0, "iy_m4"), 0.0, "greater than 0"),
])
def test_non_positive_mass_or_stiffness(default_dict, path, value, needle):
    def setter(d):
        d[path[0]][path[1]][path[2]] = value
    msg = expect_error(broken(default_dict, setter), path[2], needle)
    assert repr(value) in msg  # the value found


def test_zero_mass_and_inertia(default_dict):
    def setter(d):
        d["masses"][0]["mass_kg"] = 0.0
        d["masses"][0]["inertia_kg_m2"] = [0.0, 0.0, 0.0]
    expect_error(broken(default_dict, setter), "hull_structure", "no mass and no inertia")


def test_duplicate_ids(default_dict):
    expect_error(broken(default_dict, lambda d: d["nodes"].append(dict(d["nodes"][0]))),
                 "duplicate id", repr(default_dict["nodes"][0]["id"]))
    d = broken(default_dict, lambda d: d["trusses"][0].update(id=d["beams"][0]["id"]))
    expect_error(d, "already used", default_dict["beams"][0]["id"])


def test_nan_and_wrong_type(default_dict):
    expect_error(broken(default_dict, lambda d: d["trusses"][0].update(ea_n=float("nan"))), "ea_n", "nan")
    expect_error(broken(default_dict, lambda d: d["aero"].update(cz0=float("nan"))), "cz0", "finite")
    expect_error(broken(default_dict, lambda d: d["trusses"][0].update(ea_n="strong")), "ea_n", "'strong'")


def test_unconstrained_system_without_supports(default_dict):
    d = broken(default_dict, lambda d: d.pop("bearing"))
    d["aero"]["weathercock_spring"] = False
    expect_error(d, "unconstrained")


def test_unconstrained_mechanism_is_found_at_analysis(default_dict):
    # a hull held only by lines that all meet at one point, with the nose released: it can swing
    d = broken(default_dict, lambda d: None)
    d["beams"] = [b for b in d["beams"] if b["id"] != "nose_structure"]
    d["outputs"] = [o for o in d["outputs"] if o["element"] != "nose_structure"]
    d["trusses"] = []
    d["outputs"] = [o for o in d["outputs"] if o["kind"] != "tension"]
    d.pop("monitoring")  # its limits and rules name the outputs removed
    structure = prepare(parse_model_dict(d))
    with pytest.raises(UnconstrainedError, match="unconstrained"):
        analyze(structure, WindState(20.0, 1.5))


def test_broken_toml_and_missing_file(tmp_path):
    with pytest.raises(ModelError, match="not valid TOML"):
        parse_model_toml("[model\nname = 1", "x.toml")
    with pytest.raises(ModelError, match="does not exist"):
        load_model(tmp_path / "absent.toml")


def test_output_of_wrong_element_kind(default_dict):
    def setter(d):
        d["outputs"][3]["element"] = d["beams"][0]["id"]
    expect_error(broken(default_dict, setter), "kind 'tension' needs an element of trusses")
