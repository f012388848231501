"""Evaluation of the laser blocks on the real logs: each block alone, the paper's three, all blocks.

For each log (intel, aces, killian; split 0.5, true place within ``evaluate.radius_m`` = 3 m) the
pipeline runs through ``build-fim`` in ``RUN_ROOT/<log>`` (skipping stages that are up to date),
then every subset of laser blocks is fitted, matched (eq. 4) and scored exactly as ``train-em``,
``match`` and ``evaluate`` would.  The baseline is a plain nearest neighbour on each scan's range
histogram (``range_hist``, stored by the extract stage: 40 bins of 0.5 m over 0-20 m, shares of
the valid returns) under the L1 distance, computed in the same run from ``features.h5``.

Ties: a posterior or score row whose best value is shared by several places is ranked by place
index in ``bmmplace.evaluation.metrics`` (the first place wins).  Beside that figure the table gives
``R@1 fair``, the expected recall@1 when the tied best places are drawn at random (a hit counts
the share of true places among the tied best), and ``tied``, the share of queries with a tie at
the top, so a block whose bits cannot tell places apart shows as chance, not as a lucky index 0.

    .venv/bin/python scripts/eval_laser.py [--logs intel aces killian] [--out FILE]
        [--run-root runs/eval-laser] [--set KEY=VALUE ...]

``--set`` overrides apply to every run (e.g. ``--set model.weighting=per-bit``).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "datasets" / "laser"
LOGS = {"intel": "intel-corrected.log.gz", "aces": "aces-corrected.log.gz", "killian": "killian.g2o.gz"}
PAPER = ("laser/lines", "laser/boundary", "laser/hu")
log = logging.getLogger("eval_laser")


def range_hist_l1_scores(ref_hist: np.ndarray, work_hist: np.ndarray) -> np.ndarray:
    """Similarity = minus the L1 distance between normalised range histograms (queries × places)."""
    R = np.asarray(ref_hist, np.float64)
    Q = np.asarray(work_hist, np.float64)
    R = R / np.maximum(R.sum(axis=1, keepdims=True), 1e-12)
    Q = Q / np.maximum(Q.sum(axis=1, keepdims=True), 1e-12)
    out = np.empty((len(Q), len(R)))
    for lo in range(0, len(Q), 256):
        out[lo : lo + 256] = -np.abs(Q[lo : lo + 256, None, :] - R[None, :, :]).sum(axis=2)
    return out


def fair_recall_at_1(scores: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(expected recall@1 with random tie-breaking among the best places, share of tied queries)."""
    s = np.where(np.isnan(scores), -np.inf, np.asarray(scores, np.float64))
    t = np.asarray(truth, bool)
    has = t.any(axis=1)
    top = s == s.max(axis=1, keepdims=True)
    n_top = top.sum(axis=1)
    hit = (top & t).sum(axis=1) / np.maximum(n_top, 1)
    return float(hit[has].mean()), float((n_top[has] > 1).mean())


def subsets(blocks: list[str]) -> list[tuple[str, tuple[str, ...]]]:
    """Each laser block alone, the paper's three, and all blocks together."""
    out = [(b.split("/", 1)[1], (b,)) for b in blocks]
    if all(b in blocks for b in PAPER):
        out.append(("paper's three (lines+boundary+hu)", PAPER))
    out.append(("all laser blocks", tuple(blocks)))
    return out


