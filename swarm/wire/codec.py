"""The wire form of every message on the mesh: msgpack maps, one schema version, validated once.

Every message is a msgpack map ``{"v": SCHEMA_VERSION, "kind": <kind>, <field>: <value>...}``
whose fields are exactly those of its dataclass (see docs/PROTOCOL.md for the list
with units). :func:`encode` writes it; :func:`decode` is the only way back and
validates everything, trusting nothing: the payload is at most its kind's byte cap
(:data:`MAX_BYTES`, checked before unpacking, which then runs under msgpack's own
length limits), msgpack, a map, of this schema version and kind, with exactly the
expected fields, each of the expected type (``int`` never ``bool``) and within its
bounds (every integer in ``[0, 2**31)`` but the wall clock's ``[0, 2**63)``, every
float finite and at most :data:`MAX_ABS` in magnitude, lists short), and a sender id
(``uav``) that matches the id in the key the message arrived on. Anything else raises
:class:`DecodeError` naming the kind and the field; callers drop the message and count
it: no value this decoder accepts can make a receiver raise. Floats are float64 on the
wire, so values round-trip bit for bit.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import msgpack

from swarm.core.config import Scenario, scenario_from_dict
from swarm.core.enums import Engine, Mode
from swarm.core.errors import ConfigError, DecodeError
from swarm.core.faults_config import LINK_COUNTERS
from swarm.core.formation import formation_from_dict
from swarm.core.messages import (
    AgentReport,
    CommandBatch,
    CommandReport,
    NeighborsMsg,
    ObstaclesMsg,
    PoseBatch,
    RunConfig,
    StateBatch,
    StateMsg,
    TickMsg,
    WorldPose,
    filled,
)
from swarm.core.obstacles import MAX_PATH_POINTS, MAX_VERTICES, path_problem, polygon_problem, velocity_problem

SCHEMA_VERSION = 7  # 3: neighbors, cmd.safety; 4: obstacle motion, tick.rejoining; 5: batched wire;
# 6: the faults reply's link counters have `stalled` (head-of-line stalls); 7: a batch's poses
# and commands as columns, and the lockstep `states` batch
MAX_ITEMS = 4096  # longest list (obstacles, ids, samples) accepted
UINT_MAX = 2**31 - 1  # every integer field (ids, ticks, counts) at most this
UINT63_MAX = 2**63 - 1  # the wall clock (ns) at most this
MAX_ABS = 1e9  # every float at most this in magnitude (m, rad, s, m/s, ...)
# byte caps per kind, checked before unpacking: a small multiple of the largest legal
# message (a state is about 200 bytes; a tick lists at most MAX_ITEMS lost ids; a
# report carries two samples of at most 2000 latencies; a config a whole formation)
MAX_BYTES = {"state": 2048, "cmd": 2048, "pose": 2048, "obstacles": 1 << 19, "tick": 1 << 16,
             "neighbors": 1 << 18,
             "report": 1 << 17, "config": 1 << 19, "faults": 1 << 19,
             "poses": 1 << 23, "cmds": 1 << 21, "states": 1 << 21}
WIRES = ("per-uav", "batched")
MAX_GROUP = 1024  # UAVs of one agent process on the batched wire
MAX_PAYLOAD_BYTES = max(MAX_BYTES.values())

_MODES = frozenset(int(m) for m in Mode)


Message = (StateMsg | CommandReport | WorldPose | ObstaclesMsg | NeighborsMsg | TickMsg | AgentReport
           | RunConfig | PoseBatch | CommandBatch | StateBatch)

# ------------------------------------------------------------------ field checks
Check = Callable[[str, str, Any], Any]


def _uint(kind: str, name: str, v: Any) -> int:
    if type(v) is not int or not 0 <= v <= UINT_MAX:
        raise DecodeError(kind, name, f"must be an integer in [0, {UINT_MAX}], got {v!r:.40}")
    return v


def _u63(kind: str, name: str, v: Any) -> int:
    if type(v) is not int or not 0 <= v <= UINT63_MAX:
        raise DecodeError(kind, name, f"must be an integer in [0, 2**63), got {v!r:.40}")
    return v


def _float(kind: str, name: str, v: Any) -> float:
    t = type(v)
    if t is float:
        if not -MAX_ABS <= v <= MAX_ABS:  # NaN, +-inf and absurd magnitudes
            raise DecodeError(kind, name, f"must be finite and at most {MAX_ABS:g} in magnitude, "
                              f"got {v!r}")
        return v
    if t is int:
        if not -MAX_ABS <= v <= MAX_ABS:
            raise DecodeError(kind, name, f"must be at most {MAX_ABS:g} in magnitude, got {v!r:.40}")
        return float(v)
    raise DecodeError(kind, name, f"must be a number, got {t.__name__}")


def _bool(kind: str, name: str, v: Any) -> bool:
    if type(v) is not bool:
        raise DecodeError(kind, name, f"must be true or false, got {type(v).__name__}")
    return v


def _str(kind: str, name: str, v: Any) -> str:
    if type(v) is not str:
        raise DecodeError(kind, name, f"must be a string, got {type(v).__name__}")
    return v


def _map(kind: str, name: str, v: Any) -> dict[str, Any]:
    if type(v) is not dict:
        raise DecodeError(kind, name, f"must be a map, got {type(v).__name__}")
    return v


def _mode(kind: str, name: str, v: Any) -> int:
    if type(v) is not int or v not in _MODES:
        raise DecodeError(kind, name, f"must be a mode in {sorted(_MODES)}, got {v!r:.40}")
    return v


def _safety(kind: str, name: str, v: Any) -> int:
    if type(v) is not int or v not in (0, 1, 2):
        raise DecodeError(kind, name, f"must be 0, 1 or 2, got {v!r:.40}")
    return v


def _list(kind: str, name: str, v: Any) -> list[Any]:
    if type(v) is not list:
        raise DecodeError(kind, name, f"must be an array, got {type(v).__name__}")
    if len(v) > MAX_ITEMS:
        raise DecodeError(kind, name, f"more than {MAX_ITEMS} items")
    return v


def _uints(kind: str, name: str, v: Any) -> tuple[int, ...]:
    return tuple(_uint(kind, f"{name}[{i}]", x) for i, x in enumerate(_list(kind, name, v)))


def _floats(kind: str, name: str, v: Any) -> tuple[float, ...]:
    return tuple(_float(kind, f"{name}[{i}]", x) for i, x in enumerate(_list(kind, name, v)))


def _pair(kind: str, name: str, v: Any, positive: bool = False) -> list[float]:
    if type(v) is not list or len(v) != 2:
        raise DecodeError(kind, name, "must be an array of two numbers")
    out = [_float(kind, f"{name}[0]", v[0]), _float(kind, f"{name}[1]", v[1])]
    if positive and not (out[0] > 0.0 and out[1] > 0.0):
        raise DecodeError(kind, name, "both must be > 0")
    return out


_OBST_KEYS = {"circle": ("id", "shape", "center", "radius_m"),
              "rect": ("id", "shape", "center", "size", "angle_rad"),
              "polygon": ("id", "shape", "center", "vertices", "angle_rad")}
_MOTION_KEYS = ("velocity_mps", "path")  # optional: a moving obstacle has one of them


def _points(kind: str, name: str, v: Any, width: int, lo: int, hi: int) -> list[list[float]]:
    """A list of ``lo`` to ``hi`` lists of ``width`` finite numbers."""
    if type(v) is not list or not lo <= len(v) <= hi:
        raise DecodeError(kind, name, f"must be an array of {lo} to {hi} points")
    out = []
    for j, p in enumerate(v):
        if type(p) is not list or len(p) != width:
            raise DecodeError(kind, f"{name}[{j}]", f"must be an array of {width} numbers")
        out.append([_float(kind, f"{name}[{j}][{c}]", x) for c, x in enumerate(p)])
    return out


def _obstacles(kind: str, name: str, v: Any) -> tuple[dict[str, Any], ...]:
    out = []
    for i, o in enumerate(_list(kind, name, v)):
        f = f"{name}[{i}]"
        if type(o) is not dict:
            raise DecodeError(kind, f, "must be a map")
        shape = o.get("shape")
        if shape not in _OBST_KEYS:
            raise DecodeError(kind, f"{f}.shape", f"must be 'circle', 'rect' or 'polygon', got {shape!r:.40}")
        keys = _OBST_KEYS[shape]
        for k in o:
            if k not in keys and k not in _MOTION_KEYS:
                raise DecodeError(kind, f"{f}.{k}", "unknown field")
        for k in keys:
            if k not in o:
                raise DecodeError(kind, f"{f}.{k}", "missing")
        d: dict[str, Any] = {"id": _uint(kind, f"{f}.id", o["id"]), "shape": shape,
                             "center": _pair(kind, f"{f}.center", o["center"])}
        if shape == "circle":
            r = _float(kind, f"{f}.radius_m", o["radius_m"])
            if not r > 0.0:
                raise DecodeError(kind, f"{f}.radius_m", "must be > 0")
            d["radius_m"] = r
        elif shape == "rect":
            d["size"] = _pair(kind, f"{f}.size", o["size"], positive=True)
            d["angle_rad"] = _float(kind, f"{f}.angle_rad", o["angle_rad"])
        else:
            verts = _points(kind, f"{f}.vertices", o["vertices"], 2, 3, MAX_VERTICES)
            why = polygon_problem(verts, name_cause=False)
            if why is not None:
                raise DecodeError(kind, f"{f}.vertices", why)
            d["vertices"] = verts
            d["angle_rad"] = _float(kind, f"{f}.angle_rad", o["angle_rad"])
        if "velocity_mps" in o and "path" in o:
            raise DecodeError(kind, f"{f}.path", "velocity_mps or path, not both")
        if "velocity_mps" in o:
            d["velocity_mps"] = _pair(kind, f"{f}.velocity_mps", o["velocity_mps"])
            why = velocity_problem(d["velocity_mps"])
            if why is not None:
                raise DecodeError(kind, f"{f}.velocity_mps", why)
        if "path" in o:
            path = _points(kind, f"{f}.path", o["path"], 3, 2, MAX_PATH_POINTS)
            why = path_problem(path)
            if why is not None:
                raise DecodeError(kind, f"{f}.path", why)
            d["path"] = path
        out.append(d)
    return tuple(out)


def _entries(entry_kind: str) -> Check:
    """A list of per-UAV entries (maps of the fields of ``entry_kind``, without the
    envelope), each checked as that kind's message is."""
    def check(kind: str, name: str, v: Any) -> tuple[Any, ...]:
        items = _list(kind, name, v)
        if len(items) > MAX_GROUP:
            raise DecodeError(kind, name, f"more than {MAX_GROUP} entries")
        make = _MAKE[entry_kind]
        allowed = _NAMES[entry_kind] - {"v", "kind"}
        out = []
        for j, e in enumerate(items):
            if type(e) is not dict:
                raise DecodeError(kind, f"{name}[{j}]", f"must be a map, got {type(e).__name__}")
            out.append(make(_fields(kind, entry_kind, e, allowed, (name, j))))
        return tuple(out)
    return check


