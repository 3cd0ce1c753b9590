"""What the avoidance mode needs of the sensed obstacles (Section 4.2, Eq 18-19):
``|y_obs|``, the lateral distance from each member's reference line to the nearest
obstacle point on its side inside its longitudinal window (docs/ALGORITHM.md §7).

Obstacles are circles, rotated rectangles and convex polygons
(:class:`swarm.core.obstacles.ObstacleSet`; a rectangle is a polygon of 4 corners, and the
polygon code is the rectangle code with any number of corners); their geometry is
gathered once per obstacle set (:class:`ObstacleGeometry`): a moving obstacle's set is a
new one each tick, and the mode sees its geometry at that tick (the paper's mode knows
no velocity: its future work). Above a
few (member, obstacle) pairs the extents are computed as whole arrays; below, in Python
floats with the same arithmetic operation by operation (so the same values), skipping
the pairs that cannot change a member's mode.
"""

from __future__ import annotations

import math

import numpy as np

from swarm.core.geometry import Array, as_selector
from swarm.core.obstacles import RECT, ObstacleSet

_INF = np.inf
# 0-d arrays: numpy combines them with arrays faster than Python floats
_ZERO = np.array(0.0)
_ONE = np.array(1.0)
_POS_INF = np.array(_INF)
_NEG_INF = np.array(-_INF)
# below this many (member, obstacle) pairs, obstacle geometry runs in Python floats
SCALAR_PAIRS = 64
_PRUNE_M = 1e-6  # margin of the exact skip test of the scalar obstacle path, m


def _circle_extent(cx0: Array, cy0: Array, r2: Array, origin: Array, c: Array, s: Array,
                   ns: Array, cs: Array, xl: Array, xh: Array) -> tuple[Array, Array]:
    """Lateral range (k, Mc) of circles (centres (cx0, cy0), radius^2) inside each
    member's strip [xl, xh]: the chord at the strip abscissa nearest the centre. The
    frame has x = (c, s) and y = (ns, cs): (-s, c), or (s, -c) for a mirrored y."""
    d0 = cx0 - origin[:, 0:1]
    d1 = cy0 - origin[:, 1:2]
    c1 = c[:, None]
    cx = c1 * d0 + s[:, None] * d1
    cy = ns[:, None] * d0 + cs[:, None] * d1
    xs = np.minimum(np.maximum(cx, xl[:, None]), xh[:, None])
    z = xs - cx
    h2 = r2 - z * z
    hit = h2 >= _ZERO
    h = np.sqrt(np.where(hit, h2, _ZERO))
    return np.where(hit, cy - h, _POS_INF), np.where(hit, cy + h, _NEG_INF)


def _rect_extent(ex: Array, ey: Array, origin: Array, c: Array, s: Array, ns: Array, cs: Array,
                 xlh: Array, nv: int = 4) -> tuple[Array, Array]:
    """Lateral range (k, Mr) of rects and convex polygons inside each member's strip
    ``xlh`` (2, k, 1) = [xl, xh]: over the corners inside the strip and the crossings of
    its two boundaries by the edges. ``ex``, ``ey`` (2, 1, nv Mr): x and y of each
    one's ``nv`` corners (row 0; a polygon with fewer repeats its last corner: a
    zero-length edge adds no new candidate) and of the next corner counter-clockwise (row
    1), so that an edge's two ends are whole (k, nv Mr) arrays."""
    d0 = ex - origin[:, 0:1]
    d1 = ey - origin[:, 1:2]
    vx = c[:, None] * d0 + s[:, None] * d1  # (2, k, 4 Mr)
    vy = ns[:, None] * d0 + cs[:, None] * d1
    x0, x1 = vx
    y0, y1 = vy
    dx = x1 - x0
    dy = y1 - y0
    nz = dx != _ZERO
    # candidates (3, k, 4 Mr): the corner (t = 0) if inside, the crossings of xl and xh
    t = np.zeros((3,) + x0.shape)
    ok = np.empty((3,) + x0.shape, dtype=bool)
    to_bound = xlh - x0  # (xl - x0, xh - x0): the corner is inside iff <= 0 and >= 0
    np.logical_and(to_bound[0] <= _ZERO, to_bound[1] >= _ZERO, out=ok[0])
    tc = t[1:]
    np.divide(to_bound, np.where(nz, dx, _ONE), out=tc)
    np.logical_and(nz & (tc >= _ZERO), tc <= _ONE, out=ok[1:])
    y = y0 + t * dy
    k = x0.shape[0]
    lo = np.where(ok, y, _POS_INF)
    hi = np.where(ok, y, _NEG_INF)
    lo = np.minimum(np.minimum(lo[0], lo[1]), lo[2]).reshape(k, -1, nv)
    hi = np.maximum(np.maximum(hi[0], hi[1]), hi[2]).reshape(k, -1, nv)
    return lo.min(axis=2), hi.max(axis=2)


