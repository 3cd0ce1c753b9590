"""The world process: :class:`~world.sim.WorldSim` over Zenoh.

It answers the run's config on ``world/config``, waits for every agent's
liveliness token, then ticks (tick semantics: :mod:`world.sim`):

- lockstep: publish every live UAV's pose and sensed obstacles of tick k and the
  tick itself, wait for the command of tick k of every live agent, record, step;
- realtime: the same on the wall clock every ``dt_s``, applying the newest
  command of each agent.

A UAV whose token disappears is lost: its command is zeroed (it hovers), the
world stops waiting for it and lists it in every later tick. Every message
seen under ``swarm/<run>/**`` is validated; invalid ones are counted per kind in
``metrics.json`` (``rejected_messages``). At the end the world writes the run
directory in the in-process format (plus ``lost``, ``rejected_messages`` and
``runtime``).
"""

from __future__ import annotations

import asyncio
import logging
import resource
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarm import codec
from swarm.codec import AgentReport, CommandReport, RunConfig, WorldPose
from swarm.config import Scenario
from swarm.engine import RunResult
from swarm.errors import DecodeError, RuntimeFailure
from swarm.formation import Formation
from swarm.messages import Mode, ObstaclesMsg, TickMsg
from swarm.transport import Keys, Mesh, get_blocking

from .metrics import compute_metrics
from .sim import WorldSim

log = logging.getLogger(__name__)

REJECT_KINDS = ("state", "cmd", "pose", "obstacles", "tick", "report", "unknown")
RESEND_S = 1.0  # lockstep: publish tick k again if a live agent has not answered after this
REPORT_WAIT_S = 3.0  # wait this long for the agents' end-of-run reports
KILL_WAIT_S = 5.0  # lockstep: wait this long for the launcher's SIGKILL of a process fault


@dataclass
class WorldOptions:
    engine: str  # "lockstep" | "realtime"
    run: str
    connect: Sequence[str]
    out: Path | None = None
    argv: list[str] = field(default_factory=list)
    figures: bool = True
    record: bool = True
    timeout_s: float = 60.0  # start-up: every agent's token within this


