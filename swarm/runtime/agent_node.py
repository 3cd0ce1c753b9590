"""One UAV's agent without any I/O: :class:`AgentNode`, around an
:class:`~swarm.core.agent.AgentBatch` of one.

It is fed decoded messages (``on_*``), decides when to step, and returns the messages to
publish; its zenoh/asyncio shell is :mod:`swarm.runtime.agent_proc`. Two clocks
(docs/PROTOCOL.md):

- lockstep: the agent steps tick k as soon as it holds the world's tick k, its pose and
  sensed obstacles of tick k, and the state of seq k-1 of every leader that is not lost;
  leader states newer than k-1 wait in the seam's queue, so it acts on exactly what the
  in-process engine gives it.
- realtime: the agent steps at ``control.rate_hz`` on its own timer, on the newest pose,
  obstacles and leader states it holds.

Every received leader state passes through :meth:`AgentNode.on_leader_state` (the seam
where :class:`faults.layer.FaultLayer` sits) before the batch sees it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
from collections import Counter
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from faults.layer import DelayQueue, Delivery, FaultLayer, usable
from swarm.core.agent import AgentBatch
from swarm.core.agent.batch import StepOutput
from swarm.core.agent.safety import Neighbors
from swarm.core.config import Scenario
from swarm.core.enums import Engine
from swarm.core.errors import SwarmError
from swarm.core.formation import Formation, LinkCache, Links, potential_leaders
from swarm.core.messages import (
    CommandReport,
    NeighborsMsg,
    ObstaclesMsg,
    RunConfig,
    StateMsg,
    TickMsg,
    WorldPose,
)
from swarm.core.obstacles import ObstacleMotion, ObstacleSet
from swarm.wire import codec
from swarm.wire.codec import resolve_config
from world.sim import n_ticks

LATENCY_SAMPLES = 2000  # leader-state latencies kept for the report (reservoir)
SEQ_WINDOW_S = 1.0  # realtime: a message at most this far ahead of the newest tick held
MAX_LATENCY_US = 1e7  # a latency sample beyond 10 s comes from a bad clock stamp: not kept
EPS_S = 1e-9
MAX_HELD_OBSTACLE_SETS = 64
# an agent listens from the start to the ancestors at most this many links up (and layer
# 1 if the root leads it): every leader one loss can give it; after each re-parenting, to
# those one more loss can give it (every ancestor would be O(N^2) states through the router)
LISTEN_DEPTH = 2
# lockstep: a composed process hands its leaders' states to the followers it also flies
# straight into their rows of the group's batch (:meth:`GroupCore._hand_over`) while no
# link has a fault layer and no UAV is lost or rejoining (0: through each follower's seam,
# as a state from the router; for measurements and the bit-for-bit test of the two paths)
FAST_HANDOVER = os.environ.get("SWARM_FAST_HANDOVER", "1") != "0"


def first_listen(s: Scenario, f: Formation, i: int) -> tuple[int, ...]:
    """The UAVs whose states the agent of formation index ``i`` listens to from the start:
    those one loss can make its leaders (re-parenting), else its own leaders (sorted)."""
    if s.resilience.reparent:
        return potential_leaders(f, i, LISTEN_DEPTH)
    return tuple(sorted(set(f.leaders[i])))


class Link(Protocol):
    """What sits between a leader and this agent (``faults.layer.FaultLayer`` or nothing)."""

    def transmit(self, sender: int, receiver: int, msg: Any, *, now: float,
                 payload: bytes | None = None) -> list[Delivery]: ...

    def corrupts(self, sender: int, receiver: int) -> bool: ...

    def passes_clean(self, sender: int, receiver: int) -> bool: ...

    def count_clean(self, sender: int, receiver: int) -> None: ...

    def counters(self) -> dict[str, dict[str, int]]: ...


class PassThrough:
    """The fault-free link: one copy, due at once."""

    def transmit(self, sender: int, receiver: int, msg: Any, *, now: float,
                 payload: bytes | None = None) -> list[Delivery]:
        return [Delivery(now, msg, payload, False, sender, receiver)]

    def corrupts(self, sender: int, receiver: int) -> bool:
        return False

    def passes_clean(self, sender: int, receiver: int) -> bool:
        return True

    def count_clean(self, sender: int, receiver: int) -> None:
        pass

    def counters(self) -> dict[str, dict[str, int]]:
        return {}


def make_link(s: Scenario, f: Formation) -> Link:
    """The scenario's fault layer if it has a ``[faults]`` table, else :class:`PassThrough`."""
    if s.faults is None:
        return PassThrough()
    return FaultLayer.for_formation(s.faults, f, s.seed)


@dataclass
class Outputs:
    cmd: CommandReport
    state: StateMsg


def batch_for(s: Scenario, f: Formation, indices: list[int], engine: Engine) -> AgentBatch:
    """The batch of the agents of formation indices ``indices`` in a runtime ``engine``:
    realtime, the controller integrates over its own period, and tracks leader-state ages
    (for ``stale``) even without faults."""
    realtime = engine is Engine.REALTIME
    period = 1.0 / s.control.rate_hz
    return AgentBatch.for_scenario(s, f, indices, track_staleness=realtime,
                                   dt_s=period if realtime and abs(period - s.dt_s) > 1e-12 else None)


# what a step's outputs for one UAV are made of (AgentNode._outputs): the step's rows, the
# UAV's row, its pose, the wall clock stamped on its state, its stale leaders
_OutputsSrc = tuple["StepRows", int, WorldPose, int, tuple[int, ...]]


