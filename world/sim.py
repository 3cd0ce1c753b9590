"""The world's state and step, shared by the in-process engine and the world process.

Tick semantics (both engines, and the lockstep runtime, reproduce them exactly):
at tick k, t_k = k dt, the world holds every UAV's true state x_i(t_k) and
the obstacles as they are at t_k (a moving one where its motion puts it then:
:meth:`~swarm.core.obstacles.ObstacleMotion.at`) and those each UAV senses (surface
within ``sensor_range_m``). A UAV acts
on its own x_i(t_k), those obstacles, and the newest state message of each
leader published at tick k-1 or earlier (one tick of transport: the message
carries the leader's state at t_{k-1} and the A and mode it computed then).
Its command is held over [t_k, t_{k+1}) and integrated exactly (Eq 11) after
the world saturates it again (Eq 12). A follower with no state of a leader
yet commands zero (mode WAITING).
"""

from __future__ import annotations

import math

import numpy as np

from swarm.core import trajectory as traj
from swarm.core.config import Scenario
from swarm.core.formation import Formation
from swarm.core.geometry import Array
from swarm.core.obstacles import ObstacleMotion
from world.dynamics import heading_trig, integrate, saturate, saturation_bounds
from world.neighbors import NeighborSensor
from world.recorder import Recorder, clearance_min, nominal_slots, root_frame


def initial_state(s: Scenario, f: Formation, rng: np.random.Generator) -> tuple[Array, Array]:
    """Root on its trajectory; followers uniform in a disc of ``spread_m`` around their
    slot and with headings uniform within ``heading_spread_rad`` of the root's."""
    r = traj.from_config(s.leader).reference(0.0)
    slots = nominal_slots(r.p, r.psi, f.rel_slots)
    n = f.n
    rad = s.init.spread_m * np.sqrt(rng.uniform(0.0, 1.0, n))
    ang = rng.uniform(-math.pi, math.pi, n)
    hd = rng.uniform(-s.init.heading_spread_rad, s.init.heading_spread_rad, n)
    p = slots + np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)
    psi = r.psi + hd
    p[f.root] = r.p
    psi[f.root] = r.psi
    return p, psi


def n_ticks(s: Scenario) -> int:
    return int(round(s.duration_s / s.dt_s))


class WorldSim:
    """True state of every UAV, the obstacles and the recorder of one run."""

    def __init__(self, s: Scenario, f: Formation, seed: int | None = None,
                 record: bool = True) -> None:
        self.scenario = s
        self.formation = f
        self.rng = np.random.default_rng(s.seed if seed is None else seed)
        self.p, self.psi = initial_state(s, f, self.rng)
        self.motion = ObstacleMotion.from_dicts([vars(o) for o in s.obstacle])
        self.obstacles = self.motion.at(0.0)  # at t_k (the same object if none moves)
        self.k = 0
        self.dt = s.dt_s
        self.n_ticks = n_ticks(s)
        self.rel_slots = f.rel_slots
        self.recorder = Recorder(self.n_ticks, f.n, s.dt_s) if record else None
        cc = s.control
        self._lim = (cc.vx_min_mps, cc.vx_max_mps, cc.vy_max_mps, cc.w_max_radps)
        self._bounds = saturation_bounds(f.n, *self._lim)
        self._range = np.array(s.avoidance.sensor_range_m)
        self._no_sensed = np.zeros((f.n, 0), dtype=bool)
        # the other UAVs each senses: only when the safety filter (their one user) is on
        self.neighbor_sensor = (NeighborSensor(f.n, s.safety.sensor_range_m)
                                if s.safety.enabled else None)
        self.v = np.zeros((f.n, 2))  # world velocity over the last step, m/s (0 at t = 0)

    def per_uav(self, bounds: tuple[Array, Array], sensor_range_m: Array) -> None:
        """Each UAV's own input limits (:func:`world.dynamics.saturation_bounds` rows, Eq 12)
        and obstacle sensing range (m, (N, 1)): a batch of runs (:mod:`swarm.engines.multirun`)."""
        self._bounds = bounds
        self._range = sensor_range_m

    @property
    def t(self) -> float:
        return self.k * self.dt

    def sense(self) -> tuple[Array | None, np.ndarray]:
        """Signed clearances (N, M) (None without obstacles) and the sensed mask (N, M)."""
        if self.obstacles.m == 0:
            return None, self._no_sensed
        c = self.obstacles.clearance(self.p)
        return c, c <= self._range

    def sense_neighbors(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(i, j) ordered pairs of UAVs within ``safety.sensor_range_m`` of each other,
        sorted by i then j (:class:`world.neighbors.NeighborSensor`); None with the filter
        off. A neighbour's position is ``p[j]``, its velocity ``v[j]``."""
        if self.neighbor_sensor is None:
            return None
        return self.neighbor_sensor.sense(self.p)

    def record(self, clearance: Array | None, mode: np.ndarray, target: Array, a_m: Array,
               cmd: Array, age: Array | None = None, safety: np.ndarray | None = None,
               root: int | None = None) -> None:
        """Record tick k; the slots are composed from the true state of ``root`` (the
        acting root after a takeover, docs/ALGORITHM.md §15; default the formation's)."""
        if self.recorder is None:
            return
        f = self.formation
        if root is None or root == f.root:
            root = f.root
            slot = nominal_slots(self.p[root], float(self.psi[root]), self.rel_slots)
        else:
            slot = nominal_slots(*root_frame(f, root, self.p, self.psi), self.rel_slots)
        self.recorder.record(self.t, self.p, self.psi, mode, slot, target, a_m, clearance_min(clearance), cmd,
                             age, safety)

    def heading_trig(self) -> Array:
        """(N, 2) cos and sin of every UAV's heading now: what :meth:`advance` integrates
        with, for callers that need them too (pass the same array back to advance)."""
        return heading_trig(self.psi)

    def advance(self, cmd: Array, heading_trig: Array | None = None) -> None:
        """Saturate (Eq 12) and integrate (Eq 11) one step with ``cmd`` held over it (a lost
        UAV's command is zero: :meth:`world.tick.Ticker.finish`).

        ``heading_trig``: :meth:`heading_trig` of this tick, if the caller took it."""
        u = saturate(cmd, *self._lim, bounds=self._bounds)
        p0 = self.p
        self.p, self.psi = integrate(self.p, self.psi, u, self.dt, heading_trig)
        if self.neighbor_sensor is not None:
            self.v = (self.p - p0) / self.dt
        self.k += 1
        if self.motion.moving:
            self.obstacles = self.motion.at(self.t)