def _columns(entry_kind: str) -> Check:
    """Per-UAV entries as columns (schema 7): a map of exactly ``entry_kind``'s fields
    (without the envelope), each a list of one value per entry, all of one length (at
    most MAX_GROUP); entry j is what the per-UAV message of the j-th values would carry,
    each value checked as its field is there. A column of plain numbers within bounds is
    taken at once; else each value goes through its field's check, which names the
    column and the index (``<name>.<field>[<j>]``)."""
    def check(kind: str, name: str, v: Any) -> tuple[Any, ...]:
        return _entries_of(entry_kind, _column_values(entry_kind, kind, name, v))
    _COLUMN_KINDS[check] = entry_kind
    return check


def _entries_of(entry_kind: str, cols: dict[str, list[Any]]) -> tuple[Any, ...]:
    """The messages of ``entry_kind`` whose fields are the checked columns ``cols``."""
    make, names = _MAKE[entry_kind], list(cols)
    return tuple(make(dict(zip(names, row, strict=True))) for row in zip(*cols.values(), strict=True))


_COLUMN_KINDS: dict[Check, str] = {}  # a batch field's column check -> its entries' kind


def _column_values(entry_kind: str, kind: str, name: str, v: Any) -> dict[str, list[Any]]:
    """The checked columns of :func:`_columns` (field -> values, in the field order)."""
    if type(v) is not dict:
        raise DecodeError(kind, name, f"must be a map of columns, got {type(v).__name__}")
    fields = _FAST[entry_kind]
    if len(v) != len(fields):
        for k in v:
            if k not in _NAMES[entry_kind] or k in ("v", "kind"):
                raise DecodeError(kind, f"{name}.{k!s:.40}", "unknown field")
    n = None
    cols: dict[str, list[Any]] = {}
    lo, hi = -MAX_ABS, MAX_ABS
    for field, fcheck, fast in fields:
        if field not in v:
            raise DecodeError(kind, f"{name}.{field}", "missing")
        col = v[field]
        if type(col) is not list:
            raise DecodeError(kind, f"{name}.{field}", f"must be an array, got {type(col).__name__}")
        if n is None:
            n = len(col)
            if n > MAX_GROUP:
                raise DecodeError(kind, name, f"more than {MAX_GROUP} entries")
        elif len(col) != n:
            raise DecodeError(kind, f"{name}.{field}", f"{len(col)} values, not {n} as the columns before")
        if fast == _F_FLOAT:
            ok = all(type(x) is float and lo <= x <= hi for x in col)
        elif fast == _F_UINT:
            ok = all(type(x) is int and 0 <= x <= UINT_MAX for x in col)
        elif fast == _F_MODE:
            ok = all(type(x) is int and x in _MODES for x in col)
        else:
            ok = False
        if not ok:
            col = [fcheck(kind, f"{name}.{field}[{j}]", x) for j, x in enumerate(col)]
        cols[field] = col
    return cols


