"""The agent's runtime logic without zenoh (AgentNode): what it waits for, what it holds
back, what it drops. Whole runs in memory with the world core: tests/test_world_node.py."""

from __future__ import annotations

import pytest

from swarm.core.config import load_scenario
from swarm.core.messages import ObstaclesMsg, StateMsg, TickMsg, WorldPose
from swarm.runtime.agent_node import GroupCore
from swarm.runtime.agent_proc import AgentNode


def test_node_holds_back_future_leader_state() -> None:
    s = load_scenario("v-straight")
    f = s.flight_formation
    n = AgentNode(s, f, 2, engine="lockstep")
    n.on_obstacles(ObstaclesMsg(2, 0, 0.0, ()))
    n.on_pose(WorldPose(2, 0, 0.0, -10.0, 10.0, 0.0, 0))
    n.on_tick(TickMsg(0, 0.0))
    # the leader's state of tick 0 arrives before 2 steps tick 0: not used at tick 0
    n.on_leader_state(StateMsg(1, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0), None, now=0.0)
    assert n.lockstep_ready()
    out = n.step_lockstep()
    assert out.cmd.mode == 4  # WAITING: no leader state of seq -1 exists
    n.on_pose(WorldPose(2, 1, 0.02, -10.0, 10.0, 0.0, 0))
    assert not n.lockstep_ready()  # no tick 1 yet
    n.on_tick(TickMsg(1, 0.02))
    assert n.lockstep_ready()
    assert n.step_lockstep().cmd.mode != 4
    n.on_pose(WorldPose(2, 2, 0.04, -10.0, 10.0, 0.0, 0))
    n.on_tick(TickMsg(2, 0.04))
    assert not n.lockstep_ready()  # waits for the leader's seq 1
    n.on_tick(TickMsg(2, 0.04, lost=(1,)))  # ... unless the world says it is lost
    assert n.lockstep_ready()


def test_node_waits_for_the_obstacle_set_the_pose_names() -> None:
    s = load_scenario("v-straight")
    f = s.flight_formation
    n = AgentNode(s, f, 1, engine="lockstep")
    n.on_tick(TickMsg(0, 0.0))
    n.on_pose(WorldPose(1, 0, 0.0, 0.0, 0.0, 0.0, 0))
    assert not n.lockstep_ready()
    n.on_obstacles(ObstaclesMsg(1, 0, 0.0, ()))
    assert n.lockstep_ready()
    n.step_lockstep()
    n.on_tick(TickMsg(1, 0.02))
    n.on_pose(WorldPose(1, 1, 0.02, 0.0, 0.0, 0.0, 0))  # set of tick 0 still in force
    assert n.lockstep_ready()
    n.step_lockstep()
    n.on_tick(TickMsg(2, 0.04))
    n.on_pose(WorldPose(1, 2, 0.04, 0.0, 0.0, 0.0, 2))  # a new set, not here yet
    assert not n.lockstep_ready()
    obs = {"id": 0, "shape": "circle", "center": [5.0, 0.0], "radius_m": 1.0}
    n.on_obstacles(ObstaclesMsg(1, 2, 0.04, (obs,)))
    assert n.lockstep_ready()
    assert n.obstacles is not None and n.obstacles.seq == 2


def test_realtime_node_uses_newest_data() -> None:
    s = load_scenario("v-straight")
    f = s.flight_formation
    n = AgentNode(s, f, 2, engine="realtime")
    assert n.step_realtime(0.0) is None  # no pose yet
    n.on_pose(WorldPose(2, 3, 0.06, -10.0, 10.0, 0.0, 0))
    for seq in (5, 4):  # out of order: the newest by seq wins
        n.on_leader_state(StateMsg(1, seq, seq * 0.02, seq * 0.04, 0.0, 0.0, 0.0, 0), None,
                          now=0.1)
    out = n.step_realtime(0.1)
    assert out is not None and out.state.seq == 3
    assert n.batch.leaders.seq[0, 0] == 5


