"""The leader-state cache of an agent batch: the newest state of each member's leader(s).

Column 0 holds leader a, column 1 leader b (b == a for one leader; the root's rows hold
themselves, always "known"). The newest state by ``seq`` wins. With delay compensation
(beyond the paper, docs/ALGORITHM.md §11) the cache also estimates each leader's velocity
and yaw rate from its last two stamped states.

Arrays are stored leader-major, ``(2, n, ...)``: the follower law reads leader a's and
leader b's rows as whole contiguous arrays; ``lp``, ``lpsi`` and ``la`` are the
``(n, 2, ...)`` views.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from swarm.core.geometry import Array, as_selector
from swarm.core.messages import StateMsg

_PI = np.array(np.pi)
_TWO_PI = np.array(2.0 * np.pi)


class LeaderCache:
    """What a batch holds of its members' leaders.

    ``leader_idx`` (n, 2): each member's leaders as formation indices; ``members``: the
    members' formation indices; ``ids``: every formation index's UAV id."""

    def __init__(self, leader_idx: np.ndarray, members: np.ndarray, is_follower: np.ndarray,
                 ids: Sequence[int]) -> None:
        n = members.size
        self.n = n
        self.leader_idx = leader_idx
        self.members = members
        self.is_follower = is_follower
        self.p = np.zeros((2, n, 2))  # m
        self.psi = np.zeros((2, n))  # rad
        self.a = np.zeros((2, n))  # A of the leader, m
        self.lp = self.p.transpose(1, 0, 2)
        self.lpsi = self.psi.T
        self.la = self.a.T
        self.t = np.full((n, 2), -np.inf)  # time stamp of the held state, s
        self.seq = np.full((n, 2), -1, dtype=np.int64)
        self.have = np.zeros((n, 2), dtype=bool)
        self.have[~is_follower] = True
        # delay compensation: leader velocity (m/s) and yaw rate (rad/s)
        self.v = np.zeros((2, n, 2))
        self.w = np.zeros((2, n))
        # (cos, sin) of the held headings when the caller supplied them (on_arrays
        # heading_trig); every other writer drops them (trig_ok). The root's rows: heading 0.
        self.trig = np.zeros((2, n, 2))
        self.trig[..., 0] = 1.0
        self.trig_ok = False
        self._index_of_id = {int(uid): i for i, uid in enumerate(ids)}
        self._index()

    def _index(self) -> None:
        """The lookups of the links (at start and after :meth:`relink`)."""
        n, is_follower, leader_idx = self.n, self.is_follower, self.leader_idx
        # formation index -> (members, columns) that follow it (grouped by a stable sort:
        # one np.nonzero per leader is quadratic in n)
        self._followers_of: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        r, c = np.nonzero(np.broadcast_to(is_follower[:, None], (n, 2)))
        g = leader_idx[r, c]
        order = np.argsort(g, kind="stable")  # keeps (member, column) order per leader
        g, r, c = g[order], r[order], c[order]
        ends = np.append(np.flatnonzero(np.diff(g)) + 1, g.size)
        start = 0
        for end in ends.tolist():
            if end > start:
                self._followers_of[int(g[start])] = (r[start:end], c[start:end])
            start = end
        self._slots: dict[int, list[tuple[int, int, int]]] = {}
        fol = np.flatnonzero(is_follower)
        self._fol = as_selector(fol, n)
        self._li_fol = leader_idx[self._fol].T  # (2, followers)

    def relink(self, leader_idx: np.ndarray, is_follower: np.ndarray) -> np.ndarray:
        """New links (re-parenting, beyond the paper: docs/ALGORITHM.md §15). A column
        whose leader changed (or a row that became or stopped being a root row) forgets
        what it held: the first state of its new leader it takes is the next one received
        (newest by ``seq`` again from -1); the other columns keep theirs. Returns the
        (n, 2) mask of the columns reset."""
        reset = (leader_idx != self.leader_idx) | (is_follower != self.is_follower)[:, None]
        self.leader_idx = leader_idx
        self.is_follower = is_follower
        r, c = np.nonzero(reset)
        self.t[r, c] = -np.inf
        self.seq[r, c] = -1
        self.have[r, c] = ~is_follower[r]
        self.v[c, r] = 0.0
        self.w[c, r] = 0.0
        self.trig_ok = False
        self._index()
        return reset

    def reset(self, rows: np.ndarray) -> None:
        """Forget what these members held (a restarted agent process)."""
        fol = rows[self.is_follower[rows]]
        self.t[fol] = -np.inf
        self.seq[fol] = -1
        self.have[fol] = False
        self.v[:, rows] = 0.0
        self.w[:, rows] = 0.0

    def age(self, now: float) -> Array:
        """Age (n, 2) of each held state at ``now``, s; a leader never heard from counts
        from the start of the run (t = 0); the root's rows 0."""
        age = np.where(self.have, now - self.t, now)
        age[~self.is_follower] = 0.0
        return age

    def on_state(self, msg: StateMsg, *, receiver: int | None = None, compensation: bool = False) -> bool:
        """A leader's state message; the newest by ``seq`` wins. True if used.

        ``receiver`` (a formation index) restricts it to that member: a message that
        crossed one faulty link reaches only the follower at its end."""
        gl = self._index_of_id.get(msg.uav)
        if gl is None or gl not in self._followers_of:
            return False
        slots = self._slots.get(gl)
        if slots is None:  # (row, column, formation index) of each follower of gl
            rows, cols = self._followers_of[gl]
            slots = [(int(r), int(c), int(self.members[r])) for r, c in zip(rows, cols, strict=True)]
            self._slots[gl] = slots
        seq, x, y, psi, t = msg.seq, msg.x_m, msg.y_m, msg.psi_rad, msg.t_s
        used = False
        lseq, lp, lpsi, lt, lhave = self.seq, self.p, self.psi, self.t, self.have
        for r, c, member in slots:  # scalar writes: a message touches one or two rows
            if (receiver is not None and member != receiver) or lseq[r, c] >= seq:
                continue
            if compensation:
                dt = t - float(lt[r, c])
                if lhave[r, c] and math.isfinite(dt) and dt > 0.0:
                    self.v[c, r, 0] = (x - float(lp[c, r, 0])) / dt
                    self.v[c, r, 1] = (y - float(lp[c, r, 1])) / dt
                    self.w[c, r] = ((psi - float(lpsi[c, r]) + math.pi) % (2.0 * math.pi)
                                    - math.pi) / dt
                else:
                    self.v[c, r] = 0.0
                    self.w[c, r] = 0.0
            lp[c, r, 0] = x
            lp[c, r, 1] = y
            lpsi[c, r] = psi
            self.a[c, r] = msg.a_m
            lt[r, c] = t
            lseq[r, c] = seq
            lhave[r, c] = True
            used = True
        if used:
            self.trig_ok = False
        return used

    def on_arrays(self, p: Array, psi: Array, a_m: Array, t_s: Array, seq: np.ndarray,
                  valid: np.ndarray | None = None, heading_trig: Array | None = None,
                  compensation: bool = False) -> None:
        """Bulk form of :meth:`on_state` over the whole formation (the in-process engine):
        arrays indexed by formation index; ``valid`` masks which were published;
        ``heading_trig`` (N, 2): cos and sin of ``psi``, as numpy computes them."""
        fol, li = self._fol, self._li_fol
        newer = self.seq[fol].T < seq[li]
        if valid is not None:
            newer &= valid[li]
        if compensation:
            rr, cc = np.nonzero((self.seq < seq[self.leader_idx]) & self.is_follower[:, None]
                                & (True if valid is None else valid[self.leader_idx]))
            g = self.leader_idx[rr, cc]
            self._estimate_rates(rr, cc, p[g], psi[g], t_s[g])
        if np.count_nonzero(newer) == newer.size:  # every follower's leaders (engine)
            # np.take gathers (N, 2) rows many times faster than p[li]
            self.p[:, fol] = np.take(p, li, axis=0)
            self.psi[:, fol] = psi[li]
            if heading_trig is not None:
                self.trig[:, fol] = np.take(heading_trig, li, axis=0)
            self.trig_ok = heading_trig is not None
            self.a[:, fol] = a_m[li]
            self.t[fol] = t_s[li].T
            self.seq[fol] = seq[li].T
            self.have[fol] = True
            return
        li = self.leader_idx
        newer = self.seq < seq[li]
        if valid is not None:
            newer &= valid[li]
        newer &= self.is_follower[:, None]
        r, c = np.nonzero(newer)
        g = li[r, c]
        self.trig_ok = False
        self.lp[r, c] = np.take(p, g, axis=0)
        self.lpsi[r, c] = psi[g]
        self.la[r, c] = a_m[g]
        self.t[r, c] = t_s[g]
        self.seq[r, c] = seq[g]
        self.have[r, c] = True

    def on_cells(self, r: np.ndarray, c: np.ndarray, p: Array, psi: Array, a_m: Array, t_s: Array,
                 seq: np.ndarray, *, compensation: bool = False) -> None:
        """Bulk form of :meth:`on_state` on cells (row ``r``, column ``c``), at most one
        state each (positions ``p`` (k, 2), ...): a cell takes its state if it is newer than
        the one it holds (a batch of runs, :mod:`swarm.engines.multirun`)."""
        newer = self.seq[r, c] < seq
        if not newer.any():
            return
        r, c, p, psi, a_m, t_s, seq = r[newer], c[newer], p[newer], psi[newer], a_m[newer], t_s[newer], seq[newer]
        if compensation:
            self._estimate_rates(r, c, p, psi, t_s)
        self.lp[r, c] = p
        self.lpsi[r, c] = psi
        self.la[r, c] = a_m
        self.t[r, c] = t_s
        self.seq[r, c] = seq
        self.have[r, c] = True
        self.trig_ok = False

    def _estimate_rates(self, r: np.ndarray, c: np.ndarray, p: Array, psi: Array,
                        t: Array) -> None:
        """Leader velocity (m/s) and yaw rate (rad/s) from the held and the new state."""
        dt = t - self.t[r, c]
        ok = np.isfinite(dt) & (dt > 0.0) & self.have[r, c]
        dts = np.where(ok, dt, 1.0)
        self.v[c, r] = np.where(ok[:, None], (p - self.lp[r, c]) / dts[:, None], 0.0)
        self.w[c, r] = np.where(ok, _wrap(psi - self.lpsi[r, c]) / dts, 0.0)

    def predicted(self, now: float, max_s: float) -> tuple[Array, Array]:
        """Delay compensation: each held state extrapolated by its age (at most ``max_s``),
        positions (2, n, 2) and headings (2, n)."""
        age = np.clip(np.where(self.have, now - self.t, 0.0), 0.0, max_s).T
        return self.p + self.v * age[..., None], self.psi + self.w * age


def _wrap(a: Array) -> Array:
    return (a + _PI) % _TWO_PI - _PI

