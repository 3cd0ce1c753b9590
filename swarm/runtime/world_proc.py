"""The world process: the zenoh/asyncio shell around :class:`world.node.WorldNode`.

It opens one client session, answers the run's config on ``world/config``, feeds the
node every sample under ``swarm/<run>/**`` (decoded by :mod:`swarm.wire.codec`; an
invalid one is counted, never raised) and every liveliness change of the agents,
performs what :meth:`~world.node.WorldNode.poll` returns (publishing, the launcher's
queries) and wakes the node at its :meth:`~world.node.WorldNode.timer`. At the end it
writes the run directory in the in-process format, plus ``lost``,
``rejected_messages`` and ``runtime``, and exits with status 1 if the run's verdict is
``failed`` (the run directory is written all the same: it says why).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import resource
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm.core.config import Scenario
from swarm.core.enums import Engine
from swarm.core.errors import ConfigError, DecodeError, OutputError, RuntimeFailure
from swarm.core.messages import NeighborsMsg, ObstaclesMsg, TickMsg, WorldPose
from swarm.output.rundir import write_run_dir
from swarm.runtime.lifecycle import die_with_parent, until_signal
from swarm.wire import codec
from swarm.wire.keys import Key
from swarm.wire.transport import Keys, Mesh, get_blocking, liveliness_keys
from world.node import REJECT_KINDS, AskLauncher, CollectCounters, PoseRows, Send, WorldNode
from world.result import RunResult

log = logging.getLogger(__name__)


@dataclass
class WorldOptions:
    engine: Engine
    run: str
    connect: Sequence[str]
    out: Path | None = None
    argv: list[str] = field(default_factory=list)
    figures: bool = True
    record: bool = True
    timeout_s: float = 60.0  # start-up: every agent's token within this
    key: Key | None = None  # credentials for a secured router
    wire: str = "per-uav"  # or "batched": one message per agent process and tick each way
    groups: tuple[tuple[int, ...], ...] = ()  # batched: the UAVs of each agent process
    token_grace_s: float = 0.0  # a UAV's token gone is a lost UAV only if not back within this, s


class WorldShell:
    """Zenoh around a :class:`WorldNode`: decode, feed, wake, perform."""

    def __init__(self, s: Scenario, opts: WorldOptions, mesh: Mesh) -> None:
        self.loop = asyncio.get_running_loop()
        self.mesh = mesh
        self.keys = mesh.keys
        self.node = WorldNode(s, s.flight_formation, opts.run, opts.engine, timeout_s=opts.timeout_s,
                              record=True, world_id=str(mesh.session.zid()),
                              token_grace_s=opts.token_grace_s)
        lockstep = opts.engine is Engine.LOCKSTEP
        ids = self.node.ids
        # lockstep: nothing may be lost; realtime: poses drop under congestion (newest wins),
        # obstacle sets (sent on change) and ticks never do
        self.batched = opts.wire == "batched"
        per_uav = () if self.batched else ids
        self._pub_pose = {u: mesh.publisher(self.keys.pose(u), reliable=lockstep) for u in per_uav}
        self._pub_obs = {u: mesh.publisher(self.keys.obstacles(u), reliable=True) for u in ids}
        self._pub_nb = ({u: mesh.publisher(self.keys.neighbors(u), reliable=lockstep) for u in per_uav}
                        if s.safety.enabled else {})
        self._pub_tick = mesh.publisher(self.keys.tick, reliable=True)
        # the batched wire (docs/PROTOCOL.md, "Batched wire"): the node's poses (its
        # PoseRows) and neighbours of a tick go out as one message per agent process, before
        # the tick
        self.groups = opts.groups
        self._group_of = {u: codec.group_key(g) for g in opts.groups for u in g} if self.batched else {}
        self._pub_group = {gid: mesh.publisher(self.keys.group(gid, "poses"), reliable=lockstep)
                           for gid in dict.fromkeys(self._group_of.values())}
        self._nbs: dict[str, list[NeighborsMsg]] = {}  # the tick's neighbours, by group
        # each group's formation indices, in formation order (the order of its batch's poses)
        index = self.node.index
        self._group_rows = ({codec.group_key(g): sorted(index[u] for u in g) for g in opts.groups}
                            if self.batched else {})
        self._rows: PoseRows | None = None  # the tick's poses, put in the batches with it
        self.node.pose_rows = self.batched
        self._config: tuple[int, bytes] | None = None  # the config reply of a tick, encoded
        self._wake: asyncio.Future[None] | None = None
        self._bg: set[asyncio.Task[Any]] = set()
        self.error: BaseException | None = None

    # ---- handlers (event loop thread)
    def _poke(self, wake: bool) -> None:
        if wake and self._wake is not None and not self._wake.done():
            self._wake.set_result(None)

    def on_data(self, key: str, payload: bytes) -> None:
        node = self.node
        try:
            kind, _, msg = codec.decode_keyed(self.keys.parse(key), key, payload, node.index, columns=True)
        except DecodeError as e:
            node.on_reject(e.kind, str(e))
            return
        if kind == "poses":  # the world's own batches (a monitor's kind): not its input
            return
        if kind == "cmds":  # one agent process's commands: each as its uav/<id>/cmd would be
            self._poke(node.on_cmd_columns(msg, now=self.loop.time()))
            return
        if kind == "states":  # a process's states (the stale ledger): each as on uav/<id>/state
            now = self.loop.time()
            self._poke(any([node.on_message("state", st, now=now) for st in msg.states]))
            return
        self._poke(node.on_message(kind, msg, now=self.loop.time()))

    def on_alive(self, key: str, alive: bool) -> None:
        self._poke(self.node.on_alive(self.keys.parse_alive(key), alive, now=self.loop.time()))

    def on_world_id(self, key: str, alive: bool) -> None:
        self._poke(self.node.on_world_id(key.rsplit("/", 1)[-1], alive, now=self.loop.time()))

    def on_error(self, e: BaseException) -> None:
        """A handler raised: the world's logic is broken; the run fails rather than go on."""
        log.error("the world's logic failed: %r", e, exc_info=e)
        self.error = e
        self._poke(True)

    def on_query(self, query: Any, _: None) -> None:
        try:
            k = self.node.k  # the reply names the tick; the rest is the run's (encoded once)
            if self._config is None or self._config[0] != k:
                cfg = self.node.config_reply()
                if self.batched:
                    cfg = dataclasses.replace(cfg, wire="batched", groups=self.groups)
                self._config = k, codec.encode(cfg)
            query.reply(self.keys.config, self._config[1])
        finally:
            query.drop()

    # ---- actions
    def _perform(self, a: Send | AskLauncher | CollectCounters) -> None:
        if isinstance(a, Send):
            m = a.msg
            if isinstance(m, PoseRows):
                self._rows = m
            elif isinstance(m, WorldPose):  # the per-UAV wire (batched: PoseRows)
                self._pub_pose[m.uav].put(codec.encode(m))
            elif isinstance(m, ObstaclesMsg):
                self._pub_obs[m.uav].put(codec.encode(m))
            elif isinstance(m, NeighborsMsg):
                if self.batched:
                    self._nbs.setdefault(self._group_of[m.uav], []).append(m)
                else:
                    self._pub_nb[m.uav].put(codec.encode(m))
            else:
                assert isinstance(m, TickMsg)
                if self._rows is not None:
                    self._put_rows(self._rows)
                    self._rows = None
                self._pub_tick.put(codec.encode(m))
        elif isinstance(a, AskLauncher):
            self._background(self._ask_launcher(a))
        else:
            self._background(self._collect(a))

    def _put_rows(self, r: PoseRows) -> None:
        """The tick's poses (and the neighbours gathered for it) as one batch per group
        that has any, its columns read from the world's rows (docs/PROTOCOL.md, "Batched
        wire"). The node sends a UAV's neighbours only with its pose: none is left over."""
        ids = self.node.ids
        sent = [False] * len(ids)
        for i in r.rows:
            sent[i] = True
        for gid, rows in self._group_rows.items():
            sel = [i for i in rows if sent[i]]
            if sel:
                self._pub_group[gid].put(codec.encode_poses(r.seq, r.t_s, r.columns(ids, sel),
                                                            self._nbs.pop(gid, [])))
        assert not self._nbs, f"neighbours without a pose: {sorted(self._nbs)}"

    def _background(self, coro: Any) -> None:
        task = self.loop.create_task(coro)
        self._bg.add(task)
        task.add_done_callback(self._bg.discard)

    async def _ask_launcher(self, a: AskLauncher) -> None:
        replies = await asyncio.to_thread(get_blocking, self.mesh.session,
                                          self.keys.launcher(a.op, a.uav), a.timeout_s)
        self._poke(self.node.on_launcher_reply(a.op, a.uav, replies == [b"ok"],
                                               now=self.loop.time()))

    async def _collect(self, a: CollectCounters) -> None:
        """Every live agent's fault-layer link counters (the layer sits in the agents, on
        receive), fetched before ``done`` while they are all still up."""
        replies = await asyncio.to_thread(get_blocking, self.mesh.session,
                                          self.keys.agent_faults("*"), a.timeout_s)
        now = self.loop.time()
        for p in replies:
            self.node.on_fault_counters(codec.decode_fault_counters(p), now=now)
        self._poke(self.node.counters_collected(now=now))

    # ---- the loop
    async def run(self) -> RunResult:
        node, loop = self.node, self.loop
        log.info("world up: run %s, %s, %d UAVs, %d ticks", node.run, node.engine, len(node.ids),
                 node.sim.n_ticks)
        w0: float | None = None
        while True:
            self._wake = loop.create_future()
            self.mesh.inbox.poll()  # realtime: the commands and states that came since the last tick
            for a in node.poll(loop.time()):
                self._perform(a)
            if w0 is None and node.ticking:
                w0 = time.perf_counter()
            if self.error is not None:
                raise RuntimeFailure(f"the world's logic failed: {self.error!r}")
            if node.finished:
                break
            t = node.timer()
            if t == -math.inf:  # more to do at once: let the loop run (signals, inbox), then go on
                await asyncio.sleep(0)
                continue
            timer = loop.call_at(t, self._poke, True) if t is not None else None
            try:
                await self._wake
            finally:
                if timer is not None:
                    timer.cancel()
        node.check()
        wall = time.perf_counter() - (w0 if w0 is not None else time.perf_counter())
        log.info("%d ticks in %.2f s wall (%.1fx real time)", node.k, wall,
                 node.k * node.sim.dt / max(wall, 1e-9))
        ru = resource.getrusage(resource.RUSAGE_SELF)
        drops = self.mesh.inbox.counts()
        for kind, n in drops["oversize"].items():  # too large to read: rejected unread
            node.ledger.reject(kind if kind in REJECT_KINDS else "unknown", n)
        return node.result({"wall_s": round(wall, 3),
                            "world_cpu_s": round(ru.ru_utime + ru.ru_stime, 3),
                            "superseded": drops["superseded"], "queue_overflow": drops["overflow"]})