def test_realtime_node_takes_the_world_back_after_an_outage_longer_than_its_window() -> None:
    """Realtime: nothing from the world for 3 s (a router failover through a cut link)
    while the agent's control loop runs on its clock; the messages after the outage are
    seqs 150 ahead of the newest tick held, beyond the 1 s window, and are taken: the
    window is anchored on the agent's own clock too. A seq beyond the clock's window is
    still refused."""
    s = load_scenario("v-straight")
    f = s.flight_formation
    n = AgentNode(s, f, 2, engine="realtime")
    n.on_tick(TickMsg(10, 0.2))
    n.on_pose(WorldPose(2, 10, 0.2, -10.0, 10.0, 0.0, 0))
    n.on_obstacles(ObstaclesMsg(2, 0, 0.0, ()))
    for j in range(1, 151):  # its control loop on its own clock: the last pose, aging
        n.step_realtime(0.2 + j * 0.02)
    k = 160
    n.on_tick(TickMsg(k, k * 0.02))
    assert n.pose.seq == 10 and n.on_pose(WorldPose(2, k, k * 0.02, -9.0, 10.0, 0.0, 0))
    assert n.tick is not None and n.tick.seq == k and n.pose.seq == k
    assert not n.rejected
    far = k + n.window + 1
    assert not n.on_pose(WorldPose(2, far, far * 0.02, -9.0, 10.0, 0.0, 0))
    assert n.rejected["pose"] == 1


def test_corrupted_delivery_is_dropped() -> None:
    from faults.layer import Delivery

    class Corrupting:
        def transmit(self, sender: int, receiver: int, msg: object, *, now: float,
                     payload: bytes | None = None) -> list[Delivery]:
            return [Delivery(now, msg, payload, True, sender, receiver)]

        def corrupts(self, sender: int, receiver: int) -> bool:
            return False  # the node hands over the bytes it got

        def counters(self) -> dict[str, dict[str, int]]:
            return {}

    s = load_scenario("v-straight")
    f = s.flight_formation
    n = AgentNode(s, f, 2, engine="realtime", link=Corrupting())
    n.on_leader_state(StateMsg(1, 1, 0.02, 0.0, 0.0, 0.0, 0.0, 0), b"x", now=0.02)
    assert n.corrupted == 1 and not n.rejected and n.next_due() is None


def test_inbox_drain_yields_to_the_loop() -> None:
    """A wake-up runs only the items queued when it ran; a timer (or a signal handler)
    scheduled meanwhile runs before the items that arrived later."""
    import asyncio

    from swarm.wire.transport import Inbox

    order: list[str] = []

    async def go() -> None:
        loop = asyncio.get_running_loop()
        inbox = Inbox(loop)

        def handler(name: str) -> None:
            order.append(name)
            if name == "a0":  # arrives while draining: a later wake-up
                loop.call_soon(order.append, "timer")
                inbox._push((handler, "b0"))

        for j in range(3):
            inbox._push((handler, f"a{j}"))
        for _ in range(10):
            await asyncio.sleep(0)

    asyncio.run(go())
    assert order == ["a0", "a1", "a2", "timer", "b0"]


@pytest.mark.parametrize("engine", ["realtime", "lockstep"])
def test_node_listens_near_and_further_after_each_reparenting(engine: str) -> None:
    """An agent listens from the start to the leaders one loss can give it (its leader and
    its leader's leader in a deep V), not to every ancestor; once a tick names its leader
    lost it flies by the next one up and asks to listen to the one above that (the next
    loss), and so on."""
    s = load_scenario("v-straight", ['formation="v:4"'])
    f = s.flight_formation
    deep = max(f.ids, key=lambda u: (f.layer[f.index(u)], u))  # the end of an arm, layer 4
    chain = [deep]
    while f.leaders[f.index(chain[-1])]:
        chain.append(f.leaders[f.index(chain[-1])][0])
    parent, grand, great, top = chain[1], chain[2], chain[3], chain[4]
    n = AgentNode(s, f, deep, engine=engine)
    assert set(n.listen) == {parent, grand}
    n.on_tick(TickMsg(0, 0.0))
    assert n.take_new_listens() == []
    n.on_tick(TickMsg(1, 0.02, (parent,)))  # flies by grand (already heard), listens to great
    assert n.take_new_listens() == [great]
    n.on_tick(TickMsg(2, 0.04, (parent, grand)))
    assert n.take_new_listens() == [top]
    assert n.take_new_listens() == []  # once


