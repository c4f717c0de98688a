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
from functools import cached_property

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from moorwatch.model import elements as el
from moorwatch.model.errors import ModelError
from moorwatch.model.spec import DOF_NAMES, ModelSpec

Array = NDArray[np.float64]

# the state of Structure.mode_basis: a typical operating wind speed (m/s; any state works, the
# basis only sets how many iterations a far one takes: 1 or 2 from 0.3 to 60 m/s on the default
# model) and the analysis's default cut-off (rad/s)
BASIS_SPEED_M_S = 15.0
BASIS_OMEGA_RAD_S = 200.0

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
    #: whether the static iteration starts from the ladder of static tensions
    #: (:attr:`static_tension_nodes`, :func:`moorwatch.model.analysis.tension_start`), or from
    #: the pretensions: the ladder costs four static solutions at first, so it pays for a
    #: structure analysed at many wind states (the live pipeline's tables, a sweep), not for one
    #: analysed at one or two (a calibration's candidate models)
    tension_ladder: bool = True

    @property
    def n(self) -> int:
        return self.m.shape[0]

    @cached_property
    def mode_basis(self) -> Array:
        """(n, q): the start of the analysis's subspace iteration for its low modes
        (:func:`moorwatch.model.modes.subspace_modes`), computed once per structure: the lowest q
        modes of K_s + sum_i T0_i G_i + U_ref^2 W at U_ref = ``BASIS_SPEED_M_S`` (no static
        solution: only the subspace matters), q = min(2 p, p + 8) (Bathe's choice) for the p modes
        below ``BASIS_OMEGA_RAD_S``, at least p + 1 and at most n. Mass-normalised."""
        k = self.k_struct + BASIS_SPEED_M_S**2 * self.weathercock
        if self.pretension_n.size:
            k = k + np.tensordot(self.pretension_n, self.geometric, axes=1)
        # the dense solver as it comes: the iteration makes the shapes accurate itself (the
        # scaling and refinement of modes.modes_of are for shapes used as they are)
        lam, phi = scipy.linalg.eigh(k, self.m, check_finite=False)
        p = int(np.count_nonzero(lam < BASIS_OMEGA_RAD_S**2))
        q = min(self.n, max(min(2 * p, p + 8), p + 1))
        return np.ascontiguousarray(phi[:, :q])

    @cached_property
    def geometric_pattern(self) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp], Array]:
        """The union of the G_i's nonzeros, computed once per structure: (flat indices (e,) into
        an (n, n) matrix, their rows (e,), columns (e,), the values (t, e) per newton of each
        truss's tension). A line's geometric stiffness touches its two ends' translations only
        (365 of 5 x 11,881 entries on the default model): K(T) and K(T) u from it read a few
        kilobytes where the dense (t, n, n) array is half a megabyte."""
        flat = self.geometric.reshape(self.geometric.shape[0], -1)
        idx = np.flatnonzero(np.any(flat != 0, axis=0))
        rows, cols = np.divmod(idx, self.n)
        return idx, rows, cols, np.ascontiguousarray(flat[:, idx])

    @cached_property
    def stiffness_pattern(self) -> NDArray[np.intp]:
        """Flat indices (e,), ascending, of every entry of an (n, n) matrix that K(U) = K_s +
        sum_i T_i G_i + U^2 W can hold nonzero (the union of the three's nonzeros; 741 of
        11,881 on the default model): what the long-double Rayleigh quotients of
        :func:`moorwatch.model.modes.sharpen_quotients` sum over."""
        nz = (self.k_struct != 0) | (self.weathercock != 0)
        if self.geometric.size:
            nz |= np.any(self.geometric != 0, axis=0)
        return np.flatnonzero(nz)

    @cached_property
    def static_tension_nodes(self) -> dict[int, Array | None]:
        """The static tensions (t,) at the speeds i ``TENSION_NODE_STEP_M_S`` (node i), filled
        in as the analysis needs them (:func:`moorwatch.model.analysis.tension_start`); None for
        a node whose static solution failed. Only where the static iteration starts: any start
        converges to the same tensions."""
        return {}

    @cached_property
    def response_io(self) -> tuple[Array, Array]:
        """The analysis's input and output matrices, made once: P (n, 4) the three gust loads'
        columns and the bearing's unit moment, Q (o + 1 + 3, n) the outputs' rows, the bearing's
        rotation and the centre of buoyancy's X, Y, Z (read-only)."""
        b = self.bearing_vector
        p = np.column_stack([self.gust_inputs, b])
        q = np.vstack([self.output_rows, b[None, :], self.displacement_rows])
        p.flags.writeable = q.flags.writeable = False
        return p, q

    @cached_property
    def rigid_yaw_mass(self) -> float:
        """r^T M r of :attr:`rigid_yaw` (kg m^2): its modal mass, for the rigid-mode test."""
        return float(self.rigid_yaw @ self.m @ self.rigid_yaw)

    @cached_property
    def weathercock_pattern(self) -> tuple[NDArray[np.intp], Array]:
        """The weathercock matrix's nonzeros: (flat indices (e,), values (e,) per (m/s)^2)."""
        idx = np.flatnonzero(self.weathercock)
        return idx, self.weathercock.ravel()[idx]

    @cached_property
    def beam_energy_blocks(self) -> tuple[tuple[str, Array, tuple[tuple[str, NDArray[np.intp], Array], ...]], ...]:
        """Per beam of :attr:`beam_groups`: its group (its id where it has none), its
        ``tte`` (12, n) and, per kind of local deformation (``axial``: DOFs 0, 6; ``twist``: 3,
        9; ``bend``: the rest), the local DOF indices and that (k, k) block of its local
        stiffness (N/m, N m/rad): what :func:`moorwatch.model.modes.energy_shares` sums, taken
        out once instead of at every mode of every analysis."""
        groups = {b.id: b.group or b.id for b in self.spec.beams}
        kinds = (("axial", [0, 6]), ("twist", [3, 9]), ("bend", [1, 2, 4, 5, 7, 8, 10, 11]))
        out = []
        for bid, kl, tte in self.beam_groups:
            blocks = tuple((kind, np.array(idx, dtype=np.intp), kl[np.ix_(idx, idx)]) for kind, idx in kinds)
            out.append((groups[bid], tte, blocks))
        return tuple(out)


