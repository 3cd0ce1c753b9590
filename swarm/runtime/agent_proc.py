"""The agent process: the zenoh/asyncio shell around :class:`~swarm.runtime.agent_node.AgentNode`.

One zenoh session; callbacks hand samples to the event loop; the node decides and the
shell publishes (docs/PROTOCOL.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import resource
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarm.core.config import Scenario
from swarm.core.errors import DecodeError, RuntimeFailure, SwarmError
from swarm.core.messages import AgentReport, CommandBatch, CommandReport, RunConfig, StateBatch, StateMsg
from swarm.runtime.agent_node import AgentNode, GroupCore, Outputs, first_listen, node_from_config
from swarm.runtime.lifecycle import die_with_parent, parent_alive, until_signal
from swarm.wire import codec
from swarm.wire.codec import resolve_config
from swarm.wire.keys import Key
from swarm.wire.transport import DEFAULT_LEASE_MS, Keys, Matching, Mesh, get_replies

log = logging.getLogger(__name__)

REPORT_LINGER_S = 10.0  # after its report, an agent waits at most this long for the world to leave
# control steps between two readings of the process's CPU clock for the report (one reading
# costs up to ~170 us beside zenoh's running threads: 0.8 % of a core at 50 Hz, each step)
CPU_MARK_EVERY = 50
# a process keeps the config replies it resolved for its agents, at most this many (one
# normally; another world's, a second one)
CONFIGS_HELD = 4
# realtime composed agents step as one batch on the process's one timer (0: each agent on
# its own timer, as before; for measurements: bench/bench_compose.py ``:e`` cases)
GROUP_TIMER = os.environ.get("SWARM_GROUP_TIMER", "1") != "0"
# 1: a realtime agent encodes and puts every state, also one no subscriber matches (before;
# for measurements: bench/bench_compose.py ``:u`` cases)
PUT_UNMATCHED = os.environ.get("SWARM_PUT_UNMATCHED", "0") == "1"


# ------------------------------------------------------------------ the asyncio shell
@dataclass
class AgentOptions:
    uav: int
    run: str
    connect: Sequence[str]
    timeout_s: float = 60.0
    lease_ms: int = DEFAULT_LEASE_MS
    key: Key | None = None  # credentials for a secured router
    # the world's token gone is the world gone only if not back within this, s (several
    # routers: a session failing over to another router drops and re-declares its tokens)
    token_grace_s: float = 0.0
    report_inbox: bool = True  # report the process's inbox drops (one agent of a composed process)


class AgentShell:
    """Zenoh around an :class:`AgentNode`: subscribe, decode, feed, step, publish."""

    def __init__(self, opts: AgentOptions, loop: asyncio.AbstractEventLoop) -> None:
        self.opts = opts
        self.loop = loop
        # what the process's agents share (:func:`_amain`): the batched wire, if the run uses
        # it; the lockstep group stepping as one batch (several agents); the agents by UAV id
        self.group: GroupWire | None = None
        self.composer: Composer | None = None
        self.peers: dict[int, AgentShell] = {}
        self.configs = ConfigMemo()  # the process's (:func:`_amain`)
        # the process's liveliness subscribers of the world's tokens, by key (:func:`_amain`)
        self.watches: dict[str, Liveliness] = {}
        self.keys = Keys(opts.run)
        self.node: AgentNode | None = None
        self.mesh: Mesh | None = None
        self.finished = asyncio.Event()
        self.world_up = asyncio.Event()
        self.world_left = asyncio.Event()  # the world's token went (for whatever reason)
        self.world_gone = False
        self.held_lost = False  # the world's tick lists this UAV as lost
        self.exit_reason = ""
        self.world_id: str | None = None  # the session id of the world whose config it flies
        self._world_timer: asyncio.TimerHandle | None = None  # leaving, unless the world is back
        self._world_gone_at = 0.0  # loop time at which the world's token went
        self._pub_cmd: Any = None
        self._pub_state: Any = None
        self._pub_report: Any = None
        self._pose_rx = 0.0  # loop time at which the newest pose arrived
        self.local_followers: list[AgentShell] = []  # agents of this process listening to this UAV
        self.handover: Handover | None = None  # the process's hand-over of states to them
        self._state_matched: Matching | None = None  # realtime: does a subscriber match the state?
        self._step_s: list[float] = []
        self.deadline_misses = 0
        self._first_step: tuple[float, float] | None = None  # (perf_counter, process CPU)
        self._last_step: tuple[float, float] | None = None
        self._marks = 0

    @property
    def live(self) -> bool:
        """It flies (its node exists) and has not finished."""
        return self.node is not None and not self.finished.is_set()

    # ---- handlers (event loop thread)
    def _reject(self, e: DecodeError) -> None:
        if self.node is not None:
            self.node.rejected[e.kind] += 1
            n = sum(self.node.rejected.values())
        else:
            n = 1
        if n <= 10 or n % 1000 == 0:
            log.warning("dropped invalid message (%d so far): %s", n, e)

    def _on_handler_error(self, e: BaseException) -> None:
        """A handler raised: this agent's logic is broken; it stops (exit 1) rather than
        hold its token with a dead control loop."""
        log.error("control logic failed: %r: leaving", e, exc_info=e)
        self.world_gone = True
        self.exit_reason = f"control logic failed: {e!r}"
        self.finished.set()

    def _on_world_id(self, key: str, alive: bool) -> None:
        """``alive/world-id/<zid>``: the identity of every world on this run id."""
        zid = key.rsplit("/", 1)[-1]
        if self.world_id is None or (self.node is not None and self.node.done):
            return
        if alive and zid != self.world_id:
            self.world_gone = True
            self.exit_reason = (f"a second world ({zid}) on run {self.opts.run!r}, which this agent "
                                f"joined with world {self.world_id}: leaving")
            self.finished.set()
        elif not alive and zid == self.world_id:
            self._after_grace(f"the world it joined ({zid}) is gone")
        elif alive and zid == self.world_id:
            self._world_back()

    def _on_world_alive(self, key: str, alive: bool) -> None:
        if self.keys.parse_alive(key) != "world":
            return
        if alive:
            self.world_up.set()
            self.world_left.clear()
            self._world_back()
            return
        self.world_left.set()
        if self.world_up.is_set() and not (self.node and self.node.done):
            self._after_grace("the world's liveliness token is gone")

    def _after_grace(self, reason: str) -> None:
        """The world's token (or identity token) went: the agent leaves, at once with one
        router, after :attr:`AgentOptions.token_grace_s` if it is not back by then."""
        grace = self.opts.token_grace_s
        if grace <= 0.0:
            self._leave(reason)
            return
        if self._world_timer is None:
            log.warning("%s: leaving unless it is back within %g s", reason, grace)
            self._world_gone_at = self.loop.time()
            self._world_timer = self.loop.call_later(grace, self._leave, reason)

    def _world_back(self) -> None:
        if self._world_timer is not None:
            self._world_timer.cancel()
            self._world_timer = None
            log.warning("the world's token is back after %.1f ms (a router failover?)",
                        1e3 * (self.loop.time() - self._world_gone_at))

    def _leave(self, reason: str) -> None:
        self._world_timer = None
        if self.node is not None and self.node.done:
            return
        self.world_gone = True
        self.exit_reason = reason
        self.finished.set()

    def _on_faults_query(self, query: Any, _: None) -> None:
        try:
            links = self.node.link.counters() if self.node is not None else {}
            query.reply(self.keys.agent_faults(self.opts.uav),
                        codec.encode_fault_counters(self.opts.uav, links))
        finally:
            query.drop()

    def _on_state(self, key: str, payload: bytes, rx_ns: int) -> None:
        """A leader's state, with the wall clock at which it reached this process."""
        self._on_data(key, payload, rx_ns)

    def _on_data(self, key: str, payload: bytes, rx_ns: int = 0) -> None:
        if self.node is None:
            return
        loop_ns = time.time_ns()
        kind, uid = self.keys.parse(key)
        try:
            msg = codec.decode(kind, payload, sender=uid)
        except DecodeError as e:
            self._reject(e)
            return
        self.on_message(kind, msg, rx_ns, loop_ns, payload)

    def on_message(self, kind: str, msg: Any, rx_ns: int = 0, loop_ns: int = 0,
                   payload: bytes | None = None, *, arrived: float | None = None) -> None:
        """A decoded message for this UAV (from its own keys, or an entry of its process's
        batch); ``payload``: its bytes (a leader's state: the fault layer may corrupt them);
        ``arrived``: its :meth:`_arrived` if known (one for a whole batch or hand-over)."""
        node = self.node
        if node is None:
            return
        if kind == "state":
            if msg.wall_ns:
                node.record_latency((loop_ns - msg.wall_ns) * 1e-3,
                                    (rx_ns - msg.wall_ns) * 1e-3 if rx_ns else None)
            # realtime: the agent's simulated time when it arrived (the fault layer's
            # delays count from there), not when the control period read it
            now = msg.t_s if node.lockstep else self._sim_now(self._arrived(rx_ns) if arrived is None else arrived)
            node.on_leader_state(msg, payload, now=now)
        elif kind == "pose":
            if node.on_pose(msg):
                self._pose_rx = self._arrived(rx_ns) if arrived is None else arrived
        elif kind == "obstacles":
            node.on_obstacles(msg)
        elif kind == "neighbors":
            node.on_neighbors(msg)
        elif kind == "tick":
            if (msg.lost or msg.rejoining) and self.group is not None:
                self.group.states_per_uav()  # who listens to whom changes from now on
            if node.uav in msg.lost and node.steps == 0:
                # a restarted process ([[faults.process]]) before the world takes it back
                node.on_tick(msg)
                node.skip_to(msg.seq + 1)
                return
            if node.uav in msg.lost:  # e.g. it froze past its lease and came back
                self.held_lost = True
                self.finished.set()
                return
            if node.on_tick(msg):
                self._republish()
            for lid in node.take_new_listens():  # after a re-parenting: the next loss's leaders
                self._listen(node, lid)
            if node.done:
                self.finished.set()
                return
        else:
            return
        if node.lockstep:
            comp = self.composer
            if comp is not None and comp.core is not None:
                comp.note(node)
            elif node.lockstep_ready():
                self._step_lockstep()

    def _listen(self, node: AgentNode, lid: int) -> None:
        """Subscribe to leader ``lid``'s states (lockstep: every one, in order); a leader
        flown by this same process hands them over directly (:meth:`_publish`), not
        through the router and back."""
        peer = self.peers.get(lid)
        if peer is not None and peer is not self:
            peer.local_followers.append(self)
            log.debug("listening to uav %d (same process)", lid)
            return
        assert self.mesh is not None
        self.mesh.subscribe_timed(self.keys.state(lid), self._on_state, rank=self._state_rank(node, lid),
                                  every=node.lockstep, wake=node.lockstep)
        log.debug("listening to uav %d", lid)

    def _on_local_state(self, state: StateMsg, ns: int, at: float | None = None) -> None:
        """A state published by a leader of this process at wall clock ``ns``'s hand-over
        (at loop time ``at``): what the router would bring (without its bytes: a link that
        may corrupt them encodes the state itself, :meth:`AgentNode._transmit`)."""
        self.on_message("state", state, ns, ns, None, arrived=at)

    @staticmethod
    def _state_rank(node: AgentNode, lid: int) -> Any:
        """The inbox's rank of leader ``lid``'s states (zenoh's thread; reads only)."""
        peek, rank = codec.peek_seq, node.rank_state
        return lambda payload: rank(lid, peek(payload))

    def _arrived(self, rx_ns: int) -> float:
        """The loop time at which a sample that reached the process at wall clock ``rx_ns``
        arrived (now, if not known): a realtime agent reads its inputs once a period."""
        now = self.loop.time()
        if not rx_ns:
            return now
        return now - max(0.0, (time.time_ns() - rx_ns) * 1e-9)

    def _sim_now(self, at: float | None = None) -> float:
        """The world's simulated time at loop time ``at`` (now): the newest pose's time
        plus the loop time since it arrived."""
        node = self.node
        if node is None or node.pose is None:
            return 0.0
        return node.pose.t_s + ((self.loop.time() if at is None else at) - self._pose_rx)

    # ---- publishing
    def _mark_step(self, mark: tuple[float, float] | None = None) -> None:
        """The flight window of the report: its first step and (every
        :data:`CPU_MARK_EVERY` steps) the newest, with the process's CPU clock
        (:func:`cpu_mark`; ``mark``: a group's reading)."""
        if mark is None:
            self._marks += 1
            mark = cpu_mark(self._marks)
            if mark is None:
                return
        if self._first_step is None:
            self._first_step = mark
        self._last_step = mark

    def _publish(self, out: Outputs, batch: bool = True) -> None:
        """State first (followers wait for it), stamped with the wall clock at publish
        (``batch``: see :meth:`_publish_state`)."""
        self._publish_state(out.state, batch)
        if self._pub_cmd is not None:
            self._pub_cmd.put(codec.encode(out.cmd))
        else:
            assert self.group is not None
            self.group.put_cmd(self, out.cmd)

    def _publish_state(self, state: StateMsg, batch: bool = True) -> None:
        """Put the state, stamped with the wall clock (realtime: only while a subscriber
        matches it; lockstep on the batched wire: in the process's ``states`` batch if no
        UAV of another process listens to it, unless ``batch`` is False), and hand it to
        the followers flown by this process."""
        state = state.stamped(time.time_ns())
        matched = self._state_matched
        g = self.group
        if batch and g is not None and g.batches_state(state.uav):
            g.put_state(state)
        elif matched is None or matched.on:
            self._pub_state.put(codec.encode(state))
        comp = self.composer
        if comp is not None and comp.core is not None and comp.core.handed:
            return  # its followers here have it already (GroupCore._hand_over)
        if self.local_followers:  # after this handler: as a sample from the router would
            assert self.handover is not None
            self.handover.post(self.local_followers, state)

    def _republish(self) -> None:
        node = self.node
        if node is not None and node.last is not None:
            log.info("world repeated tick %d: publishing seq %d again", node.tick.seq if node.tick
                     else -1, node.last.cmd.seq)
            if node.prev_state is not None:  # a follower may lack this one (lost in a router)
                self._publish_state(node.prev_state, batch=False)
            self._publish(node.last, batch=False)

    def _step_lockstep(self) -> None:
        node = self.node
        assert node is not None
        t0 = time.perf_counter()
        out = node.step_lockstep()
        self._publish(out)
        self._step_s.append(time.perf_counter() - t0)
        self._mark_step()

    async def _realtime_loop(self) -> None:
        node = self.node
        assert node is not None
        await control_timer(self.loop, 1.0 / node.s.control.rate_hz, self.finished.is_set,
                            self.realtime_step, self._missed)

    def _missed(self, periods: int) -> None:
        self.deadline_misses += periods

    def realtime_step(self, due: float, period: float) -> None:
        """One control period due at loop time ``due``: step, publish, count a deadline
        missed if the period is over by the time it is done."""
        node = self.node
        if node is None:
            return
        c0 = time.perf_counter()
        assert self.mesh is not None
        # the inputs that came since the last period (they do not wake it), and the
        # process's own (a composed process's tick, the batched wire's poses): one pass
        if self.group is not None:
            self.group.mesh.poll(self.mesh)
        else:
            self.mesh.poll()
        if self.node is None or self.finished.is_set():
            return
        out = node.step_realtime(self._sim_now())
        if out is None:
            return
        self._publish(out)
        self._step_s.append(time.perf_counter() - c0)
        self._mark_step()
        if self.loop.time() > due + period:
            self.deadline_misses += 1

    def report(self) -> AgentReport:
        node = self.node
        assert node is not None
        ru = resource.getrusage(resource.RUSAGE_SELF)
        rss_mb = _rss_mb()
        steps = np.asarray(self._step_s) * 1e3
        p99 = float(np.percentile(steps, 99)) if steps.size else 0.0
        cpu = ru.ru_utime + ru.ru_stime
        t0, c0 = self._first_step or (time.perf_counter(), cpu)
        t1, c1 = self._last_step or (t0, c0)
        # the inbox is the process's: in a composed process its drops are reported by the
        # first agent of the group only (so that the world's sums stay right)
        drops = self.mesh.inbox.counts() if self.mesh is not None and self.opts.report_inbox else {}
        rejected = (sum(node.rejected.values()) + sum(drops.get("oversize", {}).values())
                    + sum(drops.get("refused", {}).values()))
        return AgentReport(node.uav, node.steps, self.deadline_misses, p99, cpu, rss_mb,
                           rejected, t1 - t0, c1 - c0, tuple(node.latency_us),
                           tuple(node.rx_latency_us), node.corrupted,
                           sum(drops.get("superseded", {}).values()))

    # ---- lifecycle
    async def run(self, shared: Mesh) -> int:
        """Fly this UAV to the end of the run on the process's session ``shared`` (which
        outlives it: :func:`run_agents`); what it declares is its own scope."""
        opts, keys, loop = self.opts, self.keys, self.loop
        mesh = shared.scope()
        self.mesh = mesh
        try:
            self.watches[keys.alive_world].add(self._on_world_alive)  # the process's one subscriber
            try:
                await asyncio.wait_for(self.world_up.wait(), opts.timeout_s)
            except TimeoutError:
                raise RuntimeFailure(f"no world for run {opts.run!r} within {opts.timeout_s:g} s "
                                     f"(key {keys.alive_world})") from None
            node, cfg = await self._fetch_config()
            batched = cfg.wire == "batched"
            if batched:  # poses and commands through the process's batches
                if self.group is None:
                    raise RuntimeFailure("the run uses the batched wire, which this process cannot join")
                self.group.attach(cfg, node)
            # lockstep: nothing may be lost; realtime: the newest command and state win
            self._pub_cmd = None if batched else mesh.publisher(keys.cmd(opts.uav), reliable=node.lockstep)
            self._pub_state = mesh.publisher(keys.state(opts.uav), reliable=node.lockstep)
            # realtime: a state no subscriber matches is not encoded (its followers may all be
            # in this process); lockstep puts each one (zenoh drops it if none matches)
            self._state_matched = None if node.lockstep or PUT_UNMATCHED else mesh.matching(self._pub_state)
            self._pub_report = mesh.publisher(keys.report(opts.uav), reliable=True)
            self.node = node
            if self.composer is not None:  # the last agent of the process makes the group
                self.composer.join(node)
            # lockstep: every message, in order, each waking the agent (it steps on the last
            # of a tick); realtime: the newest per key, read at each control period (the
            # world's keys from zenoh's rings; the leaders' states: _listen)
            inputs = [keys.obstacles(opts.uav)]
            if self.composer is None:
                inputs.append(keys.tick)
            else:  # the process's agents share one subscription (one decode a tick)
                self.composer.listen_tick(shared, node.lockstep)
            if not batched:
                inputs.append(keys.pose(opts.uav))
                if node.safety:  # the other UAVs it senses: the safety filter's input
                    inputs.append(keys.neighbors(opts.uav))
            for key in inputs:
                if node.lockstep:
                    mesh.subscribe(key, self._on_data, every=True)
                else:
                    mesh.subscribe_polled(key, self._on_data, timed=True)
            for lid in node.listen:  # its leaders, and those re-parenting can give it
                self._listen(node, lid)
            if node.s.faults is not None:  # the fault layer: its counters, on request
                mesh.queryable(keys.agent_faults(opts.uav), self._on_faults_query)
            self.watches[keys.alive_world_ids].add(self._on_world_id)
            mesh.token(keys.alive_uav(opts.uav))  # readiness: everything above is declared
            log.info("uav %d up (run %s, %s, leaders %s)", opts.uav, opts.run, node.engine,
                     list(node.leaders) or "-")
            # composed agents step as one batch (Composer: in realtime on the process's
            # timer); an agent of its own steps on its own timer in realtime
            own_timer = not node.lockstep and not (self.composer is not None and self.composer.realtime_group)
            rt = loop.create_task(self._realtime_loop()) if own_timer else None
            watch = loop.create_task(self._watch_parent())
            await self.finished.wait()
            for t in (rt, watch):
                if t is not None:
                    t.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await t
            if self.world_gone:
                raise RuntimeFailure(self.exit_reason)
            if self.held_lost:
                log.warning("the world holds uav %d lost: leaving without a report", opts.uav)
                return 0
            rep = self.report()
            self._pub_report.put(codec.encode(rep))
            # stay until the world leaves (it does once every report is in): closing the
            # session at once could drop the report still queued, and the token's end
            # would overtake it
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.world_left.wait(), REPORT_LINGER_S)
            log.info("done: %d steps, %d deadline misses, step p99 %.3f ms, cpu %.2f s, "
                     "rss %.1f MiB, %d rejected %s, %d corrupted, %d superseded", rep.steps,
                     rep.deadline_misses, rep.step_p99_ms, rep.cpu_s, rep.rss_mb, rep.rejected,
                     dict(node.rejected) or "", rep.corrupted, rep.superseded)
            return 0
        finally:
            # its own subscriptions and token only (the world sees this UAV leave); the
            # session stays for the process's other agents
            self.node = None
            self.watches[keys.alive_world].drop(self._on_world_alive)
            self.watches[keys.alive_world_ids].drop(self._on_world_id)
            mesh.close()

    async def _watch_parent(self) -> None:
        while True:
            await asyncio.sleep(1.0)
            if not parent_alive():
                self.exit_reason = "launcher is gone"
                self.world_gone = True
                self.finished.set()
                return

    async def _fetch_config(self) -> tuple[AgentNode, RunConfig]:
        assert self.mesh is not None
        deadline = self.loop.time() + self.opts.timeout_s
        last_err = "no reply"
        while True:
            left = deadline - self.loop.time()
            if left <= 0:
                raise RuntimeFailure(f"no valid config from the world on {self.keys.config}: "
                                     f"{last_err}")
            replies = await self.configs.ask(self.mesh.session, self.keys.config, min(2.0, left))
            for p, replier in replies:
                try:
                    cfg, s = self.configs.resolve(p)
                    node = node_from_config(cfg, self.opts.uav, s)
                    self.world_id = replier
                    return node, cfg
                except DecodeError as e:
                    last_err = str(e)
                    self._reject(e)
                except SwarmError as e:
                    raise RuntimeFailure(str(e)) from None


