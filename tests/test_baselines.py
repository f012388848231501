"""Baselines against hand-computed tiny cases: cosine, Jaccard, tf-idf (L2) and the DBoW L1 score."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

from bmmplace.errors import ConfigError, DataError
from bmmplace.evaluation.baselines import (
    BASELINES,
    baseline_scores,
    check_names,
    cosine_scores,
    idf_weights,
    jaccard_scores,
    tfidf_l1_scores,
    tfidf_scores,
)
from bmmplace.evaluation.metrics import evaluate_scores, rank_places

# Three places over seven bits, one query; the four scores rank the places three different ways.
#   r0 = {2, 4, 5}   r1 = {0, 1, 2, 4, 6}   r2 = {5}   q = {2, 3, 5, 6}
R = np.array([[0, 0, 1, 0, 1, 1, 0], [1, 1, 1, 0, 1, 0, 1], [0, 0, 0, 0, 0, 1, 0]])
Q = np.array([[0, 0, 1, 1, 0, 1, 1]])
L1, L2 = math.log(3 / 1), math.log(3 / 2)  # idf of a bit in one / two of the K = 3 places


def test_cosine_by_hand():
    # |q ∧ r| = 2, 2, 1; |q| = 4; |r| = 3, 5, 1
    want = [2 / math.sqrt(4 * 3), 2 / math.sqrt(4 * 5), 1 / math.sqrt(4 * 1)]
    got = cosine_scores(R, Q)
    assert got.shape == (1, 3)
    np.testing.assert_allclose(got[0], want)
    assert rank_places(got)[0].tolist() == [0, 2, 1]


def test_jaccard_by_hand():
    want = [2 / (4 + 3 - 2), 2 / (4 + 5 - 2), 1 / (4 + 1 - 1)]
    got = jaccard_scores(R, Q)
    np.testing.assert_allclose(got[0], want)
    assert rank_places(got)[0].tolist() == [0, 1, 2]


def test_idf_by_hand():
    # n_d = 1, 1, 2, 0 (clipped to 1), 2, 2, 1
    np.testing.assert_allclose(idf_weights(R), [L1, L1, L2, L1, L2, L2, L1])
    # A bit in every place says nothing: idf 0.
    assert idf_weights(np.ones((4, 2)))[0] == 0.0


def test_tfidf_cosine_by_hand():
    nq = math.sqrt(2 * L2**2 + 2 * L1**2)  # q: bits 2, 5 (L2) and 3, 6 (L1)
    nr = [math.sqrt(3 * L2**2), math.sqrt(3 * L1**2 + 2 * L2**2), L2]
    dots = [2 * L2**2, L2**2 + L1**2, L2**2]
    want = [d / (nq * n) for d, n in zip(dots, nr)]
    got = tfidf_scores(R, Q)
    np.testing.assert_allclose(got[0], want)
    assert rank_places(got)[0].tolist() == [1, 0, 2]  # the rare shared bit 6 lifts place 1


def test_tfidf_l1_by_hand():
    A = 2 * L2 + 2 * L1
    B = [3 * L2, 3 * L1 + 2 * L2, L2]
    common = [2 * L2, L2 + L1, L2]
    want = [c / max(A, b) for c, b in zip(common, B)]
    got = tfidf_l1_scores(R, Q)
    np.testing.assert_allclose(got[0], want)
    assert rank_places(got)[0].tolist() == [1, 0, 2]


def test_tfidf_l1_is_dbow_l1_score():
    """The closed form equals 1 - ½‖a − b‖₁ of L1-normalised tf-idf vectors, computed directly."""
    rng = np.random.default_rng(3)
    ref = (rng.random((9, 30)) < 0.3).astype(int)
    qry = (rng.random((5, 30)) < 0.3).astype(int)
    idf = idf_weights(ref)

    def tf(x):  # DBoW's tf: count over words in the view
        return x / x.sum()

    want = np.zeros((5, 9))
    for i, q in enumerate(qry):
        for j, r in enumerate(ref):
            a, b = tf(q) * idf, tf(r) * idf
            if a.sum() == 0 or b.sum() == 0:
                continue
            a, b = a / a.sum(), b / b.sum()
            want[i, j] = 1 - 0.5 * np.abs(a - b).sum()
    np.testing.assert_allclose(tfidf_l1_scores(sp.csr_matrix(ref), sp.csr_matrix(qry)), want, atol=1e-12)


def test_sparse_and_dense_agree_and_self_match_is_best():
    rng = np.random.default_rng(0)
    ref = (rng.random((12, 40)) < 0.2).astype(bool)
    for name in BASELINES:
        dense = baseline_scores(name, ref, ref)
        np.testing.assert_allclose(dense, baseline_scores(name, sp.csr_matrix(ref), sp.csr_matrix(ref)))
        # Every non-empty reference view is its own best place.
        nonempty = ref.any(axis=1)
        assert (np.argmax(dense, axis=1)[nonempty] == np.flatnonzero(nonempty)).all(), name


def test_empty_view_scores_zero_not_nan():
    ref = np.array([[1, 0, 1], [0, 1, 0], [0, 0, 0]])
    qry = np.array([[0, 0, 0], [1, 0, 1]])
    for name in BASELINES:
        s = baseline_scores(name, ref, qry)
        assert np.isfinite(s).all(), name
        assert (s[0] == 0).all() and (s[:, 2] == 0).all(), name


def test_scores_feed_the_metrics():
    truth = np.array([[False, True, False]])
    m = evaluate_scores(tfidf_scores(R, Q), truth)
    assert m["recall_at_1"] == 1.0
    m = evaluate_scores(cosine_scores(R, Q), truth)
    assert m["recall_at_1"] == 0.0 and m["recall_at_5"] == 1.0


def test_bad_input():
    with pytest.raises(DataError, match="7 features, working views 3"):
        cosine_scores(R, np.ones((1, 3)))
    with pytest.raises(ConfigError, match="'bm25'.*choose from cosine, jaccard, tfidf, tfidf-l1"):
        check_names(["cosine", "bm25"])
    with pytest.raises(ConfigError, match="must be a list"):
        check_names("cosine")
    assert check_names(["tfidf", "tfidf", "cosine"]) == ["tfidf", "cosine"]