def test_lockstep_does_not_wait_for_a_leader_first_heard_at_a_double_loss() -> None:
    """Two consecutive ancestors lost on one tick: the new leader (two links up) was not
    listened to, so its state of seq k-1 may never come; the lockstep agent does not wait
    for it until its first state arrives (docs/PROTOCOL.md, "Re-parenting"), but does wait
    for a leader it always heard."""
    s = load_scenario("v-straight", ['formation="v:4"'])
    f = s.flight_formation
    deep = max(f.ids, key=lambda u: (f.layer[f.index(u)], u))
    chain = [deep]
    while f.leaders[f.index(chain[-1])]:
        chain.append(f.leaders[f.index(chain[-1])][0])
    parent, grand, great = chain[1], chain[2], chain[3]
    n = AgentNode(s, f, deep, engine="lockstep")
    n.on_obstacles(ObstaclesMsg(deep, 0, 0.0, ()))
    for k in range(3):
        t = k * 0.02
        lost = (parent, grand) if k >= 1 else ()
        n.on_tick(TickMsg(k, t, lost))
        n.on_pose(WorldPose(deep, k, t, -40.0, -40.0, 0.0, 0))
        if k == 0:
            n.on_leader_state(StateMsg(parent, 0, 0.0, -30.0, -30.0, 0.0, 0.0, 1), None, now=0.0)
        assert n.lockstep_ready(), k  # k = 2 flies by `great`, never heard: not waited for
        assert n.take_new_listens() == (sorted([great, chain[4]]) if k == 1 else [])
        n.step_lockstep()
    assert great in n.leaders
    # once it has been heard, it is waited for like any leader
    n.on_leader_state(StateMsg(great, 2, 0.04, 0.0, 0.0, 0.0, 0.0, 1), None, now=0.04)
    n.on_tick(TickMsg(3, 0.06, (parent, grand)))
    n.on_pose(WorldPose(deep, 3, 0.06, -40.0, -40.0, 0.0, 0))
    assert n.lockstep_ready()
    n.step_lockstep()
    n.on_tick(TickMsg(4, 0.08, (parent, grand)))
    n.on_pose(WorldPose(deep, 4, 0.08, -40.0, -40.0, 0.0, 0))
    assert not n.lockstep_ready()  # seq 3 of `great` not here yet


def test_what_agents_listen_to_grows_linearly_with_the_formation() -> None:
    """A deep V of 301 UAVs: at most 3 listened leaders per agent (every ancestor was
    O(N^2) states through the router, 22,650 subscriptions here)."""
    s = load_scenario("v-straight", ['formation="v:150"'])
    f = s.flight_formation
    total = sum(len(AgentNode(s, f, u, engine=e).listen) for u in f.ids[::10] for e in ("lockstep", "realtime"))
    assert total <= 3 * 2 * len(f.ids[::10])


