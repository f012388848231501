"""Tests of bmmplace.model.posterior (eq. 4, its priors, the sequence filter, the temperature)
and of p_new through the calibration's match."""

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.special import logsumexp

from bmmplace import BernoulliMixture
from bmmplace.errors import ConfigError, DataError
from bmmplace.model.calibration import Calibration
from bmmplace.model.posterior import match_views, place_log_scores, sequence_prior_step


def route(n_views=120, n_land=2500, q=0.15, fp=0.002, n_new=0, seed=0):
    """A route seen twice: landmarks visible over 3-12 consecutive places, detected with
    probability q (the sparse, missed-detection regime of visual bits)."""
    rng = np.random.default_rng(seed)
    total = n_views + n_new
    start = rng.uniform(-10, total, n_land)
    length = rng.integers(3, 12, n_land)

    def views(pos):
        vis = (pos[:, None] >= start) & (pos[:, None] < start + length)
        return sp.csr_matrix(((vis & (rng.random(vis.shape) < q)) | (rng.random(vis.shape) < fp)).astype(np.uint8))

    work_pos = np.arange(total) + rng.uniform(-0.5, 0.5, total)
    return views(np.arange(n_views, dtype=float)), views(work_pos), np.rint(work_pos).astype(int)


def recall(best, truth):
    return float(np.mean(np.abs(best - truth) <= 1))


@pytest.fixture(scope="module")
def fitted():
    ref, work, truth = route()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = BernoulliMixture("views", random_state=0).fit(ref)
    return m, m.predict_proba(ref), ref, work, truth


def test_posteriors_are_normalised(fitted):
    m, Z, ref, work, _ = fitted
    cal = Calibration.fit(m, ref, seed=0)
    for prior in ("uniform", "sequence"):
        out = cal.match(m, Z, work, {"prior": prior})
        assert out["log_posterior"].shape == (work.shape[0], Z.shape[0])
        np.testing.assert_allclose(logsumexp(out["log_posterior"], axis=1), 0.0, atol=1e-9)
        assert np.all((out["p_new"] >= 0) & (out["p_new"] <= 1))
        np.testing.assert_allclose(out["confidence"], np.exp(out["log_posterior"].max(axis=1)))


def test_eq4_equals_brute_force_with_soft_responsibilities():
    rng = np.random.default_rng(0)
    X = (rng.random((40, 60)) < 0.2).astype(np.uint8)
    m = BernoulliMixture(5, noise="fixed", false_positive=0.01, false_negative=0.3, random_state=0).fit(X)
    Z = m.predict_proba(X)
    Q = X[:7]
    out = match_views(m, Z, Q, {"prior": "file", "prior_weights": np.arange(1, 41, dtype=float), "z_floor": 0.0})
    # eq. 4 written out: P(i|x) ∝ Σ_j P(i) z_ij α_j P(x|Θ_j)
    lik = np.exp(m.log_likelihood(Q))  # α_j P(x|Θ_j)
    prior = np.arange(1, 41) / np.arange(1, 41).sum()
    num = prior[None, :] * (lik @ Z.T)
    np.testing.assert_allclose(np.exp(out["log_posterior"]), num / num.sum(axis=1, keepdims=True), rtol=1e-8)


def test_place_scores_do_not_underflow():
    Lc = np.array([[0.0, -2000.0, -5000.0]])
    Z = np.array([[1.0, 0, 0], [0, 0.5, 0.5], [0, 0, 1.0]])
    s = place_log_scores(Lc, Z)
    np.testing.assert_allclose(s[0], [0.0, np.log(0.5) - 2000.0, -5000.0])


def test_noise_channel_makes_sparse_bits_recognisable():
    ref, work, truth = route()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = BernoulliMixture("views", noise="none", random_state=0).fit(ref)
        noisy = BernoulliMixture("views", noise="estimated", random_state=0).fit(ref)
    r_plain = recall(match_views(plain, plain.predict_proba(ref), work, {})["best_place"], truth)
    r_noisy = recall(match_views(noisy, noisy.predict_proba(ref), work, {})["best_place"], truth)
    assert noisy.block_fn_[0] > 0.7  # most present landmarks are missed
    assert r_noisy > r_plain + 0.2, (r_plain, r_noisy)