def evaluate_log(
    name: str, run_root: Path, sets: list[str], progress: bool = False, only: list[str] | None = None
) -> list[dict]:
    from bmmplace import config, schema
    from bmmplace.evaluation.metrics import evaluate_matches, evaluate_scores
    from bmmplace.pipeline import Context, run_all
    from bmmplace.stages.binarise import read_blocks
    from bmmplace.stages.build_fim import assemble
    from bmmplace.stages.evaluate import load_truth
    from bmmplace.stages.extract import read_sequence
    from bmmplace.stages.match import match_config
    from bmmplace.stages.train_em import fit_model

    cfg = config.load(ROOT / "configs" / "laser-log.yaml", [f"dataset.path={DATA / LOGS[name]}", *sets])
    ctx = Context(cfg=cfg, run_dir=run_root / name, progress=progress)
    ctx.run_dir.mkdir(parents=True, exist_ok=True)
    run_all(ctx, until="binarise")
    with schema.open_artifact(ctx.path("binarise"), "binary") as h:
        ref_ids, work_ids, blocks = read_blocks(h)
    with schema.open_artifact(ctx.path("extract"), "features") as f:
        ref_seq = read_sequence(f, "reference")
        ref_hist = ref_seq["laser"]["features"]["range_hist"]
        ref_poses = ref_seq["poses"] if np.isfinite(ref_seq["poses"]).all() else None
        work_hist = read_sequence(f, "working")["laser"]["features"]["range_hist"]
    truth, _source = load_truth(ctx, work_ids, ref_ids)
    radius = cfg["evaluate"]["radius_m"]
    use_p_new = cfg["evaluate"]["use_p_new"]
    laser = [b for b in blocks if b.startswith("laser/")]
    rows = []

    def row(label, n_bits, metrics, fair, tied, seconds):
        rows.append(
            {
                "log": name,
                "method": label,
                "bits": n_bits,
                "recall_at_1": metrics["recall_at_1"],
                "fair_recall_at_1": fair,
                "tied": tied,
                "auc_pr": metrics["auc_pr"],
                "seconds": seconds,
            }
        )

    t0 = time.perf_counter()
    s = range_hist_l1_scores(ref_hist, work_hist)
    m = evaluate_scores(s, truth, radius_m=radius)
    row("range-hist L1 NN", ref_hist.shape[1], m, *fair_recall_at_1(s, truth), time.perf_counter() - t0)
    for label, sub in subsets(laser):
        if only and label.split(" ")[0] not in only:
            continue
        t0 = time.perf_counter()
        fim, work, _s, _t, _n, fblock = assemble(blocks, list(sub), cfg["fim"]["drop_constant"])
        X, Xq = fim.T.tocsr(), work.T.tocsr()
        if X.shape[1] == 0:
            rows.append(
                {
                    "log": name,
                    "method": label,
                    "bits": 0,
                    "recall_at_1": None,
                    "fair_recall_at_1": None,
                    "tied": None,
                    "auc_pr": None,
                    "seconds": 0.0,
                }
            )
            continue
        model, cal, Z = fit_model(X, fblock, cfg, ref_poses)
        out = cal.match(model, Z, Xq, match_config(cfg, X.shape[0], ref_poses))
        lp = np.asarray(out["log_posterior"], np.float64)
        m = evaluate_matches(lp, truth, p_new=out["p_new"] if use_p_new else None, radius_m=radius)
        row(label, X.shape[1], m, *fair_recall_at_1(lp, truth), time.perf_counter() - t0)
        log.info("%s %s: recall@1 %.3f", name, label, m["recall_at_1"])
    return rows


def _f(v) -> str:
    return "–" if v is None else f"{v:.3f}"


def table(rows: list[dict]) -> str:
    lines = ["| log | method | bits | recall@1 | R@1 fair | tied | AUC-PR | s |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['log']} | {r['method']} | {r['bits']} | {_f(r['recall_at_1'])} | "
            f"{_f(r['fair_recall_at_1'])} | {_f(r['tied'])} | {_f(r['auc_pr'])} | {r['seconds']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs="+", default=list(LOGS), choices=list(LOGS))
    ap.add_argument("--run-root", type=Path, default=ROOT / "runs" / "eval-laser")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="METHOD",
        help="fit only these rows: block names (ranges, hu, ...), paper's, all",
    )
    ap.add_argument("--out", type=Path, default=None, help="also write the Markdown table here")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    from bmmplace.errors import BmmError

    rows = []
    for name in args.logs:
        if not (DATA / LOGS[name]).exists():
            print(f"{DATA / LOGS[name]}: not found, skipped", file=sys.stderr)
            continue
        try:
            rows += evaluate_log(name, args.run_root, args.sets, progress=False, only=args.only)
        except BmmError as err:
            print(f"Error: {err}", file=sys.stderr)
            return 1
        print(table([r for r in rows if r["log"] == name]), flush=True)
    cmd = "    .venv/bin/python scripts/eval_laser.py " + " ".join(
        [f"--logs {' '.join(args.logs)}"]
        + [f"--set {s}" for s in args.sets]
        + ([f"--only {' '.join(args.only)}"] if args.only else [])
    )
    from bmmplace import config

    weighting = config.load(ROOT / "configs" / "laser-log.yaml", args.sets)["model"]["weighting"]
    text = (
        f"Laser blocks on the real logs (split 0.5, true place within 3 m; model.weighting "
        f"{weighting}); command:\n\n{cmd}\n\n"
        f"{table(rows)}\n"
    )
    print()
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
