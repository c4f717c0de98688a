"""Calibration: fit a model's free parameters to measured modes, static loads and RMS loads.

The design method run backwards. A :class:`Problem` pairs a parameterised model (a function from
parameter values to a model description, the TOML's dict) with :class:`Targets` (Table 2 style
modes, static loads and RMS loads at stated wind states, each with a tolerance) and declared
:class:`Parameter` s (bounds, scale, optional prior). :func:`fit` solves the bounded,
regularised least-squares problem

    minimise  1/2 sum_k r_k(x)^2,   r = (target residuals / tolerance, prior residuals)

by ``scipy.optimize.least_squares`` (trust-region reflective within the bounds), after an
optional seeded global search (``scipy.optimize.differential_evolution``). Each residual is
normalised by its tolerance, so that a residual of 1 is a target missed by its tolerance and
the tolerances play the part of one-standard-deviation measurement errors: the fitted
parameters' covariance is then (J^T J)^-1 at the solution (Gauss-Newton, J the Jacobian of r
in the solver's coordinates: log10 of a log-scaled parameter, else the value itself), and
:func:`identifiability` reports each parameter's standard deviation beside its prior's, the
sensitivity of every target to every parameter, and which parameters the targets leave to
their priors.

Residuals (dimensionless):
- mode frequency: ln(omega / omega_target) / ln(1 + tol) (tol relative, default 0.10);
- mode damping ratio: (zeta - zeta_target) / tol (tol absolute);
- mode description: hinge residuals that are zero when :func:`moorwatch.model.modes.describe_mode`
  gives the target's words with a margin (:func:`description_residuals`);
- static load: (static - value) / tol (tol in the output's unit);
- RMS load: ln(rms / value) / ln(1 + tol) (tol relative, default 0.10);
- prior: ln(p / p0) / sigma for a log-scaled parameter (sigma relative), (p - p0) / sigma else.

No I/O here: files are parsed from text by the caller (``moorwatch calibrate``).
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.optimize
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from moorwatch.model.analysis import AnalysisResult, analyze, prepare
from moorwatch.model.assembly import Structure
from moorwatch.model.errors import ModelError
from moorwatch.model.modes import describe_shares, description_shares
from moorwatch.model.spec import ModelSpec, parse_model_dict
from moorwatch.model.turbulence import WindState

Array = NDArray[np.float64]


class CalibrationError(ModelError):
    """A targets or parameters description is invalid, or the fit cannot start."""


# ---- targets ---------------------------------------------------------------------------------
class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class WindSpec(_Strict):
    """A wind state: mean speed (m/s) and sigma_u (m/s); sigma_v, sigma_w and the scales take the
    paper's values (:class:`moorwatch.model.turbulence.WindState`) unless given."""

    mean_speed_m_s: float = Field(gt=0.0, allow_inf_nan=False)
    sigma_u_m_s: float = Field(ge=0.0, allow_inf_nan=False)
    sigma_v_m_s: float | None = Field(default=None, ge=0.0, allow_inf_nan=False)
    sigma_w_m_s: float | None = Field(default=None, ge=0.0, allow_inf_nan=False)

    def state(self) -> WindState:
        return WindState(self.mean_speed_m_s, self.sigma_u_m_s, self.sigma_v_m_s, self.sigma_w_m_s)


class ModeTarget(_Strict):
    """A measured mode, matched to the model's mode of the same ``number`` (1 = lowest)."""

    number: int = Field(ge=1)
    omega_rad_s: float = Field(gt=0.0, allow_inf_nan=False)
    omega_tolerance: float = Field(default=0.10, gt=0.0, allow_inf_nan=False)
    damping_ratio: float | None = Field(default=None, ge=0.0, allow_inf_nan=False)
    damping_tolerance: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    description: str | None = None

    @model_validator(mode="after")
    def _tolerance(self) -> ModeTarget:
        if self.damping_ratio is not None and self.damping_tolerance is None:
            object.__setattr__(self, "damping_tolerance", max(0.3 * self.damping_ratio, 0.02))
        return self


class StaticTarget(_Strict):
    """A static load (the output's unit, N or N m) at the targets' wind speed."""

    output: str
    value: float = Field(allow_inf_nan=False)
    tolerance: float = Field(gt=0.0, allow_inf_nan=False)


