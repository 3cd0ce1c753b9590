"""``swarm monitor``: the sans-I/O core fed encoded messages in memory, then real
processes over real zenoh (loopback endpoints chosen by the OS, multicast off),
readiness from ``ready`` lines, liveliness tokens, ticks and matching status,
never fixed sleeps."""

from __future__ import annotations

import contextlib
import json
import math
import re
import signal
import subprocess
import sys
import threading
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import psutil
import pyarrow as pa
import pytest
import rerun as rr
import zenoh
from conftest import child_env, free_port, read_line, stop, swarm_cmd, wait_for
from rerun.chunk import RrdReader

from swarm.cli import build_parser
from swarm.core.config import load_scenario
from swarm.core.errors import ConfigError, RuntimeFailure
from swarm.core.messages import CommandReport, RunConfig, StateMsg, TickMsg
from swarm.engines.inproc import run_inprocess
from swarm.monitor.cli import monitor_argv, options_from_args
from swarm.monitor.core import MonitorCore, parse_config
from swarm.monitor.discovery import pick_run
from swarm.output.recording import recording_entities, write_recording
from swarm.output.rerun_log import APP_ID, FAULT_EVENTS, MODE_EVENTS
from swarm.wire import codec
from swarm.wire.transport import Keys, open_session
from world.result import RunResult

RERUN = str(Path(sys.executable).parent / "rerun")  # the viewer/CLI of this rerun-sdk


# ------------------------------------------------------------------ helpers
def chunks(path: Path) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = defaultdict(list)
    for c in RrdReader(path).stream():
        out[c.entity_path].append(c)
    return dict(out)


def user_entities(path: Path) -> set[str]:
    return {e for e in recording_entities(path) if not e.startswith("/__")}


def column(path: Path, entity: str, name: str) -> tuple[np.ndarray, list[Any]]:
    """sim_time (s) and values of one component over an entity's temporal chunks."""
    ts: list[np.ndarray] = []
    vals: list[Any] = []
    for c in chunks(path).get(entity, []):
        rb = c.to_record_batch()
        if c.is_static or name not in rb.schema.names:
            continue
        ts.append(np.asarray(rb.column("sim_time").cast(pa.int64()).to_numpy(
            zero_copy_only=False)) / 1e9)
        vals += rb.column(name).to_pylist()
    if not ts:
        return np.zeros(0), []
    t = np.concatenate(ts)
    order = np.argsort(t, kind="stable")
    return t[order], [vals[k] for k in order]


def run_config(r: RunResult, run: str, engine: str = "lockstep") -> RunConfig:
    s, f = r.scenario, r.formation
    return RunConfig(run, engine, s.to_toml_dict(), s.source, f.to_toml_dict(), tuple(f.ids))


def step_messages(keys: Keys, r: RunResult, k: int) -> list[tuple[str, bytes]]:
    """What the mesh carries for tick k of a finished run: the tick, then each UAV's state
    and command (the agents' order)."""
    rec, f = r.recorder, r.formation
    t = float(rec.t[k])
    out = [(keys.tick, codec.encode(TickMsg(k, t)))]
    for i, u in enumerate(f.ids):
        st = StateMsg(u, k, t, float(rec.x[k, i]), float(rec.y[k, i]), float(rec.psi[k, i]),
                      float(rec.a_m[k, i]), int(rec.mode[k, i]))
        cmd = CommandReport(u, k, t, 0.0, 0.0, 0.0, int(rec.mode[k, i]), float(rec.a_m[k, i]),
                            float(rec.target[k, i, 0]), float(rec.target[k, i, 1]))
        out += [(keys.state(u), codec.encode(st)), (keys.cmd(u), codec.encode(cmd))]
    return out


