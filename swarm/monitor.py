"""``swarm monitor``: watch a running multi-process swarm live in Rerun.

    swarm monitor --connect tcp/127.0.0.1:7447                   # the only run on the router
    swarm monitor --connect tcp/10.0.0.5:7447 --run demo --serve  # print a URL for viewers
    swarm monitor --connect tcp/127.0.0.1:7447 --save live.rrd

A separate process with its own zenoh **client** session (explicit endpoint,
multicast scouting and gossip off, :mod:`swarm.transport`). It only listens:
it subscribes to ``swarm/<run>/**`` and to the run's liveliness tokens, asks
the world's ``world/config`` queryable for the scenario and formation (as an
agent does), and never publishes on the run's keys nor declares a liveliness
token, so it can attach and detach at any moment without the world or the
agents noticing. Every payload is decoded by :mod:`swarm.codec`; invalid ones
are dropped and counted per kind.

What it logs goes through :class:`swarm.rerun_log.LiveLogger`, so a live view
and a saved ``recording.rrd`` have the same entities (docs/RERUN.md), all on
the ``sim_time`` timeline taken from the message stamps (``t_s``):

- a UAV's state message (position, heading, mode, A) is logged when the
  command of the same step arrives (it carries the target p*, hence the
  tracking error), or unmatched when the UAV's next state arrives first; at
  most once per ``1 / rate_hz`` of simulated time in bins shared by every UAV
  (Rerun's Python logging costs about 1.5 ms per state), plus every mode
  switch and the newest state at the end;
- the slots, targets, virtual leaders, links and deviations are logged once
  every live UAV has logged a state of a new step (or bin), so they are drawn
  from one instant (in lockstep exactly the run's own deviations);
- a UAV is lost when the world's tick lists it (the world declares it lost when
  its liveliness token goes away before the end of the run and says so in its
  next tick; the monitor follows the world rather than racing it).

The monitor ends by itself when the world announces the end of the run (a tick
with ``done``) or its liveliness token goes away, and on SIGINT or SIGTERM; in
each case it flushes and closes its sinks (a saved .rrd is complete) and exits
with status 0. Protocol on stdout, one line each: ``ready <run> <where>`` once
it is subscribed and logging (``<where>``: the gRPC URL, the .rrd path or
``viewer``), and ``summary <json>`` at the end (counts of messages received and
rejected per kind, why it ended). Everything else goes to stderr.

This module is imported by ``swarm``'s CLI for every command, so rerun, zenoh
and numpy are imported only when a monitor starts.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import importlib
import json
import logging
import math
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import ConfigError, DecodeError, RuntimeFailure

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb
    import zenoh

    from .codec import CommandReport, RunConfig
    from .config import Scenario
    from .formation import Formation
    from .messages import StateMsg, TickMsg
    from .transport import Keys, Mesh

log = logging.getLogger(__name__)

MODES = ("spawn", "serve", "save")
DEFAULT_GRPC_PORT = 9876  # Rerun's own default
DEFAULT_TIMEOUT_S = 30.0
DEFAULT_RATE_HZ = 25.0  # a live view needs no more; each logged state costs about 1.5 ms CPU
FINISH_GRACE_S = 1.0  # after ``done``: wait at most this for the last steps' messages
QUERY_TIMEOUT_S = 1.0  # one config / liveliness query
PUMP_SLICE_S = 0.02  # feed the core at most this long before yielding to the event loop
BIND_WAIT_S = 3.0  # the gRPC server must be listening within this
REJECT_KINDS = ("state", "cmd", "pose", "obstacles", "tick", "report", "unknown")
RECEIVE_KINDS = ("state", "cmd", "pose", "obstacles", "tick", "report")
WARN_FIRST = 20  # log the first rejections, then every 1000th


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
    from .codec import resolve_config

    s, f = resolve_config(cfg)
    return RunSetup(cfg.run, cfg.engine, s, f, [dict(vars(o)) for o in s.obstacle])


def expected_bounds(setup: RunSetup, samples: int = 200) -> rrb.VisualBounds2D:
    """Map bounds for a run not flown yet: the root's reference trajectory over the
    scenario's duration with every nominal slot around it, and the obstacles."""
    import numpy as np

    from world import trajectory as traj
    from world.metrics import nominal_slots

    from .rerun_log import map_bounds, obstacle_set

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
    :class:`~swarm.rerun_log.LiveLogger`. Time comes from the messages only.
    Not thread-safe: call it from one thread (the shell's event loop)."""

    def __init__(self, keys: Keys, setup: RunSetup, rec: rr.RecordingStream, *,
                 rate_hz: float = 0.0, static: bool = True) -> None:
        from .rerun_log import LiveLogger

        self.keys = keys
        self.setup = setup
        f = setup.formation
        self.ids = tuple(int(u) for u in f.ids)
        self.index = {uid: i for i, uid in enumerate(self.ids)}
        self.leaders = {uid: tuple(sorted({int(x) for x in f.leaders[i]}))
                        for i, uid in enumerate(self.ids)}
        self.live = LiveLogger(rec, f, setup.obstacles, static=static)
        self.received = dict.fromkeys(RECEIVE_KINDS, 0)
        self.rejected = dict.fromkeys(REJECT_KINDS, 0)
        self.lost: dict[int, float] = {}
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
        from . import codec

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
        elif kind == "tick":
            self._on_tick(msg)
        # pose, obstacles, report: validated and counted; the state and the world's
        # config already hold what is drawn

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
        self.live.log_state(msg.uav, msg.t_s, msg.x_m, msg.y_m, msg.psi_rad, msg.mode, msg.a_m,
                            age_s=self._age_s(msg), target=target)
        self.states_logged += 1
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
            self.live.log_formation(self._t[j])
            self.formations_logged += 1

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


# ------------------------------------------------------------------ Rerun sinks
@dataclass
class Sinks:
    """Where the monitor's recording goes: a spawned viewer, a gRPC server, a file."""

    spawn: bool = False
    serve: bool = False
    save: Path | None = None
    grpc_port: int = DEFAULT_GRPC_PORT  # --serve: 0 lets the OS choose
    bind: str = "0.0.0.0"  # --serve: address the gRPC server listens on
    web_port: int | None = None  # --serve: also serve the web viewer here (0: any)
    viewer_port: int = DEFAULT_GRPC_PORT  # --spawn: the spawned viewer's port

    def check(self) -> None:
        if self.spawn and self.serve:
            raise ConfigError("swarm monitor", "--spawn/--serve", "choose one of them")
        if not (self.spawn or self.serve or self.save):
            raise ConfigError("swarm monitor", "mode", "nothing to do: --spawn, --serve or --save")
        if self.web_port is not None and not self.serve:
            raise ConfigError("swarm monitor", "--web-port", "needs --serve")

    def describe(self) -> str:
        return ", ".join(n for n, on in (("viewer", self.spawn), ("gRPC", self.serve),
                                          (str(self.save), self.save is not None)) if on)


def has_display() -> bool:
    if sys.platform != "linux":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _listening_ports() -> set[int]:
    import psutil

    return {c.laddr.port for c in psutil.Process().net_connections(kind="tcp")
            if c.status == psutil.CONN_LISTEN}


def _rerun_executable() -> str | None:
    cand = Path(sys.executable).parent / "rerun"
    return str(cand) if cand.exists() else None


@dataclass
class Opened:
    rec: rr.RecordingStream
    where: str  # the ready line's <where>: gRPC URL, .rrd path or "viewer"
    url: str | None = None  # --serve: what a viewer connects to
    web_url: str | None = None


def open_recording(run: str, sinks: Sinks, bp: rrb.Blueprint | None = None) -> Opened:
    """A recording stream of its own (application ``bearing-swarm``, recording id = the run
    id) on the sinks asked for, with the blueprint as default."""
    import rerun as rr

    from .rerun_log import APP_ID

    sinks.check()
    rec = rr.RecordingStream(APP_ID, recording_id=run)
    targets: list[Any] = []
    where = ""
    url = web_url = None
    before = _listening_ports() if sinks.serve else set()
    if sinks.spawn:
        if not has_display():
            raise RuntimeFailure("--spawn: no display (DISPLAY/WAYLAND_DISPLAY unset); use "
                                 "--serve and connect a viewer, or --save FILE")
        rr.spawn(port=sinks.viewer_port, connect=False, executable_path=_rerun_executable(),
                 recording=rec)
        targets.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{sinks.viewer_port}/proxy"))
        where = "viewer"
    if sinks.serve:
        targets.append(rr.GrpcServerSink(sinks.bind, sinks.grpc_port))
    if sinks.save is not None:
        Path(sinks.save).parent.mkdir(parents=True, exist_ok=True)
        targets.append(rr.FileSink(str(sinks.save)))
        where = where or str(sinks.save)
    rec.set_sinks(*targets, default_blueprint=bp)
    if bp is not None and (sinks.spawn or sinks.serve):
        rec.send_blueprint(bp)  # active at once in a viewer that holds an older one
    if sinks.serve:
        port = _bound_port(before, sinks.grpc_port)
        if port is None:
            rec.disconnect()
            raise RuntimeFailure(f"--serve: no gRPC server on {sinks.bind}:{sinks.grpc_port} "
                                 f"(port in use? choose another with --grpc-port)")
        host = "127.0.0.1" if sinks.bind in ("0.0.0.0", "::") else sinks.bind
        url = f"rerun+http://{host}:{port}/proxy"
        where = url
        if sinks.web_port is not None:
            before_web = _listening_ports()
            rr.serve_web_viewer(web_port=sinks.web_port, open_browser=False, connect_to=url)
            wport = sinks.web_port or _bound_port(before_web, 0)
            web_url = f"http://{host}:{wport}/?url={url}" if wport else None
    return Opened(rec, where, url, web_url)


def _bound_port(before: set[int], want: int) -> int | None:
    """The port a server just started in this process listens on (``want``, or the one new
    port if ``want`` is 0)."""
    deadline = time.monotonic() + BIND_WAIT_S
    while True:
        new = _listening_ports() - before
        if want and want in new:
            return want
        if not want and len(new) == 1:
            return next(iter(new))
        if time.monotonic() > deadline:
            return None
        time.sleep(0.01)  # polls a server starting in this very process


def send_run_info(rec: rr.RecordingStream, setup: RunSetup) -> None:
    """Recording name and the ``run`` property, as :func:`swarm.recording.write_recording`."""
    import rerun as rr

    s = setup.scenario
    rec.send_recording_name(f"{setup.run} (live)")
    rec.send_property("run", rr.AnyValues(
        scenario=s.name, engine=setup.engine, seed=int(s.seed), dt_s=float(s.dt_s),
        duration_s=float(s.duration_s), n_uav=int(setup.formation.n)))


# ------------------------------------------------------------------ discovery
def _run_of_alive_key(key: str) -> tuple[str, str] | None:
    """``(run, "world" | "uav <id>")`` of a liveliness key ``swarm/<run>/alive/...``."""
    from .transport import ROOT

    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT or parts[2] != "alive":
        return None
    if parts[3:] == ["world"]:
        return parts[1], "world"
    if len(parts) == 5 and parts[3] == "uav":
        return parts[1], f"uav {parts[4]}"
    return None


def list_runs(session: zenoh.Session, timeout_s: float = QUERY_TIMEOUT_S) -> dict[str, set[str]]:
    """Run id -> who holds a liveliness token in it now (blocking: run it in a thread)."""
    from .transport import ROOT

    out: dict[str, set[str]] = {}
    for rep in session.liveliness().get(f"{ROOT}/*/alive/**", timeout=timeout_s):
        if rep.ok is None:
            continue
        got = _run_of_alive_key(str(rep.ok.key_expr))
        if got is not None:
            out.setdefault(got[0], set()).add(got[1])
    return out


def pick_run(runs: dict[str, set[str]], where: str) -> str | None:
    """The only run with a world, None if there is none; error if there are several."""
    with_world = sorted(r for r, who in runs.items() if "world" in who)
    if len(with_world) == 1:
        return with_world[0]
    if len(with_world) > 1:
        raise RuntimeFailure(f"several runs on {where}: {', '.join(with_world)}; "
                             f"choose one with --run")
    return None


async def discover_run(session: zenoh.Session, where: str, timeout_s: float) -> str:
    """The id of the only run on the router (its world's liveliness token), waiting up to
    ``timeout_s`` for one to appear."""
    from .transport import ROOT

    loop = asyncio.get_running_loop()
    appeared = asyncio.Event()

    def cb(sample: Any) -> None:  # zenoh thread: hand over, never block
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(appeared.set)

    sub = session.liveliness().declare_subscriber(f"{ROOT}/*/alive/world", cb, history=False)
    try:
        deadline = loop.time() + timeout_s
        while True:
            appeared.clear()
            runs = await asyncio.to_thread(list_runs, session)
            run = pick_run(runs, where)
            if run is not None:
                log.info("run %s found on %s", run, where)
                return run
            left = deadline - loop.time()
            if left <= 0:
                others = f" (tokens without a world: {', '.join(sorted(runs))})" if runs else ""
                raise RuntimeFailure(f"no run found on {where} within {timeout_s:g} s: no "
                                     f"liveliness token {ROOT}/<run>/alive/world{others}; is the "
                                     f"world running? (or pass --run)")
            log.info("no run on %s yet; waiting up to %.0f s", where, left)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(appeared.wait(), left)
    finally:
        with contextlib.suppress(Exception):
            sub.undeclare()


# ------------------------------------------------------------------ the asyncio shell
@dataclass
class MonitorOptions:
    connect: Sequence[str]
    run: str | None = None  # None: discover the only run on the router
    sinks: Sinks = field(default_factory=Sinks)
    timeout_s: float = DEFAULT_TIMEOUT_S  # discovery, the world, its config
    rate_hz: float = DEFAULT_RATE_HZ  # states logged per UAV per simulated second (0: all)
    stay: bool = False  # --serve: keep serving after the run until SIGINT/SIGTERM


@dataclass
class MonitorResult:
    reason: str  # "done" | "world gone" | "signal <n>"
    summary: dict[str, Any]


Ready = Callable[[str, Opened], None]


class MonitorShell:
    """Zenoh and Rerun around a :class:`MonitorCore`."""

    def __init__(self, opts: MonitorOptions, on_ready: Ready | None = None) -> None:
        self.opts = opts
        self.on_ready = on_ready
        self.loop = asyncio.get_running_loop()
        self.changed = asyncio.Event()
        self.core: MonitorCore | None = None
        self.mesh: Mesh | None = None
        self.opened: Opened | None = None
        self.world_up = asyncio.Event()
        self.stop_signal = 0
        # Samples and liveliness changes in arrival order. The transport's handlers only
        # append here; :meth:`_pump` feeds the core in slices of at most PUMP_SLICE_S, so
        # that a monitor falling behind a fast run still yields to signals and timers.
        self._q: collections.deque[tuple[bool, str, Any]] = collections.deque()
        self._wake = asyncio.Event()
        self.backlog_max = 0

    def _on_alive(self, key: str, alive: bool) -> None:
        assert self.mesh is not None
        if self.mesh.keys.parse_alive(key) == "world" and alive:
            self.world_up.set()
        self._q.append((False, key, alive))
        self._wake.set()

    def _on_data(self, key: str, payload: bytes) -> None:
        self._q.append((True, key, payload))
        self._wake.set()

    async def _pump(self) -> None:
        core = self.core
        assert core is not None
        q = self._q
        while True:
            await self._wake.wait()
            self._wake.clear()
            self.backlog_max = max(self.backlog_max, len(q))
            t0 = time.perf_counter()
            while q:
                is_data, key, value = q.popleft()
                if is_data:
                    core.on_data(key, value)
                else:
                    core.on_alive(key, value)
                if time.perf_counter() - t0 > PUMP_SLICE_S:
                    await asyncio.sleep(0)
                    t0 = time.perf_counter()
            if core.ended:  # wake the shell: the run is over (or settling)
                self.changed.set()

    async def _fetch_config(self, deadline: float) -> RunSetup:
        from . import codec
        from .transport import get_blocking

        mesh = self.mesh
        assert mesh is not None
        last = "no reply"
        while True:
            left = deadline - self.loop.time()
            if left <= 0:
                raise RuntimeFailure(f"no valid config from the world on {mesh.keys.config}: "
                                     f"{last}")
            replies = await asyncio.to_thread(get_blocking, mesh.session, mesh.keys.config,
                                              min(QUERY_TIMEOUT_S, left))
            for p in replies:
                try:
                    return parse_config(codec.decode("config", p))
                except DecodeError as e:
                    last = str(e)
                    log.warning("invalid config reply: %s", e)
            if not replies:
                await asyncio.sleep(min(0.2, max(0.0, deadline - self.loop.time())))

    async def run(self) -> MonitorResult:
        from .transport import Keys, Mesh, open_session

        opts = self.opts
        where = ", ".join(opts.connect)
        loop = self.loop
        deadline = loop.time() + opts.timeout_s
        # rerun takes about a second to import: meanwhile, connect and find the run
        rerun_import = loop.create_task(asyncio.to_thread(importlib.import_module, "rerun"))
        session = await asyncio.to_thread(open_session, mode="client", connect=opts.connect)
        try:
            run = opts.run or await discover_run(session, where, opts.timeout_s)
            keys = Keys(run)
        except BaseException:
            session.close()
            raise
        mesh = self.mesh = Mesh(session, keys, loop)
        pump: asyncio.Task[None] | None = None
        try:
            mesh.watch_liveliness(keys.alive_all, self._on_alive)
            with contextlib.suppress(TimeoutError):  # the token's history: at once if it is up
                await asyncio.wait_for(self.world_up.wait(), 0.5)
            if not self.world_up.is_set():
                log.info("waiting for the world of run %s (token %s)", run, keys.alive_world)
                try:
                    await asyncio.wait_for(self.world_up.wait(),
                                           max(0.0, deadline - loop.time()))
                except TimeoutError:
                    raise RuntimeFailure(f"no world for run {run!r} on {where} within "
                                         f"{opts.timeout_s:g} s (no token {keys.alive_world})"
                                         ) from None
            setup = await self._fetch_config(deadline)
            await rerun_import
            from .rerun_log import blueprint

            self.opened = open_recording(run, opts.sinks, blueprint(expected_bounds(setup)))
            send_run_info(self.opened.rec, setup)
            core = self.core = MonitorCore(keys, setup, self.opened.rec, rate_hz=opts.rate_hz)
            pump = loop.create_task(self._pump())
            mesh.subscribe(keys.all, self._on_data)
            self._wake.set()  # the liveliness news queued so far
            log.info("monitoring run %s (%s, %s, %d UAVs) on %s -> %s", run, setup.engine,
                     setup.scenario.name, setup.formation.n, where, opts.sinks.describe())
            if self.on_ready is not None:
                self.on_ready(run, self.opened)
            while not core.ended:
                self.changed.clear()
                await self.changed.wait()
            reason = "done" if core.done else "world gone"
            end = loop.time() + FINISH_GRACE_S
            while core.done and not core.settled() and loop.time() < end:
                self.changed.clear()  # the last step's messages may still be in flight
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.changed.wait(), end - loop.time())
            self._close_mesh()
            pump.cancel()
            core.flush_pending()
            if self.backlog_max > 1000:
                log.info("at most %d messages waited to be logged", self.backlog_max)
            if opts.stay and opts.sinks.serve:
                log.info("run over; still serving %s until SIGINT/SIGTERM", self.opened.url)
                await asyncio.Event().wait()
            return MonitorResult(reason, core.summary())
        finally:
            if pump is not None:
                pump.cancel()
            self._close_mesh()
            self._close_rec()

    def _close_mesh(self) -> None:
        if self.mesh is not None:
            self.mesh.close()
            self.mesh = None

    def _close_rec(self) -> None:
        if self.core is not None and not self.core.closed:
            with contextlib.suppress(Exception):  # stopped mid-run: what is held still counts
                self.core.flush_pending()
            self.core.closed = True
        if self.opened is not None:
            rec, self.opened = self.opened.rec, None
            try:
                rec.flush(timeout_sec=10.0)
            except Exception as e:  # a viewer that went away must not stop the file's footer
                log.warning("flushing the recording: %s", e)
            rec.disconnect()