class RmsTarget(_Strict):
    """An RMS load (the output's unit) at a wind state (the targets' ``wind`` unless given)."""

    output: str
    value: float = Field(gt=0.0, allow_inf_nan=False)
    tolerance: float = Field(default=0.10, gt=0.0, allow_inf_nan=False)
    wind: WindSpec | None = None


class Targets(_Strict):
    """What a calibration fits: ``wind`` is the state of the modes and static loads (and of the
    RMS loads that do not give their own); ``method`` the response method of the RMS loads."""

    wind: WindSpec
    method: Literal["complex", "coupled", "direct"] = "complex"
    modes: tuple[ModeTarget, ...] = ()
    static: tuple[StaticTarget, ...] = ()
    rms: tuple[RmsTarget, ...] = ()

    @model_validator(mode="after")
    def _some(self) -> Targets:
        if not (self.modes or self.static or self.rms):
            raise ValueError("no targets: expected at least one [[modes]], [[static]] or [[rms]] item")
        numbers = [m.number for m in self.modes]
        if len(set(numbers)) != len(numbers):
            raise ValueError(f"modes: duplicate mode numbers {sorted(numbers)}; expected each number once")
        return self


class Parameter(_Strict):
    """A free parameter: ``initial`` value within [``lower``, ``upper``]; ``scale`` 'log' (the
    solver works in log10; bounds > 0) or 'linear'; an optional prior centred on ``prior``
    (default ``initial``) with width ``prior_sigma`` (relative, as a natural-log standard
    deviation, for 'log'; in the parameter's unit for 'linear'). ``set``: where the value goes in
    the model file (paths such as ``beams.nose.iz_m4``, ``nodes.cp.xyz_m[0]``, ``aero.y_beta``),
    each optionally multiplied by the same-index entry of ``factors``; used by
    :func:`path_builder`, ignored by a problem with its own builder."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    initial: float = Field(allow_inf_nan=False)
    lower: float = Field(allow_inf_nan=False)
    upper: float = Field(allow_inf_nan=False)
    scale: Literal["log", "linear"] = "log"
    prior: float | None = Field(default=None, allow_inf_nan=False)
    prior_sigma: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    unit: str = ""
    set: tuple[str, ...] = ()
    factors: tuple[float, ...] = ()

    @model_validator(mode="after")
    def _bounds(self) -> Parameter:
        if not self.lower < self.upper:
            raise ValueError(f"parameter {self.name!r}: lower = {self.lower!r} >= upper = {self.upper!r}; "
                             "expected lower < upper")
        if self.scale == "log" and self.lower <= 0:
            raise ValueError(f"parameter {self.name!r}: lower = {self.lower!r} with scale 'log'; expected > 0")
        if not self.lower <= self.initial <= self.upper:
            raise ValueError(f"parameter {self.name!r}: initial = {self.initial!r} outside "
                             f"[{self.lower!r}, {self.upper!r}]")
        if self.prior is not None and self.prior_sigma is None:
            raise ValueError(f"parameter {self.name!r}: prior = {self.prior!r} without prior_sigma")
        if self.prior is not None and self.scale == "log" and self.prior <= 0:
            raise ValueError(f"parameter {self.name!r}: prior = {self.prior!r} with scale 'log'; expected > 0")
        if self.factors and len(self.factors) != len(self.set):
            raise ValueError(f"parameter {self.name!r}: {len(self.factors)} factors for {len(self.set)} "
                             "paths; expected one factor per path or none")
        return self

    @property
    def prior_centre(self) -> float | None:
        if self.prior_sigma is None:
            return None
        return self.initial if self.prior is None else self.prior

    def encode(self, value: float) -> float:
        return math.log10(value) if self.scale == "log" else value

    def decode(self, x: float) -> float:
        return 10.0**x if self.scale == "log" else x


class ParameterFile(_Strict):
    parameters: tuple[Parameter, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique(self) -> ParameterFile:
        names = [p.name for p in self.parameters]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"parameters: duplicate names {dup}; expected each name once")
        return self


def _parse(cls: type[BaseModel], text: str, source: str) -> Any:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{source}: not valid TOML: {exc}") from exc
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors(include_url=False):
            loc = ".".join(str(p + 1) if isinstance(p, int) else str(p) for p in err["loc"]) or "file"
            shown = repr(err.get("input"))
            lines.append(f"{loc}: {err['msg']} (got {shown[:80]})")
        raise CalibrationError(f"{source}: " + "; ".join(lines)) from exc


def parse_targets(text: str, source: str = "targets") -> Targets:
    """Parse a targets file (TOML: ``[wind]``, ``[[modes]]``, ``[[static]]``, ``[[rms]]``)."""
    return _parse(Targets, text, source)


def parse_parameters(text: str, source: str = "parameters") -> tuple[Parameter, ...]:
    """Parse a parameters file (TOML: ``[[parameters]]`` items, see :class:`Parameter`)."""
    return _parse(ParameterFile, text, source).parameters


# ---- model files with declared paths -------------------------------------------------------
_PATH = re.compile(r"^(?P<section>[a-z_]+)(?:\.(?P<id>[^.\[\]]+))?\.(?P<field>[a-z0-9_]+)(?:\[(?P<index>\d+)\])?$")
_LIST_SECTIONS = ("nodes", "masses", "rigid_bodies", "trusses", "beams", "springs", "dampers", "supports",
                  "outputs")


def _locate(model: dict, path: str, pname: str) -> tuple[Any, str | int]:
    """The container and key that ``path`` names in the model dict (raises naming the path)."""
    m = _PATH.match(path)
    if not m:
        raise CalibrationError(f"parameter {pname!r}: path {path!r}: expected 'section.id.field', "
                               "'section.field' or 'section.id.field[index]'")
    section, ident, fld, index = m["section"], m["id"], m["field"], m["index"]
    if section in _LIST_SECTIONS:
        if ident is None:
            raise CalibrationError(f"parameter {pname!r}: path {path!r}: section {section!r} needs an element id")
        items = model.get(section, [])
        hits = [it for it in items if it.get("id", it.get("name")) == ident]
        if not hits:
            known = [it.get("id", it.get("name")) for it in items]
            raise CalibrationError(f"parameter {pname!r}: path {path!r}: no {section} item {ident!r}; "
                                   f"expected one of {known}")
        holder: Any = hits[0]
    elif section in ("aero", "bearing", "model"):
        if ident is not None:
            raise CalibrationError(f"parameter {pname!r}: path {path!r}: expected '{section}.field'")
        if section not in model:
            raise CalibrationError(f"parameter {pname!r}: path {path!r}: the model has no [{section}] table")
        holder = model[section]
    else:
        raise CalibrationError(f"parameter {pname!r}: path {path!r}: unknown section {section!r}; expected "
                               f"one of {', '.join((*_LIST_SECTIONS, 'aero', 'bearing'))}")
    if fld not in holder:
        raise CalibrationError(f"parameter {pname!r}: path {path!r}: the item has no field {fld!r} "
                               f"(it has {sorted(holder)})")
    if index is None:
        if not isinstance(holder[fld], int | float) or isinstance(holder[fld], bool):
            raise CalibrationError(f"parameter {pname!r}: path {path!r}: field {fld!r} is not a number")
        return holder, fld
    vec = holder[fld]
    i = int(index)
    if not isinstance(vec, list) or i >= len(vec):
        raise CalibrationError(f"parameter {pname!r}: path {path!r}: index {i} outside field {fld!r}")
    return vec, i


def path_builder(base: dict, parameters: tuple[Parameter, ...]) -> Callable[[dict[str, float]], dict]:
    """A builder that writes each parameter's value (times its factor) at its ``set`` paths of a
    copy of the model dict ``base``. Every path is checked here, once (unknown element, field
    or index raises :class:`CalibrationError` naming it)."""
    for p in parameters:
        if not p.set:
            raise CalibrationError(f"parameter {p.name!r}: no 'set' paths; expected where its value goes "
                                   "in the model file, e.g. set = [\"beams.nose.iz_m4\"]")
        for path in p.set:
            _locate(base, path, p.name)

    def build(values: dict[str, float]) -> dict:
        model = copy.deepcopy(base)
        for p in parameters:
            factors = p.factors or (1.0,) * len(p.set)
            for path, f in zip(p.set, factors, strict=True):
                holder, key = _locate(model, path, p.name)
                holder[key] = float(values[p.name] * f)
        return model

    return build


# ---- evaluation ------------------------------------------------------------------------------
BAND_MARGIN_SHARE = 0.015  # description residuals: margin on every energy share compared


def description_residuals(cats: dict[str, float], want: str, margin: float = BAND_MARGIN_SHARE) -> list[float]:
    """Three hinge residuals, zero when :func:`moorwatch.model.modes.describe_mode` gives ``want`` with
    ``margin`` on every share it compares (``cats`` from :func:`moorwatch.model.modes.description_shares`):
    the first word's category is the largest; a second word's is the next and at least 0.30
    (without one, every other is below 0.30). Units: shares over 0.01."""
    words = want.lower().split(" & ")
    if words == ["weathervane"]:
        return [max(0.0, 0.5 + margin - cats["weathervane"]) / 0.01, 0.0, 0.0]
    rest = {k: v for k, v in cats.items() if k != "weathervane"}
    a = rest.get(words[0], 0.0)
    others = [v for k, v in rest.items() if k != words[0]]
    r = [max(0.0, max(others, default=0.0) - a + margin) / 0.01]
    if len(words) == 1:
        return [*r, max(0.0, max(others, default=0.0) - (0.3 - margin)) / 0.01, 0.0]
    b = rest.get(words[1], 0.0)
    third = [v for k, v in rest.items() if k not in words]
    return [*r, max(0.0, 0.3 + margin - b) / 0.01, max(0.0, max(third, default=0.0) - b + margin) / 0.01]


@dataclass(frozen=True)
class Evaluation:
    """A model's values of every target: ``omega_rad_s``, ``damping_ratio``, ``descriptions`` (the
    model's, per mode target) and their energy ``shares`` (empty where the target gives no
    description), ``static`` and ``rms`` (per target, output units), and the analyses."""

    omega_rad_s: Array
    damping_ratio: Array
    descriptions: tuple[str, ...]
    shares: tuple[dict[str, float], ...]
    static: Array
    rms: Array
    results: tuple[AnalysisResult, ...]
    #: per mode target, the relative gap ln(w_next / w) and ln(w / w_prev) to its neighbours, the
    #: smaller (inf where it has none); empty unless the problem asks for a separation
    gaps: Array = field(default_factory=lambda: np.zeros(0))


@dataclass
class Problem:
    """A calibration problem: ``build`` maps parameter values (by name) to a model dict."""

    build: Callable[[dict[str, float]], dict]
    parameters: tuple[Parameter, ...]
    targets: Targets
    source: str = "model"
    #: None: least squares on the normalised residuals. A number h in (0, 1): the acceptance
    #: form, each target residual r becomes max(0, |r| - h) / (1 - h) (zero within h of its
    #: tolerance, 1 at the tolerance), so that the fit stops improving a target once inside.
    hinge: float | None = None
    #: None, or a relative frequency gap (0.02: 2 %) that every described mode must keep from its
    #: neighbours (a hinge residual each, "(separation)"): two modes that do not couple (the
    #: vertical and the lateral plane of a symmetric model) cross without veering, and at a
    #: crossing which of them takes the place, and the description, is a coin toss
    separation: float | None = None
    evaluations: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        names = [p.name for p in self.parameters]
        if len(set(names)) != len(names):
            raise CalibrationError(f"parameters: duplicate names in {names}")
        spec = self.spec(self.initial_values())
        outputs = {o.name for o in spec.outputs}
        for kind, items in (("static", self.targets.static), ("rms", self.targets.rms)):
            for t in items:
                if t.output not in outputs:
                    raise CalibrationError(f"targets: {kind} output {t.output!r}: the model has no such output; "
                                           f"expected one of {sorted(outputs)}")
        structure = prepare(spec)
        n_modes = structure.n
        if self.separation is not None and not (math.isfinite(self.separation) and self.separation > 0):
            raise CalibrationError(f"separation = {self.separation!r}: expected a relative gap > 0 (0.02: 2 %)")
        for t in self.targets.modes:
            if t.number > n_modes:
                raise CalibrationError(f"targets: mode number {t.number}: the model has {n_modes} modes")
        self._winds = self._distinct_winds()
        self._n_residuals = len(self.residual_labels())

    def _distinct_winds(self) -> list[WindState]:
        winds = [self.targets.wind.state()]
        for t in self.targets.rms:
            w = (t.wind or self.targets.wind).state()
            if w not in winds:
                winds.append(w)
        return winds

    # coordinates
    def initial_values(self) -> dict[str, float]:
        return {p.name: p.initial for p in self.parameters}

    def encode(self, values: dict[str, float]) -> Array:
        return np.array([p.encode(values[p.name]) for p in self.parameters])

    def decode(self, x: Array) -> dict[str, float]:
        return {p.name: p.decode(float(xi)) for p, xi in zip(self.parameters, x, strict=True)}

    def bounds(self) -> tuple[Array, Array]:
        return (np.array([p.encode(p.lower) for p in self.parameters]),
                np.array([p.encode(p.upper) for p in self.parameters]))

    def spec(self, values: dict[str, float]) -> ModelSpec:
        return parse_model_dict(self.build(values), self.source)

    def evaluate(self, values: dict[str, float]) -> Evaluation:
        """Every target's model value at ``values`` (raises :class:`ModelError` for a model that
        cannot be analysed)."""
        self.evaluations += 1
        # analysed at the targets' one or two wind states: no ladder of static tensions
        structure: Structure = prepare(self.spec(values), tension_ladder=False)
        t = self.targets
        need = max((m.number for m in t.modes), default=0)
        if self.separation is not None:  # the next mode above the last target too
            need = min(need + 1, structure.n)
        results = [analyze(structure, w, t.method, describe_modes=0, report_modes=need) for w in self._winds]
        first = results[0]
        idx = [m.number - 1 for m in t.modes]
        shares = tuple(description_shares(structure, first.modes.shapes[:, i]) if m.description else {}
                       for m, i in zip(t.modes, idx, strict=True))
        static = np.array([first.load(s.output).static for s in t.static])
        rms = np.array([results[self._winds.index((r.wind or t.wind).state())].load(r.output).rms for r in t.rms])
        om = first.modes.omega_rad_s[idx] if idx else np.zeros(0)
        ze = first.modes.damping_ratio[idx] if idx else np.zeros(0)
        described = tuple(describe_shares(sh, bool(first.modes.rigid[i])) if sh else ""
                          for sh, i in zip(shares, idx, strict=True))
        gaps = np.zeros(0)
        if self.separation is not None:
            w = first.modes.omega_rad_s
            gaps = np.array([min(math.log(w[i + 1] / w[i]) if i + 1 < w.size else math.inf,
                                 math.log(w[i] / w[i - 1]) if i > 0 and w[i - 1] > 0 else math.inf) for i in idx])
        return Evaluation(om, ze, described, shares, static, rms, tuple(results), gaps)

    def target_residuals(self, ev: Evaluation, hinge: float | None = None) -> Array:
        """The targets' normalised residuals, in the order of :meth:`residual_labels`; with
        ``hinge`` in (0, 1) in their acceptance form (see :attr:`hinge`)."""
        h = hinge

        def cut(x: float) -> float:
            return x if h is None else math.copysign(max(0.0, abs(x) - h) / (1.0 - h), x)

        r: list[float] = []
        for k, (m, om, ze, sh) in enumerate(zip(self.targets.modes, ev.omega_rad_s, ev.damping_ratio, ev.shares,
                                                 strict=True)):
            r.append(cut(math.log(max(om, 1e-9) / m.omega_rad_s) / math.log1p(m.omega_tolerance)))
            if m.damping_ratio is not None:
                r.append(cut((ze - m.damping_ratio) / m.damping_tolerance))  # type: ignore[operator]
            if m.description:
                r += [0.1 * v for v in description_residuals(sh, m.description)]
                if self.separation is not None:  # in the descriptions' units: 0.1 per point of a per cent short
                    r.append(0.1 * max(0.0, self.separation - float(ev.gaps[k])) / 0.01)
        for s, v in zip(self.targets.static, ev.static, strict=True):
            r.append(cut((v - s.value) / s.tolerance))
        for s, v in zip(self.targets.rms, ev.rms, strict=True):
            r.append(cut(math.log(max(v, 1e-300) / s.value) / math.log1p(s.tolerance)))
        return np.array(r)

    def prior_residuals(self, values: dict[str, float]) -> Array:
        r = []
        for p in self.parameters:
            c = p.prior_centre
            if c is None:
                continue
            v = values[p.name]
            r.append(math.log(v / c) / p.prior_sigma if p.scale == "log" else (v - c) / p.prior_sigma)  # type: ignore[operator]
        return np.array(r)

    def residual_labels(self) -> list[str]:
        out = []
        for m in self.targets.modes:
            out.append(f"mode {m.number} omega")
            if m.damping_ratio is not None:
                out.append(f"mode {m.number} damping")
            if m.description:
                out += [f"mode {m.number} description ({k})" for k in ("lead", "second", "third")]
                if self.separation is not None:
                    out.append(f"mode {m.number} description (separation)")
        out += [f"static {s.output}" for s in self.targets.static]
        out += [f"rms {s.output}" for s in self.targets.rms]
        out += [f"prior {p.name}" for p in self.parameters if p.prior_centre is not None]
        return out

    def residuals(self, x: Array, plain: bool = False) -> Array:
        """All residuals at solver coordinates ``x`` (``plain``: without the hinge); a model
        that cannot be analysed scores 1e3 on every residual (the solver steps back from it)."""
        r = self.try_residuals(x, plain)
        return np.full(self._n_residuals, 1e3) if r is None else r

    def try_residuals(self, x: Array, plain: bool = False) -> Array | None:
        """:meth:`residuals`, or None where the model cannot be built or analysed (outside what
        its builder allows: the values break one of its constraints)."""
        values = self.decode(x)
        try:
            ev = self.evaluate(values)
            r = np.concatenate([self.target_residuals(ev, None if plain else self.hinge),
                                self.prior_residuals(values)])
        except (ModelError, np.linalg.LinAlgError, ValueError, FloatingPointError):
            return None
        return np.where(np.isfinite(r), r, 1e3)

    def cost(self, x: Array) -> float:
        return 0.5 * float(np.sum(self.residuals(x) ** 2))


@dataclass(frozen=True)
class FitResult:
    """The fitted ``values`` (by name), the final ``cost`` (1/2 sum r^2), the residuals, the
    Jacobian ``jacobian`` (residuals, parameters) in solver coordinates at the solution, and the
    number of model evaluations."""

    values: dict[str, float]
    x: Array
    cost: float
    residuals: Array
    jacobian: Array
    evaluations: int
    status: str


def _subset_cost(z: Array, problem: Problem, x_full: Array, idx: list[int]) -> float:
    x = x_full.copy()
    x[idx] = z
    return problem.cost(x)


def _start_values(problem: Problem, start: dict[str, float] | None) -> dict[str, float]:
    """The parameters' initial values, updated with ``start`` (every name must be a parameter)."""
    values = dict(problem.initial_values())
    if start:
        unknown = sorted(set(start) - set(values))
        if unknown:
            raise CalibrationError(f"start: unknown parameters {unknown}")
        values.update(start)
    return values


