"""``swarm run --engine lockstep|realtime``: a router, the world and one process per UAV.

Every child is a ``python -m swarm ...`` in its own process group, logging to ``<run
dir>/logs/<name>.log``, and dies with the launcher (PR_SET_PDEATHSIG). Start-up waits on
readiness (the router's ``ready`` line, then the liveliness tokens of the world and of
every agent), never on sleeps. The run directory is staged in a temporary sibling and
renamed when complete; when the run fails (a crash, a timeout) the staging directory is
removed and its logs kept under ``<out>.failed/``. The mesh is secured by default: a key
set made for this run (:func:`swarm.wire.keys.make_keys`) in a private temporary
directory (mode 0700, under ``$XDG_RUNTIME_DIR`` when set) serves the router
(``--secure``) and gives each child its own key, so no other user of the host can join,
and it is removed at the end; ``secure=False`` (``swarm run --insecure``) is the
documented exception. Ctrl-C or SIGTERM stops every child (SIGTERM, then SIGKILL after a
grace period) and keeps nothing: the user stopped the run on purpose. A child that
crashes fails the run with the tail of its log; an agent killed by a signal (SIGKILL,
SIGTERM) is a lost UAV: the world records it and the run goes on. Process faults
(``[[faults.process]]``) are the world's to time: it asks the launcher (``get
swarm/<run>/launcher/kill|restart/<id>``) to SIGKILL an agent, or to start a fresh one
(logs ``agent-<id>.<n>.log``); the launcher does so only for the UAVs, and as many
times, as the scenario's faults name (any other request is refused).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import secrets
import shutil
import signal
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm.core.config import Scenario
from swarm.core.enums import Engine
from swarm.core.errors import ConfigError, DecodeError, Interrupted, OutputError, RuntimeFailure
from swarm.monitor.cli import monitor_argv
from swarm.output.rundir import check_out_dir, staging, write_json
from swarm.runtime.commands import resolved_scenario_file
from swarm.runtime.lifecycle import PARENT_ENV
from swarm.runtime.world_proc import EXIT_OUTPUT
from swarm.wire.codec import decode
from swarm.wire.keys import ALL_RUNS, group_ids, group_role, load_key, make_keys
from swarm.wire.transport import DEFAULT_LEASE_MS, FAILOVER_OPEN_TIMEOUT_MS, Keys, Mesh
from world.sim import n_ticks
from world.verdict import worst

log = logging.getLogger(__name__)

STOP_GRACE_S = 5.0  # SIGTERM, then SIGKILL after this
MAX_ROUTERS = 4  # swarm run --routers: at most this many
# several routers: a token gone is a lost process only if not back within this, s. A
# token goes when its router is noticed gone (at once if it died, after its lease if its
# link was cut) and is back once the client is on the next router: at once after a death,
# after one unanswered attempt (FAILOVER_OPEN_TIMEOUT_MS) after a cut; a lease of margin
TOKEN_GRACE_S = (FAILOVER_OPEN_TIMEOUT_MS + DEFAULT_LEASE_MS) / 1000.0
AGENT_EXIT_GRACE_S = 10.0  # agents leave by themselves after the last tick within this
LOG_TAIL_LINES = 25
# an agent ending so was killed from outside (a lost UAV, or stopped by us), not a crash
_KILLED = {-int(signal.SIGKILL), -int(signal.SIGTERM), -int(signal.SIGINT), -int(signal.SIGHUP),
           128 + int(signal.SIGTERM), 128 + int(signal.SIGINT)}


@dataclass
class Child:
    name: str
    proc: asyncio.subprocess.Process
    log_path: Path
    role: str  # router | world | agent
    uav: int | None = None
    rc: int | None = None
    stopped: bool = False  # we stopped it: how it ended is not a crash
    ended_at: float | None = None  # event-loop time at which it ended

    @property
    def running(self) -> bool:
        return self.rc is None


@dataclass
class Launch:
    """The children of one run and what the launcher knows about them."""

    run: str
    logs: Path
    children: list[Child] = field(default_factory=list)
    changed: asyncio.Event = field(default_factory=asyncio.Event)
    up: set[str] = field(default_factory=set)  # "world", "uav 3", ...
    lost: set[str] = field(default_factory=set)  # tokens gone while the world ran
    world_done: bool = False
    agent_args: Any = None  # (uid,) -> the argv of `swarm agent --id uid ...` (restarts)
    plan: list[tuple[int, str, int]] = field(default_factory=list)  # process faults left: (tick, op, uav)
    slack_ticks: int = 0  # a request may come this many ticks before the newest tick seen
    tick_seen: int = -1  # the newest world tick seen
    refused: int = 0  # process-fault requests refused (not in the scenario's faults)
    _tasks: set[Any] = field(default_factory=set)

    async def spawn(self, name: str, role: str, args: list[str], *, uav: int | None = None,
                    stdout: int | None = None) -> Child:
        env = dict(os.environ)
        env[PARENT_ENV] = str(os.getpid())
        env["PYTHONUNBUFFERED"] = "1"
        root = str(Path(__file__).resolve().parents[2])  # so children import this same tree
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        path = self.logs / f"{name}.log"
        fh = open(path, "ab")
        try:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "swarm", *args, stdin=asyncio.subprocess.DEVNULL,
                stdout=stdout if stdout is not None else fh, stderr=fh, env=env, process_group=0)
        finally:
            fh.close()
        child = Child(name, proc, path, role, uav)
        self.children.append(child)
        asyncio.get_running_loop().create_task(self._reap(child))
        log.debug("started %s (pid %d): %s", name, proc.pid, " ".join(args))
        return child

    async def _reap(self, child: Child) -> None:
        child.rc = await child.proc.wait()
        child.ended_at = asyncio.get_running_loop().time()
        if child.role == "router" and not child.stopped and self._another_router(child):
            log.warning("%s %s: the mesh fails over to the other routers", child.name,
                        describe_exit(child.rc))
        self.changed.set()

    def _another_router(self, c: Child) -> bool:
        """Another router than ``c`` serves the mesh (or did, until we stopped it)."""
        return any(o.role == "router" and o is not c and (o.running or o.stopped) for o in self.children)

    def on_alive(self, key: str, alive: bool) -> None:
        who = Keys(self.run).parse_alive(key)
        if who is None:
            return
        name = "world" if who == "world" else f"uav {who}"
        if alive:
            self.up.add(name)
            self.lost.discard(name)  # a restarted agent
        elif not self.world_done:
            self.lost.add(name)
        self.changed.set()

    # ---- process faults ([[faults.process]]), on the world's request
    def on_process_query(self, query: Any, _: None) -> None:
        """``get swarm/<run>/launcher/kill|restart/<id>`` from the world: SIGKILL agent
        ``<id>`` (restart: then start a fresh ``swarm agent --id <id>``); the reply
        ``ok`` (or ``error ...``) once done."""
        parsed = Keys(self.run).parse_launcher(str(query.key_expr))
        j = None if parsed is None else self._planned(*parsed)
        if parsed is None or j is None:
            self.refused += 1
            log.warning("refused a process-fault request on %s (newest tick %d): not one the "
                        "scenario's [[faults.process]] names at this time", query.key_expr, self.tick_seen)
            with contextlib.suppress(Exception):
                query.reply_err(b"refused: not a process fault of this scenario at this time")
            query.drop()
            return
        del self.plan[j]
        task = asyncio.get_running_loop().create_task(self._process_fault(*parsed, query))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _planned(self, op: str, uid: int) -> int | None:
        """The index in :attr:`plan` of the first fault ``op`` of ``uid`` due by now (its
        tick at most :attr:`slack_ticks` after the newest tick seen), or None."""
        for j, (k, o, u) in enumerate(self.plan):
            if o == op and u == uid and k <= self.tick_seen + self.slack_ticks:
                return j
        return None

    def on_tick(self, key: str, payload: bytes) -> None:
        """The world's tick, to know the time a process-fault request comes at."""
        try:
            seq = decode("tick", payload).seq
        except DecodeError:
            return
        self.tick_seen = max(self.tick_seen, seq)

    async def _process_fault(self, op: str, uid: int, query: Any) -> None:
        reply = b"ok"
        try:
            for c in [c for c in self.children if c.role == "agent" and c.uav == uid]:
                if c.running:
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(c.proc.pid, signal.SIGKILL)
                    c.rc = await c.proc.wait()
                    log.warning("%s: SIGKILL (process fault)", c.name)
            if op == "restart":
                if self.agent_args is None:
                    raise RuntimeFailure("no agent command to restart with")
                n = sum(1 for c in self.children if c.role == "agent" and c.uav == uid)
                await self.spawn(f"agent-{uid}.{n}", "agent", self.agent_args((uid,)), uav=uid)
                log.warning("agent-%d restarted (process fault): logs/agent-%d.%d.log", uid, uid, n)
        except Exception as e:  # noqa: BLE001 - reported to the world, which goes on
            log.exception("process fault %s %d failed", op, uid)
            reply = f"error {e}".encode()
        finally:
            with contextlib.suppress(Exception):
                query.reply(query.key_expr, reply)
            query.drop()

    async def wait_changed(self, timeout_s: float) -> None:
        self.changed.clear()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self.changed.wait(), max(timeout_s, 0.0))

    def failure(self, *, world_ok: bool = False) -> Child | None:
        """A child that crashed (a lost agent is not a failure; ``world_ok``: the world's
        end was judged already)."""
        for c in self.children:
            if c.rc is None or c.rc == 0 or c.stopped or c.role == "monitor":  # monitors watch
                continue
            if world_ok and c.role == "world":
                continue
            if c.role == "agent" and c.rc in _KILLED:
                continue
            if c.role == "router" and self._another_router(c):
                continue  # several routers, another one served on: the mesh failed over (metrics.json)
            return c
        return None

    def routers_lost(self, started_at: float) -> list[dict[str, Any]]:
        """The routers that ended while the run went on (metrics.json ``routers``)."""
        return [{"name": c.name, "exit": describe_exit(c.rc), "after_s": round(c.ended_at - started_at, 3)}
                for c in self.children if c.role == "router" and c.ended_at is not None and not c.stopped]

    async def stop(self, children: list[Child] | None = None) -> None:
        """SIGTERM each running child's group, SIGKILL after the grace period."""
        todo = [c for c in (children if children is not None else self.children) if c.running]
        if not todo:
            return
        for c in todo:
            c.stopped = True
        for sig, grace in ((signal.SIGTERM, STOP_GRACE_S), (signal.SIGKILL, STOP_GRACE_S)):
            for c in todo:
                if c.running:
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(c.proc.pid, sig)
                        if sig == signal.SIGTERM:  # a stopped (SIGSTOP) child must run to exit
                            os.killpg(c.proc.pid, signal.SIGCONT)
            waits = [c.proc.wait() for c in todo if c.running]
            if waits:
                await asyncio.wait([asyncio.ensure_future(w) for w in waits], timeout=grace)
            for c in todo:
                if c.proc.returncode is not None:
                    c.rc = c.proc.returncode
            todo = [c for c in todo if c.running]
            if not todo:
                return
            if sig == signal.SIGTERM:
                log.warning("%s ignored SIGTERM for %.0f s: SIGKILL", [c.name for c in todo], grace)

    def kill_all_now(self) -> None:
        """Last resort, synchronous: SIGKILL every child not yet reaped (a reaped pid may
        be reused, an unreaped one cannot)."""
        for c in self.children:
            if c.proc.returncode is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(c.proc.pid, signal.SIGKILL)


def tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return "(no log)"
    return "\n".join("    " + ln for ln in text[-lines:]) or "    (empty log)"


def describe_exit(rc: int | None) -> str:
    if rc is None:
        return "is still running"
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return f"exited with status {rc}"


def make_run_id(name: str) -> str:
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in name)[:32] or "run"
    return f"{safe}-{os.getpid()}-{secrets.token_hex(3)}"


def _failed_dir(out: Path) -> Path:
    base = out.parent / f"{out.name}.failed"
    cand, k = base, 1
    while cand.exists():
        k += 1
        cand = out.parent / f"{out.name}.failed-{k}"
    return cand


@contextlib.contextmanager
def run_keys(s: Scenario, secure: bool, groups: list[tuple[int, ...]] | None = None) -> Iterator[Path | None]:
    """The key set of one run (None if not ``secure``): made in a private temporary
    directory (0700; under ``$XDG_RUNTIME_DIR`` when it is usable) and removed at the end.
    ``groups``: the UAVs of each composed agent process (a role each)."""
    if not secure:
        yield None
        return
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    base = xdg if xdg and os.path.isdir(xdg) and os.access(xdg, os.W_OK | os.X_OK) else None
    _remove_stale_keys(Path(base or tempfile.gettempdir()))
    d = Path(tempfile.mkdtemp(prefix=f"swarm-keys-{os.getpid()}-", dir=base))
    try:
        make_keys(d, s.flight_formation, run=ALL_RUNS, groups=groups or [])
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _remove_stale_keys(base: Path) -> None:
    """Remove the key sets of this user's launchers that died without cleaning up (SIGKILL):
    ``swarm-keys-<pid>-*`` whose launcher ``<pid>`` is gone."""
    for d in base.glob("swarm-keys-*-*"):
        pid = d.name.split("-")[2]
        try:
            if not pid.isdecimal() or d.stat().st_uid != os.getuid():
                continue
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
        except OSError:  # alive (EPERM: another user's), or gone meanwhile
            continue


