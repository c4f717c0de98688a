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
import functools
import json
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: a 100-DOF model gains nothing from more

import numpy as np
import scipy.optimize
import tomli_w

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model.aero import estimate_coefficients, lamb_coefficients  # noqa: E402
from model.analysis import analyze, prepare  # noqa: E402
from model.modes import description_shares, energy_shares  # noqa: E402
from model.spec import parse_model_dict  # noqa: E402
from model.turbulence import WindState  # noqa: E402

OUT = ROOT / "model" / "data" / "aerostat_50m.toml"
PARAMS = ROOT / "model" / "data" / "aerostat_50m.calibration.json"

# ---- the paper's targets ---------------------------------------------------------------
TABLE2 = [  # description, omega rad/s, damping ratio
    ("Weathervane", 0.58, 0.43), ("Lateral", 1.1, 0.23), ("Axial", 2.6, 0.12), ("Pitch", 3.9, 0.036),
    ("Yaw", 6.9, 0.29), ("Pitch", 8.7, 0.14), ("Boom bend", 11.0, 0.015),
    ("Roll & boom twist", 14.0, 0.02), ("Boom twist", 18.0, 0.002), ("Tower bend", 31.0, 0.003),
]
TABLE3_STATIC = {"nose_axial": -1593.0, "nose_vertical": 4494.0, "nose_lateral": 0.0,
                 "line_1": 1526.0, "line_2": 1738.0, "line_3": 1790.0, "line_4": 1616.0,
                 "spring_line": 203.0, "boom_torque": 0.0}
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
Y_HULL_ATTACH, Z_HULL_ATTACH = 5.5, 5.0  # line patches on the hull's lower sides
X_SPRING_HULL, X_SPRING_BOOM = 16.0, 4.0  # spring line: hull keel to boom, running forward-down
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
    ("spring_line_ea_n", 2e4, 1e2, 1e7, True),
    ("spring_line_pretension_n", 200.0, 0.0, 2000.0, False),
    ("y_beta", AERO.side_slope, 0.5 * AERO.side_slope, 2.0 * AERO.side_slope, True),
    ("z_alpha", AERO.side_slope, 0.5 * AERO.side_slope, 2.0 * AERO.side_slope, True),
    ("yaw_damping", AERO.turn_damping, 0.25 * AERO.turn_damping, 4.0 * AERO.turn_damping, True),
    ("pitch_damping", AERO.turn_damping, 0.25 * AERO.turn_damping, 4.0 * AERO.turn_damping, True),
    ("roll_damping", AERO.roll_damping, 0.25 * AERO.roll_damping, 4.0 * AERO.roll_damping, True),
    ("bearing_viscous_n_m_s_rad", 2e5, 1e3, 1e7, True),
    ("bearing_coulomb_n_m", 2e3, 1.0, 1e5, True),
    ("gross_lift_n", 3.2e4, 1e4, 8e4, False),
    ("cx0", AERO.cx0, 0.5 * AERO.cx0, 1.5 * AERO.cx0, True),
    ("x_cp_m", AERO.x_center_of_pressure_m, 15.0, 35.0, False),
    ("structural_beta_s", 2e-4, 1e-6, 1e-2, True),
    ("x_line_fwd_m", 12.0, 8.0, 18.0, False),
    ("x_line_aft_m", 30.0, 24.0, 36.0, False),
    ("line_fwd_rake_m", 0.0, -6.0, 6.0, False),
    ("line_aft_rake_m", 0.0, -6.0, 6.0, False),
    ("line_splay_m", 0.5, -2.0, 4.0, False),
    ("nose_length_m", 3.0, 1.5, 8.0, False),
    ("added_turn_inertia_kg_m2", 3.0e5, 1.0e4, 1.2e6, True),
    ("added_roll_inertia_kg_m2", 5.0e4, 1.0e3, 3.0e5, True),
    ("mast_ei_lateral_n_m2", 4e9, 1e7, 3e10, True),
    ("tip_mass_kg", 80.0, 20.0, 600.0, True),
]
_GAS = ADDED_AXIAL - K1 * RHO * VOLUME  # enclosed gas = axial added mass less Lamb's apparent axial
_I_VOL = VOLUME * ((L_HULL / 2) ** 2 + (D_HULL / 2) ** 2) / 5.0  # spheroid's volume inertia, m^5
ADDED_TURN_ESTIMATE = _GAS / VOLUME * _I_VOL + KR * RHO * _I_VOL  # gas + Lamb's apparent rotary
ESTIMATES = {"added_turn_inertia_kg_m2": ADDED_TURN_ESTIMATE, "y_beta": AERO.side_slope,
             "z_alpha": AERO.side_slope, "yaw_damping": AERO.turn_damping, "pitch_damping": AERO.turn_damping,
             "roll_damping": AERO.roll_damping, "cx0": AERO.cx0, "x_cp_m": AERO.x_center_of_pressure_m}


