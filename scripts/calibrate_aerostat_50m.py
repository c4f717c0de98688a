"""Build and calibrate the default model `aerostat_50m` (the paper's 50 m example).

Reproducible: `python scripts/calibrate_aerostat_50m.py` rebuilds model/data/aerostat_50m.toml
from the fixed geometry and assumptions below, fitting the unknown stiffnesses, damping and
static loads by bounded least squares to the paper's Table 2 (frequencies and damping ratios)
and the static column of Table 3. Every fixed value and its source is listed in docs/model.md.
`--check` only rebuilds from the stored parameters and prints the comparison tables.

Paper frame: origin at the aerostat nose, X aft, Y port, Z down.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: a 100-DOF model gains nothing from more

import numpy as np
import tomli_w

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from moorwatch.model.aero import estimate_coefficients, lamb_coefficients  # noqa: E402
from moorwatch.model.analysis import analyze, prepare  # noqa: E402
from moorwatch.model.calibration import (  # noqa: E402
    FitResult,
    Parameter,
    Problem,
    fit,
    identifiability,
    parse_targets,
    random_search,
)
from moorwatch.model.spec import parse_model_dict  # noqa: E402
from moorwatch.model.turbulence import WindState  # noqa: E402
from moorwatch.service.cli.calibrate import identifiability_table  # noqa: E402

OUT = Path(os.environ.get("MOORWATCH_CALIBRATION_OUT", ROOT / "model" / "data" / "aerostat_50m.toml"))
PARAMS = Path(os.environ.get("MOORWATCH_CALIBRATION_PARAMS", ROOT / "model" / "data" / "aerostat_50m.calibration.json"))

TARGETS = ROOT / "model" / "data" / "aerostat_50m.targets.toml"
TABLE3_STATIC = {"nose_axial": -1593.0, "nose_vertical": 4494.0, "nose_lateral": 0.0,
                 "line_1": 1526.0, "line_2": 1738.0, "line_3": 1790.0, "line_4": 1616.0,
                 "spring_line": 203.0, "boom_torque": 0.0}
#: the RMS column as the reference gives it (line_1, line_4 and boom_torque held back)
TABLE3_RMS = {"nose_axial": 1488.0, "nose_vertical": 1262.0, "nose_lateral": 7479.0, "line_2": 1279.0,
              "line_3": 1287.0, "spring_line": 2581.0}
WIND = WindState(20.0, 1.5)

# ---- fixed geometry and masses (Table 1 and stated assumptions) --------------------------
L_HULL = 50.0  # Table 1
VOLUME = 6180.0  # Table 1
S_REF = VOLUME ** (2.0 / 3.0)  # Table 1: 337 m^2
RHO = 1.225  # ISA sea level
D_HULL = 15.5  # fineness 3.23: prismatic coefficient 0.66 for V = 6180 m^3, L = 50 m
X_CB = 22.0  # centre of buoyancy, 0.44 L (typical of aerostat hulls)
X_MAXD = 20.0  # station of maximum diameter, 0.40 L
M_STRUCT = 2072.0  # Table 1
X_CG, Z_CG = 23.5, 1.5  # structure's CG: behind the CB (fins) and below it (payload, rigging)
ADDED_AXIAL, ADDED_TRANSVERSE = 3655.0, 9200.0  # Table 1 (enclosed gas + apparent mass)
I_MOORING = 2.1e6  # Table 1: moment of inertia of the rotating mooring system about the bearing
H_MAST = 16.0  # nose height above the bearing (ground): <= 18.3 m, the paper's height band
Z_BOOM = 15.0  # boom 1 m above the ground bearing
FIN_AREA, FIN_AR, N_FINS, X_FINS, R_FINS = 50.0, 1.8, 4, 43.0, 10.0  # X-tail, per fin
STEEL_E, STEEL_G = 200e9, 77e9
NOSE_E = 1.0e9  # the nose "equivalent beam": a nominal modulus; its stiffnesses are fitted

# section properties held fixed (areas and masses of a light mobile mast of this class)
MAST = {"area_m2": 0.0226, "mass_per_length_kg_m": 250.0}  # 0.6 m x 12 mm tube + fittings
BOOM = {"area_m2": 0.02, "mass_per_length_kg_m": 100.0}  # lattice girder as a beam
OUTRIGGER = {"area_m2": 0.01, "mass_per_length_kg_m": 60.0, "ei": 4.0e8, "gj": 3.0e8}  # stiff arms
LINE_MASS = 0.4  # kg/m, 24 mm polyester

AERO = estimate_coefficients(L_HULL, D_HULL, VOLUME, X_MAXD, FIN_AREA, FIN_AR, N_FINS, X_FINS, R_FINS, 20.0)
K1, K2, KR = lamb_coefficients(L_HULL / D_HULL)

# ---- unknowns: (name, initial, lower, upper, log-scaled) --------------------------------
UNKNOWNS = [
    ("nose_ea_n", 1.2e5, 1e4, 1e8, True),
    ("nose_ei_vertical_n_m2", 5e5, 1e4, 1e9, True),
    ("nose_ei_lateral_n_m2", 5e5, 1e4, 1e9, True),
    ("nose_gj_n_m2", 5e5, 1e4, 1e9, True),
    ("mast_ei_n_m2", 2e9, 1e7, 3e10, True),
    ("boom_ei_vertical_n_m2", 5e8, 1e6, 3e10, True),
    ("boom_ei_lateral_n_m2", 2e9, 1e6, 3e10, True),
    ("boom_gj_n_m2", 1e8, 1e5, 3e10, True),
    ("line_ea_n", 1e6, 1e4, 3e7, True),
    ("spring_line_ea_n", 2e4, 1e2, 1e8, True),
    ("spring_line_pretension_n", 200.0, 0.0, 2000.0, False),
    ("y_beta", AERO.side_slope, 0.5 * AERO.side_slope, 3.0 * AERO.side_slope, True),
    ("z_alpha", AERO.side_slope, 0.5 * AERO.side_slope, 2.5 * AERO.side_slope, True),
    ("yaw_damping", AERO.turn_damping, 0.25 * AERO.turn_damping, 4.0 * AERO.turn_damping, True),
    ("pitch_damping", AERO.turn_damping, 0.25 * AERO.turn_damping, 4.0 * AERO.turn_damping, True),
    ("roll_damping", AERO.roll_damping, 0.25 * AERO.roll_damping, 4.0 * AERO.roll_damping, True),
    ("bearing_viscous_n_m_s_rad", 2e5, 1e3, 1e7, True),
    ("bearing_coulomb_n_m", 2e3, 1.0, 1e5, True),
    ("gross_lift_n", 3.2e4, 1e4, 8e4, False),
    ("cx0", AERO.cx0, 0.5 * AERO.cx0, 1.5 * AERO.cx0, True),
    ("x_cp_m", AERO.x_center_of_pressure_m, 10.0, 35.0, False),
    ("structural_beta_s", 2e-4, 1e-6, 1e-2, True),
    ("x_line_fwd_m", 12.0, 5.0, 18.0, False),
    ("x_line_aft_m", 30.0, 24.0, 40.0, False),
    ("line_fwd_rake_m", 0.0, -6.0, 6.0, False),
    ("line_aft_rake_m", 0.0, -6.0, 6.0, False),
    ("line_splay_m", 0.5, -2.0, 4.0, False),
    ("nose_length_m", 3.0, 1.5, 8.0, False),
    ("added_turn_inertia_kg_m2", 3.0e5, 1.0e4, 1.2e6, True),
    ("added_roll_inertia_kg_m2", 5.0e4, 1.0e3, 3.0e5, True),
    ("mast_ei_lateral_n_m2", 4e9, 1e7, 3e10, True),
    ("tip_mass_kg", 80.0, 20.0, 600.0, True),
    # the lateral load path's layout (issue 10): where the lines hold the hull and the spring line runs
    ("line_attach_angle_deg", 47.7, 20.0, 90.0, False),  # line patches, from the keel (0) to the equator (90)
    ("x_spring_hull_m", 16.0, 4.0, 44.0, False),  # the spring line's patch on the keel
    ("x_spring_boom_m", 4.0, 1.0, 14.0, False),  # ... and its fitting on the boom
    ("x_bearing_m", 0.5, 0.5, 12.0, False),  # the bearing's axis aft of the nose latch (the mast on the boom)
    ("line_aft_splay_m", 0.5, -3.0, 4.0, False),  # the aft pair's own splay (line_splay_m: the forward pair's)
    ("line_fwd_pretension_n", 0.0, 0.0, 3000.0, False),  # the lines' installed tension (winched taut)
    ("line_aft_pretension_n", 0.0, 0.0, 3000.0, False),
    # where the hull's structural mass sits along the axis (fins aft, payload and ballonets): assumed 23.5 m
    ("x_cg_m", 23.5, 20.0, 28.0, False),
]
# The mast's and boom's stiffness-proportional damping, zeta = beta w / 2: the paper's two purely
# structural modes, 9 (boom twist, 0.002 at 18 rad/s) and 10 (tower bend, 0.003 at 31 rad/s),
# give 2 zeta / w = 2.2e-4 and 1.9e-4 s (0.2 to 0.3 % of critical: a welded steel frame). Table 2's
# damping bands (0.02 absolute) do not pin it, so without this prior the fit left it anywhere.
STRUCTURAL_BETA_ESTIMATE = 2e-4
_GAS = ADDED_AXIAL - K1 * RHO * VOLUME  # enclosed gas = axial added mass less Lamb's apparent axial
_I_VOL = VOLUME * ((L_HULL / 2) ** 2 + (D_HULL / 2) ** 2) / 5.0  # spheroid's volume inertia, m^5
ADDED_TURN_ESTIMATE = _GAS / VOLUME * _I_VOL + KR * RHO * _I_VOL  # gas + Lamb's apparent rotary
ESTIMATES = {"added_turn_inertia_kg_m2": ADDED_TURN_ESTIMATE, "y_beta": AERO.side_slope,
             "z_alpha": AERO.side_slope, "yaw_damping": AERO.turn_damping, "pitch_damping": AERO.turn_damping,
             "roll_damping": AERO.roll_damping, "cx0": AERO.cx0, "x_cp_m": AERO.x_center_of_pressure_m, "x_cg_m": X_CG,
             "structural_beta_s": STRUCTURAL_BETA_ESTIMATE}
#: the priors on the estimated values: relative (natural-log) widths, or metres for x_cp
PRIOR_SIGMA = {"added_turn_inertia_kg_m2": 1.0, "y_beta": 1.0, "z_alpha": 0.5, "yaw_damping": 1.0,
               "pitch_damping": 1.0, "roll_damping": 1.0, "cx0": 0.5, "x_cp_m": 6.0, "x_cg_m": 2.0,
               "structural_beta_s": 1.0}


def parameters(start: dict[str, float]) -> tuple[Parameter, ...]:
    """The unknowns as :class:`moorwatch.model.calibration.Parameter` s starting at ``start``, with the
    aerodynamic estimates (Jones and DeLaurier style, Lamb) as priors."""
    out = []
    for name, initial, lo, hi, log in UNKNOWNS:
        x0 = min(max(start.get(name, initial), lo), hi)
        out.append(Parameter(name=name, initial=x0, lower=lo, upper=hi, scale="log" if log else "linear",
                             prior=ESTIMATES.get(name), prior_sigma=PRIOR_SIGMA.get(name)))
    return tuple(out)


def hull_radius(x: float) -> float:
    """The hull's radius (m) at station x: two half-ellipses meeting at the largest diameter."""
    half = X_MAXD if x < X_MAXD else L_HULL - X_MAXD
    return 0.5 * D_HULL * math.sqrt(max(0.05, 1.0 - ((x - X_MAXD) / half) ** 2))