def run_multiprocess(s: Scenario, *, engine: Engine, out: Path, argv: list[str], figures: bool = True,
                     record: bool = True, rerun: str | None = None,
                     timeout_s: float = 60.0, secure: bool = True,
                     agents_per_process: int = 1, wire: str = "per-uav", routers: int = 1) -> dict[str, Any]:
    """Run ``s`` as separate processes over Zenoh and write the run directory ``out``;
    returns its metrics document. ``secure`` (the default) protects the run's router with
    credentials made for this run (:func:`run_keys`); ``agents_per_process`` UAV agents
    share each agent process (``swarm agent --id a,b,c``); ``routers`` routers connected to
    each other, every process given all their endpoints (it fails over when its router
    goes; docs/PROTOCOL.md, "Several routers"). Raises :class:`RuntimeFailure` if it fails,
    :class:`KeyboardInterrupt` on Ctrl-C (every child is stopped either way)."""
    if not engine.multiprocess:
        raise ConfigError("--engine", "engine", f"not a multi-process engine: {engine!r}")
    out = check_out_dir(Path(out))
    if not 1 <= routers <= MAX_ROUTERS:
        raise ConfigError("--routers", str(routers), f"must be within [1, {MAX_ROUTERS}]")
    holder: dict[str, Any] = {}
    try:
        groups = group_ids(s.flight_formation.ids, agents_per_process)
        with run_keys(s, secure, [g for g in groups if len(g) > 1]) as kdir:
            asyncio.run(_launch(s, engine, out, argv, figures, record, rerun, timeout_s, kdir, holder,
                                groups, wire, routers))
    finally:
        if "launch" in holder:
            holder["launch"].kill_all_now()
    final: Path = holder["out"]
    with open(final / "metrics.json") as fh:
        doc: dict[str, Any] = json.load(fh)
    doc["run_dir"] = str(final)
    return doc


