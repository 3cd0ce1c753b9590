"""Re-parenting when a UAV is lost (issue 11, part 4; docs/ALGORITHM.md §15): the pure
link computation, against hand-computed offsets, and the batch's re-linking."""

import itertools

import numpy as np
import pytest

from swarm.core.agent import AgentBatch
from swarm.core.config import load_scenario
from swarm.core.formation import (
    acting_root,
    formation_from_dict,
    formation_links,
    load_formation,
    potential_leaders,
    reparent_links,
)


def slot_of(f, L, i):
    """The slot follower i's links put it in, from its leaders' slots (straight flight:
    every heading 0): x from each longitudinal virtual leader, y from B."""
    a, b = L.leader_idx[i]
    S = f.slots
    B = (1 - L.lam[i]) * S[a] + L.lam[i] * S[b]
    return np.array([S[a, 0] + L.dx_a[i], B[1] + L.dy[i]]), S[b, 0] + L.dx_b[i]


def test_no_loss_is_the_formation_itself():
    f = load_formation("hexagon")
    L = reparent_links(f, set())
    assert L.leaders == f.leaders and L.root == f.root
    assert np.array_equal(L.leader_idx, f.leader_idx) and np.array_equal(L.dy, f.dy)
    assert L.pairs == f.links


def test_v_follower_of_a_lost_uav_flies_by_its_leader_with_recomposed_offsets():
    f = load_formation("v")  # 4 at (-20, 20) follows 2 at (-10, 10), 2 follows 1 at (0, 0)
    L = reparent_links(f, {2})
    i4 = f.index(4)
    assert L.leaders[i4] == (1,)
    assert tuple(L.leader_idx[i4]) == (f.index(1), f.index(1))
    # by hand: slot 4 - slot 1 = (-20, 20)
    assert (L.dx_a[i4], L.dx_b[i4], L.dy[i4], L.lam[i4]) == (-20.0, -20.0, 20.0, 0.0)
    # nobody else changes; the lost UAV keeps its own links (it flies nothing)
    for u in (1, 2, 3, 5):
        i = f.index(u)
        assert L.leaders[i] == f.leaders[i] and L.dy[i] == f.dy[i] and L.dx_a[i] == f.dx_a[i]
    assert L.root == f.root and L.refused == ()


def test_lost_root_lowest_id_of_layer_one_takes_over():
    f = load_formation("hexagon")
    L = reparent_links(f, {1})
    assert f.ids[L.root] == 2 and acting_root(f, {1}) == f.index(2)
    assert L.leaders[f.index(2)] == ()  # a root row
    assert tuple(L.leader_idx[f.index(2)]) == (f.index(2),) * 2
    for u in (3, 4, 5):
        assert L.leaders[f.index(u)] == (2,)
    i3 = f.index(3)  # slot 3 - slot 2 = (0, -17.32...)
    assert L.dx_a[i3] == 0.0 and L.dy[i3] == pytest.approx(-2 * 8.660254037844386, abs=1e-12)
    # 6 and 7 keep their two leaders, and their offsets
    assert L.leaders[f.index(6)] == (2, 3) and L.leaders[f.index(7)] == (4, 5)
    assert L.dy[f.index(6)] == f.dy[f.index(6)]
    # 2 lost as well: 3 takes over, 6 keeps one leader (3: its own, still there)
    L2 = reparent_links(f, {1, 2})
    assert f.ids[L2.root] == 3 and L2.leaders[f.index(6)] == (3,)
    assert L2.dx_a[f.index(6)] == 5.0 and L2.dy[f.index(6)] == pytest.approx(8.660254037844386)


def test_no_takeover_without_a_layer_one_uav():
    f = load_formation("hexagon")
    L = reparent_links(f, {1, 2, 3, 4, 5})
    assert L.root == f.root  # nobody to take over: 6 and 7 keep flying by their lost leaders
    assert L.leaders[f.index(6)] == (2, 3) and L.leaders[f.index(7)] == (4, 5)


