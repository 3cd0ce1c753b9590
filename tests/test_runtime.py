"""The multi-process runtime over real zenoh: real processes, loopback endpoints chosen by
the OS, multicast off, start-up and mid-run events driven by readiness (liveliness
tokens, world ticks), never by fixed sleeps."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import psutil
import pytest
from conftest import child_env, descendants, stop, swarm_cmd
from timeseries_util import assert_same_timeseries, read_timeseries

from swarm.core.config import load_scenario
from swarm.core.formation import potential_leaders
from swarm.core.messages import CommandReport, StateMsg
from swarm.engines.inproc import run_inprocess
from swarm.output.rundir import TIMESERIES_COLUMNS, write_timeseries
from swarm.wire import codec
from swarm.wire.transport import Keys, open_session

pytestmark = [pytest.mark.slow]


# ------------------------------------------------------------------ helpers
def inprocess_timeseries(tmp: Path, name: str, overrides: list[str]) -> tuple[Path, dict[str, Any]]:
    r = run_inprocess(load_scenario(name, overrides))
    path = tmp / f"{name}-inproc.csv"
    write_timeseries(path, r)
    return path, r.metrics


def swarm_run(out: Path, name: str, *args: str, timeout_s: float = 90.0
              ) -> subprocess.CompletedProcess[str]:
    cmd = swarm_cmd("run", name, "--out", str(out), "--no-figures", "--no-record", "--quiet", *args)
    return subprocess.run(cmd, env=child_env(), capture_output=True, text=True, timeout=timeout_s)


def start_run(out: Path, name: str, *args: str) -> subprocess.Popen[str]:
    cmd = swarm_cmd("run", name, "--out", str(out), "--no-figures", "--no-record", "--quiet", *args)
    return subprocess.Popen(cmd, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def metrics(out: Path) -> dict[str, Any]:
    return json.loads((out / "metrics.json").read_text())  # type: ignore[no-any-return]


def find_agent(launcher: subprocess.Popen[str], uav: int, timeout_s: float = 60.0
               ) -> tuple[psutil.Process, str, str, Path | None]:
    """The agent process of ``uav`` under ``launcher``, with its endpoint, run id and the
    run's monitor key (None for an ``--insecure`` run). (Polls the process table: the only
    view a test has of another program's children.)"""
    deadline = timeout_s
    waited = 0.0
    while True:
        for p in psutil.Process(launcher.pid).children(recursive=True):
            try:
                cl = p.cmdline()
            except psutil.NoSuchProcess:
                continue
            if "agent" in cl and "--id" in cl and cl[cl.index("--id") + 1] == str(uav):
                key = Path(cl[cl.index("--key") + 1]).parent / "monitor.json5" if "--key" in cl else None
                return p, cl[cl.index("--connect") + 1], cl[cl.index("--run") + 1], key
        assert launcher.poll() is None, launcher.communicate()
        if waited > deadline:
            raise TimeoutError(f"no agent {uav} under the launcher")
        psutil.wait_procs([psutil.Process(launcher.pid)], timeout=0.05)
        waited += 0.05

def fly_and_kill(out: Path, name: str, args: list[str], who: int | str, tick: int, watch_factory: Any,
                 timeout_s: float = 120.0) -> tuple[int, str]:
    """``swarm run name args`` into ``out``; SIGKILL the agent process of ``who`` (a UAV
    id, or the ``--id`` of a composed process, ``"3,4"``) once the world has ticked
    ``tick``; the launcher's exit status and stderr."""
    launcher = start_run(out, name, *args)
    try:
        victim, endpoint, run, key = find_agent(launcher, who)  # type: ignore[arg-type]
        watch_factory(endpoint, run, key).wait_tick(tick)
        os.kill(victim.pid, signal.SIGKILL)
        _, stderr = launcher.communicate(timeout=timeout_s)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    return launcher.returncode, stderr



