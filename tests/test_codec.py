"""The codec: exact round trips and every rejection class, with its kind and field."""

from __future__ import annotations

import dataclasses
import math
import os

import msgpack
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from swarm.core.enums import Mode
from swarm.core.errors import DecodeError
from swarm.core.messages import AgentReport, CommandReport, ObstaclesMsg, RunConfig, StateMsg, TickMsg, WorldPose
from swarm.wire import codec

finite = st.floats(min_value=-codec.MAX_ABS, max_value=codec.MAX_ABS)  # the legal floats
uint = st.integers(min_value=0, max_value=codec.UINT_MAX)
u63 = st.integers(min_value=0, max_value=codec.UINT63_MAX)
ids = st.integers(min_value=0, max_value=10_000)
modes = st.sampled_from([int(m) for m in Mode])

states = st.builds(StateMsg, uav=ids, seq=uint, t_s=finite, x_m=finite, y_m=finite, psi_rad=finite,
                   a_m=finite, mode=modes, stale=st.tuples(ids) | st.just(()), wall_ns=u63)
cmds = st.builds(CommandReport, uav=ids, seq=uint, t_s=finite, vx_mps=finite, vy_mps=finite,
                 w_radps=finite, mode=modes, a_m=finite, target_x_m=finite, target_y_m=finite)
poses = st.builds(WorldPose, uav=ids, seq=uint, t_s=finite, x_m=finite, y_m=finite,
                  psi_rad=finite, obstacles_seq=uint)
ticks = st.builds(TickMsg, seq=uint, t_s=finite, lost=st.lists(ids, max_size=5).map(tuple),
                  done=st.booleans())
positive = st.floats(min_value=1e-6, max_value=1e6)
circle = st.fixed_dictionaries({"id": ids, "shape": st.just("circle"),
                                "center": st.lists(finite, min_size=2, max_size=2),
                                "radius_m": positive})
rect = st.fixed_dictionaries({"id": ids, "shape": st.just("rect"),
                              "center": st.lists(finite, min_size=2, max_size=2),
                              "size": st.lists(positive, min_size=2, max_size=2),
                              "angle_rad": finite})
TRIANGLE = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
PENTAGON = [[3.0, 0.0], [0.9, 2.9], [-2.4, 1.8], [-2.4, -1.8], [0.9, -2.9]]
polygon = st.fixed_dictionaries({"id": ids, "shape": st.just("polygon"),
                                 "center": st.lists(finite, min_size=2, max_size=2),
                                 "vertices": st.sampled_from([TRIANGLE, PENTAGON, PENTAGON[::-1]]),
                                 "angle_rad": finite})
motion = st.one_of(st.just({}),
                   st.fixed_dictionaries({"velocity_mps": st.lists(st.floats(-700.0, 700.0), min_size=2,
                                                                    max_size=2)}),
                   st.just({"path": [[0.0, 1.0, 2.0], [1.5, -3.0, 4.0], [7.0, 0.0, 0.0]]}))
shapes = st.builds(lambda o, m: {**o, **m}, circle | rect | polygon, motion)
obstacles = st.builds(ObstaclesMsg, uav=ids, seq=uint, t_s=finite,
                      obstacles=st.lists(shapes, max_size=4).map(tuple))
reports = st.builds(AgentReport, uav=ids, steps=uint, deadline_misses=uint, step_p99_ms=finite,
                    cpu_s=finite, rss_mb=finite, rejected=uint, loop_s=finite, loop_cpu_s=finite,
                    latency_us=st.lists(finite, max_size=10).map(tuple),
                    rx_latency_us=st.lists(finite, max_size=10).map(tuple), corrupted=uint,
                    superseded=uint)


@settings(max_examples=200, deadline=None)
@given(msg=states | cmds | poses | ticks | obstacles | reports)
def test_round_trip_is_exact(msg: object) -> None:
    kind = codec.kind_of(msg)  # type: ignore[arg-type]
    back = codec.decode(kind, codec.encode(msg), sender=getattr(msg, "uav", None))  # type: ignore[arg-type]
    assert back == msg
    for name, v in vars(msg).items():  # bit-exact floats, not just ==
        if isinstance(v, float):
            assert math.copysign(1.0, v) == math.copysign(1.0, getattr(back, name))


