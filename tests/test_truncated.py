"""Tests of the truncated E-step and the capped candidate search (``model.e_step: truncated``,
``bmmplace.model.truncated``) and of eq. 4 through it (``posterior.match_views_sparse``)."""

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from tests.test_sparse_model import BLOCKS, route

from bmmplace import BernoulliMixture
from bmmplace.errors import ConfigError
from bmmplace.model import em
from bmmplace.model import truncated as tr
from bmmplace.model.base import ConvergenceWarning, FitSetup, sparse_operands
from bmmplace.model.posterior import match_views, match_views_sparse


def fit(X, blocks=None, **kw):
    kw = {"max_iter": 6, "tol": 0.0, "precision": "float64", "storage": "sparse", **kw}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return BernoulliMixture(kw.pop("n_components", "views"), **kw).fit(X, blocks)


def test_capped_index_keeps_each_features_loudest_positive_impacts():
    # 8 components.  Feature 0: five components, ΔD 3, -1, 5, 2, 4, idf log(8/5) -> the two
    # loudest are components 2 and 4.  Feature 1: one negative entry -> nothing.  Feature 2:
    # two entries, both kept, idf log(8/2).  Feature 3: stored by every component, idf 0 -> nothing.
    dD = sp.csr_matrix(
        np.array(
            [
                [3.0, -1.0, 5.0, 2.0, 4.0, 0, 0, 0],
                [0.0, -2.0, 0.0, 0.0, 0.0, 0, 0, 0],
                [0.0, 0.0, 0.5, 0.0, 1.5, 0, 0, 0],
                [9.0] * 8,
            ]
        )
    )
    A = tr.capped_index(dD, 2)
    assert A.shape == dD.shape
    assert sorted(A[0].indices) == [2, 4]
    np.testing.assert_allclose(sorted(A[0].data), np.array([4.0, 5.0]) * np.log(8 / 5))
    assert A[1].nnz == 0
    assert sorted(A[2].indices) == [2, 4]
    np.testing.assert_allclose(sorted(A[2].data), np.array([0.5, 1.5]) * np.log(4))
    assert A[3].nnz == 0


def test_capped_index_ties_fall_on_no_particular_components():
    # 400 features, each seen with value 1 in the first 100 of 200 components: which 10 a feature keeps is
    # the hash's choice; every component should be kept about 400 * 10 / 100 = 40 times, and
    # the choice must differ between features (a per-component hash would keep the same 10).
    # (Each feature stored by 100 of the 200 components, so its idf is log 2 > 0.)
    dD = sp.csr_matrix(np.tile(np.repeat([1.0, 0.0], 100), (400, 1)))
    A = tr.capped_index(dD, 10)
    assert np.all(np.diff(A.indptr) == 10)
    per_comp = np.bincount(A.indices, minlength=200)[:100]
    assert per_comp.max() <= 80 and per_comp.min() >= 10
    assert len({tuple(sorted(A[i].indices)) for i in range(400)}) > 390


def test_top_candidates_by_summed_index_score():
    # Index: feature 0 -> comps 0 (1.0), 1 (2.0); feature 1 -> comp 1 (0.5), 2 (3.0);
    # feature 2 -> comp 3 (0.1).  View {0, 1}: scores c0 1.0, c1 2.5, c2 3.0 -> top 2 = {1, 2}.
    # View {2}: only c3.  View {}: no candidate.
    index = sp.csr_matrix(np.array([[1.0, 2.0, 0, 0], [0, 0.5, 3.0, 0], [0, 0, 0, 0.1]]))
    X = sp.csr_matrix(np.array([[1, 1, 0], [0, 0, 1], [0, 0, 0]], float))
    K = tr.top_candidates(X, index, 2)
    assert sorted(K[0].indices) == [1, 2]
    assert list(K[1].indices) == [3]
    assert K[2].nnz == 0


def test_pair_sums_are_the_dot_products_of_view_and_component():
    rng = np.random.default_rng(1)
    X = sp.csr_matrix((rng.random((600, 50)) < 0.2).astype(float))
    dD = sp.csr_matrix(np.where(rng.random((50, 30)) < 0.3, rng.normal(size=(50, 30)), 0.0))
    pr = np.sort(rng.integers(600, size=5000))
    pc = rng.integers(30, size=5000)
    want = np.einsum("ij,ji->i", X.toarray()[pr], dD.toarray()[:, pc])
    got = tr.pair_sums(X, dD.T.tocsr(), pr, pc)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("noisy", [True, False])