# ------------------------------------------------------------------ lockstep == in-process
# Shortened so that each test stays well under a minute, but long enough that every
# obstacle interaction of the scenario has begun (times from the in-process engine):
# v-straight: 3 avoids from 15.0 s, 5 maintains from 15.1 s and avoids from 20.1 s;
# hex-straight: 3 and 5 avoid from 7.5 / 12.5 s, 6 and 7 maintain from 7.5 / 12.6 s;
# v-circle: 4's first avoidance 29.6-40.7 s; hex-circle: 2 and 4 avoid from 15.8 s,
# 6 and 7 maintain from 15.9 s (their first events end by 28.6 s); crossing (a pentagon
# moving across the path at 1.5 m/s): 3 avoids from 27.8 s, 5 from 32.8 s, 2 from 35.6 s,
# 4 from 37.8 s (the agents place the moving obstacle at t_k themselves).
LOCKSTEP_CASES = {
    "v-straight": ("duration_s=24", {3, 5}),
    "hex-straight": ("duration_s=20", {3, 5}),
    "v-circle": ("duration_s=42", {4}),
    "hex-circle": ("duration_s=30", {2, 4}),
    "crossing": ("duration_s=40", {2, 3, 4, 5}),
}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(LOCKSTEP_CASES))
def test_lockstep_equals_inprocess(name: str, tmp_path: Path, no_orphans: None) -> None:
    override, avoiders = LOCKSTEP_CASES[name]
    ref, ref_metrics = inprocess_timeseries(tmp_path, name, [override])
    assert set(ref_metrics["avoiders"]) == avoiders  # the interactions do happen
    out = tmp_path / "run"
    res = swarm_run(out, name, "--engine", "lockstep", "--set", override)
    assert res.returncode == 0, res.stderr
    assert_same_timeseries(ref, out / "timeseries.csv")
    m = metrics(out)
    assert m["engine"] == "lockstep" and m["lost"] == []
    assert set(m["avoiders"]) == avoiders and m["maintainers"] == ref_metrics["maintainers"]
    assert not any(m["rejected_messages"].values())
    for f in ("metrics.json", "timeseries.csv", "config.toml", "run.json", "logs/world.log",
              "logs/router.log", "logs/agent-1.log"):
        assert (out / f).is_file(), f
    assert not list(tmp_path.glob(".run.partial-*")) and not (tmp_path / "run.failed").exists()


FAULTS = ["faults.delay_ms=60", "faults.jitter_ms=30", "faults.loss=0.1", "faults.duplicate=0.1",
          "faults.reorder=0.1", "faults.corrupt=0.1", "faults.noise_pos_m=0.05",
          "faults.compensation=true"]


@pytest.mark.timeout(120)
def test_lockstep_with_link_faults_equals_inprocess(tmp_path: Path, no_orphans: None) -> None:
    """The fault layer sits in the agent's seam: same draws, same delivery ticks, same
    copies as the in-process engine's fault bus."""
    sets = ["duration_s=16", *FAULTS]
    ref, _ = inprocess_timeseries(tmp_path, "v-straight", sets)
    out = tmp_path / "run"
    args = [a for s in sets for a in ("--set", s)]
    res = swarm_run(out, "v-straight", "--engine", "lockstep", *args)
    assert res.returncode == 0, res.stderr
    assert_same_timeseries(ref, out / "timeseries.csv")
    m = metrics(out)
    corrupted = sum(a["corrupted"] for a in m["runtime"]["agents"].values())
    assert corrupted > 0  # corrupted copies were dropped by the agents
    assert not any(a["rejected"] for a in m["runtime"]["agents"].values())  # none came from the mesh
    assert m["verdict"] == {"status": "ok", "reasons": []}  # the faults were asked for
    ref_extra = run_inprocess(load_scenario("v-straight", sets)).extra
    for k in ("events", "faults", "lost_messages", "stale_fraction", "stale_time_s"):
        assert m[k] == ref_extra[k], k


# ------------------------------------------------------------------ realtime acceptance
def assert_v_straight_acceptance(m: dict[str, Any]) -> None:
    """Spec acceptance of v-straight. The in-process engine gives convergence 2.7 s, final
    max deviation 0.08 m, min clearance 1.7 m (UAV 5). Realtime adds at most one control
    period (20 ms) plus transport (p99 about 2 ms) of delay: at 2 m/s that is < 5 cm of
    lag, so the thresholds of the spec hold with margin and are used as they are:
    convergence <= 5 s, avoiders exactly {3, 5}, no sample inside an obstacle (every
    clearance >= 0), every UAV within 0.5 m of its slot at the end."""
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] <= 5.0
    assert set(m["avoiders"]) == {3, 5}
    assert m["collisions"] == 0
    assert all(u["min_clearance_m"] is None or u["min_clearance_m"] >= 0.0
               for u in m["uav"].values())
    assert m["final_max_deviation_m"] < 0.5