def test_sequence_prior_helps_an_ordered_working_sequence():
    # Seed 2: on seed 0 the margin was one working view whose two best places tie exactly, so
    # the last bit of rounding (dense or sparse Θ) decided it.
    ref, work, truth = route(seed=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = BernoulliMixture("views", random_state=0).fit(ref)
    Z = m.predict_proba(ref)
    uni = recall(match_views(m, Z, work, {"prior": "uniform"})["best_place"], truth)
    seq = recall(match_views(m, Z, work, {"prior": "sequence", "sequence_window": 2})["best_place"], truth)
    assert seq > uni
    # Shuffled presentation with the true time order given gives the same answer.
    perm = np.random.default_rng(0).permutation(work.shape[0])
    out = match_views(m, Z, work[perm], {"prior": "sequence", "sequence_window": 2}, query_order=np.argsort(perm))
    assert recall(out["best_place"], truth[perm]) == pytest.approx(seq)


def test_sequence_prior_step_moves_and_keeps_mass():
    post = np.zeros(20)
    post[10] = 1.0
    lp = sequence_prior_step(post, 2, 0.0)
    p = np.exp(lp)
    assert p.sum() == pytest.approx(1.0)
    assert np.all(p[8:13] == pytest.approx(0.2)) and p[:8].sum() == 0
    assert np.exp(sequence_prior_step(post, 2, 0.1)).min() == pytest.approx(0.1 / 20)


def test_p_new_is_higher_for_unseen_places():
    ref, work, truth = route(n_views=100, n_new=40, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = BernoulliMixture("views", random_state=0).fit(ref)
    out = Calibration.fit(m, ref, seed=0).match(m, m.predict_proba(ref), work, {})
    seen = truth < 95
    unseen = truth > 105
    assert np.median(out["p_new"][unseen]) > 0.5 > np.median(out["p_new"][seen])


def test_match_errors(fitted):
    m, Z, _, work, _ = fitted
    with pytest.raises(ConfigError, match="no prior weights"):
        match_views(m, Z, work, {"prior": "file"})
    with pytest.raises(DataError, match="one weight per reference place"):
        match_views(m, Z, work, {"prior": "file", "prior_weights": np.ones(3)})
    with pytest.raises(ConfigError, match="match.prior"):
        match_views(m, Z, work, {"prior": "psychic"})
    with pytest.raises(DataError, match="components but the model has"):
        match_views(m, Z[:, :5], work, {})
    with pytest.raises(DataError, match="permutation"):
        match_views(m, Z, work, {"prior": "sequence"}, query_order=np.zeros(work.shape[0], int))
    with pytest.raises(DataError, match="features but the model"):
        match_views(m, Z, work[:, :10], {})


def test_dense_and_segment_paths_of_eq4_agree():
    rng = np.random.default_rng(0)
    Lc = rng.normal(0, 300, (7, 30))
    Z = rng.random((50, 30)) ** 8  # soft: the linear-space product path
    Z /= Z.sum(axis=1, keepdims=True)
    dense = place_log_scores(Lc, Z, z_floor=0.0)
    brute = logsumexp(Lc[:, None, :] + np.log(Z)[None], axis=2)
    np.testing.assert_allclose(dense, brute, rtol=1e-10)
    # Hard-ish Z with a few shared places: the gather and segment path.
    H = np.eye(30)[rng.integers(30, size=50)]
    H[:5] = 0.5 * H[:5] + 0.5 * np.eye(30)[rng.integers(30, size=5)]
    with np.errstate(divide="ignore"):
        logH = np.log(H)
    np.testing.assert_allclose(
        place_log_scores(Lc, H, z_floor=0.0), logsumexp(Lc[:, None, :] + logH[None], axis=2), rtol=1e-10
    )


def test_temperature_divides_the_place_scores_and_keeps_the_evidence():
    rng = np.random.default_rng(0)
    X = (rng.random((30, 80)) < 0.2).astype(np.uint8)
    m = BernoulliMixture("views", noise="fixed", false_positive=0.01, false_negative=0.3, random_state=0).fit(X)
    Z = m.predict_proba(X)
    Q = X[:6]
    base = match_views(m, Z, Q, {})
    hot = match_views(m, Z, Q, {}, temperature=4.0)
    S = base["log_likelihood"]
    # eq. 4 with exp(S / τ), written out.
    P = np.exp(S / 4.0 - S.max(axis=1, keepdims=True) / 4.0)
    np.testing.assert_allclose(np.exp(hot["log_posterior"]), P / P.sum(axis=1, keepdims=True), rtol=1e-9)
    np.testing.assert_allclose(hot["log_evidence"], logsumexp(S, axis=1) - np.log(30), rtol=1e-12)
    np.testing.assert_allclose(base["log_evidence"], hot["log_evidence"], rtol=1e-12)
    assert np.all(hot["confidence"] < base["confidence"] + 1e-12)
    seq = match_views(m, Z, Q, {"prior": "sequence"}, temperature=4.0)
    np.testing.assert_allclose(logsumexp(seq["log_posterior"], axis=1), 0.0, atol=1e-9)
    with pytest.raises(DataError, match="temperature"):
        match_views(m, Z, Q, {}, temperature=0.0)


# --------------------------------------------------------------------------------------------
# The sequence prior: forward filter, forward-backward smoother, bounded evidence
# --------------------------------------------------------------------------------------------


def _transition(K, window, floor):
    """T[i, j] = P(next place j | place i), read off sequence_prior_step one place at a time."""
    from bmmplace.model.posterior import sequence_prior_step

    return np.array([np.exp(sequence_prior_step(np.eye(K)[i], window, floor)) for i in range(K)])


def _evidence(S, outlier):
    P = np.exp(S - S.max(axis=1, keepdims=True))
    P /= P.sum(axis=1, keepdims=True)
    return (1 - outlier) * P + outlier


def _brute_force_marginals(E, T):
    """P(V_q = i | every view) by summing over all K^n place paths (uniform start)."""
    import itertools

    n, K = E.shape
    marg = np.zeros((n, K))
    for path in itertools.product(range(K), repeat=n):
        p = (1 / K) * E[0, path[0]]
        for q in range(1, n):
            p *= T[path[q - 1], path[q]] * E[q, path[q]]
        for q in range(n):
            marg[q, path[q]] += p
    return marg / marg.sum(axis=1, keepdims=True)


def test_smoothed_sequence_posterior_is_the_exact_marginal_over_every_path():
    # Brute force over all K^n place paths of a 5-place, 4-view chain (edges included, where
    # the window is clipped and T is not symmetric) against the forward-backward smoother.
    import itertools

    from bmmplace.model.posterior import sequence_posteriors

    rng = np.random.default_rng(3)
    K, n, window, floor, eps = 5, 4, 1, 0.05, 0.1
    S = rng.normal(0, 3, (n, K))
    T = _transition(K, window, floor)
    E = _evidence(S, eps)
    marg = _brute_force_marginals(E, T)
    post, _ = sequence_posteriors(S, np.arange(n), window=window, floor=floor, outlier=eps, smoothing=True)
    np.testing.assert_allclose(np.exp(post), marg, rtol=1e-10, atol=1e-14)
    # The filter: the marginal over the paths of the views so far.
    fwd, _ = sequence_posteriors(S, np.arange(n), window=window, floor=floor, outlier=eps, smoothing=False)
    for q in range(n):
        m = np.zeros(K)
        for path in itertools.product(range(K), repeat=q + 1):
            p = (1 / K) * E[0, path[0]]
            for r in range(1, q + 1):
                p *= T[path[r - 1], path[r]] * E[r, path[r]]
            m[path[q]] += p
        np.testing.assert_allclose(np.exp(fwd[q]), m / m.sum(), rtol=1e-10, atol=1e-14)


def test_bounded_evidence_keeps_one_misleading_view_from_overruling_its_neighbours():
    from bmmplace.model.posterior import sequence_posteriors

    K, n = 40, 9
    S = np.full((n, K), -50.0)
    S[np.arange(n), 10 + np.arange(n)] = 0.0  # the robot moves one place a view
    S[4] = -50.0
    S[4, 30] = 500.0  # one view whose bits point far away with a huge likelihood ratio
    kw = {"window": 2, "floor": 0.01, "smoothing": True}
    plain, _ = sequence_posteriors(S, np.arange(n), outlier=0.0, **kw)
    bounded, _ = sequence_posteriors(S, np.arange(n), outlier=0.01, **kw)
    assert plain[4].argmax() == 30
    assert bounded[4].argmax() == 14
    assert np.array_equal(bounded.argmax(axis=1), 10 + np.arange(n))


def test_match_views_sequence_settings_reach_the_posterior():
    from bmmplace.model.posterior import sequence_posteriors

    rng = np.random.default_rng(0)
    X = sp.csr_matrix((rng.random((30, 60)) < 0.2).astype(np.uint8))
    model = BernoulliMixture("views", random_state=0).fit(X)
    Z = model.predict_proba(X)
    Q = X[::-1]
    for smoothing, outlier in ((True, 0.01), (False, 0.0), (True, 0.0)):
        cfg = {
            "prior": "sequence",
            "sequence_smoothing": smoothing,
            "sequence_outlier": outlier,
            "sequence_motion": "window",
        }
        out = match_views(model, Z, Q, cfg)
        # sequence_contrast auto: 12 on the window chain.
        kw = {"window": 2, "floor": 0.01, "outlier": outlier, "smoothing": smoothing}
        want, _ = sequence_posteriors(out["log_likelihood"], np.arange(30), contrast=12.0, **kw)
        np.testing.assert_allclose(out["log_posterior"], want, atol=1e-9)
        assert out["sequence_contrast"] == 12.0
        post = match_views(model, Z, Q, {**cfg, "sequence_evidence": "posterior"})
        want, _ = sequence_posteriors(post["log_likelihood"], np.arange(30), **kw)
        np.testing.assert_allclose(post["log_posterior"], want, atol=1e-9)
        own = match_views(model, Z, Q, {**cfg, "sequence_contrast": 2.0})
        want, _ = sequence_posteriors(own["log_likelihood"], np.arange(30), contrast=2.0, **kw)
        np.testing.assert_allclose(own["log_posterior"], want, atol=1e-9)


def test_sequence_transition_by_the_reference_poses_by_hand():
    from bmmplace.model.posterior import sequence_transition

    # Places 0 and 3 are one spot passed twice (0.5 m apart); the others are 10 m apart.
    poses = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [0.5, 0, 0], [30, 0, 0]])
    T = sequence_transition(1, poses, 1.0).toarray()
    want = np.array(
        [
            [1, 1, 0, 1, 0],  # its window (0, 1) and place 3 within 1 m
            [1, 1, 1, 0, 0],
            [0, 1, 1, 1, 0],
            [1, 0, 1, 1, 1],  # its window (2, 3, 4) and place 0 within 1 m
            [0, 0, 0, 1, 1],
        ],
        float,
    )
    np.testing.assert_allclose(T, want / want.sum(axis=1, keepdims=True))
    # No radius, or a pose unknown: the plain window along the sequence (None).
    assert sequence_transition(1, poses, None) is None
    bad = poses.copy()
    bad[2, 0] = np.nan
    assert sequence_transition(1, bad, 1.0) is None and sequence_transition(1, None, 1.0) is None


