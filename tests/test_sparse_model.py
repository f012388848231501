"""Tests of the sparse Θ (``model.storage: sparse``): equal to the dense path and to a plain
reference EM, memory that follows the nonzeros, persistence, eq. 4 from it, and the dask
engine's map-reduce of the E-step statistics on a real LocalCluster."""

import time
import tracemalloc
import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.special import logsumexp

from bmmplace import BernoulliMixture
from bmmplace.errors import ConfigError
from bmmplace.model import base
from bmmplace.model.base import ConvergenceWarning, SparseTheta, sparse_e_step_block, sparse_operands
from bmmplace.model.posterior import match_views


def route(n=240, N=3000, bits=60, keep=0.7, seed=0):
    """Views along a route: each keeps ``keep`` of its predecessor's bits and adds new ones."""
    rng = np.random.default_rng(seed)
    k = int(keep * bits)
    cur = rng.choice(N, bits, replace=False)
    rows, cols = [], []
    for i in range(n):
        if i:
            cur = np.union1d(rng.choice(cur, k, replace=False), rng.integers(N, size=bits - k))
        rows.append(np.full(cur.size, i))
        cols.append(cur)
    r, c = np.concatenate(rows), np.concatenate(cols)
    return sp.csr_matrix((np.ones(r.size), (r, c)), shape=(n, N))


def fit(X, blocks=None, **kw):
    kw = {"max_iter": 6, "tol": 0.0, "precision": "float64", **kw}
    fit_kw, n_components = kw.pop("fit", {}), kw.pop("n_components", "views")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return BernoulliMixture(n_components, **kw).fit(X, blocks, **fit_kw)


BLOCKS = np.array(["a"] * 1000 + ["b"] * 2000)
CASES = {
    "estimated channel": dict(noise="estimated"),
    "no channel": dict(noise="none"),
    "fixed channel per block, per-bit weights, asymmetric prior": dict(
        noise="fixed",
        false_positive={"a": 0.01, "b": 0.002},
        false_negative={"a": 0.3, "b": 0.6},
        weighting="per-bit",
        beta_prior=(1.3, 1.05),
    ),
    "80 components from k-means++": dict(n_components=80, init="kmeans++", random_state=3, noise="estimated"),
    "per-bit false positives in one block": dict(noise="estimated", noise_per_bit=["a"]),
    "per-bit false positives, 80 components": dict(
        n_components=80, init="kmeans++", random_state=3, noise="estimated", noise_per_bit=["*"]
    ),
}


@pytest.fixture(params=["dense D", "stored pairs"])
def gather(request, monkeypatch):
    """The sparse Θ's two E-steps: a dense D materialised each iteration, or the pairs."""
    if request.param == "stored pairs":
        monkeypatch.setattr(base, "GATHER_DENSE_ELEMS", 0)
    return request.param


@pytest.mark.parametrize("case", list(CASES))
def test_sparse_theta_equals_the_dense_path(case, gather):
    X = route()
    dense = fit(X, BLOCKS, storage="dense", **CASES[case])
    sparse = fit(X, BLOCKS, storage="sparse", **CASES[case])
    assert dense.sparse_theta_ is None and sparse.sparse_theta_ is not None
    np.testing.assert_allclose(sparse.lower_bounds_, dense.lower_bounds_, rtol=1e-9)
    np.testing.assert_allclose(sparse.theta_, dense.theta_, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sparse.weights_, dense.weights_, rtol=1e-9, atol=1e-15)
    Q = route(n=40, seed=5)
    np.testing.assert_allclose(sparse.log_likelihood(Q), dense.log_likelihood(Q), rtol=1e-10)
    np.testing.assert_allclose(sparse.log_likelihood(Q, [2.0, 0.5]), dense.log_likelihood(Q, [2.0, 0.5]), rtol=1e-10)
    np.testing.assert_allclose(sparse.predict_proba(Q), dense.predict_proba(Q), atol=1e-9)
    Zs = sparse.predict_proba_sparse(X)
    np.testing.assert_allclose(Zs.toarray(), dense.predict_proba(X), atol=1e-9)
    # The background is the Θ of every entry not stored: the pattern follows the FIM's nonzeros.
    st = sparse.sparse_theta_
    assert st.T.nnz <= 3 * X.nnz