def build(p: dict[str, float]) -> dict:
    """The model as a dict (the TOML's structure) for parameters ``p``."""
    nodes: list[dict] = []

    def node(nid: str, x: float, y: float, z: float) -> str:
        nodes.append({"id": nid, "xyz_m": [float(x), float(y), float(z)]})
        return nid

    # hull (rigid): master at the centre of buoyancy
    node("hull_cb", X_CB, 0.0, 0.0)
    node("hull_cg", X_CG, 0.0, Z_CG)
    node("hull_cp", p["x_cp_m"], 0.0, 0.0)
    x_fwd, x_aft = p["x_line_fwd_m"], p["x_line_aft_m"]
    node("nose_ring", p["nose_length_m"], 0.0, 0.0)
    hull_slaves = ["hull_cg", "hull_cp", "nose_ring"]
    # mast: bearing at the ground, head at the nose latch
    node("bearing", 0.0, 0.0, H_MAST)
    node("boom_root", 0.0, 0.0, Z_BOOM)
    mast_z = [Z_BOOM, 11.0, 7.5, 4.0, 0.0]
    mast_ids = ["boom_root", "mast_1", "mast_2", "mast_3", "mast_head"]
    for nid, z in zip(mast_ids[1:], mast_z[1:], strict=True):
        node(nid, 0.0, 0.0, z)
    # boom along +X at Z_BOOM
    b_fwd = x_fwd - p["line_fwd_rake_m"]  # boom ends of the lines: a rake > 0 runs the line forward-down
    b_aft = x_aft + p["line_aft_rake_m"]  # ... and aft-down for the aft pair
    tip = b_aft + 2.0
    boom_x = [0.0, 4.0, 0.5 * (4.0 + b_fwd), b_fwd, b_fwd + (b_aft - b_fwd) / 3, b_fwd + 2 * (b_aft - b_fwd) / 3,
              b_aft, tip]
    boom_ids = ["boom_root", "boom_1", "boom_2", "boom_fwd", "boom_3", "boom_4", "boom_aft", "boom_tip"]
    for nid, x in zip(boom_ids[1:], boom_x[1:], strict=True):
        node(nid, x, 0.0, Z_BOOM)
    # outriggers at the line stations, and the lines
    lines = [("line_1", x_fwd, +1), ("line_2", x_aft, +1), ("line_3", x_aft, -1), ("line_4", x_fwd, -1)]
    y_out = Y_HULL_ATTACH + p["line_splay_m"]
    for name, x, side in lines:
        node(f"{name}_hull", x, side * Y_HULL_ATTACH, Z_HULL_ATTACH)
        node(f"{name}_boom", b_fwd if x == x_fwd else b_aft, side * y_out, Z_BOOM)
        hull_slaves.append(f"{name}_hull")
    node("spring_hull", X_SPRING_HULL, 0.0, D_HULL / 2)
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
    mast_chain = ["bearing", *mast_ids]
    for i in range(len(mast_chain) - 1):
        # orientation X: local y = global X, local z = -Y... iy resists deflection along local z
        beam(f"mast_{i}", mast_chain[i], mast_chain[i + 1], p["mast_ei_lateral_n_m2"], p["mast_ei_n_m2"],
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
                "mass_per_length_kg_m": LINE_MASS} for name, _, _ in lines]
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

    def inertia_about_bearing(bm: dict) -> float:
        pa, pb = pos[bm["nodes"][0]][:2], pos[bm["nodes"][1]][:2]
        length = float(np.linalg.norm(pos[bm["nodes"][1]] - pos[bm["nodes"][0]]))
        # integral of m r^2 along a straight element (exact for r linear along it)
        return bm["mass_per_length_kg_m"] * length * (pa @ pa + pa @ pb + pb @ pb) / 3.0

    tips = [f"{name}_boom" for name, _, _ in lines]
    i_fixed = sum(inertia_about_bearing(bm) for bm in beams if bm["group"] in ("tower", "outrigger"))
    tip_mass = p["tip_mass_kg"]  # line fairlead and winch at each outrigger tip
    i_fixed += sum(tip_mass * float(pos[t][:2] @ pos[t][:2]) for t in tips)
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
                    "description": "spring line (hull keel to boom, running forward), tension"})
    outputs.append({"name": "boom_torque", "kind": "section", "element": "boom_0_1", "node": "boom_root",
                    "component": "torsion", "unit": "N m", "description": "boom torsion at its root"})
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
        "display": {"hull_nose": "mast_head", "hull_length_m": L_HULL, "hull_diameter_m": D_HULL},
    }