class AgentNode:
    """One UAV's runtime state around ``make_batch(scenario, formation, [index])``."""

    def __init__(self, s: Scenario, f: Formation, uav: int, *, engine: Engine,
                 link: Link | None = None, rng_seed: int | None = None, start_tick: int = 0) -> None:
        if uav not in f.ids:
            raise SwarmError(f"uav {uav} is not in formation {f.name} (ids {list(f.ids)})")
        engine = Engine(engine)
        if not engine.multiprocess:
            raise ValueError(f"not a multi-process engine: {engine!r}")
        self.s, self.f, self.uav, self.engine = s, f, uav, engine
        self.lockstep = engine is Engine.LOCKSTEP
        self.index = f.index(uav)
        # its batch of one, made when first used (:attr:`batch`): the members of a composed
        # process fly their group's (:class:`GroupCore`) and never need one
        self._batch: AgentBatch | None = None
        self.row = 0  # this UAV's row in its batch (a group's shared batch: :class:`GroupCore`)
        self.shared = False
        self.dt = s.dt_s
        own = tuple(sorted(set(f.leaders[self.index])))
        # re-parenting (docs/PROTOCOL.md, "Re-parenting"): the agent listens to the UAVs one
        # loss can make its leaders (and, after each re-parenting, to those one more loss
        # can: :meth:`take_new_listens`), and passes a state on (through its link) only
        # while the tick's lost and rejoining lists make its sender a leader
        self.reparent = s.resilience.reparent
        self.listen: tuple[int, ...] = first_listen(s, f, self.index)
        self._new_listens: list[int] = []
        self._late: dict[int, int] = {}  # leaders listened to from tick k on (lockstep: see lockstep_ready)
        self._layer1 = frozenset(int(f.ids[j]) for j in range(f.n) if f.layer[j] == 1)
        self._links = LinkCache(f)
        self._flown: Links = self._links.none  # what the batch flies
        self._announced: Links = self._links.none  # whose states pass on from this tick
        self._accept: dict[int, list[list[float]]] = {lid: [[-math.inf, math.inf]] for lid in own}
        self._held: dict[int, list[tuple[StateMsg, bytes | None, float]]] = {}
        self.prev_rejoining: frozenset[int] = frozenset()
        self.link: Link = link if link is not None else PassThrough()
        # the bytes the in-process engine would corrupt, for links that may corrupt them
        # (asked of a link when its first state passes: the layer counts the links it knows)
        self._canonical: dict[int, bool] = {}
        self.pose: WorldPose | None = None
        self._obstacles: dict[int, ObstaclesMsg] = {}  # by seq: the pose names the one in force
        self.safety = s.safety.enabled  # the safety filter is on: neighbours each tick
        self._neighbors: dict[int, NeighborsMsg] = {}  # by seq (lockstep: tick k's is used)
        self.tick: TickMsg | None = None
        self._lost: frozenset[int] = frozenset()  # the tick's lost list
        self._leaders_of: Links | None = None  # the links :attr:`leaders` was read from
        self._leaders: tuple[int, ...] = ()
        self.rx_seq = dict.fromkeys(self.listen, -1)  # newest seq received (before the link)
        # lockstep: the recent seqs received of each leader (a hole in them is a state the
        # transport lost, e.g. in a router that died: waited for, the world asks again)
        self._got: dict[int, set[int]] = {}
        self.duplicates = 0  # states received twice (a world's repeat): dropped, not delivered again
        # the newest step's outputs and the one's before (:attr:`last`, :attr:`prev_state`):
        # what they are made of, and once made
        self._last_src: _OutputsSrc | None = None
        self._prev_src: _OutputsSrc | None = None
        self._last: Outputs | None = None
        self._prev: StateMsg | None = None
        self._clock_s = 0.0  # realtime: the simulated time of the newest control step, s
        self._pending = DelayQueue()
        self.next_seq = 0  # lockstep: the next tick to step
        self.prev_lost: frozenset[int] = frozenset()  # lost in the newest earlier tick
        self.steps = 0
        self.rejected: Counter[str] = Counter()  # mesh messages refused, by kind
        self.corrupted = 0  # copies the fault layer corrupted beyond decoding
        self.start_tick = int(start_tick)  # the world's tick when it sent its config
        self.n_ticks = n_ticks(s)
        self._ids = frozenset(int(u) for u in f.ids)
        # how far ahead of the newest tick held a message may be: one tick of transport in
        # lockstep (and one more for a world repeating a tick), SEQ_WINDOW_S in realtime
        self.window = 2 if self.lockstep else max(2, math.ceil(SEQ_WINDOW_S / s.dt_s))
        self._obs_src: tuple[dict[str, Any], ...] | None = None
        self._obs_motion = ObstacleMotion.from_dicts([])
        self._obs_set = ObstacleSet.empty()
        self._rng = random.Random(uav if rng_seed is None else rng_seed)
        self.latency_us: list[float] = []  # to the event loop
        self.rx_latency_us: list[float] = []  # to the process (zenoh's callback), same samples
        self._lat_seen = 0

    @property
    def batch(self) -> AgentBatch:
        """The batch this UAV flies in: its own of one (made at first use: 1 ms at 1001
        UAVs, which a process of 251 members paid 251 times), or its group's."""
        b = self._batch
        if b is None:
            # realtime: the controller integrates over its own period, and tracks
            # leader-state ages (for ``stale``) even without faults
            b = self._batch = batch_for(self.s, self.f, [self.index], self.engine)
        return b

    @batch.setter
    def batch(self, b: AgentBatch) -> None:
        self._batch = b

    # ------------------------------------------------------------ inputs
    @property
    def done(self) -> bool:
        return self.tick is not None and self.tick.done

    @property
    def lost(self) -> frozenset[int]:
        return self._lost

    @property
    def rejoining(self) -> frozenset[int]:
        return frozenset(self.tick.rejoining) if self.tick is not None else frozenset()

    @property
    def leaders(self) -> tuple[int, ...]:
        """Ids of the leaders this agent flies by at its next step (sorted): its formation
        leaders, or those of the links of the previous tick's lost and rejoining lists."""
        links = self._links_to_fly()
        if links is not self._leaders_of:  # asked at every message in lockstep: kept per links
            self._leaders_of = links
            self._leaders = tuple(sorted(set(links.leaders[self.index])))
        return self._leaders

    # ---- re-parenting (docs/PROTOCOL.md, "Re-parenting")
    def _links_to_fly(self) -> Links:
        """Links(U(k - 1)): those of the tick before the newest held."""
        if not self.reparent:
            return self._flown
        return self._links.get(self.prev_lost, self.prev_rejoining)

    def _accepted(self, lid: int, seq: int) -> bool:
        return any(lo <= seq < hi for lo, hi in self._accept.get(lid, ()))

    def _announce(self) -> None:
        """The newest tick's U(k): from seq k on, the states of its leaders pass the seam;
        a sender that stops being a leader passes no state of seq k or later."""
        assert self.tick is not None
        links = self._links.get(self.lost, self.rejoining)
        if links is self._announced:
            return
        k = self.tick.seq
        was = set(self._announced.leaders[self.index])
        now = set(links.leaders[self.index])
        self._announced = links
        for lid in was - now:
            for iv in self._accept.get(lid, ()):
                if iv[1] > k:
                    iv[1] = k
        # listen, from now on, to every leader one more loss can give it under these links
        for lid in sorted(self._near(links) - set(self.rx_seq)):
            self.rx_seq[lid] = -1
            self._new_listens.append(lid)
            self._late[lid] = k
        for lid in sorted(now - was):
            self._accept.setdefault(lid, []).append([k, math.inf])
            for msg, payload, at in sorted(self._held.pop(lid, []), key=lambda h: h[0].seq):
                if msg.seq >= k:
                    self._transmit(msg, payload, at)

    def _near(self, links: Links) -> set[int]:
        """Ids of the UAVs one more loss can make leaders of this agent under ``links``:
        its leaders, theirs, and layer 1 if the (acting) root leads it."""
        mine = links.leaders[self.index]
        out = set(mine)
        for lid in mine:
            out.update(links.leaders[self.f.index(lid)])
        if self.f.ids[links.root] in mine:
            out |= self._layer1
        out.discard(self.uav)
        return out

    def take_new_listens(self) -> list[int]:
        """UAVs to listen to from now on (after a re-parenting, those one more loss can
        make its leaders): the shell subscribes to their states."""
        out, self._new_listens = self._new_listens, []
        return out

    # ---- trust nothing: a message's tick must lie in a window around the newest tick held
    @property
    def anchor(self) -> int:
        """The newest tick this agent holds (the world's tick in its config reply before the
        first), in realtime at least the tick of its own clock (the simulated time of its
        newest control step): what a message's ``seq`` is checked against. (Anchored on
        ticks alone, an outage longer than the window, a router failover say, would have
        put every later message out of it for good.)"""
        a = self.tick.seq if self.tick is not None else self.start_tick
        if not self.lockstep and self._clock_s > 0.0:
            a = max(a, int(self._clock_s / self.dt))
        return a

    def admits(self, seq: int, t_s: float) -> bool:
        """A message of tick ``seq`` at ``t_s`` may be used: at most ``window`` ticks ahead
        of :attr:`anchor` and stamped with its tick's time (``seq * dt``)."""
        return seq <= self.anchor + self.window and abs(t_s - seq * self.dt) <= 1e-9 * max(1.0, abs(t_s))

    def _admit(self, kind: str, seq: int, t_s: float) -> bool:
        """:meth:`admits`; a message it refuses is counted in :attr:`rejected` and dropped."""
        if not self.admits(seq, t_s):
            self.rejected[kind] += 1
            return False
        return True

    def on_pose(self, msg: WorldPose) -> bool:
        """True if ``msg`` is admitted and now the newest pose held."""
        if not self._admit("pose", msg.seq, msg.t_s):
            return False
        return self.take_pose(msg)

    def take_pose(self, msg: WorldPose) -> bool:
        """An admitted pose (:meth:`on_pose`): held if not older than the newest."""
        if self.pose is None or msg.seq >= self.pose.seq:
            self.pose = msg
            held = self._obstacles
            if len(held) > 1 and msg.obstacles_seq in held:  # forget sets older than it
                for s in [s for s in held if s < msg.obstacles_seq]:
                    del held[s]
            return True
        return False

    def on_obstacles(self, msg: ObstaclesMsg) -> None:
        if not self._admit("obstacles", msg.seq, msg.t_s):
            return
        held = self._obstacles
        held[msg.seq] = msg
        if len(held) > MAX_HELD_OBSTACLE_SETS:
            del held[min(held)]

    def on_neighbors(self, msg: NeighborsMsg) -> None:
        """The UAVs this one senses at tick ``msg.seq`` (the safety filter's input); one
        naming a UAV of no formation is rejected."""
        if not self._admit("neighbors", msg.seq, msg.t_s):
            return
        if not all(u in self._ids for u in msg.ids):
            self.rejected["neighbors"] += 1
            return
        held = self._neighbors
        if msg.seq in held or (held and msg.seq < max(held) - self.window):
            return
        held[msg.seq] = msg
        while len(held) > MAX_HELD_OBSTACLE_SETS:
            del held[min(held)]

    def _neighbors_at(self, seq: int) -> Neighbors:
        """The sensed UAVs of tick ``seq`` (lockstep), else the newest held (realtime)."""
        held = self._neighbors
        m = held.get(seq) if self.lockstep else (held[max(held)] if held else None)
        if m is None:
            return Neighbors.empty()
        k = len(m.ids)
        return Neighbors(np.zeros(k, dtype=int), np.array(m.pos, dtype=float).reshape(k, 2),
                         np.array(m.vel, dtype=float).reshape(k, 2))

    @property
    def obstacles(self) -> ObstaclesMsg | None:
        """The obstacles in force: those the newest pose names, else the newest held."""
        if self.pose is not None and self.pose.obstacles_seq in self._obstacles:
            return self._obstacles[self.pose.obstacles_seq]
        if self._obstacles:
            return self._obstacles[max(self._obstacles)]
        return None

    def on_tick(self, msg: TickMsg) -> bool:
        """Returns True if ``msg`` repeats a tick already answered (the world is asking
        again: publish :attr:`last` again). A tick out of the window, a ``done`` before the
        scenario's last tick or a ``lost`` list naming UAVs of no formation is rejected."""
        if not self._admit("tick", msg.seq, msg.t_s):
            return False
        if (msg.done and msg.seq != self.n_ticks) or not all(u in self._ids for u in msg.lost):
            self.rejected["tick"] += 1
            return False
        if self.tick is not None and msg.seq < self.tick.seq:
            return False
        self.take_tick(msg)
        return self.lockstep and not msg.done and msg.seq < self.next_seq

    def take_tick(self, msg: TickMsg) -> None:
        """An admitted, valid tick not older than the newest held (:meth:`on_tick`)."""
        if self.tick is not None and msg.seq > self.tick.seq:
            self.prev_lost = self._lost
            self.prev_rejoining = frozenset(self.tick.rejoining)
        self.tick = msg
        self._lost = frozenset(msg.lost)
        if self.reparent:
            self._announce()

    def on_leader_state(self, msg: StateMsg, payload: bytes | None, *, now: float) -> None:
        """THE seam: every leader state received passes here before the batch sees it.

        ``now`` is the message's simulated send time in lockstep (``msg.t_s``), the
        agent's simulated time at arrival in realtime. The link (the fault layer, or
        :class:`PassThrough`) returns the copies to deliver and when (``deliver_at``,
        simulated s). Lockstep hands a copy to the batch at the first tick t_k with
        ``t_k >= deliver_at + dt`` (one tick of transport, as :mod:`swarm.bus` does in
        the in-process engine), realtime at the first control step after ``deliver_at``.
        A corrupted copy is decoded again from its flipped bytes and dropped if that
        fails (counted in :attr:`corrupted`), like the in-process engine.
        """
        if msg.uav not in self.rx_seq or not self._admit("state", msg.seq, msg.t_s):
            return
        if self.lockstep:
            got = self._got.setdefault(msg.uav, set())
            if msg.seq in got:  # a leader's repeat of a seq this agent holds
                self.duplicates += 1
                return
            if msg.seq < self.rx_seq[msg.uav] - self.window:
                self.rejected["state"] += 1
                return
            got.add(msg.seq)  # a late one (the repeat of one the transport lost) is taken
            if len(got) > 4 * self.window:
                got.difference_update([q for q in got if q < msg.seq - 2 * self.window])
        elif msg.seq < self.rx_seq[msg.uav]:  # a leader publishes each seq once
            self.rejected["state"] += 1
            return
        if msg.seq > self.rx_seq[msg.uav]:
            self.rx_seq[msg.uav] = msg.seq
        if not self._accepted(msg.uav, msg.seq):  # not (yet) a leader: held for a while
            held = self._held.setdefault(msg.uav, [])
            held.append((msg, payload, now))
            if len(held) > 2 * self.window:
                del held[0]
            return
        self._transmit(msg, payload, now)

    def _transmit(self, msg: StateMsg, payload: bytes | None, now: float) -> None:
        """A leader's state through the link into the queue of deliveries."""
        canon = self._canonical.get(msg.uav)
        if canon is None:
            canon = self._canonical[msg.uav] = self.link.corrupts(msg.uav, self.uav)
        if canon:  # the bytes the in-process engine would corrupt
            payload = codec.encode(dataclasses.replace(msg, wall_ns=0))
        for d in self.link.transmit(msg.uav, self.uav, msg, now=now, payload=payload):
            m = usable(d, codec.decode_state)
            if m is None:
                self.corrupted += 1
                continue
            self._pending.push(d if m is d.msg else dataclasses.replace(d, msg=m))

    def rank_state(self, leader: int, seq: int | None) -> int | None:
        """The inbox's rank of a state of ``leader`` with ``seq`` (read in zenoh's callback,
        before decoding): its seq, or None (dropped there) for one older than the newest
        held or beyond the window."""
        newest = self.rx_seq.get(leader, -1)
        if seq is None or seq > self.anchor + self.window:
            return None
        if seq < newest and not (self.lockstep and seq >= newest - self.window):  # lockstep: a late one
            return None
        return seq

    def record_latency(self, us: float, rx_us: float | None = None) -> None:
        """A leader state's latency from its publisher to this agent's event loop (``us``)
        and to this process (``rx_us``, in zenoh's callback), microseconds. A sample beyond
        MAX_LATENCY_US (a stamp from a bad clock, or a forged one) is not kept."""
        rx = us if rx_us is None else rx_us
        if not (abs(us) <= MAX_LATENCY_US and abs(rx) <= MAX_LATENCY_US):
            return
        self._lat_seen += 1
        if len(self.latency_us) < LATENCY_SAMPLES:
            self.latency_us.append(us)
            self.rx_latency_us.append(rx)
        else:
            j = self._rng.randrange(self._lat_seen)
            if j < LATENCY_SAMPLES:
                self.latency_us[j] = us
                self.rx_latency_us[j] = rx

    def _feed(self, now: float, transport_s: float = 0.0) -> None:
        """Hand the batch every delivery due by ``now - transport_s``, in order of due time
        then arrival."""
        if not self._pending:
            return
        receiver = self.index if self.shared else None  # a shared batch: this member's copy only
        for d in self._pending.pop_due(now - transport_s + EPS_S):
            self.batch.on_leader_state(d.msg, now=now, receiver=receiver)

    def next_due(self) -> float | None:
        return self._pending.next_due()

    # ------------------------------------------------------------ stepping
    def lockstep_ready(self) -> bool:
        """Tick k, its pose and obstacles, and seq k-1 of every live leader are held."""
        k = self.next_seq
        t, p = self.tick, self.pose
        if t is None or t.done or t.seq != k or p is None or p.seq != k:
            return False
        if p.obstacles_seq not in self._obstacles:
            return False
        if self.safety and k not in self._neighbors:
            return False
        lost = self.lost
        # a leader lost at tick k-1 published no state of seq k-1 (restarted since: none yet);
        # one listened to only since a re-parenting at this tick or the previous one (two
        # losses at once: its state of seq k-1 may have been routed before the
        # subscription) is not waited for until its first state arrives
        prev = self.prev_lost
        return all((self.rx_seq[lid] >= k - 1 and not self._hole(lid, k - 1)) or lid in lost or lid in prev
                   or (self.rx_seq[lid] < 0 and self._late.get(lid, -2) >= k - 1)
                   for lid in self.leaders)

    def _hole(self, lid: int, seq: int) -> bool:
        """Lockstep: leader ``lid``'s state ``seq`` is missing between ones received (the
        transport lost it: a router died holding it); the agent waits for it, and the world,
        which then lacks this agent's command, repeats the tick to every agent, whose
        leaders publish their two newest states again (:attr:`prev_state`)."""
        got = self._got.get(lid)
        return bool(got) and seq not in got and min(got) < seq

    def skip_to(self, seq: int) -> None:
        """A restarted process: its first step is tick ``seq`` or later."""
        self.next_seq = max(self.next_seq, seq)

    def step_lockstep(self, *, wall_ns: int = 0) -> Outputs:
        assert self.pose is not None and self.tick is not None
        k = self.next_seq
        now = self.pose.t_s
        self._fly()
        # due by t_k - dt: a state of seq k (due at t_k) waits; the due time alone decides,
        # as in the in-process engine (a corrupted copy may carry any seq)
        self._feed(now, transport_s=self.dt)
        out = self._step(self.pose, now, wall_ns)
        self.next_seq = k + 1
        return out

    def step_realtime(self, now: float, *, wall_ns: int = 0) -> Outputs | None:
        """One control period at the agent's simulated time ``now`` on the newest data."""
        if self.pose is None:
            return None
        if math.isfinite(now):
            self._clock_s = max(self._clock_s, now)
        self._fly()
        self._feed(now)
        return self._step(self.pose, now, wall_ns)

    def _fly(self) -> None:
        """Before a step: the batch flies links(U(k - 1)) (:meth:`AgentBatch.set_links`)."""
        links = self._links_to_fly()
        if links is not self._flown:
            self.batch.set_links(links)
            self._flown = links

    def _step(self, pose: WorldPose, now: float, wall_ns: int) -> Outputs:
        b = self.batch
        b.on_pose(np.array([[pose.x_m, pose.y_m]]), np.array([pose.psi_rad]))
        b.on_obstacles(self._obstacle_set(pose))
        if self.safety:
            b.on_neighbors(self._neighbors_at(pose.seq))
        out = b.step(now=now)
        return self._emit(out, StepRows.of(out), pose, wall_ns)

    def _obstacle_set(self, pose: WorldPose) -> ObstacleSet:
        """The obstacles in force, placed at the pose's t_k."""
        held = self.obstacles
        obs = held.obstacles if held is not None else ()
        if obs != self._obs_src:
            self._obs_src = obs
            self._obs_motion = ObstacleMotion.from_dicts(list(obs), [o["id"] for o in obs])
            self._obs_set = self._obs_motion.at(pose.t_s)
        elif self._obs_motion.moving:  # where the world's obstacles are at the pose's t_k
            self._obs_set = self._obs_motion.at(pose.t_s)
        return self._obs_set

    def _emit(self, out: StepOutput, rows: StepRows, pose: WorldPose, wall_ns: int) -> Outputs:
        """This UAV's command and state from its row of a batch's step (``rows``: the step's
        arrays as Python lists, made once for every member)."""
        self.took_step(rows, pose, wall_ns, self.stale_of(out))
        last = self.last
        assert last is not None
        return last

    def stale_of(self, out: StepOutput) -> tuple[int, ...]:
        """The ids of this UAV's leaders whose states were stale at the step ``out`` (its
        row; formation order)."""
        r, b = self.row, self.batch
        if out.stale is None or not b.is_follower[r] or not out.stale[r].any():
            return ()
        gl = b.leader_idx[r]
        return tuple(self.f.ids[g] for g in sorted({int(gl[j]) for j in range(2) if out.stale[r, j]}))

    def took_step(self, rows: StepRows, pose: WorldPose, wall_ns: int, stale: tuple[int, ...]) -> None:
        """A step of this UAV (its row of ``rows``, at ``pose``): its command and state are
        made when first read (:attr:`last`, :attr:`prev_state`), not for every step: a
        composed process puts a step's batches from its columns."""
        self.steps += 1
        last = self._last
        self._prev = last.state if last is not None else None
        self._prev_src, self._last_src = self._last_src, (rows, self.row, pose, wall_ns, stale)
        self._last = None

    @property
    def last(self) -> Outputs | None:
        """The newest step's command and state."""
        if self._last is None and self._last_src is not None:
            self._last = self._outputs(*self._last_src)
        return self._last

    @property
    def prev_state(self) -> StateMsg | None:
        """Lockstep: the state of the step before :attr:`last`'s."""
        if self._prev is None and self._prev_src is not None:
            self._prev = self._outputs(*self._prev_src).state
        return self._prev

    def _outputs(self, rows: StepRows, r: int, pose: WorldPose, wall_ns: int, stale: tuple[int, ...]) -> Outputs:
        u, (tx, ty) = rows.cmd[r], rows.target[r]
        mode, a_m = rows.mode[r], rows.a_m[r]
        cmd = CommandReport(self.uav, pose.seq, pose.t_s, u[0], u[1], u[2], mode, a_m, tx, ty,
                            rows.safety[r] if rows.safety is not None else 0)
        state = StateMsg(self.uav, pose.seq, pose.t_s, pose.x_m, pose.y_m, pose.psi_rad, a_m, mode,
                         stale, wall_ns)
        return Outputs(cmd, state)


