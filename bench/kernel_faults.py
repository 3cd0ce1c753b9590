"""The fault layer checked against the kernel (issue 13, part 1): real packet loss, by
nftables in network namespaces, under bare zenoh-python clients and under a realtime
swarm run, beside the fault layer's own loss.

This kernel has no netem qdisc (``tc qdisc add ... netem`` fails: "Specified qdisc kind
is unknown"), so the kernel can drop packets (nftables ``numgen random``) but cannot
delay them; the delays below are what the transports make of the loss.

Parts (``--part``, repeatable; default all three, a few minutes each):

``bare``   a router host, a publisher host and a subscriber host (namespaces built as
           deploy/netns.sh builds them: ``<prefix>-sw`` with the bridge br0, hosts
           ``<prefix>-h<i>`` with a veth eth0 = 10.79.0.<i+1>/24). A bare zenoh-python
           publisher sends ``--n`` messages of 100 bytes (sequence number, send time)
           at 50 Hz through a zenoh router to a subscriber; the receiver measures the
           ages (one host clock: namespaces share CLOCK_REALTIME) and the losses
           (sequence gaps). Kernel loss 0, 1, 5, 20 % on every packet of the
           publisher host's eth0, both directions, over ``tcp/`` and ``udp/``
           endpoints; and 5 % on both agents' links (publisher and subscriber hosts).
           Loss starts once the sessions are open and the publisher matched.
``udp``    why zenoh's UDP transport collapses under loss: the same 5 % with one
           setting changed at a time (loss during session opening, loss in one
           direction only, publisher reliability, express, batching, lease and
           keep-alive, QoS, the ``?rel=1`` reliable-UDP endpoint), and one run with
           RUST_LOG=zenoh=debug whose telling log lines are counted.
``swarm``  the project's realtime v-straight across namespaces (deploy/netns.sh,
           ``--insecure``, 3 hosts: router, world, all agents) clean and with kernel
           loss on the agents' host link, beside the in-process engine with the fault
           layer's ``faults.loss`` and with the preset fitted from the ``bare`` part.

    sudo .venv/bin/python bench/kernel_faults.py [--quick] [--part bare --part udp ...]

Needs root, iproute2 and nftables. Writes bench/results/kernel_faults.json (the parts
run now replace theirs; the others are kept) and prints a summary; logs go to a
scratch directory under /tmp (kept, its path is printed). Every process started and
every namespace built is removed on exit, on error and on SIGINT/SIGTERM/SIGHUP (the
workers also get SIGTERM if this process dies; after a SIGKILL of this process, remove
its namespaces with ``deploy/netns.sh --prefix kf<pid> --clean`` and
``--prefix kf<pid>s --clean``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import queue
import re
import shutil
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PY = sys.executable
from swarm.runtime.lifecycle import set_pdeathsig  # noqa: E402 - children: SIGTERM when this goes

RESULTS = ROOT / "bench" / "results" / "kernel_faults.json"
SUBNET = "10.79.0"  # deploy/netns.sh's default is 10.77.0: never the same
SWARM_SUBNET = "10.79.1"
PORT = 7447
KEY = "kf/data"
ALIVE = "kf/alive/pub"
PAYLOAD_BYTES = 100
HDR = struct.Struct("<IQ")  # sequence number, send time (ns, CLOCK_REALTIME)


# ====================================================================== workers
# One role per process, in a namespace: router | pub | sub. They talk to the
# orchestrator by lines: on stdout "ready {json}", "done {json}", "result {json}",
# "error {json}"; on stdin "go" and "stop".

def _config(mode: str, connect: list[str], listen: list[str], over: dict[str, Any]) -> Any:
    from swarm.wire.transport import session_config  # the project's explicit config
    c = session_config(mode=mode, connect=connect, listen=listen)
    for k, v in over.items():
        c.insert_json5(k, json.dumps(v))
    return c


PROTO_OUT: Any = None  # the worker's protocol lines; its fd 1 goes to the log (zenoh logs there)


def _say(word: str, doc: dict[str, Any]) -> None:
    PROTO_OUT.write(f"{word} {json.dumps(doc)}\n")
    PROTO_OUT.flush()


def _wait_line(word: str) -> bool:
    for line in sys.stdin:
        if line.strip() == word:
            return True
    return False  # EOF: the orchestrator is gone


def _open(conf: Any) -> tuple[Any, float]:
    import zenoh
    t0 = time.monotonic()
    try:
        s = zenoh.open(conf)
    except Exception as e:  # noqa: BLE001 - reported to the orchestrator
        _say("error", {"what": "open", "error": str(e)[:500], "after_s": time.monotonic() - t0})
        sys.exit(2)
    return s, time.monotonic() - t0


def _ticker() -> tuple[list[tuple[int, float]], threading.Event]:
    """A control: a thread that sleeps 5 ms at a time and records when it woke more than
    10 ms late (end time ns, stall ms): this process starved of CPU, not the network."""
    stalls: list[tuple[int, float]] = []
    done = threading.Event()

    def run() -> None:
        while not done.is_set():
            t = time.monotonic()
            time.sleep(0.005)
            late = (time.monotonic() - t - 0.005) * 1e3
            if late > 10.0:
                stalls.append((time.time_ns(), late + 5.0))

    threading.Thread(target=run, daemon=True).start()
    return stalls, done


def role_router(a: argparse.Namespace) -> int:
    stalls, ticking = _ticker()
    s, dt = _open(_config("router", [], a.listen, json.loads(a.over)))
    _say("ready", {"open_s": dt, "zid": str(s.zid())})
    _wait_line("stop")
    ticking.set()
    _say("result", {"cpu_stalls": list(stalls)})
    s.close()
    return 0


def role_sub(a: argparse.Namespace) -> int:
    recs: list[tuple[int, int, int]] = []
    events: list[tuple[int, str]] = []

    def on_sample(sample: Any) -> None:
        now = time.time_ns()
        seq, sent = HDR.unpack_from(sample.payload.to_bytes())
        recs.append((seq, sent, now))

    def on_alive(sample: Any) -> None:
        events.append((time.time_ns(), str(sample.kind)))

    stalls, ticking = _ticker()
    s, dt = _open(_config("client", a.connect, [], json.loads(a.over)))
    sub = s.declare_subscriber(KEY, on_sample)
    live = s.liveliness().declare_subscriber("kf/alive/**", on_alive, history=True)
    _say("ready", {"open_s": dt, "routers": len(s.info.routers_zid())})
    _wait_line("stop")
    ticking.set()
    _say("result", {"recs": list(recs), "alive_events": list(events),
                    "routers_end": len(s.info.routers_zid()), "cpu_stalls": list(stalls)})
    sub.undeclare()
    live.undeclare()
    s.close()
    return 0


def role_pub(a: argparse.Namespace) -> int:
    import zenoh
    s, dt = _open(_config("client", a.connect, [], json.loads(a.over)))
    kw: dict[str, Any] = {"express": a.express, "priority": zenoh.Priority.REAL_TIME,
                          "congestion_control": zenoh.CongestionControl.DROP}
    if a.reliability:
        kw["reliability"] = getattr(zenoh.Reliability, a.reliability)
    pub = s.declare_publisher(KEY, **kw)
    tok = s.liveliness().declare_token(ALIVE)
    t0 = time.monotonic()
    while not pub.matching_status and time.monotonic() - t0 < a.match_timeout_s:
        time.sleep(0.02)
    _say("ready", {"open_s": dt, "matched": bool(pub.matching_status),
                   "match_s": time.monotonic() - t0, "routers": len(s.info.routers_zid())})
    if _wait_line("go"):
        pad = bytes(PAYLOAD_BYTES - HDR.size)
        errors = 0
        late = 0.0
        start = time.monotonic() + 0.05
        for i in range(a.n):
            due = start + i / a.rate
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            else:
                late = max(late, -wait)
            try:
                pub.put(HDR.pack(i, time.time_ns()) + pad)
            except Exception:  # noqa: BLE001 - counted
                errors += 1
        _say("done", {"sent": a.n, "put_errors": errors, "max_late_ms": late * 1e3,
                      "matched_end": bool(pub.matching_status),
                      "routers_end": len(s.info.routers_zid())})
        _wait_line("stop")
    tok.undeclare()
    pub.undeclare()
    s.close()
    return 0


# ====================================================================== orchestrator
CHILDREN: list[Child] = []


def sh(*cmd: str, check: bool = True, input: str | None = None, timeout: float = 30.0
       ) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(cmd), check=check, input=input, capture_output=True, text=True,
                          timeout=timeout)


class Child:
    """A worker (this file, ``--role``) or any command, in a namespace, with its stdout
    lines in a queue and its stderr in a log file."""

    def __init__(self, name: str, ns: str, argv: list[str], logdir: Path,
                 env: dict[str, str] | None = None) -> None:
        self.name = name
        self.logpath = logdir / f"{name}.log"
        e = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        e.update(env or {})
        with open(self.logpath, "wb") as log:
            self.p = subprocess.Popen(["ip", "netns", "exec", ns, *argv], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=log, env=e,
                                      preexec_fn=set_pdeathsig)
        CHILDREN.append(self)
        self.q: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for raw in self.p.stdout:
            self.q.put(raw.decode(errors="replace").rstrip("\n"))
        self.q.put(None)

    def expect(self, word: str, timeout_s: float) -> tuple[str, dict[str, Any]]:
        """The next line ``word {json}`` (or ``error {json}``): (word, doc); ("timeout", {})
        or ("exit", {"rc": ...}) if none came."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return "timeout", {}
            try:
                line = self.q.get(timeout=left)
            except queue.Empty:
                return "timeout", {}
            if line is None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.p.wait(2)
                return "exit", {"rc": self.p.returncode}
            w, _, rest = line.partition(" ")
            if w in (word, "error"):
                try:
                    return w, json.loads(rest) if rest else {}
                except json.JSONDecodeError:
                    return w, {"raw": rest[:200]}

    def send(self, line: str) -> None:
        with contextlib.suppress(BrokenPipeError, OSError, ValueError):
            assert self.p.stdin is not None
            self.p.stdin.write((line + "\n").encode())
            self.p.stdin.flush()

    def stop(self, grace_s: float = 5.0) -> str:
        """"stop" on stdin, then SIGTERM, then SIGKILL; returns how it ended and when."""
        t0 = time.monotonic()
        how = "exited"
        if self.p.poll() is None:
            how = "stopped"
            self.send("stop")
            with contextlib.suppress(OSError, ValueError):
                assert self.p.stdin is not None
                self.p.stdin.close()
            try:
                self.p.wait(grace_s)
            except subprocess.TimeoutExpired:
                how = "terminated"
                self.p.terminate()
                try:
                    self.p.wait(grace_s)
                except subprocess.TimeoutExpired:
                    how = "killed"
                    self.p.kill()
                    self.p.wait(grace_s)
        if self in CHILDREN:
            CHILDREN.remove(self)
        return f"{how} in {time.monotonic() - t0:.1f} s"