def invalid_messages(keys: Keys) -> list[tuple[str, bytes, str]]:
    """(key, payload, kind it is counted under) of messages the monitor must drop."""
    good = codec.to_wire(StateMsg(3, 0, 0.0, 1.0, 2.0, 0.0, 0.0, 1))
    nan = dict(good, x_m=math.nan)
    return [
        (keys.state(3), b"\xc1 not msgpack", "state"),
        (keys.state(3), msgpack.packb([1, 2, 3]), "state"),
        (keys.state(3), msgpack.packb(dict(good, v=99)), "state"),
        (keys.state(3), msgpack.packb(dict(good, kind="pose")), "state"),
        (keys.state(3), msgpack.packb(nan), "state"),
        (keys.state(3), msgpack.packb(dict(good, extra=1)), "state"),
        (keys.state(4), msgpack.packb(good), "state"),  # sender 3 on UAV 4's key
        (keys.state(99), msgpack.packb(dict(good, uav=99)), "state"),  # not in the formation
        (keys.cmd(2), b"", "cmd"),
        (keys.tick, msgpack.packb({"v": codec.SCHEMA_VERSION, "kind": "tick", "seq": -1, "t_s": 0.0, "lost": [],
                                   "done": False, "rejoining": []}), "tick"),
        (keys.tick, msgpack.packb({"v": codec.SCHEMA_VERSION, "kind": "tick", "seq": 1, "t_s": 0.0, "lost": [],
                                   "done": 1, "rejoining": []}), "tick"),
        (keys.report(2), b"\x00" * 10, "report"),
        (f"{keys.prefix}/uav/2/junk", b"x", "unknown"),
        (f"{keys.prefix}/world/nothing", b"x", "unknown"),
        (f"{keys.prefix}/uav/02/state", msgpack.packb(dict(good, uav=2)), "state"),
    ]


@pytest.fixture(scope="module")
def short_run() -> RunResult:
    return run_inprocess(load_scenario("hex-straight", ["duration_s=4"]))


def new_stream(path: Path, run: str) -> rr.RecordingStream:
    rec = rr.RecordingStream(APP_ID, recording_id=run)
    rec.save(path)
    return rec


# ------------------------------------------------------------------ the core, in memory
def test_core_logs_the_recording_entities_and_values(tmp_path: Path,
                                                     short_run: RunResult) -> None:
    r = short_run
    keys = Keys("mem")
    path = tmp_path / "live.rrd"
    rec = new_stream(path, "mem")
    core = MonitorCore(keys, parse_config(run_config(r, "mem")), rec)
    K = r.recorder.n_ticks
    for k in range(K):
        for key, payload in step_messages(keys, r, k):
            core.on_data(key, payload)
    core.on_data(keys.tick, codec.encode(TickMsg(K, K * r.scenario.dt_s, (), True)))
    assert core.done and core.settled()
    core.flush_pending()
    rec.flush()
    rec.disconnect()
    saved = write_recording(tmp_path / "recording.rrd", r, recording_id="mem")
    assert user_entities(path) == user_entities(saved)
    s = core.summary()
    assert s["states_logged"] == K * r.formation.n and s["formations_logged"] == K
    assert not any(s["rejected"].values())
    f, data = r.formation, r.recorder
    for uid in (1, 3, 6):
        i = f.index(uid)
        t, dev = column(path, f"/metrics/deviation/uav{uid}", "Scalars:scalars")
        np.testing.assert_allclose(t, data.t, atol=1e-9)
        np.testing.assert_allclose([v[0] for v in dev], data.deviation[:, i], atol=1e-9)
        _, trk = column(path, f"/metrics/tracking_error/uav{uid}", "Scalars:scalars")
        np.testing.assert_allclose([v[0] for v in trk], data.tracking_error[:, i], atol=1e-9)
        _, pos = column(path, f"/world/uav/{uid}", "Points2D:positions")
        np.testing.assert_allclose(np.array([p[0] for p in pos if p]),
                                   np.stack([data.x[:, i], data.y[:, i]], axis=-1), atol=1e-9)
    # the mode-switch events are the saved recording's
    _, live_ev = column(path, MODE_EVENTS, "TextLog:text")
    _, saved_ev = column(saved, MODE_EVENTS, "TextLog:text")
    assert sorted(live_ev) == sorted(saved_ev)