def test_step_rows_are_the_values_float_and_int_give() -> None:
    """A batch step's outputs read per member as Python lists (StepRows): each value and
    type is what float() / int() of the NumPy element gives, bit for bit."""
    import math

    import numpy as np

    from swarm.core.agent.batch import StepOutput
    from swarm.runtime.agent_node import StepRows

    rng = np.random.default_rng(3)
    n = 9
    out = StepOutput(cmd=rng.normal(size=(n, 3)) * 1e3, mode=rng.integers(0, 4, n), a_m=-rng.random(n),
                     target=rng.normal(size=(n, 2)), dy_cmd=rng.normal(size=n),
                     safety=rng.integers(0, 3, n).astype(np.int8))
    out.cmd[0, 0] = -0.0
    rows = StepRows.of(out)
    for r in range(n):
        for j in range(3):
            v = rows.cmd[r][j]
            assert type(v) is float and v == float(out.cmd[r, j])
            assert math.copysign(1.0, v) == math.copysign(1.0, float(out.cmd[r, j]))
        assert type(rows.mode[r]) is int and rows.mode[r] == int(out.mode[r])
        assert type(rows.a_m[r]) is float and rows.a_m[r] == float(out.a_m[r])
        assert rows.target[r] == [float(out.target[r, 0]), float(out.target[r, 1])]
        assert rows.safety is not None and type(rows.safety[r]) is int and rows.safety[r] == int(out.safety[r])
    assert StepRows.of(StepOutput(out.cmd, out.mode, out.a_m, out.target, out.dy_cmd)).safety is None


def test_a_process_resolves_the_worlds_config_once_for_its_agents() -> None:
    """ConfigMemo: the agents of one process get the same config reply; it is decoded and
    resolved once and their nodes share its scenario; another reply is resolved again, and
    a bad one raises DecodeError naming the field and is not held."""
    from swarm.core.errors import DecodeError
    from swarm.core.messages import RunConfig
    from swarm.runtime.agent_node import node_from_config
    from swarm.runtime.agent_proc import ConfigMemo
    from swarm.wire import codec

    s = load_scenario("hex-straight")
    f = s.flight_formation
    cfg = RunConfig("r1", "lockstep", s.to_toml_dict(), s.source, f.to_toml_dict(), tuple(f.ids))
    payload = codec.encode(cfg)
    memo = ConfigMemo()
    nodes = []
    for uav in f.ids:
        got, scen = memo.resolve(bytes(payload))  # each agent's own reply: equal bytes
        nodes.append(node_from_config(got, uav, scen))
    assert memo.resolved == 1 and got == cfg
    assert all(n.s is nodes[0].s for n in nodes)
    alone = node_from_config(cfg, 7)  # resolved on its own: the same agent
    assert (alone.uav, alone.leaders, alone.f.ids) == (nodes[-1].uav, nodes[-1].leaders, nodes[-1].f.ids)
    other = codec.encode(RunConfig("r2", "lockstep", s.to_toml_dict(), s.source, f.to_toml_dict(),
                                   tuple(f.ids)))
    assert memo.resolve(other)[1] is not nodes[0].s and memo.resolved == 2
    bad = codec.encode(RunConfig("r3", "lockstep", s.to_toml_dict(), s.source, f.to_toml_dict(), (1, 2)))
    with pytest.raises(DecodeError, match="ids"):
        memo.resolve(bad)
    with pytest.raises(DecodeError, match="ids"):
        memo.resolve(bad)  # not held: checked again
    assert memo.resolved == 2


def _group(engine: str = "lockstep") -> tuple[list[AgentNode], GroupCore]:
    s = load_scenario("hex-straight")
    f = s.flight_formation
    nodes = [AgentNode(s, f, int(u), engine=engine) for u in f.ids]
    return nodes, GroupCore(nodes)


def _poses(f_ids: list[int], k: int) -> list[WorldPose]:
    return [WorldPose(u, k, round(k * 0.02, 10), -3.0 * u + 0.1 * k, 2.0 * (u % 3) - 0.05 * k, 0.01 * u, 0)
            for u in f_ids]


