"""Benchmark of train-em on real laser logs: the cost of per-bit false-positive rates.

``model.noise_per_bit`` (default ``[laser/shape]``) gives each shape word its own channel rate,
grouped by reference frequency in half-octave steps, so the model's internals work per
(component, channel group) rather than per block.  This script measures what that costs on
real data, against one rate per block (``noise_per_bit: []``) measured in the same run on the
same FIM:

  * the FIM of each log is built once by the pipeline (extract, binarise, build-fim of
    ``configs/laser-log.yaml`` into ``--cache``; later runs reuse it by the stages' cache check);
  * the estimator's ``fit`` (EM, the defaults) is timed ``--repeats`` times each way,
    alternating, and the medians, the iterations and the number of channel groups are printed
    with the ratio per-bit / per-block.

    .venv/bin/python scripts/bench_train.py                       # intel and fhw, 3 repeats
    .venv/bin/python scripts/bench_train.py --logs aces --repeats 5
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from bmmplace import schema  # noqa: E402
from bmmplace.config import load as load_config  # noqa: E402
from bmmplace.model.base import ConvergenceWarning  # noqa: E402
from bmmplace.model.calibration import split_config  # noqa: E402
from bmmplace.model.mixture import BernoulliMixture  # noqa: E402
from bmmplace.pipeline import Context, RunLock, run_all  # noqa: E402
from bmmplace.stages.build_fim import read_fim  # noqa: E402


def find_log(shared: Path, name: str) -> Path:
    hits = sorted(p for p in (shared / "laser").glob(f"{name}*") if p.name.endswith((".log.gz", ".g2o.gz", ".log")))
    if not hits:
        sys.exit(f"Error: {shared / 'laser'}: no log named {name}* (see ../shared/datasets/README.md)")
    return hits[0]


def build_fim(log: Path, run_dir: Path) -> Path:
    """The log's FIM in ``run_dir``, brought up to date by the stages' own cache check."""
    ctx = Context(load_config(ROOT / "configs/laser-log.yaml", [f"dataset.path={log}"]), run_dir, progress=False)
    t0 = time.perf_counter()
    with RunLock(ctx.run_dir):
        run_all(ctx, until="build-fim")
    print(f"  FIM ready in {time.perf_counter() - t0:.1f} s ({ctx.path('build-fim')})")
    return ctx.path("build-fim")


def fit_once(X, blocks, est_cfg: dict, seed: int) -> tuple[float, BernoulliMixture]:
    model = BernoulliMixture.from_config(est_cfg, seed=seed)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        model.fit(X, blocks=blocks)
    return time.perf_counter() - t0, model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "datasets")
    ap.add_argument("--logs", nargs="+", default=["intel", "fhw"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", type=Path, default=ROOT / "runs" / "bench-train")
    args = ap.parse_args()
    cfg = load_config(ROOT / "configs/laser-log.yaml")
    default_pb = list(cfg["model"]["noise_per_bit"])
    print(f"train-em (EM fit) on real logs, {args.repeats} repeats, medians; per-bit = {default_pb}, per-block = []")
    ratios = []
    for name in args.logs:
        log = find_log(args.shared, name)
        print(f"{name}: {log.name}")
        with schema.open_artifact(build_fim(log, args.cache / name), "fim") as f:
            d = read_fim(f)
        X = d["fim"].T.tocsr()
        blocks = np.asarray(d["feature_block"], dtype=object)
        variants = {"per-block": [], "per-bit": default_pb}
        times = {k: [] for k in variants}
        models = {}
        for _ in range(args.repeats):
            for key, pb in variants.items():
                est, _ = split_config(dict(cfg["model"], noise_per_bit=pb))
                t, models[key] = fit_once(X, blocks, est, cfg["seed"])
                times[key].append(t)
        med = {k: statistics.median(v) for k, v in times.items()}
        for key in variants:
            m = models[key]
            print(
                f"  {key:9s}  fit {med[key]:7.2f} s (min {min(times[key]):.2f})  iterations {m.n_iter_:3d}  "
                f"channel groups {len(m.channel_fp_):3d}  {X.shape[0]} views x {X.shape[1]} bits, {X.nnz} set"
            )
        r = med["per-bit"] / med["per-block"]
        it = models["per-bit"].n_iter_ / max(1, models["per-block"].n_iter_)
        ratios.append(r)
        print(f"  per-bit / per-block: time {r:.2f}x, iterations {it:.2f}x, time per iteration {r / it:.2f}x")
    if len(ratios) > 1:
        g = float(np.exp(np.mean(np.log(ratios))))
        print(f"geometric mean of the time ratios over {len(ratios)} logs: {g:.2f}x")


if __name__ == "__main__":
    main()
