"""The sans-I/O agent: formation tracking, collision avoidance and maintenance.

:class:`AgentBatch` holds n UAVs of one formation (one UAV is a batch of one).
It never touches a clock, a socket or a file: time comes in as ``now``, data
through ``on_*`` methods, and :meth:`AgentBatch.step` returns the commands and
the state to publish. The in-process engine runs one batch of all UAVs; each
agent process of the runtime wraps a batch of one, unchanged.

Per tick, for follower i with leaders a, b (b == a for one leader):
- virtual leaders and target (Section 3, Eq 10; Section 3, Figure 8);
- mode machine (Eq 18-21) on the sensed obstacles in the reference frame
  (:mod:`swarm.core.agent.avoidance`);
- saturated PI on the body-frame error and the heading law (Eq 12-17).
What it holds of its leaders is :mod:`swarm.core.agent.leaders`'s.

Performance notes (a tick of a small batch costs numpy call overhead, not
arithmetic): every per-member quantity is computed by elementwise numpy
operations only, so a member's result does not depend on the batch size or on
which other members share the batch (the runtime steps batches of one, the
engine one batch of all, and both must agree to the last bit). Constants are
gathered once per batch (:class:`_Consts`), arrays are whole and contiguous
(the follower law runs on every row), x and y share one call where they can,
and the obstacle code runs only on ticks where a member senses an obstacle.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from swarm.core.agent.avoidance import Avoidance
from swarm.core.agent.leaders import LeaderCache
from swarm.core.agent.safety import Neighbors, SafetyFilter, SafetyParams
from swarm.core.config import AvoidanceConfig, ControlConfig, Scenario
from swarm.core.enums import Mode
from swarm.core.faults_config import FaultsConfig
from swarm.core.formation import Formation, Links
from swarm.core.geometry import Array, as_selector
from swarm.core.messages import StateMsg
from swarm.core.obstacles import ObstacleSet
from swarm.core.trajectory import Reference, Trajectory, from_config

# 0-d arrays: numpy combines them with arrays faster than Python floats
_PI = np.array(np.pi)
_TWO_PI = np.array(2.0 * np.pi)
_ZERO = np.array(0.0)
_HALF = np.array(0.5)
_FLOOR = np.array(0.1)  # |cos| floor of the line intersections (Eq 10)
_TRACKING = np.array(int(Mode.TRACKING))
_MAINTENANCE = np.array(int(Mode.MAINTENANCE))
_AVOIDANCE = np.array(int(Mode.AVOIDANCE))


@dataclass(frozen=True)
class AgentParams:
    """What an agent batch needs of a scenario (:meth:`for_scenario`)."""

    control: ControlConfig
    avoidance: AvoidanceConfig
    dt_s: float
    cruise_speed_mps: float  # sets the look-ahead window (Section 4.2)
    compensation: bool = False  # predict leaders' present state from stamped messages
    compensation_max_s: float = 1.0  # longest extrapolation of a leader state, s
    stale_after_s: float = math.inf  # a leader state older than this marks the link stale
    safety: SafetyParams | None = None  # the safety filter (beyond the paper); None: off

    @classmethod
    def for_scenario(cls, s: Scenario, *, track_staleness: bool = False,
                     dt_s: float | None = None) -> AgentParams:
        """The agent's parameters of scenario ``s``: leader-state ages are tracked when it
        has a ``[faults]`` table (or with ``track_staleness``, for the realtime runtime), at
        its stale limit; ``dt_s`` is the controller's period (default the scenario's step)."""
        fc = s.faults
        if fc is not None:
            stale = fc.stale_after_s
        elif track_staleness:
            stale = FaultsConfig.stale_after_s
        else:
            stale = math.inf
        return cls(s.control, s.avoidance, s.dt_s if dt_s is None else dt_s, s.leader.speed_mps,
                   compensation=bool(fc is not None and fc.compensation),
                   compensation_max_s=fc.compensation_max_s if fc is not None else 1.0,
                   stale_after_s=stale,
                   safety=SafetyParams.for_scenario(s) if s.safety.enabled else None)


@dataclass
class StepOutput:
    """What one tick of a batch produces; arrays over the batch's members."""

    cmd: Array  # (n, 3) saturated (vx, vy, w), body frame
    mode: np.ndarray  # (n,) int Mode
    a_m: Array  # (n,) absolute lateral displacement A
    target: Array  # (n, 2) p* the member steers to, m
    dy_cmd: Array  # (n,) commanded lateral offset, m
    age_s: Array | None = None  # (n,) age of the oldest leader state used, s (0: root)
    stale: np.ndarray | None = None  # (n, 2) leader column older than stale_after_s
    safety: np.ndarray | None = None  # (n,) int8 what the safety filter did (None: off)


