"""Whole runs in memory: the real world core (world.node.WorldNode) and real agent cores
(swarm.runtime.agent_node.AgentNode) wired by a fake bus, no zenoh, no processes.

Every message crosses the codec (bytes on the "wire") as in the shells. Agents step in a
random order whenever they are ready, and each agent's state reaches its followers at once,
often before they have stepped the same tick: the result must still equal the in-process
engine's exactly, whatever the order.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from swarm.core.config import Scenario, load_scenario
from swarm.core.enums import Engine
from swarm.core.messages import (
    AgentReport,
    CommandBatch,
    CommandReport,
    NeighborsMsg,
    ObstaclesMsg,
    PoseBatch,
    TickMsg,
    WorldPose,
)
from swarm.engines.inproc import run_inprocess
from swarm.runtime.agent_node import AgentNode, GroupCore, node_from_config
from swarm.wire import codec
from world.node import RESEND_S, AskLauncher, CollectCounters, PoseRows, Send, WorldNode

COLUMNS = ("x", "y", "psi", "mode", "target", "a_m", "cmd", "clearance", "slot")


@dataclass
class FakeBus:
    """The mesh of one lockstep run, in memory, on a fake clock (s)."""

    s: Scenario
    seed: int = 0
    drop_cmd_of: set[int] = field(default_factory=set)  # agents whose commands are never sent
    drop_state: set[tuple[int, int]] = field(default_factory=set)  # (uav, seq): lost once in transit
    now: float = 0.0
    groups: tuple[tuple[int, ...], ...] = ()  # composed processes: their agents step as one batch
    batched: bool = False  # a composed process's commands reach the world as one cmds batch

    def __post_init__(self) -> None:
        self.f = self.s.flight_formation
        self.world = WorldNode(self.s, self.f, "mem", Engine.LOCKSTEP, timeout_s=30.0)
        self.world.pose_rows = self.batched
        # what an agent gets from the world's queryable
        self.cfg = codec.decode("config", codec.encode(self.world.config_reply()))
        self.nodes: dict[int, AgentNode] = {}
        self.followers = {u: [v for v in self.f.ids if v != u] for u in self.f.ids}
        self.rnd = random.Random(self.seed)
        self.sent: list[Any] = []  # every message the world sent, decoded
        self.launcher: list[tuple[str, int]] = []
        for uid in self.f.ids:
            self.start_agent(uid)
        self.cores = [GroupCore([self.nodes[u] for u in g]) for g in self.groups if len(g) > 1]
        self.core_of = {nd.uav: c for c in self.cores for nd in c.nodes}

    def start_agent(self, uid: int) -> None:
        """A fresh agent process: it asks the world for its config now (the world's tick in
        it anchors the agent's window of acceptable ticks)."""
        cfg = codec.decode("config", codec.encode(self.world.config_reply()))
        self.nodes[uid] = node_from_config(cfg, uid)
        self.world.on_alive(uid, True, now=self.now)

    def lose(self, uid: int) -> None:
        """The process of ``uid`` dies (its liveliness token goes away)."""
        self.nodes.pop(uid, None)
        self.world.on_alive(uid, False, now=self.now)

    # ---- the wire
    def _world_sends(self, msg: ObstaclesMsg | WorldPose | TickMsg | NeighborsMsg | PoseRows) -> None:
        if isinstance(msg, PoseRows):  # the batched wire: one poses batch per group, as the shell puts it
            index = self.world.index
            sent = set(msg.rows)
            for g in self.groups:
                sel = sorted(index[u] for u in g if index[u] in sent)
                if not sel:
                    continue
                wire = codec.encode_poses(msg.seq, msg.t_s, msg.columns(self.world.ids, sel))
                assert wire == codec.encode(PoseBatch(msg.seq, msg.t_s, msg.poses(self.world.ids, sel)))
                for q in codec.decode("poses", wire, group=g).poses:
                    self.sent.append(q)
                    if q.uav in self.nodes:
                        self.nodes[q.uav].on_pose(q)
            return
        kind = codec.kind_of(msg)
        payload = codec.encode(msg)
        self.sent.append(codec.decode(kind, payload))
        targets = list(self.nodes) if kind == "tick" else [msg.uav]  # type: ignore[union-attr]
        for uid in targets:
            node = self.nodes.get(uid)
            if node is None:
                continue
            m = codec.decode(kind, payload, sender=None if kind == "tick" else uid)
            if kind == "tick":
                if uid in m.lost and node.steps == 0:  # a restarted process, not taken back yet
                    node.on_tick(m)
                    node.skip_to(m.seq + 1)
                    continue
                if node.on_tick(m):  # a repeat of a tick it answered: its two newest states again
                    if node.prev_state is not None:
                        self._send_state(uid, node.prev_state)
                    assert node.last is not None
                    self._publish(uid, node.last)
            elif kind == "pose":
                node.on_pose(m)
            elif kind == "neighbors":
                node.on_neighbors(m)
            else:
                node.on_obstacles(m)

    def _agents_step(self) -> None:
        stepped = True
        while stepped:
            ready = [u for u, n in self.nodes.items() if n.lockstep_ready()]
            # a composed process steps all its agents at once, when the last one is ready
            ready = [u for u in ready if u not in self.core_of or self.core_of[u].ready()]
            stepped = bool(ready)
            if ready:
                uid = self.rnd.choice(ready)
                core = self.core_of.get(uid)
                if core is None:
                    self._publish(uid, self.nodes[uid].step_lockstep())
                elif self.batched:  # the states each on its key, the commands in one batch
                    outs = core.step_lockstep()
                    for nd, out in zip(core.nodes, outs, strict=True):
                        self._send_state(nd.uav, out.state)
                    cmds = tuple(out.cmd for nd, out in zip(core.nodes, outs, strict=True)
                                 if nd.uav not in self.drop_cmd_of)
                    group = tuple(nd.uav for nd in core.nodes)
                    wire = codec.encode(CommandBatch(max(c.seq for c in cmds), cmds[0].t_s, cmds))
                    self.world.on_cmd_columns(codec.decode("cmds", wire, group=group, columns=True), now=self.now)
                else:
                    for nd, out in zip(core.nodes, core.step_lockstep(), strict=True):
                        self._publish(nd.uav, out)

    def _send_state(self, uid: int, state: Any) -> None:
        if (uid, state.seq) in self.drop_state:  # lost in transit (a router that died), once
            self.drop_state.discard((uid, state.seq))
            return
        payload = codec.encode(state)
        core = self.core_of.get(uid)
        handed = core.nodes if core is not None and core.handed else ()  # as the shell: none to them
        for v in self.followers[uid]:  # every agent that subscribed to uid's states
            if v in self.nodes and uid in self.nodes[v].listen and self.nodes[v] not in handed:
                msg = codec.decode("state", payload, sender=uid)
                self.nodes[v].on_leader_state(msg, payload, now=msg.t_s)
        self.world.on_message("state", codec.decode("state", payload, sender=uid), now=self.now)

    def _publish(self, uid: int, out: Any) -> None:
        self._send_state(uid, out.state)
        if uid not in self.drop_cmd_of:
            cmd = codec.decode("cmd", codec.encode(out.cmd), sender=uid)
            self.world.on_message("cmd", cmd, now=self.now)

    def _perform(self, a: Send | AskLauncher | CollectCounters) -> None:
        w = self.world
        if isinstance(a, Send):
            self._world_sends(a.msg)
        elif isinstance(a, AskLauncher):
            self.launcher.append((a.op, a.uav))
            self.nodes.pop(a.uav, None)  # the launcher's SIGKILL
            if a.op == "restart":
                self.start_agent(a.uav)
            else:
                w.on_launcher_reply("kill", a.uav, True, now=self.now)
        else:
            for n in self.nodes.values():
                w.on_fault_counters(codec.decode_fault_counters(
                    codec.encode_fault_counters(n.uav, n.link.counters())), now=self.now)
            w.counters_collected(now=self.now)

    def fly_ticks(self) -> WorldNode:
        """Run every tick, without the agents' end-of-run reports (the world then waits
        for them)."""
        w = self.world
        while not w.finished_ticks:
            for a in w.poll(self.now):
                self._perform(a)
            self._agents_step()
        return w

    def fly(self, lose_at: dict[int, int] | None = None) -> WorldNode:
        """Run to the end; ``lose_at``: uav -> the tick at which its process dies."""
        lose_at = dict(lose_at or {})
        w = self.world
        while not w.finished:
            actions = w.poll(self.now)
            for a in actions:
                self._perform(a)
            sent = max((m.seq for m in self.sent if isinstance(m, TickMsg)), default=-1)
            for uid, k in list(lose_at.items()):  # dies once tick k is out, before stepping it
                if sent >= k and uid in self.nodes:
                    self.lose(uid)
                    del lose_at[uid]
            self._agents_step()
            if any(n.done for n in self.nodes.values()):
                for n in list(self.nodes.values()):
                    rep = AgentReport(n.uav, n.steps, 0, 0.0, 0.0, 0.0, sum(n.rejected.values()), 0.0, 0.0)
                    w.on_message("report", rep, now=self.now)
                self.nodes.clear()
            if not actions and not w.finished:
                t = w.timer()
                assert t is not None, "the world waits for nothing"
                self.now = max(self.now, t)
        w.check()
        return w


def same_as_inprocess(s: Scenario, w: WorldNode) -> Any:
    ref = run_inprocess(s).recorder
    rec = w.sim.recorder
    assert rec is not None and rec.n_ticks == ref.n_ticks > 0
    for col in COLUMNS:
        np.testing.assert_array_equal(getattr(rec, col), getattr(ref, col), err_msg=col)
    return ref


@pytest.mark.parametrize("name", ["v-straight", "hex-straight"])
@pytest.mark.parametrize("seed", [0, 1])
def test_in_memory_lockstep_equals_inprocess(name: str, seed: int) -> None:
    s = load_scenario(name, ["duration_s=16.0"])
    w = FakeBus(s, seed).fly()
    same_as_inprocess(s, w)
    assert w.resends == 0 and not w.ledger.lost


def test_in_memory_lockstep_with_a_moving_polygon_equals_inprocess() -> None:
    """crossing: the world sends each obstacle with its motion once per sensed set, every
    agent places it at t_k itself: the same run as in-process, bit for bit, while the
    pentagon crosses the followers (3 avoids from 27.8 s, 5 from 32.8 s)."""
    s = load_scenario("crossing", ["duration_s=40.0"])
    bus = FakeBus(s, 2)
    w = bus.fly()
    ref = same_as_inprocess(s, w)
    assert (ref.mode == 2).any()  # someone avoids the moving obstacle
    sent = [m for m in bus.sent if isinstance(m, ObstaclesMsg) and m.obstacles]
    assert sent and all(o["velocity_mps"] == [0.0, 1.5] for m in sent for o in m.obstacles)
    assert len(sent) == bus.f.n  # once per UAV when it starts sensing it, not every tick


FAULTS = ("faults.delay_ms=60", "faults.jitter_ms=30", "faults.loss=0.1",
          "faults.duplicate=0.1", "faults.reorder=0.1", "faults.corrupt=0.15",
          "faults.noise_pos_m=0.05", "faults.compensation=true")


@pytest.mark.parametrize("name,faults", [("v-straight", FAULTS), ("hex-straight", FAULTS),
                                         ("v-straight", ("faults.preset='tcp-loss-5'", "faults.corrupt=0.15"))])
def test_in_memory_lockstep_with_faults_equals_inprocess(name: str, faults: tuple[str, ...]) -> None:
    """The fault layer in each agent's seam gives what the in-process fault bus gives, and
    the world's ledger the same fault metrics (also with head-of-line stalls: tcp-loss-5)."""
    s = load_scenario(name, ["duration_s=10.0", *faults])
    bus = FakeBus(s, 3)
    nodes = dict(bus.nodes)
    w = bus.fly()
    same_as_inprocess(s, w)
    assert sum(n.corrupted for n in nodes.values()) > 0
    mine = w.ledger.extra(s.dt_s, w.sim.n_ticks, faulted=True)
    ref = run_inprocess(s).extra
    for key in ("faults", "lost_messages", "stale_fraction", "stale_time_s", "events"):
        assert mine[key] == ref[key], key


@pytest.mark.parametrize("reparent", [False, True])
def test_in_memory_kill_and_restart_equals_inprocess(reparent: bool) -> None:
    """[[faults.process]]: the world kills 2 at 10 s through the launcher and restarts it at
    15 s: the same run as in-process, the dead UAV's record included; with re-parenting, 4
    flies by 1 from the tick after the kill, and by 2 again once 2 has converged."""
    s = load_scenario("v-straight", ["duration_s=25.0", f"resilience.reparent={str(reparent).lower()}",
                                     "faults.process=[{uav=2, kill_at_s=10.0, restart_at_s=15.0}]"])
    bus = FakeBus(s, 5)
    w = bus.fly()
    assert bus.launcher == [("kill", 2), ("restart", 2)]
    ref = run_inprocess(s)
    same_as_inprocess(s, w)
    texts = [e["text"] for e in w.ledger.events]
    assert texts == [e["text"] for e in ref.extra["events"]]
    if not reparent:
        assert texts == ["uav 2: agent killed", "uav 4: leader link stale", "uav 2: agent restarted",
                         "uav 4: leader link fresh again"]  # 4 follows 2
        return
    assert texts[:2] == ["uav 2: agent killed", "uav 4: re-parented: leaders [2] -> [1] (unavailable [2])"]
    assert texts[2] == "uav 2: agent restarted" and texts[3].startswith("uav 2: converged again")
    assert texts[4] == "uav 4: re-parented: leaders [1] -> [2] (all back)" and len(texts) == 5
    assert w.result({}).extra["reparenting"] == ref.extra["reparenting"]


@pytest.mark.parametrize("reparent", [False, True])
def test_lost_leader_does_not_block_followers(reparent: bool) -> None:
    """V: 3 leads 5. 3's process dies at tick 100: the world repeats the tick with 3 lost
    and 5 keeps stepping on 3's last state (without re-parenting), or on 1's from tick 101
    (with it: 3's own leader)."""
    s = load_scenario("v-straight", ["duration_s=4.0", f"resilience.reparent={str(reparent).lower()}"])
    bus = FakeBus(s, 0)
    five = bus.nodes[5]
    w = bus.fly(lose_at={3: 100})
    assert five.steps == 200
    if reparent:
        assert five.leaders == (1,) and five.batch.leader_idx[0, 0] == s.flight_formation.index(1)
        assert five.batch.leaders.seq[0, 0] == 198  # 1's state of the tick before the last
        assert five.batch.dy_nom[0] == -20.0
    else:
        assert five.leaders == (3,)
        assert five.batch.leaders.seq[0, 0] == 99  # the last state of 3 it got
    assert [d["uav"] for d in w.ledger.lost_log] == [3]
    assert w.sim.recorder is not None and (w.sim.recorder.cmd[101:, 2] == 0.0).all()  # 3 hovers
    ticks = [m for m in bus.sent if isinstance(m, TickMsg) and m.seq == 100]
    assert [t.lost for t in ticks] == [(), (3,)]  # tick 100 again, naming 3 lost


def test_a_silent_agent_gets_the_tick_again_then_the_run_goes_on() -> None:
    s = load_scenario("v-straight", ["duration_s=0.1"])
    bus = FakeBus(s, 0, drop_cmd_of={4})
    w = bus.world
    bus.now = 0.0
    for a in w.poll(bus.now):
        bus._perform(a)
    bus._agents_step()
    assert w.pending == {4} and w.timer() == pytest.approx(RESEND_S)
    bus.now = RESEND_S
    repeat = w.poll(bus.now)
    assert w.resends == 1
    # to every live agent: one that answered publishes its two newest states again (which a
    # pending follower may lack)
    assert [type(a.msg).__name__ for a in repeat] == ["ObstaclesMsg", "WorldPose"] * 5 + ["TickMsg"]
    assert [a.msg.uav for a in repeat[:-1:2]] == [1, 2, 3, 4, 5]  # type: ignore[union-attr]
    bus.lose(4)  # it never answers: its process dies
    assert w.poll(bus.now) and w.k == 1  # tick 0 recorded without it


@pytest.mark.parametrize("lost", [{(1, 50)}, {(1, 50), (2, 120), (3, 121)}])
def test_leader_states_lost_in_transit_are_waited_for_and_the_run_stays_exact(lost: set[tuple[int, int]]) -> None:
    """A state the transport lost (a router died holding it), though a newer one of the
    same leader arrives: the follower does not step on an older state (it waits: a hole in
    the leader's seqs), the world repeats the tick to every agent, the leader publishes its
    two newest states again, and the run is the in-process run bit for bit."""
    s = load_scenario("v-straight", ["duration_s=4.0"])
    bus = FakeBus(s, 0, drop_state=set(lost))
    w = bus.fly()
    assert not bus.drop_state  # each was dropped
    same_as_inprocess(s, w)
    assert 1 <= w.resends <= len(lost) and not w.ledger.lost


def test_start_up_times_out_naming_the_missing_agents() -> None:
    s = load_scenario("v-straight")
    f = s.flight_formation
    w = WorldNode(s, f, "mem", Engine.LOCKSTEP, timeout_s=5.0)
    for uid in (1, 2, 3):
        w.on_alive(uid, True, now=0.0)
    assert w.poll(0.0) == [] and w.timer() == 5.0 and not w.finished
    w.poll(5.0)
    assert w.finished and w.failure is not None and "[4, 5]" in w.failure
    with pytest.raises(Exception, match=r"agents \[4, 5\] did not come up"):
        w.check()


def test_realtime_ticks_on_the_shell_clock() -> None:
    s = load_scenario("v-straight", ["duration_s=1.0"])
    f = s.flight_formation
    w = WorldNode(s, f, "mem", Engine.REALTIME, timeout_s=5.0)
    for uid in f.ids:
        w.on_alive(uid, True, now=100.0)
    first = w.poll(100.0)  # all up at 100 s: tick 0 at once
    assert isinstance(first[-1].msg, TickMsg) and first[-1].msg.seq == 0 and w.k == 1
    assert w.timer() == -math.inf  # a tick ended: poll again once the shell's loop has run
    assert w.poll(100.0) == []  # tick 1 is not due yet
    assert w.timer() == pytest.approx(100.0 + s.dt_s)
    assert w.poll(100.0 + 0.5 * s.dt_s) == []
    # a slow shell: ticks 1 and 2 more than a period late, sent back to back, then tick 3
    late = w.poll(100.0 + 3.5 * s.dt_s)
    while w.timer() == -math.inf:  # one tick per poll: the shell's loop runs in between
        late += w.poll(100.0 + 3.5 * s.dt_s)
    assert [a.msg.seq for a in late if isinstance(a.msg, TickMsg)] == [1, 2, 3]
    assert w.late_ticks == 2 and w.max_behind_s == pytest.approx(2.5 * s.dt_s)


@pytest.mark.parametrize(("name", "uav", "faults"), [
    ("v-straight", 2, ()), ("hex-straight", 1, ()), ("hex-straight", 1, FAULTS),
    ("v-straight", 2, FAULTS)])
def test_in_memory_lockstep_reparenting_equals_inprocess(name: str, uav: int, faults: tuple[str, ...]) -> None:
    """Re-parenting after a kill (the root's, in the hexagon: 2 takes over) happens at the
    same tick in the agents, which learn it from the tick's lost list, as in the in-process
    engine: the same run to the last bit, with the fault layer in every seam too."""
    s = load_scenario(name, ["duration_s=17.0", f"faults.process=[{{uav={uav}, kill_at_s=15.0}}]",
                             *faults])
    w = FakeBus(s, 7).fly()
    ref = run_inprocess(s)
    same_as_inprocess(s, w)
    res = w.result({}).extra
    assert res["reparenting"] == ref.extra["reparenting"] and res["reparenting"]
    assert all(e["t_s"] == 15.02 for e in res["reparenting"])  # one tick after the kill
    if faults:
        mine = w.ledger.extra(s.dt_s, w.sim.n_ticks, faulted=True)
        for key in ("stale_fraction", "stale_time_s", "events"):
            assert mine[key] == ref.extra[key], key
        # the links into live agents (a killed agent's counters die with its process),
        # the new ones (2's followers' from its leader) included
        live = {k: v for k, v in ref.extra["faults"]["links"].items() if int(k.split("->")[1]) != uav}
        assert mine["faults"]["links"] == live
        assert any(f"{a}->{b}" in live for a, b in ((1, 4), (2, 3)))


GROUPS = {"hex-straight": ((1, 2, 3), (4, 5, 6), (7,)), "v-straight": ((2, 1, 5), (3, 4)),
          "crossing": ((1, 2, 3, 4, 5),)}


@pytest.mark.parametrize(("name", "sets"), [
    ("hex-straight", ()), ("v-straight", ()), ("crossing", ()),
    ("hex-straight", FAULTS), ("hex-straight", ("safety.enabled=true", "init.spread_m=15")),
    ("v-straight", ("safety.enabled=true", "init.spread_m=15", *FAULTS)),
])
@pytest.mark.parametrize("batched", [False, True])
def test_composed_agents_stepping_as_one_batch_equal_inprocess_bit_for_bit(name: str, sets: tuple[str, ...],
                                                                          batched: bool) -> None:
    """A composed process's agents step as ONE batch (GroupCore): every member gets, bit
    for bit, the command of its own batch of one: the in-process run, with groups whose
    members sense different obstacles (hex-straight, crossing's moving pentagon), link
    faults in every member's seam, and the safety filter (neighbours of every member in
    one batch)."""
    s = load_scenario(name, ["duration_s=12.0" if name != "crossing" else "duration_s=36.0", *sets])
    bus = FakeBus(s, 4, groups=GROUPS[name], batched=batched)
    assert bus.cores and all(nd.shared for c in bus.cores for nd in c.nodes)
    w = bus.fly()
    same_as_inprocess(s, w)
    # without link faults a leader's state goes straight into its followers' rows in the
    # group (GroupCore._hand_over) at every tick; with them, through each follower's seam
    faulted = FAULTS[0] in sets
    assert any(c._intra is not None for c in bus.cores) != faulted
    assert all(c.handed_steps == (w.sim.n_ticks if c._intra is not None else 0) for c in bus.cores)


def _world_at_tick0(s: Scenario) -> WorldNode:
    w = WorldNode(s, s.flight_formation, "mem", Engine.LOCKSTEP, timeout_s=30.0)
    for uid in w.ids:
        w.on_alive(uid, True, now=1.0)
    w.poll(1.0)
    return w


@pytest.mark.parametrize("case", ["all", "some", "future", "again", "dead"])
def test_the_worlds_column_intake_equals_one_command_at_a_time(case: str) -> None:
    """A cmds batch taken in as columns (WorldNode.on_cmd_columns: at once when every
    entry is of the tick gathered from a live UAV it waits for, else one by one) leaves
    the world as the same commands through on_message one at a time: stored values,
    who it still waits for, what it answers, what it rejects (a tick not sent yet)."""
    s = load_scenario("hex-straight", ["duration_s=2.0", "safety.enabled=true"])
    a, b = _world_at_tick0(s), _world_at_tick0(s)
    k = a.k if case != "future" else a.k + 1  # the tick gathered, or one not sent yet
    ids = [1, 2, 3] if case != "all" else list(a.ids)
    if case == "dead":
        for w in (a, b):
            w.on_alive(2, False, now=1.5)
    cmds = tuple(CommandReport(u, k, 0.0, 0.5 * u, -0.25, 0.1, 1, 0.2 * u, 3.0 + u, -1.0, u % 3)
                 for u in ids)
    if case == "again":  # 1 sent its command already (the world repeated the tick)
        for w in (a, b):
            w.on_message("cmd", cmds[0], now=1.9)
    wire = codec.encode(CommandBatch(max(c.seq for c in cmds), 0.0, cmds))
    got = a.on_cmd_columns(codec.decode("cmds", wire, group=tuple(ids), columns=True), now=2.0)
    want = False
    for c in codec.decode("cmds", wire, group=tuple(ids)).cmds:
        want = b.on_message("cmd", c, now=2.0) or want
    assert got == want and a.pending == b.pending and (case != "all" or not a.pending)
    for attr in ("cmd", "mode", "a_m", "target", "safety", "cmd_seq", "_heard"):
        np.testing.assert_array_equal(getattr(a, attr), getattr(b, attr), err_msg=attr)
    assert a.ledger.rejected == b.ledger.rejected
    assert (a.cmd_seq >= 0).sum() == (0 if case == "future" else len(ids) - (case == "dead"))
    assert sum(a.ledger.rejected.values()) == (len(ids) if case == "future" else 0)


@pytest.mark.parametrize("reparent", [False, True])
@pytest.mark.parametrize("fast", [True, False])
def test_composed_hand_over_through_a_kill_and_restart_equals_inprocess(reparent: bool, fast: bool) -> None:
    """Composed agents handing their states to their own followers straight into the
    group's rows stop doing so while a UAV is lost or rejoining (its followers re-parent:
    each state through the seam) and start again once all are back: bit for bit the
    in-process run, events and every link's counters (the fault layer of the process
    fault counts the states handed on), as through the seam at every tick (``fast``
    False), and with delay compensation of the leaders' states."""
    s = load_scenario("v-straight", ["duration_s=25.0", f"resilience.reparent={str(reparent).lower()}",
                                     "faults.process=[{uav=2, kill_at_s=10.0, restart_at_s=15.0}]",
                                     "faults.compensation=true"])
    bus = FakeBus(s, 5, groups=((1, 3, 5), (2,), (4,)))
    core, = (GroupCore(c.nodes, fast=fast) for c in bus.cores)
    bus.cores, bus.core_of = [core], {nd.uav: core for nd in core.nodes}
    nodes = dict(bus.nodes)
    w = bus.fly()
    assert bus.launcher == [("kill", 2), ("restart", 2)]
    ref = run_inprocess(s)
    same_as_inprocess(s, w)
    assert [e["text"] for e in w.ledger.events] == [e["text"] for e in ref.extra["events"]]
    mine = w.ledger.extra(s.dt_s, w.sim.n_ticks, faulted=True)
    def into_others(links: dict[str, Any]) -> dict[str, Any]:  # 2's first process took its own
        return {k: v for k, v in links.items() if not k.endswith("->2")}

    assert into_others(mine["faults"]["links"]) == into_others(ref.extra["faults"]["links"])
    assert mine["faults"]["links"]["3->5"]["delivered"] == w.sim.n_ticks
    if fast:  # not while 2 was away or rejoining, again since
        assert 0.5 * w.sim.n_ticks < core.handed_steps < w.sim.n_ticks - 250 and core.handed
        assert all(not nd._got.get(lid) for nd, lid in core._intra.pairs)  # type: ignore[union-attr]
    else:
        assert core.handed_steps == 0 and core._intra is None
    assert bool(nodes[5]._got.get(3)) != fast  # 3's states reached 5 through its seam only if slow


def test_a_token_back_within_the_grace_is_an_outage_one_that_stays_away_a_lost_uav() -> None:
    """Several routers (a token grace of 2 s): a token that goes and comes back 10 ms later
    (a client failing over) is recorded as an outage and the UAV flies on; one that stays
    away is a lost UAV once the grace is over, not before; without a grace it is lost at
    once."""
    s = load_scenario("v-straight", ["duration_s=20.0"])
    f = s.flight_formation
    w = WorldNode(s, f, "mem", Engine.REALTIME, token_grace_s=2.0)
    for uid in f.ids:
        w.on_alive(uid, True, now=0.0)
    w.poll(0.0)
    assert w.ticking
    w.on_alive(3, False, now=1.0)
    assert w.timer() is not None and w.timer() <= 3.0 and not w.ledger.lost
    w.on_alive(3, True, now=1.01)
    assert not w.ledger.lost and [o["uav"] for o in w.outages] == [3]
    assert w.outages[0]["token_gap_ms"] == pytest.approx(10.0)
    w.on_alive(4, False, now=2.0)
    w.poll(3.9)
    assert 4 not in w.ledger.lost  # within the grace
    w.poll(4.0)
    assert 4 in w.ledger.lost and 3 not in w.ledger.lost
    stats = w.outage_stats()
    assert stats["token_grace_s"] == 2.0 and stats["reconnect_ms_max"] == pytest.approx(10.0)
    at_once = WorldNode(s, f, "mem", Engine.REALTIME)
    for uid in f.ids:
        at_once.on_alive(uid, True, now=0.0)
    at_once.poll(0.0)
    at_once.on_alive(3, False, now=1.0)
    assert 3 in at_once.ledger.lost and not at_once.outages


def test_obstacles_go_to_a_uav_exactly_when_its_sensed_set_changes() -> None:
    """hex-straight, 24 s: each UAV's sensed obstacles change several times; the world sends
    a UAV its obstacles at tick k if and only if the set it senses at k differs from the
    one it sent that UAV last (the world compares rows, and reads only the rows that moved)."""
    s = load_scenario("hex-straight", ["duration_s=24.0"])
    bus = FakeBus(s, 0)
    w = bus.world
    seen: list[tuple[int, list[tuple[int, ...]]]] = []
    send = w._send_tick

    def spy(**kw: Any) -> None:
        assert w._sensed is not None
        seen.append((w.sim.k, [tuple(np.flatnonzero(r).tolist()) for r in w._sensed]))
        send(**kw)

    w._send_tick = spy  # type: ignore[method-assign]
    bus.fly()
    ids = list(bus.f.ids)
    expect: set[tuple[int, int]] = set()
    last: dict[int, tuple[int, ...] | None] = dict.fromkeys(ids)
    for k, rows in seen:
        for i, uid in enumerate(ids):
            if rows[i] != last[uid]:
                expect.add((uid, k))
                last[uid] = rows[i]
    got = {(m.uav, m.seq) for m in bus.sent if isinstance(m, ObstaclesMsg)}
    assert got == expect
    assert len(expect) > len(ids)  # the sets do change during the run
