"""Tests of bmmplace.model (base, em, vb, mixture): EM / VB fitting against independent
computations, the noise channel, weighting, persistence, and the package's module structure."""

import ast
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.special import logsumexp

from bmmplace import BernoulliMixture
from bmmplace.errors import ConfigError, DataError, NotFittedError
from bmmplace.model import base
from bmmplace.model.base import (
    ConvergenceWarning,
    MixtureBase,
    e_step_block,
    estimate_noise,
    gather_by_feature,
    loglik_operands,
    stats_block,
)
from bmmplace.model.em import EMMixture, EMRowConstants, em_rows
from bmmplace.model.vb import VBMixture

MODEL_DIR = Path(__file__).resolve().parents[1] / "bmmplace" / "model"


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
    m = BernoulliMixture(
        4, noise="fixed", false_positive=0.02, false_negative=0.2, init="random", max_iter=60, tol=0.0, random_state=1
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X)
    d = np.diff(m.lower_bounds_)
    assert m.lower_bounds_.size == 60
    assert np.all(d >= -1e-10 * np.abs(m.lower_bounds_[1:])), d.min()
    assert d[:5].max() > 1e-4  # it does climb


def test_em_recovers_planted_parameters():
    X, theta, alpha = planted(3000)
    m = BernoulliMixture(3, noise="none", init="kmeans++", n_init=3, max_iter=300, tol=1e-8, random_state=0).fit(X)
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


def channel_loglik(X, theta, fp, fn, w=None):
    """log P(x | θ_j) written out: Σ_d w_d [x_d log(fp + θ(1−fp−fn)) + (1−x_d) log(1 − fp − θ(1−fp−fn))]."""
    X = np.asarray(X, dtype=np.float64)
    w = np.ones(X.shape[1]) if w is None else w
    p = fp[None, :] + theta * (1 - fp - fn)[None, :]  # M × N
    return (X * w) @ np.log(p).T + ((1 - X) * w) @ np.log(1 - fp[None, :] - theta * (1 - fp - fn)[None, :]).T


def test_noise_channel_likelihood_is_the_written_out_formula():
    X, _, _ = planted(300)
    blocks = np.array(["a"] * 15 + ["b"] * 25)
    m = BernoulliMixture(
        3,
        noise="fixed",
        false_positive={"a": 0.01, "b": 0.05},
        false_negative={"a": 0.3, "b": 0.6},
        random_state=0,
        precision="float64",
    ).fit(X, blocks)
    fp = np.where(blocks == "a", 0.01, 0.05)
    fn = np.where(blocks == "a", 0.3, 0.6)
    ref = channel_loglik(X, m.theta_, fp, fn)
    np.testing.assert_allclose(m.log_likelihood(X, mixing=False), ref, rtol=1e-10)
    np.testing.assert_allclose(m.log_likelihood(X), ref + np.log(m.weights_), rtol=1e-10)
    np.testing.assert_allclose(m.score_samples(X), logsumexp(ref + np.log(m.weights_), axis=1), rtol=1e-10)
    # Block weights multiply each block's per-feature terms.
    wb = np.array([2.0, 0.25])
    np.testing.assert_allclose(
        m.log_likelihood(X, wb, mixing=False),
        channel_loglik(X, m.theta_, fp, fn, np.where(blocks == "a", 2.0, 0.25)),
        rtol=1e-10,
    )
    # The E-step building block gives the same.
    Xs = sp.csr_matrix(X, dtype=np.float64)
    D, c = loglik_operands(np.ascontiguousarray(m.theta_.T), fp, fn, np.ones(40), True)
    R, ln = e_step_block(Xs, D, c + np.log(m.weights_))
    np.testing.assert_allclose(ln, logsumexp(ref + np.log(m.weights_), axis=1), rtol=1e-10)
    # Two halves' statistics add up to the whole.
    Nk, S = stats_block(Xs.T.tocsr(), R, 0.0)
    Nk1, S1 = stats_block(Xs[:100].T.tocsr(), R[:100], 0.0)
    Nk2, S2 = stats_block(Xs[100:].T.tocsr(), R[100:], 0.0)
    np.testing.assert_allclose(Nk, Nk1 + Nk2)
    np.testing.assert_allclose(S, S1 + S2)
    np.testing.assert_allclose(S, X.T @ R)


