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
        try:
            lam[i], dx_a[i], dx_b[i], dy[i] = link_offsets(S, i, a, b)
        except ValueError:
            raise ConfigError(src, f"uav[id={ids[i]}].leaders",
                              "the two leaders share a slot: lateral virtual leader undefined") from None
    f = Formation(
        name=name, ids=tuple(ids), slots=S, leaders=tuple(leaders), constraint=tuple(constraint),
        root=root, leader_idx=leader_idx, n_leaders=n_leaders, lam=lam, dx_a=dx_a, dx_b=dx_b,
        dy=dy, layer=np.array([layer[i] for i in range(n)], dtype=int), source=source,
    )
    return f


def link_offsets(S: Array, i: int, a: int, b: int) -> tuple[float, float, float, float]:
    """Offsets ``(lam, dx_a, dx_b, dy)`` of follower ``i`` flying by leaders ``a`` and ``b``
    (formation indices; b == a for one leader), derived from the slots ``S`` (N, 2).

    Section 4's construction: the lateral virtual leader sits at ``B = (1 - lam) S_a +
    lam S_b`` with lam the projection of i's slot on the segment ab, the longitudinal
    virtual leaders dx_a, dx_b ahead of a and b (Eq 10), and dy is i's lateral offset
    from B. ValueError if a != b share a slot (B undefined)."""
    lam = 0.0
    if a != b:
        ab = S[b] - S[a]
        nab = float(ab @ ab)
        if nab == 0.0:
            raise ValueError("the two leaders share a slot")
        lam = float((S[i] - S[a]) @ ab) / nab  # Section 4: place between a and b
    B = (1.0 - lam) * S[a] + lam * S[b]
    # longitudinal virtual leaders ahead of a and b, lateral virtual leader offset (Eq 10)
    return lam, float(S[i, 0] - S[a, 0]), float(S[i, 0] - S[b, 0]), float(S[i, 1] - B[1])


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


# ---------------------------------------------------------------- re-parenting (beyond the paper)

@dataclass(frozen=True)
class Links:
    """Who flies by whom when some UAVs are unavailable (:func:`reparent_links`); arrays
    are indexed by formation index, as :class:`Formation`'s.

    A row whose ``leader_idx`` is ``(i, i)`` is a root row: it flies the reference
    trajectory shifted by its slot (``Formation.rel_slots``): the formation's root, and
    the acting root that took over from a lost one."""

    unavailable: frozenset[int]  # ids: lost, or back but not converged again
    root: int  # the acting root (the formation's root unless it is unavailable)
    leader_idx: np.ndarray  # (N, 2) int
    lam: Array  # (N,)
    dx_a: Array  # (N,) m
    dx_b: Array  # (N,) m
    dy: Array  # (N,) m
    leaders: tuple[tuple[int, ...], ...]  # ids of each UAV's leaders (empty: a root row)
    refused: tuple[int, ...] = ()  # ids kept on their formation links: the check failed

    @property
    def ref_dx(self) -> Array:
        return 0.5 * (self.dx_a + self.dx_b)

    @property
    def pairs(self) -> tuple[tuple[int, int], ...]:
        """``(leader, follower)`` formation indices of every link, as ``Formation.links``."""
        out: list[tuple[int, int]] = []
        for i, row in enumerate(self.leader_idx.tolist()):
            if row[0] != i:
                out += [(lead, i) for lead in dict.fromkeys(row)]
        return tuple(out)


def formation_links(f: Formation) -> Links:
    """The formation's own links (nobody unavailable)."""
    return Links(frozenset(), f.root, f.leader_idx, f.lam, f.dx_a, f.dx_b, f.dy, f.leaders)