def test_core_rate_limit_keeps_mode_switches_and_the_end(tmp_path: Path,
                                                         short_run: RunResult) -> None:
    r = short_run
    keys = Keys("rate")
    path = tmp_path / "live.rrd"
    rec = new_stream(path, "rate")
    core = MonitorCore(keys, parse_config(run_config(r, "rate")), rec, rate_hz=10.0)
    K = r.recorder.n_ticks
    for k in range(K):
        for key, payload in step_messages(keys, r, k):
            core.on_data(key, payload)
    core.on_data(keys.tick, codec.encode(TickMsg(K, K * r.scenario.dt_s, (), True)))
    assert core.settled()  # the newest skipped state counts
    core.flush_pending()
    rec.flush()
    rec.disconnect()
    f, data = r.formation, r.recorder
    t, _ = column(path, "/world/uav/3", "Points2D:positions")
    assert K // 6 <= t.size <= K // 4  # about every 5th step at dt 0.02 s
    assert t[-1] == pytest.approx(data.t[-1])  # the last step is logged at the end
    assert np.all(np.diff(t) > 0)
    # every mode switch of every UAV is logged at its own time
    _, live_ev = column(path, MODE_EVENTS, "TextLog:text")
    saved = write_recording(tmp_path / "recording.rrd", r, recording_id="rate")
    _, saved_ev = column(saved, MODE_EVENTS, "TextLog:text")
    assert sorted(live_ev) == sorted(saved_ev)
    mode = data.mode[:, f.index(3)]
    switch_t = data.t[np.flatnonzero(mode[1:] != mode[:-1]) + 1]
    assert set(np.round(switch_t, 6)) <= set(np.round(t, 6))
    # the formation is drawn from the states of one instant: deviations are the recorder's
    for uid in (2, 6, 7):
        td, dev = column(path, f"/metrics/deviation/uav{uid}", "Scalars:scalars")
        assert K // 6 <= td.size <= K // 4
        ks = np.searchsorted(data.t, td - 1e-9)
        np.testing.assert_allclose(data.t[ks], td, atol=1e-9)
        np.testing.assert_allclose([v[0] for v in dev], data.deviation[ks, f.index(uid)],
                                   atol=1e-9)


def test_core_drops_and_counts_invalid_messages(tmp_path: Path, short_run: RunResult) -> None:
    r = short_run
    keys = Keys("bad")
    rec = new_stream(tmp_path / "live.rrd", "bad")
    core = MonitorCore(keys, parse_config(run_config(r, "bad")), rec)
    bad = invalid_messages(keys)
    for key, payload, _ in bad:
        core.on_data(key, payload)  # never raises
    for key, payload in step_messages(keys, r, 0):
        core.on_data(key, payload)
    want: dict[str, int] = defaultdict(int)
    for _, _, kind in bad:
        want[kind] += 1
    s = core.summary()
    assert {k: v for k, v in s["rejected"].items() if v} == dict(want)
    assert s["states_logged"] == r.formation.n  # the valid step still went through
    assert s["received"]["state"] == r.formation.n and s["received"]["tick"] == 1
    rec.disconnect()


def test_core_lost_uav_world_gone_and_done(tmp_path: Path, short_run: RunResult) -> None:
    r = short_run
    keys = Keys("lost")
    path = tmp_path / "live.rrd"
    rec = new_stream(path, "lost")
    core = MonitorCore(keys, parse_config(run_config(r, "lost")), rec)
    core.on_alive(keys.alive_world, True)
    for u in r.formation.ids:
        core.on_alive(keys.alive_uav(u), True)
    for k in range(10):
        for key, payload in step_messages(keys, r, k):
            core.on_data(key, payload)
    # a token going away is only a hint: the world decides, in its next tick
    core.on_alive(keys.alive_uav(4), False)
    assert core.lost == {}
    core.on_data(keys.tick, codec.encode(TickMsg(10, 0.2, (4,))))
    assert core.lost == {4: 0.2}
    # re-parenting: 4's followers are drawn (and their message ages taken) by 4's leaders
    followers_of_4 = [u for u in r.formation.ids if 4 in r.formation.leaders[r.formation.index(u)]]
    assert followers_of_4 and all(4 not in core.leaders[u] for u in followers_of_4)
    # a state of a lost UAV is ignored; the formation goes on without it
    before = core.summary()["formations_logged"]
    for key, payload in step_messages(keys, r, 10)[1:]:
        core.on_data(key, payload)
    assert core.summary()["formations_logged"] == before + 1
    assert core.summary()["states_logged"] == 10 * 7 + 6
    assert not core.ended
    core.on_data(keys.tick, codec.encode(TickMsg(11, 0.22, (4,), True)))
    assert core.done and core.ended
    core.on_alive(keys.alive_uav(5), False)  # leaving after the end: not lost
    core.on_alive(keys.alive_world, False)
    assert core.world_gone and set(core.lost) == {4}
    rec.flush()
    rec.disconnect()
    t, text = column(path, FAULT_EVENTS, "TextLog:text")
    assert text == [["uav 4 lost"]] and t[0] == pytest.approx(0.2)
    _, labels = column(path, "/world/uav/4", "Points2D:labels")
    assert labels[-1] == ["4 lost"]
    _, links = column(path, "/world/links", "LineStrips2D:labels")
    assert any(lb.startswith("4 -> ") for lb in links[0])
    assert not any(lb.startswith("4 -> ") for lb in links[-1])


