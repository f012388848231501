"""Stage ``evaluate``: matches + ground truth → ``metrics.json`` (and ``pr_curve.csv``).

Ground truth comes from the views' poses (within ``evaluate.radius_m``), the log's loop
edges, or a CSV (``groundtruth.build_truth``).  Pose truth needs every view's pose: a
sequence whose poses are partly unknown (NaN) is a ``DataError`` naming the first such view
when poses would be used, never a silent fall-back to no truth.  The metrics — recall@k, the
precision–recall curve over the confidence, its area, recall at 100 % precision — from
``metrics``.  The raw-data peers of ``evaluate.peers`` (``evaluation.peers``) are scored on the
same ground truth and kept under ``baselines``; ``prior_used`` records the prior the match used.
"""

from __future__ import annotations

import logging

import numpy as np

from bmmplace import schema
from bmmplace.errors import DataError
from bmmplace.stages.extract import read_sequence
from bmmplace.stages.match import read_matches, resolve_prior, time_ordered

log = logging.getLogger(__name__)


def load_truth(ctx, query_ids, place_ids):
    from bmmplace.evaluation.groundtruth import build_truth

    with schema.open_artifact(ctx.path("extract"), "features") as f:
        ref = read_sequence(f, "reference")
        work = read_sequence(f, "working")
        edges = [tuple(e) for e in f["truth/loop_edges"].asstr()[()].tolist()] if f["truth/loop_edges"].size else []
    csv_path = ctx.cfg["dataset"]["ground_truth"]
    truth = ctx.cfg["evaluate"]["truth"]
    uses_poses = truth == "poses" or (truth == "auto" and not csv_path)
    qp = _known_poses(ctx, work, "working", uses_poses)
    pp = _known_poses(ctx, ref, "reference", uses_poses)
    if truth == "auto" and qp is None and not edges and not csv_path:
        return None, "none"
    t, source = build_truth(
        ctx.cfg["evaluate"],
        query_ids=query_ids,
        place_ids=place_ids,
        query_poses=qp,
        place_poses=pp,
        loop_edges=edges or None,
        csv_path=csv_path,
    )
    if source != "poses" and ref.get("rendered_from") is not None:
        # Loop edges and CSVs name scanned views: a rendered place is true where its source is.
        t = np.asarray(t).copy()
        col = {x: i for i, x in enumerate(place_ids)}
        for i, src in enumerate(ref["rendered_from"]):
            if src >= 0 and ref["ids"][i] in col and ref["ids"][src] in col:
                t[:, col[ref["ids"][i]]] = t[:, col[ref["ids"][src]]]
    return t, source


def _known_poses(ctx, seq: dict, role: str, needed: bool):
    """The sequence's (n, 3) poses, or None when it has none; partly unknown poses are an error when needed."""
    poses = np.asarray(seq["poses"], dtype=np.float64).reshape(-1, 3)
    known = np.isfinite(poses).all(axis=1)
    if known.all():
        return poses
    if not known.any() or not needed:
        return None
    first = int(np.flatnonzero(~known)[0])
    raise DataError(
        f"{role} view {seq['ids'][first]!r} has no pose (NaN), and {int((~known).sum()) - 1} more of "
        f"{len(known)} {role} views: pose ground truth needs every view's pose",
        path=ctx.path("extract"),
        hint="give every view a pose in the dataset, or take ground truth from a CSV "
        "(dataset.ground_truth) or the loop edges (evaluate.truth: loops)",
    )


def run(ctx, prov: schema.Provenance) -> None:
    from bmmplace.evaluation.metrics import evaluate_matches, write_pr_csv

    with schema.open_artifact(ctx.path("match"), "matches") as g:
        m = read_matches(g)
    prior_used = m.get("prior_used") or resolve_prior(ctx.cfg)
    truth, source = load_truth(ctx, m["query_ids"], m["place_ids"])
    if truth is None:
        # Unlabelled data (image folders without a CSV): the matches stand; nothing to score.
        log.warning(
            "evaluate: no ground truth (no poses, loop edges or dataset.ground_truth); "
            "metrics.json records the run without scores"
        )
        metrics = {
            "n_queries": len(m["query_ids"]),
            "n_queries_with_match": None,
            "prior_used": prior_used,
            "n_places": len(m["place_ids"]),
            "radius_m": None,
            "recall_at_1": None,
            "recall_at_5": None,
            "recall_at_10": None,
            "auc_pr": None,
            "recall_at_100_precision": None,
            "truth_source": "none",
            "provenance": {"cache_key": prov.key("metrics"), "inputs": prov.inputs, "config": prov.config},
        }
        schema.write_json_atomic(ctx.path("evaluate"), metrics)
        return
    ecfg = ctx.cfg["evaluate"]
    metrics, curve = evaluate_matches(
        m["log_posterior"],
        truth,
        confidence=m["confidence"],
        p_new=m["p_new"] if ecfg["use_p_new"] else None,
        radius_m=ecfg["radius_m"] if source.startswith("poses") else None,
        ks=tuple(ecfg["recall_ks"]),
        return_curve=True,
    )
    metrics["truth_source"] = source
    metrics["prior_used"] = prior_used
    # The raw-data peers (evaluation.peers) on the same views and ground truth.
    from bmmplace.evaluation.peers import run_peers, summary

    peers = run_peers(
        ctx.run_dir,
        ctx.path("extract"),
        ctx.cfg,
        truth,
        ordered=time_ordered(ctx.cfg),
        radius_m=ecfg["radius_m"] if source.startswith("poses") else None,
        ks=tuple(ecfg["recall_ks"]),
        progress=ctx.progress,
    )
    metrics["baselines"] = {name: summary(r["metrics"]) for name, r in peers.items()}
    if ecfg["combinations"]:
        # Before metrics.json: a failure here leaves the stage to rerun, not a stale table.
        from bmmplace.evaluation.combinations import write_combinations

        write_combinations(ctx, truth=truth, source=source, cache_key=prov.key("metrics"), peers=peers)
        metrics["combinations"] = "combinations.csv"
    metrics["provenance"] = {"cache_key": prov.key("metrics"), "inputs": prov.inputs, "config": prov.config}
    if curve is not None:
        write_pr_csv(ctx.run_dir / "pr_curve.csv", curve)
    schema.write_json_atomic(ctx.path("evaluate"), metrics)
    log.info(
        "evaluate: recall@1 %s, AUC-PR %s over %d queries (%d with a true place; %s prior)",
        _fmt(metrics.get("recall_at_1")),
        _fmt(metrics.get("auc_pr")),
        metrics["n_queries"],
        metrics["n_queries_with_match"],
        prior_used,
    )
    for name, b in metrics["baselines"].items():
        log.info("evaluate: peer %-11s recall@1 %s, AUC-PR %s", name, _fmt(b["recall_at_1"]), _fmt(b["auc_pr"]))


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.3f}"
