"""Baselines on the same FIM rows: nearest neighbour by cosine, by Jaccard, and tf-idf (DBoW style).

This module owns the similarity scores the mixture is compared against (the datasets README
asks for "the same for each sensor … and for their combinations"; findings §2 measured cosine
on sparse visual bits as the bar to beat).  Every function takes the reference views and the
working views as rows of binary matrices over the *same* feature rows of the FIM
(``fim.T`` and ``working.T``), and returns a dense (n_queries × n_places) score matrix,
higher = more similar, ready for ``metrics.evaluate_scores``.

* ``cosine``   — |q ∧ r| / sqrt(|q| |r|), the cosine of the bit vectors.
* ``jaccard``  — |q ∧ r| / |q ∨ r|.
* ``tfidf``    — bag of words in the DBoW style: idf_d = log(K / n_d) from the K reference
  views (n_d = reference views holding bit d), tf = bit / bits in the view, each view's
  tf-idf vector L2-normalised, scored by their dot product (cosine).
* ``tfidf-l1`` — the same tf-idf vectors L1-normalised and scored by DBoW's L1 score
  s = 1 − ½ ‖v_q − v_r‖₁ (Nistér & Stewénius; DBoW2's ``L1_NORM`` scoring), in [0, 1].

Conventions: a view without any bit (or whose bits all have idf 0) scores 0 against every
place, rather than 0/0 — it then ranks its places by index, as every tie does in ``metrics``.
A bit absent from every reference view gets n_d = 1 (it cannot contribute to a dot product
with a reference view anyway).  Because FIM bits are binary, tf = 1 / |view|: a per-view
constant that normalisation cancels, so the tf-idf vector is idf ⊙ x up to scale.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from bmmplace.errors import ConfigError, DataError, setting

log = logging.getLogger(__name__)

__all__ = [
    "BASELINES",
    "baseline_scores",
    "check_names",
    "cosine_scores",
    "jaccard_scores",
    "idf_weights",
    "tfidf_scores",
    "tfidf_l1_scores",
]


def _binary(X, name: str) -> sp.csr_matrix:
    M = sp.csr_matrix(X)
    M.sum_duplicates()
    M.eliminate_zeros()
    if M.ndim != 2:
        raise DataError(
            f"{name} must be a 2-D views × features matrix, got shape {M.shape}",
            hint="pass the FIM's rows transposed: one row per view",
        )
    out = M.astype(np.float64)
    out.data[:] = 1.0  # any nonzero is a set bit
    return out


def _pair(ref, query):
    R, Q = _binary(ref, "reference views"), _binary(query, "working views")
    if R.shape[1] != Q.shape[1]:
        raise DataError(
            f"reference views have {R.shape[1]} features, working views {Q.shape[1]}",
            hint="take both from the same FIM rows",
        )
    return R, Q


def _dense(M) -> np.ndarray:
    return np.asarray(M.toarray() if sp.issparse(M) else M, dtype=np.float64)


def _safe_div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        out = num / den
    return np.where(den > 0, out, 0.0)


def cosine_scores(ref, query) -> np.ndarray:
    """Cosine similarity of bit vectors, (n_queries × n_places); 0 for an empty view."""
    R, Q = _pair(ref, query)
    inter = _dense(Q @ R.T)
    nq = np.asarray(Q.sum(axis=1)).ravel()
    nr = np.asarray(R.sum(axis=1)).ravel()
    return _safe_div(inter, np.sqrt(nq[:, None] * nr[None, :]))


def jaccard_scores(ref, query) -> np.ndarray:
    """|q ∧ r| / |q ∨ r|, (n_queries × n_places); 0 when both views are empty."""
    R, Q = _pair(ref, query)
    inter = _dense(Q @ R.T)
    nq = np.asarray(Q.sum(axis=1)).ravel()
    nr = np.asarray(R.sum(axis=1)).ravel()
    return _safe_div(inter, nq[:, None] + nr[None, :] - inter)


def idf_weights(ref) -> np.ndarray:
    """idf_d = log(K / n_d) over the K reference views (n_d at least 1), one per feature."""
    R = _binary(ref, "reference views")
    K = R.shape[0]
    n_d = np.maximum(np.asarray(R.sum(axis=0)).ravel(), 1.0)
    return np.log(max(K, 1) / n_d)


def _weighted(X: sp.csr_matrix, idf: np.ndarray) -> sp.csr_matrix:
    return sp.csr_matrix(X @ sp.diags(idf))


def tfidf_scores(ref, query) -> np.ndarray:
    """Cosine of L2-normalised tf-idf vectors (idf from the reference views)."""
    R, Q = _pair(ref, query)
    idf = idf_weights(R)
    Rw, Qw = _weighted(R, idf), _weighted(Q, idf)
    nr = np.sqrt(np.asarray(Rw.multiply(Rw).sum(axis=1)).ravel())
    nq = np.sqrt(np.asarray(Qw.multiply(Qw).sum(axis=1)).ravel())
    return _safe_div(_dense(Qw @ Rw.T), nq[:, None] * nr[None, :])


def tfidf_l1_scores(ref, query) -> np.ndarray:
    """DBoW's L1 score 1 − ½‖v_q − v_r‖₁ of L1-normalised tf-idf vectors, in [0, 1].

    For non-negative vectors of unit L1 norm, ½‖a − b‖₁ = 1 − Σ_d min(a_d, b_d).  With binary
    views a_d = idf_d / A_q and b_d = idf_d / B_r on their common bits (A, B the idf sums),
    so the score is Σ_{d ∈ q ∧ r} idf_d / max(A_q, B_r): one sparse product, no pairwise loop.
    """
    R, Q = _pair(ref, query)
    idf = idf_weights(R)
    common = _dense(_weighted(Q, idf) @ R.T)  # Σ_{d ∈ q ∧ r} idf_d
    A = np.asarray(_weighted(Q, idf).sum(axis=1)).ravel()
    B = np.asarray(_weighted(R, idf).sum(axis=1)).ravel()
    den = np.maximum(A[:, None], B[None, :])
    # A view of zero idf mass has no tf-idf vector to normalise: score 0 (module docstring).
    den = np.where((A[:, None] > 0) & (B[None, :] > 0), den, 0.0)
    return _safe_div(common, den)


BASELINES = {
    "cosine": cosine_scores,
    "jaccard": jaccard_scores,
    "tfidf": tfidf_scores,
    "tfidf-l1": tfidf_l1_scores,
}


def check_names(names) -> list[str]:
    """The ``evaluate.baselines`` list, checked; raises ``ConfigError`` for an unknown name."""
    if names is None:
        return []
    if isinstance(names, str) or not isinstance(names, (list, tuple)):
        raise ConfigError(
            f"evaluate.baselines must be a list, not {names!r}",
            hint=f"e.g. {setting('evaluate.baselines', '[' + ', '.join(BASELINES) + ']')}",
        )
    out = []
    for n in names:
        if n not in BASELINES:
            raise ConfigError(
                f"evaluate.baselines names {n!r}, which is not a baseline",
                path="config",
                hint=f"choose from {', '.join(BASELINES)}",
            )
        if n not in out:
            out.append(n)
    return out


def baseline_scores(name: str, ref, query) -> np.ndarray:
    """Scores of baseline ``name`` (one of ``BASELINES``) of the working views against the places."""
    check_names([name])
    return BASELINES[name](ref, query)
