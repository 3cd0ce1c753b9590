"""deploy/netns.sh: a swarm across network namespaces ("hosts") of this machine.

Root only (network namespaces); skipped otherwise. The run across three namespaces
(router, world, agents) is secured by default (a key set made for the run, router
``--secure``, each process its own ``--key``); it must equal the in-process engine to
1e-9 m, and nothing may be left behind: no namespace, no process, no key set (the script
makes it with ``mktemp -d`` in ``$TMPDIR``, here a directory of the test's own), neither
after a run nor after a Ctrl-C. ``--insecure`` and ``--tls`` fly too.
Waits are on conditions (a line on stderr, a log line, process exit), never sleeps.
"""

from __future__ import annotations

import csv
import json
import os
import selectors
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
from conftest import ROOT, child_env, stop, swarm_cmd, wait_for
from timeseries_util import assert_same_timeseries

pytestmark = [pytest.mark.slow]

SCRIPT = ROOT / "deploy" / "netns.sh"
SCENARIO = "hex-straight"
IDS = list(range(1, 8))


def router_port(k: int) -> int:
    """The router's port in test k: inside the namespaces any port is free, but a distinct
    one per test (and test process) makes its endpoint a marker of its processes."""
    return 20000 + (os.getpid() % 10000) * 4 + k  # k: 0..3


def _netns_unavailable() -> str | None:
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    if shutil.which("ip") is None:
        return "needs iproute2 ('ip' not found)"
    probe = f"swtprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"'ip netns' is unavailable: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


@pytest.fixture(scope="module")
def netns() -> None:
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)


@pytest.fixture
def prefix(netns: None) -> Iterator[str]:
    """A namespace prefix of this test only; whatever is left is removed (and failed on)."""
    p = f"swt{os.getpid() % 100000}"
    yield p
    left = namespaces(p)
    if left:
        subprocess.run([str(SCRIPT), "--prefix", p, "--clean"], capture_output=True)
    Path(f"/run/lock/swarm-netns-{p}.lock").unlink(missing_ok=True)  # the script's lock
    if left:
        pytest.fail(f"namespaces left behind: {sorted(left)}")


def namespaces(prefix: str) -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {ln.split()[0] for ln in out.splitlines() if ln.startswith(f"{prefix}-")}


def swarm_processes(*markers: str) -> list[str]:
    """`python -m swarm ...` processes (anywhere on the machine) whose command line holds
    one of ``markers`` (the run id, the test's output path)."""
    found = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        cmd = p.info["cmdline"] or []
        line = " ".join(cmd)
        if "swarm" in cmd and any(m in line for m in markers):
            found.append(f"{p.info['pid']} {line}")
    return found


def netns_cmd(prefix: str, port: int, out: Path, run: str, *args: str,
              opts: tuple[str, ...] = ()) -> list[str]:
    return [str(SCRIPT), "--hosts", "3", "--prefix", prefix, "--port", str(port),
            "--python", sys.executable, "--out", str(out), "--run", run, *opts, SCENARIO,
            "--no-figures", "--no-record", *args]


def tmp_env(tmp: Path) -> dict[str, str]:
    """The script's environment with ``$TMPDIR`` (where mktemp makes the key set) ``tmp``."""
    tmp.mkdir(mode=0o700, exist_ok=True)
    return {**os.environ, "TMPDIR": str(tmp)}


def world_key(out: Path) -> Path:
    """The world's ``--key`` file, from the command line in ``run.json``."""
    command = json.loads((out / "run.json").read_text())["command"]
    assert "--key" in command, command
    return Path(command[command.index("--key") + 1])


def read_stderr_until(proc: subprocess.Popen[bytes], needle: str, timeout_s: float) -> str:
    """Stderr of ``proc`` up to and including ``needle`` (read raw: a buffered readline
    could hold the line while select waits for more)."""
    assert proc.stderr is not None
    fd = proc.stderr.fileno()
    seen = b""
    deadline = time.monotonic() + timeout_s
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        while needle.encode() not in seen:
            left = deadline - time.monotonic()
            if left <= 0 or not sel.select(left):
                raise TimeoutError(f"no {needle!r} within {timeout_s} s:\n{seen.decode()}")
            chunk = os.read(fd, 65536)
            if not chunk:
                raise AssertionError(f"exited before {needle!r}:\n{seen.decode()}")
            seen += chunk
    return seen.decode()


