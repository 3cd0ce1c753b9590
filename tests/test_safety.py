"""The safety filter (issue 11, part 2; docs/ALGORITHM.md §14): the QP against hand-computed
solutions, neighbour sensing against brute force, the acceptance over the paper's
scenarios from a take-off cluster, and the same commands in every engine."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import child_env, swarm_cmd
from hypothesis import example, given, settings
from hypothesis import strategies as st
from timeseries_util import assert_same_timeseries

from swarm.core.agent import safety as safety_mod
from swarm.core.agent.safety import (
    FALLBACK,
    FILTERED,
    NOMINAL,
    Neighbors,
    SafetyFilter,
    SafetyParams,
)
from swarm.core.config import load_scenario
from swarm.core.obstacles import ObstacleSet, clearance_gradient_at
from swarm.engines.inproc import run_inprocess
from swarm.output.rundir import write_timeseries
from world.neighbors import NeighborSensor

P = SafetyParams(d_min_m=1.0, d_safe_m=3.0, gamma=4.0, gamma_obstacle=4.0, lo=(-3.0, -4.0), hi=(8.0, 4.0))
NO_OBS = ObstacleSet.empty()
TOL_M = 0.03  # the discrete step: a few centimetres below the continuous-time bound


def one(p: list[float], psi: float, u: list[float], nb: Neighbors, obs: ObstacleSet = NO_OBS,
        params: SafetyParams = P) -> tuple[np.ndarray, int, SafetyFilter]:
    f = SafetyFilter(1, params)
    cmd = np.array([u], dtype=float)
    st_ = f.apply(np.array([p], dtype=float), np.array([psi]), cmd, nb, obs, None)
    return cmd[0], int(st_[0]), f


def nb_of(*rows: tuple[float, float, float, float]) -> Neighbors:
    a = np.array(rows, dtype=float).reshape(-1, 4)
    return Neighbors(np.zeros(len(a), dtype=int), a[:, :2], a[:, 2:])


# ------------------------------------------------------------------ the QP, by hand
def test_far_neighbour_leaves_the_command_bit_for_bit() -> None:
    u = [7.3, -1.1, 0.2]
    cmd, st_, f = one([0.0, 0.0], 0.3, u, nb_of((20.0, 0.0, 0.0, 0.0)))
    assert st_ == NOMINAL and cmd.tolist() == u and f.solves == 0


def test_head_on_pair_is_slowed_to_the_barrier() -> None:
    """UAV at 0 flying +x at 8 m/s towards a hovering neighbour 3 m ahead: with
    h = 9 - 1 = 8 and a = 2 (p_i - p_j) = (-6, 0), the constraint a . v >= -gamma h / 2
    is -6 vx >= -16, vx <= 8/3 m/s; the closest command keeps vy = 0 (then the right-hand
    turn adds speed along the tangent, which the constraint does not limit)."""
    cmd, st_, _ = one([0.0, 0.0], 0.0, [8.0, 0.0, 0.5], nb_of((3.0, 0.0, 0.0, 0.0)))
    assert st_ == FILTERED
    assert cmd[0] == pytest.approx(8.0 / 3.0, abs=1e-6)
    assert cmd[1] < -1.0  # turned to the right of the normal (-y for a neighbour ahead)
    assert cmd[2] == 0.5  # the heading rate is the law's


SHAPES = [
    {"shape": "circle", "center": [2.0, -1.0], "radius_m": 3.0},
    {"shape": "rect", "center": [-4.0, 5.0], "size": [6.0, 2.0], "angle_rad": 0.7},
    {"shape": "polygon", "center": [6.0, 6.0], "angle_rad": -0.4,
     "vertices": [[-3.0, -2.0], [2.0, -3.0], [4.0, 1.0], [0.0, 3.5], [-3.5, 1.0]]},
]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=1, max_size=8))
def test_clearance_gradient_is_the_clearance_and_its_derivative(pts: list[tuple[float, float]]) -> None:
    """The filter's obstacle rows: ``clearance_gradient`` gives :meth:`clearance` bit for
    bit, a unit gradient everywhere (inside, on edges and corners included), and the
    derivative of the clearance (central differences, 1e-6 m) wherever the clearance is
    smooth there (away from a kink: the two one-sided differences agree)."""
    obs = ObstacleSet.from_dicts(SHAPES)
    p = np.array(pts, dtype=float)
    cl, g = obs.clearance_gradient(p)
    assert np.array_equal(cl, obs.clearance(p))
    np.testing.assert_allclose(np.hypot(g[..., 0], g[..., 1]), 1.0, atol=1e-12)
    h = 1e-6
    for a, e in enumerate(np.eye(2)):
        fwd = (obs.clearance(p + h * e) - cl) / h
        bwd = (cl - obs.clearance(p - h * e)) / h
        smooth = np.abs(fwd - bwd) < 1e-4
        np.testing.assert_allclose(g[..., a][smooth], (0.5 * (fwd + bwd))[smooth], atol=1e-4)


def test_clearance_gradient_by_hand() -> None:
    """A circle of radius 1 at the origin and a 4 x 2 rect at (10, 0) turned 90 degrees
    (it spans x in [9, 11], y in [-2, 2]): at (3, 4), 4 m outside the circle, the gradient
    is (0.6, 0.8); at (10.5, 0), inside the rect 0.5 m from its side x = 11, the outward
    normal (1, 0); at (12, 3), past its corner (11, 2), the unit vector from the corner."""
    obs = ObstacleSet.from_dicts([
        {"shape": "circle", "center": [0.0, 0.0], "radius_m": 1.0},
        {"shape": "rect", "center": [10.0, 0.0], "size": [4.0, 2.0], "angle_rad": math.pi / 2}])
    cl, g = obs.clearance_gradient(np.array([[3.0, 4.0], [10.5, 0.0], [12.0, 3.0]]))
    assert cl[0, 0] == pytest.approx(4.0, abs=1e-12)
    np.testing.assert_allclose(g[0, 0], [0.6, 0.8], atol=1e-12)
    assert cl[1, 1] == pytest.approx(-0.5, abs=1e-12)
    np.testing.assert_allclose(g[1, 1], [1.0, 0.0], atol=1e-12)
    assert cl[2, 1] == pytest.approx(math.sqrt(2.0), abs=1e-12)
    np.testing.assert_allclose(g[2, 1], [1.0 / math.sqrt(2.0)] * 2, atol=1e-12)


def test_far_obstacles_need_no_gradient_and_change_nothing() -> None:
    """Members far from every obstacle keep the law's command bit for bit, and one near
    is filtered as if alone."""
    obs = ObstacleSet.from_dicts([{"shape": "circle", "center": [5.0, 0.0], "radius_m": 1.0}])
    f = SafetyFilter(3, P)
    p = np.array([[0.0, 0.0], [0.0, 60.0], [80.0, -40.0]])
    u = np.array([[8.0, 0.0, 0.0], [8.0, 1.0, 0.2], [-3.0, 4.0, 0.0]])
    law = u.copy()
    st_ = f.apply(p, np.zeros(3), u, Neighbors.empty(), obs, None)
    assert st_.tolist() == [FILTERED, NOMINAL, NOMINAL]
    assert np.array_equal(u[1:], law[1:]) and u[0, 0] == pytest.approx(4.0, abs=1e-5)


def qp_by_enumeration(u: np.ndarray, A: np.ndarray, b: np.ndarray, lo: tuple[float, float],
                      hi: tuple[float, float]) -> np.ndarray | None:
    """The reference for a QP in two variables: min |x - u|^2 over A x >= b and the box is
    attained at u, at a projection onto one constraint's line or at the crossing of two
    lines; the closest feasible candidate (None: infeasible)."""
    G = np.vstack([A, np.eye(2), -np.eye(2)])
    h = np.concatenate([b, lo, -np.array(hi)])
    cands = [u]
    for j in range(len(G)):
        cands.append(u + (h[j] - G[j] @ u) / (G[j] @ G[j]) * G[j])
        for k in range(j + 1, len(G)):
            M = np.array([G[j], G[k]])
            if abs(np.linalg.det(M)) > 1e-12:
                cands.append(np.linalg.solve(M, [h[j], h[k]]))
    ok = [x for x in cands if np.all(G @ x - h >= -1e-9)]
    return min(ok, key=lambda x: float((x - u) @ (x - u))) if ok else None


def grid(lo: float, hi: float, step: float) -> st.SearchStrategy[float]:
    """Numbers on a grid: well-posed QPs (no constraint infeasible or binding by 1e-7, where
    an interior-point solver's tolerance decides)."""
    return st.integers(round(lo / step), round(hi / step)).map(lambda k: k * step)


# the kinks and ties of the shapes below: centres, corners, sides, diagonals of the square
KINKS = [(2.0, -1.0), (5.0, -1.0), (0.0, 0.0), (0.5, 0.0), (-4.0, 5.0), (1.0, 1.0), (-1.0, -1.0), (3.0, 3.0),
         (3.0, -1.0), (1.0, 3.0), (3.0, 1.0), (1.5, 1.5), (0.5, 0.5), (1.5, 0.5), (2.0, 2.0), (4.0, 4.0)]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.sampled_from(KINKS), st.tuples(grid(-12, 12, 0.25), grid(-12, 12, 0.25))),
                min_size=1, max_size=6),
       st.sampled_from([0.0, 0.7, math.pi / 2, -2.1]))
