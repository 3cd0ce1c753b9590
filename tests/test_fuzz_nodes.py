"""No value the codec accepts may raise: every field of every message kind, fuzzed over
its whole accepted range (hypothesis), decoded and fed down to the agent's batch and the
world's core. What comes out stays finite and within the saturation limits."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm.core.config import load_scenario
from swarm.core.enums import Engine, Mode
from swarm.core.errors import DecodeError
from swarm.runtime.agent_node import AgentNode
from swarm.wire import codec
from swarm.wire.codec import MAX_ABS, SCHEMA_VERSION, UINT63_MAX, UINT_MAX
from world.node import WorldNode

S = load_scenario("v-straight", ["duration_s=2.0"])
F = S.flight_formation
DT = S.dt_s
IDS = [int(u) for u in F.ids]

uints = st.one_of(st.integers(0, 600), st.integers(0, UINT_MAX), st.sampled_from([0, 1, UINT_MAX - 1, UINT_MAX]))
floats = st.one_of(st.floats(-MAX_ABS, MAX_ABS, allow_nan=False, allow_infinity=False),
                   st.floats(-50.0, 50.0), st.sampled_from([0.0, -0.0, 5e-324, MAX_ABS, -MAX_ABS]))
ids = st.one_of(st.sampled_from(IDS), uints)
modes = st.sampled_from([int(m) for m in Mode])
pair = st.lists(floats, min_size=2, max_size=2)
pos_pair = st.lists(st.floats(1e-300, MAX_ABS), min_size=2, max_size=2)
PENTAGON = [[3.0, 0.0], [0.9, 2.9], [-2.4, 1.8], [-2.4, -1.8], [0.9, -2.9]]
velocity = st.lists(st.floats(-700.0, 700.0), min_size=2, max_size=2)  # <= 1000 m/s (the codec's bound)


def slow_path(points: list[tuple[float, float, float]]) -> list[list[float]]:
    """Sorted points made a path the codec accepts: each segment no faster than 900 m/s
    (its direction kept), so anywhere in space and time but at most the codec's speed. A
    segment shorter in time than 1e-290 s stays where it is: at subnormal durations the
    rounding of 900 m/s x dt alone can exceed the codec's 1000 m/s (hypothesis found
    4.95e-321 m in 4.94e-324 s)."""
    pts = sorted(points)
    out = [list(pts[0])]
    for t, x, y in pts[1:]:
        t0, x0, y0 = out[-1]
        dx, dy = x - x0, y - y0
        d = math.hypot(dx, dy)
        if t - t0 < 1e-290:
            k = 0.0
        else:
            k = min(1.0, 900.0 * (t - t0) / d) if d > 0 else 1.0
        out.append([t, min(MAX_ABS, max(-MAX_ABS, x0 + k * dx)), min(MAX_ABS, max(-MAX_ABS, y0 + k * dy))])
    return out


obstacle = st.one_of(
    st.fixed_dictionaries({"id": uints, "shape": st.just("circle"), "center": pair,
                           "radius_m": st.floats(1e-300, MAX_ABS)}),
    st.fixed_dictionaries({"id": uints, "shape": st.just("rect"), "center": pair, "size": pos_pair,
                           "angle_rad": floats}),
    st.fixed_dictionaries({"id": uints, "shape": st.just("polygon"), "center": pair,
                           "vertices": st.floats(1e-3, 1e6).map(lambda k: [[k * x, k * y] for x, y in PENTAGON]),
                           "angle_rad": floats, "velocity_mps": velocity}),
    st.fixed_dictionaries({"id": uints, "shape": st.just("circle"), "center": pair,
                           "radius_m": st.floats(1e-300, MAX_ABS),
                           "path": st.lists(st.tuples(st.floats(0.0, MAX_ABS), floats, floats), min_size=2,
                                            max_size=4, unique_by=lambda p: p[0]).map(slow_path)}))


def fields(kind: str, uav: Any = None) -> st.SearchStrategy[dict[str, Any]]:
    """A message of ``kind`` anywhere in what the codec accepts; ``t_s`` is often its
    tick's own time, so that messages also pass the receivers' tick checks."""
    u = ids if uav is None else st.just(uav)
    seq = st.one_of(st.integers(0, 120), uints)
    base = {
        "state": {"uav": u, "seq": seq, "t_s": floats, "x_m": floats, "y_m": floats, "psi_rad": floats,
                  "a_m": floats, "mode": modes, "stale": st.lists(ids, max_size=4),
                  "wall_ns": st.integers(0, UINT63_MAX)},
        "cmd": {"uav": u, "seq": seq, "t_s": floats, "vx_mps": floats, "vy_mps": floats, "w_radps": floats,
                "mode": modes, "a_m": floats, "target_x_m": floats, "target_y_m": floats,
                "safety": st.sampled_from([0, 1, 2])},
        "pose": {"uav": u, "seq": seq, "t_s": floats, "x_m": floats, "y_m": floats, "psi_rad": floats,
                 "obstacles_seq": seq},
        "obstacles": {"uav": u, "seq": seq, "t_s": floats, "obstacles": st.lists(obstacle, max_size=4)},
        "neighbors": {"uav": u, "seq": seq, "t_s": floats,
                      "ids": st.lists(ids, max_size=5, unique=True).map(sorted),
                      "pos": st.lists(floats, min_size=10, max_size=10),
                      "vel": st.lists(floats, min_size=10, max_size=10)},
        "tick": {"seq": seq, "t_s": floats, "lost": st.lists(ids, max_size=4), "done": st.booleans(),
                 "rejoining": st.lists(ids, max_size=4)},
        "report": {"uav": u, "steps": uints, "deadline_misses": uints, "step_p99_ms": floats, "cpu_s": floats,
                   "rss_mb": floats, "rejected": uints, "loop_s": floats, "loop_cpu_s": floats,
                   "latency_us": st.lists(floats, max_size=4), "rx_latency_us": st.lists(floats, max_size=4),
                   "corrupted": uints, "superseded": uints},
    }[kind]

    def timed(d: dict[str, Any], on_time: bool) -> dict[str, Any]:
        if on_time and "seq" in d and d["seq"] * DT <= MAX_ABS:
            d = {**d, "t_s": d["seq"] * DT}
        if kind == "neighbors":  # two numbers of position and of velocity per id
            d = {**d, "pos": d["pos"][:2 * len(d["ids"])], "vel": d["vel"][:2 * len(d["ids"])]}
        return d

    return st.builds(timed, st.fixed_dictionaries(base), st.booleans())


def wire(kind: str, d: dict[str, Any]) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": kind, **d})


def decoded(kind: str, d: dict[str, Any], sender: int | None) -> Any:
    """The codec accepts every generated message (else the strategy is wrong), except a
    sender id that does not match its key."""
    try:
        return codec.decode(kind, wire(kind, d), sender=sender)
    except DecodeError as e:
        assert e.field == "uav", e  # only the sender check may refuse it
        return None


AGENT_KINDS = ["pose", "obstacles", "neighbors", "tick", "state"]
S_SAFE = load_scenario("v-straight", ["duration_s=2.0", "safety.enabled=true"])


def feed_agent(node: AgentNode, kind: str, d: dict[str, Any], now: float) -> None:
    """What the agent's shell does with a decoded sample (swarm/runtime/agent_proc.py)."""
    sender = d.get("uav") if kind == "state" else node.uav if kind in ("pose", "obstacles") else None
    if kind == "neighbors":  # for this UAV, not naming it
        d = {**keep_ids(d, lambda u: u != node.uav), "uav": node.uav}
        sender = node.uav
    if kind == "state" and sender not in node.leaders and node.leaders:  # (the leader gets them too)
        d = {**d, "uav": node.leaders[0]}
        sender = node.leaders[0]
    m = decoded(kind, d, sender)
    if m is None:
        return
    if kind == "pose":
        node.on_pose(m)
    elif kind == "obstacles":
        node.on_obstacles(m)
    elif kind == "neighbors":
        node.on_neighbors(m)
    elif kind == "tick":
        node.on_tick(m)
    else:
        if m.wall_ns:
            node.record_latency(1e-3 * (now * 1e9 - m.wall_ns))
        node.rank_state(m.uav, m.seq)
        node.on_leader_state(m, wire(kind, d), now=m.t_s if node.lockstep else now)


