"""Bodies and honest collision metrics (issue 11, part 1): contact episodes between UAVs
(closer than twice the radius) and with obstacles (clearance below the radius), and the
closest pair, against hand-computed values and brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from swarm.core.config import load_scenario
from swarm.engines.inproc import run_inprocess
from world.metrics import _sorted_with_order, closest_pair, contact_episodes


def episodes_brute(x: np.ndarray, y: np.ndarray, limit: float) -> int:
    K, N = x.shape
    n = 0
    for a, b in itertools.combinations(range(N), 2):
        close = np.hypot(x[:, a] - x[:, b], y[:, a] - y[:, b]) < limit
        n += int(close[0]) + int(np.count_nonzero(close[1:] & ~close[:-1]))
    return n


def test_contact_episodes_by_hand() -> None:
    # three UAVs on the x axis over 6 ticks; 0 and 1 touch (< 1 m) at ticks 1, 2 and 4:
    # two episodes; 1 and 2 at tick 5: one; 0 and 2 never
    x = np.array([[0.0, 5.0, 20.0],
                  [0.0, 0.5, 20.0],
                  [0.0, 0.9, 20.0],
                  [0.0, 1.0, 20.0],  # exactly 1 m: not closer than 1 m
                  [0.0, 0.2, 20.0],
                  [0.0, 10.0, 10.4]])
    y = np.zeros_like(x)
    xs, ys, order = _sorted_with_order(x, y)
    assert contact_episodes(xs, ys, order, 1.0) == 3
    assert contact_episodes(xs, ys, order, 0.1) == 0


@pytest.mark.parametrize("seed", range(5))
def test_contact_episodes_equal_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    K, N = 60, 12
    x = np.cumsum(rng.normal(0, 0.3, (K, N)), axis=0) + rng.uniform(0, 6, N)
    y = np.cumsum(rng.normal(0, 0.3, (K, N)), axis=0) + rng.uniform(0, 6, N)
    xs, ys, order = _sorted_with_order(x, y)
    for limit in (0.5, 1.0, 2.0):
        assert contact_episodes(xs, ys, order, limit) == episodes_brute(x, y, limit)


@pytest.mark.parametrize("seed", range(5))
def test_closest_pair_equals_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(0, 50, 40), rng.uniform(0, 50, 40)
    best = min(itertools.combinations(range(40), 2), key=lambda p: np.hypot(x[p[0]] - x[p[1]], y[p[0]] - y[p[1]]))
    assert closest_pair(x, y) == best


def test_run_metrics_count_contacts_and_name_the_closest_pair() -> None:
    # hex-straight from a take-off cluster (followers within 15 m of their slots), seed 21:
    # UAVs 5 and 6 come within 0.13 m of each other at 0.54 s, in three contact episodes
    s = load_scenario("hex-straight", ["init.spread_m=15", "seed=21", "duration_s=12"])
    m = run_inprocess(s).metrics
    assert m["inter_uav_collisions"] == 3 and m["obstacle_collisions"] == 0
    assert m["collisions"] == m["inter_uav_collisions"] + m["obstacle_collisions"]
    assert m["min_interagent_pair"] == [5, 6] and m["min_interagent_distance_m"] < 0.2
    assert m["min_interagent_distance_t_s"] == pytest.approx(0.54)
    assert m["uav_radius_m"] == 0.5
    # a smaller body: fewer contacts; none at all for a point
    m0 = run_inprocess(load_scenario("hex-straight", ["init.spread_m=15", "seed=21", "duration_s=12",
                                                      "uav_radius_m=0.0"])).metrics
    assert m0["inter_uav_collisions"] == 0 and m0["collisions"] == 0


def test_paper_scenarios_have_no_contact() -> None:
    for name in ("v-straight", "hex-straight"):
        m = run_inprocess(load_scenario(name)).metrics
        assert m["collisions"] == 0 and m["obstacle_penetrations"] == 0