#: the default model's allowables and alert rules (docs/operations.md, "Alerting"): lines of 120 kN
#: breaking strength over a safety factor of 3, the spring line 30 kN / 3, the nose structure and the
#: boom torque assumed allowables. Slack rules read the point-in-time probability, the paper's own
#: criterion ("the slack line limit ... by dividing the static force by the deviation"): warning
#: where the margin static/RMS falls below the design factor 3 (P = Phi(-3)), critical below 2
#: (Phi(-2)). The spring line's slack rule is off: the paper's design case has it at a margin of
#: 203/2581 = 0.08, slack by design; its P(slack) is still published and its overload monitored.
MONITORING = {
    "limits": {"line_1": 40_000.0, "line_2": 40_000.0, "line_3": 40_000.0, "line_4": 40_000.0,
               "spring_line": 10_000.0, "nose_axial": 30_000.0, "nose_vertical": 30_000.0,
               "nose_lateral": 30_000.0, "boom_torque": 300_000.0},
    "rules": [
        {"kind": "overload", "runbook": "docs/operations.md#alerting",
         "note": "first passage of |load| beyond the limit within the exposure time"},
        {"kind": "slack", "basis": "now", "warning": 0.00135, "critical": 0.0228,
         "runbook": "docs/operations.md#alerting",
         "note": "the paper's slack-line margin static/RMS: warning below 3 (P = Phi(-3)), critical below 2"},
        {"component": "spring_line", "kind": "slack", "enabled": False,
         "note": "slack by design: the paper's design case has a margin of 203/2581 = 0.08; its overload "
                 "is monitored and its P(slack) published"},
    ],
}