def keep_ids(d: dict[str, Any], keep: Any) -> dict[str, Any]:
    """A neighbours message with only the ids for which ``keep(id)`` holds (and their
    positions and velocities)."""
    js = [j for j, u in enumerate(d["ids"]) if keep(u)]
    return {**d, "ids": [d["ids"][j] for j in js],
            "pos": [d["pos"][2 * j + a] for j in js for a in (0, 1)],
            "vel": [d["vel"][2 * j + a] for j in js for a in (0, 1)]}


def check_outputs(node: AgentNode) -> None:
    if node.last is None:
        return
    c, cc = node.last.cmd, S.control
    u = np.array([c.vx_mps, c.vy_mps, c.w_radps])
    assert np.isfinite(u).all(), c
    assert cc.vx_min_mps - 1e-9 <= c.vx_mps <= cc.vx_max_mps + 1e-9, c
    assert abs(c.vy_mps) <= cc.vy_max_mps + 1e-9 and abs(c.w_radps) <= cc.w_max_radps + 1e-9, c
    assert math.isfinite(c.a_m) and math.isfinite(c.target_x_m) and math.isfinite(c.target_y_m), c


messages = st.lists(st.sampled_from(AGENT_KINDS).flatmap(lambda k: st.tuples(st.just(k), fields(k))),
                    min_size=1, max_size=25)
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.parametrize("engine", [Engine.LOCKSTEP, Engine.REALTIME])
@pytest.mark.parametrize("uav", [1, 2, 5])  # the leader, a first-layer and a second-layer follower
@pytest.mark.parametrize("safety", [False, True])
@FUZZ
@given(first=st.tuples(fields("pose"), fields("obstacles"), fields("neighbors")), msgs=messages)
def test_agent_takes_any_accepted_message(engine: Engine, uav: int, safety: bool,
                                          first: tuple[dict[str, Any], dict[str, Any], dict[str, Any]],
                                          msgs: list[tuple[str, dict[str, Any]]]) -> None:
    node = AgentNode(S_SAFE if safety else S, F, uav, engine=engine)
    now = 0.0
    # tick 0 with a fuzzed pose, obstacle set and neighbours of its own: the batch steps on them
    zero = {"seq": 0, "t_s": 0.0}
    preamble = [("tick", {**zero, "lost": [], "done": False, "rejoining": []}),
                ("obstacles", {**first[1], **zero, "uav": uav}),
                ("neighbors", {**keep_ids(first[2], lambda u: u in IDS), **zero}),
                ("pose", {**first[0], **zero, "uav": uav, "obstacles_seq": 0})]
    for kind, d in [*preamble, *msgs]:
        feed_agent(node, kind, d, now)
        if node.lockstep:
            if node.lockstep_ready():
                node.step_lockstep()
        else:
            now += DT
            node.step_realtime(node.pose.t_s + DT if node.pose is not None else now)
        check_outputs(node)
    assert node.steps >= 1 and node.anchor <= UINT_MAX


