"""The one module that touches zenoh: configs, sessions, key expressions, and the
bridge from zenoh's callback threads into asyncio.

Conventions (docs/PROTOCOL.md): every session is explicit (``connect`` /
``listen`` endpoints, multicast scouting and gossip off), key expressions live
under ``swarm/<run>/``, and zenoh callbacks never block and never call zenoh:
they copy the payload and hand it to the event loop with
``loop.call_soon_threadsafe`` (coalesced: one wake-up drains the samples queued
when it runs, then yields to the loop and re-arms if more arrived).
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import os
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from swarm.core.errors import ConfigError

log = logging.getLogger(__name__)

EXPRESS = os.environ.get("SWARM_ZENOH_EXPRESS", "0") == "1"  # for measurements
DEFAULT_LEASE_MS = 1000  # agents: a frozen process is noticed after about 0.75 s
_RUN_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|unixsock-stream)/.+$")
ROOT = "swarm"


# ------------------------------------------------------------------ config
def check_endpoint(ep: str) -> str:
    """``ep`` if it is a zenoh endpoint ``<proto>/<address>``, with a port in 0-65535 for
    the IP protocols; else a :class:`ConfigError`."""
    if not _ENDPOINT.match(ep):
        raise ConfigError("--connect/--listen", ep, "expected an endpoint like tcp/127.0.0.1:7447")
    if not ep.startswith("unixsock-stream/"):
        addr = ep.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
        port = addr.rsplit(":", 1)[-1] if ":" in addr else ""
        if not (port.isdecimal() and int(port) <= 65535):
            raise ConfigError("--connect/--listen", ep, "expected host:port with a port in 0-65535")
    return ep


def session_config(*, mode: str = "client", connect: Sequence[str] = (),
                   listen: Sequence[str] = (), lease_ms: int | None = None,
                   connect_timeout_ms: int | None = None) -> zenoh.Config:
    """An explicit zenoh config: given endpoints only, no multicast scouting, no gossip.

    ``lease_ms`` is this session's own lease (how fast others notice it froze);
    ``connect_timeout_ms`` makes ``zenoh.open`` wait that long for the router
    instead of failing at once.
    """
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"bad zenoh mode {mode!r}")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    c.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
    if connect_timeout_ms is not None:
        c.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
    return c


def open_session(*, mode: str = "client", connect: Sequence[str] = (),
                 listen: Sequence[str] = (), lease_ms: int | None = None,
                 connect_timeout_ms: int | None = None) -> zenoh.Session:
    """``zenoh.open`` with :func:`session_config`; raises :class:`ConnectionError` if the
    router cannot be reached."""
    conf = session_config(mode=mode, connect=connect, listen=listen, lease_ms=lease_ms,
                          connect_timeout_ms=connect_timeout_ms)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        where = ", ".join([*connect, *listen]) or "(no endpoint)"
        raise ConnectionError(f"zenoh: cannot open a {mode} session on {where}: {e}") from None


# ------------------------------------------------------------------ keys
UAV_KINDS = ("state", "cmd", "pose", "obstacles", "report")


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run (``swarm/<run>/...``)."""

    run: str

    def __post_init__(self) -> None:
        if not _RUN_ID.match(self.run):
            raise ConfigError("--run", self.run, "run id must be 1-64 of A-Z a-z 0-9 _ . -")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run}"

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    def uav(self, uid: int, kind: str) -> str:
        return f"{self.prefix}/uav/{int(uid)}/{kind}"

    def state(self, uid: int) -> str:
        return self.uav(uid, "state")

    def cmd(self, uid: int) -> str:
        return self.uav(uid, "cmd")

    def pose(self, uid: int) -> str:
        return self.uav(uid, "pose")

    def obstacles(self, uid: int) -> str:
        return self.uav(uid, "obstacles")

    def report(self, uid: int) -> str:
        return self.uav(uid, "report")

    @property
    def tick(self) -> str:
        return f"{self.prefix}/world/tick"

    @property
    def config(self) -> str:
        return f"{self.prefix}/world/config"

    def alive_uav(self, uid: int) -> str:
        return f"{self.prefix}/alive/uav/{int(uid)}"

    @property
    def alive_world(self) -> str:
        return f"{self.prefix}/alive/world"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def launcher(self, op: str, uid: int) -> str:
        """The launcher's queryable of process faults: ``op`` is ``kill`` or ``restart``."""
        return f"{self.prefix}/launcher/{op}/{int(uid)}"

    @property
    def launcher_all(self) -> str:
        return f"{self.prefix}/launcher/**"

    def agent_faults(self, uid: int | str) -> str:
        """An agent's queryable of its fault-layer link counters (``*``: every agent)."""
        return f"{self.prefix}/agent/{uid}/faults"

    def parse_launcher(self, key: str) -> tuple[str, int] | None:
        """``(op, uav id)`` of a launcher key of this run, or None."""
        parts = key.split("/")
        if (len(parts) != 5 or parts[:3] != [ROOT, self.run, "launcher"]
                or parts[3] not in ("kill", "restart") or not parts[4].isdecimal()):
            return None
        return parts[3], int(parts[4])

    def parse(self, key: str) -> tuple[str, int | None]:
        """``(kind, uav id or None)`` of a data key of this run; kind ``"unknown"`` if the
        key is not one of the protocol's."""
        parts = key.split("/")
        if len(parts) < 3 or parts[0] != ROOT or parts[1] != self.run:
            return "unknown", None
        rest = parts[2:]
        if len(rest) == 3 and rest[0] == "uav" and rest[2] in UAV_KINDS:
            s = rest[1]
            if s.isdecimal() and s.isascii() and (s == "0" or s[0] != "0") and len(s) < 10:
                return rest[2], int(s)
            return rest[2], -1  # a UAV key with a malformed id: its sender cannot match
        if rest == ["world", "tick"]:
            return "tick", None
        return "unknown", None

    def parse_alive(self, key: str) -> str | int | None:
        """A liveliness key: a UAV id, ``"world"``, or None if it is not one of ours."""
        parts = key.split("/")
        if len(parts) < 4 or parts[:3] != [ROOT, self.run, "alive"]:
            return None
        if parts[3:] == ["world"]:
            return "world"
        if len(parts) == 5 and parts[3] == "uav" and parts[4].isdecimal():
            return int(parts[4])
        return None


