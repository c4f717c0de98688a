"""Calibration: a perturbed model is fitted back to its own outputs; bad files get clear errors."""

from __future__ import annotations

import json
import math
import tomllib

import numpy as np
import pytest

from moorwatch.model.analysis import analyze, prepare
from moorwatch.model.calibration import (
    CalibrationError,
    FitResult,
    Problem,
    fit,
    identifiability,
    parse_parameters,
    parse_targets,
    path_builder,
    random_search,
)
from moorwatch.model.spec import parse_model_dict, parse_model_toml
from moorwatch.model.turbulence import WindState
from moorwatch.service.cli.calibrate import identifiability_table
from moorwatch.service.cli.main import main
from moorwatch.service.pipeline.modelfile import default_model_text

LINES = ("line_1", "line_2", "line_3", "line_4")


def _true_values(base: dict) -> dict[str, float]:
    beam = next(b for b in base["beams"] if b["id"] == "nose_structure")
    return {"y_beta": base["aero"]["y_beta"], "nose_iz": beam["iz_m4"],
            "line_ea": next(t for t in base["trusses"] if t["id"] == "line_1")["ea_n"]}


def _parameters_text(truth: dict[str, float], factor: float, extra: str = "") -> str:
    sets = ", ".join(f'"trusses.{n}.ea_n"' for n in LINES)
    return f"""
[[parameters]]
name = "y_beta"
initial = {truth["y_beta"] * factor}
lower = {truth["y_beta"] * 0.3}
upper = {truth["y_beta"] * 3}
set = ["aero.y_beta"]

[[parameters]]
name = "nose_iz"
initial = {truth["nose_iz"] / factor}
lower = {truth["nose_iz"] * 0.1}
upper = {truth["nose_iz"] * 10}
unit = "m^4"
set = ["beams.nose_structure.iz_m4"]

[[parameters]]
name = "line_ea"
initial = {truth["line_ea"] * factor}
lower = {truth["line_ea"] * 0.1}
upper = {truth["line_ea"] * 10}
unit = "N"
set = [{sets}]
{extra}
"""


def _targets_text(base: dict) -> str:
    """Targets from the unperturbed model's own outputs (tight tolerances)."""
    res = analyze(prepare(parse_model_dict(base)), WindState(20.0, 1.5), describe_modes=0)
    parts = ["[wind]\nmean_speed_m_s = 20.0\nsigma_u_m_s = 1.5\n"]
    for i in range(5):
        parts.append(f"[[modes]]\nnumber = {i + 1}\nomega_rad_s = {float(res.modes.omega_rad_s[i])!r}\n"
                     f"omega_tolerance = 0.01\ndamping_ratio = {float(res.modes.damping_ratio[i])!r}\n"
                     "damping_tolerance = 0.005\n")
    for name in ("line_1", "line_2", "nose_vertical"):
        parts.append(f"[[static]]\noutput = \"{name}\"\nvalue = {res.load(name).static!r}\ntolerance = 10.0\n")
    for name in ("nose_lateral", "nose_vertical", "line_1", "spring_line"):
        parts.append(f"[[rms]]\noutput = \"{name}\"\nvalue = {res.load(name).rms!r}\ntolerance = 0.01\n")
    return "\n".join(parts)


@pytest.fixture(scope="module")
def base() -> dict:
    return tomllib.loads(default_model_text())


def test_a_perturbed_model_is_calibrated_back_from_its_own_outputs(base):
    truth = _true_values(base)
    # a fourth parameter the targets barely see (the mass of line_1 per metre), held by a prior
    extra = """
[[parameters]]
name = "line_1_mass"
initial = 0.4
lower = 0.01
upper = 10.0
prior = 0.4
prior_sigma = 0.1
set = ["trusses.line_1.mass_per_length_kg_m"]
"""
    params = parse_parameters(_parameters_text(truth, 1.3, extra))
    targets = parse_targets(_targets_text(base))
    problem = Problem(path_builder(base, params), params, targets)
    start_cost = problem.cost(problem.encode(problem.initial_values()))
    result = fit(problem, max_evaluations=60)
    assert result.cost < 1e-6 * start_cost
    for name, want in truth.items():
        assert result.values[name] == pytest.approx(want, rel=2e-3), name
    ident = identifiability(problem, result)
    names = list(ident.names)
    for name in truth:  # the targets decide these, tightly
        i = names.index(name)
        assert ident.data_share[i] > 0.99
        assert ident.relative_sd[i] < 0.05  # 1 % tolerances on targets of sensitivity ~1
    j = names.index("line_1_mass")  # ...and leave this one to its prior
    assert ident.data_share[j] < 0.5
    assert ident.relative_sd[j] == pytest.approx(0.1, rel=0.2)