class WorldNode:
    """The world's side of the protocol around a :class:`WorldSim`."""

    def __init__(self, s: Scenario, f: Formation, opts: WorldOptions, mesh: Mesh) -> None:
        if opts.engine not in ("lockstep", "realtime"):
            raise ValueError(f"bad engine {opts.engine!r}")
        self.s, self.f, self.opts, self.mesh = s, f, opts, mesh
        self.keys = mesh.keys
        self.loop = asyncio.get_running_loop()
        self.sim = WorldSim(s, f, record=True)
        n = f.n
        self.ids = tuple(int(i) for i in f.ids)
        self.index = {uid: i for i, uid in enumerate(self.ids)}
        self.alive = np.ones(n, dtype=bool)
        self.up: set[int] = set()
        self.lost: dict[int, float] = {}  # held lost now: uav -> since (s)
        self.lost_log: list[dict[str, Any]] = []  # every loss, as metrics.json's ``lost``
        self.events: list[dict[str, Any]] = []
        self.schedule = process_schedule(s, f, self.sim.n_ticks)  # tick -> [(kind, uav)]
        self.restarting: dict[int, asyncio.Event] = {}  # a fresh agent asked for: token seen
        self._bg: set[asyncio.Task[Any]] = set()
        self.track_faults = s.fault_config() is not None
        self.link_counters: dict[str, dict[str, int]] = {}
        self.stale_ticks = np.zeros(n, dtype=np.int64)
        self._was_stale = np.zeros(n, dtype=bool)
        self._stale_now: dict[int, tuple[int, bool]] = {}  # uav -> (seq, stale) of its state
        self.follower = np.ones(n, dtype=bool)
        self.follower[f.root] = False
        self.cmd = np.zeros((n, 3))
        self.mode = np.full(n, int(Mode.WAITING), dtype=int)
        self.mode[f.root] = int(Mode.LEADER)
        self.target = self.sim.p.copy()
        self.a_m = np.zeros(n)
        self.cmd_seq = np.full(n, -1, dtype=np.int64)
        self.rejected = dict.fromkeys(REJECT_KINDS, 0)
        self.reports: dict[int, AgentReport] = {}
        self.k = -1
        self.pending: set[int] = set()
        self._tick_done: asyncio.Future[None] | None = None
        self._all_up = asyncio.Event()
        self._reports_in = asyncio.Event()
        self._obs_dicts = [dict(d, id=int(i)) for i, d in
                           zip(self.sim.obstacles.ids, self.sim.obstacles.to_dicts(), strict=True)]
        self._last_obs: list[tuple[int, ...] | None] = [None] * n  # sensed set last sent
        self._obs_seq = [0] * n  # seq of the obstacles message in force, per UAV
        self._obs_t = [0.0] * n  # and its time, s
        self.resends = 0
        self.late_ticks = 0
        self.finished = False  # the last tick is done: agents leaving now are not lost
        mesh.reliable = opts.engine == "lockstep"
        self._pub_pose = [mesh.publisher(self.keys.pose(u)) for u in self.ids]
        mesh.reliable = True  # rare and needed: obstacles (sent on change) and ticks never drop
        self._pub_obs = [mesh.publisher(self.keys.obstacles(u)) for u in self.ids]
        self._pub_tick = mesh.publisher(self.keys.tick)

    # ------------------------------------------------------------ inputs
    def config_reply(self) -> RunConfig:
        return RunConfig(self.keys.run, self.opts.engine, self.s.to_toml_dict(), self.s.source,
                         self.f.to_toml_dict(), self.ids)

    def on_query(self, query: Any, _: None) -> None:
        try:
            query.reply(self.keys.config, codec.encode(self.config_reply()))
        finally:
            query.drop()

    def _reject(self, e: DecodeError) -> None:
        kind = e.kind if e.kind in self.rejected else "unknown"
        self.rejected[kind] += 1
        n = sum(self.rejected.values())
        if n <= 20 or n % 1000 == 0:
            log.warning("rejected message (%d so far): %s", n, e)

    def on_data(self, key: str, payload: bytes) -> None:
        try:
            kind, uid, msg = codec.decode_keyed(self.keys.parse(key), key, payload, self.index)
        except DecodeError as e:
            self._reject(e)
            return
        if kind == "cmd":
            self._on_cmd(msg)
        elif kind == "state":
            self._stale_now[msg.uav] = (msg.seq, bool(msg.stale))
        elif kind == "report":
            self.reports[msg.uav] = msg
            if all(u in self.reports or u in self.lost for u in self.ids):
                self._reports_in.set()

    def _on_cmd(self, msg: CommandReport) -> None:
        i = self.index[msg.uav]
        if not self.alive[i]:
            return
        if self.opts.engine == "lockstep":
            if msg.seq != self.k or msg.uav not in self.pending:
                return
            self._store(i, msg)
            self.pending.discard(msg.uav)
            self._maybe_tick_done()
        elif msg.seq >= self.cmd_seq[i]:
            self._store(i, msg)

    def _store(self, i: int, msg: CommandReport) -> None:
        self.cmd[i] = (msg.vx_mps, msg.vy_mps, msg.w_radps)
        self.mode[i] = msg.mode
        self.a_m[i] = msg.a_m
        self.target[i] = (msg.target_x_m, msg.target_y_m)
        self.cmd_seq[i] = msg.seq

    def _maybe_tick_done(self) -> None:
        fut = self._tick_done
        if not self.pending and fut is not None and not fut.done():
            fut.set_result(None)

    def on_alive(self, key: str, alive: bool) -> None:
        who = self.keys.parse_alive(key)
        if not isinstance(who, int) or who not in self.index:
            return
        if alive:
            if who in self.restarting:
                log.info("uav %d: the restarted agent is up", who)
                self.restarting[who].set()
                return
            if who in self.lost:
                log.warning("uav %d is back but stays lost (only a [[faults.process]] restart "
                            "re-admits a UAV)", who)
                return
            self.up.add(who)
            if len(self.up) == len(self.ids):
                self._all_up.set()
        elif who in self.up and who not in self.lost and not self.finished:
            self._mark_lost(who)

    def _mark_lost(self, uid: int) -> None:
        i = self.index[uid]
        t = round(self.sim.t, 9)
        self.lost[uid] = t
        self.lost_log.append({"uav": uid, "t_s": t})
        self.alive[i] = False
        self.cmd[i] = 0.0  # a lost UAV hovers
        self.mode[i] = int(Mode.WAITING)
        self.a_m[i] = 0.0
        log.warning("uav %d lost at t = %.3f s (tick %d): its command is zeroed", uid, t, self.k)
        if self.pending:
            self.pending.discard(uid)
            if self.k >= 0:  # tell the waiting followers now (same tick, updated lost list)
                self._pub_tick.put(codec.encode(self._tick_msg(self.k, self.sim.t)))
            self._maybe_tick_done()
        if all(u in self.reports or u in self.lost for u in self.ids):
            self._reports_in.set()

    # ------------------------------------------------------------ process faults
    def _ask_launcher(self, op: str, uid: int, timeout_s: float) -> asyncio.Task[list[bytes]]:
        """``get`` the launcher's ``kill``/``restart`` of agent ``uid`` (in a thread)."""
        task = self.loop.create_task(asyncio.to_thread(
            get_blocking, self.mesh.session, self.keys.launcher(op, uid), timeout_s))
        self._bg.add(task)
        task.add_done_callback(self._bg.discard)
        return task

    async def _fault_kill(self, uid: int, *, wait: bool) -> None:
        """``[[faults.process]]`` kill at this tick: lost now (before the tick is published:
        no pose, no wait, zero command), and its process SIGKILLed by the launcher."""
        if not self.alive[self.index[uid]]:
            return
        t = round(self.sim.t, 9)
        self._mark_lost(uid)
        self.events.append({"t_s": t, "text": f"uav {uid}: agent killed"})
        task = self._ask_launcher("kill", uid, KILL_WAIT_S)
        if wait:
            replies = await asyncio.wait({task}, timeout=KILL_WAIT_S + 1.0)
            if not replies[0] or task.result() != [b"ok"]:
                log.warning("uav %d: the launcher did not confirm its SIGKILL (no launcher? "
                            "run by hand): it is held lost and leaves by itself", uid)

    def _fault_restart_ask(self, uid: int) -> asyncio.Event | None:
        if uid not in self.lost or uid in self.restarting:
            return self.restarting.get(uid)
        ev = self.restarting[uid] = asyncio.Event()
        self._ask_launcher("restart", uid, self.opts.timeout_s)
        return ev

    def _readmit(self, uid: int) -> None:
        """The restarted agent is up: not lost from this tick on; it starts afresh."""
        i = self.index[uid]
        self.restarting.pop(uid, None)
        self.lost.pop(uid, None)
        self.alive[i] = True
        self.cmd[i] = 0.0
        self.cmd_seq[i] = -1
        self.a_m[i] = 0.0
        self._last_obs[i] = None  # the fresh process holds no obstacle set: send it again
        self._stale_now.pop(uid, None)
        t = round(self.sim.t, 9)
        self.events.append({"t_s": t, "text": f"uav {uid}: agent restarted"})
        log.warning("uav %d: restarted agent taken back at t = %.3f s (tick %d)", uid, t, self.k)

    async def _process_faults_lockstep(self, k: int) -> None:
        """Before tick k is published: its kills and restarts (as ``_run_faulted`` at t_k),
        and, for a restart due at tick k+1, the fresh agent started and awaited now, so it
        is subscribed when its leaders publish the states of seq k it will step on."""
        for kind, uid in self.schedule.get(k, ()):
            if kind == "kill":
                await self._fault_kill(uid, wait=True)
            elif kind == "restart" and uid in self.lost:
                ev = self.restarting.get(uid)
                if ev is not None and ev.is_set():
                    self._readmit(uid)
        for kind, uid in self.schedule.get(k + 1, ()):
            if kind != "restart" or uid not in self.lost:
                continue
            ev = self._fault_restart_ask(uid)
            if ev is None:
                continue
            waiter = asyncio.ensure_future(ev.wait())
            try:
                await asyncio.wait({waiter}, timeout=self.opts.timeout_s)
            finally:
                waiter.cancel()
            if not ev.is_set():
                log.warning("uav %d: no restarted agent within %g s: it stays lost", uid,
                            self.opts.timeout_s)
                self.restarting.pop(uid, None)

    async def _process_faults_realtime(self) -> None:
        """Realtime: kills and restart requests at the wall time of their tick; a restarted
        agent is taken back at the first tick after its token is up."""
        for uid, ev in list(self.restarting.items()):
            if ev.is_set():
                self._readmit(uid)
        for kind, uid in self.schedule.get(self.k, ()):
            if kind == "kill":
                await self._fault_kill(uid, wait=False)
            elif kind == "restart":
                self._fault_restart_ask(uid)

    def _count_stale(self) -> None:
        """Tick k: live followers whose state of seq k names a stale leader (the state is
        published before the command, so in lockstep it is here by now)."""
        stale = np.zeros_like(self._was_stale)
        for i, uid in enumerate(self.ids):
            got = self._stale_now.get(uid)
            if got is not None and self.alive[i] and self.follower[i]:
                stale[i] = got[1] if self.opts.engine == "realtime" or got[0] == self.k else False
        self.stale_ticks += stale
        t = round(self.sim.t, 9)
        for i in np.flatnonzero(stale != self._was_stale):
            self.events.append({"t_s": t, "text": f"uav {self.ids[i]}: leader link "
                                + ("stale" if stale[i] else "fresh again")})
        self._was_stale = stale

    # ------------------------------------------------------------ outputs
    def _tick_msg(self, k: int, t: float, done: bool = False) -> TickMsg:
        return TickMsg(k, t, tuple(sorted(self.lost)), done)

    def publish_tick(self, k: int, sensed: np.ndarray, *, only: set[int] | None = None) -> None:
        """Tick k: the obstacles of every live UAV whose sensed set changed (all of them
        again for ``only``: a repeat), every pose, then the tick."""
        sim = self.sim
        t = sim.t
        p, psi = sim.p, sim.psi
        for i, uid in enumerate(self.ids):
            if not self.alive[i] or (only is not None and uid not in only):
                continue
            seen = tuple(np.flatnonzero(sensed[i]).tolist()) if sensed.shape[1] else ()
            if seen != self._last_obs[i] or only is not None:
                if seen != self._last_obs[i]:
                    self._last_obs[i] = seen
                    self._obs_seq[i] = k
                    self._obs_t[i] = t
                obs = tuple(self._obs_dicts[m] for m in seen)
                self._pub_obs[i].put(codec.encode(
                    ObstaclesMsg(uid, self._obs_seq[i], self._obs_t[i], obs)))
            self._pub_pose[i].put(codec.encode(WorldPose(
                uid, k, t, float(p[i, 0]), float(p[i, 1]), float(psi[i]), self._obs_seq[i])))
        self._pub_tick.put(codec.encode(self._tick_msg(k, t)))

    def _record_and_advance(self, clearance: np.ndarray | None) -> None:
        if self.track_faults:
            self._count_stale()
        dead = ~self.alive
        if dead.any():
            self.cmd[dead] = 0.0
            self.target[dead] = self.sim.p[dead]
        self.sim.record(clearance, self.mode, self.target, self.a_m, self.cmd)
        self.sim.advance(self.cmd)

    # ------------------------------------------------------------ the loops
    async def wait_for_agents(self) -> None:
        try:
            await asyncio.wait_for(self._all_up.wait(), self.opts.timeout_s)
        except TimeoutError:
            missing = [u for u in self.ids if u not in self.up]
            raise RuntimeFailure(f"start-up: agents {missing} did not come up within "
                                 f"{self.opts.timeout_s:g} s (no token under "
                                 f"{self.keys.prefix}/alive/uav/)") from None
        log.info("all %d agents up", len(self.ids))

    async def run_lockstep(self) -> None:
        sim = self.sim
        loop = self.loop
        for k in range(sim.n_ticks):
            self.k = k
            if self.schedule:
                await self._process_faults_lockstep(k)
            clearance, sensed = sim.sense()
            self.pending = {u for i, u in enumerate(self.ids) if self.alive[i]}
            fut = self._tick_done = loop.create_future()
            self.publish_tick(k, sensed)
            timer = loop.call_later(RESEND_S, self._resend, k, sensed)
            if self.pending:
                await fut
            timer.cancel()
            self._record_and_advance(clearance)
            if k % 500 == 0:
                log.info("tick %d / %d", k, sim.n_ticks)
            # yield every tick: with no live agent left nothing above awaits, and the
            # loop must still run signal handlers (SIGTERM) and the inbox
            await asyncio.sleep(0)

    def _resend(self, k: int, sensed: np.ndarray) -> None:
        if self.k != k or not self.pending:
            return
        self.resends += 1
        log.warning("tick %d: no command yet from %s after %.1f s: publishing the tick again",
                    k, sorted(self.pending), RESEND_S * self.resends)
        self.publish_tick(k, sensed, only=set(self.pending))
        self.loop.call_later(RESEND_S, self._resend, k, sensed)

    async def run_realtime(self) -> None:
        sim = self.sim
        loop = self.loop
        dt = sim.dt
        t0 = loop.time()
        for k in range(sim.n_ticks):
            self.k = k
            due = t0 + k * dt
            delay = due - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            elif delay < -dt:
                self.late_ticks += 1
            if self.schedule or self.restarting:
                await self._process_faults_realtime()
            clearance, sensed = sim.sense()
            self.publish_tick(k, sensed)
            self._record_and_advance(clearance)
            if k % 500 == 0:
                log.info("tick %d / %d (%.1f ms behind the wall clock)", k, sim.n_ticks,
                         max(0.0, -delay) * 1e3)

    async def collect_fault_counters(self) -> None:
        """Every live agent's fault-layer link counters (the layer sits in the agents, on
        receive), fetched before ``done`` while they are all still up."""
        import msgpack

        if not self.track_faults:
            return
        self.link_counters = {}
        replies = await asyncio.to_thread(get_blocking, self.mesh.session,
                                          self.keys.agent_faults("*"), REPORT_WAIT_S)
        for p in replies:
            try:
                m = msgpack.unpackb(p, raw=False)
                links = m["links"]
                assert m.get("v") == 1 and m.get("kind") == "faults" and isinstance(links, dict)
                for name, c in links.items():
                    self.link_counters[str(name)] = {str(k): int(v) for k, v in c.items()}
            except Exception:  # noqa: BLE001 - a bad reply is dropped and counted
                self.rejected["unknown"] += 1

    def fault_metrics(self) -> dict[str, Any]:
        """The faulted-run keys of the in-process engine's ``_run_faulted``."""
        from faults.layer import COUNTERS

        links = dict(sorted(self.link_counters.items(),
                            key=lambda kv: tuple(int(x) for x in kv[0].split("->"))))
        tot = dict.fromkeys(COUNTERS, 0)
        for c in links.values():
            for k, v in c.items():
                tot[k] = tot.get(k, 0) + v
        n_fol = int(self.follower.sum())
        fol_ticks = max(1, n_fol * self.sim.n_ticks)
        dt = self.sim.dt
        return {
            "events": sorted(self.events, key=lambda e: e["t_s"]),
            "faults": {"links": links, "totals": tot},
            "lost_messages": int(tot.get("lost", 0) + tot.get("partitioned", 0)),
            "stale_fraction": round(float(self.stale_ticks.sum()) / fol_ticks, 9),
            "stale_time_s": {str(self.ids[i]): round(float(self.stale_ticks[i]) * dt, 9)
                             for i in range(len(self.ids)) if self.stale_ticks[i]},
        }

    async def finish(self) -> None:
        await self.collect_fault_counters()
        self.finished = True
        self._pub_tick.put(codec.encode(self._tick_msg(self.sim.n_ticks, self.sim.t, done=True)))
        # asyncio.wait, not wait_for: wait_for can swallow a cancellation (3.11) that
        # arrives as the inner wait completes; wait lets it through
        waiter = asyncio.ensure_future(self._reports_in.wait())
        try:
            await asyncio.wait({waiter}, timeout=REPORT_WAIT_S)
        finally:
            waiter.cancel()
        missing = [u for u in self.ids if u not in self.reports and u not in self.lost]
        if missing:
            log.warning("no end-of-run report from %s", missing)

    # ------------------------------------------------------------ result
    def runtime_stats(self, wall_s: float) -> dict[str, Any]:
        agents: dict[str, Any] = {}
        lat: list[float] = []
        rx: list[float] = []
        for uid in self.ids:
            r = self.reports.get(uid)
            if r is None:
                continue
            lat.extend(r.latency_us)
            rx.extend(r.rx_latency_us)
            agents[str(uid)] = {
                "steps": r.steps, "deadline_misses": r.deadline_misses,
                "step_p99_ms": round(r.step_p99_ms, 6), "cpu_s": round(r.cpu_s, 3),
                "rss_mb": round(r.rss_mb, 2), "rejected": r.rejected,
                "loop_cpu_pct": round(100.0 * r.loop_cpu_s / r.loop_s, 2) if r.loop_s > 0 else None,
            }
        a, b = np.asarray(lat), np.asarray(rx)
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return {
            "wall_s": round(wall_s, 3),
            "world_cpu_s": round(ru.ru_utime + ru.ru_stime, 3),
            "ticks": int(self.sim.k),
            "resent_ticks": self.resends,
            "late_ticks": self.late_ticks,
            "leader_state_latency_us": _pcts(a),  # publish -> the follower's event loop
            "leader_state_rx_latency_us": _pcts(b),  # publish -> the follower's process
            "agents": agents,
        }

    def result(self, wall_s: float) -> RunResult:
        rec = self.sim.recorder
        assert rec is not None
        rec.trim()
        f = self.f
        metrics = compute_metrics(rec, f, d_safe_m=self.s.avoidance.d_safe_m)
        extra: dict[str, Any] = {"lost": list(self.lost_log),
                                 "rejected_messages": dict(self.rejected),
                                 "runtime": self.runtime_stats(wall_s)}
        if self.track_faults:
            extra.update(self.fault_metrics())
        return RunResult(self.s, f, rec, metrics, self.opts.engine, self.sim.obstacles.to_dicts(),
                         extra)


