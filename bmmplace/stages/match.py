"""Stage ``match``: working views → posterior over reference places (``matches.h5``).

For every working view, eq. 4: P(V=i | V_obs) ∝ Σ_j P(V=i) z_ij α_j P(V_obs | Θ_j), in
log space, with the prior P(V=i) uniform, read from a file, or carried along the sequence
(``posterior.match_views`` under the model's calibration); ``match.prior: auto`` is the sequence
prior on time-ordered data and the uniform one otherwise (``resolve_prior``), recorded as
``prior_used``.  Also stores the best place, the match's confidence (the posterior mass within
``match.confidence_radius_m`` of it by the reference poses, else its own posterior), and
``p_new``, the confidence that the view shows none of the reference places.

With laser scans on both sides, ``match.verify`` first re-scores each working view's best places
by how well its scan (single view) or local submap (sequence prior) lines up with their
reference submaps (``features.scanmatch``), before the prior.
"""

from __future__ import annotations

import logging

import numpy as np

from bmmplace import schema
from bmmplace.errors import DataError
from bmmplace.evaluation.metrics import first_true_rank, posterior_confidence
from bmmplace.model.posterior import place_neighbourhood
from bmmplace.stages.build_fim import read_fim
from bmmplace.stages.train_em import read_model

log = logging.getLogger(__name__)


TIME_ORDERED_KINDS = ("laser-log", "sequences", "rosbag")


def time_ordered(cfg: dict) -> bool:
    """Whether the working views come in capture order: laser logs and ``sequences`` always
    (file order and timestamps are the truth), image folders when ``dataset.ordered`` says
    their files sort in capture order."""
    d = cfg["dataset"]
    return d["kind"] in TIME_ORDERED_KINDS or (d["kind"] == "image-folders" and bool(d.get("ordered", False)))


def resolve_prior(cfg: dict) -> str:
    """The prior a run uses: ``match.prior``, with ``auto`` read as ``sequence`` on time-ordered
    data (``time_ordered``) and ``uniform`` otherwise — eq. 4's P(V=i) carried along the
    reference sequence only where consecutive working views are neighbours in time."""
    prior = cfg["match"].get("prior", "uniform")
    if prior == "auto":
        return "sequence" if time_ordered(cfg) else "uniform"
    return prior


def match_config(cfg: dict, n_places: int, place_poses=None, place_sequence=None) -> dict:
    """The ``match`` section as ``Calibration.match`` takes it (``auto`` resolved, a file prior
    read in, the reference poses for the sequence prior's ``sequence_radius_m``, each view's
    place among the scanned ones (fim.h5's ``place_sequence``: rendered views share their
    source's), whether the working views are time-ordered for ``adapt_weights``)."""
    mcfg = dict(cfg["match"])
    mcfg["prior"] = resolve_prior(cfg)
    mcfg["place_poses"] = place_poses
    mcfg["place_sequence"] = place_sequence
    mcfg["ordered"] = time_ordered(cfg)
    if mcfg["prior"] == "file":
        mcfg["prior_weights"] = _read_prior_file(mcfg["prior_file"], n_places)
    return mcfg


def _read_prior_file(path, n_places: int) -> np.ndarray:
    try:
        values = np.loadtxt(path, delimiter=",", ndmin=1, dtype=np.float64)
    except (OSError, ValueError) as err:
        raise DataError(
            f"cannot read the prior: {err}",
            path=path,
            hint="give one non-negative number per reference place, one per line",
        ) from err
    values = values.ravel()
    if values.shape[0] != n_places or not np.all(np.isfinite(values)) or np.any(values < 0) or values.sum() <= 0:
        raise DataError(
            f"expected {n_places} non-negative weights (one per reference place), found {values.shape[0]}",
            path=path,
            hint="one weight per reference place, in place order",
        )
    return values / values.sum()


def verify_enabled(cfg: dict) -> bool:
    """Whether ``match.verify`` runs: ``true`` (the default), or ``auto``.  Under ``auto`` a
    single-view run verifies only when that lifts the reference's own pseudo-queries
    (``_reference_gain``); under the sequence prior, always."""
    mode = cfg["match"]["verify"]["enabled"]
    return mode is True or mode == "auto"


def _laser_submaps(seq, sel, *, half: int, grid_m: float):
    """``scanmatch.Submaps`` of views ``sel`` (positions in ``seq``, the sequence of
    ``read_sequence``), each from the scans of ``seq`` within ``half`` of it among ``sel`` and
    of its ``segment`` (a grown map's night)."""
    from bmmplace.features import scanmatch

    L = seq["laser"]
    angles = L["angles"][sel] if np.ndim(L["angles"]) == 2 else L["angles"]
    max_range = np.broadcast_to(np.asarray(L["max_range"]).reshape(-1), (len(seq["ids"]),))[sel]
    poses = np.asarray(seq["poses"]).reshape(-1, 3)[sel]
    # Rendered reference views (``features.render``) follow their source view and show the same
    # walls from the other way: a submap takes them in with the scans around them.
    segments = None if seq.get("segment") is None else np.asarray(seq["segment"])[sel]
    return scanmatch.Submaps(L["ranges"][sel], angles, max_range, poses, half=half, grid_m=grid_m, segments=segments)


