"""The Bernoulli mixture of Section IV: fitting by EM (eqs. 1-3) or variational Bayes.

This module owns the estimator ``BernoulliMixture`` and the block-wise E- and M-step
functions it is built from.  A view is a row of ``X`` (places × features, the transposed FIM
of Fig. 1(b)); a component j has a mixing weight α_j and a vector Θ_j of Bernoulli
probabilities, one per feature.

Beyond the paper (each flagged where it is implemented):

* **Detector noise channel** (open problem 1 of Section V).  Each observed bit is the true bit
  sent through a binary channel with a false-positive rate ``fp`` and a false-negative rate
  ``fn`` per sensor block: ``P(x=1 | θ) = fp + θ (1 − fp − fn)``.  The M-step treats the
  true bit as one more hidden variable (a nested EM step), so the bound still never decreases.
* **Sensor weighting** (open problem 2).  The per-feature log-likelihood of block b is
  multiplied by a weight w_b (a tempered likelihood, with the Beta prior tempered alike so
  the M-step of Θ is unchanged): ``none``, ``per-bit`` (w_b ∝ 1 / bits in b) or ``learnt``
  on the reference sequence by leave-one-out matching (L-BFGS over cached per-block place
  scores; the overall scale of w tempers the posterior, which calibrates the confidence).
* **Smoothing toward the mean view**: besides the Beta(a, b) prior, ``mean_prior_strength``
  s adds s pseudo-views drawn from the mean of all reference views, i.e. a per-feature prior
  Beta(a + s·μ_d, b + s·(1 − μ_d)).  With one component per view this keeps a component from
  claiming that a feature its view lacks can never be seen there.
* **Variational Bayes** (the paper fits by EM only): q(z) q(α) q(Θ) as in Bishop §10.2, with
  its own Beta prior ``vb_beta_prior`` (default Beta(0.01, 0.01): the posterior mean
  (T + 0.01)/(N_j + 0.02) is EM's MAP under Beta(1.01, 1.01) for the same counts).  A flat prior lets the ELBO merge
  all views into one component (a one-view component predicts a bit it has with 2/3 only),
  which leaves eq. 4 nothing to tell places apart by.
* **Sparse responsibilities**: responsibilities below ``resp_truncate`` are dropped in the
  M-step statistics (Neal & Hinton's sparse EM), so ``X.T @ Z`` becomes a sparse product.

Array layout: Θ is kept feature-major (N × M, float32) so the E-step's sparse product
``X @ D`` reads contiguous rows; ``theta_`` exposes the M × N view the paper uses.
"""
from __future__ import annotations

import logging
import math
import os
import time
import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp
from scipy.special import betaln, digamma, gammaln

from bmmplace.errors import ConfigError, DataError

log = logging.getLogger(__name__)

__all__ = ["BernoulliMixture", "ConvergenceWarning", "as_binary_csr", "estimate_noise",
           "e_step_block", "stats_block", "loglik_operands"]

# Θ is kept inside [THETA_EPS, 1 − THETA_EPS] whatever the prior, so log Θ stays finite.
THETA_EPS = 1e-6


class ConvergenceWarning(UserWarning):
    """The best start stopped at ``max_iter`` before the lower bound settled within ``tol``."""


# --------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------

def as_binary_csr(X, *, name: str = "X", n_features: int | None = None) -> sp.csr_matrix:
    """``X`` (views × features; scipy.sparse or dense 0/1) as a float32 CSR matrix of ones.

    Raises ``DataError`` for anything that is not a 2-D 0/1 matrix, or whose number of
    features differs from ``n_features``.
    """
    if sp.issparse(X):
        M = sp.csr_matrix(X)
        M.sum_duplicates()
        data = M.data
    else:
        arr = np.asarray(X)
        if arr.dtype == object:
            raise DataError(f"{name} holds Python objects, not numbers",
                            hint="pass a numeric 0/1 array or a scipy.sparse matrix")
        if arr.ndim != 2:
            raise DataError(f"{name} must be 2-D (views × features), got shape {arr.shape}",
                            hint="reshape to one row per view, e.g. X.reshape(1, -1) for one view")
        M = None
        data = arr.ravel()
    if data.size and not np.issubdtype(data.dtype, np.bool_):
        if not np.issubdtype(data.dtype, np.number):
            raise DataError(f"{name} has non-numeric dtype {data.dtype}",
                            hint="pass a 0/1 array of bool, uint8 or float")
        bad = ~((data == 0) | (data == 1))
        if bad.any():
            first = data[bad][0]
            raise DataError(f"{name} must be binary (0/1) but holds {int(bad.sum())} other value(s), "
                            f"e.g. {first!r}",
                            hint="binarise first (bmmplace binarise), or threshold with X > 0")
    if M is None:
        M = sp.csr_matrix(np.asarray(X) != 0, dtype=np.float32)
    else:
        M.data = (M.data != 0).astype(np.float32)
        M.eliminate_zeros()
        M = M.astype(np.float32)
    M.sort_indices()
    if n_features is not None and M.shape[1] != n_features:
        raise DataError(f"{name} has {M.shape[1]} features but the model was fitted on {n_features}",
                        hint="use views binarised against the same feature database as the reference")
    return M


def _check_fit_input(X: sp.csr_matrix) -> None:
    n = X.shape[0]
    if n == 0 or X.shape[1] == 0:
        raise DataError(f"no data to fit: {X.shape[0]} views × {X.shape[1]} features",
                        hint="check the FIM: the reference sequence has no views or no feature rows")
    empty = np.flatnonzero(np.diff(X.indptr) == 0)
    if empty.size == n:
        raise DataError("every reference view is all zeros: there is nothing to learn",
                        hint="check the binarisation thresholds or the feature database")
    if empty.size:
        warnings.warn(f"{empty.size} of {n} reference views have no bit set (first: view {empty[0]}); "
                      "they can only be matched by the absence of features", UserWarning, stacklevel=3)
    # Duplicate views are legal (a robot standing still) but worth knowing about.
    rows = [X.indices[X.indptr[i]:X.indptr[i + 1]].tobytes() for i in range(n)]
    n_dup = n - len(set(rows))
    if n_dup:
        log.info("%d of %d reference views duplicate an earlier view", n_dup, n)


def block_ids(blocks, n_features: int) -> tuple[np.ndarray, np.ndarray]:
    """(block labels in order of first appearance as a str array, block index per feature)."""
    if blocks is None:
        return np.array(["all"]), np.zeros(n_features, dtype=np.int32)
    arr = np.asarray(blocks).astype(str)
    if arr.ndim != 1 or arr.size != n_features:
        raise DataError(f"blocks must give one label per feature ({n_features}), got shape {arr.shape}",
                        hint="pass the FIM's per-row block label array, e.g. sensor/feature_type")
    labels, first, inv = np.unique(arr, return_index=True, return_inverse=True)
    order = np.argsort(first)
    remap = np.empty_like(order)
    remap[order] = np.arange(order.size)
    return labels[order], remap[inv].astype(np.int32)


# --------------------------------------------------------------------------------------------
# Noise channel (open problem 1)
# --------------------------------------------------------------------------------------------