def _dof(name: str) -> int:
    return DOF_NAMES.index(name)


@dataclass
class _Frame:
    """The constraint transform u_full = T q (``t``, (6 nodes, nq)) and how to read it: node
    index and position (m), the slave -> master map of the rigid bodies, the independent DOFs
    (node, dof) in column order."""

    ids: tuple[str, ...]
    index: dict[str, int]
    pos: dict[str, Array]
    master_of: dict[str, str]
    indep: list[tuple[str, int]]
    t: Array

    @property
    def nq(self) -> int:
        return len(self.indep)

    def rows(self, nid: str) -> Array:
        """The six rows of T of a node (6, nq)."""
        return self.t[6 * self.index[nid] : 6 * self.index[nid] + 6]

    def element(self, a: str, b: str) -> Array:
        """The rows of T of a two-node element's ends (12, nq)."""
        return np.vstack([self.rows(a), self.rows(b)])

    def dof_vector(self, node: str, node_j: str | None, dof: str) -> Array:
        """The row of T of one DOF, less that of ``node_j``'s (a relative DOF) when given (nq,)."""
        d = _dof(dof)
        v = self.t[6 * self.index[node] + d].copy()
        if node_j is not None:
            v -= self.t[6 * self.index[node_j] + d]
        return v


@dataclass
class _Matrices:
    """K, M and C (nq, nq) as the element families add into them, in a fixed order (so that a
    model's matrices are the same to the bit however the code is arranged)."""

    k: Array
    m: Array
    c: Array


def _constraints(spec: ModelSpec) -> _Frame:
    """Rigid-body slaving, supports and the bearing (its five fixed DOFs): the transform T."""
    ids = tuple(n.id for n in spec.nodes)
    index = {nid: i for i, nid in enumerate(ids)}
    pos = {n.id: np.asarray(n.xyz_m, float) for n in spec.nodes}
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
    t_full = np.zeros((6 * len(ids), len(indep)))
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
    return _Frame(ids, index, pos, master_of, indep, t_full)


def _add_masses(spec: ModelSpec, fr: _Frame, mx: _Matrices) -> Array:
    """Lumped masses into M; returns their weight on the full DOFs (N, +Z down)."""
    gravity_full = np.zeros(fr.t.shape[0])
    g = spec.model.gravity_m_s2
    for ms in spec.masses:
        m6 = el.lumped_mass(ms.mass_kg, ms.axial_kg, ms.transverse_kg, np.array(ms.axis), np.array(ms.inertia_kg_m2))
        tn = fr.rows(ms.node)
        mx.m += tn.T @ m6 @ tn
        if ms.gravity:
            # weight acts along +Z (down) on the translational mass: m_zz g
            gravity_full[6 * fr.index[ms.node] + 2] += m6[2, 2] * g
    return gravity_full


