"""Benchmark: the geometric verification's alignment (``features.scanmatch.align``) on intel-corrected.log.gz.

Aligns working scans (single view: the scan alone; sequence prior: its submap of 11 scans) with
reference submaps of the same log 40 views away, with the defaults of ``match.verify`` (the
correlative search over headings × shifts, then ICP), and as a reference in the same run with
the search over headings alone (``search_m`` 0, 8 headings: ICP from no shift).  Prints the
median milliseconds per alignment of each and their ratio.

    .venv/bin/python scripts/bench_verify.py [--pairs 200] [--log PATH]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path


def main() -> int:
    default = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "laser" / "intel-corrected.log.gz"
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=default)
    ap.add_argument("--pairs", type=int, default=200)
    args = ap.parse_args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # one core
    import numpy as np

    from bmmplace import config
    from bmmplace.features import scanmatch as SM
    from bmmplace.io.laserlog import read_laser_log

    if not args.log.exists():
        print(f"{args.log}: not found (give --log)", file=sys.stderr)
        return 1
    v = config.defaults()["match"]["verify"]
    log = read_laser_log(args.log)
    n = min(log.n_scans, 2 * args.pairs + 100)
    sub = dict(grid_m=v["grid_m"])
    ref = SM.Submaps(log.ranges[:n], log.angles, log.max_range[:n], log.poses[:n], half=v["half"], **sub)
    kw = dict(iterations=v["iterations"], inlier_m=v["inlier_m"])
    searched = dict(kw, headings=v["headings"], search_m=v["search_m"], search_cell_m=v["search_cell_m"])
    plain = dict(kw, headings=8, search_m=0.0, search_cell_m=v["search_cell_m"])
    print(f"log: {args.log.name}, {args.pairs} alignments each, one core (median ms per alignment)")
    for name, half in (("single scan", 0), ("submap", v["half"])):
        work = SM.Submaps(log.ranges[:n], log.angles, log.max_range[:n], log.poses[:n], half=half, **sub)
        times = {"search": [], "headings only": []}
        scores = {"search": [], "headings only": []}
        for q in range(args.pairs):
            src, _ = work.get(q + 50)
            dst, tree = ref.get(q + 90)
            for label, opts in (("search", searched), ("headings only", plain)):
                grid = ref.grid(q + 90, opts["search_cell_m"], opts["search_m"])
                t0 = time.perf_counter()
                score = SM.align(src, tree, dst, grid=grid, **opts)[0]
                times[label].append(time.perf_counter() - t0)
                scores[label].append(score)
        a, b = (statistics.median(times[k]) * 1e3 for k in ("search", "headings only"))
        print(
            f"{name:11s}  search {a:6.1f} ms  headings only {b:6.1f} ms  ratio {a / b:.2f}x  "
            f"(mean overlap {np.mean(scores['search']):.3f} vs {np.mean(scores['headings only']):.3f})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
