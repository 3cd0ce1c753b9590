"""The monitor's shell: one zenoh client session (subscribe only) and Rerun sinks around
a :class:`~swarm.monitor.core.MonitorCore`, on an asyncio loop."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from swarm.core.errors import DecodeError, RuntimeFailure
from swarm.monitor import DEFAULT_RATE_HZ, DEFAULT_TIMEOUT_S
from swarm.monitor.core import MonitorCore, RunSetup, expected_bounds, parse_config
from swarm.monitor.discovery import discover_run
from swarm.monitor.sinks import Opened, Sinks, open_recording, send_run_info
from swarm.output.rerun_log import blueprint
from swarm.runtime.lifecycle import die_with_parent, until_signal
from swarm.wire import codec
from swarm.wire.keys import Key
from swarm.wire.transport import Keys, Mesh, get_blocking, open_session

log = logging.getLogger(__name__)

FINISH_GRACE_S = 1.0  # after ``done``: wait at most this for the last steps' messages
QUERY_TIMEOUT_S = 1.0  # one config query
PUMP_SLICE_S = 0.02  # feed the core at most this long before yielding to the event loop


@dataclass
class MonitorOptions:
    connect: Sequence[str]
    run: str | None = None  # None: discover the only run on the router
    sinks: Sinks = field(default_factory=Sinks)
    timeout_s: float = DEFAULT_TIMEOUT_S  # discovery, the world, its config
    rate_hz: float = DEFAULT_RATE_HZ  # states logged per UAV per simulated second (0: all)
    stay: bool = False  # --serve: keep serving after the run until SIGINT/SIGTERM
    key: Key | None = None  # the monitor's key for a secured router (swarm keys)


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
        opts = self.opts
        where = ", ".join(opts.connect)
        loop = self.loop
        deadline = loop.time() + opts.timeout_s
        session = await asyncio.to_thread(open_session, mode="client", connect=opts.connect,
                                        key=opts.key)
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
            self.opened = open_recording(run, opts.sinks, blueprint(expected_bounds(setup)))
            send_run_info(self.opened.rec, setup)
            core = self.core = MonitorCore(keys, setup, self.opened.rec, rate_hz=opts.rate_hz)
            pump = loop.create_task(self._pump())
            # lockstep (or every step asked for): each message, in order; else the newest per key
            mesh.subscribe(keys.all, self._on_data, every=setup.engine == "lockstep" or opts.rate_hz == 0)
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
    die_with_parent()
    try:
        return asyncio.run(_amain(opts, on_ready))
    except ConnectionError as e:
        raise RuntimeFailure(str(e)) from None