def worker(name: str, ns: str, logdir: Path, role: str, *args: str,
           env: dict[str, str] | None = None) -> Child:
    return Child(name, ns, [PY, str(Path(__file__).resolve()), "--role", role, *args], logdir, env)


class Net:
    """Namespaces as deploy/netns.sh builds them: ``<prefix>-sw`` holds the bridge br0;
    host i is ``<prefix>-h<i>`` with eth0 = <subnet>.<i+1>/24 (a veth whose peer p<i> is a
    port of br0); nothing in the root namespace."""

    def __init__(self, prefix: str, subnet: str, hosts: int) -> None:
        self.prefix, self.subnet, self.hosts = prefix, subnet, hosts
        self.sw = f"{prefix}-sw"

    def host(self, i: int) -> str:
        return f"{self.prefix}-h{i}"

    def ip(self, i: int) -> str:
        return f"{self.subnet}.{i + 1}"

    def ours(self) -> list[str]:
        out = sh("ip", "netns", "list", check=False).stdout
        pat = re.compile(rf"^{re.escape(self.prefix)}-(sw|h[0-9]+)$")
        return [ln.split()[0] for ln in out.splitlines() if ln.split() and pat.match(ln.split()[0])]

    def build(self) -> None:
        self.teardown()
        sh("ip", "netns", "add", self.sw)
        sh("ip", "-n", self.sw, "link", "set", "lo", "up")
        sh("ip", "-n", self.sw, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", self.sw, "link", "set", "br0", "up")
        for i in range(self.hosts):
            ns = self.host(i)
            sh("ip", "netns", "add", ns)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
            sh("ip", "-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"p{i}",
               "netns", self.sw)
            sh("ip", "-n", self.sw, "link", "set", f"p{i}", "master", "br0")
            sh("ip", "-n", self.sw, "link", "set", f"p{i}", "up")
            sh("ip", "-n", ns, "addr", "add", f"{self.ip(i)}/24", "dev", "eth0")
            sh("ip", "-n", ns, "link", "set", "eth0", "up")

    def teardown(self) -> list[str]:
        """Idempotent: stop what still runs in our namespaces, delete them."""
        left = self.ours()
        for ns in left:
            pids = [int(p) for p in sh("ip", "netns", "pids", ns, check=False).stdout.split()]
            for sig in (signal.SIGTERM, signal.SIGKILL):
                for p in pids:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(p, sig)
                deadline = time.monotonic() + 3.0
                while time.monotonic() < deadline and any(_alive(p) for p in pids):
                    time.sleep(0.05)
            sh("ip", "netns", "del", ns, check=False)
        return left


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


# ---------------------------------------------------------------------- nftables
# Two ways to drop packets in the kernel, independent draws per packet
# (``numgen random mod 1000 < 10 pct``), every packet counted:
#   "wire": in the bridge namespace, table bridge kf, hook forward, on the bridge port
#           p<i> of host i: packets from host i (iifname, "out" of the host) and to it
#           (oifname, "in"). Silent, as on a lossy link: nobody's send() sees it.
#   "host": in host i's namespace, table inet kf, hooks input (iifname eth0) and output
#           (oifname eth0). A packet dropped at output makes the sender's send() fail
#           with EPERM (netfilter's verdict for locally generated packets): UDP senders
#           see an error, TCP hides it (the segment stays queued and is sent again).
def _drop(match: str, thr: int, tag: str) -> str:
    return f'{match} numgen random mod 1000 < {thr} counter drop comment "drop_{tag}"' \
        if thr > 0 else ""


def _dirs(direction: str) -> tuple[bool, bool]:
    return direction in ("out", "both"), direction in ("in", "both")


def loss_apply(net: Net, hosts: list[int], pct: float, inject: str = "wire",
               direction: str = "both") -> None:
    """Drop ``pct`` % of the IPv4 packets of the links of ``hosts`` (see above)."""
    thr = int(round(pct * 10))
    d_out, d_in = _dirs(direction)
    if inject == "wire":
        rules = []
        for i in hosts:
            rules += [f'ether type ip iifname "p{i}" counter comment "from_h{i}"',
                      _drop(f'ether type ip iifname "p{i}"', thr if d_out else 0, f"from_h{i}"),
                      f'ether type ip oifname "p{i}" counter comment "to_h{i}"',
                      _drop(f'ether type ip oifname "p{i}"', thr if d_in else 0, f"to_h{i}")]
        body = "\n    ".join(r for r in rules if r)
        sh("ip", "netns", "exec", net.sw, "nft", "-f", "-", input=f"""
table bridge kf {{
  chain wire {{
    type filter hook forward priority 0; policy accept;
    {body}
  }}
}}
""")
        return
    if inject != "host":
        raise ValueError(f"bad inject {inject!r}")
    for i in hosts:
        din = _drop('iifname "eth0"', thr if d_in else 0, "in")
        dout = _drop('oifname "eth0"', thr if d_out else 0, "out")
        sh("ip", "netns", "exec", net.host(i), "nft", "-f", "-", input=f"""
table inet kf {{
  chain kin {{
    type filter hook input priority 0; policy accept;
    iifname "eth0" counter comment "all_in"
    {din}
  }}
  chain kout {{
    type filter hook output priority 0; policy accept;
    oifname "eth0" counter comment "all_out"
    {dout}
  }}
}}
""")


def _counters(ns: str, family: str) -> dict[str, int]:
    out = sh("ip", "netns", "exec", ns, "nft", "-j", "list", "table", family, "kf", check=False)
    counts: dict[str, int] = {}
    if out.returncode != 0:
        return counts
    for item in json.loads(out.stdout).get("nftables", []):
        rule = item.get("rule")
        if not rule or "comment" not in rule:
            continue
        for e in rule.get("expr", []):
            if "counter" in e:
                counts[rule["comment"]] = int(e["counter"]["packets"])
    return counts


def loss_counters(net: Net, hosts: list[int], inject: str) -> dict[str, int]:
    """Packet counters, flat: ``h<i>:<comment>``."""
    if inject == "wire":
        return {k: v for k, v in _counters(net.sw, "bridge").items()}
    out = {}
    for i in hosts:
        out.update({f"h{i}:{k}": v for k, v in _counters(net.host(i), "inet").items()})
    return out


def loss_clear(net: Net) -> None:
    sh("ip", "netns", "exec", net.sw, "nft", "delete", "table", "bridge", "kf", check=False)
    for i in range(net.hosts):
        sh("ip", "netns", "exec", net.host(i), "nft", "delete", "table", "inet", "kf", check=False)


# ---------------------------------------------------------------------- statistics
def pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    import numpy as np
    return float(np.percentile(np.asarray(xs), q))


def aoi(sends_s: Any, recvs_s: Any, step_ms: float = 1.0) -> dict[str, Any]:
    """Age of information at the receiver: on a 1 ms grid from the first send (+ 0.1 s)
    to the last send, the age of the newest message received so far (what a follower
    flying by the newest leader state sees); ``recvs_s`` NaN for a lost message."""
    import numpy as np
    s, r = np.asarray(sends_s, float), np.asarray(recvs_s, float)
    if s.size == 0:
        return {}
    t = np.arange(s.min() + 0.1, s.max(), step_ms / 1e3)
    ok = np.isfinite(r)
    s, r = s[ok], r[ok]
    if s.size == 0 or t.size == 0:
        return {}
    order = np.argsort(r)
    r, newest = r[order], np.maximum.accumulate(s[order])
    idx = np.searchsorted(r, t, side="right") - 1
    age = (t[idx >= 0] - newest[idx[idx >= 0]]) * 1e3
    return {"p50": round(float(np.percentile(age, 50)), 2),
            "p99": round(float(np.percentile(age, 99)), 2),
            "max": round(float(age.max()), 2), "mean": round(float(age.mean()), 2),
            "frac_over_ms": {str(x): round(float((age > x).mean()), 4) for x in (50, 100, 200)}}


def analyse(recs: list[list[int]], n: int, rate: float) -> dict[str, Any]:
    """Losses from sequence gaps, ages of the first copies, duplicates, reordering, the
    longest silence at the receiver."""
    first: dict[int, tuple[int, int]] = {}
    dups = reordered = 0
    top = -1
    for seq, sent, recv in recs:
        if not 0 <= seq < n:
            continue
        if seq in first:
            dups += 1
            continue
        first[seq] = (sent, recv)
        if seq < top:
            reordered += 1
        top = max(top, seq)
    seqs = sorted(first)
    ages = [(first[i][1] - first[i][0]) / 1e6 for i in seqs]  # in sequence order
    missing = [i for i in range(n) if i not in first]
    bursts, run = [], 0
    for i in range(n):
        if i in first:
            if run:
                bursts.append(run)
            run = 0
        else:
            run += 1
    if run:
        bursts.append(run)
    arrivals = sorted(r for _, r in first.values())
    silence = max((b - a for a, b in zip(arrivals, arrivals[1:], strict=False)), default=None)
    r3 = lambda x: None if x is None else round(x, 3)  # noqa: E731
    return {
        "sent": n, "delivered": len(first), "lost": len(missing),
        "loss_frac": round(len(missing) / n, 4) if n else None,
        "loss_bursts": len(bursts), "max_burst": max(bursts, default=0),
        "mean_burst": round(sum(bursts) / len(bursts), 2) if bursts else 0.0,
        "duplicates": dups, "reordered": reordered,
        "age_ms": {k: r3(pct(ages, q)) for k, q in
                   (("p50", 50), ("p90", 90), ("p95", 95), ("p99", 99), ("p999", 99.9))}
        | {"max": r3(max(ages, default=None)),
           "mean": r3(sum(ages) / len(ages) if ages else None)},
        "frac_age_over_ms": {str(t): round(sum(a > t for a in ages) / n, 4) if n else None
                             for t in (2, 5, 10, 20, 50, 100, 200)},
        "max_silence_ms": r3(None if silence is None else silence / 1e6),
        "aoi_ms": aoi([s / 1e9 for s, _ in first.values()], [r / 1e9 for _, r in first.values()]),
        "first_missing": missing[:10],
        "ages_ms": [round(a, 3) for a in ages],  # of the first copies, in sequence order
        "seq_of_ages": seqs,
    }


# ---------------------------------------------------------------------- one measurement
def measure(net: Net, logdir: Path, spec: dict[str, Any]) -> dict[str, Any]:
    """One condition: a router in h0, the publisher in h1, the subscriber in h2; kernel
    loss spec["loss"] % on the links of spec["where"] ("pub" | "sub" | "both"), injected
    spec["inject"] ("wire" | "host", see loss_apply) in spec["dir"] ("out" | "in" |
    "both", seen from the host), from spec["phase"] ("after": once the sessions are open
    and the publisher matched; "before": the sessions open under loss)."""
    name = spec["name"]
    proto, n, rate = spec["proto"], spec["n"], spec["rate"]
    suffix = spec.get("ep_suffix", "")
    listen = f"{proto}/{net.ip(0)}:{PORT}{suffix}"
    connect = f"{proto}/{net.ip(0)}:{PORT}{suffix}"
    hosts = {"pub": [1], "sub": [2], "both": [1, 2]}[spec.get("where", "pub")]
    inject, direction = spec.get("inject", "wire"), spec.get("dir", "both")
    env = {"RUST_LOG": spec["rust_log"]} if spec.get("rust_log") else {}
    d = logdir / name
    d.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {"spec": dict(spec), "endpoint": connect,
                           "loadavg_before": os.getloadavg()}
    kids: list[Child] = []
    t_start = time.monotonic()
    try:
        loss_clear(net)
        if spec["phase"] == "before":
            loss_apply(net, hosts, spec["loss"], inject, direction)
        r = worker("router", net.host(0), d, "router", "--listen", listen,
                   "--over", json.dumps(spec.get("router_over", {})), env=env)
        kids.append(r)
        w, doc = r.expect("ready", 30)
        out["router"] = {"status": w, **doc}
        if w != "ready":
            out["outcome"] = "router-failed"
            return out
        cover = json.dumps(spec.get("client_over", {}))
        def open_client(role: str, host: str, args: list[str], timeout_s: float) -> Any:
            """Start the ``role`` client until it opens (a failed open is retried, and
            counted in ``<role>_open_attempts``); None if it never did."""
            attempts = []
            w, proc = "", None
            for k in range(spec.get("open_attempts", 3)):
                proc = worker(f"{role}{k}" if k else role, host, d, role, *args, env=env)
                kids.append(proc)
                w, doc = proc.expect("ready", timeout_s)
                attempts.append({"status": w, **doc})
                if w == "ready":
                    break
                proc.stop()
            out[f"{role}_open"] = attempts[-1]
            out[f"{role}_open_attempts"] = attempts
            return proc if w == "ready" else None

        sub = open_client("sub", net.host(2), ["--connect", connect, "--over", cover],
                          spec.get("open_timeout_s", 40))
        if sub is None:
            out["outcome"] = "sub-open-failed"
            return out
        pargs = ["--connect", connect, "--over", cover, "--n", str(n), "--rate", str(rate),
                 "--match-timeout-s", str(spec.get("match_timeout_s", 10))]
        if spec.get("express"):
            pargs.append("--express")
        if spec.get("reliability"):
            pargs += ["--reliability", spec["reliability"]]
        pub = open_client("pub", net.host(1), pargs, spec.get("open_timeout_s", 40) + 15)
        if pub is None:
            out["outcome"] = "pub-open-failed"
            return out
        if spec["phase"] == "after":
            loss_apply(net, hosts, spec["loss"], inject, direction)
        counters0 = loss_counters(net, hosts, inject)
        pub.send("go")
        w, doc = pub.expect("done", n / rate + 30)
        out["pub_done"] = {"status": w, **doc}
        time.sleep(spec.get("grace_s", 2.0))  # late copies still count
        counters1 = loss_counters(net, hosts, inject)
        out["packets"] = {k: v - counters0.get(k, 0) for k, v in counters1.items()}
        out["packets_total"] = counters1
        sub.send("stop")
        w, doc = sub.expect("result", 20)
        if w != "result":
            out["outcome"] = f"sub-{w}"
            return out
        out["stats"] = analyse(doc["recs"], n, rate)
        r.send("stop")
        w2, rdoc = r.expect("result", 10)
        stalls = doc.get("cpu_stalls", []) + (rdoc.get("cpu_stalls", []) if w2 == "result" else [])
        out["cpu_stalls"] = cpu_stall_check(doc["recs"], stalls, n)
        t0 = doc["recs"][0][1] if doc["recs"] else None
        out["alive_events"] = doc["alive_events"]
        out["sub_routers_end"] = doc["routers_end"]
        out["outcome"] = "ok" if out["pub_done"]["status"] == "done" else "pub-not-done"
        out["first_send_ns"] = t0
        return out
    finally:
        out["stops"] = {k.name: k.stop() for k in reversed(kids)}
        loss_clear(net)
        out["wall_s"] = round(time.monotonic() - t_start, 1)
        if spec.get("rust_log"):
            out["log_summary"] = summarize_logs(d)


def cpu_stall_check(recs: list[list[int]], stalls: list[list[float]], n: int) -> dict[str, Any]:
    """The receiver's and the router's own stalls (their 5 ms tickers woke > 10 ms late:
    the host's CPU, not the network) and how many of the late messages (age > 10 ms)
    arrived within one: their lateness may be the CPU's, not the link's."""
    wins = [(end - ms * 1e6 - 2e6, end + 2e6) for end, ms in stalls]
    late = [(seq, recv) for seq, sent, recv in recs if 0 <= seq < n and recv - sent > 10e6]
    hit = sum(1 for _, r in late if any(a <= r <= b for a, b in wins))
    return {"count": len(stalls), "max_ms": round(max((ms for _, ms in stalls), default=0.0), 1),
            "total_ms": round(sum(ms for _, ms in stalls), 1), "late_messages": len(late),
            "late_during_a_stall": hit}


LOG_PATTERNS = {  # telling zenoh debug lines, counted per process log
    "tx_failed": r"TX task failed",
    "eperm": r"Operation not permitted",
    "rx_failed": r"RX task failed",
    "lease_expired": r"expired after \d+ milliseconds",
    "transport_closing": r"Closing transport with peer",
    "max_links_refused": r"reason MAX_LINKS",
    "unable_to_connect": r"Unable to connect",
    "open_deadline": r"deadline has elapsed",
    "transport_opened": r"New transport opened",
}


def summarize_logs(d: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for log in sorted(d.glob("*.log")):
        text = [re.sub(r"\x1b\[[0-9;]*m", "", ln) for ln in
                log.read_text(errors="replace").splitlines()]
        counts = {k: sum(1 for ln in text if re.search(p, ln)) for k, p in LOG_PATTERNS.items()}
        first = {}
        for k, p in LOG_PATTERNS.items():
            hit = next((ln for ln in text if re.search(p, ln)), None)
            if hit:
                m = re.search(p, hit)
                lo = max(0, (m.start() if m else 0) - 120)
                first[k] = hit[:32] + " ... " + hit[lo:lo + 300]
        out[log.stem] = {"lines": len(text), "counts": counts, "first": first}
    return out


def brief(res: dict[str, Any]) -> str:
    s = res.get("stats")
    if not s:
        return f"{res['spec']['name']}: {res.get('outcome')}"
    a = s["age_ms"]
    return (f"{res['spec']['name']:<30} {res.get('outcome'):<6} delivered {s['delivered']}/"
            f"{s['sent']} age p50 {a['p50']} p99 {a['p99']} max {a['max']} ms, max silence "
            f"{s['max_silence_ms']} ms, {res.get('wall_s')} s, load {res['loadavg_before'][0]:.1f},"
            f" CPU stalls {res['cpu_stalls']['count']} (max {res['cpu_stalls']['max_ms']} ms,"
            f" {res['cpu_stalls']['late_during_a_stall']}/{res['cpu_stalls']['late_messages']} late"
            f" messages in one)")


# ---------------------------------------------------------------------- parts
CLIENT_LEASE = {"transport/link/tx/lease": 1000}  # the project's agents (DEFAULT_LEASE_MS)


def base_spec(name: str, proto: str, loss: float, n: int, **kw: Any) -> dict[str, Any]:
    return {"name": name, "proto": proto, "loss": loss, "n": n, "rate": 50.0,
            "where": "pub", "dir": "both", "phase": "after", "client_over": dict(CLIENT_LEASE),
            "router_over": {}} | kw


def part_bare(net: Net, logdir: Path, quick: bool, n: int) -> list[dict[str, Any]]:
    losses = [0, 5, 20] if quick else [0, 1, 5, 20]
    specs = [base_spec(f"{p}-{loss}", p, loss, n) for p in ("tcp", "udp") for loss in losses]
    specs += [base_spec(f"{p}-{loss}-both-links", p, loss, n, where="both")
              for p in ("tcp", "udp") for loss in ((5,) if quick else (5, 20))]
    # as measured before (drops at the sender's output): what a sender-side drop does
    specs += [base_spec(f"{p}-{loss}-host-out", p, loss, n, inject="host", dir="out")
              for p, loss in (("tcp", 5), ("tcp", 20), ("udp", 5))]
    return run_specs(net, logdir, specs)


def part_udp(net: Net, logdir: Path, quick: bool, n: int) -> list[dict[str, Any]]:
    L = 5
    ho = {"inject": "host", "dir": "out"}
    nob = {"transport/link/tx/queue/batching/enabled": False}
    noq = {"transport/unicast/qos/enabled": False}
    specs = [
        # the sender-side drop (send() fails with EPERM), one setting changed at a time
        base_spec("udp-5-host-out-lease-10s", "udp", L, n, client_over={}, **ho),
        base_spec("udp-5-host-out-best-effort", "udp", L, n, reliability="BEST_EFFORT", **ho),
        base_spec("udp-5-host-out-express", "udp", L, n, express=True, **ho),
        base_spec("udp-5-host-out-no-batching", "udp", L, n, client_over=CLIENT_LEASE | nob,
                  router_over=nob, **ho),
        base_spec("udp-5-host-out-no-qos", "udp", L, n, client_over=CLIENT_LEASE | noq,
                  router_over=noq, **ho),
        base_spec("udp-5-host-out-rel1", "udp", L, n, ep_suffix="?rel=1", **ho),
        base_spec("udp-5-host-out-debug-log", "udp", L, min(n, 250), rust_log="zenoh=debug", **ho),
        base_spec("udp-5-sub-host-in", "udp", L, n, where="sub", inject="host", dir="in"),
        # TCP at 20 %: the session itself (lease 1 s, as the agents', against 10 s)
        base_spec("tcp-20-lease-10s", "tcp", 20, n, client_over={}),
        base_spec("tcp-20-debug-log", "tcp", 20, min(n, 250), rust_log="zenoh=debug"),
        # silent loss on the wire: opening under loss, settings, reliable UDP
        base_spec("udp-5-open-under-loss", "udp", L, n, phase="before"),
        base_spec("udp-20-open-under-loss", "udp", 20, n, phase="before"),
        base_spec("udp-5-host-out-open-under-loss", "udp", L, n, phase="before", **ho),
        base_spec("tcp-5-open-under-loss", "tcp", L, n, phase="before"),
        base_spec("udp-5-lease-10s", "udp", L, n, client_over={}),
        base_spec("udp-5-best-effort", "udp", L, n, reliability="BEST_EFFORT"),
        base_spec("udp-0-rel1", "udp", 0, n, ep_suffix="?rel=1"),
        base_spec("udp-5-rel1", "udp", L, n, ep_suffix="?rel=1"),
        base_spec("udp-20-rel1", "udp", 20, n, ep_suffix="?rel=1"),
    ]
    if quick:
        keep = {"udp-5-host-out-lease-10s", "udp-5-host-out-best-effort", "udp-5-host-out-rel1",
                "udp-5-host-out-debug-log", "udp-5-sub-host-in", "udp-5-open-under-loss",
                "udp-5-rel1", "tcp-20-lease-10s"}
        specs = [s for s in specs if s["name"] in keep]
    return run_specs(net, logdir, specs)


ONLY: re.Pattern[str] | None = None  # --only: the conditions whose names match


def run_specs(net: Net, logdir: Path, specs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    specs = [s for s in specs if ONLY is None or ONLY.search(s["name"])]
    for spec in specs:
        res = measure(net, logdir, spec)
        print(brief(res), flush=True)
        out.append(res)
    return out


# ---------------------------------------------------------------------- fitting presets
STALL_MS = 100.0  # a run of late or lost messages with one older than this is a stall


def classify(stats: dict[str, Any], thr_ms: float) -> dict[str, Any]:
    """Sort the messages of a run into on-time, short-delayed (late, in a run of late ones
    none of which is lost or older than STALL_MS: a retransmission caught by the next
    segment) and stalled (a run of consecutive late or lost messages with a lost one or
    one older than STALL_MS: a retransmission timeout, head-of-line blocking the ones
    behind it, or a dead session)."""
    n = stats["sent"]
    age = dict(zip(stats["seq_of_ages"], stats["ages_ms"], strict=True))
    short: list[float] = []
    stalls: list[int] = []
    run: list[float | None] = []

    def close() -> None:
        if not run:
            return
        if any(x is None or x > STALL_MS for x in run):
            stalls.append(len(run))
        else:
            short.extend(x for x in run if x is not None)
        run.clear()

    for i in range(n):
        a = age.get(i)
        if a is None or a > thr_ms:
            run.append(a)
        else:
            close()
    close()
    return {"short": short, "stalls": stalls}


def fit_preset(clean: dict[str, Any], lossy: dict[str, Any]) -> dict[str, Any]:
    """Fault-layer settings that reproduce a measured age and loss pattern with the
    fault layer's own knobs: delay_ms and a normal jitter from the clean run; the
    short-delayed messages as ``reorder`` (their fraction) + ``reorder_ms`` (their median
    extra delay); the stalled messages (and the lost ones) as loss, gilbert-elliott with
    ``mean_burst`` = the mean stall length in messages (bernoulli when that is within
    1.5x of the mean run of independent losses, 1 / (1 - loss)). A
    stalled TCP message does arrive, late, but behind the stall's end: for a follower
    that flies by the newest state that is the same as lost, which the fault layer can
    model (it has no head-of-line blocking). That direct fit (``preset_direct``)
    overshoots the age of information (gilbert-elliott bursts are geometric, the measured
    stalls are not), so ``preset`` scales its loss and burst to match the measured age of
    information (match_aoi)."""
    ca, st = clean["stats"]["ages_ms"], lossy["stats"]
    n = st["sent"]
    c50 = pct(ca, 50) or 0.0
    spread = max((pct(ca, 84) or c50) - c50, 0.01)
    thr = max((pct(ca, 99.9) or c50) + 1.0, 2.0)
    cl = classify(st, thr)
    short, stalls = cl["short"], cl["stalls"]
    stalled = sum(stalls)
    loss = stalled / n if n else 0.0
    burst = stalled / len(stalls) if stalls else 1.0
    preset: dict[str, Any] = {"delay_ms": round(c50, 2), "jitter_ms": round(spread, 2),
                              "jitter": "normal", "loss": round(loss, 4)}
    if loss < 1 and burst >= 1.5 / (1 - loss):  # longer runs than independent losses make
        preset |= {"loss_model": "gilbert-elliott",
                   "mean_burst": round(max(burst, loss / (1 - loss) + 0.01), 1)}
    if short:
        preset |= {"reorder": round(len(short) / n, 4),
                   "reorder_ms": round(max((pct(short, 50) or c50) - c50, 0.0), 1)}
    direct = dict(preset)
    if preset.get("loss_model") == "gilbert-elliott" and st.get("aoi_ms"):
        preset = match_aoi(preset, st["aoi_ms"], lossy["spec"]["rate"])
    return {"preset": preset, "preset_direct": direct, "threshold_ms": round(thr, 2),
            "n_short": len(short), "stalls": stalls, "n_lost": st["lost"],
            "check": model_check(preset, st["ages_ms"], n, lossy["spec"]["rate"],
                                 st.get("aoi_ms"))}


def match_aoi(p: dict[str, Any], target: dict[str, Any], rate: float) -> dict[str, Any]:
    """The gilbert-elliott loss and mean_burst (scaled from ``p``'s) whose simulated age of
    information has the p99 and mean nearest the measured ``target`` (log distance)."""
    import math
    best, best_d = p, math.inf
    for ls in (1.0, 0.75, 0.5, 0.35, 0.25, 0.15):
        for bs in (1.0, 0.75, 0.5, 0.35):
            loss, burst = p["loss"] * ls, max(p["mean_burst"] * bs, 1.0)
            if loss > burst / (burst + 1.0) or loss <= 0:
                continue
            q = dict(p, loss=round(loss, 4), mean_burst=round(burst, 1))
            a = aoi(*simulate(q, 20_000, rate))
            d = (abs(math.log(a["p99"] / target["p99"])) + abs(math.log(a["mean"] / target["mean"]))
                 if a and a["p99"] > 0 and a["mean"] > 0 else math.inf)
            if d < best_d:
                best, best_d = q, d
    return best


def simulate(p: dict[str, Any], m: int, rate: float, seed: int = 13) -> tuple[Any, Any]:
    """(send times s, receive times s, NaN if lost) of m messages at ``rate`` through the
    fault layer's own models (faults.models: delay_ms, bernoulli or GilbertElliott loss,
    reorder_ms with probability reorder)."""
    import numpy as np

    from faults.models import GilbertElliott, delay_ms
    rng = np.random.default_rng(seed)
    u, v, w = rng.random(m), rng.random(m), rng.random(m)
    d = np.array([delay_ms(x, delay_ms=p["delay_ms"], jitter_ms=p.get("jitter_ms", 0.0),
                           jitter=p.get("jitter", "normal")) for x in u])
    d = d + np.where(v < p.get("reorder", 0.0), p.get("reorder_ms", 0.0), 0.0)
    if p.get("loss_model") == "gilbert-elliott":
        ge = GilbertElliott(p["loss"], p["mean_burst"], float(rng.random()))
        lost = np.array([ge.lost(x) for x in w])
    else:
        lost = w < p.get("loss", 0.0)
    sends = np.arange(m) / rate
    return sends, np.where(lost, np.nan, sends + d / 1e3)


def model_check(p: dict[str, Any], measured: list[float], n: int, rate: float = 50.0,
                measured_aoi: dict[str, Any] | None = None) -> dict[str, Any]:
    """The preset's ages and age of information (simulate, 50,000 messages) against the
    measured ones. The model's ages are of the delivered messages; the measured ones
    include the stalled (late) messages the model counts as lost."""
    import numpy as np
    sends, recvs = simulate(p, 50_000, rate)
    kept = (recvs - sends)[np.isfinite(recvs)] * 1e3
    qs = (50, 90, 99, 99.9)
    return {"model": {f"p{q}": round(float(np.percentile(kept, q)), 2) for q in qs}
            | {"loss_frac": round(float(np.mean(~np.isfinite(recvs))), 4),
               "aoi_ms": aoi(sends, recvs)},
            "measured": {f"p{q}": round(pct(measured, q) or 0.0, 2) for q in qs}
            | {"loss_frac": round(1 - len(measured) / n, 4) if n else None,
               "aoi_ms": measured_aoi}}


def naive_check(loss_pct: float, clean: dict[str, Any], rate: float) -> dict[str, Any]:
    """What ``faults.loss = <kernel loss>`` (bernoulli, clean delay) gives, for contrast."""
    c50 = pct(clean["stats"]["ages_ms"], 50) or 0.0
    sends, recvs = simulate({"delay_ms": round(c50, 2), "loss": loss_pct / 100}, 50_000, rate)
    return {"faults.loss": loss_pct / 100, "aoi_ms": aoi(sends, recvs)}


def stall_starts(stats: dict[str, Any], thr_ms: float, rate: float) -> list[float]:
    """The extra ages (ms) of the messages that start a head-of-line stall: late (> thr_ms)
    and not just queued behind the one before (whose age would be one period more)."""
    period = 1e3 / rate
    age = dict(zip(stats["seq_of_ages"], stats["ages_ms"], strict=True))
    out = []
    for i in range(stats["sent"]):
        a = age.get(i)
        if a is None or a <= thr_ms:
            continue
        prev = age.get(i - 1)
        if prev is not None and abs(prev - period - a) < 0.25 * period:
            continue  # behind the previous one
        out.append(a)
    return out


def simulate_hol(q: float, stalls_ms: list[float], m: int, rate: float, base_ms: float,
                 jitter_ms: float, loss: float = 0.0, seed: int = 13) -> tuple[Any, Any]:
    """A proposed fault model (not in the fault layer): an in-order link (TCP) where a
    message starts a stall with probability ``q``, arriving after a delay drawn from
    ``stalls_ms`` (the measured ones), and every later message waits behind it (head-of-
    line blocking); other messages take base_ms + normal jitter; ``loss`` (bernoulli)
    for what never arrives (a session that died). Returns (send times s, receive times s,
    NaN if lost)."""
    import numpy as np
    rng = np.random.default_rng(seed)
    sends = np.arange(m) / rate
    d = base_ms + jitter_ms * np.abs(rng.standard_normal(m))
    start = rng.random(m) < q
    if stalls_ms and start.any():
        d[start] = rng.choice(np.asarray(stalls_ms), size=int(start.sum()))
    arrive = np.maximum.accumulate(sends + d / 1e3)
    return sends, np.where(rng.random(m) < loss, np.nan, arrive)


RTO_STALL_MS = 150.0  # a stall longer than this waited a retransmission timeout (Linux: >= 200 ms)


def hol_fit(starts_ms: list[float], n: int, rate: float) -> dict[str, float]:
    """The fault layer's head-of-line settings (``faults.hol*``) read off the measured
    stalls: ``hol`` their share of the messages; ``hol_rto`` the share longer than
    RTO_STALL_MS, ``hol_rto_ms`` the median of those not doubled (under 1.6 x the
    shortest), ``hol_backoff`` the share of them that were; ``hol_fast_mean`` the mean
    count of message periods of the others (at least 1). The presets in
    swarm/core/faults_config.py start from these and are tuned to the measured age of
    information (bench/preset_check.py checks them)."""
    period = 1e3 / rate
    rto = sorted(x for x in starts_ms if x > RTO_STALL_MS)
    fast = [max(1, round(x / period)) for x in starts_ms if x <= RTO_STALL_MS]
    single = [x for x in rto if x < 1.6 * rto[0]] if rto else []
    out = {"hol": round(len(starts_ms) / n, 4) if n else 0.0, "hol_fast_ms": round(period, 1),
           "hol_fast_mean": round(sum(fast) / len(fast), 2) if fast else 1.0,
           "hol_rto": round(len(rto) / len(starts_ms), 3) if starts_ms else 0.0}
    if rto:
        out |= {"hol_rto_ms": round(statistics.median(single), 1),
                "hol_backoff": round((len(rto) - len(single)) / len(rto), 3)}
    return out


def hol_model_check(clean: dict[str, Any], lossy: dict[str, Any]) -> dict[str, Any]:
    import numpy as np
    st, rate = lossy["stats"], lossy["spec"]["rate"]
    ca = clean["stats"]["ages_ms"]
    c50 = pct(ca, 50) or 0.0
    thr = max((pct(ca, 99.9) or c50) + 1.0, 2.0)
    starts = stall_starts(st, thr, rate)
    q = len(starts) / st["sent"] if st["sent"] else 0.0
    sends, recvs = simulate_hol(q, starts, 50_000, rate, c50,
                                max((pct(ca, 84) or c50) - c50, 0.01), st["loss_frac"] or 0.0)
    ok = np.isfinite(recvs)
    ages = (recvs[ok] - sends[ok]) * 1e3
    qs = (50, 90, 99, 99.9)
    return {"q_stall_per_message": round(q, 4), "stall_ms": [round(x, 1) for x in starts],
            "hol_fit": hol_fit(starts, st["sent"], rate),
            "model": {f"p{x}": round(float(np.percentile(ages, x)), 2) for x in qs}
            | {"aoi_ms": aoi(sends, recvs)},
            "measured": {f"p{x}": round(pct(st["ages_ms"], x) or 0.0, 2) for x in qs}
            | {"aoi_ms": st.get("aoi_ms")}}


def presets_from(bare: list[dict[str, Any]]) -> dict[str, Any]:
    by = {r["spec"]["name"]: r for r in bare if r.get("stats")}
    out: dict[str, Any] = {}
    for proto in ("tcp", "udp"):
        clean = by.get(f"{proto}-0")
        if not clean:
            continue
        for name, r in by.items():
            if name.startswith(f"{proto}-") and name != f"{proto}-0":
                out[name] = fit_preset(clean, r)
                out[name]["naive"] = naive_check(r["spec"]["loss"], clean, r["spec"]["rate"])
                if proto == "tcp":
                    out[name]["tcp_model"] = hol_model_check(clean, r)
    return out


# ---------------------------------------------------------------------- part swarm
SWARM_METRICS = ("verdict", "convergence_time_s", "max_deviation_m", "mean_deviation_m",
                 "final_max_deviation_m", "max_deviation_clear_m", "mean_deviation_clear_m",
                 "max_message_age_s", "stale_fraction", "stale_time_s", "lost_messages",
                 "collisions", "min_interagent_distance_m", "lost", "events")


def metrics_summary(m: dict[str, Any]) -> dict[str, Any]:
    out = {k: m[k] for k in SWARM_METRICS if k in m}
    if isinstance(out.get("events"), list):
        out["events"] = out["events"][:10]
    out["uav_max_deviation_m"] = {u: v.get("max_deviation_m") for u, v in m.get("uav", {}).items()}
    if "faults" in m:
        out["faults_totals"] = m["faults"].get("totals")
    rt = m.get("runtime")
    if isinstance(rt, dict):
        out["runtime"] = {k: rt[k] for k in ("leader_state_latency_us", "leader_state_rx_latency_us",
                                             "late_ticks", "resent_ticks", "max_behind_s",
                                             "superseded", "queue_overflow") if k in rt}
        agents = rt.get("agents", {})
        out["runtime"]["deadline_misses"] = sum(a.get("deadline_misses", 0) for a in agents.values())
        out["runtime"]["steps"] = sum(a.get("steps", 0) for a in agents.values())
    return out


def run_netns_swarm(tag: str, loss: float, scratch: Path, duration_s: float,
                    prefix: str) -> dict[str, Any]:
    """deploy/netns.sh, realtime v-straight across 3 hosts (router h0, world h1, agents h2)
    with ``loss`` % kernel loss on the wire of h2 (its bridge port, both directions) from
    the moment the bridge namespace exists (before any process starts); the packet
    counters are read every second (the last reading before netns.sh removes them)."""
    out_dir = scratch / "runs" / tag
    cmd = ["bash", str(ROOT / "deploy" / "netns.sh"), "--hosts", "3", "--engine", "realtime",
           "--prefix", prefix, "--subnet", SWARM_SUBNET, "--insecure", "--python", PY,
           "--out", str(out_dir), "v-straight", "--set", f"duration_s={duration_s}",
           "--no-figures", "--no-record"]
    log = open(scratch / f"netns-{tag}.log", "wb")  # noqa: SIM115 - closed in finally
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, cwd=str(ROOT),
                         preexec_fn=set_pdeathsig, env=dict(os.environ, SWARM_PYTHON=PY))
    applied_at = None
    res: dict[str, Any] = {"tag": tag, "kernel_loss_pct": loss, "cmd": " ".join(cmd),
                           "loadavg_before": os.getloadavg()}
    try:
        if loss > 0:
            swnet = Net(prefix, SWARM_SUBNET, 3)
            while p.poll() is None and time.monotonic() - t0 < 60:
                if Path(f"/run/netns/{swnet.sw}").exists():
                    try:  # iifname/oifname match by name: p2 need not exist yet
                        loss_apply(swnet, [2], loss, "wire")
                        applied_at = time.monotonic() - t0
                        break
                    except subprocess.CalledProcessError:
                        pass
                time.sleep(0.01)
            res["nft_applied_after_s"] = applied_at
            readings, errors, idle, reapplied = 0, [], 0, 0
            while p.poll() is None and time.monotonic() - t0 < duration_s * 1.5 + 180:
                try:  # the last reading before netns.sh removes the namespaces
                    c = loss_counters(swnet, [2], "wire")
                    if c:
                        res["packets"] = c
                        readings += 1
                    idle = idle + 1 if not c or c.get("from_h2", 0) == 0 else 0
                    if idle >= 3 and p.poll() is None:  # no table, or it sees no packet:
                        loss_clear(swnet)  # apply it again, counted
                        loss_apply(swnet, [2], loss, "wire")
                        reapplied, idle = reapplied + 1, 0
                except Exception as e:  # noqa: BLE001 - counted
                    errors.append(repr(e)[:200])
                time.sleep(1.0)
            res |= {"packet_readings": readings, "packet_read_errors": errors[:3],
                    "nft_reapplied": reapplied}
        stdout, _ = p.communicate(timeout=duration_s * 1.5 + 180)
        res["rc"] = p.returncode
        res["wall_s"] = round(time.monotonic() - t0, 1)
        run_dir = Path(stdout.decode().strip().splitlines()[-1]) if stdout.strip() else out_dir
        mpath = run_dir / "metrics.json"
        if mpath.exists():
            m = json.loads(mpath.read_text())
            res["metrics"] = metrics_summary(m)
            res["metrics_keys"] = sorted(m)
        res["run_dir"] = str(run_dir)
        if p.returncode != 0:
            res["tail"] = (scratch / f"netns-{tag}.log").read_text(errors="replace")[-1500:]
    except subprocess.TimeoutExpired:
        res["rc"] = "timeout"
    finally:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        log.close()
    return res


def run_inproc(tag: str, scratch: Path, duration_s: float, sets: dict[str, Any],
               engine: str = "inproc") -> dict[str, Any]:
    """``swarm run v-straight`` with the fault layer's settings ``sets`` (engine inproc,
    or realtime on loopback, --insecure)."""
    out_dir = scratch / "runs" / tag
    cmd = [PY, "-m", "swarm", "run", "v-straight", "--out", str(out_dir), "--no-figures",
           "--no-record", "--quiet", "--set", f"duration_s={duration_s}", "--engine", engine]
    if engine != "inproc":
        cmd.append("--insecure")
    for k, v in sets.items():
        if k == "seed":
            cmd += ["--seed", str(v)]
        else:
            cmd += ["--set", f"{k}={json.dumps(v) if isinstance(v, str) else v}"]
    t0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=str(ROOT),
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), preexec_fn=set_pdeathsig)
    res: dict[str, Any] = {"tag": tag, "engine": engine, "sets": sets, "rc": p.returncode,
                           "loadavg_after": os.getloadavg(),
                           "wall_s": round(time.monotonic() - t0, 1), "cmd": " ".join(cmd)}
    mpath = out_dir / "metrics.json"
    if mpath.exists():
        m = json.loads(mpath.read_text())
        res["metrics"] = metrics_summary(m)
        res["metrics_keys"] = sorted(m)
    else:
        res["stderr"] = p.stderr[-800:]
    return res