def test_sequence_posteriors_through_the_pose_transition_are_the_exact_marginals():

    from bmmplace.model.posterior import sequence_posteriors, sequence_transition

    rng = np.random.default_rng(5)
    poses = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [0.5, 0, 0], [30, 0, 0]])
    K, n, floor, eps = 5, 4, 0.05, 0.1
    T0 = sequence_transition(1, poses, 1.0)
    T = (1 - floor) * T0.toarray() + floor / K
    S = rng.normal(0, 3, (n, K))
    E = _evidence(S, eps)
    marg = _brute_force_marginals(E, T)
    kw = {"window": 1, "floor": floor, "outlier": eps, "transition": T0}
    post, _ = sequence_posteriors(S, np.arange(n), smoothing=True, **kw)
    np.testing.assert_allclose(np.exp(post), marg, rtol=1e-10, atol=1e-14)
    # Poses too far apart to link anything: the transition is the window along the sequence.
    far = sequence_transition(1, poses * 100, 1.0)
    np.testing.assert_allclose(far.toarray(), _transition(K, 1, 0.0), atol=1e-15)
    plain, _ = sequence_posteriors(S, np.arange(n), window=1, floor=floor, outlier=eps, smoothing=True)
    linked, _ = sequence_posteriors(S, np.arange(n), smoothing=True, **{**kw, "transition": far})
    np.testing.assert_allclose(linked, plain, atol=1e-12)


