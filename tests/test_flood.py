"""Acceptance of issue 10's bounded input, with real processes: a flood of 20,000 replayed
states a second, or of 20 payloads of 1 MiB a second, on the leader key of followers 2
and 3 for 20 s (tests/attacks.py, a plain zenoh client on an ``--insecure`` run's router:
on a secured one the router refuses the attacker outright, test_security.py) leaves those
followers at >= 99 % of their control deadlines (or, on a host too loaded for that, no
worse than the clean run by more than a point), every UAV's deviation equal to a clean
run's within the realtime tolerance (in formation-holding phases, those of the followers
of the flooded ones, whose leaders' states cross the loaded host later, within
DOWNSTREAM_M), and every process's RSS within 20 % of the clean run's.

These runs measure a real-time loop, so they run alone (``-m solo``, after the parallel
suite in ``make test``); the figures with medians over repetitions are in
bench/README.md (``bench/bench_flood.py``)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import psutil
import pytest
from conftest import ROOT, child_env, swarm_cmd

pytestmark = [pytest.mark.solo, pytest.mark.slow]

FLOOD_S = 20.0
DURATION_S = FLOOD_S + 6.0
FOLLOWERS = ("2", "3")
TOLERANCE_M = 0.15  # realtime against realtime: one control period of lag at 2 m/s is 4 cm
# the followers of the flooded ones, whose leaders' states come late through a loaded host
# (0.37 and 0.67 m seen against 0.08 m clean, at a state latency p99 of 137 ms)
DOWNSTREAM_M = 1.0
# RSS is compared over the flood, from WARM_S after the router is up to the flood's end
# (the start-up and the end of a run, writing its results, have peaks of their own)
WARM_S = 4.0


def role(p: psutil.Process) -> str:
    cl = p.cmdline()
    for r in ("router", "world"):
        if r in cl:
            return r
    return f"agent-{cl[cl.index('--id') + 1]}" if "--id" in cl else "launcher"


def fly(tmp: Path, attack: str | None) -> dict[str, Any]:
    out = tmp / (attack or "clean")
    p = subprocess.Popen(swarm_cmd("run", "v-straight", "--engine", "realtime", "--insecure", "--out", str(out),
                                   "--no-figures", "--no-record", "--set", f"duration_s={DURATION_S:g}"),
                         env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peaks: dict[str, float] = {}
    stop = threading.Event()
    warm = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            if not warm.is_set():
                stop.wait(0.1)
                continue
            try:
                kids = psutil.Process(p.pid).children(recursive=True)
            except psutil.NoSuchProcess:
                return
            for k in kids:
                try:
                    peaks[role(k)] = max(peaks.get(role(k), 0.0), k.memory_info().rss / 2**20)
                except psutil.Error:
                    pass
            stop.wait(0.2)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    sent: dict[str, Any] = {}
    try:
        assert p.stderr is not None
        m = re.search(r"run (\S+): router at (\S+),", p.stderr.readline())
        assert m is not None
        threading.Timer(WARM_S, warm.set).start()
        threading.Timer(FLOOD_S, stop.set).start()
        if attack is not None:
            a = subprocess.run([sys.executable, str(ROOT / "tests" / "attacks.py"), attack, "--connect", m.group(2),
                                "--run", m.group(1), "--seconds", f"{FLOOD_S:g}"], env=child_env(),
                               capture_output=True, text=True, timeout=FLOOD_S + 60)
            assert a.returncode == 0, a.stderr
            sent = json.loads(a.stdout.strip().splitlines()[-1])
        _, err = p.communicate(timeout=DURATION_S + 90)
    finally:
        stop.set()
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    doc = json.loads((out / "metrics.json").read_text())
    return {"doc": doc, "rss": peaks, "sent": sent}


def met(doc: dict[str, Any]) -> float:
    ag = doc["runtime"]["agents"]
    return min(ag[u]["steps"] / (ag[u]["steps"] + ag[u]["deadline_misses"]) for u in FOLLOWERS)


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return fly(tmp_path_factory.mktemp("flood"), None)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("attack", ["replay", "big"])
def test_a_flood_on_a_leader_key_leaves_the_followers_flying(attack: str, clean: dict[str, Any],
                                                             tmp_path: Path) -> None:
    run = fly(tmp_path, attack)
    doc, base = run["doc"], clean["doc"]
    want = 20000 * FLOOD_S if attack == "replay" else 20 * FLOOD_S
    assert run["sent"]["sent"] >= 0.9 * want, run["sent"]  # the attacker kept its rate
    # the followers' control loops kept their deadlines
    assert met(doc) >= min(0.99, met(base) - 0.01), (met(doc), met(base))
    # the formation flew as in the clean run
    assert doc["lost"] == [] and doc["collisions"] == 0
    assert doc["final_max_deviation_m"] == pytest.approx(base["final_max_deviation_m"], abs=TOLERANCE_M)
    lat = doc["runtime"]["leader_state_latency_us"]
    for uid, u in doc["uav"].items():
        b = base["uav"][uid]
        # the leader and the flooded followers fly as in the clean run; those behind the
        # flooded ones get their leaders' states through the loaded router and processes,
        # later (a leader state's p99 latency 24 to 350 ms in flooded runs on the 2-core
        # VM, against about 20 ms clean), and lag by up to DOWNSTREAM_M. Their largest
        # deviation from the settle time on (avoidance included), and in formation-holding
        # phases; late states can keep a follower's |A| above the holding threshold until
        # the obstacle, which leaves the flooded run no holding phase to compare
        tol = TOLERANCE_M if uid in ("1", *FOLLOWERS) else DOWNSTREAM_M
        assert u["max_deviation_m"] == pytest.approx(b["max_deviation_m"], abs=tol), (uid, lat)
        if b["max_deviation_clear_m"] is not None and u["max_deviation_clear_m"] is not None:
            assert u["max_deviation_clear_m"] == pytest.approx(b["max_deviation_clear_m"], abs=tol), (uid, lat)
    # memory: every process within 20 % of the clean run's, the router included, which the
    # large messages reach before its size limit drops them (zenoh's shared-memory pool,
    # 16 MiB mapped on the first message over 3 KiB, is off: swarm/wire/transport.py)
    for who, mib in run["rss"].items():
        assert mib <= 1.2 * clean["rss"][who], (who, mib, clean["rss"][who])
    # what reached the followers was dropped and counted, and the verdict says so
    ag = doc["runtime"]["agents"]
    if attack == "replay":  # every replayed state refused (in zenoh's callback)
        assert all(ag[u]["rejected"] >= 0.99 * run["sent"]["sent"] for u in FOLLOWERS), ag
        assert doc["verdict"]["status"] == "degraded"
        assert any("rejected as invalid" in r for r in doc["verdict"]["reasons"]), doc["verdict"]
    else:  # the router's size limit drops them before anyone: nothing reaches the run
        assert not any(ag[u]["rejected"] for u in FOLLOWERS)
        assert beyond_deadlines(doc) == beyond_deadlines(base), doc["verdict"]


def beyond_deadlines(doc: dict[str, Any]) -> list[str]:
    """The verdict's reasons but the missed deadlines (met() bounds those, against the clean
    run: on a noisy VM a flood run's agent may miss 1.1 % where the verdict's bound is 1 %)."""
    return [r for r in doc["verdict"]["reasons"] if "control deadlines" not in r]