def test_netns_lockstep_equals_inprocess(prefix: str, tmp_path: Path) -> None:
    dur = ["--set", "duration_s=8"]
    # the in-process reference, as the command line makes it
    ref = tmp_path / "ref"
    r = subprocess.run(swarm_cmd("run", SCENARIO, *dur, "--engine", "inproc", "--out", str(ref),
                                 "--no-figures", "--no-record", "--quiet"),
                       env=child_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr

    # a crashed earlier run: a namespace of this prefix with a process still in it
    leftover = f"{prefix}-h7"
    subprocess.run(["ip", "netns", "add", leftover], check=True)
    squatter = subprocess.Popen(["ip", "netns", "exec", leftover, "sleep", "600"])
    try:
        out = tmp_path / "run"
        run = f"deploytest-{os.getpid()}"
        port = router_port(0)
        tmp = tmp_path / "tmp"
        res = subprocess.run(netns_cmd(prefix, port, out, run, *dur), capture_output=True,
                             text=True, timeout=600, env=tmp_env(tmp))
        assert res.returncode == 0, res.stderr
        assert "removing leftovers of an earlier run" in res.stderr
        squatter.wait(timeout=30)  # killed by the script's clean-up
    finally:
        if squatter.poll() is None:
            squatter.kill()
            squatter.wait()
    assert res.stdout.strip().splitlines() == [str(out)]

    # complete, and nothing else written beside it
    files = ["metrics.json", "timeseries.csv", "config.toml", "run.json", "logs/hosts.tsv",
             "logs/router.log", "logs/world.log", *(f"logs/agent-{i}.log" for i in IDS)]
    for f in files:
        assert (out / f).is_file(), f
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ref", "run", "tmp"]

    # secured: a key set made for this run in $TMPDIR, used by all, and removed at the end
    key = world_key(out)
    assert key.name == "world.json5" and key.parent.parent == tmp
    assert f"key set for formation hexagon, run {run} in {key.parent}" in res.stderr
    assert f"(secured by {key.parent})" in (out / "logs" / "router.log").read_text()
    assert list(tmp.iterdir()) == []  # no key set left behind

    # who ran where: router, world and agents on three hosts, over the namespaces' bridge
    with open(out / "logs" / "hosts.tsv") as fh:
        hosts = {row["name"]: row for row in csv.DictReader(fh, delimiter="\t")}
    assert set(hosts) == {"router", "world", *(f"agent-{i}" for i in IDS)}
    assert hosts["router"]["namespace"] == f"{prefix}-h0"
    assert hosts["world"]["namespace"] == f"{prefix}-h1"
    assert {hosts[f"agent-{i}"]["namespace"] for i in IDS} == {f"{prefix}-h2"}
    assert hosts["router"]["address"] == "10.77.0.1"
    endpoint = f"tcp/10.77.0.1:{port}"  # exists only inside the namespaces
    command = json.loads((out / "run.json").read_text())["command"]
    assert endpoint in command
    assert f"listening on tcp/0.0.0.0:{port}" in (out / "logs" / "router.log").read_text()
    for i in IDS:
        assert f"uav {i} up (run {run}, lockstep" in (out / f"logs/agent-{i}.log").read_text()

    m = json.loads((out / "metrics.json").read_text())
    assert m["engine"] == "lockstep" and m["n_uav"] == len(IDS) and m["duration_s"] == 8.0
    assert m["lost"] == [] and not any(m["rejected_messages"].values())
    assert_same_timeseries(ref / "timeseries.csv", out / "timeseries.csv")

    # nothing left: namespaces (the fixture checks too), processes
    assert namespaces(prefix) == set()
    assert swarm_processes(run, endpoint, str(out)) == []


def test_netns_ctrl_c_tears_down(prefix: str, tmp_path: Path) -> None:
    out = tmp_path / "run"
    run = f"deploytest-int-{os.getpid()}"
    port = router_port(1)
    tmp = tmp_path / "tmp"
    proc = subprocess.Popen(netns_cmd(prefix, port, out, run, "--set", "duration_s=120"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0,
                            start_new_session=True, env=tmp_env(tmp))
    err = b""
    try:
        head = read_stderr_until(proc, "agents on hosts", 120)
        world_log = Path(f"{out}.netns-logs") / "world.log"
        # mid-run: every agent is up and the world ticks
        wait_for(lambda: world_log.is_file() and "tick 0 /" in world_log.read_text(), 120,
                 "the world's first tick")
        assert len(namespaces(prefix)) == 4  # 3 hosts and the switch
        assert len(swarm_processes(run)) == 1 + len(IDS)
        (keys,) = tmp.iterdir()  # the run's key set, private
        assert keys.is_dir() and keys.stat().st_mode & 0o777 == 0o700
        assert (keys / "keys.json").is_file() and (keys / "uav-7.json5").is_file()
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = head + err.decode()
    assert proc.returncode == 130, text
    assert "interrupted by SIGINT" in text
    assert not out.exists() and not Path(f"{out}.netns-logs").exists()
    assert (tmp_path / "run.failed" / "logs" / "world.log").is_file()
    assert namespaces(prefix) == set()
    assert list(tmp.iterdir()) == []  # the key set is removed on Ctrl-C too
    assert swarm_processes(run, f"tcp/10.77.0.1:{port}", str(out)) == []


@pytest.mark.parametrize("mode", ["--insecure", "--tls"])
def test_netns_insecure_and_tls(prefix: str, tmp_path: Path, mode: str) -> None:
    """``--insecure``: no key set, the router serves anyone; ``--tls``: secured, over TLS
    (the router's certificate names its address in the namespaces)."""
    out = tmp_path / "run"
    run = f"deploytest-{mode[2:]}-{os.getpid()}"
    port = router_port(2 if mode == "--insecure" else 3)
    tmp = tmp_path / "tmp"
    res = subprocess.run(netns_cmd(prefix, port, out, run, "--set", "duration_s=3", opts=(mode,)),
                         capture_output=True, text=True, timeout=600, env=tmp_env(tmp))
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines() == [str(out)]
    router_log = (out / "logs" / "router.log").read_text()
    command = json.loads((out / "run.json").read_text())["command"]
    if mode == "--insecure":
        assert "INSECURE (--insecure)" in res.stderr
        assert "(INSECURE: anyone may join)" in router_log
        assert "--key" not in command
        assert f"tcp/10.77.0.1:{port}" in command
    else:
        assert f"listening on tls/0.0.0.0:{port} (secured by {world_key(out).parent})" in router_log
        assert f"tls/10.77.0.1:{port}" in command
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_uav"] == len(IDS) and m["lost"] == [] and not any(m["rejected_messages"].values())
    assert list(tmp.iterdir()) == []
    assert namespaces(prefix) == set()
    assert swarm_processes(run, str(out)) == []


DASK_SWEEP = """
name = "netns-dask"
scenarios = ["v-straight"]
seeds = [1, 2, 3]
[set]
duration_s = 8.0
[grid]
"faults.delay_ms" = [0, 150]
"""


def test_dask_cluster_across_namespaces(prefix: str, tmp_path: Path) -> None:
    """deploy/README.md's multi-host sweep on three "hosts" and a fourth submitting: the
    scheduler in host 0, a worker in each of hosts 1 and 2, ``swarm experiment --cluster``
    in host 3; results come back to the submitting host (its --out), equal to the local
    pool's, and both workers ran runs."""
    pytest.importorskip("distributed")
    subnet = "10.78.0"
    exp = tmp_path / "sweep.toml"
    exp.write_text(DASK_SWEEP)
    ref = subprocess.run(swarm_cmd("experiment", str(exp), "--out", str(tmp_path / "pool"), "--jobs", "2",
                                   "--no-figures", "--no-progress"),
                         env=child_env(), capture_output=True, text=True, timeout=120)
    assert ref.returncode == 0, ref.stderr
    dask = str(Path(sys.executable).parent / "dask")
    sys.path.insert(0, str(ROOT))
    from bench.kernel_faults import Net  # namespaces as deploy/netns.sh builds them

    net = Net(prefix, subnet, 4)
    procs: list[subprocess.Popen[bytes]] = []
    try:
        net.build()
        h = [net.host(i) for i in range(4)]
        addr = f"tcp://{subnet}.1:8786"
        procs.append(subprocess.Popen(["ip", "netns", "exec", h[0], dask, "scheduler", "--host", f"{subnet}.1",
                                       "--port", "8786", "--no-dashboard"], env=child_env(),
                                      stdout=subprocess.DEVNULL, stderr=open(tmp_path / "scheduler.log", "w")))  # noqa: SIM115
        for i in (1, 2):
            procs.append(subprocess.Popen(
                ["ip", "netns", "exec", h[i], dask, "worker", addr, "--host", f"{subnet}.{i + 1}",
                 "--nworkers", "1", "--nthreads", "1", "--no-dashboard"], env=child_env(),
                stdout=subprocess.DEVNULL, stderr=open(tmp_path / f"worker{i}.log", "w")))  # noqa: SIM115
        r = subprocess.run(["ip", "netns", "exec", h[3], *swarm_cmd(
            "experiment", str(exp), "--out", str(tmp_path / "cluster"), "--cluster", addr,
            "--cluster-min-workers", "2", "--cluster-timeout-s", "60", "--no-figures", "--no-progress")],
            env=child_env(), capture_output=True, text=True, timeout=240)
        assert r.returncode == 0, r.stderr
        assert (tmp_path / "cluster" / "results.csv").read_bytes() == (tmp_path / "pool" / "results.csv").read_bytes()
        workers = {json.loads(p.read_text())["worker"].rsplit(":", 1)[0]
                   for p in (tmp_path / "cluster" / "runs").glob("*.json")}
        assert workers == {f"tcp://{subnet}.2", f"tcp://{subnet}.3"}
    finally:
        for p in reversed(procs):
            stop(p, 20.0)
        net.teardown()


def test_two_routers_on_two_hosts_survive_a_cut_link(prefix: str, tmp_path: Path) -> None:
    """deploy/README.md's two routers: router-1 in host 0, router-2 in host 1 (connected
    to router-1, over TLS with the set's router credentials), the world and the agents in
    host 2, each given both routers (half the agents start from router-2). router-1's
    link is cut mid-run (``ip link set eth0 down``: no socket closes, the routers' 1 s
    lease notices it): the realtime run completes, nobody lost, the outage recorded."""
    subnet = "10.79.0"
    sys.path.insert(0, str(ROOT))
    from bench.kernel_faults import Net  # namespaces as deploy/netns.sh builds them
    from swarm.runtime.launch import TOKEN_GRACE_S  # what swarm run --routers 2 passes

    keys = tmp_path / "keys"
    r = subprocess.run(swarm_cmd("keys", str(keys), "--formation", "v", "--run", "two",
                                 "--san", f"{subnet}.1", "--san", f"{subnet}.2"),
                       env=child_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    net = Net(prefix, subnet, 3)
    r1, r2 = f"tls/{subnet}.1:7447", f"tls/{subnet}.2:7447"
    procs: list[subprocess.Popen[bytes]] = []
    logs = tmp_path / "logs"
    logs.mkdir()

    def start(host: int, name: str, *args: str) -> subprocess.Popen[bytes]:
        p = subprocess.Popen(["ip", "netns", "exec", net.host(host), *swarm_cmd(*args)], env=child_env(),
                             stdout=subprocess.PIPE, stderr=open(logs / f"{name}.log", "wb"))  # noqa: SIM115
        procs.append(p)
        return p

    try:
        net.build()
        for i, (host, extra) in enumerate(((0, []), (1, ["--connect", r1]))):
            p = start(host, f"router-{i + 1}", "router", "--listen", "tls/0.0.0.0:7447", *extra,
                      "--lease-ms", "1000", "--secure", str(keys))
            assert p.stdout is not None and p.stdout.readline().startswith(b"ready")
        out = tmp_path / "run"
        world = start(2, "world", "world", "v-straight", "--engine", "realtime", "--set", "duration_s=14",
                      "--run", "two", "--out", str(out), "--no-figures", "--no-record",
                      "--connect", r1, "--connect", r2, "--token-grace-s", f"{TOKEN_GRACE_S:g}",
                      "--key", str(keys / "world.json5"))
        for u in range(1, 6):
            order = [r2, r1] if u % 2 else [r1, r2]
            start(2, f"agent-{u}", "agent", "--id", str(u), "--run", "two", "--connect", order[0],
                  "--connect", order[1], "--token-grace-s", f"{TOKEN_GRACE_S:g}",
                  "--key", str(keys / f"uav-{u}.json5"))
        wait_for(lambda: b"all 5 agents up" in (logs / "world.log").read_bytes(), 90, "the run to start")
        subprocess.run(["ip", "-n", net.host(0), "link", "set", "eth0", "down"], check=True)
        assert world.wait(120) == 0, (logs / "world.log").read_text()[-3000:]
        m = json.loads((out / "metrics.json").read_text())
        assert m["lost"] == [] and m["verdict"]["status"] == "degraded", m["verdict"]
        o = m["runtime"]["outage"]
        # the world was on router-1: every UAV's token went with it and came back via router-2
        assert {t["uav"] for t in o["tokens_back"]} == {1, 2, 3, 4, 5}, o
        assert o["reconnect_ms_max"] < 1e3 * TOKEN_GRACE_S
        # while the link was cut nothing came through router-1: commands were missed
        assert o["commands_missed_total"] > 0
    finally:
        for p in reversed(procs):
            stop(p, 20.0)
        net.teardown()