def reference_em(X, R0, iters, *, a, b, fp, fn, w):
    """Plain MAP-EM (eqs. 1-3) in float64, Θ as M × N, no tricks (after scripts/bench_em.py).

    Per feature: Beta(a_d, b_d) prior, detector channel P(x=1 | θ) = fp + θ(1 − fp − fn) with the
    true bit as a hidden variable in the M-step, block weight w_d on the log-likelihood and on
    the log prior.  Returns (lower bound per iteration, Θ after the last M-step, α).
    """
    X = np.asarray(X, dtype=np.float64)
    n = X.shape[0]
    R = np.asarray(R0, dtype=np.float64)
    theta = None
    lbs = []
    for _ in range(iters):
        Nk = R.sum(axis=0)
        S = R.T @ X  # M × N observed counts
        if theta is None:
            T = S
        else:  # nested E-step of the channel
            p = fp + theta * (1 - fp - fn)
            r1 = theta * (1 - fn) / p  # P(true 1 | x = 1)
            r0 = theta * fn / (1 - p)  # P(true 1 | x = 0)
            T = r1 * S + r0 * (Nk[:, None] - S)
        theta = np.clip((T + a - 1) / (Nk[:, None] + a + b - 2), 1e-6, 1 - 1e-6)
        alpha = (Nk + 10 * np.finfo(float).eps) / (Nk + 10 * np.finfo(float).eps).sum()
        L = channel_loglik(X, theta, fp, fn, w) + np.log(alpha)
        ln = logsumexp(L, axis=1)
        R = np.exp(L - ln[:, None])
        prior = np.sum(w * ((a - 1) * np.log(theta) + (b - 1) * np.log(1 - theta)))
        lbs.append((ln.sum() + prior) / n)
    return np.array(lbs), theta, alpha