# ---------------------------------------------------------------- per-batch constants
@dataclass(frozen=True)
class _Consts:
    """Scalar parameters as 0-d arrays, and per-member constants, gathered once."""

    neg_kp: Array
    ki: Array
    kpsi: Array
    dt: Array
    step: Array  # slew limit per tick (Eq 19-20)
    neg_step: Array
    w_max: Array
    neg_w_max: Array
    d_safe: Array
    hysteresis: Array
    eps_maint: Array
    lam2: Array  # (n, 2) lam for x and y
    dx2: Array  # (2, n, 2) dx_a, dx_b (leader column first) for x and y
    side_nz: np.ndarray
    u_lo: Array  # (n, 2) saturation of (vx, vy) (Eq 12)
    u_hi: Array

    @staticmethod
    def of(b: AgentBatch) -> _Consts:
        p = b.params
        n = b.n
        dx = np.stack([b.dx_a, b.dx_b])
        rows = b.row_params
        col = b.per_row  # a 0-d array, or one value per member (of a batch of runs)
        if rows is None:
            cc = p.control
            u_lo = np.tile([cc.vx_min_mps, -cc.vy_max_mps], (n, 1))
            u_hi = np.tile([cc.vx_max_mps, cc.vy_max_mps], (n, 1))
        else:
            u_lo = np.array([[q.control.vx_min_mps, -q.control.vy_max_mps] for q in rows])
            u_hi = np.array([[q.control.vx_max_mps, q.control.vy_max_mps] for q in rows])
        return _Consts(
            neg_kp=col(lambda q: -q.control.kp, True), ki=col(lambda q: q.control.ki, True),
            kpsi=col(lambda q: q.control.kpsi), dt=np.array(float(p.dt_s)),
            step=col(lambda q: q.avoidance.v_shift_mps * q.dt_s),
            neg_step=col(lambda q: -(q.avoidance.v_shift_mps * q.dt_s)),
            w_max=col(lambda q: q.control.w_max_radps), neg_w_max=col(lambda q: -q.control.w_max_radps),
            d_safe=col(lambda q: q.avoidance.d_safe_m), hysteresis=col(lambda q: q.avoidance.hysteresis_m),
            eps_maint=col(lambda q: q.avoidance.maintenance_eps_m),
            lam2=np.repeat(b.lam[:, None], 2, 1), dx2=np.repeat(dx[:, :, None], 2, 2),
            side_nz=b.side != 0, u_lo=u_lo, u_hi=u_hi)