@dataclass(frozen=True, slots=True)
class StepRows:
    """A batch step's outputs as Python lists (floats and ints, the values ``float()`` and
    ``int()`` give of each element): read per member without a NumPy scalar each."""

    cmd: list[list[float]]
    mode: list[int]
    a_m: list[float]
    target: list[list[float]]
    safety: list[int] | None

    @classmethod
    def of(cls, out: StepOutput) -> StepRows:
        return cls(out.cmd.tolist(), out.mode.tolist(), out.a_m.tolist(), out.target.tolist(),
                   out.safety.tolist() if out.safety is not None else None)


class GroupCore:
    """The agents of one composed process stepping as ONE batch (the in-process engine's
    arithmetic, elementwise per member: each UAV gets the command it would get in a batch
    of one). Each member keeps its own :class:`AgentNode`: its leaders' seam and fault
    layer, its windows, its lockstep readiness, its outputs; the group feeds every
    member's pose, obstacles and neighbours into the shared batch's rows and steps it
    once: in lockstep when every member is ready, in realtime at each period of the
    process's one timer (:class:`swarm.runtime.agent_proc.Composer`)."""

    def __init__(self, nodes: list[AgentNode], *, fast: bool | None = None) -> None:
        nodes = sorted(nodes, key=lambda nd: nd.index)
        n0 = nodes[0]
        if len({nd.engine for nd in nodes}) != 1:
            raise SwarmError("a group's agents fly one engine")
        self.nodes = nodes
        self.batch = batch_for(n0.s, n0.f, [nd.index for nd in nodes], n0.engine)
        for r, nd in enumerate(nodes):
            nd.batch, nd.row, nd.shared = self.batch, r, True
        self._flown: Links | None = None
        self._obs_key: tuple[int, ...] = ()
        self._obs: tuple[ObstacleSet, np.ndarray | None] = (ObstacleSet.empty(), None)
        # the members' own outputs of the newest step (poses, headings, its StepOutput)
        self._last: tuple[np.ndarray, np.ndarray, StepOutput] | None = None
        # its poses, rows and each member's stale leaders
        self._rows: tuple[list[WorldPose], StepRows, list[tuple[int, ...]]] | None = None
        fast = FAST_HANDOVER if fast is None else fast
        intra = IntraLinks.of(self.batch, nodes) if fast and n0.lockstep else None
        if intra is not None and not all(nd.link.passes_clean(lid, nd.uav) for nd, lid in intra.pairs):
            intra = None  # a link with faults: each state through its seam
        self._intra = intra
        self._count = intra is not None and not all(isinstance(nd.link, PassThrough) for nd, _ in intra.pairs)
        self.handed = False  # the newest step's states are in their followers' rows already
        self.handed_steps = 0

    def held_tick(self) -> TickMsg | None:
        """Lockstep: the first member's newest tick if every member's newest is of its seq
        (the one window of them all), else None."""
        nodes = self.nodes
        t0 = nodes[0].tick
        if t0 is None or not nodes[0].lockstep:
            return None
        k = t0.seq
        if not all(nd.tick is t0 or (nd.tick is not None and nd.tick.seq == k) for nd in nodes):
            return None
        return t0

    def takes_tick(self, msg: TickMsg) -> bool:
        """Lockstep: ``msg`` is the plain next tick for every member (the tick after the one
        they all hold and the one each steps next; nobody lost or rejoining in it; not the
        last; its time its seq's): each member's
        :meth:`AgentNode.on_tick` would take it as :meth:`AgentNode.take_tick` does and
        answer it as new. Anything else goes through each member's own checks."""
        t0 = self.held_tick()
        k = msg.seq
        if (t0 is None or k != t0.seq + 1 or msg.done or msg.lost or msg.rejoining
                or not self.nodes[0].admits(k, msg.t_s)):  # one anchor for all: held_tick
            return False
        return all(nd.next_seq == k for nd in self.nodes)

    def takes_poses(self, seq: int, poses: tuple[WorldPose, ...]) -> bool:
        """Lockstep: a pose batch every member's :meth:`AgentNode.on_pose` would admit as it
        is (one newest tick held by all, so one window; the batch's seq within it; every
        pose stamped with its seq's time)."""
        if self.held_tick() is None or not poses:
            return False
        t = poses[0].t_s
        return self.nodes[0].admits(seq, t) and all(p.t_s == t for p in poses)  # one anchor for all

    def ready(self) -> bool:
        """Lockstep: every member holds what its tick k needs (:meth:`AgentNode.lockstep_ready`)."""
        return all(nd.lockstep_ready() for nd in self.nodes)

    def _fly_and_feed(self, now: float, transport_s: float = 0.0) -> None:
        """Before a step: the batch flies links(U(k - 1)) (from the tick lists: the same for
        every member), and each member notes them and hands the batch its deliveries due
        by ``now - transport_s`` (:meth:`AgentNode._fly`, :meth:`AgentNode._feed`)."""
        links = self.nodes[0]._links_to_fly()
        if self._flown is None or links is not self._flown:
            self.batch.set_links(links)
            self._flown = links
        for nd in self.nodes:
            nd._flown = nd._links_to_fly()
            nd._feed(now, transport_s)

    def _obstacles(self, poses: list[WorldPose]) -> tuple[ObstacleSet, np.ndarray | None]:
        """The union of the members' obstacles (by id, the world's order) and which member
        senses which (None: all the same set)."""
        sets = [nd._obstacle_set(p) for nd, p in zip(self.nodes, poses, strict=True)]
        key = tuple(id(x) for x in sets)
        if key == self._obs_key and not any(nd._obs_motion.moving for nd in self.nodes):
            return self._obs
        first = sets[0]
        if all(x is first or (np.array_equal(x.ids, first.ids) and not nd._obs_motion.moving)
               for x, nd in zip(sets, self.nodes, strict=True)):
            out: tuple[ObstacleSet, np.ndarray | None] = (first, None)
        else:
            by_id: dict[int, dict[str, Any]] = {}
            for nd in self.nodes:
                for o in nd._obs_src or ():
                    by_id.setdefault(int(o["id"]), o)
            ids = sorted(by_id)
            union = ObstacleMotion.from_dicts([by_id[i] for i in ids], ids).at(poses[0].t_s)
            sensed = np.zeros((len(self.nodes), len(ids)), dtype=bool)
            col = {u: j for j, u in enumerate(ids)}
            for r, x in enumerate(sets):
                for u in x.ids.tolist():
                    sensed[r, col[int(u)]] = True
            out = (union, sensed)
        self._obs_key, self._obs = key, out
        return out

    def _step(self, poses: list[WorldPose], now: float, wall_ns: int, outputs: bool = True) -> list[Outputs] | None:
        b = self.batch
        xyp = np.array([(p.x_m, p.y_m, p.psi_rad) for p in poses])
        P, psi = xyp[:, :2], xyp[:, 2]
        b.on_pose(P, psi)
        b.on_obstacles(*self._obstacles(poses))
        if self.nodes[0].safety:
            parts = [nd._neighbors_at(p.seq) for nd, p in zip(self.nodes, poses, strict=True)]
            b.on_neighbors(Neighbors(np.concatenate([np.full(x.row.size, r, dtype=int) for r, x in enumerate(parts)]),
                                     np.concatenate([x.p for x in parts]), np.concatenate([x.v for x in parts])))
        out = b.step(now=now)
        rows = StepRows.of(out)
        self._last = (P, psi, out)
        nodes = self.nodes
        stale = [()] * len(nodes) if out.stale is None else [nd.stale_of(out) for nd in nodes]
        self._rows = (poses, rows, stale)
        for nd, p, st in zip(nodes, poses, stale, strict=True):
            nd.took_step(rows, p, wall_ns, st)
        return [nd.last for nd in nodes] if outputs else None

    def step_columns(self, wall_ns: int) -> tuple[dict[str, list[Any]], dict[str, list[Any]]]:
        """The newest step's commands and states (the states stamped with ``wall_ns``) as
        columns of their messages' fields, in formation order, read from the step's arrays
        and poses: the values each member's :attr:`AgentNode.last` holds, field for field
        (tests/test_runtime_node.py), without a message made per member."""
        assert self._rows is not None and self._last is not None
        poses, rows, stale = self._rows
        out = self._last[2]
        n = len(poses)
        uav = [nd.uav for nd in self.nodes]
        seq, t_s = [p.seq for p in poses], [p.t_s for p in poses]
        cmd, target = out.cmd, out.target
        cmds = {"uav": uav, "seq": seq, "t_s": t_s, "vx_mps": cmd[:, 0].tolist(),
                "vy_mps": cmd[:, 1].tolist(), "w_radps": cmd[:, 2].tolist(), "mode": rows.mode,
                "a_m": rows.a_m, "target_x_m": target[:, 0].tolist(), "target_y_m": target[:, 1].tolist(),
                "safety": rows.safety if rows.safety is not None else [0] * n}
        states = {"uav": uav, "seq": seq, "t_s": t_s, "x_m": [p.x_m for p in poses],
                  "y_m": [p.y_m for p in poses], "psi_rad": [p.psi_rad for p in poses],
                  "a_m": rows.a_m, "mode": rows.mode, "stale": [list(x) for x in stale],
                  "wall_ns": [wall_ns] * n}
        return cmds, states

    def step_lockstep(self, *, wall_ns: int = 0, outputs: bool = True) -> list[Outputs] | None:
        """Tick k of every member (all :meth:`ready`): their outputs in formation order
        (``outputs``; else each member's :attr:`AgentNode.last` is made when read)."""
        nodes = self.nodes
        poses: list[WorldPose] = [nd.pose for nd in nodes]  # type: ignore[misc]  # all ready
        now = poses[0].t_s
        n0 = nodes[0]
        self._fly_and_feed(now, n0.dt)  # due by t_k - dt (AgentNode.step_lockstep)
        outs = self._step(poses, now, wall_ns, outputs)
        # plain: the group flew the formation's own links at this tick and flies them at
        # the next (no UAV lost or rejoining in this tick's lists nor the previous one's):
        # each member's own leaders are those it flies by and their states all pass its seam
        plain = self._intra is not None and self._flown is n0._links.none
        for nd in nodes:
            nd.next_seq += 1
            if plain and (nd._lost or nd.prev_lost or nd.prev_rejoining or nd.tick.rejoining):  # type: ignore[union-attr]
                plain = False
        self.handed = plain
        if plain:
            self._hand_over(poses)
        return outs

    def _hand_over(self, poses: list[WorldPose]) -> None:
        """Lockstep, a plain step (:meth:`step_lockstep`), no fault on these links: the states of seq k the members just
        published go straight into the rows of their followers in this group (what
        :meth:`AgentNode.on_leader_state` and the next step's feed would write, cell for
        cell: :meth:`LeaderCache.on_cells`, the newest by seq), not one message each
        through the seam; each follower notes them as received (its lockstep readiness).
        Its latency samples are those of leaders in other processes only."""
        il = self._intra
        assert il is not None and self._last is not None
        P, psi, out = self._last
        q = il.q
        t = np.array([p.t_s for p in poses])[q]
        seq = np.array([p.seq for p in poses], dtype=np.int64)[q]
        b = self.batch
        b.leaders.on_cells(il.r, il.c, P[q], psi[q], out.a_m[q], t, seq,
                           compensation=b.params.compensation)
        k = poses[0].seq
        count = self._count
        for nd, lid in il.pairs:
            rx = nd.rx_seq
            if rx[lid] < k:
                rx[lid] = k
            got = nd._got.get(lid)
            if got:  # its holes are those of states from the router only
                got.clear()
            if count:  # a fault layer without faults on these links still counts them
                nd.link.count_clean(lid, nd.uav)
        self.handed_steps += 1

    def step_realtime(self, now: float, *, wall_ns: int = 0) -> list[Outputs] | None:
        """One control period of every member at the simulated time ``now`` on the newest
        data each holds (:meth:`AgentNode.step_realtime`, as one batch); None until every
        member has a pose."""
        poses = [nd.pose for nd in self.nodes]
        if any(p is None for p in poses):
            return None
        if math.isfinite(now):
            for nd in self.nodes:
                nd._clock_s = max(nd._clock_s, now)
        self._fly_and_feed(now)
        return self._step(poses, now, wall_ns)  # type: ignore[arg-type]