@pytest.mark.timeout(150)
def test_realtime_v_straight_acceptance(tmp_path: Path, no_orphans: None) -> None:
    # 42 s instead of 50 s: 5's avoidance ends at 36.5 s and it is back in 2 s
    out = tmp_path / "run"
    res = swarm_run(out, "v-straight", "--engine", "realtime", "--set", "duration_s=42",
                    timeout_s=120)
    assert res.returncode == 0, res.stderr
    m = metrics(out)
    assert m["engine"] == "realtime" and m["lost"] == []
    assert_v_straight_acceptance(m)
    rt = m["runtime"]
    assert rt["ticks"] == 2100 and set(rt["agents"]) == {"1", "2", "3", "4", "5"}
    for a in rt["agents"].values():  # every agent ran its own 50 Hz loop all along (a
        assert a["steps"] > 0.8 * 2100  # loaded host makes it skip periods: not the point)


# ------------------------------------------------------------------ kill -9 of a follower
@pytest.mark.timeout(120)
@pytest.mark.parametrize("engine", ["lockstep", "realtime"])
def test_kill_follower(engine: str, tmp_path: Path, watch_factory: Any, no_orphans: None) -> None:
    # 3 follows 1 and leads 5: after 3 dies, 5 flies on 3's last state; lockstep 5 must
    # stop waiting for it
    dur = "16" if engine == "lockstep" else "10"
    out = tmp_path / "run"
    rc, stderr = fly_and_kill(out, "v-straight", ["--engine", engine, "--set", f"duration_s={dur}"], 3,
                              250, watch_factory, timeout_s=90)  # t = 5 s
    assert rc == 0, stderr
    m = metrics(out)
    assert [x["uav"] for x in m["lost"]] == [3]
    assert 5.0 <= m["lost"][0]["t_s"] <= 7.0
    n = int(float(dur) / 0.02)
    assert m["runtime"]["ticks"] == n
    # 5 flew on to the end (realtime: its own loop, which a loaded host makes skip periods)
    assert m["runtime"]["agents"]["5"]["steps"] >= (n if engine == "lockstep" else 0.6 * n)
    assert "3" not in m["runtime"]["agents"]
    rows = read_timeseries(out / "timeseries.csv")
    uav3 = rows[rows[:, 1] == 3]
    after = uav3[uav3[:, 0] > m["lost"][0]["t_s"] + 0.03]
    assert np.all(after[:, 13:16] == 0.0)  # its command is zeroed: it hovers
    assert np.allclose(after[:, 2], after[0, 2]) and np.allclose(after[:, 3], after[0, 3])
    assert "agent-3" in (out / "logs" / "agent-3.log").name


# ------------------------------------------------------------------ rogue publisher
def rogue_payloads(uav: int, kind: str) -> list[bytes]:
    """Random bytes, wrong-schema maps, NaN positions and a wrong sender id."""
    rnd = np.random.default_rng(uav)
    good: Any
    if kind == "state":
        good = StateMsg(uav, 10, 0.2, 1.0, 2.0, 0.0, 0.0, 1)
        nan = {"x_m": math.nan}
    else:
        good = CommandReport(uav, 10, 0.2, 1.0, 0.0, 0.0, 1, 0.0, 1.0, 2.0)
        nan = {"vx_mps": math.nan}
    wire = codec.to_wire(good)
    out = [rnd.bytes(int(rnd.integers(1, 80))) for _ in range(5)]  # random bytes
    out += [msgpack.packb({"hello": "world"}), msgpack.packb([1, 2, 3]),
            msgpack.packb({**wire, "v": 99}), msgpack.packb({**wire, "kind": "pose"}),
            msgpack.packb({k: v for k, v in wire.items() if k != "seq"})]  # wrong schema
    out += [msgpack.packb({**wire, **nan}), msgpack.packb({**wire, "y_m": math.inf}
                                                          if kind == "state" else
                                                          {**wire, "target_y_m": math.inf})]
    out += [msgpack.packb({**wire, "uav": uav + 1})]  # wrong sender id
    return out


