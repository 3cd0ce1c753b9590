"""Obstacles: circles, rotated rectangles and convex polygons, static or moving, with
signed clearance and sensing.

Signed clearance is the distance from a point to the obstacle surface,
negative inside. An :class:`ObstacleSet` is immutable and array-based so that
N x M clearances are one vectorized call; it is the obstacles at one instant, with
their velocity then (``velocity``, zeros for static ones). An
:class:`ObstacleMotion` is how they move (beyond the paper, its future work: a
constant velocity or a piecewise-linear path per obstacle) and gives the set at any
time (:meth:`ObstacleMotion.at`); the world and every agent call the same code with
the same ``t_k``, so they see the same geometry bit for bit.

Dict form (scenario files and the wire), one per obstacle::

    {"shape": "circle", "center": [x, y], "radius_m": r}
    {"shape": "rect", "center": [x, y], "size": [w, h], "angle_rad": a}
    {"shape": "polygon", "center": [x, y], "vertices": [[x, y], ...], "angle_rad": a}

with, for a moving one, ``"velocity_mps": [vx, vy]`` or ``"path": [[t_s, x, y], ...]``.
A polygon's vertices are relative to its centre and rotated by ``angle_rad`` (with the
defaults, centre at the origin and no rotation, they are world coordinates); it must be
convex and simple (:func:`polygon_problem`) and is stored counter-clockwise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from swarm.core.geometry import Array

_ZERO = np.array(0.0)  # numpy mixes 0-d arrays with arrays faster than Python floats
_ONE = np.array(1.0)
CIRCLE, RECT, POLYGON = 0, 1, 2
# beyond this (m), a point's or an obstacle's coordinates leave clearance_gradient_at (Python
# floats) for the arrays: below it no term overflows, so none is NaN, where Python's min and
# max would order differently from numpy's
SCALAR_COORD_M = 1e12
SHAPES = ("circle", "rect", "polygon")
MAX_VERTICES = 64  # a polygon has at most this many vertices (config and wire)
MAX_PATH_POINTS = 1024  # a path has at most this many points (config and wire)


@dataclass(frozen=True)
class ObstacleSet:
    """M obstacles at one instant. ``kind[m]`` 0 = circle, 1 = rect, 2 = polygon;
    ``ids[m]`` their index in the scenario; ``velocity[m]`` their velocity now, m/s."""

    kind: np.ndarray  # (M,) int
    center: Array  # (M, 2) m
    radius: Array  # (M,) m (circles; 0 for the others)
    half: Array  # (M, 2) m half sizes (rects; 0 for the others)
    angle: Array  # (M,) rad (rects and polygons)
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    velocity: Array = field(default=None)  # type: ignore[assignment]  # (M, 2) m/s; None: zeros
    poly: Array = field(default=None)  # type: ignore[assignment]  # (M, V, 2) polygon vertices, m
    n_vert: np.ndarray = field(default=None)  # type: ignore[assignment]  # (M,) polygon vertex counts

    def __post_init__(self) -> None:
        m = int(self.kind.shape[0])
        if self.velocity is None:
            object.__setattr__(self, "velocity", np.zeros((m, 2)))
        if self.poly is None:
            object.__setattr__(self, "poly", np.zeros((m, 0, 2)))
        if self.n_vert is None:
            object.__setattr__(self, "n_vert", np.zeros(m, dtype=int))

    @property
    def m(self) -> int:
        return int(self.kind.shape[0])

    @staticmethod
    def empty() -> ObstacleSet:
        return ObstacleSet(np.zeros(0, int), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)),
                           np.zeros(0), np.zeros(0, int))

    @staticmethod
    def from_dicts(items: Sequence[dict[str, Any]], ids: Sequence[int] | None = None) -> ObstacleSet:
        """From dicts (config or wire form, module docstring): the obstacles at t = 0."""
        return ObstacleMotion.from_dicts(items, ids).at(0.0)

    def to_dicts(self) -> list[dict[str, Any]]:
        """The obstacles now, without their motion (a polygon's vertices relative to its
        centre, unrotated)."""
        out: list[dict[str, Any]] = []
        for m in range(self.m):
            c = [float(self.center[m, 0]), float(self.center[m, 1])]
            if self.kind[m] == CIRCLE:
                out.append({"shape": "circle", "center": c, "radius_m": float(self.radius[m])})
            elif self.kind[m] == RECT:
                out.append({"shape": "rect", "center": c,
                            "size": [float(2 * self.half[m, 0]), float(2 * self.half[m, 1])],
                            "angle_rad": float(self.angle[m])})
            else:
                rel = self.outline(m) - self.center[m]
                out.append({"shape": "polygon", "center": c, "vertices": rel.tolist(),
                            "angle_rad": 0.0})
        return out

    def vertices(self) -> Array:
        """Corners (M, V, 2) of rects and polygons, counter-clockwise, each padded to V (the
        most any has, at least 4) by repeating its last corner; circles get their centre
        V times."""
        sx = np.array([1.0, -1.0, -1.0, 1.0])
        sy = np.array([1.0, 1.0, -1.0, -1.0])
        lx = self.half[:, None, 0] * sx
        ly = self.half[:, None, 1] * sy
        c, s = np.cos(self.angle)[:, None], np.sin(self.angle)[:, None]
        out = np.stack([self.center[:, None, 0] + c * lx - s * ly,
                        self.center[:, None, 1] + s * lx + c * ly], -1)
        v = self.poly.shape[1]
        if v <= 4 and not np.any(self.kind == POLYGON):
            return out
        vmax = max(4, v)
        out = np.concatenate([out, np.repeat(out[:, 3:4], vmax - 4, axis=1)], axis=1)
        for m in np.flatnonzero(self.kind == POLYGON).tolist():
            out[m] = _pad(self.poly[m, : self.n_vert[m]], vmax)
        return out

    def outline(self, m: int) -> Array:
        """The corners (V, 2) of obstacle ``m`` (a rect or polygon), counter-clockwise."""
        if self.kind[m] == POLYGON:
            return self.poly[m, : int(self.n_vert[m])].copy()
        return self.vertices()[m, :4]

    def bound_radius(self) -> Array:
        """Radius (M,) of each obstacle's bounding circle about its centre, m."""
        out = np.maximum(self.radius, np.hypot(self.half[:, 0], self.half[:, 1]))
        for m in np.flatnonzero(self.kind == POLYGON).tolist():
            d = self.poly[m, : self.n_vert[m]] - self.center[m]
            out[m] = float(np.hypot(d[:, 0], d[:, 1]).max())
        return out

    def clearance(self, p: Array) -> Array:
        """Signed clearance (N, M) of points p (N, 2) to each obstacle surface, m."""
        g = self._shapes
        if g.all_circles:
            return self._circle_clearance(p, g)
        if g.all_rects:
            return self._rect_clearance(p, g)
        out = np.empty((p.shape[0], self.m))
        if g.circ.size:
            out[:, g.circ] = self._circle_clearance(p, g)
        if g.rect.size:
            out[:, g.rect] = self._rect_clearance(p, g)
        if g.poly.size:
            out[:, g.poly] = self._poly_clearance(p, g)
        return out

    def clearance_gradient(self, p: Array) -> tuple[Array, Array]:
        """:meth:`clearance` (N, M) of points p (N, 2) and its gradient (N, M, 2) in closed
        form: the unit vector from the nearest surface point to p (outside), the outward
        normal of the nearest side (inside), so every component is at most 1 in magnitude.
        Where the clearance has a kink (a point equidistant from two sides inside a rect,
        the centre of a circle) the gradient is one of the one-sided ones."""
        g = self._shapes
        if g.all_circles:
            return self._circle_gradient(p, g)
        if g.all_rects:
            return self._rect_gradient(p, g)
        cl = np.empty((p.shape[0], self.m))
        gr = np.empty((p.shape[0], self.m, 2))
        for cols, fn in ((g.circ, self._circle_gradient), (g.rect, self._rect_gradient),
                         (g.poly, self._poly_gradient)):
            if cols.size:
                cl[:, cols], gr[:, cols] = fn(p, g)
        return cl, gr

    @cached_property
    def screen_items(self) -> list[tuple[int, float, float, float, float, float, float, float, float]]:
        """Per obstacle, what :func:`clearance_lower_bound` needs, in Python floats: (kind,
        centre x, y, cos and sin of the angle, then radius and 0 for a circle, half sizes
        for a rect, bounding radius and 0 for a polygon, then velocity x, y)."""
        out = []
        bound = self.bound_radius()
        for m in range(self.m):
            k = int(self.kind[m])
            a, b = ((float(self.radius[m]), 0.0) if k == CIRCLE else
                    (float(self.half[m, 0]), float(self.half[m, 1])) if k == RECT else
                    (float(bound[m]), 0.0))
            out.append((k, float(self.center[m, 0]), float(self.center[m, 1]),
                        math.cos(float(self.angle[m])), math.sin(float(self.angle[m])), a, b,
                        float(self.velocity[m, 0]), float(self.velocity[m, 1])))
        return out

    @cached_property
    def gradient_items(self) -> list[tuple[float, ...]] | None:
        """Per obstacle, what :func:`clearance_gradient_at` needs, in Python floats taken
        from the arrays :meth:`clearance_gradient` computes with (so the same bits): (kind,
        centre x, y, radius) for a circle, (kind, centre x, y, half sizes, then the cos,
        sin and -sin of the angle) for a rect. None if there is a polygon (its edges stay
        on arrays) or a number beyond :data:`SCALAR_COORD_M`."""
        g = self._shapes
        if g.poly.size:
            return None
        out: list[tuple[float, ...]] = [()] * self.m
        for k, m in enumerate(g.circ.tolist()):
            out[m] = (float(CIRCLE), *g.c_center[k].tolist(), float(g.c_radius[k]))
        for k, m in enumerate(g.rect.tolist()):
            (c, ms), (s, _) = g.r_ax[k].tolist(), g.r_ay[k].tolist()
            out[m] = (float(RECT), *g.r_center[k].tolist(), *g.r_half[k].tolist(), c, s, ms)
        if not all(abs(v) <= SCALAR_COORD_M for item in out for v in item):
            return None
        return out

    @cached_property
    def _shapes(self) -> _Shapes:
        return _Shapes(self)

    # each shape's clearance is computed once, in ``_<shape>_parts``; its gradient builds
    # on the same intermediate arrays (so the two agree bit for bit)
    @staticmethod
    def _circle_parts(p: Array, g: _Shapes) -> tuple[Array, Array]:
        """Offsets (N, Mc, 2) from the centres and their lengths (N, Mc)."""
        d = p[:, None, :] - g.c_center[None, :, :]
        return d, np.hypot(d[..., 0], d[..., 1])

    @staticmethod
    def _circle_clearance(p: Array, g: _Shapes) -> Array:
        return ObstacleSet._circle_parts(p, g)[1] - g.c_radius

    @staticmethod
    def _rect_parts(p: Array, g: _Shapes) -> tuple[Array, Array, Array, Array, Array]:
        """Box-frame coordinates (lx, ly) = (c dx + s dy, -s dx + c dy) (N, Mr, 2), x and y in
        one call; their excess over the half sizes; its positive part and that part's
        length (the distance outside); the clearance."""
        d = p[:, None, :] - g.r_center[None, :, :]
        loc = d[..., 0:1] * g.r_ax + d[..., 1:2] * g.r_ay
        lxy = np.abs(loc) - g.r_half
        out_xy = np.maximum(lxy, _ZERO)
        outside = np.hypot(out_xy[..., 0], out_xy[..., 1])
        return loc, lxy, out_xy, outside, outside + np.minimum(np.maximum(lxy[..., 0], lxy[..., 1]), _ZERO)

    @staticmethod
    def _rect_clearance(p: Array, g: _Shapes) -> Array:
        return ObstacleSet._rect_parts(p, g)[4]

    @staticmethod
    def _poly_parts(p: Array, g: _Shapes) -> tuple[Array, Array, Array, Array, Array, Array]:
        """Beyond the paper: offsets (dx, dy) (N, Mp, V) from each edge's start, the vector
        (rx, ry) from the edge's nearest point, its length, and whether the point is left of
        every edge of the counter-clockwise polygon (inside)."""
        dx = p[:, 0, None, None] - g.p_x0
        dy = p[:, 1, None, None] - g.p_y0
        t = np.minimum(np.maximum((dx * g.p_ex + dy * g.p_ey) * g.p_inv, _ZERO), 1.0)
        rx, ry = dx - t * g.p_ex, dy - t * g.p_ey
        inside = ((g.p_ex * dy - g.p_ey * dx) >= _ZERO).all(axis=2)
        return dx, dy, rx, ry, np.hypot(rx, ry), inside

    @staticmethod
    def _poly_clearance(p: Array, g: _Shapes) -> Array:
        # the distance to the nearest edge (a segment), negative inside
        *_, dist_e, inside = ObstacleSet._poly_parts(p, g)
        dist = dist_e.min(axis=2)
        return np.where(inside, -dist, dist)

    @staticmethod
    def _circle_gradient(p: Array, g: _Shapes) -> tuple[Array, Array]:
        d, r = ObstacleSet._circle_parts(p, g)
        at = r == _ZERO  # the centre: any direction is the gradient; +x
        grad = d / np.where(at, _ONE, r)[..., None]
        if at.any():
            grad[at] = (1.0, 0.0)
        return r - g.c_radius, grad

    @staticmethod
    def _rect_gradient(p: Array, g: _Shapes) -> tuple[Array, Array]:
        loc, lxy, out_xy, outside, cl = ObstacleSet._rect_parts(p, g)
        # outside: the unit vector from the nearest boundary point; inside: the normal of
        # the nearest side (x if tied); its sign is the side's
        is_out = outside > _ZERO
        x_side = lxy[..., 0] >= lxy[..., 1]
        gl = np.where(is_out[..., None], out_xy / np.where(is_out, outside, _ONE)[..., None],
                      np.stack([x_side, ~x_side], -1))
        gl = np.copysign(gl, loc)
        # back to the world frame: the transpose of (r_ax, r_ay)
        grad = gl[..., 0:1] * g.r_wx + gl[..., 1:2] * g.r_wy
        return cl, grad

    @staticmethod
    def _poly_gradient(p: Array, g: _Shapes) -> tuple[Array, Array]:
        dx, _, rx, ry, dist_e, inside = ObstacleSet._poly_parts(p, g)
        k = dist_e.argmin(axis=2)[..., None]  # the nearest edge
        dist = np.take_along_axis(dist_e, k, 2)[..., 0]
        sign = np.where(inside, -_ONE, _ONE)
        on = dist == _ZERO  # on the boundary: the nearest edge's outward normal
        inv = sign / np.where(on, _ONE, dist)
        grad = np.stack([np.take_along_axis(rx, k, 2)[..., 0] * inv,
                         np.take_along_axis(ry, k, 2)[..., 0] * inv], -1)
        if on.any():
            ex = np.take_along_axis(np.broadcast_to(g.p_ex, dx.shape), k, 2)[..., 0]
            ey = np.take_along_axis(np.broadcast_to(g.p_ey, dx.shape), k, 2)[..., 0]
            le = np.hypot(ex, ey)
            grad[on] = np.stack([ey, -ex], -1)[on] / np.where(le > _ZERO, le, _ONE)[on][:, None]
        return np.where(inside, -dist, dist), grad