async def _read_ready(child: Child, timeout_s: float) -> str:
    stream = child.proc.stdout
    assert stream is not None
    try:
        line = await asyncio.wait_for(stream.readline(), timeout_s)
    except TimeoutError:
        raise RuntimeFailure(f"router not ready within {timeout_s:g} s:\n{tail(child.log_path)}"
                             ) from None
    text = line.decode(errors="replace").split()
    if len(text) < 2 or text[0] != "ready":
        await child.proc.wait()
        raise RuntimeFailure(f"router {describe_exit(child.proc.returncode)} before it was ready:\n"
                             f"{tail(child.log_path)}")
    return text[1]


async def _launch(s: Scenario, engine: Engine, out: Path, argv: list[str], figures: bool,
                  record: bool, rerun: str | None, timeout_s: float, kdir: Path | None,
                  holder: dict[str, Any], groups: list[tuple[int, ...]] | None = None,
                  wire: str = "per-uav", routers: int = 1) -> None:
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    terminated: list[int] = []

    def on_sigterm() -> None:
        terminated.append(int(signal.SIGTERM))
        task.cancel()

    loop.add_signal_handler(signal.SIGTERM, on_sigterm)
    run = make_run_id(s.name)
    f = s.flight_formation
    mesh: Mesh | None = None

    def key_arg(role: str) -> list[str]:
        return ["--key", str(kdir / f"{role}.json5")] if kdir is not None else []

    with staging(out) as st:
        tmp = st.tmp
        logs = tmp / "logs"
        logs.mkdir()
        launch = Launch(run, logs)
        if s.faults is not None:
            sched = s.faults.process_schedule(s.dt_s, n_ticks(s))
            launch.plan = sorted((k, op, uid) for k, evs in sched.items() for op, uid in evs)
            launch.slack_ticks = math.ceil(1.0 / s.dt_s) + 2
        holder["launch"] = launch
        try:
            deadline = loop.time() + timeout_s
            sec = ["--secure", str(kdir)] if kdir is not None else ["--insecure"]
            eps: list[str] = []  # each router connects to those started before it
            # several secured routers speak TLS: a router that connected to another knows it
            # by its certificate (the key set's access control admits it so; tcp/ has none)
            listen = "tls/127.0.0.1:0" if kdir is not None and routers > 1 else "tcp/127.0.0.1:0"
            for r in range(routers):
                name = "router" if routers == 1 else f"router-{r + 1}"
                peers = [a for ep in eps for a in ("--connect", ep)]
                if routers > 1:  # a cut link is noticed as soon as a frozen agent is
                    peers += ["--lease-ms", str(DEFAULT_LEASE_MS)]
                router = await launch.spawn(name, "router", ["router", "--listen", listen, *peers, *sec],
                                            stdout=asyncio.subprocess.PIPE)
                eps.append(await _read_ready(router, timeout_s))
            endpoint = ",".join(eps)
            started_at = loop.time()

            def connect(j: int) -> list[str]:
                """``--connect`` of the j-th client: every router, starting from router j mod
                n (clients spread over the routers; each fails over to the next)."""
                j %= len(eps)
                return [a for ep in eps[j:] + eps[:j] for a in ("--connect", ep)]

            grace = ["--token-grace-s", f"{TOKEN_GRACE_S:g}"] if routers > 1 else []
            if kdir is not None:
                log.info("run %s: router at %s (secured; monitor: swarm monitor --connect %s --key %s)",
                         run, endpoint, endpoint, kdir / "monitor.json5")
            else:
                log.warning("run %s: router at %s, INSECURE (--insecure): anyone who reaches it can "
                            "join and steer the swarm", run, endpoint)
            keys = Keys(run)
            mesh = Mesh.open(keys, loop, connect=eps,
                             key=load_key(kdir / "launcher.json5") if kdir is not None else None)
            mesh.watch_liveliness(keys.alive_all, launch.on_alive)
            if launch.plan:  # the ticks only date process-fault requests: 500 a second in a
                mesh.subscribe(keys.tick, launch.on_tick)  # fast lockstep run, else unread
            scen = tmp / ".scenario.json"
            resolved_scenario_file(scen, s, argv)
            result = tmp / ".result"
            wargs = ["world", str(scen), *connect(0), "--engine", engine.value, "--run", run,
                     "--out", str(result), "--timeout-s", f"{timeout_s + 5:g}", *grace, *key_arg("world")]
            if not figures:
                wargs.append("--no-figures")
            if not record:
                wargs.append("--no-record")
            if wire == "batched":
                wargs += ["--wire", "batched", "--groups",
                          ";".join(",".join(str(u) for u in g) for g in groups or [(int(u),) for u in f.ids])]
            await launch.spawn("world", "world", wargs)
            if rerun is not None:
                await _start_monitor(launch, endpoint, rerun, tmp, deadline, key_arg("monitor"))
            order = {g: j + 1 for j, g in enumerate(groups or [(int(u),) for u in f.ids])}

            def agent_args(g: tuple[int, ...]) -> list[str]:
                """``swarm agent`` for UAVs ``g`` (several: composed, with the group's role)."""
                return ["agent", "--id", ",".join(str(u) for u in g), *connect(order.get(g, 1)), "--run", run,
                        "--timeout-s", f"{timeout_s + 5:g}", *grace, *key_arg(group_role(g))]

            launch.agent_args = agent_args
            mesh.queryable(keys.launcher_all, launch.on_process_query)
            for g in groups or [(int(u),) for u in f.ids]:
                name = f"agent-{g[0]}" if len(g) == 1 else group_role(g).replace("uavs-", "agents-")
                await launch.spawn(name, "agent", agent_args(g), uav=g[0] if len(g) == 1 else None)
            await _wait_up(launch, f.ids, deadline)
            await _wait_world(launch, s, engine, out)
            await _wait_agents(launch)
            mesh.close()
            mesh = None
            await launch.stop()
            bad = launch.failure(world_ok=True)
            if bad is not None:
                raise RuntimeFailure(f"{bad.name} {describe_exit(bad.rc)}; tail of "
                                     f"logs/{bad.log_path.name}:\n{tail(bad.log_path)}")
            if not (result / "metrics.json").exists():
                raise RuntimeFailure(f"the world wrote no run directory:\n"
                                     f"{tail(logs / 'world.log')}")
            lost_routers = launch.routers_lost(started_at)
            if lost_routers:
                _record_routers(result / "metrics.json", routers, lost_routers)
            for p in result.iterdir():
                os.replace(p, tmp / p.name)
            result.rmdir()
            scen.unlink()
        except BaseException as e:
            if mesh is not None:
                mesh.close()
            with contextlib.suppress(BaseException):
                await asyncio.shield(launch.stop())
            launch.kill_all_now()
            if terminated:  # stopped on purpose: nothing is kept
                raise Interrupted(terminated[0]) from None
            if not isinstance(e, Exception):  # Ctrl-C (KeyboardInterrupt, cancellation)
                raise
            if isinstance(e, OSError | OutputError):  # nowhere to keep the logs either
                raise
            failed = _failed_dir(out)  # a failure: its logs are what the user needs
            try:
                shutil.copytree(logs, failed / "logs")
                log.warning("logs kept in %s", failed)
            except OSError as ce:
                shutil.rmtree(failed, ignore_errors=True)
                log.warning("could not keep the logs in %s: %s", failed, ce.strerror or ce)
                failed = None
            if isinstance(e, RuntimeFailure):
                kept = f"\n(logs kept in {failed})" if failed is not None else ""
                raise RuntimeFailure(f"{e}{kept}") from None
            raise
        finally:
            loop.remove_signal_handler(signal.SIGTERM)
    holder["out"] = st.out  # type: ignore[assignment]