def build(p: dict[str, float]) -> dict:
    """The model as a dict (the TOML's structure) for parameters ``p``."""
    nodes: list[dict] = []

    def node(nid: str, x: float, y: float, z: float) -> str:
        nodes.append({"id": nid, "xyz_m": [float(x), float(y), float(z)]})
        return nid

    # hull (rigid): master at the centre of buoyancy
    node("hull_cb", X_CB, 0.0, 0.0)
    node("hull_cg", p["x_cg_m"], 0.0, Z_CG)
    node("hull_cp", p["x_cp_m"], 0.0, 0.0)
    x_fwd, x_aft = p["x_line_fwd_m"], p["x_line_aft_m"]
    node("nose_ring", p["nose_length_m"], 0.0, 0.0)
    hull_slaves = ["hull_cg", "hull_cp", "nose_ring"]
    # mast: head at the nose latch, foot on the boom's root; the bearing under the boom at x_bearing
    x_b = p["x_bearing_m"]
    node("bearing", x_b, 0.0, H_MAST)
    node("boom_root", 0.0, 0.0, Z_BOOM)
    mast_z = [Z_BOOM, 11.0, 7.5, 4.0, 0.0]
    mast_ids = ["boom_root", "mast_1", "mast_2", "mast_3", "mast_head"]
    for nid, z in zip(mast_ids[1:], mast_z[1:], strict=True):
        node(nid, 0.0, 0.0, z)
    # boom along +X at Z_BOOM
    b_fwd = x_fwd - p["line_fwd_rake_m"]  # boom ends of the lines: a rake > 0 runs the line forward-down
    b_aft = x_aft + p["line_aft_rake_m"]  # ... and aft-down for the aft pair
    tip = b_aft + 2.0
    # the spring line's fitting: aft of the pivot and ahead of the forward lines
    x_sb = min(max(p["x_spring_boom_m"], x_b + 1.0), b_fwd - 1.0)
    boom_x = [0.0, x_b, x_sb, 0.5 * (x_sb + b_fwd), b_fwd, b_fwd + (b_aft - b_fwd) / 3,
              b_fwd + 2 * (b_aft - b_fwd) / 3, b_aft, tip]
    boom_ids = ["boom_root", "boom_pivot", "boom_1", "boom_2", "boom_fwd", "boom_3", "boom_4", "boom_aft",
                "boom_tip"]
    for nid, x in zip(boom_ids[1:], boom_x[1:], strict=True):
        node(nid, x, 0.0, Z_BOOM)
    # outriggers at the line stations, and the lines
    lines = [("line_1", x_fwd, +1), ("line_2", x_aft, +1), ("line_3", x_aft, -1), ("line_4", x_fwd, -1)]
    theta = math.radians(p["line_attach_angle_deg"])
    for name, x, side in lines:
        r = hull_radius(x)
        node(f"{name}_hull", x, side * r * math.sin(theta), r * math.cos(theta))
    # each pair's outriggers reach beyond (splay > 0) or inside the patches above them
    y_out = {x_fwd: hull_radius(x_fwd) * math.sin(theta) + p["line_splay_m"],
             x_aft: hull_radius(x_aft) * math.sin(theta) + p["line_aft_splay_m"]}
    for name, x, side in lines:
        node(f"{name}_boom", b_fwd if x == x_fwd else b_aft, side * y_out[x], Z_BOOM)
        hull_slaves.append(f"{name}_hull")
    node("spring_hull", p["x_spring_hull_m"], 0.0, hull_radius(p["x_spring_hull_m"]))
    hull_slaves.append("spring_hull")

    beams = []

    def beam(bid: str, a: str, b: str, ei_v: float, ei_l: float, gj: float, e: float, g: float,
             area: float, mass: float, orient: list[float], group: str, beta: float) -> None:
        beams.append({"id": bid, "nodes": [a, b], "e_pa": e, "g_pa": g, "area_m2": area,
                      "iy_m4": ei_v / e, "iz_m4": ei_l / e, "j_m4": gj / g, "orientation": orient,
                      "mass_per_length_kg_m": mass, "stiffness_damping_s": beta, "group": group})

    beta = p["structural_beta_s"]
    beam("nose_structure", "mast_head", "nose_ring", p["nose_ei_vertical_n_m2"], p["nose_ei_lateral_n_m2"],
         p["nose_gj_n_m2"], NOSE_E, NOSE_E / 2.6, p["nose_ea_n"] / NOSE_E, 40.0, [0.0, 1.0, 0.0], "nose", 0.0)
    beam("mast_0", "bearing", "boom_pivot", p["mast_ei_lateral_n_m2"], p["mast_ei_n_m2"],
         p["mast_ei_n_m2"] * STEEL_G / STEEL_E * 2.0, STEEL_E, STEEL_G, MAST["area_m2"],
         MAST["mass_per_length_kg_m"], [1.0, 0.0, 0.0], "tower", beta)  # the post on the bearing
    mast_chain = mast_ids
    for i in range(len(mast_chain) - 1):
        # orientation X: local y = global X, local z = -Y... iy resists deflection along local z
        beam(f"mast_{i + 1}", mast_chain[i], mast_chain[i + 1], p["mast_ei_lateral_n_m2"], p["mast_ei_n_m2"],
             p["mast_ei_n_m2"] * STEEL_G / STEEL_E * 2.0, STEEL_E, STEEL_G, MAST["area_m2"],
             MAST["mass_per_length_kg_m"], [1.0, 0.0, 0.0], "tower", beta)
    for i in range(len(boom_ids) - 1):
        beam(f"boom_{i}_{i + 1}", boom_ids[i], boom_ids[i + 1], p["boom_ei_vertical_n_m2"],
             p["boom_ei_lateral_n_m2"], p["boom_gj_n_m2"], STEEL_E, STEEL_G, BOOM["area_m2"],
             BOOM["mass_per_length_kg_m"], [0.0, 1.0, 0.0], "boom", beta)
    for name, x, _ in lines:
        at = "boom_fwd" if x == x_fwd else "boom_aft"
        beam(f"outrigger_{name}", at, f"{name}_boom", OUTRIGGER["ei"], OUTRIGGER["ei"], OUTRIGGER["gj"],
             STEEL_E, STEEL_G, OUTRIGGER["area_m2"], OUTRIGGER["mass_per_length_kg_m"], [1.0, 0.0, 0.0],
             "outrigger", beta)
    trusses = [{"id": name, "nodes": [f"{name}_boom", f"{name}_hull"], "ea_n": p["line_ea_n"],
                "pretension_n": p["line_fwd_pretension_n"] if x == x_fwd else p["line_aft_pretension_n"],
                "mass_per_length_kg_m": LINE_MASS} for name, x, _ in lines]
    trusses.append({"id": "spring_line", "nodes": ["boom_1", "spring_hull"], "ea_n": p["spring_line_ea_n"],
                    "pretension_n": p["spring_line_pretension_n"], "mass_per_length_kg_m": LINE_MASS})

    # rotary inertia of the hull's structure and of the added masses (docs/model.md)
    i_struct = (M_STRUCT * 5.5**2, M_STRUCT * 13.0**2, M_STRUCT * 13.0**2)
    i_added_turn = p["added_turn_inertia_kg_m2"]
    i_added_roll = p["added_roll_inertia_kg_m2"]
    masses = [
        {"id": "hull_structure", "node": "hull_cg", "mass_kg": M_STRUCT, "inertia_kg_m2": list(i_struct),
         "gravity": True},
        {"id": "hull_added", "node": "hull_cb", "axial_kg": ADDED_AXIAL, "transverse_kg": ADDED_TRANSVERSE,
         "axis": [1.0, 0.0, 0.0], "inertia_kg_m2": [i_added_roll, i_added_turn, i_added_turn], "gravity": False},
        {"id": "nose_latch", "node": "mast_head", "mass_kg": 500.0, "inertia_kg_m2": [100.0, 100.0, 100.0]},
    ]
    # the boom's mass per length is set so that the rotating structure has Table 1's inertia
    pos = {n["id"]: np.array(n["xyz_m"]) for n in nodes}

    axis = pos["bearing"][:2]

    def inertia_about_bearing(bm: dict) -> float:
        pa, pb = pos[bm["nodes"][0]][:2] - axis, pos[bm["nodes"][1]][:2] - axis
        length = float(np.linalg.norm(pos[bm["nodes"][1]] - pos[bm["nodes"][0]]))
        # integral of m r^2 along a straight element (exact for r linear along it)
        return bm["mass_per_length_kg_m"] * length * (pa @ pa + pa @ pb + pb @ pb) / 3.0

    tips = [f"{name}_boom" for name, _, _ in lines]
    i_fixed = sum(inertia_about_bearing(bm) for bm in beams if bm["group"] in ("tower", "outrigger"))
    tip_mass = p["tip_mass_kg"]  # line fairlead and winch at each outrigger tip
    i_fixed += sum(tip_mass * float((pos[t][:2] - axis) @ (pos[t][:2] - axis)) for t in tips)
    boom_unit = sum(inertia_about_bearing({**bm, "mass_per_length_kg_m": 1.0}) for bm in beams
                    if bm["group"] == "boom")
    boom_mass = (I_MOORING - i_fixed) / boom_unit
    if boom_mass < 20.0:
        raise ValueError(f"the boom would weigh {boom_mass:.3g} kg/m to meet the mooring inertia")
    for bm in beams:
        if bm["group"] == "boom":
            bm["mass_per_length_kg_m"] = float(boom_mass)
    for t in tips:
        masses.append({"id": f"mass_{t}", "node": t, "mass_kg": tip_mass})

    outputs = [
        {"name": "nose_axial", "kind": "node_force", "element": "nose_structure", "node": "nose_ring",
         "component": "fx", "description": "force of the nose structure on the hull along X (aft +)"},
        {"name": "nose_vertical", "kind": "node_force", "element": "nose_structure", "node": "nose_ring",
         "component": "fz", "description": "force of the nose structure on the hull along Z (down +)"},
        {"name": "nose_lateral", "kind": "node_force", "element": "nose_structure", "node": "nose_ring",
         "component": "fy", "description": "force of the nose structure on the hull along Y (port +)"},
    ]
    for name, x, side in lines:
        where = ("forward" if x == x_fwd else "aft") + (" port" if side > 0 else " starboard")
        outputs.append({"name": name, "kind": "tension", "element": name,
                        "description": f"mooring line, {where}, tension"})
    outputs.append({"name": "spring_line", "kind": "tension", "element": "spring_line",
                    "description": "spring line (hull keel to the boom, on the centreline), tension"})
    outputs.append({"name": "boom_torque", "kind": "section", "element": "boom_1_2", "node": "boom_pivot",
                    "component": "torsion", "unit": "N m", "description": "boom torsion at the bearing"})
    return {
        "model": {"name": "aerostat_50m",
                  "description": "The seed paper's 50 m aerostat on a mobile mooring mast "
                                 "(geometry assumed, calibrated to Tables 2 and 3; see docs/model.md)"},
        "nodes": nodes,
        "masses": masses,
        "rigid_bodies": [{"id": "hull", "master": "hull_cb", "slaves": hull_slaves}],
        "trusses": trusses,
        "beams": beams,
        "bearing": {"node": "bearing", "viscous_n_m_s_rad": p["bearing_viscous_n_m_s_rad"],
                    "coulomb_torque_n_m": p["bearing_coulomb_n_m"]},
        "aero": {"air_density_kg_m3": RHO, "reference_area_m2": S_REF, "reference_length_m": L_HULL,
                 "center_of_pressure": "hull_cp", "center_of_buoyancy": "hull_cb",
                 "gross_lift_n": p["gross_lift_n"], "cx0": p["cx0"], "y_beta": p["y_beta"],
                 "z_alpha": p["z_alpha"], "roll_damping": p["roll_damping"],
                 "pitch_damping": p["pitch_damping"], "yaw_damping": p["yaw_damping"],
                 "weathercock_spring": True},
        "outputs": outputs,
        "monitoring": MONITORING,
        "display": {"hull_nose": "mast_head", "hull_length_m": L_HULL, "hull_diameter_m": D_HULL},
    }


