"""Tests of bmmplace.model.calibration: learnt block weights, the new-place model, the
temperature, and true places by the reference poses."""

import warnings

import numpy as np
import pytest
import scipy.sparse as sp

from bmmplace import BernoulliMixture
from bmmplace.errors import ConfigError, DataError
from bmmplace.model.calibration import Calibration, ReferenceTruth, split_config


def fit(X, blocks=None, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return BernoulliMixture("views", random_state=0, **kw).fit(X, blocks)


def landmarks(pos, n_land, length, q, rng, span):
    """Bits of landmarks each visible over ``length`` consecutive positions, detected with q."""
    start = rng.uniform(-length, span, n_land)
    vis = (pos[:, None] >= start) & (pos[:, None] < start + length)
    return vis & (rng.random(vis.shape) < q)


def test_learnt_weighting_downweights_a_noise_block():
    rng = np.random.default_rng(1)
    n, N = 80, 300
    # Informative block: each landmark visible over 6 consecutive views; noise block: random.
    good = landmarks(np.arange(n), N, 6, 0.25, rng, n)
    bad = rng.random((n, 2000)) < 0.05
    X = sp.csr_matrix(np.hstack([good, bad]).astype(np.uint8))
    blocks = np.array(["good"] * N + ["bad"] * 2000)
    m = fit(X, blocks)
    cal = Calibration.fit(m, X, learn_weights=True, seed=0)
    w = dict(zip(m.block_labels_, cal.block_weights))
    assert w["good"] > 2 * w["bad"]
    assert cal.learnt_objective > -1.5
    assert np.all(m.block_weights_ == 1.0)  # the estimator itself is untouched


def test_learnt_weights_never_lose_to_equal_weights_and_p_new_is_calibrated():
    rng = np.random.default_rng(2)
    n = 120
    X = sp.csr_matrix(landmarks(np.arange(n), 200, 8, 0.5, rng, n).astype(np.uint8))
    m = fit(X)
    cal = Calibration.fit(m, X, learn_weights=True, seed=0)
    assert cal.learnt_objective >= cal.learnt_objective_equal
    assert cal.new_place_scale > 0  # p_new keeps the ranking of the ratio
    r = Calibration.from_arrays(cal.to_arrays())
    assert np.array_equal(r.block_weights, cal.block_weights) and r.truth == "window"
    assert (r.new_place_scale, r.new_place_offset, r.temperature) == (cal.new_place_scale, cal.new_place_offset, 1.0)


def loop_reference(seed=0):
    """A reference that drives a loop of 40 places twice (views 0-39, then 40-79 at the same
    places), with a ``place`` block (landmarks fixed in the world) and a ``time`` block (bits
    that drift with time whatever the place, e.g. lighting)."""
    rng = np.random.default_rng(seed)
    n = 80
    place = np.arange(n) % 40
    world = landmarks(np.arange(40), 600, 4, 1.0, rng, 40)[place] & (rng.random((n, 600)) < 0.6)
    drift = landmarks(np.arange(n), 600, 4, 0.6, rng, n)
    X = sp.csr_matrix(np.hstack([world, drift]).astype(np.uint8))
    blocks = np.array(["place"] * 600 + ["time"] * 600)
    poses = np.column_stack([place * 1.0, np.zeros(n), np.zeros(n)])
    return X, blocks, poses


def test_reference_poses_decide_true_places_so_loops_inside_the_reference_count():
    X, blocks, poses = loop_reference()
    by_pose = ReferenceTruth(80, window=2, place_poses=poses, radius_m=1.5)
    by_index = ReferenceTruth(80, window=2)
    t_pose, t_idx = by_pose.true_places(np.array([45])), by_index.true_places(np.array([45]))
    assert t_pose[0, 5] and t_pose[0, 44] and t_pose[0, 46] and not t_pose[0, 45]  # the revisit is true
    assert not t_idx[0, 5] and t_idx[0, 43] and t_idx[0, 47]
    assert by_pose.unrelated_places(np.array([45]))[0, 20] and not by_pose.unrelated_places(np.array([45]))[0, 5]
    # Learnt weights: by index the revisit is a wrong match, so the place block (which finds it)
    # loses to the drifting one; by pose it is a true one, and the place block wins.
    m = fit(X, blocks)
    w_idx = Calibration.fit(m, X, learn_weights=True, seed=0).block_weights
    cal = Calibration.fit(m, X, learn_weights=True, place_poses=poses, radius_m=1.5, seed=0)
    assert cal.truth == "poses"
    ratio_idx, ratio_pose = w_idx[0] / w_idx[1], cal.block_weights[0] / cal.block_weights[1]
    assert ratio_pose > 2 * ratio_idx, (w_idx, cal.block_weights)
    # Unknown poses fall back to the sequence window.
    nan = poses.copy()
    nan[3] = np.nan
    assert Calibration.fit(m, X, place_poses=nan, radius_m=1.5, seed=0).truth == "window"


def test_same_pass_and_revisits_by_hand():
    # A corridor driven out (x = 0 … 10, views 0-10) and back (x = 10 … 0, views 11-21), radius 1.5.
    x = np.concatenate([np.arange(11.0), np.arange(10.0, -1.0, -1.0)])
    t = ReferenceTruth(22, window=2, place_poses=np.column_stack([x, 0 * x, 0 * x]), radius_m=1.5)
    own = t.same_pass(np.array([0, 8, 9]))
    assert np.flatnonzero(own[0]).tolist() == [0, 1]  # x = 0, 1; x = 2 is out of the radius
    assert np.flatnonzero(own[1]).tolist() == [7, 8, 9]  # x = 7, 8, 9; x = 10 is out
    assert np.flatnonzero(own[2]).tolist() == [8, 9, 10, 11, 12, 13]  # the turn stays within 1.5 of x = 9
    rev = t.revisited()
    # Every view but those at the turn (x = 9, 10, whose other views are their own pass).
    assert np.flatnonzero(~rev).tolist() == [9, 10, 11, 12]
    # Without poses no view is known to be revisited.
    assert not ReferenceTruth(22, window=2).revisited().any()


def test_learning_on_revisits_favours_the_block_that_finds_them():
    # The time block is shared by consecutive views only; the place block also by the second lap.
    # Matching each view only against the other lap leaves the time block nothing to find.
    X, blocks, poses = loop_reference()
    m = fit(X, blocks)
    kw = dict(learn_weights=True, place_poses=poses, radius_m=1.5, seed=0)
    w_nb = Calibration.fit(m, X, **kw).block_weights
    w_rev = Calibration.fit(m, X, learn_pairs="revisits", **kw).block_weights
    w_both = Calibration.fit(m, X, learn_pairs="both", **kw).block_weights
    assert w_rev[0] / w_rev[1] > 2 * w_nb[0] / w_nb[1], (w_nb, w_rev)
    assert w_rev[0] / w_rev[1] >= w_both[0] / w_both[1] >= w_nb[0] / w_nb[1], (w_nb, w_both, w_rev)
    # auto: 80 revisited views (>= 30) learn as revisits; with poses unknown, as neighbours.
    assert np.allclose(Calibration.fit(m, X, learn_pairs="auto", **kw).block_weights, w_rev)
    w_auto = Calibration.fit(m, X, learn_weights=True, learn_pairs="auto", seed=0).block_weights
    assert np.allclose(w_auto, Calibration.fit(m, X, learn_weights=True, seed=0).block_weights)


def test_apart_views_by_hand():
    x = np.array([0.0, 0.5, 1.0, 1.5, 5.0, 5.5])
    t = ReferenceTruth(6, window=2, place_poses=np.column_stack([x, 0 * x, 0 * x]), radius_m=1.5)
    # A true place more than 2 views away: views 0 and 3, 1.5 m apart; view 4's only one is next to it.
    assert t.apart().tolist() == [True, False, False, True, False, False]
    assert not ReferenceTruth(6, window=2).apart().any()
    # Against every pair by brute force, on a random walk that crosses itself.
    rng = np.random.default_rng(3)
    xy = np.cumsum(rng.normal(0, 1, (300, 2)), axis=0)
    t = ReferenceTruth(300, window=2, place_poses=np.column_stack([xy, 0 * xy[:, 0]]), radius_m=3.0)
    idx = np.arange(300)
    want = (t.true_places(idx) & (np.abs(idx[:, None] - idx[None, :]) > 2)).any(axis=1)
    assert 0 < want.sum() < 300 and np.array_equal(t.apart(), want)


def test_rendered_views_count_at_their_sources_moment_by_hand():
    from bmmplace.stages.build_fim import scanned_positions

    # Scanned views 0, 1, 2, 3 (x = 0, 0.5, 1.0, 1.5 m), each followed by its rendered view.
    rf = np.array([-1, 0, -1, 2, -1, 4, -1, 6])
    pos = scanned_positions(rf)
    assert pos.tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    x = np.repeat([0.0, 0.5, 1.0, 1.5], 2)
    poses = np.column_stack([x, 0 * x, 0 * x])
    t = ReferenceTruth(8, window=2, place_poses=poses, radius_m=1.5, positions=pos)
    # A view's rendered twin is the same moment: not a true place of it (as it is not of
    # itself), and view 0 is apart from view 3 (three scans later), as without rendering; by
    # index view 0 would be "apart" from its neighbour's twin, three places on.
    assert t.true_places(np.array([0]))[0].tolist() == [False, False, True, True, True, True, True, True]
    assert t.apart().tolist() == [True, True, False, False, False, False, True, True]
    plain = ReferenceTruth(8, window=2, place_poses=poses, radius_m=1.5)
    assert plain.apart().tolist() == [True, True, True, True, True, True, True, True]
    with pytest.raises(DataError, match="3 sequence positions for 8"):
        ReferenceTruth(8, window=2, positions=[0, 1, 2])


def test_learning_on_views_apart_favours_the_block_that_holds_over_metres():
    # A corridor of 120 views 0.5 m apart.  The place block's landmarks are seen over 6 views
    # (3 m); the time block's bits are shared by a view and the next only (a scan and the next
    # one, a moment later).  Next to each other both find the true place; 3 views (1.5 m) apart
    # only the place block does.
    rng = np.random.default_rng(4)
    n = 120
    place = landmarks(np.arange(n), 400, 6, 0.5, rng, n)
    time_ = landmarks(np.arange(n), 800, 2, 0.9, rng, n)
    X = sp.csr_matrix(np.hstack([place, time_]).astype(np.uint8))
    blocks = np.array(["place"] * 400 + ["time"] * 800)
    poses = np.column_stack([np.arange(n) * 0.5, np.zeros(n), np.zeros(n)])
    m = fit(X, blocks)
    kw = dict(learn_weights=True, place_poses=poses, radius_m=1.5, seed=0)
    w_nb = Calibration.fit(m, X, **kw).block_weights
    w_apart = Calibration.fit(m, X, learn_pairs="apart", **kw).block_weights
    assert list(m.block_labels_) == ["place", "time"]
    assert w_apart[0] / w_apart[1] > 2 * w_nb[0] / w_nb[1], (w_nb, w_apart)
    # Without poses there are no views known to be apart: the neighbours' weights.
    w0 = Calibration.fit(m, X, learn_weights=True, learn_pairs="apart", seed=0).block_weights
    assert np.allclose(w0, Calibration.fit(m, X, learn_weights=True, seed=0).block_weights)


def route(n_views=120, n_land=300, q=0.3, dup=20, seed=0):
    """A route seen twice in which every landmark fires ``dup`` identical bits (correlated
    features, as SIFT words of one object): the mixture counts each as independent evidence,
    so its posterior is far too sure of itself, right or wrong."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-10, n_views, n_land)
    length = rng.integers(3, 12, n_land)

    def views(pos):
        vis = (pos[:, None] >= start) & (pos[:, None] < start + length)
        bits = (vis & (rng.random(vis.shape) < q)) | (rng.random(vis.shape) < 0.002)
        return sp.csr_matrix(np.repeat(bits, dup, axis=1).astype(np.uint8))

    work_pos = np.arange(n_views) + rng.uniform(-0.5, 0.5, n_views)
    return views(np.arange(n_views, dtype=float)), views(work_pos), np.rint(work_pos).astype(int)


def log_loss(out, truth):
    """Held-out log loss of "the best place is right" under the reported confidence."""
    right = np.abs(out["best_place"] - truth) <= 1
    c = np.clip(out["confidence"], 1e-12, 1 - 1e-12)
    return -float(np.mean(np.where(right, np.log(c), np.log(1 - c)))), right


def test_temperature_makes_held_out_confidence_calibrated():
    ref, work, truth = route()
    m = fit(ref, noise="estimated")
    plain = Calibration.fit(m, ref, seed=0)
    hot = Calibration.fit(m, ref, temperature="learnt", seed=0)
    assert plain.temperature == 1.0 and hot.temperature > 5  # near the 20 copies per landmark
    Z = m.predict_proba(ref)
    before, right = log_loss(plain.match(m, Z, work, {}), truth)
    after, right2 = log_loss(hot.match(m, Z, work, {}), truth)
    assert np.array_equal(right, right2)  # uniform prior: same best places
    assert 0.2 < right.mean() < 0.9
    assert after < 0.5 * before, (before, after)
    r = Calibration.from_arrays(hot.to_arrays())
    assert r.temperature == hot.temperature


def test_split_config_and_bad_settings():
    from bmmplace import config

    est, cal = split_config(config.defaults()["model"])
    assert est["weighting"] == "none" and cal["learn_weights"] is True
    assert set(cal) == {"learn_window", "learn_max_views", "learn_pairs", "temperature", "learn_weights"}
    assert not set(cal) - {"learn_weights"} & set(est)
    X, _, poses = loop_reference()
    m = fit(X)
    with pytest.raises(ConfigError, match="model.temperature"):
        Calibration.fit(m, X, temperature="hot")
    with pytest.raises(ConfigError, match="model.learn_pairs"):
        Calibration.fit(m, X, learn_pairs="pairs")
    with pytest.raises(ConfigError, match="radius"):
        Calibration.fit(m, X, place_poses=poses, radius_m=None)


def test_weights_adapted_on_the_working_log_favour_the_block_that_still_holds():
    # Reference: two laps of 40 places with a place block and a time block that drifts with
    # the run; working log: a third lap on another day, whose time bits are drawn afresh.
    # Nothing labels the working views, but consecutive ones should land on linked places.
    X, blocks, poses = loop_reference(seed=1)
    rng = np.random.default_rng(7)
    world = landmarks(np.arange(40), 600, 4, 1.0, np.random.default_rng(1), 40)
    Q = np.hstack([world & (rng.random((40, 600)) < 0.6), landmarks(np.arange(40), 600, 4, 0.6, rng, 40)])
    Q = sp.csr_matrix(Q.astype(np.uint8))
    # The channel from consecutive views (noise_lag 1), which the time block's bits survive.
    m = fit(X, blocks, noise_lag=1)
    # Weights learnt by the sequence window (as without poses): the time block looks good there.
    cal = Calibration.fit(m, X, learn_weights=True, seed=0)
    Z = cal.responsibilities(m, X)
    base = {"prior": "uniform", "place_poses": poses, "sequence_radius_m": 1.5}
    plain = cal.match(m, Z, Q, base)
    adapted = cal.match(m, Z, Q, {**base, "ordered": True})
    np.testing.assert_array_equal(plain["block_weights"], cal.block_weights)  # not time-ordered: as learnt
    w0, w1 = cal.block_weights, adapted["block_weights"]
    assert w1[0] / w1[1] > 1.5 * w0[0] / w0[1], (w0, w1)

    def recall(out):
        best = np.argmax(out["log_posterior"], axis=1) % 40
        return np.mean(np.abs(best - np.arange(40)) <= 1)

    assert recall(adapted) > recall(plain) + 0.5  # measured 0.10 -> 0.975
    # Measured 3 views apart (the default), the time block's bits, which last 4 views, flip
    # far more often: its channel is noisier and the plain match is already better (0.725).
    m3 = fit(X, blocks)
    assert m3.noise_lag == 3 and m3.block_fn_[1] > m.block_fn_[1] + 0.2, (m.block_fn_, m3.block_fn_)
    cal3 = Calibration.fit(m3, X, learn_weights=True, seed=0)
    assert recall(cal3.match(m3, cal3.responsibilities(m3, X), Q, base)) > recall(plain) + 0.3
    # The sequence prior keeps the learnt weights; so does adapt_weights off.
    seq = cal.match(m, Z, Q, {**base, "ordered": True, "prior": "sequence"})
    off = cal.match(m, Z, Q, {**base, "ordered": True, "adapt_weights": False})
    np.testing.assert_array_equal(seq["block_weights"], cal.block_weights)
    np.testing.assert_array_equal(off["block_weights"], cal.block_weights)
    # A strength so large the weights cannot move: the learnt ones, to the optimiser's tolerance.
    stiff = cal.match(m, Z, Q, {**base, "ordered": True, "adapt_strength": 1e6})
    np.testing.assert_allclose(stiff["block_weights"], cal.block_weights, rtol=1e-3)


def test_coherence_objective_gradient_matches_finite_differences():
    from bmmplace.model.calibration import coherence_objective
    from bmmplace.model.posterior import sequence_links

    rng = np.random.default_rng(3)
    n, K = 9, 7
    Pb = [rng.normal(0, 4, (n, K)) for _ in range(3)]
    const = rng.normal(0, 1, K)
    A = sequence_links(K, 1, np.column_stack([np.arange(K) % 4 * 1.0, np.zeros(K)]), 0.5)  # 0~4, 1~5, 2~6
    assert A[0, 4] == 1 and A[0, 2] == 0
    u0 = rng.normal(0, 0.5, 3)
    u = u0 + rng.normal(0, 0.3, 3)
    val, g = coherence_objective(u, const, Pb, A, u0, 0.3)
    num = np.zeros(3)
    for b in range(3):
        e = np.zeros(3)
        e[b] = 1e-6
        num[b] = (
            coherence_objective(u + e, const, Pb, A, u0, 0.3)[0] - coherence_objective(u - e, const, Pb, A, u0, 0.3)[0]
        ) / 2e-6
    np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-8)
    # At u0 with no penalty pulling, the value is the mean negative log link probability.
    v0, _ = coherence_objective(u0, const, Pb, A, u0, 0.0)
    S = const + sum(np.exp(a) * L for a, L in zip(u0, Pb))
    P = np.exp(S - S.max(axis=1, keepdims=True))
    P /= P.sum(axis=1, keepdims=True)
    want = -np.mean([np.log(P[q] @ A.toarray() @ P[q + 1]) for q in range(n - 1)])
    assert v0 == pytest.approx(want, rel=1e-12)