def clearance_lower_bound(item: tuple[int, float, float, float, float, float, float, float, float],
                          px: float, py: float) -> float:
    """A lower bound of the clearance of point (px, py) to one obstacle
    (:attr:`ObstacleSet.screen_items`), cheap in Python floats: exact for a circle, the
    larger of the two box-frame excesses for a rect (the clearance outside is their
    hypotenuse, inside their maximum), centre distance less the bounding radius for a
    polygon; less a margin far above the rounding of these terms."""
    kind, cx, cy, c, s, a, b = item[:7]
    dx, dy = px - cx, py - cy
    margin = 1e-9 * (1.0 + abs(dx) + abs(dy) + a + b)
    if kind == RECT:
        return max(abs(c * dx + s * dy) - a, abs(c * dy - s * dx) - b) - margin
    return math.hypot(dx, dy) - a - margin


def clearance_gradient_at(item: tuple[float, ...], px: float, py: float) -> tuple[float, float, float]:
    """:meth:`ObstacleSet.clearance_gradient` of one point (px, py) and one circle or rect
    (:attr:`ObstacleSet.gradient_items`) in Python floats: (clearance, gradient x, y), bit
    for bit the arrays' (the same operations in the same order; the hypotenuse is numpy's,
    which differs from ``math.hypot`` in the last bit). For |px|, |py| up to
    :data:`SCALAR_COORD_M`."""
    dx, dy = px - item[1], py - item[2]
    if item[0] == CIRCLE:
        r = float(np.hypot(dx, dy))
        if r == 0.0:  # the centre: any direction is the gradient; +x
            return r - item[3], 1.0, 0.0
        return r - item[3], dx / r, dy / r
    _, _, _, hx, hy, c, s, ms = item
    lx, ly = dx * c + dy * s, dx * ms + dy * c  # box-frame coordinates
    ex, ey = abs(lx) - hx, abs(ly) - hy
    ox, oy = max(ex, 0.0), max(ey, 0.0)
    outside = float(np.hypot(ox, oy))
    cl = outside + min(max(ex, ey), 0.0)
    if outside > 0.0:  # the unit vector from the nearest boundary point
        gx, gy = ox / outside, oy / outside
    else:  # inside: the normal of the nearest side (x if tied)
        gx, gy = (1.0, 0.0) if ex >= ey else (0.0, 1.0)
    gx, gy = math.copysign(gx, lx), math.copysign(gy, ly)
    return cl, gx * c + gy * ms, gx * s + gy * c


