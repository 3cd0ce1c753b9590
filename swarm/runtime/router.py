"""``swarm router``: a zenoh router in a Python process, explicit endpoints, no scouting.

Prints one line ``ready <endpoint> ...`` on stdout once it listens (port 0 is
replaced by the port the OS chose), logs to stderr, and runs until SIGINT or
SIGTERM (or the launcher's death).
"""

from __future__ import annotations

import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

import psutil

from swarm.runtime.lifecycle import die_with_parent
from swarm.wire.transport import open_session

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def bound_endpoints(listen: Sequence[str]) -> list[str]:
    """``listen`` with every ``:0`` port replaced by the TCP port this process listens on."""
    if not any(ep.endswith(":0") for ep in listen):
        return list(listen)
    ports = sorted({c.laddr.port for c in psutil.Process().net_connections(kind="tcp")
                    if c.status == psutil.CONN_LISTEN})
    out = []
    for ep in listen:
        if ep.endswith(":0") and ep.startswith(("tcp/", "tls/")) and len(ports) == 1:
            out.append(f"{ep[:-2]}:{ports[0]}")
        else:
            out.append(ep)
    return out


def run_router(listen: Sequence[str], *, secure: Path | None = None, connect: Sequence[str] = (),
               lease_ms: int | None = None) -> int:
    """Serve ``listen`` until SIGINT/SIGTERM; ``secure``: a key set's directory (its
    credentials, access control list, size limits and TLS certificate); ``connect``: the
    other routers of the mesh (several routers: every client lists them all and fails
    over to the next when its router goes; docs/PROTOCOL.md, "Several routers");
    ``lease_ms``: its own lease, how soon its clients and the other routers notice it is
    gone when its link is cut (no socket closes then; zenoh's default is 10 s)."""
    die_with_parent()
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        session = open_session(mode="router", listen=listen, connect=connect, secure=secure,
                               lease_ms=lease_ms)
    except ConnectionError as e:
        log.error("%s", e)
        return 1
    try:
        eps = bound_endpoints(listen)
        log.info("router %s listening on %s%s (%s)", session.zid(), ", ".join(eps),
                 f", connected to {', '.join(connect)}" if connect else "",
                 f"secured by {secure}" if secure is not None else "INSECURE: anyone may join")
        print("ready " + " ".join(eps), flush=True)
        sig = signal.sigwait({signal.SIGINT, signal.SIGTERM})
        log.info("stopping on signal %d", sig)
    finally:
        session.close()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run_router(sys.argv[1:] or [DEFAULT_LISTEN]))  # insecure: for experiments by hand