@dataclass
class _Trusses:
    geometric: Array  # (trusses, nq, nq) per unit tension
    rows: Array  # (trusses, nq) tension per unit q
    pretension_full: Array  # (6 nodes,) the installed tensions' pull on the nodes (N)


def _add_trusses(spec: ModelSpec, fr: _Frame, mx: _Matrices) -> _Trusses:
    """Mooring lines: elastic stiffness and mass into K and M; geometric stiffness per unit
    tension, tension rows and the pretension's nodal forces kept apart."""
    pos, nq = fr.pos, fr.nq
    geo = np.zeros((len(spec.trusses), nq, nq))
    truss_rows = np.zeros((len(spec.trusses), nq))
    pre_full = np.zeros(fr.t.shape[0])
    for i, tr in enumerate(spec.trusses):
        a, b = tr.nodes
        te = fr.element(a, b)
        mx.k += te.T @ el.truss_stiffness(pos[a], pos[b], tr.ea_n, 0.0) @ te
        geo[i] = te.T @ (el.truss_stiffness(pos[a], pos[b], 0.0, 1.0)) @ te
        mx.m += te.T @ el.truss_mass(pos[a], pos[b], tr.mass_per_length_kg_m) @ te
        truss_rows[i] = el.truss_tension_row(pos[a], pos[b], tr.ea_n) @ te
        if tr.pretension_n:
            nvec = (pos[b] - pos[a]) / np.linalg.norm(pos[b] - pos[a])
            # the installed tension pulls the two ends toward each other
            pre_full[6 * fr.index[a] : 6 * fr.index[a] + 3] += tr.pretension_n * nvec
            pre_full[6 * fr.index[b] : 6 * fr.index[b] + 3] -= tr.pretension_n * nvec
    return _Trusses(geo, truss_rows, pre_full)


def _add_beams(spec: ModelSpec, fr: _Frame, mx: _Matrices) -> list[tuple[str, Array, Array]]:
    """Mast, boom and nose structure: stiffness, consistent mass and stiffness-proportional
    damping into K, M and C; returns per beam (id, local stiffness (12, 12), local end
    displacements per unit q (12, nq))."""
    pos = fr.pos
    groups = []
    for bm in spec.beams:
        a, b = bm.nodes
        length = float(np.linalg.norm(pos[b] - pos[a]))
        kl = el.beam_stiffness_local(length, bm.e_pa, bm.g_pa, bm.area_m2, bm.iy_m4, bm.iz_m4, bm.j_m4)
        ml = el.beam_mass_local(length, bm.mass_per_length_kg_m, (bm.iy_m4 + bm.iz_m4) / bm.area_m2)
        tt = el.beam_transform(pos[a], pos[b], np.array(bm.orientation))
        te = fr.element(a, b)
        kq = te.T @ (tt.T @ kl @ tt) @ te
        mx.k += kq
        mx.m += te.T @ (tt.T @ ml @ tt) @ te
        mx.c += bm.stiffness_damping_s * kq
        groups.append((bm.id, kl, tt @ te))
    return groups


def _add_springs_and_dampers(spec: ModelSpec, fr: _Frame, mx: _Matrices) -> tuple[dict[str, Array], Array]:
    """Springs into K, dampers and the bearing's viscous damping into C; returns each spring's
    force per unit q (nq,) and the bearing rotation's row of T (nq,; zeros without a bearing)."""
    spring_vec: dict[str, Array] = {}
    for sp in spec.springs:
        v = fr.dof_vector(sp.node, sp.node_j, sp.dof)
        spring_vec[sp.id] = sp.stiffness * v
        mx.k += sp.stiffness * np.outer(v, v)
    for dp in spec.dampers:
        v = fr.dof_vector(dp.node, dp.node_j, dp.dof)
        mx.c += dp.damping * np.outer(v, v)
    bearing_vec = np.zeros(fr.nq)
    if spec.bearing is not None:
        bearing_vec = fr.t[6 * fr.index[spec.bearing.node] + 5].copy()
        mx.c += spec.bearing.viscous_n_m_s_rad * np.outer(bearing_vec, bearing_vec)
    return spring_vec, bearing_vec


@dataclass
class _Aero:
    weathercock: Array  # (nq, nq) per U^2
    damping: Array  # (nq, nq) per U
    gust: Array  # (nq, 3) unit X, Y, Z forces at the centre of pressure
    q_full: Array  # (6 nodes,) static aerodynamic load per unit dynamic pressure


