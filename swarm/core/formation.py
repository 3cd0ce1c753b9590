"""Formations: slots, the leader hierarchy and each follower's virtual-leader offsets.

Paper Section 3 (virtual leaders, Eq 10) and Figure 8 (two leaders); the
slots of the built-in V and hexagon follow Tables 1-2 (docs/ALGORITHM.md §5).
A formation file lists UAVs with a slot in the root leader's body frame
(x forward, y left, metres) and the ids of their leaders; every offset a
follower flies by is derived from the slots.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from swarm.core.errors import ConfigError
from swarm.core.geometry import Array, BearingCheck, check_bearing_graph

DEFAULT_SPACING_M = 10.0
CONSTRAINTS = ("virtual", "bearing")


@dataclass(frozen=True)
class Formation:
    """A validated formation. Arrays are indexed by UAV index (file order), not id.

    ``leader_idx[i] = (a, b)``: i's leaders (b == a for one leader, both == i for
    the root). Offsets are those of Section 4's construction, which reduces to
    Section 3's for one leader: ``dx_a``/``dx_b`` place the longitudinal virtual
    leaders ahead of a and b, the lateral virtual leader sits at
    ``B = (1 - lam) p_a + lam p_b`` and ``dy`` is i's nominal lateral offset from B.
    """

    name: str
    ids: tuple[int, ...]
    slots: Array  # (N, 2) m, root leader body frame
    leaders: tuple[tuple[int, ...], ...]
    constraint: tuple[str, ...]
    root: int  # index of the single leader
    leader_idx: np.ndarray  # (N, 2) int
    n_leaders: np.ndarray  # (N,) int, 0 for the root
    lam: Array  # (N,)
    dx_a: Array  # (N,) m
    dx_b: Array  # (N,) m
    dy: Array  # (N,) m, nominal lateral offset
    layer: np.ndarray  # (N,) int, root 0
    source: str = "<built-in>"

    @property
    def n(self) -> int:
        return len(self.ids)

    def index(self, uav_id: int) -> int:
        return self.ids.index(uav_id)

    @property
    def ref_dx(self) -> Array:
        """Longitudinal offset of each slot from its reference origin (leader or B), m."""
        return 0.5 * (self.dx_a + self.dx_b)

    @property
    def rel_slots(self) -> Array:
        """Slots relative to the root's slot (root at the origin), m."""
        return self.slots - self.slots[self.root]

    @cached_property
    def links(self) -> tuple[tuple[int, int], ...]:
        """``(leader, follower)`` formation indices of every leader-follower link, in
        formation order (a follower's leaders in the order of its ``leaders``)."""
        out: list[tuple[int, int]] = []
        for i in range(self.n):
            if i != self.root:
                out += [(lead, i) for lead in dict.fromkeys(int(x) for x in self.leader_idx[i])]
        return tuple(out)

    def to_toml_dict(self) -> dict[str, Any]:
        uavs: list[dict[str, Any]] = []
        for i, uid in enumerate(self.ids):
            u: dict[str, Any] = {"id": uid, "slot": [float(v) for v in self.slots[i]]}
            if self.leaders[i]:
                u["leaders"] = list(self.leaders[i])
            if self.constraint[i] != "virtual":
                u["constraint"] = self.constraint[i]
            uavs.append(u)
        return {"name": self.name, "uav": uavs}


def _finite_pair(src: str, key: str, v: Any) -> tuple[float, float]:
    if (
        not isinstance(v, list)
        or len(v) != 2
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    ):
        raise ConfigError(src, key, f"must be a list of two numbers, got {v!r}")
    if not all(math.isfinite(float(x)) for x in v):
        raise ConfigError(src, key, f"must be finite, got {v!r}")
    return float(v[0]), float(v[1])


