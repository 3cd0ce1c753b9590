"""The per-tick recording of a run (:class:`Recorder`) and the nominal slots it holds.

Every engine records the same arrays (K ticks x N UAVs); :mod:`world.metrics` computes
``metrics.json`` from them and :mod:`swarm.output` writes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from swarm.core.formation import Formation
from swarm.core.geometry import Array

_PER_UAV = ("x", "y", "psi", "mode", "slot", "target", "a_m", "clearance", "cmd", "age", "safety")


@dataclass
class Recorder:
    """Preallocated per-tick arrays (K, N) of a run."""

    n_ticks: int
    n: int
    dt_s: float
    t: Array = field(init=False)
    x: Array = field(init=False)
    y: Array = field(init=False)
    psi: Array = field(init=False)
    mode: np.ndarray = field(init=False)
    slot: Array = field(init=False)
    target: Array = field(init=False)
    a_m: Array = field(init=False)
    clearance: Array = field(init=False)
    cmd: Array = field(init=False)
    age: Array = field(init=False)
    safety: np.ndarray = field(init=False)  # what the safety filter did (safety.NOMINAL, ...)
    k: int = 0

    def __post_init__(self) -> None:
        # np.full writes every page now: touching fresh pages one tick at a time costs
        # several times more (one page fault per 4 KiB row piece)
        K, N = self.n_ticks, self.n
        self.t = np.full(K, 0.0)
        self.x = np.full((K, N), 0.0)
        self.y = np.full((K, N), 0.0)
        self.psi = np.full((K, N), 0.0)
        self.mode = np.full((K, N), 0, dtype=np.int8)
        self.slot = np.full((K, N, 2), 0.0)
        self.target = np.full((K, N, 2), 0.0)
        self.a_m = np.full((K, N), 0.0)
        self.clearance = np.full((K, N), np.inf)
        self.cmd = np.full((K, N, 3), 0.0)
        self.age = np.full((K, N), 0.0)
        self.safety = np.full((K, N), 0, dtype=np.int8)

    def record(self, t: float, p: Array, psi: Array, mode: np.ndarray, slot: Array, target: Array,
               a_m: Array, clearance_min: Array | None, cmd: Array, age: Array | None = None,
               safety: np.ndarray | None = None) -> None:
        k = self.k
        self.t[k] = t
        self.x[k] = p[:, 0]
        self.y[k] = p[:, 1]
        self.psi[k] = psi
        self.mode[k] = mode
        self.slot[k] = slot
        self.target[k] = target
        self.a_m[k] = a_m
        if clearance_min is not None:
            self.clearance[k] = clearance_min
        self.cmd[k] = cmd
        if age is not None:
            self.age[k] = age
        if safety is not None:
            self.safety[k] = safety
        self.k = k + 1

    def columns(self, lo: int, hi: int) -> Recorder:
        """A recording of UAVs ``lo`` to ``hi - 1`` alone (a copy): one run of a batch of
        runs (:mod:`swarm.engines.multirun`)."""
        out = object.__new__(Recorder)
        out.n_ticks, out.n, out.dt_s, out.k = self.n_ticks, hi - lo, self.dt_s, self.k
        out.t = self.t.copy()
        for name in _PER_UAV:
            setattr(out, name, np.ascontiguousarray(getattr(self, name)[:, lo:hi]))
        return out

    def trim(self) -> None:
        """Drop unrecorded ticks (a run that ended early)."""
        k = self.k
        for name in ("t", *_PER_UAV):
            setattr(self, name, getattr(self, name)[:k])
        self.n_ticks = k

    @property
    def deviation(self) -> Array:
        return np.hypot(self.x - self.slot[..., 0], self.y - self.slot[..., 1])

    @property
    def tracking_error(self) -> Array:
        return np.hypot(self.x - self.target[..., 0], self.y - self.target[..., 1])


def nominal_slots(p_root: Array, psi_root: float, rel_slots: Array) -> Array:
    """Slots (N, 2) composed from the root's true state through the nominal offsets."""
    c, s = math.cos(psi_root), math.sin(psi_root)
    out = np.empty_like(rel_slots)
    out[:, 0] = p_root[0] + c * rel_slots[:, 0] - s * rel_slots[:, 1]
    out[:, 1] = p_root[1] + s * rel_slots[:, 0] + c * rel_slots[:, 1]
    return out


def nominal_slots_many(p_roots: Array, psi_roots: Array, rel_slots: Array) -> Array:
    """:func:`nominal_slots` of R roots at once (R, N, 2), with its arithmetic (math's cos
    and sin, the same operations in the same order): a batch of runs."""
    ang = psi_roots.tolist()
    c = np.array([math.cos(v) for v in ang])[:, None]
    s = np.array([math.sin(v) for v in ang])[:, None]
    out = np.empty((len(ang), *rel_slots.shape))
    out[..., 0] = p_roots[:, 0, None] + c * rel_slots[:, 0] - s * rel_slots[:, 1]
    out[..., 1] = p_roots[:, 1, None] + s * rel_slots[:, 0] + c * rel_slots[:, 1]
    return out


def clearance_min(clearance: Array | None) -> Array | None:
    """Each UAV's closest obstacle clearance (N,) of the (N, M) clearances (None: no obstacle)."""
    if clearance is None:
        return None
    return clearance[:, 0] if clearance.shape[1] == 1 else clearance.min(axis=1)


def root_frame(f: Formation, r: int, p: Array, psi: Array) -> tuple[Array, float]:
    """Where the formation's root would be (position, heading) if UAV index ``r`` flies its
    slot: r's state moved back by its slot (the root's own state when ``r`` is the root)."""
    if r == f.root:
        return p[r], float(psi[r])
    c, s = math.cos(float(psi[r])), math.sin(float(psi[r]))
    rel = f.rel_slots[r]
    return (np.array([p[r, 0] - (c * rel[0] - s * rel[1]), p[r, 1] - (s * rel[0] + c * rel[1])]),
            float(psi[r]))