def _enc_columns(entry_kind: str) -> Callable[[Any], dict[str, list[Any]]]:
    """The columns of per-UAV messages of ``entry_kind`` (:func:`_columns`)."""
    def enc(msgs: Any) -> dict[str, list[Any]]:
        return {name: [e(getattr(m, name)) for m in msgs] for name, e in _ENC_OF[_SPECS[entry_kind][0]]}
    return enc


def _groups(kind: str, name: str, v: Any) -> tuple[tuple[int, ...], ...]:
    items = _list(kind, name, v)
    return tuple(_uints(kind, f"{name}[{j}]", g) for j, g in enumerate(items))


def _wire(kind: str, name: str, v: Any) -> str:
    s = _str(kind, name, v)
    if s not in WIRES:
        raise DecodeError(kind, name, f"must be one of {', '.join(WIRES)}, got {s!r:.40}")
    return s


# kind -> (dataclass, ((field, check), ...)); field names are the dataclass's.
_SPECS: dict[str, tuple[type, tuple[tuple[str, Check], ...]]] = {
    "state": (StateMsg, (("uav", _uint), ("seq", _uint), ("t_s", _float), ("x_m", _float),
                         ("y_m", _float), ("psi_rad", _float), ("a_m", _float), ("mode", _mode),
                         ("stale", _uints), ("wall_ns", _u63))),
    "cmd": (CommandReport, (("uav", _uint), ("seq", _uint), ("t_s", _float),
                            ("vx_mps", _float), ("vy_mps", _float), ("w_radps", _float),
                            ("mode", _mode), ("a_m", _float),
                            ("target_x_m", _float), ("target_y_m", _float),
                            ("safety", _safety))),
    "pose": (WorldPose, (("uav", _uint), ("seq", _uint), ("t_s", _float), ("x_m", _float),
                         ("y_m", _float), ("psi_rad", _float), ("obstacles_seq", _uint))),
    "obstacles": (ObstaclesMsg, (("uav", _uint), ("seq", _uint), ("t_s", _float),
                                 ("obstacles", _obstacles))),
    "neighbors": (NeighborsMsg, (("uav", _uint), ("seq", _uint), ("t_s", _float),
                                 ("ids", _uints), ("pos", _floats), ("vel", _floats))),
    "tick": (TickMsg, (("seq", _uint), ("t_s", _float), ("lost", _uints), ("done", _bool),
                       ("rejoining", _uints))),
    "report": (AgentReport, (("uav", _uint), ("steps", _uint), ("deadline_misses", _uint),
                             ("step_p99_ms", _float), ("cpu_s", _float), ("rss_mb", _float),
                             ("rejected", _uint), ("loop_s", _float), ("loop_cpu_s", _float),
                             ("latency_us", _floats), ("rx_latency_us", _floats),
                             ("corrupted", _uint), ("superseded", _uint))),
    "config": (RunConfig, (("run", _str), ("engine", _str), ("scenario", _map), ("source", _str),
                           ("formation", _map), ("ids", _uints), ("tick", _uint), ("wire", _wire),
                           ("groups", _groups))),
}
_POSE_ENTRIES, _NB_ENTRIES, _CMD_ENTRIES = _columns("pose"), _entries("neighbors"), _columns("cmd")
_STATE_ENTRIES = _columns("state")
_SPECS["poses"] = (PoseBatch, (("seq", _uint), ("t_s", _float), ("poses", _POSE_ENTRIES),
                               ("neighbors", _NB_ENTRIES)))
