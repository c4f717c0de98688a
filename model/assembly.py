"""Assembly: from a :class:`~moorwatch.model.spec.ModelSpec` to constrained matrices in free coordinates.

The full DOF vector has 6 entries per node (ux, uy, uz, rx, ry, rz; paper frame, m and rad).
The free coordinates q are the DOFs left after rigid-body slaving, supports and the bearing, and
after dropping DOFs that carry neither stiffness nor mass (the rotations of a node joined only
by lines): u_full = T q. Every matrix below is in q unless its name says ``full``.

Matrices that depend on the wind are kept as separate parts so that a re-analysis at a new
speed U only scales and adds them:
K(U) = K_s + sum_i T_i G_i + U^2 W   (structure, geometric stiffness per unit tension, weathercock)
C(U) = C_s + U A + c_eq E            (structure and bearing, aerodynamic dampers, Coulomb friction)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from moorwatch.model import elements as el
from moorwatch.model.errors import ModelError
from moorwatch.model.spec import DOF_NAMES, ModelSpec

Array = NDArray[np.float64]

SECTION_INDEX = {"axial": 0, "shear_y": 1, "shear_z": 2, "torsion": 3, "moment_y": 4, "moment_z": 5}
COMPONENT_INDEX = {"fx": 0, "fy": 1, "fz": 2, "mx": 3, "my": 4, "mz": 5}


@dataclass(frozen=True)
class Structure:
    """Assembled, constrained matrices of one model (wind-independent parts), all in q.

    Shapes: n = number of free coordinates, t = trusses, o = outputs.
    ``transform`` (6*nodes, n) maps q to the full DOF vector.
    ``k_struct``, ``m``, ``c_struct`` (n, n): structural stiffness (N/m, N, N m/rad...), mass and
    damping. ``geometric`` (t, n, n): geometric stiffness per newton of each truss's tension.
    ``weathercock`` (n, n): weathercock stiffness per (m/s)^2 of U. ``aero_damping`` (n, n): aero
    damping per m/s of U. ``bearing_vector`` (n,): selects the bearing rotation rz (or zeros).
    ``truss_rows`` (t, n): tension increment per q; ``pretension_n`` (t,).
    ``output_rows`` (o, n) and ``output_offset`` (o,): output = offset + row . q, with truss
    tensions taking the pretension as offset. ``load_unit_*`` (n,): nodal-load vectors.
    ``gust_inputs`` (n, 3): unit forces along X, Y, Z at the centre of pressure.
    ``displacement_rows`` (3, n): displacement x, y, z of the centre of buoyancy (the volumetric
    centre). ``rigid_yaw`` (n,): the q of a unit rigid rotation of the whole model about the
    bearing's vertical axis (zeros without a bearing).
    """

    spec: ModelSpec
    node_ids: tuple[str, ...]
    transform: Array
    free_labels: tuple[str, ...]
    k_struct: Array
    m: Array
    c_struct: Array
    geometric: Array
    weathercock: Array
    aero_damping: Array
    bearing_vector: Array
    truss_ids: tuple[str, ...]
    truss_rows: Array
    pretension_n: Array
    output_names: tuple[str, ...]
    output_units: tuple[str, ...]
    output_rows: Array
    output_offset: Array
    output_tension_only: Array
    load_static_fixed: Array
    load_per_q: Array
    gust_inputs: Array
    displacement_rows: Array
    rigid_yaw: Array
    hull_master_q: Array
    hull_mass_6: Array
    hull_cb_offset_m: Array
    beam_groups: tuple[tuple[str, Array, Array], ...]

    @property
    def n(self) -> int:
        return self.m.shape[0]


def _dof(name: str) -> int:
    return DOF_NAMES.index(name)


def assemble(spec: ModelSpec) -> Structure:
    """Assemble the model's constrained matrices. Raises :class:`ModelError` on a model that
    cannot be assembled (a massless free DOF, say)."""
    ids = tuple(n.id for n in spec.nodes)
    index = {nid: i for i, nid in enumerate(ids)}
    pos = {n.id: np.asarray(n.xyz_m, float) for n in spec.nodes}
    n_full = 6 * len(ids)

    # ---- constraint transform: full DOFs from independent DOFs ---------------------------
    master_of: dict[str, str] = {}
    for rb in spec.rigid_bodies:
        for s in rb.slaves:
            master_of[s] = rb.master
    fixed: dict[str, set[int]] = {}
    for sup in spec.supports:
        fixed.setdefault(sup.node, set()).update(_dof(d) for d in sup.fixed)
    if spec.bearing is not None:
        fixed.setdefault(spec.bearing.node, set()).update({0, 1, 2, 3, 4})
    indep: list[tuple[str, int]] = []
    col_of: dict[tuple[str, int], int] = {}
    for nid in ids:
        if nid in master_of:
            continue
        for d in range(6):
            if d in fixed.get(nid, set()):
                continue
            col_of[(nid, d)] = len(indep)
            indep.append((nid, d))
    t_full = np.zeros((n_full, len(indep)))
    for nid in ids:
        r0 = 6 * index[nid]
        if nid in master_of:
            mst = master_of[nid]
            link = el.rigid_link(pos[nid] - pos[mst])
            for d in range(6):
                for dm in range(6):
                    c = col_of.get((mst, dm))
                    if c is not None and link[d, dm] != 0.0:
                        t_full[r0 + d, c] = link[d, dm]
        else:
            for d in range(6):
                c = col_of.get((nid, d))
                if c is not None:
                    t_full[r0 + d, c] = 1.0

    def rows(nid: str) -> slice:
        return slice(6 * index[nid], 6 * index[nid] + 6)

    def elem_t(a: str, b: str) -> Array:
        return np.vstack([t_full[rows(a)], t_full[rows(b)]])

    nq = len(indep)
    k = np.zeros((nq, nq))
    m = np.zeros((nq, nq))
    c = np.zeros((nq, nq))
    # masses
    gravity_full = np.zeros(n_full)
    g = spec.model.gravity_m_s2
    for ms in spec.masses:
        m6 = el.lumped_mass(ms.mass_kg, ms.axial_kg, ms.transverse_kg, np.array(ms.axis), np.array(ms.inertia_kg_m2))
        tn = t_full[rows(ms.node)]
        m += tn.T @ m6 @ tn
        if ms.gravity:
            # weight acts along +Z (down) on the translational mass: m_zz g
            gravity_full[6 * index[ms.node] + 2] += m6[2, 2] * g
    # trusses
    truss_ids = tuple(t.id for t in spec.trusses)
    geo = np.zeros((len(spec.trusses), nq, nq))
    truss_rows = np.zeros((len(spec.trusses), nq))
    pre_full = np.zeros(n_full)
    for i, tr in enumerate(spec.trusses):
        a, b = tr.nodes
        te = elem_t(a, b)
        k += te.T @ el.truss_stiffness(pos[a], pos[b], tr.ea_n, 0.0) @ te
        geo[i] = te.T @ (el.truss_stiffness(pos[a], pos[b], 0.0, 1.0)) @ te
        m += te.T @ el.truss_mass(pos[a], pos[b], tr.mass_per_length_kg_m) @ te
        truss_rows[i] = el.truss_tension_row(pos[a], pos[b], tr.ea_n) @ te
        if tr.pretension_n:
            nvec = (pos[b] - pos[a]) / np.linalg.norm(pos[b] - pos[a])
            # the installed tension pulls the two ends toward each other
            pre_full[6 * index[a] : 6 * index[a] + 3] += tr.pretension_n * nvec
            pre_full[6 * index[b] : 6 * index[b] + 3] -= tr.pretension_n * nvec
    # beams
    beam_k_local: dict[str, tuple[Array, Array]] = {}
    beam_groups = []
    for bm in spec.beams:
        a, b = bm.nodes
        length = float(np.linalg.norm(pos[b] - pos[a]))
        kl = el.beam_stiffness_local(length, bm.e_pa, bm.g_pa, bm.area_m2, bm.iy_m4, bm.iz_m4, bm.j_m4)
        ml = el.beam_mass_local(length, bm.mass_per_length_kg_m, (bm.iy_m4 + bm.iz_m4) / bm.area_m2)
        tt = el.beam_transform(pos[a], pos[b], np.array(bm.orientation))
        te = elem_t(a, b)
        kq = te.T @ (tt.T @ kl @ tt) @ te
        k += kq
        m += te.T @ (tt.T @ ml @ tt) @ te
        c += bm.stiffness_damping_s * kq
        beam_k_local[bm.id] = (kl, tt @ te)
        beam_groups.append((bm.id, kl, tt @ te))
    # springs and dampers (global DOF)
    def dof_vector(node: str, node_j: str | None, dof: str) -> Array:
        d = _dof(dof)
        v = t_full[6 * index[node] + d].copy()
        if node_j is not None:
            v -= t_full[6 * index[node_j] + d]
        return v

    spring_vec: dict[str, Array] = {}
    for sp in spec.springs:
        v = dof_vector(sp.node, sp.node_j, sp.dof)
        spring_vec[sp.id] = sp.stiffness * v
        k += sp.stiffness * np.outer(v, v)
    for dp in spec.dampers:
        v = dof_vector(dp.node, dp.node_j, dp.dof)
        c += dp.damping * np.outer(v, v)
    bearing_vec = np.zeros(nq)
    rigid_yaw = np.zeros(nq)
    if spec.bearing is not None:
        bearing_vec = t_full[6 * index[spec.bearing.node] + 5].copy()
        c += spec.bearing.viscous_n_m_s_rad * np.outer(bearing_vec, bearing_vec)

    # ---- aerodynamics ------------------------------------------------------------------
    ae = spec.aero
    cp, cb = ae.center_of_pressure, ae.center_of_buoyancy
    s, rho, lref = ae.reference_area_m2, ae.air_density_kg_m3, ae.reference_length_m
    cp_rows = t_full[rows(cp)]
    weathercock = np.zeros((nq, nq))
    if ae.weathercock_spring and spec.bearing is not None:
        arm = math.hypot(*(pos[cp][:2] - pos[spec.bearing.node][:2]))
        if arm <= 0.0:
            raise ModelError("aero: the centre of pressure lies on the bearing axis; the weathercock arm is 0 m")
        vy = cp_rows[1]
        # k = q S Y_beta / r per U^2: (1/2) rho S Y_beta / r (paper, 'Stiffness')
        slope = ae.y_beta + (ae.cx0 if ae.weathercock_drag else 0.0)  # the drag's arm, an option
        weathercock = 0.5 * rho * s * slope / arm * np.outer(vy, vy)
    half = 0.5 * rho * s  # (1/2) rho S: times U gives the damping scale of Eq. (8) without gusts
    trans = (2.0 * half * ae.cx0, half * ae.y_beta, half * ae.z_alpha)
    rot = (half * lref**2 * ae.roll_damping, half * lref**2 * ae.pitch_damping, half * lref**2 * ae.yaw_damping)
    aero_c = np.zeros((nq, nq))
    for d in range(3):
        aero_c += trans[d] * np.outer(cp_rows[d], cp_rows[d])
        aero_c += rot[d] * np.outer(cp_rows[3 + d], cp_rows[3 + d])
    gust = cp_rows[0:3].T.copy()  # (nq, 3): unit X, Y, Z forces at the CP

    # static loads: fixed part (gravity, buoyancy, pretension) and per-q part (U^2 scaled)
    fixed_full = gravity_full + pre_full
    fixed_full[6 * index[cb] + 2] -= ae.gross_lift_n  # buoyancy acts upward (-Z)
    q_full = np.zeros(n_full)  # per unit dynamic pressure q (Pa)
    q_full[6 * index[cp] + 0] += s * ae.cx0
    q_full[6 * index[cp] + 2] += s * ae.cz0
    q_full[6 * index[cp] + 4] += s * lref * ae.cm0
    load_fixed = t_full.T @ fixed_full
    load_q = t_full.T @ q_full

    # ---- drop DOFs with neither stiffness nor mass ----------------------------------------
    diag = np.abs(np.diag(k)) + np.abs(np.diag(m)) + np.abs(geo).sum(axis=(0, 1)) + np.abs(np.diag(weathercock))
    keep = diag > 1e-12 * max(diag.max(), 1.0)
    if spec.bearing is not None:
        rigid_full = np.zeros(n_full)
        origin = pos[spec.bearing.node]
        for nid in ids:
            r = pos[nid] - origin
            # rotation about +Z through the bearing: u = e_z x r, theta = e_z
            rigid_full[6 * index[nid] : 6 * index[nid] + 3] = np.cross([0.0, 0.0, 1.0], r)
            rigid_full[6 * index[nid] + 5] = 1.0
        rigid_yaw, *_ = np.linalg.lstsq(t_full, rigid_full, rcond=None)
    sel = np.flatnonzero(keep)
    labels = tuple(f"{indep[i][0]}.{DOF_NAMES[indep[i][1]]}" for i in sel)

    def cut(a: Array) -> Array:
        return a[np.ix_(sel, sel)]

    mq = cut(m)
    kq = cut(k)
    dm = np.diag(mq)
    massless = [labels[i] for i in range(len(sel)) if dm[i] <= 1e-12 * max(dm.max(), 1.0)]
    if massless:
        raise ModelError(
            "free DOFs with stiffness but no mass: " + ", ".join(massless[:8])
            + (" ..." if len(massless) > 8 else "")
            + "; expected every free DOF to carry mass (give the element mass_per_length_kg_m or add a mass)"
        )

    # ---- outputs ------------------------------------------------------------------------
    out_rows = np.zeros((len(spec.outputs), nq))
    out_offset = np.zeros((len(spec.outputs), len(spec.trusses)))
    t_index = {tid: i for i, tid in enumerate(truss_ids)}
    beams = {b.id: b for b in spec.beams}
    for o_i, out in enumerate(spec.outputs):
        if out.kind == "tension":
            ti = t_index[out.element]
            out_rows[o_i] = truss_rows[ti]
            out_offset[o_i, ti] = 1.0
        elif out.kind == "spring":
            out_rows[o_i] = spring_vec[out.element]
        else:
            kl, tte = beam_k_local[out.element]
            f_local = kl @ tte  # (12, nq): end forces the nodes apply to the element, local axes
            end = beams[out.element].nodes.index(out.node)
            if out.kind == "section":
                ci = SECTION_INDEX[out.component]
                # internal resultant on the face with outward normal +x_local
                out_rows[o_i] = f_local[6 + ci] if end == 1 else -f_local[ci]
            else:
                ci = COMPONENT_INDEX[out.component]
                bm = beams[out.element]
                tt = el.beam_transform(pos[bm.nodes[0]], pos[bm.nodes[1]], np.array(bm.orientation))
                f_global = tt.T @ f_local  # forces nodes apply to the element, global axes
                # the element exerts the opposite force on the node
                out_rows[o_i] = -f_global[6 * end + ci]
    pre = np.array([t.pretension_n for t in spec.trusses])
    disp = t_full[rows(cb)][0:3]

    hull_master = None
    for rb in spec.rigid_bodies:
        if cb in rb.slaves or cb == rb.master:
            hull_master = rb.master
    hull_q = t_full[rows(hull_master)][:, sel] if hull_master else np.zeros((6, len(sel)))
    hull_m6 = np.zeros((6, 6))
    if hull_master:
        for ms in spec.masses:
            if ms.node == hull_master or master_of.get(ms.node) == hull_master:
                m6 = el.lumped_mass(ms.mass_kg, ms.axial_kg, ms.transverse_kg, np.array(ms.axis),
                                    np.array(ms.inertia_kg_m2))
                link = el.rigid_link(pos[ms.node] - pos[hull_master])
                hull_m6 += link.T @ m6 @ link

    return Structure(
        spec=spec,
        node_ids=ids,
        transform=t_full[:, sel],
        free_labels=labels,
        k_struct=kq,
        m=mq,
        c_struct=cut(c),
        geometric=np.ascontiguousarray(geo[:, sel][:, :, sel]),
        weathercock=cut(weathercock),
        aero_damping=cut(aero_c),
        bearing_vector=bearing_vec[sel],
        truss_ids=truss_ids,
        truss_rows=truss_rows[:, sel],
        pretension_n=pre,
        output_names=tuple(o.name for o in spec.outputs),
        output_units=tuple(o.unit for o in spec.outputs),
        output_rows=out_rows[:, sel],
        output_offset=out_offset @ pre if len(pre) else np.zeros(len(spec.outputs)),
        output_tension_only=np.array([o.tension_only or o.kind == "tension" for o in spec.outputs]),
        load_static_fixed=load_fixed[sel],
        load_per_q=load_q[sel],
        gust_inputs=gust[sel],
        displacement_rows=disp[:, sel],
        rigid_yaw=rigid_yaw[sel] if spec.bearing is not None else np.zeros(len(sel)),
        hull_master_q=hull_q,
        hull_mass_6=hull_m6,
        hull_cb_offset_m=(pos[cb] - pos[hull_master]) if hull_master else np.zeros(3),
        beam_groups=tuple((bid, kl, tte[:, sel]) for bid, kl, tte in beam_groups),
    )