class AgentBatch:
    """n UAVs of ``formation`` (``members`` are formation indices).

    A tick computes the follower law on every row at once, the root's rows included
    (their results are discarded and the root law overwrites them): the rows are
    then whole contiguous arrays, which numpy handles fastest.
    """

    def __init__(self, formation: Formation, members: Sequence[int], params: AgentParams,
                 trajectory: Trajectory | None, *, roots: Sequence[int] | None = None,
                 root_paths: Sequence[Trajectory] | None = None,
                 row_params: Sequence[AgentParams] | None = None) -> None:
        f = formation
        # a batch of runs (swarm.engines.multirun): each member's own parameters, whose
        # numbers may differ (the switches, the step and the safety filter may not)
        self.row_params = list(row_params) if row_params is not None else None
        if self.row_params is not None and len(self.row_params) != len(members):
            raise ValueError("row_params needs one AgentParams per member")
        self.formation = f
        self.members = np.asarray(members, dtype=int)
        self.params = params
        self.trajectory = trajectory
        m = self.members
        n = m.size
        self.n = n
        self.ids = np.asarray(f.ids)[m]
        # ``roots``: the formation indices that fly the trajectory (default the formation's
        # root; several for a batch of runs, :mod:`swarm.engines.multirun`)
        self.is_root = m == f.root if roots is None else np.isin(m, np.asarray(roots, dtype=int))
        self.is_follower = ~self.is_root
        if self.is_root.any() and trajectory is None:
            raise ValueError("the root leader needs a trajectory")
        # a batch of runs: the trajectory each root row flies (default ``trajectory``)
        self._paths: dict[int, Trajectory] = {}
        if root_paths is not None:
            if roots is None or len(root_paths) != len(roots):
                raise ValueError("root_paths needs one trajectory per root")
            pos = {int(g): i for i, g in enumerate(m.tolist())}
            self._paths = {pos[int(g)]: tr for g, tr in zip(roots, root_paths, strict=True)}
        self.leader_idx = f.leader_idx[m]  # (n, 2) formation indices
        self.lam = f.lam[m]
        self.dx_a, self.dx_b, self.dy_nom = f.dx_a[m], f.dx_b[m], f.dy[m]
        self.ref_dx = f.ref_dx[m]
        self.side = np.sign(self.dy_nom)
        # own state
        self.p = np.zeros((n, 2))
        self.psi = np.zeros(n)
        self._own_trig: Array | None = None  # (cos, sin) of psi, when the caller has them
        self.leaders = LeaderCache(self.leader_idx, m, self.is_follower, f.ids)
        # Section 4.2's window; the largest d_safe and hysteresis bound the scalar path's pruning
        self.avoidance = Avoidance(self.side, *self._window(),
                                   float(np.max(self.per_row(lambda q: q.avoidance.d_safe_m))),
                                   float(np.max(self.per_row(lambda q: q.avoidance.hysteresis_m))))
        self._stale_after = self.per_row(lambda q: q.stale_after_s, True)
        self._comp_max = self.per_row(lambda q: q.compensation_max_s, True)
        # controller and mode state
        self.xi = np.zeros((n, 2))
        self.dy_cmd = self.dy_nom.copy()
        self.avoiding = np.zeros(n, dtype=bool)
        self.mode = np.where(self.is_root, int(Mode.LEADER), int(Mode.WAITING))
        self.a_m = np.zeros(n)
        self.safety = SafetyFilter(n, params.safety) if params.safety is not None else None
        self.neighbors = Neighbors.empty()
        # root rows that are not the formation's root (an acting root, after re-parenting):
        # row -> its slot relative to the root's, m (docs/ALGORITHM.md §15)
        self._root_shift: dict[int, tuple[float, float]] = {}
        self._derive()

    def _derive(self) -> None:
        """What follows from the links: constants, root rows, the fast paths."""
        n = self.n
        self._k = _Consts.of(self)
        self._roots = [int(i) for i in np.flatnonzero(self.is_root)]
        # the root rows by the trajectory they fly (one group unless a batch of runs
        # flies several leader paths)
        groups: dict[int, tuple[Trajectory, list[int]]] = {}
        for i in self._roots:
            tr = self._paths.get(i, self.trajectory)
            if tr is not None:
                groups.setdefault(id(tr), (tr, []))[1].append(i)
        self._root_groups = [(tr, np.array(rows, dtype=np.int64)) for tr, rows in groups.values()]
        self._fol = as_selector(np.flatnonzero(self.is_follower), n)
        self._n_fol = int(np.count_nonzero(self.is_follower))
        # every row follows one leader (the root's rows: itself): see _reference
        self._one_leader = bool(np.all(self.leader_idx[:, 0] == self.leader_idx[:, 1])
                                and np.all(self.lam == 0.0))

    @classmethod
    def for_scenario(cls, s: Scenario, f: Formation, members: Sequence[int] | np.ndarray, *,
                     track_staleness: bool = False, dt_s: float | None = None) -> AgentBatch:
        """A batch of ``members`` of formation ``f`` flying scenario ``s``
        (:meth:`AgentParams.for_scenario`)."""
        return cls(f, members, AgentParams.for_scenario(s, track_staleness=track_staleness, dt_s=dt_s),
                   from_config(s.leader))

    def set_links(self, links: Links) -> np.ndarray:
        """Fly ``links`` (re-parenting, beyond the paper: docs/ALGORITHM.md §15); the rows
        whose links changed. ONE method for every engine: the in-process engine calls it
        on its batch of all UAVs, each runtime agent on its batch of one.

        A changed row takes its new leaders' indices and offsets (recomposed from the
        slots, so its nominal slot is unchanged), keeps its integral and its lateral
        displacement ``dy_cmd - dy_nom`` (so its target does not jump), and forgets the
        states of the leaders it no longer has (:meth:`LeaderCache.relink`: it waits for
        each new leader's next state). A row whose ``leader_idx`` is itself is a root
        row: it flies the reference trajectory shifted by its slot (the takeover)."""
        m = self.members
        li = links.leader_idx[m]
        lam, dx_a, dx_b, dy = links.lam[m], links.dx_a[m], links.dx_b[m], links.dy[m]
        rows = np.flatnonzero((li != self.leader_idx).any(axis=1) | (lam != self.lam)
                              | (dx_a != self.dx_a) | (dx_b != self.dx_b) | (dy != self.dy_nom))
        if not rows.size:
            return rows
        self.dy_cmd[rows] += dy[rows] - self.dy_nom[rows]
        self.leader_idx = li.copy()
        self.lam, self.dx_a, self.dx_b, self.dy_nom = lam.copy(), dx_a.copy(), dx_b.copy(), dy.copy()
        self.ref_dx = 0.5 * (self.dx_a + self.dx_b)
        self.side = np.sign(self.dy_nom)
        self.is_root = li[:, 0] == m
        self.is_follower = ~self.is_root
        if self.is_root.any() and self.trajectory is None:
            raise ValueError("an acting root needs the trajectory")
        rel = self.formation.rel_slots
        self._root_shift = {int(r): (float(rel[m[r], 0]), float(rel[m[r], 1]))
                            for r in np.flatnonzero(self.is_root) if m[r] != self.formation.root}
        self.leaders.relink(self.leader_idx, self.is_follower)
        self.avoidance.set_window(self.side, *self._window())
        self._derive()
        return rows

    def per_row(self, get: Callable[[AgentParams], float], column: bool = False) -> Array:
        """A parameter as a 0-d array, or, in a batch of runs whose members' values differ,
        one per member ((n,), or (n, 1) with ``column``: to multiply (n, 2) arrays)."""
        rows = self.row_params
        if rows is None:
            return np.array(float(get(self.params)))
        v = [float(get(q)) for q in rows]
        if all(x == v[0] for x in v):
            return np.array(v[0])
        a = np.array(v)
        return a[:, None] if column else a

    def _window(self) -> tuple[Array, Array]:
        """Each member's longitudinal window [xl, xh] in its reference frame (Section 4.2)."""
        behind = self.per_row(lambda q: q.avoidance.look_behind_m)
        ahead = self.per_row(lambda q: q.avoidance.look_ahead_s * q.cruise_speed_mps)
        return self.ref_dx - behind, self.ref_dx + ahead

    def reset(self, rows: Sequence[int]) -> None:
        """Forget everything of these members (a restarted agent process)."""
        r = np.asarray(rows, dtype=int)
        self.xi[r] = 0.0
        self.dy_cmd[r] = self.dy_nom[r]
        self.avoiding[r] = False
        self.leaders.reset(r)

    # ------------------------------------------------------------ inputs
    def on_pose(self, p: Array, psi: Array, heading_trig: Array | None = None) -> None:
        """Own true state of every member (from the world), (n, 2) and (n,).

        ``heading_trig`` (n, 2): cos and sin of ``psi`` if the caller has them (numpy's,
        as the batch would compute them), to save computing them again."""
        self.p[:] = p
        self.psi[:] = psi
        self._own_trig = heading_trig

    def on_obstacles(self, obstacles: ObstacleSet, sensed: np.ndarray | None = None) -> None:
        """Obstacles and which members sense each (n, M); None: every member senses all."""
        self.avoidance.on_obstacles(obstacles, sensed)

    def on_neighbors(self, nb: Neighbors) -> None:
        """The other UAVs the members sense (position and velocity, from the world): what
        the safety filter keeps its distance from."""
        self.neighbors = nb

    def on_leader_state(self, msg: StateMsg, *, now: float, receiver: int | None = None) -> bool:
        """A leader's state message; the newest by ``seq`` wins. Returns True if used.

        ``receiver`` (a formation index) restricts it to that member: a message
        that crossed one faulty link reaches only the follower at its end."""
        return self.leaders.on_state(msg, receiver=receiver, compensation=self.params.compensation)

    def on_leader_arrays(self, p: Array, psi: Array, a_m: Array, t_s: Array, seq: np.ndarray,
                         valid: np.ndarray | None = None,
                         heading_trig: Array | None = None) -> None:
        """Bulk form of :meth:`on_leader_state` over the whole formation (engine path):
        arrays indexed by formation index; ``valid`` masks which were published;
        ``heading_trig`` (N, 2): cos and sin of ``psi``, as for :meth:`on_pose`."""
        self.leaders.on_arrays(p, psi, a_m, t_s, seq, valid, heading_trig,
                               compensation=self.params.compensation)

    # ------------------------------------------------------------ step
    def step(self, *, now: float) -> StepOutput:
        """One control tick at simulated time ``now`` (s)."""
        n = self.n
        P = self.params
        ld = self.leaders
        age_s = stale = None
        if P.stale_after_s != math.inf or P.compensation:
            age2 = ld.age(now)
            age_s = age2.max(axis=1)
            stale = age2 > self._stale_after
        pred = None
        if P.compensation and self._n_fol:
            # extrapolate each held leader state by its age (beyond the paper)
            pred = ld.predicted(now, self._comp_max)
        if self._n_fol and np.count_nonzero(ld.have) == 2 * n:  # all have their leaders
            target, u, mode, a_m = self._step_followers(pred)
        elif not np.count_nonzero(ld.have[self._fol].all(axis=1)):  # none has: all wait
            target, u = self.p.copy(), np.zeros((n, 3))
            mode, a_m = np.full(n, int(Mode.WAITING)), np.zeros(n)
        else:  # some followers wait: step all, then restore those
            waiting = self.is_follower & ~ld.have.all(axis=1)
            kept = self.xi[waiting], self.dy_cmd[waiting], self.avoiding[waiting]
            target, u, mode, a_m = self._step_followers(pred)
            self.xi[waiting], self.dy_cmd[waiting], self.avoiding[waiting] = kept
            target[waiting] = self.p[waiting]
            u[waiting] = 0.0
            mode[waiting] = int(Mode.WAITING)
            a_m[waiting] = 0.0
        if len(self._roots) > 1 and not self._root_shift:  # a batch of runs: R roots at once
            for tr, rr in self._root_groups:
                self.xi[rr] = 0.0
                self.dy_cmd[rr] = self.dy_nom[rr]
                self.avoiding[rr] = False
                mode[rr] = int(Mode.LEADER)
                a_m[rr] = 0.0
                self._step_roots(rr, target, u, tr.reference(now))
        elif self._roots:
            assert self.trajectory is not None
            ref = self.trajectory.reference(now)
            for i in self._roots:  # the follower law ran on the root's rows too: undo it
                self.xi[i] = 0.0
                self.dy_cmd[i] = self.dy_nom[i]
                self.avoiding[i] = False
                mode[i] = int(Mode.LEADER)
                a_m[i] = 0.0
                self._step_root(i, target, u, ref)
        self.mode = mode
        self.a_m = a_m
        safety = None
        if self.safety is not None:  # beyond the paper: the CBF-QP filter on (vx, vy)
            av = self.avoidance
            safety = self.safety.apply(self.p, self.psi, u, self.neighbors, av.obstacles, av.sensed,
                                       self._own_trig)
        return StepOutput(u, mode, a_m, target, self.dy_cmd.copy(), age_s, stale, safety)

    def _step_root(self, i: int, target: Array, u: Array, r: Reference) -> None:
        """The root tracks its reference trajectory ``r`` at this tick (scalar arithmetic:
        one UAV; several roots of a batch of runs share ``r``)."""
        cc = self.params.control
        rpx, rpy = r.p.tolist()
        rvx, rvy = r.v.tolist()
        shift = self._root_shift.get(i)
        if shift is not None:  # an acting root: the trajectory moved to its slot (§15)
            cr, sr = math.cos(r.psi), math.sin(r.psi)
            ox, oy = cr * shift[0] - sr * shift[1], sr * shift[0] + cr * shift[1]
            rpx, rpy = rpx + ox, rpy + oy
            rvx, rvy = rvx - r.w * oy, rvy + r.w * ox  # v + w x (R s)
        psi = float(self.psi[i])
        c, s = math.cos(psi), math.sin(psi)
        px, py = self.p[i].tolist()
        ex, ey = px - rpx, py - rpy
        ebx, eby = c * ex + s * ey, -s * ex + c * ey
        vfx, vfy = c * rvx + s * rvy, -s * rvx + c * rvy
        w = r.w + cc.kpsi * ((r.psi - psi + math.pi) % (2.0 * math.pi) - math.pi)
        u[i] = (_clip(vfx - cc.kp * ebx, cc.vx_min_mps, cc.vx_max_mps),
                _clip(vfy - cc.kp * eby, -cc.vy_max_mps, cc.vy_max_mps),
                _clip(w, -cc.w_max_radps, cc.w_max_radps))
        target[i] = (rpx, rpy)

    def _step_roots(self, rows: np.ndarray, target: Array, u: Array, r: Reference) -> None:
        """:meth:`_step_root` on several root rows at once (none shifted), with its very
        operations, in its order, elementwise: the same bits (tests/test_multirun.py)."""
        rp = self.row_params
        if rp is None:
            cc = self.params.control
            kp, kpsi, w_max = cc.kp, cc.kpsi, cc.w_max_radps
            vx_lo, vx_hi, vy_max = cc.vx_min_mps, cc.vx_max_mps, cc.vy_max_mps
        else:  # each root's own gains and limits
            c_ = [rp[i].control for i in rows.tolist()]
            kp, kpsi, w_max = (np.array([c.kp for c in c_]), np.array([c.kpsi for c in c_]),
                               np.array([c.w_max_radps for c in c_]))
            vx_lo, vx_hi, vy_max = (np.array([c.vx_min_mps for c in c_]), np.array([c.vx_max_mps for c in c_]),
                                    np.array([c.vy_max_mps for c in c_]))
        rpx, rpy = r.p.tolist()
        rvx, rvy = r.v.tolist()
        psi = self.psi[rows]
        ang = psi.tolist()
        c = np.array([math.cos(v) for v in ang])  # math's, as the scalar law's
        s = np.array([math.sin(v) for v in ang])
        ex, ey = self.p[rows, 0] - rpx, self.p[rows, 1] - rpy
        ebx, eby = c * ex + s * ey, -s * ex + c * ey
        vfx, vfy = c * rvx + s * rvy, -s * rvx + c * rvy
        w = r.w + kpsi * ((r.psi - psi + math.pi) % (2.0 * math.pi) - math.pi)
        u[rows, 0] = _clip_v(vfx - kp * ebx, vx_lo, vx_hi)
        u[rows, 1] = _clip_v(vfy - kp * eby, -vy_max, vy_max)
        u[rows, 2] = _clip_v(w, -w_max, w_max)
        target[rows] = (rpx, rpy)

    def _reference(self, pred: tuple[Array, Array] | None = None
                   ) -> tuple[Array, Array, Array, Array, Array, Array]:
        """Section 4 and Eq 10 on every row: the lateral virtual leader B (n, 2), the
        reference heading psi_bar and its unit vector (n, 2), the own heading's unit
        vector (n, 2), the longitudinal offset x_ref along psi_bar (n,) and A_lead (n,)."""
        ld = self.leaders
        lp, la = ld.p, ld.a  # (2, n, 2), (2, n): leader a, leader b
        lpsi = ld.psi
        if pred is not None:  # delay compensation: the predicted present leader states
            lp, lpsi = pred
        # unit vectors (cos, sin) of the headings supplied by the caller, if they were
        h_lead = ld.trig if ld.trig_ok and pred is None else None
        h_own = self._own_trig
        if self._one_leader:
            # b == a and lam == 0 on every row: B = p_a, psi_bar = psi_a and H == E
            # (the general formulas give these very values), so half the work
            if h_lead is None or h_own is None:
                ang = np.empty((2, self.n))  # headings of leader a and own
                ang[0] = lpsi[0]
                ang[1] = self.psi
                h = np.empty((2, self.n, 2))  # unit vectors (cos, sin) of each heading
                np.cos(ang, out=h[..., 0])
                np.sin(ang, out=h[..., 1])
                h_a, h_own = h
            else:
                h_a = h_lead[0]
            B = lp[0]
            q = lp[0] + self._k.dx2[0] * h_a - B  # Eq 10: q_a - B
            cosd = h_a * h_a
            hq = q * h_a
            x_ref = (hq[:, 0] + hq[:, 1]) / _away_from_zero(cosd[:, 0] + cosd[:, 1])
            return B, lpsi[0], h_a, h_own, x_ref, la[0]
        # Section 4: lateral virtual leader B and reference heading psi_bar
        B = lp[0] + self._k.lam2 * (lp[1] - lp[0])
        ang = np.empty((4, self.n))  # headings of leader a, leader b, psi_bar, own
        ang[:2] = lpsi
        ang[3] = self.psi
        psi_bar = ang[2]
        np.add(ang[0], self.lam * _wrap(ang[1] - ang[0]), out=psi_bar)
        h = np.empty((4, self.n, 2))  # unit vectors (cos, sin) of each heading
        if h_lead is None or h_own is None:
            np.cos(ang, out=h[..., 0])
            np.sin(ang, out=h[..., 1])
        else:
            h[:2] = h_lead
            h[3] = h_own
            np.cos(psi_bar, out=h[2, :, 0])
            np.sin(psi_bar, out=h[2, :, 1])
        h_ab, h_bar, h_own = h[:2], h[2], h[3]
        # Eq 10: longitudinal virtual leaders q_a, q_b on the leaders' axes; the lines
        # through them perpendicular to the leaders' headings cut B's line at H, E
        q = lp + self._k.dx2 * h_ab
        q -= B  # q_a - B, q_b - B
        cosd = h_ab * h_bar
        d = _away_from_zero(cosd[..., 0] + cosd[..., 1])  # u_bar . u_a, u_bar . u_b
        qh = q * h_ab
        t_he = (qh[..., 0] + qh[..., 1]) / d
        x_ref = _HALF * (t_he[0] + t_he[1])
        # Section 4.3: leader's absolute lateral displacement
        a_lead = la[0] + self.lam * (la[1] - la[0])
        return B, psi_bar, h_bar, h_own, x_ref, a_lead

    def _step_followers(self, pred: tuple[Array, Array] | None = None
                        ) -> tuple[Array, Array, np.ndarray, Array]:
        """The follower law on every row: (target, cmd, mode, A) and the state updated."""
        ac, cc, K = self.params.avoidance, self.params.control, self._k
        n = self.n
        B, psi_bar, h_bar, h_own, x_ref, a_lead = self._reference(pred)
        cu, su = h_bar[:, 0], h_bar[:, 1]
        # Section 4.3: maintenance target
        dy_base = self.dy_nom - a_lead if ac.maintenance else self.dy_nom  # Eq 21
        # Eq 18: switch to avoidance if the slot comes within d_safe of an obstacle
        y_abs = self.avoidance.y_obs(B, cu, su, dy_base, self.avoiding)
        if y_abs is None:  # nothing sensed: no member avoids
            avoid = None
            d1 = dy_base
            self.avoiding[:] = False
        else:
            margin = y_abs - K.d_safe
            ady = np.abs(dy_base)
            # keep avoiding until clear by the hysteresis margin
            avoid = (ady > margin - K.hysteresis * self.avoiding) & K.side_nz
            self.avoiding[:] = avoid
            # Eq 19: new lateral distance, never across the leader's line
            d_avoid = self.side * np.minimum(np.maximum(margin, _ZERO), ady)
            d1 = np.where(avoid, d_avoid, dy_base)
            if not np.count_nonzero(avoid):
                avoid = None
        # Eq 19-20 as a slew limit on the lateral offset
        dyc = self.dy_cmd
        dyc += np.minimum(np.maximum(d1 - dyc, K.neg_step), K.step)
        a_m = a_lead + (dyc - self.dy_nom)  # Section 4.3: A_i = A_lead + (dy_cmd - dy_nom)
        if ac.maintenance:
            mode = np.where(np.abs(a_lead) > K.eps_maint, _MAINTENANCE, _TRACKING)
        else:
            mode = np.full(n, int(Mode.TRACKING))
        if avoid is not None:
            mode[avoid] = int(Mode.AVOIDANCE)
        target = B + x_ref[:, None] * h_bar  # p* = B + R(psi_bar) [x_ref, dy_cmd]
        dyu = dyc[:, None] * h_bar
        target[:, 0] -= dyu[:, 1]
        target[:, 1] += dyu[:, 0]
        # Eq 13-14: saturated PI on the body-frame error, integral with anti-windup
        e = self.p - target
        ec = e * h_own  # (c ex, s ey)
        es = e * h_own[:, ::-1]  # (s ex, c ey)
        eb = np.empty((n, 2))
        np.add(ec[:, 0], ec[:, 1], out=eb[:, 0])  # c ex + s ey
        np.subtract(es[:, 1], es[:, 0], out=eb[:, 1])  # -s ex + c ey
        xi = self.xi
        upi = K.neg_kp * eb - K.ki * xi
        u = np.empty((n, 3))
        sat = u[:, :2]
        np.minimum(np.maximum(upi, K.u_lo), K.u_hi, out=sat)
        if cc.anti_windup:
            np.add(xi, eb * K.dt, out=xi, where=sat == upi)
        else:
            xi += eb * K.dt
        # Eq 17: heading towards the reference heading; held in avoidance (Section 4.2)
        w = K.kpsi * _wrap(psi_bar - self.psi)
        if avoid is not None and not ac.heading_in_avoidance:
            w[avoid] = 0.0
        np.minimum(np.maximum(w, K.neg_w_max), K.w_max, out=u[:, 2])
        return target, u, mode, a_m


def _wrap(a: Array) -> Array:
    return (a + _PI) % _TWO_PI - _PI


def _away_from_zero(d: Array) -> Array:
    """``d`` with |d| raised to at least 0.1, sign kept (d is never -0.0 here: a sum
    of two products of cosines and of sines whose first product cannot be zero)."""
    return np.copysign(np.maximum(np.abs(d), _FLOOR), d)


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _clip_v(v: Array, lo: float | Array, hi: float | Array) -> Array:
    """:func:`_clip` elementwise (NaN and signed zeros as it treats them)."""
    return np.where(v < lo, lo, np.where(v > hi, hi, v))