async def _run(s: Scenario, opts: WorldOptions) -> RunResult:
    loop = asyncio.get_running_loop()
    keys = Keys(opts.run)
    mesh = Mesh.open(keys, loop, connect=opts.connect, connect_timeout_ms=int(opts.timeout_s * 1000),
                     key=opts.key)
    try:
        others = await asyncio.to_thread(liveliness_keys, mesh.session, keys.alive_world_ids)
        if others:  # one world per run id: refuse to start beside another
            raise ConfigError("--run", opts.run, f"already has a world ({', '.join(others)}): "
                              "choose another run id")
        shell = WorldShell(s, opts, mesh)
        mesh.inbox.on_error = shell.on_error
        # what the world takes in: the agents' commands (per UAV, or a process's batch),
        # their reports, another world's tick, and with a [faults] table their states (the
        # stale-link ledger); not every state of every UAV each tick, which it would only
        # check (their receivers check them), nor what else is put under the run (a
        # monitor counts that). Lockstep: every message, in order (nothing may be lost),
        # each waking the world; realtime: the newest per key, the commands and states
        # read at each tick (one wake-up a tick, not one per UAV)
        lockstep = opts.engine is Engine.LOCKSTEP
        for key in world_inputs(keys, stale_ledger=s.faults is not None):
            mesh.subscribe(key, shell.on_data, remote_only=True, every=lockstep,
                           wake=True if lockstep else _wakes_world)
        mesh.watch_liveliness(f"{keys.prefix}/alive/uav/*", shell.on_alive)
        mesh.watch_liveliness(keys.alive_world_ids, shell.on_world_id)
        mesh.queryable(keys.config, shell.on_query)
        mesh.token(keys.alive_world_id(str(mesh.session.zid())))
        mesh.token(keys.alive_world)
        return await shell.run()
    finally:
        mesh.close()


