"""A response table: the modal random response reused across wind states, to a stated accuracy.

For uncorrelated gust inputs the output spectra are the sum of each input's share (Eq. 5), and
each share is that input's sigma^2 times a spectrum that depends only on U and the integral
scales (Eqs. 7 and 9). So at a fixed mean speed the moments are exactly linear in
(sigma_u^2, sigma_v^2, sigma_w^2): :class:`ResponseTable` stores, on a geometric grid of U
(nodes ``u_ref (1 + rel_step)^j``, computed lazily by :func:`moorwatch.model.analysis.analyze`), the
static outputs and each input's unit moments, and at a query interpolates them linearly in U
and combines them with the query's sigmas.

The bearing's Coulomb friction makes the response depend on the turbulence through its
linearised damper c_eq = sqrt(2/pi) T_c / sigma(theta') (the one nonlinearity of the method).
Nodes are friction-free and carry the moments' derivative with respect to a bearing damper, so
a query solves the scalar c_eq on the first-order rate variance and applies the first-order
correction. Where that correction exceeds ``friction_tolerance`` of any of an output's moments, or the
scales differ from the table's, :meth:`ResponseTable.evaluate` returns None and the caller
runs the exact analysis. Measured against the exact rerun (tests/test_table.py): about 1e-4
relative on RMS, static and probabilities with the default 1 % step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from moorwatch.model.analysis import LoadColumns, LoadResult, Method, analyze, coulomb_gain, load_columns, load_results
from moorwatch.model.assembly import Structure
from moorwatch.model.errors import AnalysisInputError
from moorwatch.model.moments import SpectralMoments
from moorwatch.model.turbulence import PAPER_SCALES_M, WindState

Array = NDArray[np.float64]


WARM_REACH = 8  # grid steps around a node in use that ResponseTable.warm fills


@dataclass(frozen=True)
class TableLoads:
    """One query's answer: ``static`` (o,) N or N m, ``moments`` (o,) each (rad/s), ``columns``
    the loads' numbers as arrays, ``loads`` as :func:`moorwatch.model.analysis.analyze` builds them (made
    on first use), ``bearing_c_eq`` the linearised friction damper (N m s/rad) and ``nodes``
    the two grid indices interpolated between."""

    wind: WindState
    static: Array
    moments: SpectralMoments
    columns: LoadColumns
    bearing_c_eq: float
    nodes: tuple[int, int]
    structure: Structure
    k_design: float

    @cached_property
    def loads(self) -> tuple[LoadResult, ...]:
        return load_results(self.structure, self.static, self.moments, self.k_design)


@dataclass(frozen=True)
class TableBatch:
    """Many queries' answers (:meth:`ResponseTable.evaluate_many`), row i for query i:
    ``static`` (n, o) N or N m, ``moments`` (n, 4, o) the m0, m1, m2, m4 (rad/s) of each output,
    ``bearing_c_eq`` (n,) N m s/rad, ``ok`` (n,) False where the table does not apply (the row
    is then zeros: run the exact analysis) and ``nodes`` the grid indices interpolated between;
    ``shares`` (n, 4, 3, o): each gust input's (u, v, w) share of the moments, with the bearing's
    friction damper of the row (their sum is ``moments`` to first order in the damper)."""

    static: Array
    moments: Array
    bearing_c_eq: Array
    ok: NDArray[np.bool_]
    nodes: list[tuple[int, int]]
    shares: Array | None = None

    def moments_of(self, i: int) -> SpectralMoments:
        m = self.moments[i]
        return SpectralMoments(m[0], m[1], m[2], m[3])


@dataclass(frozen=True)
class _Node:
    speed_m_s: float
    static: Array  # (o,)
    md: Array  # (2, 4, 3, o + 1): the moments m and their derivative dm_dc, side by side

    @property
    def m(self) -> Array:
        return self.md[0]

    @property
    def dm_dc(self) -> Array:
        return self.md[1]


class ResponseTable:
    """See the module docstring. ``method``: any but 'uncoupled' when the model has Coulomb
    friction; ``scales_m``: the (L_u, L_v, L_w) every query must use (m); ``rel_step``: the
    grid's relative spacing in U; ``k_design``, ``grid_points`` and ``peak_points`` (the
    frequency grid) as in :func:`moorwatch.model.analysis.analyze`."""

    def __init__(self, structure: Structure, method: Method = "complex", scales_m: tuple[float, float, float] =
                 PAPER_SCALES_M, k_design: float = 3.0, rel_step: float = 0.01, friction_tolerance: float = 0.01,
                 u_ref_m_s: float = 1.0, grid_points: int = 160, peak_points: int = 25):
        if not (0.0 < rel_step <= 0.1):
            raise AnalysisInputError(f"rel_step = {rel_step!r}: expected 0 < rel_step <= 0.1")
        if not (0.0 < friction_tolerance < 0.2):
            raise AnalysisInputError(f"friction_tolerance = {friction_tolerance!r}: expected in (0, 0.2)")
        b = structure.spec.bearing
        self.torque_n_m = b.coulomb_torque_n_m if b is not None and structure.bearing_vector.any() else 0.0
        if method == "uncoupled" and self.torque_n_m > 0:
            raise AnalysisInputError("a response table needs method 'complex', 'coupled' or 'direct' for a model "
                                     "with Coulomb friction; 'uncoupled' re-solves per damper")
        self.structure = structure
        self.method = method
        self.scales_m = tuple(float(x) for x in scales_m)
        self.k_design = k_design
        self.rel_step = rel_step
        self.friction_tolerance = friction_tolerance
        self.u_ref = u_ref_m_s
        self.grid = (grid_points, peak_points)
        self._log_step = math.log1p(rel_step)
        self._nodes: dict[int, _Node] = {}
        self._used: set[int] = set()  # nodes that queries have interpolated between
        self._wanted: dict[int, None] = {}  # nodes near those, nearest first (an ordered set)
        self.fallbacks = 0

    @property
    def nodes_computed(self) -> int:
        return len(self._nodes)

    def speed_of(self, j: int) -> float:
        return self.u_ref * math.exp(j * self._log_step)

    @property
    def warming(self) -> bool:
        """Whether :meth:`warm` has nodes to compute."""
        return bool(self._wanted)

    def warm(self) -> bool:
        """Compute one node that is not yet computed within ``WARM_REACH`` grid steps (8 %) of
        a node in use, the nearest first, so that a service can fill its table in idle time
        instead of in the update where the wind first gets there; False when there is none.
        Nodes are the same whenever they are computed: this changes no result."""
        while self._wanted:
            j = next(iter(self._wanted))
            del self._wanted[j]
            if j not in self._nodes:
                self._node(j)
                return True
        return False

    def _use(self, j: int) -> None:
        """A query interpolated between nodes j and j + 1: want those within reach of them."""
        self._used.add(j)
        for d in range(1, WARM_REACH + 1):
            for k in (j + 1 + d, j - d):
                if k not in self._nodes and self.speed_of(k) >= 0.25:
                    self._wanted[k] = None

    def _node(self, j: int) -> _Node:
        node = self._nodes.get(j)
        if node is None:
            u = self.speed_of(j)
            lu, lv, lw = self.scales_m
            res = analyze(self.structure, WindState(u, 1.0, 1.0, 1.0, lu, lv, lw), self.method,  # type: ignore[arg-type]
                          coulomb=False, describe_modes=0, input_moments=True, k_design=self.k_design,
                          grid_points=self.grid[0], peak_points=self.grid[1])
            im = res.input_moments
            assert im is not None
            node = _Node(u, res.static.outputs.copy(), np.array([im.m, im.dm_dc]))
            self._nodes[j] = node
        return node

    def evaluate(self, wind: WindState) -> TableLoads | None:
        """The loads at ``wind`` from the table, or None where the table does not apply (other
        scales, or a friction correction beyond its tolerance): then run the exact analysis.
        The same numbers as :meth:`evaluate_many`, to the bit."""
        got = self.evaluate_many([wind])
        if not got.ok[0]:
            return None
        mom = got.moments_of(0)
        return TableLoads(wind, got.static[0], mom, load_columns(self.structure, got.static[0], mom, self.k_design),
                          float(got.bearing_c_eq[0]), got.nodes[0], self.structure, self.k_design)

    def evaluate_many(self, winds: list[WindState]) -> TableBatch:
        """Many queries at once (the sites of a model in one burst), each row computed by
        element-wise array operations only, so that a query's numbers do not depend on which
        others share its call. Rows where the table does not apply have ``ok`` False (and
        count in :attr:`fallbacks`)."""
        n = len(winds)
        o = len(self.structure.output_names)
        ok = np.ones(n, bool)
        nodes: list[tuple[int, int]] = []
        js: list[int] = []  # each applicable row's lower node
        speeds: list[float] = []
        scales, u_ref, step = self.scales_m, self.u_ref, self._log_step
        for i, wind in enumerate(winds):
            if (wind.length_u_m, wind.length_v_m, wind.length_w_m) != scales:
                ok[i] = False
                nodes.append((0, 0))
                continue
            u = wind.mean_speed_m_s
            x = math.log(u / u_ref) / step
            j = math.floor(x)
            if abs(x - round(x)) < 1e-9:  # on a node: no interpolation
                j = round(x)
            js.append(j)
            speeds.append(u)
            nodes.append((j, j + 1))
        static = np.zeros((n, o))
        mk = np.zeros((n, 4, o))
        sh = np.zeros((n, 4, 3, o))
        c = np.zeros(n)
        rows = np.flatnonzero(ok)
        if rows.size:
            # each node the rows use once (in the order first used), then each row's pair by index
            first_use = list(dict.fromkeys(js))
            for j in first_use:
                if j not in self._used:
                    self._use(j)
            need = list(dict.fromkeys([k for j in first_use for k in (j, j + 1)]))
            by_index = {k: self._node(k) for k in need}
            lower, upper = [by_index[j] for j in js], [by_index[j + 1] for j in js]
            a_st, b_st = np.array([g.static for g in lower]), np.array([g.static for g in upper])
            a_md, b_md = np.array([g.md for g in lower]), np.array([g.md for g in upper])  # (r, 2, 4, 3, o + 1)
            # each row's position between its nodes, in Python floats (the same IEEE operations)
            lr = np.array([(u - a.speed_m_s) / (b.speed_m_s - a.speed_m_s)
                           for u, a, b in zip(speeds, lower, upper, strict=True)])
            st = a_st + lr[:, None] * (b_st - a_st)  # linear in U between the nodes
            md = a_md + lr[:, None, None, None, None] * (b_md - a_md)  # the moments and their derivative
            m, dm = md[:, 0], md[:, 1]  # (r, 4, 3, o + 1) each
            s2 = np.array([winds[i].sigmas_m_s for i in rows], float) ** 2  # (r, 3)
            # Eq. (9): each input's share scales with its sigma^2; summed u, v, w in that order
            w0, w1, w2 = s2[:, 0, None, None, None], s2[:, 1, None, None, None], s2[:, 2, None, None, None]
            both = w0 * md[:, :, :, 0] + w1 * md[:, :, :, 1] + w2 * md[:, :, :, 2]  # (r, 2, 4, o + 1)
            tot, dtot = both[:, 0], both[:, 1]
            cr = np.zeros(rows.size)
            if self.torque_n_m > 0.0:
                ck, found = friction_dampers(coulomb_gain(self.torque_n_m) ** 2, tot[:, 2, -1], dtot[:, 2, -1])
                ok[rows[~found]] = False
                cr = np.where(found, ck, 0.0)
                # every moment, not m0 alone: the crossing rates and bandwidths come from m1, m2, m4
                corr = cr[:, None, None] * dtot[:, :, :-1]
                scale = np.abs(tot[:, :, :-1])
                beyond = np.any(np.abs(corr) > self.friction_tolerance * np.where(scale > 0, scale, np.inf),
                                axis=(1, 2))
                ok[rows[beyond]] = False
            static[rows] = st
            mk[rows] = tot[:, :, :-1] + cr[:, None, None] * dtot[:, :, :-1]
            # each input's share with the row's damper: sigma_j^2 (m_j + c dm_j/dc)
            sh[rows] = s2[:, None, :, None] * (m[..., :-1] + cr[:, None, None, None] * dm[..., :-1])
            c[rows] = cr
        self.fallbacks += int(n - ok.sum())
        return TableBatch(static, mk, c, ok, nodes, sh)


def friction_dampers(a2: float, r0: NDArray[np.float64], r1: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """The bearing friction's equivalent damper c (N m s/rad) of each of m rows, and whether
    it was found: the root of c^2 (r0 + c r1) = a2, i.e. c = sqrt(2/pi) T_c / sigma(c) with
    sigma(c)^2 = r0 + c r1 (first order in c; ``a2`` = (sqrt(2/pi) T_c)^2 in (N m)^2, ``r0``
    (m,) the rate variance without friction in (rad/s)^2, ``r1`` (m,) its derivative in c).
    Newton from the friction-free estimate sqrt(a2 / r0), each row stopping where its step is
    within 1e-13 of c (at most 50 steps): row by row the arithmetic of the scalar iteration,
    so each c is the same to the bit however many rows share the call. Not found (False, c
    undefined) where r0 <= 0, a step's slope is not positive, c leaves c > 0, or friction
    halves the rate variance (r0 + c r1 <= r0 / 2: outside first order).

    Up to ``_SCALAR_ROWS`` rows (a site's own update, as free-running loggers bring them) go
    through :func:`_friction_damper`, the same iteration in Python floats (IEEE double, the
    same operations in the same order: the same bits, tests/test_table.py), which costs a few
    microseconds a row where the array iteration's numpy calls cost about 100 us at any size."""
    r0 = np.asarray(r0, float)
    r1 = np.asarray(r1, float)
    if r0.size <= _SCALAR_ROWS:
        rows = [_friction_damper(a2, x, y) for x, y in zip(r0.ravel().tolist(), r1.ravel().tolist(), strict=True)]
        return (np.array([c for c, _ in rows], float).reshape(r0.shape),
                np.array([f for _, f in rows], bool).reshape(r0.shape))
    return _friction_dampers_array(a2, r0, r1)


#: at most this many rows take the scalar iteration (:func:`friction_dampers`)
_SCALAR_ROWS = 8


def _friction_damper(a2: float, r0: float, r1: float) -> tuple[float, bool]:
    """One row of :func:`friction_dampers` in Python floats: (c, found)."""
    found = r0 > 0.0
    c = math.sqrt(a2 / (r0 if found else 1.0))
    active = found
    for _ in range(50):
        if not active:
            break
        f = c * c * (r0 + c * r1) - a2
        df = 2.0 * c * r0 + 3.0 * c * c * r1
        if df <= 0.0:  # flat: the row stops, c as it was
            found = active = False
            break
        step = f / df
        c = c - step
        if c <= 0.0:
            found = active = False
            break
        active = not (abs(step) <= 1e-13 * c)
    return c, bool(found and not (r0 + c * r1 <= 0.5 * r0))


def _friction_dampers_array(a2: float, r0: NDArray[np.float64], r1: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """:func:`friction_dampers` over arrays of rows, each its own iteration."""
    found = r0 > 0.0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        c = np.sqrt(a2 / np.where(found, r0, 1.0))
        active = found.copy()
        for _ in range(50):
            if not active.any():
                break
            f = c * c * (r0 + c * r1) - a2
            df = 2.0 * c * r0 + 3.0 * c * c * r1
            flat = active & (df <= 0.0)
            found &= ~flat
            active &= ~flat
            step = f / df
            c = np.where(active, c - step, c)
            gone = active & (c <= 0.0)
            found &= ~gone
            active &= ~gone
            active &= ~(np.abs(step) <= 1e-13 * c)
        found &= ~(r0 + c * r1 <= 0.5 * r0)
    return c, found
