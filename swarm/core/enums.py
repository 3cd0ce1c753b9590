"""Shared enumerations: the follower modes of the paper and the engines a run can fly in."""

from __future__ import annotations

from enum import IntEnum, StrEnum

from swarm.core.errors import ConfigError


class Mode(IntEnum):
    """Follower modes (paper Section 4) plus the root and a not-yet-informed state."""

    LEADER = 0
    TRACKING = 1  # Section 4.1, formation tracking mode
    AVOIDANCE = 2  # Section 4.2, collision avoidance mode
    MAINTENANCE = 3  # Section 4.3, formation maintenance mode
    WAITING = 4  # no state of every leader received yet, or no agent: holds (zero command)


class Engine(StrEnum):
    """Where a run's agents fly (docs/PROTOCOL.md for the two multi-process ones)."""

    INPROC = "inproc"  # one process, one vectorized batch of every UAV (deterministic)
    LOCKSTEP = "lockstep"  # one process per UAV on a zenoh mesh; the world waits for every command
    REALTIME = "realtime"  # one process per UAV; the world and the agents on the wall clock

    @property
    def multiprocess(self) -> bool:
        return self is not Engine.INPROC

    @classmethod
    def parse(cls, value: str, source: str = "--engine") -> Engine:
        """``value`` as an engine, or a :class:`~swarm.core.errors.ConfigError` naming ``source``."""
        try:
            return cls(value)
        except ValueError:
            raise ConfigError(source, "engine", f"must be one of {', '.join(e.value for e in cls)}, "
                              f"got {value!r}") from None


ENGINES: tuple[str, ...] = tuple(e.value for e in Engine)