def test_world_gone_ends_the_core(tmp_path: Path, short_run: RunResult) -> None:
    keys = Keys("gone")
    rec = new_stream(tmp_path / "live.rrd", "gone")
    core = MonitorCore(keys, parse_config(run_config(short_run, "gone")), rec)
    core.on_alive(keys.alive_world, True)
    assert not core.ended
    core.on_alive(keys.alive_world, False)
    assert core.ended and core.world_gone and not core.done
    rec.disconnect()


def test_parse_config_rejects_a_bad_reply(short_run: RunResult) -> None:
    from swarm.core.errors import DecodeError

    cfg = run_config(short_run, "x")
    with pytest.raises(DecodeError, match="ids"):
        parse_config(RunConfig("x", "lockstep", cfg.scenario, cfg.source, cfg.formation, (1, 2)))
    with pytest.raises(DecodeError, match="engine"):
        parse_config(RunConfig("x", "warp", cfg.scenario, cfg.source, cfg.formation, cfg.ids))
    with pytest.raises(DecodeError):
        parse_config(RunConfig("x", "lockstep", {"nonsense": 1}, "s", cfg.formation, cfg.ids))


def test_pick_run() -> None:
    assert pick_run({}, "ep") is None
    assert pick_run({"a": {"uav 1"}}, "ep") is None  # agents without a world
    assert pick_run({"a": {"world", "uav 1"}, "b": {"uav 2"}}, "ep") == "a"
    with pytest.raises(RuntimeFailure, match="several runs on ep: a, b; choose one with --run"):
        pick_run({"b": {"world"}, "a": {"world"}}, "ep")


def test_monitor_argv_and_options(monkeypatch: pytest.MonkeyPatch) -> None:
    assert monitor_argv("tcp/127.0.0.1:1", "r1", "serve") == [
        "monitor", "--connect", "tcp/127.0.0.1:1", "--run", "r1", "--serve"]
    assert monitor_argv("tcp/127.0.0.1:1", "r1", "save", "a.rrd")[-2:] == ["--save", "a.rrd"]
    assert monitor_argv("tcp/127.0.0.1:1", "r1", "spawn", "a.rrd")[-3:] == [
        "--spawn", "--save", "a.rrd"]
    with pytest.raises(ConfigError):
        monitor_argv("tcp/127.0.0.1:1", "r1", "save")
    with pytest.raises(ConfigError):
        monitor_argv("tcp/127.0.0.1:1", "r1", "show")
    ap = build_parser()

    def opts(*a: str) -> Any:
        return options_from_args(ap.parse_args(["monitor", *a]))

    o = opts("--save", "x.rrd", "-e", "tcp/127.0.0.1:9")
    assert o.sinks.save == Path("x.rrd") and not o.sinks.spawn and not o.sinks.serve
    assert o.connect == ["tcp/127.0.0.1:9"] and o.run is None
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    o = opts()
    assert o.sinks.serve and not o.sinks.spawn  # no display: serve instead of spawning
    with pytest.raises(ConfigError, match="no display"):
        opts("--spawn")
    with pytest.raises(SystemExit):
        ap.parse_args(["monitor", "--spawn", "--serve"])
    with pytest.raises(ConfigError):
        opts("--save", "x.rrd", "--web-port", "0")
    with pytest.raises(ConfigError):
        opts("--serve", "--rate-hz", "-1")


# ------------------------------------------------------------------ real processes
@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[bytes]]]:
    """Every process a test starts: stopped at the end whatever happened."""
    made: list[subprocess.Popen[bytes]] = []
    yield made
    for p in made:
        stop(p)