@pytest.mark.timeout(120)
def test_rogue_publisher_is_dropped_and_counted(tmp_path: Path, watch_factory: Any,
                                                no_orphans: None) -> None:
    out = tmp_path / "run"
    launcher = start_run(out, "v-straight", "--engine", "lockstep", "--insecure")  # anyone may publish
    try:
        _, endpoint, run, key = find_agent(launcher, 1)
        assert key is None
        keys = Keys(run)
        watch = watch_factory(endpoint, run, key)
        watch.wait_tick(10)  # the world is ticking: it sees all that follows
        sent = {"state": 0, "cmd": 0}
        rogue = open_session(connect=[endpoint])
        try:
            for uav in (1, 2, 3):  # leaders' state keys reach the agents as well
                for kind in ("state", "cmd"):
                    pub = rogue.declare_publisher(keys.uav(uav, kind))
                    for p in rogue_payloads(uav, kind):
                        pub.put(p)
                        sent[kind] += 1
                    pub.undeclare()
            # on a key of no protocol message: the world does not subscribe to it (a
            # monitor counts such samples), so it is not in the world's counts
            rogue.put(f"{keys.prefix}/rogue/probe", b"x")
        finally:
            rogue.close()
        stdout, stderr = launcher.communicate(timeout=90)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 0, stderr
    m = metrics(out)
    rej = m["rejected_messages"]
    # the world takes in commands (every bad one counted), not states (no [faults] table:
    # it has no use for them; their receivers check them, below) nor unknown keys
    assert rej["cmd"] == sent["cmd"] and rej.get("state", 0) == 0 and rej.get("unknown", 0) == 0, (rej, sent)
    assert m["lost"] == []
    # the run says what it saw: degraded (exit 0), by the rejected messages only
    # every agent listens to the states of each UAV one loss can make its leader (its
    # leader, that one's leader, layer 1 if the root leads it: re-parenting,
    # docs/ALGORITHM.md §15) and rejects the bad ones
    f = load_scenario("v-straight").flight_formation
    listens = {u: set(potential_leaders(f, f.index(u), 2)) for u in f.ids}
    per = len(rogue_payloads(1, "state"))
    heard = {u: per * len(listens[u] & {1, 2, 3}) for u in f.ids}
    assert heard == {1: 0, 2: 2 * per, 3: 2 * per, 4: 2 * per, 5: 2 * per}
    total = sent["cmd"] + sum(heard.values())
    assert m["verdict"] == {"status": "degraded",
                            "reasons": [f"{total} messages rejected as invalid (bound 0)"]}, m["verdict"]
    assert_v_straight_acceptance(m)
    # and the agents dropped the bad states of the UAVs they listen to
    agents = m["runtime"]["agents"]
    assert {int(u): a["rejected"] for u, a in agents.items()} == heard
    # lockstep is still exact
    ref, _ = inprocess_timeseries(tmp_path, "v-straight", [])
    assert_same_timeseries(ref, out / "timeseries.csv")


# ------------------------------------------------------------------ Ctrl-C and SIGTERM
@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_leaves_nothing_behind(sig: int, tmp_path: Path, watch_factory: Any) -> None:
    out = tmp_path / "run"
    launcher = start_run(out, "v-straight", "--engine", "lockstep")
    try:
        _, endpoint, run, key = find_agent(launcher, 5)
        watch = watch_factory(endpoint, run, key)
        watch.wait_tick(100)
        kids = psutil.Process(launcher.pid).children(recursive=True)
        assert len(kids) >= 7  # router, world, 5 agents
        watch.close()  # our session would otherwise watch the router go
        os.kill(launcher.pid, sig)
        _, stderr = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 128 + sig, stderr  # 130 for Ctrl-C, 143 for SIGTERM
    assert key is not None and not key.parent.exists()  # the run's credentials are gone too
    gone, alive = psutil.wait_procs(kids, timeout=10)
    assert not [p for p in alive if p.is_running()], "children left behind"
    assert not descendants()
    assert not out.exists() or (out / "metrics.json").exists()
    assert not list(tmp_path.glob(".run.partial-*"))
    # stopped on purpose: nothing kept (logs are kept only when a run fails)
    assert not list(tmp_path.glob("run.failed*")), stderr
    assert "nothing written" in stderr and len(stderr.strip().splitlines()) <= 3, stderr