def formation_from_dict(data: dict[str, Any], source: str = "<dict>") -> Formation:
    """Validate a formation table (the TOML schema of the README) and derive the offsets."""
    src = source
    for k in data:
        if k not in ("name", "uav"):
            raise ConfigError(src, k, "unknown key (expected name, uav)")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise ConfigError(src, "name", "must be a string")
    uavs = data.get("uav")
    if not isinstance(uavs, list) or not uavs:
        raise ConfigError(src, "uav", "missing: a formation needs at least one [[uav]]")
    ids: list[int] = []
    slots: list[tuple[float, float]] = []
    leaders: list[tuple[int, ...]] = []
    constraint: list[str] = []
    for n, u in enumerate(uavs):
        where = f"uav[{n}]"
        if not isinstance(u, dict):
            raise ConfigError(src, where, "must be a table")
        for k in u:
            if k not in ("id", "slot", "leaders", "constraint"):
                raise ConfigError(src, f"{where}.{k}", "unknown key (expected id, slot, leaders, constraint)")
        if "id" not in u:
            raise ConfigError(src, f"{where}.id", "missing")
        uid = u["id"]
        if not isinstance(uid, int) or isinstance(uid, bool) or uid < 0:
            raise ConfigError(src, f"{where}.id", f"must be a non-negative integer, got {uid!r}")
        if uid in ids:
            raise ConfigError(src, f"{where}.id", f"duplicate id {uid}")
        where = f"uav[id={uid}]"
        if "slot" not in u:
            raise ConfigError(src, f"{where}.slot", "missing")
        slot = _finite_pair(src, f"{where}.slot", u["slot"])
        ld = u.get("leaders", [])
        if not isinstance(ld, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in ld):
            raise ConfigError(src, f"{where}.leaders", f"must be a list of ids, got {ld!r}")
        if len(ld) > 2:
            raise ConfigError(src, f"{where}.leaders", f"a follower has one or two leaders, got {len(ld)}")
        if len(set(ld)) != len(ld):
            raise ConfigError(src, f"{where}.leaders", f"repeated leader id in {ld}")
        if uid in ld:
            raise ConfigError(src, f"{where}.leaders", "a UAV cannot lead itself")
        if "leaders" in u and not ld:
            raise ConfigError(src, f"{where}.leaders",
                              "a follower needs one or two leaders (omit the key for the leader)")
        c = u.get("constraint", "virtual")
        if c not in CONSTRAINTS:
            raise ConfigError(src, f"{where}.constraint", f"must be one of {CONSTRAINTS}, got {c!r}")
        ids.append(uid)
        slots.append(slot)
        leaders.append(tuple(ld))
        constraint.append(c)
    roots = [i for i, ld in enumerate(leaders) if not ld]
    if not roots:
        raise ConfigError(src, "uav.leaders", "no leader: exactly one UAV must have no 'leaders'")
    if len(roots) > 1:
        extra = ids[roots[1]]
        raise ConfigError(
            src, f"uav[id={extra}].leaders",
            f"missing: a follower has zero leaders (single leader is id {ids[roots[0]]})",
        )
    root = roots[0]
    idset = set(ids)
    for i, ld in enumerate(leaders):
        for lid in ld:
            if lid not in idset:
                raise ConfigError(src, f"uav[id={ids[i]}].leaders", f"undefined leader id {lid}")
    # layers by depth-first search; a back edge is a leader cycle
    layer: dict[int, int] = {}
    state: dict[int, int] = {}
    index = {uid: i for i, uid in enumerate(ids)}

    def depth(i: int, chain: list[int]) -> int:
        if state.get(i) == 2:
            return layer[i]
        if state.get(i) == 1:
            cyc = chain[chain.index(i):] + [i]
            raise ConfigError(
                src, f"uav[id={ids[i]}].leaders",
                "leader cycle " + " -> ".join(str(ids[k]) for k in cyc),
            )
        state[i] = 1
        d = 0 if not leaders[i] else 1 + max(depth(index[lid], chain + [i]) for lid in leaders[i])
        state[i] = 2
        layer[i] = d
        return d

    for i in range(len(ids)):
        depth(i, [])
    S = np.array(slots, dtype=float)
    n = len(ids)
    leader_idx = np.zeros((n, 2), dtype=int)
    n_leaders = np.array([len(ld) for ld in leaders], dtype=int)
    lam = np.zeros(n)
    dx_a = np.zeros(n)
    dx_b = np.zeros(n)
    dy = np.zeros(n)
    for i, ld in enumerate(leaders):
        if not ld:
            leader_idx[i] = (i, i)
            continue
        a = index[ld[0]]
        b = index[ld[-1]]
        leader_idx[i] = (a, b)
        if a != b:
            ab = S[b] - S[a]
            nab = float(ab @ ab)
            if nab == 0.0:
                raise ConfigError(src, f"uav[id={ids[i]}].leaders",
                                  "the two leaders share a slot: lateral virtual leader undefined")
            lam[i] = float((S[i] - S[a]) @ ab) / nab  # Section 4: place between a and b
        B = (1.0 - lam[i]) * S[a] + lam[i] * S[b]
        dx_a[i] = S[i, 0] - S[a, 0]  # longitudinal virtual leader ahead of a (Eq 10)
        dx_b[i] = S[i, 0] - S[b, 0]
        dy[i] = S[i, 1] - B[1]  # lateral virtual leader offset (Eq 10)
    f = Formation(
        name=name, ids=tuple(ids), slots=S, leaders=tuple(leaders), constraint=tuple(constraint),
        root=root, leader_idx=leader_idx, n_leaders=n_leaders, lam=lam, dx_a=dx_a, dx_b=dx_b,
        dy=dy, layer=np.array([layer[i] for i in range(n)], dtype=int), source=source,
    )
    return f