_SPECS["cmds"] = (CommandBatch, (("seq", _uint), ("t_s", _float), ("cmds", _CMD_ENTRIES)))
_SPECS["states"] = (StateBatch, (("seq", _uint), ("t_s", _float), ("states", _STATE_ENTRIES)))
KINDS: tuple[str, ...] = tuple(_SPECS)
_KIND_OF: dict[type, str] = {cls: k for k, (cls, _) in _SPECS.items()}
_NAMES = {k: frozenset(n for n, _ in fs) | {"v", "kind"} for k, (_, fs) in _SPECS.items()}
# the fields whose valid values _fields takes inline: (name, check, which inline test)
_F_OTHER, _F_FLOAT, _F_UINT, _F_MODE = range(4)
_INLINE = {_float: _F_FLOAT, _uint: _F_UINT, _mode: _F_MODE}
_FAST = {k: tuple((n, c, _INLINE.get(c, _F_OTHER)) for n, c in fs) for k, (_, fs) in _SPECS.items()}


def _maker(cls: type) -> Callable[[dict[str, Any]], Any]:
    """How a message of ``cls`` is made of its checked fields (a fresh dict of every field,
    by name): :func:`~swarm.core.messages.filled`, in a fifth of ``__init__``'s time. A
    class whose fields are not exactly those checked, or that has a ``__post_init__`` or
    ``__slots__``, or is not frozen, gets its ``__init__``."""
    spec = {n for n, _ in _SPECS[_KIND_OF[cls]][1]}
    names = {f.name for f in dataclasses.fields(cls)}
    if (names != spec or hasattr(cls, "__post_init__") or "__slots__" in vars(cls)
            or not cls.__dataclass_params__.frozen):  # type: ignore[attr-defined]
        return lambda values: cls(**values)
    return functools.partial(filled, cls)


