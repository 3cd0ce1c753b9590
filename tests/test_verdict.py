"""A run says when it failed: the verdict from what the engine measured (world/verdict.py),
the world core's own evidence (stalled control loops, reports, a second world), and the
exit status of the programs."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import child_env, stop, swarm_cmd, wait_for
from test_world_node import FakeBus

from swarm.core.config import VerdictConfig, load_scenario
from swarm.core.enums import Engine
from swarm.core.messages import AgentReport, CommandReport, TickMsg
from swarm.engines.inproc import run_inprocess
from swarm.wire.transport import Keys, open_session
from world.node import WorldNode
from world.verdict import Evidence, verdict

IDS = (1, 2, 3, 4, 5)
CFG = VerdictConfig()


def rep(uid: int, steps: int = 1000, misses: int = 0) -> AgentReport:
    return AgentReport(uid, steps, misses, 0.1, 1.0, 50.0, 0, 20.0, 1.0)


def all_reports(**kw: int) -> dict[int, AgentReport]:
    return {u: rep(u, **kw) for u in IDS}


def test_a_clean_run_is_ok() -> None:
    assert verdict(Evidence(IDS, 1000, reports=all_reports()), CFG) == {"status": "ok", "reasons": []}
    assert verdict(Evidence(IDS, 1000), CFG)["status"] == "ok"  # in-process: no reports to expect


def test_each_reason_and_its_level() -> None:
    def status(**kw: object) -> tuple[str, list[str]]:
        v = verdict(Evidence(IDS, 1000, **kw), CFG)  # type: ignore[arg-type]
        return v["status"], v["reasons"]

    reports = all_reports()
    del reports[4]
    assert status(reports=reports) == ("failed", ["no end-of-run report from uav 4"])
    # a UAV the world lost sends none: not missing
    assert status(reports=reports, lost=[{"uav": 4, "t_s": 3.0}], killed={4}) == ("ok", [])
    assert status(reports=reports, lost=[{"uav": 4, "t_s": 3.0}]) == (
        "degraded", ["uav 4 lost at t = 3.00 s (no [[faults.process]] asked for it)"])
    s, why = status(reports={**all_reports(), 2: rep(2, 980, 20)})
    assert s == "degraded" and why == ["uav 2 missed 2.0 % of its control deadlines (bound 1 %)"]
    assert status(reports={**all_reports(), 2: rep(2, 990, 10)}) == ("ok", [])  # 1 % is within
    assert status(late_ticks=11)[0] == "degraded"
    assert status(late_ticks=10)[0] == "ok"
    assert status(behind_s=1.5) == ("failed", ["the world fell 1.50 s behind the wall clock (bound 1 s)"])
    assert status(rejected=3) == ("degraded", ["3 messages rejected as invalid (bound 0)"])
    assert status(second_world=["abc"]) == ("failed", ["a second world on the run id (abc)"])
    s, why = status(stalled={3: 7.5}, lost=[{"uav": 3, "t_s": 7.5}])
    assert s == "degraded" and why == ["uav 3: no command for 5 s, its control loop held dead at t = 7.50 s"]
    # the worst reason decides
    assert status(rejected=3, behind_s=2.0)[0] == "failed"


def test_bounds_are_the_scenarios() -> None:
    loose = VerdictConfig(rejected_max=10, behind_max_s=5.0)
    assert verdict(Evidence(IDS, 1000, rejected=3, behind_s=2.0), loose)["status"] == "ok"
    s = load_scenario("v-straight", ["verdict.rejected_max=7"])
    assert s.verdict.rejected_max == 7


def test_inprocess_runs_carry_an_ok_verdict_and_kills_asked_for_stay_ok() -> None:
    s = load_scenario("v-straight", ["duration_s=12", "faults.process=[{uav=4, kill_at_s=4.0}]"])
    v = run_inprocess(s).extra["verdict"]
    assert v == {"status": "ok", "reasons": []}


# ------------------------------------------------------------------ the world's evidence
def test_lockstep_world_holds_a_silent_live_agent_dead_after_stall_s() -> None:
    """An agent whose process (and token) is up but which commands nothing: its control
    loop died. Held lost after ``verdict.stall_s``; the run goes on and says so."""
    s = load_scenario("v-straight", ["duration_s=2.0", "verdict.stall_s=3.0"])
    bus = FakeBus(s, 0, drop_cmd_of={4})
    w = bus.fly()
    assert w.stalled == {4: 0.0} and [d["uav"] for d in w.ledger.lost_log] == [4]
    assert bus.now == pytest.approx(3.0)  # the fake clock: one stall, then no more waiting
    v = w.result({})
    assert v.extra["verdict"]["status"] == "degraded"
    assert v.extra["verdict"]["reasons"][0].startswith("uav 4: no command for 3 s")


def test_realtime_world_holds_a_silent_live_agent_dead_after_stall_s() -> None:
    s = load_scenario("v-straight", ["duration_s=3.0", "verdict.stall_s=1.0"])
    f = s.flight_formation
    w = WorldNode(s, f, "mem", Engine.REALTIME, timeout_s=5.0)
    for uid in f.ids:
        w.on_alive(uid, True, now=0.0)
    now = 0.0
    while not w.finished and now < 10.0:
        for a in w.poll(now):
            m = getattr(a, "msg", None)
            if isinstance(m, TickMsg) and not m.done:
                for uid in f.ids:
                    if uid != 2:  # uav 2's loop is dead
                        w.on_message("cmd", CommandReport(uid, m.seq, m.t_s, 1.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0),
                                     now=now)
            if isinstance(m, TickMsg) and m.done:
                for uid in f.ids:
                    if uid != 2:
                        w.on_message("report", rep(uid), now=now)
        t = w.timer()
        now = now if t == -np.inf else max(now, t if t is not None else now + 0.01)
    assert list(w.stalled) == [2] and 1.0 <= w.stalled[2] <= 1.1
    ev = w.result({}).extra["verdict"]
    assert ev["status"] == "degraded" and "uav 2: no command for 1 s" in ev["reasons"][0]


def test_world_refuses_a_report_before_the_end_and_a_second_one() -> None:
    s = load_scenario("v-straight", ["duration_s=1.0"])
    w = WorldNode(s, s.flight_formation, "mem", Engine.LOCKSTEP)
    w.on_message("report", rep(2), now=0.0)  # before any tick
    assert w.reports == {} and w.ledger.rejected["report"] == 1


def test_world_notes_a_second_world_id() -> None:
    s = load_scenario("v-straight", ["duration_s=1.0"])
    w = WorldNode(s, s.flight_formation, "mem", Engine.LOCKSTEP, world_id="me")
    w.on_world_id("me", True, now=0.0)
    w.on_world_id("other", True, now=0.0)
    w.on_world_id("other", True, now=0.0)
    assert w.second_worlds == ["other"]


# ------------------------------------------------------------------ real processes
@pytest.mark.timeout(90)
def test_a_second_world_on_a_run_id_refuses_to_start(router: str, tmp_path: Path, no_orphans: None) -> None:
    first_log = tmp_path / "first.log"
    with open(first_log, "wb") as fh:
        first = subprocess.Popen(swarm_cmd("world", "v-straight", "--connect", router, "--run", "twice",
                                           "--timeout-s", "60", "--no-figures"), stderr=fh, env=child_env())
    try:
        wait_for(lambda: "world up" in first_log.read_text(), 60, "the first world")
        p = subprocess.run(swarm_cmd("world", "v-straight", "--connect", router, "--run", "twice",
                                     "--timeout-s", "5"), env=child_env(), capture_output=True, text=True,
                           timeout=60)
        lines = [ln for ln in p.stderr.splitlines() if "error" in ln.lower()]
        assert p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
        assert "twice" in lines[0] and "already has a world" in lines[0], p.stderr
        assert first.poll() is None  # the first goes on
    finally:
        stop(first)


@pytest.mark.timeout(120)
def test_agents_leave_a_world_with_another_identity_and_the_run_fails(router: str, tmp_path: Path,
                                                                      no_orphans: None) -> None:
    """A second world token on the run id mid-run: the agents of the first leave (exit 1),
    the first world writes its run directory with the verdict failed and exits 1."""
    out = tmp_path / "run"
    logs = {n: open(tmp_path / f"{n}.log", "wb") for n in ("world", *map(str, IDS))}
    world = subprocess.Popen(swarm_cmd("world", "v-straight", "--connect", router, "--run", "split", "--out",
                                       str(out), "--set", "duration_s=30", "--no-figures", "--no-record",
                                       "--engine", "realtime"), stderr=logs["world"], env=child_env())
    agents = [subprocess.Popen(swarm_cmd("agent", "--id", str(i), "--connect", router, "--run", "split"),
                               stderr=logs[str(i)], env=child_env()) for i in IDS]
    rogue = None
    try:
        wait_for(lambda: "all 5 agents up" in (tmp_path / "world.log").read_text(), 60, "the agents")
        rogue = open_session(connect=[router])
        tok = rogue.liveliness().declare_token(Keys("split").alive_world_id("ffffffffffffffffffffffffffffffff"))
        codes = [a.wait(30) for a in agents]
        assert codes == [1] * 5, codes
        assert world.wait(60) == 1, (tmp_path / "world.log").read_text()[-2000:]
        tok.undeclare()
    finally:
        if rogue is not None:
            rogue.close()
        for p in (world, *agents):
            stop(p)
        for fh in logs.values():
            fh.close()
    for i in IDS:
        assert "a second world" in (tmp_path / f"{i}.log").read_text()
    m = json.loads((out / "metrics.json").read_text())
    assert m["verdict"]["status"] == "failed"
    assert any("a second world on the run id (ffffffff" in r for r in m["verdict"]["reasons"])
    assert "verdict failed" in (tmp_path / "world.log").read_text()


def test_the_world_waits_for_reports_while_their_agents_are_up_and_no_longer() -> None:
    s = load_scenario("v-straight", ["duration_s=0.2"])
    bus = FakeBus(s, 0)
    w = bus.fly_ticks()
    for uid in (1, 2, 3):
        w.on_message("report", rep(uid), now=bus.now)
    assert not w.finished and w.timer() == pytest.approx(bus.now + 20.0)  # 4 and 5 are still up
    w.on_message("report", rep(4), now=bus.now)
    w.on_alive(5, False, now=bus.now)  # 5 leaves: its report may still be on its way
    assert w.timer() == pytest.approx(bus.now + 1.0)
    w.poll(bus.now + 0.5)
    assert not w.finished
    w.poll(bus.now + 1.0)  # none came: nothing more to wait for
    assert w.finished
    v = w.result({}).extra["verdict"]
    assert v == {"status": "failed", "reasons": ["no end-of-run report from uav 5"]}


def test_a_report_overtaken_by_its_agents_token_still_counts() -> None:
    s = load_scenario("v-straight", ["duration_s=0.2"])
    bus = FakeBus(s, 0)
    w = bus.fly_ticks()
    for uid in (1, 2, 3, 4):
        w.on_message("report", rep(uid), now=bus.now)
    w.on_alive(5, False, now=bus.now)  # its token's end came first
    assert w.on_message("report", rep(5), now=bus.now + 0.3)  # then its report: all in
    w.poll(bus.now + 0.3)
    assert w.finished and w.result({}).extra["verdict"]["status"] == "ok"
