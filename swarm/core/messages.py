"""Messages exchanged on the mesh, as frozen dataclasses with units.

The codec (:mod:`swarm.wire.codec`) owns their wire form (docs/PROTOCOL.md). Times
are simulated seconds; ``seq`` is the world tick the message belongs to.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypeVar

_M = TypeVar("_M")


def filled(cls: type[_M], values: dict[str, Any]) -> _M:
    """A message of frozen dataclass ``cls`` whose ``__dict__`` is ``values`` (every field,
    by name), filled at once as unpickling does, instead of field by field through the
    frozen ``__setattr__`` as ``__init__`` does (1.5 to 2 us for eleven fields): the same
    object, equal, hashed and frozen alike. Only for a class without ``__post_init__`` or
    ``__slots__``, and with every field in ``values`` (the caller's to ensure)."""
    msg = object.__new__(cls)
    msg.__dict__.update(values)
    return msg


@dataclass(frozen=True)
class StateMsg:
    """A UAV's own state for its followers and monitors (key ``uav/<id>/state``)."""

    uav: int  # sender id
    seq: int  # tick
    t_s: float  # simulated time of the state, s
    x_m: float
    y_m: float
    psi_rad: float
    a_m: float  # absolute lateral displacement A (Section 4.3), m
    mode: int  # Mode
    stale: tuple[int, ...] = ()  # ids of leaders whose newest state is older than the limit
    wall_ns: int = 0  # sender's wall clock at publish, ns (latency measurement only)

    def stamped(self, wall_ns: int) -> StateMsg:
        """This state stamped at publish: ``dataclasses.replace(self, wall_ns=wall_ns)``
        at a sixth of its cost (:func:`filled`)."""
        d = self.__dict__.copy()
        d["wall_ns"] = wall_ns
        return filled(StateMsg, d)


@dataclass(frozen=True)
class CommandMsg:
    """Body-frame command of one UAV to the world (key ``uav/<id>/cmd``)."""

    uav: int
    seq: int
    t_s: float
    vx_mps: float
    vy_mps: float
    w_radps: float


@dataclass(frozen=True)
class PoseMsg:
    """The world's truth of one UAV, sent to that UAV (key ``uav/<id>/pose``)."""

    uav: int
    seq: int
    t_s: float
    x_m: float
    y_m: float
    psi_rad: float


@dataclass(frozen=True)
class NeighborsMsg:
    """The other UAVs one UAV senses at a tick (key ``uav/<id>/neighbors``), from the world:
    ids in formation order, world-frame positions ``pos`` (x0, y0, x1, y1, ...) in m and
    velocities ``vel`` over the last step (same layout) in m/s. Sent every tick to every live
    UAV while the safety filter is on (docs/PROTOCOL.md)."""

    uav: int
    seq: int
    t_s: float
    ids: tuple[int, ...] = ()
    pos: tuple[float, ...] = ()
    vel: tuple[float, ...] = ()


@dataclass(frozen=True)
class ObstaclesMsg:
    """Obstacles sensed by one UAV at a tick (key ``uav/<id>/obstacles``).

    Each obstacle is ``{"id", "shape": "circle"|"rect"|"polygon", "center": [x, y] m,
    "radius_m"}``, ``{..., "size": [w, h] m, "angle_rad"}`` or ``{..., "vertices":
    [[x, y], ...] m, "angle_rad"}``, with ``"velocity_mps": [vx, vy]`` or ``"path":
    [[t_s, x, y], ...]`` if it moves: the receiver places it at t_k itself
    (:meth:`swarm.core.obstacles.ObstacleMotion.at`).
    """

    uav: int
    seq: int
    t_s: float
    obstacles: tuple[dict, ...] = field(default_factory=tuple)


@dataclass(frozen=True)
class TickMsg:
    """World tick broadcast (key ``world/tick``): the time and the agents known lost."""

    seq: int
    t_s: float
    lost: tuple[int, ...] = ()
    done: bool = False
    # restarted UAVs that lead nobody until they converge again (re-parenting,
    # docs/PROTOCOL.md "Re-parenting"): with ``lost``, what a follower's links follow from
    rejoining: tuple[int, ...] = ()


@dataclass(frozen=True)
class CommandReport(CommandMsg):
    """A command (key ``uav/<id>/cmd``) plus what the agent computed with it, which the
    world records exactly as the in-process engine does (timeseries ``mode``, ``a_m``,
    ``target_*``)."""

    mode: int  # Mode the agent was in at this tick
    a_m: float  # absolute lateral displacement A, m
    target_x_m: float  # target p* the agent steers to, m
    target_y_m: float
    safety: int = 0  # what the safety filter did: 0 nothing, 1 filtered, 2 infeasible (fallback)


@dataclass(frozen=True)
class WorldPose(PoseMsg):
    """The world's truth of one UAV (key ``uav/<id>/pose``) and the seq of the obstacles
    message in force for it: obstacles are sent only when the sensed set changes."""

    obstacles_seq: int  # seq of the ObstaclesMsg that holds what this UAV senses now


@dataclass(frozen=True)
class AgentReport:
    """An agent's end-of-run statistics (key ``uav/<id>/report``), sent on the last tick."""

    uav: int
    steps: int  # control steps run
    deadline_misses: int  # realtime: steps that ended after their control period
    step_p99_ms: float  # 99th percentile of the step's own compute time, ms
    cpu_s: float  # process CPU time (user + system), s, start-up included
    rss_mb: float  # resident set size at the end, MiB
    rejected: int  # messages from the mesh this agent dropped as invalid
    loop_s: float  # wall time from its first control step to its last, s
    loop_cpu_s: float  # CPU time over that span, s (steady state: loop_cpu_s / loop_s)
    latency_us: tuple[float, ...] = ()  # sample of leader-state latencies publish->event loop, us
    rx_latency_us: tuple[float, ...] = ()  # the same samples publish->process (zenoh callback)
    corrupted: int = 0  # copies the fault layer corrupted that no longer decoded (dropped)
    superseded: int = 0  # samples a newer one on the same key replaced before they were read


@dataclass(frozen=True)
class RunConfig:
    """The world's reply on the queryable ``world/config``: everything an agent needs."""

    run: str  # run id (the ``<run>`` of every key)
    engine: str  # "lockstep" | "realtime"
    scenario: dict[str, Any]  # Scenario.to_toml_dict() (formation resolved below)
    source: str  # where the scenario came from (for messages)
    formation: dict[str, Any]  # Formation.to_toml_dict()
    ids: tuple[int, ...]  # UAV ids in formation order
    tick: int = 0  # the world's tick when it answered (0 before the run starts)
    wire: str = "per-uav"  # "per-uav" | "batched" (docs/PROTOCOL.md, "Batched wire")
    groups: tuple[tuple[int, ...], ...] = ()  # batched: the UAVs of each agent process


@dataclass(frozen=True)
class PoseBatch:
    """Batched wire (key ``group/<ids>/poses``): the world's tick-``seq`` poses (and, with
    the safety filter on, neighbours) of the UAVs of one agent process, each entry what
    its per-UAV message (``uav/<id>/pose``, ``uav/<id>/neighbors``) would carry."""

    seq: int
    t_s: float
    poses: tuple[WorldPose, ...] = ()
    neighbors: tuple[NeighborsMsg, ...] = ()


@dataclass(frozen=True)
class StateBatch:
    """Batched wire, lockstep (key ``group/<ids>/states``): the tick-``seq`` states of the
    UAVs of one agent process that no UAV of another process listens to (those go on
    ``uav/<id>/state``), each entry what its per-UAV message would carry: for monitors
    and the world's stale-link ledger."""

    seq: int
    t_s: float
    states: tuple[StateMsg, ...] = ()


@dataclass(frozen=True)
class CommandBatch:
    """Batched wire (key ``group/<ids>/cmds``): the commands of an agent process's UAVs, each
    entry what its ``uav/<id>/cmd`` would carry."""

    seq: int
    t_s: float
    cmds: tuple[CommandReport, ...] = ()
