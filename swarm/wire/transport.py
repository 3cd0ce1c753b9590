"""The one module that touches zenoh: configs, sessions, key expressions, and the
bridge from zenoh's callback threads into asyncio.

Conventions (docs/PROTOCOL.md): every session is explicit (``connect`` /
``listen`` endpoints, multicast scouting and gossip off), key expressions live
under ``swarm/<run>/``, and zenoh callbacks never block and never call zenoh:
they copy the payload and hand it to the event loop with
``loop.call_soon_threadsafe`` (coalesced: one wake-up drains the samples queued
when it runs, then yields to the loop and re-arms if more arrived), or queue it
without a wake-up; inputs read once a period stay in zenoh rings instead
(:class:`Inbox`, :meth:`Mesh.subscribe_polled`).
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from swarm.core.errors import ConfigError
from swarm.wire import codec
from swarm.wire.keys import Key, check_router_tls, diagnose_refusal, size_filter

log = logging.getLogger(__name__)

EXPRESS = os.environ.get("SWARM_ZENOH_EXPRESS", "0") == "1"  # for measurements
# for measurements: every sample wakes the event loop, also on subscriptions that would
# wait for the next poll (a realtime agent's control period, the world's tick): the
# receive path before they did (bench/bench_agent_floor.py --agent-rx wake)
WAKE_ALWAYS = os.environ.get("SWARM_RX_WAKE", "0") == "1"
FAILOVER_OPEN_TIMEOUT_MS = 1000  # several routers: the time a client gives one to answer
DEFAULT_LEASE_MS = 1000  # agents: a frozen process is noticed after about 0.75 s
MAX_WAITING_KEYS = 4096  # keys with a sample waiting for the event loop, at most
MAX_WAITING_EVENTS = 4096  # liveliness changes and queries waiting, at most
POLL_RING = 8  # samples a polled key holds between two polls (zenoh's ring drops the oldest beyond)
MAX_MESSAGE_BYTES = 1 << 20  # zenoh reassembles no larger message (1 MiB; the largest kind is 512 KiB)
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
                   connect_timeout_ms: int | None = None, key: Key | None = None,
                   secure: Path | None = None) -> zenoh.Config:
    """An explicit zenoh config: given endpoints only, no multicast scouting, no gossip.

    ``lease_ms`` is this session's own lease (how fast others notice it froze);
    ``connect_timeout_ms`` makes ``zenoh.open`` wait that long for the router
    instead of failing at once. ``key`` (a client's :class:`~swarm.wire.keys.Key`) or
    ``secure`` (a router's key set directory) start from that config fragment: the
    credentials, the access control list, TLS.
    """
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"bad zenoh mode {mode!r}")
    if secure is not None:
        d = Path(secure)
        c = zenoh.Config.from_file(str(d / "router.json5"))
        # the set's own files wherever the directory now is (copied, moved, mounted)
        for where, name in (("transport/auth/usrpwd/dictionary_file", "passwords.txt"),
                            ("transport/link/tls/listen_certificate", "router-cert.pem"),
                            ("transport/link/tls/listen_private_key", "router-key.pem"),
                            ("transport/link/tls/root_ca_certificate", "ca.pem")):
            c.insert_json5(where, json.dumps(str(d / name)))
    elif key is not None:
        c = key.config()
    else:
        c = zenoh.Config()
        if mode == "router":  # size limits are not credentials: an insecure router has them too
            c.insert_json5("low_pass_filter", json.dumps(size_filter()))
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    c.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    # no fragmented message larger than this is reassembled (zenoh's default is 1 GiB)
    c.insert_json5("transport/link/rx/max_message_size", json.dumps(MAX_MESSAGE_BYTES))
    # zenoh's shared-memory transport maps a 16 MiB pool in a process on the first message
    # over 3 KiB it handles (the router too, for messages its size limit then drops: a
    # flood of large payloads cost it +20 to +36 MiB); the swarm's messages are small and
    # cross TCP or TLS anyway (docs/PROTOCOL.md, "Sessions")
    c.insert_json5("transport/shared_memory/enabled", "false")
    if mode == "client" and len(connect) > 1:
        # several routers: a router whose link is cut closes nothing. The client notices
        # it after its own lease (back on the next router after 2.0 s with 1 s, 4.3 s with
        # zenoh's 10 s: bench/bench_failover.py), and a router that does not answer is
        # given up after this and the next one tried (zenoh: 10 s)
        if lease_ms is None:
            lease_ms = DEFAULT_LEASE_MS
        c.insert_json5("transport/unicast/open_timeout", json.dumps(FAILOVER_OPEN_TIMEOUT_MS))
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
    if connect_timeout_ms is not None:
        c.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
    return c


def open_session(*, mode: str = "client", connect: Sequence[str] = (),
                 listen: Sequence[str] = (), lease_ms: int | None = None,
                 connect_timeout_ms: int | None = None, key: Key | None = None,
                 secure: Path | None = None) -> zenoh.Session:
    """``zenoh.open`` with :func:`session_config`. A router that refuses the session's
    credentials (or their absence) is a :class:`ConfigError` saying so; a router that
    cannot be reached a :class:`ConnectionError`."""
    conf = session_config(mode=mode, connect=connect, listen=listen, lease_ms=lease_ms,
                          connect_timeout_ms=connect_timeout_ms, key=key, secure=secure)
    if key is not None and key.ca is not None:
        for ep in connect:
            check_router_tls(ep, key.ca, str(key.path))
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        if mode == "client":
            diagnose_refusal(connect, key)
        where = ", ".join([*connect, *listen]) or "(no endpoint)"
        raise ConnectionError(f"zenoh: cannot open a {mode} session on {where}: {e}") from None


# ------------------------------------------------------------------ keys
UAV_KINDS = ("state", "cmd", "pose", "obstacles", "neighbors", "report")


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

    def neighbors(self, uid: int) -> str:
        return self.uav(uid, "neighbors")

    def report(self, uid: int) -> str:
        return self.uav(uid, "report")

    def group(self, gid: str, kind: str) -> str:
        """A key of the batched wire: ``group/<gid>/poses`` or ``.../cmds`` (gid:
        :func:`swarm.wire.codec.group_key`)."""
        return f"{self.prefix}/group/{gid}/{kind}"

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

    def alive_world_id(self, zid: str) -> str:
        """The token that names one world process of the run (``alive/world`` is shared)."""
        return f"{self.prefix}/alive/world-id/{zid}"

    @property
    def alive_world_ids(self) -> str:
        return f"{self.prefix}/alive/world-id/*"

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
            uid = codec.canonical_id(rest[1])
            return rest[2], -1 if uid is None else uid  # a malformed id: its sender cannot match
        if rest == ["world", "tick"]:
            return "tick", None
        if len(rest) == 3 and rest[0] == "group" and rest[2] in codec.BATCH_KINDS:
            return rest[2], None  # the batched wire: the group is in rest[1] (codec.group_of_key)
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
Ring = tuple[Any, str, Callable[..., None], bool]  # (subscriber, its exact key, handler, timed)


class Inbox:
    """Callback -> asyncio bridge, bounded. The callbacks it makes run on zenoh's threads and
    only queue what they got; the handlers run on the event loop with ``(key, payload)``,
    ``(key, payload, rx_ns)``, ``(key, alive)`` or ``(query, None)``.

    Trust nothing that arrives, not even its rate:

    - a data sample larger than its key's byte cap (``cap(key)``) is dropped in the
      callback, unread and uncopied, and counted (:attr:`oversize`, by kind);
    - data samples are newest-wins per key: one waiting sample per key at most, a newer
      one replaces it and the older is counted (:attr:`superseded`, by kind), so a flood on
      a key costs the loop one handler call per wake-up, not one per sample; with a
      ``rank`` (a sample's tick, read in the callback), the higher rank wins instead of the
      later arrival, and a sample ranked None is dropped and counted (:attr:`refused`, by
      kind), so replayed old samples cannot push out the newest real one;
    - at most ``max_keys`` keys wait at once, and ``max_fifo`` liveliness changes and
      queries (kept in order, none replaced); beyond, samples are dropped and counted
      (:attr:`overflow`).

    Handlers run in arrival order of the keys. A handler that raises stops nothing but
    itself: ``on_error(exc)`` decides (the default logs).

    Read once a period instead of on arrival (a realtime agent's inputs, the world's
    commands in realtime), two cheaper ways (bench/bench_receive.py: a sample that wakes
    the loop costs about 17 us of CPU, one queued without waking it 12 us, one left in a
    ring 2 us):

    - ``wake=False``: the callback checks and queues the sample as above but does not wake
      the loop; it waits for the next wake-up or :meth:`poll`, whichever is first (a
      leader's states: their rank is checked on arrival, so that a flood of replayed old
      states cannot push the newest out);
    - :meth:`Mesh.subscribe_polled`: the samples stay in a zenoh ring of :data:`POLL_RING` on one exact key
      (no Python runs in zenoh's thread); :meth:`poll` takes the newest, drops and counts
      an oversize one, and counts the others it finds as superseded (a ring's own
      overwrites, more than :data:`POLL_RING` samples between two polls, are not seen)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, *, max_keys: int = MAX_WAITING_KEYS,
                 max_fifo: int = MAX_WAITING_EVENTS,
                 on_error: Callable[[BaseException], None] | None = None) -> None:
        self._loop = loop
        self._lock = threading.Lock()
        self._latest: dict[tuple[int, str], tuple[Any, ...]] = {}
        self._order: collections.deque[tuple[int, str] | tuple[Any, ...]] = collections.deque()
        self._fifo = 0
        self._armed = False
        self.closed = False
        self.max_keys, self.max_fifo = max_keys, max_fifo
        self.on_error = on_error
        self.superseded: collections.Counter[str] = collections.Counter()
        self.oversize: collections.Counter[str] = collections.Counter()
        self.refused: collections.Counter[str] = collections.Counter()
        self._ranks: dict[tuple[int, str], int] = {}
        self.overflow = 0

    def _arm(self) -> None:  # with the lock held
        if not self._armed and not self.closed:
            self._armed = True
            try:
                self._loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # loop closed at shutdown
                self.closed = True

    def _push_latest(self, slot: tuple[int, str], item: tuple[Any, ...], rank: int | None = None,
                     wake: bool = True) -> None:
        with self._lock:
            if slot in self._latest:
                self.superseded[key_kind(slot[1])] += 1
                if rank is not None:
                    if rank < self._ranks[slot]:
                        return  # the waiting one is newer: it stays
                    self._ranks[slot] = rank
            elif len(self._latest) >= self.max_keys:
                self.overflow += 1
                return
            else:
                self._order.append(slot)
                if rank is not None:
                    self._ranks[slot] = rank
            self._latest[slot] = item
            if wake:
                self._arm()

    def _push(self, item: tuple[Any, ...]) -> None:
        with self._lock:
            if self._fifo >= self.max_fifo:
                self.overflow += 1
                return
            self._fifo += 1
            self._order.append(item)
            self._arm()

    def _drain(self) -> None:
        """Run the handlers of what waited at wake-up only, then yield to the loop (signals,
        timers, other tasks); whatever arrives meanwhile arms the next wake-up."""
        with self._lock:
            order, self._order = self._order, collections.deque()
            items = []
            for slot in order:
                if len(slot) == 2 and type(slot[0]) is int:  # a newest-wins key
                    items.append(self._latest.pop(slot))  # type: ignore[arg-type]
                    self._ranks.pop(slot, None)  # type: ignore[call-overload]
                else:
                    self._fifo -= 1
                    items.append(slot)
            self._armed = False
        for fn, *args in items:
            self._call(fn, args)

    def _call(self, fn: Callable[..., None], args: Sequence[Any]) -> None:
        try:
            fn(*args)
        except Exception as e:  # noqa: BLE001 - the handler's bug is reported, not the loop's
            if self.on_error is not None:
                self.on_error(e)
            else:
                log.exception("handler of %s failed", args[0])

    def poll(self, rings: Sequence[Ring] = ()) -> None:
        """Run, on the event loop's thread, the handlers of what waits now: the newest sample
        of each of ``rings`` (:meth:`Mesh.subscribe_polled`), then the samples queued by
        ``wake=False`` callbacks (and anything else waiting)."""
        kind_of = key_kind
        for sub, key, handler, timed in rings:
            newest, n, big, cap = None, 0, 0, max_bytes(key)
            while (smp := sub.try_recv()) is not None:
                if len(smp.payload) > cap:
                    big += 1
                    continue
                newest = smp
                n += 1
            if big or n > 1:
                with self._lock:
                    if big:
                        self.oversize[kind_of(key)] += big
                    if n > 1:
                        self.superseded[kind_of(key)] += n - 1
            if newest is None:
                continue
            raw = newest.payload.to_bytes()
            if timed:
                ts = newest.timestamp
                ns = int(ts.get_time().timestamp() * 1e9) if ts is not None else time.time_ns()
                self._call(handler, (key, raw, ns))
            else:
                self._call(handler, (key, raw))
        if self._order:
            self._drain()

    def counts(self) -> dict[str, Any]:
        """What the bounds dropped so far (``superseded`` and ``oversize`` by kind)."""
        with self._lock:
            return {"superseded": dict(self.superseded), "oversize": dict(self.oversize),
                    "refused": dict(self.refused), "overflow": self.overflow}

    def sample_callback(self, handler: Callable[[str, bytes], None], *, timed: bool = False,
                        rank: Callable[[bytes], int | None] | None = None,
                        every: bool = False, wake: bool | Callable[[str], bool] = True) -> SampleCallback:
        """A zenoh subscriber callback feeding ``handler(key, payload bytes)`` (with
        ``timed``: ``handler(key, payload, rx_ns)``, the wall clock at which the sample
        reached this process), newest-wins per key (or highest ``rank``, see the class),
        oversized samples dropped unread. ``every``: no sample replaces another (a lockstep
        follower needs each leader state); they wait in the bounded FIFO instead.
        ``wake=False`` (or ``wake(key)`` False): the sample waits for the next wake-up or
        :meth:`poll` (newest-wins keys only)."""
        if every and wake is not True:
            raise ValueError("every sample in order needs the loop woken for each")
        wakes: Callable[[str], bool] | None = None
        if WAKE_ALWAYS or wake is True:
            wake = True
        elif callable(wake):
            wakes = wake
        fifo = self._push
        push, hid, oversize, refused, lock = self._push_latest, id(handler), self.oversize, self.refused, self._lock
        now = time.time_ns

        def cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            payload = sample.payload
            if len(payload) > max_bytes(key):
                with lock:
                    oversize[key_kind(key)] += 1
                return
            raw = payload.to_bytes()
            r = None
            if rank is not None:
                r = rank(raw)
                if r is None:
                    with lock:
                        refused[key_kind(key)] += 1
                    return
            if every:
                fifo((handler, key, raw, now()) if timed else (handler, key, raw))
                return
            w = wake if wakes is None else wakes(key)
            if timed:
                push((hid, key), (handler, key, raw, now()), r, w)
            else:
                push((hid, key), (handler, key, raw), r, w)

        return cb

    def liveliness_callback(self, handler: Callable[[str, bool], None]) -> SampleCallback:
        """A liveliness subscriber callback feeding ``handler(key, alive)``, in order."""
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


def key_kind(key: str) -> str:
    """The message kind a key of the protocol carries (its last part: ``state``, ``cmd``,
    ``tick``, ...), ``other`` for any other key."""
    last = key.rsplit("/", 1)[-1]
    return last if last in codec.MAX_BYTES else "other"


def max_bytes(key: str) -> int:
    """The byte cap of a sample on ``key``: its kind's (:data:`swarm.wire.codec.MAX_BYTES`);
    any other key's samples are refused by the decoder anyway, and kept to 4 KiB here."""
    return codec.MAX_BYTES.get(key.rsplit("/", 1)[-1], 4096)


class Mesh:
    """One process's zenoh session and everything declared on it, undeclared in reverse
    order by :meth:`close` (a session left open with callback subscribers hangs the
    interpreter at exit)."""

    def __init__(self, session: zenoh.Session, keys: Keys, loop: asyncio.AbstractEventLoop) -> None:
        self.session = session
        self.keys = keys
        self.inbox = Inbox(loop)
        self._entities: list[Any] = []
        self._rings: list[Ring] = []

    @classmethod
    def open(cls, keys: Keys, loop: asyncio.AbstractEventLoop, *, connect: Sequence[str],
             lease_ms: int | None = None, connect_timeout_ms: int | None = None,
             key: Key | None = None) -> Mesh:
        s = open_session(mode="client", connect=connect, lease_ms=lease_ms,
                         connect_timeout_ms=connect_timeout_ms, key=key)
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

    def matching(self, pub: zenoh.Publisher) -> Matching:
        """Whether any subscriber matches ``pub`` now, kept by zenoh's matching listener
        (read for free; :attr:`zenoh.Publisher.matching_status` costs a walk of the
        session's routes each call)."""
        m = Matching()
        self._entities.append(pub.declare_matching_listener(m.changed))
        m.on = pub.matching_status.matching  # after the listener: a later change is not missed
        return m

    def subscribe(self, key: str, handler: Callable[[str, bytes], None], *,
                  remote_only: bool = False, every: bool = False,
                  wake: bool | Callable[[str], bool] = True) -> zenoh.Subscriber:
        """``every``: each sample reaches ``handler`` (bounded FIFO; lockstep), else the
        newest per key (see :class:`Inbox`); ``wake=False``: at the next :meth:`Inbox.poll`."""
        kw = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
        cb = self.inbox.sample_callback(handler, every=every, wake=wake)
        sub = self.session.declare_subscriber(key, cb, **kw)
        self._entities.append(sub)
        return sub

    def subscribe_timed(self, key: str, handler: Callable[[str, bytes, int], None], *,
                        rank: Callable[[bytes], int | None] | None = None,
                        every: bool = False, wake: bool = True) -> zenoh.Subscriber:
        """:meth:`subscribe` with the arrival wall clock (ns) as a third argument (``rank``,
        ``every`` and ``wake``: see :meth:`Inbox.sample_callback`)."""
        cb = self.inbox.sample_callback(handler, timed=True, rank=rank, every=every, wake=wake)
        sub = self.session.declare_subscriber(key, cb)
        self._entities.append(sub)
        return sub

    def subscribe_polled(self, key: str, handler: Callable[..., None], *, timed: bool = False) -> zenoh.Subscriber:
        """The newest sample on the exact ``key``, handed to ``handler`` at each
        :meth:`Inbox.poll` only (a zenoh ring: no Python runs on arrival; see
        :class:`Inbox`); ``timed``: with its router's timestamp, ns, as a third argument."""
        if "*" in key or "$" in key:
            raise ValueError(f"a polled ring needs one exact key, not {key!r}")
        if WAKE_ALWAYS:  # measuring the old way: a callback waking the loop per sample
            return self.subscribe_timed(key, handler) if timed else self.subscribe(key, handler)
        sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(POLL_RING))
        self._rings.append((sub, key, handler, timed))
        self._entities.append(sub)
        return sub

    def poll(self, *scopes: Mesh) -> None:
        """What waits now: the newest sample of each of this mesh's (this scope's) polled
        rings and of ``scopes``' (a composed process's agents: one pass for all), then
        what the process's inbox holds (:meth:`Inbox.poll`)."""
        rings = self._rings
        if scopes:
            rings = [*rings, *(r for m in scopes for r in m._rings)]
        self.inbox.poll(rings)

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

    def scope(self) -> MeshScope:
        """What one of several agents of this process declares (:class:`MeshScope`)."""
        return MeshScope(self)

    def _undeclare(self) -> None:
        """Undeclare what was declared here, newest first."""
        self._rings = []
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:  # already gone with a broken session
                log.debug("undeclare failed", exc_info=True)
        self._entities.clear()

    def close(self) -> None:
        self.inbox.closed = True
        self._undeclare()
        try:
            self.session.close()
        except Exception:
            log.debug("session close failed", exc_info=True)


class Matching:
    """A publisher's matching status (:meth:`Mesh.matching`): ``on`` while a subscriber
    matches it, as zenoh's thread notifies each change (the callback calls no zenoh, as
    every callback here; zenoh notifies in the order of the changes)."""

    def __init__(self) -> None:
        self.on = False

    def changed(self, status: zenoh.MatchingStatus) -> None:
        self.on = bool(status.matching)


class MeshScope(Mesh):
    """The part of a shared :class:`Mesh` one composed agent declares (``swarm agent --id
    3,4,5``): the same session and inbox; :meth:`close` undeclares only its own
    entities (its token goes: the world sees that UAV leave), never the session."""

    def __init__(self, parent: Mesh) -> None:  # noqa: D107 - shares the parent's session
        self.session = parent.session
        self.keys = parent.keys
        self.inbox = parent.inbox
        self._entities = []
        self._rings = []

    def close(self) -> None:
        self._undeclare()


def get_replies(session: zenoh.Session, selector: str, timeout_s: float) -> list[tuple[bytes, str]]:
    """Blocking ``session.get``: ``(payload, replier's session id)`` of every ok reply."""
    out = []
    for rep in session.get(selector, timeout=timeout_s):
        if rep.ok is not None:
            rid = rep.replier_id
            out.append((rep.ok.payload.to_bytes(), str(rid.zid) if rid is not None else ""))
    return out


def liveliness_keys(session: zenoh.Session, selector: str, timeout_s: float = 1.0) -> list[str]:
    """Blocking liveliness ``get``: the last part of every token's key alive now."""
    return [str(rep.ok.key_expr).rsplit("/", 1)[-1]
            for rep in session.liveliness().get(selector, timeout=timeout_s) if rep.ok is not None]


def get_blocking(session: zenoh.Session, selector: str, timeout_s: float) -> list[bytes]:
    """Blocking ``session.get``: the payloads of every ok reply (run it in a thread)."""
    out = []
    for rep in session.get(selector, timeout=timeout_s):
        if rep.ok is not None:
            out.append(rep.ok.payload.to_bytes())
    return out


def endpoints(values: Iterable[str]) -> list[str]:
    """Comma- or repeat-separated endpoint arguments, checked; a plain ``udp/`` endpoint
    gets a warning (bench/KERNEL_FAULTS.md): zenoh closes a UDP session on any local send
    error (a drop by this host's firewall fails ``send()`` with EPERM) and the router
    refuses the reconnect until the old session's lease ends, so a lossy host firewall
    delivers almost nothing; ``tcp/``, ``tls/`` or ``udp/...?rel=1`` (QUIC) do not."""
    out = []
    for v in values:
        out.extend(check_endpoint(e.strip()) for e in v.split(",") if e.strip())
    for ep in out:
        if ep.startswith("udp/") and "rel=1" not in ep:
            log.warning("endpoint %s: zenoh's UDP transport drops the whole session on a local send error "
                        "(a firewall drop at this host) and reconnects only after the lease; prefer tcp/, tls/ "
                        "or %s?rel=1 (bench/KERNEL_FAULTS.md)", ep, ep.split("?", 1)[0])
    return out