def reference_em(X, R0, iters, a, b, fp, fn):
    """Plain MAP-EM in float64 with the channel: Θ as a dense M × N array, no tricks."""
    X = np.asarray(X.toarray(), dtype=np.float64)
    R = R0
    theta, lbs = None, []
    for _ in range(iters):
        Nk, S = R.sum(axis=0), R.T @ X
        if theta is None:
            T = S
        else:
            p = fp + theta * (1 - fp - fn)
            T = theta * (1 - fn) / p * S + theta * fn / (1 - p) * (Nk[:, None] - S)
        theta = np.clip((T + a - 1) / (Nk[:, None] + a + b - 2), 1e-6, 1 - 1e-6)
        alpha = (Nk + 10 * np.finfo(float).eps) / (Nk + 10 * np.finfo(float).eps).sum()
        p = fp + theta * (1 - fp - fn)
        L = X @ np.log(p).T + (1 - X) @ np.log(1 - p).T + np.log(alpha)
        ln = logsumexp(L, axis=1)
        R = np.exp(L - ln[:, None])
        lbs.append((ln.sum() + ((a - 1) * np.log(theta) + (b - 1) * np.log(1 - theta)).sum()) / X.shape[0])
    return np.array(lbs), theta


def test_sparse_theta_equals_a_plain_reference_em(gather):
    X = route(n=150)
    m = fit(X, noise="fixed", false_positive=0.003, false_negative=0.4, storage="sparse", resp_truncate=0.0)
    lbs, theta = reference_em(X, np.eye(150), 6, 1.01, 1.01, 0.003, 0.4)
    np.testing.assert_allclose(m.lower_bounds_, lbs, rtol=1e-6)
    np.testing.assert_allclose(m.theta_, theta, rtol=1e-6, atol=1e-9)
    assert lbs[-1] > lbs[0]