def test_a_groups_plain_tick_and_pose_batch_are_taken_as_each_member_would() -> None:
    """A composed lockstep process takes the plain next tick and a pose batch for all its
    members at once (GroupCore.takes_tick / takes_poses, then take_tick / take_pose): the
    same commands and states, tick after tick, as each member's on_tick and on_pose; the
    step's columns are each message's fields; anything else goes member by member."""
    fast, fcore = _group()
    slow, score = _group()
    ids = [nd.uav for nd in fast]
    for nodes in (fast, slow):
        for nd in nodes:
            nd.on_obstacles(ObstaclesMsg(nd.uav, 0, 0.0, ()))
            nd.on_tick(TickMsg(0, 0.0))
    for k in range(6):
        poses = _poses(ids, k)
        if k:
            tick = TickMsg(k, round(k * 0.02, 10))
            assert fcore.takes_tick(tick)
            for nd in fast:
                nd.take_tick(tick)
            for nd in slow:
                assert not nd.on_tick(tick)
        assert fcore.takes_poses(k, tuple(poses))
        for nd, p in zip(fast, poses, strict=True):
            assert nd.take_pose(p)
        for nd, p in zip(slow, poses, strict=True):
            assert nd.on_pose(p)
        assert fcore.ready() and score.ready()
        a = fcore.step_lockstep()
        b = score.step_lockstep()
        assert a == b
        cmds, states = fcore.step_columns(123)
        for j, out in enumerate(a):
            assert {name: col[j] for name, col in cmds.items()} == vars(out.cmd)
            assert {name: col[j] for name, col in states.items()} == {**vars(out.state), "stale": list(out.state.stale),
                                                                     "wall_ns": 123}
    k = 6
    assert not fcore.takes_tick(TickMsg(k, k * 0.02, lost=(3,)))
    assert not fcore.takes_tick(TickMsg(k, k * 0.02, rejoining=(3,)))
    assert not fcore.takes_tick(TickMsg(k - 1, (k - 1) * 0.02))  # a repeat
    assert not fcore.takes_tick(TickMsg(k + 1, (k + 1) * 0.02))  # one skipped
    assert not fcore.takes_tick(TickMsg(k, k * 0.02 + 1e-6))  # not its seq's time
    assert not fcore.takes_tick(TickMsg(k, k * 0.02, done=True))
    poses = _poses(ids, k)
    assert not fcore.takes_poses(k + 2, tuple(_poses(ids, k + 2)))  # beyond the window
    odd = (*poses[:-1], WorldPose(ids[-1], k, 0.0, 0.0, 0.0, 0.0, 0))
    assert not fcore.takes_poses(k, odd)  # one stamped with another time
    fast[3].on_tick(TickMsg(k, k * 0.02))  # one member ahead: the members hold different ticks
    assert not fcore.takes_tick(TickMsg(k, k * 0.02))
    assert not fcore.takes_poses(k, tuple(poses))


def test_a_member_of_a_group_never_makes_a_batch_of_its_own(monkeypatch: pytest.MonkeyPatch) -> None:
    """A node's batch of one is made at first use (1 ms and about 0.1 MiB at 1001 UAVs):
    a composed process's members fly their group's batch and never make their own."""
    from swarm.runtime import agent_node

    made: list[list[int]] = []
    real = agent_node.batch_for
    monkeypatch.setattr(agent_node, "batch_for", lambda s, f, idx, e: made.append(list(idx)) or real(s, f, idx, e))
    s = load_scenario("hex-straight")
    f = s.flight_formation
    solo = AgentNode(s, f, 3, engine="lockstep")
    assert made == []
    assert solo.batch is solo.batch and solo.batch.members.tolist() == [f.index(3)]
    assert made == [[f.index(3)]]
    nodes, core = _group()
    _step_ready(nodes, core)
    assert made[1:] == [list(range(f.n))]  # the group's, and no member's
    assert all(nd.batch is core.batch for nd in nodes)


def _step_ready(nodes: list[AgentNode], core: GroupCore) -> None:
    """Tick 0 of every member of ``core``, stepped as one batch."""
    for nd, p in zip(nodes, _poses([nd.uav for nd in nodes], 0), strict=True):
        nd.on_obstacles(ObstaclesMsg(nd.uav, 0, 0.0, ()))
        nd.on_tick(TickMsg(0, 0.0))
        nd.on_pose(p)
    assert core.ready()
    core.step_lockstep()