class ObstacleGeometry:
    """What the agent needs of one :class:`ObstacleSet`, computed once per set."""

    def __init__(self, obs: ObstacleSet) -> None:
        self.m = obs.m
        circ, rect = np.flatnonzero(obs.kind == 0), np.flatnonzero(obs.kind != 0)
        self.circ, self.rect = as_selector(circ, obs.m), as_selector(rect, obs.m)
        self.n_circ, self.n_rect = circ.size, rect.size
        self.c_x, self.c_y = obs.center[circ, 0].copy(), obs.center[circ, 1].copy()
        self.c_r2 = obs.radius[circ] ** 2
        v = obs.vertices()[rect]  # (Mr, nv, 2): rects and polygons (nv = 4 for rects only)
        self.nv = int(v.shape[1])
        ends = np.stack([v, np.roll(v, -1, axis=1)])  # (2, Mr, nv, 2): corner, next corner
        self.r_x = ends[..., 0].reshape(2, 1, -1)
        self.r_y = ends[..., 1].reshape(2, 1, -1)
        bounds = obs.bound_radius()
        # for the scalar path: per obstacle (column, centre x, y, bounding radius, then
        # r^2 for a circle or the corners (x, y) with the first repeated for a polygon)
        self.items: list[tuple[int, float, float, float, float | list[tuple[float, float]]]] = []
        for j, m in enumerate(circ.tolist()):
            cx, cy = obs.center[m].tolist()
            self.items.append((m, cx, cy, float(obs.radius[m]), float(self.c_r2[j])))
        for j, m in enumerate(rect.tolist()):
            cx, cy = obs.center[m].tolist()
            if obs.kind[m] == RECT:
                corners = [tuple(q) for q in v[j, :4].tolist()]
                bound = math.hypot(*obs.half[m].tolist())
            else:
                corners = [tuple(q) for q in obs.outline(m).tolist()]
                bound = float(bounds[m])
            self.items.append((m, cx, cy, bound, corners + corners[:1]))



