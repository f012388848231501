"""Metrics: recall@k with ties, the PR curve, AUC-PR, recall at 100 % precision, evaluate_*."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from bmmplace.evaluation.metrics import (
    auc_pr,
    best_places,
    evaluate_matches,
    evaluate_scores,
    first_true_rank,
    posterior_confidence,
    pr_curve,
    rank_places,
    recall_at_full_precision,
    recall_at_k,
    scores_to_log_posterior,
    write_pr_csv,
)


def _truth(shape, pairs):
    t = np.zeros(shape, dtype=bool)
    for q, p in pairs:
        t[q, p] = True
    return t


# --------------------------------------------------------------------------- recall@k


def test_recall_at_k_hand_computed():
    scores = np.array(
        [
            [0.9, 0.1, 0.5, 0.3],  # true 0: rank 0
            [0.9, 0.1, 0.5, 0.3],  # true 2: rank 1
            [0.9, 0.1, 0.5, 0.3],  # true 1: rank 3
            [0.2, 0.8, 0.4, 0.1],
        ]
    )  # no true place: not counted
    truth = _truth((4, 4), [(0, 0), (1, 2), (2, 1)])
    assert recall_at_k(scores, truth, 1) == pytest.approx(1 / 3)
    assert recall_at_k(scores, truth, 2) == pytest.approx(2 / 3)
    assert recall_at_k(scores, truth, 3) == pytest.approx(2 / 3)
    assert recall_at_k(scores, truth, 4) == 1.0
    assert recall_at_k(scores, truth, 10) == 1.0  # k beyond n_places: every place


def test_ties_are_broken_by_increasing_place_index():
    scores = np.array([[0.5, 0.5, 0.5, 0.1], [0.5, 0.5, 0.5, 0.1], [0.5, 0.5, 0.5, 0.1]])
    truth = _truth((3, 4), [(0, 0), (1, 1), (2, 2)])
    assert first_true_rank(scores, truth).tolist() == [0, 1, 2]
    assert recall_at_k(scores, truth, 1) == pytest.approx(1 / 3)
    assert recall_at_k(scores, truth, 2) == pytest.approx(2 / 3)
    assert best_places(scores).tolist() == [0, 0, 0]
    assert rank_places(scores)[0].tolist() == [0, 1, 2, 3]


def test_first_true_rank_equals_stable_sort_with_many_ties():
    rng = np.random.default_rng(1)
    scores = rng.integers(0, 4, size=(200, 30)).astype(float)
    truth = rng.random((200, 30)) < 0.08
    ranking = np.argsort(-scores, axis=1, kind="stable")
    hits = np.take_along_axis(truth, ranking, axis=1)
    expected = np.where(hits.any(axis=1), hits.argmax(axis=1), 30)
    np.testing.assert_array_equal(first_true_rank(scores, truth), expected)
    np.testing.assert_array_equal(first_true_rank(ranking, truth, ranked=True), expected)
    for k in (1, 3, 10):
        assert recall_at_k(ranking, truth, k, ranked=True) == recall_at_k(scores, truth, k)


def test_ranking_may_hold_only_the_top_columns():
    truth = _truth((2, 5), [(0, 4), (1, 2)])
    top2 = np.array([[1, 4], [0, 3]])
    assert recall_at_k(top2, truth, 1, ranked=True) == 0.0
    assert recall_at_k(top2, truth, 2, ranked=True) == 0.5


def test_nan_scores_rank_last_and_neg_inf_true_place_is_ranked():
    scores = np.array([[np.nan, 0.2, 0.1], [-np.inf, -np.inf, 0.0]])
    truth = _truth((2, 3), [(0, 0), (1, 1)])
    assert first_true_rank(scores, truth).tolist() == [2, 2]
    assert best_places(scores).tolist() == [1, 2]


def test_recall_is_nan_without_any_true_place():
    assert math.isnan(recall_at_k(np.ones((2, 3)), np.zeros((2, 3), bool), 1))


def test_recall_rejects_bad_k_and_shapes():
    with pytest.raises(ValueError, match="positive integer"):
        recall_at_k(np.ones((1, 2)), np.ones((1, 2), bool), 0)
    with pytest.raises(ValueError, match="shape"):
        recall_at_k(np.ones((1, 2)), np.ones((2, 2), bool), 1)


# --------------------------------------------------------------------------- PR curve


def test_pr_curve_hand_computed_with_tied_confidences_and_new_places():
    conf = [0.9, 0.8, 0.8, 0.5, 0.3]
    correct = [True, False, True, False, True]
    has = [True, True, True, False, True]  # query 3 is a new place: FP when accepted
    curve = pr_curve(conf, correct, has)
    np.testing.assert_array_equal(curve["threshold"], [0.9, 0.8, 0.5, 0.3])
    np.testing.assert_array_equal(curve["tp"], [1, 2, 2, 3])
    np.testing.assert_array_equal(curve["fp"], [0, 1, 2, 2])
    np.testing.assert_allclose(curve["precision"], [1.0, 2 / 3, 0.5, 0.6])
    np.testing.assert_allclose(curve["recall"], [0.25, 0.5, 0.5, 0.75])
    # AP = .25 * 1 + .25 * 2/3 + 0 * .5 + .25 * .6
    assert auc_pr(curve) == pytest.approx(0.25 + 0.25 * 2 / 3 + 0.25 * 0.6)
    assert recall_at_full_precision(curve) == 0.25


def test_tie_order_within_equal_confidence_does_not_matter():
    a = pr_curve([0.5, 0.5, 0.5, 0.1], [True, False, False, True], [True] * 4)
    b = pr_curve([0.5, 0.5, 0.5, 0.1], [False, False, True, True], [True] * 4)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert len(a["threshold"]) == 2
    assert a["precision"][0] == pytest.approx(1 / 3)
    assert recall_at_full_precision(a) == 0.0


def test_all_right_and_all_wrong():
    right = pr_curve([0.9, 0.2, 0.5], [True, True, True], [True, True, True])
    assert auc_pr(right) == 1.0 and recall_at_full_precision(right) == 1.0
    wrong = pr_curve([0.9, 0.2, 0.5], [False, False, False], [True, True, False])
    assert auc_pr(wrong) == 0.0 and recall_at_full_precision(wrong) == 0.0
    np.testing.assert_array_equal(wrong["recall"], [0.0, 0.0, 0.0])


def test_precision_exactly_one_at_the_top_then_falls():
    # Four correct, most confident first, then a new place, then one more correct.
    conf = [0.99, 0.9, 0.8, 0.7, 0.6, 0.5]
    correct = [True, True, True, True, False, True]
    has = [True, True, True, True, False, True]
    curve = pr_curve(conf, correct, has)
    assert recall_at_full_precision(curve) == pytest.approx(4 / 5)
    assert auc_pr(curve) == pytest.approx(4 * 0.2 * 1.0 + 0.2 * 5 / 6)


def test_auc_matches_an_independent_step_wise_average_precision():
    rng = np.random.default_rng(2)
    conf = np.round(rng.random(300), 2)  # many ties
    has = rng.random(300) < 0.7
    correct = has & (rng.random(300) < conf)
    curve = pr_curve(conf, correct, has)
    n_pos = has.sum()
    ap, prev = 0.0, 0.0
    for t in sorted(set(conf), reverse=True):
        acc = conf >= t
        tp = (acc & correct).sum()
        ap += (tp / n_pos - prev) * tp / acc.sum()
        prev = tp / n_pos
    assert auc_pr(curve) == pytest.approx(ap)
    assert np.all(np.diff(curve["threshold"]) < 0)
    assert np.all(np.diff(curve["recall"]) >= 0)


def test_pr_curve_without_true_places_and_empty():
    curve = pr_curve([0.3, 0.1], [False, False], [False, False])
    assert np.isnan(curve["recall"]).all() and math.isnan(auc_pr(curve))
    empty = pr_curve([], [], [])
    assert len(empty["threshold"]) == 0 and auc_pr(empty) == 0.0
    assert recall_at_full_precision(empty) == 0.0


def test_pr_curve_rejects_inconsistent_input():
    with pytest.raises(ValueError, match="cannot be correct"):
        pr_curve([0.5], [True], [False])
    with pytest.raises(ValueError, match="NaN"):
        pr_curve([np.nan], [False], [True])
    with pytest.raises(ValueError, match="differ in length"):
        pr_curve([0.5, 0.2], [True], [True])


def test_recall_at_full_precision_from_precision_only():
    curve = {"precision": np.array([1.0, 1.0, 0.75]), "recall": np.array([0.2, 0.4, 0.6])}
    assert recall_at_full_precision(curve) == 0.4


# --------------------------------------------------------------------------- evaluate_*


def test_evaluate_matches_on_a_hand_computed_posterior():
    post = np.array(
        [
            [0.7, 0.2, 0.1],  # best 0, true 0: correct, conf .7
            [0.4, 0.5, 0.1],  # best 1, true 0: wrong (rank 1), conf .5
            [0.1, 0.1, 0.8],  # best 2, new place: FP, conf .8
            [0.3, 0.3, 0.4],
        ]
    )  # best 2, true 2: correct, conf .4
    truth = _truth((4, 3), [(0, 0), (1, 0), (3, 2)])
    out = evaluate_matches(np.log(post), truth, radius_m=3.0)
    assert out["n_queries"] == 4 and out["n_queries_with_match"] == 3 and out["n_places"] == 3
    assert out["radius_m"] == 3.0 and out["n_new_places"] == 1 and out["n_correct_at_1"] == 2
    assert out["recall_at_1"] == pytest.approx(2 / 3)
    assert out["recall_at_5"] == 1.0 and out["recall_at_10"] == 1.0
    # thresholds .8 (FP), .7 (TP), .5 (FP), .4 (TP): P = 0, 1/2, 1/3, 1/2; R = 0, 1/3, 1/3, 2/3
    assert out["auc_pr"] == pytest.approx(1 / 3 * 0.5 + 1 / 3 * 0.5)
    assert out["recall_at_100_precision"] == 0.0
    json.dumps(out, allow_nan=False)


def test_p_new_lowers_the_confidence_of_new_places():
    post = np.array([[0.7, 0.2, 0.1], [0.4, 0.5, 0.1], [0.1, 0.1, 0.8], [0.3, 0.3, 0.4]])
    truth = _truth((4, 3), [(0, 0), (1, 0), (3, 2)])
    p_new = np.array([0.0, 0.5, 0.9, 0.0])
    np.testing.assert_allclose(posterior_confidence(np.log(post), p_new), [0.7, 0.25, 0.08, 0.4])
    out = evaluate_matches(np.log(post), truth, p_new=p_new)
    # order .7 (TP), .4 (TP), .25 (FP), .08 (FP): precision 1 up to recall 2/3
    assert out["recall_at_100_precision"] == pytest.approx(2 / 3)
    assert out["auc_pr"] == pytest.approx(2 / 3)
    # an explicit confidence is also multiplied by (1 - p_new)
    out2 = evaluate_matches(np.log(post), truth, confidence=[0.7, 0.5, 0.8, 0.4], p_new=p_new)
    assert out2["auc_pr"] == out["auc_pr"]
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        evaluate_matches(np.log(post), truth, p_new=[0, 0, 2, 0])


def test_unnormalised_rows_are_normalised_as_in_eq4():
    loglik = np.array([[-100.0, -101.0], [-5.0, -5.0], [-np.inf, -np.inf]])
    conf = posterior_confidence(loglik)
    np.testing.assert_allclose(conf, [1 / (1 + np.exp(-1)), 0.5, 0.0])


def test_all_right_all_wrong_and_no_truth_in_the_dict():
    scores = np.eye(4)
    right = evaluate_scores(scores, np.eye(4, dtype=bool))
    assert right["recall_at_1"] == 1.0 and right["auc_pr"] == 1.0
    assert right["recall_at_100_precision"] == 1.0 and right["scores"] == "scores"
    wrong = evaluate_scores(scores, np.roll(np.eye(4, dtype=bool), 1, axis=1))
    assert wrong["recall_at_1"] == 0.0 and wrong["auc_pr"] == 0.0
    assert wrong["recall_at_100_precision"] == 0.0 and wrong["recall_at_5"] == 1.0
    none = evaluate_scores(scores, np.zeros((4, 4), bool))
    assert none["recall_at_1"] is None and none["auc_pr"] is None
    assert none["n_queries_with_match"] == 0
    json.dumps(none, allow_nan=False)


def test_evaluate_scores_default_confidence_is_the_best_score():
    scores = np.array([[0.9, 0.1], [0.2, 0.3], [0.6, 0.5]])
    truth = _truth((3, 2), [(0, 0), (1, 0), (2, 0)])
    out, curve = evaluate_scores(scores, truth, return_curve=True)
    np.testing.assert_array_equal(curve["threshold"], [0.9, 0.6, 0.3])
    np.testing.assert_array_equal(curve["tp"], [1, 2, 2])
    assert out["recall_at_100_precision"] == pytest.approx(2 / 3)
    out2 = evaluate_scores(scores, truth, confidence=[0.1, 0.9, 0.5])
    assert out2["recall_at_100_precision"] == 0.0


def test_extra_ks_and_same_ranking_through_log_softmax():
    rng = np.random.default_rng(3)
    scores = rng.random((50, 20))
    truth = rng.random((50, 20)) < 0.1
    lp = scores_to_log_posterior(scores, temperature=0.1)
    np.testing.assert_allclose(np.exp(lp).sum(axis=1), 1.0)
    a = evaluate_scores(scores, truth, ks=(3,))
    b = evaluate_matches(lp, truth, ks=(3,))
    for k in (1, 3, 5, 10):
        assert a[f"recall_at_{k}"] == b[f"recall_at_{k}"] == recall_at_k(scores, truth, k)
    # The ranks agree; the confidence of the log posterior is its best place's posterior.
    np.testing.assert_allclose(posterior_confidence(lp), np.exp(lp.max(axis=1)))


def test_write_pr_csv_round_trips(tmp_path):
    curve = pr_curve([0.9, 0.8, 0.8, 1 / 3], [True, False, True, False], [True, True, True, True])
    path = tmp_path / "pr.csv"
    write_pr_csv(path, curve)
    assert not (tmp_path / "pr.csv.tmp").exists()
    rows = list(csv.DictReader(path.open()))
    assert list(rows[0]) == ["threshold", "precision", "recall", "tp", "fp"]
    assert [float(r["threshold"]) for r in rows] == curve["threshold"].tolist()
    assert [float(r["precision"]) for r in rows] == curve["precision"].tolist()
    assert [float(r["recall"]) for r in rows] == curve["recall"].tolist()
    assert [int(r["tp"]) for r in rows] == [1, 2, 2]


def test_tie_fair_recall_counts_ties_at_the_top_as_chance():
    from bmmplace.evaluation.metrics import evaluate_scores, tie_fair_recall_at_1

    truth = np.array([[1, 0, 0, 0], [0, 0, 0, 1], [0, 1, 0, 0]], dtype=bool)
    scores = np.array(
        [
            [5.0, 5.0, 5.0, 5.0],  # four tied: true place is 1 of 4 -> 0.25
            [0.0, 1.0, 2.0, 3.0],  # clear hit -> 1
            [2.0, 2.0, 0.0, 0.0],
        ]
    )  # two tied, one true -> 0.5
    fair, tied = tie_fair_recall_at_1(scores, truth)
    assert fair == pytest.approx((0.25 + 1 + 0.5) / 3)
    assert tied == pytest.approx(2 / 3)
    m = evaluate_scores(scores, truth)
    assert m["recall_at_1"] == pytest.approx(2 / 3)  # the stable order's lucky hit on query 0
    assert m["recall_at_1_tie_fair"] == pytest.approx(fair)


def test_confidence_is_the_posterior_mass_near_the_best_place():
    from bmmplace.model.posterior import place_neighbourhood

    # Places 0 and 1 are 1 m apart, 2 and 3 too; the two pairs 10 m apart.
    poses = np.array([[0.0, 0, 0], [1, 0, 0], [10, 0, 0], [11, 0, 0]])
    lp = np.log(np.array([[0.4, 0.3, 0.2, 0.1], [0.1, 0.2, 0.45, 0.25]]))
    near = place_neighbourhood(poses, 1.5)
    assert near.toarray().astype(int).tolist() == [[1, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 1], [0, 0, 1, 1]]
    np.testing.assert_allclose(posterior_confidence(lp, near=near), [0.7, 0.7])
    np.testing.assert_allclose(posterior_confidence(lp), [0.4, 0.45])  # the best place alone
    np.testing.assert_allclose(posterior_confidence(lp, p_new=[0.5, 0.0], near=near), [0.35, 0.7])
    # A pose unknown, or no radius: no neighbourhood.
    bad = poses.copy()
    bad[1, 0] = np.nan
    assert place_neighbourhood(bad, 1.5) is None and place_neighbourhood(poses, None) is None
    # evaluate_matches scores the views by it.
    truth = np.array([[True, True, False, False], [False, False, True, True]])
    m = evaluate_matches(lp, truth, near=near)
    assert m["mean_confidence_correct"] == pytest.approx(0.7)
    # Over blocks of rows (2,500 views, 300 places scattered over 50 m): the mass within 3 m.
    rng = np.random.default_rng(0)
    K = 300
    poses = np.column_stack([rng.uniform(0, 50, K), rng.uniform(0, 50, K), np.zeros(K)])
    lp = rng.normal(0, 3, (2500, K))
    lp -= np.log(np.exp(lp).sum(axis=1, keepdims=True))
    best = lp.argmax(axis=1)
    within = np.linalg.norm(poses[best][:, None, :2] - poses[None, :, :2], axis=2) <= 3.0
    got = posterior_confidence(lp, near=place_neighbourhood(poses, 3.0))
    np.testing.assert_allclose(got, (np.exp(lp) * within).sum(axis=1), rtol=1e-12, atol=1e-15)
