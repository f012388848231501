"""Tests of bmmplace.model.mixture: EM / VB fitting, the noise channel, weighting, persistence."""
import warnings

import numpy as np
import pytest
import scipy.sparse as sp

from bmmplace import BernoulliMixture
from bmmplace.errors import ConfigError, DataError
from bmmplace.model.mixture import ConvergenceWarning, e_step_block, estimate_noise, loglik_operands, stats_block


def planted(n=1500, N=40, seed=0):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.05, 0.95, (3, N))
    alpha = np.array([0.5, 0.3, 0.2])
    z = rng.choice(3, n, p=alpha)
    X = (rng.random((n, N)) < theta[z]).astype(np.uint8)
    return X, theta, alpha


def match_components(theta_hat, theta):
    # Greedy assignment of fitted components to planted ones by L1 distance.
    return [int(np.argmin(np.abs(theta_hat - t).sum(axis=1))) for t in theta]


def test_em_lower_bound_never_decreases():
    X, _, _ = planted(600)
    m = BernoulliMixture(4, noise="fixed", false_positive=0.02, false_negative=0.2, init="random",
                         max_iter=60, tol=0.0, random_state=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X)
    d = np.diff(m.lower_bounds_)
    assert m.lower_bounds_.size == 60
    assert np.all(d >= -1e-10 * np.abs(m.lower_bounds_[1:])), d.min()
    assert d[:5].max() > 1e-4          # it does climb


def test_em_recovers_planted_parameters():
    X, theta, alpha = planted(3000)
    m = BernoulliMixture(3, noise="none", init="kmeans++", n_init=3, max_iter=300, tol=1e-8,
                         random_state=0).fit(X)
    idx = match_components(m.theta_, theta)
    assert sorted(idx) == [0, 1, 2]
    assert np.abs(m.theta_[idx] - theta).max() < 0.08
    assert np.abs(m.weights_[idx] - alpha).max() < 0.03
    assert m.converged_ and m.n_iter_ < 300
    assert m.predict_proba(X).sum(axis=1) == pytest.approx(np.ones(len(X)))


def test_sparse_and_dense_give_the_same_numbers():
    X, _, _ = planted(400)
    kw = dict(noise="estimated", init="kmeans++", max_iter=30, random_state=4)
    a = BernoulliMixture(3, **kw).fit(X)
    b = BernoulliMixture(3, **kw).fit(sp.csr_matrix(X))
    np.testing.assert_allclose(a.lower_bounds_, b.lower_bounds_, rtol=1e-12)
    np.testing.assert_allclose(a.theta_, b.theta_, rtol=1e-12)
    np.testing.assert_allclose(a.score_samples(X), b.score_samples(sp.csr_matrix(X)))


def test_block_functions_match_the_estimator():
    X, _, _ = planted(300)
    m = BernoulliMixture(3, noise="fixed", false_positive=0.01, false_negative=0.3, random_state=0).fit(X)
    Xs = sp.csr_matrix(X, dtype=np.float64)
    D, c = loglik_operands(m._theta_t, np.full(40, 0.01), np.full(40, 0.3), np.ones(40), True)
    R, ln = e_step_block(Xs, D, c + np.log(m.weights_))
    np.testing.assert_allclose(ln, m.score_samples(X), rtol=1e-10)
    np.testing.assert_allclose(R, m.predict_proba(X), atol=1e-10)
    # Two halves' statistics add up to the whole.
    Nk, S = stats_block(Xs.T.tocsr(), R, 0.0)
    Nk1, S1 = stats_block(Xs[:100].T.tocsr(), R[:100], 0.0)
    Nk2, S2 = stats_block(Xs[100:].T.tocsr(), R[100:], 0.0)
    np.testing.assert_allclose(Nk, Nk1 + Nk2)
    np.testing.assert_allclose(S, S1 + S2)