# ------------------------------------------------------------------ bridge
SampleCallback = Callable[[zenoh.Sample], None]


class Inbox:
    """Callback -> asyncio bridge. The callbacks it makes run on zenoh's threads and only
    queue what they got; the handlers run on the event loop with ``(key, payload)``,
    ``(key, payload, rx_ns)``, ``(key, alive)`` or ``(query, None)``, in arrival order."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._q: collections.deque[tuple[Any, ...]] = collections.deque()
        self._armed = False
        self.closed = False

    def _push(self, item: tuple[Any, ...]) -> None:
        self._q.append(item)
        if not self._armed and not self.closed:
            self._armed = True
            try:
                self._loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # loop closed at shutdown
                self.closed = True

    def _drain(self) -> None:
        """Run the handlers of the items queued at wake-up only, then yield to the loop
        (signals, timers, other tasks) and come back for any that arrived meanwhile: a
        slow handler or a flood of samples never starves the event loop."""
        q = self._q
        for _ in range(len(q)):
            fn, *args = q.popleft()
            try:
                fn(*args)
            except Exception:  # a handler bug must not kill the loop's drain
                log.exception("handler of %s failed", args[0])
        self._armed = False
        if q and not self.closed:  # more arrived: re-arm (a second arm from _push is harmless)
            self._armed = True
            self._loop.call_soon(self._drain)

    def sample_callback(self, handler: Callable[[str, bytes], None]) -> SampleCallback:
        """A zenoh subscriber callback feeding ``handler(key, payload bytes)``."""
        push = self._push

        def cb(sample: zenoh.Sample) -> None:
            push((handler, str(sample.key_expr), sample.payload.to_bytes()))

        return cb

    def timed_sample_callback(self, handler: Callable[[str, bytes, int], None]
                              ) -> SampleCallback:
        """Like :meth:`sample_callback`, with the wall clock (``time.time_ns()``) at which
        the sample reached this process: ``handler(key, payload, rx_ns)``."""
        push = self._push
        now = time.time_ns

        def cb(sample: zenoh.Sample) -> None:
            push((handler, str(sample.key_expr), sample.payload.to_bytes(), now()))

        return cb

    def liveliness_callback(self, handler: Callable[[str, bool], None]) -> SampleCallback:
        """A liveliness subscriber callback feeding ``handler(key, alive)``."""
        push = self._push
        put = zenoh.SampleKind.PUT

        def cb(sample: zenoh.Sample) -> None:
            push((handler, str(sample.key_expr), sample.kind == put))

        return cb

    def query_callback(self, handler: Callable[[zenoh.Query, None], None]
                       ) -> Callable[[zenoh.Query], None]:
        """A queryable callback: the query is answered by ``handler(query, None)`` on the loop."""
        push = self._push

        def cb(query: zenoh.Query) -> None:
            push((handler, query, None))

        return cb


class Mesh:
    """One process's zenoh session and everything declared on it, undeclared in reverse
    order by :meth:`close` (a session left open with callback subscribers hangs the
    interpreter at exit)."""

    def __init__(self, session: zenoh.Session, keys: Keys, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self.keys = keys
        self.inbox = Inbox(loop)
        self._entities: list[Any] = []

    @classmethod
    def open(cls, keys: Keys, loop: asyncio.AbstractEventLoop, *, connect: Sequence[str],
             lease_ms: int | None = None, connect_timeout_ms: int | None = None) -> Mesh:
        s = open_session(mode="client", connect=connect, lease_ms=lease_ms,
                         connect_timeout_ms=connect_timeout_ms)
        return cls(s, keys, loop)

    def publisher(self, key: str, *, reliable: bool, express: bool | None = None) -> zenoh.Publisher:
        """A publisher at real-time priority. ``reliable`` ones block on congestion
        (lockstep, and rare messages that must arrive); the others drop congested samples
        and the newest data wins (realtime). Not express by default: an idle link sends at
        once anyway, and a burst (the world's tick) shares frames, at a quarter of the CPU
        per message."""
        cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        ex = EXPRESS if express is None else express
        pub = self.session.declare_publisher(key, express=ex, congestion_control=cc,
                                             priority=zenoh.Priority.REAL_TIME)
        self._entities.append(pub)
        return pub

    def subscribe(self, key: str, handler: Callable[[str, bytes], None], *,
                  remote_only: bool = False) -> zenoh.Subscriber:
        kw = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
        sub = self.session.declare_subscriber(key, self.inbox.sample_callback(handler), **kw)
        self._entities.append(sub)
        return sub

    def subscribe_timed(self, key: str, handler: Callable[[str, bytes, int], None]
                        ) -> zenoh.Subscriber:
        """:meth:`subscribe` with the arrival wall clock (ns) as a third argument."""
        sub = self.session.declare_subscriber(key, self.inbox.timed_sample_callback(handler))
        self._entities.append(sub)
        return sub

    def watch_liveliness(self, key: str, handler: Callable[[str, bool], None]) -> zenoh.Subscriber:
        """Liveliness subscriber with history: current tokens arrive as PUT first."""
        sub = self.session.liveliness().declare_subscriber(
            key, self.inbox.liveliness_callback(handler), history=True)
        self._entities.append(sub)
        return sub

    def token(self, key: str) -> zenoh.LivelinessToken:
        tok = self.session.liveliness().declare_token(key)
        self._entities.append(tok)
        return tok

    def queryable(self, key: str, handler: Callable[[zenoh.Query, None], None]) -> zenoh.Queryable:
        q = self.session.declare_queryable(key, self.inbox.query_callback(handler))
        self._entities.append(q)
        return q

    def close(self) -> None:
        self.inbox.closed = True
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:  # already gone with a broken session
                log.debug("undeclare failed", exc_info=True)
        self._entities.clear()
        try:
            self.session.close()
        except Exception:
            log.debug("session close failed", exc_info=True)


def get_blocking(session: zenoh.Session, selector: str, timeout_s: float) -> list[bytes]:
    """Blocking ``session.get``: the payloads of every ok reply (run it in a thread)."""
    out = []
    for rep in session.get(selector, timeout=timeout_s):
        if rep.ok is not None:
            out.append(rep.ok.payload.to_bytes())
    return out


def endpoints(values: Iterable[str]) -> list[str]:
    """Comma- or repeat-separated endpoint arguments, checked."""
    out = []
    for v in values:
        out.extend(check_endpoint(e.strip()) for e in v.split(",") if e.strip())
    return out