def _swarm_row(ms: list[dict[str, Any]]) -> dict[str, Any]:
    """Median (and range) over runs of the formation metrics that loss moves."""
    import statistics as stt
    out: dict[str, Any] = {"runs": len(ms)}
    for k in ("convergence_time_s", "mean_deviation_m", "mean_deviation_clear_m",
              "max_deviation_clear_m", "stale_fraction"):
        xs = [m[k] for m in ms if isinstance(m.get(k), (int, float))]
        out[k] = {"median": round(stt.median(xs), 4), "min": round(min(xs), 4),
                  "max": round(max(xs), 4), "n": len(xs)} if xs else None
    return out


def part_swarm(scratch: Path, quick: bool, presets: dict[str, Any], prefix: str) -> dict[str, Any]:
    dur = 20.0
    out: dict[str, Any] = {"netns": [], "inproc": [], "realtime_fault_layer": []}
    plan = [(0, 1), (5, 1)] if quick else [(0, 2), (1, 1), (5, 3), (10, 1), (20, 1)]
    for loss, reps in plan:
        for rep in range(reps):
            failed = []
            for k in range(2):  # one retry: a run can fail at its end on a loaded host
                tag = f"netns-k{loss}-r{rep}" + (f"-retry{k}" if k else "")
                r = run_netns_swarm(tag, loss, scratch, dur, prefix)
                if r.get("rc") == 0 and "metrics" in r:
                    break
                failed.append({k2: r.get(k2) for k2 in ("tag", "rc", "wall_s", "tail")})
            r["failed_attempts"] = failed
            m = r.get("metrics", {})
            print(f"{r['tag']}: rc {r.get('rc')} convergence {m.get('convergence_time_s')} s, "
                  f"mean deviation clear {m.get('mean_deviation_clear_m')} m, leader-state "
                  f"latency {m.get('runtime', {}).get('leader_state_latency_us')}", flush=True)
            out["netns"].append(r)
    seeds = (1,) if quick else (1, 2, 3)
    fit = presets.get("tcp-5-both-links", {}).get("preset")
    cases: list[tuple[str, dict[str, Any]]] = [("clean", {}), ("loss-5", {"faults.loss": 0.05}),
                                               ("loss-20", {"faults.loss": 0.2})]
    for key in ("tcp-5-both-links", "tcp-20-both-links"):
        if key in presets:
            cases.append((f"preset-{key}", {f"faults.{k}": v for k, v in
                                            presets[key]["preset"].items()}))
    if fit and fit.get("loss", 0) > 0:  # the stalls' share, scaled: which fits the swarm?
        for scale in (0.0, 0.25, 0.5):
            pr = dict(fit, loss=round(fit["loss"] * scale, 4))
            if pr["loss"] == 0:
                pr.pop("loss_model", None)
                pr.pop("mean_burst", None)
            cases.append((f"preset-tcp-5-both-links-stalls-x{scale}",
                          {f"faults.{k}": v for k, v in pr.items()}))
    for tag, sets in cases:
        for seed in seeds:
            r = run_inproc(f"inproc-{tag}-s{seed}", scratch, dur, sets | {"seed": seed})
            r["case"] = tag
            out["inproc"].append(r)
        row = _swarm_row([r["metrics"] for r in out["inproc"] if r.get("case") == tag
                          and "metrics" in r])
        print(f"inproc {tag}: {json.dumps(row)}", flush=True)
    rt_cases = [("loss-5", {"faults.loss": 0.05})]
    if fit:
        rt_cases.append(("preset-tcp-5-both-links",
                         {f"faults.{k}": v for k, v in fit.items()}))
    for tag, sets in rt_cases:
        r = run_inproc(f"realtime-{tag}", scratch, dur, sets, engine="realtime")
        r["case"] = tag
        m = r.get("metrics", {})
        print(f"realtime {tag}: rc {r['rc']} convergence {m.get('convergence_time_s')} s, mean "
              f"deviation clear {m.get('mean_deviation_clear_m')} m", flush=True)
        out["realtime_fault_layer"].append(r)
    out["summary"] = {
        "netns": {f"k{loss}": _swarm_row([r["metrics"] for r in out["netns"]
                                          if r["kernel_loss_pct"] == loss and "metrics" in r])
                  | {"failed_runs": sum(1 for r in out["netns"] if r["kernel_loss_pct"] == loss
                                        and "metrics" not in r)}
                  for loss, _ in plan},
        "inproc": {tag: _swarm_row([r["metrics"] for r in out["inproc"]
                                    if r.get("case") == tag and "metrics" in r])
                   for tag, _ in cases}}
    return out