def evaluate(p: dict[str, float], describe: int = 0):
    spec = parse_model_dict(build(p), "aerostat_50m")
    return analyze(prepare(spec, tension_ladder=False), WIND, "complex", describe_modes=describe)  # one wind state


def problem(start: dict[str, float], hinge: float | None, toward: float = 1.0,
            separation: float | None = None) -> Problem:
    """The calibration problem from ``start``. ``toward`` < 1 moves the RMS targets only that
    far (geometrically) from the start's own RMS values to the paper's: a continuation that
    follows the fit from a model that meets Table 2 to one that also meets Table 3's RMS."""
    targets = parse_targets(TARGETS.read_text(), str(TARGETS))
    if toward < 1.0:
        now = evaluate(start)
        rms = tuple(t.model_copy(update={"value": now.load(t.output).rms ** (1 - toward) * t.value**toward})
                    for t in targets.rms)
        targets = targets.model_copy(update={"rms": rms})
    return Problem(build, parameters(start), targets, "aerostat_50m", hinge=hinge, separation=separation)


def report(p: dict[str, float]) -> str:
    res = evaluate(p, describe=12)
    targets = parse_targets(TARGETS.read_text(), str(TARGETS))
    lines = ["| mode | paper | omega paper | omega model | ratio | zeta paper | zeta model | model description |",
             "|---|---|---|---|---|---|---|---|"]
    for i, m in enumerate(targets.modes):
        lines.append(f"| {i + 1} | {m.description} | {m.omega_rad_s:.3g} | {res.modes.omega_rad_s[i]:.3g} | "
                     f"{res.modes.omega_rad_s[i] / m.omega_rad_s:.3f} | {m.damping_ratio:.3g} | "
                     f"{res.modes.damping_ratio[i]:.3g} | {res.modes.descriptions[i]} |")
    lines += ["", "| component | paper static | model static | paper RMS | model RMS | ratio |",
              "|---|---|---|---|---|---|"]
    for ld in res.loads:
        paper = TABLE3_RMS.get(ld.component)
        shown = f"{paper:.0f}" if paper else "(held back)"
        ratio = f"{ld.rms / paper:.3f}" if paper else ""
        lines.append(f"| {ld.component} | {TABLE3_STATIC[ld.component]:.0f} | {ld.static:.0f} | {shown} | "
                     f"{ld.rms:.0f} | {ratio} |")
    return "\n".join(lines)