_MAKE: dict[str, Callable[[dict[str, Any]], Any]] = {k: _maker(cls) for k, (cls, _) in _SPECS.items()}

# encoders: how each field's value is put on the wire (plain Python types only)
_ENC: dict[Check, Callable[[Any], Any]] = {
    _uint: int, _u63: int, _float: float, _mode: int, _safety: int, _bool: bool, _str: str,
    _map: dict,
    _uints: lambda v: [int(x) for x in v], _floats: lambda v: [float(x) for x in v],
    _obstacles: lambda v: [_enc_obstacle(o) for o in v],
    _wire: str, _groups: lambda v: [[int(x) for x in g] for g in v],
    _NB_ENTRIES: lambda v: [_entry(m) for m in v],
    # a batch's columns, by its entries' own encoders (read from _ENC_OF when called)
    _POSE_ENTRIES: _enc_columns("pose"), _CMD_ENTRIES: _enc_columns("cmd"), _STATE_ENTRIES: _enc_columns("state"),
}
# per message type, each field's name and encoder, in wire order
_ENC_OF: dict[type, tuple[tuple[str, Callable[[Any], Any]], ...]] = {
    cls: tuple((name, _ENC[check]) for name, check in fs) for cls, fs in _SPECS.values()}


def _entry(msg: Message) -> dict[str, Any]:
    """A per-UAV message's fields (no envelope): one entry of a batch."""
    try:
        fields = _ENC_OF[type(msg)]
    except KeyError:
        raise TypeError(f"no wire form for {type(msg).__name__}") from None
    return {name: enc(getattr(msg, name)) for name, enc in fields}


def _enc_obstacle(o: dict[str, Any]) -> dict[str, Any]:
    d: dict[str, Any] = {"id": int(o["id"]), "shape": o["shape"],
                         "center": [float(o["center"][0]), float(o["center"][1])]}
    if o["shape"] == "circle":
        d["radius_m"] = float(o["radius_m"])
    elif o["shape"] == "rect":
        d["size"] = [float(o["size"][0]), float(o["size"][1])]
        d["angle_rad"] = float(o.get("angle_rad", 0.0))
    else:
        d["vertices"] = [[float(x), float(y)] for x, y in o["vertices"]]
        d["angle_rad"] = float(o.get("angle_rad", 0.0))
    if "velocity_mps" in o:
        d["velocity_mps"] = [float(o["velocity_mps"][0]), float(o["velocity_mps"][1])]
    if "path" in o:
        d["path"] = [[float(t), float(x), float(y)] for t, x, y in o["path"]]
    return d


def kind_of(msg: Message) -> str:
    try:
        return _KIND_OF[type(msg)]
    except KeyError:
        raise TypeError(f"no wire form for {type(msg).__name__}") from None


def to_wire(msg: Message) -> dict[str, Any]:
    """The msgpack map of ``msg`` (before packing)."""
    d: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": kind_of(msg)}
    for name, enc in _ENC_OF[type(msg)]:
        d[name] = enc(getattr(msg, name))
    return d


def encode_poses(seq: int, t_s: float, cols: dict[str, list[Any]], neighbors: Any = ()) -> bytes:
    """A ``poses`` batch from its columns (``uav``, ``x_m``, ``y_m``, ``psi_rad``,
    ``obstacles_seq``: one value each per pose; ``seq`` and ``t_s`` are the batch's):
    the bytes :func:`encode` gives of the :class:`PoseBatch` of those poses, without a
    message made per pose (the world's batched wire)."""
    n = len(cols["uav"])
    d = {"v": SCHEMA_VERSION, "kind": "poses", "seq": int(seq), "t_s": float(t_s),
         "poses": {"uav": cols["uav"], "seq": [int(seq)] * n, "t_s": [float(t_s)] * n,
                   "x_m": cols["x_m"], "y_m": cols["y_m"], "psi_rad": cols["psi_rad"],
                   "obstacles_seq": cols["obstacles_seq"]},
         "neighbors": [_entry(m) for m in neighbors]}
    return msgpack.packb(d, use_bin_type=True)


_BATCH_ENTRY = {"cmds": CommandReport, "states": StateMsg}


def encode_columns(kind: str, seq: int, t_s: float, cols: dict[str, list[Any]]) -> bytes:
    """A ``cmds`` or ``states`` batch from its entries' columns (every field of the entry's
    message, one value each per entry, as that field's encoder gives it: ``int``,
    ``float``, a list of ints for ``stale``): the bytes :func:`encode` gives of the
    :class:`CommandBatch` or :class:`StateBatch` of those messages, without a message
    read per entry (a composed lockstep process's step, from its arrays)."""
    order = _ENC_OF[_BATCH_ENTRY[kind]]
    d = {"v": SCHEMA_VERSION, "kind": kind, "seq": int(seq), "t_s": float(t_s),
         kind: {name: cols[name] for name, _ in order}}
    return msgpack.packb(d, use_bin_type=True)


