"""The ``[faults]`` table of a scenario: TOML decoded into frozen dataclasses, strictly.

Part of the scenario's schema (the core's configuration); the fault layer that applies
it is :mod:`faults.layer`, the process-fault schedule is the world's
(:meth:`FaultsConfig.process_schedule`).

Unknown keys, wrong types, out-of-range and non-finite numbers raise
:class:`~swarm.core.errors.ConfigError` naming the file and the dotted key
(``faults.loss``, ``faults.link[0].from``, ...). Every default means "no
fault", so an empty table is a fault-free run.

Layout (``[faults]`` holds the defaults of every directed link)::

    [faults]
    preset = "tcp-loss-5"       # optional: named link settings (PRESETS), keys below win
    delay_ms = 100.0            # per-link keys: see LinkParams
    loss = 0.1
    compensation = false        # global only
    compensation_max_s = 1.0    # global only
    stale_after_s = 0.5         # global only
    [[faults.link]]             # overrides for a selection of links, later entries win
    from = [3]                  # or from_layers = [..]; omitted: every sender
    to = [5]                    # or to_layers = [..]; omitted: every receiver
    delay_ms = 300.0
    [[faults.partition]]        # cuts the selected links during [t0_s, t1_s)
    t0_s = 10.0
    t1_s = 12.0
    from = [1]
    to = [2, 3]
    [[faults.process]]          # kill (and optionally restart) one UAV's process
    uav = 4
    kill_at_s = 15.0
    restart_at_s = 20.0

A link is (sender, receiver): the receiver gets the sender's messages.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from swarm.core.errors import ConfigError

JITTER_KINDS = ("uniform", "normal", "pareto")
# the fault layer's counters of one link (faults.layer.FaultLayer.link_counters)
LINK_COUNTERS = ("sent", "lost", "partitioned", "duplicated", "corrupted", "delivered", "stalled")
LOSS_MODELS = ("bernoulli", "gilbert-elliott")


def _f(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
       above: float | None = None, choices: tuple[str, ...] | None = None) -> Any:
    """A field with its doc and bounds: ``lo <= v <= hi``, ``v > above``."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "above": above, "choices": choices}
    if isinstance(default, tuple):
        return field(default=default, metadata={**meta, "pair": True})
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class LinkParams:
    """Fault parameters of one directed link (sender -> receiver); defaults: no fault."""

    delay_ms: float = _f(0.0, "constant transport delay, ms", lo=0.0)
    jitter_ms: float = _f(0.0, "delay spread, ms: the std (uniform, normal) or the mean "
                          "extra delay (pareto)", lo=0.0)
    jitter: str = _f("normal", "jitter distribution: uniform | normal | pareto",
                     choices=JITTER_KINDS)
    pareto_shape: float = _f(3.0, "shape of the pareto (Lomax) jitter; > 2 for a finite std",
                             above=1.0)
    loss: float = _f(0.0, "mean loss probability per message", lo=0.0, hi=1.0)
    loss_model: str = _f("bernoulli", "bernoulli | gilbert-elliott", choices=LOSS_MODELS)
    mean_burst: float = _f(4.0, "mean loss burst length of gilbert-elliott, messages",
                           lo=1.0)
    duplicate: float = _f(0.0, "probability a message is delivered twice", lo=0.0, hi=1.0)
    reorder: float = _f(0.0, "probability a copy gets the extra delay reorder_ms",
                        lo=0.0, hi=1.0)
    reorder_ms: float = _f(50.0, "extra delay of a reordered copy, ms", lo=0.0)
    corrupt: float = _f(0.0, "probability a copy has 1-3 bytes of its payload flipped",
                        lo=0.0, hi=1.0)
    hol: float = _f(0.0, "in-order link (TCP): probability a message is held by a lost "
                    "segment (a head-of-line stall: every later message waits behind it)",
                    lo=0.0, hi=1.0)
    hol_fast_ms: float = _f(20.0, "a stall that the next segment ends (fast retransmit): this "
                            "per count, ms (one message period at 50 Hz)", lo=0.0)
    hol_fast_mean: float = _f(1.6, "mean count (>= 1, geometric) of hol_fast_ms in such a stall",
                              lo=1.0)
    hol_rto: float = _f(0.1, "share of the stalls that wait a retransmission timeout",
                        lo=0.0, hi=1.0)
    hol_rto_ms: float = _f(200.0, "the retransmission timeout, ms (Linux's minimum)", lo=0.0)
    hol_backoff: float = _f(0.25, "probability a timeout doubles once more (the resend lost "
                            "again)", lo=0.0, hi=0.99)
    noise_pos_m: float = _f(0.0, "std of the error added to a received x, y, m", lo=0.0)
    bias_pos_m: tuple[float, float] = _f((0.0, 0.0), "constant error added to a received "
                                         "(x, y), m")
    noise_psi_rad: float = _f(0.0, "std of the error added to a received heading, rad",
                              lo=0.0)

    @property
    def clean(self) -> bool:
        """True if this link passes every message unchanged, at once."""
        return (self.delay_ms == 0.0 and self.jitter_ms == 0.0 and self.loss == 0.0
                and self.duplicate == 0.0 and (self.reorder == 0.0 or self.reorder_ms == 0.0)
                and self.corrupt == 0.0 and self.hol == 0.0 and self.noise_pos_m == 0.0
                and self.bias_pos_m == (0.0, 0.0) and self.noise_psi_rad == 0.0)


