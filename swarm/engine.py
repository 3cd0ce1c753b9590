"""The deterministic in-process engine: the world and one AgentBatch of every UAV.

Messages between UAVs pass as arrays with one tick of latency (see
:mod:`world.sim` for the tick semantics the runtimes reproduce).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from world import trajectory as traj
from world.metrics import Recorder, compute_metrics
from world.sim import WorldSim

from .agent import AgentBatch, AgentParams
from .config import Scenario
from .formation import Formation


@dataclass
class RunResult:
    scenario: Scenario
    formation: Formation
    recorder: Recorder
    metrics: dict[str, Any]
    engine: str
    obstacles: list[dict[str, Any]]
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


def agent_params(s: Scenario, *, track_staleness: bool = False) -> AgentParams:
    """The agent's parameters; leader-state ages are tracked when faults are configured
    (or ``track_staleness``, for the realtime runtime), at the configured stale limit."""
    fc = s.fault_config()
    if fc is not None:
        stale = fc.stale_after_s
    elif track_staleness:
        from faults.config import parse_faults

        stale = parse_faults({}, s.source).stale_after_s
    else:
        stale = math.inf
    return AgentParams(s.control, s.avoidance, s.dt_s, s.leader.speed_mps,
                       compensation=bool(fc is not None and fc.compensation), stale_after_s=stale)


def make_batch(s: Scenario, f: Formation, members: list[int] | np.ndarray, *,
               track_staleness: bool = False) -> AgentBatch:
    return AgentBatch(f, members, agent_params(s, track_staleness=track_staleness),
                      traj.from_config(s.leader))


def with_maintenance(s: Scenario, on: bool) -> Scenario:
    if s.avoidance.maintenance == on:
        return s
    return dataclasses.replace(s, avoidance=dataclasses.replace(s.avoidance, maintenance=on))


def run_inprocess(s: Scenario, *, record: bool = True,
                  progress: Callable[[int, int], None] | None = None,
                  formation: Formation | None = None) -> RunResult:
    """Run a scenario to its end; deterministic for the scenario's seed.

    ``formation``: the scenario's formation already loaded (skips loading and
    validating it again, which for generated formations of thousands of UAVs costs
    more than the run)."""
    f = s.load_formation() if formation is None else formation
    fc = s.fault_config()
    if fc is not None:
        return _run_faulted(s, f, fc, record=record, progress=progress)
    world = WorldSim(s, f, record=record)
    batch = make_batch(s, f, np.arange(f.n))
    n = f.n
    # last tick's state messages; world.advance and batch.step return new arrays,
    # so the published ones are held by reference, not copied
    pub_p = np.zeros((n, 2))
    pub_psi = np.zeros(n)
    pub_a = np.zeros(n)
    pub_t = np.zeros(n)
    pub_seq = np.full(n, -1, dtype=np.int64)
    pub_trig = None
    for k in range(world.n_ticks):
        t = world.t
        clearance, sensed = world.sense()
        # cos and sin of the headings, computed once for the world, the agents' own
        # headings and (next tick) their leaders' headings
        trig = world.heading_trig()
        batch.on_pose(world.p, world.psi, trig)
        batch.on_obstacles(world.obstacles, sensed)
        if k > 0:
            batch.on_leader_arrays(pub_p, pub_psi, pub_a, pub_t, pub_seq, heading_trig=pub_trig)
        out = batch.step(now=t)
        # publish this tick's state messages (delivered at tick k + 1)
        pub_p, pub_psi, pub_a, pub_trig = world.p, world.psi, out.a_m, trig
        pub_t.fill(t)
        pub_seq.fill(k)
        world.record(clearance, out.mode, out.target, out.a_m, out.cmd)
        world.advance(out.cmd, trig)
        if progress is not None and k % 500 == 0:
            progress(k, world.n_ticks)
    rec = world.recorder
    assert rec is not None or not record
    metrics = compute_metrics(rec, f, d_safe_m=s.avoidance.d_safe_m) if rec is not None else {}
    return RunResult(s, f, rec, metrics, "inproc", world.obstacles.to_dicts())  # type: ignore[arg-type]


def _run_faulted(s: Scenario, f: Formation, fc: Any, *, record: bool,
                 progress: Callable[[int, int], None] | None) -> RunResult:
    """The engine with the fault layer in the message path (:mod:`swarm.bus`) and
    process faults: a killed agent sends nothing and its UAV hovers (the world zeroes
    its command, as for a lost process in the runtime); a restarted one starts afresh."""
    from . import codec
    from .bus import FaultBus

    world = WorldSim(s, f, record=record)
    batch = make_batch(s, f, np.arange(f.n))
    bus = FaultBus(f, fc, s.seed, s.dt_s, codec=codec)
    n = f.n
    alive = np.ones(n, dtype=bool)
    lost: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    stale_ticks = np.zeros(n, dtype=np.int64)
    was_stale = np.zeros(n, dtype=bool)
    ids = f.ids
    follower = np.ones(n, dtype=bool)
    follower[f.root] = False
    for k in range(world.n_ticks):
        t = world.t
        for kind, uid in bus.layer.process_events(t):
            i = f.index(uid)
            if kind == "kill" and alive[i]:
                alive[i] = False
                lost.append({"uav": uid, "t_s": round(t, 9)})
                events.append({"t_s": round(t, 9), "text": f"uav {uid}: agent killed"})
            elif kind == "restart" and not alive[i]:
                alive[i] = True
                batch.reset([i])
                events.append({"t_s": round(t, 9), "text": f"uav {uid}: agent restarted"})
        clearance, sensed = world.sense()
        batch.on_pose(world.p, world.psi)
        batch.on_obstacles(world.obstacles, sensed)
        bus.deliver(batch, t, alive)
        out = batch.step(now=t)
        cmd = out.cmd
        if not alive.all():
            cmd[~alive] = 0.0
            out.mode[~alive] = 4  # Mode.WAITING: no agent
        stale_rows = out.stale.any(axis=1) & alive & follower if out.stale is not None else None
        stale_ids: list[tuple[int, ...]] | None = None
        if stale_rows is not None:
            stale_ticks += stale_rows
            if stale_rows.any():
                stale_ids = [tuple(int(ids[j]) for j in sorted({int(v) for v in f.leader_idx[i][out.stale[i]]}))
                             for i in range(n)]
            for i in np.flatnonzero(stale_rows != was_stale):
                events.append({"t_s": round(t, 9), "text": f"uav {ids[i]}: leader link "
                               + ("stale" if stale_rows[i] else "fresh again")})
            was_stale = stale_rows
        bus.publish(k, t, world.p, world.psi, out.a_m, out.mode, alive, stale_ids)
        world.record(clearance, out.mode, out.target, out.a_m, cmd, out.age_s)
        world.advance(cmd)
        if progress is not None and k % 500 == 0:
            progress(k, world.n_ticks)
    rec = world.recorder
    metrics = compute_metrics(rec, f, d_safe_m=s.avoidance.d_safe_m) if rec is not None else {}
    tot = bus.totals()
    fol_ticks = max(1, int(follower.sum()) * world.n_ticks)
    extra: dict[str, Any] = {
        "lost": lost,
        "events": events,
        "rejected_messages": dict(Counter(bus.rejected)),
        "faults": {"links": bus.layer.counters(), "totals": tot},
        "lost_messages": int(tot.get("lost", 0) + tot.get("partitioned", 0)),
        "stale_fraction": round(float(stale_ticks.sum()) / fol_ticks, 9),
        "stale_time_s": {str(ids[i]): round(float(stale_ticks[i]) * s.dt_s, 9)
                         for i in range(n) if stale_ticks[i]},
    }
    return RunResult(s, f, rec, metrics, "inproc", world.obstacles.to_dicts(), extra)  # type: ignore[arg-type]
