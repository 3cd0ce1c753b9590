"""The safety filter (beyond the paper; docs/ALGORITHM.md §14): a control-barrier-function
QP between the formation law and the actuators.

The paper's conclusions name what its method does not do: keep followers apart while
they converge, and guarantee the clearance of an obstacle (its future work: "a CBF-QP
formulation"). This filter does both, for every UAV (the formation's leader too), with
only what the UAV senses: its own state, the UAVs within ``safety.sensor_range_m``
(position and velocity, from the world) and its sensed obstacles.

The world moves a UAV with its body-frame velocity command (vx, vy) rotated by its
heading (Eq 11), so its world velocity v = R(psi) u is linear in u and every barrier
condition is a linear constraint on u:

- a pair i, j with h = |p_i - p_j|^2 - d_min^2: dh/dt = 2 (p_i - p_j) . (v_i - v_j) >= -gamma h.
  Reciprocal: each UAV of the pair keeps half of the decay budget against the other's
  sensed velocity, 2 (p_i - p_j) . (v_i - v_j) >= -gamma h / 2, so the pair holds the
  condition if both filter, and each alone still keeps dh/dt >= -gamma h / 2 against a
  neighbour that holds its velocity (one that does not filter, or a lost one hovering);
- an obstacle with clearance c (signed distance, gradient n) and velocity v_o:
  n . (v_i - v_o) >= -gamma_obstacle (c - d_safe); the obstacle does not cooperate,
  so the UAV takes it all.

The command returned is the one closest to the formation law's (vx, vy) that meets every
constraint inside the input limits (Eq 12's box); the heading rate is the law's. A member
whose nominal command already meets every constraint is not solved at all (a vectorized
test over the batch decides), so the filter is exact (the law's command, bit for bit)
wherever no constraint is near. If the QP is infeasible (the box cannot hold every
constraint: a neighbour closing faster than the UAV can run), the fallback is the command
inside the box that minimises the constraints' squared violation plus the distance to
the law's command (a slack QP), counted as ``FALLBACK``.

Each member's QP is built from its own rows only (elementwise arithmetic, constraints
in the order of the neighbours' formation index, then of the obstacles'), so a member
gets the same command in a batch of one (the runtime's agents) as in a batch of all (the
in-process engine).
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from swarm.core.config import Scenario
from swarm.core.geometry import Array
from swarm.core.obstacles import SCALAR_COORD_M, ObstacleSet, clearance_gradient_at, clearance_lower_bound

NOMINAL, FILTERED, FALLBACK = 0, 1, 2  # what the filter did to a member's command
SLACK_WEIGHT = 1e3  # weight of the constraints' squared violation in the fallback QP
DEADLOCK_SLACK = 1e-6  # a pair constraint within this (relative) of its bound binds
ONE_CONSTRAINT_TOL = 1e-9  # the closed form's point meets the other constraints within this (relative)
POLISH_NEAR = 1e-3  # an interior-point answer within this (relative) of a constraint's line: it may bind
DEADLOCK_MPS = 0.1  # the filter took more than this speed away: turn right (see _solve)
# Python's a0 x0 + a1 x1 - b differs from numpy's A @ x - b (BLAS: fused multiply-adds) by
# less than this, relative to |a0 x0| + |a1 x1| + |b| (a few units of 2^-53 at most)
ROUND_REL = 1e-13
SCALAR_ROWS = 96  # up to this many members, pairs and (member, obstacle) rows, the screen runs in Python floats
# margins of the obstacle screen (relative, and m/s), far above the rounding of its terms
SCREEN_REL, SCREEN_ABS = 1e-6, 1e-9
if TYPE_CHECKING:
    from scipy import sparse


def _solver_modules() -> tuple[Any, Any]:
    """Clarabel and scipy.sparse, imported when a filter is made: a process that never
    filters (the paper's scenarios, the router) does not carry them (about 15 MiB)."""
    import clarabel
    from scipy import sparse
    return clarabel, sparse
_EYE2 = np.eye(2)


@dataclass(frozen=True)
class SafetyParams:
    """What the filter needs of a scenario (:meth:`for_scenario`)."""

    d_min_m: float
    d_safe_m: float
    gamma: float
    gamma_obstacle: float
    lo: tuple[float, float]  # (vx_min, -vy_max), Eq 12
    hi: tuple[float, float]  # (vx_max, vy_max)

    @classmethod
    def for_scenario(cls, s: Scenario) -> SafetyParams:
        c, sc = s.control, s.safety
        return cls(s.d_min_m, s.avoidance.d_safe_m, sc.gamma, sc.gamma_obstacle,
                   (c.vx_min_mps, -c.vy_max_mps), (c.vx_max_mps, c.vy_max_mps))


@dataclass(frozen=True)
class Neighbors:
    """The other UAVs the members sense: K entries sorted by (member row, neighbour's
    formation index); ``p``, ``v`` world-frame position (m) and velocity (m/s)."""

    row: np.ndarray  # (K,) int, the member that senses it
    p: Array  # (K, 2)
    v: Array  # (K, 2)

    @staticmethod
    def empty() -> Neighbors:
        return Neighbors(np.zeros(0, dtype=int), np.zeros((0, 2)), np.zeros((0, 2)))


def _world_velocity(trig: Array, u: Array) -> Array:
    """World-frame velocity (k, 2) of body-frame commands ``u`` (k, 3) at headings with
    cos and sin ``trig`` (k, 2): R(psi) (vx, vy) (Eq 11)."""
    c, s = trig[:, 0], trig[:, 1]
    vw = np.empty((trig.shape[0], 2))
    vw[:, 0] = c * u[:, 0] - s * u[:, 1]
    vw[:, 1] = s * u[:, 0] + c * u[:, 1]
    return vw


class _Lists(NamedTuple):
    """A small batch's inputs as Python lists (one conversion a tick, :meth:`SafetyFilter.apply`):
    the members' rows, the neighbours' columns (a loop over columns unpacks floats, not
    rows: at 42 pairs it costs 6 us instead of 10)."""

    pv: list[tuple[float, float, float, float]]  # position and world-frame velocity (_world_velocity)
    trig: list[list[float]]
    sensed: list[list[bool]] | None
    row: list[int]
    q: list[list[float]]  # the neighbours' x and y
    w: list[list[float]]  # their velocities' x and y


def _pos_vel(pl: list[list[float]], tl: list[list[float]], ul: list[list[float]]
             ) -> list[tuple[float, float, float, float]]:
    """Per member (rows of p, trig, u as lists), its position and world-frame velocity, with
    :func:`_world_velocity`'s arithmetic."""
    return [(px, py, ci * u0 - si * u1, si * u0 + ci * u1)
            for (px, py), (ci, si), (u0, u1, _) in zip(pl, tl, ul, strict=True)]


def _argmin(xs: list[float]) -> int:
    """``np.argmin`` of a list: the first minimum, or the first NaN if there is one."""
    for k, x in enumerate(xs):
        if x != x:
            return k
    return xs.index(min(xs))


def _meets(rows: Any, bl: list[float], x0: float, x1: float) -> bool | None:
    """Whether a . x - b >= -ONE_CONSTRAINT_TOL (1 + |b|) for every row (a, b) at x, as
    numpy's A @ x - b says, judged in Python floats: True or False where the rounding
    (ROUND_REL) cannot change it, None where it might (or a term is not finite)."""
    out: bool | None = True
    for (a0, a1), bk in zip(rows, bl, strict=True):
        t0, t1 = a0 * x0, a1 * x1
        r, lim = t0 + t1 - bk, -ONE_CONSTRAINT_TOL * (1.0 + abs(bk))
        e = ROUND_REL * (abs(t0) + abs(t1) + abs(bk))
        if r - e >= lim:
            continue
        if r + e < lim:
            return False
        out = None
    return out


def _pairs_clear(ab: tuple[Any, list[float]], n_pairs: int, x: tuple[float, float]) -> bool:
    """Whether each of the first ``n_pairs`` rows' slack a . x - b at x exceeds
    DEADLOCK_SLACK max(1, |b|) by more than the rounding (ROUND_REL): then none binds, in
    numpy's arithmetic too."""
    x0, x1 = x
    for (a0, a1), bk in zip(ab[0][:n_pairs], ab[1][:n_pairs], strict=True):
        t0, t1 = a0 * x0, a1 * x1
        if not t0 + t1 - bk - ROUND_REL * (abs(t0) + abs(t1) + abs(bk)) > DEADLOCK_SLACK * max(1.0, abs(bk)):
            return False
    return True


def _pair_constraints(dp: Array, v: Array, d2: float, g2: float) -> tuple[Array, Array]:
    """The pair barriers a . v_i >= b of offsets ``dp`` = p_i - p_j (k, 2) from neighbours
    moving at ``v`` (k, 2): a = 2 dp, b = a . v_j - g2 h with h = |dp|^2 - d2 (d2 = d_min^2,
    g2 = gamma / 2: the half of the decay budget each UAV of a pair keeps)."""
    h = dp[:, 0] * dp[:, 0] + dp[:, 1] * dp[:, 1] - d2
    a = 2.0 * dp
    return a, a[:, 0] * v[:, 0] + a[:, 1] * v[:, 1] - g2 * h


class SafetyFilter:
    """The filter of a batch of n members (:meth:`apply` once per tick)."""

    def __init__(self, n: int, params: SafetyParams) -> None:
        self.n = n
        self.params = params
        self.lo = np.array(params.lo)
        self.hi = np.array(params.hi)
        # the fastest world-frame speed a command in the box gives (any heading), m/s
        self._box_speed = math.hypot(max(abs(params.lo[0]), abs(params.hi[0])),
                                     max(abs(params.lo[1]), abs(params.hi[1]))) * (1.0 + SCREEN_REL)
        self.solves = 0  # QPs solved so far (members x ticks)
        self.fallbacks = 0  # of which infeasible: the slack QP's command was used
        clarabel, sparse = _solver_modules()
        self._clarabel, self._sparse = clarabel, sparse
        self._p2 = sparse.csc_matrix(np.eye(2))
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        self._g: dict[int, sparse.csc_matrix] = {}  # m -> the QP's constraint matrix (pattern fixed)
        self._keep_for: ObstacleSet | None = None  # the obstacle set _keep_thr is of
        # per member, where the scalar screen last found it far from every obstacle of the
        # set _far_for, and a lower bound of its clearance there (m); None: not far
        self._far_for: ObstacleSet | None = None
        self._far: list[tuple[float, float, float] | None] = []
        self._far_k = (1.0, 0.0)  # the bound of the obstacles' reach, k1 |v| + k2 (m/s)
        self._keep_thr = np.zeros(0)  # (M,) an obstacle row above this margin cannot bind, m/s
        self._keep_lists: tuple[list[float], list[list[float]]] = ([], [])  # it and the velocities, as lists

    def apply(self, p: Array, psi: Array, u: Array, nb: Neighbors, obs: ObstacleSet,
              sensed: np.ndarray | None, heading_trig: Array | None = None) -> np.ndarray:
        """Filter the commands ``u`` (n, 3) in place; returns what was done per member
        (NOMINAL, FILTERED or FALLBACK). ``sensed`` (n, M): which obstacles each member
        senses (None: all); ``heading_trig`` (n, 2): numpy's cos and sin of ``psi`` if the
        caller has them.

        Which members need a QP is decided in two stages: the pair constraints exactly,
        and for the obstacles a conservative screen (a lower bound of the clearance
        against the speed the member and the obstacle close at, which bounds what the
        unit gradient can take) followed by the exact test for the members it leaves.
        Up to :data:`SCALAR_ROWS` members, pairs and (member, obstacle) rows, the pairs
        and the screen run in Python floats with the same arithmetic, operation by
        operation (the same decisions: pairs exactly, the screen only ever letting more
        members through to the exact test). The exact obstacle test of a few members
        (circles and rects) runs in Python floats with the arrays' arithmetic, and each
        member's QP is built in Python floats from its own rows, so a member gets the same
        command in a batch of one as in a batch of all; numpy's A @ x (BLAS, whose fused
        multiply-adds Python cannot repeat) stays wherever its bits decide."""
        P = self.params
        n = self.n
        status = np.zeros(n, dtype=np.int8)
        if heading_trig is None:
            trig = np.stack([np.cos(psi), np.sin(psi)], -1)
        else:
            trig = heading_trig
        m = obs.m
        has_obs = m > 0 and (sensed is None or bool(np.count_nonzero(sensed)))
        lists: _Lists | None = None
        if n + nb.row.size + (n * m if has_obs else 0) <= SCALAR_ROWS:
            need_rows, near_rows, lists = self._screen_scalar(p, trig, u, nb, obs, sensed, has_obs)
        else:
            need_rows, near_rows = self._screen_arrays(p, trig, u, nb, obs, sensed, has_obs)
        # the exact obstacle test of the members the screen leaves:
        # n . v_i >= n . v_o - gamma_o (c - d_safe)
        ob_rows: dict[int, list[tuple[float, float, float]]] = {}
        if near_rows:
            hit = self._obstacle_rows(near_rows, p, trig, u, obs, sensed, ob_rows, lists)
            need_rows.update([i for i, h in zip(near_rows, hit, strict=True) if h])
        if has_obs and need_rows:  # a member that needs a QP for its pairs alone
            sl = lists.sensed if lists is not None else None
            rest = sorted(i for i in need_rows if i not in ob_rows
                          and (sensed is None or (any(sl[i]) if sl is not None else sensed[i].any())))
            if rest:
                self._obstacle_rows(rest, p, trig, u, obs, sensed, ob_rows, lists)
        if not need_rows:
            return status
        # one small QP per member that needs it, from its own rows only (nb.row is sorted:
        # a member's pairs are one slice), built in Python floats with the arithmetic of
        # _pair_constraints and of the rotation, operation by operation (numpy's elementwise
        # float64 operations are Python's): a dozen numpy calls on rows of two cost more
        # than the arithmetic
        # (large batches: each member's rows converted alone)
        d2, g2 = P.d_min_m * P.d_min_m, 0.5 * P.gamma
        cut = None if lists is not None else np.searchsorted(nb.row, np.arange(n + 1)).tolist()
        for i in sorted(need_rows):
            if lists is not None:
                lo, hi = bisect_left(lists.row, i), bisect_right(lists.row, i)
                (px, py, _, _), (ci, si) = lists.pv[i], lists.trig[i]
                (qx_, qy_), (wx_, wy_) = lists.q, lists.w
                pairs = zip(qx_[lo:hi], qy_[lo:hi], wx_[lo:hi], wy_[lo:hi], strict=True)
            else:
                lo, hi = cut[i], cut[i + 1]
                (px, py), (ci, si) = p[i].tolist(), trig[i].tolist()
                pairs = zip(*nb.p[lo:hi].T.tolist(), *nb.v[lo:hi].T.tolist(), strict=True)
            # (R(psi)^T a): the constraint on the body-frame command
            ab: list[tuple[float, float]] = []
            bl: list[float] = []
            for qx, qy, wx, wy in pairs:
                dx, dy = px - qx, py - qy
                h = dx * dx + dy * dy - d2
                ax, ay = 2.0 * dx, 2.0 * dy
                ab.append((ci * ax + si * ay, -si * ax + ci * ay))
                bl.append(ax * wx + ay * wy - g2 * h)
            for a0, a1, bj in ob_rows.get(i, ()):
                ab.append((ci * a0 + si * a1, -si * a0 + ci * a1))
                bl.append(bj)
            x, st = self._solve(u[i, :2].copy(), np.array(ab), np.array(bl), hi - lo, (ab, bl))
            u[i, 0], u[i, 1] = x
            status[i] = st
        return status

    def _obstacle_rows(self, rows: list[int], p: Array, trig: Array, u: Array, obs: ObstacleSet,
                       sensed: np.ndarray | None, out: dict[int, list[tuple[float, float, float]]],
                       lists: _Lists | None = None) -> list[bool]:
        """The obstacle constraints (world-frame a0, a1, b) of members ``rows`` into ``out``, and
        whether the law's command breaks one. A member's QP gets the constraints of every
        obstacle it senses but those no command in the box can break (gamma_o (c - d_safe)
        above the fastest closing speed, box and obstacle): which those are depends on
        the member alone, not on which screen let it through.

        Up to :data:`SCALAR_ROWS` (member, obstacle) rows of circles and rects, in Python
        floats (:func:`clearance_gradient_at`, the arrays' arithmetic operation by
        operation: the same rows and decisions); on arrays otherwise. ``lists``: the
        inputs as lists, if the screen made them."""
        P = self.params
        vo = obs.velocity
        if self._keep_for is not obs:  # whether a constraint can bind: per obstacle set
            thr = self._box_speed + np.hypot(vo[:, 0], vo[:, 1]) * (1.0 + SCREEN_REL) + SCREEN_ABS
            self._keep_thr, self._keep_for = thr, obs
            self._keep_lists = (thr.tolist(), vo.tolist())
        items = obs.gradient_items if len(rows) * obs.m <= SCALAR_ROWS else None
        if items is not None:
            if lists is not None:
                pvr = [lists.pv[i] for i in rows]
                sr = None if lists.sensed is None else [lists.sensed[i] for i in rows]
            else:
                r = np.array(rows)
                pvr = _pos_vel(p[r].tolist(), trig[r].tolist(), u[r].tolist())
                sr = None if sensed is None else sensed[r].tolist()
            hits = self._obstacle_rows_scalar(rows, pvr, obs, items, sr, out)
            if hits is not None:
                return hits
        r = np.array(rows)
        cl, g = obs.clearance_gradient(p[r])
        margin = P.gamma_obstacle * (cl - P.d_safe_m)
        ob = g[..., 0] * vo[:, 0] + g[..., 1] * vo[:, 1] - margin
        vw = _world_velocity(trig[r], u[r])
        viol = g[..., 0] * vw[:, 0, None] + g[..., 1] * vw[:, 1, None] < ob
        keep = margin < self._keep_thr
        if sensed is not None:
            keep &= sensed[r]
        viol &= keep
        for j, i in enumerate(rows):
            k = keep[j]
            out[i] = [(a0, a1, bj) for (a0, a1), bj in zip(g[j][k].tolist(), ob[j][k].tolist(), strict=True)]
        return viol.any(axis=1).tolist()

    def _obstacle_rows_scalar(self, rows: list[int], pvr: list[tuple[float, float, float, float]],
                              obs: ObstacleSet, items: list[tuple[float, ...]], sr: list[list[bool]] | None,
                              out: dict[int, list[tuple[float, float, float]]]) -> list[bool] | None:
        """:meth:`_obstacle_rows` in Python floats (``pvr``, ``sr``: the rows' positions and
        world-frame velocities (:func:`_pos_vel`), and sensed masks); None, and nothing in
        ``out``, if a position is beyond :data:`SCALAR_COORD_M` (or NaN)."""
        for px, py, _, _ in pvr:
            if not (abs(px) <= SCALAR_COORD_M and abs(py) <= SCALAR_COORD_M):
                return None
        gam, d_safe = self.params.gamma_obstacle, self.params.d_safe_m
        thr, vo = self._keep_lists
        hits = []
        for j, i in enumerate(rows):
            px, py, vx, vy = pvr[j]
            kept: list[tuple[float, float, float]] = []
            hit = False
            for m, item in enumerate(items):
                if sr is not None and not sr[j][m]:
                    continue
                cl, gx, gy = clearance_gradient_at(item, px, py)
                margin = gam * (cl - d_safe)
                if not margin < thr[m]:
                    continue
                ob = gx * vo[m][0] + gy * vo[m][1] - margin
                kept.append((gx, gy, ob))
                hit = hit or gx * vx + gy * vy < ob
            out[i] = kept
            hits.append(hit)
        return hits

    def _screen_arrays(self, p: Array, trig: Array, u: Array, nb: Neighbors, obs: ObstacleSet,
                       sensed: np.ndarray | None, has_obs: bool) -> tuple[set[int], list[int]]:
        """The members whose pair constraints the law's command breaks, and those the
        obstacle screen leaves for the exact test (sorted), on arrays."""
        P = self.params
        n = self.n
        vw = _world_velocity(trig, u)
        need: set[int] = set()
        if nb.row.size:
            a, b = _pair_constraints(p[nb.row] - nb.p, nb.v, P.d_min_m * P.d_min_m, 0.5 * P.gamma)
            vi = vw[nb.row]
            hit = nb.row[a[:, 0] * vi[:, 0] + a[:, 1] * vi[:, 1] < b]
            if hit.size:
                need.update(hit.tolist())
        if not has_obs:
            return need, []
        orows = np.arange(n) if sensed is None else np.flatnonzero(sensed.any(axis=1))
        cl = obs.clearance(p[orows])
        w = vw[orows][:, None, :] - obs.velocity[None, :, :]
        reach = np.hypot(w[..., 0], w[..., 1]) * (1.0 + SCREEN_REL) + SCREEN_ABS
        near = P.gamma_obstacle * (cl - P.d_safe_m) < reach
        if sensed is not None:
            near &= sensed[orows]
        return need, orows[near.any(axis=1)].tolist()

    def _screen_scalar(self, p: Array, trig: Array, u: Array, nb: Neighbors, obs: ObstacleSet,
                       sensed: np.ndarray | None, has_obs: bool) -> tuple[set[int], list[int], _Lists]:
        """:meth:`_screen_arrays` in Python floats: the pairs with its arithmetic, the
        obstacles against a lower bound of their clearance (:func:`clearance_lower_bound`);
        and the inputs as lists, for the exact test and the QPs.

        A member the obstacle screen found far from every obstacle of the same (immutable)
        set at (fx, fy) with clearance lower bound c0 is not screened again while
        c0 - |p - (fx, fy)| (a lower bound of its clearance now: the clearance is
        1-Lipschitz) stays far against its speed plus the fastest obstacle's (which bounds
        the closing speed of every obstacle): the hex-straight members 10-30 m from the
        rect skip the lower bound for seconds. The margins (1e-9 m relative to the
        coordinates, as in the lower bound; SCREEN_REL and SCREEN_ABS on the speed, twice)
        are far above the rounding."""
        P = self.params
        n = self.n
        tl = trig.tolist()
        pv = _pos_vel(p.tolist(), tl, u.tolist())
        sl = None if sensed is None else sensed.tolist()
        lists = _Lists(pv, tl, sl, nb.row.tolist(), nb.p.T.tolist(), nb.v.T.tolist())
        need: set[int] = set()
        if lists.row:
            d2, g2 = P.d_min_m * P.d_min_m, 0.5 * P.gamma
            for i, qx, qy, wx, wy in zip(lists.row, *lists.q, *lists.w, strict=True):
                px, py, vx, vy = pv[i]
                dx, dy = px - qx, py - qy
                h = dx * dx + dy * dy - d2
                ax, ay = 2.0 * dx, 2.0 * dy
                if ax * vx + ay * vy < ax * wx + ay * wy - g2 * h:
                    need.add(i)
        if not has_obs:
            return need, [], lists
        gam, d_safe = P.gamma_obstacle, P.d_safe_m
        items = obs.screen_items
        if self._far_for is not obs:  # another obstacle set (a moving one: every tick)
            self._far_for, self._far = obs, [None] * n
            # the reach of every obstacle is below k1 |v| + k2 (m/s)
            vo_max = max(math.hypot(item[7], item[8]) for item in items)
            k1 = (1.0 + SCREEN_REL) * (1.0 + SCREEN_REL)
            self._far_k = (k1, vo_max * k1 + SCREEN_ABS * (2.0 + SCREEN_REL))
        far, (k1, k2) = self._far, self._far_k
        near: list[int] = []
        # the members not far by their certificate (px, py, c0: c0 less the margin of the
        # coordinates there; the clearance is 1-Lipschitz in p)
        todo = [i for i, ((px, py, vx, vy), cert) in enumerate(zip(pv, far, strict=True))
                if cert is None or not gam * (cert[2] - math.hypot(px - cert[0], py - cert[1]) * (1.0 + 2e-9)
                                              - d_safe) >= math.hypot(vx, vy) * k1 + k2]
        for i in todo:
            px, py, vx, vy = pv[i]
            c_low = math.inf
            for m, item in enumerate(items):
                c_lb = clearance_lower_bound(item, px, py)
                if c_lb < c_low or c_lb != c_lb:  # a NaN stays: no certificate
                    c_low = c_lb
                if sl is not None and not sl[i][m]:
                    continue
                wx, wy = vx - item[7], vy - item[8]
                reach = math.hypot(wx, wy) * (1.0 + SCREEN_REL) + SCREEN_ABS
                if gam * (c_lb - d_safe) < reach:
                    near.append(i)
                    far[i] = None
                    break
            else:  # the margin 1e-9 (1 + |px| + |py| + |fx| + |fy|) m, less its part in |p - f|
                far[i] = (px, py, c_low - 1e-9 * (1.0 + 2.0 * (abs(px) + abs(py)))) if c_low == c_low else None
        return need, near, lists

    def _solve(self, u_nom: Array, A: Array, b: Array, n_pairs: int = 0,
               ab: tuple[Any, list[float]] | None = None) -> tuple[tuple[float, float], int]:
        """min |x - u_nom|^2 s.t. A x >= b, lo <= x <= hi; the slack QP if infeasible.

        Deadlock (a UAV behind another on the line to its slot: the constraint only slows
        it, never sends it round): if a pair constraint binds, the QP is solved again with
        the law's command turned to the right of that pair's normal by the speed the first
        solve took away (the right-hand rule; both UAVs of a pair turn the same way, so
        they pass each other). ``ab``: A and b as lists, if the caller has them.

        Whether a pair binds is first judged in Python floats: where every pair's slack
        exceeds its bound by more than the rounding (ROUND_REL), none binds whichever
        numpy's A @ x would find the least; otherwise numpy's slack decides."""
        if ab is None:
            ab = (A.tolist(), b.tolist())
        x, st = self._qp(u_nom, A, b, ab=ab)
        if n_pairs and st == FILTERED and not _pairs_clear(ab, n_pairs, x):
            slack = (A[:n_pairs] @ np.array(x) - b[:n_pairs]).tolist()
            j = _argmin(slack)
            if slack[j] <= DEADLOCK_SLACK * max(1.0, abs(float(b[j]))):
                lost = float(np.hypot(x[0] - u_nom[0], x[1] - u_nom[1]))
                if lost > DEADLOCK_MPS:
                    nrm = A[j] / float(np.hypot(A[j, 0], A[j, 1]))
                    # the normal (pointing away from the neighbour, against the approach)
                    # turned counter-clockwise: the approach direction's right
                    tangent = np.array([-nrm[1], nrm[0]])
                    x, st = self._qp(u_nom + lost * tangent, A, b, count=False, ab=ab)
        return x, st

    def _constraints(self, A: Array) -> sparse.csc_matrix:
        """G = [-A; I; -I] (A x >= b and the box as G x <= h) in CSC form, written into a
        matrix kept per row count (its pattern: A dense, the box's two unit entries per
        column): scipy's conversion of a dense array costs more than the solve."""
        m = A.shape[0]
        g = self._g.get(m)
        if g is None:
            rows = np.arange(m)
            indices = np.concatenate([rows, [m, m + 2], rows, [m + 1, m + 3]])
            indptr = np.array([0, m + 2, 2 * m + 4])
            g = self._sparse.csc_matrix((np.zeros(2 * m + 4), indices, indptr), shape=(m + 4, 2))
            g.data[m:m + 2] = (1.0, -1.0)
            g.data[2 * m + 2:] = (1.0, -1.0)
            self._g[m] = g
        g.data[:m] = -A[:, 0]
        g.data[m + 2:2 * m + 2] = -A[:, 1]
        return g

    def _one_constraint(self, u_nom: Array, A: Array, b: Array, ab: tuple[Any, list[float]] | None = None
                        ) -> tuple[float, float] | None:
        """The QP's optimum when it is the projection of ``u_nom`` onto the half-plane of
        one violated constraint, ``u_nom + (b_j - a_j . u_nom) a_j / |a_j|^2`` (the closed
        form of a single-constraint CBF-QP): if that point meets every other constraint and
        the box, it is the optimum over their intersection too (the optimum of a larger set,
        and inside the smaller one); ``u_nom`` itself if it meets them all (the screen of
        :meth:`apply`, in world coordinates, can differ from this test in the last bit).
        None otherwise: Clarabel solves it. ``ab``: A and b as lists, if the caller has them;
        whether the point meets the other constraints is judged in Python floats where the
        rounding (ROUND_REL) cannot change it, by numpy's A @ x otherwise."""
        # numpy's A @ x (BLAS, with fused multiply-adds) is kept where it decides; the
        # rest in Python floats, with numpy's elementwise arithmetic
        viol = (b - A @ u_nom).tolist()
        u0, u1 = u_nom.tolist()
        (lo0, lo1), (hi0, hi1) = self.params.lo, self.params.hi
        for v in viol:
            if v > 0.0:
                break
        else:
            if lo0 <= u0 <= hi0 and lo1 <= u1 <= hi1:
                return u0, u1  # feasible: the optimum is the law's own
        rows = bl = None
        for j, vj in enumerate(viol):
            if not vj > 0.0:
                continue
            if rows is None:
                rows, bl = ab if ab is not None else (A.tolist(), b.tolist())
            a0, a1 = rows[j]
            aa = a0 * a0 + a1 * a1
            if aa <= 0.0:
                continue
            scale = vj / aa
            if not math.isfinite(scale):  # absurd inputs (a fuzzer's): Clarabel judges them
                continue
            x0, x1 = u0 + scale * a0, u1 + scale * a1
            if not (lo0 <= x0 <= hi0 and lo1 <= x1 <= hi1):
                continue
            meets = _meets(rows, bl, x0, x1)
            if meets is None:
                ax = (A @ np.array([x0, x1])).tolist()
                meets = all(r - bk >= -ONE_CONSTRAINT_TOL * (1.0 + abs(bk)) for r, bk in zip(ax, bl, strict=True))
            if meets:
                return x0, x1
        return None

    def _polish(self, u_nom: Array, A: Array, b: Array, x_ip: list[float]) -> np.ndarray:
        """The exact optimum from an interior-point answer ``x_ip``: the optimum of a QP in
        two variables is the projection of ``u_nom`` onto one binding line or the crossing
        of two, so the candidates formed from the lines ``x_ip`` nearly meets (within
        :data:`POLISH_NEAR`, relative) are enumerated and the closest feasible one is kept.
        It is the optimum whenever its binding lines are among those (every feasible
        candidate is at least as far from ``u_nom``). Where the objective is flat along a
        binding line (its optimum at a corner of the box), Clarabel's default tolerances
        leave it off by 1e-4; this makes it exact to rounding. ``x_ip`` clipped to the box
        if no candidate is feasible."""
        lo, hi = self.lo, self.hi
        rows = [(float(a0), float(a1), float(bj)) for (a0, a1), bj in zip(A.tolist(), b.tolist(), strict=True)]
        rows += [(1.0, 0.0, float(lo[0])), (0.0, 1.0, float(lo[1])),
                 (-1.0, 0.0, -float(hi[0])), (0.0, -1.0, -float(hi[1]))]
        x0, x1 = float(x_ip[0]), float(x_ip[1])
        near = [(a0, a1, bj) for a0, a1, bj in rows
                if a0 * x0 + a1 * x1 - bj <= POLISH_NEAR * (1.0 + abs(bj)) * (1.0 + math.hypot(a0, a1))]
        u0, u1 = float(u_nom[0]), float(u_nom[1])
        cands = []
        for j, (a0, a1, bj) in enumerate(near):
            aa = a0 * a0 + a1 * a1
            if aa > 0.0:
                t = (bj - a0 * u0 - a1 * u1) / aa
                cands.append((u0 + t * a0, u1 + t * a1))
            for c0, c1, bk in near[j + 1:]:
                det = a0 * c1 - a1 * c0
                if abs(det) > 1e-12 * (1.0 + aa) * (1.0 + c0 * c0 + c1 * c1):
                    cands.append(((bj * c1 - a1 * bk) / det, (a0 * bk - bj * c0) / det))
        best, best_d = None, math.inf
        for c in cands:
            if not all(math.isfinite(v) for v in c):
                continue
            if all(a0 * c[0] + a1 * c[1] - bj >= -ONE_CONSTRAINT_TOL * (1.0 + abs(bj)) for a0, a1, bj in rows):
                d = (c[0] - u0) ** 2 + (c[1] - u1) ** 2
                if d < best_d:
                    best, best_d = c, d
        return np.clip(np.array(best if best is not None else (x0, x1)), lo, hi)

    def _qp(self, u_nom: Array, A: Array, b: Array, count: bool = True,
            ab: tuple[Any, list[float]] | None = None) -> tuple[tuple[float, float], int]:
        if count:
            self.solves += 1
        x1 = self._one_constraint(u_nom, A, b, ab)
        if x1 is not None:
            return x1, FILTERED
        m = A.shape[0]
        h = np.concatenate([-b, self.hi, -self.lo])
        clarabel, sparse = self._clarabel, self._sparse
        r = clarabel.DefaultSolver(self._p2, -u_nom, self._constraints(A), h,
                                   [clarabel.NonnegativeConeT(m + 4)], self._settings).solve()
        if r.status == clarabel.SolverStatus.Solved:
            x = self._polish(u_nom, A, b, r.x)
            return (float(x[0]), float(x[1])), FILTERED
        # fallback: variables (x, sigma >= 0), A x + sigma >= b, weight SLACK_WEIGHT on sigma
        if count:
            self.fallbacks += 1
        Pm = sparse.diags(np.concatenate([[1.0, 1.0], np.full(m, SLACK_WEIGHT)])).tocsc()
        q = np.concatenate([-u_nom, np.zeros(m)])
        Im = np.eye(m)
        G = np.block([[-A, -Im], [np.zeros((m, 2)), -Im], [_EYE2, np.zeros((2, m))],
                      [-_EYE2, np.zeros((2, m))]])
        h = np.concatenate([-b, np.zeros(m), self.hi, -self.lo])
        r = clarabel.DefaultSolver(Pm, q, sparse.csc_matrix(G), h,
                                   [clarabel.NonnegativeConeT(2 * m + 4)], self._settings).solve()
        if r.status in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
            x = np.clip(np.array(r.x[:2]), self.lo, self.hi)
            return (float(x[0]), float(x[1])), FALLBACK
        x = np.clip(np.zeros(2), self.lo, self.hi)  # the solver failed: as slow as the box allows
        return (float(x[0]), float(x[1])), FALLBACK
