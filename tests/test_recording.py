"""recording.rrd: written from a RunResult, read back with rerun-sdk's own reader."""

from __future__ import annotations

import dataclasses
import math
import re
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from swarm.core.config import load_scenario
from swarm.core.formation import Formation, formation_from_dict
from swarm.engines.inproc import run_inprocess
from swarm.output.recording import RECORDING_NAME, recording_id_of, rrd_writer, write_recording
from swarm.output.rerun_log import (
    APP_ID,
    FAULT_EVENTS,
    LINKS,
    MODE_EVENTS,
    LiveLogger,
    Style,
    entity_paths,
    link_class,
    virtual_leader_layout,
    virtual_leaders,
)
from swarm.output.rundir import write_run_dir
from world.result import RunResult

ROW_ID = "rerun.controls.RowId"


def _run() -> RunResult:
    return run_inprocess(load_scenario("hex-straight", overrides=["duration_s=12.0"]))


@pytest.fixture(scope="module")
def result() -> RunResult:
    return _run()


@pytest.fixture(scope="module")
def rrd(result: RunResult, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rec") / RECORDING_NAME
    return write_recording(path, result, recording_id="t1")


def chunks(path: Path) -> dict[str, list]:
    out: dict[str, list] = defaultdict(list)
    for c in RrdReader(path).stream():
        out[c.entity_path].append(c)
    return dict(out)


def user_entities(path: Path) -> set[str]:
    return {e for e in chunks(path) if not e.startswith("/__")}


def seconds(col: pa.ChunkedArray | pa.Array) -> np.ndarray:
    return np.asarray(col.cast(pa.int64()).to_numpy(zero_copy_only=False)) / 1e9


def column(path: Path, entity: str, name: str) -> tuple[np.ndarray, list]:
    """sim_time (s) and values of one component column over an entity's temporal chunks."""
    ts: list[np.ndarray] = []
    vals: list = []
    for c in chunks(path)[entity]:
        rb = c.to_record_batch()
        if c.is_static or name not in rb.schema.names:
            continue
        ts.append(seconds(rb.column("sim_time")))
        vals += rb.column(name).to_pylist()
    t = np.concatenate(ts)
    order = np.argsort(t, kind="stable")
    return t[order], [vals[k] for k in order]


def test_expected_entities(rrd: Path, result: RunResult) -> None:
    ents = user_entities(rrd)
    f = result.formation
    missing = set(entity_paths(f, len(result.obstacles))) - ents
    assert not missing
    for p in ("/world/slots", "/world/targets", "/world/virtual_leaders", "/world/links",
              "/events/mode"):
        assert p in ents
    uavs = sorted(int(m.group(1)) for e in ents if (m := re.fullmatch(r"/world/uav/(\d+)", e)))
    assert uavs == sorted(f.ids)  # exactly one entity per UAV
    assert FAULT_EVENTS not in ents  # no faults in this run


def test_recording_identity_and_blueprint(rrd: Path) -> None:
    r = RrdReader(rrd)
    [store] = r.recordings()
    assert store.application_id == APP_ID
    assert store.recording_id == "t1"
    assert len(r.blueprints()) == 1


def test_deviation_covers_the_run(rrd: Path, result: RunResult) -> None:
    rec = result.recorder
    for i, uid in enumerate(result.formation.ids):
        t, vals = column(rrd, f"/metrics/deviation/uav{uid}", "Scalars:scalars")
        assert t[0] == pytest.approx(rec.t[0], abs=1e-9)
        assert t[-1] == pytest.approx(rec.t[-1], abs=1e-9)
        assert len(t) == rec.n_ticks
        got = np.array([v[0] for v in vals])
        np.testing.assert_allclose(got, rec.deviation[:, i], rtol=1e-12, atol=1e-12)


def test_uav_positions_and_mode_styles(rrd: Path, result: RunResult) -> None:
    rec = result.recorder
    f = result.formation
    i = f.index(3)  # 3 avoids the rectangle in hex-straight
    t, pos = column(rrd, "/world/uav/3", "Points2D:positions")
    xy = np.stack([rec.x[:, i], rec.y[:, i]], 1)
    np.testing.assert_allclose(np.array([p[0] for p in pos]), xy, atol=1e-5)  # float32 on the wire
    t, labels = column(rrd, "/world/uav/3", "Points2D:labels")
    modes = rec.mode[:, i]
    switches = np.concatenate([[0], np.flatnonzero(modes[1:] != modes[:-1]) + 1])
    np.testing.assert_allclose(t, rec.t[switches])
    assert labels[0] == ["3 waiting"]
    if len(switches) > 1:
        assert "avoidance" in {lb[0].split()[1] for lb in labels}
    _, texts = column(rrd, MODE_EVENTS, "TextLog:text")
    assert len(texts) == sum(
        1 + int(np.count_nonzero(rec.mode[1:, k] != rec.mode[:-1, k])) for k in range(f.n))


def test_obstacles_are_static(rrd: Path, result: RunResult) -> None:
    ch = chunks(rrd)
    obs = [e for e in ch if e.startswith("/world/obstacles/")]
    assert len(obs) == len(result.obstacles) == 1
    for e in obs:
        assert all(c.is_static for c in ch[e])
    # an axis-aligned rectangle is a Boxes2D with the scenario's size
    rb = ch[obs[0]][0].to_record_batch()
    assert rb.column("Boxes2D:half_sizes").to_pylist() == [[[8.0, 10.0]]]


def test_links_one_segment_per_leader(rrd: Path, result: RunResult) -> None:
    f = result.formation
    n_links = sum(int(f.n_leaders[i]) for i in range(f.n))
    t, strips = column(rrd, LINKS, "LineStrips2D:strips")
    assert len(t) == result.recorder.n_ticks
    assert {len(s) for s in strips} == {n_links}
    _, colours = column(rrd, LINKS, "LineStrips2D:colors")
    assert len(colours) == 1  # in-process: every message age 0, healthy throughout


def test_same_seed_same_recording(tmp_path: Path, result: RunResult) -> None:
    a = write_recording(tmp_path / "a.rrd", result, recording_id="same")
    b = write_recording(tmp_path / "b.rrd", _run(), recording_id="same")
    ca, cb = chunks(a), chunks(b)
    assert set(ca) == set(cb)
    for e in ca:
        if e.startswith("/__"):
            continue  # recording properties hold the start time
        ra = [c.to_record_batch() for c in ca[e]]
        rb = [c.to_record_batch() for c in cb[e]]
        assert len(ra) == len(rb), e
        for x, y in zip(ra, rb, strict=True):
            keep = [n for n in x.schema.names if n != ROW_ID]
            assert x.select(keep).equals(y.select(keep)), e


def test_rrd_writer_in_a_run_dir(tmp_path: Path, result: RunResult) -> None:
    out = write_run_dir(result, tmp_path / "hex-run", ["test"], figures=False,
                        writers=[rrd_writer()])
    [store] = RrdReader(out / RECORDING_NAME).recordings()
    assert store.recording_id == "hex-run"  # the run directory's name, not its staging name
    assert recording_id_of(Path("/x/.hex-run.partial-123-0a1b2c")) == "hex-run"


def test_lost_agents_and_fault_events(tmp_path: Path, result: RunResult) -> None:
    r = dataclasses.replace(result, extra={
        "lost": [{"uav": 4, "t_s": 6.0}],
        "events": [{"t_s": 5.0, "text": "drop 50 % on uav/1/state"}],
    })
    path = write_recording(tmp_path / RECORDING_NAME, r)
    t, texts = column(path, FAULT_EVENTS, "TextLog:text")
    assert [x[0] for x in texts] == ["drop 50 % on uav/1/state", "uav 4 lost"]
    np.testing.assert_allclose(t, [5.0, 6.0])
    t, labels = column(path, "/world/uav/4", "Points2D:labels")
    assert labels[-1] == ["4 lost"] and t[-1] == pytest.approx(6.0)
    assert all(tt < 6.0 for tt in t[:-1])


def test_live_logger_uses_the_recording_entities(tmp_path: Path, result: RunResult,
                                                 rrd: Path) -> None:
    f, rec = result.formation, result.recorder
    path = tmp_path / "live.rrd"
    stream = rr.RecordingStream(APP_ID, recording_id="live")
    stream.save(path)
    live = LiveLogger(stream, f, result.obstacles)
    for k in range(0, 60, 3):
        for i, uid in enumerate(f.ids):
            live.log_state(uid, float(rec.t[k]), float(rec.x[k, i]), float(rec.y[k, i]),
                           float(rec.psi[k, i]), int(rec.mode[k, i]), float(rec.a_m[k, i]),
                           age_s=0.02 if k else math.inf,
                           target=(float(rec.target[k, i, 0]), float(rec.target[k, i, 1])))
        live.log_formation(float(rec.t[k]))
    live.log_lost(4, 1.1)
    stream.flush()
    stream.disconnect()
    assert user_entities(path) - {FAULT_EVENTS} == user_entities(rrd)
    # deviations logged live equal the recorder's
    t, vals = column(path, "/metrics/deviation/uav3", "Scalars:scalars")
    np.testing.assert_allclose([v[0] for v in vals], rec.deviation[0:60:3, f.index(3)], atol=1e-9)


def test_link_class() -> None:
    st = Style(link_healthy_s=0.1, link_stale_s=0.5)
    got = link_class(np.array([0.0, 0.05, 0.1, 0.2, 0.5, 0.6, np.inf, np.nan]), st)
    assert got.tolist() == [0, 0, 0, 1, 1, 2, 2, 2]


def _two_leader_formation() -> Formation:
    return formation_from_dict({"uav": [
        {"id": 1, "slot": [0.0, 0.0]},
        {"id": 2, "slot": [-10.0, 10.0], "leaders": [1]},
        {"id": 3, "slot": [-10.0, -10.0], "leaders": [1]},
        {"id": 4, "slot": [-20.0, 4.0], "leaders": [2, 3]},
    ]})


def test_virtual_leaders_at_the_nominal_slots() -> None:
    f = _two_leader_formation()
    lay = virtual_leader_layout(f)
    assert lay.names == ("2.lon1", "2.lat", "3.lon1", "3.lat", "4.lon2", "4.lon3", "4.lat")
    # everyone at its slot, heading 0: q_lon = (x_i, y_l), q_lat = (x_B, y_i)
    x, y, psi = f.slots[:, 0], f.slots[:, 1], np.zeros(f.n)
    q = virtual_leaders(f, lay, x, y, psi)
    expect = [(-10, 0), (0, 10), (-10, 0), (0, -10), (-20, 10), (-20, -10), (-10, 4)]
    np.testing.assert_allclose(q, np.array(expect, float), atol=1e-12)
    # the same configuration turned by 90 degrees about the origin, batched over ticks
    turned = np.stack([x, -y]), np.stack([y, x]), np.stack([psi, psi + np.pi / 2])
    q2 = virtual_leaders(f, lay, *turned)
    np.testing.assert_allclose(q2[0], q, atol=1e-12)
    np.testing.assert_allclose(q2[1], np.stack([-q[:, 1], q[:, 0]], 1), atol=1e-12)


def test_virtual_leaders_place_the_target(result: RunResult) -> None:
    """In tracking mode a one-leader follower's target is q_lon + R(psi_l) [0, dy]
    (up to the one tick its leader's state is old)."""
    f, rec = result.formation, result.recorder
    lay = virtual_leader_layout(f)
    q = virtual_leaders(f, lay, rec.x, rec.y, rec.psi)
    for m, (i, lead) in enumerate(zip(lay.follower, lay.leader, strict=True)):
        if lead < 0 or f.n_leaders[i] != 1:
            continue
        ok = rec.mode[:, i] == 1
        ps = rec.psi[:, lead]
        tgt = q[:, m] + f.dy[i] * np.stack([-np.sin(ps), np.cos(ps)], 1)
        err = np.hypot(*(tgt[ok] - rec.target[ok, i]).T)
        assert err.max() < 0.1, f.ids[i]


def test_a_moving_obstacle_is_logged_where_it_is(tmp_path: Path) -> None:
    """crossing: the pentagon's outline at 10 Hz of sim time, moving at 1.5 m/s along +y,
    and its centre's track (static)."""
    r = run_inprocess(load_scenario("crossing", overrides=["duration_s=6.0"]))
    path = write_recording(tmp_path / RECORDING_NAME, r, recording_id="mov")
    t, strips = column(path, "/world/obstacles/0", "LineStrips2D:strips")
    assert len(t) == 60 and t[1] - t[0] == pytest.approx(0.1)
    (d,) = r.obstacles
    for tk, s in zip(t, strips, strict=True):
        ring = np.array(s[0])
        assert len(ring) == 6 and np.allclose(ring[0], ring[-1])  # a closed pentagon
        want = np.array(d["vertices"]) + [d["center"][0], d["center"][1] + 1.5 * tk]
        np.testing.assert_allclose(ring[:-1], want, atol=1e-4)  # float32 on the wire
    ch = chunks(path)
    assert all(c.is_static for c in ch["/world/obstacles/0/track"])


def test_links_follow_the_reparenting(tmp_path: Path) -> None:
    """v-straight with UAV 2 killed at 15 s: from the tick it is re-parented, 4 is drawn
    linked to 2's leader 1 (the flown links, as in metrics.json's reparenting)."""
    r = run_inprocess(load_scenario("v-straight", ["duration_s=16.0",
                                                   "faults.process=[{uav=2, kill_at_s=15.0}]"]))
    [e] = [e for e in r.extra["reparenting"] if e["uav"] == 4]
    path = write_recording(tmp_path / "r.rrd", r, recording_id="rp")
    t, labels = column(path, LINKS, "LineStrips2D:labels")
    assert labels[0] == ["1 -> 2", "1 -> 3", "2 -> 4", "3 -> 5"] and t[0] == 0.0
    assert labels[-1] == ["1 -> 2", "1 -> 3", "1 -> 4", "3 -> 5"]
    assert t[-1] == pytest.approx(e["t_s"])
    ts, strips = column(path, LINKS, "LineStrips2D:strips")
    assert len(ts) == r.recorder.n_ticks  # one row of strips per tick, across the change
    k = int(np.searchsorted(r.recorder.t, e["t_s"] - 1e-9))
    i1, i4 = r.formation.index(1), r.formation.index(4)
    np.testing.assert_allclose(strips[k][2], [[r.recorder.x[k, i1], r.recorder.y[k, i1]],
                                              [r.recorder.x[k, i4], r.recorder.y[k, i4]]])