async def _amain(opts: MonitorOptions, on_ready: Ready | None) -> MonitorResult:
    from .runtime import until_signal

    shell = MonitorShell(opts, on_ready)

    def on_signal(sig: int) -> None:
        shell.stop_signal = sig

    result, sig = await until_signal(shell.run(), on_signal)
    if not sig:
        assert result is not None
        return result
    summary = shell.core.summary() if shell.core is not None else {}
    log.info("stopped by signal %d; recording flushed and closed", sig)
    return MonitorResult(f"signal {sig}", summary)


def run_monitor(opts: MonitorOptions, on_ready: Ready | None = None) -> MonitorResult:
    """Monitor a run until it ends (or SIGINT/SIGTERM); raises :class:`RuntimeFailure`
    if the router, the run or its config cannot be reached."""
    from .runtime import die_with_parent

    die_with_parent()
    try:
        return asyncio.run(_amain(opts, on_ready))
    except ConnectionError as e:
        raise RuntimeFailure(str(e)) from None


# ------------------------------------------------------------------ CLI
def add_subcommands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("monitor", help="watch a running multi-process swarm in Rerun",
                       description="Attach to a running swarm over zenoh (subscribe only) and "
                       "log it to Rerun with the entities of recording.rrd.")
    p.add_argument("--connect", "-e", action="append", default=None, metavar="ENDPOINT",
                   help="router endpoint (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--run", default=None,
                   help="run id (default: the only run whose world is on the router)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer (needs a display)")
    mode.add_argument("--serve", action="store_true",
                      help="serve over gRPC and print the URL a viewer connects to")
    p.add_argument("--save", type=Path, default=None, metavar="FILE",
                   help="write an .rrd (alone, or with --spawn/--serve)")
    p.add_argument("--grpc-port", type=int, default=DEFAULT_GRPC_PORT,
                   help=f"--serve: gRPC port (default {DEFAULT_GRPC_PORT}; 0: any free port)")
    p.add_argument("--bind", default="0.0.0.0", help="--serve: address to listen on")
    p.add_argument("--web-port", type=int, default=None,
                   help="--serve: also serve the web viewer on this port (0: any)")
    p.add_argument("--stay", action="store_true",
                   help="--serve: keep serving after the run ends, until Ctrl-C")
    p.add_argument("--rate-hz", type=float, default=DEFAULT_RATE_HZ,
                   help=f"log each UAV at most this often per simulated second (default "
                   f"{DEFAULT_RATE_HZ:g}; 0: every step)")
    p.add_argument("--timeout-s", type=float, default=DEFAULT_TIMEOUT_S,
                   help="wait this long for the router, the run and its config, s")
    p.set_defaults(func=cmd_monitor)


