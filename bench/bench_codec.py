"""What decoding costs (issue 12): a command batch and a pose batch of K entries (the
batched wire of a composed process), and one state, with the codec's way of making the
decoded messages (each frozen dataclass's ``__dict__`` filled at once) beside the
baseline of calling each dataclass's ``__init__``, in the same run. Medians of
``--repeat`` rounds.

    PYTHONPATH=. python bench/bench_codec.py [--entries 75,251]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import timeit
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarm.core.messages import CommandBatch, CommandReport, PoseBatch, StateMsg, WorldPose  # noqa: E402
from swarm.wire import codec  # noqa: E402


def cases(k: int) -> list[tuple[str, str, bytes, dict[str, Any]]]:
    ids = tuple(range(1, k + 1))
    cmds = tuple(CommandReport(u, 7, 0.14, 1.5, -0.2, 0.1, 1, 0.0, 10.0 + u, -2.0, 0) for u in ids)
    poses = tuple(WorldPose(u, 7, 0.14, 10.0 + u, -2.0, 0.01, 0) for u in ids)
    return [(f"command batch of {k}", "cmds", codec.encode(CommandBatch(7, 0.14, cmds)), {"group": ids}),
            (f"pose batch of {k}", "poses", codec.encode(PoseBatch(7, 0.14, poses, ())), {"group": ids})]


def median_us(kind: str, payload: bytes, kw: dict[str, Any], number: int, repeat: int) -> float:
    t = timeit.repeat(lambda: codec.decode(kind, payload, **kw), number=number, repeat=repeat)
    return statistics.median(t) / number * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--entries", default="75,251", help="entries per batch, comma-separated")
    ap.add_argument("--repeat", type=int, default=7)
    a = ap.parse_args()
    state = codec.encode(StateMsg(3, 7, 0.14, 1.5, -2.0, 0.1, 0.0, 1, (), 1))
    rows = [("one state", "state", state, {"sender": 3})]
    for k in (int(x) for x in a.entries.split(",")):
        rows += cases(k)
    ours = dict(codec._MAKE)
    baseline = {k: (lambda values, cls=cls: cls(**values)) for k, (cls, _) in codec._SPECS.items()}
    print("| message | decode, us (median) | with each dataclass's __init__, us | ratio |")
    print("| --- | ---: | ---: | ---: |")
    for label, kind, payload, kw in rows:
        number = 20000 if kind == "state" else max(20, 20000 // len(kw.get("group", (1,))))
        codec._MAKE.update(ours)
        t_ours = median_us(kind, payload, kw, number, a.repeat)
        codec._MAKE.update(baseline)
        t_base = median_us(kind, payload, kw, number, a.repeat)
        codec._MAKE.update(ours)
        print(f"| {label} | {t_ours:.1f} | {t_base:.1f} | {t_base / t_ours:.2f}x |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
