"""Many runs in one batch: R runs of one formation stepped as one vectorized world.

Runs of a sweep that fly the same formation for the same time on the same step, with
the same agent switches (:func:`batch_key`), may differ in everything else: seed and
``[init]``, obstacles, leader path and speed, the numbers of ``[control]`` and
``[avoidance]``, the stale and extrapolation limits, ``[metrics]``, ``[verdict]`` and
their link faults. :func:`run_batch` flies R of them as one formation of R x N UAVs
(the R copies are disjoint: no UAV follows, senses or is sensed by one of another run)
with one :class:`~swarm.core.agent.AgentBatch` whose R root rows fly their runs' paths
and whose rows carry their runs' parameters (``row_params``), one world step with each
run's limits and sensing range (:meth:`world.sim.WorldSim.per_uav`), every run's
obstacles (equal ones once; a UAV senses only its own run's), and the fault layer
vectorized over the R runs' links (:class:`faults.vector.LinkArrays`). Every per-UAV
operation is elementwise, so each run's recording, metrics and ``metrics.json`` are bit
for bit those of its own in-process run (:func:`swarm.engines.inproc.run_inprocess`;
tests/test_multirun.py).

The tick is the in-process engine's (docs/ALGORITHM.md §9): own state, sensing, the
leader states due, the step, the states sent, the record, the world's step. A run the
batch cannot fly exactly (process faults, payload corruption: :func:`unbatchable`) is
flown alone by the in-process engine. With the safety filter on, each UAV senses the
other UAVs of its own run only (:class:`world.neighbors.NeighborSensor` ``group_size``).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence

import numpy as np

from faults.layer import FaultLayer
from faults.vector import Copies, LinkArrays, round_of, unsupported
from swarm.core.agent import AgentBatch
from swarm.core.agent.batch import AgentParams
from swarm.core.agent.leaders import LeaderCache
from swarm.core.agent.safety import Neighbors, SafetyParams
from swarm.core.config import Scenario
from swarm.core.errors import check_interrupted
from swarm.core.formation import Formation
from swarm.core.geometry import Array
from swarm.core.obstacles import ObstacleMotion
from swarm.core.trajectory import Trajectory, from_config
from swarm.engines.bus import DirectBus
from swarm.engines.inproc import PROGRESS_EVERY, finish_run
from world.dynamics import saturation_bounds
from world.ledger import RunLedger
from world.neighbors import NeighborSensor
from world.recorder import Recorder, clearance_min, nominal_slots_many
from world.result import RunResult
from world.sim import WorldSim, initial_state, n_ticks

DEFAULT_BATCH = 48  # runs a batch holds at most (swarm experiment --batch)
MAX_RECORDING_BYTES = 512 * 2**20  # a batch's recording is kept under this (bigger runs: fewer a batch)
_BYTES_PER_UAV_TICK = 13 * 8 + 2  # Recorder: 13 float64 and 2 int8 per UAV and tick


def max_runs(s: Scenario) -> int:
    """How many runs like ``s`` one batch may hold so its recording stays under
    :data:`MAX_RECORDING_BYTES` (at least 1: a run alone records as much anyway)."""
    per_run = s.flight_formation.n * n_ticks(s) * _BYTES_PER_UAV_TICK
    return max(1, MAX_RECORDING_BYTES // per_run)


def unbatchable(s: Scenario) -> str | None:
    """Why ``s`` cannot be flown in a batch of runs (None: it can)."""
    return unsupported(s.faults)


def batch_key(s: Scenario) -> str | None:
    """Runs with equal keys can share a batch; None for a run that cannot be batched.

    The key holds what the batch shares: the formation, time and step, the agent's
    switches (anti-windup, maintenance, heading in avoidance, a fault layer or none, delay
    compensation) and, with the safety filter on, its parameters."""
    if unbatchable(s) is not None:
        return None
    f = s.flight_formation
    fc = s.faults
    # the agent's switches (its numbers may differ: AgentBatch's row_params)
    switches = (s.control.anti_windup, s.avoidance.maintenance, s.avoidance.heading_in_avoidance,
                fc is None, fc is not None and fc.compensation)
    # the safety filter: one for the batch (its parameters and the neighbours' range shared)
    safety = (SafetyParams.for_scenario(s), s.safety.sensor_range_m) if s.safety.enabled else None
    # polygons are padded to the batch's most vertices: runs share a batch only with the
    # same most (that padding leaves a clearance's last bit alone is not checked)
    vmax = max((len(o.vertices) for o in s.obstacle if o.shape == "polygon"), default=0)
    return repr((f.to_toml_dict(), f.root, s.duration_s, s.dt_s, switches, safety, vmax))


class _Union:
    """The R copies of formation ``f`` as one formation of R x N UAVs (run r's UAV i is
    row r N + i; ids 1..R N)."""

    def __init__(self, f: Formation, R: int) -> None:
        n = f.n
        self.f, self.R, self.n = f, R, n
        off = np.arange(R) * n
        ids = tuple(range(1, R * n + 1))
        idx = {uid: i for i, uid in enumerate(f.ids)}
        leaders = tuple(tuple(ids[r * n + idx[u]] for u in f.leaders[i]) for r in range(R) for i in range(n))
        self.formation = Formation(
            name=f.name, ids=ids, slots=np.tile(f.slots, (R, 1)), leaders=leaders, constraint=f.constraint * R,
            root=f.root, leader_idx=(f.leader_idx[None] + off[:, None, None]).reshape(R * n, 2),
            n_leaders=np.tile(f.n_leaders, R), lam=np.tile(f.lam, R), dx_a=np.tile(f.dx_a, R),
            dx_b=np.tile(f.dx_b, R), dy=np.tile(f.dy, R), layer=np.tile(f.layer, R), source=f.source)
        self.roots = off + f.root
        # every run's links in formation order, as union rows (sender, receiver)
        self.links = [(r, r * n + j, r * n + i) for r in range(R) for j, i in f.links]


class _FaultLinks:
    """The leader-state links of R runs through :class:`LinkArrays`: the bulk form of
    :class:`swarm.engines.bus.FaultBus` (same times, same order, same values)."""

    def __init__(self, u: _Union, scenarios: Sequence[Scenario]) -> None:
        f = u.f
        ids = f.ids
        layers = [FaultLayer.for_formation(s.faults, f, s.seed) for s in scenarios]  # type: ignore[arg-type]
        n = u.n
        spec = [(r, ids[snd - r * n], ids[rcv - r * n]) for r, snd, rcv in u.links]
        self.arrays = LinkArrays(layers, spec, scenarios[0].dt_s)
        self.snd = np.array([snd for _, snd, _ in u.links], dtype=np.int64)
        self.run = np.array([r for r, _, _ in u.links], dtype=np.int64)
        self.names = [f"{a}->{b}" for _, a, b in spec]
        # the cells (row, column) of the leader cache each link writes: the columns of its
        # receiver whose leader is its sender (both when b == a)
        li = u.formation.leader_idx
        rcv = np.array([rcv for _, _, rcv in u.links], dtype=np.int64)
        self.cell_row = rcv
        self.col0 = np.where(li[rcv, 0] == self.snd, 0, 1)
        self.both = (li[rcv, 0] == self.snd) & (li[rcv, 1] == self.snd)
        self.queue: dict[int, list[Copies]] = {}

    def publish(self, k: int, t: float, p: Array, psi: Array, a_m: Array) -> None:
        s = self.snd
        c = self.arrays.transmit(k, t, p[s, 0], p[s, 1], psi[s], a_m[s])
        if not c.link.size:
            return
        due = c.due
        lo = int(due.min())
        if lo == int(due.max()):
            self.queue.setdefault(lo, []).append(c)
            return
        order = np.argsort(due, kind="stable")  # one gather, then a slice per due tick
        c = c.take(order)
        due = c.due
        cut = np.flatnonzero(due[1:] != due[:-1]) + 1
        for a, b in zip([0, *cut.tolist()], [*cut.tolist(), due.size], strict=True):
            self.queue.setdefault(int(due[a]), []).append(c.take(slice(a, b)))

    def deliver(self, k: int, ld: LeaderCache, compensation: bool) -> None:
        """Hand the copies due at tick ``k`` to the leader cache, as FaultBus.deliver and
        :meth:`LeaderCache.on_state` do one by one."""
        parts = self.queue.pop(k, None)
        if parts is None:
            return
        c = Copies.concat(parts)
        if (len(parts) == 1 and not (c.order & 1).any()) or np.bincount(c.link).max() == 1:
            # one copy per link (a tick's first copies alone): one round
            self._round(c, ld, compensation)
            return
        perm, rank = round_of(c.link, c.at, c.order)
        c = c.take(perm)
        for r in range(int(rank.max()) + 1):
            self._round(c.take(rank == r), ld, compensation)

    def _round(self, c: Copies, ld: LeaderCache, compensation: bool) -> None:
        """Copies of distinct links: each cell they reach takes the copy if it is newer."""
        lk = c.link
        rows = self.cell_row[lk]
        cols = self.col0[lk]
        e = np.arange(lk.size)
        both = self.both[lk]
        if both.any():  # one leader in both columns: the copy reaches both cells
            rows = np.concatenate([rows, rows[both]])
            cols = np.concatenate([cols, np.ones(int(both.sum()), dtype=cols.dtype)])
            e = np.concatenate([e, e[both]])
        ld.on_cells(rows, cols, np.stack([c.x[e], c.y[e]], -1), c.psi[e], c.a_m[e], c.t_s[e], c.seq[e],
                    compensation=compensation)

    def counters(self, r: int) -> dict[str, dict[str, int]]:
        sel = np.flatnonzero(self.run == r).tolist()
        return self.arrays.counters(sel, [self.names[i] for i in sel])


def run_batch(scenarios: Sequence[Scenario], *, record: bool = True,
              progress: Callable[[int, int], None] | None = None) -> list[RunResult]:
    """Fly ``scenarios`` (equal :func:`batch_key`) as one batch; each run's result is the
    one :func:`~swarm.engines.inproc.run_inprocess` gives it."""
    if not scenarios:
        return []
    keys = {batch_key(s) for s in scenarios}
    if None in keys or len(keys) != 1:
        why = next((unbatchable(s) for s in scenarios if unbatchable(s)), "their batch keys differ")
        raise ValueError(f"these runs cannot share a batch: {why}")
    s0 = scenarios[0]
    f = s0.flight_formation
    R, n = len(scenarios), f.n
    u = _Union(f, R)
    sim = WorldSim(s0, u.formation, record=False)
    if sim.neighbor_sensor is not None:  # the safety filter's input: each run's own UAVs
        sim.neighbor_sensor = NeighborSensor(R * n, s0.safety.sensor_range_m, group_size=n)
    for r, s in enumerate(scenarios):  # each run's own initial state, as WorldSim draws it
        p, psi = initial_state(s, f, np.random.default_rng(s.seed))
        sim.p[r * n:(r + 1) * n] = p
        sim.psi[r * n:(r + 1) * n] = psi
    # the obstacles: every run's, equal ones once; a UAV senses only its own run's
    motions = [ObstacleMotion.from_dicts([vars(o) for o in s.obstacle]) for s in scenarios]
    col: dict[str, int] = {}
    items: list[dict] = []
    own_cols: list[list[int]] = []
    for mo in motions:
        cols = []
        for o in mo.items:
            key = json.dumps(o, sort_keys=True)
            if key not in col:
                col[key] = len(items)
                items.append(o)
            cols.append(col[key])
        own_cols.append(cols)
    sim.motion = ObstacleMotion.from_dicts(items)
    sim.obstacles = sim.motion.at(0.0)
    own = None  # (R N, M): run r's UAVs and its obstacles (None: every run has them all)
    if any(len(c) != len(items) for c in own_cols):
        own = np.zeros((R * n, len(items)), dtype=bool)
        for r, cols in enumerate(own_cols):
            own[r * n:(r + 1) * n, cols] = True
    # each run's own limits (Eq 12) and sensing range in the world
    lo, hi = zip(*(saturation_bounds(n, s.control.vx_min_mps, s.control.vx_max_mps, s.control.vy_max_mps,
                                     s.control.w_max_radps) for s in scenarios), strict=True)
    sim.per_uav((np.concatenate(lo), np.concatenate(hi)),
                np.repeat([s.avoidance.sensor_range_m for s in scenarios], n)[:, None])
    run_params = [AgentParams.for_scenario(s) for s in scenarios]
    params = run_params[0]
    paths: dict[object, Trajectory] = {}  # one trajectory per distinct leader path
    root_paths = [paths.setdefault(repr(s.leader), from_config(s.leader)) for s in scenarios]
    batch = AgentBatch(u.formation, np.arange(R * n), params, root_paths[0], roots=u.roots,
                       root_paths=root_paths, row_params=[q for q in run_params for _ in range(n)])
    faulted = s0.faults is not None
    direct = None if faulted else DirectBus(u.formation)
    links = _FaultLinks(u, scenarios) if faulted else None
    ledgers = [RunLedger(f) for _ in scenarios]
    K = sim.n_ticks
    rec = Recorder(K, R * n, s0.dt_s) if record else None
    rel = f.rel_slots
    roots = u.roots
    follower = np.tile(ledgers[0].follower, R)
    stale_ticks = np.zeros(R * n, dtype=np.int64)
    was_stale = np.zeros(R * n, dtype=bool)
    alive = np.ones(R * n, dtype=bool)
    for k in range(K):
        t = sim.t
        clearance, sensed = sim.sense()
        if own is not None and clearance is not None:  # WorldSim.sense of each run alone
            sensed = sensed & own
            clearance = np.where(own, clearance, np.inf)
        trig = sim.heading_trig()
        batch.on_pose(sim.p, sim.psi, trig)
        batch.on_obstacles(sim.obstacles, sensed)
        nb = sim.sense_neighbors()
        if nb is not None:  # as run_inprocess hands them over
            i, j = nb
            batch.on_neighbors(Neighbors(i, sim.p.take(j, 0), sim.v.take(j, 0)))
        if links is not None:
            links.deliver(k, batch.leaders, params.compensation)
        else:
            assert direct is not None
            direct.deliver(batch, t, alive)
        out = batch.step(now=t)
        if links is not None:
            links.publish(k, t, sim.p, sim.psi, out.a_m)
        else:
            assert direct is not None
            direct.publish(k, t, sim.p, sim.psi, out, alive, trig)
        if out.stale is not None:  # RunLedger.observe_stale, every run at once
            rows = out.stale.any(axis=1) & follower
            stale_ticks += rows
            for i in np.flatnonzero(rows != was_stale).tolist():
                ledgers[i // n].stale_changed(t, i % n, bool(rows[i]))
            was_stale = rows
        if rec is not None:  # WorldSim.record: the slots from each run's root
            slot = nominal_slots_many(sim.p[roots], sim.psi[roots], rel)
            rec.record(t, sim.p, sim.psi, out.mode, slot.reshape(R * n, 2), out.target, out.a_m,
                       clearance_min(clearance), out.cmd, out.age_s, out.safety)
        sim.advance(out.cmd, trig)
        if k % PROGRESS_EVERY == 0:
            check_interrupted()
            if progress is not None:
                progress(k, K)
    results = []
    for r, s in enumerate(scenarios):
        led = ledgers[r]
        led.stale_ticks = stale_ticks[r * n:(r + 1) * n].copy()
        if links is not None:
            led.add_link_counters(links.counters(r))
        rr = rec.columns(r * n, (r + 1) * n) if rec is not None else None
        results.append(finish_run(s, f, rr, led, K, motions[r], None))
    return results