def test_the_random_search_lowers_the_cost_the_same_way_for_a_seed(base):
    truth = _true_values(base)
    params = parse_parameters(_parameters_text(truth, 1.3))
    problem = Problem(path_builder(base, params), params, parse_targets(_targets_text(base)))
    x0 = problem.encode(problem.initial_values())
    start_cost = problem.cost(x0)
    seen: list[float] = []
    a = random_search(problem, evaluations=40, seed=3, progress=lambda stage, n, best: seen.append(best))
    b = random_search(problem, evaluations=40, seed=3)
    assert a.values == b.values and a.cost == b.cost  # a seed gives the same search
    assert len(seen) == 40 and all(later <= earlier for earlier, later in zip(seen, seen[1:], strict=False))
    assert a.cost < 0.5 * start_cost  # 40 trials from 30 % off on three parameters
    assert a.cost == pytest.approx(problem.cost(a.x), rel=1e-12)  # the cost of the point returned
    lo, hi = problem.bounds()
    assert np.all(a.x >= lo) and np.all(a.x <= hi)
    # the weight multiplies only the description residuals: none here, so the same search
    c = random_search(problem, evaluations=40, seed=3, description_weight=10.0)
    assert c.values == a.values
    with pytest.raises(CalibrationError, match="description_weight = 0.0"):
        random_search(problem, evaluations=10, description_weight=0.0)
    # from a point in solver coordinates exactly (a fit's x), not from its values re-encoded
    # (log10(10^x) can move it by an ulp): no trial, the same point and cost
    here = random_search(problem, start_x=a.x, evaluations=0)
    assert np.array_equal(here.x, a.x) and here.cost == a.cost
    with pytest.raises(CalibrationError, match=r"start_x: shape \(2,\), expected \(3,\)"):
        random_search(problem, start_x=a.x[:2], evaluations=0)
    with pytest.raises(CalibrationError, match="unknown parameters"):
        random_search(problem, {"nope": 1.0}, evaluations=1)