def test_two_leaders_replaced_keep_at_most_two_own_first():
    # 5 follows 2 and 3; 2 follows 1 and 4: losing 2 gives (1, 4, 3), cut to (1?, 3):
    # 5's own leader 3 is kept, then the first replacement
    f = formation_from_dict({"uav": [
        {"id": 1, "slot": [0.0, 0.0]},
        {"id": 4, "slot": [0.0, 20.0], "leaders": [1]},
        {"id": 2, "slot": [-10.0, 10.0], "leaders": [1, 4]},
        {"id": 3, "slot": [-10.0, -10.0], "leaders": [1]},
        {"id": 5, "slot": [-20.0, 0.0], "leaders": [2, 3]},
    ]})
    L = reparent_links(f, {2})
    i5 = f.index(5)
    assert L.leaders[i5] == (1, 3)
    a, b = L.leader_idx[i5]
    assert (f.ids[a], f.ids[b]) == (1, 3)
    # by hand: B on the segment 1 -> 3 at lam = ((-20, 0) . (-10, -10)) / 200 = 1
    assert L.lam[i5] == 1.0 and L.dx_a[i5] == -20.0 and L.dx_b[i5] == -10.0 and L.dy[i5] == 10.0


@pytest.mark.parametrize("name", ["v:3", "hexagon"])
def test_every_loss_set_keeps_every_remaining_slot(name):
    f = load_formation(name)
    for k in range(1, f.n):
        for lost in itertools.combinations(f.ids, k):
            L = reparent_links(f, set(lost))
            for i, uid in enumerate(f.ids):
                if uid in lost or L.leader_idx[i, 0] == i:
                    continue
                assert not set(L.leaders[i]) & set(lost) or L.leaders[i] == f.leaders[i]
                if set(L.leaders[i]) & set(lost):
                    continue  # kept (no acting root): the old behaviour
                p, xb = slot_of(f, L, i)
                assert np.allclose(p, f.slots[i], atol=1e-12) and abs(xb - f.slots[i, 0]) < 1e-12


def test_rejoining_uav_flies_by_its_own_leaders_and_leads_nobody_yet():
    f = load_formation("v")
    L = reparent_links(f, set(), {2})
    assert L.leaders[f.index(2)] == (1,) and L.leaders[f.index(4)] == (1,)
    L = reparent_links(f, set(), {1})  # the root back, not converged: 2 still acts
    assert f.ids[L.root] == 2 and L.leaders[f.index(1)] == () and L.leaders[f.index(3)] == (2,)


def test_potential_leaders_are_ancestors_and_layer_one():
    f = load_formation("v:3")
    assert potential_leaders(f, f.root) == ()
    assert potential_leaders(f, f.index(6)) == (1, 2, 3, 4)
    assert potential_leaders(f, f.index(2)) == (1, 3)
    f = load_formation("hexagon")
    for i in range(f.n):  # every leader any loss set gives is listened to from the start
        for k in range(1, f.n):
            for lost in itertools.combinations(f.ids, k):
                assert set(reparent_links(f, set(lost)).leaders[i]) <= set(potential_leaders(f, i)) \
                    or f.ids[i] in lost


def test_refused_when_the_new_graph_is_not_localizable():
    # 4 is a 'bearing' follower of 2 and 3; without 3 its leaders would be 2 and 1, on
    # one line with its slot: not localizable, so 4 keeps its old links
    f = formation_from_dict({"uav": [
        {"id": 1, "slot": [0.0, 0.0]},
        {"id": 2, "slot": [-10.0, 10.0], "leaders": [1]},
        {"id": 3, "slot": [-10.0, -10.0], "leaders": [1]},
        {"id": 4, "slot": [-20.0, 20.0], "leaders": [2, 3], "constraint": "bearing"},
    ]})
    L = reparent_links(f, {3})
    assert L.refused == (4,) and L.leaders[f.index(4)] == (2, 3)
    ok = formation_from_dict({"uav": [
        {"id": 1, "slot": [0.0, 0.0]},
        {"id": 2, "slot": [-10.0, 10.0], "leaders": [1]},
        {"id": 3, "slot": [-10.0, -10.0], "leaders": [1]},
        {"id": 4, "slot": [-20.0, 0.0], "leaders": [2, 3], "constraint": "bearing"},
    ]})
    assert reparent_links(ok, {3}).refused == () and reparent_links(ok, {3}).leaders[3] == (2, 1)


def test_formation_links_is_the_identity():
    f = load_formation("v")
    L = formation_links(f)
    assert L.unavailable == frozenset() and L.leaders == f.leaders


# ---------------------------------------------------------------- the batch
def batch_of(name, members=None):
    s = load_scenario(name)
    f = s.flight_formation
    return s, f, AgentBatch.for_scenario(s, f, np.arange(f.n) if members is None else members)


