"""The run ledger: who is alive, who was lost when, the run's events, stale leader links,
rejected messages and fault-layer link counters, kept the same way by every engine.

The in-process engine and the world node (:mod:`world.node`, lockstep and realtime)
each hold one :class:`RunLedger`; :meth:`RunLedger.extra` is what they add to
``metrics.json`` beside the metrics of the recording (docs/PROTOCOL.md, "Faults").
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from swarm.core.faults_config import LINK_COUNTERS
from swarm.core.formation import Formation


class RunLedger:
    """Bookkeeping of one run over formation ``f``; times are simulated seconds.

    ``reject_kinds``: the message kinds whose rejections are always reported (zeros
    included); others are reported once they occur."""

    def __init__(self, f: Formation, *, reject_kinds: Iterable[str] = ()) -> None:
        self.ids = tuple(int(u) for u in f.ids)
        self.index = {uid: i for i, uid in enumerate(self.ids)}
        n = f.n
        self.follower = np.ones(n, dtype=bool)
        self.follower[f.root] = False
        self.alive = np.ones(n, dtype=bool)
        self.n_lost = 0  # how many are not alive now (a Python int: tested every tick)
        self.lost: dict[int, float] = {}  # held lost now: uav -> since (s)
        self.lost_log: list[dict[str, Any]] = []  # every loss, as metrics.json's ``lost``
        self.killed: set[int] = set()  # UAVs a [[faults.process]] kill took (asked for)
        self.events: list[dict[str, Any]] = []
        self.rejected: Counter[str] = Counter(dict.fromkeys(reject_kinds, 0))
        self.link_counters: dict[str, dict[str, int]] = {}
        self.stale_ticks = np.zeros(n, dtype=np.int64)
        self._was_stale = np.zeros(n, dtype=bool)

    # ------------------------------------------------------------ lost and back
    def lose(self, uid: int, t: float) -> bool:
        """UAV ``uid`` is lost at ``t`` (its process died, froze, or was killed); False if
        it already was."""
        i = self.index[uid]
        if not self.alive[i]:
            return False
        t = round(t, 9)
        self.alive[i] = False
        self.n_lost += 1
        self.lost[uid] = t
        self.lost_log.append({"uav": uid, "t_s": t})
        return True

    def kill(self, uid: int, t: float) -> bool:
        """A ``[[faults.process]]`` kill: lost, with the event ``agent killed``."""
        if not self.lose(uid, t):
            return False
        self.killed.add(uid)
        self.event(t, f"uav {uid}: agent killed")
        return True

    def readmit(self, uid: int, t: float) -> bool:
        """A ``[[faults.process]]`` restart: alive again from ``t``, event ``agent restarted``."""
        i = self.index[uid]
        if self.alive[i]:
            return False
        self.alive[i] = True
        self.n_lost -= 1
        self.lost.pop(uid, None)
        self.event(t, f"uav {uid}: agent restarted")
        return True

    def is_alive(self, uid: int) -> bool:
        return bool(self.alive[self.index[uid]])

    def event(self, t: float, text: str) -> None:
        self.events.append({"t_s": round(t, 9), "text": text})

    # ------------------------------------------------------------ per tick
    def observe_stale(self, t: float, stale: np.ndarray) -> None:
        """One tick's stale leader links: ``stale[i]`` is True if follower i acted on a
        leader state older than the stale limit (counted for live followers only, with an
        event at each change)."""
        rows = stale & self.alive & self.follower
        self.stale_ticks += rows
        for i in np.flatnonzero(rows != self._was_stale):
            self.stale_changed(t, int(i), bool(rows[i]))
        self._was_stale = rows

    def stale_changed(self, t: float, i: int, stale: bool) -> None:
        """Follower index ``i``'s leader link became stale (or fresh again) at ``t``: the event."""
        self.event(t, f"uav {self.ids[i]}: leader link " + ("stale" if stale else "fresh again"))

    def reject(self, kind: str, n: int = 1) -> None:
        self.rejected[kind] += n

    def add_link_counters(self, links: Mapping[str, Mapping[str, int]]) -> None:
        """Fault-layer counters of some links (``"sender->receiver"`` -> counts)."""
        for name, c in links.items():
            self.link_counters[str(name)] = {str(k): int(v) for k, v in c.items()}

    # ------------------------------------------------------------ metrics.json
    def extra(self, dt_s: float, n_ticks: int, *, faulted: bool) -> dict[str, Any]:
        """The keys this ledger adds to ``metrics.json``: ``lost`` and ``rejected_messages``
        always; with ``faulted`` (a ``[faults]`` table) also ``events``, ``faults`` (links
        and totals), ``lost_messages``, ``stale_fraction`` and ``stale_time_s``."""
        out: dict[str, Any] = {"lost": list(self.lost_log), "rejected_messages": dict(self.rejected)}
        if not faulted:
            return out
        links = dict(sorted(self.link_counters.items(),
                            key=lambda kv: tuple(int(x) for x in kv[0].split("->"))))
        tot = dict.fromkeys(LINK_COUNTERS, 0)
        for c in links.values():
            for k, v in c.items():
                tot[k] = tot.get(k, 0) + v
        fol_ticks = max(1, int(self.follower.sum()) * n_ticks)
        out.update({
            "events": sorted(self.events, key=lambda e: e["t_s"]),
            "faults": {"links": links, "totals": tot},
            "lost_messages": int(tot.get("lost", 0) + tot.get("partitioned", 0)),
            "stale_fraction": round(float(self.stale_ticks.sum()) / fol_ticks, 9),
            "stale_time_s": {str(self.ids[i]): round(float(self.stale_ticks[i]) * dt_s, 9)
                             for i in range(len(self.ids)) if self.stale_ticks[i]},
        })
        return out