def spawn(procs: list[subprocess.Popen[bytes]], log: Path, *args: str,
          stdout: int | None = None) -> subprocess.Popen[bytes]:
    fh = open(log, "ab")
    try:
        p = subprocess.Popen(swarm_cmd(*args), stdin=subprocess.DEVNULL,
                             stdout=stdout if stdout is not None else fh, stderr=fh,
                             env=child_env())
    finally:
        fh.close()
    procs.append(p)
    return p


SCEN = ("hex-straight", "--set", "duration_s=10")
IDS = (1, 2, 3, 4, 5, 6, 7)


def start_world(procs: list[subprocess.Popen[bytes]], tmp: Path, endpoint: str, run: str,
                out: Path, *extra: str) -> subprocess.Popen[bytes]:
    return spawn(procs, tmp / f"world-{run}.log", "world", *SCEN, "--connect", endpoint,
                 "--run", run, "--engine", "lockstep", "--out", str(out), "--no-figures",
                 *extra)


def start_agents(procs: list[subprocess.Popen[bytes]], tmp: Path, endpoint: str,
                 run: str) -> list[subprocess.Popen[bytes]]:
    return [spawn(procs, tmp / f"agent-{run}-{u}.log", "agent", "--id", str(u), "--connect",
                  endpoint, "--run", run) for u in IDS]


def start_monitor(procs: list[subprocess.Popen[bytes]], tmp: Path, name: str,
                  *args: str) -> subprocess.Popen[bytes]:
    return spawn(procs, tmp / f"{name}.log", "monitor", *args, stdout=subprocess.PIPE)


def ready(p: subprocess.Popen[bytes], log: Path, timeout_s: float = 40.0) -> list[str]:
    line = read_line(p, timeout_s).split()
    assert line and line[0] == "ready", (line, log.read_text())
    return line


def summary(p: subprocess.Popen[bytes], timeout_s: float = 40.0) -> dict[str, Any]:
    out, _ = p.communicate(timeout=timeout_s)
    lines = [ln for ln in out.decode().splitlines() if ln.startswith("summary ")]
    assert lines, out
    return json.loads(lines[-1][len("summary "):])  # type: ignore[no-any-return]


def finish_run(world: subprocess.Popen[bytes], agents: list[subprocess.Popen[bytes]],
               log: Path) -> None:
    assert world.wait(90) == 0, log.read_text()[-3000:]
    for a in agents:
        assert a.wait(30) == 0