def test_set_links_changes_only_the_rows_concerned_and_keeps_their_displacement():
    s, f, b = batch_of("v-straight")
    b.dy_cmd[:] = b.dy_nom + 0.25  # as if each flew a lateral displacement of 0.25 m
    b.leaders.have[:] = True
    b.leaders.seq[:] = 7
    rows = b.set_links(reparent_links(f, {2}))
    i4 = f.index(4)
    assert rows.tolist() == [i4]
    assert b.dy_nom[i4] == 20.0 and b.dx_a[i4] == -20.0 and b.ref_dx[i4] == -20.0
    assert b.dy_cmd[i4] == 20.25 and b.dy_cmd[f.index(5)] == f.dy[f.index(5)] + 0.25
    assert tuple(b.leader_idx[i4]) == (f.index(1),) * 2
    # 4's leader columns forget; the others keep what they held
    assert not b.leaders.have[i4].any() and (b.leaders.seq[i4] == -1).all()
    others = [i for i in range(f.n) if i != i4]
    assert b.leaders.have[others].all() and (b.leaders.seq[others] == 7).all()
    assert b.avoidance.xl[i4] == -20.0 - s.avoidance.look_behind_m
    # the formation's links again: 4 back by 2
    rows = b.set_links(formation_links(f))
    assert rows.tolist() == [i4] and b.dy_nom[i4] == f.dy[i4] and b.dy_cmd[i4] == f.dy[i4] + 0.25
    assert b.set_links(formation_links(f)).size == 0


def test_acting_root_flies_the_trajectory_shifted_by_its_slot():
    s, f, b = batch_of("hex-straight")
    b.set_links(reparent_links(f, {1}))
    i2 = f.index(2)
    assert b.is_root[i2] and b.is_root[f.index(1)]  # the lost root's row stays one
    b.on_pose(np.tile([0.0, 0.0], (f.n, 1)), np.zeros(f.n))
    out = b.step(now=10.0)
    # leader: straight along x at 2 m/s from (0, 0); slot 2 is (5, 8.66) in its frame
    assert out.target[i2] == pytest.approx([25.0, 8.660254037844386])
    assert out.mode[i2] == int(out.mode[f.index(1)])  # both root rows: LEADER


def test_acting_root_shift_on_a_circle_uses_the_rotated_slot():
    s, f, b = batch_of("hex-circle")
    b.set_links(reparent_links(f, {1}))
    i2 = f.index(2)
    r = b.trajectory.reference(7.0)
    b.on_pose(np.zeros((f.n, 2)), np.zeros(f.n))
    out = b.step(now=7.0)
    c, sn = np.cos(r.psi), np.sin(r.psi)
    rel = f.rel_slots[i2]
    want = r.p + np.array([c * rel[0] - sn * rel[1], sn * rel[0] + c * rel[1]])
    assert out.target[i2] == pytest.approx(want, abs=1e-12)


def test_one_batch_and_batches_of_one_agree_after_set_links():
    s, f, big = batch_of("hex-straight")
    ones = [batch_of("hex-straight", [i])[2] for i in range(f.n)]
    L = reparent_links(f, {1})
    rng = np.random.default_rng(3)
    p, psi = rng.normal(0, 10, (f.n, 2)), rng.normal(0, 0.3, f.n)
    seq = np.full(f.n, 4)
    for b in [big, *ones]:
        b.set_links(L)
        b.on_leader_arrays(p, psi, np.zeros(f.n), np.full(f.n, 0.08), seq)
    big.on_pose(p, psi)
    out = big.step(now=0.1)
    for i, b in enumerate(ones):
        b.on_pose(p[i:i + 1], psi[i:i + 1])
        o = b.step(now=0.1)
        assert np.array_equal(o.cmd[0], out.cmd[i]) and np.array_equal(o.target[0], out.target[i])


# ---------------------------------------------------------------- acceptance, in-process
def kill_run(name, uav, *sets, reparent=True):
    from swarm.engines.inproc import run_inprocess

    return run_inprocess(load_scenario(name, [f"faults.process=[{{uav={uav}, kill_at_s=15.0}}]",
                                              f"resilience.reparent={str(reparent).lower()}", *sets]))


def virtual_root(r, i):
    """Where the formation's root would be if UAV index i flies its slot, per tick."""
    f, rec = r.formation, r.recorder
    c, s = np.cos(rec.psi[:, i]), np.sin(rec.psi[:, i])
    rel = f.rel_slots[i]
    return np.stack([rec.x[:, i] - (c * rel[0] - s * rel[1]), rec.y[:, i] - (s * rel[0] + c * rel[1])], -1)


