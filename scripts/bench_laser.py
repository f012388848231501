"""Benchmark: laser log reading and laser feature extraction on killian.g2o.gz (3,873 scans).

Prints scans per second on one core (median of repeats) for the reader, the extraction and the
binarisation, and the extraction's ratio to the 500 scans/s target; and the rendered reference
views (``extract.laser.render``, every scan of the log as the reference): views per second and
the time they add to the extraction (rendering them, then extracting their features as well).

    .venv/bin/python scripts/bench_laser.py [--repeats 5] [--log PATH]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

TARGET = 500.0  # scans per second, laser feature extraction


def main() -> int:
    default = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "laser" / "killian.g2o.gz"
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=default)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # one core
    from bmmplace import config
    from bmmplace.features.laser import extract_laser_features, laser_bits
    from bmmplace.features.render import render_reference
    from bmmplace.io.laserlog import read_laser_log

    if not args.log.exists():
        print(f"{args.log}: not found (give --log)", file=sys.stderr)
        return 1
    cfg = config.defaults()
    ext, binz = cfg["extract"]["laser"], cfg["binarise"]["laser"]

    # The rendered views at the config's offsets, or at 180 deg when it renders none (the default).
    rcfg = {**ext["render"], "headings_deg": ext["render"]["headings_deg"] or [180.0]}
    t_read, t_ext, t_bits, t_render = [], [], [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        log = read_laser_log(args.log)
        t1 = time.perf_counter()
        feats = extract_laser_features(log.ranges, log.angles, log.max_range, ext)
        t2 = time.perf_counter()
        laser_bits(feats, binz)
        t3 = time.perf_counter()
        t_read.append(t1 - t0)
        t_ext.append(t2 - t1)
        t_bits.append(t3 - t2)
        render_reference(log.ranges, log.angles, log.max_range, log.poses, rcfg)
        t_render.append(time.perf_counter() - t3)
    n = log.n_scans
    med = statistics.median
    ext_rate = n / med(t_ext)
    print(f"log: {args.log.name}, {n} scans x {log.ranges.shape[1]} beams, {args.repeats} repeats (median)")
    print(f"reader:      {med(t_read):.3f} s  ({n / med(t_read):,.0f} scans/s)")
    print(
        f"extraction:  {med(t_ext):.3f} s  ({ext_rate:,.0f} scans/s)  "
        f"ratio to target {TARGET:.0f} scans/s: {ext_rate / TARGET:.2f}x"
    )
    print(f"binarise:    {med(t_bits):.4f} s  ({n / med(t_bits):,.0f} scans/s)")
    print(
        f"reader + extraction: {n / (med(t_read) + med(t_ext)):,.0f} scans/s, "
        f"ratio to target {n / (med(t_read) + med(t_ext)) / TARGET:.2f}x"
    )
    m = n * len(rcfg["headings_deg"])
    if m:
        # The rendered views' own extraction costs what a scan's does (the same code).
        extra = med(t_render) + med(t_ext) * m / n
        rate = m / med(t_render)
        print(
            f"render:      {med(t_render):.3f} s  ({rate:,.0f} views/s at {rcfg['headings_deg']} deg); "
            f"with their extraction the reference costs {(med(t_ext) + extra) / med(t_ext):.2f}x the extraction alone"
        )
    print(f"features: {len(feats['line_distance'])} long lines, {len(feats['hu'])} Hu pieces")
    return 0


if __name__ == "__main__":
    sys.exit(main())