@pytest.mark.parametrize("prior", [(1.01, 1.01), (1.3, 1.05)])
def test_component_major_m_step_is_the_feature_major_one(monkeypatch, noisy, prior):
    """em.sparse_m_step_components (the truncated fit's M-step and operands, Θ as M × N) gives
    the transpose of sparse_m_step + base.sparse_operands, over two steps (the stored pattern
    grows with the channel), two blocks of their own channel and weight, several row blocks."""
    monkeypatch.setattr(em, "M_STEP_ENTRIES", 97)
    rng = np.random.default_rng(5)
    N, M = 300, 40
    ids = np.repeat(np.array([0, 1], np.int32), [120, 180])
    fp_b, fn_b, w_b = np.array([0.01, 0.002]), np.array([0.3, 0.6]), np.array([1.5, 0.5])
    a, b = prior
    setup = FitSetup(
        dtype=np.dtype(np.float64),
        fp=fp_b[ids],
        fn=fn_b[ids],
        w=w_b[ids],
        a=np.full(N, a),
        b=np.full(N, b),
        noisy=noisy,
        sparse=True,
        gather_dense=False,
        truncated=True,
        ids=ids,
        fp_b=fp_b,
        fn_b=fn_b,
        w_b=w_b,
    )
    prev_f = prev_c = None
    for _ in range(2):
        S = sp.random(N, M, density=0.05, format="csr", random_state=rng) * 3.0
        Nk = rng.random(M) * 5 + 0.5
        st, extra = em.sparse_m_step(Nk, S, prev_f, setup, a, b)
        ops = sparse_operands(st, fp_b, fn_b, w_b, noisy)
        th, extra_c, (dDT, Dbg, c) = em.sparse_m_step_components(Nk, S.T.tocsr(), prev_c, setup, a, b)
        T = th.sparse_theta().T
        assert np.array_equal(T.indptr, st.T.indptr) and np.array_equal(T.indices, st.T.indices)
        np.testing.assert_array_equal(T.data, st.T.data)
        np.testing.assert_array_equal(th.bg, st.bg)
        np.testing.assert_array_equal(dDT.T.toarray(), ops.dD.toarray())
        np.testing.assert_array_equal(Dbg, ops.Dbg)
        np.testing.assert_allclose(c, ops.c, rtol=1e-13)
        assert extra_c == pytest.approx(extra, rel=1e-12)
        prev_f, prev_c = st, th
    if noisy:
        assert T.nnz > S.nnz  # the second step kept the first one's pattern


