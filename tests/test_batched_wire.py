"""The batched wire (issue 12, part 3; docs/PROTOCOL.md, "Batched wire"): the world sends
each agent process one ``group/<ids>/poses`` message per tick and gets one
``group/<ids>/cmds`` back. The codec's checks of the batches, the access control of a
group's role on a real secured router, and real runs: lockstep equal to the in-process
engine (with link faults and the safety filter, whose neighbours ride in the batch),
realtime (tests/test_compose.py), and bad batches from a stranger on the mesh dropped and
counted."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import child_env, swarm_cmd
from test_compose import group_router  # noqa: F401 - the fixture
from test_runtime import inprocess_timeseries, metrics, swarm_run
from test_security import K, Sink, until_heard
from timeseries_util import assert_same_timeseries

from swarm.core.config import load_scenario
from swarm.core.errors import DecodeError
from swarm.core.messages import (
    CommandBatch,
    CommandReport,
    NeighborsMsg,
    PoseBatch,
    StateBatch,
    StateMsg,
    WorldPose,
)
from swarm.engines.inproc import run_inprocess
from swarm.wire import codec
from swarm.wire.keys import acl
from swarm.wire.transport import Keys, open_session


def pose(u: int, k: int = 7) -> WorldPose:
    return WorldPose(u, k, 0.14, 1.0 * u, -2.0, 0.1, 0)


def cmd(u: int, k: int = 7) -> CommandReport:
    return CommandReport(u, k, 0.14, 8.0, 0.5, -0.1, 0, 0.0, 3.0, 4.0, 0)


BATCH = PoseBatch(7, 0.14, (pose(3), pose(4)), (NeighborsMsg(3, 7, 0.14, (4,), (4.0, -2.0), (8.0, 0.0)),))


# ------------------------------------------------------------------ the codec
def test_batches_round_trip_bit_for_bit() -> None:
    assert codec.decode("poses", codec.encode(BATCH), group=(3, 4)) == BATCH
    c = CommandBatch(7, 0.14, (cmd(3), cmd(4, 6)))  # realtime: an agent a tick behind
    assert codec.decode("cmds", codec.encode(c), group=(3, 4)) == c
    # the poses and commands as columns: entry j is the j-th value of each of its per-UAV
    # message's fields (without the envelope); neighbours, a map each
    d = codec.to_wire(BATCH)
    assert d["kind"] == "poses" and d["v"] == codec.SCHEMA_VERSION == 7
    one = {k: v for k, v in codec.to_wire(pose(3)).items() if k not in ("v", "kind")}
    assert list(d["poses"]) == list(one) and {k: col[0] for k, col in d["poses"].items()} == one
    assert d["poses"]["x_m"] == [3.0, 4.0]
    assert d["neighbors"][0] == {k: v for k, v in codec.to_wire(BATCH.neighbors[0]).items() if k not in ("v", "kind")}
    assert codec.to_wire(c)["cmds"]["seq"] == [7, 6]
    assert codec.decode("cmds", codec.encode(CommandBatch(7, 0.14, ())), group=(3, 4)) == CommandBatch(7, 0.14, ())


def _wire(d: dict[str, Any]) -> bytes:
    import msgpack

    return msgpack.packb(d, use_bin_type=True)  # type: ignore[no-any-return]


def _bad(change: Any) -> dict[str, Any]:
    d = codec.to_wire(BATCH)
    change(d)
    return d


@pytest.mark.parametrize(("change", "field"), [
    (lambda d: [col.append(col[0]) for col in d["poses"].values()], "poses.uav[2]"),  # twice
    (lambda d: d["poses"]["uav"].__setitem__(1, 9), "poses.uav[1]"),  # not in the group
    (lambda d: d["poses"]["seq"].__setitem__(1, 8), "poses.seq[1]"),  # another tick
    (lambda d: d["poses"]["x_m"].__setitem__(0, float("nan")), "poses.x_m[0]"),
    (lambda d: d["poses"]["x_m"].__setitem__(1, "1.0"), "poses.x_m[1]"),
    (lambda d: d["poses"]["obstacles_seq"].__setitem__(1, -1), "poses.obstacles_seq[1]"),
    (lambda d: d["poses"]["uav"].__setitem__(0, True), "poses.uav[0]"),
    (lambda d: d["poses"].update(extra=[1, 2]), "poses.extra"),
    (lambda d: d["poses"].pop("psi_rad"), "poses.psi_rad"),
    (lambda d: d["poses"]["y_m"].pop(), "poses.y_m"),  # shorter than the columns before
    (lambda d: d["poses"].__setitem__("t_s", 0.14), "poses.t_s"),  # not a column
    (lambda d: d.__setitem__("poses", [d["poses"]]), "poses"),  # not a map of columns
    (lambda d: d["neighbors"][0].update(ids=[3]), "neighbors[0].ids"),  # lists the receiver
    (lambda d: d["neighbors"][0].update(pos=[1.0]), "neighbors[0].pos"),
    (lambda d: [col.extend(col[:1] * codec.MAX_GROUP) for col in d["poses"].values()], "poses"),
    (lambda d: d.update(seq=-1), "seq"),
])
def test_bad_batches_name_the_field(change: Any, field: str) -> None:
    with pytest.raises(DecodeError) as e:
        codec.decode("poses", _wire(_bad(change)), group=(3, 4))
    assert e.value.field == field, e.value


def test_a_states_batch_round_trips_and_names_a_bad_value() -> None:
    """A lockstep process's states batch: each entry what its uav/<id>/state carries
    (stale a column of id arrays), all of the batch's tick, each UAV once."""
    b = StateBatch(7, 0.14, (StateMsg(3, 7, 0.14, 1.0, -2.0, 0.1, 0.5, 1, (), 11),
                             StateMsg(4, 7, 0.14, 4.0, -2.0, 0.1, 0.0, 1, (3,), 12)))
    assert codec.decode("states", codec.encode(b), group=(3, 4)) == b
    assert codec.to_wire(b)["states"]["stale"] == [[], [3]]
    for change, field in [(lambda d: d["states"]["stale"].__setitem__(1, [-3]), "states.stale[1][0]"),
                          (lambda d: d["states"]["seq"].__setitem__(0, 6), "states.seq[0]"),
                          (lambda d: d["states"]["uav"].__setitem__(1, 3), "states.uav[1]"),
                          (lambda d: d["states"]["wall_ns"].__setitem__(0, -1), "states.wall_ns[0]")]:
        d = codec.to_wire(b)
        change(d)
        with pytest.raises(DecodeError) as e:
            codec.decode("states", _wire(d), group=(3, 4))
        assert e.value.field == field, e.value