LINK_KEYS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(LinkParams))
_LINK_FIELDS = {f.name: f for f in dataclasses.fields(LinkParams)}
_SELECT_KEYS = ("from", "to", "from_layers", "to_layers")


@dataclass(frozen=True)
class LinkSelector:
    """A set of directed links; ``None`` in a slot selects every sender (receiver)."""

    senders: frozenset[int] | None = None
    receivers: frozenset[int] | None = None
    sender_layers: frozenset[int] | None = None
    receiver_layers: frozenset[int] | None = None

    def to_table(self) -> dict[str, list[int]]:
        out = {}
        for name, got in zip(_SELECT_KEYS, (self.senders, self.receivers, self.sender_layers,
                                            self.receiver_layers), strict=True):
            if got is not None:
                out[name] = sorted(got)
        return out

    def matches(self, sender: int, receiver: int, sender_layer: int, receiver_layer: int) -> bool:
        return ((self.senders is None or sender in self.senders)
                and (self.receivers is None or receiver in self.receivers)
                and (self.sender_layers is None or sender_layer in self.sender_layers)
                and (self.receiver_layers is None or receiver_layer in self.receiver_layers))


@dataclass(frozen=True)
class LinkOverride:
    """One ``[[faults.link]]`` entry: the keys it sets, on the links it selects."""

    select: LinkSelector
    values: Mapping[str, Any]
    key: str  # "faults.link[i]", for error messages


@dataclass(frozen=True)
class Partition:
    """One ``[[faults.partition]]``: every selected link is cut for t in [t0_s, t1_s)."""

    t0_s: float
    t1_s: float
    select: LinkSelector
    key: str

    def cuts(self, sender: int, receiver: int, sender_layer: int, receiver_layer: int, *,
             now: float) -> bool:
        """True if the link is cut at ``now`` (s)."""
        return (self.t0_s <= now < self.t1_s
                and self.select.matches(sender, receiver, sender_layer, receiver_layer))


@dataclass(frozen=True)
class ProcessFault:
    """One ``[[faults.process]]``: UAV ``uav`` is killed at ``kill_at_s`` (s) and, if
    ``restart_at_s`` is set, restarted then."""

    uav: int
    kill_at_s: float
    restart_at_s: float | None
    key: str