def evaluate(p: dict[str, float], describe: int = 0):
    spec = parse_model_dict(build(p), "aerostat_50m")
    return analyze(prepare(spec), WIND, "complex", describe_modes=describe)


CATEGORY_KEYS = {
    "Weathervane": ("weathervane",), "Lateral": ("lateral",), "Axial": ("axial",),
    "Pitch": ("vertical", "pitch"), "Yaw": ("yaw",), "Boom bend": ("boom bend",),
    "Roll & boom twist": ("roll", "boom twist"), "Boom twist": ("boom twist",),
    "Tower bend": ("tower bend",),
}
N_CANDIDATES = 16


def match_modes(res, structure) -> tuple[np.ndarray, np.ndarray]:
    """Table 2's modes against the model's lowest modes in order (the acceptance compares them
    in order): the model mode index per paper mode and its share of the paper's category."""
    idx = np.arange(len(TABLE2))
    share = np.array([sum(energy_shares(structure, res.modes.shapes[:, j]).get(k, 0.0)
                          for k in CATEGORY_KEYS[TABLE2[j][0]]) for j in idx])
    return idx, share


def shares_of(res, structure, j: int) -> dict[str, float]:
    return energy_shares(structure, res.modes.shapes[:, j])


def residuals(x: np.ndarray) -> np.ndarray:
    p = decode(x)
    n_res = 4 * len(TABLE2) + 5 + len(ESTIMATES) + N_CANDIDATES
    try:
        structure = prepare(parse_model_dict(build(p), "aerostat_50m"))
        res = analyze(structure, WIND, "complex", describe_modes=0)
        idx, share = match_modes(res, structure)
    except Exception:  # noqa: BLE001 - an infeasible parameter set scores badly
        return np.full(n_res, 1e3)
    om = res.modes.omega_rad_s
    ze = res.modes.damping_ratio
    r = []
    for i, (_, w, z) in enumerate(TABLE2):
        j = idx[i]
        r.append(math.log(max(om[j], 1e-6) / w) / 0.03)
        r.append((ze[j] - z) / max(0.15 * z, 0.008) * (2.0 if i == 2 else 1.0))
        r.append(max(0.0, 0.6 - share[i]) / 0.05)  # the mode must be what the paper says
        sh = shares_of(res, structure, j)
        if " & " in TABLE2[i][0]:  # both parts at least 30 %
            parts = [sh.get(k, 0.0) for k in CATEGORY_KEYS[TABLE2[i][0]]]
            r.append(max(0.0, 0.36 - min(parts)) / 0.03)
        else:  # no second description: every other category below 30 %
            mine = CATEGORY_KEYS[TABLE2[i][0]]
            cats = {"pitch": sh.get("vertical", 0) + sh.get("pitch", 0),
                    "lateral/yaw": sh.get("lateral", 0) + sh.get("yaw", 0),
                    "axial": sh.get("axial", 0), "roll": sh.get("roll", 0),
                    **{k: v for k, v in sh.items() if " " in k}}
            if TABLE2[i][0] in ("Lateral", "Yaw"):
                cats.pop("lateral/yaw")
            others = [v for k, v in cats.items() if k not in mine and not set(mine) & {"vertical", "pitch"}
                      or (k != "pitch" and set(mine) & {"vertical", "pitch"} and k not in mine)]
            r.append(max(0.0, max(others, default=0.0) - 0.25) / 0.03 if TABLE2[i][0] != "Weathervane" else 0.0)
    # modes not matched to the paper must lie above the 10th paper mode (else the order breaks)
    unmatched = sorted(set(range(min(N_CANDIDATES, om.size))) - set(idx.tolist()))
    for j in range(N_CANDIDATES):
        r.append(max(0.0, math.log(1.15 * TABLE2[-1][1] / om[unmatched[j]])) / 0.03
                 if j < len(unmatched) else 0.0)
    st = {ld.component: ld.static for ld in res.loads}
    r.append((st["nose_axial"] - TABLE3_STATIC["nose_axial"]) / 50.0)
    r.append((st["nose_vertical"] - TABLE3_STATIC["nose_vertical"]) / 100.0)
    r.append(((st["line_1"] + st["line_4"]) - (TABLE3_STATIC["line_1"] + TABLE3_STATIC["line_4"])) / 100.0)
    r.append(((st["line_2"] + st["line_3"]) - (TABLE3_STATIC["line_2"] + TABLE3_STATIC["line_3"])) / 100.0)
    r.append((st["spring_line"] - TABLE3_STATIC["spring_line"]) / 20.0)
    for name, est in ESTIMATES.items():
        r.append((0.1 if name in ("x_cp_m", "added_turn_inertia_kg_m2") or "damping" in name else 0.3)
                 * math.log(p[name] / est))
    out = np.array(r)
    return np.where(np.isfinite(out), out, 1e3)