def test_views_with_almost_no_bits_take_the_closed_form_row(monkeypatch):
    # A view with one bit (or none) shares little with any stored pattern: the components that
    # share nothing are not negligible there, and the whole row comes from the closed form.
    X = route(n=120).tolil()
    X[7, :] = 0
    X[7, 5] = 1
    X[11, :] = 0
    X = X.tocsr()
    monkeypatch.setattr(base, "GATHER_DENSE_ELEMS", 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        dense = fit(X, storage="dense")
        sparse = fit(X, storage="sparse")
    np.testing.assert_allclose(sparse.lower_bounds_, dense.lower_bounds_, rtol=1e-9)
    ops = sparse.sparse_operands()
    off = ops.c + np.log(sparse.weights_)
    R, ln = sparse_e_step_block(X, sparse.channel_counts(X), ops, off)
    # The empty view shares no stored bit with any component: its row is all closed form.
    assert R[11].sum() == pytest.approx(1.0) and X[11].nnz == 0
    np.testing.assert_allclose(ln, logsumexp(dense.log_likelihood(X), axis=1), rtol=1e-12)
    np.testing.assert_allclose(R.toarray(), dense.predict_proba(X), atol=1e-12)


def test_sparse_operands_are_the_dense_likelihood():
    rng = np.random.default_rng(0)
    ids = np.repeat([0, 1], [30, 20])
    theta = rng.uniform(0.01, 0.99, (50, 8))
    st = SparseTheta.from_dense(theta, ids, 2)
    fp, fn, w = np.array([0.01, 0.05]), np.array([0.3, 0.6]), np.array([1.5, 0.5])
    ops = sparse_operands(st, fp, fn, w, True)
    X = (rng.random((30, 50)) < 0.3).astype(float)
    p = fp[ids][:, None] + theta * (1 - fp - fn)[ids][:, None]
    want = X @ (w[ids][:, None] * np.log(p)) + (1 - X) @ (w[ids][:, None] * np.log(1 - p))
    nk = np.stack([X[:, ids == 0].sum(1), X[:, ids == 1].sum(1)], axis=1)
    got = ops.c + nk @ ops.Dbg.T + (sp.csr_matrix(X) @ ops.dD).toarray()
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_memory_follows_the_nonzeros_not_features_times_components(monkeypatch):
    # 300 views × 200,000 features: a dense Θ (and its D and previous Θ) would be 3 × 480 MB;
    # the E-step from the stored pairs (the path beyond GATHER_DENSE_ELEMS) needs neither.
    monkeypatch.setattr(base, "GATHER_DENSE_ELEMS", 0)
    rng = np.random.default_rng(1)
    X = route(n=300, N=200_000, bits=80, seed=1)
    tracemalloc.start()
    m = fit(X, max_iter=3, storage="auto")
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert m.sparse_theta_ is not None
    assert peak < 60 * 2**20, peak / 2**20
    q = X[rng.integers(300, size=20)]
    assert np.all(m.predict_proba_sparse(q).argmax(axis=1).A.ravel() == m.predict(q))


def test_sparse_model_round_trips_through_arrays():
    X = route(n=100)
    m = fit(X, BLOCKS, storage="sparse")
    arrays = m.to_arrays()
    assert "theta" not in arrays and arrays["theta_data"].size == m.sparse_theta_.T.nnz
    r = BernoulliMixture.from_arrays(arrays)
    assert r.sparse_theta_ is not None
    np.testing.assert_array_equal(r.theta_, m.theta_)
    np.testing.assert_allclose(r.log_likelihood(X), m.log_likelihood(X), rtol=1e-14)
    bad = dict(arrays, theta_background=arrays["theta_background"][:, :1])
    with pytest.raises(Exception, match="sparse theta does not fit"):
        BernoulliMixture.from_arrays(bad)


def test_eq4_from_the_sparse_model_equals_the_dense_one():
    X = route()
    Q = route(n=60, seed=9)
    out = {}
    for storage in ("dense", "sparse"):
        m = fit(X, storage=storage)
        Z = m.predict_proba_sparse(X) if storage == "sparse" else m.predict_proba(X)
        out[storage] = match_views(m, Z, Q, {"prior": "uniform"})
    np.testing.assert_allclose(out["sparse"]["log_posterior"], out["dense"]["log_posterior"], atol=1e-6)
    np.testing.assert_allclose(out["sparse"]["log_evidence"], out["dense"]["log_evidence"], rtol=1e-9)


def test_sparse_storage_refuses_where_it_is_not_exact():
    X = route(n=80)
    with pytest.raises(ConfigError, match="model.storage sparse is exact only"):
        fit(X, storage="sparse", mean_prior_strength=2.0)
    with pytest.raises(ConfigError, match="model.storage sparse is exact only"):
        fit(X, storage="sparse", method="vb")
    with pytest.raises(ConfigError, match="model.storage must be one of"):
        fit(X, storage="csr")
    # auto: sparse for MAP-EM once the dense Θ is large, dense on small ones (where it is the
    # faster) and on few components, and where the sparse form is not exact.
    assert fit(X, max_iter=2).sparse_theta_ is None  # 80 components x 3,000 features
    assert BernoulliMixture("views")._sparse_for(4000, 20_000)
    assert not BernoulliMixture("views")._sparse_for(1936, 700)
    assert not BernoulliMixture("views")._sparse_for(20, 100_000)
    assert not BernoulliMixture("views", mean_prior_strength=1.0)._sparse_for(1000, 100_000)
    assert not BernoulliMixture("views", method="vb")._sparse_for(1000, 100_000)


@pytest.mark.slow
def test_dask_engine_equals_the_local_fit(monkeypatch):
    distributed = pytest.importorskip("distributed")
    X = route(n=300)
    runs = [
        ("sparse", 100_000_000, {}),  # sparse Θ, dense D broadcast each iteration
        ("sparse", 0, {}),  # sparse Θ, E-step from the stored pairs
        ("sparse", 0, {"e_step": "truncated", "candidates": 8}),  # the truncated E-step's candidates
        ("dense", 100_000_000, {"n_components": 12, "init": "kmeans++", "random_state": 0}),
    ]
    with (
        distributed.LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1", dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        for storage, limit, kw in runs:
            monkeypatch.setattr(base, "GATHER_DENSE_ELEMS", limit)
            local = fit(X, BLOCKS, storage=storage, **kw)
            remote = fit(X, BLOCKS, storage=storage, fit={"client": client}, **kw)
            np.testing.assert_allclose(remote.lower_bounds_, local.lower_bounds_, rtol=1e-9)
            np.testing.assert_allclose(remote.theta_, local.theta_, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(remote.weights_, local.weights_, rtol=1e-9, atol=1e-15)
        # The view blocks are released when the fits end (the scheduler forgets them shortly).
        deadline = time.monotonic() + 10
        while any(client.who_has().values()) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(client.who_has().values())