def test_config_round_trip() -> None:
    from swarm.core.config import load_scenario

    s = load_scenario("hex-straight")
    f = s.flight_formation
    msg = RunConfig(run="r1", engine="lockstep", scenario=s.to_toml_dict(), source=s.source,
                    formation=f.to_toml_dict(), ids=f.ids)
    assert codec.decode("config", codec.encode(msg)) == msg


STATE = StateMsg(uav=3, seq=7, t_s=0.14, x_m=1.5, y_m=-2.0, psi_rad=0.1, a_m=0.0,
                 mode=int(Mode.TRACKING), stale=(), wall_ns=1)


def _wire(**changes: object) -> bytes:
    d = codec.to_wire(STATE)
    for k, v in changes.items():
        if v is _DROP:
            d.pop(k)
        else:
            d[k] = v
    return msgpack.packb(d, use_bin_type=True)


_DROP = object()


def _reject(payload: bytes, kind: str = "state", sender: int | None = 3) -> DecodeError:
    with pytest.raises(DecodeError) as e:
        codec.decode(kind, payload, sender=sender)
    assert e.value.kind == kind
    return e.value


@pytest.mark.parametrize("seed", range(50))
def test_random_bytes_rejected(seed: int) -> None:
    import random

    rnd = random.Random(seed)
    payload = bytes(rnd.randrange(256) for _ in range(rnd.randrange(0, 64)))
    for kind in codec.KINDS:
        with pytest.raises(DecodeError) as e:
            codec.decode(kind, payload, sender=3)
        assert e.value.kind == kind and e.value.field


def test_random_bytes_field_is_payload() -> None:
    assert _reject(b"\xc1garbage").field == "payload"  # 0xc1 is never valid msgpack
    assert _reject(b"").field == "payload"
    assert _reject(msgpack.packb([1, 2, 3])).field == "payload"  # not a map
    assert _reject(codec.encode(STATE) + b"\x00").field == "payload"  # trailing bytes
    assert _reject(os.urandom(codec.MAX_PAYLOAD_BYTES + 1)).field == "payload"
    # each kind's byte cap, before unpacking: a 1 MB state is refused unread
    big = _wire(stale=list(range(2000)))
    assert len(big) > codec.MAX_BYTES["state"]
    e = _reject(big)
    assert e.field == "payload" and "more than the 2048 of a state" in str(e)


@pytest.mark.parametrize(("changes", "field"), [
    ({"x_m": _DROP}, "x_m"),  # missing field
    ({"extra": 1}, "extra"),  # unknown field
    ({"x_m": "1.0"}, "x_m"),  # wrong type
    ({"seq": True}, "seq"),  # bool is not an integer
    ({"seq": 1.0}, "seq"),  # float is not an integer
    ({"seq": -1}, "seq"),
    ({"mode": 9}, "mode"),  # not a Mode
    ({"stale": [1, "2"]}, "stale[1]"),
    ({"stale": 3}, "stale"),
    ({"wall_ns": b"\x00"}, "payload"),  # bin: refused while unpacking (no field takes bytes)
    ({"seq": 2**31}, "seq"),  # every integer is bounded: no receiver's int64 array overflows
    ({"seq": 2**64 - 1}, "seq"),  # a valid msgpack uint64
    ({"uav": 2**63}, "uav"),
    ({"wall_ns": 2**63}, "wall_ns"),
    ({"x_m": 1e10}, "x_m"),  # every float is bounded in magnitude
    ({"psi_rad": -1e300}, "psi_rad"),
    ({"a_m": 10**12}, "a_m"),  # an integer for a float, bounded too
    ({"kind": "cmd"}, "kind"),  # a map of another kind
    ({"kind": _DROP}, "kind"),
])
def test_wrong_schema_rejected(changes: dict[str, object], field: str) -> None:
    assert _reject(_wire(**changes)).field == field


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", ["t_s", "x_m", "y_m", "psi_rad", "a_m"])
def test_non_finite_rejected(name: str, bad: float) -> None:
    e = _reject(_wire(**{name: bad}))
    assert e.field == name and "finite" in str(e)


