"""The sequence prior on harder working logs, from a finished ``make results`` run.

For every time-ordered image set under ``--runs`` (``RUN_DIR/results/<set>`` of
``scripts/results.py``; its ``matches.h5`` holds eq. 4's place scores of the sequence run under
``extra/log_likelihood``), the working sequence is thinned or cut and the sequence prior rerun on
the saved scores: every view, every 2nd, 3rd and 5th (a working log at a lower frame rate than
the reference), 40 views cut out a third of the way in, and the second half reversed.  Each
variant is scored (recall@1 over the views it keeps) under two settings of the directed chain:
window 2 with ε = 0.01, and the defaults (``match.sequence_window_max``,
``match.sequence_evidence`` and ``match.sequence_outlier: auto``).  Prints a markdown table.

``--shrink WxH --out DIR``: instead, write a copy of an image set (``ref/``, ``query/``,
``ground_truth.csv``) with every frame resized to W × H, as another set for
``scripts/results.py --shared`` (a set of the same place at a lower camera resolution).

    python scripts/sequence_variants.py [--runs runs] [--shared ../shared/datasets]
    python scripts/sequence_variants.py --shrink 160x120 --set ../shared/datasets/images/gardenspoint-day \\
        --out /tmp/shrunk/images/gardenspoint-160
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))


def variants(n: int) -> dict[str, np.ndarray]:
    """Working views kept by each variant, in the order the prior reads them."""
    third, half = n // 3, n // 2
    return {
        "every view": np.arange(n),
        "every 2nd": np.arange(0, n, 2),
        "every 3rd": np.arange(0, n, 3),
        "every 5th": np.arange(0, n, 5),
        "40 cut out": np.r_[np.arange(0, third), np.arange(min(third + 40, n), n)],
        "second half reversed": np.r_[np.arange(0, half), np.arange(half, n)[::-1]],
    }


def recall_at_1(log_post: np.ndarray, truth: np.ndarray) -> float:
    from bmmplace.evaluation.metrics import recall_at_k

    return recall_at_k(log_post, truth, 1)


def run_variants(run_dir: Path, s: dict) -> dict[str, tuple[float, float, int]]:
    """{variant: (recall@1 window 2 ε 0.01, recall@1 defaults, window chosen)} for one set."""
    from bmmplace import schema
    from bmmplace.config import load
    from bmmplace.model import posterior as P
    from bmmplace.pipeline import Context
    from bmmplace.stages.evaluate import load_truth
    from bmmplace.stages.match import read_matches

    cfg = load(str(ROOT / s["config"]), s["sets"] + ["match.prior=sequence"])
    ctx = Context(cfg, run_dir, progress=False)
    with schema.open_artifact(ctx.path("match"), "matches") as g:
        m = read_matches(g)
        S = g["extra/log_likelihood"][()]
    truth, _ = load_truth(ctx, m["query_ids"], m["place_ids"])
    truth = np.asarray(truth, bool)
    mc = P.match_settings({**cfg["match"], "prior": "sequence"})
    learn = (int(mc["sequence_learn_iter"]), float(mc["sequence_learn_strength"]))
    kw = {"floor": float(mc["sequence_floor"]), "smoothing": True, "turn": float(mc["sequence_turn"])}
    out = {}
    for name, rows in variants(len(S)).items():
        order = np.arange(len(rows))
        plain, _ = P.sequence_posteriors(S[rows], order, window=2, outlier=0.01, learn=(*learn, 0), **kw)
        info: dict = {}
        default, _ = P.sequence_posteriors(
            S[rows],
            order,
            window=int(mc["sequence_window"]),
            outlier=P.sequence_outlier(mc, True),
            learn=(*learn, int(mc["sequence_window_max"] or 0)),
            info=info,
            contrast=P.sequence_evidence_scale(mc, True),
            **kw,
        )
        out[name] = (
            recall_at_1(plain, truth[rows]),
            recall_at_1(default, truth[rows]),
            int(info.get("sequence_window", mc["sequence_window"])),
        )
    return out


def shrink(src: Path, out: Path, size: tuple[int, int]) -> None:
    from stress_images import shrink_set

    shrink_set(src, out, size)
    print(f"wrote {out} ({size[0]}x{size[1]})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, default=ROOT / "runs", help="the --out of scripts/results.py")
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "datasets")
    ap.add_argument("--shrink", help="WxH: write a resized copy of --set to --out instead")
    ap.add_argument("--set", dest="image_set", type=Path, help="--shrink: the image set folder")
    ap.add_argument("--out", type=Path, help="--shrink: the new set's folder")
    args = ap.parse_args(argv)
    if args.shrink:
        if args.image_set is None or args.out is None:
            ap.error("--shrink needs --set and --out")
        w, h = (int(v) for v in args.shrink.lower().split("x"))
        shrink(args.image_set, args.out, (w, h))
        return 0
    import results as R

    rows = []
    for s in R.find_sets(args.shared):
        run_dir = args.runs / "results" / s["name"]
        if s["kind"] != "images" or not s["ordered"] or not (run_dir / "matches.h5").is_file():
            continue
        rows.append((s["name"], run_variants(run_dir, s)))
    if not rows:
        print(f"no time-ordered image set with a sequence run under {args.runs / 'results'}", file=sys.stderr)
        return 1
    names = list(rows[0][1])
    print("| working views | " + " | ".join(n for n, _ in rows) + " |")
    print("|---|" + "---:|" * len(rows))
    for v in names:
        cells = [f"{r[v][0]:.2f} → {r[v][1]:.2f} (window {r[v][2]})" for _, r in rows]
        print(f"| {v} | " + " | ".join(cells) + " |")
    print("\nrecall@1 over the views each variant keeps: window 2 with ε = 0.01 → the defaults (window chosen).")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