def fit(problem: Problem, start: dict[str, float] | None = None, *, global_search: bool = False,
        subset: list[str] | None = None, seed: int = 1, popsize: int = 8, generations: int = 100,
        max_evaluations: int = 2000, workers: int = 1,
        progress: Callable[[str, int, float], None] | None = None) -> FitResult:
    """Fit ``problem`` from ``start`` (default the parameters' initial values). With
    ``global_search`` a seeded differential evolution over the bounds of ``subset`` (default all
    parameters; the rest held) comes first; then bounded least squares over every parameter.
    ``progress(stage, evaluations, best_cost)`` is called as the fit goes."""
    lo, hi = problem.bounds()
    values = _start_values(problem, start)
    x0 = np.clip(problem.encode(values), lo, hi)
    names = [p.name for p in problem.parameters]
    best = [math.inf]

    def tracked(x: Array) -> Array:
        r = problem.residuals(x)
        c = 0.5 * float(r @ r)
        if c < best[0]:
            best[0] = c
        if progress is not None:
            progress("least squares", problem.evaluations, best[0])
        return r

    if global_search:
        unknown = sorted(set(subset or []) - set(names))
        if unknown:
            raise CalibrationError(f"subset: unknown parameters {unknown}; expected some of {names}")
        idx = [names.index(n) for n in subset] if subset else list(range(len(names)))

        def cb(intermediate_result: scipy.optimize.OptimizeResult) -> None:
            if progress is not None:
                progress("global search", problem.evaluations, float(intermediate_result.fun))

        de = scipy.optimize.differential_evolution(
            _subset_cost, list(zip(lo[idx], hi[idx], strict=True)), args=(problem, x0, idx), seed=seed,
            maxiter=generations, popsize=popsize, x0=x0[idx], tol=1e-10, polish=False, workers=workers,
            updating="deferred" if workers != 1 else "immediate", mutation=(0.5, 1.0), recombination=0.7,
            callback=cb)
        x0 = x0.copy()
        x0[idx] = de.x
    x0 = np.clip(x0, lo + 1e-12 * (hi - lo), hi - 1e-12 * (hi - lo))
    sol = scipy.optimize.least_squares(tracked, x0, bounds=(lo, hi), max_nfev=max_evaluations,
                                       diff_step=1e-4, xtol=1e-10, ftol=1e-10, gtol=1e-10)
    return FitResult(problem.decode(sol.x), sol.x, float(sol.cost), sol.fun, sol.jac, problem.evaluations,
                     sol.message)