def require_localizable(f: Formation) -> None:
    """Raise ConfigError naming the first follower whose constraints do not fix it.

    With virtual leaders only, L_ff is block diagonal (a follower's edges all go to
    its virtual leaders, which Lemma 1 counts as leaders): each 2 x 2 block is the
    sum of the projections of its edges (e_x e_x^T + e_y e_y^T = I for one leader,
    2 e_x e_x^T + e_y e_y^T for two), so it is checked block by block in O(n)
    instead of building the dense Laplacian. Other formations get the full check."""
    if all(c == "virtual" for c in f.constraint):
        ex, ey = np.array([1.0, 0.0]), np.array([0.0, 1.0])
        blk = np.outer(ex, ex) * (f.n_leaders[:, None, None]) + np.outer(ey, ey)
        blk[f.root] = np.eye(2)
        ok = np.linalg.eigvalsh(blk)[:, 0] > 1e-9
        if ok.all():
            return
        bad: int | None = int(np.flatnonzero(~ok)[0])
    else:
        if check_formation(f).localizable:
            return
        bad = _unfixed_follower(f)
    raise ConfigError(
        f.source, f"uav[id={f.ids[bad]}].leaders" if bad is not None else "uav",
        "formation is not bearing-localizable (L_ff is singular)",
    )


def _unfixed_follower(f: Formation) -> int | None:
    for i in range(f.n):
        if i == f.root:
            continue
        if f.constraint[i] == "bearing":
            if f.n_leaders[i] < 2:
                return i
            a, b = f.leader_idx[i]
            ga, gb = f.slots[a] - f.slots[i], f.slots[b] - f.slots[i]
            if abs(ga[0] * gb[1] - ga[1] * gb[0]) < 1e-9 * (np.linalg.norm(ga) * np.linalg.norm(gb)):
                return i
    return None


def virtual_leader_graph(f: Formation) -> tuple[Array, list[tuple[int, int]], Array, list[int], list[str]]:
    """The formation's bearing graph with its virtual leaders as explicit nodes.

    Nodes: the real UAVs, then each follower's virtual leaders. A 'virtual'
    follower i of leader l gets q_lon (l's longitudinal axis, Eq 10) and q_lat
    (l's lateral axis); its constraints are the bearings q_lon -> i along the
    lateral axis and q_lat -> i along the longitudinal axis, defined by the
    axes (so they hold at zero offset). With two leaders a, b: q_a, q_b on
    their longitudinal axes and B between them (Figure 8). Virtual leaders are
    placed by the known offsets (distance information), so they count as
    leaders in Lemma 1 beside the root. A 'bearing' follower keeps classical
    bearing constraints to its real leaders.
    Returns (positions, edges, edge bearings, leader node indices, node names).
    """
    ex, ey = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    pos: list[Array] = [s for s in f.slots]
    names = [str(u) for u in f.ids]
    edges: list[tuple[int, int]] = []
    brg: list[Array] = []
    leaders = [f.root]

    def node(p: Array, name: str) -> int:
        pos.append(np.asarray(p, dtype=float))
        names.append(name)
        leaders.append(len(pos) - 1)
        return len(pos) - 1

    for i in range(f.n):
        if i == f.root:
            continue
        uid = f.ids[i]
        a, b = (int(x) for x in f.leader_idx[i])
        if f.constraint[i] == "bearing":
            for l in sorted({a, b}):
                d = f.slots[i] - f.slots[l]
                edges.append((l, i))
                brg.append(d / np.linalg.norm(d))
            continue
        for l, dx in ((a, f.dx_a[i]),) + (((b, f.dx_b[i]),) if b != a else ()):
            q = node(f.slots[l] + dx * ex, f"{uid}.lon{f.ids[l]}")
            edges += [(l, q), (q, i)]
            brg += [ex, ey]
        Bp = (1 - f.lam[i]) * f.slots[a] + f.lam[i] * f.slots[b]
        q = node(Bp, f"{uid}.lat")
        edges.append((q, i))
        brg.append(ex)
        if b == a:
            edges.append((a, q))
            brg.append(ey)
        else:
            d = f.slots[b] - f.slots[a]
            edges += [(a, q), (q, b)]
            brg += [d / np.linalg.norm(d)] * 2
    return np.array(pos), edges, np.array(brg), leaders, names