# ------------------------------------------------------------------ two runs at once
@pytest.mark.timeout(120)
def test_two_runs_at_once_do_not_interfere(tmp_path: Path, no_orphans: None) -> None:
    a = start_run(tmp_path / "a", "v-straight", "--engine", "lockstep", "--set", "duration_s=8")
    b = start_run(tmp_path / "b", "v-straight", "--engine", "lockstep", "--set", "duration_s=8")
    try:
        ra, rb = a.communicate(timeout=90), b.communicate(timeout=90)
    finally:
        for p in (a, b):
            if p.poll() is None:
                p.kill()
    assert a.returncode == 0 and b.returncode == 0, (ra[1], rb[1])
    ref, _ = inprocess_timeseries(tmp_path, "v-straight", ["duration_s=8"])
    for d in (tmp_path / "a", tmp_path / "b"):
        assert_same_timeseries(ref, d / "timeseries.csv")
        assert not any(metrics(d)["rejected_messages"].values())  # saw nothing of the other
    runs = {(d / "logs" / "world.log").read_text().split("run ")[1].split(",")[0]
            for d in (tmp_path / "a", tmp_path / "b")}
    assert len(runs) == 2


# ------------------------------------------------------------------ pieces by hand
@contextlib.contextmanager
def by_hand(router: str, run: str, tmp_path: Path, out: Path, duration_s: float
            ) -> Iterator[tuple[subprocess.Popen[bytes], list[subprocess.Popen[bytes]]]]:
    """`swarm world` and `swarm agent --id 1..5` of v-straight started by hand on
    ``router``, each logging to ``tmp_path/<name>.log``; all stopped on exit."""
    logs = {n: open(tmp_path / f"{n}.log", "wb") for n in ("world", *map(str, range(1, 6)))}
    world = subprocess.Popen(swarm_cmd("world", "v-straight", "--connect", router, "--run", run,
                                       "--out", str(out), "--set", f"duration_s={duration_s}",
                                       "--no-figures", "--no-record"),
                             stderr=logs["world"], env=child_env())
    agents = [subprocess.Popen(swarm_cmd("agent", "--id", str(i), "--connect", router, "--run",
                                         run), stderr=logs[str(i)], env=child_env())
              for i in range(1, 6)]
    try:
        yield world, agents
    finally:
        for p in (world, *agents):
            stop(p)
        for f in logs.values():
            f.close()


@pytest.mark.timeout(120)
def test_pieces_by_hand(router: str, tmp_path: Path, no_orphans: None) -> None:
    out = tmp_path / "hand"
    with by_hand(router, "hand", tmp_path, out, 4) as (world, agents):
        assert world.wait(90) == 0, (tmp_path / "world.log").read_text()
        assert all(a.wait(30) == 0 for a in agents)
    ref, _ = inprocess_timeseries(tmp_path, "v-straight", ["duration_s=4"])
    assert_same_timeseries(ref, out / "timeseries.csv")


@pytest.mark.timeout(60)
def test_world_names_missing_agents(router: str, tmp_path: Path, no_orphans: None) -> None:
    log = tmp_path / "world.log"
    with open(log, "wb") as fh:
        world = subprocess.Popen(swarm_cmd("world", "v-straight", "--connect", router, "--run",
                                           "few", "--timeout-s", "4", "--no-figures"),
                                 stderr=fh, env=child_env())
        agents = [subprocess.Popen(swarm_cmd("agent", "--id", str(i), "--connect", router,
                                             "--run", "few", "--timeout-s", "30"),
                                   stderr=subprocess.DEVNULL, env=child_env()) for i in (1, 2)]
        try:
            assert world.wait(30) == 1
            for a in agents:  # they notice the world is gone and leave
                assert a.wait(30) != 0
        finally:
            for p in (world, *agents):
                stop(p)
    assert "agents [3, 4, 5] did not come up within 4 s" in log.read_text()


def test_launcher_names_missing_processes() -> None:
    import asyncio

    from swarm.core.errors import RuntimeFailure
    from swarm.runtime.launch import Launch, _wait_up

    async def go() -> None:
        launch = Launch("r", Path("."))
        launch.up = {"world", "uav 1", "uav 2"}
        await _wait_up(launch, (1, 2, 3, 4), asyncio.get_running_loop().time() + 0.05)

    with pytest.raises(RuntimeFailure, match=r"not up within the timeout: uav 3, uav 4"):
        asyncio.run(go())


