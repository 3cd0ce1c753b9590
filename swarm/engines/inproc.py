"""The in-process engine: the world and one :class:`~swarm.core.agent.AgentBatch` of every
UAV in one process, deterministic for the scenario's seed.

The tick is :class:`world.tick.Ticker`'s, the bookkeeping :class:`world.ledger.RunLedger`'s,
as in the world process of the lockstep and realtime engines; leader states pass through
:mod:`swarm.engines.bus` (whole arrays without faults, the fault layer with them).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from swarm.core.agent import AgentBatch
from swarm.core.agent.safety import Neighbors
from swarm.core.config import Scenario
from swarm.core.enums import Engine
from swarm.core.errors import check_interrupted
from swarm.core.formation import Formation
from swarm.core.obstacles import ObstacleMotion
from swarm.engines.bus import DirectBus, FaultBus
from world.ledger import RunLedger
from world.metrics import compute_metrics
from world.recorder import Recorder
from world.resilience import Resilience
from world.result import RunResult
from world.sim import WorldSim
from world.tick import Ticker
from world.verdict import Evidence, verdict

PROGRESS_EVERY = 500  # ticks between calls of ``progress``


def run_inprocess(s: Scenario, *, record: bool = True,
                  progress: Callable[[int, int], None] | None = None) -> RunResult:
    """Run a scenario to its end; deterministic for the scenario's seed.

    Process faults (``[[faults.process]]``): a killed agent sends nothing and its UAV
    hovers (as a lost process in the runtime); a restarted one starts afresh."""
    f = s.flight_formation
    fc = s.faults
    sim = WorldSim(s, f, record=record)
    ledger = RunLedger(f)
    ticker = Ticker(sim, ledger, fc.process_schedule(s.dt_s, sim.n_ticks) if fc is not None else None)
    batch = AgentBatch.for_scenario(s, f, np.arange(f.n))
    bus: DirectBus | FaultBus = DirectBus(f) if fc is None else FaultBus(f, fc, s.seed, s.dt_s)
    alive = ledger.alive
    faults_due = ticker.schedule  # the [[faults.process]] events, by tick
    res = ticker.resilience
    flown, sent = res.fly, res.announced
    for k in range(sim.n_ticks):
        t = sim.t
        if faults_due:
            for kind, uid in ticker.due(k):
                if kind == "kill":
                    ledger.kill(uid, t)
                elif ledger.readmit(uid, t):
                    batch.reset([f.index(uid)])
            # re-parenting (docs/ALGORITHM.md §15): fly links(U(k-1)), send along links(U(k))
            links = ticker.begin()
            if links is not flown or res.announced is not sent:
                if links is not flown:
                    batch.set_links(links)
                flown, sent = links, res.announced
                bus.set_links(sent, batch.leader_idx)
        clearance, sensed = sim.sense()
        # cos and sin of the headings, computed once for the world, the agents' own
        # headings and (next tick) their leaders' headings
        trig = sim.heading_trig()
        batch.on_pose(sim.p, sim.psi, trig)
        batch.on_obstacles(sim.obstacles, sensed)
        nb = sim.sense_neighbors()
        if nb is not None:  # the safety filter's input: the UAVs each one senses
            i, j = nb
            batch.on_neighbors(Neighbors(i, sim.p.take(j, 0), sim.v.take(j, 0)))
        bus.deliver(batch, t, alive)
        out = batch.step(now=t)
        bus.publish(k, t, sim.p, sim.psi, out, alive, trig)
        stale = out.stale.any(axis=1) if out.stale is not None else None
        ticker.finish(out.cmd, out.mode, out.target, out.a_m, clearance, age=out.age_s, stale=stale,
                      heading_trig=trig, safety=out.safety)
        if k % PROGRESS_EVERY == 0:
            check_interrupted()  # a SIGTERM whose raise was swallowed stops the run all the same
            if progress is not None:
                progress(k, sim.n_ticks)
    if fc is not None:
        ledger.add_link_counters(bus.counters())  # type: ignore[union-attr]
        if bus.rejected:  # corrupted copies that no longer decode
            ledger.reject("state", bus.rejected)
    return finish_run(s, f, sim.recorder, ledger, sim.n_ticks, sim.motion, res)


def finish_run(s: Scenario, f: Formation, rec: Recorder | None, ledger: RunLedger, n_ticks: int,
               motion: ObstacleMotion, res: Resilience | None) -> RunResult:
    """A run's result from its recording and ledger (also one run of a batch of runs,
    :mod:`swarm.engines.multirun`): metrics, verdict, the ledger's keys, re-parenting."""
    metrics = compute_metrics(rec, f, d_safe_m=s.avoidance.d_safe_m, cfg=s.metrics, safety=s.safety.enabled,
                              radius_m=s.uav_radius_m) if rec is not None else {}
    extra = {"verdict": verdict(Evidence(ledger.ids, n_ticks, lost=list(ledger.lost_log),
                                         killed=set(ledger.killed)), s.verdict),
             **ledger.extra(s.dt_s, n_ticks, faulted=s.faults is not None)}
    if res is not None and res.log:
        extra["reparenting"] = res.extra(rec.t if rec is not None else None,
                                         rec.deviation if rec is not None else None,
                                         s.metrics.converged_m)
    return RunResult(s, f, rec, metrics, str(Engine.INPROC), motion.to_dicts(), extra)