# ---------------------------------------------------------------------- main
def netem_check() -> str:
    """Whether this kernel has netem: a veth in a throw-away namespace, netem on it."""
    ns = f"kf{os.getpid()}-probe"
    try:
        sh("ip", "netns", "add", ns)
        sh("ip", "-n", ns, "link", "add", "vx0", "type", "veth", "peer", "name", "vx1")
        r = sh("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "vx0", "root", "netem",
               "delay", "10ms", check=False)
        return "netem available" if r.returncode == 0 else \
            f"no netem: `tc qdisc add dev vx0 root netem delay 10ms` -> {r.stderr.strip()}"
    finally:
        sh("ip", "netns", "del", ns, check=False)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer conditions, 250 messages each")
    ap.add_argument("--part", action="append", choices=("bare", "udp", "swarm", "fit"),
                    help="default: bare, udp, swarm; fit: only fit the presets again from the "
                    "stored bare results (no measurement)")
    ap.add_argument("--n", type=int, help="messages per condition (default 600 in bare, 400 in udp; quick 250)")
    ap.add_argument("--only", help="regex: run only the bare/udp conditions it matches")
    ap.add_argument("--out", type=Path, default=RESULTS)
    a = ap.parse_args()
    global ONLY
    ONLY = re.compile(a.only) if a.only else None
    parts = a.part or ["bare", "udp", "swarm"]
    n = a.n or (250 if a.quick else 600)
    if os.geteuid() != 0:
        sys.exit("kernel_faults: needs root (network namespaces, nftables)")
    for tool in ("ip", "nft", "tc"):
        if not shutil.which(tool):
            sys.exit(f"kernel_faults: needs {tool} (apt-get install -y iproute2 nftables)")
    prefix = f"kf{os.getpid()}"
    net = Net(prefix, SUBNET, 3)
    scratch = Path(tempfile.mkdtemp(prefix=f"kernel-faults-{os.getpid()}-", dir="/tmp"))
    print(f"logs in {scratch}", flush=True)

    def on_signal(sig: int, _frame: Any) -> None:
        raise SystemExit(128 + sig)

    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        signal.signal(sig, on_signal)
    doc: dict[str, Any] = json.loads(a.out.read_text()) if a.out.exists() else {}
    doc.setdefault("parts", {})
    started = time.time()
    try:
        doc["host"] = {"kernel": platform.release(), "python": platform.python_version(),
                       "cpus": os.cpu_count(), "netem": netem_check(),
                       "nft": sh("nft", "--version").stdout.strip()}
        import importlib.metadata as md
        doc["host"]["eclipse-zenoh"] = md.version("eclipse-zenoh")
        print(doc["host"]["netem"], flush=True)
        if "bare" in parts or "udp" in parts:
            net.build()
        if "bare" in parts:
            res = part_bare(net, scratch, a.quick, n)
            doc["parts"]["bare"] = {"n": n, "rate_hz": 50.0, "quick": a.quick,
                                    "when": time.strftime("%Y-%m-%d %H:%M:%S"), "results": res}
            doc["presets"] = presets_from(res)
        if "fit" in parts and "bare" not in parts:
            doc["presets"] = presets_from(doc["parts"]["bare"]["results"])
        if "bare" in parts or "fit" in parts:
            for k, v in doc["presets"].items():
                c = v["check"]
                print(f"preset {k}: {v['preset']}\n    AoI p99/max ms measured "
                      f"{(c['measured']['aoi_ms'] or {}).get('p99')}/"
                      f"{(c['measured']['aoi_ms'] or {}).get('max')}, model "
                      f"{c['model']['aoi_ms'].get('p99')}/{c['model']['aoi_ms'].get('max')}, "
                      f"naive faults.loss {v['naive']['aoi_ms'].get('p99')}/"
                      f"{v['naive']['aoi_ms'].get('max')}"
                      + (f", HOL model {v['tcp_model']['model']['aoi_ms'].get('p99')}/"
                         f"{v['tcp_model']['model']['aoi_ms'].get('max')}; ages p50/p90/p99"
                         f" measured {[v['tcp_model']['measured'][q] for q in ('p50', 'p90', 'p99')]}"
                         f" HOL model {[v['tcp_model']['model'][q] for q in ('p50', 'p90', 'p99')]}"
                         f"; faults.hol* from the stalls {v['tcp_model']['hol_fit']}"
                         if "tcp_model" in v else ""), flush=True)
        if "udp" in parts:
            n_udp = a.n or (250 if a.quick else 400)
            res = part_udp(net, scratch, a.quick, n_udp)
            doc["parts"]["udp"] = {"n": n_udp, "rate_hz": 50.0, "quick": a.quick,
                                   "when": time.strftime("%Y-%m-%d %H:%M:%S"), "results": res}
        net.teardown()
        if "swarm" in parts:
            doc["parts"]["swarm"] = part_swarm(scratch, a.quick, doc.get("presets", {}),
                                               f"{prefix}s") | {
                "when": time.strftime("%Y-%m-%d %H:%M:%S"), "quick": a.quick}
    finally:
        for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
            signal.signal(sig, signal.SIG_IGN)  # the clean-up must not be cut short
        for c in list(CHILDREN):
            with contextlib.suppress(Exception):
                c.stop(grace_s=3.0)
        left = net.teardown()
        left += Net(f"{prefix}s", SWARM_SUBNET, 3).teardown()  # netns.sh cleans its own too
        with contextlib.suppress(OSError):  # netns.sh's lock file of our prefix (it keeps it)
            Path(f"/run/lock/swarm-netns-{prefix}s.lock").unlink()
        if left:
            print(f"removed namespaces: {' '.join(left)}", file=sys.stderr)
        doc["elapsed_s_last"] = round(time.time() - started, 1)
        doc["logs_last"] = str(scratch)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {a.out}", flush=True)
    if doc.get("presets") and a.out == RESULTS:  # the README's table: each preset beside its measurement
        import preset_check
        preset_check.main([])
    return 0


def worker_main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--role", choices=("router", "pub", "sub"), required=True)
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--over", default="{}")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--express", action="store_true")
    ap.add_argument("--reliability", choices=("BEST_EFFORT", "RELIABLE"))
    ap.add_argument("--match-timeout-s", type=float, default=10.0)
    a = ap.parse_args()
    global PROTO_OUT
    PROTO_OUT = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)  # zenoh logs to stdout: into the log file with stderr
    import zenoh
    zenoh.init_log_from_env_or("warn")
    return {"router": role_router, "pub": role_pub, "sub": role_sub}[a.role](a)


if __name__ == "__main__":
    sys.exit(worker_main() if "--role" in sys.argv else main())
