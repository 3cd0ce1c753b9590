"""Scenario configuration: a scenario file decoded once into typed, documented dataclasses.

Unknown keys, wrong types, negative gains or limits and non-finite numbers
raise :class:`ConfigError` naming the file and the dotted key. Defaults are
those of docs/ALGORITHM.md (§6-8, every one listed in §12), which are choices, hence config.
The ``[faults]`` table becomes a :class:`~swarm.core.faults_config.FaultsConfig` and the
formation a validated :class:`~swarm.core.formation.Formation` (``Scenario.flight_formation``),
each parsed once and carried to every engine.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, get_type_hints

from swarm.core.errors import ConfigError
from swarm.core.faults_config import FaultsConfig, parse_faults
from swarm.core.formation import Formation, load_formation, read_toml, require_localizable
from swarm.core.obstacles import (
    MAX_PATH_POINTS,
    MAX_VERTICES,
    counter_clockwise,
    path_at,
    path_problem,
    polygon_problem,
    velocity_problem,
)


def _f(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
       positive: bool = False, choices: tuple[str, ...] | None = None) -> Any:
    meta = {"doc": doc, "lo": lo, "hi": hi, "positive": positive, "choices": choices}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class LeaderConfig:
    """The root leader's reference trajectory."""

    trajectory: str = _f("straight", "straight | circle | waypoints",
                         choices=("straight", "circle", "waypoints"))
    speed_mps: float = _f(2.0, "cruise speed along the trajectory, m/s", lo=0.0)
    start: list[float] = _f([0.0, 0.0], "start position, m")
    heading_rad: float = _f(0.0, "initial heading, rad (CCW from +x)")
    radius_m: float = _f(60.0, "circle radius, m: positive turns left, negative right")
    waypoints: list[list[float]] = _f([[0.0, 0.0], [50.0, 0.0]], "polyline, m")


@dataclass
class InitConfig:
    """Random initial state (seeded)."""

    spread_m: float = _f(5.0, "followers start uniformly within this radius of their slot, m", lo=0.0)
    heading_spread_rad: float = _f(math.pi, "initial heading uniform within +- this of the leader's, rad", lo=0.0)


@dataclass
class ControlConfig:
    """Saturated PI position control and heading law (Eq 12-17)."""

    kp: float = _f(3.0, "proportional gain, 1/s", lo=0.0)
    ki: float = _f(2.25, "integral gain, 1/s^2", lo=0.0)
    kpsi: float = _f(2.0, "heading gain, 1/s", lo=0.0)
    vx_min_mps: float = _f(-3.0, "minimum body forward speed, m/s (Eq 12)")
    vx_max_mps: float = _f(8.0, "maximum body forward speed, m/s (Eq 12)", lo=0.0)
    vy_max_mps: float = _f(4.0, "maximum |lateral speed|, m/s (Eq 12)", lo=0.0)
    w_max_radps: float = _f(1.5, "maximum |yaw rate|, rad/s (Eq 12)", lo=0.0)
    rate_hz: float = _f(50.0, "control rate, Hz (realtime agents)", positive=True)
    anti_windup: bool = _f(True, "freeze the integral of a saturated axis")


@dataclass
class AvoidanceConfig:
    """Collision avoidance and formation maintenance modes (Eq 18-21)."""

    d_safe_m: float = _f(3.0, "safety distance to an obstacle, m (Eq 18)", lo=0.0)
    v_shift_mps: float = _f(3.2, "slew rate of the lateral offset, m/s (Eq 19-20; 0.8 vy_max)", positive=True)
    hysteresis_m: float = _f(1.0, "extra clearance needed to leave avoidance, m", lo=0.0)
    look_behind_m: float = _f(5.0, "look-behind of the longitudinal window, m", lo=0.0)
    look_ahead_s: float = _f(6.0, "look-ahead of the window, s at the leader's speed", lo=0.0)
    sensor_range_m: float = _f(30.0, "obstacle sensing range from the UAV, m", lo=0.0)
    maintenance: bool = _f(True, "formation maintenance mode (Section 4.3)")
    maintenance_eps_m: float = _f(0.01, "|A_lead| above this triggers maintenance, m", lo=0.0)
    heading_in_avoidance: bool = _f(False, "keep heading control in avoidance (paper: w = 0)")


