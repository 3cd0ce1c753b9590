"""Leader reference trajectories: straight, circle (either direction), waypoints.

``reference(t)`` returns position (2,), heading, world velocity (2,) and yaw
rate of the reference at time t (s). Pure functions of time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swarm.core.geometry import Array


@dataclass(frozen=True)
class Reference:
    p: Array
    psi: float
    v: Array  # world-frame velocity, m/s
    w: float  # yaw rate, rad/s


class Trajectory:
    def reference(self, t: float) -> Reference:  # pragma: no cover - interface
        raise NotImplementedError


@dataclass(frozen=True)
class Straight(Trajectory):
    start: tuple[float, float]
    heading_rad: float
    speed_mps: float

    def reference(self, t: float) -> Reference:
        h = np.array([math.cos(self.heading_rad), math.sin(self.heading_rad)])
        v = self.speed_mps * h
        return Reference(np.asarray(self.start, dtype=float) + v * t, self.heading_rad, v, 0.0)


@dataclass(frozen=True)
class Circle(Trajectory):
    """Constant-speed circle from ``start`` with initial heading; radius > 0 turns left."""

    start: tuple[float, float]
    heading_rad: float
    speed_mps: float
    radius_m: float

    def center(self) -> Array:
        n = np.array([-math.sin(self.heading_rad), math.cos(self.heading_rad)])
        return np.asarray(self.start, dtype=float) + self.radius_m * n

    def reference(self, t: float) -> Reference:
        w = self.speed_mps / self.radius_m
        psi = self.heading_rad + w * t
        c = self.center()
        n = np.array([-math.sin(psi), math.cos(psi)])
        p = c - self.radius_m * n
        v = self.speed_mps * np.array([math.cos(psi), math.sin(psi)])
        return Reference(p, psi, v, w)


@dataclass(frozen=True)
class Waypoints(Trajectory):
    """Piecewise-straight path at constant speed; holds the last point at the end."""

    points: tuple[tuple[float, float], ...]
    speed_mps: float

    def reference(self, t: float) -> Reference:
        pts = np.asarray(self.points, dtype=float)
        seg = np.diff(pts, axis=0)
        lens = np.hypot(seg[:, 0], seg[:, 1])
        s = self.speed_mps * t
        cum = np.concatenate([[0.0], np.cumsum(lens)])
        k = int(np.searchsorted(cum, s, side="right") - 1)
        nz = np.flatnonzero(lens > 0)
        if s >= cum[-1] or k >= len(lens):
            last = int(nz[-1]) if nz.size else 0
            psi = math.atan2(seg[last, 1], seg[last, 0]) if nz.size else 0.0
            return Reference(pts[-1].copy(), psi, np.zeros(2), 0.0)
        while lens[k] == 0 and k + 1 < len(lens):
            k += 1
        d = seg[k] / lens[k]
        p = pts[k] + d * (s - cum[k])
        return Reference(p, math.atan2(d[1], d[0]), self.speed_mps * d, 0.0)


def from_config(cfg: object) -> Trajectory:
    """Build from a :class:`swarm.core.config.LeaderConfig`."""
    kind = cfg.trajectory  # type: ignore[attr-defined]
    start = tuple(cfg.start)  # type: ignore[attr-defined]
    if kind == "straight":
        return Straight(start, cfg.heading_rad, cfg.speed_mps)  # type: ignore[attr-defined]
    if kind == "circle":
        return Circle(start, cfg.heading_rad, cfg.speed_mps, cfg.radius_m)  # type: ignore[attr-defined]
    return Waypoints(tuple(tuple(p) for p in cfg.waypoints), cfg.speed_mps)  # type: ignore[attr-defined]