def test_clearance_gradient_at_is_the_arrays_bit_for_bit(pts: list[tuple[float, float]], angle: float) -> None:
    """The exact obstacle test of a few members in Python floats: ``clearance_gradient_at``
    gives ``clearance_gradient``'s clearance and gradient bit for bit, for points on a grid
    and at the kinks and ties (KINKS: on the sides, at the corners and the centres)."""
    obs = ObstacleSet.from_dicts([
        {"shape": "circle", "center": [2.0, -1.0], "radius_m": 3.0},
        {"shape": "rect", "center": [-4.0, 5.0], "size": [6.0, 2.0], "angle_rad": angle},
        {"shape": "rect", "center": [1.0, 1.0], "size": [4.0, 4.0], "angle_rad": 0.0},
        {"shape": "circle", "center": [0.0, 0.0], "radius_m": 0.5}])
    p = np.array(pts, dtype=float)
    cl, g = obs.clearance_gradient(p)
    items = obs.gradient_items
    assert items is not None
    for k, (px, py) in enumerate(pts):
        for m, item in enumerate(items):
            assert clearance_gradient_at(item, px, py) == (cl[k, m], g[k, m, 0], g[k, m, 1])
    assert ObstacleSet.from_dicts(SHAPES).gradient_items is None  # a polygon: on arrays