def _reference_gain(ctx, model, weights, Z, X_ref, place_poses, reference, ref_seq, ref_order, engine) -> tuple:
    """Does single-scan verification lift the reference's own pseudo-queries?  Returns (yes, the
    mean reciprocal rank of their true places without and with it, the standard error of the
    gain); yes when the gain is more than its standard error.

    A pseudo-query is a reference view with a true place (by pose, within ``evaluate.radius_m``)
    more than ``model.learn_window`` views away — the views the block weights are learnt on — its
    scan alone matched against the places more than ``learn_window + verify.half`` views away, so
    no candidate's submap holds the scan itself.  At most ``model.learn_max_views`` of them (drawn
    with ``seed``).  Measured on the ten logs with ICP from no shift: where the pseudo-queries
    gained by more than a standard error (1.2–4.5 of it), the working scans gained; on
    infinite-corridor they gained 0.1 of one and the working scans lost.  With the correlative
    search every log's working scans gain, and this test turned killian off (its pseudo-queries
    gained 0.1 of a standard error), so it is no longer the default (``match.verify.enabled``).
    """
    from bmmplace.features import scanmatch
    from bmmplace.model.calibration import MIN_APART, ReferenceTruth
    from bmmplace.model.posterior import place_scores
    from bmmplace.stages.build_fim import scanned_positions

    cfg, v = ctx.cfg, ctx.cfg["match"]["verify"]
    n = X_ref.shape[0]
    if place_poses is None or not np.isfinite(np.asarray(place_poses, float)[:, :2]).all():
        return False, (float("nan"),) * 3
    rf = ref_seq.get("rendered_from")
    positions = None if rf is None else scanned_positions(rf)[ref_order]
    truth = ReferenceTruth(
        n,
        window=cfg["model"]["learn_window"],
        place_poses=place_poses,
        radius_m=cfg["evaluate"]["radius_m"],
        positions=positions,
    )
    sel = np.flatnonzero(truth.apart())
    if sel.size < MIN_APART:
        log.info("match: %d reference views to test single-scan verification on, so none", sel.size)
        return False, (float("nan"),) * 3
    rng = np.random.default_rng(cfg.get("seed"))
    if sel.size > cfg["model"]["learn_max_views"]:
        sel = np.sort(rng.choice(sel, cfg["model"]["learn_max_views"], replace=False))
    near = np.abs(sel[:, None] - np.arange(n)[None, :]) <= truth.window + int(v["half"])
    tp = truth.true_places(sel) & ~near
    keep = tp.any(axis=1)
    sel, near, tp = sel[keep], near[keep], tp[keep]
    if sel.size < MIN_APART:
        return False, (float("nan"),) * 3
    S = place_scores(model, Z, X_ref[sel], match_config(cfg, n, place_poses), block_weights=weights)
    S[near] = -np.inf
    queries = _laser_submaps(ref_seq, ref_order[sel], half=0, grid_m=v["grid_m"])
    verified, _ = scanmatch.verify_scores(S, reference, queries, engine=engine, **_verify_kw(v))
    before, after = 1.0 / (1.0 + first_true_rank(S, tp)), 1.0 / (1.0 + first_true_rank(verified, tp))
    gain = after - before
    # More than one standard error of the paired gain: on infinite-corridor the gain is 0.1–0.2
    # of it either way (0.531 -> 0.528 … 0.532, with 10 or 20 candidates), on the logs that
    # gain 1.2–4.5 of it.
    se = float(gain.std(ddof=1) / np.sqrt(gain.size))
    yes = bool(gain.mean() > se)
    log.info(
        "match: single-scan verification on %d reference pseudo-queries: mean reciprocal rank %.3f -> %.3f "
        "(standard error %.3f; %s)",
        gain.size,
        before.mean(),
        after.mean(),
        se,
        "verifying" if yes else "not verifying",
    )
    return yes, (float(before.mean()), float(after.mean()), se)


def _verify_kw(v: dict) -> dict:
    keys = ("candidates", "weight", "headings", "search_m", "search_cell_m", "iterations", "inlier_m")
    keys += ("violation", "margin_m", "relocate")
    return {k: v[k] for k in keys}


