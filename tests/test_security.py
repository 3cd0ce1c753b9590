"""A secured mesh: key sets, the access control list as a real router enforces it, the
launcher's own protection, and every bad key input (one line, exit 2, nothing left
running). docs/PROTOCOL.md, "Roles and access control"."""

from __future__ import annotations

import asyncio
import json
import os
import stat
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import child_env, start_router, stop, swarm_cmd

from swarm.core.errors import ConfigError
from swarm.wire.keys import acl, load_key, load_keyset, roles
from swarm.wire.transport import Keys, open_session, session_config

RUN = "sec"
K = Keys(RUN)


def one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def swarm(*args: str, timeout: float = 60, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(swarm_cmd(*args), env=child_env(**env), capture_output=True, text=True,
                          timeout=timeout)


# ------------------------------------------------------------------ swarm keys
def test_key_set_files_are_private_and_each_role_loads(v_keys: Path) -> None:
    assert stat.S_IMODE(v_keys.stat().st_mode) == 0o700
    files = sorted(p.name for p in v_keys.iterdir())
    want = {"passwords.txt", "router.json5", "ca.pem", "router-cert.pem", "router-key.pem", "keys.json",
            *(f"{r}.json5" for r in roles([1, 2, 3, 4, 5]))}
    assert set(files) == want
    for p in v_keys.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    ks = load_keyset(v_keys, "--secure")
    assert (ks.formation, ks.ids, ks.run) == ("v", (1, 2, 3, 4, 5), "*")
    pw = {}
    for role in roles(ks.ids):
        zenoh.Config.from_file(str(v_keys / f"{role}.json5"))  # a config zenoh accepts
        k = load_key(v_keys / f"{role}.json5", user=role)
        assert k.user == role and k.ca is not None and k.ca.startswith(b"-----BEGIN CERTIFICATE")
        pw[role] = json.loads((v_keys / f"{role}.json5").read_text())["transport"]["auth"]["usrpwd"]["password"]
    # the routers' own user (several routers connect to each other with it), in router.json5 only
    pw["router"] = json.loads((v_keys / "router.json5").read_text())["transport"]["auth"]["usrpwd"]["password"]
    assert len(set(pw.values())) == len(pw)  # one password per role
    lines = (v_keys / "passwords.txt").read_text().splitlines()
    assert sorted(ln.split(":")[0] for ln in lines) == sorted(pw)
    assert all(pw["router"] not in (v_keys / f"{r}.json5").read_text() for r in roles(ks.ids))


def test_every_session_has_zenohs_shared_memory_off(v_keys: Path) -> None:
    """The router, an insecure client, a secured router and a keyed client: no 16 MiB
    shared-memory pool mapped on the first message over 3 KiB (docs/PROTOCOL.md,
    "Sessions"), so a flood of large payloads does not grow the router."""
    confs = [session_config(mode="router", listen=["tcp/127.0.0.1:0"]),
             session_config(connect=["tcp/127.0.0.1:7447"]),
             session_config(mode="router", listen=["tls/127.0.0.1:0"], secure=v_keys),
             session_config(connect=["tls/127.0.0.1:7447"], key=load_key(v_keys / "uav-2.json5", user="uav-2"))]
    for c in confs:
        assert json.loads(c.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(zenoh.Config().get_json("transport/shared_memory/enabled")) is True  # zenoh's default


def test_keys_refuses_a_directory_holding_a_set(v_keys: Path) -> None:
    p = swarm("keys", str(v_keys), "--formation", "v")
    assert p.returncode == 2 and "already holds a key set" in one_line(p.stderr)


def test_acl_default_deny_and_one_policy_per_role() -> None:
    a = acl([1, 2], run="r")
    assert a["enabled"] and a["default_permission"] == "deny"
    assert {s["id"] for s in a["subjects"]} == {"world", "launcher", "monitor", "uav-1", "uav-2",
                                                "router", "router-cert"}
    # another router: by its password (it connected) or by the set's router certificate (it listens)
    subj = {s["id"]: s for s in a["subjects"]}
    assert subj["router"]["usernames"] == ["router"]
    assert subj["router-cert"]["cert_common_names"] == ["bearing-swarm router"]
    rules = {r["id"]: r for r in a["rules"]}
    assert rules["uav-2-put"]["key_exprs"] == ["swarm/r/uav/2/state", "swarm/r/uav/2/cmd", "swarm/r/uav/2/report",
                                              "swarm/r/group/2/cmds", "swarm/r/group/2/states"]
    assert rules["uav-2-token"]["key_exprs"] == ["swarm/r/alive/uav/2"]
    policy = {p["id"]: p["rules"] for p in a["policies"]}
    assert not any("put" in rules[r]["messages"] and rules[r]["flows"] == ["ingress"] for r in policy["monitor"])


# ------------------------------------------------------------------ the router enforces it
class Sink:
    """A subscriber that records what reaches it, and waits for a given payload."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.got: list[tuple[str, bytes]] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        with self.cond:
            self.got.append((str(s.key_expr), s.payload.to_bytes()))
            self.cond.notify_all()

    def payloads(self) -> list[bytes]:
        with self.cond:
            return [p for _, p in self.got]

    def wait(self, payload: bytes, timeout_s: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: any(p == payload for _, p in self.got), timeout_s)


def until_heard(pub: zenoh.Session, key: str, sink: Sink, tag: bytes, timeout_s: float = 10.0) -> None:
    """Publish ``tag`` on ``key`` until ``sink`` receives it (the route is up)."""
    for _ in range(int(timeout_s / 0.05)):
        pub.put(key, tag)
        with sink.cond:
            if sink.cond.wait_for(lambda: any(p == tag for _, p in sink.got), 0.05):
                return
    pytest.fail(f"{key} never reached the subscriber")


@pytest.fixture
def sessions(secure_router: str, v_keys: Path) -> Any:
    made: dict[str, zenoh.Session] = {}

    def open_as(role: str) -> zenoh.Session:
        made[role] = open_session(connect=[secure_router], key=load_key(v_keys / f"{role}.json5"))
        return made[role]

    yield open_as
    for s in made.values():
        s.close()


@pytest.mark.timeout(60)
def test_router_drops_what_a_role_may_not_put(sessions: Any) -> None:
    world, u1, u2, mon = sessions("world"), sessions("uav-1"), sessions("uav-2"), sessions("monitor")
    sink = Sink(world, f"{K.prefix}/**")
    until_heard(u1, K.state(1), sink, b"u1-ready")
    until_heard(u2, K.state(2), sink, b"u2-ready")
    # forged: another UAV's state, a world key, another's command; then an allowed probe from
    # the same session last: once it arrived, everything before it was dropped, not late
    u2.put(K.state(1), b"forged-state")
    u2.put(K.tick, b"forged-tick")
    u2.put(K.cmd(3), b"forged-cmd")
    u2.put(K.pose(2), b"forged-pose")
    u2.put(K.state(2), b"u2-probe")
    mon.put(K.cmd(3), b"monitor-cmd")
    mon.put(K.state(1), b"monitor-state")
    assert sink.wait(b"u2-probe")
    u1.put(K.state(1), b"u1-probe")  # monitor's puts were sent before: routed by now if ever
    assert sink.wait(b"u1-probe")
    got = sink.payloads()
    for bad in (b"forged-state", b"forged-tick", b"forged-cmd", b"forged-pose", b"monitor-cmd",
                b"monitor-state"):
        assert bad not in got, (bad, got)


@pytest.mark.timeout(60)
def test_router_keeps_each_uav_to_its_own_subscriptions_tokens_and_queries(sessions: Any) -> None:
    world, launcher, u2 = sessions("world"), sessions("launcher"), sessions("uav-2")
    ticks = Sink(u2, K.tick)
    others_pose = Sink(u2, K.pose(1))  # not its own: the router refuses the subscription
    own_pose = Sink(u2, K.pose(2))
    until_heard(world, K.tick, ticks, b"tick")
    until_heard(world, K.pose(2), own_pose, b"pose-2")
    world.put(K.pose(1), b"pose-1")
    world.put(K.pose(2), b"pose-2-probe")
    assert own_pose.wait(b"pose-2-probe")
    assert others_pose.payloads() == []
    # the launcher answers the world only
    q = launcher.declare_queryable(f"{K.prefix}/launcher/**", lambda qu: qu.reply(qu.key_expr, b"ok"))
    try:
        replies: list[bytes] = []
        for _ in range(100):  # until the queryable is routed
            replies = [r.ok.payload.to_bytes() for r in world.get(K.launcher("kill", 3), timeout=1.0) if r.ok]
            if replies:
                break
        assert replies == [b"ok"]
        assert [r for r in u2.get(K.launcher("kill", 3), timeout=1.0) if r.ok] == []
    finally:
        q.undeclare()
    # a UAV declares only its own token
    u2.liveliness().declare_token(K.alive_uav(1))
    own = u2.liveliness().declare_token(K.alive_uav(2))
    seen: list[str] = []
    for _ in range(100):
        seen = [str(r.ok.key_expr) for r in world.liveliness().get(f"{K.prefix}/alive/**", timeout=1.0)
                if r.ok]
        if K.alive_uav(2) in seen:
            break
    assert seen == [K.alive_uav(2)], seen
    own.undeclare()


# ------------------------------------------------------------------ bad key input
@pytest.mark.timeout(60)
def test_no_key_against_a_secured_router(secure_router: str, no_orphans: None) -> None:
    p = swarm("agent", "--id", "2", "--connect", secure_router, "--run", RUN, "--timeout-s", "5")
    line = one_line(p.stderr)
    assert p.returncode == 2 and secure_router in line and "--secure" in line, line


@pytest.mark.timeout(60)
def test_key_against_an_insecure_router(router: str, v_keys: Path, no_orphans: None) -> None:
    p = swarm("agent", "--id", "2", "--connect", router, "--run", RUN, "--key", str(v_keys / "uav-2.json5"),
              "--timeout-s", "5")
    line = one_line(p.stderr)
    assert p.returncode == 2 and "uav-2.json5" in line and "refused" in line, line


def _bad_key(tmp_path: Path, v_keys: Path, case: str) -> Path:
    p = tmp_path / "key.json5"
    if case == "missing":
        return tmp_path / "nope.json5"
    if case == "malformed":
        p.write_text("{ transport: [unclosed")
    elif case == "no-password":
        p.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": "uav-2"}}}}))
    elif case == "other-role":
        return v_keys / "uav-3.json5"
    elif case == "bad-ca":
        d = json.loads((v_keys / "uav-2.json5").read_text())
        d["transport"]["link"]["tls"]["root_ca_certificate_base64"] = "bm90IGEgY2VydA=="
        p.write_text(json.dumps(d))
    elif case == "unreadable":
        p.write_text((v_keys / "uav-2.json5").read_text())
        return tmp_path  # a directory
    return p


@pytest.mark.parametrize("case,expect", [("missing", "no such key file"), ("malformed", "not a zenoh config"),
                                         ("no-password", "no usrpwd user and password"),
                                         ("other-role", "the key of 'uav-3', not of 'uav-2'"),
                                         ("bad-ca", "CA is not a readable certificate"),
                                         ("unreadable", "not a file")])
def test_bad_key_file_one_line(case: str, expect: str, tmp_path: Path, v_keys: Path, no_orphans: None) -> None:
    key = _bad_key(tmp_path, v_keys, case)
    p = swarm("agent", "--id", "2", "--connect", "tcp/127.0.0.1:9", "--run", RUN, "--key", str(key))
    line = one_line(p.stderr)
    assert p.returncode == 2 and expect in line and str(key) in line, line


@pytest.mark.timeout(60)
def test_a_ca_that_does_not_verify_the_router(tmp_path: Path, v_keys: Path, no_orphans: None) -> None:
    other = tmp_path / "other"
    assert swarm("keys", str(other), "--formation", "v").returncode == 0
    proc, ep = start_router(tmp_path, "--secure", str(v_keys), listen="tls/127.0.0.1:0")
    try:
        p = swarm("agent", "--id", "2", "--connect", ep, "--run", RUN, "--key", str(other / "uav-2.json5"))
        line = one_line(p.stderr)
        assert p.returncode == 2 and "does not verify" in line and "other/uav-2.json5" in line, line
        # the right CA over TLS gets as far as waiting for a world
        p = swarm("agent", "--id", "2", "--connect", ep, "--run", RUN, "--key", str(v_keys / "uav-2.json5"),
                  "--timeout-s", "1")
        assert p.returncode == 1 and "no world for run" in p.stderr, p.stderr
    finally:
        stop(proc)


def test_a_key_set_for_another_formation(v_keys: Path, tmp_path: Path, no_orphans: None) -> None:
    p = swarm("world", "hex-straight", "--connect", "tcp/127.0.0.1:9", "--run", RUN,
              "--key", str(v_keys / "world.json5"))
    line = one_line(p.stderr)
    assert p.returncode == 2 and "made for formation v" in line and "hexagon" in line, line


def test_router_secure_dir_that_is_not_a_key_set(tmp_path: Path, no_orphans: None) -> None:
    p = swarm("router", "--listen", "tcp/127.0.0.1:0", "--secure", str(tmp_path))
    line = one_line(p.stderr)
    assert p.returncode == 2 and "not a key set" in line and str(tmp_path) in line, line
    p = swarm("router", "--listen", "tcp/127.0.0.1:0")
    assert p.returncode == 2 and "--secure" in p.stderr and "--insecure" in p.stderr


# ------------------------------------------------------------------ swarm run secures itself
@pytest.mark.timeout(120)
def test_a_run_is_secured_with_keys_it_removes(tmp_path: Path, no_orphans: None) -> None:
    xdg = tmp_path / "xdg"
    xdg.mkdir(mode=0o700)
    out = tmp_path / "run"
    p = swarm("run", "v-straight", "--engine", "lockstep", "--out", str(out), "--set", "duration_s=2",
              "--no-figures", "--no-record", timeout=110, XDG_RUNTIME_DIR=str(xdg))
    assert p.returncode == 0, p.stderr
    assert "secured; monitor: swarm monitor --connect tcp/127.0.0.1:" in p.stderr
    assert f"--key {xdg}/swarm-keys-" in p.stderr and "monitor.json5" in p.stderr
    assert list(xdg.iterdir()) == []  # the run's keys are gone with it
    m = json.loads((out / "metrics.json").read_text())
    assert m["verdict"] == {"status": "ok", "reasons": []}
    router_log = (out / "logs" / "router.log").read_text()
    assert "secured by" in router_log


# ------------------------------------------------------------------ the launcher's process faults
class FakeQuery:
    def __init__(self, key: str) -> None:
        self.key_expr = key
        self.replies: list[bytes] = []
        self.errors: list[bytes] = []

    def reply(self, key: str, payload: bytes) -> None:
        self.replies.append(payload)

    def reply_err(self, payload: bytes) -> None:
        self.errors.append(payload)

    def drop(self) -> None:
        pass


def test_launcher_does_only_the_process_faults_the_scenario_names() -> None:
    from swarm.runtime.launch import Launch

    async def go() -> list[FakeQuery]:
        launch = Launch("r", Path("."))
        launch.plan = [(400, "kill", 4), (600, "restart", 4)]
        launch.slack_ticks = 2
        keys = Keys("r")
        qs = []

        def ask(op: str, uid: int) -> FakeQuery:
            q = FakeQuery(keys.launcher(op, uid))
            launch.on_process_query(q, None)
            qs.append(q)
            return q

        launch.tick_seen = 100
        ask("kill", 4)  # too early
        launch.tick_seen = 399
        ask("kill", 3)  # not a UAV the faults name
        ask("restart", 4)  # not yet
        ask("kill", 4)  # due: done
        ask("kill", 4)  # once only
        launch.on_process_query(FakeQuery("swarm/r/launcher/explode/4"), None)
        await asyncio.sleep(0)
        await asyncio.gather(*launch._tasks)
        assert launch.refused == 5
        assert launch.plan == [(600, "restart", 4)]
        return qs

    qs = asyncio.run(go())
    assert [bool(q.errors) for q in qs] == [True, True, True, False, True]
    assert qs[3].replies == [b"ok"]


def test_keys_dir_env_is_not_needed(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No XDG_RUNTIME_DIR (or an unusable one): the run's keys go to the system temp dir."""
    from swarm.core.config import load_scenario
    from swarm.runtime.launch import run_keys

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "absent"))
    with run_keys(load_scenario("v-straight"), True) as d:
        assert d is not None and d.is_dir() and stat.S_IMODE(d.stat().st_mode) == 0o700
        assert (d / "monitor.json5").is_file()
        assert d.parent == Path(tempfile.gettempdir())
    assert not d.exists()
    with run_keys(load_scenario("v-straight"), False) as none:
        assert none is None


def test_load_key_errors_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such key file"):
        load_key(tmp_path / "x.json5")


def test_key_sets_of_launchers_that_died_are_removed(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A SIGKILLed launcher cannot remove its run's keys: the next run removes them."""
    from swarm.core.config import load_scenario
    from swarm.runtime.launch import run_keys

    dead = tmp_path / "swarm-keys-4194999-abcd"  # above any pid_max: no such process
    live = tmp_path / f"swarm-keys-{os.getpid()}-efgh"  # this process: alive
    for d in (dead, live):
        d.mkdir()
        (d / "uav-1.json5").write_text("{}")
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    with run_keys(load_scenario("v-straight"), True) as d:
        assert d is not None and d.name.startswith(f"swarm-keys-{os.getpid()}-")
        assert not dead.exists() and live.exists()