BAND_MARGIN = 0.8  # --acceptance: fit within this fraction of each acceptance band
SHARE_MARGIN = 0.015  # ... and with this margin on every energy share a description compares


def _description_residuals(cats: dict[str, float], want: str, margin: float = SHARE_MARGIN) -> list[float]:
    """Three hinge residuals, zero when :func:`model.modes.describe_mode` gives ``want`` with
    ``margin`` in every share it compares: the first word's category is the largest, and a
    second word's is the second and at least 0.30 (without one, every other is below 0.30)."""
    words = want.lower().split(" & ")
    if words == ["weathervane"]:
        return [max(0.0, 0.5 + margin - cats["weathervane"]) / 0.01, 0.0, 0.0]
    rest = {k: v for k, v in cats.items() if k != "weathervane"}
    a = rest.get(words[0], 0.0)
    others = [v for k, v in rest.items() if k != words[0]]
    r = [max(0.0, max(others) - a + margin) / 0.01]
    if len(words) == 1:
        return [*r, max(0.0, max(others) - (0.3 - margin)) / 0.01, 0.0]
    b = rest.get(words[1], 0.0)
    third = [v for k, v in rest.items() if k not in words]
    return [*r, max(0.0, 0.3 + margin - b) / 0.01, max(0.0, max(third) - b + margin) / 0.01]


