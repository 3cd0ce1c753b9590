"""What receiving a sample costs a Python process, by the way it is received (issue 12).

In one session, on one router (``swarm router --insecure`` on a free loopback port): a
publisher puts K keys at 50 Hz (80-byte payloads); a subscriber with a 50 Hz asyncio
timer (as a realtime agent has) receives them

- ``callback``: a zenoh callback per sample handing it to the event loop
  (``call_soon_threadsafe``), as the agent's inbox does today;
- ``inbox``: the project's :class:`~swarm.wire.transport.Inbox`, each sample waking the
  loop (coalesced: one wake-up runs every sample waiting), as a lockstep agent's inputs;
- ``inbox-poll``: the Inbox with ``wake=False``, polled at each timer tick, as a realtime
  agent's inputs (the sample still runs a Python callback in zenoh's thread);
- ``ring``: a zenoh ``RingChannel`` per key, drained with ``try_recv`` at each timer tick
  (no Python runs in zenoh's thread, no wake-up per sample);
- ``none``: no subscription (the timer alone: the floor).

CPU of the subscriber over 10 s (getrusage), K = 4 and 20.

    PYTHONPATH=. python bench/bench_receive.py [--keys 4,20] [--seconds 10]
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PUB = r"""
import sys, time
sys.path.insert(0, sys.argv[1])
from swarm.wire.transport import open_session
ep, nkeys, secs = sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
s = open_session(connect=[ep])
pubs = [s.declare_publisher(f"rx/k{i}") for i in range(nkeys)]
payload = b"x" * 80
t0 = time.perf_counter(); j = 0
while time.perf_counter() - t0 < secs:
    j += 1
    for p in pubs:
        p.put(payload)
    time.sleep(max(0.0, t0 + j * 0.02 - time.perf_counter()))
s.close()
"""

SUB = r"""
import asyncio, resource, sys, time, zenoh
sys.path.insert(0, sys.argv[1])
from swarm.wire.transport import open_session
ep, nkeys, secs, mode = sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
s = open_session(connect=[ep])
got = [0]

async def main():
    loop = asyncio.get_running_loop()
    subs = []
    if mode == "callback":
        def handle(b):
            got[0] += 1
        def cb(sample):
            loop.call_soon_threadsafe(handle, sample.payload.to_bytes())
        subs = [s.declare_subscriber(f"rx/k{i}", cb) for i in range(nkeys)]
    elif mode in ("inbox", "inbox-poll"):  # the project's Inbox: woken per sample, or polled
        from swarm.wire.transport import Inbox
        inbox = Inbox(loop)
        def handle(key, b):
            got[0] += 1
        cb = inbox.sample_callback(handle, wake=mode == "inbox")
        subs = [s.declare_subscriber(f"rx/k{i}", cb) for i in range(nkeys)]
    elif mode == "ring":
        subs = [s.declare_subscriber(f"rx/k{i}", zenoh.handlers.RingChannel(4)) for i in range(nkeys)]
    t0 = loop.time(); j = 0
    r0 = resource.getrusage(resource.RUSAGE_SELF); w0 = time.perf_counter()
    while loop.time() - t0 < secs:
        j += 1
        await asyncio.sleep(max(0.0, t0 + j * 0.02 - loop.time()))
        if mode == "inbox-poll":
            inbox.poll()
        if mode == "ring":
            for sub in subs:
                while (smp := sub.try_recv()) is not None:
                    smp.payload.to_bytes()
                    got[0] += 1
    r1 = resource.getrusage(resource.RUSAGE_SELF); w1 = time.perf_counter()
    cpu = (r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime) / (w1 - w0) * 100
    print(f"{cpu:.2f} {got[0] / (w1 - w0):.0f}")

asyncio.run(main())
s.close()
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--keys", default="4,20")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--modes", default="none,callback,inbox,inbox-poll,ring")
    args = ap.parse_args()
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        port = so.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "swarm", "router", "--listen", ep, "--insecure"],
                              cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(3.0)  # the router up (a bench, not a test: no readiness probe needed)
        print("| receive | keys | samples/s | subscriber CPU, % of a core |")
        print("| --- | ---: | ---: | ---: |")
        for mode in args.modes.split(","):
            for k in (int(x) for x in args.keys.split(",")):
                pub = subprocess.Popen([sys.executable, "-c", PUB, str(ROOT), ep, str(k), str(args.seconds + 2)])
                time.sleep(0.5)
                out = subprocess.run([sys.executable, "-c", SUB, str(ROOT), ep, str(k), str(args.seconds), mode],
                                     capture_output=True, text=True, check=True).stdout.split()
                pub.wait()
                print(f"| {mode} | {k} | {out[1]} | {out[0]} |", flush=True)
    finally:
        router.terminate()
        router.wait()


if __name__ == "__main__":
    main()