def test_the_calibrate_command_writes_a_valid_model_and_a_report(base, tmp_path, capsys):
    truth = _true_values(base)
    model = tmp_path / "model.toml"
    model.write_text(default_model_text())
    params = tmp_path / "params.toml"
    params.write_text(_parameters_text(truth, 1.15))
    targets = tmp_path / "targets.toml"
    targets.write_text(_targets_text(base))
    out, rep = tmp_path / "calibrated.toml", tmp_path / "fit.json"
    assert main(["calibrate", str(model), "--parameters", str(params), "--targets", str(targets), "--out", str(out),
                 "--report", str(rep), "--max-evaluations", "40"]) == 0
    printed = capsys.readouterr().out
    assert "Targets against the calibrated model" in printed and "Fitted parameters" in printed
    spec = parse_model_toml(out.read_text(), str(out))
    assert spec.aero.y_beta == pytest.approx(truth["y_beta"], rel=2e-3)
    report = json.loads(rep.read_text())
    assert all(r["within"] for r in report["targets"])
    assert {p["name"] for p in report["parameters"]} == set(truth)
    # an existing --out is not overwritten
    assert main(["calibrate", str(model), "--parameters", str(params), "--targets", str(targets), "--out",
                 str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    # a random search after the least squares: from its point, so never worse
    again = tmp_path / "searched.toml"
    rep2 = tmp_path / "fit2.json"
    assert main(["calibrate", str(model), "--parameters", str(params), "--targets", str(targets), "--out", str(again),
                 "--report", str(rep2), "--max-evaluations", "40", "--search", "8", "--seed", "2"]) == 0
    assert json.loads(rep2.read_text())["cost"] <= report["cost"]


@pytest.mark.parametrize("edit,needle", [
    (lambda t: t.replace("beams.nose_structure.iz_m4", "beams.no_such_beam.iz_m4"), "no beams item 'no_such_beam'"),
    (lambda t: t.replace("beams.nose_structure.iz_m4", "beams.nose_structure.stiffness"),
     "has no field 'stiffness'"),
    (lambda t: t.replace("aero.y_beta", "wings.y_beta"), "unknown section 'wings'"),
])
def test_parameter_paths_that_name_nothing_are_refused(base, edit, needle):
    truth = _true_values(base)
    params = parse_parameters(edit(_parameters_text(truth, 1.0)))
    with pytest.raises(CalibrationError, match=needle):
        path_builder(base, params)


def test_an_inverted_bound_names_the_parameter_and_values(base):
    text = _parameters_text(_true_values(base), 1.0)
    bad = text.replace("lower = ", "upper_was = ", 1).replace("upper = ", "lower = ", 1).replace(
        "upper_was = ", "upper = ", 1)
    with pytest.raises(CalibrationError, match=r"parameter 'y_beta': lower = .* >= upper = .*expected lower < upper"):
        parse_parameters(bad)


@pytest.mark.parametrize("text,needle", [
    ('[wind]\nmean_speed_m_s = 20.0\nsigma_u_m_s = 1.5\n[[rms]]\noutput = "tail_fin"\nvalue = 100.0\n',
     "rms output 'tail_fin': the model has no such output"),
    ('[wind]\nmean_speed_m_s = 20.0\nsigma_u_m_s = 1.5\n[[static]]\noutput = "no_line"\nvalue = 1.0\ntolerance = 1.0\n',
     "static output 'no_line'"),
    ('[wind]\nmean_speed_m_s = 20.0\nsigma_u_m_s = 1.5\n[[modes]]\nnumber = 9999\nomega_rad_s = 1.0\n',
     "mode number 9999"),
])
def test_targets_the_model_cannot_give_are_refused(base, text, needle):
    params = parse_parameters(_parameters_text(_true_values(base), 1.0))
    with pytest.raises(CalibrationError, match=needle):
        Problem(path_builder(base, params), params, parse_targets(text))


@pytest.mark.parametrize("text,needle", [
    ("[wind]\nmean_speed_m_s = 20.0\nsigma_u_m_s = 1.5\n", "no targets"),
    ("[wind]\nmean_speed_m_s = -3.0\nsigma_u_m_s = 1.5\n[[rms]]\noutput = \"line_1\"\nvalue = 1.0\n",
     "wind.mean_speed_m_s: Input should be greater than 0"),
    ("[wind]\nmean_speed_m_s = 20.0\nsigma_u_m_s = 1.5\n[[rms]]\noutput = \"line_1\"\nvalu = 1.0\n",
     "rms.1.valu: Extra inputs are not permitted"),
    ("[wind\n", "not valid TOML"),
])
def test_malformed_targets_files_name_the_field(text, needle):
    with pytest.raises(CalibrationError, match=needle):
        parse_targets(text, "targets.toml")


def test_a_log_parameter_with_a_non_positive_bound_is_refused():
    text = '[[parameters]]\nname = "k"\ninitial = 1.0\nlower = 0.0\nupper = 2.0\nset = ["aero.y_beta"]\n'
    with pytest.raises(CalibrationError, match="lower = 0.0 with scale 'log'; expected > 0"):
        parse_parameters(text)


def test_the_default_models_targets_file_parses_and_names_its_outputs(default_structure):
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "model" / "data" / "aerostat_50m.targets.toml").read_text()
    t = parse_targets(text)
    assert [m.number for m in t.modes] == list(range(1, 11))
    assert {r.output for r in t.rms} == {"nose_axial", "nose_vertical", "nose_lateral", "line_2", "line_3",
                                         "spring_line"}
    assert set(r.output for r in t.rms) | set(s.output for s in t.static) <= set(default_structure.output_names)
    assert math.isclose(t.wind.mean_speed_m_s, 20.0)


def test_a_separation_keeps_described_modes_apart_from_their_neighbours(base):
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "model" / "data" / "aerostat_50m.targets.toml").read_text()
    truth = _true_values(base)
    params = parse_parameters(_parameters_text(truth, 1.0))
    plain = Problem(path_builder(base, params), params, parse_targets(text))
    values = plain.initial_values()
    ev = plain.evaluate(values)
    res = analyze(prepare(parse_model_dict(base)), WindState(20.0, 1.5), describe_modes=0, report_modes=11)
    w = res.modes.omega_rad_s
    gap10 = min(math.log(w[10] / w[9]), math.log(w[9] / w[8]))  # mode 10's nearer neighbour
    wide = Problem(path_builder(base, params), params, parse_targets(text), separation=gap10 + 0.01)
    ew = wide.evaluate(values)
    assert ew.gaps[9] == pytest.approx(gap10, rel=1e-9)
    labels = wide.residual_labels()
    assert len(labels) == len(plain.residual_labels()) + 10  # one per described mode
    r = dict(zip(labels, wide.target_residuals(ew), strict=False))
    assert r["mode 10 description (separation)"] == pytest.approx(0.1 * 0.01 / 0.01, rel=1e-6)  # 1 point short
    # the other residuals are those of the problem without it
    r0 = dict(zip(plain.residual_labels(), plain.target_residuals(ev), strict=False))
    assert all(r[k] == v for k, v in r0.items())
    with pytest.raises(CalibrationError, match="separation = -0.1"):
        Problem(path_builder(base, params), params, parse_targets(text), separation=-0.1)


