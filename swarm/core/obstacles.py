"""Obstacles: circles and rotated rectangles, with signed clearance and sensing.

Signed clearance is the distance from a point to the obstacle surface,
negative inside. An :class:`ObstacleSet` is immutable and array-based so that
N x M clearances are one vectorized call.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from swarm.core.geometry import Array

_ZERO = np.array(0.0)  # numpy mixes 0-d arrays with arrays faster than Python floats


@dataclass(frozen=True)
class ObstacleSet:
    """M obstacles. ``kind[m]`` 0 = circle, 1 = rect; ``ids[m]`` their index in the scenario."""

    kind: np.ndarray  # (M,) int
    center: Array  # (M, 2) m
    radius: Array  # (M,) m (circles; 0 for rects)
    half: Array  # (M, 2) m half sizes (rects; 0 for circles)
    angle: Array  # (M,) rad (rects)
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    @property
    def m(self) -> int:
        return int(self.kind.shape[0])

    @staticmethod
    def empty() -> ObstacleSet:
        return ObstacleSet(np.zeros(0, int), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)),
                           np.zeros(0), np.zeros(0, int))

    @staticmethod
    def from_dicts(items: list[dict[str, Any]], ids: list[int] | None = None) -> ObstacleSet:
        """From ``{shape, center, radius_m | size, angle_rad}`` dicts (config or wire form)."""
        if not items:
            return ObstacleSet.empty()
        kind = np.array([0 if o["shape"] == "circle" else 1 for o in items], dtype=int)
        center = np.array([o["center"] for o in items], dtype=float).reshape(-1, 2)
        radius = np.array([o.get("radius_m", 0.0) if o["shape"] == "circle" else 0.0 for o in items])
        half = np.array([[0.5 * o["size"][0], 0.5 * o["size"][1]] if o["shape"] == "rect" else [0.0, 0.0]
                         for o in items], dtype=float)
        angle = np.array([o.get("angle_rad", 0.0) if o["shape"] == "rect" else 0.0 for o in items])
        idarr = np.arange(len(items)) if ids is None else np.asarray(ids, dtype=int)
        return ObstacleSet(kind, center, radius, half, angle, idarr)

    def to_dicts(self) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        for m in range(self.m):
            c = [float(self.center[m, 0]), float(self.center[m, 1])]
            if self.kind[m] == 0:
                out.append({"shape": "circle", "center": c, "radius_m": float(self.radius[m])})
            else:
                out.append({"shape": "rect", "center": c,
                            "size": [float(2 * self.half[m, 0]), float(2 * self.half[m, 1])],
                            "angle_rad": float(self.angle[m])})
        return out

    def vertices(self) -> Array:
        """Rect corners (M, 4, 2), counter-clockwise; circles get their centre four times."""
        sx = np.array([1.0, -1.0, -1.0, 1.0])
        sy = np.array([1.0, 1.0, -1.0, -1.0])
        lx = self.half[:, None, 0] * sx
        ly = self.half[:, None, 1] * sy
        c, s = np.cos(self.angle)[:, None], np.sin(self.angle)[:, None]
        return np.stack([self.center[:, None, 0] + c * lx - s * ly,
                         self.center[:, None, 1] + s * lx + c * ly], -1)

    def clearance(self, p: Array) -> Array:
        """Signed clearance (N, M) of points p (N, 2) to each obstacle surface, m."""
        g = self._shapes
        if g.all_circles:
            return self._circle_clearance(p, g)
        if g.all_rects:
            return self._rect_clearance(p, g)
        out = np.empty((p.shape[0], self.m))
        out[:, g.circ] = self._circle_clearance(p, g)
        out[:, g.rect] = self._rect_clearance(p, g)
        return out

    @cached_property
    def _shapes(self) -> _Shapes:
        return _Shapes(self)

    @staticmethod
    def _circle_clearance(p: Array, g: _Shapes) -> Array:
        d = p[:, None, :] - g.c_center[None, :, :]
        return np.hypot(d[..., 0], d[..., 1]) - g.c_radius

    @staticmethod
    def _rect_clearance(p: Array, g: _Shapes) -> Array:
        # box-frame coordinates (lx, ly) = (c dx + s dy, -s dx + c dy), x and y in one call
        d = p[:, None, :] - g.r_center[None, :, :]
        lxy = np.abs(d[..., 0:1] * g.r_ax + d[..., 1:2] * g.r_ay) - g.r_half  # (N, Mr, 2)
        out_xy = np.maximum(lxy, _ZERO)
        outside = np.hypot(out_xy[..., 0], out_xy[..., 1])
        return outside + np.minimum(np.maximum(lxy[..., 0], lxy[..., 1]), _ZERO)


class _Shapes:
    """An obstacle set split by kind, with what the clearance needs precomputed."""

    def __init__(self, obs: ObstacleSet) -> None:
        circ, rect = np.flatnonzero(obs.kind == 0), np.flatnonzero(obs.kind != 0)
        self.all_circles, self.all_rects = rect.size == 0, circ.size == 0
        self.circ, self.rect = circ, rect
        self.c_center, self.c_radius = obs.center[circ], obs.radius[circ]
        c, s = np.cos(obs.angle[rect]), np.sin(obs.angle[rect])
        self.r_center, self.r_half = obs.center[rect], obs.half[rect]
        self.r_ax = np.stack([c, -s], -1)  # coefficients of dx in (lx, ly)
        self.r_ay = np.stack([s, c], -1)  # coefficients of dy
