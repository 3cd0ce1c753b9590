"""The fault layer in the in-process engine's message path."""

import numpy as np
import pytest

from swarm.core.config import load_scenario
from swarm.engines.inproc import run_inprocess


def run(name, *sets):
    return run_inprocess(load_scenario(name, list(sets)))


def test_zero_faults_reproduce_the_fault_free_engine_exactly():
    a = run("hex-straight", "duration_s=15.0")
    b = run("hex-straight", "duration_s=15.0", "faults.delay_ms=0.0")
    assert np.array_equal(a.recorder.x, b.recorder.x) and np.array_equal(a.recorder.y, b.recorder.y)
    assert np.array_equal(a.recorder.mode, b.recorder.mode)


FAULTS = ("faults.delay_ms=120.0", "faults.jitter_ms=30.0", "faults.loss=0.2",
          "faults.loss_model='gilbert-elliott'", "faults.duplicate=0.05", "faults.reorder=0.05",
          "faults.noise_pos_m=0.05", "faults.corrupt=0.02")


def test_same_seed_same_result_with_faults_different_seed_differs():
    a = run("v-straight", "duration_s=15.0", *FAULTS)
    b = run("v-straight", "duration_s=15.0", *FAULTS)
    c = run("v-straight", "duration_s=15.0", "seed=9", *FAULTS)
    assert np.array_equal(a.recorder.x, b.recorder.x)
    assert a.metrics == b.metrics and a.extra == b.extra
    assert not np.array_equal(a.recorder.x, c.recorder.x)


def test_corrupted_messages_are_rejected_and_counted_never_crash():
    r = run("hex-straight", "duration_s=10.0", "faults.corrupt=0.3")
    tot = r.extra["faults"]["totals"]
    assert tot["corrupted"] > 0
    # every corrupted copy that the decoder catches is counted; none reaches a UAV unchecked
    assert 0 < r.extra["rejected_messages"]["state"] <= tot["corrupted"]
    assert r.metrics["collisions"] == 0


def test_partition_makes_the_link_stale_only_in_its_window():
    r = run("v-straight", "duration_s=20.0", "faults.stale_after_s=0.3",
            "faults.partition=[{t0_s=8.0, t1_s=11.0, from=[2], to=[4]}]")
    ev = [e for e in r.extra["events"] if e["text"].startswith("uav 4")]
    assert [e["text"] for e in ev] == ["uav 4: leader link stale", "uav 4: leader link fresh again"]
    assert 8.3 <= ev[0]["t_s"] <= 8.4 and 11.0 <= ev[1]["t_s"] <= 11.1
    assert set(r.extra["stale_time_s"]) == {"4"}
    assert r.extra["faults"]["links"]["2->4"]["partitioned"] == int(round(3.0 / 0.02))
    assert r.extra["faults"]["links"]["1->2"]["partitioned"] == 0
    age = r.recorder.age[:, r.formation.index(4)]
    t = r.recorder.t
    assert age[(t > 8.5) & (t < 10.9)].min() > 0.4 and age[t > 12.0].max() < 0.05


def test_kill_and_restart_rejoins_and_reconverges():
    r = run("v-straight", "duration_s=30.0",
            "faults.process=[{uav=4, kill_at_s=8.0, restart_at_s=12.0}]")
    assert r.extra["lost"] == [{"uav": 4, "t_s": 8.0}]
    texts = [e["text"] for e in r.extra["events"]]
    assert "uav 4: agent killed" in texts and "uav 4: agent restarted" in texts
    i = r.formation.index(4)
    dev = r.recorder.deviation[:, i]
    t = r.recorder.t
    assert dev[(t > 9.0) & (t < 12.0)].max() > 2.0  # it hovered while dead
    assert dev[-1] < 0.5  # back in its slot
    assert r.recorder.cmd[(t >= 8.0) & (t < 12.0), i].max() == 0.0


@pytest.mark.parametrize("scenario", ["v-straight", "hex-straight"])
def test_compensation_reduces_deviation_under_delay(scenario):
    off = run(scenario, "faults.delay_ms=300.0").metrics
    on = run(scenario, "faults.delay_ms=300.0", "faults.compensation=true").metrics
    assert on["mean_deviation_clear_m"] < 0.5 * off["mean_deviation_clear_m"]