def options_from_args(args: argparse.Namespace) -> MonitorOptions:
    from .runtime.router import DEFAULT_LISTEN
    from .transport import endpoints

    connect = endpoints(args.connect or [DEFAULT_LISTEN])
    spawn, serve = bool(args.spawn), bool(args.serve)
    if not (spawn or serve or args.save):
        if has_display():
            spawn = True
        else:
            log.warning("no display: serving over gRPC instead of spawning a viewer "
                        "(--serve, --save FILE or --spawn choose)")
            serve = True
    if args.spawn and not has_display():
        raise ConfigError("swarm monitor", "--spawn", "no display (DISPLAY/WAYLAND_DISPLAY "
                          "unset): use --serve and connect a viewer, or --save FILE")
    if args.save is not None:
        from .rundir import check_out_file

        check_out_file(args.save, "--save")
    sinks = Sinks(spawn=spawn, serve=serve, save=args.save, grpc_port=args.grpc_port,
                  bind=args.bind, web_port=args.web_port)
    sinks.check()
    if not args.timeout_s > 0:
        raise ConfigError("swarm monitor", "--timeout-s", "must be > 0")
    if not (args.rate_hz >= 0 and math.isfinite(args.rate_hz)):
        raise ConfigError("swarm monitor", "--rate-hz", "must be >= 0")
    return MonitorOptions(connect=connect, run=args.run,
                          sinks=sinks, timeout_s=args.timeout_s, rate_hz=args.rate_hz,
                          stay=bool(args.stay))