def acceptance_residuals(x: np.ndarray) -> np.ndarray:
    """Residuals that are zero exactly when every acceptance criterion of the issue holds with a
    margin: each frequency within ``BAND_MARGIN`` of its band (10 % for modes 1-6, 20 % for
    7-10), each damping ratio within ``BAND_MARGIN`` of max(30 %, 0.02), each description as
    Table 2's (:func:`_description_residuals`), each static row above 1000 N within
    ``BAND_MARGIN`` of 15 % and the spring line within ``BAND_MARGIN`` of 150 N; plus a weak pull
    of the estimated coefficients to their estimates."""
    p = decode(x)
    n_res = 5 * len(TABLE2) + sum(abs(v) > 1000 for v in TABLE3_STATIC.values()) + 1 + len(ESTIMATES)
    try:
        structure = prepare(parse_model_dict(build(p), "aerostat_50m"))
        res = analyze(structure, WIND, "complex", describe_modes=0)
    except Exception:  # noqa: BLE001 - an infeasible parameter set scores badly
        return np.full(n_res, 1e3)
    om, ze = res.modes.omega_rad_s, res.modes.damping_ratio
    r: list[float] = []
    for i, (d, w, z) in enumerate(TABLE2):
        tol = 0.10 if i < 6 else 0.20
        r.append(max(0.0, abs(math.log(max(om[i], 1e-6) / w)) - BAND_MARGIN * math.log(1 + tol)) / 0.01)
        r.append(max(0.0, abs(ze[i] - z) - BAND_MARGIN * max(0.3 * z, 0.02)) / 0.004)
        r += _description_residuals(description_shares(structure, res.modes.shapes[:, i]), d)
    st = {ld.component: ld.static for ld in res.loads}
    for name, want in TABLE3_STATIC.items():
        if abs(want) > 1000:
            r.append(max(0.0, abs(st[name] - want) - BAND_MARGIN * 0.15 * abs(want)) / 20.0)
    r.append(max(0.0, abs(st["spring_line"] - 203.0) - BAND_MARGIN * 150.0) / 10.0)
    for name, est in ESTIMATES.items():
        r.append(0.02 * math.log(p[name] / est))
    out = np.array(r)
    return np.where(np.isfinite(out), out, 1e3)


def cost(x: np.ndarray, acceptance: bool = False) -> float:
    return 0.5 * float(np.sum(objective(x, acceptance) ** 2))


def objective(x: np.ndarray, acceptance: bool = False) -> np.ndarray:
    """The residuals being fitted: :func:`acceptance_residuals` with ``--acceptance``, else
    :func:`residuals`. (An argument, not a global: the global search's worker processes must
    see it.)"""
    return acceptance_residuals(x) if acceptance else residuals(x)


def decode(x: np.ndarray) -> dict[str, float]:
    out = {}
    for xi, (name, _, _, _, log) in zip(x, UNKNOWNS, strict=True):
        out[name] = float(10.0**xi if log else xi)
    return out


def encode(p: dict[str, float]) -> np.ndarray:
    return np.array([math.log10(p[n]) if log else p[n] for n, _, _, _, log in UNKNOWNS])


def bounds() -> tuple[np.ndarray, np.ndarray]:
    lo = [math.log10(a) if log and a > 0 else a for _, _, a, _, log in UNKNOWNS]
    hi = [math.log10(b) if log else b for _, _, _, b, log in UNKNOWNS]
    return np.array(lo), np.array(hi)


def report(p: dict[str, float]) -> str:
    res = evaluate(p, describe=12)
    lines = ["| mode | paper | omega paper | omega model | ratio | zeta paper | zeta model | model description |",
             "|---|---|---|---|---|---|---|---|"]
    for i, (d, w, z) in enumerate(TABLE2):
        lines.append(f"| {i + 1} | {d} | {w:.3g} | {res.modes.omega_rad_s[i]:.3g} | "
                     f"{res.modes.omega_rad_s[i] / w:.3f} | {z:.3g} | {res.modes.damping_ratio[i]:.3g} | "
                     f"{res.modes.descriptions[i]} |")
    lines += ["", "| component | paper static | model static |", "|---|---|---|"]
    for ld in res.loads:
        lines.append(f"| {ld.component} | {TABLE3_STATIC[ld.component]:.0f} | {ld.static:.0f} |")
    return "\n".join(lines)