class Avoidance:
    """The obstacles a batch's members sense, and their ``|y_obs|`` (Section 4.2).

    ``side`` (n,): sign of each member's nominal lateral offset (0: never avoids);
    ``xl``, ``xh`` (n,): its longitudinal window in its reference frame, m;
    ``d_safe_m``, ``hysteresis_m``: Eq 18's safety distance and the margin to leave it."""

    def __init__(self, side: Array, xl: Array, xh: Array, d_safe_m: float,
                 hysteresis_m: float) -> None:
        self.n = side.size
        self.set_window(side, xl, xh)
        self.d_safe_m, self.hysteresis_m = float(d_safe_m), float(hysteresis_m)
        self.obstacles = ObstacleSet.empty()
        self.geom = ObstacleGeometry(self.obstacles)
        self.sensed = np.zeros((self.n, 0), dtype=bool)

    def set_window(self, side: Array, xl: Array, xh: Array) -> None:
        """Each member's side and longitudinal window (at start, and after re-parenting)."""
        self.side = side
        self.neg_side = -side
        self.xl, self.xh = xl, xh
        self.xlh = np.stack([xl, xh])[:, :, None]  # (2, n, 1) the window as [xl, xh]

    def on_obstacles(self, obstacles: ObstacleSet, sensed: np.ndarray | None = None) -> None:
        """Obstacles and which members sense each (n, M); None: every member senses all."""
        if obstacles is not self.obstacles:
            self.obstacles = obstacles
            self.geom = ObstacleGeometry(obstacles)
        self.sensed = (np.ones((self.n, obstacles.m), dtype=bool) if sensed is None else sensed)

    def y_obs(self, origin: Array, c: Array, s: Array, dy_base: Array,
              avoiding: np.ndarray) -> Array | None:
        """|y_obs| (Section 4.2): nearest obstacle point on each member's side inside its
        longitudinal window, in its reference frame (origin, heading cos ``c``, sin
        ``s``); +inf if none is sensed there. None if no member senses an obstacle."""
        g = self.geom
        if g.m == 0 or not np.count_nonzero(self.sensed):
            return None
        if self.n * g.m <= SCALAR_PAIRS:
            return self._y_obs_scalar(origin, c, s, dy_base, avoiding)
        # the reference frame with y mirrored for members on the right (side < 0): the
        # nearest point on the member's side is then the nearest with y > 0
        ns, cs = s * self.neg_side, c * self.side
        y_abs = None
        if g.n_circ:
            ylo, yhi = _circle_extent(g.c_x, g.c_y, g.c_r2, origin, c, s, ns, cs, self.xl, self.xh)
            y_abs = _nearest(ylo, yhi, self.sensed[:, g.circ])
        if g.n_rect:
            ylo, yhi = _rect_extent(g.r_x, g.r_y, origin, c, s, ns, cs, self.xlh, g.nv)
            y_r = _nearest(ylo, yhi, self.sensed[:, g.rect])
            y_abs = y_r if y_abs is None else np.minimum(y_abs, y_r)
        return y_abs

    def _y_obs_scalar(self, origin: Array, c: Array, s: Array, dy_base: Array,
                      avoiding: np.ndarray) -> Array:
        """:meth:`y_obs` for a few (member, obstacle) pairs, in Python floats.

        Same arithmetic as :func:`_circle_extent` and :func:`_rect_extent`, operation by
        operation, so the same values; and a pair is skipped (+inf) when its obstacle's
        bounding circle shows it cannot change the member's mode: it misses the window,
        lies on the other side, or lies beyond |dy_base| + d_safe + hysteresis, the
        farthest y_obs that can trigger Eq 18 (then y_obs is not used either). The
        margin _PRUNE_M is far above the rounding of these coordinates."""
        out = [_INF] * self.n
        d_safe, hyst = self.d_safe_m, self.hysteresis_m
        sensed = self.sensed.tolist()
        rows = zip(range(self.n), origin.tolist(), c.tolist(), s.tolist(), self.side.tolist(),
                   self.neg_side.tolist(), self.xl.tolist(), self.xh.tolist(), dy_base.tolist(),
                   avoiding.tolist(), strict=True)
        for i, (ox, oy), ci, si, side, neg_side, xl, xh, dyb, was in rows:
            if side == 0.0:  # never avoids (Eq 18 needs a side)
                continue
            ns, cs = si * neg_side, ci * side  # y mirrored on the right, as in the arrays
            thr = abs(dyb) + d_safe + (hyst if was else 0.0)
            best = _INF
            for m, gx, gy, bound, shape in self.geom.items:
                if not sensed[i][m]:
                    continue
                d0, d1 = gx - ox, gy - oy
                px, py = ci * d0 + si * d1, ns * d0 + cs * d1
                reach = bound + _PRUNE_M
                if (px + reach < xl or px - reach > xh or py + reach < 0.0
                        or py - reach > thr):
                    continue
                if isinstance(shape, float):  # circle: shape = r^2, (px, py) its centre
                    xs = min(max(px, xl), xh)
                    z = xs - px
                    h2 = shape - z * z
                    if h2 < 0.0:
                        continue
                    h = math.sqrt(h2)
                    lo, hi = py - h, py + h
                else:
                    lo, hi = _rect_extent_scalar(shape, ox, oy, ci, si, ns, cs, xl, xh)
                if hi > 0.0:
                    best = min(best, lo if lo > 0.0 else 0.0)
            out[i] = best
        return np.array(out)


def _rect_extent_scalar(corners: list[tuple[float, float]], ox: float, oy: float, c: float,
                        s: float, ns: float, cs: float, xl: float, xh: float
                        ) -> tuple[float, float]:
    """One member and one rect or polygon of :func:`_rect_extent` (corners with the first
    repeated)."""
    lo, hi = _INF, -_INF
    x0 = y0 = 0.0
    for j, (x, y) in enumerate(corners):
        x1, y1 = c * (x - ox) + s * (y - oy), ns * (x - ox) + cs * (y - oy)
        if j:  # the edge from corner j - 1 to corner j
            dx, dy = x1 - x0, y1 - y0
            to_l, to_h = xl - x0, xh - x0
            if to_l <= 0.0 and to_h >= 0.0:  # corner j - 1 inside the strip
                v = y0 + 0.0 * dy
                lo, hi = min(lo, v), max(hi, v)
            if dx != 0.0:  # crossings of xl and xh
                t = to_l / dx
                if 0.0 <= t <= 1.0:
                    v = y0 + t * dy
                    lo, hi = min(lo, v), max(hi, v)
                t = to_h / dx
                if 0.0 <= t <= 1.0:
                    v = y0 + t * dy
                    lo, hi = min(lo, v), max(hi, v)
        x0, y0 = x1, y1
    return lo, hi


def _nearest(ylo: Array, yhi: Array, sensed: np.ndarray) -> Array:
    """Distance (k,) from the reference line to the nearest sensed obstacle point with
    y > 0: ``max(ylo, 0)`` where the obstacle reaches y > 0, +inf if none does."""
    val = np.where((yhi > _ZERO) & sensed, np.maximum(ylo, _ZERO), _POS_INF)
    return val[:, 0] if val.shape[1] == 1 else val.min(axis=1)