def check_formation(f: Formation) -> BearingCheck:
    """IBR and bearing-localizability of a formation's graph with virtual leaders."""
    pos, edges, brg, leaders, _ = virtual_leader_graph(f)
    return check_bearing_graph(pos, edges, leaders, bearings=brg)


# ---------------------------------------------------------------- built-ins

def deep_v(k: int, spacing_m: float = DEFAULT_SPACING_M) -> dict[str, Any]:
    """A V with k layers (2k + 1 UAVs): 2 and 3 follow 1, 4 follows 2, 5 follows 3, ..."""
    if k < 1:
        raise ValueError("v:K needs K >= 1")
    s = spacing_m
    uavs: list[dict[str, Any]] = [{"id": 1, "slot": [0.0, 0.0]}]
    for layer in range(1, k + 1):
        for side, first in ((1.0, 2), (-1.0, 3)):
            uid = first + 2 * (layer - 1)
            lead = 1 if layer == 1 else uid - 2
            uavs.append({"id": uid, "slot": [-s * layer, side * s * layer], "leaders": [lead]})
    return {"name": f"v:{k}", "uav": uavs}


def builtin_formations() -> list[str]:
    files = resources.files("swarm") / "data" / "formations"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def load_formation(ref: str, base_dir: Path | None = None) -> Formation:
    """A formation by built-in name ('v', 'hexagon'), generated deep V ('v:K') or path."""
    if ref.startswith("v:"):
        try:
            k = int(ref[2:])
        except ValueError:
            raise ConfigError(ref, "formation", "v:K needs an integer K >= 1") from None
        if k < 1:
            raise ConfigError(ref, "formation", "v:K needs an integer K >= 1")
        return formation_from_dict(deep_v(k), source=ref)
    if ref in builtin_formations():
        res = resources.files("swarm") / "data" / "formations" / f"{ref}.toml"
        return formation_from_dict(tomllib.loads(res.read_text()), source=f"<built-in {ref}>")
    path = Path(ref)
    if base_dir is not None and not path.is_absolute():
        path = base_dir / path
    return formation_from_dict(read_toml(path), source=str(path))


def read_text(path: Path, kind: str = "TOML") -> str:
    """The UTF-8 text of a ``kind`` file. A missing or unreadable file, a directory or another
    non-regular file (never opened: a FIFO would block) and text that is not UTF-8 are each a
    :class:`ConfigError` naming the file (and the line of the first bad byte)."""
    path = Path(path)
    try:
        if not path.exists():
            raise ConfigError(str(path), "", "file not found")
        if path.is_dir():
            raise ConfigError(str(path), "", f"is a directory, expected a {kind} file")
        if not path.is_file():
            raise ConfigError(str(path), "", f"not a regular file, expected a {kind} file")
        data = path.read_bytes()
    except OSError as e:
        raise ConfigError(str(path), "", f"cannot read: {e.strerror or e}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise ConfigError(str(path), "", f"not UTF-8 text (line {line}, byte 0x{data[e.start]:02x}): "
                          f"a {kind} file is UTF-8") from None


def read_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file (:func:`read_text`); a syntax error is a :class:`ConfigError` too."""
    text = read_text(path, "TOML")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(str(path), "", f"TOML syntax error: {e}") from None