def options_table(p: dict[str, float]) -> str:
    """The RMS loads (markdown) of the default model with each option beyond the paper on."""
    fluid = RHO * VOLUME  # the displaced air: rho V, plus Lamb's apparent masses
    inertia = [fluid * (1 + K1), fluid * (1 + K2), fluid * (1 + K2)]
    variants = [("the paper's method (default)", {}),
                ("Eq. 7 second repair (`spectrum = \"dryden_hdbk\"`)", {"spectrum": "dryden_hdbk"}),
                ("fluid inertia (`gust_inertia_kg`)", {"gust_inertia_kg": inertia}),
                ("fluid inertia + averaging over the hull (50 m)",
                 {"gust_inertia_kg": inertia, "gust_averaging_length_m": L_HULL}),
                ("averaging over the hull alone", {"gust_averaging_length_m": L_HULL}),
                ("drag in the weathercock spring", {"weathercock_drag": True})]
    rows, names = [], None
    for label, aero in variants:
        model = build(p)
        model["aero"].update(aero)
        res = analyze(prepare(parse_model_dict(model, "aerostat_50m"), tension_ladder=False), WIND, "complex",
                      describe_modes=0)
        names = [ld.component for ld in res.loads]
        rows.append((label, [ld.rms for ld in res.loads]))
    base = rows[0][1]
    out = ["| option | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, vals in rows:
        cells = [f"{v:.0f}" if label == rows[0][0] else f"{v:.0f} ({100 * (v / b - 1):+.0f} %)"
                 for v, b in zip(vals, base, strict=True)]
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(out) + f"\n\n(gust inertia used: {inertia[0]:.0f}, {inertia[1]:.0f}, {inertia[2]:.0f} kg)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="rebuild from stored parameters only")
    ap.add_argument("--global-search", action="store_true",
                    help="start with a seeded differential evolution over the bounds")
    ap.add_argument("--generations", type=int, default=150)
    ap.add_argument("--subset", help="comma-separated unknowns the global search varies (the others held)")
    ap.add_argument("--seed", type=int, default=1, help="the global search's seed")
    ap.add_argument("--popsize", type=int, default=8, help="the global search's population per unknown")
    ap.add_argument("--max-evaluations", type=int, default=300, help="least-squares iterations at most")
    ap.add_argument("--workers", type=int, default=1, help="processes for the global search")
    ap.add_argument("--hinge", type=float, default=0.8,
                    help="with --acceptance: the share of each tolerance inside which a residual is zero (0.8)")
    ap.add_argument("--restarts", type=int, default=0,
                    help="after the fit, this many seeded perturbations of the best point (--seed), each polished")
    ap.add_argument("--restart-scale", type=float, default=0.02,
                    help="the perturbations' standard deviation as a share of each parameter's range")
    ap.add_argument("--continuation", type=int, default=0,
                    help="first fit N problems whose RMS targets move from the start's values to the paper's")
    ap.add_argument("--acceptance", action="store_true",
                    help="fit the acceptance criteria themselves (hinge residuals, zero inside 80 %% of each "
                         "tolerance; the descriptions with a 0.015 margin on every energy share they compare)")
    ap.add_argument("--search", type=int, default=0, metavar="N",
                    help="instead of least squares and its restarts, a seeded random search of N trials from "
                         "the start (--seed; model.calibration.random_search), on the same cost")
    ap.add_argument("--description-weight", type=float, default=1.0,
                    help="with --search: the weight of the mode descriptions' residuals (1)")
    ap.add_argument("--separation", type=float,
                    help="each described mode's relative frequency gap to its neighbours at least this (0.02), "
                         "so that no description rests on the order of two crossing modes")
    ap.add_argument("--start", help="a parameters JSON file to start from instead of the stored one")
    ap.add_argument("--options", action="store_true",
                    help="print the RMS loads with each model-file option beyond the paper switched on")
    ap.add_argument("--identifiability", action="store_true",
                    help="print the sensitivities and uncertainties at the stored point (docs/model.md)")
    args = ap.parse_args()
    start = {n: v for n, v, _, _, _ in UNKNOWNS}
    if PARAMS.exists():
        start.update(json.loads(PARAMS.read_text())["parameters"])
    if args.start:
        start.update(json.loads(Path(args.start).read_text())["parameters"])
    start = {k: v for k, v in start.items() if k in {u[0] for u in UNKNOWNS}}
    if not (args.check or args.identifiability or args.options):
        hinge = args.hinge if args.acceptance else None

        def progress(stage: str, n: int, best: float) -> None:
            if n % 200 == 0:
                print(f"  {stage}: {n} evaluations, best cost {best:.5g}", flush=True)

        origin = dict(start)
        for k in range(1, args.continuation + 1):  # RMS targets moved step by step (see problem())
            frac = k / (args.continuation + 1)
            step = fit(problem(origin, hinge, frac), start, max_evaluations=args.max_evaluations, progress=progress)
            start = step.values
            print(f"continuation {k}/{args.continuation}: RMS targets {100 * frac:.0f} % of the way, cost "
                  f"{step.cost:.4g}", flush=True)
        prob = problem(start, hinge, separation=args.separation)
        if args.search:  # instead of least squares (its restarts too)
            res = random_search(prob, start, evaluations=args.search, seed=args.seed,
                                description_weight=args.description_weight, progress=progress)
            print(f"random search: cost {res.cost:.4g} ({res.status})", flush=True)
        else:
            res = fit(prob, start, global_search=args.global_search,
                      subset=args.subset.split(",") if args.subset else None, seed=args.seed, popsize=args.popsize,
                      generations=args.generations, max_evaluations=args.max_evaluations, workers=args.workers,
                      progress=progress)
            print(f"fit: cost {res.cost:.4g}, {res.evaluations} evaluations ({res.status})", flush=True)
        rng = np.random.default_rng(args.seed)
        lo, hi = prob.bounds()
        for k in range(0 if args.search else args.restarts):  # seeded perturbations of the best point, polished
            x = np.clip(res.x + rng.normal(0.0, args.restart_scale, res.x.size) * (hi - lo), lo, hi)
            trial = fit(prob, prob.decode(x), max_evaluations=args.max_evaluations, progress=progress)
            print(f"restart {k + 1}/{args.restarts}: cost {trial.cost:.4g} (best {min(res.cost, trial.cost):.4g})",
                  flush=True)
            if trial.cost < res.cost:
                res = trial
                PARAMS.write_text(json.dumps({"parameters": res.values, "cost": res.cost, "estimates": ESTIMATES},
                                             indent=2) + "\n")
        start = res.values
        PARAMS.write_text(json.dumps({"parameters": start, "cost": res.cost, "estimates": ESTIMATES},
                                     indent=2) + "\n")
    if args.options:
        print(options_table(start))
        return
    if args.identifiability:
        prob = problem(start, None)
        x = prob.encode(start)
        ident = identifiability(prob, FitResult(start, x, prob.cost(x), prob.residuals(x), np.zeros(0), 0, ""))
        print(identifiability_table(prob, ident, start))
        return
    model = build(start)
    parse_model_dict(model, "aerostat_50m")
    header = ("# The seed paper's 50 m aerostat on a mobile mooring mast: moorwatch's default model.\n"
              "# Generated by scripts/calibrate_aerostat_50m.py; do not edit by hand (see docs/model.md).\n"
              "# Paper frame: origin at the aerostat nose, X aft, Y port, Z down. SI units.\n\n")
    OUT.write_text(header + tomli_w.dumps(model))
    print(report(start))


if __name__ == "__main__":
    main()