@settings(max_examples=300, deadline=None)
@example((-2.0, 4.25), [(-0.05, -0.1, -0.3)])  # flat along the box edge: Clarabel alone was 1.3e-4 off
@given(st.tuples(grid(-6, 10, 0.25), grid(-6, 6, 0.25)),
       st.lists(st.tuples(grid(-1, 1, 0.05), grid(-1, 1, 0.05), grid(-8, 8, 0.1)), min_size=1, max_size=4))
def test_qp_is_the_optimum_closed_form_or_clarabel(u: tuple[float, float],
                                                   rows: list[tuple[float, float, float]]) -> None:
    """The filter's QP (the closed form of one constraint when it applies, Clarabel
    otherwise) against the enumeration of the candidates of a 2-variable QP, where the
    law's command violates a constraint (where the filter solves)."""
    A = np.array([[r[0], r[1]] for r in rows])
    b = np.array([r[2] for r in rows])
    un = np.array(u)
    if np.any(np.hypot(A[:, 0], A[:, 1]) < 0.1) or np.max(b - A @ un) < 1e-3:
        return  # the filter solves only where the law's command violates a constraint
    ref = qp_by_enumeration(un, A, b, P.lo, P.hi)
    f = SafetyFilter(1, P)
    x, st_ = f._qp(un, A, b)
    if ref is None:
        assert st_ == FALLBACK
        return
    assert st_ == FILTERED
    np.testing.assert_allclose(x, ref, atol=1e-7)  # Clarabel's answer polished on its binding lines
    one = f._one_constraint(un, A, b)
    if one is not None:  # the closed form is exact (the reference's candidates: to rounding)
        np.testing.assert_allclose(one, ref, atol=1e-7)