def _aerodynamics(spec: ModelSpec, fr: _Frame) -> _Aero:
    """The paper's aerodynamic stiffness (the weathercock spring), the dampers of Eq. (8) without
    gusts, the gust force inputs and the static aerodynamic load, all at the centre of pressure."""
    ae = spec.aero
    cp = ae.center_of_pressure
    s, rho, lref = ae.reference_area_m2, ae.air_density_kg_m3, ae.reference_length_m
    cp_rows = fr.rows(cp)
    nq = fr.nq
    weathercock = np.zeros((nq, nq))
    if ae.weathercock_spring and spec.bearing is not None:
        arm = math.hypot(*(fr.pos[cp][:2] - fr.pos[spec.bearing.node][:2]))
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
    gust = cp_rows[0:3].T.copy()
    q_full = np.zeros(fr.t.shape[0])  # per unit dynamic pressure q (Pa)
    q_full[6 * fr.index[cp] + 0] += s * ae.cx0
    q_full[6 * fr.index[cp] + 2] += s * ae.cz0
    q_full[6 * fr.index[cp] + 4] += s * lref * ae.cm0
    return _Aero(weathercock, aero_c, gust, q_full)


def _rigid_yaw(spec: ModelSpec, fr: _Frame) -> Array:
    """q of a unit rotation of the whole system about +Z through the bearing (nq,)."""
    rigid_full = np.zeros(fr.t.shape[0])
    origin = fr.pos[spec.bearing.node]  # type: ignore[union-attr]
    for nid in fr.ids:
        r = fr.pos[nid] - origin
        # rotation about +Z through the bearing: u = e_z x r, theta = e_z
        rigid_full[6 * fr.index[nid] : 6 * fr.index[nid] + 3] = np.cross([0.0, 0.0, 1.0], r)
        rigid_full[6 * fr.index[nid] + 5] = 1.0
    rigid, *_ = np.linalg.lstsq(fr.t, rigid_full, rcond=None)
    return rigid


def _outputs(spec: ModelSpec, fr: _Frame, trusses: _Trusses, spring_vec: dict[str, Array],
             beam_groups: list[tuple[str, Array, Array]]) -> tuple[Array, Array]:
    """Each output's row per unit q (outputs, nq) and its share of each line's pretension
    (outputs, trusses): line tensions, spring forces, beam section resultants and nodal forces."""
    out_rows = np.zeros((len(spec.outputs), fr.nq))
    out_offset = np.zeros((len(spec.outputs), len(spec.trusses)))
    t_index = {tr.id: i for i, tr in enumerate(spec.trusses)}
    beams = {b.id: b for b in spec.beams}
    beam_k_local = {bid: (kl, tte) for bid, kl, tte in beam_groups}
    for o_i, out in enumerate(spec.outputs):
        if out.kind == "tension":
            ti = t_index[out.element]
            out_rows[o_i] = trusses.rows[ti]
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
                tt = el.beam_transform(fr.pos[bm.nodes[0]], fr.pos[bm.nodes[1]], np.array(bm.orientation))
                f_global = tt.T @ f_local  # forces nodes apply to the element, global axes
                # the element exerts the opposite force on the node
                out_rows[o_i] = -f_global[6 * end + ci]
    return out_rows, out_offset


def _hull(spec: ModelSpec, fr: _Frame, sel: NDArray[np.intp]) -> tuple[str | None, Array, Array]:
    """The hull's rigid body: its master node (None if the centre of buoyancy is on none), the
    master's rows of T on the kept coordinates (6, nq) and the hull's 6x6 mass about the master."""
    cb = spec.aero.center_of_buoyancy
    hull_master = None
    for rb in spec.rigid_bodies:
        if cb in rb.slaves or cb == rb.master:
            hull_master = rb.master
    hull_q = fr.rows(hull_master)[:, sel] if hull_master else np.zeros((6, len(sel)))
    hull_m6 = np.zeros((6, 6))
    if hull_master:
        for ms in spec.masses:
            if ms.node == hull_master or fr.master_of.get(ms.node) == hull_master:
                m6 = el.lumped_mass(ms.mass_kg, ms.axial_kg, ms.transverse_kg, np.array(ms.axis),
                                    np.array(ms.inertia_kg_m2))
                link = el.rigid_link(fr.pos[ms.node] - fr.pos[hull_master])
                hull_m6 += link.T @ m6 @ link
    return hull_master, hull_q, hull_m6