def world_inputs(keys: Keys, *, stale_ledger: bool) -> list[str]:
    """The key expressions the world subscribes to (docs/PROTOCOL.md, "Keys"). With the
    stale-link ledger, the whole run on one subscription: a UAV's state of tick k must
    reach the world before its command of tick k, and zenoh keeps that order within one
    subscriber only (on two, the ledger was seen to differ from the in-process engine's)."""
    p = keys.prefix
    if stale_ledger:
        return [keys.all]
    return [f"{p}/uav/*/cmd", f"{p}/group/*/cmds", f"{p}/uav/*/report", keys.tick]


def _wakes_world(key: str) -> bool:
    """Realtime: a sample that wakes the world at once (a report, a stray tick, ...); the
    agents' commands and states wait for its next tick."""
    return not key.endswith(("/cmd", "/state", "/cmds"))


def write_result(r: RunResult, opts: WorldOptions) -> Path | None:
    if opts.out is None:
        return None
    writers: list[Any] = []
    if opts.record:  # rerun: loaded only to write a recording (about 1 s)
        from swarm.output.recording import rrd_writer

        writers.append(rrd_writer())
    return write_run_dir(r, opts.out, opts.argv, figures=opts.figures, writers=writers)


async def _amain(s: Scenario, opts: WorldOptions) -> int:
    r, sig = await until_signal(_run(s, opts))
    if sig:
        log.info("stopped by signal %d: no run directory written", sig)
        return 128 + sig
    assert r is not None
    out = await asyncio.to_thread(write_result, r, opts)
    if out is not None:
        log.info("run directory written: %s", out)
    v = r.extra["verdict"]
    for why in v["reasons"]:
        (log.error if v["status"] == "failed" else log.warning)("verdict %s: %s", v["status"], why)
    return 1 if v["status"] == "failed" else 0


EXIT_OUTPUT = 3  # the run directory could not be written (a full disk, ...): one line on stderr


def run_world(s: Scenario, opts: WorldOptions) -> int:
    """Run the world to the end of the scenario; the exit status (1: the run failed,
    :data:`EXIT_OUTPUT`: its run directory could not be written)."""
    die_with_parent()
    try:
        return asyncio.run(_amain(s, opts))
    except (RuntimeFailure, ConnectionError) as e:
        log.error("%s", e)
        return 1
    except OutputError as e:
        log.error("%s", e)
        return EXIT_OUTPUT