def random_search(problem: Problem, start: dict[str, float] | None = None, *, evaluations: int = 10_000,
                  seed: int = 1, description_weight: float = 1.0, start_x: Array | None = None,
                  progress: Callable[[str, int, float], None] | None = None) -> FitResult:
    """A seeded (1+1) random search from ``start``: ``evaluations`` trials, each moving one to
    four parameters (at most all) at random by a normal step whose standard deviation is a
    share of their bounded range drawn log-uniformly from 0.3 % to 15 % (solver coordinates,
    clipped to the bounds), kept where it lowers the cost. The cost is 1/2 sum r^2 of
    :meth:`Problem.residuals` with the description residuals times ``description_weight``:
    where the hinge residuals of mode descriptions flip between orderings of near modes (a
    veering pair), least squares has no slope to follow and the priors' pull can outweigh
    them; a weight above 1 lets the search trade the soft priors for the acceptance criteria.
    Deterministic for a seed. The returned ``cost`` is the weighted one; ``jacobian`` is
    empty. ``start_x`` (parameters,): the start in solver coordinates instead of ``start``, as
    a fit returns it (its ``x``): the values' round trip through 10^x and log10 can move a
    log-scaled coordinate by an ulp, and the search would then start from a point a little
    worse (or better) than the fit's."""
    lo, hi = problem.bounds()
    values = _start_values(problem, start)
    if not (evaluations >= 0 and math.isfinite(description_weight) and description_weight > 0):
        raise CalibrationError(f"random search: evaluations = {evaluations!r}, description_weight = "
                               f"{description_weight!r}: expected evaluations >= 0 and a weight > 0")
    w = np.array([description_weight if "description" in label else 1.0 for label in problem.residual_labels()])
    if start_x is not None:
        x = np.asarray(start_x, float).copy()
        if x.shape != lo.shape:
            raise CalibrationError(f"start_x: shape {x.shape}, expected ({lo.size},), one per parameter")
    else:
        x = problem.encode(values)
    r = problem.residuals(x) * w
    cost = 0.5 * float(r @ r)
    rng = np.random.default_rng(seed)
    lo_s, hi_s = math.log(0.003), math.log(0.15)
    for k in range(1, evaluations + 1):
        y = x.copy()
        m = min(int(rng.integers(1, 5)), x.size)
        sel = rng.choice(x.size, size=m, replace=False)
        step = math.exp(rng.uniform(lo_s, hi_s))
        y[sel] += rng.normal(0.0, step, m) * (hi[sel] - lo[sel])
        y = np.clip(y, lo, hi)
        ry = problem.residuals(y) * w
        cy = 0.5 * float(ry @ ry)
        if cy < cost:
            x, cost, r = y, cy, ry
        if progress is not None:
            progress("random search", k, cost)
    return FitResult(problem.decode(x), x, cost, r, np.zeros((r.size, 0)), problem.evaluations,
                     f"{evaluations} trials")