def test_the_shipped_example_files_calibrate_the_default_model(base, tmp_path):
    """docs/calibration/*.toml, as the README shows them: valid, and a short fit runs on them
    without getting worse and within the declared bounds."""
    from pathlib import Path

    from moorwatch.service.cli.calibrate import load_problem

    docs = Path(__file__).resolve().parents[1] / "docs" / "calibration"
    model = tmp_path / "model.toml"
    model.write_text(default_model_text())
    problem = load_problem(str(model), str(docs / "parameters.toml"), str(docs / "targets.toml"))
    x0 = problem.encode(problem.initial_values())
    result = fit(problem, max_evaluations=20)
    assert result.cost <= problem.cost(x0)
    for p in problem.parameters:
        assert p.lower <= result.values[p.name] <= p.upper


def test_identifiability_does_not_difference_across_a_model_that_cannot_be_built(base):
    """A builder that refuses values above the fit (an active constraint, as the default model's
    least boom mass): the derivative there is one-sided from below, not a difference with the
    failed side's fill (which read as sensitivities of 5e4 on every target), and says so."""
    truth = _true_values(base)
    params = parse_parameters(_parameters_text(truth, 1.0, ""))
    targets = parse_targets(_targets_text(base))
    inner = path_builder(base, params)
    edge_name = next(iter(truth))

    def build(values):
        if values[edge_name] > truth[edge_name] * (1 + 1e-9):
            raise ValueError(f"{edge_name} above its builder's limit")
        return inner(values)

    problem = Problem(build, params, targets)
    x = problem.encode(dict(truth))
    result = FitResult(dict(truth), x, problem.cost(x), problem.residuals(x), np.zeros(0), 0, "")
    ident = identifiability(problem, result)
    free = Problem(inner, params, targets)
    ref = identifiability(free, FitResult(dict(truth), x, free.cost(x), free.residuals(x), np.zeros(0), 0, ""))
    i = list(ident.names).index(edge_name)
    assert ident.edge[i] == "upper" and all(e == "" for k, e in enumerate(ident.edge) if k != i)
    # the one-sided derivative agrees with the central one of the unconstrained problem
    np.testing.assert_allclose(ident.sensitivity[:, i], ref.sensitivity[:, i], rtol=0.05, atol=1e-3)
    assert np.max(np.abs(ident.sensitivity[:, i])) < 100
    assert "one-sided: the model cannot be built a step above the fit" in identifiability_table(problem, ident)