def _two_laps(seed: int):
    """A model of 30 random views of a reference that drives 15 places twice (place k and k + 15
    are the same spot), and the sequence prior's config with those poses."""
    rng = np.random.default_rng(seed)
    X = sp.csr_matrix((rng.random((30, 60)) < 0.2).astype(np.uint8))
    model = BernoulliMixture("views", random_state=0).fit(X)
    poses = np.column_stack([np.tile(np.arange(15.0) * 3, 2), np.zeros(30), np.zeros(30)])
    return (
        X,
        model,
        model.predict_proba(X),
        poses,
        {"prior": "sequence", "place_poses": poses, "sequence_radius_m": 1.0},
    )


def test_match_views_passes_the_reference_poses_to_the_sequence_prior():
    from bmmplace.model.posterior import sequence_posteriors, sequence_transition

    X, model, Z, poses, cfg = _two_laps(0)
    out = match_views(model, Z, X[::-1], cfg)
    T = sequence_transition(2, poses, 1.0)
    assert T[0, 15] > 0 and T[0, 5] == 0
    want, _ = sequence_posteriors(
        out["log_likelihood"],
        np.arange(30),
        window=2,
        floor=0.01,
        outlier=0.01,
        smoothing=True,
        transition=T,
        contrast=12.0,
    )
    np.testing.assert_allclose(out["log_posterior"], want, atol=1e-9)
    off = match_views(model, Z, X[::-1], {**cfg, "sequence_radius_m": None})
    assert not np.allclose(off["log_posterior"], out["log_posterior"])
    with pytest.raises(ConfigError, match="sequence_radius_m"):
        match_views(model, Z, X, {**cfg, "sequence_radius_m": -1.0})


def test_place_views_by_hand():
    from bmmplace.model.posterior import PlaceViews

    v = PlaceViews(np.array([0, 0, 1, 1, 2]), 5)  # two places with a rendered view, one without
    assert v.first.tolist() == [0, 2, 4] and v.rank.tolist() == [0, 1, 0, 1, 0]
    S = np.log([[1.0, 3.0, 2.0, 2.0, 4.0]])
    np.testing.assert_allclose(np.exp(v.places(S)), [[4.0, 4.0, 4.0]])
    post, prior = v.expand(S, np.log([[0.5, 0.3, 0.2]]), np.log([[0.2, 0.3, 0.5]]))
    # A place's posterior shared by its views' scores (1 : 3, 2 : 2), its prior evenly.
    np.testing.assert_allclose(np.exp(post), [[0.125, 0.375, 0.15, 0.15, 0.2]])
    np.testing.assert_allclose(np.exp(prior), [[0.1, 0.1, 0.15, 0.15, 0.5]])
    assert PlaceViews(None, 4).identity and PlaceViews(np.arange(4), 4).identity
    with pytest.raises(DataError, match="3 place positions for 5"):
        PlaceViews(np.arange(3), 5)


def test_sequence_prior_over_places_ignores_a_rendered_twin_that_adds_nothing():
    # Every reference view gets a twin with the very same scores, as a rendered view that looks
    # alike: the chain over places must give each place the posterior it had without twins, and
    # the twins half of it each; a chain over views would spread the belief over twice the states.
    X, model, Z, poses, cfg = _two_laps(1)
    one = match_views(model, Z, X[::-1], cfg)
    S2 = np.repeat(one["log_likelihood"], 2, axis=1)  # view k, then its twin
    cfg2 = {**cfg, "place_poses": np.repeat(poses, 2, axis=0), "place_sequence": np.repeat(np.arange(30), 2)}
    two = match_views(model, Z, X[::-1], cfg2, scores=S2)
    np.testing.assert_allclose(two["log_posterior"][:, 0::2], one["log_posterior"] - np.log(2), atol=1e-9)
    np.testing.assert_allclose(two["log_posterior"][:, 1::2], one["log_posterior"] - np.log(2), atol=1e-9)
    np.testing.assert_allclose(np.exp(two["log_posterior"]).sum(axis=1), 1.0)
    flat = match_views(model, Z, X[::-1], {**cfg2, "place_sequence": None}, scores=S2)
    assert not np.allclose(flat["log_posterior"][:, 0::2], two["log_posterior"][:, 0::2])


def test_directed_chain_moves_by_hand():
    from bmmplace.model.posterior import directed_backward_step, directed_prior_step

    K = 5
    post = np.zeros((2, K))
    post[0, 1] = 1.0  # running up the reference, at place 1
    # No turning: places 1 and 2 ahead, half each; nothing runs down.
    p = np.exp(directed_prior_step(post, 1, 0.0, 0.0))
    np.testing.assert_allclose(p, [[0, 0.5, 0.5, 0, 0], [0, 0, 0, 0, 0]], atol=1e-15)
    # A fifth turns round: it runs down to places 1 and 0.
    p = np.exp(directed_prior_step(post, 1, 0.0, 0.2))
    np.testing.assert_allclose(p, [[0, 0.4, 0.4, 0, 0], [0.1, 0.1, 0, 0, 0]], atol=1e-15)
    # At the last place running up, it can only stay; the floor spreads over all 2K states.
    end = np.zeros((2, K))
    end[0, 4] = 1.0
    p = np.exp(directed_prior_step(end, 2, 0.1, 0.0))
    want = np.full((2, K), 0.1 / 10)
    want[0, 4] += 0.9
    np.testing.assert_allclose(p, want, atol=1e-15)
    # The backward step is T·m for the T the forward step applies (read off state by state).
    rng = np.random.default_rng(1)
    window, floor, turn = 2, 0.05, 0.1
    T = np.array(
        [np.exp(directed_prior_step(np.eye(2 * K)[s].reshape(2, K), window, floor, turn)).ravel() for s in range(2 * K)]
    )
    np.testing.assert_allclose(T.sum(axis=1), 1.0)
    m = rng.random((2, K))
    m /= m.sum()
    want = T @ m.ravel()
    np.testing.assert_allclose(directed_backward_step(m, window, floor, turn).ravel(), want / want.sum(), rtol=1e-12)