def _print_ready(run: str, opened: Opened) -> None:
    print(f"ready {run} {opened.where}", flush=True)
    if opened.url is not None:
        host = socket.gethostname()
        remote = opened.url.replace("127.0.0.1", host, 1)
        log.info("connect a viewer: rerun --connect %s  (from another machine: "
                 "rerun --connect %s)", opened.url, remote)
    if opened.web_url is not None:
        log.info("web viewer: %s", opened.web_url)


def cmd_monitor(args: argparse.Namespace) -> int:
    from .runtime import setup_logging

    setup_logging("monitor")
    opts = options_from_args(args)
    if opts.run is not None:
        from .transport import Keys

        Keys(opts.run)  # a bad run id is a usage error
    res = run_monitor(opts, _print_ready)
    doc = dict(res.summary, reason=res.reason)
    print("summary " + json.dumps(doc, sort_keys=True), flush=True)
    rej = sum(doc.get("rejected", {}).values())
    log.info("end (%s): %d states logged, %d invalid messages dropped", res.reason,
             doc.get("states_logged", 0), rej)
    return 0


# ------------------------------------------------------------------ for the launcher
def monitor_argv(endpoint: str, run_id: str, mode: str, save_path: Path | str | None = None,
                 *, grpc_port: int | None = None, rate_hz: float | None = None) -> list[str]:
    """The ``swarm ...`` arguments of a monitor of run ``run_id`` (after ``python -m``).

    ``mode`` is ``spawn``, ``serve`` or ``save``; ``save`` needs ``save_path``, which
    with ``spawn`` or ``serve`` also saves."""
    if mode not in MODES:
        raise ConfigError("--rerun", "mode", f"expected one of {', '.join(MODES)}, got {mode!r}")
    if mode == "save" and save_path is None:
        raise ConfigError("--rerun", "save", "needs a file to save to")
    args = ["monitor", "--connect", endpoint, "--run", run_id]
    if mode != "save":
        args.append(f"--{mode}")
    if save_path is not None:
        args += ["--save", str(save_path)]
    if grpc_port is not None:
        args += ["--grpc-port", str(int(grpc_port))]
    if rate_hz is not None:
        args += ["--rate-hz", f"{float(rate_hz):g}"]
    return args