@pytest.mark.timeout(60)
def test_agent_without_world_times_out(router: str) -> None:
    res = subprocess.run(swarm_cmd("agent", "--id", "1", "--connect", router, "--run", "none",
                                   "--timeout-s", "1"), env=child_env(), capture_output=True,
                         text=True, timeout=30)
    assert res.returncode == 1 and "no world for run 'none'" in res.stderr


# ------------------------------------------------------------------ a frozen agent
@pytest.mark.timeout(120)
def test_frozen_agent_is_lost_after_its_lease(tmp_path: Path, watch_factory: Any,
                                              no_orphans: None) -> None:
    """SIGSTOP (no socket closes): only the agent's own 1 s lease can tell. The lockstep
    world stalls on its command until then (zenoh's default lease would be 10 s)."""
    out = tmp_path / "run"
    launcher = start_run(out, "v-straight", "--engine", "lockstep", "--set", "duration_s=12")
    try:
        victim, endpoint, run, key = find_agent(launcher, 5)
        watch = watch_factory(endpoint, run, key)
        watch.wait_tick(150)
        t0 = time.monotonic()
        os.kill(victim.pid, signal.SIGSTOP)
        k = watch.seq
        watch.wait_tick(k + 25, timeout_s=30)  # the world goes on only once 5 is lost
        stalled_s = time.monotonic() - t0
        _, stderr = launcher.communicate(timeout=90)
    finally:
        if launcher.poll() is None:
            launcher.kill()
        with contextlib.suppress(ProcessLookupError):
            os.kill(victim.pid, signal.SIGCONT)
    assert launcher.returncode == 0, stderr
    assert 0.4 < stalled_s < 3.0, stalled_s  # 25 ticks take about 0.1 s when nothing stalls
    m = metrics(out)
    assert [x["uav"] for x in m["lost"]] == [5]


# ------------------------------------------------------------------ a crashing child
@pytest.mark.timeout(120)
@pytest.mark.parametrize("who", ["agent", "world"])
def test_crash_fails_the_run_with_the_log_tail(who: str, tmp_path: Path, watch_factory: Any,
                                               no_orphans: None) -> None:
    out = tmp_path / "run"
    launcher = start_run(out, "v-straight", "--engine", "lockstep")
    try:
        agent, endpoint, run, key = find_agent(launcher, 3)
        watch = watch_factory(endpoint, run, key)
        watch.wait_tick(100)
        if who == "agent":
            victim = agent
        else:
            victim = next(p for p in psutil.Process(launcher.pid).children(recursive=True)
                          if "world" in p.cmdline())
        os.kill(victim.pid, signal.SIGABRT)  # a crash, not a UAV lost
        _, stderr = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    name = "agent-3" if who == "agent" else "world"
    assert launcher.returncode == 1
    assert f"{name} was killed by SIGABRT; tail of logs/{name}.log" in stderr, stderr
    assert "run.failed" in stderr
    assert not out.exists() and not list(tmp_path.glob(".run.partial-*"))
    assert (tmp_path / "run.failed" / "logs" / f"{name}.log").exists()


@pytest.mark.timeout(90)
def test_world_honours_sigterm_when_every_agent_is_gone(router: str, tmp_path: Path,
                                                         no_orphans: None) -> None:
    """Lockstep, every agent killed at once: the world's loop awaits nothing any more, yet
    a SIGTERM stops it at once and no run directory is written."""
    out = tmp_path / "gone"
    with by_hand(router, "gone", tmp_path, out, 100000) as (world, agents):
        deadline = time.monotonic() + 60
        while "tick 500 /" not in (tmp_path / "world.log").read_text():
            assert time.monotonic() < deadline and world.poll() is None
            time.sleep(0.1)
        for a in agents:
            a.kill()
        # the world has seen every agent go (its log says so) and still runs
        while (tmp_path / "world.log").read_text().count(": its command is zeroed") < 5:
            assert time.monotonic() < deadline and world.poll() is None
            time.sleep(0.05)
        assert world.poll() is None
        world.send_signal(signal.SIGTERM)
        assert world.wait(10) == 128 + signal.SIGTERM
    assert not out.exists()


