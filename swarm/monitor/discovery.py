"""Finding a run on a router: the runs whose world holds a liveliness token."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Any

import zenoh

from swarm.core.errors import RuntimeFailure
from swarm.wire.transport import ROOT

log = logging.getLogger(__name__)

QUERY_TIMEOUT_S = 1.0  # one liveliness query


def _run_of_alive_key(key: str) -> tuple[str, str] | None:
    """``(run, "world" | "uav <id>")`` of a liveliness key ``swarm/<run>/alive/...``."""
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
