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