def _pad(v: Array, n: int) -> Array:
    """``v`` (V, 2) padded to n rows by repeating its last row."""
    return v if v.shape[0] == n else np.concatenate([v, np.repeat(v[-1:], n - v.shape[0], 0)])


class _Shapes:
    """An obstacle set split by kind, with what the clearance needs precomputed."""

    def __init__(self, obs: ObstacleSet) -> None:
        circ = np.flatnonzero(obs.kind == CIRCLE)
        rect = np.flatnonzero(obs.kind == RECT)
        poly = np.flatnonzero(obs.kind == POLYGON)
        self.all_circles = rect.size == 0 and poly.size == 0
        self.all_rects = circ.size == 0 and poly.size == 0
        self.circ, self.rect, self.poly = circ, rect, poly
        self.c_center, self.c_radius = obs.center[circ], obs.radius[circ]
        c, s = np.cos(obs.angle[rect]), np.sin(obs.angle[rect])
        self.r_center, self.r_half = obs.center[rect], obs.half[rect]
        self.r_ax = np.stack([c, -s], -1)  # coefficients of dx in (lx, ly)
        self.r_ay = np.stack([s, c], -1)  # coefficients of dy
        self.r_wx = np.stack([c, s], -1)  # world-frame (x, y) of the box's x axis
        self.r_wy = np.stack([-s, c], -1)  # and of its y axis
        if poly.size:
            v0 = obs.vertices()[poly]  # (Mp, V, 2), padded: zero-length edges change nothing
            e = np.roll(v0, -1, axis=1) - v0
            ee = e[..., 0] ** 2 + e[..., 1] ** 2
            self.p_x0, self.p_y0 = v0[..., 0], v0[..., 1]
            self.p_ex, self.p_ey = e[..., 0], e[..., 1]
            self.p_inv = np.where(ee > 0.0, 1.0 / np.where(ee > 0.0, ee, 1.0), 0.0)


