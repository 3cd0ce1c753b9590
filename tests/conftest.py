"""Shared fixtures: free ports, child-process commands, a zenoh router, orphan checks.

Multi-process tests use real processes and real zenoh on explicit loopback
endpoints with multicast scouting off, ports chosen by the OS, and wait on
readiness (a ``ready`` line, liveliness tokens), never on fixed sleeps.
"""

from __future__ import annotations

import os
import selectors
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest

from swarm.wire import codec
from swarm.wire.keys import load_key
from swarm.wire.transport import Keys, open_session

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that the OS says is free now (prefer port 0 where the
    listener can report what it got, as ``swarm router`` does)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def child_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("SWARM_PARENT_PID", None)
    env.update(extra)
    return env


def swarm_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "swarm", *args]


def read_line(proc: subprocess.Popen[bytes], timeout_s: float, *, stderr: bool = False) -> str:
    """One line of ``proc``'s stdout (or stderr), waiting at most ``timeout_s``."""
    stream = proc.stderr if stderr else proc.stdout
    assert stream is not None
    sel = selectors.DefaultSelector()
    sel.register(stream, selectors.EVENT_READ)
    try:
        if not sel.select(timeout_s):
            raise TimeoutError(f"no line from {proc.args} within {timeout_s} s")
        return stream.readline().decode()
    finally:
        sel.close()


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def start_router(tmp_path: Path, *security: str, listen: str = "tcp/127.0.0.1:0",
                 name: str = "router") -> tuple[subprocess.Popen[bytes], str]:
    """A ``swarm router`` on a free loopback port, ready: ``(process, endpoint)``."""
    log = tmp_path / f"{name}.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen(swarm_cmd("router", "--listen", listen, *security),
                                stdout=subprocess.PIPE, stderr=fh, env=child_env())
    line = read_line(proc, 30.0).split()
    if not line or line[0] != "ready":
        stop(proc)
        pytest.fail(f"router not ready: {line} {log.read_text()}")
    return proc, line[1]


@pytest.fixture
def router(tmp_path: Path) -> Iterator[str]:
    """An insecure ``swarm router`` (anyone may join) on a free loopback port; yields its
    endpoint."""
    proc, ep = start_router(tmp_path, "--insecure")
    try:
        yield ep
    finally:
        stop(proc)


@pytest.fixture(scope="session")
def v_keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A key set of formation ``v`` (``swarm keys``), any run id."""
    d = tmp_path_factory.mktemp("keys") / "v"
    p = subprocess.run(swarm_cmd("keys", str(d), "--formation", "v"), env=child_env(),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return d


@pytest.fixture
def secure_router(tmp_path: Path, v_keys: Path) -> Iterator[str]:
    """A ``swarm router --secure`` with :func:`v_keys`; yields its endpoint."""
    proc, ep = start_router(tmp_path, "--secure", str(v_keys))
    try:
        yield ep
    finally:
        stop(proc)


def descendants() -> list[psutil.Process]:
    try:
        return psutil.Process().children(recursive=True)
    except psutil.NoSuchProcess:  # pragma: no cover
        return []


@pytest.fixture
def no_orphans() -> Iterator[None]:
    """Fail the test if any process it started outlives it (after a short grace for
    children that are exiting right now)."""
    before = {p.pid for p in descendants()}
    yield
    left = [p for p in descendants() if p.pid not in before]
    gone, alive = psutil.wait_procs(left, timeout=10.0)
    if alive:
        desc = [f"{p.pid} {' '.join(p.cmdline()[:6])}" for p in alive if p.is_running()]
        for p in alive:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        if desc:
            pytest.fail(f"processes left behind: {desc}")


def wait_for(pred, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    """Poll ``pred`` (a cheap check of an external process's state) until true."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


class TickWatch:
    """A zenoh client that follows a run's world ticks and liveliness tokens."""

    def __init__(self, endpoint: str, run: str, key: Path | None = None) -> None:
        self.keys = Keys(run)
        self.session = open_session(connect=[endpoint], key=load_key(key) if key is not None else None)
        self.cond = threading.Condition()
        self.seq = -1
        self.alive: set[str] = set()
        self.closed = False
        self.sub = self.session.declare_subscriber(self.keys.tick, self._on_tick)
        self.live = self.session.liveliness().declare_subscriber(
            self.keys.alive_all, self._on_alive, history=True)

    def _on_tick(self, sample: Any) -> None:
        try:
            t = codec.decode("tick", sample.payload.to_bytes())
        except Exception:
            return
        with self.cond:
            self.seq = max(self.seq, t.seq)
            self.cond.notify_all()

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        with self.cond:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
            else:
                self.alive.discard(key)
            self.cond.notify_all()

    def wait_tick(self, seq: int, timeout_s: float = 60.0) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: self.seq >= seq, timeout_s), f"no tick {seq}"

    def wait_alive(self, key: str, timeout_s: float = 60.0) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: key in self.alive, timeout_s), f"no token {key}"

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.sub.undeclare()
        self.live.undeclare()
        self.session.close()


@pytest.fixture
def watch_factory() -> Iterator[Any]:
    made: list[TickWatch] = []

    def make(endpoint: str, run: str, key: Path | None = None) -> TickWatch:
        w = TickWatch(endpoint, run, key)
        made.append(w)
        return w

    yield make
    for w in made:
        w.close()
