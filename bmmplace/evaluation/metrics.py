"""Place-recognition metrics: recall@k, the precision–recall curve, AUC-PR, recall at 100 % precision.

Owns the pure functions that score a match against ground truth (``bmmplace.evaluation.groundtruth``).
Input is either the log posterior of eq. 4 (n_queries × n_places, rows normalised or not:
they are normalised here, as eq. 4's denominator does) or any similarity score matrix
(higher = more similar; negate distances), plus an optional confidence per query.

Conventions (the tests pin each of them):

* **Ranking and ties.**  Places are ranked by decreasing score; equal scores are ranked by
  increasing place index (a stable sort).  So the best place of a query is the *first*
  place of highest score, and with ties across the top-k boundary the lower indices get in.
  NaN scores rank last (an empty view's cosine similarity is 0/0).
* **Tie-fair recall@1** (``recall_at_1_tie_fair``) is the *expected* recall@1 when the places
  tied at the top score (within 1e-9) are drawn at random, so a block whose bits are equal at
  many places is not credited for the luck of the lowest index; ``share_tied_at_1`` is the
  share of queries with such a tie.
* **recall@k** is the share of queries *that have a true place* whose top-k contains one.
  Queries without a true place (new places) do not enter recall@k.
* **Confidence.**  Default for a posterior: the posterior of the best place; with ``p_new``
  (the probability that the query is a new place) it is multiplied by (1 − p_new).  Default
  for a score matrix: the best score.
* **Precision–recall curve.**  At threshold t a query is accepted when confidence ≥ t; an
  accepted query is a true positive when its best place is a true place, otherwise a false
  positive — a query without a true place is a false positive whenever it is accepted.
  recall = TP / (queries with a true place), precision = TP / accepted.  The thresholds are
  the distinct confidences, in decreasing order, so tied confidences are one step.
* **AUC-PR** is step-wise average precision, AP = Σ_n (R_n − R_{n−1}) P_n with R_0 = 0, as
  scikit-learn's ``average_precision_score`` (no interpolation between points).
* **Recall at 100 % precision** is the largest recall over thresholds whose precision is
  exactly 1 (TP = accepted); 0 if there is none.
* An undefined figure (e.g. recall when no query has a true place) is NaN from the
  functions and ``None`` (JSON null) in the dicts of ``evaluate_matches``.

The paper evaluates by eye (Fig. 6); these figures follow the datasets README's protocol.
Shape mismatches between the arrays are programming errors and raise ``ValueError``.
"""

from __future__ import annotations

import csv
import io
import logging
import math
from pathlib import Path

import numpy as np
from scipy.special import logsumexp

log = logging.getLogger(__name__)

DEFAULT_KS = (1, 5, 10)


# --------------------------------------------------------------------------- helpers


def _scores(scores) -> np.ndarray:
    s = np.asarray(scores, dtype=float)
    if s.ndim != 2:
        raise ValueError(f"scores must be an (n_queries, n_places) matrix, not shape {s.shape}")
    nan = np.isnan(s)
    if nan.any():
        log.warning("%d NaN score(s) ranked last", int(nan.sum()))
        s = np.where(nan, -np.inf, s)
    return s


def _truth(truth, shape) -> np.ndarray:
    t = np.asarray(truth, dtype=bool)
    if t.shape != tuple(shape):
        raise ValueError(f"truth has shape {t.shape}, the scores {tuple(shape)}")
    return t


def rank_places(scores) -> np.ndarray:
    """Place indices of each query by decreasing score, ties by increasing place index."""
    s = _scores(scores)
    return np.argsort(-s, axis=1, kind="stable")


def best_places(scores) -> np.ndarray:
    """Index of the best place of each query (the first of highest score)."""
    s = _scores(scores)
    if s.shape[1] == 0:
        return np.full(len(s), -1, dtype=np.intp)
    return np.argmax(s, axis=1)  # argmax returns the first maximum: the stable tie order


