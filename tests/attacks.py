"""The attacks of issue 10, scripted: a plain zenoh client on a run's router that floods a
follower's leader key with replayed real states, or with oversized payloads.

    PYTHONPATH=. python tests/attacks.py replay|big --connect tcp/127.0.0.1:PORT --run RUN \
        [--uav 1] [--rate 20000] [--seconds 20]

Prints one JSON line: what it sent (``sent``, ``seconds``, the rate achieved).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarm.wire.transport import Keys, open_session  # noqa: E402

BIG_BYTES = 1 << 20


def capture(session, key: str, n: int = 50, timeout_s: float = 30.0) -> list[bytes]:  # type: ignore[no-untyped-def]
    """``n`` real samples of ``key`` (the ones to replay)."""
    got: list[bytes] = []
    done = threading.Event()

    def cb(sample) -> None:  # type: ignore[no-untyped-def]
        if len(got) < n:
            got.append(sample.payload.to_bytes())
            if len(got) == n:
                done.set()

    sub = session.declare_subscriber(key, cb)
    try:
        if not done.wait(timeout_s):
            raise TimeoutError(f"fewer than {n} samples on {key} in {timeout_s:g} s")
    finally:
        sub.undeclare()
    return got


def flood(session, key: str, payloads: list[bytes], rate: float, seconds: float) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """Put ``payloads`` (cyclically) on ``key`` at ``rate`` per second for ``seconds``."""
    pub = session.declare_publisher(key)
    sent = 0
    t0 = time.perf_counter()
    batch = max(1, int(rate / 200))  # a burst every 5 ms
    try:
        while True:
            now = time.perf_counter() - t0
            if now >= seconds:
                break
            due = int(rate * now)
            while sent < due:
                for _ in range(min(batch, due - sent)):
                    pub.put(payloads[sent % len(payloads)])
                    sent += 1
            time.sleep(0.002)
    finally:
        pub.undeclare()
    el = time.perf_counter() - t0
    return {"sent": sent, "seconds": round(el, 3), "rate": round(sent / el, 1)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("attack", choices=("replay", "big"))
    ap.add_argument("--connect", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--uav", type=int, default=1, help="whose state key to flood")
    ap.add_argument("--rate", type=float, default=None, help="messages per second")
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    keys = Keys(args.run)
    s = open_session(connect=[args.connect])
    try:
        key = keys.state(args.uav)
        if args.attack == "replay":
            payloads = capture(s, key)
            rate = args.rate or 20000.0
        else:
            payloads = [os.urandom(BIG_BYTES)]
            rate = args.rate or 20.0
        print("flooding " + json.dumps({"key": key, "rate": rate}), flush=True)
        res = flood(s, key, payloads, rate, args.seconds)
        print(json.dumps({"attack": args.attack, **res}), flush=True)
    finally:
        s.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