def _verifier(ctx, place_ids, query_ids, *, model, cal, Z, X_ref, place_poses):
    """The ``rescore`` of ``Calibration.match`` for this run, or None (off, or no laser on a side).

    Under the sequence prior the working side is each view's submap (its neighbours in time);
    a single-view run uses the working scan alone, and under ``auto`` only when
    ``_reference_gain`` finds it lifts the reference's own pseudo-queries."""
    from bmmplace.features import scanmatch
    from bmmplace.stages.extract import read_sequence

    if not verify_enabled(ctx.cfg):
        return None
    v = ctx.cfg["match"]["verify"]
    with schema.open_artifact(ctx.path("extract"), "features") as f:
        seqs = {role: read_sequence(f, role) for role in ("reference", "working")}
    if any(seqs[r]["laser"] is None for r in seqs):
        if v["enabled"] is True:
            log.info("match: no laser scans on both sides, so no geometric verification")
        return None
    order = {}
    for role, ids in (("reference", place_ids), ("working", query_ids)):
        pos = {x: i for i, x in enumerate(seqs[role]["ids"])}
        if any(x not in pos for x in ids):
            log.warning("match: the %s views differ from features.h5's, so no geometric verification", role)
            return None
        order[role] = np.array([pos[x] for x in ids], dtype=np.int64)
    single = resolve_prior(ctx.cfg) != "sequence"
    reference = _laser_submaps(seqs["reference"], order["reference"], half=v["half"], grid_m=v["grid_m"])
    working = _laser_submaps(seqs["working"], order["working"], half=0 if single else v["half"], grid_m=v["grid_m"])

    def rescore(S, engine=None, weights=None):
        if single and v["enabled"] == "auto":
            # The pseudo-queries are scored under the working views' weights (adapt_weights).
            weights = cal.block_weights if weights is None else weights
            yes, gain = _reference_gain(
                ctx, model, weights, Z, X_ref, place_poses, reference, seqs["reference"], order["reference"], engine
            )
            if not yes:
                return S, {"verify_reference_gain": np.asarray(gain)}
        kw = _verify_kw(v)
        out, kept = scanmatch.verify_scores(S, reference, working, progress=ctx.progress, engine=engine, **kw)
        if single and v["enabled"] == "auto":
            kept["verify_reference_gain"] = np.asarray(gain)
        return out, kept

    return rescore


def run(ctx, prov: schema.Provenance) -> None:
    with schema.open_artifact(ctx.path("build-fim"), "fim") as f:
        d = read_fim(f)
    with schema.open_artifact(ctx.path("train-em"), "model") as h:
        model, cal, Z, place_ids = read_model(h)
    Xq = d["working"].T.tocsr()  # queries × features
    from bmmplace.parallel import Engine

    X_ref = d["fim"].T.tocsr()
    rescore = _verifier(
        ctx, place_ids, d["query_ids"], model=model, cal=cal, Z=Z, X_ref=X_ref, place_poses=d["place_poses"]
    )
    with Engine(ctx.cfg) as engine:
        # Eq. 4's place scores per chunk of working views on the engine's workers.
        out = cal.match(
            model,
            Z,
            Xq,
            match_config(ctx.cfg, len(place_ids), d["place_poses"], d["place_sequence"]),
            progress=ctx.progress,
            engine=engine,
            rescore=rescore,
        )
    logp = np.asarray(out["log_posterior"], dtype=np.float64)
    best = np.argmax(logp, axis=1).astype(np.int64) if logp.shape[1] else np.zeros(len(logp), np.int64)
    near = place_neighbourhood(d["place_poses"], ctx.cfg["match"].get("confidence_radius_m"))
    conf = posterior_confidence(logp, near=near)
    p_new = np.asarray(out.get("p_new", np.zeros(len(best))), dtype=np.float64)

    def fill(g):
        schema.write_strings(g, "query_ids", d["query_ids"])
        schema.write_strings(g, "place_ids", place_ids)
        g.create_dataset("log_posterior", data=logp)
        g.create_dataset("best_place", data=best)
        g.create_dataset("confidence", data=conf)
        g.create_dataset("p_new", data=p_new)
        g.attrs["prior_used"] = resolve_prior(ctx.cfg)
        for key, value in out.items():
            if key not in ("log_posterior", "p_new"):
                g.create_dataset(f"extra/{key}", data=np.asarray(value))

    schema.write_artifact(ctx.path("match"), "matches", prov, fill)
    log.info(
        "match: %d working views against %d places (%s prior); median confidence %.3f",
        len(best),
        len(place_ids),
        resolve_prior(ctx.cfg),
        float(np.median(conf)) if len(conf) else float("nan"),
    )


def read_matches(g) -> dict:
    return {
        "query_ids": schema.read_strings(g, "query_ids"),
        "place_ids": schema.read_strings(g, "place_ids"),
        "log_posterior": g["log_posterior"][()],
        "best_place": g["best_place"][()],
        "confidence": g["confidence"][()],
        "p_new": g["p_new"][()],
        "prior_used": str(g.attrs.get("prior_used", "")),
    }