@dataclass
class SafetyConfig:
    """The safety filter on the commanded velocity (beyond the paper; docs/ALGORITHM.md §14):
    a control-barrier-function QP between the formation law and the actuators."""

    enabled: bool = _f(False, "filter every UAV's command (off: the paper's behaviour)")
    d_min_m: float = _f(0.0, "closest two UAVs may come, m (0: twice uav_radius_m)", lo=0.0)
    gamma: float = _f(4.0, "barrier gain of a UAV pair, 1/s: the closing speed allowed at distance "
                      "D is gamma (D^2 - d_min^2) / (4 D)", positive=True)
    gamma_obstacle: float = _f(4.0, "barrier gain of an obstacle, 1/s: the approach speed allowed "
                               "at clearance c is gamma_obstacle (c - d_safe_m)", positive=True)
    sensor_range_m: float = _f(10.0, "range at which a UAV senses the other UAVs, m", positive=True)


@dataclass
class MetricsConfig:
    """Thresholds of the metrics (docs/ALGORITHM.md §10): what counts as converged and as
    formation-holding. They change what is reported, not how the swarm flies."""

    converged_m: float = _f(0.5, "every deviation below this until the first avoidance: converged, m",
                            positive=True)
    settle_fallback_s: float = _f(5.0, "settle time of a run that never converges, s", lo=0.0)
    hold_a_eps_m: float = _f(0.01, "|A| above this: a displacement is being flown (not holding), m",
                             lo=0.0)
    hold_margin_s: float = _f(3.0, "holding starts this long after settling and after each "
                              "displacement, s", lo=0.0)


@dataclass
class VerdictConfig:
    """When a run says it failed or was degraded (``metrics.json`` ``verdict``; docs/PROTOCOL.md,
    "A run says when it failed"): bounds on what the runtime measured."""

    deadline_miss_max: float = _f(0.01, "a UAV missing more than this fraction of its control "
                                  "deadlines degrades the run", lo=0.0, hi=1.0)
    late_ticks_max: float = _f(0.01, "more than this fraction of the world's ticks late by over a "
                               "step degrades the run", lo=0.0, hi=1.0)
    behind_max_s: float = _f(1.0, "the world falling further behind the wall clock fails the run, s",
                             positive=True)
    rejected_max: int = _f(0, "more messages than this rejected by the world and the agents "
                           "degrades the run", lo=0)
    stall_s: float = _f(5.0, "a live agent that sends no command for this long is held lost "
                        "(its control loop is dead), s", positive=True)


@dataclass
class ResilienceConfig:
    """Re-parenting when a UAV is lost (beyond the paper; docs/ALGORITHM.md §15). The paper
    loses no UAV, so its scenarios fly the same with or without it."""

    reparent: bool = _f(True, "a lost UAV's followers fly by its own leaders (its single leader: "
                        "the lowest id of layer 1 takes over); false: they keep following it")
    rejoin_m: float = _f(0.5, "a restarted UAV leads again once within this of its slot, m "
                         "(the convergence threshold of [metrics])", positive=True)
    rejoin_hold_s: float = _f(1.0, "... for this long without a break, s", lo=0.0)


@dataclass
class ObstacleConfig:
    """One obstacle: a circle, a rotated rectangle or a convex polygon, static or moving at
    a constant velocity or along a piecewise-linear path (polygons and motion are beyond
    the paper: its future work; docs/ALGORITHM.md §7)."""

    shape: str = _f("circle", "circle | rect | polygon", choices=("circle", "rect", "polygon"))
    center: list[float] = _f([0.0, 0.0], "centre, m (a polygon's vertices are relative to it; "
                             "with a path, the path's position at t = 0)")
    radius_m: float = _f(1.0, "circle radius, m", positive=True)
    size: list[float] = _f([1.0, 1.0], "rect width (along its x) and height, m")
    angle_rad: float = _f(0.0, "rect or polygon rotation about the centre, rad")
    vertices: list[Any] = _f([], "polygon corners [[x, y], ...] relative to the centre, m: convex, "
                             f"3 to {MAX_VERTICES}, either orientation (kept counter-clockwise)")
    velocity_mps: list[float] = _f([0.0, 0.0], "constant velocity [vx, vy] from the centre at t = 0, m/s")
    path: list[Any] = _f([], "the centre's piecewise-linear motion [[t_s, x, y], ...], times "
                         f"increasing, 2 to {MAX_PATH_POINTS} points; held before the first "
                         "and after the last")


