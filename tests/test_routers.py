"""No single router to lose: ``swarm run --routers 2`` and a ``kill -9`` of one router
mid-run (real processes, real zenoh sessions on loopback, the secured mesh by default).

Each process is given both routers' endpoints (clients spread over them) and fails over
to the other when its router dies; the tokens that go and come back within the grace
are outages, not lost UAVs; metrics.json records them and the verdict says degraded."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path
from typing import Any

import psutil
import pytest
from conftest import child_env, swarm_cmd
from test_runtime import find_agent, inprocess_timeseries, metrics, start_run
from timeseries_util import assert_same_timeseries

from swarm.runtime.launch import TOKEN_GRACE_S


def routers_of(launcher: subprocess.Popen[str]) -> dict[str, psutil.Process]:
    """The run's routers under ``launcher``: router-1 listens only, router-2 also connects."""
    out = {}
    for p in psutil.Process(launcher.pid).children(recursive=True):
        try:
            cl = p.cmdline()
        except psutil.NoSuchProcess:
            continue
        if "router" in cl and "--listen" in cl:
            out["router-2" if "--connect" in cl else "router-1"] = p
    return out


def fly_and_kill_router(out: Path, name: str, args: list[str], tick: int, watch_factory: Any,
                        kill: tuple[str, ...] = ("router-1",), first: int | str = 1) -> tuple[int, str]:
    """``swarm run name --routers 2 args``; SIGKILL the routers ``kill`` once the world has
    ticked ``tick`` (watched through router-2, which the first agent process, ``--id
    first``, lists first)."""
    launcher = start_run(out, name, "--routers", "2", *args)
    try:
        agent, endpoint, run, key = find_agent(launcher, first)  # type: ignore[arg-type]
        assert endpoint == next(a for a in agent.cmdline() if a.startswith(("tcp/", "tls/")))
        watch_factory(endpoint, run, key).wait_tick(tick)
        rs = routers_of(launcher)
        assert set(rs) == {"router-1", "router-2"}, rs
        listening = {c.laddr.port for c in rs["router-2"].net_connections(kind="tcp")
                     if c.status == psutil.CONN_LISTEN}
        assert int(endpoint.rsplit(":", 1)[1]) in listening  # the watch survives router-1
        for r in kill:
            os.kill(rs[r].pid, signal.SIGKILL)
        _, stderr = launcher.communicate(timeout=150)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    return launcher.returncode, stderr


def check_failover(m: dict[str, Any]) -> None:
    assert m["lost"] == [], m["lost"]
    v = m["verdict"]
    assert v["status"] == "degraded", v
    assert any("router-1 was killed by SIGKILL" in r for r in v["reasons"]), v
    assert [r["name"] for r in m["routers"]["lost"]] == ["router-1"] and m["routers"]["n"] == 2
    o = m["runtime"]["outage"]
    assert o["token_grace_s"] == TOKEN_GRACE_S
    # the world was on router-1 (it lists it first): every UAV's token went and came back,
    # each within the grace (a failover takes milliseconds)
    assert {t["uav"] for t in o["tokens_back"]} == {1, 2, 3, 4, 5}
    assert 0.0 < o["reconnect_ms_max"] < 1e3 * TOKEN_GRACE_S


@pytest.mark.timeout(180)
@pytest.mark.parametrize("extra", [(), ("--agents-per-process", "2", "--wire", "batched")],
                         ids=["per-uav", "composed-batched"])