# ------------------------------------------------------------------ polygons
def polygon_problem(vertices: Sequence[Sequence[float]], *, name_cause: bool = True) -> str | None:
    """Why ``vertices`` [[x, y], ...] is not a convex simple polygon (None if it is):
    fewer than 3 or more than :data:`MAX_VERTICES`, a repeated vertex, three vertices on
    a line, two edges that cross (self-intersecting) or a turn the other way (not
    convex). Either orientation is accepted. The check is O(V): every turn the same way
    and one turn in all; only a polygon that fails it is searched, O(V^2), for crossing
    edges to name the cause (not with ``name_cause=False``: a receiver's decoder)."""
    n = len(vertices)
    if n < 3:
        return f"a polygon needs at least 3 vertices, got {n}"
    if n > MAX_VERTICES:
        return f"at most {MAX_VERTICES} vertices, got {n}"
    v = [(float(p[0]), float(p[1])) for p in vertices]
    for i in range(n):
        if v[i] == v[(i + 1) % n]:
            return f"vertices {i} and {(i + 1) % n} are the same point"
    turns = [_cross(v[i - 1], v[i], v[(i + 1) % n]) for i in range(n)]
    for i, c in enumerate(turns):
        if c == 0.0:
            return f"vertices {(i - 1) % n}, {i} and {(i + 1) % n} are on one line"
    sign = 1.0 if turns[0] > 0.0 else -1.0
    total = sum(_turn(v[i - 1], v[i], v[(i + 1) % n]) for i in range(n))
    if all(c * sign > 0.0 for c in turns) and abs(total) < 3.0 * math.pi:  # once round: 2 pi
        return None
    if not name_cause:
        return "not a convex simple polygon"
    for i in range(n):
        for j in range(i + 2, n):
            if i == 0 and j == n - 1:
                continue  # adjacent through the closing edge
            if _segments_cross(v[i], v[(i + 1) % n], v[j], v[(j + 1) % n]):
                return f"self-intersecting (edges {i} and {j} cross)"
    sign = 1.0 if sum(1 for c in turns if c > 0) * 2 >= n else -1.0
    bad = next(i for i, c in enumerate(turns) if c * sign < 0.0)
    return f"not convex (it turns the other way at vertex {bad})"


