"""The fault layer over many links at once: every link of a batch of runs, one tick a call.

:class:`LinkArrays` is :class:`faults.layer.FaultLayer` vectorized over links (the
links of R runs of a formation, each run with its own ``[faults]`` table and seed): it
takes the same per-link streams (``default_rng([seed, sender, receiver, 0xFA17])``,
the Gilbert-Elliott start state first, then blocks of 256 messages: 9 uniforms, then 3
normals), maps them through the same models with the same float operations, and so
gives every message the fate :meth:`FaultLayer.transmit` gives it, to the last bit
(tests/test_multirun.py checks whole runs against the per-message layer).

What it does not vectorize, it refuses (:func:`unsupported`): payload corruption (its
bytes go through the codec); runs that use it are stepped one at a time by the
per-message layer. Head-of-line stalls take the in-order link's third stream as the
per-message layer does (three uniforms a message, 256 messages at a time). Normal and
pareto jitter are vectorized over links but drawn per message through
:func:`faults.models.delay_ms` itself (a Python float inverse CDF that numpy does not
reproduce bit for bit).

Timing is :class:`swarm.engines.bus.FaultBus`'s: a copy due at ``deliver_at`` is
handed over at the first tick k with ``deliver_at <= k dt - dt + 1e-9``; copies of one
link due at the same tick are handed over in the order the delay queue pops them
(``deliver_at``, then the order they were sent).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from faults.layer import (
    _BLOCK,
    _N_U,
    _U_DELAY,
    _U_DUP,
    _U_GE,
    _U_LOSS,
    _U_REORDER,
    DUE_EPS_S,
    FaultLayer,
    _Link,
)
from faults.models import delay_ms, hol_stall_ms, perturbed, uniform_jitter_ms
from swarm.core.faults_config import LINK_COUNTERS, FaultsConfig

_C = {name: i for i, name in enumerate(LINK_COUNTERS)}
_CONST, _UNIFORM, _PER_MESSAGE = 0, 1, 2  # how a link's delay is drawn


def unsupported(cfg: FaultsConfig | None) -> str | None:
    """Why runs with ``cfg`` cannot be stepped by :class:`LinkArrays` (None: they can)."""
    if cfg is None:
        return None
    if cfg.processes:
        return "[[faults.process]] (kills and restarts)"
    if cfg.link.corrupt > 0.0 or any(float(o.values.get("corrupt", 0.0)) > 0.0 for o in cfg.links):
        return "payload corruption (faults.corrupt: the flipped bytes go through the codec)"
    return None


@dataclass
class Copies:
    """Copies of state messages in flight, one entry per copy (arrays of equal length)."""

    link: np.ndarray  # int: index of the link in :class:`LinkArrays`
    due: np.ndarray  # int: the tick it is handed over at
    at: np.ndarray  # float: deliver_at, s
    order: np.ndarray  # int: 2 * tick sent + copy number (the queue's push order per link)
    seq: np.ndarray
    t_s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    a_m: np.ndarray

    FIELDS = ("link", "due", "at", "order", "seq", "t_s", "x", "y", "psi", "a_m")

    def take(self, sel: np.ndarray | slice) -> Copies:
        return Copies(*(getattr(self, k)[sel] for k in self.FIELDS))

    @staticmethod
    def concat(parts: Sequence[Copies]) -> Copies:
        if len(parts) == 1:
            return parts[0]
        return Copies(*(np.concatenate([getattr(c, k) for c in parts]) for k in Copies.FIELDS))


class LinkArrays:
    """L directed links, each of its own run: ``layers[r]`` is run r's
    :class:`FaultLayer` and ``links`` lists ``(run, sender id, receiver id)``, in the
    order the per-message layer is served (a run's links in formation order)."""

    def __init__(self, layers: Sequence[FaultLayer], links: Sequence[tuple[int, int, int]], dt_s: float) -> None:
        self.dt = float(dt_s)
        objs: list[_Link] = [layers[r]._link(s, d) for r, s, d in links]
        self.objs = objs
        L = len(objs)
        self.L = L
        ps = [o.params for o in objs]
        for p in ps:
            if p.corrupt > 0.0:
                raise ValueError("LinkArrays: payload corruption is not vectorized")
        self.counts = np.zeros((L, len(LINK_COUNTERS)), dtype=np.int64)
        clean = np.array([p.clean for p in ps], dtype=bool)
        self.clean = np.flatnonzero(clean)
        nc = np.flatnonzero(~clean)
        self.nc = nc
        q = [ps[i] for i in nc.tolist()]
        self._q = q

        def col(name: str) -> np.ndarray:
            return np.array([float(getattr(p, name)) for p in q])
        self.loss = col("loss")
        self.dup = col("duplicate")
        self.reorder = col("reorder")
        self.reorder_ms = col("reorder_ms")
        self.delay = col("delay_ms")
        self.jitter_ms = col("jitter_ms")
        self.noise = col("noise_pos_m")
        self.noise_psi = col("noise_psi_rad")
        self.bx = np.array([p.bias_pos_m[0] for p in q])
        self.by = np.array([p.bias_pos_m[1] for p in q])
        # perturb_state leaves a message alone when every error is zero
        self.perturbs = (self.noise != 0.0) | (self.noise_psi != 0.0) | (self.bx != 0.0) | (self.by != 0.0)
        self.any_perturb = bool(self.perturbs.any())
        kind = [(_CONST if p.jitter_ms == 0.0 else _UNIFORM if p.jitter == "uniform" else _PER_MESSAGE) for p in q]
        self.kind = np.array(kind, dtype=np.int8)
        self.uni = self.kind == _UNIFORM
        self.any_uni = bool(self.uni.any())
        self.per_msg = np.flatnonzero(self.kind == _PER_MESSAGE)
        ges = [objs[i].ge for i in nc.tolist()]
        self.is_ge = np.array([g is not None for g in ges], dtype=bool)
        self.ge_rows = np.flatnonzero(self.is_ge)
        self.p_gb = np.array([ges[i].p_gb for i in self.ge_rows.tolist()])  # type: ignore[union-attr]
        self.p_bg = np.array([ges[i].p_bg for i in self.ge_rows.tolist()])  # type: ignore[union-attr]
        self.bad = np.array([ges[i].bad for i in self.ge_rows.tolist()], dtype=bool)  # type: ignore[union-attr]
        # in-order links (hol > 0): their third stream, three uniforms a message, and the
        # time the last copy is due (no copy is due before it)
        self.hol = col("hol")
        self.hol_rows = np.flatnonzero(self.hol > 0.0)
        self.H = np.empty((self.hol_rows.size, _BLOCK, 3))
        self._hrow = np.full(nc.size, -1, dtype=np.int64)
        self._hrow[self.hol_rows] = np.arange(self.hol_rows.size)
        self.last_at = np.full(nc.size, -np.inf)
        self.U = np.empty((nc.size, _BLOCK, _N_U))
        self.Z = np.empty((nc.size, _BLOCK, 3))
        self._m = _BLOCK  # messages drawn from the current block (every link sends every tick)
        # partitions: every run's windows, and the links (of that run) each one cuts
        t0: list[float] = []
        t1: list[float] = []
        cuts: list[np.ndarray] = []
        for r, layer in enumerate(layers):
            for part in layer.config.partitions:
                t0.append(part.t0_s)
                t1.append(part.t1_s)
                cuts.append(np.array([run == r and part.select.matches(s, d, o.sender_layer, o.receiver_layer)
                                      for (run, s, d), o in zip(links, objs, strict=True)], dtype=bool))
        self._t0, self._t1 = np.array(t0), np.array(t1)
        self._cut = np.array(cuts, dtype=bool).reshape(len(cuts), L)

    # ------------------------------------------------------------ sending
    def _cut_now(self, now: float) -> np.ndarray | None:
        if not self._t0.size:
            return None
        active = (self._t0 <= now) & (now < self._t1)
        if not active.any():
            return None
        return self._cut[active].any(axis=0)

    def _refill(self) -> None:
        for row, li in enumerate(self.nc.tolist()):
            rng = self.objs[li].rng
            self.U[row] = rng.random((_BLOCK, _N_U))
            self.Z[row] = rng.standard_normal((_BLOCK, 3))
        for h, row in enumerate(self.hol_rows.tolist()):  # _Link.hol_draws
            hrng = self.objs[int(self.nc[row])]._hrng
            assert hrng is not None
            self.H[h] = hrng.random((_BLOCK, 3))
        self._m = 0

    def transmit(self, k: int, now: float, x: np.ndarray, y: np.ndarray, psi: np.ndarray,
                 a_m: np.ndarray) -> Copies:
        """Tick ``k`` at ``now`` (s): every link sends its sender's state (arrays (L,),
        per link); the copies that survive, with the tick each is due at."""
        cnt = self.counts
        cnt[:, _C["sent"]] += 1
        cut = self._cut_now(now)
        parts: list[Copies] = []
        cl = self.clean
        if cl.size:
            keep = cl
            if cut is not None:
                gone = cut[cl]
                cnt[cl[gone], _C["partitioned"]] += 1
                keep = cl[~gone]
            cnt[keep, _C["delivered"]] += 1
            at = np.full(keep.size, now)
            parts.append(self._copies(k, now, keep, at, 0, x[keep], y[keep], psi[keep], a_m[keep]))
        nc = self.nc
        if nc.size:
            if self._m == _BLOCK:
                self._refill()
            u = self.U[:, self._m]
            z = self.Z[:, self._m]
            h = self.H[:, self._m] if self.hol_rows.size else None  # drawn whatever the fate
            self._m += 1
            lost = u[:, _U_LOSS] < self.loss
            if self.ge_rows.size:  # GilbertElliott.lost: the state before, then its move
                g = self.ge_rows
                was = self.bad
                ug = u[g, _U_GE]
                self.bad = np.where(was, ug >= self.p_bg, ug < self.p_gb)
                lost[g] = was
            if cut is not None:
                cnc = cut[nc]
                cnt[nc[cnc], _C["partitioned"]] += 1
                lost &= ~cnc
                go = ~cnc & ~lost
            else:
                go = ~lost
            cnt[nc[lost], _C["lost"]] += 1
            rows = np.flatnonzero(go)
            if rows.size:
                parts.extend(self._survivors(k, now, rows, u, z, h, x, y, psi, a_m))
        if not parts:
            return Copies(*(np.empty(0) for _ in Copies.FIELDS))
        return Copies.concat(parts)

    def _survivors(self, k: int, now: float, rows: np.ndarray, u: np.ndarray, z: np.ndarray,
                   h: np.ndarray | None, x: np.ndarray, y: np.ndarray, psi: np.ndarray,
                   a_m: np.ndarray) -> list[Copies]:
        """The copies of the messages of non-clean links ``rows`` (indices into ``nc``)
        that are neither lost nor cut."""
        li = self.nc[rows]
        xs, ys, ps, am = x[li], y[li], psi[li], a_m[li]
        if self.any_perturb:  # perturb_state: x + bias + noise z, and the heading
            pr = self.perturbs[rows]
            zr = z[rows]
            px, py, pp = perturbed(xs, ys, ps, zr[:, 0], zr[:, 1], zr[:, 2], noise_pos_m=self.noise[rows],
                                   bias_x_m=self.bx[rows], bias_y_m=self.by[rows],
                                   noise_psi_rad=self.noise_psi[rows])
            xs, ys, ps = np.where(pr, px, xs), np.where(pr, py, ys), np.where(pr, pp, ps)
        ur = u[rows]
        two = ur[:, _U_DUP] < self.dup[rows]
        cnt = self.counts
        cnt[li[two], _C["duplicated"]] += 1
        cnt[li, _C["delivered"]] += 1 + two
        at0 = now + self._delay(rows, ur, 0) * 1e-3
        at1 = now + self._delay(rows[two], ur[two], 1) * 1e-3 if two.any() else None
        if h is not None:
            at0, at1 = self._in_order(rows, h, two, at0, at1)
        out = [self._copies(k, now, li, at0, 0, xs, ys, ps, am)]
        if at1 is not None:
            out.append(self._copies(k, now, li[two], at1, 1, xs[two], ys[two], ps[two], am[two]))
        return out

    def _in_order(self, rows: np.ndarray, h: np.ndarray, two: np.ndarray, at0: np.ndarray,
                  at1: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """In-order links among ``rows`` (FaultLayer.transmit's head-of-line model): the
        first copy may stall (:func:`faults.models.hol_stall_ms`), and no copy is due
        before the link's last one."""
        hr = self._hrow[rows]
        sel = np.flatnonzero(hr >= 0)
        if not sel.size:
            return at0, at1
        at0 = at0.copy()
        hs = h[hr[sel]]
        stall = hs[:, 0] < self.hol[rows[sel]]
        for pos in np.flatnonzero(stall).tolist():  # rare: one Python call each
            i = int(sel[pos])
            p = self._q[int(rows[i])]
            at0[i] += 1e-3 * hol_stall_ms(float(hs[pos, 1]), float(hs[pos, 2]), fast_ms=p.hol_fast_ms,
                                          fast_mean=p.hol_fast_mean, rto=p.hol_rto, rto_ms=p.hol_rto_ms,
                                          backoff=p.hol_backoff)
        self.counts[self.nc[rows[sel[stall]]], _C["stalled"]] += 1
        r = rows[sel]
        at0[sel] = np.maximum(at0[sel], self.last_at[r])  # max(at, last_at)
        self.last_at[r] = at0[sel]
        if at1 is not None:  # the duplicates, after their first copies
            d = np.flatnonzero(two)  # positions in rows of the duplicated messages
            pos1 = np.flatnonzero(hr[d] >= 0)
            if pos1.size:
                at1 = at1.copy()
                rr = rows[d[pos1]]
                at1[pos1] = np.maximum(at1[pos1], self.last_at[rr])
                self.last_at[rr] = at1[pos1]
        return at0, at1

    def _delay(self, rows: np.ndarray, ur: np.ndarray, j: int) -> np.ndarray:
        """Delay (ms) of copy ``j`` of the messages of non-clean links ``rows``:
        :func:`faults.models.delay_ms`, then the reorder draw."""
        uj = ur[:, _U_DELAY + j]
        d = self.delay[rows].copy()
        if self.any_uni:
            un = self.uni[rows]
            if un.any():  # max(delay + (2 u - 1) sqrt(3) J, 0)
                d[un] = np.maximum(d[un] + uniform_jitter_ms(uj[un], self.jitter_ms[rows][un]), 0.0)
        if self.per_msg.size:
            kind = self.kind[rows]
            for pos in np.flatnonzero(kind == _PER_MESSAGE).tolist():
                p = self._q[int(rows[pos])]
                d[pos] = delay_ms(float(uj[pos]), delay_ms=p.delay_ms, jitter_ms=p.jitter_ms,
                                  jitter=p.jitter, pareto_shape=p.pareto_shape)
        ro = ur[:, _U_REORDER + j] < self.reorder[rows]
        if ro.any():
            d[ro] = d[ro] + self.reorder_ms[rows][ro]
        return d

    def _copies(self, k: int, now: float, link: np.ndarray, at: np.ndarray, j: int, x: np.ndarray, y: np.ndarray,
                psi: np.ndarray, a_m: np.ndarray) -> Copies:
        n = link.size
        return Copies(link, self.due_tick(at), at, np.full(n, 2 * k + j), np.full(n, k), np.full(n, now),
                      x, y, psi, a_m)

    def due_tick(self, at: np.ndarray) -> np.ndarray:
        """The first tick k whose ``k dt - dt + 1e-9`` (as FaultBus computes it) is >= ``at``."""
        dt = self.dt
        kd = np.floor((at - DUE_EPS_S) / dt).astype(np.int64) + 1
        for _ in range(2):  # the estimate is off by at most one either way
            kd = np.where((kd.astype(float) * dt - dt) + DUE_EPS_S < at, kd + 1, kd)
            kd = np.where(((kd - 1).astype(float) * dt - dt) + DUE_EPS_S >= at, kd - 1, kd)
        return kd

    # ------------------------------------------------------------ metrics
    def counters(self, sel: Sequence[int], names: Sequence[str]) -> dict[str, dict[str, int]]:
        """The counters of links ``sel`` named ``names`` (``"sender->receiver"``), as
        :meth:`FaultLayer.counters` gives them."""
        return {nm: {c: int(v) for c, v in zip(LINK_COUNTERS, self.counts[i].tolist(), strict=True)}
                for i, nm in zip(sel, names, strict=True)}


def round_of(link: np.ndarray, at: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Copies due at one tick, in the order the delay queue pops them per link
    (``at``, then ``order``): the permutation, and each copy's rank within its link
    (copies of rank 0 of every link first, then rank 1, ...)."""
    perm = np.lexsort((order, at, link))
    ls = link[perm]
    start = np.flatnonzero(np.r_[True, ls[1:] != ls[:-1]])
    first = np.repeat(start, np.diff(np.r_[start, ls.size]))
    return perm, np.arange(ls.size) - first