def test_non_finite_in_every_kind() -> None:
    pose = codec.to_wire(WorldPose(3, 1, 0.02, 0.0, 0.0, 0.0, 0))
    pose["y_m"] = math.nan
    assert _reject(msgpack.packb(pose), "pose").field == "y_m"
    cmd = codec.to_wire(CommandReport(3, 1, 0.02, 1.0, 0.0, 0.0, 1, 0.0, 0.0, 0.0))
    cmd["vx_mps"] = math.inf
    assert _reject(msgpack.packb(cmd), "cmd").field == "vx_mps"
    obs = codec.to_wire(ObstaclesMsg(3, 1, 0.0, ({"id": 0, "shape": "circle", "center": [1.0, 2.0],
                                                  "radius_m": 1.0},)))
    obs["obstacles"][0]["center"][1] = math.nan
    assert _reject(msgpack.packb(obs), "obstacles").field == "obstacles[0].center[1]"
    tick = codec.to_wire(TickMsg(1, 0.02))
    tick["t_s"] = math.nan
    assert _reject(msgpack.packb(tick), "tick", None).field == "t_s"


def test_wrong_sender_id_rejected() -> None:
    e = _reject(codec.encode(STATE), sender=4)
    assert e.field == "uav" and "does not match" in str(e)
    cmd = CommandReport(5, 1, 0.02, 1.0, 0.0, 0.0, 1, 0.0, 0.0, 0.0)
    assert _reject(codec.encode(cmd), "cmd", 2).field == "uav"
    codec.decode("cmd", codec.encode(cmd), sender=5)  # the right one passes


@pytest.mark.parametrize("v", [0, 1, 2, 3, 4, 5, 6, 8, 99, _DROP, "7", 7.0])  # this is version 7
def test_wrong_version_rejected(v: object) -> None:
    assert _reject(_wire(v=v)).field == "v"