def _turn(a: tuple[float, float], b: tuple[float, float], c: tuple[float, float]) -> float:
    """The signed angle from edge ab to edge bc, rad."""
    return math.atan2(_cross(a, b, c), (b[0] - a[0]) * (c[0] - b[0]) + (b[1] - a[1]) * (c[1] - b[1]))


def counter_clockwise(vertices: Sequence[Sequence[float]]) -> list[list[float]]:
    """``vertices`` as floats, counter-clockwise (reversed if they were clockwise)."""
    v = [[float(p[0]), float(p[1])] for p in vertices]
    area2 = sum(v[i - 1][0] * v[i][1] - v[i][0] * v[i - 1][1] for i in range(len(v)))
    return v if area2 >= 0.0 else v[::-1]


def _cross(a: tuple[float, float], b: tuple[float, float], c: tuple[float, float]) -> float:
    return (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])


def _segments_cross(a: tuple[float, float], b: tuple[float, float], c: tuple[float, float],
                    d: tuple[float, float]) -> bool:
    """Whether segments ab and cd share a point (touching counts)."""
    def orient(p: tuple[float, float], q: tuple[float, float], r: tuple[float, float]) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    def on(p: tuple[float, float], q: tuple[float, float], r: tuple[float, float]) -> bool:
        return min(p[0], q[0]) <= r[0] <= max(p[0], q[0]) and min(p[1], q[1]) <= r[1] <= max(p[1], q[1])

    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    if ((o1 > 0) != (o2 > 0) and o1 != 0 and o2 != 0) and ((o3 > 0) != (o4 > 0) and o3 != 0 and o4 != 0):
        return True
    return ((o1 == 0 and on(a, b, c)) or (o2 == 0 and on(a, b, d)) or (o3 == 0 and on(c, d, a))
            or (o4 == 0 and on(c, d, b)))


