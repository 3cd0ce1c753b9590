"""A run says when it failed: ``metrics.json`` ``verdict``, from what the engine measured.

``ok``: the run did what it was asked. ``degraded``: it completed, but something the
scenario did not ask for happened (a UAV lost that no ``[[faults.process]]`` kills, a
control loop that missed deadlines, late ticks, rejected messages). ``failed``: its
results cannot be trusted as a run of the scenario (reports missing, the world far
behind the wall clock, a second world on the run id). Bounds: the scenario's
``[verdict]`` table (docs/PROTOCOL.md). ``swarm run`` and ``swarm world`` exit with
status 1 on ``failed``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from swarm.core.config import VerdictConfig

OK, DEGRADED, FAILED = "ok", "degraded", "failed"
_RANK = {OK: 0, DEGRADED: 1, FAILED: 2}


@dataclass
class Evidence:
    """What an engine knows at the end of a run, for :func:`verdict`."""

    ids: tuple[int, ...]
    n_ticks: int
    lost: list[dict[str, Any]] = field(default_factory=list)  # metrics.json ``lost``
    killed: set[int] = field(default_factory=set)  # UAVs a [[faults.process]] kill took
    stalled: dict[int, float] = field(default_factory=dict)  # uav -> when its loop was held dead
    reports: Mapping[int, Any] | None = None  # AgentReport by uav (None: no agent processes)
    late_ticks: int = 0
    behind_s: float = 0.0
    rejected: int = 0  # messages the world and the agents rejected
    second_world: list[str] = field(default_factory=list)
    outages: list[dict[str, Any]] = field(default_factory=list)  # tokens gone and back within the grace


def verdict(ev: Evidence, cfg: VerdictConfig) -> dict[str, Any]:
    """``{"status": ok|degraded|failed, "reasons": [...]}`` of a run."""
    reasons: list[tuple[str, str]] = []

    def add(level: str, text: str) -> None:
        reasons.append((level, text))

    lost_now = {int(d["uav"]) for d in ev.lost}
    for uid, t in sorted(ev.stalled.items()):
        add(DEGRADED, f"uav {uid}: no command for {cfg.stall_s:g} s, its control loop held dead at "
            f"t = {t:.2f} s")
    unasked = sorted({int(d["uav"]) for d in ev.lost} - ev.killed - set(ev.stalled))
    for uid in unasked:
        t = min(float(d["t_s"]) for d in ev.lost if int(d["uav"]) == uid)
        add(DEGRADED, f"uav {uid} lost at t = {t:.2f} s (no [[faults.process]] asked for it)")
    if ev.reports is not None:
        missing = [u for u in ev.ids if u not in ev.reports and u not in lost_now]
        if missing:
            add(FAILED, f"no end-of-run report from uav {', '.join(map(str, missing))}")
        for uid in ev.ids:
            r = ev.reports.get(uid)
            if r is None:
                continue
            total = r.steps + r.deadline_misses
            if total and r.deadline_misses / total > cfg.deadline_miss_max:
                add(DEGRADED, f"uav {uid} missed {100 * r.deadline_misses / total:.1f} % of its "
                    f"control deadlines (bound {100 * cfg.deadline_miss_max:g} %)")
    if ev.n_ticks and ev.late_ticks / ev.n_ticks > cfg.late_ticks_max:
        add(DEGRADED, f"{100 * ev.late_ticks / ev.n_ticks:.1f} % of the world's ticks were late "
            f"(bound {100 * cfg.late_ticks_max:g} %)")
    if ev.behind_s > cfg.behind_max_s:
        add(FAILED, f"the world fell {ev.behind_s:.2f} s behind the wall clock (bound "
            f"{cfg.behind_max_s:g} s)")
    if ev.rejected > cfg.rejected_max:
        add(DEGRADED, f"{ev.rejected} messages rejected as invalid (bound {cfg.rejected_max})")
    if ev.outages:
        gaps = [float(o["token_gap_ms"]) for o in ev.outages]
        add(DEGRADED, f"{len(gaps)} liveliness tokens went and came back (a router failover?), "
            f"the longest after {max(gaps):.0f} ms; no UAV lost for it")
    if ev.second_world:
        add(FAILED, f"a second world on the run id ({', '.join(ev.second_world)})")
    status = max((lv for lv, _ in reasons), key=_RANK.__getitem__, default=OK)
    return {"status": status, "reasons": [text for _, text in reasons]}


def worst(statuses: Iterable[str]) -> str:
    return max(statuses, key=_RANK.__getitem__, default=OK)