@dataclass(frozen=True)
class FaultsConfig:
    """The parsed ``[faults]`` table."""

    link: LinkParams = field(default_factory=LinkParams)  # defaults of every link
    compensation: bool = False  # delay compensation of received leader states (elsewhere)
    stale_after_s: float = 0.5  # leader-state age beyond which a link is reported stale, s
    links: tuple[LinkOverride, ...] = ()
    partitions: tuple[Partition, ...] = ()
    processes: tuple[ProcessFault, ...] = ()
    source: str = "<built-in>"
    compensation_max_s: float = 1.0  # longest extrapolation of a leader state, s

    @property
    def enabled(self) -> bool:
        """True if any link can alter a message (delay, loss, noise, partition, ...)."""
        if not self.link.clean or self.partitions:
            return True
        return any(not dataclasses.replace(self.link, **o.values).clean for o in self.links)

    def process_schedule(self, dt_s: float, n_ticks: int) -> dict[int, list[tuple[str, int]]]:
        """The ``[[faults.process]]`` events by tick: ``("kill" | "restart", uav)`` at the
        first tick k with ``k dt_s >=`` the event's time, in time order (ties in file
        order, a kill before its restart); events after the last tick never fire."""
        events = []
        for i, pf in enumerate(self.processes):
            events.append((pf.kill_at_s, i, 0, "kill", pf.uav))
            if pf.restart_at_s is not None:
                events.append((pf.restart_at_s, i, 1, "restart", pf.uav))
        events.sort()
        out: dict[int, list[tuple[str, int]]] = {}
        j = 0
        for k in range(n_ticks):
            if j == len(events):
                break
            now = k * dt_s
            while j < len(events) and events[j][0] <= now:
                out.setdefault(k, []).append((events[j][3], events[j][4]))
                j += 1
        return out

    def to_table(self) -> dict[str, Any]:
        """The ``[faults]`` table this config parses from, every default filled in:
        ``parse_faults(c.to_table(), c.source) == c``."""
        t: dict[str, Any] = {k: _plain(getattr(self.link, k)) for k in LINK_KEYS}
        t.update(compensation=self.compensation, compensation_max_s=self.compensation_max_s,
                 stale_after_s=self.stale_after_s)
        if self.links:
            t["link"] = [{**o.select.to_table(), **{k: _plain(v) for k, v in o.values.items()}}
                         for o in self.links]
        if self.partitions:
            t["partition"] = [{"t0_s": p.t0_s, "t1_s": p.t1_s, **p.select.to_table()}
                              for p in self.partitions]
        if self.processes:
            t["process"] = [{"uav": p.uav, "kill_at_s": p.kill_at_s,
                             **({} if p.restart_at_s is None else {"restart_at_s": p.restart_at_s})}
                            for p in self.processes]
        return t

    def link_params(self, sender: int, receiver: int, sender_layer: int,
                    receiver_layer: int) -> LinkParams:
        """Effective parameters of the link sender -> receiver: the defaults, then every
        matching ``[[faults.link]]`` entry in file order (later entries win)."""
        vals: dict[str, Any] = {}
        last = "faults"
        for o in self.links:
            if o.select.matches(sender, receiver, sender_layer, receiver_layer):
                vals.update(o.values)
                last = o.key
        if not vals:
            return self.link
        p = dataclasses.replace(self.link, **vals)
        _check_gilbert_elliott(self.source, last, p)
        return p

    def partitioned(self, sender: int, receiver: int, sender_layer: int, receiver_layer: int,
                    *, now: float) -> bool:
        """True if a partition cuts the link sender -> receiver at ``now`` (s)."""
        return any(pt.cuts(sender, receiver, sender_layer, receiver_layer, now=now)
                   for pt in self.partitions)

    def check_ids(self, ids: Iterable[int], layers: Iterable[int]) -> None:
        """Raise :class:`ConfigError` if an entry names a UAV id or layer the formation
        does not have."""
        id_set, layer_set = set(ids), set(layers)
        sels = [(o.key, o.select) for o in self.links] + [(p.key, p.select)
                                                           for p in self.partitions]
        for key, sel in sels:
            for name, got, known, what in (
                    ("from", sel.senders, id_set, "UAV id"),
                    ("to", sel.receivers, id_set, "UAV id"),
                    ("from_layers", sel.sender_layers, layer_set, "layer"),
                    ("to_layers", sel.receiver_layers, layer_set, "layer")):
                bad = sorted((got or frozenset()) - known)
                if bad:
                    raise ConfigError(self.source, f"{key}.{name}",
                                      f"no {what} {bad[0]} in the formation "
                                      f"(has {sorted(known)})")
        for pf in self.processes:
            if pf.uav not in id_set:
                raise ConfigError(self.source, f"{pf.key}.uav",
                                  f"no UAV id {pf.uav} in the formation (has {sorted(id_set)})")