def comparable_metrics(out: Path) -> dict[str, Any]:
    m = json.loads((out / "metrics.json").read_text())
    m.pop("runtime")  # wall-clock measurements
    return m  # type: ignore[no-any-return]


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_monitor_records_every_state_of_a_composed_batched_lockstep_run(no_orphans: None, tmp_path: Path,
                                                                        router: str, procs: Any) -> None:
    """Agents in processes (1-3), (4-6), (7) on the batched wire: the states no other
    process listens to travel in each process's ``states`` batch, the others on their own
    keys; a monitor attached before the agents still logs every state of every step, once,
    and the run's metrics are those of one process per UAV."""
    groups = ((1, 2, 3), (4, 5, 6), (7,))
    out = tmp_path / "run"
    world = start_world(procs, tmp_path, router, "mon3", out, "--wire", "batched", "--groups",
                        ";".join(",".join(str(u) for u in g) for g in groups))
    mon = start_monitor(procs, tmp_path, "monitor", "--connect", router, "--save",
                        str(tmp_path / "live.rrd"), "--rate-hz", "0", "--run", "mon3")
    ready(mon, tmp_path / "monitor.log")
    agents = [spawn(procs, tmp_path / f"agents-{g[0]}.log", "agent", "--id", ",".join(str(u) for u in g),
                    "--connect", router, "--run", "mon3") for g in groups]
    finish_run(world, agents, tmp_path / "world-mon3.log")
    s = summary(mon)
    assert mon.returncode == 0 and s["reason"] == "done" and s["lost"] == []
    assert s["states_logged"] == 500 * len(IDS) and not any(s["rejected"].values())
    # 1-3 and 4-6 each batched the states of theirs that no other process follows
    assert s["received"]["states"] == 2 * 500 and s["received"]["state"] < 500 * len(IDS)
    t, _ = column(tmp_path / "live.rrd", "/metrics/deviation/uav5", "Scalars:scalars")
    assert t.size == 500


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_monitor_records_a_lockstep_run(no_orphans: None, tmp_path: Path, router: str,
                                        procs: Any) -> None:
    """Attached before the agents start, without --run: it finds the run, records every
    step with the entities of the run's own recording.rrd, and ends by itself."""
    out = tmp_path / "run"
    world = start_world(procs, tmp_path, router, "mon1", out)
    mon = start_monitor(procs, tmp_path, "monitor", "--connect", router, "--save",
                        str(tmp_path / "live.rrd"), "--rate-hz", "0")
    line = ready(mon, tmp_path / "monitor.log")
    assert line[1:] == ["mon1", str(tmp_path / "live.rrd")]
    agents = start_agents(procs, tmp_path, router, "mon1")
    finish_run(world, agents, tmp_path / "world-mon1.log")
    s = summary(mon)
    assert mon.returncode == 0
    assert s["reason"] == "done" and s["done"] and s["lost"] == []
    assert s["states_logged"] == 500 * len(IDS) and s["formations_logged"] == 500
    assert not any(s["rejected"].values())
    live = tmp_path / "live.rrd"
    [store] = RrdReader(live).recordings()
    assert store.application_id == APP_ID and store.recording_id == "mon1"
    ents = user_entities(live)
    assert ents == user_entities(out / "recording.rrd")
    uavs = sorted(int(m.group(1)) for e in ents if (m := re.fullmatch(r"/world/uav/(\d+)", e)))
    assert uavs == list(IDS)
    ts = np.loadtxt(out / "timeseries.csv", delimiter=",", skiprows=1)
    for uid in IDS:
        t, dev = column(live, f"/metrics/deviation/uav{uid}", "Scalars:scalars")
        assert t[0] == 0.0 and t[-1] == pytest.approx(9.98) and t.size == 500
        rows = ts[ts[:, 1] == uid]
        np.testing.assert_allclose([v[0] for v in dev], rows[:, 8], atol=1e-9)
        _, pos = column(live, f"/world/uav/{uid}", "Points2D:positions")
        np.testing.assert_allclose(np.array([p[0] for p in pos if p]), rows[:, 2:4], atol=1e-9)
    m = json.loads((out / "metrics.json").read_text())
    assert not any(m["rejected_messages"].values())  # the monitor sent the world nothing


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_killing_monitors_mid_run_does_not_disturb_it(no_orphans: None, tmp_path: Path,
                                                      router: str, procs: Any,
                                                      watch_factory: Any) -> None:
    """One monitor SIGKILLed and one SIGTERMed mid-run: the run completes exactly as the
    same run without a monitor (lockstep is deterministic), and the SIGTERMed monitor's
    .rrd is complete and readable."""
    base = tmp_path / "base"
    world = start_world(procs, tmp_path, router, "base", base, "--no-record")
    finish_run(world, start_agents(procs, tmp_path, router, "base"),
               tmp_path / "world-base.log")

    out = tmp_path / "run"
    w = watch_factory(router, "mon2")
    world = start_world(procs, tmp_path, router, "mon2", out, "--no-record")
    w.wait_alive(Keys("mon2").alive_world)
    killed = start_monitor(procs, tmp_path, "killed", "--connect", router, "--run", "mon2",
                           "--save", str(tmp_path / "killed.rrd"))
    termed = start_monitor(procs, tmp_path, "termed", "--connect", router, "--run", "mon2",
                           "--save", str(tmp_path / "termed.rrd"))
    ready(killed, tmp_path / "killed.log")
    ready(termed, tmp_path / "termed.log")
    agents = start_agents(procs, tmp_path, router, "mon2")
    w.wait_tick(100)
    killed.send_signal(signal.SIGKILL)
    w.wait_tick(250)
    termed.send_signal(signal.SIGTERM)
    s = summary(termed, 20.0)
    assert termed.returncode == 0 and s["reason"] == "signal 15" and not s["done"]  # mid-run
    finish_run(world, agents, tmp_path / "world-mon2.log")
    assert killed.wait(10) == -signal.SIGKILL

    assert comparable_metrics(out) == comparable_metrics(base)
    assert (out / "timeseries.csv").read_bytes() == (base / "timeseries.csv").read_bytes()
    t, _ = column(tmp_path / "termed.rrd", "/world/uav/6", "Points2D:positions")
    assert t.size > 5 and 0.0 < t[-1] < 10.0
    res = subprocess.run([RERUN, "rrd", "verify", str(tmp_path / "termed.rrd")],
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_inprocess_and_lockstep_recordings_hold_the_same_entities(no_orphans: None,
                                                                  tmp_path: Path) -> None:
    outs = {}
    for engine in ("inproc", "lockstep"):
        outs[engine] = tmp_path / engine
        res = subprocess.run(swarm_cmd("run", "hex-straight", "--set", "duration_s=4",
                                       "--engine", engine, "--out", str(outs[engine]),
                                       "--no-figures", "--quiet"),
                             env=child_env(), capture_output=True, text=True, timeout=50)
        assert res.returncode == 0, res.stderr
    a = user_entities(outs["inproc"] / "recording.rrd")
    b = user_entities(outs["lockstep"] / "recording.rrd")
    assert a == b
    assert sorted(e for e in a if re.fullmatch(r"/world/uav/\d+", e)) == [
        f"/world/uav/{u}" for u in IDS]


# ------------------------------------------------------------------ a fake world
class FakeWorld:
    """The world's side of the protocol played by the test: its liveliness token, the
    config queryable (answered from a thread, never inside zenoh's callback) and
    publications of whatever the test wants."""

    def __init__(self, endpoint: str, r: RunResult, run: str) -> None:
        self.keys = Keys(run)
        self.session = open_session(connect=[endpoint])
        self.cfg = codec.encode(run_config(r, run))
        self.queryable = self.session.declare_queryable(self.keys.config)
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()
        self.token = self.session.liveliness().declare_token(self.keys.alive_world)
        # remote destinations only: its matching status then means another session's
        # subscriber (the monitor's), not this session's own ``foreign`` one below, which
        # matched at once, so that the wait for the monitor waited on nothing (a CI flake
        # lost one to 30 of the first ticks)
        self.pub = self.session.declare_publisher(
            self.keys.tick, congestion_control=zenoh.CongestionControl.BLOCK,
            allowed_destination=zenoh.Locality.REMOTE)
        # everything under the run's keys that does not come from this session
        self.foreign: list[str] = []
        self.sub = self.session.declare_subscriber(
            self.keys.all, lambda s: self.foreign.append(str(s.key_expr)),
            allowed_origin=zenoh.Locality.REMOTE)

    def _serve(self) -> None:
        while True:
            try:
                q = self.queryable.handler.recv()
            except Exception:
                return
            try:
                q.reply(self.keys.config, self.cfg)
            finally:
                q.drop()

    def wait_subscriber(self, timeout_s: float = 20.0) -> None:
        """Until a subscriber to the run's ticks (the monitor) is known to the router."""
        wait_for(lambda: self.pub.matching_status.matching, timeout_s, "a tick subscriber")

    def put(self, key: str, payload: bytes) -> None:
        if key == self.keys.tick:  # the publisher whose match wait_subscriber saw
            self.pub.put(payload)
        else:
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def alive_tokens(self) -> list[str]:
        return sorted({str(r.ok.key_expr) for r in
                      self.session.liveliness().get(f"{self.keys.prefix}/**", timeout=2.0)
                      if r.ok is not None})

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()
        self.token.undeclare()
        self.queryable.undeclare()
        self.session.close()


@pytest.fixture
def fake_world(router: str, short_run: RunResult) -> Iterator[Any]:
    made: list[FakeWorld] = []

    def make(run: str) -> FakeWorld:
        made.append(FakeWorld(router, short_run, run))
        return made[-1]

    yield make
    for w in made:
        w.close()


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_monitor_drops_invalid_messages_and_only_listens(no_orphans: None, tmp_path: Path,
                                                         router: str, fake_world: Any,
                                                         short_run: RunResult,
                                                         procs: Any) -> None:
    w = fake_world("fake")
    mon = start_monitor(procs, tmp_path, "monitor", "--connect", router, "--run", "fake",
                        "--save", str(tmp_path / "live.rrd"), "--rate-hz", "0")
    ready(mon, tmp_path / "monitor.log")
    w.wait_subscriber()
    assert w.alive_tokens() == [w.keys.alive_world]  # the monitor holds no token
    bad = invalid_messages(w.keys)
    K = 40
    for k in range(K):
        for key, payload in step_messages(w.keys, short_run, k):
            w.put(key, payload)
        if k < len(bad):
            w.put(bad[k][0], bad[k][1])
    w.put(w.keys.tick, codec.encode(TickMsg(K, K * 0.02, (), True)))
    s = summary(mon)
    assert mon.returncode == 0 and s["reason"] == "done"
    want: dict[str, int] = defaultdict(int)
    for _, _, kind in bad:
        want[kind] += 1
    # every good tick arrived, so did the bad
    assert s["received"].get("tick") == K + 1, (s, (tmp_path / "monitor.log").read_text()[-3000:])
    assert {k: v for k, v in s["rejected"].items() if v} == dict(want)
    assert s["states_logged"] == K * 7
    assert w.foreign == []  # nothing was published on the run's keys but by the test
    t, _ = column(tmp_path / "live.rrd", "/metrics/deviation/uav5", "Scalars:scalars")
    assert t.size == K


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_monitor_serves_a_viewer(no_orphans: None, tmp_path: Path, router: str, fake_world: Any,
                                 short_run: RunResult, procs: Any) -> None:
    """--serve prints the URL; a viewer process (``rerun URL --save``) gets the stream."""
    w = fake_world("served")
    mon = start_monitor(procs, tmp_path, "monitor", "--connect", router, "--serve",
                        "--grpc-port", "0", "--bind", "127.0.0.1", "--rate-hz", "0")
    line = ready(mon, tmp_path / "monitor.log")
    assert line[1] == "served"
    assert re.fullmatch(r"rerun\+http://127\.0\.0\.1:\d+/proxy", line[2])
    got = tmp_path / "viewer.rrd"
    port = int(line[2].rsplit(":", 1)[1].split("/")[0])
    viewer = subprocess.Popen([RERUN, line[2], "--port", str(free_port()), "--save", str(got)],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                              stderr=open(tmp_path / "viewer.log", "wb"), env=child_env())
    procs.append(viewer)  # type: ignore[arg-type]

    def viewer_connected() -> bool:  # the rerun script runs the viewer binary as a child
        top = psutil.Process(viewer.pid)
        for p in [top, *top.children(recursive=True)]:
            with contextlib.suppress(psutil.NoSuchProcess):
                if any(c.raddr and c.raddr.port == port and c.status == psutil.CONN_ESTABLISHED
                       for c in p.net_connections(kind="tcp")):
                    return True
        return False

    wait_for(viewer_connected, 30, "the viewer's connection to the monitor")
    w.wait_subscriber()
    for k in range(20):
        for key, payload in step_messages(w.keys, short_run, k):
            w.put(key, payload)
    w.put(w.keys.tick, codec.encode(TickMsg(20, 0.4, (), True)))
    s = summary(mon)
    assert mon.returncode == 0 and s["states_logged"] == 20 * 7
    assert viewer.wait(30) == 0, (tmp_path / "viewer.log").read_text()
    t, _ = column(got, "/world/uav/2", "Points2D:positions")
    assert t.size == 20


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_discovery_errors_and_sigint_while_waiting(no_orphans: None, tmp_path: Path, router: str,
                                                    fake_world: Any, procs: Any) -> None:
    def monitor(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(swarm_cmd("monitor", "--connect", router, "--save",
                                        str(tmp_path / "x.rrd"), *args),
                              env=child_env(), capture_output=True, text=True, timeout=30)

    res = monitor("--timeout-s", "1")
    assert res.returncode == 1
    assert f"no run found on {router} within 1 s" in res.stderr
    fake_world("run-a")
    fake_world("run-b")
    res = monitor()
    assert res.returncode == 1
    assert f"several runs on {router}: run-a, run-b; choose one with --run" in res.stderr
    res = monitor("--run", "bad/id")
    assert res.returncode == 2 and "run id" in res.stderr
    # waiting for a world that is not there: Ctrl-C (SIGINT) ends it at once, cleanly
    mon = start_monitor(procs, tmp_path, "waiting", "--connect", router, "--run", "later",
                        "--save", str(tmp_path / "w.rrd"))
    wait_for(lambda: "waiting for the world" in (tmp_path / "waiting.log").read_text(), 30,
             "the monitor waiting")
    mon.send_signal(signal.SIGINT)
    s = summary(mon, 15)
    assert mon.returncode == 0 and s["reason"] == "signal 2"
