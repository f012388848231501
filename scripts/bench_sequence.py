"""Benchmark of the sequence prior on a route: the directed chain, fixed and learnt.

Synthetic eq. 4 scores of a working log that advances ``speed`` reference places per view (a
peak at its place, the rest 30 nats down, every fourth view also peaked at a random place).
For each size n (working views = reference places) the median over ``--repeats`` of

  * ``fixed``: the directed chain with the uniform moves of window 2 (no learning), the
    reference measured in the same run;
  * ``learnt``: Baum–Welch moves of window 2 (``match.sequence_learn_iter``);
  * ``window search``: the defaults, every candidate window up to ``sequence_window_max``
    learnt and the best by BIC;

with their ratio to ``fixed`` and recall@1 (the true place is the peak), so a change that
makes the learning dearer or the answer worse shows in one table.

    .venv/bin/python scripts/bench_sequence.py [--sizes 250 500 1000] [--speed 3] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from bmmplace.config import Config  # noqa: E402
from bmmplace.model.posterior import sequence_posteriors  # noqa: E402


def scores(n: int, speed: int, rng) -> tuple[np.ndarray, np.ndarray]:
    K = speed * n
    S = np.full((n, K), -30.0)
    place = speed * np.arange(n)
    S[np.arange(n), place] = 0.0
    decoys = np.arange(0, n, 4)
    S[decoys, rng.integers(0, K, decoys.size)] = 0.0
    return S, place


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[250, 500, 1000])
    ap.add_argument("--speed", type=int, default=3, help="reference places the working views advance per view")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    m = Config().match
    kw = {"floor": m.sequence_floor, "outlier": 0.1, "smoothing": True, "turn": m.sequence_turn, "window": 2}
    runs = {
        "fixed": None,
        "learnt": (m.sequence_learn_iter, m.sequence_learn_strength, 0),
        "window search": (m.sequence_learn_iter, m.sequence_learn_strength, m.sequence_window_max),
    }
    rng = np.random.default_rng(0)
    print(f"speed {args.speed} places per view, median of {args.repeats}")
    print(f"{'views':>6} {'places':>7} {'run':<14} {'seconds':>8} {'x fixed':>8} {'recall@1':>9} {'window':>7}")
    for n in args.sizes:
        S, place = scores(n, args.speed, rng)
        base = None
        for name, learn in runs.items():
            times, info = [], {}
            for _ in range(args.repeats):
                t = time.perf_counter()
                lp, _ = sequence_posteriors(S, np.arange(n), learn=learn, info=info, **kw)
                times.append(time.perf_counter() - t)
            sec = float(np.median(times))
            base = sec if base is None else base
            r1 = float(np.mean(lp.argmax(axis=1) == place))
            w = int(info.get("sequence_window", 2))
            print(f"{n:>6} {S.shape[1]:>7} {name:<14} {sec:>8.3f} {sec / base:>8.1f} {r1:>9.3f} {w:>7}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