def estimate_noise(X: sp.csr_matrix, ids: np.ndarray, n_blocks: int, *, false_positive: float,
                   fn_max: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Per-block (fp, fn) from consecutive reference views.

    A bit set in view k and seen again in view k+1 was detected twice; the share of set bits
    *not* seen again estimates the false-negative rate (an upper bound: the robot also moves).
    The false-positive rate is ``false_positive`` capped at a tenth of the block's density
    (consecutive views cannot tell a spurious bit from a new landmark).
    """
    n = X.shape[0]
    dens = np.bincount(ids, weights=np.asarray(X.sum(axis=0)).ravel(), minlength=n_blocks)
    width = np.bincount(ids, minlength=n_blocks).astype(float)
    dens = dens / np.maximum(width * n, 1)
    fp = np.minimum(false_positive, 0.1 * dens)
    fp = np.maximum(fp, 1e-6)
    if n < 2:
        return fp, np.full(n_blocks, 0.5)
    A, B = X[:-1], X[1:]
    seen = np.bincount(ids, weights=np.asarray(A.sum(axis=0)).ravel(), minlength=n_blocks)
    again = np.bincount(ids, weights=np.asarray(A.multiply(B).sum(axis=0)).ravel(), minlength=n_blocks)
    with np.errstate(invalid="ignore", divide="ignore"):
        fn = 1.0 - again / seen
    fn = np.where(seen > 0, fn, 0.5)
    return fp, np.clip(fn, 0.01, fn_max)


def loglik_operands(theta_t: np.ndarray, fp: np.ndarray, fn: np.ndarray, w: np.ndarray,
                    noisy: bool) -> tuple[np.ndarray, np.ndarray]:
    """(D, c) with log P(x | Θ_j) = (x @ D)_j + c_j, through the channel and block weights.

    ``theta_t`` is N × M; D = w·(log p − log(1 − p)) is N × M float32 and c_j = Σ_d w_d
    log(1 − p_dj) is float64 (summed in double: N can be 10⁵).
    """
    if noisy:
        p = theta_t * (1.0 - fp - fn)[:, None].astype(theta_t.dtype)
        p += fp[:, None].astype(theta_t.dtype)
    else:
        p = theta_t.copy()
    q = np.negative(p)
    np.log1p(q, out=q)                    # log(1 − p)
    np.log(p, out=p)                      # log p
    p -= q
    if np.all(w == 1.0):
        c = q.sum(axis=0, dtype=np.float64)
    else:
        p *= w.astype(theta_t.dtype)[:, None]
        c = w.astype(np.float64) @ q.astype(np.float64, copy=False)
    return p, c


# --------------------------------------------------------------------------------------------
# Block-wise E- and M-step statistics: a later engine can run these on chunks in parallel
# and add up the results.
# --------------------------------------------------------------------------------------------

# Elements of Θ per block of the fused pass: a handful of temporaries stay within L2.
_BLOCK_ELEMS = 131072


def e_step_block(Xc: sp.csr_matrix, D: np.ndarray, offset: np.ndarray,
                 want_resp: bool = True):
    """E-step of eq. 3 on a block of views.

    Returns ``(resp, log_norm)``: responsibilities Z (n_c × M, float32) and log Σ_j α_j P(x|Θ_j)
    per view (float64).  ``offset`` is c + log α (M,).  With ``want_resp=False`` returns
    ``(L, None)``, the log joint per component, instead.

    The views are gathered and normalised a few hundred rows at a time, so each row block
    of L is still in cache when it is exponentiated.
    """
    n_c, M = Xc.shape[0], D.shape[1]
    out = np.empty((n_c, M), dtype=np.result_type(D.dtype, np.float32))
    off = offset.astype(out.dtype)
    log_norm = None if not want_resp else np.empty(n_c)
    step = max(16, _BLOCK_ELEMS * 4 // max(M, 1))
    # exp of a double far below the row maximum takes a slow path (subnormal results);
    # clipping there changes nothing (e^-700 is far below any responsibility kept).
    lo = -700.0 if out.dtype == np.float64 else -103.0
    for s in range(0, n_c, step):
        e = min(s + step, n_c)
        L = out[s:e]
        L[...] = Xc[s:e] @ D                          # sparse gather: the cost of an iteration
        L += off
        if not want_resp:
            continue
        mx = L.max(axis=1, keepdims=True)
        L -= mx
        np.maximum(L, lo, out=L)
        np.exp(L, out=L)
        sm = L.sum(axis=1, keepdims=True, dtype=np.float64)
        L *= (1.0 / sm).astype(L.dtype)
        log_norm[s:e] = (np.log(sm) + mx).ravel()
    if not want_resp:
        return out, None
    return out, log_norm


def stats_block(XTc: sp.csr_matrix, resp: np.ndarray, truncate: float):
    """M-step sufficient statistics of a block: (N_j = Σ_k z_kj, S = Σ_k x_k z_kjᵀ as N × M).

    ``XTc`` is the block's transpose as CSR.  When ``truncate`` > 0 and few responsibilities
    exceed it, the product is sparse × sparse and S a sparse matrix.
    """
    Nk = resp.sum(axis=0, dtype=np.float64)
    if truncate > 0:
        keep = resp > truncate
        if keep.mean() < 0.05:
            r, cidx = np.nonzero(keep)
            Zs = sp.csr_matrix((resp[r, cidx], (r, cidx)), shape=resp.shape)
            return Nk, (XTc @ Zs).tocsr()
    return Nk, XTc @ resp


def _add_stats(parts, shape):
    Nk = sum(p[0] for p in parts)
    dense = [p[1] for p in parts if not sp.issparse(p[1])]
    sparse = [p[1] for p in parts if sp.issparse(p[1])]
    if dense:
        S = dense[0]
        for d in dense[1:]:
            S += d
        for s in sparse:
            S += s.toarray()
        return Nk, S
    S = sparse[0]
    for s in sparse[1:]:
        S = S + s
    return Nk, S


class _EMBuffers:
    """Θ (two buffers, the previous and the next) and D, allocated once per EM start."""

    def __init__(self, N, M, dt):
        self.theta = [np.empty((N, M), dt), np.empty((N, M), dt)]
        self.D = np.empty((N, M), dt)

    def next_theta(self, prev):
        return self.theta[1] if prev is self.theta[0] else self.theta[0]


def _em_rows(lo, hi, S, th_prev, th_out, D_out, co):
    """Rows lo:hi of the fused EM pass (see ``BernoulliMixture._em_fused_step``).

    Writes the new Θ rows into ``th_out`` and their D rows into ``D_out``; returns this
    range's share of c_j = Σ_d w_d log(1 − p_dj) (float64, M) and of the log prior.
    """
    M = th_out.shape[1]
    step = max(1, _BLOCK_ELEMS // max(M, 1))
    c = np.zeros(M)
    extra = 0.0
    noisy, sparse_S = co["noisy"], sp.issparse(S)
    Nk, invden = co["Nk"][None, :], co["invden"][None, :]
    for r in range(lo, hi, step):
        e = min(r + step, hi)
        Sb = S[r:e].toarray() if sparse_S else S[r:e]
        th = th_out[r:e]
        if noisy and th_prev is not None:
            # Channel step (open problem 1): T = r0·N_j + (r1 − r0)·S, see _expected_true.
            old = th_prev[r:e]
            fpb, fnb = co["fp"][r:e, None], co["fn"][r:e, None]
            p1 = old * co["keep"][r:e, None]
            p1 += fpb
            r1 = old * co["one_m_fn"][r:e, None]
            r1 /= p1
            np.subtract(1, p1, out=p1)
            r0 = np.multiply(old, fnb, out=th)
            r0 /= p1
            r1 -= r0
            r1 *= Sb
            r0 *= Nk
            r0 += r1
        else:
            th[...] = Sb
        th += co["am1"][r:e, None]
        th *= invden
        np.clip(th, THETA_EPS, 1 - THETA_EPS, out=th)
        # Operands of the next E-step (loglik_operands) and the MAP objective's log prior.
        if noisy:
            p = th * co["keep"][r:e, None]
            p += co["fp"][r:e, None]
        else:
            p = th.copy()
        q = np.negative(p)
        np.log1p(q, out=q)
        Db = D_out[r:e]
        np.log(p, out=Db)
        Db -= q
        if co["unit_w"]:
            c += q.sum(axis=0, dtype=np.float64)
        else:
            Db *= co["w"][r:e, None]
            c += co["w64"][r:e] @ q.astype(np.float64)
        if co["sym"]:
            t = np.subtract(1, th, out=p)
            t *= th
            np.log(t, out=t)
            extra += float(t.sum(axis=1, dtype=np.float64) @ co["pa"][r:e])
        else:
            lt = np.log(th, out=p)
            extra += float(lt.sum(axis=1, dtype=np.float64) @ co["pa"][r:e])
            np.negative(th, out=lt)
            np.log1p(lt, out=lt)
            extra += float(lt.sum(axis=1, dtype=np.float64) @ co["pb"][r:e])
    return c, extra


class _Chunks:
    """A view matrix cut into row blocks (with each block's transpose) for threaded steps."""

    def __init__(self, X: sp.csr_matrix, n_threads: int, with_transpose: bool):
        n = X.shape[0]
        k = max(1, min(n_threads, n))
        edges = np.concatenate([[0], np.cumsum([len(a) for a in np.array_split(np.arange(n), k)])])  # as np.array_split
        self.blocks = [X[a:b] for a, b in zip(edges[:-1], edges[1:])]
        self.T = [b.T.tocsr() for b in self.blocks] if with_transpose else None
        self.n_threads = k
        self.pool = ThreadPoolExecutor(k) if k > 1 else None

    def map(self, fn, *iters):
        if self.pool is None:
            return [fn(*a) for a in zip(*iters)]
        return list(self.pool.map(fn, *iters))

    def close(self):
        if self.pool is not None:
            self.pool.shutdown()


# --------------------------------------------------------------------------------------------
# The estimator
# --------------------------------------------------------------------------------------------

_NOISE = ("estimated", "fixed", "none")
_WEIGHTING = ("none", "per-bit", "learnt")
_INIT = ("auto", "views", "kmeans++", "random")


class BernoulliMixture:
    """Bernoulli mixture model of a FIM, fitted by EM (MAP, eqs. 1-3) or variational Bayes.

    Parameters
    ----------
    n_components : int, "views" or "bic"
        M.  ``"views"`` (default) gives one component per reference view: eq. 4 then keeps
        one likelihood per place, which is what place recognition needs; a BIC choice merges
        places whose bits look alike and cannot tell them apart except through Z.
        ``"bic"`` fits every M on a doubling grid in ``bic_range`` and keeps the lowest BIC.
    method : "em" or "vb"
    beta_prior : (a, b) of the Beta prior on each θ for EM (MAP smoothing).
    vb_beta_prior : (a, b) of the Beta prior on each θ for VB.  A sparse prior (a, b ≪ 1):
        under a near-uniform one a component fitted to one view predicts its bits with
        probability (1 + a)/(1 + a + b) ≈ 2/3, and the ELBO prefers to merge all views into
        one component (on the intel log: M = 455 → 1, every place alike).  Beta(a − 1, b − 1)
        of EM's prior gives posterior means equal to EM's MAP estimates.
    mean_prior_strength : s ≥ 0, pseudo-views drawn from the mean view (see module docs).
    noise : "estimated" (fn per block from consecutive reference views), "fixed", or "none".
    false_positive, false_negative : channel rates for ``fixed`` (scalars or {block: rate});
        ``false_positive`` also bounds the estimate for ``estimated``.
    weighting : "none", "per-bit" or "learnt" (sensor weighting of the log-likelihood).
    weight_concentration : VB Dirichlet prior on α (default 1/M; small values prune).
    prune_threshold : VB drops components with fewer expected views than this.
    resp_truncate : responsibilities below this are dropped from the M-step statistics.
    threads : worker threads for the sparse products (0 = all cores).
    precision : "auto" (float64 while N·M ≤ 4·10⁶, else float32), "float32" or "float64".
    """

    def __init__(self, n_components="views", *, method="em", max_iter=100, tol=1e-4, n_init=1,
                 init="auto", beta_prior=(1.01, 1.01), vb_beta_prior=(0.01, 0.01), mean_prior_strength=0.0,
                 random_state=None,
                 noise="estimated", false_positive=0.001, false_negative=0.8,
                 weighting="none", bic_range=(2, 64), weight_concentration=None,
                 prune_threshold=0.01, resp_truncate=1e-7, learn_window=2, learn_max_views=400,
                 threads=0, precision="auto", verbose=False):
        self.n_components = n_components
        self.method = method
        self.max_iter = max_iter
        self.tol = tol
        self.n_init = n_init
        self.init = init
        self.beta_prior = tuple(beta_prior)
        self.vb_beta_prior = tuple(vb_beta_prior)
        self.mean_prior_strength = mean_prior_strength
        self.random_state = random_state
        self.noise = noise
        self.false_positive = false_positive
        self.false_negative = false_negative
        self.weighting = weighting
        self.bic_range = tuple(bic_range)
        self.weight_concentration = weight_concentration
        self.prune_threshold = prune_threshold
        self.resp_truncate = resp_truncate
        self.learn_window = learn_window
        self.learn_max_views = learn_max_views
        self.threads = threads
        self.precision = precision
        self.verbose = verbose
        self._ops = None

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_config(cls, model_cfg: dict, *, seed: int) -> "BernoulliMixture":
        """An unfitted model from the ``model`` section of the configuration."""
        c = dict(model_cfg)
        known = {"method", "n_components", "bic_range", "max_iter", "tol", "n_init", "init",
                 "beta_prior", "vb_beta_prior", "mean_prior_strength", "noise", "false_positive", "false_negative",
                 "weighting", "weight_concentration", "prune_threshold", "resp_truncate",
                 "learn_window", "learn_max_views", "threads", "precision"}
        unknown = sorted(set(c) - known)
        if unknown:
            raise ConfigError(f"unknown key(s) in the model section: {', '.join(unknown)}",
                              hint=f"known keys: {', '.join(sorted(known))}")
        for key in ("beta_prior", "vb_beta_prior"):
            if key in c:
                c[key] = tuple(c[key])
        if "bic_range" in c:
            c["bic_range"] = tuple(c["bic_range"])
        n_comp = c.pop("n_components", "views")
        return cls(n_comp, random_state=seed, **c)

    def _check_params(self, n_views: int) -> int | str:
        if self.method not in ("em", "vb"):
            raise ConfigError(f"model.method must be em or vb, not {self.method!r}", hint="--set model.method=em")
        for key, val, allowed in (("noise", self.noise, _NOISE), ("weighting", self.weighting, _WEIGHTING),
                                  ("init", self.init, _INIT)):
            if val not in allowed:
                raise ConfigError(f"model.{key} must be one of {', '.join(allowed)}, not {val!r}",
                                  hint=f"--set model.{key}={allowed[0]}")
        a, b = self.beta_prior
        if not (a > 0 and b > 0):
            raise ConfigError(f"model.beta_prior must be two positive numbers, not {self.beta_prior!r}",
                              hint="--set 'model.beta_prior=[1.01, 1.01]'")
        va, vb = self.vb_beta_prior
        if self.method == "vb" and not (va > 0 and vb > 0):
            raise ConfigError(f"model.vb_beta_prior must be two positive numbers, not {self.vb_beta_prior!r}",
                              hint="--set 'model.vb_beta_prior=[0.01, 0.01]'")
        if self.method == "em" and (a < 1 or b < 1):
            raise ConfigError("model.beta_prior below 1 has no MAP estimate for EM",
                              hint="use a, b >= 1 with method em, or method vb")
        if self.mean_prior_strength < 0:
            raise ConfigError("model.mean_prior_strength must be >= 0", hint="--set model.mean_prior_strength=0")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ConfigError(f"model.max_iter must be a positive integer, not {self.max_iter!r}",
                              hint="--set model.max_iter=100")
        if not (isinstance(self.n_init, int) and self.n_init >= 1):
            raise ConfigError(f"model.n_init must be a positive integer, not {self.n_init!r}",
                              hint="--set model.n_init=1")
        m = self.n_components
        if m == "views":
            return n_views
        if m == "bic":
            lo, hi = self.bic_range
            if not (1 <= lo <= hi):
                raise ConfigError(f"model.bic_range must be [low, high] with 1 <= low <= high, not {self.bic_range}",
                                  hint="--set 'model.bic_range=[2, 64]'")
            return "bic"
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
            raise ConfigError(f"model.n_components must be a positive integer, views or bic, not {m!r}",
                              hint="--set model.n_components=views")
        if m > n_views:
            raise ConfigError(f"model.n_components = {m} exceeds the {n_views} reference views",
                              hint="use at most one component per view (--set model.n_components=views)")
        return int(m)

    # ---------------------------------------------------------------- fitting
    def fit(self, X, blocks=None, *, initial_resp=None):
        """Fit on ``X`` (reference views × features, in sequence order); returns self.

        ``blocks``: one block label per feature column (e.g. ``laser/lines``), or None.
        ``initial_resp``: an explicit starting Z (views × M), overriding ``init``.
        """
        X = as_binary_csr(X)
        _check_fit_input(X)
        n, N = X.shape
        M = self._check_params(n)
        self.n_features_in_ = N
        self.block_labels_, self.block_of_feature_ = block_ids(blocks, N)
        nb = self.block_labels_.size
        self.n_views_ = n
        self.feature_mean_ = np.asarray(X.mean(axis=0)).ravel()
        self.per_view_ = self.n_components == "views"
        self._set_noise(X)
        self._set_weights_fixed()
        rng = np.random.default_rng(self.random_state)
        self._dt = self._choose_dtype(N, n if M in ("bic",) else M)
        nthreads = self.threads or os.cpu_count() or 1
        chunks = _Chunks(X.astype(self._dt), nthreads, with_transpose=True)
        try:
            if M == "bic":
                M = self._bic_search(X, chunks, rng)
            best = None
            starts = 1 if (initial_resp is not None or self._init_kind(M, n) == "views") else self.n_init
            for s in range(starts):
                res = self._fit_one(X, chunks, M, rng, initial_resp)
                log.info("start %d: lower bound %.6f after %d iterations", s, res["lb"], res["n_iter"])
                if best is None or res["lb"] > best["lb"]:
                    best = res
            self._apply(best)
            if not self.converged_:
                warnings.warn(f"the best of {starts} start(s) did not converge in {self.max_iter} iterations "
                              f"(last change of the lower bound "
                              f"{abs(np.diff(self.lower_bounds_[-2:])).max() if len(self.lower_bounds_) > 1 else float('nan'):.3g}"
                              f" > tol {self.tol}); raise model.max_iter or model.tol",
                              ConvergenceWarning, stacklevel=2)
            if self.method == "vb":
                self._prune()
            if self.weighting == "learnt":
                self._learn_weights(X)
            self._calibrate_new_place(X)
        finally:
            chunks.close()
        return self

    def _choose_dtype(self, N, M):
        if self.precision == "float32":
            return np.dtype(np.float32)
        if self.precision == "float64":
            return np.dtype(np.float64)
        if self.precision != "auto":
            raise ConfigError(f"model.precision must be auto, float32 or float64, not {self.precision!r}",
                              hint="--set model.precision=auto")
        # Double precision while Θ is small (the bound then rises to the last digit);
        # single precision halves the memory traffic of the sparse products on large FIMs.
        return np.dtype(np.float64 if N * M <= 4_000_000 else np.float32)

    def _init_kind(self, M, n):
        if self.init == "auto":
            return "views" if M == n else "kmeans++"
        if self.init == "views" and M != n:
            raise ConfigError(f"model.init views needs one component per view (M = {n}), got M = {M}",
                              hint="--set model.n_components=views or --set model.init=kmeans++")
        return self.init

    def _set_noise(self, X):
        nb = self.block_labels_.size
        ids = self.block_of_feature_
        if self.noise == "none":
            fp = np.zeros(nb)
            fn = np.zeros(nb)
        elif self.noise == "fixed":
            fp = self._per_block(self.false_positive, "false_positive")
            fn = self._per_block(self.false_negative, "false_negative")
        else:
            fp0 = self._per_block(self.false_positive, "false_positive")
            fp, fn = estimate_noise(X, ids, nb, false_positive=1.0)
            fp = np.minimum(fp, fp0)
        if np.any(fp < 0) or np.any(fn < 0) or np.any(fp + fn >= 1):
            raise ConfigError(f"noise rates must be >= 0 with false_positive + false_negative < 1 "
                              f"(got fp={fp.tolist()}, fn={fn.tolist()})",
                              hint="--set model.false_negative=0.8 --set model.false_positive=0.001")
        self.block_fp_ = np.asarray(fp, float)
        self.block_fn_ = np.asarray(fn, float)
        log.info("noise channel per block: %s", ", ".join(
            f"{l}: fp={a:.4g} fn={b:.3g}" for l, a, b in zip(self.block_labels_, fp, fn)))

    def _per_block(self, value, key):
        nb = self.block_labels_.size
        if isinstance(value, dict):
            missing = [l for l in self.block_labels_ if l not in value]
            if missing:
                raise ConfigError(f"model.{key} gives no rate for block(s) {', '.join(missing)}",
                                  hint=f"give a number, or a rate for every block: {list(self.block_labels_)}")
            return np.array([float(value[l]) for l in self.block_labels_])
        try:
            return np.full(nb, float(value))
        except (TypeError, ValueError) as err:
            raise ConfigError(f"model.{key} must be a number, not {value!r}",
                              hint=f"--set model.{key}=0.001") from err

    def _set_weights_fixed(self):
        nb = self.block_labels_.size
        if self.weighting == "per-bit":
            width = np.bincount(self.block_of_feature_, minlength=nb).astype(float)
            # Each block gets the same total weight; Σ_d w_d = N as without weighting.
            self.block_weights_ = self.n_features_in_ / (nb * width)
        else:
            self.block_weights_ = np.ones(nb)

    @property
    def _noisy(self):
        return bool(np.any(self.block_fp_ > 0) or np.any(self.block_fn_ > 0))

    def _feature(self, per_block):
        return np.asarray(per_block, float)[self.block_of_feature_]

    def _prior_ab(self):
        """Per-feature Beta prior (a_d, b_d) of the fitting method, mean smoothing included."""
        a, b = self.vb_beta_prior if self.method == "vb" else self.beta_prior
        s = self.mean_prior_strength
        mu = self.feature_mean_
        return a + s * mu, b + s * (1.0 - mu)

    # ---- initialisation
    def _initial_resp(self, X, M, rng, kind):
        n = X.shape[0]
        if kind == "views":
            return np.eye(n, dtype=self._dt)
        if kind == "random":
            R = rng.random((n, M)).astype(self._dt)
            return R / R.sum(axis=1, keepdims=True)
        # k-means++ seeding on Hamming distance, then a hard assignment to the nearest seed.
        nnz = np.diff(X.indptr).astype(np.float64)
        first = int(rng.integers(n))
        seeds = [first]
        d = nnz + nnz[first] - 2.0 * (X @ X[first].T).toarray().ravel()
        best = d.copy()
        assign = np.zeros(n, dtype=np.int64)
        for j in range(1, M):
            tot = best.sum()
            if tot <= 0:
                cand = np.setdiff1d(np.arange(n), seeds)
                nxt = int(rng.choice(cand))
            else:
                nxt = int(rng.choice(n, p=best / tot))
            seeds.append(nxt)
            d = nnz + nnz[nxt] - 2.0 * (X @ X[nxt].T).toarray().ravel()
            closer = d < best
            best[closer] = d[closer]
            assign[closer] = j
        R = np.zeros((n, M), dtype=self._dt)
        R[np.arange(n), assign] = 1.0
        # A seed is always its own nearest seed.
        R[seeds] = 0.0
        R[seeds, np.arange(M)] = 1.0
        return R

    # ---- one start
    def _fit_one(self, X, chunks, M, rng, initial_resp):
        n, N = X.shape
        if initial_resp is not None:
            R = np.asarray(initial_resp, dtype=self._dt)
            if R.shape != (n, M):
                raise ConfigError(f"initial_resp has shape {R.shape}, expected {(n, M)}",
                                  hint="give one row per view and one column per component")
        else:
            R = self._initial_resp(X, M, rng, self._init_kind(M, n))
        Rs = np.array_split(R, chunks.n_threads) if chunks.n_threads > 1 else [R]
        stats = _add_stats(chunks.map(lambda T, r: stats_block(T, r, self.resp_truncate), chunks.T, Rs), (N, M))
        params = None
        lbs = []
        times = []
        converged = False
        it = 0
        bufs = _EMBuffers(N, M, self._dt) if self.method == "em" else None
        for it in range(1, self.max_iter + 1):
            t0 = time.perf_counter()
            if bufs is not None:
                params, ops = self._em_fused_step(stats, params, bufs, chunks)
            else:
                params, ops = self._m_step(stats, params, n), None
            lb, stats = self._e_stats(chunks, params, n, ops)
            times.append(time.perf_counter() - t0)
            lbs.append(lb)
            if self.verbose:
                log.info("iteration %d: lower bound %.8f", it, lb)
            if len(lbs) > 1 and abs(lbs[-1] - lbs[-2]) < self.tol:
                converged = True
                break
        return {"params": params, "lb": lbs[-1], "lbs": lbs, "n_iter": it, "converged": converged,
                "times": times}

    def _e_stats(self, chunks, params, n, ops=None):
        D, offset, extra = self._operands(params) if ops is None else ops
        def job(Xc, XTc):
            R, ln = e_step_block(Xc, D, offset)
            return ln.sum(), stats_block(XTc, R, self.resp_truncate)
        out = chunks.map(job, chunks.blocks, chunks.T)
        ll = float(sum(o[0] for o in out))
        stats = _add_stats([o[1] for o in out], D.shape)
        return (ll + extra) / n, stats

    def _operands(self, params):
        """(D, c + log α, objective terms not in the data likelihood) for the E-step."""
        w = self._feature(self.block_weights_)
        fp, fn = self._feature(self.block_fp_), self._feature(self.block_fn_)
        a, b = self._prior_ab()
        if self.method == "em":
            th = params["theta_t"]
            D, c = loglik_operands(th, fp, fn, w, self._noisy)
            # MAP objective: log prior of Θ (tempered by w like the likelihood) and of α.
            if np.array_equal(a, b):
                # One logarithm: (a−1)·[log θ + log(1−θ)] = (a−1)·log(θ(1−θ)).
                t = np.subtract(1, th)
                t *= th
                np.log(t, out=t)
                extra = float(t.sum(axis=1, dtype=np.float64) @ ((a - 1) * w))
            else:
                lt = np.log(th)
                extra = float(lt.sum(axis=1, dtype=np.float64) @ ((a - 1) * w))
                np.negative(th, out=lt)
                np.log1p(lt, out=lt)
                extra += float(lt.sum(axis=1, dtype=np.float64) @ ((b - 1) * w))
            return D, c + params["log_weights"], extra
        # VB: expectations under q(Θ) = Beta(A, B), q(α) = Dirichlet(γ).
        A, B = params["A"], params["B"]
        dab = digamma(A + B)
        elt = (digamma(A) - dab).astype(self._dt)
        el1 = (digamma(B) - dab).astype(self._dt)
        if self._noisy:
            g1, g0 = np.exp(elt), np.exp(el1)
            fpf, fnf = fp[:, None].astype(self._dt), fn[:, None].astype(self._dt)
            l_one = np.log(g1 * (1 - fnf) + g0 * fpf)
            l_zero = np.log(g1 * fnf + g0 * (1 - fpf))
        else:
            l_one, l_zero = elt, el1
        wf = w[:, None].astype(self._dt)
        D = ((l_one - l_zero) * wf).astype(self._dt)
        c = (l_zero * wf).sum(axis=0, dtype=np.float64)
        gam = params["gamma"]
        elog_pi = digamma(gam) - digamma(gam.sum())
        a0 = self._alpha0(gam.size)
        kl_pi = (gammaln(gam.sum()) - gammaln(gam).sum() - gammaln(a0 * gam.size) + gam.size * gammaln(a0)
                 + ((gam - a0) * elog_pi).sum())
        aa, bb = a[:, None], b[:, None]
        kl_th = (betaln(aa, bb) - betaln(A, B) + (A - aa) * elt + (B - bb) * el1)
        kl_th = float((kl_th * w[:, None]).sum())
        return D, c + elog_pi, -(kl_pi + kl_th)

    def _em_fused_step(self, stats, params, bufs, chunks):
        """EM's M-step and the next E-step's operands in one cache-blocked pass over Θ.

        The same arithmetic as ``_m_step`` followed by ``_operands`` (channel step, MAP with
        the Beta prior, D, c and the log prior), done row block by row block so the
        temporaries stay in cache, the results land in preallocated buffers (no fresh
        N × M arrays, hence no page faults), and the row ranges run on the thread pool.
        Returns (params, (D, c + log α, log prior)).
        """
        Nk, S = stats
        N, M = bufs.D.shape
        dt = self._dt
        th_prev = None if params is None else params["theta_t"]
        th_out = bufs.next_theta(th_prev)
        a, b = self._prior_ab()
        a0, b0 = self.beta_prior
        den = np.maximum(Nk + a0 + b0 + self.mean_prior_strength - 2, 1e-12)
        w = self._feature(self.block_weights_)
        fp, fn = self._feature(self.block_fp_), self._feature(self.block_fn_)
        co = {
            "noisy": self._noisy, "unit_w": bool(np.all(w == 1.0)), "sym": bool(np.array_equal(a, b)),
            "fp": fp.astype(dt), "fn": fn.astype(dt), "keep": (1.0 - fp - fn).astype(dt),
            "one_m_fn": (1.0 - fn).astype(dt), "am1": (a - 1).astype(dt), "w": w.astype(dt), "w64": w,
            "pa": (a - 1) * w, "pb": (b - 1) * w, "Nk": Nk.astype(dt), "invden": (1.0 / den).astype(dt),
        }
        if sp.issparse(S):
            S = S.tocsr()
        edges = np.linspace(0, N, chunks.n_threads + 1).astype(np.int64)
        parts = chunks.map(lambda lo, hi: _em_rows(lo, hi, S, th_prev, th_out, bufs.D, co),
                           edges[:-1], edges[1:])
        c = sum(p[0] for p in parts)
        extra = float(sum(p[1] for p in parts))
        wk = Nk + 10 * np.finfo(float).eps
        log_weights = np.log(wk / wk.sum())
        params = {"theta_t": th_out, "log_weights": log_weights, "Nk": Nk}
        return params, (bufs.D, c + log_weights, extra)

    def _alpha0(self, M):
        return self.weight_concentration if self.weight_concentration is not None else 1.0 / M

    def _expected_true(self, Nk, S, params):
        """Expected true-bit counts T (N × M) behind the observed counts S.

        The channel's nested E-step (open problem 1): an observed 1 was a true 1 with
        probability r1 = θ(1−fn)/p, an observed 0 with r0 = θ·fn/(1−p), so
        T = r0·N_j + (r1 − r0)·S.  Without noise, or before the first Θ exists, T = S.
        """
        if not (self._noisy and params is not None):
            return S.toarray() if sp.issparse(S) else S.copy()
        fp, fn = self._feature(self.block_fp_), self._feature(self.block_fn_)
        fpf, fnf = fp[:, None].astype(self._dt), fn[:, None].astype(self._dt)
        if self.method == "em":
            th = params["theta_t"]
            p1 = th * (1 - fpf - fnf)
            p1 += fpf                                 # P(x=1 | θ)
            r1 = th * (1 - fnf)
            r1 /= p1                                  # P(t=1 | x=1)
            np.subtract(1, p1, out=p1)
            r0 = th * fnf
            r0 /= p1                                  # P(t=1 | x=0)
            del p1
        else:
            A, B = params["A"], params["B"]
            dab = digamma(A + B)
            g1 = np.exp(digamma(A) - dab).astype(self._dt)
            g0 = np.exp(digamma(B) - dab).astype(self._dt)
            r1 = g1 * (1 - fnf) / (g1 * (1 - fnf) + g0 * fpf)
            r0 = g1 * fnf / (g1 * fnf + g0 * (1 - fpf))
        r1 -= r0
        T = r0
        T *= Nk.astype(T.dtype)[None, :]
        if sp.issparse(S) and S.nnz < 0.01 * S.shape[0] * S.shape[1]:
            S = S.tocoo()
            T[S.row, S.col] += S.data * r1[S.row, S.col]
        else:
            # Scattering many entries costs more than two dense passes.
            r1 *= S.toarray() if sp.issparse(S) else S
            T += r1
        return T

    def _theta_from_T(self, T, Nk):
        """MAP of Θ (eq. 3's M-step with the Beta prior); T is overwritten."""
        a, b = self._prior_ab()
        T += (a - 1).astype(T.dtype)[:, None]
        # a_d + b_d = a + b + s is the same for every feature: the denominator is per component.
        a0, b0 = self.beta_prior
        den = np.maximum(Nk + a0 + b0 + self.mean_prior_strength - 2, 1e-12)
        T *= (1.0 / den).astype(T.dtype)[None, :]
        np.clip(T, THETA_EPS, 1 - THETA_EPS, out=T)
        w = Nk + 10 * np.finfo(float).eps
        return {"theta_t": T, "log_weights": np.log(w / w.sum()), "Nk": Nk}

    def _m_step(self, stats, params, n):
        """M-step (EM: MAP of eq. 3 with the Beta prior; VB: the q(Θ), q(α) updates)."""
        Nk, S = stats
        T = self._expected_true(Nk, S, params)
        if self.method == "em":
            return self._theta_from_T(T, Nk)
        a, b = self._prior_ab()
        a0 = self._alpha0(Nk.size)
        A = T.astype(np.float64) + a[:, None]
        B = (Nk[None, :] - T).astype(np.float64)
        np.maximum(B, 0, out=B)
        B += b[:, None]
        return {"A": A, "B": B, "gamma": a0 + Nk, "Nk": Nk}

    def _apply(self, res):
        p = res["params"]
        self.lower_bound_ = float(res["lb"])
        self.lower_bounds_ = np.asarray(res["lbs"], float)
        self.n_iter_ = int(res["n_iter"])
        self.iter_times_ = np.asarray(res["times"], float)     # seconds per M-step + E-step
        self.converged_ = bool(res["converged"])
        self.counts_ = np.asarray(p["Nk"], float)
        if self.method == "em":
            self._theta_t = np.ascontiguousarray(p["theta_t"], dtype=self._dt)
            self.weights_ = np.exp(p["log_weights"])
        else:
            # Predictions use the posterior means: for one new view this is the exact
            # predictive under q (the features are independent under q(Θ_j), and the channel
            # is linear in θ), P(x_d = 1 | j) = fp + E[θ_jd]·(1 − fp − fn); likewise E[α_j].
            # The fit's q(z) uses exp E[log θ] instead (Bishop §10.2), as the ELBO requires.
            self._theta_t = np.clip(p["A"] / (p["A"] + p["B"]), THETA_EPS, 1 - THETA_EPS).astype(self._dt)
            self.weights_ = p["gamma"] / p["gamma"].sum()
            self._vb_params = p
        self._ops = None

    def _prune(self):
        keep = self.counts_ >= self.prune_threshold
        if keep.all():
            return
        if not keep.any():
            keep[np.argmax(self.counts_)] = True
        log.info("variational Bayes pruned %d of %d components", int((~keep).sum()), keep.size)
        self._theta_t = np.ascontiguousarray(self._theta_t[:, keep])
        self.weights_ = self.weights_[keep] / self.weights_[keep].sum()
        self.counts_ = self.counts_[keep]
        self.per_view_ = False
        self._ops = None

    def _bic_search(self, X, chunks, rng):
        n, N = X.shape
        lo, hi = self.bic_range
        hi = min(hi, n)
        lo = min(lo, hi)
        grid = sorted({int(round(m)) for m in np.geomspace(lo, hi, max(2, int(np.log2(hi / lo)) + 2))})
        vals = []
        method = self.method
        self.method = "em"
        try:
            for m in grid:
                res = self._fit_one(X, chunks, m, rng, None)
                ll = res["lb"] * n     # the MAP bound ≈ log-likelihood for a weak prior
                vals.append(-2 * ll + (m * N + m - 1) * math.log(n))
                log.info("BIC M=%d: %.1f", m, vals[-1])
        finally:
            self.method = method
        self.bic_candidates_ = np.asarray(grid)
        self.bic_values_ = np.asarray(vals)
        return int(grid[int(np.argmin(vals))])

    # ---------------------------------------------------------------- learnt weights
    def _learn_weights(self, X):
        """Block weights that best match each reference view to its sequence neighbours.

        Leave-one-out on the reference sequence: view k is matched (eq. 4, uniform prior)
        against all places but itself, and the weights maximise the mean log posterior mass
        on places within ``learn_window`` of k.  The place scores are linear in the weights,
        P = Σ_b w_b P_b + const, so each block's (views × places) score matrix P_b is computed
        once; the objective and its exact gradient are then a few passes over them, and
        L-BFGS on log w (bounded to [2^-6, 2^4]) takes a fraction of a second.
        """
        from scipy.optimize import minimize

        from bmmplace.model.posterior import _sparse_z, place_log_scores
        nb = self.block_labels_.size
        n = X.shape[0]
        if n < 3:
            log.warning("learnt weighting needs at least 3 reference views; keeping equal weights")
            return
        t0 = time.perf_counter()
        rng = np.random.default_rng(self.random_state)
        idx = np.arange(n) if n <= self.learn_max_views else np.sort(rng.choice(n, self.learn_max_views, replace=False))
        self.block_weights_ = np.ones(nb)
        self._ops = None
        Zs = _sparse_z(self.predict_proba(X), 1e-10)
        one = bool(np.all(np.diff(Zs.indptr) == 1))
        logw = np.log(self.weights_)
        Lb = []
        for b in range(nb):
            w = np.zeros(nb)
            w[b] = 1.0
            Lb.append(self._log_lik_with(X[idx], w))
        if one:
            # One component per place: eq. 4's place score is that component's (α, z folded in).
            cols = Zs.indices
            const = logw[cols] + np.log(Zs.data)
            Pb = [L[:, cols] for L in Lb]
        win = max(1, int(self.learn_window))
        dist = np.abs(idx[:, None] - np.arange(n)[None, :])
        target = (dist > 0) & (dist <= win)
        other = dist > 0

        def scores(wv):
            if one:
                P = const + sum(wb * L for wb, L in zip(wv, Pb))
            else:
                P = place_log_scores(sum(wb * L for wb, L in zip(wv, Lb)) + logw, Zs)
            return P

        def objective(u):
            wv = np.exp(u)
            P = scores(wv)
            P[~other] = -np.inf
            l_all = _lse(P, axis=1)
            A = np.exp(P - l_all[:, None])
            Pt = np.where(target, P, -np.inf)
            l_t = _lse(Pt, axis=1)
            T = np.exp(Pt - l_t[:, None])
            val = float(np.mean(l_t - l_all))
            if one:
                g = np.array([np.mean(np.sum((T - A) * L, axis=1)) for L in Pb])
            else:
                # Non-hard Z: the gradient through eq. 4's sum is left to finite differences.
                return -val
            return -val, -g * wv

        bounds = [(np.log(2.0 ** -6), np.log(2.0 ** 4))] * nb
        u0 = np.zeros(nb)
        base = -objective(u0)[0] if one else -objective(u0)
        with np.errstate(under="ignore", invalid="ignore"):
            res = minimize(objective, u0, jac=one, method="L-BFGS-B", bounds=bounds,
                           options={"maxiter": 100})
        wv = np.exp(res.x)
        best = float(-res.fun)
        if not np.isfinite(best) or best < base:
            wv, best = np.ones(nb), base
        self.block_weights_ = wv
        self.learnt_objective_ = best
        self.learnt_objective_equal_ = base
        self._ops = None
        log.info("learnt block weights in %.2f s: %s (objective %.4f, equal weights %.4f)",
                 time.perf_counter() - t0, ", ".join(f"{l}={w:.3g}" for l, w in zip(self.block_labels_, wv)),
                 best, base)

    def _calibrate_new_place(self, X):
        """Scale and offset of p_new's log-likelihood ratio, fitted on the reference sequence.

        The new-place hypothesis (``posterior.background_log_likelihood``) beats or loses to
        the reference places by hundreds of nats, so a plain Bayes ratio saturates at 0 or 1
        (departure: the paper has no p_new).  Leave-one-out on the reference: view k against
        all places but itself stands for a seen place; against the places more than
        ``10 × learn_window`` views away, for a new one.  A logistic fit of the label on the
        log-ratio d = log P(x | new) − log mean_i P(x | i), with balanced classes, gives
        p_new = σ(a·d + b + logit(new_place_prior)).  a > 0 keeps the ranking of d.
        """
        from scipy.optimize import minimize

        from bmmplace.model.posterior import _sparse_z, background_log_likelihood, place_log_scores
        n = X.shape[0]
        self.new_place_scale_, self.new_place_offset_ = 1.0, 0.0
        gap = 10 * max(1, int(self.learn_window))
        if n < 2 * gap + 3:
            return
        rng = np.random.default_rng(self.random_state)
        idx = np.arange(n) if n <= self.learn_max_views else np.sort(rng.choice(n, self.learn_max_views, replace=False))
        Xs = X[idx]
        S = place_log_scores(self.log_component_likelihood(Xs), _sparse_z(self.predict_proba(X), 1e-10))
        bg = background_log_likelihood(self, Xs)
        dist = np.abs(idx[:, None] - np.arange(n)[None, :])
        d = []
        for mask in (dist > 0, dist > gap):
            cnt = mask.sum(axis=1)
            ok = cnt > 0
            lref = _lse(np.where(mask, S, -np.inf), axis=1) - np.log(np.maximum(cnt, 1))
            d.append((bg - lref)[ok])
        x = np.concatenate(d)
        y = np.concatenate([np.zeros(d[0].size), np.ones(d[1].size)])
        wt = np.where(y == 1, 0.5 / max(d[1].size, 1), 0.5 / max(d[0].size, 1))
        sd = float(np.std(x)) or 1.0
        xs = (x - np.mean(x)) / sd

        def nll(p):
            z = p[0] * xs + p[1]
            ll = y * z - np.logaddexp(0, z)
            g = y - 1 / (1 + np.exp(-z))
            return -float(np.sum(wt * ll)), -np.array([np.sum(wt * g * xs), np.sum(wt * g)])
        res = minimize(nll, np.zeros(2), jac=True, method="L-BFGS-B", bounds=[(0.0, 50.0), (-50.0, 50.0)])
        a = float(res.x[0]) / sd
        self.new_place_scale_ = a
        self.new_place_offset_ = float(res.x[1]) - a * float(np.mean(x))
        log.info("p_new calibration: scale %.4g, offset %.4g (on %d seen and %d new pseudo-queries)",
                 self.new_place_scale_, self.new_place_offset_, d[0].size, d[1].size)

    def _log_lik_with(self, X, wblock):
        fp, fn = self._feature(self.block_fp_), self._feature(self.block_fn_)
        D, c = loglik_operands(self._theta_t, fp, fn, self._feature(wblock), self._noisy)
        return np.asarray(X @ D, dtype=np.float64) + c

    # ---------------------------------------------------------------- prediction
    @property
    def theta_(self) -> np.ndarray:
        """Θ as M × N (a transposed view of the feature-major array)."""
        return self._theta_t.T

    def _check_fitted(self):
        if not hasattr(self, "_theta_t"):
            raise ConfigError("this BernoulliMixture is not fitted yet", hint="call fit(X) first")

    def _cached_ops(self):
        if self._ops is None:
            fp, fn = self._feature(self.block_fp_), self._feature(self.block_fn_)
            D, c = loglik_operands(self._theta_t, fp, fn, self._feature(self.block_weights_), self._noisy)
            with np.errstate(divide="ignore"):
                self._ops = (D, c + np.log(self.weights_))
        return self._ops

    def log_component_likelihood(self, X) -> np.ndarray:
        """log α_j + log P(x | Θ_j) per view and component (n × M, float64), channel and weights in."""
        self._check_fitted()
        X = as_binary_csr(X, n_features=self.n_features_in_)
        D, off = self._cached_ops()
        out = np.empty((X.shape[0], D.shape[1]))
        step = 4096
        for s in range(0, X.shape[0], step):
            out[s:s + step] = X[s:s + step] @ D
        out += off
        return out

    def score_samples(self, X) -> np.ndarray:
        """log P(x) = log Σ_j α_j P(x | Θ_j) per view (eq. 1)."""
        return _lse(self.log_component_likelihood(X), axis=1)

    def predict_proba(self, X) -> np.ndarray:
        """Responsibilities Z (n × M): P(component j | x)."""
        L = self.log_component_likelihood(X)
        L -= _lse(L, axis=1)[:, None]
        return np.exp(L)

    def predict(self, X) -> np.ndarray:
        return np.argmax(self.log_component_likelihood(X), axis=1)

    def score(self, X) -> float:
        return float(np.mean(self.score_samples(X)))

    # ---------------------------------------------------------------- extension
    def extend(self, X_new, blocks=None, *, max_iter=None):
        """Add reference places without refitting from scratch.

        The old views' sufficient statistics are recovered from Θ and the expected counts and
        kept fixed; EM then runs on the new views only (incremental EM with frozen old
        responsibilities).  With ``n_components="views"`` each new view gets its own component.
        """
        self._check_fitted()
        if self.method != "em":
            raise ConfigError("extend is implemented for method em only",
                              hint="refit with method vb on all views, or use method em")
        Xn = as_binary_csr(X_new, name="X_new", n_features=self.n_features_in_)
        if blocks is not None:
            labels, _ = block_ids(blocks, self.n_features_in_)
            if set(labels) != set(self.block_labels_):
                raise DataError("the new views' blocks differ from the model's",
                                hint=f"use the blocks {list(self.block_labels_)}")
        n_new, N = Xn.shape
        a, b = self._prior_ab()
        Nk_old = self.counts_.copy()
        # Stats of the old views, from the MAP formula θ = (T + a − 1) / (N_j + a + b − 2).
        T_old = self._theta_t * (Nk_old[None, :] + (a + b - 2)[:, None]).astype(self._theta_t.dtype)
        T_old -= (a - 1).astype(self._theta_t.dtype)[:, None]
        np.maximum(T_old, 0, out=T_old)
        n_old = self.n_views_
        self.feature_mean_ = (self.feature_mean_ * n_old + np.asarray(Xn.sum(axis=0)).ravel()) / (n_old + n_new)
        self.n_views_ = n_old + n_new
        M_old = Nk_old.size
        if self.per_view_:
            R = np.zeros((n_new, M_old + n_new), dtype=self._theta_t.dtype)
            R[:, M_old:] = np.eye(n_new, dtype=self._theta_t.dtype)
            T_old = np.hstack([T_old, np.zeros((N, n_new), self._theta_t.dtype)])
            Nk_old = np.concatenate([Nk_old, np.zeros(n_new)])
        else:
            R = self.predict_proba(Xn).astype(self._theta_t.dtype)
        M = Nk_old.size
        chunks = _Chunks(Xn.astype(self._theta_t.dtype), self.threads or os.cpu_count() or 1, with_transpose=True)
        try:
            Rs = np.array_split(R, chunks.n_threads) if chunks.n_threads > 1 else [R]
            Nk_new, S_new = _add_stats(chunks.map(lambda T, r: stats_block(T, r, self.resp_truncate),
                                                  chunks.T, Rs), (N, M))
            params = None
            lbs = []
            for it in range(1, (max_iter or self.max_iter) + 1):
                # Old views enter as fixed true-bit counts; the new ones go through the channel.
                T = self._expected_true(Nk_new, S_new, params)
                T += T_old
                params = self._theta_from_T(T, Nk_old + Nk_new)
                lb, (Nk_new, S_new) = self._e_stats(chunks, params, n_new)
                lbs.append(lb)
                if len(lbs) > 1 and abs(lbs[-1] - lbs[-2]) < self.tol:
                    break
        finally:
            chunks.close()
        self._theta_t = np.ascontiguousarray(params["theta_t"])
        self.weights_ = np.exp(params["log_weights"])
        self.counts_ = params["Nk"]
        self.extend_lower_bounds_ = np.asarray(lbs)
        self._ops = None
        return self

    # ---------------------------------------------------------------- persistence
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything needed to restore the fitted model, as HDF5-storable arrays and scalars."""
        self._check_fitted()
        out = {
            "theta": np.ascontiguousarray(self.theta_, dtype=self._theta_t.dtype),
            "weights": np.asarray(self.weights_, float),
            "counts": np.asarray(self.counts_, float),
            "feature_mean": np.asarray(self.feature_mean_, float),
            "block_labels": np.asarray(self.block_labels_, dtype=str),
            "block_of_feature": np.asarray(self.block_of_feature_, np.int32),
            "block_fp": self.block_fp_, "block_fn": self.block_fn_,
            "block_weights": np.asarray(self.block_weights_, float),
            "lower_bounds": np.asarray(self.lower_bounds_, float),
            "lower_bound": np.float64(self.lower_bound_), "n_iter": np.int64(self.n_iter_),
            "converged": np.bool_(self.converged_), "n_views": np.int64(self.n_views_),
            "per_view": np.bool_(self.per_view_),
            "method": np.str_(self.method), "noise": np.str_(self.noise),
            "weighting": np.str_(self.weighting),
            "beta_prior": np.asarray(self.beta_prior, float),
            "vb_beta_prior": np.asarray(self.vb_beta_prior, float),
            "mean_prior_strength": np.float64(self.mean_prior_strength),
            "max_iter": np.int64(self.max_iter), "tol": np.float64(self.tol),
            "resp_truncate": np.float64(self.resp_truncate),
            "new_place_scale": np.float64(getattr(self, "new_place_scale_", 1.0)),
            "new_place_offset": np.float64(getattr(self, "new_place_offset_", 0.0)),
        }
        return out

    @classmethod
    def from_arrays(cls, arrays: dict) -> "BernoulliMixture":
        """Restore a model written by ``to_arrays`` (values may be h5py datasets or numpy)."""
        need = ("theta", "weights", "block_labels", "block_of_feature", "block_fp", "block_fn", "block_weights")
        missing = [k for k in need if k not in arrays]
        if missing:
            raise DataError(f"model arrays lack {', '.join(missing)}",
                            hint="the model file is incomplete or from another tool; rerun train-em")
        g = {k: np.asarray(v) for k, v in arrays.items()}

        def s(k, default):
            if k not in g:
                return default
            v = g[k]
            v = v.item() if v.ndim == 0 else v
            return v.decode() if isinstance(v, bytes) else v
        m = cls(method=str(s("method", "em")), noise=str(s("noise", "estimated")),
                weighting=str(s("weighting", "none")), beta_prior=tuple(np.asarray(g.get("beta_prior", (1.01, 1.01)), float)),
                vb_beta_prior=tuple(np.asarray(g.get("vb_beta_prior", (0.01, 0.01)), float)),
                mean_prior_strength=float(s("mean_prior_strength", 0.0)), max_iter=int(s("max_iter", 100)),
                tol=float(s("tol", 1e-4)), resp_truncate=float(s("resp_truncate", 1e-7)))
        m._theta_t = np.ascontiguousarray(np.asarray(g["theta"]).T)
        if m._theta_t.dtype not in (np.float32, np.float64):
            m._theta_t = m._theta_t.astype(np.float32)
        m._dt = m._theta_t.dtype
        m.weights_ = np.asarray(g["weights"], float)
        m.counts_ = np.asarray(g.get("counts", m.weights_), float)
        m.n_features_in_ = m._theta_t.shape[0]
        m.feature_mean_ = np.asarray(g.get("feature_mean", m._theta_t.mean(axis=1)), float)
        labels = g["block_labels"]
        m.block_labels_ = np.array([x.decode() if isinstance(x, bytes) else str(x) for x in labels.ravel()])
        m.block_of_feature_ = np.asarray(g["block_of_feature"], np.int32)
        m.block_fp_ = np.asarray(g["block_fp"], float)
        m.block_fn_ = np.asarray(g["block_fn"], float)
        m.block_weights_ = np.asarray(g["block_weights"], float)
        m.lower_bounds_ = np.asarray(g.get("lower_bounds", []), float)
        m.lower_bound_ = float(s("lower_bound", np.nan))
        m.n_iter_ = int(s("n_iter", 0))
        m.converged_ = bool(s("converged", True))
        m.n_views_ = int(s("n_views", m.weights_.size))
        m.per_view_ = bool(s("per_view", False))
        m.new_place_scale_ = float(s("new_place_scale", 1.0))
        m.new_place_offset_ = float(s("new_place_offset", 0.0))
        m.n_components = "views" if m.per_view_ else int(m.weights_.size)
        if m.block_of_feature_.size != m.n_features_in_:
            raise DataError("model arrays disagree: block_of_feature and theta have different feature counts",
                            hint="the model file is corrupt; rerun train-em")
        return m


def _lse(a: np.ndarray, axis: int) -> np.ndarray:
    """logsumexp that returns -inf for all -inf rows without warnings."""
    mx = np.max(a, axis=axis, keepdims=True)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    with np.errstate(divide="ignore", under="ignore"):
        out = np.log(np.sum(np.exp(a - mx), axis=axis, keepdims=True)) + mx
    return np.squeeze(out, axis=axis)