def acting_root(f: Formation, unavailable: frozenset[int] | set[int]) -> int | None:
    """The UAV that flies the reference trajectory: the formation's root while it is
    available, else the available UAV of layer 1 with the lowest id (the takeover rule,
    docs/ALGORITHM.md §15); None if every layer-1 UAV is unavailable too."""
    if f.ids[f.root] not in unavailable:
        return f.root
    cands = [i for i in range(f.n) if f.layer[i] == 1 and f.ids[i] not in unavailable]
    return min(cands, key=lambda i: f.ids[i]) if cands else None


def potential_leaders(f: Formation, i: int, depth: int | None = None) -> tuple[int, ...]:
    """Ids of every UAV that :func:`reparent_links` can make a leader of UAV index ``i``:
    its ancestors and the layer-1 UAVs (a takeover), sorted. A lockstep agent listens to
    all of them from the start, so that it holds a new leader's states at once.

    ``depth``: only the ancestors at most that many links up, and layer 1 if the root is
    fewer than ``depth`` links up (2: its leaders and theirs, and layer 1 for a follower
    of the root: every leader a single loss can give it): what a realtime agent listens
    to from the start (a deep V's deepest UAV has K ancestors)."""
    if i == f.root:
        return ()
    seen: set[int] = set()
    root_at = math.inf
    todo = [(u, 1) for u in f.leaders[i]]
    while todo:  # breadth first: each ancestor at its least depth
        u, d = todo.pop(0)
        if u not in seen:
            seen.add(u)
            if f.index(u) == f.root:
                root_at = min(root_at, d)
            if depth is None or d < depth:
                todo += [(v, d + 1) for v in f.leaders[f.index(u)]]
    if depth is None or root_at < depth:
        seen.update(f.ids[j] for j in range(f.n) if f.layer[j] == 1)
    seen.discard(f.ids[i])
    return tuple(sorted(seen))


def reparent_links(f: Formation, lost: frozenset[int] | set[int],
                   rejoining: frozenset[int] | set[int] = frozenset()) -> Links:
    """The links of formation ``f`` when the UAVs ``lost`` (ids) are gone and those
    ``rejoining`` (ids: back, not converged again) may fly but lead nobody yet.

    Beyond the paper (docs/ALGORITHM.md §15). With U = lost | rejoining:
    - a follower's leader in U is replaced by that UAV's own leaders, recursively
      (the lost root by the acting root, :func:`acting_root`); a follower keeps at
      most two leaders: those of its own still available first, then the
      replacements in order;
    - every changed follower's offsets are recomposed from the slots
      (:func:`link_offsets`), so its nominal slot is unchanged;
    - the acting root, when it is not the formation's root, loses its leaders;
    - the graph of the UAVs not lost is checked with :func:`require_localizable`;
      a follower it names (and its followers, for the check) keeps its formation
      links, listed in ``refused``.
    The result depends only on ``f`` and the two sets (same inputs, same links)."""
    U = frozenset(int(u) for u in lost) | frozenset(int(u) for u in rejoining)
    if not U:
        return formation_links(f)
    lost = frozenset(int(u) for u in lost)
    ids, index = f.ids, {u: k for k, u in enumerate(f.ids)}
    root = acting_root(f, U)
    memo: dict[int, list[int]] = {}

    def replace(u: int) -> list[int]:  # the available UAVs that stand for unavailable u
        if u not in memo:
            if index[u] == f.root:
                memo[u] = [ids[root]] if root is not None else []
            else:
                out: list[int] = []
                for lead in f.leaders[index[u]]:
                    out += replace(lead) if lead in U else [lead]
                memo[u] = list(dict.fromkeys(out))
        return memo[u]

    new: dict[int, tuple[int, ...]] = {}
    for i, uid in enumerate(ids):
        ld = f.leaders[i]
        if i == f.root or (root is not None and i == root):
            new[i] = ()
            continue
        if uid in lost or not any(lead in U for lead in ld):  # a lost UAV flies nothing
            new[i] = ld
            continue
        own = [lead for lead in ld if lead not in U]
        subs: list[int] = []
        for lead in ld:
            if lead in U:
                subs += [u for u in replace(lead) if u != uid and u not in own and u not in subs]
        keep = set(own) | set(subs[: max(0, 2 - len(own))])
        order: list[int] = []
        for lead in ld:
            order += [lead] if lead not in U else replace(lead)
        cand = tuple(u for u in dict.fromkeys(order) if u in keep)
        new[i] = cand if cand else ld  # nobody to fly by (no acting root): as before
    refused: set[int] = set()
    while True:
        bad = _check_links(f, lost, U, new, refused)
        if bad is None:
            break
        refused.add(bad)
    for i in refused:
        new[i] = f.leaders[i]
    S = f.slots
    leader_idx, lam = f.leader_idx.copy(), f.lam.copy()
    dx_a, dx_b, dy = f.dx_a.copy(), f.dx_b.copy(), f.dy.copy()
    for i in range(f.n):
        if new[i] == f.leaders[i]:
            continue
        if not new[i]:
            leader_idx[i] = (i, i)
            lam[i] = dx_a[i] = dx_b[i] = dy[i] = 0.0
            continue
        a, b = index[new[i][0]], index[new[i][-1]]
        leader_idx[i] = (a, b)
        lam[i], dx_a[i], dx_b[i], dy[i] = link_offsets(S, i, a, b)
    return Links(U, f.root if root is None else root, leader_idx, lam, dx_a, dx_b, dy,
                 tuple(new[i] for i in range(f.n)), tuple(sorted(ids[i] for i in refused)))


