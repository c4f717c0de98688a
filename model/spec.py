"""The model description: a validated, frozen schema of nodes, masses, elements and aerodynamics.

A model is written as TOML (see ``model/data/aerostat_50m.toml``) and parsed here from text or a
dict; reading the file from disk is the caller's job (the core does no I/O). Every key carries its
unit in its name (``ea_n``, ``xyz_m``, ``mass_kg``). Frame: the paper's, origin at the aerostat
nose, X aft, Y port, Z down. Degrees of freedom of a node are named ``x``, ``y``, ``z``
(translations, m) and ``rx``, ``ry``, ``rz`` (rotations about the global axes, rad).

A broken description raises :class:`moorwatch.model.errors.ModelError` whose message names the item, the
value and what was expected.
"""

from __future__ import annotations

import math
import tomllib
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from moorwatch.model.errors import ModelError
from moorwatch.model.rules import Monitoring, check_targets

DOF_NAMES: tuple[str, ...] = ("x", "y", "z", "rx", "ry", "rz")
Dof = Literal["x", "y", "z", "rx", "ry", "rz"]
Component = Literal["fx", "fy", "fz", "mx", "my", "mz"]
SectionComponent = Literal["axial", "shear_y", "shear_z", "torsion", "moment_y", "moment_z"]

Vec3 = Annotated[tuple[float, float, float], Field(description="3-vector, paper frame")]
Pos = Annotated[float, Field(gt=0.0)]
NonNeg = Annotated[float, Field(ge=0.0)]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    @model_validator(mode="after")
    def _finite(self) -> _Frozen:
        for name, value in self:
            values = value if isinstance(value, tuple) else (value,)
            for v in values:
                if isinstance(v, float) and not math.isfinite(v):
                    raise ValueError(f"field {name!r} = {v!r}: expected a finite number")
        return self


class Node(_Frozen):
    """A point of the model; ``xyz_m`` in the paper frame (m)."""

    id: str = Field(min_length=1)
    xyz_m: Vec3


class Mass(_Frozen):
    """A lumped mass at a node.

    Translational mass is either isotropic (``mass_kg``) or split along an axis into
    ``axial_kg`` (along ``axis``) and ``transverse_kg`` (normal to it): the added mass of a hull.
    ``inertia_kg_m2`` is the rotary inertia (Ixx, Iyy, Izz) about the node, global axes, kg m^2.
    ``gravity`` says whether this mass has weight (structure: yes; enclosed gas and apparent
    mass: no, the gas weight is already netted out of the gross lift).
    """

    id: str = Field(min_length=1)
    node: str
    mass_kg: NonNeg | None = None
    axial_kg: NonNeg | None = None
    transverse_kg: NonNeg | None = None
    axis: Vec3 = (1.0, 0.0, 0.0)
    inertia_kg_m2: tuple[NonNeg, NonNeg, NonNeg] = (0.0, 0.0, 0.0)
    gravity: bool = True

    @model_validator(mode="after")
    def _one_form(self) -> Mass:
        iso = self.mass_kg is not None
        aniso = self.axial_kg is not None or self.transverse_kg is not None
        if iso == aniso:
            raise ValueError(
                "give either mass_kg (isotropic) or both axial_kg and transverse_kg, not "
                f"mass_kg={self.mass_kg}, axial_kg={self.axial_kg}, transverse_kg={self.transverse_kg}"
            )
        if aniso and (self.axial_kg is None or self.transverse_kg is None):
            raise ValueError("axial_kg and transverse_kg must be given together")
        total = (self.mass_kg or 0.0) + (self.axial_kg or 0.0) + (self.transverse_kg or 0.0)
        if total <= 0.0 and sum(self.inertia_kg_m2) <= 0.0:
            raise ValueError(f"mass {self.id!r} has no mass and no inertia: expected > 0")
        if math.hypot(*self.axis) == 0.0:
            raise ValueError("axis = (0, 0, 0): expected a non-zero vector")
        return self


class RigidBody(_Frozen):
    """A rigid body: every slave node moves with the master node (6 DOF)."""

    id: str = Field(min_length=1)
    master: str
    slaves: tuple[str, ...] = Field(min_length=1)


class Truss(_Frozen):
    """An axial element (mooring line): ``ea_n`` axial stiffness EA (N); ``pretension_n`` the
    installed tension at the reference geometry (N, tension positive); its static tension adds
    the geometric stiffness T/L normal to the line."""

    id: str = Field(min_length=1)
    nodes: tuple[str, str]
    ea_n: Pos
    pretension_n: float = 0.0
    mass_per_length_kg_m: NonNeg = 0.0