class Liveliness:
    """One liveliness subscriber (with history) of a process, fanned out to its agents:
    each gets the tokens alive when it joins, then every change, as a subscriber of its own
    would, without one more subscriber and history query at the router per agent (at 1001
    UAVs in 4 processes, 502 per process took half a second of its start-up)."""

    def __init__(self, mesh: Mesh, key: str) -> None:
        self.alive: dict[str, None] = {}
        self.handlers: list[Callable[[str, bool], None]] = []
        mesh.watch_liveliness(key, self._on)

    def _on(self, key: str, alive: bool) -> None:
        if alive:
            self.alive[key] = None
        else:
            self.alive.pop(key, None)
        for h in list(self.handlers):
            h(key, alive)

    def add(self, handler: Callable[[str, bool], None]) -> None:
        self.handlers.append(handler)
        for key in list(self.alive):  # the history
            handler(key, True)

    def drop(self, handler: Callable[[str, bool], None]) -> None:
        self.handlers = [h for h in self.handlers if h != handler]


class ConfigMemo:
    """The world's config replies a process has asked for and resolved, by their bytes. Its
    agents share a query in flight (:meth:`ask`) and get the same reply, which is decoded
    and validated once, and their nodes share the one scenario (read only), as the
    in-process engine's UAVs do: at 1001 UAVs a reply costs about 50 ms to resolve, which
    251 agents of a process paid each before."""

    def __init__(self) -> None:
        self._held: dict[bytes, tuple[RunConfig, Scenario]] = {}
        self.resolved = 0  # replies decoded and resolved (the others were known)
        self._asking: asyncio.Future[list[tuple[bytes, str]]] | None = None
        self.asked = 0  # queries put to the world (the others shared one in flight)

    async def ask(self, session: Any, key: str, timeout_s: float) -> list[tuple[bytes, str]]:
        """The world's replies on ``key`` (``(payload, replier)``): an agent asking while
        another of the process waits for its replies shares them (one query, not one per
        agent: at 1001 UAVs a reply is 44 kB), else a query of its own."""
        if self._asking is None:
            self.asked += 1
            self._asking = asyncio.ensure_future(asyncio.to_thread(get_replies, session, key, timeout_s))
            self._asking.add_done_callback(self._asked)
        return list(await asyncio.shield(self._asking))

    def _asked(self, fut: asyncio.Future[list[tuple[bytes, str]]]) -> None:
        if self._asking is fut:
            self._asking = None

    def resolve(self, payload: bytes) -> tuple[RunConfig, Scenario]:
        """The config and its scenario (:func:`resolve_config`; DecodeError if not valid)."""
        known = self._held.get(payload)
        if known is None:
            cfg = codec.decode("config", payload)
            known = cfg, resolve_config(cfg)
            self.resolved += 1
            if len(self._held) >= CONFIGS_HELD:
                self._held.clear()
            self._held[payload] = known
        return known