def test_v_straight_uav2_killed_uav4_ends_in_its_slot_only_with_reparenting():
    on, off = kill_run("v-straight", 2), kill_run("v-straight", 2, reparent=False)
    i4 = on.formation.index(4)
    assert on.metrics["uav"]["4"]["final_deviation_m"] < 0.5
    assert off.metrics["uav"]["4"]["final_deviation_m"] > 60.0  # it follows 2, hovering
    # 4 never strays: it flies by 1 from the tick after the kill, with its slot unchanged
    t = on.recorder.t
    assert on.recorder.deviation[t > 16.0, i4].max() < 0.5
    rp = on.extra["reparenting"]
    assert rp == [{"t_s": 15.02, "uav": 4, "old": [2], "new": [1], "recovery_s": 0.0}]
    assert "uav 4: re-parented: leaders [2] -> [1] (unavailable [2])" in [e["text"] for e in on.extra["events"]]
    assert "reparenting" not in off.extra
    assert not any("re-parented" in e["text"] for e in off.extra["events"])


def test_hex_straight_root_killed_the_six_keep_their_geometry_and_the_path():
    on, off = kill_run("hex-straight", 1), kill_run("hex-straight", 1, reparent=False)
    f = on.formation
    six = [f.index(u) for u in (2, 3, 4, 5, 6, 7)]
    ref = load_scenario("hex-straight")
    from swarm.core.trajectory import from_config

    traj = from_config(ref.leader)
    for r, ok in ((on, True), (off, False)):
        rec = r.recorder
        t = rec.t
        late = t >= 32.0  # the obstacle is passed (3 and 5 avoid it until about 29 s)
        # relative slot geometry: every pair's offset against the slots' (straight: heading 0)
        worst = 0.0
        for a, b in itertools.combinations(six, 2):
            d = np.stack([rec.x[late, a] - rec.x[late, b], rec.y[late, a] - rec.y[late, b]], -1)
            worst = max(worst, float(np.abs(d - (f.slots[a] - f.slots[b])).max()))
        # the mission path: the formation's root point (from 2's slot) on the trajectory
        want = np.array([traj.reference(float(x)).p for x in t[late]])
        off_path = float(np.hypot(*(virtual_root(r, f.index(2))[late] - want).T).max())
        if ok:
            assert worst < 0.5 and off_path < 0.5, (worst, off_path)
            assert max(r.metrics["uav"][str(u)]["final_deviation_m"] for u in (2, 3, 4, 5, 6, 7)) < 0.5
        else:
            assert off_path > 20.0  # they stay around the lost leader, hovering at 30 m
    texts = [e["text"] for e in on.extra["events"]]
    assert texts[1].startswith("uav 2: takes over as the formation's leader")
    assert {e["uav"] for e in on.extra["reparenting"]} == {2, 3, 4, 5}
    assert all(e["recovery_s"] is not None for e in on.extra["reparenting"])


def test_restarted_uav_gets_its_followers_back_once_converged():
    from swarm.engines.inproc import run_inprocess

    s = load_scenario("v-straight", ["faults.process=[{uav=2, kill_at_s=15.0, restart_at_s=25.0}]"])
    r = run_inprocess(s)
    rp = r.extra["reparenting"]
    assert [(e["uav"], e["old"], e["new"]) for e in rp] == [(4, [2], [1]), (4, [1], [2])]
    ev = {e["text"]: e["t_s"] for e in r.extra["events"]}
    back = ev["uav 2: converged again (within 0.5 m of its slot for 1 s): leads again"]
    # converged at tick k: tick k + 1 no longer lists 2 rejoining, 4 flies by it from k + 2
    assert back > 25.0 + 1.0 and rp[1]["t_s"] == round(back + 0.04, 9)
    i2 = r.formation.index(2)
    t = r.recorder.t
    held = (t > back - 1.0 + 1e-9) & (t <= back + 1e-9)
    assert r.recorder.deviation[held, i2].max() < 0.5  # within 0.5 m for the whole second
    assert r.metrics["uav"]["4"]["final_deviation_m"] < 0.5
    assert r.metrics["uav"]["2"]["final_deviation_m"] < 0.5


def test_same_seed_same_reparenting():
    a, b = kill_run("hex-straight", 1, "duration_s=20.0"), kill_run("hex-straight", 1, "duration_s=20.0")
    assert np.array_equal(a.recorder.x, b.recorder.x) and a.extra == b.extra and a.metrics == b.metrics


@pytest.mark.parametrize(("key", "value"), [("reparent", "'yes'"), ("rejoin_m", "0.0"),
                                            ("rejoin_hold_s", "-1.0"), ("nope", "1")])
def test_bad_resilience_config_names_the_key(key, value):
    from swarm.core.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        load_scenario("v-straight", [f"resilience.{key}={value}"])
    assert f"resilience.{key}" in str(e.value)