# ---- uncertainty and identifiability ---------------------------------------------------------
@dataclass(frozen=True)
class Identifiability:
    """At a fit: ``sd`` (parameters,) the standard deviation of each parameter in solver
    coordinates (log10 for log-scaled) from (J^T J)^-1, ``relative_sd`` the same as a relative
    (log-scaled: ln(10) sd) or absolute (linear) spread in the parameter's terms, ``prior_sd``
    the prior's in the same terms (nan without a prior), ``data_share`` the share of each
    parameter's information that comes from the targets rather than its prior (0: the prior
    alone decides it; 1: the targets do), ``identified`` whether the targets pin it (a data share
    of at least a half and a spread below a quarter of its bounded range, in solver coordinates),
    and ``sensitivity`` (targets, parameters): how many tolerances a target moves for a 1 %
    change of a log-scaled parameter, or for 1 % of a linear parameter's bounded range."""

    labels: tuple[str, ...]
    names: tuple[str, ...]
    sd: Array
    relative_sd: Array
    prior_sd: Array
    data_share: Array
    identified: NDArray[np.bool_]
    sensitivity: Array
    #: per parameter: '' (a central difference), 'lower' or 'upper' (the model cannot be built a
    #: step below or above the fit: a constraint of its builder is active there, and the
    #: derivative is one-sided, from the side that can), or 'both' (neither: no derivative)
    edge: tuple[str, ...] = ()