@dataclass
class Scenario:
    """A scenario file. ``formation`` is a built-in name, 'v:K' or a path relative to the file."""

    name: str = _f("scenario", "scenario name")
    formation: str = _f("v", "formation: built-in name, 'v:K' or path")
    duration_s: float = _f(40.0, "simulated duration, s", positive=True)
    seed: int = _f(1, "random seed", lo=0)
    dt_s: float = _f(0.02, "world and control step, s", positive=True)
    uav_radius_m: float = _f(0.5, "a UAV's body radius, m: two UAVs touch closer than twice it, a UAV "
                             "and an obstacle closer than it (metrics.json contacts)", lo=0.0)
    leader: LeaderConfig = field(default_factory=LeaderConfig)
    init: InitConfig = field(default_factory=InitConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    avoidance: AvoidanceConfig = field(default_factory=AvoidanceConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    verdict: VerdictConfig = field(default_factory=VerdictConfig)
    resilience: ResilienceConfig = field(default_factory=ResilienceConfig)
    obstacle: list[ObstacleConfig] = field(default_factory=list)
    faults: FaultsConfig | None = None  # the [faults] table; None: no fault layer
    source: str = field(default="<built-in>", metadata={"internal": True})
    base_dir: str = field(default=".", metadata={"internal": True})
    _formation: Formation | None = field(default=None, repr=False, compare=False,
                                         metadata={"internal": True})

    @property
    def flight_formation(self) -> Formation:
        """The formation this scenario flies: loaded and validated once (localizable,
        virtual-leader constraints only, the ``[faults]`` ids and layers in it), then held."""
        if self._formation is None:
            base = Path(self.base_dir)
            try:
                f = load_formation(self.formation, base_dir=base)
            except ConfigError as e:
                if e.source == self.formation:
                    raise ConfigError(self.source, "formation", e.message) from None
                raise
            self.use_formation(f)
        assert self._formation is not None
        return self._formation

    def use_formation(self, f: Formation) -> None:
        """Fly ``f`` (already loaded, e.g. from a world's config reply), validated as
        :attr:`flight_formation` validates a loaded one."""
        require_localizable(f)
        if any(c != "virtual" for c in f.constraint):
            bad = f.ids[[c != "virtual" for c in f.constraint].index(True)]
            raise ConfigError(f.source, f"uav[id={bad}].constraint",
                              "'bearing' followers can be checked (swarm check) but not flown")
        if self.faults is not None:
            self.faults.check_ids(f.ids, [int(x) for x in f.layer])
        self._formation = f

    @property
    def d_min_m(self) -> float:
        """The safety filter's closest distance between two UAVs, m (``safety.d_min_m``,
        0: twice ``uav_radius_m``)."""
        return self.safety.d_min_m or 2.0 * self.uav_radius_m

    def with_maintenance(self, on: bool) -> Scenario:
        """This scenario with formation maintenance (Section 4.3) on or off."""
        if self.avoidance.maintenance == on:
            return self
        return dataclasses.replace(self, avoidance=dataclasses.replace(self.avoidance, maintenance=on))

    def to_toml_dict(self) -> dict[str, Any]:
        """The resolved scenario as a TOML table (every default filled in): what
        ``config.toml`` holds and what the world sends its agents."""
        d: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.metadata.get("internal") or f.name == "faults":
                continue
            d[f.name] = _plain(getattr(self, f.name))
        if self.faults is not None:
            d["faults"] = self.faults.to_table()
        return d


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return dataclasses.asdict(v)
    return [_plain(x) for x in v] if isinstance(v, list) else v


SECTIONS = {"leader": LeaderConfig, "init": InitConfig, "control": ControlConfig,
            "avoidance": AvoidanceConfig, "metrics": MetricsConfig, "verdict": VerdictConfig,
            "safety": SafetyConfig,
            "resilience": ResilienceConfig}


def _check_value(src: str, key: str, f: dataclasses.Field[Any], typ: Any, v: Any) -> Any:
    meta = f.metadata
    if typ is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(src, key, f"must be a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise ConfigError(src, key, f"must be finite, got {v!r}")
    elif typ is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(src, key, f"must be an integer, got {v!r}")
    elif typ is bool:
        if not isinstance(v, bool):
            raise ConfigError(src, key, f"must be true or false, got {v!r}")
    elif typ is str:
        if not isinstance(v, str):
            raise ConfigError(src, key, f"must be a string, got {v!r}")
    elif typ == list[float]:
        if (not isinstance(v, list) or len(v) != 2
                or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)):
            raise ConfigError(src, key, f"must be a list of two numbers, got {v!r}")
        if not all(math.isfinite(x) for x in v):
            raise ConfigError(src, key, f"must be finite, got {v!r}")
        v = [float(x) for x in v]
    elif typ == list[list[float]]:
        if not isinstance(v, list) or len(v) < 2:
            raise ConfigError(src, key, "must be a list of at least two [x, y] points")
        v = [_check_value(src, f"{key}[{i}]", f, list[float], p) for i, p in enumerate(v)]
    if meta.get("choices") and v not in meta["choices"]:
        raise ConfigError(src, key, f"must be one of {', '.join(meta['choices'])}, got {v!r}")
    if isinstance(v, int | float) and not isinstance(v, bool):
        if meta.get("positive") and not v > 0:
            raise ConfigError(src, key, f"must be > 0, got {v!r}")
        if meta.get("lo") is not None and v < meta["lo"]:
            raise ConfigError(src, key, f"must be >= {meta['lo']}, got {v!r}")
        if meta.get("hi") is not None and v > meta["hi"]:
            raise ConfigError(src, key, f"must be <= {meta['hi']}, got {v!r}")
    return v


def _build(cls: type, data: Any, src: str, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(src, prefix, "must be a table")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    kwargs: dict[str, Any] = {}
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else k
        if k not in fields:
            raise ConfigError(src, key, f"unknown key (expected one of: {', '.join(fields)})")
        typ = hints[k]
        if k in SECTIONS and cls is Scenario:
            kwargs[k] = _build(SECTIONS[k], v, src, key)
        elif k == "obstacle" and cls is Scenario:
            if not isinstance(v, list):
                raise ConfigError(src, key, "must be an array of tables [[obstacle]]")
            kwargs[k] = [_build(ObstacleConfig, o, src, f"obstacle[{i}]") for i, o in enumerate(v)]
        elif k == "faults" and cls is Scenario:
            kwargs[k] = parse_faults(v, src)
        else:
            kwargs[k] = _check_value(src, key, fields[k], typ, v)
    obj = cls(**kwargs)
    return obj


def _validate(s: Scenario) -> None:
    src = s.source
    c = s.control
    if c.vx_min_mps > c.vx_max_mps:
        raise ConfigError(src, "control.vx_min_mps", "must be <= control.vx_max_mps")
    if s.leader.trajectory == "circle" and s.leader.radius_m == 0:
        raise ConfigError(src, "leader.radius_m", "must be non-zero for a circle")
    if s.leader.speed_mps > c.vx_max_mps:
        raise ConfigError(src, "leader.speed_mps", "exceeds control.vx_max_mps: the leader cannot fly it")
    if s.dt_s > s.duration_s:
        raise ConfigError(src, "dt_s", "must not exceed duration_s")
    if s.safety.d_min_m and s.safety.d_min_m < 2.0 * s.uav_radius_m:
        raise ConfigError(src, "safety.d_min_m", f"is below twice uav_radius_m ({2 * s.uav_radius_m:g} m): "
                          "the bodies would touch")
    for i, o in enumerate(s.obstacle):
        _validate_obstacle(src, f"obstacle[{i}]", o)


def _points(src: str, key: str, v: Any, width: int, what: str) -> list[list[float]]:
    """``v`` as a list of ``width``-number lists (finite), or a ConfigError naming ``key``."""
    if not isinstance(v, list):
        raise ConfigError(src, key, f"must be a list of {what}, got {v!r:.60}")
    out = []
    for j, p in enumerate(v):
        if (not isinstance(p, list) or len(p) != width
                or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in p)):
            raise ConfigError(src, f"{key}[{j}]", f"must be {what[:-1]}, got {p!r:.60}")
        if not all(math.isfinite(x) for x in p):
            raise ConfigError(src, f"{key}[{j}]", f"must be finite, got {p!r:.60}")
        out.append([float(x) for x in p])
    return out


def _validate_obstacle(src: str, key: str, o: ObstacleConfig) -> None:
    """A rect's sides, a polygon's vertices (convex, simple), the motion (a velocity or a
    path, not both); normalises the vertices counter-clockwise and a path's ``center``
    to its position at t = 0."""
    if o.shape == "rect" and not (o.size[0] > 0 and o.size[1] > 0):
        raise ConfigError(src, f"{key}.size", "both sides must be > 0")
    verts = _points(src, f"{key}.vertices", o.vertices, 2, "[x, y] points")
    if o.shape == "polygon":
        why = polygon_problem(verts)
        if why is not None:
            raise ConfigError(src, f"{key}.vertices", why)
        verts = counter_clockwise(verts)
    elif verts:
        raise ConfigError(src, f"{key}.vertices", f"only for shape = \"polygon\" (this is a {o.shape})")
    o.vertices = verts
    why = velocity_problem(o.velocity_mps)
    if why is not None:
        raise ConfigError(src, f"{key}.velocity_mps", why)
    path = _points(src, f"{key}.path", o.path, 3, "[t_s, x, y] points")
    if path:
        why = path_problem(path)
        if why is not None:
            raise ConfigError(src, f"{key}.path", why)
        if o.velocity_mps != [0.0, 0.0]:
            raise ConfigError(src, f"{key}.path", "give velocity_mps or path, not both")
        x, y = path_at(path, 0.0)[:2]
        o.center = [x, y]
    o.path = path


def scenario_from_dict(data: dict[str, Any], source: str = "<dict>", base_dir: str = ".") -> Scenario:
    s = _build(Scenario, data, source, "")
    s.source = source
    s.base_dir = base_dir
    if "avoidance" not in data or "v_shift_mps" not in data.get("avoidance", {}):
        s.avoidance.v_shift_mps = 0.8 * s.control.vy_max_mps  # docs/ALGORITHM.md §7 default
    _validate(s)
    return s


def builtin_scenarios() -> list[str]:
    files = resources.files("swarm") / "data" / "scenarios"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def parse_override(text: str) -> tuple[str, Any]:
    """``section.key=value`` with value parsed as a TOML value (bare words as strings)."""
    if "=" not in text:
        raise ConfigError("--set", text, "expected section.key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError("--set", text, "empty key")
    try:
        val = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        val = raw
    return key, val


def apply_overrides(data: dict[str, Any], overrides: list[tuple[str, Any]]) -> dict[str, Any]:
    """Set dotted keys in a scenario table (a copy), creating sections as needed."""
    out = copy.deepcopy(data)
    for key, val in overrides:
        parts = key.split(".")
        cur = out
        for p in parts[:-1]:
            nxt = cur.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError("--set", key, f"'{p}' is not a table")
            cur = nxt
        cur[parts[-1]] = val
    return out


def load_scenario_data(ref: str) -> tuple[dict[str, Any], str, str]:
    """Raw table, source name and base directory of a built-in scenario name or a path."""
    if ref in builtin_scenarios():
        res = resources.files("swarm") / "data" / "scenarios" / f"{ref}.toml"
        try:
            return tomllib.loads(res.read_text()), f"<built-in {ref}>", "."
        except tomllib.TOMLDecodeError as e:  # pragma: no cover - packaged data
            raise ConfigError(ref, "", f"TOML syntax error: {e}") from None
    path = Path(ref)
    if not path.suffix and not path.exists():
        raise ConfigError(ref, "", f"no such scenario (built-ins: {', '.join(builtin_scenarios())})")
    return read_toml(path), str(path), str(path.parent)


def load_scenario(ref: str, overrides: list[str] | None = None, seed: int | None = None) -> Scenario:
    """A built-in scenario or a scenario file, with ``--set`` overrides and ``--seed``,
    validated with its formation. An invalid value that an override set is blamed on
    that override (``--set control.kp``, ``--seed``), not on the file."""
    data, source, base = load_scenario_data(ref)
    ov = [(f"--set {k}", k, v) for k, v in (parse_override(o) for o in overrides or [])]
    if seed is not None:
        ov.append(("--seed", "seed", seed))
    return scenario_with_overrides(data, source, base, ov)


def scenario_with_overrides(data: dict[str, Any], source: str, base: str,
                            overrides: list[tuple[str, str, Any]]) -> Scenario:
    """:func:`scenario_from_dict` of ``data`` with ``(origin, dotted key, value)`` overrides
    applied, and its formation validated. A :class:`ConfigError` names the override's
    ``origin`` when the offending key is one an override set, or when the table alone is
    valid and only the overrides together make it invalid."""

    def build(d: dict[str, Any]) -> Scenario:
        s = scenario_from_dict(d, source, base)
        s.flight_formation  # noqa: B018 - loads and validates the formation (held)
        return s

    if not overrides:
        return build(data)
    try:
        merged = apply_overrides(data, [(k, v) for _, k, v in overrides])
        return build(merged)
    except ConfigError as e:
        if e.source != source:  # the formation file, or an override that is not a table
            raise
        for origin, key, _ in overrides:
            if e.key == key or e.key.startswith((key + ".", key + "[")) or key.startswith(e.key + "."):
                raise ConfigError(origin, "", e.message) from None
        try:
            build(data)
        except ConfigError:
            raise e from None  # the file itself is invalid
        given = ", ".join(o for o, _, _ in overrides)
        raise ConfigError(source, e.key, f"{e.message} (after {given})") from None
