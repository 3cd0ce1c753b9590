"""Several UAV agents in one process (issue 12, part 2): ``swarm agent --id 3,4,5`` and
``swarm run --agents-per-process K``. The id syntax and the grouping, the access control
of a composed process's role on a real secured router, and real runs: lockstep equal to
the in-process engine with and without link faults, realtime secured, and a ``kill -9``
of a composed process losing all its UAVs (re-parenting takes over)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path
from typing import Any

import pytest
from conftest import child_env, start_router, stop, swarm_cmd
from test_runtime import fly_and_kill, inprocess_timeseries, metrics, swarm_run
from test_security import K, Sink, until_heard
from timeseries_util import assert_same_timeseries

from swarm.core.errors import ConfigError
from swarm.core.formation import load_formation
from swarm.wire.keys import acl, group_ids, group_role, load_key, make_keys, parse_ids, roles
from swarm.wire.transport import open_session


# ------------------------------------------------------------------ ids and groups
@pytest.mark.parametrize(("text", "ids"), [("3", (3,)), ("3,4,5", (3, 4, 5)), ("3-6", (3, 4, 5, 6)),
                                           ("1-3,7", (1, 2, 3, 7)), (" 2 , 9 ", (2, 9))])
def test_parse_ids(text: str, ids: tuple[int, ...]) -> None:
    assert parse_ids(text) == ids


@pytest.mark.parametrize("text", ["", "x", "3-", "5-3", "3,3", "1-2,2", "-1", "3;4"])
def test_parse_ids_refuses_bad_text(text: str) -> None:
    with pytest.raises(ConfigError) as e:
        parse_ids(text)
    assert "--id" in str(e.value)


def test_group_ids_in_formation_order() -> None:
    assert group_ids([1, 2, 3, 4, 5, 6, 7], 3) == [(1, 2, 3), (4, 5, 6), (7,)]
    assert group_ids([1, 2], 5) == [(1, 2)]
    assert group_role((4,)) == "uav-4" and group_role((1, 2, 3)) == "uavs-1-3"
    with pytest.raises(ConfigError):
        group_ids([1, 2], 0)


def test_acl_of_a_group_is_exactly_its_uavs_roles() -> None:
    a = acl([1, 2, 3, 4, 5], run="r", groups=[(2, 3)])
    assert "uavs-2-3" in {s["id"] for s in a["subjects"]}
    policy = {p["id"]: set(p["rules"]) for p in a["policies"]}
    own = {f"uav-{u}-{w}" for u in (2, 3) for w in ("put", "token", "own", "faults")}
    assert policy["uavs-2-3"] == {"receive", "uav-read", "uav-watch", "uav-ask", "uavs-2-3-batch-put",
                                  "uavs-2-3-batch-own"} | own
    assert roles([1, 2], [(1, 2)])[-1] == "uavs-1-2"
    assert group_role(tuple(range(1, 301))) == "uavs-1-300"  # a file name even for hundreds


# ------------------------------------------------------------------ the router enforces it
@pytest.fixture
def group_router(tmp_path: Path) -> Any:
    d = make_keys(tmp_path / "keys", load_formation("v"), groups=[(2, 3)])
    proc, ep = start_router(tmp_path, "--secure", str(d))
    made: list[Any] = []

    def open_as(role: str) -> Any:
        s = open_session(connect=[ep], key=load_key(d / f"{role}.json5"))
        made.append(s)
        return s

    yield open_as
    for s in made:
        s.close()
    stop(proc)


@pytest.mark.timeout(60)
def test_a_composed_role_puts_its_uavs_keys_and_no_other(group_router: Any) -> None:
    world, grp = group_router("world"), group_router("uavs-2-3")
    sink = Sink(world, f"{K.prefix}/**")
    until_heard(grp, K.state(2), sink, b"two")
    grp.put(K.state(3), b"three")  # its other UAV: allowed
    grp.put(K.state(4), b"forged-4")  # not one of its UAVs
    grp.put(K.cmd(1), b"forged-cmd-1")
    grp.put(K.tick, b"forged-tick")
    grp.put(K.state(2), b"probe")  # last: once it arrived, the forged ones were dropped
    assert sink.wait(b"probe") and sink.wait(b"three")
    got = sink.payloads()
    for bad in (b"forged-4", b"forged-cmd-1", b"forged-tick"):
        assert bad not in got, (bad, got)


# ------------------------------------------------------------------ real runs
LINK_FAULTS = ["faults.delay_ms=60.0", "faults.loss=0.1"]


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("faults", [[], LINK_FAULTS], ids=["clean", "link-faults"])
def test_lockstep_composed_equals_the_inprocess_engine(faults: list[str], tmp_path: Path,
                                                       no_orphans: None) -> None:
    """hex-straight in 3 agent processes (1-3, 4-6, 7), secured: the same trajectory as the
    in-process engine to 1e-9 m; the fault layer applies to every directed link, also
    between two UAVs of one process."""
    sets = ["duration_s=10", *faults]
    ref, _ = inprocess_timeseries(tmp_path, "hex-straight", sets)
    out = tmp_path / "run"
    res = swarm_run(out, "hex-straight", "--engine", "lockstep", "--agents-per-process", "3",
                    *[a for s in sets for a in ("--set", s)], timeout_s=200)
    assert res.returncode == 0, res.stderr
    assert_same_timeseries(ref, out / "timeseries.csv")
    m = metrics(out)
    assert sorted(m["runtime"]["agents"]) == [str(u) for u in range(1, 8)]  # a report per UAV
    assert sorted(p.name for p in (out / "logs").iterdir() if p.name.startswith("agent")) == [
        "agent-7.log", "agents-1-3.log", "agents-4-6.log"]
    if faults:  # the layer dropped states, as in the in-process engine (the trajectories agree)
        assert m["lost_messages"] > 0, m["lost_messages"]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_lockstep_301_uavs_in_7_processes_equals_the_inprocess_engine(tmp_path: Path,
                                                                      no_orphans: None) -> None:
    """Hundreds of UAVs on one host: a 301-UAV deep V in 7 processes of 50 flies through
    every tick with every report (what each agent listens to grows linearly), equal to
    the in-process engine."""
    sets = ['formation="v:150"', "duration_s=1"]
    ref, _ = inprocess_timeseries(tmp_path, "v-straight", sets)
    out = tmp_path / "run"
    res = swarm_run(out, "v-straight", "--engine", "lockstep", "--agents-per-process", "50",
                    *[a for s in sets for a in ("--set", s)], timeout_s=220)
    assert res.returncode == 0, res.stderr
    m = metrics(out)
    assert len(m["runtime"]["agents"]) == 301 and m["lost"] == [] and m["verdict"]["status"] == "ok"
    # a process's agents share the world's config reply: asked once, not once per agent
    asked = [int(re.search(r"config asked (\d+) times", p.read_text()).group(1))  # type: ignore[union-attr]
             for p in (out / "logs").glob("agents-*.log")]
    assert len(asked) == 6 and max(asked) < 10, asked  # six of 50 (and one of its own)
    assert_same_timeseries(ref, out / "timeseries.csv")


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.parametrize("wire", ["per-uav", "batched"])
def test_realtime_all_agents_in_one_process(wire: str, tmp_path: Path, no_orphans: None) -> None:
    out = tmp_path / "run"
    res = swarm_run(out, "v-straight", "--engine", "realtime", "--agents-per-process", "5", "--wire", wire,
                    "--set", "duration_s=12", timeout_s=150)
    assert res.returncode == 0, res.stderr
    m = metrics(out)
    assert m["verdict"]["status"] == "ok", m["verdict"]
    assert sorted(m["runtime"]["agents"]) == ["1", "2", "3", "4", "5"]
    assert m["final_max_deviation_m"] < 0.5


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_kill_9_of_a_composed_process_loses_its_uavs(tmp_path: Path, watch_factory: Any,
                                                     no_orphans: None) -> None:
    """v-straight in processes (1, 2), (3, 4), (5): SIGKILL of the second at 5 s loses 3
    and 4; 5, whose leader was 3, flies by 3's leader 1 (re-parenting) and ends in its slot
    (in-process with the same kills: 0.04 m; 18 m without re-parenting)."""
    out = tmp_path / "run"
    rc, stderr = fly_and_kill(out, "v-straight", ["--engine", "realtime", "--agents-per-process", "2",
                                                  "--set", "duration_s=14"], "3,4", 250, watch_factory)
    m = metrics(out)
    assert sorted(x["uav"] for x in m["lost"]) == [3, 4], m["lost"]
    assert any(e["uav"] == 5 and e["new"] == [1] for e in m["reparenting"]), m["reparenting"]
    assert m["uav"]["5"]["final_deviation_m"] < 0.5
    assert rc in (0, 1), stderr  # the verdict says UAVs were lost


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(("args", "expect"), [
    (["run", "v-straight", "--agents-per-process", "2"], "needs --engine lockstep or realtime"),
    (["run", "v-straight", "--engine", "lockstep", "--agents-per-process", "0"], "at least 1"),
    (["run", "v-straight", "--engine", "lockstep", "--agents-per-process", "2", "--set",
      "faults.process=[{uav=4, kill_at_s=8.0}]"], "[[faults.process]]"),
    (["agent", "--id", "3-x", "--connect", "tcp/127.0.0.1:9"], "--id"),
    (["keys", "KEYDIR", "--formation", "v", "--agents-per-process", "0"], "at least 1"),
])
def test_bad_composition_input_is_one_line_exit_2(args: list[str], expect: str, tmp_path: Path) -> None:
    args = [str(tmp_path / "k") if a == "KEYDIR" else a for a in args]
    p = subprocess.run(swarm_cmd(*args), env=child_env(), capture_output=True, text=True, timeout=60)
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert expect in lines[0]
    assert not (tmp_path / "k").exists()
