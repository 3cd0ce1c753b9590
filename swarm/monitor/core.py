"""The monitor without I/O: fed samples and liveliness changes, it decodes, counts and
logs to a Rerun recording stream through :class:`swarm.output.rerun_log.LiveLogger`."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from swarm.core import trajectory as traj
from swarm.core.config import Scenario
from swarm.core.errors import DecodeError
from swarm.core.formation import Formation, reparent_links
from swarm.core.messages import CommandReport, RunConfig, StateMsg, TickMsg
from swarm.output.rerun_log import FormationState, LiveLogger, map_bounds, obstacle_set
from swarm.wire import codec
from swarm.wire.codec import resolve_config
from swarm.wire.transport import Keys
from world.recorder import nominal_slots

log = logging.getLogger(__name__)

REJECT_KINDS = ("state", "cmd", "pose", "obstacles", "neighbors", "tick", "report", "poses", "cmds",
                "states", "unknown")
RECEIVE_KINDS = ("state", "cmd", "pose", "obstacles", "neighbors", "tick", "report", "poses", "cmds",
                 "states")
WARN_FIRST = 20  # log the first rejections, then every 1000th
HISTORY = 32  # states kept per UAV to draw the formation of one step


# ------------------------------------------------------------------ the run's setup
@dataclass(frozen=True)
class RunSetup:
    """What the world's config reply describes, decoded and checked."""

    run: str
    engine: str
    scenario: Scenario
    formation: Formation
    obstacles: list[dict[str, Any]]  # the world's obstacles (``WorldSim.obstacles``)


def parse_config(cfg: RunConfig) -> RunSetup:
    """Build the run's scenario and formation from the world's config reply
    (:class:`DecodeError` if it is not a valid one)."""
    s = resolve_config(cfg)
    return RunSetup(cfg.run, cfg.engine, s, s.flight_formation, [dict(vars(o)) for o in s.obstacle])


def expected_bounds(setup: RunSetup, samples: int = 200) -> rrb.VisualBounds2D:
    """Map bounds for a run not flown yet: the root's reference trajectory over the
    scenario's duration with every nominal slot around it, and the obstacles."""
    s, f = setup.scenario, setup.formation
    ref = traj.from_config(s.leader)
    pts = []
    for t in np.linspace(0.0, s.duration_s, samples):
        r = ref.reference(float(t))
        pts.append(nominal_slots(np.asarray(r.p, float), float(r.psi), f.rel_slots))
    p = np.concatenate(pts)
    return map_bounds(p[:, 0], p[:, 1], obstacle_set(setup.obstacles))