def _energy_of_subset(z: np.ndarray, energy, x_full: np.ndarray, idx: list[int]) -> float:
    x = x_full.copy()
    x[idx] = z
    return energy(x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="rebuild from stored parameters only")
    ap.add_argument("--global-search", action="store_true",
                    help="start with a seeded differential evolution over the bounds")
    ap.add_argument("--generations", type=int, default=150)
    ap.add_argument("--restarts", type=int, default=0, help="seeded random restarts of the local search")
    ap.add_argument("--subset", help="comma-separated unknowns the global search varies (the others held)")
    ap.add_argument("--seed", type=int, default=1, help="the global search's seed")
    ap.add_argument("--popsize", type=int, default=8, help="the global search's population per unknown")
    ap.add_argument("--acceptance", action="store_true",
                    help="fit the acceptance criteria themselves (hinge residuals, zero inside 80 %% of each "
                         "band and with a 0.015 margin on every energy share a description compares)")
    ap.add_argument("--start", help="a parameters JSON file to start from instead of the stored one")
    args = ap.parse_args()
    start = {n: v for n, v, _, _, _ in UNKNOWNS}
    if PARAMS.exists():
        start.update(json.loads(PARAMS.read_text())["parameters"])
    if args.start:
        start.update(json.loads(Path(args.start).read_text())["parameters"])
    fun = functools.partial(objective, acceptance=args.acceptance)
    energy = functools.partial(cost, acceptance=args.acceptance)
    if not args.check:
        lo, hi = bounds()
        x0 = np.clip(encode(start), lo + 1e-9, hi - 1e-9)
        if args.global_search:
            names = [u[0] for u in UNKNOWNS]
            idx = [names.index(n) for n in args.subset.split(",")] if args.subset else list(range(len(names)))
            held = functools.partial(_energy_of_subset, energy=energy, x_full=x0, idx=idx)
            de = scipy.optimize.differential_evolution(
                held, list(zip(lo[idx], hi[idx], strict=True)), seed=args.seed, maxiter=args.generations,
                popsize=args.popsize, x0=x0[idx], tol=1e-12 if args.subset else 1e-8, polish=False, workers=2,
                updating="deferred", mutation=(0.5, 1.0), recombination=0.7,
                callback=lambda intermediate_result: print(f"  DE cost {intermediate_result.fun:.5g}", flush=True))
            print(f"differential evolution: cost {de.fun:.4g}, {de.nfev} evaluations")
            x0 = x0.copy()
            x0[idx] = de.x
        sol = scipy.optimize.least_squares(fun, x0, bounds=(lo, hi), max_nfev=3000,
                                           diff_step=1e-4, xtol=1e-12, ftol=1e-12, gtol=1e-12)
        print(f"least squares: cost {sol.cost:.4g}, {sol.nfev} evaluations, status {sol.status}", flush=True)
        best = sol
        rng = np.random.default_rng(2)
        for k in range(args.restarts):
            xs = np.clip(best.x + rng.normal(0.0, 0.08, best.x.size) * (hi - lo) / 4, lo + 1e-9, hi - 1e-9)
            trial = scipy.optimize.least_squares(fun, xs, bounds=(lo, hi), max_nfev=3000,
                                                 diff_step=1e-4, xtol=1e-12, ftol=1e-12, gtol=1e-12)
            print(f"restart {k + 1}: cost {trial.cost:.4g}", flush=True)
            if trial.cost < best.cost:
                best = trial
        sol = best
        start = decode(sol.x)
        PARAMS.write_text(json.dumps({"parameters": start, "cost": sol.cost,
                                      "estimates": ESTIMATES}, indent=2) + "\n")
    model = build(start)
    parse_model_dict(model, "aerostat_50m")
    header = ("# The seed paper's 50 m aerostat on a mobile mooring mast: moorwatch's default model.\n"
              "# Generated by scripts/calibrate_aerostat_50m.py; do not edit by hand (see docs/model.md).\n"
              "# Paper frame: origin at the aerostat nose, X aft, Y port, Z down. SI units.\n\n")
    OUT.write_text(header + tomli_w.dumps(model))
    print(report(start))


if __name__ == "__main__":
    main()