class LinkCache:
    """:func:`reparent_links` of one formation, computed once per (lost, rejoining)."""

    def __init__(self, f: Formation) -> None:
        self.f = f
        self.none = formation_links(f)
        self._held: dict[tuple[frozenset[int], frozenset[int]], Links] = {}

    def get(self, lost: frozenset[int], rejoining: frozenset[int]) -> Links:
        if not lost and not rejoining:
            return self.none
        key = (lost, rejoining)
        got = self._held.get(key)
        if got is None:
            got = self._held[key] = reparent_links(self.f, lost, rejoining)
        return got


def _check_links(f: Formation, lost: frozenset[int], U: frozenset[int],
                 new: dict[int, tuple[int, ...]], refused: set[int]) -> int | None:
    """The index of the first follower that makes the re-parented graph fail the
    localizability check of a formation (:func:`require_localizable`, as a scenario's
    formation is checked), or None. The graph: every UAV not lost, with its new
    leaders; roots that lead nobody (a rejoining root) and refused followers, with
    those that fly by them, are left out."""
    ids = f.ids
    # left out: refused followers, those still flying by a lost UAV (no replacement)
    out: set[int] = set(refused) | {i for i in range(f.n) if any(u in lost for u in new[i])}
    changed = True
    while changed:  # followers of left-out UAVs are left out too
        changed = False
        for i in range(f.n):
            if i not in out and any(f.index(u) in out for u in new[i]):
                out.add(i)
                changed = True
    uavs: list[dict[str, Any]] = []
    leads = {u for i in range(f.n) for u in new[i]}
    for i, uid in enumerate(ids):
        if uid in lost or i in out:
            continue
        if not new[i] and uid in U and uid not in leads:
            continue  # a rejoining root: flies its trajectory, leads nobody yet
        u: dict[str, Any] = {"id": uid, "slot": [float(v) for v in f.slots[i]]}
        if new[i]:
            u["leaders"] = list(new[i])
        if f.constraint[i] != "virtual":
            u["constraint"] = f.constraint[i]
        uavs.append(u)
    changed_ids = [ids[i] for i in range(f.n) if new[i] != f.leaders[i] and i not in out and new[i]]
    if not changed_ids:
        return None
    try:
        g = formation_from_dict({"name": f.name, "uav": uavs}, source=f.source)
        require_localizable(g)
    except ConfigError as e:
        named = [u for u in changed_ids if e.key.startswith(f"uav[id={u}]")]
        return f.index(named[0] if named else changed_ids[0])
    return None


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