@pytest.mark.parametrize(("obstacle", "field"), [
    ({"id": 0, "shape": "blob", "center": [0.0, 0.0]}, "obstacles[0].shape"),
    ({"id": 0, "shape": "circle", "center": [0.0, 0.0]}, "obstacles[0].radius_m"),
    ({"id": 0, "shape": "circle", "center": [0.0, 0.0], "radius_m": -1.0}, "obstacles[0].radius_m"),
    ({"id": 0, "shape": "circle", "center": [0.0], "radius_m": 1.0}, "obstacles[0].center"),
    ({"id": 0, "shape": "rect", "center": [0.0, 0.0], "size": [1.0, 0.0], "angle_rad": 0.0},
     "obstacles[0].size"),
    ({"id": 0, "shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0, "z": 1}, "obstacles[0].z"),
    ({"id": 0, "shape": "polygon", "center": [0.0, 0.0], "angle_rad": 0.0,
      "vertices": [[0.0, 0.0], [4.0, 0.0], [2.0, 1.0], [4.0, 4.0], [0.0, 4.0]]}, "obstacles[0].vertices"),
    ({"id": 0, "shape": "polygon", "center": [0.0, 0.0], "angle_rad": 0.0,
      "vertices": [[0.0, 0.0], [4.0, 0.0], [0.0, 4.0], [4.0, 4.0]]}, "obstacles[0].vertices"),
    ({"id": 0, "shape": "polygon", "center": [0.0, 0.0], "angle_rad": 0.0,
      "vertices": [[0.0, 0.0], [4.0, 0.0]]}, "obstacles[0].vertices"),
    ({"id": 0, "shape": "polygon", "center": [0.0, 0.0], "angle_rad": 0.0,
      "vertices": [[math.cos(a), math.sin(a)] for a in range(65)]}, "obstacles[0].vertices"),
    ({"id": 0, "shape": "polygon", "center": [0.0, 0.0], "angle_rad": 0.0,
      "vertices": [[0.0, 0.0], [4.0, 0.0], [0.0, math.inf]]}, "obstacles[0].vertices[2][1]"),
    ({"id": 0, "shape": "polygon", "center": [0.0, 0.0], "angle_rad": 0.0, "size": [1.0, 1.0],
      "vertices": [[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]}, "obstacles[0].size"),
    ({"id": 0, "shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0,
      "path": [[0.0, 1.0, 1.0], [0.0, 2.0, 2.0]]}, "obstacles[0].path"),
    ({"id": 0, "shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0,
      "path": [[0.0, 1.0], [1.0, 2.0, 2.0]]}, "obstacles[0].path[0]"),
    ({"id": 0, "shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0,
      "path": [[0.0, 1.0, 1.0]] * 1025}, "obstacles[0].path"),
    ({"id": 0, "shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0,  # 2 km in 1 s
      "path": [[0.0, 0.0, 0.0], [1.0, 2000.0, 0.0]]}, "obstacles[0].path"),
    ({"id": 0, "shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0,
      "velocity_mps": [0.0, -1001.0]}, "obstacles[0].velocity_mps"),
    ({"id": 0, "shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0, "velocity_mps": [1.0, 0.0],
      "path": [[0.0, 1.0, 1.0], [1.0, 2.0, 2.0]]}, "obstacles[0].path"),
    ({"id": 0, "shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0,
      "velocity_mps": [1.0, math.nan]}, "obstacles[0].velocity_mps[1]"),
])
def test_bad_obstacle_rejected(obstacle: dict[str, object], field: str) -> None:
    d = {"v": codec.SCHEMA_VERSION, "kind": "obstacles", "uav": 3, "seq": 0, "t_s": 0.0,
         "obstacles": [obstacle]}
    assert _reject(msgpack.packb(d), "obstacles").field == field


def test_ext_types_and_bad_utf8_rejected() -> None:
    assert _reject(_wire(x_m=msgpack.ExtType(5, b"xx"))).field == "payload"  # refused unpacking
    raw = bytearray(_wire())
    i = raw.find(b"state")
    raw[i] = 0xFF  # the kind string is no longer UTF-8
    assert _reject(bytes(raw)).field == "payload"


def test_unknown_kind() -> None:
    assert _reject(codec.encode(STATE), "nope").field == "kind"


def test_encode_rejects_unknown_types() -> None:
    with pytest.raises(TypeError):
        codec.encode(object())  # type: ignore[arg-type]


def test_tick_carries_the_rejoining_uavs() -> None:
    t = TickMsg(5, 0.1, (2,), False, (4, 7))
    assert codec.decode("tick", codec.encode(t)) == t
    w = codec.to_wire(t)
    w.pop("rejoining")
    assert _reject(msgpack.packb(w), "tick", None).field == "rejoining"


@settings(max_examples=50, deadline=None)
@given(msg=states, ns=u63)
def test_a_stamped_state_is_the_state_with_its_wall_clock(msg: StateMsg, ns: int) -> None:
    """StateMsg.stamped, the publisher's fast copy, equals dataclasses.replace (every field)."""
    assert msg.stamped(ns) == dataclasses.replace(msg, wall_ns=ns)


@settings(max_examples=100, deadline=None)
@given(msg=states | cmds | poses | ticks | obstacles | reports)
@example(msg=ObstaclesMsg(0, 0, 0.0, ({"id": 0, "shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0},)))
@example(msg=STATE)
def test_a_decoded_message_is_the_dataclass_its_init_makes(msg: object) -> None:
    """The codec fills a decoded message's __dict__ at once (codec._MAKE): the object its
    __init__ makes (same fields in the same order, equal, same hash) and still frozen."""
    kind = codec.kind_of(msg)  # type: ignore[arg-type]
    back = codec.decode(kind, codec.encode(msg), sender=getattr(msg, "uav", None))  # type: ignore[arg-type]
    made = type(msg)(**vars(back))
    assert type(back) is type(msg) and list(vars(back)) == list(vars(made))
    assert back == made and repr(back) == repr(made)
    try:
        h = hash(made)
    except TypeError:  # a field holds a dict (an obstacle's): neither hashes
        with pytest.raises(TypeError):
            hash(back)
    else:
        assert hash(back) == h
    with pytest.raises(dataclasses.FrozenInstanceError):
        back.uav = 0  # type: ignore[attr-defined]


def test_a_message_class_the_fast_path_cannot_make_gets_its_init() -> None:
    """A class with a __post_init__ (or other fields than those checked) is made by its
    __init__, which then runs."""
    seen: list[int] = []

    @dataclasses.dataclass(frozen=True)
    class Checked(StateMsg):
        def __post_init__(self) -> None:
            seen.append(self.uav)

    codec._KIND_OF[Checked] = "state"
    try:
        make = codec._maker(Checked)
        out = make({f.name: getattr(STATE, f.name) for f in dataclasses.fields(StateMsg)})
    finally:
        del codec._KIND_OF[Checked]
    assert type(out) is Checked and seen == [STATE.uav]