def first_true_rank(ranking_or_scores, truth, *, ranked: bool = False) -> np.ndarray:
    """0-based rank of the best-ranked true place of each query; ``n_places`` when none.

    With ``ranked=False`` (default) the input is a score matrix, and the rank of the true
    place of highest score p* is #(s > s*) + #(s == s* and index < p*) — the position a
    stable sort gives, computed without sorting.  With ``ranked=True`` the input holds place
    indices, best first (possibly only the top few columns).
    """
    if ranked:
        r = np.asarray(ranking_or_scores)
        if r.ndim != 2 or not np.issubdtype(r.dtype, np.integer):
            raise ValueError(f"a ranking must be an integer matrix, not {r.dtype} of shape {r.shape}")
        t = np.asarray(truth, dtype=bool)
        if t.ndim != 2 or t.shape[0] != r.shape[0]:
            raise ValueError(f"truth has shape {t.shape}, the ranking {r.shape}")
        n_p = t.shape[1]
        if r.size and (r.min() < 0 or r.max() >= n_p):
            raise ValueError(f"ranking holds place indices outside [0, {n_p})")
        hits = np.take_along_axis(t, r, axis=1)
        any_hit = hits.any(axis=1)
        return np.where(any_hit, hits.argmax(axis=1), n_p)
    s = _scores(ranking_or_scores)
    t = _truth(truth, s.shape)
    n_q, n_p = s.shape
    out = np.full(n_q, n_p, dtype=np.intp)
    has = t.any(axis=1)
    if not has.any():
        return out
    s, t = s[has], t[has]
    masked = np.where(t, s, -np.inf)
    p_star = np.argmax(masked, axis=1)  # first true place of highest score
    # A true place scored -inf is still a true place: argmax over an all -inf row is 0,
    # so pick the first true place instead.
    all_neg_inf = np.isneginf(masked).all(axis=1)
    p_star[all_neg_inf] = np.argmax(t[all_neg_inf], axis=1)
    s_star = s[np.arange(len(s)), p_star][:, None]
    idx = np.arange(n_p)[None, :]
    rank = (s > s_star).sum(axis=1) + ((s == s_star) & (idx < p_star[:, None])).sum(axis=1)
    out[has] = rank
    return out


def scores_to_log_posterior(scores, temperature: float = 1.0) -> np.ndarray:
    """Row-wise log-softmax of ``scores / temperature``: rank arbitrary similarities as a posterior.

    The ranking and the best place do not change; the confidence (the best place's
    posterior) then depends on the temperature, so prefer ``evaluate_scores`` for baselines
    unless a calibrated-looking confidence is wanted.
    """
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, not {temperature!r}")
    s = _scores(scores) / float(temperature)
    with np.errstate(invalid="ignore"):
        out = s - logsumexp(s, axis=1, keepdims=True)
    return np.where(np.isnan(out), -np.inf, out)


def posterior_confidence(log_posterior, p_new=None, near=None) -> np.ndarray:
    """Posterior of the best place of each query (eq. 4, rows renormalised), × (1 − p_new).

    ``near`` (K × K sparse, ``posterior.place_neighbourhood``): the posterior mass of the
    places near the best one instead — the probability that the working view was taken within
    ``match.confidence_radius_m`` of the reported place, which is what a match being right means
    (the mass of a place's neighbours along the reference would otherwise count against it).
    """
    lp = _scores(log_posterior)
    if lp.shape[1] == 0:
        conf = np.zeros(len(lp))
    else:
        with np.errstate(invalid="ignore"):
            if near is None:
                conf = np.exp(lp.max(axis=1) - logsumexp(lp, axis=1))
            else:
                conf = np.empty(len(lp))
                for s in range(0, len(lp), 1024):  # a block of rows at a time: no second n × K copy
                    blk = lp[s : s + 1024]
                    P = np.exp(blk - logsumexp(blk, axis=1, keepdims=True))
                    best = np.argmax(np.where(np.isnan(blk), -np.inf, blk), axis=1)
                    c = np.asarray(near[best].multiply(np.nan_to_num(P)).sum(axis=1)).ravel()
                    conf[s : s + 1024] = np.where(np.isnan(P).all(axis=1), np.nan, np.minimum(c, 1.0))
        conf = np.where(np.isnan(conf), 0.0, conf)  # a row of all -inf: no evidence at all
    return _apply_p_new(conf, p_new)


def _apply_p_new(conf: np.ndarray, p_new) -> np.ndarray:
    """confidence × (1 − p_new): a likely new place is a match to be trusted less."""
    if p_new is None:
        return conf
    pn = np.asarray(p_new, dtype=float).reshape(-1)
    if pn.shape != conf.shape:
        raise ValueError(f"p_new has {pn.size} values for {conf.size} queries")
    if np.any(~np.isfinite(pn)) or np.any((pn < 0) | (pn > 1)):
        raise ValueError("p_new must be probabilities in [0, 1]")
    return conf * (1.0 - pn)


# --------------------------------------------------------------------------- metrics