@pytest.mark.parametrize(
    "case", ["channel, asymmetric prior, per-bit weights, mean smoothing", "no channel, symmetric prior"]
)
def test_em_matches_an_independent_reference_em(case):
    X, _, _ = planted(300)
    blocks = np.array(["a"] * 15 + ["b"] * 25)
    n, N = X.shape
    R0 = np.random.default_rng(3).dirichlet(np.ones(3), size=n)
    if case.startswith("channel"):
        kw = dict(
            noise="fixed",
            false_positive={"a": 0.01, "b": 0.03},
            false_negative={"a": 0.3, "b": 0.5},
            beta_prior=(1.5, 1.2),
            weighting="per-bit",
            mean_prior_strength=2.0,
        )
        fp, fn = np.where(blocks == "a", 0.01, 0.03), np.where(blocks == "a", 0.3, 0.5)
        w = np.where(blocks == "a", 40 / (2 * 15), 40 / (2 * 25))
        mu = X.mean(axis=0)
        a, b = 1.5 + 2.0 * mu, 1.2 + 2.0 * (1 - mu)
    else:
        kw = dict(noise="none", beta_prior=(1.01, 1.01))
        fp, fn, w = np.zeros(N), np.zeros(N), np.ones(N)
        a, b = np.full(N, 1.01), np.full(N, 1.01)
    iters = 6
    m = BernoulliMixture(3, max_iter=iters, tol=0.0, precision="float64", resp_truncate=0.0, random_state=0, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X, blocks, initial_resp=R0)
    lbs, theta, alpha = reference_em(X, R0, iters, a=a, b=b, fp=fp, fn=fn, w=w)
    np.testing.assert_allclose(m.lower_bounds_, lbs, rtol=1e-6)
    np.testing.assert_allclose(m.theta_, theta, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(m.weights_, alpha, rtol=1e-6)
    assert np.all(np.diff(lbs) >= -1e-12)  # the reference's bound climbs too
    assert lbs[-1] - lbs[0] > 1e-3


def test_vb_elbo_never_decreases_and_prunes_unsupported_components():
    X, theta, _ = planted(1500)
    # Dense planted bits: a flat Beta prior (the sparse default keeps small exact-fit components).
    m = BernoulliMixture(
        8,
        method="vb",
        noise="none",
        init="kmeans++",
        weight_concentration=1e-3,
        vb_beta_prior=(1.01, 1.01),
        prune_threshold=1.0,
        max_iter=400,
        tol=1e-9,
        random_state=2,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X)
    d = np.diff(m.lower_bounds_)
    assert np.all(d >= -1e-10 * np.abs(m.lower_bounds_[1:])), d.min()
    assert (m.weights_ > 0.05).sum() == 3
    assert m.weights_.size < 8


def test_vb_with_noise_channel_is_monotone():
    X, _, _ = planted(500)
    m = BernoulliMixture(
        4,
        method="vb",
        noise="fixed",
        false_positive=0.05,
        false_negative=0.3,
        init="random",
        max_iter=50,
        tol=0.0,
        random_state=0,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X)
    assert np.all(np.diff(m.lower_bounds_) >= -1e-10 * np.abs(m.lower_bounds_[1:]))


def test_float32_matches_float64():
    X, _, _ = planted(500)
    kw = dict(
        noise="fixed", false_positive=0.01, false_negative=0.3, init="kmeans++", max_iter=10, tol=0.0, random_state=0
    )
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
    # noise none: these views are independent draws, so a channel estimated from consecutive
    # views (fn ~ 0.95) would say the bits carry almost nothing; the init is what is tested here.
    m = BernoulliMixture("views", noise="none", random_state=0).fit(X)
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
    m = BernoulliMixture("views", random_state=0).fit(dup)  # duplicates are legal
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


def test_round_trip_through_arrays_and_config():
    X, _, _ = planted(200)
    blocks = np.array(["a"] * 15 + ["b"] * 25)
    m = BernoulliMixture(3, weighting="per-bit", random_state=0).fit(X, blocks)
    arrays = m.to_arrays()
    for v in arrays.values():
        assert isinstance(v, (np.ndarray, np.generic)) and v.dtype != object
    r = BernoulliMixture.from_arrays(arrays)
    np.testing.assert_allclose(r.log_likelihood(X), m.log_likelihood(X))
    from bmmplace import config
    from bmmplace.model.calibration import split_config

    cfg, cal = split_config(config.defaults()["model"])
    mc = BernoulliMixture.from_config(cfg, seed=7)
    assert isinstance(mc, EMMixture) and mc.random_state == 7 and mc.n_components == "views"
    assert mc.noise == "estimated" and mc.weighting == "none" and cal["learn_weights"]
    assert isinstance(BernoulliMixture.from_config({**cfg, "method": "vb"}, seed=0), VBMixture)
    with pytest.raises(ConfigError, match="unknown key"):
        BernoulliMixture.from_config({**cfg, "colour": 1}, seed=0)


def test_from_arrays_refuses_arrays_without_counts():
    """counts_ (expected views per component) feed p_new; weights (fractions) must not stand in."""
    X, _, _ = planted(100)
    arrays = BernoulliMixture(2, random_state=0).fit(X).to_arrays()
    del arrays["counts"]
    with pytest.raises(DataError, match="lack counts"):
        BernoulliMixture.from_arrays(arrays)
    r = BernoulliMixture.from_arrays(BernoulliMixture(2, random_state=0).fit(X).to_arrays())
    assert r.counts_.sum() == pytest.approx(100)  # view counts, not fractions


def test_not_fitted_is_its_own_error():
    m = BernoulliMixture(2)
    for call in (lambda: m.predict(np.ones((1, 3))), lambda: m.to_arrays(), lambda: m.theta_, lambda: m.prior()):
        with pytest.raises(NotFittedError, match="not fitted"):
            call()
    assert not issubclass(NotFittedError, ConfigError)


def test_library_errors_do_not_name_cli_flags():
    X, _, _ = planted(50)
    bad = [
        dict(noise="loud"),
        dict(beta_prior=(0.5, 1.0)),
        dict(n_init=0),
        dict(max_iter=0),
        dict(mean_prior_strength=-1),
        dict(precision="half"),
        dict(init="views"),
        dict(noise="fixed", false_positive=0.6, false_negative=0.6),
        dict(weighting="learnt"),
    ]
    for kw in bad:
        with pytest.raises(ConfigError) as err:
            BernoulliMixture(3, **kw).fit(X)
        assert "--set" not in str(err.value), str(err.value)
    with pytest.raises(ConfigError) as err:
        BernoulliMixture("bic", method="vb").fit(X)
    assert "--set" not in str(err.value)


def test_extend_is_gone():
    """extend had no caller and left the calibration stale: a map-growing stage re-adds it."""
    for cls in (EMMixture, VBMixture, MixtureBase):
        assert not hasattr(cls, "extend")


def test_bic_search_leaves_the_estimator_alone_while_it_runs(monkeypatch):
    X, _, _ = planted(300)
    m = BernoulliMixture("bic", noise="none", bic_range=(1, 4), random_state=0)
    before = dict(vars(m))
    seen = []
    real = EMMixture._fit_one

    def spy(self, *a, **k):
        seen.append(
            {k2: v for k2, v in vars(self).items() if k2 != "_ops"}
            == {k2: v for k2, v in before.items() if k2 != "_ops"}
        )
        return real(self, *a, **k)

    monkeypatch.setattr(EMMixture, "_fit_one", spy)
    m.fit(X)
    assert len(seen) >= 3 and all(seen)
    assert m.n_components == "bic" and isinstance(m, EMMixture)


def test_vb_lower_bound_is_the_bishop_elbo():
    """The reported bound equals E[ln p(X, Z, π, Θ)] − E[ln q] written out (Bishop §10.2)."""
    from scipy import stats
    from scipy.special import digamma, gammaln

    X, _, _ = planted(200, N=12)
    m = BernoulliMixture(
        3,
        method="vb",
        noise="none",
        init="kmeans++",
        vb_beta_prior=(0.5, 2.0),
        weight_concentration=0.3,
        prune_threshold=0.0,
        max_iter=5,
        tol=0.0,
        precision="float64",
        random_state=0,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X)
    A, B, gam = m.beta_a_, m.beta_b_, m.weight_concentration_  # N × M, N × M, M
    elt, el1 = digamma(A) - digamma(A + B), digamma(B) - digamma(A + B)
    elp = digamma(gam) - digamma(gam.sum())
    L = elp + X @ elt + (1 - X) @ el1  # q(z) ∝ exp(E ln π + Σ_d E ln p(x_d | θ))
    R = np.exp(L - L.max(axis=1, keepdims=True))
    R /= R.sum(axis=1, keepdims=True)
    a, b, a0 = 0.5, 2.0, 0.3
    e_lik = np.sum(R * (X @ elt + (1 - X) @ el1)) + np.sum(R * elp) - np.sum(R * np.log(R))
    e_pi = gammaln(3 * a0) - 3 * gammaln(a0) + (a0 - 1) * elp.sum() + stats.dirichlet(gam).entropy()
    e_th = np.sum(
        (a - 1) * elt + (b - 1) * el1 - (gammaln(a) + gammaln(b) - gammaln(a + b)) + stats.beta(A, B).entropy()
    )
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
    assert r.vb_beta_prior == vb.vb_beta_prior and r.method == "vb" and isinstance(r, VBMixture)
    np.testing.assert_allclose(r.log_likelihood(X), vb.log_likelihood(X))


# --------------------------------------------------------------------------------------------
# Module structure of bmmplace.model: each module imports alone, no cycles, no private names
# --------------------------------------------------------------------------------------------

MODULES = sorted(p.stem for p in MODEL_DIR.glob("*.py") if p.stem != "__init__")


@pytest.mark.slow  # one fresh interpreter per module (13 s); the import graph itself is checked by parsing, fast
def test_each_model_module_imports_alone():
    # One fresh interpreter per module (an import cycle shows only when a module is imported
    # first), all started at once.
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-c", f"import bmmplace.model.{name}"], stderr=subprocess.PIPE, text=True
        )
        for name in MODULES
    }
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, (name, err)