def _record_routers(metrics: Path, n: int, lost: list[dict[str, Any]]) -> None:
    """Several routers, some lost during the run: ``metrics.json`` says which and when, and
    its verdict is at least ``degraded`` (the run went on through the others)."""
    doc = json.loads(metrics.read_text())
    doc["routers"] = {"n": n, "lost": lost}
    v = doc.setdefault("verdict", {"status": "ok", "reasons": []})
    for r in lost:
        v["reasons"].append(f"{r['name']} {r['exit']} {r['after_s']:g} s into the run: the mesh failed over "
                            f"to the other routers")
    v["status"] = worst([v.get("status", "ok"), "degraded"])
    write_json(metrics, doc, sort_keys=False)  # inside the run's staging directory


async def _start_monitor(launch: Launch, endpoint: str, mode: str, tmp: Path,
                         deadline: float, key: list[str]) -> None:
    """``swarm monitor`` (Rerun live view), once the world answers its config and before
    any agent starts, so that a lockstep run is logged from its first tick."""
    await _wait_up(launch, (), deadline)  # the world alone
    save = tmp / "live.rrd" if mode == "save" else None
    mon = await launch.spawn("monitor", "monitor", [*monitor_argv(endpoint, launch.run, mode, save), *key],
                             stdout=asyncio.subprocess.PIPE)
    assert mon.proc.stdout is not None
    try:
        line = await asyncio.wait_for(mon.proc.stdout.readline(),
                                      max(1.0, deadline - asyncio.get_running_loop().time()))
    except TimeoutError:
        line = b""
    words = line.decode(errors="replace").split()
    if words[:1] == ["ready"]:
        where = "live.rrd in the run directory" if save is not None else " ".join(words[2:])
        log.warning("rerun monitor (%s): %s", mode, where)
    else:
        log.warning("rerun monitor did not start (see logs/monitor.log); the run goes on")