# ------------------------------------------------------------------ parsing
def _number(src: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(src, key, f"must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(src, key, f"must be finite, got {v!r}")
    return v


def _bounded(src: str, key: str, v: float, *, lo: float | None = None, hi: float | None = None,
             above: float | None = None) -> float:
    if lo is not None and v < lo:
        raise ConfigError(src, key, f"must be >= {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise ConfigError(src, key, f"must be <= {hi}, got {v!r}")
    if above is not None and not v > above:
        raise ConfigError(src, key, f"must be > {above}, got {v!r}")
    return v


def _link_value(src: str, key: str, name: str, v: Any) -> Any:
    meta = _LINK_FIELDS[name].metadata
    if meta.get("choices"):
        if not isinstance(v, str):
            raise ConfigError(src, key, f"must be a string, got {v!r}")
        if v not in meta["choices"]:
            raise ConfigError(src, key, f"must be one of {', '.join(meta['choices'])}, got {v!r}")
        return v
    if meta.get("pair"):
        if not isinstance(v, list) or len(v) != 2:
            raise ConfigError(src, key, f"must be a list of two numbers, got {v!r}")
        return tuple(_number(src, key, x) for x in v)
    return _bounded(src, key, _number(src, key, v), lo=meta["lo"], hi=meta["hi"],
                    above=meta["above"])


def _check_gilbert_elliott(src: str, prefix: str, p: LinkParams) -> None:
    """P(good->bad) = loss / (mean_burst (1 - loss)) must be a probability."""
    if p.loss_model == "gilbert-elliott" and p.loss > 0.0:
        limit = p.mean_burst / (p.mean_burst + 1.0)
        if p.loss > limit:
            raise ConfigError(src, f"{prefix}.loss",
                              f"gilbert-elliott with mean_burst = {p.mean_burst} needs "
                              f"loss <= mean_burst / (mean_burst + 1) = {limit:.6g}, "
                              f"got {p.loss!r}")


def _ids(src: str, key: str, v: Any, what: str) -> frozenset[int]:
    if not isinstance(v, list) or not v:
        raise ConfigError(src, key, f"must be a non-empty list of {what}s, got {v!r}")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, int):
            raise ConfigError(src, key, f"must be a list of integer {what}s, got {x!r} in it")
        if x < 0:
            raise ConfigError(src, key, f"{what}s are >= 0, got {x!r}")
    return frozenset(v)


def _selector(src: str, prefix: str, t: Mapping[str, Any]) -> LinkSelector:
    for a, b in (("from", "from_layers"), ("to", "to_layers")):
        if a in t and b in t:
            raise ConfigError(src, f"{prefix}.{b}", f"give {a} or {b}, not both")
    get = {k: (_ids(src, f"{prefix}.{k}", t[k], "layer number" if "layers" in k else "UAV id")
               if k in t else None) for k in _SELECT_KEYS}
    return LinkSelector(get["from"], get["to"], get["from_layers"], get["to_layers"])


def _table(src: str, key: str, v: Any, allowed: Iterable[str]) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ConfigError(src, key, f"must be a table, got {v!r}")
    allowed = tuple(allowed)
    for k in v:
        if k not in allowed:
            raise ConfigError(src, f"{key}.{k}", f"unknown key (expected one of: "
                              f"{', '.join(allowed)})")
    return v


def _array(src: str, key: str, v: Any) -> list[Any]:
    if not isinstance(v, list):
        raise ConfigError(src, key, f"must be an array of tables [[{key}]], got {v!r}")
    return v


# each names every key it fits (and zeroes the other kind's), so that a preset on a link
# does not mix with the table's
_TCP = {"delay_ms": 0.58, "jitter_ms": 0.15, "jitter": "normal", "loss": 0.0, "loss_model": "bernoulli",
        "reorder": 0.0, "hol_fast_ms": 20.0}
_UDP = {"delay_ms": 0.44, "jitter_ms": 0.09, "jitter": "normal", "loss_model": "bernoulli", "reorder": 0.0,
        "hol": 0.0}
# Named link settings fitted to kernel packet loss (nftables, on the wire between network
# namespaces, 50 Hz, 100-byte messages: bench/KERNEL_FAULTS.md §5, bench/kernel_faults.py;
# each checked against the measurement by bench/preset_check.py). "udp-loss-p": zenoh
# over UDP, plain message loss (1 - (1 - p)^links). "tcp-loss-p": zenoh over TCP, which
# loses nothing but holds every message behind a lost segment: head-of-line stalls
# (``hol``: the share of messages that start one, measured; a stall is a message period
# or two when the next segment triggers the resend, a retransmission timeout of about
# 210-230 ms otherwise, doubled when the resend is lost). The 20 % ones leave out the
# session losses (the 1 s lease ending in a stall). "-2links": the loss on both ends'
# links. Keys given beside ``preset`` override the preset's.
PRESETS: dict[str, dict[str, Any]] = {
    "udp-loss-1": {**_UDP, "loss": 0.018},
    "udp-loss-5": {**_UDP, "loss": 0.042},
    "udp-loss-20": {**_UDP, "loss": 0.207},
    "udp-loss-5-2links": {**_UDP, "loss": 0.103},
    "udp-loss-20-2links": {**_UDP, "loss": 0.338},
    "tcp-loss-1": {**_TCP, "hol": 0.0083, "hol_fast_mean": 1.0, "hol_rto": 0.6, "hol_rto_ms": 230.0,
                   "hol_backoff": 0.3},
    "tcp-loss-5": {**_TCP, "hol": 0.0533, "hol_fast_mean": 1.6, "hol_rto": 0.08, "hol_rto_ms": 210.0,
                   "hol_backoff": 0.02},
    "tcp-loss-20": {**_TCP, "hol": 0.12, "hol_fast_mean": 1.5, "hol_rto": 0.24, "hol_rto_ms": 220.0,
                    "hol_backoff": 0.2},
    "tcp-loss-5-2links": {**_TCP, "hol": 0.0833, "hol_fast_mean": 1.8, "hol_rto": 0.16, "hol_rto_ms": 215.0,
                          "hol_backoff": 0.04},
    "tcp-loss-20-2links": {**_TCP, "hol": 0.0967, "hol_fast_mean": 1.6, "hol_rto": 0.5, "hol_rto_ms": 220.0,
                           "hol_backoff": 0.35},
}


def _with_preset(src: str, key: str, t: dict[str, Any]) -> dict[str, Any]:
    """``t`` with its ``preset`` (a name of :data:`PRESETS`) expanded under its own keys."""
    if "preset" not in t:
        return t
    name = t["preset"]
    if not isinstance(name, str) or name not in PRESETS:
        raise ConfigError(src, f"{key}.preset", f"unknown preset {name!r:.60} (one of: {', '.join(PRESETS)})")
    return {**PRESETS[name], **{k: v for k, v in t.items() if k != "preset"}}


def parse_faults(table: dict[str, Any], source: str) -> FaultsConfig:
    """Decode the contents of a ``[faults]`` table (the dict under the ``faults`` key).

    ``source`` names the file for error messages. Raises :class:`ConfigError`.
    """
    src = source
    t = _table(src, "faults", table, (*LINK_KEYS, "preset", "compensation", "compensation_max_s",
                                      "stale_after_s", "link", "partition", "process"))
    t = _with_preset(src, "faults", t)
    base = {k: _link_value(src, f"faults.{k}", k, t[k]) for k in LINK_KEYS if k in t}
    link = LinkParams(**base)
    _check_gilbert_elliott(src, "faults", link)
    compensation = t.get("compensation", False)
    if not isinstance(compensation, bool):
        raise ConfigError(src, "faults.compensation",
                          f"must be true or false, got {compensation!r}")
    stale = t.get("stale_after_s", FaultsConfig.stale_after_s)
    stale = _bounded(src, "faults.stale_after_s", _number(src, "faults.stale_after_s", stale),
                     above=0.0)
    comp_max = t.get("compensation_max_s", FaultsConfig.compensation_max_s)
    comp_max = _bounded(src, "faults.compensation_max_s",
                        _number(src, "faults.compensation_max_s", comp_max), lo=0.0)

    links = []
    for i, e in enumerate(_array(src, "faults.link", t.get("link", []))):
        key = f"faults.link[{i}]"
        e = _with_preset(src, key, _table(src, key, e, (*_SELECT_KEYS, *LINK_KEYS, "preset")))
        vals = {k: _link_value(src, f"{key}.{k}", k, e[k]) for k in LINK_KEYS if k in e}
        o = LinkOverride(_selector(src, key, e), vals, key)
        _check_gilbert_elliott(src, key, dataclasses.replace(link, **vals))
        links.append(o)

    parts = []
    for i, e in enumerate(_array(src, "faults.partition", t.get("partition", []))):
        key = f"faults.partition[{i}]"
        e = _table(src, key, e, ("t0_s", "t1_s", *_SELECT_KEYS))
        for k in ("t0_s", "t1_s"):
            if k not in e:
                raise ConfigError(src, f"{key}.{k}", "missing (a partition needs t0_s and t1_s)")
        t0 = _bounded(src, f"{key}.t0_s", _number(src, f"{key}.t0_s", e["t0_s"]), lo=0.0)
        t1 = _bounded(src, f"{key}.t1_s", _number(src, f"{key}.t1_s", e["t1_s"]), above=t0)
        parts.append(Partition(t0, t1, _selector(src, key, e), key))

    procs = []
    for i, e in enumerate(_array(src, "faults.process", t.get("process", []))):
        key = f"faults.process[{i}]"
        e = _table(src, key, e, ("uav", "kill_at_s", "restart_at_s"))
        for k in ("uav", "kill_at_s"):
            if k not in e:
                raise ConfigError(src, f"{key}.{k}", "missing (a process fault needs uav and "
                                  "kill_at_s)")
        uav = e["uav"]
        if isinstance(uav, bool) or not isinstance(uav, int) or uav < 0:
            raise ConfigError(src, f"{key}.uav", f"must be a UAV id (integer >= 0), got {uav!r}")
        kill = _bounded(src, f"{key}.kill_at_s", _number(src, f"{key}.kill_at_s",
                                                          e["kill_at_s"]), lo=0.0)
        restart = None
        if "restart_at_s" in e:
            restart = _bounded(src, f"{key}.restart_at_s",
                               _number(src, f"{key}.restart_at_s", e["restart_at_s"]), above=kill)
        procs.append(ProcessFault(uav, kill, restart, key))

    return FaultsConfig(link, compensation, stale, tuple(links), tuple(parts), tuple(procs),
                        str(src), comp_max)


def _plain(v: Any) -> Any:
    """A value as TOML writes it (tuples as lists)."""
    return list(v) if isinstance(v, tuple) else v