def jacobian(problem: Problem, x: Array, step: float = 1e-4) -> tuple[Array, tuple[str, ...]]:
    """Jacobian (residuals, parameters) of the plain residuals (no hinge) at solver coordinates
    ``x`` by central differences, steps ``step`` times each parameter's bounded range; one-sided
    at a bound, and where the model cannot be built on one side (never a difference with a failed
    evaluation's fill, which would read as a huge sensitivity). Returns the Jacobian and, per
    parameter, the side that could not be evaluated ('', 'lower', 'upper' or 'both', whose column
    is NaN; see :attr:`Identifiability.edge`)."""
    lo, hi = problem.bounds()
    centre = problem.try_residuals(x, plain=True)
    if centre is None:
        raise CalibrationError("the model cannot be built at the fitted values: no Jacobian there")
    cols, edges = [], []
    for i in range(x.size):
        h = step * (hi[i] - lo[i])
        a, b = x.copy(), x.copy()
        a[i] = max(lo[i], x[i] - h)
        b[i] = min(hi[i], x[i] + h)
        ra = problem.try_residuals(a, plain=True) if a[i] < x[i] else centre
        rb = problem.try_residuals(b, plain=True) if b[i] > x[i] else centre
        edge = "both" if ra is None and rb is None else "lower" if ra is None else "upper" if rb is None else ""
        if edge == "both":
            cols.append(np.full(centre.size, np.nan))
        elif edge == "lower":
            cols.append((rb - centre) / (b[i] - x[i]))
        elif edge == "upper":
            cols.append((centre - ra) / (x[i] - a[i]))
        else:
            cols.append((rb - ra) / (b[i] - a[i]))
        edges.append(edge)
    return np.column_stack(cols), tuple(edges)


