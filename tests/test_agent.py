"""The sans-I/O agent: targets against closed forms, saturation, and the Lyapunov function."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.core.agent import AgentBatch
from swarm.core.config import load_scenario
from swarm.core.enums import Mode
from swarm.core.messages import StateMsg
from world.dynamics import integrate
from world.recorder import nominal_slots


def msg(uid, x, y, psi, a=0.0, seq=0, t=0.0):
    return StateMsg(uav=uid, seq=seq, t_s=t, x_m=x, y_m=y, psi_rad=psi, a_m=a, mode=int(Mode.TRACKING))


def setup(scenario, uid):
    s = load_scenario(scenario)
    f = s.flight_formation
    return s, f, AgentBatch.for_scenario(s, f, [f.index(uid)])


def R(psi):
    return np.array([[np.cos(psi), -np.sin(psi)], [np.sin(psi), np.cos(psi)]])


@pytest.mark.parametrize("uid", [2, 3, 4, 5])
def test_single_leader_target_closed_form(uid):
    s, f, b = setup("v-straight", uid)
    lid = f.leaders[f.index(uid)][0]
    pl, psil = np.array([12.0, -3.0]), 0.7
    b.on_leader_state(msg(lid, *pl, psil), now=0.0)
    b.on_pose(np.array([[0.0, 0.0]]), np.array([0.0]))
    out = b.step(now=0.0)
    i = f.index(uid)
    expect = pl + R(psil) @ [f.dx_a[i], f.dy[i]]  # Eq 10: p* = p_l + R(psi_l)[dx, dy]
    assert np.allclose(out.target[0], expect, atol=1e-12)
    assert out.mode[0] == Mode.TRACKING


def two_leader_by_construction(pa, psa, pb, psb, dxa, dxb, dy, lam=0.5):
    """Section 4 by line intersection (a linear solve, not the agent's formula)."""
    B = (1 - lam) * pa + lam * pb
    psi_bar = np.arctan2((1 - lam) * np.sin(psa) + lam * np.sin(psb),
                         (1 - lam) * np.cos(psa) + lam * np.cos(psb))
    u = np.array([np.cos(psi_bar), np.sin(psi_bar)])
    pts = []
    for p, ps, dx in ((pa, psa, dxa), (pb, psb, dxb)):
        q = p + dx * np.array([np.cos(ps), np.sin(ps)])
        nperp = np.array([-np.sin(ps), np.cos(ps)])  # line through q perpendicular to heading
        t, _ = np.linalg.solve(np.column_stack([u, -nperp]), q - B)
        pts.append(B + t * u)
    H, E = pts
    return 0.5 * (H + E) + R(psi_bar) @ [0.0, dy], H, E


@pytest.mark.parametrize("uid,lead", [(6, (2, 3)), (7, (4, 5))])
def test_two_leader_target_matches_section4(uid, lead):
    s, f, b = setup("hex-straight", uid)
    i = f.index(uid)
    pa, psa = np.array([3.0, 9.5]), 0.15
    pb, psb = np.array([6.5, -8.0]), -0.1
    b.on_leader_state(msg(lead[0], *pa, psa), now=0.0)
    b.on_leader_state(msg(lead[1], *pb, psb), now=0.0)
    b.on_pose(np.array([[0.0, 0.0]]), np.array([0.0]))
    out = b.step(now=0.0)
    expect, H, E = two_leader_by_construction(pa, psa, pb, psb, f.dx_a[i], f.dx_b[i], f.dy[i])
    assert np.allclose(out.target[0], expect, atol=1e-9)
    assert not np.allclose(H, E)


def test_two_leaders_on_their_slots_give_H_equal_E_and_the_slot():
    s, f, b = setup("hex-straight", 6)
    root_p, root_psi = np.array([7.0, -2.0]), 0.4
    slots = nominal_slots(root_p, root_psi, f.rel_slots)
    for lid in (2, 3):
        b.on_leader_state(msg(lid, *slots[f.index(lid)], root_psi), now=0.0)
    b.on_pose(np.array([[0.0, 0.0]]), np.array([0.0]))
    out = b.step(now=0.0)
    i = f.index(6)
    expect, H, E = two_leader_by_construction(slots[f.index(2)], root_psi, slots[f.index(3)], root_psi,
                                              f.dx_a[i], f.dx_b[i], f.dy[i])
    assert np.allclose(H, E, atol=1e-12)
    assert np.allclose(out.target[0], slots[i], atol=1e-9)
    assert np.allclose(expect, slots[i], atol=1e-9)


def test_follower_without_leader_state_waits_with_zero_command():
    s, f, b = setup("v-straight", 4)
    b.on_pose(np.array([[1.0, 2.0]]), np.array([0.3]))
    out = b.step(now=0.0)
    assert out.mode[0] == Mode.WAITING and np.all(out.cmd == 0.0)


def test_newest_leader_state_wins():
    s, f, b = setup("v-straight", 2)
    b.on_leader_state(msg(1, 5.0, 0.0, 0.0, seq=7), now=0.0)
    assert not b.on_leader_state(msg(1, 99.0, 0.0, 0.0, seq=3), now=0.0)
    assert not b.on_leader_state(msg(4, 99.0, 0.0, 0.0, seq=9), now=0.0)  # not my leader
    assert b.leaders.lp[0, 0, 0] == 5.0


finite = st.floats(-500, 500, allow_nan=False)
angle = st.floats(-10, 10, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(uid=st.sampled_from([1, 2, 3, 6, 7]), px=finite, py=finite, psi=angle,
       lx=finite, ly=finite, lpsi=angle, a=st.floats(-20, 20), xi=st.floats(-1e3, 1e3))
def test_saturation_never_exceeded(uid, px, py, psi, lx, ly, lpsi, a, xi):
    s, f, b = setup("hex-straight", uid)
    for lid in f.leaders[f.index(uid)]:
        b.on_leader_state(msg(lid, lx, ly, lpsi, a=a), now=1.0)
    b.xi[:] = xi
    b.on_pose(np.array([[px, py]]), np.array([psi]))
    u = b.step(now=1.0).cmd[0]
    c = s.control
    assert c.vx_min_mps <= u[0] <= c.vx_max_mps
    assert abs(u[1]) <= c.vy_max_mps
    assert abs(u[2]) <= c.w_max_radps


def test_lyapunov_non_increasing_static_leader():
    """Eq 15-16: V = |e|^2/2 + ki |xi|^2/2 has dV/dt = -kp |e|^2 away from saturation."""
    s, f, b = setup("v-straight", 2)
    ki, dt = s.control.ki, s.dt_s
    pl, psil = np.array([0.0, 0.0]), 0.0
    target = pl + np.array([-10.0, 10.0])
    p = (target + [0.3, -0.2])[None, :]
    psi = np.array([0.05])
    V = []
    for k in range(400):
        b.on_leader_state(msg(1, *pl, psil, seq=k, t=k * dt), now=k * dt)
        b.on_pose(p, psi)
        out = b.step(now=k * dt)
        assert np.all(np.abs(out.cmd[0, :2]) < [s.control.vx_max_mps, s.control.vy_max_mps])
        e = p[0] - target
        V.append(0.5 * e @ e + 0.5 * ki * b.xi[0] @ b.xi[0])
        p, psi = integrate(p, psi, out.cmd, dt)
    V = np.array(V)
    # discrete-time PI: allow the O(dt^2) discretisation term, nothing more
    assert np.all(np.diff(V) <= 1e-3 * dt * V[:-1] + 1e-12), np.diff(V).max()
    assert V[-1] < 1e-2 * V[0]
