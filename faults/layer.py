"""The fault layer: the one place in the message path where links misbehave.

Every engine hands each message it sends over a directed link (sender ->
receiver) to :meth:`FaultLayer.transmit` with the current time ``now`` (s);
it gets back zero, one or two :class:`Delivery` copies, each due at
``deliver_at`` (s), and holds them in a :class:`DelayQueue` until then.

Determinism: each link draws from its own generator,
``numpy.random.default_rng([seed, sender, receiver, 0xFA17])``, so a link's
outcomes depend only on the seed, the link and its own message count, never
on the order in which other links are served. A faulty link consumes the
same fixed block of draws for every message whatever its fate (lost,
partitioned, delivered), so changing one parameter (say the loss rate) or
adding a partition leaves the draws of every other message alone. The bytes
flipped by corruption come from a second per-link stream
(``[seed, sender, receiver, 0xFA17, 1]``), and the head-of-line stalls of an
in-order link (``hol > 0``) from a third (``[seed, sender, receiver, 0xFA17, 2]``,
three uniforms per message whatever its fate), so that turning them on leaves
every other draw of the link alone.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from faults.models import GilbertElliott, corrupt_payload, delay_ms, hol_stall_ms, perturb_state
from swarm.core.errors import DecodeError
from swarm.core.faults_config import LINK_COUNTERS as COUNTERS
from swarm.core.faults_config import FaultsConfig, LinkParams
from swarm.core.formation import Formation
from swarm.core.messages import StateMsg

SALT = 0xFA17
# layout of the block of uniforms each message on a faulty link draws
_U_LOSS, _U_GE, _U_DUP, _U_DELAY, _U_REORDER, _U_CORRUPT = 0, 1, 2, 3, 5, 7
_N_U = 9  # delay, reorder and corrupt have one draw per copy (two copies at most)
_BLOCK = 256  # messages' worth of draws taken from a link's stream at once
# a copy due at ``deliver_at`` is handed over at the first tick k with
# deliver_at <= t_k - dt + DUE_EPS_S (swarm.engines.bus.FaultBus, faults.vector), s
DUE_EPS_S = 1e-9


@dataclass(frozen=True)
class Delivery:
    """One copy of a message, due at ``deliver_at`` (s).

    ``msg`` is the message to hand to the receiver (measurement noise already
    applied). ``payload`` is the caller's encoded bytes, byte-flipped when
    ``corrupted``: decode it then and reject it. A flip may leave the bytes
    decodable (a float's mantissa), so a receiver without a checksum should
    treat ``corrupted`` as the truth; without a payload, ``corrupted`` marks
    a copy the receiver must drop as undecodable.
    """

    deliver_at: float
    msg: Any
    payload: bytes | None
    corrupted: bool
    sender: int = -1
    receiver: int = -1


def usable(d: Delivery, decode: Callable[[bytes, int], Any]) -> Any | None:
    """The message a receiver may use from copy ``d``: its ``msg``, or, for a corrupted
    copy, what ``decode(payload, sender)`` makes of its flipped bytes; None (drop and
    count it) if that raises :class:`DecodeError` or there are no bytes."""
    if not d.corrupted:
        return d.msg
    if d.payload is None:
        return None
    try:
        return decode(d.payload, d.sender)
    except DecodeError:
        return None


class _Link:
    """State of one directed link: parameters, random streams, loss chain, counters."""

    __slots__ = ("sender", "receiver", "sender_layer", "receiver_layer", "params", "rng",
                 "_crng", "_seed", "ge", "counts", "_u", "_z", "_k", "_hrng", "_h", "_hk", "last_at")

    def __init__(self, seed: int, sender: int, receiver: int, sender_layer: int,
                 receiver_layer: int, params: LinkParams) -> None:
        self.sender, self.receiver = sender, receiver
        self.sender_layer, self.receiver_layer = sender_layer, receiver_layer
        self.params = params
        self._seed = seed
        self.rng = np.random.default_rng([seed, sender, receiver, SALT])
        self._crng: np.random.Generator | None = None
        u0 = float(self.rng.random())  # the Gilbert-Elliott start state, drawn for every link
        self.ge = (GilbertElliott(params.loss, params.mean_burst, u0)
                   if params.loss_model == "gilbert-elliott" and params.loss > 0.0 else None)
        self.counts = dict.fromkeys(COUNTERS, 0)
        self._u: list[list[float]] = []
        self._z: list[list[float]] = []
        self._k = 0
        self._hrng = (np.random.default_rng([seed, sender, receiver, SALT, 2])
                      if params.hol > 0.0 else None)
        self._h: list[list[float]] = []
        self._hk = 0
        self.last_at = -np.inf  # in-order link: no copy is due before the previous one

    def draws(self) -> tuple[list[float], list[float]]:
        """The fixed block of draws of the next message: _N_U uniforms and 3 normals.

        Drawn _BLOCK messages at a time (uniforms, then normals) so a message costs
        no numpy call; the stream is still the link's own and fixed per message."""
        k = self._k
        if k == len(self._u):
            self._u = self.rng.random((_BLOCK, _N_U)).tolist()
            self._z = self.rng.standard_normal((_BLOCK, 3)).tolist()
            k = 0
        self._k = k + 1
        return self._u[k], self._z[k]

    def hol_draws(self) -> list[float]:
        """The head-of-line draws of the next message (stall?, kind, length), from the
        link's third stream, _BLOCK messages at a time."""
        assert self._hrng is not None
        k = self._hk
        if k == len(self._h):
            self._h = self._hrng.random((_BLOCK, 3)).tolist()
            k = 0
        self._hk = k + 1
        return self._h[k]

    def corruption_rng(self) -> np.random.Generator:
        if self._crng is None:
            self._crng = np.random.default_rng([self._seed, self.sender, self.receiver, SALT, 1])
        return self._crng


class FaultLayer:
    """Seeded faults of every link between the UAVs ``ids`` (their layers ``layers``).

    ``config`` is the parsed ``[faults]`` table; ``seed`` (>= 0) is the run's
    seed. Raises :class:`~swarm.core.errors.ConfigError` if the config names an id or
    a layer the formation lacks.
    """

    def __init__(self, config: FaultsConfig, ids: Sequence[int], layers: Sequence[int],
                 seed: int) -> None:
        ids = [int(i) for i in ids]
        layers = [int(x) for x in layers]
        if len(ids) != len(layers):
            raise ValueError(f"{len(ids)} ids but {len(layers)} layers")
        if int(seed) < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        config.check_ids(ids, layers)
        self.config = config
        self.seed = int(seed)
        self.layer_of = dict(zip(ids, layers, strict=True))
        self._links: dict[tuple[int, int], _Link] = {}
        self._has_partitions = bool(config.partitions)

    @classmethod
    def for_formation(cls, config: FaultsConfig, f: Formation, seed: int) -> FaultLayer:
        """The fault layer of every link of formation ``f`` in a run of ``seed``."""
        return cls(config, f.ids, [int(x) for x in f.layer], seed)

    def corrupts(self, sender: int, receiver: int) -> bool:
        """True if the link may corrupt payloads: the sender then hands :meth:`transmit` the
        message's canonical bytes (those the in-process engine encodes) to flip."""
        return self._link(sender, receiver).params.corrupt > 0.0

    def passes_clean(self, sender: int, receiver: int) -> bool:
        """Nothing on the link sender -> receiver draws and no partition can cut it: every
        message passes, one copy, due at once (:meth:`transmit` only counts it)."""
        return not self._has_partitions and self._link(sender, receiver).params.clean

    def count_clean(self, sender: int, receiver: int) -> None:
        """What :meth:`transmit` counts of a message over a link that :meth:`passes_clean`,
        for one handed on without it (a composed process's own followers)."""
        c = self._link(sender, receiver).counts
        c["sent"] += 1
        c["delivered"] += 1

    def _link(self, sender: int, receiver: int) -> _Link:
        link = self._links.get((sender, receiver))
        if link is None:
            try:
                sl, rl = self.layer_of[sender], self.layer_of[receiver]
            except KeyError as e:
                raise ValueError(f"link {sender} -> {receiver}: UAV {e.args[0]} is not in "
                                 f"the formation") from None
            params = self.config.link_params(sender, receiver, sl, rl)
            link = _Link(self.seed, sender, receiver, sl, rl, params)
            self._links[(sender, receiver)] = link
        return link

    def params(self, sender: int, receiver: int) -> LinkParams:
        """Effective fault parameters of the link sender -> receiver."""
        return self._link(sender, receiver).params

    def transmit(self, sender: int, receiver: int, msg: Any, *, now: float,
                 payload: bytes | None = None) -> list[Delivery]:
        """Send ``msg`` (and its encoded ``payload``, if any) over sender -> receiver at
        ``now`` (s). Returns [] if it is lost or the link is partitioned, two copies if
        it is duplicated, else one; each copy is due at ``now`` + its delay (s)."""
        link = self._link(sender, receiver)
        c = link.counts
        c["sent"] += 1
        p = link.params
        if p.clean:  # nothing on this link draws: its stream is its own, so skip it
            if self._has_partitions and self.config.partitioned(
                    sender, receiver, link.sender_layer, link.receiver_layer, now=now):
                c["partitioned"] += 1
                return []
            c["delivered"] += 1
            return [Delivery(now, msg, payload, False, sender, receiver)]
        u, z = link.draws()
        h = link.hol_draws() if p.hol > 0.0 else None
        lost = link.ge.lost(u[_U_GE]) if link.ge is not None else u[_U_LOSS] < p.loss
        if self._has_partitions and self.config.partitioned(
                sender, receiver, link.sender_layer, link.receiver_layer, now=now):
            c["partitioned"] += 1
            return []
        if lost:
            c["lost"] += 1
            return []
        if isinstance(msg, StateMsg):
            msg = perturb_state(msg, z, noise_pos_m=p.noise_pos_m, bias_pos_m=p.bias_pos_m,
                                noise_psi_rad=p.noise_psi_rad)
        copies = 2 if u[_U_DUP] < p.duplicate else 1
        if copies == 2:
            c["duplicated"] += 1
        out = []
        for j in range(copies):
            d_ms = delay_ms(u[_U_DELAY + j], delay_ms=p.delay_ms, jitter_ms=p.jitter_ms,
                            jitter=p.jitter, pareto_shape=p.pareto_shape)
            if u[_U_REORDER + j] < p.reorder:
                d_ms += p.reorder_ms
            bad = u[_U_CORRUPT + j] < p.corrupt
            data = payload
            if bad:
                c["corrupted"] += 1
                if payload is not None:
                    data = corrupt_payload(payload, link.corruption_rng())
            at = now + d_ms * 1e-3
            if h is not None:  # an in-order link: held behind a lost segment, and behind the last
                if j == 0 and h[0] < p.hol:
                    c["stalled"] += 1
                    at += 1e-3 * hol_stall_ms(h[1], h[2], fast_ms=p.hol_fast_ms, fast_mean=p.hol_fast_mean,
                                              rto=p.hol_rto, rto_ms=p.hol_rto_ms, backoff=p.hol_backoff)
                at = max(at, link.last_at)
                link.last_at = at
            out.append(Delivery(at, msg, data, bad, sender, receiver))
        c["delivered"] += copies
        return out

    # ------------------------------------------------------------ metrics
    def link_counters(self, sender: int, receiver: int) -> dict[str, int]:
        """Counters of one link (a copy): sent, lost, partitioned, duplicated, corrupted,
        delivered. delivered = sent - lost - partitioned + duplicated; corrupted copies
        count as delivered."""
        link = self._links.get((sender, receiver))
        return dict(link.counts) if link is not None else dict.fromkeys(COUNTERS, 0)

    def counters(self) -> dict[str, dict[str, int]]:
        """Counters of every link used so far, keyed ``"sender->receiver"``, sorted."""
        return {f"{s}->{r}": dict(self._links[(s, r)].counts) for s, r in sorted(self._links)}

    def totals(self) -> dict[str, int]:
        """Counters summed over every link."""
        tot = dict.fromkeys(COUNTERS, 0)
        for link in self._links.values():
            for k, v in link.counts.items():
                tot[k] += v
        return tot


class DelayQueue:
    """Deliveries held until due: a heap keyed by (deliver_at, push order), so ties
    come out in the order they were pushed."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Delivery]] = []
        self._count = 0

    def push(self, delivery: Delivery) -> None:
        heapq.heappush(self._heap, (delivery.deliver_at, self._count, delivery))
        self._count += 1

    def extend(self, deliveries: Iterable[Delivery]) -> None:
        for d in deliveries:
            self.push(d)

    def pop_due(self, now: float) -> list[Delivery]:
        """Remove and return every delivery with ``deliver_at <= now`` (s), in order."""
        out = []
        h = self._heap
        while h and h[0][0] <= now:
            out.append(heapq.heappop(h)[2])
        return out

    def next_due(self) -> float | None:
        """Time (s) of the earliest held delivery, or None if empty."""
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        return len(self._heap)