PROCESS_FAULT = "faults.process=[{uav=4, kill_at_s=8.0, restart_at_s=12.0}]"


@pytest.mark.timeout(150)
def test_lockstep_process_fault_kill_and_restart(tmp_path: Path, no_orphans: None) -> None:
    """[[faults.process]] in lockstep: agent 4 SIGKILLed at tick ceil(8/dt), a fresh process
    started and taken back at 12 s; it re-converges, and the run equals the in-process
    engine's (which resets the agent's batch at the restart)."""
    sets = ["duration_s=24", PROCESS_FAULT]
    ref_r = run_inprocess(load_scenario("v-straight", sets))
    ref = tmp_path / "inproc.csv"
    write_timeseries(ref, ref_r)
    out = tmp_path / "run"
    res = swarm_run(out, "v-straight", "--engine", "lockstep",
                    *[a for s in sets for a in ("--set", s)], timeout_s=120)
    assert res.returncode == 0, res.stderr
    m = metrics(out)
    assert m["lost"] == [{"uav": 4, "t_s": 8.0}]
    texts = [(e["t_s"], e["text"]) for e in m["events"]]
    assert (8.0, "uav 4: agent killed") in texts
    assert (12.0, "uav 4: agent restarted") in texts
    assert m["events"] == ref_r.extra["events"]
    for k in ("lost", "lost_messages", "stale_fraction", "stale_time_s"):
        assert m[k] == ref_r.extra[k], k
    assert (out / "logs" / "agent-4.1.log").exists()
    x, y = read_timeseries(ref), read_timeseries(out / "timeseries.csv")
    assert x.shape == y.shape
    # UAV 4's target and A while it is dead: the in-process engine still steps its batch
    # (its command zeroed), the runtime has no agent to ask (target = its position, A = 0)
    _compare_but_dead(x, y, 4, 8.0, 12.0)
    assert m["uav"]["4"]["final_deviation_m"] < 0.5  # re-converged


@pytest.mark.timeout(150)
def test_realtime_process_fault_kill_and_restart(tmp_path: Path, no_orphans: None) -> None:
    out = tmp_path / "run"
    res = swarm_run(out, "v-straight", "--engine", "realtime", "--set", "duration_s=24",
                    "--set", PROCESS_FAULT, timeout_s=140)
    assert res.returncode == 0, res.stderr
    m = metrics(out)
    assert m["lost"] == [{"uav": 4, "t_s": 8.0}]
    restarted = [e for e in m["events"] if e["text"] == "uav 4: agent restarted"]
    assert len(restarted) == 1 and 12.0 <= restarted[0]["t_s"] < 16.0
    assert {"faults", "lost_messages", "stale_fraction", "stale_time_s"} <= set(m)
    assert m["uav"]["4"]["final_deviation_m"] < 0.5


# ------------------------------------------------------------------ re-parenting (issue 11, part 4)
def _compare_but_dead(x: np.ndarray, y: np.ndarray, dead_uav: int, t0: float,
                      t1: float = math.inf) -> None:
    """Every column equal to 1e-9, but the dead UAV's target and A from its kill at ``t0``
    (to its restart at ``t1``): the in-process engine still steps its batch, the runtime
    has no agent to ask."""
    cols = TIMESERIES_COLUMNS
    t_col, uav_col = cols.index("t_s"), cols.index("uav")
    dead = (x[:, t_col] >= t0 - 1e-9) & (x[:, t_col] < t1 - 1e-9) & (x[:, uav_col] == dead_uav)
    skip = {"target_x_m", "target_y_m", "tracking_error_m", "a_m"}
    for j, c in enumerate(cols):
        rows = ~dead if c in skip else np.ones(len(x), dtype=bool)
        d = np.abs(x[rows, j] - y[rows, j])
        d = np.where(np.isinf(x[rows, j]) & np.isinf(y[rows, j]), 0.0, d)
        assert d.max(initial=0.0) <= 1e-9, (c, float(d.max()))


