"""What a finished run is, whatever engine flew it: its scenario, formation, recording,
metrics and the engine's extra bookkeeping (``metrics.json``'s other keys)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from swarm.core.config import Scenario
from swarm.core.formation import Formation
from world.recorder import Recorder


@dataclass
class RunResult:
    scenario: Scenario
    formation: Formation
    recorder: Recorder
    metrics: dict[str, Any]
    engine: str
    obstacles: list[dict[str, Any]]
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