def start_monitor(endpoint: str, run_id: str, mode: str, save_path: Path | str | None,
                  log_path: Path | str, *, grpc_port: int | None = None,
                  rate_hz: float | None = None,
                  stdout: int | None = subprocess.PIPE) -> subprocess.Popen[bytes]:
    """Start ``swarm monitor`` as a child of this process (for ``swarm run --rerun``).

    Its stderr is appended to ``log_path``; its stdout (``stdout=PIPE`` by default) carries
    the ``ready <run> <where>`` line once it is subscribed and the ``summary`` line at its
    end. It runs in its own process group (stop it with ``os.killpg(p.pid, SIGTERM)``:
    it flushes and exits 0), and gets SIGTERM if this process dies (``SWARM_PARENT_PID``)."""
    from .runtime import PARENT_ENV

    args = monitor_argv(endpoint, run_id, mode, save_path, grpc_port=grpc_port, rate_hz=rate_hz)
    env = dict(os.environ)
    env[PARENT_ENV] = str(os.getpid())
    env["PYTHONUNBUFFERED"] = "1"
    root = str(Path(__file__).resolve().parents[1])  # so the child imports this same tree
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "ab") as fh:
        return subprocess.Popen([sys.executable, "-m", "swarm", *args], stdin=subprocess.DEVNULL,
                                stdout=stdout, stderr=fh, env=env, process_group=0)


__all__ = ["MonitorCore", "MonitorOptions", "MonitorResult", "RunSetup", "Sinks",
           "add_subcommands", "discover_run", "list_runs", "monitor_argv", "open_recording",
           "parse_config", "pick_run", "run_monitor", "start_monitor"]