def test_vb_elbo_never_decreases_and_prunes_unsupported_components():
    X, theta, _ = planted(1500)
    # Dense planted bits: a flat Beta prior (the sparse default keeps small exact-fit components).
    m = BernoulliMixture(8, method="vb", noise="none", init="kmeans++", weight_concentration=1e-3,
                         vb_beta_prior=(1.01, 1.01), prune_threshold=1.0, max_iter=400, tol=1e-9,
                         random_state=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X)
    d = np.diff(m.lower_bounds_)
    assert np.all(d >= -1e-10 * np.abs(m.lower_bounds_[1:])), d.min()
    assert (m.weights_ > 0.05).sum() == 3
    assert m.weights_.size < 8


def test_vb_with_noise_channel_is_monotone():
    X, _, _ = planted(500)
    m = BernoulliMixture(4, method="vb", noise="fixed", false_positive=0.05, false_negative=0.3,
                         init="random", max_iter=50, tol=0.0, random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X)
    assert np.all(np.diff(m.lower_bounds_) >= -1e-10 * np.abs(m.lower_bounds_[1:]))


def test_float32_matches_float64():
    X, _, _ = planted(500)
    kw = dict(noise="fixed", false_positive=0.01, false_negative=0.3, init="kmeans++", max_iter=10,
              tol=0.0, random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        a = BernoulliMixture(3, precision="float32", **kw).fit(X)
        b = BernoulliMixture(3, precision="float64", **kw).fit(X)
    np.testing.assert_allclose(a.lower_bounds_, b.lower_bounds_, rtol=1e-6)


def test_convergence_warning_when_max_iter_is_reached():
    X, _, _ = planted(300)
    with pytest.warns(ConvergenceWarning, match="did not converge in 2 iterations"):
        m = BernoulliMixture(3, init="random", max_iter=2, tol=1e-12, random_state=0).fit(X)
    assert not m.converged_


def test_views_init_keeps_one_component_per_view():
    rng = np.random.default_rng(0)
    X = (rng.random((30, 200)) < 0.05).astype(np.uint8)
    m = BernoulliMixture("views", random_state=0).fit(X)
    assert m.weights_.size == 30
    assert np.array_equal(m.predict(X), np.arange(30))


def test_bic_search_picks_the_planted_number():
    X, _, _ = planted(1500)
    m = BernoulliMixture("bic", noise="none", bic_range=(1, 8), random_state=0).fit(X)
    assert m.weights_.size == 3
    assert 3 in m.bic_candidates_


def test_degenerate_inputs():
    X, _, _ = planted(50)
    with pytest.raises(DataError, match="must be binary"):
        BernoulliMixture(2).fit(X * 2)
    with pytest.raises(DataError, match="binarise"):
        BernoulliMixture(2).fit(sp.csr_matrix(X * 0.5))
    with pytest.raises(ConfigError, match="exceeds the 50 reference views"):
        BernoulliMixture(51).fit(X)
    with pytest.raises(DataError, match="every reference view is all zeros"):
        BernoulliMixture(2).fit(np.zeros((5, 4)))
    with pytest.raises(DataError, match="2-D"):
        BernoulliMixture(2).fit(np.ones(4))
    Xz = X.copy()
    Xz[3] = 0
    with pytest.warns(UserWarning, match="1 of 50 reference views have no bit set"):
        BernoulliMixture(2, random_state=0).fit(Xz)
    dup = np.vstack([X[:10], X[:10]])
    m = BernoulliMixture("views", random_state=0).fit(dup)        # duplicates are legal
    assert np.isfinite(m.lower_bound_)
    with pytest.raises(ConfigError, match="model.noise"):
        BernoulliMixture(2, noise="loud").fit(X)
    m = BernoulliMixture(2, random_state=0).fit(X)
    with pytest.raises(DataError, match="40 features but the model was fitted on 40|has 39 features"):
        m.predict(X[:, :39])


def test_estimated_noise_reflects_missed_detections():
    rng = np.random.default_rng(0)
    truth = rng.random(500) < 0.3
    X = sp.csr_matrix(np.array([truth & (rng.random(500) < 0.4) for _ in range(200)], dtype=np.uint8))
    fp, fn = estimate_noise(X, np.zeros(500, np.int32), 1, false_positive=0.001)
    assert fn[0] == pytest.approx(0.6, abs=0.05)
    assert fp[0] <= 0.001


def test_per_bit_weighting_balances_blocks():
    X, _, _ = planted(100)
    blocks = np.array(["laser"] * 10 + ["camera"] * 30)
    m = BernoulliMixture(2, weighting="per-bit", random_state=0).fit(X, blocks)
    w = m.block_weights_
    assert list(m.block_labels_) == ["laser", "camera"]
    assert w[0] * 10 == pytest.approx(w[1] * 30)
    assert (w[0] * 10 + w[1] * 30) == pytest.approx(40)


def test_learnt_weighting_downweights_a_noise_block():
    rng = np.random.default_rng(1)
    n, N = 80, 300
    # Informative block: each landmark visible over 6 consecutive views; noise block: random.
    start = rng.uniform(-6, n, N)
    pos = np.arange(n)[:, None]
    good = ((pos >= start) & (pos < start + 6) & (rng.random((n, N)) < 0.25))
    bad = rng.random((n, 2000)) < 0.05
    X = sp.csr_matrix(np.hstack([good, bad]).astype(np.uint8))
    blocks = np.array(["good"] * N + ["bad"] * 2000)
    m = BernoulliMixture("views", weighting="learnt", random_state=0).fit(X, blocks)
    w = dict(zip(m.block_labels_, m.block_weights_))
    assert w["good"] > 2 * w["bad"]
    assert m.learnt_objective_ > -1.5


def test_round_trip_through_arrays_and_config():
    X, _, _ = planted(200)
    blocks = np.array(["a"] * 15 + ["b"] * 25)
    m = BernoulliMixture(3, weighting="per-bit", random_state=0).fit(X, blocks)
    arrays = m.to_arrays()
    for v in arrays.values():
        assert isinstance(v, (np.ndarray, np.generic)) and v.dtype != object
    r = BernoulliMixture.from_arrays(arrays)
    np.testing.assert_allclose(r.log_component_likelihood(X), m.log_component_likelihood(X))
    from bmmplace import config
    cfg = config.defaults()["model"]
    mc = BernoulliMixture.from_config(cfg, seed=7)
    assert mc.random_state == 7 and mc.n_components == "views" and mc.noise == "estimated"
    with pytest.raises(ConfigError, match="unknown key"):
        BernoulliMixture.from_config({**cfg, "colour": 1}, seed=0)


def test_extend_adds_places_without_refitting():
    rng = np.random.default_rng(0)
    X = (rng.random((60, 300)) < 0.05).astype(np.uint8)
    m = BernoulliMixture("views", random_state=0).fit(X[:40])
    old_theta = m.theta_.copy()
    m.extend(X[40:])
    assert m.weights_.size == 60 and m.n_views_ == 60
    assert np.array_equal(m.predict(X), np.arange(60))
    # Old components are kept (up to the shared weights and prior).
    assert np.abs(m.theta_[:40] - old_theta).max() < 0.02
    assert np.all(np.diff(m.extend_lower_bounds_) >= -1e-10 * np.abs(m.extend_lower_bounds_[1:]))


def test_fused_em_pass_equals_the_plain_m_step_and_operands():
    from bmmplace.model.mixture import _Chunks, _EMBuffers
    X, _, _ = planted(300)
    blocks = np.array(["a"] * 15 + ["b"] * 25)
    for kw in (dict(noise="fixed", false_positive=0.01, false_negative=0.3, beta_prior=(1.5, 1.2),
                    weighting="per-bit", mean_prior_strength=2.0),
               dict(noise="none", beta_prior=(1.01, 1.01))):
        m = BernoulliMixture(3, random_state=0, max_iter=3, tol=0.0, precision="float64", **kw)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            m.fit(X, blocks)
        Xs = sp.csr_matrix(X, dtype=np.float64)
        ch = _Chunks(Xs, 2, with_transpose=True)
        params = {"theta_t": m._theta_t.copy(), "log_weights": np.log(m.weights_), "Nk": m.counts_}
        _, stats = m._e_stats(ch, params, X.shape[0])
        ref = m._m_step(stats, params, X.shape[0])
        D, off, extra = m._operands(ref)
        got, (D2, off2, extra2) = m._em_fused_step(stats, params, _EMBuffers(40, 3, np.float64), ch)
        ch.close()
        np.testing.assert_allclose(got["theta_t"], ref["theta_t"], rtol=1e-12)
        np.testing.assert_allclose(D2, D, rtol=1e-12)
        np.testing.assert_allclose(off2, off, rtol=1e-12)
        assert extra2 == pytest.approx(extra, rel=1e-12)


def test_learnt_weights_never_lose_to_equal_weights_and_p_new_is_calibrated():
    rng = np.random.default_rng(2)
    n, N = 120, 200
    start = rng.uniform(-6, n, N)
    pos = np.arange(n)[:, None]
    X = sp.csr_matrix(((pos >= start) & (pos < start + 8) & (rng.random((n, N)) < 0.5)).astype(np.uint8))
    m = BernoulliMixture("views", weighting="learnt", random_state=0).fit(X, np.array(["a"] * 80 + ["b"] * 120))
    assert m.learnt_objective_ >= m.learnt_objective_equal_
    assert m.new_place_scale_ > 0                         # p_new keeps the ranking of the ratio
    r = BernoulliMixture.from_arrays(m.to_arrays())
    assert r.new_place_scale_ == m.new_place_scale_ and r.new_place_offset_ == m.new_place_offset_


def test_vb_lower_bound_is_the_bishop_elbo():
    """The reported bound equals E[ln p(X, Z, π, Θ)] − E[ln q] written out (Bishop §10.2)."""
    from scipy import stats
    from scipy.special import digamma, gammaln
    X, _, _ = planted(200, N=12)
    m = BernoulliMixture(3, method="vb", noise="none", init="kmeans++", vb_beta_prior=(0.5, 2.0),
                         weight_concentration=0.3, prune_threshold=0.0, max_iter=5, tol=0.0,
                         precision="float64", random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X)
    p = m._vb_params
    A, B, gam = p["A"], p["B"], p["gamma"]                 # N × M, N × M, M
    elt, el1 = digamma(A) - digamma(A + B), digamma(B) - digamma(A + B)
    elp = digamma(gam) - digamma(gam.sum())
    L = elp + X @ elt + (1 - X) @ el1                      # q(z) ∝ exp(E ln π + Σ_d E ln p(x_d | θ))
    R = np.exp(L - L.max(axis=1, keepdims=True))
    R /= R.sum(axis=1, keepdims=True)
    a, b, a0 = 0.5, 2.0, 0.3
    e_lik = np.sum(R * (X @ elt + (1 - X) @ el1)) + np.sum(R * elp) - np.sum(R * np.log(R))
    e_pi = gammaln(3 * a0) - 3 * gammaln(a0) + (a0 - 1) * elp.sum() + stats.dirichlet(gam).entropy()
    e_th = np.sum((a - 1) * elt + (b - 1) * el1 - (gammaln(a) + gammaln(b) - gammaln(a + b))
                  + stats.beta(A, B).entropy())
    assert m.lower_bound_ * X.shape[0] == pytest.approx(e_lik + e_pi + e_th, rel=1e-9)


def test_vb_keeps_one_component_per_view_with_the_sparse_prior():
    rng = np.random.default_rng(0)
    start = rng.uniform(-6, 60, 400)
    pos = np.arange(60)[:, None]
    X = sp.csr_matrix(((pos >= start) & (pos < start + 6) & (rng.random((60, 400)) < 0.5)).astype(np.uint8))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        vb = BernoulliMixture("views", method="vb", random_state=0).fit(X)
        flat = BernoulliMixture("views", method="vb", vb_beta_prior=(1.01, 1.01), random_state=0).fit(X)
    assert vb.weights_.size == 60 and np.array_equal(vb.predict(X), np.arange(60))
    assert np.all(np.diff(vb.lower_bounds_) >= -1e-10 * np.abs(vb.lower_bounds_[1:]))
    # A near-flat prior: the ELBO merges the views, and places can no longer be told apart.
    assert flat.weights_.size < 10
    r = BernoulliMixture.from_arrays(vb.to_arrays())
    assert r.vb_beta_prior == vb.vb_beta_prior and r.method == "vb"
    np.testing.assert_allclose(r.log_component_likelihood(X), vb.log_component_likelihood(X))