def test_realtime_run_survives_a_kill_9_of_one_router(extra: tuple[str, ...], tmp_path: Path,
                                                       watch_factory: Any, no_orphans: None) -> None:
    """Also with composed agents on the batched wire: a process of two UAVs fails over
    as one session, its two tokens with it."""
    out = tmp_path / "run"
    rc, err = fly_and_kill_router(out, "v-straight", ["--engine", "realtime", "--set", "duration_s=10", *extra],
                                  150, watch_factory, first="1,2" if extra else 1)
    assert rc == 0, err
    m = metrics(out)
    check_failover(m)
    o = m["runtime"]["outage"]
    ages = o["max_command_age_ms"]
    assert set(ages) == {"1", "2", "3", "4", "5"}
    assert all(0.0 < a < 1e3 * TOKEN_GRACE_S for a in ages.values()), ages  # stale, and not for long
    assert (out / "logs" / "router-1.log").is_file() and (out / "logs" / "router-2.log").is_file()
    assert not list(tmp_path.glob(".run.partial-*"))


@pytest.mark.timeout(240)
@pytest.mark.parametrize("extra", [(), ("--agents-per-process", "2", "--wire", "batched")],
                         ids=["per-uav", "composed-batched"])
def test_lockstep_run_through_a_router_failover_is_the_inprocess_run(extra: tuple[str, ...], tmp_path: Path,
                                                                      watch_factory: Any, no_orphans: None) -> None:
    """Lockstep continues exactly: a tick or a state lost in the dying router is asked for
    again (docs/PROTOCOL.md, "Several routers"), so timeseries.csv is the in-process one;
    also with composed agents stepping as one batch on the batched wire."""
    ref, _ = inprocess_timeseries(tmp_path, "v-straight", ["duration_s=16"])
    out = tmp_path / "run"
    rc, err = fly_and_kill_router(out, "v-straight", ["--engine", "lockstep", "--set", "duration_s=16", *extra],
                                  400, watch_factory, first="1,2" if extra else 1)
    assert rc == 0, err
    check_failover(metrics(out))
    assert_same_timeseries(ref, out / "timeseries.csv")


@pytest.mark.timeout(180)
def test_losing_every_router_fails_the_run_cleanly(tmp_path: Path, watch_factory: Any,
                                                   no_orphans: None) -> None:
    out = tmp_path / "run"
    rc, err = fly_and_kill_router(out, "v-straight", ["--engine", "realtime", "--set", "duration_s=30",
                                                      "--insecure"], 50, watch_factory,
                                  kill=("router-1", "router-2"))
    assert rc == 1, err
    assert "router-" in err and "killed by SIGKILL" in err and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".run.partial-*"))


@pytest.mark.parametrize("args,what", [
    (["--routers", "0", "--engine", "realtime"], "--routers"),
    (["--routers", "9", "--engine", "lockstep"], "--routers"),
    (["--routers", "2"], "--routers"),  # the in-process engine has no router
])
def test_bad_router_counts_are_one_line_and_exit_2(args: list[str], what: str, tmp_path: Path) -> None:
    p = subprocess.run(swarm_cmd("run", "v-straight", "--out", str(tmp_path / "r"), *args), env=child_env(),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and what in lines[0] and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "r").exists()


def test_a_client_of_several_routers_has_a_short_lease_and_open_timeout() -> None:
    """A client given several routers notices a cut one after its own lease, and gives an
    unanswering one a second before the next (bench/bench_failover.py: back after 2.0 s,
    4.3 s with zenoh's 10 s lease); a client of one router keeps zenoh's."""
    import json

    from swarm.wire.transport import DEFAULT_LEASE_MS, FAILOVER_OPEN_TIMEOUT_MS, session_config

    two = session_config(connect=["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"])
    assert json.loads(two.get_json("transport/link/tx/lease")) == DEFAULT_LEASE_MS
    assert json.loads(two.get_json("transport/unicast/open_timeout")) == FAILOVER_OPEN_TIMEOUT_MS
    one = session_config(connect=["tcp/127.0.0.1:7447"])
    assert json.loads(one.get_json("transport/link/tx/lease")) == 10_000  # zenoh's default
    assert json.loads(one.get_json("transport/unicast/open_timeout")) == 10_000
    own = session_config(connect=["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"], lease_ms=3000)
    assert json.loads(own.get_json("transport/link/tx/lease")) == 3000  # one given wins
