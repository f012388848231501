"""Which blocks carry a run's working log, and what the reference's pseudo-queries say of them.

The learnt block weights (``model.weighting: learnt``) are fitted on the reference alone: each
reference view is matched against the views more than ``model.learn_window`` away, its true
places those within ``evaluate.radius_m`` (``learn_pairs: apart``).  When fusion falls below a
single block on a log, the first question is whether the reference ranks the blocks as the
working log does.  For every block of the run's FIM this prints

  * its learnt weight and its weighted spread (the median over working views of the standard
    deviation of w_b · log P_b over the places: how many nats the block moves eq. 4 by);
  * recall@1 of the block alone on the working views (the run's ground truth) and on the
    reference's pseudo-queries (the ``apart`` rule above);

and recall@1 of all blocks under the learnt weights.  Eq. 4 here scores each place by its main
component (``adapt_weights`` and the geometric verification left out), as the weight search does.

``--ceiling`` also searches the weights on the working log's own ground truth (coordinate ascent on
recall@1 over a grid of powers of two, and 0, from the learnt weights and from each block alone):
the best any weighting of these blocks can do on this log, fitted on the very views it is scored
on.  Where the ceiling is close to the best block alone, the blocks do not complement each other
on the log and no weighting rule can lift fusion above that block; a new kind of evidence can.

    .venv/bin/python scripts/block_weights.py -c configs/laser-log.yaml -o runs/results/fhw \\
        --set dataset.path=../shared/datasets/laser/fhw-corrected.log.gz --set dataset.split=0.5

The run directory's FIM is brought up to date first (the stages' own cache check); the model is
fitted here from the config, as train-em does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bmmplace import config, schema  # noqa: E402
from bmmplace.evaluation.metrics import recall_at_k  # noqa: E402
from bmmplace.model.calibration import ReferenceTruth, block_log_likelihoods, main_components  # noqa: E402
from bmmplace.model.posterior import sparse_z  # noqa: E402
from bmmplace.pipeline import Context, RunLock, run_all  # noqa: E402
from bmmplace.stages.build_fim import read_fim  # noqa: E402
from bmmplace.stages.evaluate import load_truth  # noqa: E402
from bmmplace.stages.train_em import fit_model  # noqa: E402


def recall_at_1(S: np.ndarray, truth: np.ndarray, allowed: np.ndarray | None = None) -> float:
    """``metrics.recall_at_k`` at k = 1, among the ``allowed`` places only (the others neither
    rank nor count as true)."""
    if allowed is not None:
        S = np.where(allowed, S, -np.inf)
        truth = truth & allowed
    return recall_at_k(S, truth, 1)


def weighted_spread(w: float, P: np.ndarray) -> float:
    """Median over rows of the standard deviation of w · P over the places (nats)."""
    return float(np.median(w * P.std(axis=1))) if P.size else float("nan")


def block_table(Pq, Pr, const, weights, truth_q, truth_r, allowed_r) -> list[dict]:
    """One row per block (``Pq``/``Pr``: per-block views × places log-likelihoods) and one for all."""
    rows = []
    for b, (q, r) in enumerate(zip(Pq, Pr)):
        rows.append(
            {
                "block": b,
                "weight": float(weights[b]),
                "spread": weighted_spread(weights[b], q),
                "working": recall_at_1(q + const, truth_q),
                "reference": recall_at_1(r + const, truth_r, allowed_r),
            }
        )
    fused_q = const + sum(w * q for w, q in zip(weights, Pq))
    fused_r = const + sum(w * r for w, r in zip(weights, Pr))
    rows.append(
        {
            "block": "all",
            "weight": float("nan"),
            "spread": weighted_spread(1.0, fused_q - const),
            "working": recall_at_1(fused_q, truth_q),
            "reference": recall_at_1(fused_r, truth_r, allowed_r),
        }
    )
    return rows


CEILING_GRID = np.concatenate(([0.0], 2.0 ** np.arange(-14, 5)))


def weight_ceiling(Pq, const, truth, starts, grid=CEILING_GRID, sweeps: int = 4) -> tuple[float, np.ndarray]:
    """The best recall@1 of ``const + sum_b w_b Pq[b]`` found by coordinate ascent over ``grid``
    from each of ``starts`` (weight vectors): one block's weight changes at a time, a change is
    kept only if recall@1 rises, until a sweep changes nothing (at most ``sweeps``).  Returns
    (recall@1, weights); a lower bound of the true maximum, the search being local."""
    Pq = np.asarray(Pq, dtype=np.float64)
    truth = np.asarray(truth, bool)

    def score(w):
        return recall_at_1(const + np.tensordot(w, Pq, axes=1), truth)

    best, best_w = -1.0, None
    for w0 in starts:
        w = np.asarray(w0, dtype=np.float64).copy()
        cur = score(w)
        for _ in range(sweeps):
            moved = False
            for b in range(len(w)):
                for g in grid:
                    if g == w[b]:
                        continue
                    v = w.copy()
                    v[b] = g
                    if not v.any():
                        continue
                    r = score(v)
                    if r > cur + 1e-12:
                        w, cur, moved = v, r, True
            if not moved:
                break
        if cur > best:
            best, best_w = cur, w
    return best, best_w


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-c", "--config", type=Path, default=None)
    ap.add_argument("-o", "--out", type=Path, required=True, help="the run directory")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument(
        "--ceiling", action="store_true", help="also the best weighting on the working log's own ground truth"
    )
    args = ap.parse_args()
    cfg = config.load(args.config, args.sets)
    ctx = Context(cfg, args.out, progress=False)
    with RunLock(ctx.run_dir):  # as the command line: no other run writes the directory meanwhile
        run_all(ctx, until="build-fim")
        with schema.open_artifact(ctx.path("build-fim"), "fim") as f:
            d = read_fim(f)
    X, Xq = d["fim"].T.tocsr(), d["working"].T.tocsr()
    model, cal, Z = fit_model(
        X, np.asarray(d["feature_block"], dtype=object), cfg, d["place_poses"], place_sequence=d["place_sequence"]
    )
    truth_q, source = load_truth(ctx, d["query_ids"], d["place_ids"])
    if truth_q is None:
        sys.exit(f"Error: {args.out}: the run has no ground truth (set dataset.ground_truth or give poses)")
    cols, const = main_components(model, sparse_z(Z, 1e-10))
    Pq = [L[:, cols] for L in block_log_likelihoods(model, Xq)]
    Pr = [L[:, cols] for L in block_log_likelihoods(model, X)]
    n = X.shape[0]
    window = int(cfg["model"]["learn_window"])
    rt = ReferenceTruth(n, window=window, place_poses=d["place_poses"], radius_m=cfg["evaluate"]["radius_m"])
    idx = np.arange(n)
    # learn_pairs apart: by pose, a view is matched against the views more than the window away;
    # without poses its true places are the window itself, so only the view is left out.
    gap = np.abs(idx[:, None] - idx[None, :])
    allowed = gap > window if rt.source == "poses" else gap > 0
    truth_r = rt.true_places(idx)
    rows = block_table(Pq, Pr, const, np.asarray(cal.block_weights, float), np.asarray(truth_q, bool), truth_r, allowed)
    labels = list(model.block_labels_) + ["all blocks (learnt weights)"]
    print(f"{args.out}: {Xq.shape[0]} working views, {n} reference places; truth {source}, reference {rt.source}")
    print(f"{'block':28s} {'weight':>8s} {'spread':>8s} {'working r@1':>12s} {'reference r@1':>14s}")
    for lab, r in zip(labels, rows):
        print(f"{lab:28s} {r['weight']:8.4f} {r['spread']:8.2f} {r['working']:12.3f} {r['reference']:14.3f}")
    if args.ceiling:
        nb = len(Pq)
        starts = [np.asarray(cal.block_weights, float)] + [np.eye(nb)[b] for b in range(nb)]
        best, w = weight_ceiling(Pq, const, np.asarray(truth_q, bool), starts)
        alone = max(r["working"] for r in rows[:-1])
        print(f"ceiling (weights fitted on the working truth): recall@1 {best:.3f} (best block alone {alone:.3f})")
        print("  weights: " + ", ".join(f"{lab} {v:.3g}" for lab, v in zip(model.block_labels_, w)))


if __name__ == "__main__":
    main()
