"""The tick of a run, one function for every engine (tick semantics: :mod:`world.sim`).

    for each tick k:
        events = ticker.due()            # [[faults.process]] kills and restarts of tick k
        links = ticker.begin()           # who flies by whom at tick k (re-parenting)
        clearance, sensed = sim.sense()
        ... the agents act on tick k (in-process: one batch; runtime: over the mesh) ...
        ticker.finish(cmd, mode, target, a_m, clearance, ...)

:meth:`Ticker.finish` is where a lost UAV's record is made (zero command, so it hovers;
mode WAITING; its own position as target; A = 0), the ledger counts stale links, the
world records and steps: the in-process engine and the world node (lockstep, realtime)
share it, so what they write for the same inputs is the same.
"""

from __future__ import annotations

import numpy as np

from swarm.core.enums import Mode
from swarm.core.formation import Links
from swarm.core.geometry import Array
from world.ledger import RunLedger
from world.resilience import Resilience
from world.sim import WorldSim

_NONE: list[tuple[str, int]] = []


class Ticker:
    """Steps ``sim`` tick by tick with ``ledger``'s view of who is alive."""

    def __init__(self, sim: WorldSim, ledger: RunLedger,
                 schedule: dict[int, list[tuple[str, int]]] | None = None) -> None:
        self.sim = sim
        self.ledger = ledger
        self.schedule = schedule or {}
        s = sim.scenario
        self.resilience = Resilience(sim.formation, s.resilience, ledger, s.dt_s)

    def begin(self) -> Links:
        """Tick k, after its kills and restarts: the links the agents fly at tick k
        (re-parenting, :mod:`world.resilience`); ``resilience.announced`` holds those whose
        leaders' states travel from this tick on."""
        return self.resilience.begin(self.sim.k, self.sim.t)

    @property
    def k(self) -> int:
        return self.sim.k

    @property
    def t(self) -> float:
        return self.sim.t

    @property
    def done(self) -> bool:
        return self.sim.k >= self.sim.n_ticks

    def due(self, k: int | None = None) -> list[tuple[str, int]]:
        """The ``("kill" | "restart", uav)`` process faults of tick ``k`` (default: this
        one), in the order they fire."""
        if not self.schedule:
            return _NONE
        return self.schedule.get(self.sim.k if k is None else k, _NONE)

    def finish(self, cmd: Array, mode: np.ndarray, target: Array, a_m: Array,
               clearance: Array | None, *, age: Array | None = None,
               stale: np.ndarray | None = None, heading_trig: Array | None = None,
               safety: np.ndarray | None = None) -> None:
        """End tick k: lost UAVs hover and are recorded as such, the ledger counts the
        tick's stale links (``stale``: per UAV, None when not tracked), the world records
        tick k and integrates to k + 1. ``cmd``, ``mode``, ``target``, ``a_m`` and ``safety``
        (what the safety filter did per UAV; None when it is off) may be modified in place."""
        led = self.ledger
        if stale is not None:
            led.observe_stale(self.sim.t, stale)
        if led.n_lost:
            dead = ~led.alive
            cmd[dead] = 0.0
            mode[dead] = int(Mode.WAITING)
            target[dead] = self.sim.p[dead]
            a_m[dead] = 0.0
            if safety is not None:
                safety[dead] = 0
        res = self.resilience
        self.sim.record(clearance, mode, target, a_m, cmd, age, safety, root=res.fly.root)
        if res.rejoining:
            res.end(self.sim.t, self.sim.p, self.sim.psi)
        self.sim.advance(cmd, heading_trig)