def test_batches_encoded_from_columns_are_the_bytes_of_their_messages() -> None:
    """A composed lockstep process puts its step's commands and states from columns
    (codec.encode_columns): byte for byte what encoding the batch of messages gives."""
    states = (StateMsg(3, 7, 0.14, 1.0, -2.0, 0.1, 0.5, 1, (), 11),
              StateMsg(4, 7, 0.14, 4.0, -2.0, -0.0, 0.0, 2, (3, 1), 11))
    cmds = (cmd(3), CommandReport(4, 7, 0.14, -1e-300, 0.5, -0.1, 3, 2.5, 3.0, -4.0, 2))
    for kind, b in (("states", StateBatch(7, 0.14, states)), ("cmds", CommandBatch(7, 0.14, cmds))):
        entries = getattr(b, kind)
        cols = {name: [getattr(m, name) for m in entries] for name in reversed(list(vars(entries[0])))}
        cols = {k: [list(v) for v in col] if k == "stale" else col for k, col in cols.items()}
        assert codec.encode_columns(kind, 7, 0.14, cols) == codec.encode(b)
        assert codec.decode(kind, codec.encode_columns(kind, 7, 0.14, cols), group=(3, 4)) == b


def test_a_command_from_the_future_and_oversize_batches_are_refused() -> None:
    with pytest.raises(DecodeError) as e:
        codec.decode("cmds", codec.encode(CommandBatch(6, 0.12, (cmd(3, 7),))), group=(3,))
    assert e.value.field == "cmds.seq[0]"
    with pytest.raises(DecodeError) as e:
        codec.decode("cmds", b"\x00" * (codec.MAX_BYTES["cmds"] + 1), group=(3,))
    assert e.value.field == "payload"