WORLD_KINDS = ["cmd", "state", "report", "tick"]
world_messages = st.lists(st.sampled_from(WORLD_KINDS).flatmap(lambda k: st.tuples(st.just(k), fields(k))),
                          min_size=1, max_size=30)


@pytest.mark.parametrize("engine", [Engine.LOCKSTEP, Engine.REALTIME])
@FUZZ
@given(msgs=world_messages, at=st.lists(st.booleans(), min_size=30, max_size=30))
def test_world_takes_any_accepted_message(engine: Engine, msgs: list[tuple[str, dict[str, Any]]],
                                          at: list[bool]) -> None:
    w = WorldNode(S, F, "fuzz", engine, timeout_s=5.0)
    now = 0.0
    for uid in IDS:
        w.on_alive(uid, True, now=now)
    index = {u: i for i, u in enumerate(IDS)}
    for j, (kind, d) in enumerate(msgs):
        if kind in ("cmd", "state", "report") and d["uav"] not in index:
            d = {**d, "uav": IDS[d["uav"] % len(IDS)]}
        if at[j] and kind in ("cmd", "state"):
            d = {**d, "seq": w.k, "t_s": w.k * DT}  # the tick it waits for
        m = decoded(kind, d, d.get("uav"))
        if m is not None:
            w.on_message(kind, m, now=now)
        now += DT / 2
        w.poll(now)
        assert np.isfinite(w.sim.p).all() and np.isfinite(w.sim.psi).all()
        assert np.isfinite(w.cmd).all()
    w.poll(now + 10.0)
