"""Recall@1 and AUC-PR of every model option, on and off, on the real data sets.

Each row changes one option from the defaults (``bmmplace/default.yaml``): method em / vb,
prior uniform / sequence, noise estimated / none, weighting none / per-bit / learnt.  The
FIM of each data set is read from its run directory, after the pipeline has brought it up to
date there (the stages' own cache check: missing or stale artifacts are rebuilt); train-em,
match and evaluate run in this process through the stages' own code (``train_em.fit_model``,
``match.match_config``), and p_new enters the scores only when ``evaluate.use_p_new`` says so.

Also printed:
  * p_new: the AUC of p_new separating working views with no true place from those with one
    (pose truth only; 0.5 = no better than chance, 1 = every new view above every seen one);
  * scarce reference data: EM against VB when only every s-th reference view is kept
    (the binary features and their databases stay those of the full run).

    .venv/bin/python scripts/eval_model_options.py --out runs/m/model_options.md
    .venv/bin/python scripts/eval_model_options.py --datasets intel sample --out /tmp/t.md
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bmmplace import config, schema  # noqa: E402
from bmmplace.evaluation.metrics import evaluate_matches  # noqa: E402
from bmmplace.pipeline import Context, run_all  # noqa: E402
from bmmplace.stages.build_fim import read_fim  # noqa: E402
from bmmplace.stages.evaluate import load_truth  # noqa: E402
from bmmplace.stages.match import match_config  # noqa: E402
from bmmplace.stages.train_em import fit_model  # noqa: E402

SHARED = ROOT.parent / "shared" / "datasets"
DATASETS = {
    "intel": ("configs/laser-log.yaml", [f"dataset.path={SHARED}/laser/intel-corrected.log.gz"]),
    "aces": ("configs/laser-log.yaml", [f"dataset.path={SHARED}/laser/aces-corrected.log.gz"]),
    "killian": ("configs/laser-log.yaml", [f"dataset.path={SHARED}/laser/killian.g2o.gz"]),
    "campus": (
        "configs/image-folders.yaml",
        [
            f"dataset.reference={SHARED}/images/campus",
            f"dataset.working={SHARED}/images/campus/holdout",
            f"dataset.ground_truth={SHARED}/images/campus/ground_truth.csv",
        ],
    ),
    "sample": ("configs/sample.yaml", []),
}
# (row name, overrides of the model / match sections); the first row is the defaults.
OPTIONS = [
    ("defaults", {}, {}),
    ("method vb", {"method": "vb"}, {}),
    ("prior sequence", {}, {"prior": "sequence"}),
    ("noise none", {"noise": "none"}, {}),
    ("noise estimated", {"noise": "estimated"}, {}),
    ("weighting none", {"weighting": "none"}, {}),
    ("weighting per-bit", {"weighting": "per-bit"}, {}),
    ("weighting learnt", {"weighting": "learnt"}, {}),
]


def auc_roc(score, positive) -> float | None:
    """P(score of a positive > score of a negative), ties counted half (Mann-Whitney U)."""
    pos = np.asarray(positive, bool)
    if pos.all() or not pos.any():
        return None
    vals, inv = np.unique(score, return_inverse=True)
    cnt = np.bincount(inv)
    mid = np.cumsum(cnt) - (cnt - 1) / 2.0  # average rank of each distinct value
    r_pos = mid[inv][pos].sum()
    n_p, n_n = pos.sum(), (~pos).sum()
    return float((r_pos - n_p * (n_p + 1) / 2) / (n_p * n_n))


def load(name: str, runs: Path):
    cfg_file, sets = DATASETS[name]
    cfg = config.load(ROOT / cfg_file, sets)
    ctx = Context(cfg=cfg, run_dir=runs / name, progress=False)
    ctx.run_dir.mkdir(parents=True, exist_ok=True)
    run_all(ctx, until="build-fim")  # skips what is up to date, rebuilds what is stale
    with schema.open_artifact(ctx.path("build-fim"), "fim") as f:
        d = read_fim(f)
    truth, source = load_truth(ctx, d["query_ids"], d["place_ids"])
    X = d["fim"].T.tocsr()
    Q = d["working"].T.tocsr()
    return cfg, X, Q, np.asarray(d["feature_block"], dtype=object), np.asarray(truth, bool), source, d["place_poses"]


def fit_match(cfg, X, Q, blocks, model_over, match_over, place_poses=None):
    run_cfg = {**cfg, "model": {**cfg["model"], **model_over}, "match": {**cfg["match"], **match_over}}
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m, cal, Z = fit_model(X, blocks, run_cfg, place_poses)
    t_fit = time.perf_counter() - t0
    out = cal.match(m, Z, Q, match_config(run_cfg, X.shape[0], place_poses))
    return out, t_fit


def score(out, truth, cfg, source):
    radius = cfg["evaluate"]["radius_m"] if source.startswith("poses") else None
    p_new = out["p_new"] if cfg["evaluate"]["use_p_new"] else None
    met = evaluate_matches(out["log_posterior"], truth, p_new=p_new, radius_m=radius)
    return met["recall_at_1"], met["auc_pr"]


def fmt(x):
    return "–" if x is None else f"{x:.3f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--datasets", nargs="+", default=list(DATASETS), choices=list(DATASETS))
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "m", help="run directories, one per data set")
    ap.add_argument("--out", type=Path, required=True, help="Markdown file for the tables")
    ap.add_argument(
        "--strides", type=int, nargs="+", default=[8, 32], help="scarce data: keep every s-th reference view"
    )
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    os.chdir(ROOT)
    res, times, pnew, scarce = {}, {}, {}, {}
    for name in args.datasets:
        cfg, X, Q, blocks, truth, source, poses = load(name, args.runs)
        print(f"{name}: {X.shape[0]} places, {Q.shape[0]} working views, {X.shape[1]} bits, truth {source}", flush=True)
        for row, mo, mm in OPTIONS:
            out, t_fit = fit_match(cfg, X, Q, blocks, mo, mm, poses)
            res[row, name] = score(out, truth, cfg, source)
            times[row, name] = t_fit
            if row == "defaults" and source.startswith("poses"):
                pnew[name] = auc_roc(out["p_new"], ~truth.any(axis=1))
            print(
                f"  {row:18s} recall@1 {fmt(res[row, name][0])}  AUC-PR {fmt(res[row, name][1])}  fit {t_fit:.1f} s",
                flush=True,
            )
        for s in args.strides:
            keep = np.arange(0, X.shape[0], s)
            if keep.size < 3:
                continue
            for method in ("em", "vb"):
                out, _ = fit_match(
                    cfg, X[keep], Q, blocks, {"method": method}, {}, None if poses is None else poses[keep]
                )
                scarce[name, s, method] = score(out, truth[:, keep], cfg, source) + (keep.size,)
    names = args.datasets
    lines = [
        "## Model options (one change from the defaults per row): recall@1 / AUC-PR",
        "",
        "| option | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for row, _, _ in OPTIONS:
        cells = [f"{fmt(res[row, n][0])} / {fmt(res[row, n][1])}" for n in names]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Fit time (s) of train-em: "
        + ", ".join(
            f"{n}: none {times['weighting none', n]:.1f}, learnt {times['weighting learnt', n]:.1f}" for n in names
        ),
    ]
    if pnew:
        lines += [
            "",
            "## p_new: AUC separating working views without a true place from those with one",
            "",
            "| data set | AUC |",
            "|---|---|",
        ] + [f"| {n} | {fmt(v)} |" for n, v in pnew.items()]
    if scarce:
        lines += [
            "",
            "## Scarce reference data: every s-th reference view kept, EM vs VB (recall@1 / AUC-PR)",
            "",
            "| data set | s | places | em | vb |",
            "|---|---|---|---|---|",
        ]
        for n in names:
            for s in args.strides:
                if (n, s, "em") in scarce:
                    e, v = scarce[n, s, "em"], scarce[n, s, "vb"]
                    lines.append(f"| {n} | {s} | {e[2]} | {fmt(e[0])} / {fmt(e[1])} | {fmt(v[0])} / {fmt(v[1])} |")
    text = "\n".join(lines) + "\n"
    print("\n" + text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)


if __name__ == "__main__":
    main()