class Beam(_Frozen):
    """A 3D Euler-Bernoulli beam. Local x runs from the first node to the second; the local
    x-y plane contains ``orientation`` (a vector not parallel to the beam). ``iy_m4`` resists
    bending about local y (deflection along local z), ``iz_m4`` about local z.
    ``stiffness_damping_s`` is a stiffness-proportional (Rayleigh beta) structural damping, s."""

    id: str = Field(min_length=1)
    nodes: tuple[str, str]
    e_pa: Pos
    g_pa: Pos
    area_m2: Pos
    iy_m4: Pos
    iz_m4: Pos
    j_m4: Pos
    orientation: Vec3 = (0.0, 0.0, 1.0)
    mass_per_length_kg_m: NonNeg = 0.0
    stiffness_damping_s: NonNeg = 0.0
    group: str = Field(default="", description="name used in mode descriptions, e.g. 'boom'")


class Spring(_Frozen):
    """A linear spring on one DOF, to ground (``node_j`` absent) or between two nodes.
    Stiffness in N/m for translations, N m/rad for rotations."""

    id: str = Field(min_length=1)
    node: str
    node_j: str | None = None
    dof: Dof
    stiffness: Pos


class Damper(_Frozen):
    """A viscous damper on one DOF, to ground or between two nodes: N s/m or N m s/rad."""

    id: str = Field(min_length=1)
    node: str
    node_j: str | None = None
    dof: Dof
    damping: Pos


class Support(_Frozen):
    """Fixed DOFs of a node."""

    node: str
    fixed: tuple[Dof, ...] = Field(min_length=1)


class Bearing(_Frozen):
    """The mast's base bearing: fixed in every DOF but the rotation about the vertical (rz).

    ``viscous_n_m_s_rad``: viscous damping torque per angular velocity; ``coulomb_torque_n_m``:
    the friction torque, linearised stochastically (c_eq = sqrt(2/pi) T_c / sigma_rate)."""

    node: str
    viscous_n_m_s_rad: NonNeg = 0.0
    coulomb_torque_n_m: NonNeg = 0.0


class Aero(_Frozen):
    """Aerodynamics of the hull, in the paper's notation (Eq. 8) with S_ref = volume^(2/3).

    Forces act at ``center_of_pressure`` (a hull node). With q = rho U^2 / 2:
    steady drag along +X = q S cx0 (the paper's X0), steady force along +Z = q S cz0 (negative is
    aerodynamic lift), steady pitching moment about +Y = q S L cm0. Gust forces: X' = rho S U cx0 u,
    Y' = q S y_beta v/U, Z' = q S z_alpha w/U (Eq. 8 in its consistent form). Aerodynamic
    dampers at the centre of pressure: c_x = rho S U cx0, c_y = q S y_beta / U, c_z = q S z_alpha / U;
    rotational dampers about the centre of pressure: (rho S U L^2 / 2) times roll_damping, pitch_damping,
    yaw_damping. The weathercock spring is a lateral spring at the centre of pressure,
    k = q S y_beta / r, r the horizontal distance from the bearing axis (paper, 'Stiffness').
    ``gross_lift_n`` acts upward (-Z) at ``center_of_buoyancy``."""

    air_density_kg_m3: Pos = 1.225
    reference_area_m2: Pos
    reference_length_m: Pos
    center_of_pressure: str
    center_of_buoyancy: str
    gross_lift_n: NonNeg
    cx0: NonNeg
    cz0: float = 0.0
    cm0: float = 0.0
    y_beta: NonNeg
    z_alpha: NonNeg
    roll_damping: NonNeg = 0.0
    pitch_damping: NonNeg = 0.0
    yaw_damping: NonNeg = 0.0
    weathercock_spring: bool = True
    # options beyond the paper's method, each off (the paper's choice) by default
    weathercock_drag: bool = Field(False, description="add the drag's arm to the weathercock spring: "
                                   "k = q S (y_beta + cx0) / r")
    gust_inertia_kg: Vec3 = Field((0.0, 0.0, 0.0), description="fluid inertia rho V + apparent mass per axis "
                                  "(kg): adds the force m dv/dt of an accelerating gust")
    gust_averaging_length_m: NonNeg = Field(0.0, description="hull length over which a convected gust is "
                                            "averaged (m); 0: a point gust, the paper's")
    spectrum: Literal["dryden", "dryden_hdbk", "von_karman"] = Field(
        "dryden", description="turbulence spectrum: Eq. (7) repaired with MIL-F-8785C's L/pi on v and w "
        "('dryden'), with its printed 2L/pi and MIL-HDBK-1797's shape ('dryden_hdbk'), or von Karman")


