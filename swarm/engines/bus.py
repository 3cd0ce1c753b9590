"""The in-process message path of leader states, with or without the fault layer.

At tick k every live UAV publishes its state of tick k (position and heading at t_k, the
A and mode it computed); a follower acts on it from tick k + 1 (one tick of transport,
docs/ALGORITHM.md §9).

- :class:`DirectBus`: no ``[faults]`` table: the states pass as whole arrays, by
  reference, and reach every follower at the next tick.
- :class:`FaultBus`: every state crosses :class:`faults.layer.FaultLayer` (the one place
  that decides delay, loss, duplication, reordering, partitions, corruption and
  measurement noise, in every engine) and waits in a :class:`faults.layer.DelayQueue`
  until its simulated delivery time: a message published at tick k with fault delay d
  is usable from the first tick k' with ``t_k' >= t_k + dt + d``, so a zero-delay fault
  layer reproduces the direct path exactly.
"""

from __future__ import annotations

import numpy as np

from faults.layer import DUE_EPS_S, DelayQueue, FaultLayer, usable
from swarm.core.agent import AgentBatch, StepOutput
from swarm.core.faults_config import FaultsConfig
from swarm.core.formation import Formation, Links
from swarm.core.geometry import Array
from swarm.core.messages import StateMsg
from swarm.wire import codec


class DirectBus:
    """The fault-free path: the states of tick k are the followers' leader states at k + 1."""

    def __init__(self, f: Formation) -> None:
        n = f.n
        self.p = np.zeros((n, 2))
        self.psi = np.zeros(n)
        self.a = np.zeros(n)
        self.t = np.zeros(n)
        self.seq = np.full(n, -1, dtype=np.int64)
        self.trig: Array | None = None
        self.rejected = 0
        self._held = False  # a tick's states are held (from the second tick on)

    def set_links(self, links: Links, leader_idx: np.ndarray) -> None:
        """Re-parenting: every UAV's state is at hand already (whole arrays)."""

    def deliver(self, batch: AgentBatch, t: float, alive: np.ndarray) -> None:
        if self._held:
            batch.on_leader_arrays(self.p, self.psi, self.a, self.t, self.seq, heading_trig=self.trig)

    def publish(self, k: int, t: float, p: Array, psi: Array, out: StepOutput, alive: np.ndarray,
                trig: Array | None = None) -> None:
        # the world's and the batch's arrays are new every tick: held by reference, not copied
        self.p, self.psi, self.a, self.trig = p, psi, out.a_m, trig
        self.t.fill(t)
        self.seq.fill(k)
        self._held = True


class FaultBus:
    """Leader-state links of one formation through the fault layer."""

    def __init__(self, f: Formation, cfg: FaultsConfig, seed: int, dt_s: float) -> None:
        self.f = f
        self.layer = FaultLayer.for_formation(cfg, f, seed)
        self.queue = DelayQueue()
        self.dt = dt_s
        self.rejected = 0
        self.links = f.links
        self.leader_idx = f.leader_idx  # the links the batch flies (a state's ``stale``)
        self._corrupts = {(j, i): self.layer.corrupts(f.ids[j], f.ids[i]) for j, i in f.links}

    def set_links(self, links: Links, leader_idx: np.ndarray) -> None:
        """Re-parenting (docs/ALGORITHM.md §15): from this tick the states travel along
        ``links``; ``leader_idx`` is what the batch flies now (for ``stale``)."""
        f = self.f
        self.links = links.pairs
        self.leader_idx = leader_idx
        for j, i in self.links:
            if (j, i) not in self._corrupts:
                self._corrupts[(j, i)] = self.layer.corrupts(f.ids[j], f.ids[i])

    def publish(self, k: int, t: float, p: Array, psi: Array, out: StepOutput, alive: np.ndarray,
                trig: Array | None = None) -> None:
        """The state messages of tick k, sent over every link whose sender is alive."""
        f = self.f
        ids = f.ids
        msgs: dict[int, tuple[StateMsg, bytes | None]] = {}
        for j, i in self.links:
            if not alive[j]:
                continue
            if j not in msgs:
                m = StateMsg(uav=ids[j], seq=k, t_s=t, x_m=float(p[j, 0]), y_m=float(p[j, 1]),
                             psi_rad=float(psi[j]), a_m=float(out.a_m[j]), mode=int(out.mode[j]),
                             stale=self._stale_leaders(out, j))
                msgs[j] = (m, None)
            m, payload = msgs[j]
            if payload is None and self._corrupts[(j, i)]:  # the bytes a corruption flips
                payload = codec.encode(m)
                msgs[j] = (m, payload)
            self.queue.extend(self.layer.transmit(ids[j], ids[i], m, now=t,
                                                  payload=payload if self._corrupts[(j, i)] else None))

    def _stale_leaders(self, out: StepOutput, j: int) -> tuple[int, ...]:
        if out.stale is None or not out.stale[j].any():
            return ()
        f = self.f
        return tuple(f.ids[g] for g in sorted({int(v) for v in self.leader_idx[j][out.stale[j]]}))

    def deliver(self, batch: AgentBatch, t: float, alive: np.ndarray) -> None:
        """Hand every message due by tick time ``t`` to its live receiver."""
        f = self.f
        for d in self.queue.pop_due(t - self.dt + DUE_EPS_S):
            ri = f.index(d.receiver)
            if not alive[ri]:
                continue
            msg = usable(d, codec.decode_state)
            if msg is None:
                self.rejected += 1
                continue
            batch.on_leader_state(msg, now=t, receiver=ri)

    def counters(self) -> dict[str, dict[str, int]]:
        return self.layer.counters()