async def _wait_up(launch: Launch, ids: tuple[int, ...], deadline: float) -> None:
    loop = asyncio.get_running_loop()
    want = ["world", *[f"uav {u}" for u in ids]]
    while True:
        missing = [w for w in want if w not in launch.up]
        if not missing:
            return
        bad = launch.failure() or next((c for c in launch.children
                                        if c.rc is not None and c.role != "monitor"), None)
        if bad is not None:
            raise RuntimeFailure(f"start-up: {bad.name} {describe_exit(bad.rc)} before the run "
                                 f"began; tail of logs/{bad.log_path.name}:\n{tail(bad.log_path)}")
        left = deadline - loop.time()
        if left <= 0:
            names = ", ".join(missing)
            raise RuntimeFailure(f"start-up timed out: not up within the timeout: {names} "
                                 f"(no liveliness token under swarm/{launch.run}/alive/)")
        await launch.wait_changed(left)


def _last_error(path: Path) -> str:
    """The world's last error line, without its log prefix (and the path of its staging
    directory)."""
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if " ERROR " in ln]
    except OSError:
        lines = []
    if not lines:
        return "the world could not write the run directory"
    text = lines[-1].split(": ", 1)[-1].removesuffix("; no run directory written")
    return text[text.index("cannot write "):] if "cannot write " in text else text