@pytest.mark.parametrize(("key", "group"), [
    ("swarm/r/group/3-5/poses", (3, 4, 5)), ("swarm/r/group/0/cmds", (0,)), ("swarm/r/group/3_7-9/cmds", (3, 7, 8, 9)),
    ("swarm/r/group/5_3-4/poses", (5, 3, 4)), ("swarm/r/group/1-300/poses", tuple(range(1, 301))),
    ("swarm/r/group/3_4_5/poses", None),  # not canonical (3-5)
    ("swarm/r/group/3-3/poses", None), ("swarm/r/group/5-3/poses", None), ("swarm/r/group/3_03/poses", None),
    ("swarm/r/group/3_3/poses", None), ("swarm/r/group/1-3_2/poses", None), ("swarm/r/group//poses", None),
    ("swarm/r/group/x/poses", None), ("swarm/r/uav/3/pose", None), ("swarm/r/group/3/poses/x", None),
    ("swarm/r/group/1-5000/poses", None),  # above MAX_GROUP
])
def test_group_of_key(key: str, group: tuple[int, ...] | None) -> None:
    assert codec.group_of_key(key) == group


def test_a_batch_on_a_key_of_uavs_outside_the_formation_is_refused() -> None:
    members = {3: 0, 4: 1}
    kind, _, msg = codec.decode_keyed(("poses", None), "swarm/r/group/3-4/poses", codec.encode(BATCH), members)
    assert kind == "poses" and msg == BATCH
    with pytest.raises(DecodeError) as e:
        codec.decode_keyed(("poses", None), "swarm/r/group/3-4_9/poses", codec.encode(BATCH), members)
    assert e.value.field == "key"


# ------------------------------------------------------------------ access control
def test_acl_gives_a_group_its_batch_keys_only() -> None:
    a = acl([1, 2, 3, 4, 5], run="r", groups=[(2, 3)])
    rules = {r["id"]: r for r in a["rules"]}
    policy = {p["id"]: set(p["rules"]) for p in a["policies"]}
    assert rules["uavs-2-3-batch-put"]["key_exprs"] == ["swarm/r/group/2-3/cmds", "swarm/r/group/2-3/states"]
    assert rules["uavs-2-3-batch-own"]["key_exprs"] == ["swarm/r/group/2-3/poses"]
    assert {"uavs-2-3-batch-put", "uavs-2-3-batch-own"} <= policy["uavs-2-3"]
    assert "swarm/r/group/*/poses" in rules["world-put"]["key_exprs"]


@pytest.mark.timeout(60)
def test_a_group_puts_its_commands_and_forges_no_poses(group_router: Any) -> None:  # noqa: F811
    world, grp = group_router("world"), group_router("uavs-2-3")
    sink = Sink(world, f"{K.prefix}/**")
    until_heard(grp, K.group("2-3", "cmds"), sink, b"cmds-2-3")
    grp.put(K.group("2-3", "poses"), b"forged-poses")  # the world's to put
    grp.put(K.group("4", "cmds"), b"forged-cmds-4")  # another process's
    grp.put(K.group("4", "states"), b"forged-states-4")
    grp.put(K.group("2-3", "states"), b"states-2-3")  # its own
    grp.put(K.group("2-3", "cmds"), b"probe")
    assert sink.wait(b"probe")
    got = sink.payloads()
    assert b"states-2-3" in got
    for bad in (b"forged-poses", b"forged-cmds-4", b"forged-states-4"):
        assert bad not in got, (bad, got)


# ------------------------------------------------------------------ real runs
@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("sets", [[], ["faults.delay_ms=60.0", "faults.loss=0.1", "safety.enabled=true",
                                       "init.spread_m=15"]], ids=["clean", "faults-and-filter"])