class GroupWire:
    """The batched wire of one agent process (docs/PROTOCOL.md, "Batched wire"): one
    subscription to its group's poses, whose entries go to each UAV's shell as its own
    ``uav/<id>/pose`` and ``uav/<id>/neighbors`` would, and one publisher of its group's
    commands. Lockstep: the batch of tick k goes out once every agent of the process has
    its command of tick k (again if the world repeats the tick). Realtime (each agent on
    its own timer): once every agent has a new command since the last batch, or one
    control period after the first of them, whichever is first."""

    def __init__(self, shells: dict[int, AgentShell], mesh: Mesh) -> None:
        self.shells = shells
        self.mesh = mesh
        self.gid: str | None = None
        self.group: tuple[int, ...] = ()
        self.lockstep = True
        self.period_s = 0.02
        self._pub: Any = None
        self._latest: dict[int, CommandReport] = {}
        self._fresh: set[int] = set()
        self._timer: asyncio.TimerHandle | None = None
        # lockstep: the tick being gathered, who has its command, and who was not live
        # when it began (the members are checked once a tick, not once a command: O(K))
        self._seq = -1
        self._have: set[int] = set()
        self._dead: set[int] = set()
        # lockstep: the states of members no UAV of another process listens to, gathered
        # for the process's ``states`` batch (put before the commands: the world's stale
        # ledger takes a state of tick k before the command of tick k)
        self._pub_states: Any = None
        self._outside: frozenset[int] = frozenset()  # members another process listens to
        self._states: list[StateMsg] = []

    def attach(self, cfg: RunConfig, node: AgentNode) -> None:
        """Join the run's batched wire (once per process; every agent's token comes after)."""
        if self.gid is not None:
            return
        mine = set(self.shells)
        group = next((g for g in cfg.groups if set(g) == mine), None)
        if group is None:
            raise RuntimeFailure(f"the run uses the batched wire with groups {[list(g) for g in cfg.groups]}: "
                                 f"none is this process's UAVs {sorted(mine)}")
        lockstep = node.lockstep
        self.group, self.gid, self.lockstep = tuple(group), codec.group_key(group), lockstep
        self.period_s = 1.0 / node.s.control.rate_hz
        keys = self.mesh.keys
        self._pub = self.mesh.publisher(keys.group(self.gid, "cmds"), reliable=lockstep)
        if lockstep:
            # the states no other process listens to: one batch a tick
            f, mine = node.f, set(self.group)
            self._outside = frozenset(u for j in range(f.n) if int(f.ids[j]) not in mine
                                      for u in first_listen(node.s, f, j) if u in mine)
            self._pub_states = self.mesh.publisher(keys.group(self.gid, "states"), reliable=True)
            self.mesh.subscribe_timed(keys.group(self.gid, "poses"), self.on_data, every=True)
        else:  # read at each member's control period
            self.mesh.subscribe_polled(keys.group(self.gid, "poses"), self.on_data, timed=True)
        log.info("batched wire: group %s", self.gid)

    def batches_state(self, uav: int) -> bool:
        """Lockstep: ``uav``'s state goes in the process's ``states`` batch (no UAV of
        another process listens to it, and none has been lost or rejoining yet)."""
        return self._pub_states is not None and uav not in self._outside

    def states_per_uav(self) -> None:
        """A UAV is lost or rejoining: from now on every state goes on its own key (whom
        another process's agent listens to changes with each re-parenting)."""
        if self._pub_states is not None:
            self._put_states()
            self._pub_states = None
            log.info("batched wire: the states on their own keys from now on (a UAV lost or rejoining)")

    def put_state(self, state: StateMsg) -> None:
        self._states.append(state)

    def _put_states(self) -> None:
        states, self._states = self._states, []
        if states and self._pub_states is not None:
            self._pub_states.put(codec.encode(StateBatch(states[0].seq, states[0].t_s, tuple(states))))

    def publishes_step(self, core: GroupCore) -> bool:
        """Lockstep on the batched wire, every member stepped at once, each state in its
        followers of this process already (or none here listens to it), the states not on
        their own keys yet: :meth:`publish_step` puts the tick for all of them."""
        if not self.lockstep or self._pub is None or self._pub_states is None or self._states:
            return False
        return core.handed or not any(sh.local_followers for sh in self.shells.values())

    def publish_step(self, core: GroupCore) -> None:
        """What each member's :meth:`AgentShell._publish` and :meth:`put_cmd` put for a
        step of the whole group (:meth:`publishes_step`), from the step's columns
        (:meth:`GroupCore.step_columns`): the states another process listens to on their
        own keys, the others in the ``states`` batch, then the ``cmds`` batch of every
        member, in that order; the states stamped with one wall clock. The gathering is
        left as if each command had come in (a repeated tick goes through :meth:`put_cmd`,
        which batches only the commands put again)."""
        wall = time.time_ns()
        nodes = core.nodes
        cmds, states = core.step_columns(wall)
        outside = self._outside
        if outside:
            mine = []
            for r, nd in enumerate(nodes):
                if nd.uav not in outside:
                    mine.append(r)
                    continue
                last = nd.last
                assert last is not None
                self.shells[nd.uav]._pub_state.put(codec.encode(last.state.stamped(wall)))
            states = {name: [col[r] for r in mine] for name, col in states.items()}
        if states["uav"]:
            self._pub_states.put(codec.encode_columns("states", states["seq"][0], states["t_s"][0], states))
        seq = max(cmds["seq"])
        self._pub.put(codec.encode_columns("cmds", seq, max(cmds["t_s"]), cmds))
        self._seq, self._have, self._dead = seq, set(self.group), set()
        self._fresh.clear()

    def _first(self) -> AgentShell:
        return self.shells[self.group[0]] if self.group else next(iter(self.shells.values()))

    def on_data(self, key: str, payload: bytes, rx_ns: int = 0) -> None:
        loop_ns = time.time_ns()
        try:
            batch = codec.decode("poses", payload, group=self.group)
        except DecodeError as e:
            self._first()._reject(e)
            return
        first = self._first()
        comp = first.composer
        core = comp.core if comp is not None else None
        if core is not None and not batch.neighbors and core.takes_poses(batch.seq, batch.poses):
            # lockstep, one window for all: each pose taken as its member's on_message
            # would, and the group checked once
            arrived = first._arrived(rx_ns)
            for pose in batch.poses:
                sh = self.shells[pose.uav]
                if sh.node is not None and sh.node.take_pose(pose):
                    sh._pose_rx = arrived
            comp.check_all()
            return
        with deferred(first.composer):
            for nb in batch.neighbors:  # before the pose: a lockstep agent steps on its pose
                self.shells[nb.uav].on_message("neighbors", nb, rx_ns, loop_ns)
            arrived = first._arrived(rx_ns)  # the batch's, for each of its poses
            for pose in batch.poses:
                self.shells[pose.uav].on_message("pose", pose, rx_ns, loop_ns, arrived=arrived)

    def _not_live(self) -> set[int]:
        return {u for u in self.group if not self.shells[u].live}

    def _complete(self, got: set[int], recheck: bool = False) -> bool:
        """Every live member is in ``got``. Who is live is looked at again only when the
        members counted are all in (or ``recheck``): O(1) a command, O(K) a tick."""
        n = len(self.group)
        if len(got) == n:
            return True
        if recheck or len(got) + len(self._dead) >= n:
            self._dead = self._not_live()
            return got.issuperset(u for u in self.group if u not in self._dead)
        return False

    def put_cmd(self, sh: AgentShell, cmd: CommandReport) -> None:
        """One agent's command: the batch goes out once every live member has one (lockstep:
        of this tick). Who is live is looked at when a tick (a period) begins, and again
        when the batch would otherwise wait: when the members it counts are all in, or a
        member sends the same tick again (the world repeated it)."""
        self._latest[cmd.uav] = cmd
        self._fresh.add(cmd.uav)
        if self.lockstep:  # a member's commands come in tick order; an older one (a member
            # behind, answering a repeated tick) is not of the tick being gathered
            if cmd.seq < self._seq:
                return
            if cmd.seq > self._seq:
                self._seq, self._have, self._dead = cmd.seq, set(), self._not_live()
            again = cmd.uav in self._have
            self._have.add(cmd.uav)
            if self._complete(self._have, again):
                self._flush()
            return
        if self._complete(self._fresh):
            self._flush()
        elif self._timer is None:
            self._timer = sh.loop.call_later(self.period_s, self._flush)

    def _flush(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        cmds = tuple(self._latest[u] for u in self.group if u in self._latest and u in self._fresh)
        self._fresh.clear()
        self._put_states()
        if not self.lockstep:
            self._dead = self._not_live()  # once a period
        if cmds and self._pub is not None:
            seq = max(c.seq for c in cmds)
            self._pub.put(codec.encode(CommandBatch(seq, max(c.t_s for c in cmds), cmds)))


class Handover:
    """The states a process's leaders hand to followers it also flies: gathered during a
    handler and delivered in one event-loop callback after it, in the order published (as
    the router would bring them, after the handler; not one callback per follower)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, composer: Composer | None = None) -> None:
        self.loop = loop
        self.composer = composer
        self._queue: list[tuple[list[AgentShell], StateMsg]] = []

    def post(self, followers: list[AgentShell], state: StateMsg) -> None:
        if not self._queue:
            self.loop.call_soon(self._deliver)
        self._queue.append((followers, state))

    def _deliver(self) -> None:
        queue, self._queue = self._queue, []
        ns, at = time.time_ns(), self.loop.time()
        with deferred(self.composer):
            for followers, state in queue:
                for f in followers:
                    f._on_local_state(state, ns, at)


class Composer:
    """Several agents of one process stepping as one batch (:class:`GroupCore`), formed
    when the last of them has its node (before its token: no tick comes before). Lockstep:
    it steps every member at once when the last one is ready for the tick. Realtime: one
    timer for the process (:meth:`realtime_step`) reads every member's inputs and steps
    them at each control period; a period it finishes late is a missed deadline of every
    member. Each agent still publishes its own state and command (or its entries of the
    batched wire) and keeps its own report; a member's step time is the group's.

    (With every input waking the event loop, one timer for all was measured worse than
    one per agent: 51 UAVs in 3 processes, 61 to 66 % of deadlines met against 82 to 96 %.
    With the inputs read once a period it is better: bench/README.md. ``SWARM_GROUP_TIMER=0``
    gives each realtime agent its own timer again, for measurements.)"""

    def __init__(self, shells: dict[int, AgentShell]) -> None:
        self.shells = shells
        self.core: GroupCore | None = None
        self._ready: set[int] = set()
        self._steps = 0
        self.task: asyncio.Task[None] | None = None
        self._tick_sub = False
        self._deferred: dict[int, None] | None = None  # members to check at the end of a batch

    def listen_tick(self, mesh: Mesh, lockstep: bool) -> None:
        """Subscribe the process (once) to the world's tick, handed to every member that
        has its node (lockstep: each tick, in order; realtime: the newest, at each period)."""
        if self._tick_sub:
            return
        self._tick_sub = True
        if lockstep:
            mesh.subscribe(mesh.keys.tick, self._on_tick, every=True)
        else:
            mesh.subscribe_polled(mesh.keys.tick, self._on_tick)

    def _on_tick(self, key: str, payload: bytes) -> None:
        shells = list(self.shells.values())
        try:
            msg = codec.decode("tick", payload)
        except DecodeError as e:
            shells[0]._reject(e)
            return
        core = self.core
        if core is not None and all(sh.node is not None for sh in shells) and core.takes_tick(msg):
            # the plain next tick of the whole group: each member takes it as its own
            # on_message would, and the group is checked once
            for sh in shells:
                nd = sh.node
                assert nd is not None
                nd.take_tick(msg)
                for lid in nd.take_new_listens():
                    sh._listen(nd, lid)
            self.check_all()
            return
        now = time.time_ns()
        with self.deferred():
            for sh in shells:
                if sh.node is not None:
                    sh.on_message("tick", msg, 0, now)

    def check_all(self) -> None:
        """Every member got a message (a plain tick, or its pose of a batch): each one's
        readiness checked, as :meth:`deferred` would after one message each; none, while
        every member holds a tick before the one it steps next (the poses of a tick come
        before the tick: no member can be ready then)."""
        core = self.core
        if core is not None:
            held = core.held_tick()
            if held is not None and all(held.seq < nd.next_seq for nd in core.nodes):
                return
        for sh in self.shells.values():
            nd = sh.node
            if nd is not None:
                self._check(nd)

    @property
    def realtime_group(self) -> bool:
        """Realtime agents of this process step on the process's one timer."""
        return len(self.shells) > 1 and GROUP_TIMER

    def join(self, node: AgentNode) -> None:
        """An agent has its node; the last of them forms the group (and, realtime, starts
        its timer)."""
        if len(self.shells) < 2 or not all(sh.node is not None for sh in self.shells.values()):
            return
        if not node.lockstep and not self.realtime_group:
            return
        self.core = GroupCore([sh.node for sh in self.shells.values() if sh.node is not None])
        configs = next(iter(self.shells.values())).configs
        log.info("%d agents step as one batch (the world's config asked %d times, resolved %d)",
                 len(self.shells), configs.asked, configs.resolved)
        if not node.lockstep:
            first = next(iter(self.shells.values()))
            self.task = first.loop.create_task(self._realtime_loop(1.0 / node.s.control.rate_hz))
            self.task.add_done_callback(self._ended)

    def _ended(self, task: asyncio.Task[None]) -> None:
        """The group's timer raised: every member's control logic is broken (exit 1)."""
        if not task.cancelled() and task.exception() is not None:
            for sh in self.shells.values():
                sh._on_handler_error(task.exception())  # type: ignore[arg-type]

    async def _realtime_loop(self, period: float) -> None:
        """The process's control timer (:meth:`AgentShell._realtime_loop`, for the group)."""
        shells = list(self.shells.values())

        def missed(periods: int) -> None:
            for sh in shells:
                if sh.live:
                    sh.deadline_misses += periods

        await control_timer(shells[0].loop, period, lambda: all(sh.finished.is_set() for sh in shells),
                            self.realtime_step, missed)

    def realtime_step(self, due: float, period: float) -> None:
        """One control period of the group due at loop time ``due``: every member's inputs,
        one step, each live member's outputs; a deadline missed by each if it ends late."""
        core = self.core
        assert core is not None
        c0 = time.perf_counter()
        shells = list(self.shells.values())
        wire = shells[0].group
        assert wire is not None
        # every member's inputs and the process's own (the tick, the batched wire's poses)
        wire.mesh.poll(*(sh.mesh for sh in shells if sh.mesh is not None))
        live = [sh for sh in shells if sh.live]
        if not live:
            return
        outs = core.step_realtime(live[0]._sim_now())
        if outs is None:
            return
        for nd, out in zip(core.nodes, outs, strict=True):
            sh = self.shells[nd.uav]
            if sh.live:
                sh._publish(out)
        self._mark(live, time.perf_counter() - c0)
        if shells[0].loop.time() > due + period:
            for sh in live:
                sh.deadline_misses += 1

    def _mark(self, members: list[AgentShell], dt: float) -> None:
        """The group's step time for each member; the clock readings of its report's
        window, every CPU_MARK_EVERY steps."""
        self._steps += 1
        mark = cpu_mark(self._steps)
        for sh in members:
            sh._step_s.append(dt)
            if mark is not None:
                sh._mark_step(mark)

    def note(self, node: AgentNode) -> None:
        """Lockstep: ``node`` got a message; once every member is ready (and still flies),
        step them. Within :meth:`deferred`, the check waits for the end of the batch."""
        if self._deferred is not None:
            self._deferred[node.uav] = None
            return
        self._check(node)

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """Messages handed to several members in one callback (the tick, a pose batch, the
        hand-over of states): each member's readiness is checked once, after the last of
        them, not after each (a member's step needs all of them anyway; the group steps
        at most once, at the end)."""
        if self._deferred is not None or self.core is None:  # nested, or no lockstep group
            yield
            return
        self._deferred = {}
        try:
            yield
        except BaseException:  # a handler raised: nothing more of this batch runs
            self._deferred = None
            raise
        touched, self._deferred = self._deferred, None
        for uav in touched:  # in the order they got their first message
            nd = self.shells[uav].node
            if nd is not None:
                self._check(nd)

    def _check(self, node: AgentNode) -> None:
        core = self.core
        assert core is not None
        if node.uav in self._ready or not node.lockstep_ready():
            return
        self._ready.add(node.uav)
        if len(self._ready) < len(core.nodes):
            return
        if not all(sh.live for sh in self.shells.values()):  # a member left: the run ends
            return
        self._ready.clear()
        node_shell = self.shells[node.uav]
        t0 = time.perf_counter()
        core.step_lockstep(outputs=False)
        wire = node_shell.group
        if wire is not None and wire.publishes_step(core):
            wire.publish_step(core)
        else:
            for nd in core.nodes:
                assert nd.last is not None
                self.shells[nd.uav]._publish(nd.last)
        self._mark([self.shells[nd.uav] for nd in core.nodes], time.perf_counter() - t0)


def deferred(composer: Composer | None) -> contextlib.AbstractContextManager[None]:
    """:meth:`Composer.deferred` of a composed process; nothing for an agent of its own."""
    return composer.deferred() if composer is not None else contextlib.nullcontext()


def cpu_mark(step: int) -> tuple[float, float] | None:
    """The clocks (perf_counter, process CPU) at control step ``step`` (from 1) if it is the
    first or a multiple of :data:`CPU_MARK_EVERY`, else None."""
    if step == 1 or step % CPU_MARK_EVERY == 0:
        return time.perf_counter(), time.process_time()
    return None


async def control_timer(loop: asyncio.AbstractEventLoop, period: float, done: Callable[[], bool],
                        step: Callable[[float, float], None], missed: Callable[[int], None]) -> None:
    """A realtime control timer: ``step(due, period)`` at every period due on the loop's
    clock until ``done()``; whole periods overslept are ``missed(n)`` (each one a missed
    deadline) and skipped."""
    t0 = loop.time()
    j = 0
    while not done():
        j += 1
        due = t0 + j * period
        await asyncio.sleep(max(0.0, due - loop.time()))  # yields also when behind
        woke = loop.time()
        if woke >= due + period:  # overslept whole periods: each one missed its deadline
            skipped = int((woke - due) / period)
            missed(skipped)
            j += skipped
            due = t0 + j * period
        if done():
            break
        step(due, period)


def _rss_mb() -> float:
    try:
        with open(f"/proc/{os.getpid()}/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


async def _amain(group: Sequence[AgentOptions]) -> int:
    """The agents of ``group`` on one session and one event loop (one, or several composed):
    each its own node, keys, token and report; the exit status is the worst of theirs."""
    loop = asyncio.get_running_loop()
    o = group[0]
    mesh = Mesh.open(Keys(o.run), loop, connect=o.connect, lease_ms=o.lease_ms,
                     connect_timeout_ms=int(o.timeout_s * 1000), key=o.key)
    shells = [AgentShell(opts, loop) for opts in group]
    by_uav = {sh.opts.uav: sh for sh in shells}
    wire = GroupWire(by_uav, mesh)
    composer = Composer(by_uav) if len(shells) > 1 else None
    handover = Handover(loop, composer)
    configs = ConfigMemo()
    keys = Keys(o.run)
    watches = {k: Liveliness(mesh, k) for k in (keys.alive_world, keys.alive_world_ids)}
    for sh in shells:
        sh.group, sh.composer, sh.peers, sh.handover = wire, composer, by_uav, handover
        sh.configs, sh.watches = configs, watches

    def on_error(e: BaseException) -> None:  # a handler raised (of which agent is not known)
        for sh in shells:
            sh._on_handler_error(e)

    mesh.inbox.on_error = on_error

    async def one(sh: AgentShell) -> int:
        try:
            return await sh.run(mesh)
        except RuntimeFailure as e:
            if len(shells) == 1:
                log.error("%s", e)
            else:
                log.error("uav %d: %s", sh.opts.uav, e)
            return 1

    async def every() -> list[int]:
        return list(await asyncio.gather(*(one(sh) for sh in shells)))

    try:
        status, sig = await until_signal(every())
    finally:
        if composer is not None and composer.task is not None:
            composer.task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):  # a raise: _ended said it
                await composer.task
        mesh.close()
    if sig:
        log.info("stopped by signal %d", sig)
        return 128 + sig
    assert status is not None
    return max(status)


def run_agents(group: Sequence[AgentOptions]) -> int:
    """Run the agents of ``group`` (one UAV each) in this process: one zenoh session, one
    event loop. Several are composed, as ROS 2 composes nodes in one container: the world
    and the protocol cannot tell them from one process each. The exit status."""
    die_with_parent()
    try:
        return asyncio.run(_amain(group))
    except (RuntimeFailure, ConnectionError) as e:
        log.error("%s", e)
        return 1


def run_agent(opts: AgentOptions) -> int:
    """Run one agent to the end of the run; the exit status."""
    return run_agents([opts])


__all__ = ["AgentOptions", "AgentShell", "run_agent", "run_agents"]