def encode(msg: Message) -> bytes:
    """Pack a message (float64 for every float: exact round trip)."""
    return msgpack.packb(to_wire(msg), use_bin_type=True)


# msgpack's own length limits while unpacking, per kind (config carries a whole formation)
_UNPACK_LIMITS = {"max_str_len": 1024, "max_bin_len": 0, "max_ext_len": 0,
                  "max_array_len": MAX_ITEMS, "max_map_len": 64}
_UNPACK_LIMITS_CONFIG = {"max_str_len": 1 << 20, "max_bin_len": 0, "max_ext_len": 0,
                         "max_array_len": 1 << 17, "max_map_len": 1 << 17}


def unpack(kind: str, payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Unpack and check the envelope (bytes, at most its kind's byte cap, msgpack within
    the kind's length limits, map, version, kind)."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise DecodeError(kind, "payload", f"must be bytes, got {type(payload).__name__}")
    cap = MAX_BYTES.get(kind, MAX_PAYLOAD_BYTES)
    if len(payload) > cap:
        raise DecodeError(kind, "payload", f"{len(payload)} bytes, more than the {cap} of a {kind}")
    limits = _UNPACK_LIMITS_CONFIG if kind == "config" else _UNPACK_LIMITS
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True, **limits)
    except Exception as e:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise DecodeError(kind, "payload", f"not msgpack ({type(e).__name__})") from None
    if type(obj) is not dict:
        raise DecodeError(kind, "payload", f"must be a map, got {type(obj).__name__}")
    if "v" not in obj:
        raise DecodeError(kind, "v", "missing schema version")
    v = obj["v"]
    if type(v) is not int:
        raise DecodeError(kind, "v", f"must be an integer, got {type(v).__name__}")
    if v != SCHEMA_VERSION:
        raise DecodeError(kind, "v", f"unsupported schema version {v} (this is {SCHEMA_VERSION})")
    k = obj.get("kind")
    if k != kind:
        raise DecodeError(kind, "kind", f"expected {kind!r}, got {k!r:.40}")
    return obj


def decode(kind: str, payload: bytes | bytearray | memoryview, *, sender: int | None = None,
           group: tuple[int, ...] | None = None, columns: bool = False) -> Any:
    """Decode and validate one message of ``kind``; ``sender`` is the id in its key (if any),
    ``group`` the UAV ids in a batch's key (every entry must be one of them, once).
    ``columns``: a ``cmds`` batch as :class:`CommandColumns` (checked the same, no
    message made per entry).

    Raises :class:`DecodeError` (``.kind``, ``.field``) on anything invalid.
    """
    if kind not in _SPECS:
        raise DecodeError(kind, "kind", "unknown message kind")
    obj = unpack(kind, payload)
    columns = columns and kind == "cmds"
    values = _fields(kind, kind, obj, _NAMES[kind], columns=columns)
    if kind in BATCH_KINDS:
        _check_batch(kind, values, group)
    if columns:
        return CommandColumns(values["seq"], values["t_s"], values["cmds"])
    if sender is not None and values.get("uav", sender) != sender:
        raise DecodeError(kind, "uav",
                          f"sender id {values['uav']} does not match the key's id {sender}")
    return _MAKE[kind](values)


def _fields(kind: str, entry_kind: str, obj: dict[str, Any], allowed: frozenset[str],
            entry: tuple[str, int] | None = None, columns: bool = False) -> dict[str, Any]:
    """The checked fields of ``obj``, a map of ``entry_kind``'s fields (a message, or entry
    ``entry = (list name, index)`` of a batch of ``kind``, whose field names then start
    with ``<list name>[<index>].``): exactly those of ``allowed``, each by its check
    (``columns``: a batch's columns checked, not made into messages).

    A plain number within its field's bounds is taken inline (what its check would
    return, without the call); anything else goes through the check, which says what is
    wrong."""
    if len(obj) != len(allowed):
        prefix = _prefix(entry)
        for k in obj:
            if k not in allowed:
                raise DecodeError(kind, f"{prefix}{k!s:.40}" if prefix else str(k), "unknown field")
    values = {}
    lo, hi = -MAX_ABS, MAX_ABS
    for name, check, fast in _FAST[entry_kind]:
        if name not in obj:
            raise DecodeError(kind, _prefix(entry) + name, "missing")
        v = obj[name]
        t = type(v)
        if fast == _F_FLOAT:
            if t is float and lo <= v <= hi:
                values[name] = v
                continue
        elif fast == _F_UINT:
            if t is int and 0 <= v <= UINT_MAX:
                values[name] = v
                continue
        elif fast == _F_MODE and t is int and v in _MODES:
            values[name] = v
            continue
        if columns and check in _COLUMN_KINDS:
            values[name] = _column_values(_COLUMN_KINDS[check], kind, name, v)
            continue
        values[name] = check(kind, _prefix(entry) + name, v)
    if entry_kind == "neighbors":
        _check_neighbors(values, kind, _prefix(entry))
    return values


def _prefix(entry: tuple[str, int] | None) -> str:
    """The field names' prefix of entry ``(list name, index)`` of a batch ('' for none)."""
    return f"{entry[0]}[{entry[1]}]." if entry is not None else ""


def _check_neighbors(m: dict[str, Any], kind: str = "neighbors", prefix: str = "") -> None:
    """ids strictly increasing (formation order, no repeat), not the receiver itself, and
    two coordinates of position and of velocity per id."""
    ids = m["ids"]
    if any(b <= a for a, b in zip(ids, ids[1:], strict=False)):
        raise DecodeError(kind, prefix + "ids", "must be strictly increasing")
    if m["uav"] in ids:
        raise DecodeError(kind, prefix + "ids", "lists the receiver itself")
    for name in ("pos", "vel"):
        if len(m[name]) != 2 * len(ids):
            raise DecodeError(kind, prefix + name, f"must hold 2 numbers per id ({2 * len(ids)}), "
                              f"got {len(m[name])}")


BATCH_KINDS = frozenset({"poses", "cmds", "states"})


def _check_batch(kind: str, m: dict[str, Any], group: tuple[int, ...] | None) -> None:
    """Every entry of a batch for a UAV of its key's group, each at most once per list; a
    pose or neighbours entry of the batch's tick, a command of at most it."""
    if group is None:
        raise DecodeError(kind, "key", "a batch needs the group of its key")
    members = set(group)
    k = m["seq"]
    for name in ("poses", "neighbors") if kind == "poses" else (kind,):
        v = m[name]
        if type(v) is dict:  # checked columns (decode(..., columns=True))
            uavs, seqs = v["uav"], v["seq"]
        else:
            uavs, seqs = [e.uav for e in v], [e.seq for e in v]
        distinct = set(uavs)
        # poses and a process's states are of the batch's tick; commands of at most it
        # (realtime agents step on their own clocks, each on its newest pose)
        if (len(distinct) == len(uavs) and distinct <= members
                and (all(q == k for q in seqs) if kind != "cmds" else max(seqs, default=k) <= k)):
            continue
        seen: set[int] = set()
        for j, (u, q) in enumerate(zip(uavs, seqs, strict=True)):  # which one is wrong
            if u not in members:
                raise DecodeError(kind, _at(name, j, "uav"), f"{u} is not in the key's group")
            if u in seen:
                raise DecodeError(kind, _at(name, j, "uav"), f"{u} appears twice")
            seen.add(u)
            if q != k if kind != "cmds" else q > k:
                raise DecodeError(kind, _at(name, j, "seq"), f"{q} in a batch of tick {k}")


def _at(name: str, j: int, field: str) -> str:
    """The name of entry j's ``field`` in a batch's list ``name``: value j of a column
    (``poses``, ``cmds``), or the field of map j (``neighbors``)."""
    return f"{name}[{j}].{field}" if name == "neighbors" else f"{name}.{field}[{j}]"


@dataclasses.dataclass(frozen=True)
class CommandColumns:
    """A checked ``cmds`` batch as its columns (:func:`decode` with ``columns``): each field
    of ``cmd`` -> its values, entry j the j-th of each. What the world takes in, without a
    :class:`CommandReport` made per UAV (:meth:`entries` makes them)."""

    seq: int
    t_s: float
    cols: dict[str, list[Any]]

    def __len__(self) -> int:
        return len(self.cols["uav"])

    def entries(self) -> tuple[CommandReport, ...]:
        return _entries_of("cmd", self.cols)


def peek_seq(payload: bytes) -> int | None:
    """The ``seq`` of a small message (a state), read without validating the rest; None
    if it has none within bounds. For a receiver's inbox to rank samples by tick before
    the full :func:`decode` (which it still runs on the one it keeps)."""
    if len(payload) > MAX_BYTES["state"]:
        return None
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, **_UNPACK_LIMITS)
    except Exception:  # noqa: BLE001 - msgpack raises several types; any means no seq
        return None
    seq = obj.get("seq") if type(obj) is dict else None
    return seq if type(seq) is int and 0 <= seq <= UINT_MAX else None