def test_lockstep_batched_equals_the_inprocess_engine(sets: list[str], tmp_path: Path,
                                                      no_orphans: None) -> None:
    """hex-straight in processes (1-3), (4-6), (7) on the batched wire, secured: the
    in-process trajectory to 1e-9 m (link faults act on the agents' states, the filter's
    neighbours come in the batch)."""
    sets = ["duration_s=10", *sets]
    ref, _ = inprocess_timeseries(tmp_path, "hex-straight", sets)
    out = tmp_path / "run"
    res = swarm_run(out, "hex-straight", "--engine", "lockstep", "--agents-per-process", "3", "--wire", "batched",
                    *[a for s in sets for a in ("--set", s)], timeout_s=200)
    assert res.returncode == 0, res.stderr
    assert_same_timeseries(ref, out / "timeseries.csv")
    m = metrics(out)
    assert sorted(m["runtime"]["agents"]) == [str(u) for u in range(1, 8)]
    logs = {p.name: p.read_text() for p in (out / "logs").iterdir()}
    assert "batched wire: group 1-3" in logs["agents-1-3.log"]
    assert "batched wire: group 7" in logs["agent-7.log"]
    if sets[1:]:  # the world's stale ledger read the states batches as the states on their own keys
        ref_extra = run_inprocess(load_scenario("hex-straight", sets)).extra
        for k in ("events", "faults", "lost_messages", "stale_fraction", "stale_time_s"):
            assert m[k] == ref_extra[k], k


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_bad_batches_from_a_stranger_are_counted_and_change_nothing(router: str, tmp_path: Path,
                                                                    no_orphans: None) -> None:
    """An insecure mesh (anyone may put): a stranger puts garbage and forged-but-invalid
    batches on both batch keys of a by-hand lockstep run; the world and the agents drop
    and count them, and the run is the in-process one."""
    run = f"bw{time.monotonic_ns() % 10**9}"
    sets = ["duration_s=6"]
    ref, _ = inprocess_timeseries(tmp_path, "v-straight", sets)
    out = tmp_path / "run"
    common = ["--connect", router, "--run", run, "--timeout-s", "60"]
    procs = [subprocess.Popen(swarm_cmd("world", "v-straight", *common, "--engine", "lockstep", "--set", sets[0],
                                        "--out", str(out), "--no-figures", "--no-record", "--wire", "batched",
                                        "--groups", "1-3;4-5"),
                              env=child_env(), stdout=subprocess.DEVNULL, stderr=open(tmp_path / "w.log", "w"))]  # noqa: SIM115
    procs += [subprocess.Popen(swarm_cmd("agent", "--id", g, *common), env=child_env(), stdout=subprocess.DEVNULL,
                               stderr=open(tmp_path / f"a{g}.log", "w")) for g in ("1-3", "4-5")]  # noqa: SIM115
    keys = Keys(run)
    stranger = open_session(connect=[router])
    foreign = codec.encode(PoseBatch(1, 0.02, (pose(4, 1),)))  # valid, but for UAV 4 on group 1-3
    try:
        while procs[0].poll() is None:
            for gid, kind in (("1-3", "poses"), ("4-5", "cmds")):
                stranger.put(keys.group(gid, kind), b"\x93garbage")
            stranger.put(keys.group("1-3", "poses"), foreign)
            time.sleep(0.02)  # the stranger's own rate: not a wait on the run
        for p in procs:
            p.wait(timeout=60)
    finally:
        stranger.close()
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert [p.returncode for p in procs] == [0, 0, 0], (tmp_path / "w.log").read_text()[-2000:]
    assert_same_timeseries(ref, out / "timeseries.csv")
    m = json.loads((out / "metrics.json").read_text())
    assert m["rejected_messages"]["cmds"] > 0, m["rejected_messages"]
    assert int(m["runtime"]["agents"]["1"]["rejected"]) > 0, m["runtime"]["agents"]["1"]


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(("args", "expect"), [
    (["run", "v-straight", "--wire", "batched"], "needs --engine lockstep or realtime"),
    (["world", "v-straight", "--connect", "tcp/127.0.0.1:9", "--wire", "batched"], "needs --groups"),
    (["world", "v-straight", "--connect", "tcp/127.0.0.1:9", "--wire", "batched", "--groups", "1-3"],
     "misses UAVs [4, 5]"),
    (["world", "v-straight", "--connect", "tcp/127.0.0.1:9", "--wire", "batched", "--groups", "1-3;3-5"],
     "in two groups"),
    (["world", "v-straight", "--connect", "tcp/127.0.0.1:9", "--wire", "batched", "--groups", "1-6"],
     "not in the formation"),
    (["world", "v-straight", "--connect", "tcp/127.0.0.1:9", "--groups", "1-5"], "only with --wire batched"),
])
def test_bad_wire_input_is_one_line_exit_2(args: list[str], expect: str) -> None:
    p = subprocess.run(swarm_cmd(*args), env=child_env(), capture_output=True, text=True, timeout=60)
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert expect in lines[0], lines[0]