# ------------------------------------------------------------------ paths
MAX_OBSTACLE_SPEED_MPS = 1000.0  # faster is no obstacle a UAV can see coming: refused


def velocity_problem(v: Sequence[float]) -> str | None:
    """Why ``[vx, vy]`` is not an obstacle's velocity (None if it is): faster than
    :data:`MAX_OBSTACLE_SPEED_MPS`."""
    speed = math.hypot(float(v[0]), float(v[1]))
    if not speed <= MAX_OBSTACLE_SPEED_MPS:
        return f"at most {MAX_OBSTACLE_SPEED_MPS:g} m/s, got {speed:.6g}"
    return None


def path_problem(path: Sequence[Sequence[float]]) -> str | None:
    """Why ``path`` [[t_s, x, y], ...] is not a valid path (None if it is): fewer than 2
    or more than :data:`MAX_PATH_POINTS` points, a negative or non-increasing time, a
    segment faster than :data:`MAX_OBSTACLE_SPEED_MPS`."""
    n = len(path)
    if n < 2:
        return f"a path needs at least 2 points [t_s, x, y], got {n}"
    if n > MAX_PATH_POINTS:
        return f"at most {MAX_PATH_POINTS} points, got {n}"
    if path[0][0] < 0.0:
        return f"times must be >= 0, got {path[0][0]!r} at point 0"
    for i in range(1, n):
        if not path[i][0] > path[i - 1][0]:
            return f"times must increase, point {i} has t = {path[i][0]!r} after {path[i - 1][0]!r}"
        dt = path[i][0] - path[i - 1][0]
        step = math.hypot(path[i][1] - path[i - 1][1], path[i][2] - path[i - 1][2])
        if not step <= MAX_OBSTACLE_SPEED_MPS * dt:
            return (f"segment {i - 1}-{i} is faster than {MAX_OBSTACLE_SPEED_MPS:g} m/s "
                    f"({step:.6g} m in {dt:.6g} s)")
    return None