def test_body_frame_rotation_of_the_constraint() -> None:
    """Same geometry with the UAV heading +y (psi = pi/2) and the neighbour 3 m north: the
    body x axis points at it, so the same bound lands on vx."""
    cmd, st_, _ = one([0.0, 0.0], math.pi / 2, [8.0, 0.0, 0.0], nb_of((0.0, 3.0, 0.0, 0.0)))
    assert st_ == FILTERED and cmd[0] == pytest.approx(8.0 / 3.0, abs=1e-6)


def test_obstacle_barrier_uses_its_velocity() -> None:
    """A circle of radius 1 centred 5 m ahead (clearance 4, d_safe 3): n = (-1, 0), so
    -vx >= -gamma_o (4 - 3) + n . v_o. Static: vx <= 4; the obstacle coming at 2 m/s
    (v_o = (-2, 0), n . v_o = 2): vx <= 2."""
    obs = ObstacleSet.from_dicts([{"shape": "circle", "center": [5.0, 0.0], "radius_m": 1.0}])
    cmd, st_, _ = one([0.0, 0.0], 0.0, [8.0, 0.0, 0.0], Neighbors.empty(), obs)
    assert st_ == FILTERED and cmd[0] == pytest.approx(4.0, abs=1e-5) and cmd[1] == pytest.approx(0.0, abs=1e-5)
    moving = ObstacleSet(obs.kind, obs.center, obs.radius, obs.half, obs.angle, obs.ids)
    object.__setattr__(moving, "velocity", np.array([[-2.0, 0.0]]))
    cmd, st_, _ = one([0.0, 0.0], 0.0, [8.0, 0.0, 0.0], Neighbors.empty(), moving)
    assert st_ == FILTERED and cmd[0] == pytest.approx(2.0, abs=1e-5)


def test_infeasible_box_falls_back_and_counts() -> None:
    """A neighbour 1.2 m ahead closing at 10 m/s: the UAV would have to fly backwards
    faster than vx_min = -3 m/s. The fallback command is inside the box, as far back as
    it goes, and counted."""
    cmd, st_, f = one([0.0, 0.0], 0.0, [2.0, 0.0, 0.0], nb_of((1.2, 0.0, -10.0, 0.0)))
    assert st_ == FALLBACK and f.fallbacks == 1
    assert cmd[0] == pytest.approx(-3.0, abs=1e-3) and -4.0 - 1e-9 <= cmd[1] <= 4.0 + 1e-9