class Output(_Frozen):
    """A named load output.

    kind ``tension``: a truss's tension (N, positive in tension).
    kind ``node_force``: the force or moment that beam ``element`` exerts on ``node`` (global axes).
    kind ``section``: a beam's internal resultant at the end ``node``, on the face whose outward
    normal is the local +x direction (axial > 0 in tension; torsion about local x).
    kind ``spring``: a spring's force (N or N m), positive when it is stretched."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_]+$")
    kind: Literal["tension", "node_force", "section", "spring"]
    element: str
    node: str | None = None
    component: Component | SectionComponent | None = None
    unit: Literal["N", "N m"] = "N"
    description: str = ""
    tension_only: bool = False


class Display(_Frozen):
    """Drawing-only description of the hull envelope (the paper's 'plotting elements'): an
    ellipsoid of revolution of ``hull_length_m`` and ``hull_diameter_m`` whose nose is at node
    ``hull_nose`` and whose axis points aft along +X. No effect on the analysis."""

    hull_nose: str
    hull_length_m: Pos
    hull_diameter_m: Pos


class ModelInfo(_Frozen):
    name: str = Field(min_length=1)
    description: str = ""
    gravity_m_s2: Pos = 9.80665


class ModelSpec(_Frozen):
    """A whole model. Build with :func:`parse_model_toml` or :func:`parse_model_dict`."""

    model: ModelInfo
    nodes: tuple[Node, ...] = Field(min_length=1)
    masses: tuple[Mass, ...] = Field(min_length=1)
    rigid_bodies: tuple[RigidBody, ...] = ()
    trusses: tuple[Truss, ...] = ()
    beams: tuple[Beam, ...] = ()
    springs: tuple[Spring, ...] = ()
    dampers: tuple[Damper, ...] = ()
    supports: tuple[Support, ...] = ()
    bearing: Bearing | None = None
    aero: Aero
    outputs: tuple[Output, ...] = Field(min_length=1)
    display: Display | None = None
    monitoring: Monitoring = Field(default_factory=Monitoring, description="allowables and default alert rules "
                                   "(moorwatch.model.rules)")

    @model_validator(mode="after")
    def _references(self) -> ModelSpec:
        node_ids = [n.id for n in self.nodes]
        _unique("nodes", node_ids)
        known = set(node_ids)
        elements: dict[str, str] = {}
        for group in ("trusses", "beams", "springs", "dampers", "masses", "rigid_bodies"):
            for item in getattr(self, group):
                if item.id in elements:
                    raise ValueError(
                        f"{group} id {item.id!r} is already used by {elements[item.id]}: "
                        "expected unique ids"
                    )
                elements[item.id] = group
        _unique("outputs", [o.name for o in self.outputs])

        def need(where: str, node: str | None) -> None:
            if node is not None and node not in known:
                raise ValueError(f"{where} names node {node!r}, which is not defined in nodes")

        for m in self.masses:
            need(f"masses {m.id!r}", m.node)
        slaved: dict[str, str] = {}
        masters = set()
        for rb in self.rigid_bodies:
            need(f"rigid_bodies {rb.id!r} master", rb.master)
            masters.add(rb.master)
            for s in rb.slaves:
                need(f"rigid_bodies {rb.id!r} slave", s)
                if s == rb.master:
                    raise ValueError(f"rigid_bodies {rb.id!r}: node {s!r} is its own master")
                if s in slaved:
                    raise ValueError(
                        f"rigid_bodies {rb.id!r}: node {s!r} is already a slave of {slaved[s]!r}"
                    )
                slaved[s] = rb.id
        for m in masters:
            if m in slaved:
                raise ValueError(f"master node {m!r} is also a slave of {slaved[m]!r}: not supported")
        pos = {n.id: n.xyz_m for n in self.nodes}
        for t in self.trusses:
            for n in t.nodes:
                need(f"trusses {t.id!r}", n)
            if t.nodes[0] == t.nodes[1] or _dist(pos[t.nodes[0]], pos[t.nodes[1]]) == 0.0:
                raise ValueError(f"trusses {t.id!r}: its two nodes coincide; expected a length > 0")
        for b in self.beams:
            for n in b.nodes:
                need(f"beams {b.id!r}", n)
            a, c = pos[b.nodes[0]], pos[b.nodes[1]]
            length = _dist(a, c)
            if length == 0.0:
                raise ValueError(f"beams {b.id!r}: its two nodes coincide; expected a length > 0")
            ex = [(c[i] - a[i]) / length for i in range(3)]
            o = b.orientation
            cross = (ex[1] * o[2] - ex[2] * o[1], ex[2] * o[0] - ex[0] * o[2], ex[0] * o[1] - ex[1] * o[0])
            if math.hypot(*cross) < 1e-6 * max(math.hypot(*o), 1e-300):
                raise ValueError(
                    f"beams {b.id!r}: orientation {o} is parallel to the beam axis; "
                    "expected a vector in the local x-y plane, not along x"
                )
        for s in (*self.springs, *self.dampers):
            need(f"{type(s).__name__.lower()}s {s.id!r}", s.node)
            need(f"{type(s).__name__.lower()}s {s.id!r} node_j", s.node_j)
        for sup in self.supports:
            need("supports", sup.node)
            if sup.node in slaved:
                raise ValueError(f"supports: node {sup.node!r} is a rigid-body slave; support its master")
        if self.bearing is not None:
            need("bearing", self.bearing.node)
            if self.bearing.node in slaved:
                raise ValueError(f"bearing: node {self.bearing.node!r} is a rigid-body slave")
        if self.display is not None:
            need("display hull_nose", self.display.hull_nose)
        need("aero center_of_pressure", self.aero.center_of_pressure)
        need("aero center_of_buoyancy", self.aero.center_of_buoyancy)
        if self.aero.weathercock_spring and self.bearing is None:
            raise ValueError("aero.weathercock_spring = true needs a bearing to measure the arm from")
        if not self.supports and self.bearing is None:
            raise ValueError("the model has no supports and no bearing: the system is unconstrained")
        by_id = {e.id: g for e_group in ("trusses", "beams", "springs") for e in getattr(self, e_group)
                 for g in (e_group,)}
        for o in self.outputs:
            group = by_id.get(o.element)
            want = {"tension": "trusses", "section": "beams", "node_force": "beams",
                    "spring": "springs"}[o.kind]
            if group is None:
                raise ValueError(f"outputs {o.name!r} names element {o.element!r}, which is not defined")
            if group != want:
                raise ValueError(
                    f"outputs {o.name!r}: kind {o.kind!r} needs an element of {want}, "
                    f"but {o.element!r} is one of {group}"
                )
            if o.kind in ("node_force", "section"):
                elem = next(e for e in self.beams if e.id == o.element)
                if o.node not in elem.nodes:
                    raise ValueError(
                        f"outputs {o.name!r}: node {o.node!r} is not an end of {o.element!r} "
                        f"(ends {elem.nodes})"
                    )
                comps = Component.__args__ if o.kind == "node_force" else SectionComponent.__args__
                if o.component not in comps:
                    raise ValueError(
                        f"outputs {o.name!r}: component {o.component!r} is not one of {comps}"
                    )
        names = [o.name for o in self.outputs]
        for name in self.monitoring.limits:
            if name not in names:
                raise ValueError(f"monitoring.limits names {name!r}, which is not an output; expected some of {names}")
        check_targets(self.monitoring.rules, {o.name: o.tension_only or o.kind == "tension" for o in self.outputs},
                      "monitoring")
        return self

    def node_positions(self) -> dict[str, tuple[float, float, float]]:
        """Node id -> position (m, paper frame)."""
        return {n.id: n.xyz_m for n in self.nodes}


def _unique(group: str, ids: list[str]) -> None:
    seen: set[str] = set()
    for i in ids:
        if i in seen:
            raise ValueError(f"{group}: duplicate id {i!r}; expected unique ids")
        seen.add(i)


def _dist(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b, strict=True)))


def _describe_location(data: dict[str, Any], loc: tuple[Any, ...]) -> str:
    parts: list[str] = []
    node: Any = data
    for key in loc:
        if isinstance(key, int):
            label = f"[{key}]"
            if isinstance(node, list | tuple) and key < len(node) and isinstance(node[key], dict):
                ident = node[key].get("id") or node[key].get("name") or node[key].get("node")
                if ident is not None:
                    label += f" ({ident!r})"
            parts.append(label)
            node = node[key] if isinstance(node, list | tuple) and key < len(node) else None
        else:
            parts.append(("." if parts else "") + str(key))
            node = node.get(key) if isinstance(node, dict) else None
    return "".join(parts) or "model"


def parse_model_dict(data: dict[str, Any], source: str = "model") -> ModelSpec:
    """Validate a model given as a dict (the parsed TOML). Raises :class:`ModelError`."""
    try:
        return ModelSpec.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors(include_url=False):
            loc = _describe_location(data, tuple(err["loc"]))
            value = err.get("input")
            shown = repr(value) if not isinstance(value, dict) else "{...}"
            if len(shown) > 80:
                shown = shown[:77] + "..."
            lines.append(f"{loc}: {err['msg']} (got {shown})")
        raise ModelError(f"{source}: invalid model:\n  " + "\n  ".join(lines)) from exc


def parse_model_toml(text: str, source: str = "model") -> ModelSpec:
    """Parse and validate a model written as TOML text. Raises :class:`ModelError`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"{source}: not valid TOML: {exc}") from exc
    return parse_model_dict(data, source)