def process_schedule(s: Scenario, f: Formation, n_ticks: int) -> dict[int, list[tuple[str, int]]]:
    """``[[faults.process]]`` events by tick: those ``FaultLayer.process_events(t_k)``
    returns at tick k, exactly as the in-process engine fires them."""
    fc = s.fault_config()
    if fc is None or not fc.processes:
        return {}
    from faults.layer import FaultLayer

    layer = FaultLayer(fc, f.ids, [int(x) for x in f.layer], s.seed)
    out: dict[int, list[tuple[str, int]]] = {}
    for k in range(n_ticks):
        ev = layer.process_events(k * s.dt_s)
        if ev:
            out[k] = ev
        if layer._next_event >= len(layer._events):
            break
    return out


def _pcts(a: np.ndarray) -> dict[str, Any] | None:
    if not a.size:
        return None
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 1),
            "p99": round(float(np.percentile(a, 99)), 1)}


async def _run(s: Scenario, opts: WorldOptions) -> RunResult:
    loop = asyncio.get_running_loop()
    keys = Keys(opts.run)
    f = s.load_formation()
    mesh = Mesh.open(keys, loop, connect=opts.connect,
                     connect_timeout_ms=int(opts.timeout_s * 1000))
    try:
        node = WorldNode(s, f, opts, mesh)
        mesh.subscribe(keys.all, node.on_data, remote_only=True)
        mesh.watch_liveliness(f"{keys.prefix}/alive/uav/*", node.on_alive)
        mesh.queryable(keys.config, node.on_query)
        mesh.token(keys.alive_world)
        log.info("world up: run %s, %s, %d UAVs, %d ticks", opts.run, opts.engine, f.n,
                 node.sim.n_ticks)
        await node.wait_for_agents()
        w0 = time.perf_counter()
        if opts.engine == "lockstep":
            await node.run_lockstep()
        else:
            await node.run_realtime()
        wall = time.perf_counter() - w0
        log.info("%d ticks in %.2f s wall (%.1fx real time), %d resent, lost %s", node.sim.k, wall,
                 node.sim.k * node.sim.dt / max(wall, 1e-9), node.resends, node.lost or "none")
        await node.finish()
        return node.result(wall)
    finally:
        mesh.close()


def write_result(r: RunResult, opts: WorldOptions) -> Path | None:
    if opts.out is None:
        return None
    from swarm.rundir import write_run_dir

    writers = []
    if opts.record:
        try:
            from swarm.recording import rrd_writer  # type: ignore[import-not-found]
        except ModuleNotFoundError:
            pass
        else:
            writers.append(rrd_writer())
    return write_run_dir(r, opts.out, opts.argv, figures=opts.figures, writers=writers)


async def _amain(s: Scenario, opts: WorldOptions) -> int:
    from swarm.runtime import until_signal

    r, sig = await until_signal(_run(s, opts))
    if sig:
        log.info("stopped by signal %d: no run directory written", sig)
        return 128 + sig
    out = await asyncio.to_thread(write_result, r, opts)
    if out is not None:
        log.info("run directory written: %s", out)
    return 0


def run_world(s: Scenario, opts: WorldOptions) -> int:
    """Run the world to the end of the scenario; the exit status."""
    from swarm.runtime import die_with_parent

    die_with_parent()
    try:
        return asyncio.run(_amain(s, opts))
    except (RuntimeFailure, ConnectionError) as e:
        log.error("%s", e)
        return 1