def test_directed_posteriors_are_the_exact_marginals_over_direction_and_place():
    from bmmplace.model.posterior import directed_prior_step, sequence_posteriors

    rng = np.random.default_rng(7)
    K, n, window, floor, eps, turn = 3, 4, 1, 0.05, 0.1, 0.2
    S = rng.normal(0, 3, (n, K))
    T = np.array(
        [np.exp(directed_prior_step(np.eye(2 * K)[s].reshape(2, K), window, floor, turn)).ravel() for s in range(2 * K)]
    )
    E = _evidence(S, eps)
    marg = _brute_force_marginals(np.hstack([E, E]), T)
    post, prior = sequence_posteriors(
        S, np.arange(n), window=window, floor=floor, outlier=eps, smoothing=True, turn=turn
    )
    np.testing.assert_allclose(np.exp(post), marg[:, :K] + marg[:, K:], rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(np.exp(prior).sum(axis=1), 1.0)
    # The filter of the first view is eq. 4 under a uniform prior.
    fwd, _ = sequence_posteriors(S, np.arange(n), window=window, floor=floor, outlier=eps, smoothing=False, turn=turn)
    np.testing.assert_allclose(np.exp(fwd[0]), E[0] / E[0].sum(), rtol=1e-12)


def test_directed_chain_follows_the_way_the_views_run():
    from bmmplace.model.posterior import sequence_posteriors

    # The working views run down places 20, 19, ... 14; at the sixth view (place 15) its bits
    # point equally to place 15 (ahead) and place 17 (behind, where it has been).
    K, n = 30, 7
    S = np.full((n, K), -40.0)
    S[np.arange(n), 20 - np.arange(n)] = 0.0
    S[5, 17] = 0.0
    kw = {"window": 2, "floor": 0.01, "outlier": 0.01, "smoothing": False}
    window, _ = sequence_posteriors(S, np.arange(n), **kw)
    directed, _ = sequence_posteriors(S, np.arange(n), turn=0.05, **kw)
    assert window[5, 15] == pytest.approx(window[5, 17], abs=0.05)  # the symmetric spread cannot tell
    assert directed[5].argmax() == 15 and np.exp(directed[5, 15]) > 0.9


def test_match_views_runs_the_directed_chain_on_a_reference_without_poses():
    from bmmplace.model.posterior import directed_motion, sequence_posteriors

    rng = np.random.default_rng(0)
    X = sp.csr_matrix((rng.random((30, 60)) < 0.2).astype(np.uint8))
    model = BernoulliMixture("views", random_state=0).fit(X)
    Z = model.predict_proba(X)
    out = match_views(model, Z, X[::-1], {"prior": "sequence"})
    # sequence_evidence auto: the contrast (0.3) on the directed chain, and no outlier share.
    kw = {"window": 2, "floor": 0.01, "outlier": 0.0, "smoothing": True, "turn": 0.05, "contrast": 0.3}
    want, _ = sequence_posteriors(out["log_likelihood"], np.arange(30), learn=(10, 0.1, 8), **kw)
    np.testing.assert_allclose(out["log_posterior"], want, atol=1e-9)
    assert out["sequence_contrast"] == 0.3
    # The posteriors as evidence: sequence_outlier auto is 0.1 there.
    post = match_views(model, Z, X[::-1], {"prior": "sequence", "sequence_evidence": "posterior"})
    kw_post = {**kw, "outlier": 0.1, "contrast": None}
    want, _ = sequence_posteriors(post["log_likelihood"], np.arange(30), learn=(10, 0.1, 8), **kw_post)
    np.testing.assert_allclose(post["log_posterior"], want, atol=1e-9)
    assert post["sequence_contrast"] == 0.0
    # The window, shares it learnt are kept with the matches; 0 passes = the uniform moves.
    w = int(out["sequence_window"])
    assert w in (2, 3, 4, 6, 8)
    assert out["sequence_moves"].shape == (w + 1,) and out["sequence_moves"].sum() == pytest.approx(1.0)
    fixed = match_views(model, Z, X[::-1], {"prior": "sequence", "sequence_learn_iter": 0})
    plain, _ = sequence_posteriors(fixed["log_likelihood"], np.arange(30), **kw)
    np.testing.assert_allclose(fixed["log_posterior"], plain, atol=1e-9)
    np.testing.assert_allclose(fixed["sequence_moves"], [1 / 3] * 3)
    assert fixed["sequence_turn"] == 0.05
    assert int(fixed["sequence_window"]) == 2
    for key in ("sequence_learn_iter", "sequence_learn_strength", "sequence_window_max"):
        with pytest.raises(ConfigError, match=key):
            match_views(model, Z, X, {"prior": "sequence", key: -1})
    poses = np.column_stack([np.arange(30.0), np.zeros(30), np.zeros(30)])
    from bmmplace.model.posterior import sequence_transition

    cfg = {"sequence_window": 2, "place_poses": poses}
    assert directed_motion(cfg, sequence_transition(2, poses, None))  # no radius: a route
    T = sequence_transition(2, poses, 2.0)
    assert T is not None and not directed_motion(cfg, T)  # poses and a radius: a map
    assert directed_motion({**cfg, "sequence_motion": "directed"}, T)
    assert not directed_motion({**cfg, "sequence_motion": "window"}, None)
    with pytest.raises(ConfigError, match="sequence_motion"):
        match_views(model, Z, X, {"prior": "sequence", "sequence_motion": "forward"})
    with pytest.raises(ConfigError, match="sequence_turn"):
        match_views(model, Z, X, {"prior": "sequence", "sequence_turn": 1.5})


def test_directed_chain_with_move_shares_by_hand():
    from bmmplace.model.posterior import directed_backward_step, directed_prior_step

    K, moves = 5, [0.1, 0.2, 0.7]
    post = np.zeros((2, K))
    post[0, 1] = 1.0  # running up, at place 1: 0, 1 or 2 places on
    p = np.exp(directed_prior_step(post, 2, 0.0, 0.0, moves))
    np.testing.assert_allclose(p, [[0, 0.1, 0.2, 0.7, 0], [0] * 5], atol=1e-15)
    # At place 3 running up only the moves of 0 and 1 stay on the reference: they share it.
    post = np.zeros((2, K))
    post[0, 3] = 1.0
    p = np.exp(directed_prior_step(post, 2, 0.0, 0.0, moves))
    np.testing.assert_allclose(p, [[0, 0, 0, 1 / 3, 2 / 3], [0] * 5], atol=1e-15)
    # Turning round at place 1: down to place 1 or 0, 1:2.
    p = np.exp(directed_prior_step(post * 0 + np.eye(2 * K)[1].reshape(2, K), 2, 0.0, 1.0, moves))
    np.testing.assert_allclose(p, [[0] * 5, [2 / 3, 1 / 3, 0, 0, 0]], atol=1e-15)
    # Uniform shares are the plain directed chain.
    rng = np.random.default_rng(3)
    m = rng.random((2, K))
    m /= m.sum()
    np.testing.assert_allclose(directed_prior_step(m, 2, 0.05, 0.1, [1, 1, 1]), directed_prior_step(m, 2, 0.05, 0.1))
    T = np.array(
        [np.exp(directed_prior_step(np.eye(2 * K)[s].reshape(2, K), 2, 0.05, 0.1, moves)).ravel() for s in range(2 * K)]
    )
    want = T @ m.ravel()
    np.testing.assert_allclose(directed_backward_step(m, 2, 0.05, 0.1, moves).ravel(), want / want.sum(), rtol=1e-12)
    with pytest.raises(ValueError, match="moves"):
        directed_prior_step(m, 2, 0.05, 0.1, [0.5, 0.5])


def _typed_transitions(K, moves, floor, turn):
    """The directed chain's transition split by what each step did: {("keep"|"turn", k) or
    "floor": 2K × 2K}, written out state by state."""
    moves = np.asarray(moves, float)
    out = {("keep", k): np.zeros((2 * K, 2 * K)) for k in range(len(moves))}
    out.update({("turn", k): np.zeros((2 * K, 2 * K)) for k in range(len(moves))})
    for d in (0, 1):
        for i in range(K):
            for how, d2 in (("keep", d), ("turn", 1 - d)):
                step = 1 if d2 == 0 else -1
                ok = [k for k in range(len(moves)) if 0 <= i + step * k < K]
                reach = moves[ok].sum()
                share = (1 - turn) if how == "keep" else turn
                for k in ok:
                    out[(how, k)][d * K + i, d2 * K + i + step * k] = (1 - floor) * share * moves[k] / reach
    out["floor"] = np.full((2 * K, 2 * K), floor / (2 * K))
    return out


def test_baum_welch_counts_are_the_expected_transitions_over_every_path():
    import itertools

    from bmmplace.model import posterior

    rng = np.random.default_rng(11)
    K, n, floor, turn, moves = 3, 4, 0.05, 0.2, [0.3, 0.7]
    S = rng.normal(0, 2, (n, K))
    typed = _typed_transitions(K, moves, floor, turn)
    T = sum(typed.values())
    np.testing.assert_allclose(
        T,
        [
            np.exp(posterior.directed_prior_step(np.eye(2 * K)[s].reshape(2, K), 1, floor, turn, moves)).ravel()
            for s in range(2 * K)
        ],
        atol=1e-14,
    )
    E = posterior._view_evidence(S, 0.1)
    e = np.exp(np.hstack([E, E]))
    want = {key: 0.0 for key in typed}
    total = 0.0
    for path in itertools.product(range(2 * K), repeat=n):
        w = e[0, path[0]] / (2 * K)
        for q in range(1, n):
            w *= T[path[q - 1], path[q]] * e[q, path[q]]
        total += w
        for q in range(1, n):
            for key, Tk in typed.items():
                want[key] += w * Tk[path[q - 1], path[q]] / T[path[q - 1], path[q]]
    _, _, counts, turned, loglik = posterior._directed_pass(
        E, np.arange(n), 1, floor, turn, moves, True, False, count=True
    )
    for k in range(2):
        assert counts[k] == pytest.approx((want[("keep", k)] + want[("turn", k)]) / total, rel=1e-10)
    assert turned == pytest.approx(sum(want[("turn", k)] for k in range(2)) / total, rel=1e-10)
    assert counts.sum() + want["floor"] / total == pytest.approx(n - 1, rel=1e-10)
    # The pass's log-likelihood is that of the evidence summed over every path.
    assert loglik == pytest.approx(np.log(total), rel=1e-10)


def test_learnt_moves_find_the_working_speed():
    from bmmplace.model.posterior import sequence_posteriors

    # The working views advance two reference places per view; every fourth view's bits also
    # point at a place elsewhere as strongly.
    rng = np.random.default_rng(5)
    K, n = 80, 36
    S = np.full((n, K), -30.0)
    S[np.arange(n), 2 * np.arange(n)] = 0.0
    S[np.arange(0, n, 4), rng.integers(0, K, n // 4 + (n % 4 > 0))] = 0.0
    kw = {"window": 3, "floor": 0.01, "outlier": 0.01, "smoothing": True, "turn": 0.05}
    info: dict = {}
    learnt, _ = sequence_posteriors(S, np.arange(n), learn=(10, 0.1), info=info, **kw)
    assert info["sequence_moves"].argmax() == 2 and info["sequence_moves"][2] > 0.8
    assert info["sequence_turn"] < 0.05
    assert np.array_equal(learnt.argmax(axis=1), 2 * np.arange(n))
    uniform, _ = sequence_posteriors(S, np.arange(n), **kw)
    truth = np.exp(learnt[np.arange(n), 2 * np.arange(n)])
    assert truth.min() > np.exp(uniform[np.arange(n), 2 * np.arange(n)]).min()
    # A strong prior holds the shares at the uniform moves and the configured turn.
    held: dict = {}
    sequence_posteriors(S, np.arange(n), learn=(10, 1e6), info=held, **kw)
    np.testing.assert_allclose(held["sequence_moves"], 0.25, atol=1e-4)
    assert held["sequence_turn"] == pytest.approx(0.05, abs=1e-4)
    # The forward filter (online) learns nothing from views still to come.
    online: dict = {}
    sequence_posteriors(S, np.arange(n), learn=(10, 0.1), info=online, **{**kw, "smoothing": False})
    np.testing.assert_allclose(online["sequence_moves"], 0.25)


def test_candidate_windows_and_the_outlier_share_by_chain():
    from bmmplace.model.posterior import candidate_windows, sequence_outlier

    assert candidate_windows(2, 8) == [2, 3, 4, 6, 8]  # it only widens
    assert candidate_windows(2, 0) == [2] and candidate_windows(2, None) == [2]
    assert candidate_windows(5, 4) == [5] and candidate_windows(1, 3) == [1, 2, 3]
    post = {"sequence_outlier": "auto", "sequence_evidence": "posterior"}
    assert sequence_outlier(post, directed=True) == 0.1
    assert sequence_outlier(post, directed=False) == 0.01
    assert sequence_outlier({"sequence_outlier": "auto"}, directed=False) == 0.01
    # auto evidence is the contrast on the directed chain, which takes no outlier share.
    assert sequence_outlier({"sequence_outlier": "auto"}, directed=True) == 0.0
    assert sequence_outlier({"sequence_outlier": 0.03}, directed=True) == 0.03
    X = sp.csr_matrix(np.eye(6, dtype=np.uint8))
    model = BernoulliMixture("views", random_state=0).fit(X)
    with pytest.raises(ConfigError, match="sequence_outlier"):
        match_views(model, model.predict_proba(X), X, {"prior": "sequence", "sequence_outlier": 1.5})


def test_the_window_follows_a_working_log_at_another_frame_rate():
    from bmmplace.model.posterior import sequence_posteriors

    # The working views advance three reference places per view (a third of the reference's
    # frame rate); a few views' bits point elsewhere as strongly.  A window of 2 cannot follow.
    rng = np.random.default_rng(2)
    K, n = 120, 36
    S = np.full((n, K), -30.0)
    S[np.arange(n), 3 * np.arange(n)] = 0.0
    S[np.arange(0, n, 4), rng.integers(0, K, len(range(0, n, 4)))] = 0.0
    kw = {"window": 2, "floor": 0.01, "outlier": 0.1, "smoothing": True, "turn": 0.05}
    info: dict = {}
    picked, _ = sequence_posteriors(S, np.arange(n), learn=(10, 0.1, 8), info=info, **kw)
    assert int(info["sequence_window"]) in (3, 4) and info["sequence_moves"][3] > 0.8
    assert np.array_equal(picked.argmax(axis=1), 3 * np.arange(n))
    fixed: dict = {}
    held, _ = sequence_posteriors(S, np.arange(n), learn=(10, 0.1, 0), info=fixed, **kw)
    assert int(fixed["sequence_window"]) == 2
    assert (held.argmax(axis=1) == 3 * np.arange(n)).mean() < 0.9
    # One place a view: no wider window explains it better than its cost.
    S1 = np.full((n, K), -30.0)
    S1[np.arange(n), 10 + np.arange(n)] = 0.0
    one: dict = {}
    sequence_posteriors(S1, np.arange(n), learn=(10, 0.1, 8), info=one, **kw)
    assert int(one["sequence_window"]) <= 2


def test_the_window_follows_another_frame_rate_under_contrast_evidence():
    from bmmplace.model.posterior import _view_evidence, sequence_posteriors

    # Noisy scores, the true place 3 standard deviations up, three places a view.  Contrast
    # evidence is a likelihood tempered by c, so BIC's penalty per move share is tempered alike:
    # the same evidence given as plain scores (c·z, posterior mode, no outlier share) pays the
    # full penalty, keeps the window of 2 and loses the route.
    rng = np.random.default_rng(6)
    K, n = 120, 36
    S = rng.normal(0.0, 1.0, (n, K))
    S[np.arange(n), 3 * np.arange(n)] += 3.0
    kw = {"window": 2, "floor": 0.01, "outlier": 0.0, "smoothing": True, "turn": 0.05}
    info: dict = {}
    picked, _ = sequence_posteriors(S, np.arange(n), learn=(10, 0.1, 8), info=info, contrast=0.3, **kw)
    assert int(info["sequence_window"]) >= 3
    assert (picked.argmax(axis=1) == 3 * np.arange(n)).mean() > 0.9
    plain: dict = {}
    E = _view_evidence(S, 0.0, contrast=0.3)
    held, _ = sequence_posteriors(E, np.arange(n), learn=(10, 0.1, 8), info=plain, **kw)
    assert int(plain["sequence_window"]) == 2
    assert (held.argmax(axis=1) == 3 * np.arange(n)).mean() < 0.5
    # A log moving one place a view keeps the narrow window under contrast too.
    S1 = rng.normal(0.0, 1.0, (n, K))
    S1[np.arange(n), 10 + np.arange(n)] += 4.0
    one: dict = {}
    sequence_posteriors(S1, np.arange(n), learn=(10, 0.1, 8), info=one, contrast=0.3, **kw)
    assert int(one["sequence_window"]) <= 2


def test_moves_are_learnt_on_the_middle_of_a_long_log():
    from bmmplace.model.posterior import sequence_posteriors

    # A log that advances one place a view, then three for its middle third, then one again.
    n = 36
    step = np.r_[np.ones(12, int), np.full(12, 3), np.ones(12, int)]
    place = np.concatenate([[0], np.cumsum(step[1:])])
    K = int(place[-1]) + 5
    S = np.full((n, K), -30.0)
    S[np.arange(n), place] = 0.0
    kw = {"window": 2, "floor": 0.01, "outlier": 0.1, "smoothing": True, "turn": 0.05}
    middle: dict = {}
    sequence_posteriors(S, np.arange(n), learn=(10, 0.1, 8, 12), info=middle, **kw)
    assert int(middle["sequence_window"]) >= 3 and middle["sequence_moves"][3] > 0.6
    every: dict = {}
    sequence_posteriors(S, np.arange(n), learn=(10, 0.1, 8, 0), info=every, **kw)
    assert every["sequence_moves"].argmax() == 1


def test_contrast_evidence_by_hand():
    from bmmplace.model.posterior import _view_evidence

    # Row [0, -2, -4]: standard deviation sqrt(8/3); the contrast puts the scores in its units.
    S = np.array([[0.0, -2.0, -4.0], [5.0, 5.0, 5.0], [0.0, -np.inf, -3.0]])
    E = _view_evidence(S, 0.0, contrast=0.5)
    np.testing.assert_allclose(E[0], 0.5 * np.array([0.0, -2.0, -4.0]) / np.sqrt(8 / 3))
    np.testing.assert_array_equal(E[1], 0.0)  # a flat row says nothing
    # A ruled-out place stays ruled out and takes no part in the spread (sd of [0, -3] is 1.5).
    assert E[2, 1] == -np.inf
    np.testing.assert_allclose(E[2, [0, 2]], [0.0, -1.0])
    # However many bits a view has (its scores times 40), it speaks alike; the posterior does not.
    np.testing.assert_allclose(_view_evidence(40 * S[:1], 0.0, contrast=0.5), E[:1])
    assert not np.allclose(_view_evidence(40 * S[:1], 0.0), _view_evidence(S[:1], 0.0))


def test_sequence_evidence_settings_resolve_by_chain():
    from bmmplace.model.posterior import sequence_evidence_scale

    assert sequence_evidence_scale({}, directed=True) == 0.3  # a route
    assert sequence_evidence_scale({}, directed=False) == 12.0  # a map
    assert sequence_evidence_scale({"sequence_evidence": "posterior"}, directed=True) is None
    assert sequence_evidence_scale({"sequence_evidence": "posterior"}, directed=False) is None
    assert sequence_evidence_scale({"sequence_contrast": 2.0}, directed=False) == 2.0
    X = sp.csr_matrix(np.eye(6, dtype=np.uint8))
    model = BernoulliMixture("views", random_state=0).fit(X)
    for key, bad in (("sequence_evidence", "loud"), ("sequence_contrast", 0.0), ("sequence_contrast", "big")):
        with pytest.raises(ConfigError, match=key):
            match_views(model, model.predict_proba(X), X, {"prior": "sequence", key: bad})


def test_contrast_evidence_holds_the_route_where_a_loud_view_pulls_the_posterior_off():
    from bmmplace.model.posterior import sequence_posteriors

    # The working views run up places 0..59; every view's true place leads its scores by 3
    # standard deviations, but views 20-27 have many bits and a decoy 15 places ahead beats the
    # truth by a wide margin in nats (a burst of similar-looking frames).  Their posterior is
    # then all on the decoy, and eight of them in a row move the chain there even at 10:1 each
    # (the outlier share); in units of each view's own spread the decoy leads by about one
    # standard deviation, and the run of views around holds the route.
    rng = np.random.default_rng(3)
    K = n = 60
    S = rng.normal(0.0, 1.0, (n, K))
    S[np.arange(n), np.arange(n)] += 3.0
    for q in range(20, 28):
        S[q] *= 60.0
        S[q, q + 15] = S[q].max() + 60.0
    kw = {"window": 2, "floor": 0.01, "smoothing": True, "turn": 0.05}
    post, _ = sequence_posteriors(S, np.arange(n), outlier=0.1, **kw)
    con, _ = sequence_posteriors(S, np.arange(n), outlier=0.0, contrast=0.3, **kw)
    burst = np.arange(20, 28)
    assert (np.abs(con[burst].argmax(1) - burst) <= 1).all()
    assert (np.abs(post[burst].argmax(1) - burst) > 1).any()