def _random_case(n: int, seed: int, with_obs: bool, all_sense: bool,
                 shapes: list[dict[str, Any]] = SHAPES) -> tuple[Any, ...]:
    """Members within a few metres of each other, commands and sensed velocities, and
    (with_obs) ``shapes`` (the three of SHAPES) moving among them, sensed by a random mask."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-6, 6, (n, 2)) * math.sqrt(n / 4)
    psi = rng.uniform(-math.pi, math.pi, n)
    u = np.column_stack([rng.uniform(-3, 8, n), rng.uniform(-4, 4, n), rng.uniform(-1, 1, n)])
    v = rng.uniform(-3, 3, (n, 2))
    obs, sensed = NO_OBS, None
    if with_obs:
        obs = ObstacleSet.from_dicts([dict(d, center=(np.array(d["center"]) * 0.6).tolist(),
                                           velocity_mps=rng.uniform(-2, 2, 2).tolist()) for d in shapes])
        if not all_sense:
            sensed = rng.random((n, obs.m)) < 0.7
    return p, psi, u, v, obs, sensed


SHAPE_SETS = [SHAPES, SHAPES[:2], SHAPES[1:2]]  # with a polygon (its exact test on arrays), without


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 80), seed=st.integers(0, 2**31 - 1), with_obs=st.booleans(),
       all_sense=st.booleans(), shapes=st.sampled_from(SHAPE_SETS))
def test_same_member_same_command_in_a_batch_of_one_and_of_all(n: int, seed: int, with_obs: bool,
                                                                all_sense: bool,
                                                                shapes: list[dict[str, Any]]) -> None:
    """A member gets the same command, bit for bit, filtered in a batch of one (the
    runtime's agents: the screen and the exact obstacle test in Python floats) as in a
    batch of all (the in-process engine: on arrays above SCALAR_ROWS rows), among random
    neighbours and obstacles of every shape, moving, with random sensed masks."""
    p, psi, u, v, obs, sensed = _random_case(n, seed, with_obs, all_sense, shapes)
    i, j = NeighborSensor(n, 5.0).sense(p)
    all_u = u.copy()
    status = SafetyFilter(n, P).apply(p, psi, all_u, Neighbors(i, p[j], v[j]), obs, sensed)
    for r in range(n):
        js = j[i == r]
        one_u = u[r:r + 1].copy()
        one = SafetyFilter(1, P).apply(p[r:r + 1], psi[r:r + 1], one_u,
                                       Neighbors(np.zeros(js.size, dtype=int), p[js], v[js]), obs,
                                       None if sensed is None else sensed[r:r + 1])
        assert one_u[0].tolist() == all_u[r].tolist()
        assert one[0] == status[r]


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 12), seed=st.integers(0, 2**31 - 1), all_sense=st.booleans(),
       shapes=st.sampled_from(SHAPE_SETS))
def test_python_float_paths_equal_the_arrays(n: int, seed: int, all_sense: bool,
                                             shapes: list[dict[str, Any]]) -> None:
    """The same small batch (its screen, exact obstacle test and QPs in Python floats)
    filtered with every part on arrays (SCALAR_ROWS = 0): the same commands and statuses,
    bit for bit."""
    p, psi, u, v, obs, sensed = _random_case(n, seed, True, all_sense, shapes)
    i, j = NeighborSensor(n, 5.0).sense(p)
    nb = Neighbors(i, p[j], v[j])
    floats_u, arrays_u = u.copy(), u.copy()
    st_floats = SafetyFilter(n, P).apply(p, psi, floats_u, nb, obs, sensed)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(safety_mod, "SCALAR_ROWS", 0)
        st_arrays = SafetyFilter(n, P).apply(p, psi, arrays_u, nb, obs, sensed)
    assert floats_u.tolist() == arrays_u.tolist() and st_floats.tolist() == st_arrays.tolist()


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 10), seed=st.integers(0, 2**31 - 1), shapes=st.sampled_from(SHAPE_SETS),
       step=st.sampled_from([0.05, 0.5, 3.0]))
def test_a_filter_across_ticks_equals_a_fresh_one(n: int, seed: int, shapes: list[dict[str, Any]],
                                                  step: float) -> None:
    """Twenty ticks of members moving about the same obstacle set (random steps, some
    jumps of 20 m): one filter kept across the ticks (which skips the obstacle screen of
    the members it found far, while they stay far) filters as a fresh filter each tick."""
    p, psi, u, v, obs, sensed = _random_case(n, seed, True, False, shapes)
    rng = np.random.default_rng(seed)
    p = p * 2.0
    kept = SafetyFilter(n, P)
    for _ in range(20):
        p = p + rng.normal(0.0, step, p.shape) + (rng.random((n, 1)) < 0.05) * rng.uniform(-20, 20, (n, 2))
        u = u + rng.normal(0.0, 0.5, u.shape)
        i, j = NeighborSensor(n, 5.0).sense(p)
        nb = Neighbors(i, p[j], v[j])
        u_kept, u_fresh = u.copy(), u.copy()
        st_kept = kept.apply(p, psi, u_kept, nb, obs, sensed)
        st_fresh = SafetyFilter(n, P).apply(p, psi, u_fresh, nb, obs, sensed)
        assert u_kept.tolist() == u_fresh.tolist() and st_kept.tolist() == st_fresh.tolist()


@pytest.mark.parametrize("with_obs", [False, True])
def test_random_cases_constrain_many_members(with_obs: bool) -> None:
    """The cases of the test above are not between unfiltered commands: at 80 members (the
    batch of all on arrays) a good share is filtered, with and without obstacles."""
    p, psi, u, v, obs, sensed = _random_case(80, 5, with_obs, False)
    i, j = NeighborSensor(80, 5.0).sense(p)
    assert 80 + i.size + 80 * obs.m > safety_mod.SCALAR_ROWS
    status = SafetyFilter(80, P).apply(p, psi, u, Neighbors(i, p[j], v[j]), obs, sensed)
    assert (status > 0).sum() >= 15


# ------------------------------------------------------------------ neighbour sensing
@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 120), spread=st.floats(1.0, 200.0), seed=st.integers(0, 2**31 - 1))
def test_neighbour_sensing_equals_brute_force(n: int, spread: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    sensor = NeighborSensor(n, 10.0, skin_m=4.0)
    p = rng.uniform(-spread, spread, (n, 2))
    for _ in range(5):  # moves below and above half the skin: kept and rebuilt lists
        i, j = sensor.sense(p)
        d = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))
        bi, bj = np.nonzero((d <= 10.0) & ~np.eye(n, dtype=bool))
        assert list(zip(i.tolist(), j.tolist(), strict=True)) == list(zip(bi.tolist(), bj.tolist(), strict=True))
        p = p + rng.uniform(-1.5, 1.5, (n, 2))


# ------------------------------------------------------------------ acceptance, in-process
SCENARIOS = ["v-straight", "v-circle", "hex-straight", "hex-circle"]
SEEDS = [1, 2, 3, 21]


def _sweep(on: bool) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for name in SCENARIOS:
        out[name] = []
        for seed in SEEDS:
            s = load_scenario(name, ["init.spread_m=15", f"safety.enabled={str(on).lower()}"], seed=seed)
            r = run_inprocess(s)
            m = dict(r.metrics, min_clearance=float(r.recorder.clearance.min()))
            out[name].append(m)
    return out


@pytest.fixture(scope="module")
def sweeps() -> tuple[dict[str, list[dict]], dict[str, list[dict]]]:
    return _sweep(False), _sweep(True)


def test_filter_keeps_pairs_apart_and_obstacles_clear(sweeps) -> None:
    off, on = sweeps
    for name in SCENARIOS:
        for m in on[name]:
            assert m["min_interagent_distance_m"] >= 1.0 - TOL_M, (name, m["min_interagent_distance_m"])
            assert m["inter_uav_collisions"] == 0
            assert m["min_clearance"] >= 3.0 - TOL_M, (name, m["min_clearance"])
    # the same runs without the filter: near-misses and UAV 5 of v-straight inside d_safe
    assert min(m["min_interagent_distance_m"] for ms in off.values() for m in ms) < 1.0 - TOL_M
    assert sum(m["inter_uav_collisions"] for ms in off.values() for m in ms) > 0
    assert min(m["min_clearance"] for m in off["v-straight"]) < 3.0 - TOL_M


def test_filter_costs_at_most_a_second_of_convergence(sweeps) -> None:
    off, on = sweeps
    for name in SCENARIOS:
        c_off = [m["convergence_time_s"] for m in off[name]]
        c_on = [m["convergence_time_s"] for m in on[name]]
        assert None not in c_off and None not in c_on, name
        assert float(np.median(c_on)) <= float(np.median(c_off)) + 1.0, (name, c_off, c_on)


def test_filter_is_exact_where_no_constraint_comes_near() -> None:
    """straight-clear from the default start: the formation's own distances are far above
    d_min and no obstacle: the filter never solves, the run is the paper's to the bit."""
    a = run_inprocess(load_scenario("straight-clear"))
    b = run_inprocess(load_scenario("straight-clear", ["safety.enabled=true"]))
    assert b.metrics["safety_filtered_s"] == 0.0 and "safety_filtered_s" not in a.metrics
    assert b.metrics["mean_deviation_clear_m"] == a.metrics["mean_deviation_clear_m"]
    assert np.array_equal(a.recorder.x, b.recorder.x) and np.array_equal(a.recorder.y, b.recorder.y)


def test_bad_d_min_is_one_line_exit_2(tmp_path: Path) -> None:
    p = subprocess.run(swarm_cmd("run", "v-straight", "--set", "safety.d_min_m=0.4", "--out",
                                 str(tmp_path / "r")), env=child_env(), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and "safety.d_min_m" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and not (tmp_path / "r").exists()


# ------------------------------------------------------------------ every engine
@pytest.mark.slow
@pytest.mark.timeout(150)
def test_lockstep_with_the_filter_equals_inprocess(tmp_path: Path, no_orphans: None) -> None:
    """hex-straight from a take-off cluster (seed 21: three contacts without the filter):
    the world's neighbour messages and the agents' filters give the in-process run."""
    sets = ["init.spread_m=15", "safety.enabled=true", "duration_s=8"]
    r = run_inprocess(load_scenario("hex-straight", sets, seed=21))
    assert r.metrics["safety_filtered_s"] > 1.0  # the filter does act
    ref = tmp_path / "ref.csv"
    write_timeseries(ref, r)
    out = tmp_path / "run"
    args = [a for s in sets for a in ("--set", s)]
    res = subprocess.run(swarm_cmd("run", "hex-straight", "--engine", "lockstep", "--seed", "21",
                                   "--out", str(out), "--no-figures", "--no-record", "--quiet", *args),
                         env=child_env(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert_same_timeseries(ref, out / "timeseries.csv")
    m = json.loads((out / "metrics.json").read_text())
    assert m["safety_filtered_s"] == r.metrics["safety_filtered_s"]
    assert m["inter_uav_collisions"] == 0 and not any(m["rejected_messages"].values())


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_realtime_with_the_filter_keeps_pairs_apart(tmp_path: Path, no_orphans: None) -> None:
    out = tmp_path / "run"
    res = subprocess.run(swarm_cmd("run", "hex-straight", "--engine", "realtime", "--seed", "21",
                                   "--out", str(out), "--no-figures", "--no-record", "--quiet",
                                   "--set", "init.spread_m=15", "--set", "safety.enabled=true",
                                   "--set", "duration_s=8"),
                         env=child_env(), capture_output=True, text=True, timeout=120)
    m = json.loads((out / "metrics.json").read_text())
    assert res.returncode in (0, 1), res.stderr  # 1: a degraded verdict on a loaded machine
    assert m["safety_filtered_s"] > 0.5
    assert m["min_interagent_distance_m"] >= 1.0 - 0.1  # realtime: one control period of lag more
