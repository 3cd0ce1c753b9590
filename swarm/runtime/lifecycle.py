"""Process lifecycle shared by every process of a multi-process run: logging to the
launcher's log files, dying with the launcher, and SIGTERM/SIGINT as a clean stop."""

from __future__ import annotations

import asyncio
import ctypes
import logging
import os
import signal
import sys
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

T = TypeVar("T")

PARENT_ENV = "SWARM_PARENT_PID"

log = logging.getLogger(__name__)


def setup_logging(name: str, level: int = logging.INFO) -> None:
    """Children log to stderr (the launcher points it at ``logs/<name>.log``)."""
    fmt = f"%(asctime)s.%(msecs)03d {name} %(levelname)s %(name)s: %(message)s"
    logging.basicConfig(level=level, stream=sys.stderr, format=fmt, datefmt="%H:%M:%S", force=True)


def set_pdeathsig() -> None:
    """Get SIGTERM when the parent (the thread that started this process) goes: Linux
    ``PR_SET_PDEATHSIG``; also usable as a ``preexec_fn`` for a child that is not ours."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - exotic libc
        log.warning("prctl(PR_SET_PDEATHSIG) unavailable")


def die_with_parent() -> None:
    """If started by the launcher (``SWARM_PARENT_PID`` set), get SIGTERM when it dies
    (Linux ``PR_SET_PDEATHSIG``), and exit now if it is already gone: no orphans even
    if ``swarm run`` itself is killed with SIGKILL."""
    want = os.environ.get(PARENT_ENV)
    if not want:
        return
    set_pdeathsig()
    if str(os.getppid()) != want:
        log.error("parent %s is gone; exiting", want)
        os._exit(1)


def parent_alive() -> bool:
    want = os.environ.get(PARENT_ENV)
    return not want or str(os.getppid()) == want


async def until_signal(coro: Coroutine[Any, Any, T], on_signal: Callable[[int], None] | None = None
                       ) -> tuple[T | None, int]:
    """Run ``coro`` in the current task; SIGTERM or SIGINT cancel it.

    Returns ``(result, 0)``, or ``(None, sig)`` when a signal stopped it (also when
    the cancellation was swallowed on the way and ``coro`` returned anyway: the
    signal wins). ``on_signal(sig)`` is called at the first signal."""
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    got: list[int] = []

    def handler(sig: int) -> None:
        if not got:
            got.append(sig)
            if on_signal is not None:
                on_signal(sig)
            task.cancel()

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, handler, sig)
    try:
        result = await coro
    except asyncio.CancelledError:
        if got:
            return None, got[0]
        raise
    return (None, got[0]) if got else (result, 0)
