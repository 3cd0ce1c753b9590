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