def path_at(path: Sequence[Sequence[float]], t: float) -> tuple[float, float, float, float]:
    """Position and velocity ``(x, y, vx, vy)`` at ``t`` on a piecewise-linear path of
    ``[t_s, x, y]`` points: held at its first point before it starts and at its last after
    it ends (velocity 0 there); a segment holds from its start (included) to its end."""
    if t < path[0][0]:
        return float(path[0][1]), float(path[0][2]), 0.0, 0.0
    if t >= path[-1][0]:
        return float(path[-1][1]), float(path[-1][2]), 0.0, 0.0
    lo, hi = 0, len(path) - 1  # path[lo][0] <= t < path[hi][0]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if path[mid][0] <= t:
            lo = mid
        else:
            hi = mid
    t0, x0, y0 = path[lo]
    t1, x1, y1 = path[hi]
    span = t1 - t0
    a = (t - t0) / span
    return x0 + a * (x1 - x0), y0 + a * (y1 - y0), (x1 - x0) / span, (y1 - y0) / span


# ------------------------------------------------------------------ motion
@dataclass(frozen=True)
class ObstacleMotion:
    """How M obstacles move (beyond the paper): each is static, at a constant velocity
    from its centre at t = 0, or along a piecewise-linear path of its centre
    (:func:`path_at`). :meth:`at` gives the :class:`ObstacleSet` at a time; for a set
    with no moving obstacle it is always :attr:`rest`, the same object."""

    items: tuple[dict[str, Any], ...]  # the normalised dict form (module docstring)
    rest: ObstacleSet  # the obstacles at t = 0
    ids: np.ndarray
    velocity: Array  # (M, 2) m/s (zeros for static and path obstacles)
    paths: tuple[tuple[tuple[float, float, float], ...] | None, ...]
    local: Array  # (M, V, 2) polygon vertices relative to the centre, rotated, m

    @property
    def m(self) -> int:
        return len(self.items)

    @cached_property
    def moving(self) -> bool:
        return any(p is not None for p in self.paths) or bool(np.any(self.velocity != 0.0))

    @staticmethod
    def from_dicts(items: Sequence[dict[str, Any]], ids: Sequence[int] | None = None) -> ObstacleMotion:
        """From dicts in config or wire form (module docstring), already validated."""
        norm = tuple(normalise(o) for o in items)
        idarr = np.arange(len(norm)) if ids is None else np.asarray(ids, dtype=int).reshape(-1)
        m = len(norm)
        if not m:
            e = ObstacleSet.empty()
            return ObstacleMotion((), e, idarr, np.zeros((0, 2)), (), np.zeros((0, 0, 2)))
        kind = np.array([SHAPES.index(o["shape"]) for o in norm], dtype=int)
        center = np.array([o["center"] for o in norm], dtype=float).reshape(-1, 2)
        radius = np.array([o["radius_m"] if o["shape"] == "circle" else 0.0 for o in norm])
        half = np.array([[0.5 * o["size"][0], 0.5 * o["size"][1]] if o["shape"] == "rect" else [0.0, 0.0]
                         for o in norm], dtype=float)
        angle = np.array([o["angle_rad"] if o["shape"] != "circle" else 0.0 for o in norm])
        velocity = np.array([o.get("velocity_mps", [0.0, 0.0]) for o in norm], dtype=float)
        paths = tuple(tuple((float(p[0]), float(p[1]), float(p[2])) for p in o["path"])
                      if o.get("path") else None for o in norm)
        nv = np.array([len(o["vertices"]) if o["shape"] == "polygon" else 0 for o in norm], dtype=int)
        vmax = int(nv.max())
        local = np.zeros((m, vmax, 2))
        for j, o in enumerate(norm):
            if o["shape"] == "polygon":
                c, s = math.cos(o["angle_rad"]), math.sin(o["angle_rad"])
                rot = [[c * x - s * y, s * x + c * y] for x, y in o["vertices"]]
                local[j] = _pad(np.array(rot, dtype=float), vmax)
        for j, p in enumerate(paths):  # a path's centre at t = 0
            if p is not None:
                center[j, 0], center[j, 1] = path_at(p, 0.0)[:2]
        poly = center[:, None, :] + local if vmax else None
        rest = ObstacleSet(kind, center, radius, half, angle, idarr, None, poly, nv if vmax else None)
        motion = ObstacleMotion(norm, rest, idarr, velocity, paths, local)
        if motion.moving:  # the moving ones at t = 0 (their velocity then)
            object.__setattr__(motion, "rest", motion._at(0.0))
        return motion

    def at(self, t: float) -> ObstacleSet:
        """The obstacles at time ``t`` (s), with their velocity then."""
        return self._at(t) if self.moving else self.rest

    def _at(self, t: float) -> ObstacleSet:
        r = self.rest
        center = self.base_center + self.velocity * t
        velocity = self.velocity.copy()
        for j, p in enumerate(self.paths):
            if p is not None:
                x, y, vx, vy = path_at(p, t)
                center[j, 0], center[j, 1] = x, y
                velocity[j, 0], velocity[j, 1] = vx, vy
        poly = center[:, None, :] + self.local if self.local.shape[1] else None
        return ObstacleSet(r.kind, center, r.radius, r.half, r.angle, self.ids, velocity, poly,
                           r.n_vert if poly is not None else None)

    @cached_property
    def base_center(self) -> Array:
        """(M, 2) the centres in the dict form (a constant velocity moves from them), m."""
        return np.array([o["center"] for o in self.items], dtype=float).reshape(-1, 2)

    def to_dicts(self) -> list[dict[str, Any]]:
        """The normalised dict form: what the wire carries and a run's result holds (the
        motion keys only for a moving obstacle)."""
        return [dict(o) for o in self.items]


def normalise(o: dict[str, Any]) -> dict[str, Any]:
    """The dict form of one obstacle with only its shape's keys, floats, a polygon
    counter-clockwise, and ``velocity_mps`` / ``path`` only if it moves (config form:
    every key of :class:`~swarm.core.config.ObstacleConfig`; wire form: only those)."""
    shape = o["shape"]
    d: dict[str, Any] = {"shape": shape, "center": [float(o["center"][0]), float(o["center"][1])]}
    if shape == "circle":
        d["radius_m"] = float(o["radius_m"])
    elif shape == "rect":
        d["size"] = [float(o["size"][0]), float(o["size"][1])]
        d["angle_rad"] = float(o.get("angle_rad", 0.0))
    else:
        d["vertices"] = counter_clockwise(o["vertices"])
        d["angle_rad"] = float(o.get("angle_rad", 0.0))
    v = o.get("velocity_mps")
    if v is not None and (v[0] != 0.0 or v[1] != 0.0):
        d["velocity_mps"] = [float(v[0]), float(v[1])]
    path = o.get("path")
    if path:
        d["path"] = [[float(p[0]), float(p[1]), float(p[2])] for p in path]
    return d
