"""A response table: the modal random response reused across wind states, to a stated accuracy.

For uncorrelated gust inputs the output spectra are the sum of each input's share (Eq. 5), and
each share is that input's sigma^2 times a spectrum that depends only on U and the integral
scales (Eqs. 7 and 9). So at a fixed mean speed the moments are exactly linear in
(sigma_u^2, sigma_v^2, sigma_w^2): :class:`ResponseTable` stores, on a geometric grid of U
(nodes ``u_ref (1 + rel_step)^j``, computed lazily by :func:`model.analysis.analyze`), the
static outputs and each input's unit moments, and at a query interpolates them linearly in U
and combines them with the query's sigmas.

The bearing's Coulomb friction makes the response depend on the turbulence through its
linearised damper c_eq = sqrt(2/pi) T_c / sigma(theta') (the one nonlinearity of the method).
Nodes are friction-free and carry the moments' derivative with respect to a bearing damper, so
a query solves the scalar c_eq on the first-order rate variance and applies the first-order
correction. Where that correction exceeds ``friction_tolerance`` of an output's m0, or the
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

from model.analysis import LoadColumns, LoadResult, analyze, load_columns, load_results
from model.assembly import Structure
from model.errors import AnalysisInputError
from model.moments import SpectralMoments
from model.turbulence import PAPER_SCALES_M, WindState

Array = NDArray[np.float64]


@dataclass(frozen=True)
class TableLoads:
    """One query's answer: ``static`` (o,) N or N m, ``moments`` (o,) each (rad/s), ``columns``
    the loads' numbers as arrays, ``loads`` as :func:`model.analysis.analyze` builds them (made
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
class _Node:
    speed_m_s: float
    static: Array  # (o,)
    m: Array  # (4, 3, o + 1)
    dm_dc: Array  # (4, 3, o + 1)


class ResponseTable:
    """See the module docstring. ``method``: any but 'uncoupled' when the model has Coulomb
    friction; ``scales_m``: the (L_u, L_v, L_w) every query must use (m); ``rel_step``: the
    grid's relative spacing in U; ``k_design``, ``grid_points`` and ``peak_points`` (the
    frequency grid) as in :func:`model.analysis.analyze`."""

    def __init__(self, structure: Structure, method: str = "complex", scales_m: tuple[float, float, float] =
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
        self.fallbacks = 0

    @property
    def nodes_computed(self) -> int:
        return len(self._nodes)

    def speed_of(self, j: int) -> float:
        return self.u_ref * math.exp(j * self._log_step)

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
            node = _Node(u, res.static.outputs.copy(), im.m, im.dm_dc)
            self._nodes[j] = node
        return node

    def evaluate(self, wind: WindState) -> TableLoads | None:
        """The loads at ``wind`` from the table, or None where the table does not apply (other
        scales, or a friction correction beyond its tolerance): then run the exact analysis."""
        if (wind.length_u_m, wind.length_v_m, wind.length_w_m) != self.scales_m:
            self.fallbacks += 1
            return None
        u = wind.mean_speed_m_s
        x = math.log(u / self.u_ref) / self._log_step
        j = math.floor(x)
        if abs(x - round(x)) < 1e-9:  # on a node: no interpolation
            j = round(x)
        a, b = self._node(j), self._node(j + 1)
        lam = (u - a.speed_m_s) / (b.speed_m_s - a.speed_m_s)
        static = a.static + lam * (b.static - a.static)
        m = a.m + lam * (b.m - a.m)
        dm = a.dm_dc + lam * (b.dm_dc - a.dm_dc)
        s2 = np.asarray(wind.sigmas_m_s, float) ** 2  # Eq. (9): each share scales with sigma_i^2
        tot = np.einsum("i,kio->ko", s2, m)  # (4, o + 1)
        dtot = np.einsum("i,kio->ko", s2, dm)
        c = 0.0
        if self.torque_n_m > 0.0:
            c = self._friction_damper(tot[2, -1], dtot[2, -1])
            if c is None:
                self.fallbacks += 1
                return None
            corr = c * dtot[0, :-1]
            scale = np.abs(tot[0, :-1])
            if np.any(np.abs(corr) > self.friction_tolerance * np.where(scale > 0, scale, np.inf)):
                self.fallbacks += 1
                return None
        mk = tot[:, :-1] + c * dtot[:, :-1]
        mom = SpectralMoments(mk[0], mk[1], mk[2], mk[3])
        return TableLoads(wind, static, mom, load_columns(self.structure, static, mom, self.k_design), c, (j, j + 1),
                          self.structure, self.k_design)

    def _friction_damper(self, r0: float, r1: float) -> float | None:
        """c with c = sqrt(2/pi) T_c / sigma(c) and sigma(c)^2 = r0 + c r1 (first order in c),
        i.e. the root of c^2 (r0 + c r1) = a^2: Newton from the friction-free estimate."""
        if not (r0 > 0.0):
            return None
        a2 = 2.0 / math.pi * self.torque_n_m**2
        c = math.sqrt(a2 / r0)
        for _ in range(50):
            f = c * c * (r0 + c * r1) - a2
            df = 2.0 * c * r0 + 3.0 * c * c * r1
            if df <= 0.0:
                return None
            step = f / df
            c -= step
            if c <= 0.0:
                return None
            if abs(step) <= 1e-13 * c:
                break
        if r0 + c * r1 <= 0.5 * r0:  # friction halves the rate variance: outside first order
            return None
        return c