# ------------------------------------------------------------------ shared by receivers
def resolve_config(cfg: RunConfig) -> Scenario:
    """The scenario of a world's config reply, with its formation, validated like a file
    (:class:`DecodeError` of kind ``config`` if it is not a valid one)."""
    try:
        s = scenario_from_dict(cfg.scenario, f"<world {cfg.run}: {cfg.source}>")
        f = formation_from_dict(cfg.formation, f"<world {cfg.run}: formation>")
        if tuple(f.ids) != tuple(cfg.ids):
            raise DecodeError("config", "ids", "do not match the formation")
        s.use_formation(f)
    except ConfigError as e:
        raise DecodeError("config", e.key or "scenario", str(e)) from None
    if cfg.engine not in (Engine.LOCKSTEP, Engine.REALTIME):
        raise DecodeError("config", "engine", f"unknown engine {cfg.engine!r}")
    return s


def encode_fault_counters(uav: int, links: dict[str, dict[str, int]]) -> bytes:
    """An agent's reply to ``agent/<id>/faults``: its receiving links' fault-layer counters."""
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": "faults", "uav": int(uav),
                          "links": {str(k): {str(c): int(n) for c, n in v.items()}
                                    for k, v in links.items()}}, use_bin_type=True)


def decode_fault_counters(payload: bytes) -> dict[str, dict[str, int]] | None:
    """The links of an :func:`encode_fault_counters` reply; None if it is not a valid one
    (``"<sender>-><receiver>"`` names, the counters of ``LINK_COUNTERS`` as uints)."""
    try:
        m = unpack("faults", payload)
    except DecodeError:
        return None
    links = m.get("links")
    if set(m) != {"v", "kind", "uav", "links"} or type(links) is not dict or len(links) > MAX_ITEMS:
        return None
    out: dict[str, dict[str, int]] = {}
    for name, c in links.items():
        parts = name.split("->") if type(name) is str else []
        if (len(parts) != 2 or not all(p.isdecimal() for p in parts) or type(c) is not dict
                or set(c) != set(LINK_COUNTERS)
                or not all(type(v) is int and 0 <= v < 2**63 for v in c.values())):
            return None
        out[name] = dict(c)
    return out