def _model_imports(path: Path):
    """(module names imported from bmmplace.model, names imported from them) of one file."""
    mods, names = set(), []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("bmmplace.model."):
            mods.add(node.module.rsplit(".", 1)[1])
            names += [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            mods |= {a.name.rsplit(".", 1)[1] for a in node.names if a.name.startswith("bmmplace.model.")}
    return mods, names


def test_model_modules_have_no_import_cycle_and_read_no_private_names():
    graph = {}
    for name in MODULES:
        mods, names = _model_imports(MODEL_DIR / f"{name}.py")
        graph[name] = mods
        assert not [n for n in names if n.startswith("_")], (name, names)
    # Topological order exists (no cycle).
    done, order = set(), []
    while len(done) < len(graph):
        ready = [m for m in graph if m not in done and graph[m] <= done]
        assert ready, f"import cycle among {sorted(set(graph) - done)}"
        done |= set(ready)
        order += ready
    # The layering the package documents: truncated (arrays only) below base, base below
    # em / vb, mixture above them, posterior below calibration, calibration on top.
    assert graph["truncated"] == set() and graph["base"] == {"truncated"} and graph["posterior"] <= {"base"}
    assert {"em", "vb"} <= graph["mixture"] and "posterior" in graph["calibration"]
    # Above the estimators, nothing reaches into another object's private attributes.
    for name in ("posterior", "calibration"):
        tree = ast.parse((MODEL_DIR / f"{name}.py").read_text())
        own = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
        private = [
            n.attr
            for n in ast.walk(tree)
            if isinstance(n, ast.Attribute)
            and n.attr.startswith("_")
            and not n.attr.startswith("__")
            and n.attr not in own
        ]
        assert not private, (name, private)


def test_one_em_arithmetic_path_in_the_package():
    """The plain M-step / operands copies are gone: the fused em_rows pass is the only one."""
    src = "".join((MODEL_DIR / f"{m}.py").read_text() for m in MODULES)
    for gone in ("_theta_from_T", "_em_fused_step", "def _m_step", "def extend", 'co["'):
        assert gone not in src, gone


def test_feature_major_gather_gives_the_bits_of_the_view_major_one():
    # The E-step gathers X @ D through Xᵀ (feature by feature) when the chunk is small; both
    # orders add each view's terms by ascending feature, so Z and the log norms are identical.
    rng = np.random.default_rng(4)
    X = sp.random(60, 500, density=0.05, format="csr", random_state=5)
    X.data[:] = 1
    assert gather_by_feature(60, 500, 7, 8) and not gather_by_feature(500, 60, 7, 8)
    for dt in (np.float64, np.float32):
        Xc = X.astype(dt)
        XT = Xc.T.tocsr()
        D = rng.normal(size=(500, 7)).astype(dt)
        off = rng.normal(size=7)
        R1, ln1 = e_step_block(Xc, D, off)
        R2, ln2 = e_step_block(Xc, D, off, XTc=XT)
        assert R2.dtype == dt
        np.testing.assert_array_equal(R1, R2)
        np.testing.assert_array_equal(ln1, ln2)
        L1, _ = e_step_block(Xc, D, off, want_resp=False)
        L2, _ = e_step_block(Xc, D, off, want_resp=False, XTc=XT)
        np.testing.assert_array_equal(L1, L2)
        tol = dict(rtol=1e-5, atol=1e-5) if dt == np.float32 else dict(rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(L1, Xc.toarray().astype(np.float64) @ D.astype(np.float64) + off, **tol)


def _row_constants(dt, fp, fn, a, b, w, Nk, noisy):
    return EMRowConstants.build(dt, fp, fn, a, b, w, Nk, Nk + a[0] + b[0] - 2, noisy)


@pytest.mark.parametrize("dt", [np.float64, np.float32])
@pytest.mark.parametrize("case", ["channel, asymmetric prior, block weights", "no channel, symmetric prior"])
def test_em_rows_matches_the_plain_m_step_and_operands(monkeypatch, dt, case):
    # Small cache blocks, so em_rows runs over several row blocks and a partial last one, with
    # row and column counts that are no multiple of its grouped products (one log per group).
    import bmmplace.model.em as em

    monkeypatch.setattr(em, "BLOCK_ELEMS", 70)
    rng = np.random.default_rng(7)
    N, M = 53, 7
    blocks = rng.integers(2, size=N)
    if case.startswith("channel"):
        fp, fn = np.where(blocks, 0.01, 0.002), np.where(blocks, 0.3, 0.55)
        a, b, w = np.full(N, 1.5), np.full(N, 1.2), np.where(blocks, 0.7, 1.9)
        noisy = True
    else:
        fp, fn, a, b, w = np.zeros(N), np.zeros(N), np.full(N, 1.01), np.full(N, 1.01), np.ones(N)
        noisy = False
    Nk = rng.uniform(0.5, 20, M)
    S = np.where(rng.random((N, M)) < 0.3, rng.uniform(0, 1, (N, M)) * Nk, 0.0)
    old = rng.uniform(1e-6, 1 - 1e-6, (N, M))
    old[:, 0] = 1e-6  # θ at its clip bounds: the products' smallest factors
    old[:, 1] = 1 - 1e-6
    co = _row_constants(dt, fp, fn, a, b, w, Nk, noisy)
    seen = []
    for S_in in (S.astype(dt), sp.csr_matrix(S.astype(dt))):
        th, D = np.empty((N, M), dt), np.empty((N, M), dt)
        c, extra = em_rows(0, N, S_in, old.astype(dt), th, D, co)
        seen.append((th, D))
        # The plain float64 arithmetic (the module docs' formulas).
        o = old.astype(dt).astype(np.float64)
        if noisy:
            p1 = fp[:, None] + o * (1 - fp - fn)[:, None]
            r1, r0 = o * (1 - fn)[:, None] / p1, o * fn[:, None] / (1 - p1)
            T = r0 * Nk + (r1 - r0) * S.astype(dt)
        else:
            T = S.astype(dt).astype(np.float64)
        theta = np.clip((T + a[:, None] - 1) / (Nk + a[0] + b[0] - 2), 1e-6, 1 - 1e-6)
        p = fp[:, None] + theta * (1 - fp - fn)[:, None] if noisy else theta
        tol = dict(rtol=1e-12, atol=0) if dt == np.float64 else dict(rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(th, theta, **tol)
        np.testing.assert_allclose(D, w[:, None] * (np.log(p) - np.log1p(-p)), **tol)
        # c and the prior from Θ as em_rows rounded it (single precision's own rounding aside).
        t = th.astype(np.float64)
        pt = (th * co.keep[:, None] + co.fp[:, None] if noisy else th).astype(np.float64)
        np.testing.assert_allclose(c, w @ np.log1p(-pt), rtol=1e-12)
        prior = np.sum(w[:, None] * ((a - 1)[:, None] * np.log(t) + (b - 1)[:, None] * np.log1p(-t)))
        assert extra == pytest.approx(prior, rel=1e-12 if dt == np.float64 else 1e-6)
        # In place (the fit's one Θ buffer): the same bits.
        th_in, D_in = old.astype(dt), np.empty((N, M), dt)
        c_in, extra_in = em_rows(0, N, S_in, th_in, th_in, D_in, co)
        np.testing.assert_array_equal(th_in, th)
        np.testing.assert_array_equal(D_in, D)
        assert np.array_equal(c_in, c) and extra_in == extra
        # A fitted model predicts with the very operands of its last E-step.
        D2, c2 = loglik_operands(th, fp, fn, w, noisy)
        np.testing.assert_array_equal(D2, D)
        np.testing.assert_allclose(c2, c, rtol=1e-12)
    # Sparse statistics (their stored entries only) give the bits of dense ones.
    np.testing.assert_array_equal(seen[0][0], seen[1][0])
    np.testing.assert_array_equal(seen[0][1], seen[1][1])


def test_single_precision_c_adds_no_rounding_of_one_minus_p():
    # Every feature a component never saw shares one θ, hence one p: rounded in single
    # precision, 1 − p would carry the same error thousands of times into c_j.  em_rows takes
    # 1 − p in double, so c equals the double sum over the float32 p to ~1e-12.
    N, M = 20000, 3
    fp, fn = np.full(N, 0.001), np.full(N, 0.5)
    a = b = np.full(N, 1.01)
    w, Nk = np.ones(N), np.array([5.0, 12.0, 40.0])
    co = _row_constants(np.float32, fp, fn, a, b, w, Nk, True)
    S = np.zeros((N, M), np.float32)
    old = np.full((N, M), 3e-4, np.float32)
    th, D = np.empty((N, M), np.float32), np.empty((N, M), np.float32)
    c, _ = em_rows(0, N, S, old, th, D, co)
    p32 = (th * co.keep[:, None] + co.fp[:, None]).astype(np.float64)
    ref = np.log1p(-p32).sum(axis=0)
    np.testing.assert_allclose(c, ref, rtol=1e-12)
    one_minus_p32 = (1 - p32.astype(np.float32)).astype(np.float64)
    assert np.max(np.abs(np.log(one_minus_p32).sum(axis=0) - ref) / np.abs(ref)) > 1e-7  # what it avoids


def test_estimated_false_positives_count_bits_that_appear_in_the_next_view():
    # Two blocks, worked out by hand over three views (consecutive pairs 0->1 and 1->2):
    # block a (2 bits): view bits [1,0], [1,1], [0,1]: set bits seen again 1+1 of 1+2 -> fn = 1/3;
    #   unset bits set next time 1 (bit 1 in view 1) of 1+0 unset -> fp = 1, held to half the
    #   block's density (4 of 6 bits set -> 1/3).
    # block b (3 bits): [0,0,0], [0,0,1], [0,0,1]: fn = 1 - 1/1 = 0 -> clipped to 0.01;
    #   unset set next time: 1 of 3 (0->1) + 0 of 2 (1->2) -> fp = 1/5, held to half the
    #   density (2 of 9 -> 1/9).
    X = sp.csr_matrix(np.array([[1, 0, 0, 0, 0], [1, 1, 0, 0, 1], [0, 1, 0, 0, 1]], np.uint8))
    ids = np.array([0, 0, 1, 1, 1])
    fp, fn = estimate_noise(X, ids, 2, false_positive=0.5)
    assert fn == pytest.approx([1 / 3, 0.01])
    assert fp == pytest.approx([1 / 3, 1 / 9])
    fp, _ = estimate_noise(X, ids, 2, false_positive=0.1)
    assert fp == pytest.approx([0.1, 0.1])  # and by false_positive


def test_dense_bits_get_a_symmetric_channel():
    # Thermometer-like dense bits that flip as often 0->1 as 1->0 between views: fp ~ fn.
    rng = np.random.default_rng(3)
    base = rng.random(400) < 0.5
    rows = [base ^ (rng.random(400) < 0.1) for _ in range(300)]
    X = sp.csr_matrix(np.array(rows, np.uint8))
    fp, fn = estimate_noise(X, np.zeros(400, np.int32), 1, false_positive=0.5)
    assert fp[0] == pytest.approx(fn[0], rel=0.1)
    assert 0.1 < fp[0] < 0.25


def test_estimator_defaults_are_the_config_schemas():
    # The Python API and the command line give the same model (issue: the estimator defaulted
    # to other values than default.yaml).  weighting: the estimator's own is the fixed one; the
    # schema's "learnt" is the calibration's (calibration.split_config).
    import inspect

    from bmmplace.config import Config
    from bmmplace.model.em import EMMixture
    from bmmplace.model.vb import VBMixture

    schema = Config().model.model_dump()
    for cls in (MixtureBase, EMMixture, VBMixture):
        for name, p in inspect.signature(cls.__init__).parameters.items():
            if name in schema and name != "weighting" and p.default is not inspect.Parameter.empty:
                want = schema[name]
                got = list(p.default) if isinstance(p.default, tuple) else p.default
                assert got == want, (cls.__name__, name, got, want)


def test_noise_rates_from_views_a_lag_apart_by_hand():
    # One block of 2 bits: the first lit in views 0-1, the second in views 2-3.
    X = sp.csr_matrix(np.array([[1, 0], [1, 0], [0, 1], [0, 1]], np.uint8))
    ids = np.zeros(2, np.int32)
    # Lag 1: of the 3 bits set in views 0-2, 2 are seen again in the next view (fn 1/3); of the
    # 3 unset, 1 is set in the next view (fp 1/3, held to half the block's density, 0.25).
    fp, fn = estimate_noise(X, ids, 1, false_positive=0.5)
    np.testing.assert_allclose([fp[0], fn[0]], [0.25, 1 / 3])
    # Lag 2: no bit of views 0-1 is seen in views 2-3 (fn 1, held to 0.95).
    fp, fn = estimate_noise(X, ids, 1, false_positive=0.5, lag=2)
    np.testing.assert_allclose([fp[0], fn[0]], [0.25, 0.95])
    # A lag beyond the views is held to n - 1: view 0 against view 3.
    np.testing.assert_allclose(estimate_noise(X, ids, 1, false_positive=0.5, lag=9)[1], [0.95])
    # The estimator passes model.noise_lag on, and checks it.
    rng = np.random.default_rng(0)
    Y = sp.csr_matrix((rng.random((40, 30)) < 0.3).astype(np.uint8))
    for lag in (1, 3):
        m = BernoulliMixture("views", noise_lag=lag, random_state=0).fit(Y)
        want = estimate_noise(Y, np.zeros(30, np.int32), 1, false_positive=1.0, lag=lag)[1]
        np.testing.assert_allclose(m.block_fn_, want)
    with pytest.raises(ConfigError, match="noise_lag"):
        BernoulliMixture("views", noise_lag=0).fit(Y)


def test_per_bit_false_positives_by_hand():
    # Block a: 4 bits over 3 views, set in 3, 1, 0, 0 of them; block b: 2 bits, rates per block.
    X = sp.csr_matrix(np.array([[1, 1, 0, 0, 1, 0], [1, 0, 0, 0, 0, 1], [1, 0, 0, 0, 1, 1]], np.uint8))
    ids = np.array([0, 0, 0, 0, 1, 1], np.int32)
    labels = np.array(["a", "b"])
    # Frequencies (count + 1/2) / 4 = 0.875, 0.375, 0.125, 0.125, mean 0.375: ratios 7/3, 1, 1/3,
    # 1/3; 2·log2 of them rounds to 2, 0, -3, -3, three groups with those ratios.
    g, gb, fp, fn = base.channel_groups(X, ids, labels, [0.03, 0.02], [0.6, 0.7], ["a"], [0.5, 0.5])
    assert g[2] == g[3] and len({g[0], g[1], g[2], g[4]}) == 4 and g[4] == g[5]
    np.testing.assert_array_equal(gb[g], ids)
    np.testing.assert_allclose(fp[g], [0.07, 0.03, 0.01, 0.01, 0.02, 0.02])
    np.testing.assert_allclose(fn[g], [0.6] * 4 + [0.7] * 2)
    # The cap and fp + fn < 1 hold the common bit's rate; no pattern: one group per block.
    assert base.channel_groups(X, ids, labels, [0.03, 0.02], [0.6, 0.7], ["a"], [0.05, 0.5])[2].max() == 0.05
    assert base.channel_groups(X, ids, labels, [0.3, 0.02], [0.6, 0.7], ["a"], [1.0, 1.0])[2].max() == pytest.approx(
        0.399
    )
    g, gb, fp, _ = base.channel_groups(X, ids, labels, [0.03, 0.02], [0.6, 0.7], [], [0.5, 0.5])
    np.testing.assert_array_equal(g, ids)
    np.testing.assert_allclose(fp, [0.03, 0.02])


def test_per_bit_false_positives_rank_a_rare_shared_bit_above_a_common_one():
    # Views 0-19 all show bit 0 (common); bit 1 only view 3 and bit 2 only view 7.  A working
    # view with bits 0 and 1 is view 3 either way, but per bit the rare word 1 decides more.
    rng = np.random.default_rng(1)
    X = (rng.random((20, 40)) < 0.1).astype(np.uint8)
    X[:, 0] = 1
    X[:, 1:3] = 0
    X[3, 1] = 1
    X[7, 2] = 1
    X = sp.csr_matrix(X)
    q = sp.csr_matrix(([1, 1], ([0, 0], [0, 1])), shape=(1, 40))
    plain = BernoulliMixture("views", random_state=0).fit(X)
    per_bit = BernoulliMixture("views", random_state=0, noise_per_bit=["all"]).fit(X)
    assert per_bit.channel_fp_.size > 1 and plain.channel_fp_.size == 1
    gap = [np.sort(m.log_likelihood(q)[0])[-1] - np.sort(m.log_likelihood(q)[0])[-2] for m in (plain, per_bit)]
    assert np.argmax(per_bit.log_likelihood(q)[0]) == 3
    assert gap[1] > gap[0] + 0.5, gap
    # Stored and restored, the groups give the same likelihoods.
    back = BernoulliMixture.from_arrays(per_bit.to_arrays())
    np.testing.assert_allclose(back.log_likelihood(q), per_bit.log_likelihood(q))
    # ... and keep the pattern list, so a refit of the restored model groups the bits alike
    # (an empty list included: no block per bit).
    assert back.noise_per_bit == ("all",)
    np.testing.assert_allclose(back.fit(X).channel_fp_, per_bit.channel_fp_)
    assert BernoulliMixture.from_arrays(plain.to_arrays()).noise_per_bit == tuple(plain.noise_per_bit)
    assert (
        BernoulliMixture.from_arrays(BernoulliMixture("views", noise_per_bit=[]).fit(X).to_arrays()).noise_per_bit == ()
    )
    with pytest.raises(ConfigError, match="noise_per_bit"):
        BernoulliMixture("views", noise_per_bit="laser/shape").fit(X)