# ------------------------------------------------------------------ the sans-I/O core
class MonitorCore:
    """The monitor without I/O: fed ``(key, payload)`` samples and liveliness changes by
    the shell, it decodes, counts and logs to ``rec`` through a
    :class:`~swarm.output.rerun_log.LiveLogger`. Time comes from the messages only.
    Not thread-safe: call it from one thread (the shell's event loop)."""

    def __init__(self, keys: Keys, setup: RunSetup, rec: rr.RecordingStream, *,
                 rate_hz: float = 0.0, static: bool = True) -> None:
        self.keys = keys
        self.setup = setup
        f = setup.formation
        self.ids = tuple(int(u) for u in f.ids)
        self.index = {uid: i for i, uid in enumerate(self.ids)}
        self.leaders: dict[int, tuple[int, ...]] = {uid: () for uid in self.ids}
        for lead, fol in f.links:
            self.leaders[f.ids[fol]] = tuple(sorted((*self.leaders[f.ids[fol]], f.ids[lead])))
        self.live = LiveLogger(rec, f, setup.obstacles, static=static, until_s=setup.scenario.duration_s)
        self.received = dict.fromkeys(RECEIVE_KINDS, 0)
        self.rejected = dict.fromkeys(REJECT_KINDS, 0)
        self.lost: dict[int, float] = {}
        self._unavailable: tuple[frozenset[int], frozenset[int]] = (frozenset(), frozenset())
        self.up: set[int] = set()
        self.gone: set[int] = set()  # UAVs whose liveliness token went away
        self.world_alive: bool | None = None  # None until the first liveliness news
        self.done_seq: int | None = None  # seq of the world's ``done`` tick
        self.t_s = 0.0  # newest simulated time seen in a tick, s
        self.closed = False
        # log each UAV's state once per bin of ``period_s`` of simulated time (0: every
        # step), the same bins for every UAV, so that the formation is drawn from states of
        # one instant; a mode switch is always logged, and the newest skipped state at the end
        self.period_s = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self._pending: dict[int, StateMsg] = {}  # newest state awaiting its command
        self._skipped: dict[int, StateMsg] = {}  # newest state not logged (rate limit)
        self._last_t: dict[int, float] = {}  # t_s of the newest state logged or queued
        self._last_mode: dict[int, int] = {}
        self._rx_t: dict[int, float] = {}  # t_s of the newest state received per UAV
        self._seq = [-1] * len(self.ids)  # seq of the newest state logged per UAV
        # the last HISTORY states logged per UAV: seq -> (x, y, psi, age, target)
        self._hist: list[dict[int, tuple[float, float, float, float, tuple[float, float]]]] = [
            {} for _ in self.ids]
        self._t = [0.0] * len(self.ids)
        self._formation_key = -1
        self.states_logged = 0
        self.formations_logged = 0

    # ---------------------------------------------------------------- status
    @property
    def done(self) -> bool:
        return self.done_seq is not None

    @property
    def world_gone(self) -> bool:
        return self.world_alive is False

    @property
    def ended(self) -> bool:
        return self.done or self.world_gone

    def settled(self) -> bool:
        """After ``done``: every live UAV's last step (seq ``done_seq - 1``) is logged."""
        if self.done_seq is None:
            return False
        last = self.done_seq - 1
        held = [max(self._seq[i], self._skipped[u].seq if u in self._skipped else -1)
                for i, u in enumerate(self.ids)]
        return not self._pending and all(
            held[i] >= last for i, u in enumerate(self.ids) if u not in self.lost)

    def summary(self) -> dict[str, Any]:
        return {"run": self.keys.run, "received": dict(self.received),
                "rejected": dict(self.rejected), "states_logged": self.states_logged,
                "formations_logged": self.formations_logged, "lost": sorted(self.lost),
                "t_s": self.t_s, "done": self.done}

    # ---------------------------------------------------------------- inputs
    def _reject(self, e: DecodeError) -> None:
        kind = e.kind if e.kind in self.rejected else "unknown"
        self.rejected[kind] += 1
        n = sum(self.rejected.values())
        if n <= WARN_FIRST or n % 1000 == 0:
            log.warning("dropped invalid message (%d so far): %s", n, e)

    def on_data(self, key: str, payload: bytes) -> None:
        """One sample from ``swarm/<run>/**``."""
        if self.closed:
            return
        try:
            kind, uid, msg = codec.decode_keyed(self.keys.parse(key), key, payload, self.index)
        except DecodeError as e:
            self._reject(e)
            return
        self.received[kind] += 1
        if kind == "state":
            self._on_state(msg)
        elif kind == "cmd":
            self._on_cmd(msg)
        elif kind == "cmds":  # the batched wire: an agent process's commands
            for c in msg.cmds:
                self._on_cmd(c)
        elif kind == "states":  # the batched wire (lockstep): a process's other states
            for st in msg.states:
                self._on_state(st)
        elif kind == "tick":
            self._on_tick(msg)
        # pose(s), obstacles, neighbors, report: validated and counted; the state and the
        # world's config already hold what is drawn

    def on_alive(self, key: str, alive: bool) -> None:
        """A liveliness change under ``swarm/<run>/alive/**`` (history: PUT first)."""
        who = self.keys.parse_alive(key)
        if who == "world":
            if not alive and self.world_alive and not self.done:
                log.warning("the world's liveliness token is gone before the end of the run")
            self.world_alive = alive
            return
        if not isinstance(who, int) or who not in self.index:
            return
        if alive:
            if who in self.lost:
                log.warning("uav %d is back but stays lost (a run does not re-admit UAVs)", who)
            elif who not in self.up:
                log.info("uav %d up", who)
            self.up.add(who)
            self.gone.discard(who)
        elif who not in self.gone:
            # Only a hint: the world decides who is lost and lists it in its next tick (at
            # once in lockstep). An agent leaving after the end of the run is not lost, and
            # its token can go before the world's ``done`` tick reaches the monitor.
            self.gone.add(who)
            log.info("uav %d: liveliness token gone%s", who,
                     "" if self.done else " (lost if the world lists it)")

    def _on_state(self, msg: StateMsg) -> None:
        uid = msg.uav
        if uid in self.lost:
            return
        self._rx_t[uid] = max(self._rx_t.get(uid, -math.inf), msg.t_s)
        last = self._last_t.get(uid)
        if (self.period_s and last is not None and self._bin(msg.t_s) == self._bin(last)
                and self._last_mode.get(uid) == msg.mode):
            self._skipped[uid] = msg
            return
        self._skipped.pop(uid, None)
        self._last_t[uid], self._last_mode[uid] = msg.t_s, msg.mode
        old = self._pending.pop(uid, None)
        if old is not None:
            self._log_state(old, None)
        self._pending[uid] = msg

    def _on_cmd(self, msg: CommandReport) -> None:
        st = self._pending.get(msg.uav)
        if st is not None and st.seq == msg.seq and st.t_s == msg.t_s:
            del self._pending[msg.uav]
            self._log_state(st, (msg.target_x_m, msg.target_y_m))

    def _on_tick(self, msg: TickMsg) -> None:
        self.t_s = max(self.t_s, msg.t_s)
        unavailable = (frozenset(msg.lost), frozenset(msg.rejoining))
        if unavailable != self._unavailable and self.setup.scenario.resilience.reparent:
            # the links every agent flies from the next tick (docs/PROTOCOL.md "Re-parenting")
            self._unavailable = unavailable
            ids = set(self.ids)
            links = reparent_links(self.setup.formation, unavailable[0] & ids, unavailable[1] & ids)
            self.live.set_links(links.pairs, links.root)
            self.leaders = {uid: tuple(sorted(links.leaders[i])) for i, uid in enumerate(self.ids)}
        for uid in msg.lost:
            if uid in self.index and uid not in self.lost:
                self._lose(uid, msg.t_s)
        if msg.done and self.done_seq is None:
            self.done_seq = msg.seq
            log.info("the world announced the end of the run (tick %d, t = %.3f s)", msg.seq,
                     msg.t_s)

    # ---------------------------------------------------------------- logging
    def _age_s(self, msg: StateMsg) -> float:
        """Age (s) of the newest state of each leader the monitor holds, at the follower's
        state time; the oldest over the leaders. Infinite (a stale link) for a leader the
        agent reports stale or the monitor never heard from."""
        age = 0.0
        for lid in self.leaders[msg.uav]:
            t = self._rx_t.get(lid)
            if lid in msg.stale or t is None:
                return math.inf
            age = max(age, msg.t_s - t)
        return age

    def _log_state(self, msg: StateMsg, target: tuple[float, float] | None) -> None:
        if self.closed:
            return
        i = self.index[msg.uav]
        age = self._age_s(msg)
        self.live.log_state(msg.uav, msg.t_s, msg.x_m, msg.y_m, msg.psi_rad, msg.mode, msg.a_m,
                            age_s=age, target=target)
        self.states_logged += 1
        hist = self._hist[i]
        prev = hist[max(hist)] if hist else None
        hist[msg.seq] = (msg.x_m, msg.y_m, msg.psi_rad, age,
                         target if target is not None else (prev[4] if prev else (math.nan, math.nan)))
        if len(hist) > HISTORY:
            del hist[min(hist)]
        if msg.seq > self._seq[i]:
            self._seq[i], self._t[i] = msg.seq, msg.t_s
        self._maybe_formation()

    def _bin(self, t_s: float) -> int:
        return math.floor(t_s / self.period_s + 1e-6)

    def _maybe_formation(self) -> None:
        """Once every live UAV has logged a state of a new step (of a new bin with a rate
        limit): in lockstep, exactly when the last UAV's state of that step is logged."""
        live = [i for i, u in enumerate(self.ids) if u not in self.lost]
        if not live or any(self._seq[i] < 0 for i in live):
            return
        j = min(live, key=lambda i: self._seq[i])
        key = self._bin(self._t[j]) if self.period_s else self._seq[j]
        if key > self._formation_key:
            self._formation_key = key
            self.live.log_formation(self._t[j], at=self._states_at(self._seq[j]))
            self.formations_logged += 1

    def _states_at(self, seq: int) -> FormationState:
        """Every UAV's logged state of step ``seq`` (or the newest before it): a formation
        drawn from one instant, even when a UAV's next step was logged first."""
        n = len(self.ids)
        x, y, psi, age = (np.full(n, math.nan) for _ in range(4))
        target = np.full((n, 2), math.nan)
        for i, hist in enumerate(self._hist):
            older = [k for k in hist if k <= seq]
            if older:
                x[i], y[i], psi[i], age[i], target[i] = hist[max(older)]
        return FormationState(x, y, psi, age, target)

    def _lose(self, uid: int, t_s: float) -> None:
        st = self._pending.pop(uid, None)
        if st is not None:
            self._log_state(st, None)
        self._skipped.pop(uid, None)
        self.lost[uid] = t_s
        log.warning("uav %d lost at t = %.3f s", uid, t_s)
        if not self.closed:
            self.live.log_lost(uid, t_s)
        self._maybe_formation()

    def flush_pending(self) -> None:
        """At the end: log every state still waiting for its command, then each UAV's
        newest state skipped by the rate limit."""
        for uid in list(self._pending):
            self._log_state(self._pending.pop(uid), None)
        for uid in list(self._skipped):
            st = self._skipped.pop(uid)
            if uid not in self.lost:
                self._log_state(st, None)
