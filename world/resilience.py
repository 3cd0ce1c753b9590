"""Re-parenting when a UAV is lost, the world's side (beyond the paper; docs/ALGORITHM.md §15).

Every engine's tick holds one :class:`Resilience` (in :class:`world.tick.Ticker`): it
knows who is lost (the run ledger) and who came back but has not converged again
(``rejoining``), the links that follow (:func:`swarm.core.formation.reparent_links`),
and, once a restarted UAV is back within ``rejoin_m`` of its slot for ``rejoin_hold_s``,
gives it its followers back. The agents compute the same links from the same two sets
(the in-process engine from this object, a runtime agent from the tick's ``lost`` and
``rejoining``), with one rule for when (docs/PROTOCOL.md, "Re-parenting"):

- tick k lists U(k) = lost | rejoining; from tick k on, the states of the leaders of
  ``reparent_links(U(k))`` travel to their followers (the bus, a runtime agent's inbox);
- at tick k the agents fly ``reparent_links(U(k - 1))``: a follower changes its leaders
  one tick after the loss, when the first state of its new leader is due.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from swarm.core.config import ResilienceConfig
from swarm.core.formation import Formation, LinkCache, Links
from swarm.core.geometry import Array
from world.ledger import RunLedger
from world.recorder import nominal_slots, root_frame


def _names(ids: tuple[int, ...]) -> str:
    return "[" + ", ".join(str(u) for u in ids) + "]"


class Resilience:
    """The links of a run of formation ``f`` as UAVs are lost and come back."""

    def __init__(self, f: Formation, cfg: ResilienceConfig, ledger: RunLedger, dt_s: float) -> None:
        self.f = f
        self.on = cfg.reparent
        self.cfg = cfg
        self.ledger = ledger
        self.dt_s = dt_s
        self.cache = LinkCache(f)
        self.hold_ticks = int(math.ceil(cfg.rejoin_hold_s / dt_s - 1e-9))
        self.rejoining: dict[int, int] = {}  # uav -> ticks in a row within rejoin_m of its slot
        self.announced = self.cache.none  # links(U(k)): whose states travel to whom
        self.fly = self.cache.none  # links(U(k - 1)): what the agents fly at tick k
        self.log: list[dict[str, Any]] = []  # every change of a UAV's leaders, as flown
        self._was_lost: frozenset[int] = frozenset()
        self._refused: set[int] = set()
        self._no_takeover = False

    @property
    def rejoining_ids(self) -> tuple[int, ...]:
        return tuple(sorted(self.rejoining))

    def begin(self, k: int, t: float) -> Links:
        """Tick k, after its kills and restarts: U(k), the links it announces, and the links
        to fly now (returned). UAVs taken back since the last tick are ``rejoining``."""
        if not self.on:
            return self.fly
        lost = frozenset(self.ledger.lost)
        for uid in self._was_lost - lost:
            self.rejoining[uid] = 0
        for uid in lost:
            self.rejoining.pop(uid, None)
        self._was_lost = lost
        fly = self.announced
        self.announced = self.cache.get(lost, frozenset(self.rejoining))
        if fly is not self.fly:
            self._changed(k, t, self.fly, fly)
            self.fly = fly
        return fly

    def _changed(self, k: int, t: float, old: Links, new: Links) -> None:
        f, led = self.f, self.ledger
        why = f"unavailable {_names(tuple(sorted(new.unavailable)))}" if new.unavailable else "all back"
        for i, uid in enumerate(f.ids):
            if uid in led.lost or old.leaders[i] == new.leaders[i]:
                continue
            if not new.leaders[i] and i != f.root:
                text = (f"uav {uid}: takes over as the formation's leader: flies the trajectory "
                        f"shifted by its slot ({why})")
            elif not old.leaders[i] and i != f.root:
                text = f"uav {uid}: hands the lead back, follows {_names(new.leaders[i])} ({why})"
            else:
                text = (f"uav {uid}: re-parented: leaders {_names(old.leaders[i])} -> "
                        f"{_names(new.leaders[i])} ({why})")
            led.event(t, text)
            self.log.append({"t_s": round(t, 9), "k": k, "uav": uid, "old": list(old.leaders[i]),
                             "new": list(new.leaders[i])})
        for uid in new.refused:
            if uid not in self._refused:
                led.event(t, f"uav {uid}: not re-parented: the new graph is not bearing-localizable; "
                          f"keeps leaders {_names(f.leaders[f.index(uid)])}")
        self._refused = set(new.refused)
        no_takeover = f.ids[f.root] in new.unavailable and new.root == f.root
        if no_takeover and not self._no_takeover:
            led.event(t, "no UAV of layer 1 left to take over the lead: the followers of the "
                      "lost leader keep following it")
        self._no_takeover = no_takeover

    def end(self, t: float, p: Array, psi: Array) -> None:
        """Tick k's true states: a rejoining UAV within ``rejoin_m`` of its slot (composed
        from the acting root) for ``rejoin_hold_s`` leads again from the next tick."""
        if not self.rejoining:
            return
        slots = self.slots(p, psi)
        for uid in list(self.rejoining):
            i = self.f.index(uid)
            d = math.hypot(float(p[i, 0] - slots[i, 0]), float(p[i, 1] - slots[i, 1]))
            n = self.rejoining[uid] + 1 if d < self.cfg.rejoin_m else 0
            if n > self.hold_ticks or (n and self.hold_ticks == 0):
                del self.rejoining[uid]
                self.ledger.event(t, f"uav {uid}: converged again "
                                  f"(within {self.cfg.rejoin_m:g} m of its slot for "
                                  f"{self.cfg.rejoin_hold_s:g} s): leads again")
            else:
                self.rejoining[uid] = n

    def slots(self, p: Array, psi: Array) -> Array:
        """Every UAV's nominal slot now, composed from the acting root's true state."""
        r = self.fly.root
        return nominal_slots(*root_frame(self.f, r, p, psi), self.f.rel_slots)

    # ------------------------------------------------------------ metrics.json
    def extra(self, t: Array | None, dev: Array | None, threshold_m: float) -> list[dict[str, Any]]:
        """Every re-parenting (as flown) with the affected follower's recovery time: from
        the change until it is back within ``threshold_m`` of its slot and stays there until
        its next change (or the end); None if it never is."""
        out: list[dict[str, Any]] = []
        for n, e in enumerate(self.log):
            d = dict(e)
            k0 = d.pop("k")
            rec = None
            if t is not None and dev is not None and k0 < len(t):
                nxt = [x["k"] for x in self.log[n + 1:] if x["uav"] == e["uav"]]
                k1 = min(nxt[0] if nxt else len(t), len(t))
                ok = dev[k0:k1, self.f.index(e["uav"])] < threshold_m
                if ok.size and ok[-1]:
                    bad = np.flatnonzero(~ok)
                    j = 0 if bad.size == 0 else int(bad[-1]) + 1
                    rec = round(float(t[k0 + j] - t[k0]), 9)
            d["recovery_s"] = rec
            out.append(d)
        return out