@pytest.mark.parametrize("blocks, per_bit", [(None, []), (BLOCKS, []), (BLOCKS, ["a"])])
def test_truncated_with_every_component_a_candidate_is_the_exact_e_step(blocks, per_bit):
    X = route()
    exact = fit(X, blocks, e_step="exact", noise_per_bit=per_bit)
    trunc = fit(X, blocks, e_step="truncated", candidates=X.shape[0], postings=10**6, noise_per_bit=per_bit)
    assert (exact.channel_fp_.size > 2) == bool(per_bit)
    np.testing.assert_allclose(trunc.lower_bounds_, exact.lower_bounds_, rtol=1e-10)
    np.testing.assert_allclose(trunc.weights_, exact.weights_, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(trunc.theta_, exact.theta_, rtol=1e-9, atol=1e-12)


def test_truncated_fit_stays_close_to_the_exact_one_and_its_bound_rises():
    X = route(n=600)
    exact = fit(X, e_step="exact", max_iter=8)
    trunc = fit(X, e_step="truncated", candidates=6, postings=8, max_iter=8)
    # The truncated bound is a lower bound of the exact one's at the same Θ, rising every step.
    assert np.all(np.diff(trunc.lower_bounds_) >= -1e-9)
    rel = abs(trunc.lower_bound_ - exact.lower_bound_) / abs(exact.lower_bound_)
    assert rel < 1e-3
    Ze, Zt = exact.predict_proba_sparse(X), trunc.predict_proba_sparse(X)
    same = np.asarray(Ze.argmax(axis=1)).ravel() == np.asarray(Zt.argmax(axis=1)).ravel()
    assert same.mean() > 0.99
    np.testing.assert_allclose(np.asarray(Zt.sum(axis=1)).ravel(), 1.0, rtol=1e-12)
    assert np.diff(Zt.indptr).max() <= 6 + 1  # candidates (and the start component) only


def test_e_step_auto_engages_from_many_components(monkeypatch):
    from bmmplace.model import base

    X = route(n=300)
    monkeypatch.setattr(base, "TRUNCATE_AUTO_COMPONENTS", 10**6)
    assert not fit(X, e_step="auto").truncated_search()
    monkeypatch.setattr(base, "TRUNCATE_AUTO_COMPONENTS", 300)
    m = fit(X, e_step="auto", candidates=4)
    assert m.truncated_search()
    assert np.diff(m.predict_proba_sparse(X).indptr).max() <= 5
    assert m.search_recall_ >= base.SEARCH_RECALL_MIN
    assert BernoulliMixture.from_arrays(m.to_arrays()).search_recall_ == m.search_recall_


def test_dense_codes_defeat_the_index_and_take_the_low_rank_search(monkeypatch, caplog):
    from bmmplace.model import base

    # Half the bits of every view set at random: each bit is shared by half the places, so
    # the capped index cannot tell them apart (as thermometer codes of laser histograms).
    rng = np.random.default_rng(4)
    X = sp.csr_matrix((rng.random((400, 300)) < 0.5).astype(float))
    monkeypatch.setattr(base, "TRUNCATE_AUTO_COMPONENTS", 400)
    with caplog.at_level("INFO", logger="bmmplace.model.base"):
        m = fit(X, e_step="auto", candidates=4, postings=4)
    assert "the index candidate search finds the best component of" in caplog.text
    assert m.search_kind_ == "low-rank" and m.search_recall_ >= base.SEARCH_RECALL_MIN
    assert m.truncated_search()
    exact = fit(X, e_step="exact")
    Zt, Ze = m.predict_proba_sparse(X), exact.predict_proba_sparse(X)
    agree = np.asarray(Zt.argmax(axis=1)).ravel() == np.asarray(Ze.argmax(axis=1)).ravel()
    assert agree.mean() > 0.99
    Q = X[rng.integers(400, size=50)]
    out = match_views_sparse(m, Zt, Q, {"prior": "uniform"})
    want = match_views(exact, Ze, Q, {"prior": "uniform"})
    assert np.mean(out["best_place"] == want["best_place"]) > 0.95
    # Where neither search is good enough, auto visits every pair and a forced search warns.
    monkeypatch.setattr(base, "SEARCH_RECALL_MIN", 1.01)
    with caplog.at_level("WARNING", logger="bmmplace.model.base"):
        m = fit(X, e_step="auto", candidates=4, postings=4)
    assert m.search_kind_ == "exact" and not m.truncated_search()
    assert "eq. 4 visits every (view, component) pair instead" in caplog.text
    with pytest.warns(UserWarning, match="raise model.candidates"):
        forced = fit(X, e_step="truncated", candidates=4, postings=4)
    assert forced.truncated_search() and forced.search_kind_ == "low-rank"
    back = BernoulliMixture.from_arrays(forced.to_arrays())
    assert back.search_kind_ == "low-rank"


def test_eq4_by_the_search_equals_the_dense_eq4_on_its_places():
    X = route(n=400)
    m = fit(X, e_step="truncated", candidates=400, postings=10**6)
    Z = m.predict_proba_sparse(X)
    rng = np.random.default_rng(2)
    Q = X[rng.integers(400, size=60)].tolil()
    Q[:, rng.integers(X.shape[1], size=40)] = 1.0  # spurious bits
    Q = sp.csr_matrix(Q)
    weights = rng.random(400) + 0.1
    for cfg, tau in (({"prior": "uniform"}, 1.0), ({"prior": "file", "prior_weights": weights}, 1.7)):
        dense = match_views(m, Z, Q, cfg, temperature=tau)
        sparse = match_views_sparse(m, Z, Q, cfg, temperature=tau)
        np.testing.assert_array_equal(sparse["best_place"], dense["best_place"])
        np.testing.assert_allclose(sparse["confidence"], dense["confidence"], rtol=1e-9)
        np.testing.assert_allclose(sparse["log_evidence"], dense["log_evidence"], rtol=1e-9)
        P = sparse["log_posterior"].tocoo()
        np.testing.assert_allclose(P.data, dense["log_posterior"][P.row, P.col], rtol=1e-9, atol=1e-9)
        # Each row is a distribution over the places it holds.
        np.testing.assert_allclose(np.bincount(P.row, weights=np.exp(P.data), minlength=60), 1.0, rtol=1e-9)


def test_eq4_by_the_search_finds_reobserved_views_of_a_long_route():
    X = route(n=3000, N=3000, bits=60)
    m = fit(X, e_step="truncated", max_iter=3)
    Z = m.predict_proba_sparse(X)
    rng = np.random.default_rng(5)
    truth = rng.integers(3000, size=300)
    Q = X[truth].tolil()
    Q[np.arange(300), rng.integers(3000, size=300)] = 1.0
    out = match_views_sparse(m, Z, sp.csr_matrix(Q), {"prior": "uniform"})
    assert np.mean(np.abs(out["best_place"] - truth) <= 1) > 0.98
    with pytest.raises(ConfigError, match="uniform or the file prior"):
        match_views_sparse(m, Z, sp.csr_matrix(Q), {"prior": "sequence"})


def test_truncated_settings_are_checked_and_kept_with_the_model():
    X = route(n=120)
    with pytest.raises(ConfigError, match="candidates must be a positive integer"):
        fit(X, e_step="truncated", candidates=0)
    with pytest.raises(ConfigError, match="needs the sparse"):
        fit(X, e_step="truncated", storage="dense")
    with pytest.raises(ConfigError, match="needs the sparse"):
        fit(X, e_step="truncated", storage="auto", mean_prior_strength=1.0)
    m = fit(X, e_step="truncated", candidates=5, postings=7, storage="auto")
    back = BernoulliMixture.from_arrays(m.to_arrays())
    assert (back.e_step, back.candidates, back.postings) == ("truncated", 5, 7)
    np.testing.assert_allclose(back.predict_proba_sparse(X).toarray(), m.predict_proba_sparse(X).toarray())


@pytest.mark.parametrize("match", [match_views, match_views_sparse])
def test_a_corrupt_temperature_is_one_clear_error(match):
    from bmmplace.errors import DataError

    X = route(n=120)
    m = fit(X, e_step="truncated", candidates=4)
    Z = m.predict_proba_sparse(X)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(DataError, match="the temperature must be a positive number"):
            match(m, Z, X[:5], {"prior": "uniform"}, temperature=bad)