def identifiability(problem: Problem, result: FitResult) -> Identifiability:
    """Uncertainty and identifiability at ``result`` (see :class:`Identifiability`), from the
    Jacobian of the plain residuals at the solution (:func:`jacobian`)."""
    j, edges = jacobian(problem, result.x)
    j = np.nan_to_num(j, nan=0.0)  # no derivative on either side: no information from it
    labels = problem.residual_labels()
    n_targets = len(labels) - sum(p.prior_centre is not None for p in problem.parameters)
    jt = j[:n_targets]
    info_all = j.T @ j
    info_data = jt.T @ jt
    cov = np.linalg.pinv(info_all, rcond=1e-12)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    ln10 = math.log(10.0)
    log = np.array([p.scale == "log" for p in problem.parameters])
    rel = np.where(log, ln10 * sd, sd)
    prior_sd = np.array([(p.prior_sigma if p.prior_centre is not None else math.nan) or math.nan
                         for p in problem.parameters])
    diag_all = np.diag(info_all)
    lo, hi = problem.bounds()
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(diag_all > 0, np.diag(info_data) / diag_all, 0.0)
        # per 1 %: d r / d ln p * 0.01 = d r / d log10 p * 0.01 / ln 10; per 1 % of the range
        sens = np.where(log[None, :], jt * (0.01 / ln10), jt * (0.01 * (hi - lo))[None, :])
    identified = (share >= 0.5) & (sd < 0.25 * (hi - lo))
    return Identifiability(tuple(labels[:n_targets]), tuple(p.name for p in problem.parameters), sd, rel, prior_sd,
                           share, identified, sens, edges)


__all__ = [
    "CalibrationError", "Evaluation", "FitResult", "Identifiability", "ModeTarget", "Parameter", "Problem",
    "RmsTarget", "StaticTarget", "Targets", "WindSpec", "description_residuals", "fit", "identifiability", "jacobian",
    "parse_parameters", "parse_targets", "path_builder", "random_search",
]