async def _wait_world(launch: Launch, s: Scenario, engine: Engine, out: Path) -> None:
    loop = asyncio.get_running_loop()
    world = next(c for c in launch.children if c.role == "world")
    limit = s.duration_s * 1.5 + 60.0 if engine is Engine.REALTIME else max(120.0, 10.0 * s.duration_s)
    deadline = loop.time() + limit
    while world.running:
        bad = launch.failure()
        if bad is not None:
            raise RuntimeFailure(f"{bad.name} {describe_exit(bad.rc)}; tail of "
                                 f"logs/{bad.log_path.name}:\n{tail(bad.log_path)}")
        left = deadline - loop.time()
        if left <= 0:
            raise RuntimeFailure(f"the run did not finish within {limit:g} s; tail of "
                                 f"logs/world.log:\n{tail(world.log_path)}")
        await launch.wait_changed(left)
    launch.world_done = True
    if world.rc == 1 and _verdict_failed(world):
        log.error("the world ended the run with the verdict failed (see metrics.json)")
    elif world.rc == EXIT_OUTPUT:  # a full disk, a read-only directory: one line
        raise OutputError(f"{out}: {_last_error(world.log_path)}; no run directory written")
    elif world.rc != 0:
        raise RuntimeFailure(f"world {describe_exit(world.rc)}; tail of logs/world.log:\n"
                             f"{tail(world.log_path)}")
    for c in launch.children:
        if c.role == "agent" and c.rc in _KILLED:
            log.info("%s %s: recorded lost by the world", c.name, describe_exit(c.rc))


def _verdict_failed(world: Child) -> bool:
    """The world wrote a complete run directory whose verdict is ``failed`` (its exit
    status 1 then means that, not a crash)."""
    try:
        with open(world.log_path.parent.parent / ".result" / "metrics.json") as fh:
            return bool(json.load(fh)["verdict"]["status"] == "failed")
    except (OSError, ValueError, KeyError, TypeError):
        return False


async def _wait_agents(launch: Launch) -> None:
    """Agents leave by themselves after the last tick; lost ones (a frozen process whose
    token went away) are stopped at once, stragglers after a grace period."""
    loop = asyncio.get_running_loop()
    frozen = [c for c in launch.children if c.role == "agent" and c.running
              and f"uav {c.uav}" in launch.lost]
    if frozen:
        log.info("stopping lost agents still running: %s", [c.name for c in frozen])
        await launch.stop(frozen)
    deadline = loop.time() + AGENT_EXIT_GRACE_S
    while True:
        left_over = [c for c in launch.children if c.role in ("agent", "monitor") and c.running]
        if not left_over:
            return
        left = deadline - loop.time()
        if left <= 0:
            log.warning("agents still running after the run: %s; stopping them",
                        [c.name for c in left_over])
            await launch.stop(left_over)
            return
        await launch.wait_changed(left)
