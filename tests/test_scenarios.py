"""The paper's four scenarios (docs/ALGORITHM.md §13) over several seeds, in-process."""

import functools

import pytest

from swarm.core.config import load_scenario
from swarm.engines.inproc import run_inprocess

SEEDS = (1, 2, 3)
# docs/ALGORITHM.md §13: who avoids, and who enters maintenance
EXPECTED = {
    "v-straight": {"avoid": {3, 5}},
    "v-circle": {"avoid": {4}, "avoid_events": {4: 2}},
    "hex-straight": {"avoid": {3, 5}, "maint": {6, 7}},
    "hex-circle": {"avoid": {2, 4}, "maint": {6, 7}, "avoid_events": {2: 2, 4: 2}},
}


@functools.cache
def run(name, seed, maintenance=True):
    s = load_scenario(name, seed=seed).with_maintenance(maintenance)
    return run_inprocess(s)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_paper_scenario(name, seed):
    r = run(name, seed)
    m = r.metrics
    exp = EXPECTED[name]
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] <= 5.0
    assert set(m["avoiders"]) == exp["avoid"]
    if "maint" in exp:
        assert exp["maint"] <= set(m["maintainers"])
    for uid, n in exp.get("avoid_events", {}).items():
        assert len(m["uav"][str(uid)]["avoidance_intervals"]) == n
    assert m["collisions"] == 0
    d_safe = r.scenario.avoidance.d_safe_m
    for uid in exp["avoid"]:
        u = m["uav"][str(uid)]
        assert u["min_clearance_m"] > 0.0
        if u["layer"] == 1:
            assert u["min_clearance_m"] >= 0.8 * d_safe
    for uid, u in m["uav"].items():
        assert u["final_deviation_m"] < 0.5, uid
        assert u["min_clearance_m"] is None or u["min_clearance_m"] > 0.0


@pytest.mark.parametrize("seed", SEEDS)
def test_maintenance_halves_peak_deviation_hex_straight(seed):
    on = run("hex-straight", seed, True).metrics["uav"]
    off = run("hex-straight", seed, False).metrics["uav"]
    for uid in ("6", "7"):
        assert on[uid]["peak_deviation_in_avoidance_m"] <= 0.5 * off[uid]["peak_deviation_in_avoidance_m"]
        assert not off[uid]["maintenance_intervals"]


# ------------------------------------------------------------------ crossing (beyond the paper)
# The [safety] override that turns the CBF safety filter on (swarm/core/agent/safety.py).
SAFETY_ON = ["safety.enabled=true"]
TOL_M = 0.05  # what the discrete step may take off a barrier (tests/test_safety.py)


def crossing_acceptance(r):
    """What `crossing` must show with the safety filter on (issue 11, part 2's acceptance):
    no pair closer than d_min and no clearance to the moving pentagon below d_safe (less
    the step's tolerance), no contact, back in formation."""
    m = r.metrics
    sc = r.scenario
    assert m["obstacle_collisions"] == 0 and m["obstacle_penetrations"] == 0
    assert m["inter_uav_collisions"] == 0
    assert m["min_interagent_distance_m"] >= sc.d_min_m - TOL_M
    for uid, u in m["uav"].items():
        assert u["min_clearance_m"] >= sc.avoidance.d_safe_m - TOL_M, uid
    assert m["safety_fallback_ticks"] == 0
    assert m["final_max_deviation_m"] < 0.5


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("spread", [None, 15.0])
def test_crossing_with_the_safety_filter(seed, spread):
    """Measured: every clearance 3.00 m (d_safe), closest pair 1.27 m, seeds 1-3, either spread."""
    over = SAFETY_ON + ([f"init.spread_m={spread}"] if spread else [])
    crossing_acceptance(run_inprocess(load_scenario("crossing", over, seed=seed)))


def test_crossing_without_the_filter_is_what_the_paper_mode_does():
    """The paper's avoidance mode alone (README, docs/ALGORITHM.md §13): it sees the pentagon
    where it is, moves 3 and 5 in towards the leader's line (Eq 19 stops them there), and the
    pentagon, crossing that line, reaches them: 3 passes at 0.24 m, 5 touches it; 2, sent
    to the same line once the pentagon straddles it (y_obs = 0), comes within 0.13 m of 3. The formation is back
    within 0.1 m of its slots at the end."""
    r = run("crossing", 1)
    m = r.metrics
    assert set(m["avoiders"]) == {2, 3, 4, 5}
    assert m["obstacle_collisions"] == 2 and m["inter_uav_collisions"] == 1
    assert m["uav"]["3"]["min_clearance_m"] == pytest.approx(0.24, abs=0.01)
    assert m["uav"]["5"]["min_clearance_m"] == pytest.approx(-0.02, abs=0.01)
    assert m["min_interagent_pair"] == [2, 3] and m["min_interagent_distance_m"] < 0.5
    assert m["final_max_deviation_m"] < 0.1
    with pytest.raises(AssertionError):
        crossing_acceptance(r)
