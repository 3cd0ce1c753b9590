"""What one control step of an agent batch costs, by batch size (issue 12): the batch of
one of an agent process, seven composed (hex-straight) and deep-V groups, every member
holding its leaders' states, no obstacle sensed, realtime parameters (leader-state ages
tracked). Medians of ``--repeat`` rounds of ``--number`` steps each, one process.

    PYTHONPATH=. python bench/bench_step.py
"""

from __future__ import annotations

import argparse
import statistics
import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarm.core.config import load_scenario  # noqa: E402
from swarm.core.enums import Engine  # noqa: E402
from swarm.core.messages import StateMsg  # noqa: E402
from swarm.runtime.agent_node import batch_for  # noqa: E402

# (label, scenario, formation override, members as formation indices)
CASES = [("1 follower of hex-straight", "hex-straight", None, [1]),
         ("1 two-leader follower of hex-straight", "hex-straight", None, [6]),
         ("7 (hex-straight, all)", "hex-straight", None, list(range(7))),
         ("75 of v:150", "v-straight", 'formation="v:150"', list(range(1, 76))),
         ("251 of v:500", "v-straight", 'formation="v:500"', list(range(251, 502)))]


def step_us(scenario: str, formation: str | None, members: list[int], number: int, repeat: int) -> float:
    s = load_scenario(scenario, [formation] if formation else [])
    f = s.flight_formation
    b = batch_for(s, f, members, Engine.REALTIME)
    for uid in f.ids:  # every member holds its leaders' states
        b.on_leader_state(StateMsg(uav=uid, seq=1, t_s=0.0, x_m=3.0, y_m=1.0, psi_rad=0.1, a_m=0.0, mode=1),
                          now=0.0)
    n = len(members)
    b.on_pose(np.zeros((n, 2)), np.full(n, 0.05))
    times = timeit.repeat(lambda: b.step(now=0.1), number=number, repeat=repeat)
    return statistics.median(times) / number * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--number", type=int, default=1000, help="steps per round")
    ap.add_argument("--repeat", type=int, default=7, help="rounds (the median is quoted)")
    a = ap.parse_args()
    print("| batch | step, us (median) | per member, us |")
    print("| --- | ---: | ---: |")
    for label, scen, form, members in CASES:
        us = step_us(scen, form, members, a.number, a.repeat)
        print(f"| {label} | {us:.1f} | {us / len(members):.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
