"""The structure as drawn by the dashboards (Rerun and Foxglove): its elements as line segments
in the paper's frame (m; X aft along the hull's axis, Z down), the hull's outline, and each
monitored element's state from the loads and the alerts.

The state of an element is that of the outputs that name it (a truss's tension, a beam's
node force): ``critical`` or ``warning`` while an alert of that severity fires for one of them,
else ``slack`` where a line's linear model does not hold (its static tension below k_design
RMS), else ``normal``. Elements no output names are drawn as ``structure``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from moorwatch.model.assembly import Structure
from moorwatch.service.pipeline.events import Events

#: RGB of each state, the same in Rerun and Foxglove
STATE_RGB = {"structure": (150, 160, 175), "normal": (40, 160, 90), "slack": (150, 80, 200),
             "warning": (235, 140, 20), "critical": (215, 30, 40)}
HULL_RGB = (200, 200, 200)


def element_segments(structure: Structure) -> dict[str, list[np.ndarray]]:
    """Element id -> its segments (each a (2, 3) array of end points, m, paper frame, Z
    down): every beam and truss, and each rigid link as ``<body>`` (one segment per slave)."""
    spec = structure.spec
    pos = spec.node_positions()
    out: dict[str, list[np.ndarray]] = {}
    for el in [*spec.beams, *spec.trusses]:
        out.setdefault(el.id, []).append(np.array([pos[el.nodes[0]], pos[el.nodes[1]]], float))
    for rb in spec.rigid_bodies:
        out.setdefault(rb.id, []).extend(np.array([pos[rb.master], pos[s]], float) for s in rb.slaves)
    return out


def monitored_elements(structure: Structure) -> dict[str, tuple[str, ...]]:
    """Element id -> the outputs (load components) that name it, for elements that are drawn."""
    drawn = element_segments(structure)
    out: dict[str, list[str]] = {}
    for o in structure.spec.outputs:
        if o.element in drawn:
            out.setdefault(o.element, []).append(o.name)
    return {k: tuple(v) for k, v in out.items()}


def hull_profile(structure: Structure, n: int = 48) -> tuple[np.ndarray, np.ndarray] | None:
    """The hull's ellipsoid of revolution from the model file's ``[display]``: (x (n,), r (n,)),
    m, its meridian from the nose (x along the axis, paper frame) and the radius there; None
    without ``[display]``."""
    d = structure.spec.display
    if d is None:
        return None
    x0 = structure.spec.node_positions()[d.hull_nose][0]
    a, r = d.hull_length_m / 2, d.hull_diameter_m / 2
    t = np.linspace(0, np.pi, n)
    return x0 + a * (1 - np.cos(t)), r * np.sin(t)


def hull_outline(structure: Structure, n: int = 48) -> list[np.ndarray]:
    """Eight meridians of the hull (:func:`hull_profile`) as (n, 3) arrays, m, paper frame,
    around its axis through the nose; none without ``[display]``."""
    prof = hull_profile(structure, n)
    if prof is None:
        return []
    x, rad = prof
    nose = np.array(structure.spec.node_positions()[structure.spec.display.hull_nose])
    return [np.column_stack([x, nose[1] + rad * np.cos(phi), nose[2] + rad * np.sin(phi)])
            for phi in np.linspace(0, 2 * np.pi, 9)[:-1]]


_RANK = {"normal": 0, "slack": 1, "warning": 2, "critical": 3}


@dataclass
class SceneState:
    """Each monitored element's state at one site, updated from the pipeline's events.
    :meth:`update` returns the elements whose state changed (so that a sink draws only those)."""

    elements: dict[str, tuple[str, ...]]
    firing: dict[str, str] = field(default_factory=dict)  # alert identity -> severity, while firing
    valid: dict[str, bool] = field(default_factory=dict)  # component -> linear_valid at the last loads
    states: dict[str, str] = field(default_factory=dict)  # element -> state

    @classmethod
    def of(cls, structure: Structure) -> SceneState:
        return cls(monitored_elements(structure))

    def update(self, ev: Events) -> dict[str, str]:
        moved = bool(ev.alerts)
        for a in ev.alerts:
            if a.to_state in ("firing", "recovering"):  # an episode lasts until it clears
                self.firing[a.identity] = a.severity
            else:
                self.firing.pop(a.identity, None)
        if ev.loads:
            valid = ev.loads[-1].valid_by_component()
            if valid != self.valid:
                self.valid, moved = valid, True
        if not moved and self.states:  # the states are those of the alerts and validity they were made of
            return {}
        top: dict[str, str] = {}  # component -> critical where one of its alerts is, else the severity firing
        for ident, sev in self.firing.items():
            comp = ident.split("/")[1]  # site/component/kind/severity
            if sev == "critical" or comp not in top:
                top[comp] = sev
        changed = {}
        for el, comps in self.elements.items():
            st = max((self._component_state(c, top) for c in comps), key=_RANK.__getitem__)
            if self.states.get(el) != st:
                self.states[el] = changed[el] = st
        return changed

    def _component_state(self, component: str, top: dict[str, str]) -> str:
        sev = top.get(component)
        if sev is not None:
            return "critical" if sev == "critical" else "warning"
        return "normal" if self.valid.get(component, True) else "slack"


# ---- Foxglove: foxglove.SceneUpdate ---------------------------------------------------------
_VEC3 = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"},
                                          "z": {"type": "number"}}}
_COLOR = {"type": "object", "description": "RGBA, each 0 to 1",
          "properties": {k: {"type": "number"} for k in "rgba"}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": {
    "type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}}}
#: the part of Foxglove's well-known foxglove.SceneUpdate schema that these messages use (line
#: lists and texts); Foxglove recognises the type by the schema's name
SCENE_UPDATE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "the structure of a site, each monitored element coloured by its load and alert state",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": _TIME, "frame_locked": {"type": "boolean"},
            "metadata": {"type": "array", "items": {"type": "object", "properties": {
                "key": {"type": "string"}, "value": {"type": "string"}}}},
            "lines": {"type": "array", "items": {"type": "object", "properties": {
                "type": {"type": "integer", "description": "0 strip, 1 loop, 2 list"}, "pose": _POSE,
                "thickness": {"type": "number"}, "scale_invariant": {"type": "boolean"},
                "points": {"type": "array", "items": _VEC3}, "color": _COLOR,
                "colors": {"type": "array", "items": _COLOR},
                "indices": {"type": "array", "items": {"type": "integer"}}}}},
            "texts": {"type": "array", "items": {"type": "object", "properties": {
                "pose": _POSE, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
                "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": {"type": "string"}}}},
            **{k: {"type": "array"} for k in ("arrows", "cubes", "spheres", "cylinders", "triangles", "models")},
        }}},
    },
}
#: the paper's frame is Z down; Foxglove's is Z up: a half turn about X maps one on the other
_Z_UP = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 1.0, "y": 0.0, "z": 0.0, "w": 0.0}}


def _rgba(rgb: tuple[int, int, int], a: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0] / 255, "g": rgb[1] / 255, "b": rgb[2] / 255, "a": a}


def _entity(site: str, time_ns: int, ident: str, segments: list[np.ndarray], rgb, thickness: float,
            label: str | None = None, line_type: int = 2) -> dict:
    pts = [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for seg in segments for p in seg]
    texts = []
    if label:
        mid = np.mean(np.vstack(segments), axis=0)
        texts.append({"pose": {"position": {"x": float(mid[0]), "y": float(mid[1]), "z": float(mid[2])},
                               "orientation": _Z_UP["orientation"]},
                      "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": _rgba(rgb),
                      "text": label})
    return {"timestamp": {"sec": time_ns // 1_000_000_000, "nsec": time_ns % 1_000_000_000}, "frame_id": site,
            "id": ident, "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
            "lines": [{"type": line_type, "pose": _Z_UP, "thickness": thickness, "scale_invariant": False,
                       "points": pts, "color": _rgba(rgb), "colors": [], "indices": []}],
            "texts": texts, "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "triangles": [], "models": []}


def scene_update(site: str, structure: Structure, time_ns: int, states: dict[str, str], full: bool) -> dict:
    """A foxglove.SceneUpdate of ``site`` at ``time_ns``: with ``full`` the whole structure, the
    hull's outline and every monitored element; else only the elements of ``states``
    (element -> state, see :data:`STATE_RGB`), each replacing its earlier entity by id."""
    segs = element_segments(structure)
    entities = []
    if full:
        entities.append(_entity(site, time_ns, "structure", [x for v in segs.values() for x in v],
                                STATE_RGB["structure"], 0.15))
        for i, ring in enumerate(hull_outline(structure)):
            entities.append(_entity(site, time_ns, f"hull_{i}", [ring], HULL_RGB, 0.08, line_type=0))
    for el, state in states.items():
        entities.append(_entity(site, time_ns, f"element/{el}", segs[el], STATE_RGB[state], 0.5,
                                label=None if state == "normal" else f"{el}: {state}"))
    return {"deletions": [], "entities": entities}
