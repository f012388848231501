"""Maps for nightly runs on a real laser log (default: Killian Court), through the command line.

Two figures, each against a reference measured in the same run:

* nightly: a map of the first half, the second half matched against it (``run --map``), timed
  against today's combined run of the same halves; and the largest difference of their
  ``log_posterior`` (the two must agree).
* growth: a map of the first third, extended with the second third (``map extend``), the last
  third matched against it — recall@1 and AUC-PR against a map built from scratch from the first
  two thirds, and the time of the extend against that rebuild.

Peers are off (``evaluate.peers=[]``) in every run: they are baselines, not the pipeline's cost.

    python scripts/bench_maps.py                       # killian, into bench_out/maps
    python scripts/bench_maps.py --log ../shared/datasets/laser/intel-corrected.log.gz
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BMM = [str(Path(sys.executable).parent / "bmmplace")]


def bmm(*args: str) -> float:
    """Run one bmmplace command; its wall time in seconds."""
    t0 = time.perf_counter()
    res = subprocess.run([*BMM, *args], capture_output=True, text=True)
    if res.returncode != 0:
        sys.stderr.write(res.stderr[-3000:])
        raise SystemExit(f"bmmplace {' '.join(args)} failed ({res.returncode})")
    return time.perf_counter() - t0


def metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


def log_posterior(run: Path) -> np.ndarray:
    with h5py.File(run / "matches.h5", "r") as f:
        return f["log_posterior"][()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default=str(ROOT.parent / "shared" / "datasets" / "laser" / "killian.g2o.gz"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "laser-log.yaml"))
    ap.add_argument("--out", default=str(ROOT / "bench_out" / "maps"))
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra config overrides")
    ap.add_argument("--parts", default="nightly,growth", help="which figures: nightly, growth or both")
    args = ap.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    base = ["-q", "-c", args.config, "--set", f"dataset.path={args.log}", "--set", "evaluate.peers=[]"]
    for s in args.sets:
        base += ["--set", s]

    def sets(*extra: str) -> list[str]:
        return [*base, *[x for e in extra for x in ("--set", e)]]

    print(f"log: {args.log}")
    parts = args.parts.split(",")
    if "nightly" in parts:
        nightly(out, sets)
    if "growth" in parts:
        growth(out, sets)
    return 0


def nightly(out: Path, sets) -> None:
    """A map of the first half, the second half matched against it, against the combined run."""
    t_comb = bmm("run", *sets("dataset.split=0.5"), "-o", str(out / "combined"))
    t_build = bmm("map", "build", *sets("dataset.split=0.5"), "-o", str(out / "map-half"))
    t_night = bmm("run", *sets("dataset.split=0.5"), "--map", str(out / "map-half"), "-o", str(out / "night"))
    diff = float(np.max(np.abs(log_posterior(out / "combined") - log_posterior(out / "night"))))
    mc, mn = metrics(out / "combined"), metrics(out / "night")
    print("nightly (map of the first half, second half matched):")
    print(f"  combined run        {t_comb:8.1f} s   recall@1 {mc['recall_at_1']:.3f}  AUC-PR {mc['auc_pr']:.3f}")
    print(f"  map build (once)    {t_build:8.1f} s")
    print(f"  nightly run --map   {t_night:8.1f} s   recall@1 {mn['recall_at_1']:.3f}  AUC-PR {mn['auc_pr']:.3f}")
    print(f"  nightly / combined  {t_night / t_comb:8.2f}x  (target <= 0.5)")
    print(f"  max |log_posterior difference| {diff:.3g}  (target <= 1e-9)")


def growth(out: Path, sets) -> None:
    """A map of the first third extended with the second, against one built from the first two thirds."""
    third, two = "0.3333333333333333", "0.6666666666666666"
    bmm("map", "build", *sets(f"dataset.split={third}"), "-o", str(out / "map-grown"))
    bmm(
        "run",
        *sets(f"dataset.split={third}", f"dataset.split_end={two}"),
        "--map",
        str(out / "map-grown"),
        "-o",
        str(out / "second-third"),
    )
    t_extend = bmm("map", "extend", "-q", str(out / "map-grown"), "--from", str(out / "second-third"))
    t_rebuild = bmm("map", "build", *sets(f"dataset.split={two}"), "-o", str(out / "map-scratch"))
    for name in ("grown", "scratch"):
        bmm("run", *sets(f"dataset.split={two}"), "--map", str(out / f"map-{name}"), "-o", str(out / f"last-{name}"))
    mg, ms = metrics(out / "last-grown"), metrics(out / "last-scratch")
    print("growth (map of the first third + the second third, last third matched):")
    print(f"  extended map        recall@1 {mg['recall_at_1']:.3f}  AUC-PR {mg['auc_pr']:.3f}")
    print(f"  map from scratch    recall@1 {ms['recall_at_1']:.3f}  AUC-PR {ms['auc_pr']:.3f}")
    print(
        f"  differences         recall@1 {mg['recall_at_1'] - ms['recall_at_1']:+.3f}  "
        f"AUC-PR {mg['auc_pr'] - ms['auc_pr']:+.3f}  (target within 0.02)"
    )
    print(f"  extend {t_extend:.1f} s vs rebuild {t_rebuild:.1f} s: {t_extend / t_rebuild:.2f}x")


if __name__ == "__main__":
    sys.exit(main())
