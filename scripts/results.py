"""One results table over every dataset under the shared data folder (``make results``).

Finds the datasets by their layout, not by a list of names:

* laser logs: ``laser/*.log``, ``*.log.gz``, ``*.g2o``, ``*.g2o.gz`` — split in time at 0.5,
  a reference scan within 3 m of a working scan is a true place (``configs/laser-log.yaml``);
* image sets: a folder under ``images/`` holding ``ground_truth.csv`` and either ``ref/`` +
  ``query/`` (two traversals, frames sorting in capture order: ``dataset.ordered=true``) or
  images directly inside plus one subfolder of images, the working views (e.g. ``holdout/``;
  queries taken here and there, not a sequence).

Each set runs through the real command line (``bmmplace run``) in ``RUN_DIR/results/<set>``:
once with ``match.prior=uniform`` (single view) and, on time-ordered data, once with
``match.prior=sequence``; the second run reuses the cached extract … train-em artifacts and the
peers' ``peers.h5``.  ``metrics.json`` of each is kept as ``metrics-uniform.json`` /
``metrics-sequence.json``.  Writes ``RUN_DIR/results.md`` and ``RUN_DIR/results.csv``: per set
bmmplace single view and with the sequence prior, every raw-data peer (single view), SeqSLAM,
the ratios bmmplace / best single-view peer and bmmplace-sequence / SeqSLAM (recall@1), and the
geometric mean of each ratio over the sets.

The single-view run also writes the combination table (``--combinations``: every block alone,
all blocks, and the FIM baselines, each scored by eq. 4 alone, without the geometric
verification); it is kept as ``combinations-uniform.csv`` and gives the fusion table of
``results.md``: the mixture on all blocks against cosine NN on the same FIM (recall@1 and
AUC-PR) and against its best single block.

    python scripts/results.py [--shared ../shared/datasets] [--out runs] [--only NAME ...]
                              [--no-combinations]
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff"}
LASER_SUFFIXES = (".log", ".log.gz", ".g2o", ".g2o.gz")
SINGLE_PEERS = ("sad", "bow", "scancontext", "range-hist", "d2")
FUSION_KEYS = (
    "all_recall_at_1",
    "all_auc_pr",
    "cosine_recall_at_1",
    "cosine_auc_pr",
    "best_block",
    "best_block_recall_at_1",
    "all_ge_block",
    "mixture_ge_cosine",
)


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXT)


def find_sets(shared: Path) -> list[dict]:
    """Every dataset under ``shared`` by its layout (module docstring), in name order."""
    sets = []
    laser = shared / "laser"
    if laser.is_dir():
        for p in sorted(laser.iterdir()):
            if p.is_file() and p.name.endswith(LASER_SUFFIXES):
                name = p.name
                for suf in sorted(LASER_SUFFIXES, key=len, reverse=True):
                    if name.endswith(suf):
                        name = name[: -len(suf)]
                        break
                name = name.removesuffix("-corrected")
                sets.append(
                    {
                        "name": name,
                        "kind": "laser",
                        "ordered": True,
                        "config": "configs/laser-log.yaml",
                        "sets": [f"dataset.path={p}", "dataset.split=0.5", "evaluate.radius_m=3.0"],
                    }
                )
    images = shared / "images"
    if images.is_dir():
        for d in sorted(p for p in images.iterdir() if p.is_dir()):
            gt = d / "ground_truth.csv"
            if not gt.is_file():
                continue
            if (d / "ref").is_dir() and (d / "query").is_dir():
                ref, work, ordered = d / "ref", d / "query", True
            else:
                subs = [s for s in sorted(d.iterdir()) if s.is_dir() and _images(s)]
                if not _images(d) or len(subs) != 1:
                    print(
                        f"results: {d}: neither ref/ + query/ nor images with one working subfolder; skipped",
                        file=sys.stderr,
                    )
                    continue
                ref, work, ordered = d, subs[0], False
            sets.append(
                {
                    "name": d.name,
                    "kind": "images",
                    "ordered": ordered,
                    "config": "configs/image-folders.yaml",
                    "sets": [
                        f"dataset.reference={ref}",
                        f"dataset.working={work}",
                        f"dataset.ground_truth={gt}",
                        f"dataset.ordered={'true' if ordered else 'false'}",
                    ],
                }
            )
    return sets


def _number(text):
    try:
        x = float(text)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def fusion_figures(table: list[dict]) -> dict | None:
    """The fusion targets from a combination table's rows (``combinations.csv`` as dicts).

    ``all``: the mixture row on every block of the FIM (the most blocks); ``cosine``: cosine NN
    on the same blocks; ``best_block``: the mixture row of one block with the highest recall@1 (the
    first in table order on a tie).  ``all_ge_block``: all blocks' recall@1 at least the best
    block's; ``mixture_ge_cosine``: recall@1 at least cosine's and AUC-PR above it.  None when
    the table has no mixture row on every block."""
    mix = [r for r in table if r.get("method") == "mixture" and _number(r.get("recall_at_1")) is not None]
    if not mix:
        return None
    nblocks = lambda r: len([b for b in str(r.get("blocks", "")).split(";") if b])  # noqa: E731
    full = max(mix, key=nblocks)
    singles = [r for r in mix if nblocks(r) == 1]
    # With evaluate.baselines_per_subset there is a cosine row per subset: the one on every block.
    cos = next((r for r in table if r.get("method") == "cosine" and r.get("blocks") == full.get("blocks")), None)
    best = max(singles, key=lambda r: _number(r["recall_at_1"])) if singles else None
    out = {
        "all_recall_at_1": _number(full["recall_at_1"]),
        "all_auc_pr": _number(full.get("auc_pr")),
        "cosine_recall_at_1": _number(cos["recall_at_1"]) if cos else None,
        "cosine_auc_pr": _number(cos.get("auc_pr")) if cos else None,
        "best_block": best["name"] if best else None,
        "best_block_recall_at_1": _number(best["recall_at_1"]) if best else None,
    }
    a, c, b = out["all_recall_at_1"], out["cosine_recall_at_1"], out["best_block_recall_at_1"]
    out["all_ge_block"] = None if b is None else bool(a >= b - 1e-12)
    auc, cos_auc = out["all_auc_pr"], out["cosine_auc_pr"]
    ok_auc = None if auc is None or cos_auc is None else auc > cos_auc
    out["mixture_ge_cosine"] = None if c is None or ok_auc is None else bool(a >= c - 1e-12 and ok_auc)
    return out


def read_fusion(path: Path) -> dict | None:
    """``fusion_figures`` of a ``combinations.csv``, or None when there is none."""
    if not path.exists():
        return None
    with path.open(newline="") as fh:
        return fusion_figures(list(csv.DictReader(fh)))


def run_set(
    s: dict, run_dir: Path, bmmplace: str, extra=(), single_only: bool = False, combinations: bool = True
) -> dict:
    """The set's runs; returns {"uniform": metrics, "sequence": metrics or None, "fusion": …,
    "seconds": ...}.

    ``extra``: further ``--set`` overrides for every run; ``single_only``: no sequence-prior run;
    ``combinations``: the single-view run also writes the combination table (``fusion``).
    """
    out = {"uniform": None, "sequence": None, "fusion": None}
    t0 = time.perf_counter()
    priors = ["uniform"] + (["sequence"] if s["ordered"] and not single_only else [])
    for prior in priors:
        cmd = [bmmplace, "run", "-q", "-c", s["config"], "-o", str(run_dir)]
        for item in s["sets"] + list(extra) + [f"match.prior={prior}"]:
            cmd += ["--set", item]
        if prior == "uniform" and combinations:
            cmd.append("--combinations")
        t = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if proc.returncode not in (0, 3):  # 3: finished, some input skipped
            sys.stderr.write(proc.stderr)
            raise SystemExit(f"results: {s['name']}: `{' '.join(cmd)}` failed (exit {proc.returncode})")
        shutil.copyfile(run_dir / "metrics.json", run_dir / f"metrics-{prior}.json")
        out[prior] = json.loads((run_dir / "metrics.json").read_text())
        if prior == "uniform" and combinations and (run_dir / "combinations.csv").exists():
            shutil.copyfile(run_dir / "combinations.csv", run_dir / "combinations-uniform.csv")
            out["fusion"] = read_fusion(run_dir / "combinations-uniform.csv")
        print(
            f"results: {s['name']:<20} prior {prior:<8} recall@1 {_f(out[prior].get('recall_at_1'))} "
            f"({time.perf_counter() - t:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
    out["seconds"] = time.perf_counter() - t0
    return out


def _f(x, nd: int = 3) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def _ratio(a, b):
    if a is None or b is None:
        return None
    if b == 0:
        return math.inf if a > 0 else None
    return a / b


def _gmean(values) -> tuple[float | None, int]:
    vals = [v for v in values if v is not None and math.isfinite(v) and v > 0]
    if not vals:
        return None, 0
    return math.exp(sum(math.log(v) for v in vals) / len(vals)), len(vals)


def table_rows(sets: list[dict], results: dict) -> list[dict]:
    rows = []
    for s in sets:
        r = results[s["name"]]
        mu, ms = r["uniform"], r["sequence"]
        peers = mu.get("baselines") or {}
        single = {
            p: peers[p]["recall_at_1"] for p in SINGLE_PEERS if p in peers and peers[p]["recall_at_1"] is not None
        }
        best = max(single, key=single.get) if single else None
        seq = (ms or {}).get("baselines", {}).get("seqslam") or peers.get("seqslam")
        row = {
            "set": s["name"],
            "kind": s["kind"],
            "time_ordered": s["ordered"],
            "queries_with_truth": mu.get("n_queries_with_match"),
            "places": mu.get("n_places"),
            "bmmplace": mu.get("recall_at_1"),
            "bmmplace_sequence": (ms or {}).get("recall_at_1"),
            "prior_used_single": mu.get("prior_used"),
            "prior_used_sequence": (ms or {}).get("prior_used"),
        }
        for p in SINGLE_PEERS:
            row[p] = single.get(p)
        row["best_peer"] = best
        row["best_peer_recall_at_1"] = single.get(best) if best else None
        row["seqslam"] = seq["recall_at_1"] if seq else None
        row["seqslam_front_end"] = seq.get("front_end") if seq else None
        row["ratio_single"] = _ratio(row["bmmplace"], row["best_peer_recall_at_1"])
        row["ratio_sequence"] = _ratio(row["bmmplace_sequence"], row["seqslam"])
        row["bmmplace_auc_pr"] = mu.get("auc_pr")
        row["bmmplace_sequence_auc_pr"] = (ms or {}).get("auc_pr")
        fusion = r.get("fusion") or {}
        for key in FUSION_KEYS:
            row[f"fusion_{key}"] = fusion.get(key)
        row["seconds"] = round(r["seconds"], 1)
        rows.append(row)
    return rows


def markdown(rows: list[dict], wall: float) -> str:
    head = [
        "set",
        "kind",
        "queries",
        "bmmplace",
        "bmmplace + seq",
        *SINGLE_PEERS,
        "best peer",
        "bmmplace / best peer",
        "SeqSLAM (front end)",
        "bmmplace + seq / SeqSLAM",
        "s",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|"]
    for r in rows:
        seq = "–" if r["seqslam"] is None else f"{_f(r['seqslam'])} ({r['seqslam_front_end']})"
        lines.append(
            "| "
            + " | ".join(
                [
                    r["set"],
                    r["kind"] + (", ordered" if r["time_ordered"] else ""),
                    str(r["queries_with_truth"]),
                    _f(r["bmmplace"]),
                    _f(r["bmmplace_sequence"]),
                    *[_f(r[p]) for p in SINGLE_PEERS],
                    r["best_peer"] or "–",
                    _f(r["ratio_single"], 2) + ("×" if r["ratio_single"] is not None else ""),
                    seq,
                    _f(r["ratio_sequence"], 2) + ("×" if r["ratio_sequence"] is not None else ""),
                    f"{r['seconds']:.0f}",
                ]
            )
            + " |"
        )
    g1, n1 = _gmean(r["ratio_single"] for r in rows)
    g2, n2 = _gmean(r["ratio_sequence"] for r in rows)
    lines.append("")

    def sets(n):
        return f"{n} set" + ("" if n == 1 else "s")

    lines.append(
        f"Geometric mean over the sets: bmmplace / best single-view peer **{_f(g1, 2)}×** ({sets(n1)}), "
        f"bmmplace with the sequence prior / SeqSLAM **{_f(g2, 2)}×** ({sets(n2)})."
    )
    lines.append("")
    lines.append(
        "recall@1 of the working views that have a true place. bmmplace: `bmmplace run` with the "
        "defaults and `match.prior=uniform`; + seq: `match.prior=sequence` (time-ordered sets). Peers "
        "(`bmmplace.evaluation.peers`) single view; SeqSLAM on the best single-view peer's distances. "
        "Laser logs split at 0.5, true place within 3 m; image sets scored by their ground_truth.csv. "
        "A ratio against a peer of recall 0 is left out of the means. "
        f"Wall time {wall / 60:.1f} min (`make results`, one process at a time)."
    )
    lines += fusion_markdown(rows)
    return "\n".join(lines) + "\n"


def _mark(flag) -> str:
    return "–" if flag is None else ("yes" if flag else "**no**")


def fusion_markdown(rows: list[dict]) -> list[str]:
    """The fusion table's lines (empty when no set has a combination table)."""
    have = [r for r in rows if r.get("fusion_all_recall_at_1") is not None]
    if not have:
        return []
    head = [
        "set",
        "all blocks",
        "AUC-PR",
        "cosine NN",
        "AUC-PR",
        "best block",
        "all ≥ block",
        "mixture ≥ cosine",
    ]
    lines = ["", "Fusion (the combination table of the single-view run; eq. 4 alone, no geometric verification):", ""]
    lines += ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * 4 + ["---"] + ["---:"] * 2) + "|"]
    for r in have:
        block = r["fusion_best_block"]
        block = "–" if block is None else f"{block} {_f(r['fusion_best_block_recall_at_1'])}"
        lines.append(
            "| "
            + " | ".join(
                [
                    r["set"],
                    _f(r["fusion_all_recall_at_1"]),
                    _f(r["fusion_all_auc_pr"]),
                    _f(r["fusion_cosine_recall_at_1"]),
                    _f(r["fusion_cosine_auc_pr"]),
                    block,
                    _mark(r["fusion_all_ge_block"]),
                    _mark(r["fusion_mixture_ge_cosine"]),
                ]
            )
            + " |"
        )
    n_block = sum(1 for r in have if r["fusion_all_ge_block"] is not None)
    n_cos = sum(1 for r in have if r["fusion_mixture_ge_cosine"] is not None)
    lines += [
        "",
        f"All blocks at least the best single block (recall@1) on "
        f"{sum(1 for r in have if r['fusion_all_ge_block'])} of {n_block} sets; the mixture at least cosine NN "
        f"on its FIM (recall@1, and AUC-PR above) on {sum(1 for r in have if r['fusion_mixture_ge_cosine'])} "
        f"of {n_cos}.",
    ]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", default="../shared/datasets", help="folder of the shared datasets")
    ap.add_argument("--out", default="runs", help="run folder: results/<set>/ and results.md, results.csv")
    ap.add_argument("--only", nargs="*", default=None, help="run only these sets (by name)")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override for every run (repeatable)"
    )
    ap.add_argument("--single-only", action="store_true", help="single view only (no sequence-prior runs)")
    ap.add_argument(
        "--no-combinations", action="store_true", help="no combination table in the single-view runs (no fusion table)"
    )
    args = ap.parse_args(argv)
    shared = (ROOT / args.shared).resolve() if not Path(args.shared).is_absolute() else Path(args.shared)
    out = ROOT / args.out
    bmmplace = str(Path(sys.executable).parent / "bmmplace")
    if not os.access(bmmplace, os.X_OK):
        bmmplace = shutil.which("bmmplace") or "bmmplace"
    sets = find_sets(shared)
    if args.only:
        sets = [s for s in sets if s["name"] in args.only]
    if not sets:
        print(f"results: no dataset found under {shared}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    results = {
        s["name"]: run_set(
            s, out / "results" / s["name"], bmmplace, args.set, args.single_only, not args.no_combinations
        )
        for s in sets
    }
    wall = time.perf_counter() - t0
    rows = table_rows(sets, results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.md").write_text(markdown(rows, wall))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    (out / "results.csv").write_text(buf.getvalue())
    print((out / "results.md").read_text())
    print(f"results: {len(rows)} sets in {wall / 60:.1f} min -> {out / 'results.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