def decode_state(payload: bytes, sender: int) -> StateMsg:
    """A leader's state from its bytes (a corrupted copy is decoded again from them)."""
    msg: StateMsg = decode("state", payload, sender=sender)
    return msg


def decode_keyed(parsed: tuple[str, int | None], key: str, payload: bytes,
                 members: Any, *, columns: bool = False) -> tuple[str, int | None, Any]:
    """Decode a sample of a run from its parsed key ``(kind, uav id)``: an unknown key,
    an invalid payload or a UAV not in ``members`` raise :class:`DecodeError`
    (``columns``: see :func:`decode`)."""
    kind, uid = parsed
    if kind == "unknown":
        raise DecodeError("unknown", "key", f"not a protocol key: {key[:120]!r}")
    if kind in BATCH_KINDS:  # group/<ids>/<kind>: the group is in the key
        group = group_of_key(key)
        if group is None or not all(u in members for u in group):
            raise DecodeError(kind, "key", f"not a group of the formation: {key[:120]!r}")
        return kind, None, decode(kind, payload, group=group, columns=columns)
    msg = decode(kind, payload, sender=uid)
    if uid is not None and uid not in members:
        raise DecodeError(kind, "uav", f"{uid} is not in the formation")
    return kind, uid, msg


def group_key(ids: tuple[int, ...] | list[int]) -> str:
    """The canonical name of a group of UAVs, in its order: each maximal run of consecutive
    ascending ids as ``a-b``, a lone id as ``a``, joined by ``_`` (``1-25``, ``3_7-9``).
    The key segment of its batches and the suffix of its role (``uavs-1-25``): short for
    the long groups of composed processes (a file name holds at most 255 bytes)."""
    ids = [int(u) for u in ids]
    out: list[str] = []
    j = 0
    while j < len(ids):
        e = j
        while e + 1 < len(ids) and ids[e + 1] == ids[e] + 1:
            e += 1
        out.append(str(ids[j]) if e == j else f"{ids[j]}-{ids[e]}")
        j = e + 1
    return "_".join(out)


def canonical_id(s: str) -> int | None:
    """A UAV id as keys write it (decimal, no leading zero, below 10 digits), or None."""
    ok = s.isdecimal() and s.isascii() and (s == "0" or s[0] != "0") and len(s) < 10
    return int(s) if ok else None


@functools.lru_cache(maxsize=64)  # a process reads the same few keys at every tick
def group_of_key(key: str) -> tuple[int, ...] | None:
    """The UAV ids of a ``.../group/<ids>/<kind>`` key in the canonical form of
    :func:`group_key` (distinct, at most MAX_GROUP), or None."""
    parts = key.split("/")
    if len(parts) != 5 or parts[2] != "group" or not parts[3] or len(parts[3]) > 16 * MAX_GROUP:
        return None
    out: list[int] = []
    for seg in parts[3].split("_"):
        a, sep, b = seg.partition("-")
        lo, hi = canonical_id(a), canonical_id(b) if sep else None
        if lo is None or (sep and (hi is None or hi <= lo)):
            return None
        out += range(lo, (hi if hi is not None else lo) + 1)
        if len(out) > MAX_GROUP:
            return None
    g = tuple(out)
    return g if len(set(g)) == len(g) and group_key(g) == parts[3] else None
