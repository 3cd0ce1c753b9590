"""The world's side of the protocol, sans I/O: fed decoded messages, liveliness changes,
launcher replies and ``now``; returns what to send and when it next wants to be woken.

As aioquic's ``QuicConnection`` returns the datagrams to send and ``get_timer()``,
:class:`WorldNode` never touches a socket or a clock: its shell
(:mod:`swarm.runtime.world_proc`) feeds it (``on_*``), performs the actions that
:meth:`WorldNode.poll` returns, and wakes it at :meth:`WorldNode.timer`. A whole run
can be flown in memory with agent cores on a fake bus (tests/test_world_node.py).

Two clocks (docs/PROTOCOL.md, "The two clocks"):

- lockstep: before tick k, its process faults (a kill waits for the launcher's
  confirmation; a restart due at k + 1 waits for the fresh agent's token); then the
  obstacles and poses of every live UAV and the tick; then the commands of tick k of
  every live agent (the tick is sent again after ``RESEND_S`` while one has not
  answered: to every live agent, whose answer is then its two newest states again); then
  the tick is recorded and the world steps;
- realtime: tick k at ``t0 + k dt`` of the shell's clock, on the newest commands.

After the last tick: the agents' fault-layer counters (if the run has faults), the
``done`` tick, and the reports of the agents still up (at most ``REPORT_WAIT_MAX_S``;
an agent whose token goes without one is not waited for). The tick itself,
lost UAVs, stale links and the metrics are :mod:`world.tick`'s and
:mod:`world.ledger`'s, shared with the in-process engine.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarm.core.config import Scenario
from swarm.core.enums import Engine, Mode
from swarm.core.errors import RuntimeFailure
from swarm.core.formation import Formation
from swarm.core.messages import (
    AgentReport,
    CommandReport,
    NeighborsMsg,
    ObstaclesMsg,
    RunConfig,
    TickMsg,
    WorldPose,
)
from world.ledger import RunLedger
from world.metrics import compute_metrics
from world.result import RunResult
from world.sim import WorldSim
from world.tick import Ticker
from world.verdict import Evidence, verdict

log = logging.getLogger(__name__)

REJECT_KINDS = ("state", "cmd", "pose", "obstacles", "neighbors", "tick", "report", "poses", "cmds",
                "states", "unknown")
RESEND_S = 1.0  # lockstep: send tick k again if a live agent has not answered after this
REPORT_WAIT_S = 3.0  # the fault counters' query waits this long
REPORT_WAIT_MAX_S = 20.0  # reports: wait for every agent still up at most this long (a loaded host)
LEFT_GRACE_S = 1.0  # and for the report of one whose token went (a token's end overtakes data)
KILL_WAIT_S = 5.0  # lockstep: wait this long for the launcher's SIGKILL of a process fault
WARN_FIRST = 20  # log the first rejections, then every 1000th


# ------------------------------------------------------------------ actions
@dataclass(frozen=True)
class Send:
    """Put ``msg`` on its key (obstacles and pose: ``uav/<id>/...``; tick: ``world/tick``;
    :class:`PoseRows`: the batched wire's poses, ``group/<ids>/poses``)."""

    msg: ObstaclesMsg | NeighborsMsg | WorldPose | TickMsg | PoseRows


@dataclass(frozen=True)
class PoseRows:
    """Tick ``seq``'s poses of the UAVs at formation indices ``rows`` (in order), as the
    world holds them (:attr:`WorldNode.pose_rows`): row i's pose is the
    :class:`WorldPose` of ``ids[i]`` with ``x_m, y_m = p[i]``, ``psi[i]`` and
    ``obstacles_seq[i]``. One action a tick, not a message per UAV (the shell puts them
    in its agent processes' batches)."""

    seq: int
    t_s: float
    rows: list[int]
    p: list[list[float]]
    psi: list[float]
    obstacles_seq: list[int]

    def poses(self, ids: Sequence[int], rows: Iterable[int] | None = None) -> tuple[WorldPose, ...]:
        """The poses of ``rows`` (default: all of this tick's), each as its own message."""
        k, t, p, psi, obs = self.seq, self.t_s, self.p, self.psi, self.obstacles_seq
        return tuple(WorldPose(int(ids[i]), k, t, p[i][0], p[i][1], psi[i], obs[i])
                     for i in (self.rows if rows is None else rows))

    def columns(self, ids: Sequence[int], rows: Sequence[int]) -> dict[str, list[Any]]:
        """The poses of ``rows`` as the columns of a ``poses`` batch
        (:func:`swarm.wire.codec.encode_poses`), no message made per pose."""
        p, psi, obs = self.p, self.psi, self.obstacles_seq
        return {"uav": [int(ids[i]) for i in rows], "x_m": [p[i][0] for i in rows],
                "y_m": [p[i][1] for i in rows], "psi_rad": [psi[i] for i in rows],
                "obstacles_seq": [int(obs[i]) for i in rows]}


@dataclass(frozen=True)
class AskLauncher:
    """``get swarm/<run>/launcher/<op>/<uav>`` (``op``: kill or restart); answer with
    :meth:`WorldNode.on_launcher_reply`."""

    op: str
    uav: int
    timeout_s: float


@dataclass(frozen=True)
class CollectCounters:
    """``get swarm/<run>/agent/*/faults``; answer with :meth:`WorldNode.on_fault_counters`."""

    timeout_s: float


Action = Send | AskLauncher | CollectCounters

# stages of the run
_STARTING, _FAULTS, _PUBLISH, _COMMANDS, _COLLECT, _REPORTS, _FINISHED = range(7)


class WorldNode:
    """The world of one run of ``s`` over formation ``f``, in ``engine`` (lockstep or
    realtime). ``timeout_s``: every agent's token within this at start-up (and a
    restarted agent's)."""

    def __init__(self, s: Scenario, f: Formation, run: str, engine: Engine, *,
                 timeout_s: float = 60.0, record: bool = True, world_id: str = "",
                 token_grace_s: float = 0.0) -> None:
        if engine not in (Engine.LOCKSTEP, Engine.REALTIME):
            raise ValueError(f"not a multi-process engine: {engine!r}")
        self.s, self.f, self.run, self.engine = s, f, run, engine
        self.lockstep = engine is Engine.LOCKSTEP
        self.timeout_s = float(timeout_s)
        self.sim = WorldSim(s, f, record=record)
        self.ledger = RunLedger(f, reject_kinds=REJECT_KINDS)
        fc = s.faults
        self.track_faults = fc is not None
        self.ticker = Ticker(self.sim, self.ledger,
                             fc.process_schedule(s.dt_s, self.sim.n_ticks) if fc is not None else None)
        n = f.n
        self.ids = self.ledger.ids
        self.index = self.ledger.index
        self.up: set[int] = set()
        self.reports: dict[int, AgentReport] = {}
        self._left: dict[int, float] = {}  # agent -> when its token went after the last tick
        self.cmd = np.zeros((n, 3))
        self.mode = np.full(n, int(Mode.WAITING), dtype=int)
        self.mode[f.root] = int(Mode.LEADER)
        self.target = self.sim.p.copy()
        self.a_m = np.zeros(n)
        self.safety = np.zeros(n, dtype=np.int8) if s.safety.enabled else None
        self.cmd_seq = np.full(n, -1, dtype=np.int64)
        self.pending: set[int] = set()  # lockstep: live agents whose command of tick k is missing
        self._stale_now: dict[int, tuple[int, bool]] = {}  # uav -> (seq, stale) of its state
        # each obstacle with its motion: an agent evaluates it at t_k (docs/PROTOCOL.md)
        self._obs_dicts = [dict(d, id=int(i)) for i, d in
                           zip(self.sim.motion.ids, self.sim.motion.to_dicts(), strict=True)]
        self._last_obs: list[tuple[int, ...] | None] = [None] * n  # sensed set last sent
        self._obs_seq = [0] * n  # seq of the obstacles message in force, per UAV
        self._obs_t = [0.0] * n  # and its time, s
        self.restarting: dict[int, bool] = {}  # a fresh agent asked for -> its token is up
        self._kills: set[int] = set()  # lockstep: kills awaiting the launcher's reply
        self._token_waits: set[int] = set()  # lockstep: restarts awaiting the fresh token
        self._wait_until: float | None = None  # deadline of the current wait
        self._out: list[Action] = []
        # the shell's batched wire: a tick's poses as one PoseRows, not a WorldPose each
        self.pose_rows = False
        self._stage = _STARTING
        self._start_deadline: float | None = None
        self._t0: float | None = None  # realtime: the shell's time of tick 0
        self._clearance: np.ndarray | None = None
        self._sensed: np.ndarray | None = None
        self._sent_sensed: np.ndarray | None = None  # per UAV, the sensed row of its last obstacles
        self.finished_ticks = False  # the last tick is done: agents leaving now are not lost
        self.resends = 0
        self.late_ticks = 0
        self.max_behind_s = 0.0  # realtime: the most a tick was late, s
        self.failure: str | None = None
        self._tick_ended = False  # a tick ended in this poll: the next may start at once
        self.world_id = world_id  # this world's session id (its ``alive/world-id`` token)
        self.second_worlds: list[str] = []  # other worlds seen on this run id
        self.stalled: dict[int, float] = {}  # uav -> t_s when its dead control loop was held lost
        self.stall_s = s.verdict.stall_s
        self._heard = np.zeros(n)  # shell time of each UAV's newest command (realtime)
        self._tick_sent_at = 0.0  # shell time at which the current lockstep tick was sent
        # a token that goes is a lost UAV only if it is not back within this (several
        # routers: a client failing over to another router drops and re-declares its token)
        self.token_grace_s = float(token_grace_s)
        self._gone: dict[int, tuple[float, float]] = {}  # uav -> (shell time, t_s) its token went
        self.outages: list[dict[str, Any]] = []  # tokens that went and came back within the grace
        self.cmd_gaps = np.zeros(n, dtype=np.int64)  # realtime: commands of a tick never received
        # realtime: per UAV the oldest command the world flew, in ticks (tick k on a command
        # of tick cmd_seq: k - cmd_seq; an agent cut off flies its last command ever older)
        self.max_cmd_age = np.zeros(n, dtype=np.int64)

    # ------------------------------------------------------------ status
    @property
    def finished(self) -> bool:
        return self._stage == _FINISHED

    @property
    def k(self) -> int:
        return self.sim.k

    @property
    def ticking(self) -> bool:
        return self._stage not in (_STARTING, _FINISHED)

    def config_reply(self) -> RunConfig:
        return RunConfig(self.run, str(self.engine), self.s.to_toml_dict(), self.s.source,
                         self.f.to_toml_dict(), self.ids, self.k)

    # ------------------------------------------------------------ inputs
    def on_reject(self, kind: str, why: str = "") -> None:
        """A message that failed validation (``kind`` its kind, ``why`` the reason)."""
        kind = kind if kind in REJECT_KINDS else "unknown"
        self.ledger.reject(kind)
        n = sum(self.ledger.rejected.values())
        if n <= WARN_FIRST or n % 1000 == 0:
            log.warning("rejected message (%d so far): %s", n, why or kind)

    def on_message(self, kind: str, msg: Any, *, now: float) -> bool:
        """A decoded message of a UAV (``cmd``, ``state``, ``report``; the rest is only
        validated). True if the node has something to do now (call :meth:`poll`).

        A command or state of a tick not sent yet, a report before the end of the run or a
        second report of a UAV is rejected (counted); a tick means another world ticks on
        this run id."""
        if kind in ("cmd", "state") and msg.seq >= self.k + (1 if self._stage == _COMMANDS else 0):
            self.on_reject(kind, f"{kind} of uav {msg.uav} for tick {msg.seq}, not sent yet")
            return False
        if kind == "cmd":
            return self._on_cmd(msg, now)
        if kind == "state":
            self._stale_now[msg.uav] = (msg.seq, bool(msg.stale))
        elif kind == "report":
            if not self.finished_ticks or msg.uav in self.reports:
                self.on_reject("report", f"report of uav {msg.uav} before the end or twice")
                return False
            self.reports[msg.uav] = msg
            return self._stage == _REPORTS and self._reports_in(now)
        elif kind == "tick":
            self.on_world_id("a second tick publisher", True, now=now)
        return False

    def on_world_id(self, zid: str, alive: bool, *, now: float) -> bool:
        """A world's identity token (``alive/world-id/<zid>``) came or went: another world
        than this one on the run id fails the run."""
        if alive and zid != self.world_id and zid not in self.second_worlds:
            log.error("a second world on run %s: %s", self.run, zid)
            self.second_worlds.append(zid)
        return False

    def on_cmd_columns(self, batch: Any, *, now: float) -> bool:
        """An agent process's commands (a checked ``cmds`` batch as
        :class:`~swarm.wire.codec.CommandColumns`): what :meth:`on_message` does with each
        as a ``cmd``, in their order. Lockstep, every one of the tick gathered from a live
        UAV it waits for (the usual case): stored at once, no message made per UAV."""
        c = batch.cols
        uav, seq = c["uav"], c["seq"]
        if self.lockstep and self._stage == _COMMANDS and uav:
            k, index, alive = self.k, self.index, self.ledger.alive
            rows = [index[u] for u in uav]
            if (all(q == k for q in seq) and all(alive[i] for i in rows)
                    and self.pending.issuperset(uav)):
                self._heard[rows] = now
                self.cmd[rows] = np.column_stack((c["vx_mps"], c["vy_mps"], c["w_radps"]))
                self.mode[rows] = c["mode"]
                self.a_m[rows] = c["a_m"]
                self.target[rows] = np.column_stack((c["target_x_m"], c["target_y_m"]))
                if self.safety is not None:
                    self.safety[rows] = c["safety"]
                self.cmd_seq[rows] = seq
                self.pending.difference_update(uav)
                return not self.pending
        wake = False
        for cmd in batch.entries():
            wake = self.on_message("cmd", cmd, now=now) or wake
        return wake

    def _on_cmd(self, msg: CommandReport, now: float) -> bool:
        i = self.index[msg.uav]
        if not self.ledger.alive[i]:
            return False
        self._heard[i] = now
        if self.lockstep:
            if self._stage != _COMMANDS or msg.seq != self.k or msg.uav not in self.pending:
                return False
            self._store(i, msg)
            self.pending.discard(msg.uav)
            return not self.pending
        if msg.seq >= self.cmd_seq[i]:
            if self.cmd_seq[i] >= 0 and msg.seq > self.cmd_seq[i] + 1:
                self.cmd_gaps[i] += msg.seq - self.cmd_seq[i] - 1
            self._store(i, msg)
        return False

    def _store(self, i: int, msg: CommandReport) -> None:
        self.cmd[i] = (msg.vx_mps, msg.vy_mps, msg.w_radps)
        self.mode[i] = msg.mode
        self.a_m[i] = msg.a_m
        self.target[i] = (msg.target_x_m, msg.target_y_m)
        if self.safety is not None:
            self.safety[i] = msg.safety
        self.cmd_seq[i] = msg.seq

    def on_alive(self, uid: Any, alive: bool, *, now: float) -> bool:
        """A UAV's liveliness token appeared (``alive``) or went away."""
        if not isinstance(uid, int) or uid not in self.index:
            return False
        if alive:
            gone = self._gone.pop(uid, None)
            if gone is not None:  # back within the grace: an outage, not a loss
                self.outages.append({"uav": uid, "t_s": round(gone[1], 6),
                                     "token_gap_ms": round(1e3 * (now - gone[0]), 3)})
                log.warning("uav %d: its token was gone for %.1f ms (a router failover?): not lost",
                            uid, 1e3 * (now - gone[0]))
                self._left.pop(uid, None)
                return False
            if uid in self.restarting:
                log.info("uav %d: the restarted agent is up", uid)
                self.restarting[uid] = True
                self._token_waits.discard(uid)
                return True
            if uid in self.ledger.lost:
                log.warning("uav %d is back but stays lost (only a [[faults.process]] restart "
                            "re-admits a UAV)", uid)
                return False
            self.up.add(uid)
            return self._stage == _STARTING and len(self.up) == len(self.ids)
        if uid in self.up and uid not in self.ledger.lost and not self.finished_ticks:
            if self.token_grace_s > 0.0 and uid not in self._kills:
                self._gone.setdefault(uid, (now, self.sim.t))  # lost if not back in time (poll)
                return True
            self._mark_lost(uid, now)
            return True
        if self.finished_ticks:  # its report may still be on its way (tokens overtake data)
            if self.token_grace_s > 0.0:  # it left if not back within the grace (poll)
                self._gone.setdefault(uid, (now, self.sim.t))
            else:
                self._left.setdefault(uid, now)
        return False

    def on_launcher_reply(self, op: str, uid: int, ok: bool, *, now: float) -> bool:
        """The launcher's answer to :class:`AskLauncher` (``ok``: it did it)."""
        if op == "kill":
            if not ok:
                log.warning("uav %d: the launcher did not confirm its SIGKILL (no launcher? run "
                            "by hand): it is held lost and leaves by itself", uid)
            if uid in self._kills:
                self._kills.discard(uid)
                return True
        elif not ok:
            log.warning("uav %d: the launcher did not restart it: it stays lost", uid)
            self.restarting.pop(uid, None)
            if uid in self._token_waits:
                self._token_waits.discard(uid)
                return True
        return False

    def on_fault_counters(self, links: dict[str, dict[str, int]] | None, *, now: float) -> bool:
        """The agents' fault-layer link counters (None: an invalid reply, counted)."""
        if links is None:
            self.ledger.reject("unknown")
            return False
        self.ledger.add_link_counters(links)
        return False

    def counters_collected(self, *, now: float) -> bool:
        """Every reply to :class:`CollectCounters` is in (or it timed out)."""
        if self._stage == _COLLECT:
            self._send_done(now)
            return True
        return False

    # ------------------------------------------------------------ lost UAVs
    def _mark_lost(self, uid: int, now: float, *, killed: bool = False) -> None:
        i = self.index[uid]
        if killed:
            self.ledger.kill(uid, self.sim.t)
        else:
            self.ledger.lose(uid, self.sim.t)
        self.cmd[i] = 0.0  # a lost UAV hovers
        self.mode[i] = int(Mode.WAITING)
        self.a_m[i] = 0.0
        log.warning("uav %d lost at t = %.3f s (tick %d): its command is zeroed", uid, self.sim.t,
                    self.k)
        if self.pending:
            self.pending.discard(uid)
            if self._stage == _COMMANDS:  # tell the waiting followers now (same tick, new lost)
                self._out.append(Send(self._tick_msg()))

    def _readmit(self, uid: int) -> None:
        """The restarted agent is up: not lost from this tick on; it starts afresh."""
        i = self.index[uid]
        self.restarting.pop(uid, None)
        self.ledger.readmit(uid, self.sim.t)
        self.cmd[i] = 0.0
        self.cmd_seq[i] = -1
        self.a_m[i] = 0.0
        self._last_obs[i] = None  # the fresh process holds no obstacle set: send it again
        self._stale_now.pop(uid, None)
        self._heard[i] = np.inf  # its stall clock starts at the next tick
        log.warning("uav %d: restarted agent taken back at t = %.3f s (tick %d)", uid, self.sim.t,
                    self.k)

    def _ask_restart(self, uid: int, wait: bool) -> None:
        if uid not in self.ledger.lost or uid in self.restarting:
            return
        self.restarting[uid] = False
        self._out.append(AskLauncher("restart", uid, self.timeout_s))
        if wait:
            self._token_waits.add(uid)

    def _kill(self, uid: int, wait: bool) -> None:
        """``[[faults.process]]`` kill: lost now (before the tick is sent: no pose, no wait,
        zero command), and its process SIGKILLed by the launcher."""
        if not self.ledger.is_alive(uid):
            return
        self._mark_lost(uid, 0.0, killed=True)
        self._out.append(AskLauncher("kill", uid, KILL_WAIT_S))
        if wait:
            self._kills.add(uid)

    # ------------------------------------------------------------ outputs
    def _tick_msg(self, done: bool = False) -> TickMsg:
        return TickMsg(self.sim.k, self.sim.t, tuple(sorted(self.ledger.lost)), done,
                       self.ticker.resilience.rejoining_ids)

    def _send_tick(self, *, only: set[int] | None = None) -> None:
        """Tick k: the obstacles of every live UAV whose sensed set changed (all of them
        again for ``only``: a repeat), every pose, then the tick."""
        sim, sensed = self.sim, self._sensed
        assert sensed is not None
        k, t = sim.k, sim.t
        p, psi = sim.p, sim.psi
        alive = self.ledger.alive
        out = self._out
        nb = sim.sense_neighbors()  # the safety filter's input, when it is on
        if nb is not None:
            ni, nj = nb
            ids = np.asarray(self.ids)
            cut = np.searchsorted(ni, np.arange(len(self.ids) + 1))
        # the rows whose sensed set differs from the one last sent: only those are read
        sent = self._sent_sensed
        if sent is None or sent.shape != sensed.shape:  # the first tick: every row is read
            sent = self._sent_sensed = np.zeros_like(sensed)
            moved = [True] * len(self.ids)
        else:
            moved = (sensed != sent).any(axis=1).tolist()
        pl, psil, live = p.tolist(), psi.tolist(), alive.tolist()
        rows: list[int] | None = [] if self.pose_rows else None
        for i, uid in enumerate(self.ids):
            if not live[i] or (only is not None and uid not in only):
                continue
            last = self._last_obs[i]
            seen: tuple[int, ...] = ()
            if moved[i] or last is None:
                if sensed.shape[1]:
                    seen = tuple(np.flatnonzero(sensed[i]).tolist())
                    sent[i] = sensed[i]
            else:
                seen = last
            if seen != last or only is not None:
                if seen != last:
                    self._last_obs[i] = seen
                    self._obs_seq[i] = k
                    self._obs_t[i] = t
                obs = tuple(self._obs_dicts[m] for m in seen)
                out.append(Send(ObstaclesMsg(uid, self._obs_seq[i], self._obs_t[i], obs)))
            if nb is not None:
                js = nj[cut[i]:cut[i + 1]]
                out.append(Send(NeighborsMsg(uid, k, t, tuple(ids[js].tolist()),
                                             tuple(p[js].ravel().tolist()),
                                             tuple(sim.v[js].ravel().tolist()))))
            if rows is not None:
                rows.append(i)
            else:
                out.append(Send(WorldPose(uid, k, t, pl[i][0], pl[i][1], psil[i], self._obs_seq[i])))
        if rows is not None:
            out.append(Send(PoseRows(k, t, rows, pl, psil, list(self._obs_seq))))
        out.append(Send(self._tick_msg()))

    def _stale_rows(self) -> np.ndarray:
        """Tick k: live followers whose state of seq k names a stale leader (the state is
        published before the command, so in lockstep it is here by now)."""
        stale = np.zeros(len(self.ids), dtype=bool)
        for i, uid in enumerate(self.ids):
            got = self._stale_now.get(uid)
            if got is not None:
                stale[i] = got[1] if not self.lockstep or got[0] == self.k else False
        return stale

    def _finish_tick(self, behind_s: float = 0.0) -> None:
        self._tick_ended = True
        k = self.k
        if not self.lockstep and k > 0:
            age = np.where(self.ledger.alive & (self.cmd_seq >= 0), k - self.cmd_seq, 0)
            np.maximum(self.max_cmd_age, age, out=self.max_cmd_age)
        self.ticker.finish(self.cmd, self.mode, self.target, self.a_m, self._clearance,
                           stale=self._stale_rows() if self.track_faults else None,
                           safety=None if self.safety is None else self.safety.copy())
        if k % 500 == 0:
            if self.lockstep:
                log.info("tick %d / %d", k, self.sim.n_ticks)
            else:
                log.info("tick %d / %d (%.1f ms behind the wall clock)", k, self.sim.n_ticks,
                         behind_s * 1e3)

    # ------------------------------------------------------------ the state machine
    def timer(self) -> float | None:
        """When the node next wants :meth:`poll` called without new input (shell's clock, s);
        -inf: at once (a tick ended: the shell yields to its loop, then polls again)."""
        if self._tick_ended and self._stage != _FINISHED:
            return -math.inf
        t = self._timer()
        if self._gone and self._stage != _FINISHED:
            due = min(g[0] for g in self._gone.values()) + self.token_grace_s
            return due if t is None else min(t, due)
        return t

    def _timer(self) -> float | None:
        if self._stage == _STARTING:
            return self._start_deadline
        if self._stage == _PUBLISH and not self.lockstep and self._t0 is not None:
            return self._t0 + self.k * self.sim.dt
        if self._stage == _REPORTS and self._wait_until is not None:
            ends = [self._left[u] + LEFT_GRACE_S for u in self._pending_reports() if u in self._left]
            return min([self._wait_until, *ends])
        return self._wait_until

    def poll(self, now: float) -> list[Action]:
        """Advance as far as the inputs allow at ``now``, at most to the end of one tick (so
        that the shell's loop runs between ticks); the actions to perform, in order."""
        self._tick_ended = False
        if self._gone:
            self._expire_gone(now)
        while not self._tick_ended and self._step(now):
            pass
        out, self._out = self._out, []
        return out

    def _step(self, now: float) -> bool:
        """One stage transition if it can happen now; True if it did."""
        st = self._stage
        if st == _STARTING:
            if self._start_deadline is None:
                self._start_deadline = now + self.timeout_s
            if len(self.up) == len(self.ids):
                log.info("all %d agents up", len(self.ids))
                self._t0 = now
                self._heard[:] = now
                self._stage = _FAULTS
                return True
            if now >= self._start_deadline:
                missing = [u for u in self.ids if u not in self.up]
                self.failure = (f"start-up: agents {missing} did not come up within "
                                f"{self.timeout_s:g} s (no token under swarm/{self.run}/alive/uav/)")
                self._stage = _FINISHED
            return False
        if st == _FAULTS:
            if self.ticker.done:
                self._end(now)
                return True
            if self.lockstep:
                return self._faults_lockstep(now)
            self._stage = _PUBLISH
            return True
        if st == _PUBLISH:
            behind = 0.0
            if not self.lockstep:
                assert self._t0 is not None
                due = self._t0 + self.k * self.sim.dt
                if now < due:
                    return False
                behind = now - due
                if behind > self.sim.dt:
                    self.late_ticks += 1
                self.max_behind_s = max(self.max_behind_s, behind)
                self._faults_realtime()
                self._stalls_realtime(now)
            self.ticker.begin()  # re-parenting: U(k) = lost | rejoining, in the tick
            self._clearance, self._sensed = self.sim.sense()
            self._send_tick()
            if self.lockstep:
                self.pending = {u for i, u in enumerate(self.ids) if self.ledger.alive[i]}
                self._wait_until = now + min(RESEND_S, self.stall_s)
                self._tick_sent_at = now
                self._stage = _COMMANDS
            else:
                self._finish_tick(behind)
                self._stage = _FAULTS
            return True
        if st == _COMMANDS:
            if not self.pending:
                self._wait_until = None
                self._finish_tick()
                self._stage = _FAULTS
                return True
            if self._wait_until is not None and now >= self._wait_until:
                if now - self._tick_sent_at >= self.stall_s - 1e-9:
                    for uid in sorted(self.pending):
                        self._stall(uid, now)
                    return True
                self.resends += 1
                log.warning("tick %d: no command yet from %s after %.1f s: sending the tick again",
                            self.k, sorted(self.pending), now - self._tick_sent_at)
                # to every live agent: one that answered publishes its two newest states
                # again, which a pending follower may lack (lost in a router that died)
                self._send_tick(only={u for i, u in enumerate(self.ids) if self.ledger.alive[i]})
                self._wait_until = min(now + RESEND_S, self._tick_sent_at + self.stall_s)
            return False
        if st == _COLLECT:
            return False  # the shell calls counters_collected
        if st == _REPORTS:
            if self._reports_in(now) or (self._wait_until is not None and now >= self._wait_until):
                missing = [u for u in self.ids if u not in self.reports and u not in self.ledger.lost]
                if missing:
                    log.warning("no end-of-run report from %s", missing)
                self._wait_until = None
                self._stage = _FINISHED
            return False
        return False

    def _expire_gone(self, now: float) -> None:
        """Tokens gone for longer than the grace: their UAVs are lost now; after the last
        tick, an agent that left when its token went."""
        for uid, (since, _t) in sorted(self._gone.items()):
            if now - since < self.token_grace_s:
                continue
            del self._gone[uid]
            if self.finished_ticks:
                self._left.setdefault(uid, since)
            elif uid not in self.ledger.lost:
                self._mark_lost(uid, now)

    def _faults_lockstep(self, now: float) -> bool:
        """Before tick k is sent: its kills and restarts (as the in-process engine at t_k),
        and, for a restart due at tick k + 1, the fresh agent started and awaited now, so it
        is subscribed when its leaders publish the states of seq k it will step on."""
        if self._wait_until is None:  # first visit of this tick
            k = self.k
            for kind, uid in self.ticker.due():
                if kind == "kill":
                    self._kill(uid, wait=True)
                elif uid in self.ledger.lost and self.restarting.get(uid):
                    self._readmit(uid)
            for kind, uid in self.ticker.due(k + 1):
                if kind == "restart":
                    self._ask_restart(uid, wait=True)
            if not (self._kills or self._token_waits):
                self._stage = _PUBLISH
                return True
            self._wait_until = now + max(KILL_WAIT_S + 1.0 if self._kills else 0.0,
                                         self.timeout_s if self._token_waits else 0.0)
        if self._kills or self._token_waits:
            if now < self._wait_until:
                return False
            for uid in sorted(self._token_waits):
                log.warning("uav %d: no restarted agent within %g s: it stays lost", uid,
                            self.timeout_s)
                self.restarting.pop(uid, None)
            self._kills.clear()
            self._token_waits.clear()
        self._wait_until = None
        self._stage = _PUBLISH
        return True

    def _stall(self, uid: int, now: float) -> None:
        """A live agent that commands nothing for ``stall_s``: its process may be up, its
        control loop is dead: held lost (its UAV hovers) and said so in the verdict."""
        log.error("uav %d: no command for %.1f s: its control loop is held dead (lost)", uid,
                  self.stall_s)
        self.stalled[uid] = round(self.sim.t, 9)
        self._mark_lost(uid, now)
        self.ledger.event(self.sim.t, f"uav {uid}: no command for {self.stall_s:g} s: held lost")

    def _stalls_realtime(self, now: float) -> None:
        for i, uid in enumerate(self.ids):
            if self._heard[i] == np.inf:
                self._heard[i] = now
            elif self.ledger.alive[i] and now - self._heard[i] > self.stall_s:
                self._stall(uid, now)

    def _faults_realtime(self) -> None:
        """Kills and restart requests at the wall time of their tick; a restarted agent is
        taken back at the first tick after its token is up."""
        for uid, up in list(self.restarting.items()):
            if up:
                self._readmit(uid)
        for kind, uid in self.ticker.due():
            if kind == "kill":
                self._kill(uid, wait=False)
            elif kind == "restart":
                self._ask_restart(uid, wait=False)

    def _end(self, now: float) -> None:
        log.info("%d ticks done, %d resent, lost %s", self.k, self.resends, self.ledger.lost or "none")
        if self.track_faults:
            self._out.append(CollectCounters(REPORT_WAIT_S))
            self._stage = _COLLECT
        else:
            self._send_done(now)

    def _send_done(self, now: float) -> None:
        self.finished_ticks = True
        self._out.append(Send(self._tick_msg(done=True)))
        self._wait_until = now + REPORT_WAIT_MAX_S
        self._stage = _REPORTS

    def _pending_reports(self) -> list[int]:
        return [u for u in self.ids if u not in self.reports and u not in self.ledger.lost]

    def _reports_in(self, now: float) -> bool:
        """Every UAV reported, is held lost, or left ``LEFT_GRACE_S`` ago without a report
        (which the verdict then names): nothing more to wait for."""
        return all(u in self._left and now >= self._left[u] + LEFT_GRACE_S for u in self._pending_reports())

    # ------------------------------------------------------------ result
    def result(self, runtime: dict[str, Any]) -> RunResult:
        """The run's result; ``runtime`` is the shell's measurements (``metrics.json``
        ``runtime``; the agents' reports are added here)."""
        rec = self.sim.recorder
        assert rec is not None
        rec.trim()
        s, f = self.s, self.f
        metrics = compute_metrics(rec, f, d_safe_m=s.avoidance.d_safe_m, cfg=s.metrics, safety=s.safety.enabled,
                                  radius_m=s.uav_radius_m)
        led = self.ledger.extra(s.dt_s, self.sim.n_ticks, faulted=self.track_faults)
        ev = Evidence(self.ids, self.sim.n_ticks, lost=list(self.ledger.lost_log), killed=set(self.ledger.killed),
                      stalled=dict(self.stalled), reports=dict(self.reports), late_ticks=self.late_ticks,
                      behind_s=self.max_behind_s, second_world=list(self.second_worlds),
                      rejected=sum(self.ledger.rejected.values())
                      + sum(r.rejected for r in self.reports.values()), outages=list(self.outages))
        extra: dict[str, Any] = {"verdict": verdict(ev, s.verdict), "lost": led.pop("lost"),
                                 "rejected_messages": led.pop("rejected_messages"),
                                 "runtime": {**runtime, **self.runtime_stats()}}
        extra.update(led)
        res = self.ticker.resilience
        if res.log:
            extra["reparenting"] = res.extra(rec.t, rec.deviation, s.metrics.converged_m)
        return RunResult(s, f, rec, metrics, str(self.engine), self.sim.motion.to_dicts(), extra)

    def runtime_stats(self) -> dict[str, Any]:
        """What the node knows of the runtime: ticks, resends, late ticks, and a summary of
        every agent's report."""
        agents: dict[str, Any] = {}
        lat: list[float] = []
        rx: list[float] = []
        for uid in self.ids:
            r = self.reports.get(uid)
            if r is None:
                continue
            lat.extend(r.latency_us)
            rx.extend(r.rx_latency_us)
            agents[str(uid)] = {
                "steps": r.steps, "deadline_misses": r.deadline_misses,
                "step_p99_ms": round(r.step_p99_ms, 6), "cpu_s": round(r.cpu_s, 3),
                "rss_mb": round(r.rss_mb, 2), "rejected": r.rejected, "corrupted": r.corrupted,
                "superseded": r.superseded,
                "loop_cpu_pct": round(100.0 * r.loop_cpu_s / r.loop_s, 2) if r.loop_s > 0 else None,
            }
        return {
            "ticks": int(self.sim.k),
            "resent_ticks": self.resends,
            "late_ticks": self.late_ticks,
            "max_behind_s": round(self.max_behind_s, 6),
            "leader_state_latency_us": _pcts(np.asarray(lat)),  # publish -> the follower's loop takes it
            "leader_state_rx_latency_us": _pcts(np.asarray(rx)),  # publish -> the follower's process
            "agents": agents,
            **({"outage": self.outage_stats()} if self.outages or self.token_grace_s > 0.0 else {}),
        }

    def outage_stats(self) -> dict[str, Any]:
        """Several routers (a token grace): the tokens that went and came back (when, and
        for how long: a process's reconnection as the world saw it), and per UAV the
        commands of ticks never received and the oldest command flown (realtime)."""
        gaps = {str(u): int(g) for u, g in zip(self.ids, self.cmd_gaps.tolist(), strict=True) if g}
        return {"token_grace_s": self.token_grace_s, "tokens_back": list(self.outages),
                "reconnect_ms_max": max((o["token_gap_ms"] for o in self.outages), default=None),
                "commands_missed": gaps, "commands_missed_total": int(self.cmd_gaps.sum()),
                "max_command_age_ms": {str(u): round(1e3 * a * self.sim.dt, 3)
                                       for u, a in zip(self.ids, self.max_cmd_age.tolist(), strict=True)}
                if not self.lockstep else None}

    def check(self) -> None:
        """Raise :class:`RuntimeFailure` if the run failed (start-up)."""
        if self.failure is not None:
            raise RuntimeFailure(self.failure)


def _pcts(a: np.ndarray) -> dict[str, Any] | None:
    if not a.size:
        return None
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 1),
            "p99": round(float(np.percentile(a, 99)), 1)}