def recall_at_k(ranking_or_scores, truth, k: int, *, ranked: bool = False) -> float:
    """Share of queries with a true place whose top-k places contain a true place.

    Ties are broken by increasing place index (see the module docstring).  ``k`` larger
    than the number of places counts every place.  NaN when no query has a true place.
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, not {k!r}")
    ranks = first_true_rank(ranking_or_scores, truth, ranked=ranked)
    has = np.asarray(truth, dtype=bool).any(axis=1)
    if not has.any():
        return math.nan
    return float(np.mean(ranks[has] < k))


def tie_fair_recall_at_1(scores, truth, *, atol: float = 1e-9) -> tuple[float, float]:
    """(expected recall@1 under random tie-breaking at the top, share of queries tied there)."""
    s = _scores(scores)
    t = _truth(truth, s.shape)
    has = t.any(axis=1)
    if not has.any() or s.shape[1] == 0:
        return math.nan, math.nan
    filled = np.where(np.isnan(s), -np.inf, s)
    top = filled.max(axis=1, keepdims=True)
    at_top = np.isfinite(top) & (filled >= top - atol * np.maximum(1.0, np.abs(top)))
    n_top = at_top.sum(axis=1)
    n_true = (at_top & t).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        hit = np.where(n_top > 0, n_true / np.maximum(n_top, 1), 0.0)
    return float(hit[has].mean()), float(np.mean(n_top[has] > 1))


def pr_curve(confidence, correct, has_truth) -> dict[str, np.ndarray]:
    """Precision and recall at each distinct confidence threshold, highest threshold first.

    ``correct[q]``: the best place of query q is a true place; ``has_truth[q]``: q has any
    true place.  Returns arrays ``threshold``, ``precision``, ``recall``, ``tp``, ``fp``
    (one entry per distinct confidence); recall is NaN everywhere when no query has a true
    place.
    """
    conf = np.asarray(confidence, dtype=float).reshape(-1)
    corr = np.asarray(correct, dtype=bool).reshape(-1)
    has = np.asarray(has_truth, dtype=bool).reshape(-1)
    if not (conf.shape == corr.shape == has.shape):
        raise ValueError(f"confidence, correct and has_truth differ in length ({conf.size}, {corr.size}, {has.size})")
    if np.isnan(conf).any():
        raise ValueError("confidence holds NaN")
    if np.any(corr & ~has):
        raise ValueError("a query without a true place cannot be correct")
    order = np.argsort(-conf, kind="stable")
    c, y = conf[order], corr[order]
    tp_cum = np.cumsum(y)
    # Last index of each run of equal confidence: a tie is accepted all at once.
    last = np.flatnonzero(np.r_[c[1:] != c[:-1], True]) if len(c) else np.zeros(0, dtype=np.intp)
    tp = tp_cum[last].astype(np.int64)
    accepted = (last + 1).astype(np.int64)
    fp = accepted - tp
    n_pos = int(has.sum())
    precision = tp / accepted if len(accepted) else np.zeros(0)
    recall = tp / n_pos if n_pos else np.full(len(tp), np.nan)
    return {
        "threshold": c[last],
        "precision": precision.astype(float),
        "recall": np.asarray(recall, dtype=float),
        "tp": tp,
        "fp": fp,
    }


def auc_pr(curve: dict) -> float:
    """Area under the PR curve as step-wise average precision: Σ (R_n − R_{n−1}) P_n, R_0 = 0.

    The same integration as scikit-learn's ``average_precision_score``; NaN when no query
    has a true place, 0 when the curve is empty.
    """
    r = np.asarray(curve["recall"], dtype=float)
    p = np.asarray(curve["precision"], dtype=float)
    if len(r) == 0:
        return 0.0
    if np.isnan(r).any():
        return math.nan
    return float(np.sum(np.diff(np.r_[0.0, r]) * p))


def recall_at_full_precision(curve: dict) -> float:
    """Largest recall over thresholds whose precision is exactly 1; 0 if there is none."""
    r = np.asarray(curve["recall"], dtype=float)
    if "tp" in curve and "fp" in curve:
        full = np.asarray(curve["fp"]) == 0
        full &= np.asarray(curve["tp"]) > 0
    else:
        full = np.asarray(curve["precision"], dtype=float) == 1.0
    if len(r) and np.isnan(r).any():
        return math.nan
    return float(r[full].max()) if full.any() else 0.0


# --------------------------------------------------------------------------- one call


def _json_float(x: float):
    return None if x is None or not math.isfinite(x) else float(x)


def _evaluate(scores: np.ndarray, truth, confidence: np.ndarray, *, radius_m, ks, return_curve: bool, kind: str):
    t = _truth(truth, scores.shape)
    n_q, n_p = scores.shape
    has = t.any(axis=1)
    best = best_places(scores)
    correct = np.zeros(n_q, dtype=bool)
    ok = best >= 0
    correct[ok] = t[np.flatnonzero(ok), best[ok]]
    ranks = first_true_rank(scores, t)
    ks = sorted({int(k) for k in (*DEFAULT_KS, *ks)})
    curve = pr_curve(confidence, correct, has)
    out = {
        "n_queries": int(n_q),
        "n_queries_with_match": int(has.sum()),
        "n_places": int(n_p),
        "radius_m": None if radius_m is None else float(radius_m),
        "scores": kind,
    }
    for k in ks:
        if k < 1:
            raise ValueError(f"recall@k needs k >= 1, not {k}")
        out[f"recall_at_{k}"] = _json_float(float(np.mean(ranks[has] < k)) if has.any() else math.nan)
    fair, tied = tie_fair_recall_at_1(scores, t)
    out["recall_at_1_tie_fair"] = _json_float(fair)
    out["share_tied_at_1"] = _json_float(tied)
    out["auc_pr"] = _json_float(auc_pr(curve))
    out["recall_at_100_precision"] = _json_float(recall_at_full_precision(curve))
    out["n_correct_at_1"] = int(correct.sum())
    out["n_new_places"] = int((~has).sum())
    out["mean_confidence_correct"] = _json_float(float(confidence[correct].mean()) if correct.any() else math.nan)
    out["mean_confidence_wrong"] = _json_float(float(confidence[~correct].mean()) if (~correct).any() else math.nan)
    if return_curve:
        return out, curve
    return out


def _given_confidence(confidence, n_q: int) -> np.ndarray:
    c = np.asarray(confidence, dtype=float).reshape(-1)
    if c.size != n_q:
        raise ValueError(f"confidence has {c.size} values for {n_q} queries")
    return c


def evaluate_matches(
    log_posterior,
    truth,
    *,
    confidence=None,
    p_new=None,
    near=None,
    radius_m=None,
    ks=DEFAULT_KS,
    return_curve: bool = False,
):
    """All figures of a match (eq. 4 log posterior) against ``truth``, as a JSON-ready dict.

    Keys: ``recall_at_<k>`` for k in 1, 5, 10 and ``ks``, ``auc_pr``,
    ``recall_at_100_precision``, ``n_queries``, ``n_queries_with_match``, ``n_places``,
    ``radius_m``, ``n_correct_at_1``, ``n_new_places``, ``mean_confidence_correct``,
    ``mean_confidence_wrong``, ``scores`` (``"log_posterior"``).  Undefined figures are None.
    ``confidence`` overrides the default (best-place posterior, or with ``near`` the mass near
    it, × (1 − p_new) when ``p_new`` is given).  With ``return_curve`` returns ``(dict, curve)`` for ``write_pr_csv``.
    """
    lp = _scores(log_posterior)
    if confidence is None:
        conf = posterior_confidence(lp, p_new, near)
    else:
        conf = _apply_p_new(_given_confidence(confidence, lp.shape[0]), p_new)
    return _evaluate(lp, truth, conf, radius_m=radius_m, ks=ks, return_curve=return_curve, kind="log_posterior")


def evaluate_scores(scores, truth, *, confidence=None, radius_m=None, ks=DEFAULT_KS, return_curve: bool = False):
    """``evaluate_matches`` for a plain similarity matrix (baselines: cosine, Jaccard, tf-idf NN).

    Higher scores are better (negate distances).  The default confidence is the best score
    of each query; ``scores`` in the dict is ``"scores"``.
    """
    s = _scores(scores)
    if confidence is None:
        conf = s.max(axis=1) if s.shape[1] else np.zeros(s.shape[0])
    else:
        conf = _given_confidence(confidence, s.shape[0])
    return _evaluate(s, truth, conf, radius_m=radius_m, ks=ks, return_curve=return_curve, kind="scores")


def write_pr_csv(path, curve: dict) -> None:
    """Write the PR curve as CSV: ``threshold,precision,recall,tp,fp``, highest threshold first.

    Floats are written with ``repr`` (round-trip exact); NaN as ``nan``.  Atomic: a
    ``.tmp`` file is written, then renamed.
    """
    path = Path(path)
    cols = ["threshold", "precision", "recall"] + [c for c in ("tp", "fp") if c in curve]
    arrays = [np.asarray(curve[c]) for c in cols]
    n = len(arrays[0])
    if any(len(a) != n for a in arrays):
        raise ValueError("the curve's arrays differ in length")
    from bmmplace.schema import replace_atomically

    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(cols)
    for i in range(n):
        w.writerow([repr(float(a[i])) if a.dtype.kind == "f" else int(a[i]) for a in arrays])
    replace_atomically(path, buf.getvalue().encode(), "file")