@pytest.mark.timeout(150)
@pytest.mark.parametrize(("name", "uav"), [("v-straight", 2), ("hex-straight", 1)])
def test_lockstep_reparenting_equals_inprocess(name: str, uav: int, tmp_path: Path,
                                               no_orphans: None) -> None:
    """[[faults.process]] kills ``uav`` (the hexagon's root) at 15 s: its followers re-parent
    at the same tick as in the in-process engine and the run is the same to 1e-9 m; 4, which
    the loss re-parents in both and no obstacle concerns, ends in its slot."""
    sets = ["duration_s=22", f"faults.process=[{{uav={uav}, kill_at_s=15.0}}]"]
    ref_r = run_inprocess(load_scenario(name, sets))
    ref = tmp_path / "inproc.csv"
    write_timeseries(ref, ref_r)
    out = tmp_path / "run"
    res = swarm_run(out, name, "--engine", "lockstep", *[a for s in sets for a in ("--set", s)],
                    timeout_s=140)
    assert res.returncode == 0, res.stderr
    m = metrics(out)
    assert m["events"] == ref_r.extra["events"]
    assert m["reparenting"] == ref_r.extra["reparenting"] and m["reparenting"]
    _compare_but_dead(read_timeseries(ref), read_timeseries(out / "timeseries.csv"), uav, 15.0)
    assert any(e["uav"] == 4 for e in m["reparenting"])
    assert m["uav"]["4"]["final_deviation_m"] < 0.5


@pytest.mark.timeout(150)
@pytest.mark.parametrize("reparent", [True, False])
def test_realtime_kill9_reparenting(reparent: bool, tmp_path: Path, watch_factory: Any,
                                    no_orphans: None) -> None:
    """Realtime, agent 2 killed with SIGKILL at t = 5 s (its token goes, the world holds it
    lost): with re-parenting 4 flies by 1 and ends in its slot; without, it follows 2's
    last state and ends far from it."""
    out = tmp_path / "run"
    rc, stderr = fly_and_kill(out, "v-straight", ["--engine", "realtime", "--set", "duration_s=14", "--set",
                                                  f"resilience.reparent={str(reparent).lower()}"],
                              2, 250, watch_factory)  # t = 5 s
    assert rc == 0, stderr
    m = metrics(out)
    assert [x["uav"] for x in m["lost"]] == [2]
    t_lost = m["lost"][0]["t_s"]
    assert 5.0 <= t_lost <= 8.0
    final4 = m["uav"]["4"]["final_deviation_m"]
    if reparent:
        assert [(e["uav"], e["old"], e["new"]) for e in m["reparenting"]] == [(4, [2], [1])]
        assert t_lost < m["reparenting"][0]["t_s"] <= t_lost + 1.0
        assert final4 < 0.5, final4
    else:
        assert "reparenting" not in m
        assert final4 > 5.0, final4  # 2 m/s for the seconds since the loss


@pytest.mark.timeout(150)
def test_realtime_kill9_of_the_root_hands_the_lead_to_2(tmp_path: Path, watch_factory: Any,
                                                          no_orphans: None) -> None:
    """Realtime hexagon, the root's agent SIGKILLed at t = 5 s: 2 takes over the trajectory,
    3, 4 and 5 fly by it, and the six end in their slots, on the mission path."""
    out = tmp_path / "run"
    rc, stderr = fly_and_kill(out, "hex-straight", ["--engine", "realtime", "--set", "duration_s=14",
                                                    "--set", "obstacle=[]"], 1, 250, watch_factory)
    assert rc == 0, stderr
    m = metrics(out)
    assert [x["uav"] for x in m["lost"]] == [1]
    assert {(e["uav"], tuple(e["new"])) for e in m["reparenting"]} == {(2, ()), (3, (2,)), (4, (2,)),
                                                                        (5, (2,))}
    assert max(m["uav"][str(u)]["final_deviation_m"] for u in (2, 3, 4, 5, 6, 7)) < 0.5
    rows = read_timeseries(out / "timeseries.csv")
    cols = TIMESERIES_COLUMNS
    last = rows[rows[:, cols.index("t_s")] == rows[:, cols.index("t_s")].max()]
    two = last[last[:, cols.index("uav")] == 2][0]
    # on the path: the trajectory's point (2 m/s along x from 0) moved by 2's slot (5, 8.66)
    t_end = two[cols.index("t_s")]
    assert abs(two[cols.index("x_m")] - (2.0 * t_end + 5.0)) < 0.5
    assert abs(two[cols.index("y_m")] - 8.660254037844386) < 0.5