def assemble(spec: ModelSpec, tension_ladder: bool = True) -> Structure:
    """Assemble the model's constrained matrices, element family by family (masses, lines,
    beams, springs and dampers, aerodynamics), then drop the DOFs with neither stiffness nor
    mass. Raises :class:`ModelError` on a model that cannot be assembled (a massless free DOF,
    say). ``tension_ladder``: see :attr:`Structure.tension_ladder`."""
    fr = _constraints(spec)
    nq = fr.nq
    mx = _Matrices(np.zeros((nq, nq)), np.zeros((nq, nq)), np.zeros((nq, nq)))
    gravity_full = _add_masses(spec, fr, mx)
    trusses = _add_trusses(spec, fr, mx)
    beam_groups = _add_beams(spec, fr, mx)
    spring_vec, bearing_vec = _add_springs_and_dampers(spec, fr, mx)
    aero = _aerodynamics(spec, fr)
    k, m, c, geo = mx.k, mx.m, mx.c, trusses.geometric

    # static loads: fixed part (gravity, buoyancy, pretension) and per-q part (U^2 scaled)
    cb = spec.aero.center_of_buoyancy
    fixed_full = gravity_full + trusses.pretension_full
    fixed_full[6 * fr.index[cb] + 2] -= spec.aero.gross_lift_n  # buoyancy acts upward (-Z)
    load_fixed = fr.t.T @ fixed_full
    load_q = fr.t.T @ aero.q_full

    # ---- drop DOFs with neither stiffness nor mass ----------------------------------------
    diag = np.abs(np.diag(k)) + np.abs(np.diag(m)) + np.abs(geo).sum(axis=(0, 1)) + np.abs(np.diag(aero.weathercock))
    keep = diag > 1e-12 * max(diag.max(), 1.0)
    rigid_yaw = _rigid_yaw(spec, fr) if spec.bearing is not None else np.zeros(nq)
    sel = np.flatnonzero(keep)
    labels = tuple(f"{fr.indep[i][0]}.{DOF_NAMES[fr.indep[i][1]]}" for i in sel)

    def cut(a: Array) -> Array:
        return a[np.ix_(sel, sel)]

    mq = cut(m)
    dm = np.diag(mq)
    massless = [labels[i] for i in range(len(sel)) if dm[i] <= 1e-12 * max(dm.max(), 1.0)]
    if massless:
        raise ModelError(
            "free DOFs with stiffness but no mass: " + ", ".join(massless[:8])
            + (" ..." if len(massless) > 8 else "")
            + "; expected every free DOF to carry mass (give the element mass_per_length_kg_m or add a mass)"
        )

    out_rows, out_offset = _outputs(spec, fr, trusses, spring_vec, beam_groups)
    pre = np.array([t.pretension_n for t in spec.trusses])
    hull_master, hull_q, hull_m6 = _hull(spec, fr, sel)
    return Structure(
        spec=spec,
        node_ids=fr.ids,
        transform=fr.t[:, sel],
        free_labels=labels,
        k_struct=cut(k),
        m=mq,
        c_struct=cut(c),
        geometric=np.ascontiguousarray(geo[:, sel][:, :, sel]),
        weathercock=cut(aero.weathercock),
        aero_damping=cut(aero.damping),
        bearing_vector=bearing_vec[sel],
        truss_ids=tuple(t.id for t in spec.trusses),
        truss_rows=trusses.rows[:, sel],
        pretension_n=pre,
        output_names=tuple(o.name for o in spec.outputs),
        output_units=tuple(o.unit for o in spec.outputs),
        output_rows=out_rows[:, sel],
        output_offset=out_offset @ pre if len(pre) else np.zeros(len(spec.outputs)),
        output_tension_only=np.array([o.tension_only or o.kind == "tension" for o in spec.outputs]),
        load_static_fixed=load_fixed[sel],
        load_per_q=load_q[sel],
        gust_inputs=aero.gust[sel],
        displacement_rows=fr.rows(cb)[0:3][:, sel],
        rigid_yaw=rigid_yaw[sel] if spec.bearing is not None else np.zeros(len(sel)),
        hull_master_q=hull_q,
        hull_mass_6=hull_m6,
        hull_cb_offset_m=(fr.pos[cb] - fr.pos[hull_master]) if hull_master else np.zeros(3),
        beam_groups=tuple((bid, kl, tte[:, sel]) for bid, kl, tte in beam_groups),
        tension_ladder=tension_ladder,
    )