@dataclass(frozen=True)
class IntraLinks:
    """The links of a group's batch whose leader is a member too (formation's own links):
    the cells (row ``r``, column ``c``) and the leader's row ``q``; ``pairs``: each
    (follower's node, leader id) once."""

    r: np.ndarray
    c: np.ndarray
    q: np.ndarray
    pairs: tuple[tuple[AgentNode, int], ...]

    @classmethod
    def of(cls, b: AgentBatch, nodes: list[AgentNode]) -> IntraLinks | None:
        row_of = {int(m): j for j, m in enumerate(b.members.tolist())}
        li = b.leader_idx
        inside = b.is_follower[:, None] & np.isin(li, np.array(sorted(row_of)))
        r, c = np.nonzero(inside)
        if not r.size:
            return None
        q = np.array([row_of[int(g)] for g in li[r, c].tolist()], dtype=np.intp)
        ids = nodes[0].f.ids
        cells = zip(r.tolist(), c.tolist(), strict=True)
        pairs = tuple(dict.fromkeys((nodes[j], int(ids[int(li[j, k])])) for j, k in cells))
        return cls(r, c, q, pairs)


# ------------------------------------------------------------------ config from the world
def node_from_config(cfg: RunConfig, uav: int, s: Scenario | None = None) -> AgentNode:
    """Build the node from the world's config reply (DecodeError if it is not valid);
    ``s``: its scenario if already resolved (:func:`resolve_config`; the agents of a
    process share it, as the in-process engine's UAVs do)."""
    if s is None:
        s = resolve_config(cfg)
    f = s.flight_formation
    return AgentNode(s, f, uav, engine=Engine(cfg.engine), link=make_link(s, f), start_tick=cfg.tick)
