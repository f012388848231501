"""What every Bernoulli mixture estimator shares: input checks, the noise channel, the E-step,
and ``MixtureBase``, the class that owns the fitting loop.

A view is a row of ``X`` (places × features, the transposed FIM of Fig. 1(b)); a component j
has a mixing weight α_j and a vector Θ_j of Bernoulli probabilities, one per feature.
``MixtureBase`` runs the loop of eqs. 1-3 — starting responsibilities, ``n_init`` starts,
convergence within ``tol``, ``ConvergenceWarning``, the final E-step, the fitted attributes
(ending in ``_``) and persistence (``to_arrays`` / ``from_arrays``) — after scikit-learn's
``BaseMixture``.  A subclass supplies its own M-step and bound: ``em.EMMixture`` (MAP-EM) and
``vb.VBMixture`` (variational Bayes).  Nothing here depends on which one is fitted.

Beyond the paper (each flagged where it is implemented):

* **Detector noise channel** (open problem 1 of Section V).  Each observed bit is the true bit
  sent through a binary channel with a false-positive rate ``fp`` and a false-negative rate
  ``fn`` per sensor block: ``P(x=1 | θ) = fp + θ (1 − fp − fn)``.  The M-steps treat the true
  bit as one more hidden variable (a nested EM step), so the bound still never decreases.
* **Sensor weighting** (open problem 2).  The per-feature log-likelihood of block b is
  multiplied by a weight w_b (a tempered likelihood, with the Beta prior tempered alike so
  the M-step of Θ is unchanged): ``none`` or ``per-bit`` (w_b ∝ 1 / bits in b) at fit time.
  Weights learnt on the reference sequence are the job of ``calibration``; every prediction
  method takes ``block_weights`` for them.
* **Smoothing toward the mean view**: besides the Beta(a, b) prior, ``mean_prior_strength``
  s adds s pseudo-views drawn from the mean of all reference views, i.e. a per-feature prior
  Beta(a + s·μ_d, b + s·(1 − μ_d)).
* **Sparse responsibilities**: responsibilities below ``resp_truncate`` are dropped in the
  M-step statistics (Neal & Hinton's sparse EM), so ``X.T @ Z`` becomes a sparse product.

Array layout: Θ is kept feature-major (N × M) so the E-step's sparse product ``X @ D`` reads
contiguous rows; ``theta_`` exposes the M × N view the paper uses.
"""

from __future__ import annotations

import logging
import os
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from bmmplace.config import Config
from bmmplace.errors import ConfigError, DataError, NotFittedError

log = logging.getLogger(__name__)

# The estimators' defaults are the config schema's (``bmmplace.config``): the Python API and the
# command line give the same model.  (``weighting`` is the estimator's fixed weighting only;
# the schema's ``learnt`` is done by ``calibration``.)
_DEFAULTS = Config().model

__all__ = [
    "MixtureBase",
    "FitSetup",
    "ConvergenceWarning",
    "THETA_EPS",
    "as_binary_csr",
    "block_ids",
    "estimate_noise",
    "loglik_operands",
    "e_step_block",
    "stats_block",
    "add_stats",
    "Chunks",
    "logsumexp_rows",
    "start_responsibilities",
    "BLOCK_ELEMS",
]

# Θ is kept inside [THETA_EPS, 1 − THETA_EPS] whatever the prior, so log Θ stays finite.
THETA_EPS = 1e-6

# Elements of Θ per block of a cache-blocked pass: a handful of temporaries stay within L2.
BLOCK_ELEMS = 131072

NOISE = ("estimated", "fixed", "none")
WEIGHTING = ("none", "per-bit")
INIT = ("auto", "views", "kmeans++", "random")
PRECISION = ("auto", "float32", "float64")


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
            raise DataError(
                f"{name} holds Python objects, not numbers", hint="pass a numeric 0/1 array or a scipy.sparse matrix"
            )
        if arr.ndim != 2:
            raise DataError(
                f"{name} must be 2-D (views × features), got shape {arr.shape}",
                hint="reshape to one row per view, e.g. X.reshape(1, -1) for one view",
            )
        M = None
        data = arr.ravel()
    if data.size and not np.issubdtype(data.dtype, np.bool_):
        if not np.issubdtype(data.dtype, np.number):
            raise DataError(
                f"{name} has non-numeric dtype {data.dtype}", hint="pass a 0/1 array of bool, uint8 or float"
            )
        bad = ~((data == 0) | (data == 1))
        if bad.any():
            first = data[bad][0]
            raise DataError(
                f"{name} must be binary (0/1) but holds {int(bad.sum())} other value(s), e.g. {first!r}",
                hint="binarise first (the binarise stage), or threshold with X > 0",
            )
    if M is None:
        M = sp.csr_matrix(np.asarray(X) != 0, dtype=np.float32)
    else:
        M.data = (M.data != 0).astype(np.float32)
        M.eliminate_zeros()
        M = M.astype(np.float32)
    M.sort_indices()
    if n_features is not None and M.shape[1] != n_features:
        raise DataError(
            f"{name} has {M.shape[1]} features but the model was fitted on {n_features}",
            hint="use views binarised against the same feature database as the reference",
        )
    return M


def _check_fit_input(X: sp.csr_matrix) -> None:
    n = X.shape[0]
    if n == 0 or X.shape[1] == 0:
        raise DataError(
            f"no data to fit: {X.shape[0]} views × {X.shape[1]} features",
            hint="check the FIM: the reference sequence has no views or no feature rows",
        )
    empty = np.flatnonzero(np.diff(X.indptr) == 0)
    if empty.size == n:
        raise DataError(
            "every reference view is all zeros: there is nothing to learn",
            hint="check the binarisation thresholds or the feature database",
        )
    if empty.size:
        warnings.warn(
            f"{empty.size} of {n} reference views have no bit set (first: view {empty[0]}); "
            "they can only be matched by the absence of features",
            UserWarning,
            stacklevel=3,
        )
    # Duplicate views are legal (a robot standing still) but worth knowing about.
    rows = [X.indices[X.indptr[i] : X.indptr[i + 1]].tobytes() for i in range(n)]
    n_dup = n - len(set(rows))
    if n_dup:
        log.info("%d of %d reference views duplicate an earlier view", n_dup, n)


def block_ids(blocks, n_features: int) -> tuple[np.ndarray, np.ndarray]:
    """(block labels in order of first appearance as a str array, block index per feature)."""
    if blocks is None:
        return np.array(["all"]), np.zeros(n_features, dtype=np.int32)
    arr = np.asarray(blocks).astype(str)
    if arr.ndim != 1 or arr.size != n_features:
        raise DataError(
            f"blocks must give one label per feature ({n_features}), got shape {arr.shape}",
            hint="pass the FIM's per-row block label array, e.g. sensor/feature_type",
        )
    labels, first, inv = np.unique(arr, return_index=True, return_inverse=True)
    order = np.argsort(first)
    remap = np.empty_like(order)
    remap[order] = np.arange(order.size)
    return labels[order], remap[inv].astype(np.int32)


def logsumexp_rows(a: np.ndarray, axis: int) -> np.ndarray:
    """logsumexp that returns -inf for all -inf rows without warnings."""
    mx = np.max(a, axis=axis, keepdims=True)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    with np.errstate(divide="ignore", under="ignore"):
        out = np.log(np.sum(np.exp(a - mx), axis=axis, keepdims=True)) + mx
    return np.squeeze(out, axis=axis)


# --------------------------------------------------------------------------------------------
# Noise channel (open problem 1)
# --------------------------------------------------------------------------------------------


def estimate_noise(
    X: sp.csr_matrix, ids: np.ndarray, n_blocks: int, *, false_positive: float, fn_max: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """Per-block (fp, fn) from consecutive reference views.

    A bit set in view k and seen again in view k+1 was detected twice; the share of set bits
    *not* seen again estimates the false-negative rate, and the share of unset bits that are
    set in view k+1 the false-positive rate (both upper bounds: the robot also moves).  The
    two are estimated alike because a block of dense bits (thermometer codes of a histogram or
    a whole image) flips as readily one way as the other: there an fp held near 0 would make a
    bit the working view has and the place lacks cost log(1/fp) nats, far more than the
    reverse, and the likelihood would stop ranking places by Hamming (L1) distance.  For sparse
    blocks (SIFT entries) the estimate stays small by itself.  ``false_positive`` caps fp.
    """
    n = X.shape[0]
    width = np.bincount(ids, minlength=n_blocks).astype(float)
    if n < 2:
        dens = np.bincount(ids, weights=np.asarray(X.sum(axis=0)).ravel(), minlength=n_blocks)
        fp = np.clip(0.1 * dens / np.maximum(width * n, 1), 1e-6, false_positive)
        return fp, np.full(n_blocks, 0.5)
    A, B = X[:-1], X[1:]
    seen = np.bincount(ids, weights=np.asarray(A.sum(axis=0)).ravel(), minlength=n_blocks)
    both = np.bincount(ids, weights=np.asarray(A.multiply(B).sum(axis=0)).ravel(), minlength=n_blocks)
    later = np.bincount(ids, weights=np.asarray(B.sum(axis=0)).ravel(), minlength=n_blocks)
    zeros = width * (n - 1) - seen
    with np.errstate(invalid="ignore", divide="ignore"):
        fn = 1.0 - both / seen
        fp = (later - both) / zeros
    fn = np.where(seen > 0, fn, 0.5)
    fp = np.where(zeros > 0, fp, 1e-6)
    # At most half of a view's bits may be spurious: in a sparse block (SIFT entries) a bit seen
    # in the next view but not in this one is mostly a landmark come into sight, not noise.
    dens = np.bincount(ids, weights=np.asarray(X.sum(axis=0)).ravel(), minlength=n_blocks) / np.maximum(width * n, 1)
    fp = np.clip(np.minimum(fp, 0.5 * dens), 1e-6, min(false_positive, fn_max))
    return fp, np.clip(fn, 0.01, fn_max)


def loglik_operands(
    theta_t: np.ndarray, fp: np.ndarray, fn: np.ndarray, w: np.ndarray, noisy: bool
) -> tuple[np.ndarray, np.ndarray]:
    """(D, c) with log P(x | Θ_j) = (x @ D)_j + c_j, through the channel and block weights.

    ``theta_t`` is N × M; D = w·(log p − log(1 − p)) is N × M and c_j = Σ_d w_d log(1 − p_dj)
    is float64 (summed in double: N can be 10⁵).  ``fp``, ``fn``, ``w`` are per feature.
    """
    if noisy:
        p = theta_t * (1.0 - fp - fn)[:, None].astype(theta_t.dtype)
        p += fp[:, None].astype(theta_t.dtype)
    else:
        p = theta_t.copy()
    q = np.negative(p)
    np.log1p(q, out=q)  # log(1 − p)
    np.log(p, out=p)  # log p
    p -= q
    if np.all(w == 1.0):
        c = q.sum(axis=0, dtype=np.float64)
    else:
        p *= w.astype(theta_t.dtype)[:, None]
        c = w.astype(np.float64) @ q.astype(np.float64, copy=False)
    return p, c


# --------------------------------------------------------------------------------------------
# Block-wise E-step and M-step statistics: the row blocks run on a thread pool and their
# results add up.
# --------------------------------------------------------------------------------------------


def e_step_block(Xc: sp.csr_matrix, D: np.ndarray, offset: np.ndarray, want_resp: bool = True):
    """E-step of eq. 3 on a block of views.

    Returns ``(resp, log_norm)``: responsibilities Z (n_c × M) and log Σ_j α_j P(x|Θ_j) per
    view (float64).  ``offset`` is c + log α (M,).  With ``want_resp=False`` returns
    ``(L, None)``, the log joint per component, instead.

    The views are gathered and normalised a few hundred rows at a time, so each row block
    of L is still in cache when it is exponentiated.
    """
    n_c, M = Xc.shape[0], D.shape[1]
    out = np.empty((n_c, M), dtype=np.result_type(D.dtype, np.float32))
    off = offset.astype(out.dtype)
    log_norm = None if not want_resp else np.empty(n_c)
    step = max(16, BLOCK_ELEMS * 4 // max(M, 1))
    # exp of a double far below the row maximum takes a slow path (subnormal results);
    # clipping there changes nothing (e^-700 is far below any responsibility kept).
    lo = -700.0 if out.dtype == np.float64 else -103.0
    for s in range(0, n_c, step):
        e = min(s + step, n_c)
        L = out[s:e]
        L[...] = Xc[s:e] @ D  # sparse gather: the cost of an iteration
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


def add_stats(parts):
    """The sum of the blocks' ``(N_j, S)`` from ``stats_block`` (S dense if any part is)."""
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


class Chunks:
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


def start_responsibilities(X: sp.csr_matrix, M: int, rng, kind: str, dt) -> np.ndarray:
    """A starting Z (views × M) of kind ``views`` (one component per view), ``random``, or
    ``kmeans++`` (seeding on Hamming distance, then a hard assignment to the nearest seed)."""
    n = X.shape[0]
    if kind == "views":
        return np.eye(n, dtype=dt)
    if kind == "random":
        R = rng.random((n, M)).astype(dt)
        return R / R.sum(axis=1, keepdims=True)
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
    R = np.zeros((n, M), dtype=dt)
    R[np.arange(n), assign] = 1.0
    # A seed is always its own nearest seed.
    R[seeds] = 0.0
    R[seeds, np.arange(M)] = 1.0
    return R


@dataclass(frozen=True)
class FitSetup:
    """The per-feature constants of one fit, fixed before the first step (all float64, N,).

    ``fp``, ``fn``: the detector channel; ``w``: the block weights; ``a``, ``b``: the Beta prior
    of the fitting method with the mean smoothing; ``noisy``: the channel is not the identity.
    """

    dtype: np.dtype
    fp: np.ndarray
    fn: np.ndarray
    w: np.ndarray
    a: np.ndarray
    b: np.ndarray
    noisy: bool


# --------------------------------------------------------------------------------------------
# The estimator base class
# --------------------------------------------------------------------------------------------


class MixtureBase:
    """A Bernoulli mixture of a FIM; subclasses (``EMMixture``, ``VBMixture``) say how it is fitted.

    Parameters shared by both (each subclass adds its prior and its own options)
    ----------------------------------------------------------------------------
    n_components : int or "views"
        M.  ``"views"`` (default) gives one component per reference view: eq. 4 then keeps
        one likelihood per place, which is what place recognition needs.
    max_iter, tol : iterations at most; stop when the bound changes by less than ``tol`` per view.
    n_init : random starts (the best bound is kept); one for the ``views`` start.
    init : "auto" (``views`` when M = views, else ``kmeans++``), "views", "kmeans++", "random".
    mean_prior_strength : s ≥ 0, pseudo-views drawn from the mean view (see module docs).
    noise : "estimated" (fn per block from consecutive reference views), "fixed", or "none".
    false_positive, false_negative : channel rates for ``fixed`` (scalars or {block: rate});
        ``false_positive`` also bounds the estimate for ``estimated``.
    weighting : "none" or "per-bit" (block weights of the fitted log-likelihood).
    resp_truncate : responsibilities below this are dropped from the M-step statistics.
    threads : worker threads for the sparse products (0 = all cores).
    precision : "auto" (float64 while N·M ≤ 4·10⁶, else float32), "float32" or "float64".

    Subclasses implement ``_beta_prior()``, ``_check_own_params()``, ``_new_state``,
    ``_step`` (M-step and the next E-step's operands), ``_set_components`` and
    ``_point_estimate``; they may override ``_select_n_components`` and ``_finish``.
    """

    method = ""  # "em" or "vb": stored with the model, chooses the class on load
    _own_arrays: tuple[str, ...] = ()  # subclass parameters stored by to_arrays

    def __init__(
        self,
        n_components=_DEFAULTS.n_components,
        *,
        max_iter=_DEFAULTS.max_iter,
        tol=_DEFAULTS.tol,
        n_init=_DEFAULTS.n_init,
        init=_DEFAULTS.init,
        mean_prior_strength=_DEFAULTS.mean_prior_strength,
        random_state=None,
        noise=_DEFAULTS.noise,
        false_positive=_DEFAULTS.false_positive,
        false_negative=_DEFAULTS.false_negative,
        weighting="none",
        resp_truncate=_DEFAULTS.resp_truncate,
        threads=_DEFAULTS.threads,
        precision=_DEFAULTS.precision,
        verbose=False,
    ):
        self.n_components = n_components
        self.max_iter = max_iter
        self.tol = tol
        self.n_init = n_init
        self.init = init
        self.mean_prior_strength = mean_prior_strength
        self.random_state = random_state
        self.noise = noise
        self.false_positive = false_positive
        self.false_negative = false_negative
        self.weighting = weighting
        self.resp_truncate = resp_truncate
        self.threads = threads
        self.precision = precision
        self.verbose = verbose
        self._ops = None

    # ---------------------------------------------------------------- checks
    def _check_params(self, n_views: int) -> int | str:
        for key, val, allowed in (
            ("noise", self.noise, NOISE),
            ("weighting", self.weighting, WEIGHTING),
            ("init", self.init, INIT),
            ("precision", self.precision, PRECISION),
        ):
            if val not in allowed:
                extra = (
                    " (learnt block weights are fitted after the fit, by bmmplace.model.calibration)"
                    if key == "weighting" and val == "learnt"
                    else ""
                )
                raise ConfigError(
                    f"model.{key} must be one of {', '.join(allowed)}, not {val!r}{extra}",
                    hint=f"set model.{key} to {allowed[0]}",
                )
        self._check_own_params()
        if self.mean_prior_strength < 0:
            raise ConfigError("model.mean_prior_strength must be >= 0", hint="set model.mean_prior_strength to 0")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ConfigError(
                f"model.max_iter must be a positive integer, not {self.max_iter!r}", hint="e.g. model.max_iter 100"
            )
        if not (isinstance(self.n_init, int) and self.n_init >= 1):
            raise ConfigError(
                f"model.n_init must be a positive integer, not {self.n_init!r}", hint="e.g. model.n_init 1"
            )
        m = self.n_components
        if m == "views":
            return n_views
        if m == "bic":
            self._check_bic()
            return "bic"
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
            raise ConfigError(
                f"model.n_components must be a positive integer, views or bic, not {m!r}",
                hint="e.g. model.n_components views",
            )
        if m > n_views:
            raise ConfigError(
                f"model.n_components = {m} exceeds the {n_views} reference views",
                hint="use at most one component per view (model.n_components views)",
            )
        return int(m)

    def _check_own_params(self) -> None:
        raise NotImplementedError

    def _check_bic(self) -> None:
        raise ConfigError(
            f"model.n_components bic is a model selection for method em, not {self.method}",
            hint="give model.n_components a number or views",
        )

    # ---------------------------------------------------------------- fitting
    def fit(self, X, blocks=None, *, initial_resp=None):
        """Fit on ``X`` (reference views × features, in sequence order); returns self.

        ``blocks``: one block label per feature column (e.g. ``laser/lines``), or None.
        ``initial_resp``: an explicit starting Z (views × M), overriding ``init``.
        Nothing on ``self`` changes until the best start is known.
        """
        X = as_binary_csr(X)
        _check_fit_input(X)
        n, N = X.shape
        M = self._check_params(n)
        labels, of_feature = block_ids(blocks, N)
        feature_mean = np.asarray(X.mean(axis=0)).ravel()
        fp_b, fn_b = self._noise_rates(X, labels, of_feature)
        w_b = self._fit_block_weights(labels, of_feature, N)
        a, b = self._prior_from(feature_mean)
        dt = self._choose_dtype(N, n if M == "bic" else M)
        setup = FitSetup(
            dtype=dt,
            fp=fp_b[of_feature],
            fn=fn_b[of_feature],
            w=w_b[of_feature],
            a=a,
            b=b,
            noisy=bool(np.any(fp_b > 0) or np.any(fn_b > 0)),
        )
        rng = np.random.default_rng(self.random_state)
        chunks = Chunks(X.astype(dt), self.threads or os.cpu_count() or 1, with_transpose=True)
        selection = None
        try:
            if M == "bic":
                M, selection = self._select_n_components(X, chunks, rng, setup)
            best = None
            starts = 1 if (initial_resp is not None or self._init_kind(M, n) == "views") else self.n_init
            for s in range(starts):
                res = self._fit_one(X, chunks, M, rng, initial_resp, setup)
                log.info("start %d: lower bound %.6f after %d iterations", s, res["lb"], res["n_iter"])
                if best is None or res["lb"] > best["lb"]:
                    best = res
        finally:
            chunks.close()
        # The fitted attributes, all at once.
        self.n_features_in_ = N
        self.block_labels_, self.block_of_feature_ = labels, of_feature
        self.n_views_ = n
        self.feature_mean_ = feature_mean
        self.per_view_ = self.n_components == "views"
        self.block_fp_ = np.asarray(fp_b, float)
        self.block_fn_ = np.asarray(fn_b, float)
        self.block_weights_ = np.asarray(w_b, float)
        if selection is not None:
            self.bic_candidates_, self.bic_values_ = selection
        self.lower_bound_ = float(best["lb"])
        self.lower_bounds_ = np.asarray(best["lbs"], float)
        self.n_iter_ = int(best["n_iter"])
        self.iter_times_ = np.asarray(best["times"], float)  # seconds per M-step + E-step
        self.converged_ = bool(best["converged"])
        self.counts_ = np.asarray(best["params"]["Nk"], float)
        self._set_components(best["params"], dt)
        self._ops = None
        if not self.converged_:
            last = abs(np.diff(self.lower_bounds_[-2:])).max() if len(self.lower_bounds_) > 1 else float("nan")
            warnings.warn(
                f"the best of {starts} start(s) did not converge in {self.max_iter} iterations "
                f"(last change of the lower bound {last:.3g} > tol {self.tol}); "
                "raise model.max_iter or model.tol",
                ConvergenceWarning,
                stacklevel=2,
            )
        self._finish()
        return self

    def _select_n_components(self, X, chunks, rng, setup):
        raise NotImplementedError  # only reached through _check_bic, which the subclass allows

    def _finish(self) -> None:
        """After the fitted attributes are set (VB prunes here)."""

    def _choose_dtype(self, N, M):
        if self.precision == "float32":
            return np.dtype(np.float32)
        if self.precision == "float64":
            return np.dtype(np.float64)
        # Double precision while Θ is small (the bound then rises to the last digit);
        # single precision halves the memory traffic of the sparse products on large FIMs.
        return np.dtype(np.float64 if N * M <= 4_000_000 else np.float32)

    def _init_kind(self, M, n):
        if self.init == "auto":
            return "views" if M == n else "kmeans++"
        if self.init == "views" and M != n:
            raise ConfigError(
                f"model.init views needs one component per view (M = {n}), got M = {M}",
                hint="set model.n_components to views, or model.init to kmeans++",
            )
        return self.init

    def _noise_rates(self, X, labels, ids):
        """Per-block (fp, fn) of the detector channel (open problem 1)."""
        nb = labels.size
        if self.noise == "none":
            fp = np.zeros(nb)
            fn = np.zeros(nb)
        elif self.noise == "fixed":
            fp = self._per_block(self.false_positive, "false_positive", labels)
            fn = self._per_block(self.false_negative, "false_negative", labels)
        else:
            fp0 = self._per_block(self.false_positive, "false_positive", labels)
            fp, fn = estimate_noise(X, ids, nb, false_positive=1.0)
            fp = np.minimum(fp, fp0)
            fp = np.minimum(fp, np.maximum(1.0 - fn - 1e-3, 1e-6))  # keep fp + fn < 1
        if np.any(fp < 0) or np.any(fn < 0) or np.any(fp + fn >= 1):
            raise ConfigError(
                f"noise rates must be >= 0 with false_positive + false_negative < 1 "
                f"(got fp={fp.tolist()}, fn={fn.tolist()})",
                hint="e.g. model.false_negative 0.8 and model.false_positive 0.001",
            )
        log.info(
            "noise channel per block: %s",
            ", ".join(f"{lab}: fp={a:.4g} fn={b:.3g}" for lab, a, b in zip(labels, fp, fn)),
        )
        return fp, fn

    @staticmethod
    def _per_block(value, key, labels):
        nb = labels.size
        if isinstance(value, dict):
            missing = [lab for lab in labels if lab not in value]
            if missing:
                raise ConfigError(
                    f"model.{key} gives no rate for block(s) {', '.join(missing)}",
                    hint=f"give a number, or a rate for every block: {list(labels)}",
                )
            return np.array([float(value[lab]) for lab in labels])
        try:
            return np.full(nb, float(value))
        except (TypeError, ValueError) as err:
            raise ConfigError(f"model.{key} must be a number, not {value!r}", hint=f"e.g. model.{key} 0.001") from err

    def _fit_block_weights(self, labels, ids, N):
        nb = labels.size
        if self.weighting == "per-bit":
            width = np.bincount(ids, minlength=nb).astype(float)
            # Each block gets the same total weight; Σ_d w_d = N as without weighting.
            return N / (nb * width)
        return np.ones(nb)

    def _prior_from(self, feature_mean):
        """Per-feature Beta prior (a_d, b_d) of the fitting method, mean smoothing included."""
        a, b = self._beta_prior()
        s = self.mean_prior_strength
        return a + s * feature_mean, b + s * (1.0 - feature_mean)

    def _beta_prior(self) -> tuple[float, float]:
        raise NotImplementedError

    # ---- one start
    def _fit_one(self, X, chunks, M, rng, initial_resp, setup: FitSetup) -> dict:
        """One start to convergence: a result dict; no attribute of ``self`` is touched."""
        n, N = X.shape
        if initial_resp is not None:
            R = np.asarray(initial_resp, dtype=setup.dtype)
            if R.shape != (n, M):
                raise DataError(
                    f"initial_resp has shape {R.shape}, expected {(n, M)}",
                    hint="give one row per view and one column per component",
                )
        else:
            R = start_responsibilities(X, M, rng, self._init_kind(M, n), setup.dtype)
        Rs = np.array_split(R, chunks.n_threads) if chunks.n_threads > 1 else [R]
        stats = add_stats(chunks.map(lambda T, r: stats_block(T, r, self.resp_truncate), chunks.T, Rs))
        params = None
        lbs = []
        times = []
        converged = False
        it = 0
        state = self._new_state(N, M, setup)
        for it in range(1, self.max_iter + 1):
            t0 = time.perf_counter()
            params, ops = self._step(stats, params, state, chunks, setup)
            lb, stats = self._e_stats(chunks, ops, n)
            times.append(time.perf_counter() - t0)
            lbs.append(lb)
            if self.verbose:
                log.info("iteration %d: lower bound %.8f", it, lb)
            if len(lbs) > 1 and abs(lbs[-1] - lbs[-2]) < self.tol:
                converged = True
                break
        return {"params": params, "lb": lbs[-1], "lbs": lbs, "n_iter": it, "converged": converged, "times": times}

    def _e_stats(self, chunks, ops, n):
        """E-step over all blocks: (bound per view, the next M-step's statistics).

        ``ops`` = (D, c + log α or E[log α], the bound's terms outside the data likelihood).
        """
        D, offset, extra = ops

        def job(Xc, XTc):
            R, ln = e_step_block(Xc, D, offset)
            return ln.sum(), stats_block(XTc, R, self.resp_truncate)

        out = chunks.map(job, chunks.blocks, chunks.T)
        ll = float(sum(o[0] for o in out))
        stats = add_stats([o[1] for o in out])
        return (ll + extra) / n, stats

    def _new_state(self, N, M, setup):
        """Buffers a start reuses across iterations (None when the steps need none)."""
        return None

    def _step(self, stats, params, state, chunks, setup):
        """M-step from ``stats`` and the next E-step's operands: (params, (D, offset, extra))."""
        raise NotImplementedError

    def _set_components(self, params, dt) -> None:
        """Θ (``_theta_t``, N × M) and ``weights_`` from the best start's parameters."""
        raise NotImplementedError

    def _point_estimate(self, T, n_j, a, b):
        """The θ this method predicts with from expected true-bit counts T over n_j views."""
        raise NotImplementedError

    # ---------------------------------------------------------------- fitted model
    @property
    def theta_(self) -> np.ndarray:
        """Θ as M × N (a transposed view of the feature-major array)."""
        self._check_fitted()
        return self._theta_t.T

    def _check_fitted(self):
        if not hasattr(self, "_theta_t"):
            raise NotFittedError(
                f"this {type(self).__name__} is not fitted yet",
                hint="call fit(X) first, or load a fitted model with from_arrays",
            )

    def prior(self) -> tuple[np.ndarray, np.ndarray]:
        """The fitted model's per-feature Beta prior (a_d, b_d), mean smoothing included."""
        self._check_fitted()
        return self._prior_from(self.feature_mean_)

    def _block_weight_per_feature(self, block_weights) -> np.ndarray:
        w = self.block_weights_ if block_weights is None else np.asarray(block_weights, float)
        if w.shape != self.block_labels_.shape:
            raise DataError(
                f"block_weights has shape {w.shape}, but the model has {self.block_labels_.size} "
                f"block(s) {list(self.block_labels_)}",
                hint="give one weight per block, in model order",
            )
        return w[self.block_of_feature_]

    @property
    def _noisy(self):
        return bool(np.any(self.block_fp_ > 0) or np.any(self.block_fn_ > 0))

    def _operands_for(self, theta_t, block_weights):
        fp, fn = self.block_fp_[self.block_of_feature_], self.block_fn_[self.block_of_feature_]
        return loglik_operands(theta_t, fp, fn, self._block_weight_per_feature(block_weights), self._noisy)

    def _cached_ops(self, block_weights):
        key = None if block_weights is None else tuple(np.asarray(block_weights, float).tolist())
        if self._ops is None or self._ops[0] != key:
            D, c = self._operands_for(self._theta_t, block_weights)
            with np.errstate(divide="ignore"):
                self._ops = (key, D, c, c + np.log(self.weights_))
        return self._ops[1:]

    def log_likelihood(self, X, block_weights=None, *, mixing: bool = True) -> np.ndarray:
        """log α_j + log P(x | Θ_j) per view and component (n × M, float64), channel in.

        ``block_weights``: one weight per block (``block_labels_`` order) on the per-feature
        log-likelihood, e.g. learnt ones; None = the weights of the fit.  ``mixing=False``
        leaves out log α_j.
        """
        self._check_fitted()
        X = as_binary_csr(X, n_features=self.n_features_in_)
        D, c, off = self._cached_ops(block_weights)
        out = np.empty((X.shape[0], D.shape[1]))
        step = 4096
        for s in range(0, X.shape[0], step):
            out[s : s + step] = X[s : s + step] @ D
        out += off if mixing else c
        return out

    def theta_log_likelihood(self, X, theta, block_weights=None) -> np.ndarray:
        """log P(x | θ) for given Bernoulli vectors ``theta`` (N × k) through the model's channel."""
        self._check_fitted()
        X = as_binary_csr(X, n_features=self.n_features_in_)
        th = np.asarray(theta, dtype=self._theta_t.dtype)
        if th.ndim != 2 or th.shape[0] != self.n_features_in_:
            raise DataError(
                f"theta must be (features × k) with {self.n_features_in_} features, got {th.shape}",
                hint="give one column per hypothesis",
            )
        D, c = self._operands_for(th, block_weights)
        return np.asarray(X @ D, dtype=np.float64) + c

    def empty_view_theta(self) -> np.ndarray:
        """Θ of a component fitted like the others to a view with no bit set (N,).

        The view has the median expected count of the fitted components, and takes as many
        channel steps (open problem 1: an unseen bit may be a missed detection) as the fit.
        VB's channel step uses the geometric means of q(θ); the point estimate stands in here.
        """
        self._check_fitted()
        a, b = self.prior()
        nj = float(np.median(self.counts_))
        fp, fn = self.block_fp_[self.block_of_feature_], self.block_fn_[self.block_of_feature_]
        th = self._point_estimate(0.0, nj, a, b)  # the first M-step: no bit observed
        if self._noisy:
            for _ in range(max(int(self.n_iter_), 1) - 1):
                p = fp + th * (1 - fp - fn)
                th = np.clip(self._point_estimate(nj * th * fn / (1 - p), nj, a, b), THETA_EPS, 1 - THETA_EPS)
        return np.clip(th, THETA_EPS, 1 - THETA_EPS)

    def score_samples(self, X, block_weights=None) -> np.ndarray:
        """log P(x) = log Σ_j α_j P(x | Θ_j) per view (eq. 1)."""
        return logsumexp_rows(self.log_likelihood(X, block_weights), axis=1)

    def predict_proba(self, X, block_weights=None) -> np.ndarray:
        """Responsibilities Z (n × M): P(component j | x)."""
        L = self.log_likelihood(X, block_weights)
        L -= logsumexp_rows(L, axis=1)[:, None]
        return np.exp(L)

    def predict(self, X, block_weights=None) -> np.ndarray:
        return np.argmax(self.log_likelihood(X, block_weights), axis=1)

    def score(self, X, block_weights=None) -> float:
        return float(np.mean(self.score_samples(X, block_weights)))

    # ---------------------------------------------------------------- persistence
    _FITTED = (
        "theta",
        "weights",
        "counts",
        "feature_mean",
        "block_labels",
        "block_of_feature",
        "block_fp",
        "block_fn",
        "block_weights",
        "lower_bounds",
        "lower_bound",
        "n_iter",
        "converged",
        "n_views",
        "per_view",
    )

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
            "block_fp": self.block_fp_,
            "block_fn": self.block_fn_,
            "block_weights": np.asarray(self.block_weights_, float),
            "lower_bounds": np.asarray(self.lower_bounds_, float),
            "lower_bound": np.float64(self.lower_bound_),
            "n_iter": np.int64(self.n_iter_),
            "converged": np.bool_(self.converged_),
            "n_views": np.int64(self.n_views_),
            "per_view": np.bool_(self.per_view_),
            "method": np.str_(self.method),
            "noise": np.str_(self.noise),
            "weighting": np.str_(self.weighting),
            "mean_prior_strength": np.float64(self.mean_prior_strength),
            "max_iter": np.int64(self.max_iter),
            "tol": np.float64(self.tol),
            "resp_truncate": np.float64(self.resp_truncate),
        }
        for key in self._own_arrays:
            out[key] = np.asarray(getattr(self, key), float)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict):
        """Restore a model written by ``to_arrays`` (values may be h5py datasets or numpy)."""
        need = cls._FITTED + ("method", "noise", "weighting", "mean_prior_strength") + cls._own_arrays
        missing = [k for k in need if k not in arrays]
        if missing:
            raise DataError(
                f"model arrays lack {', '.join(missing)}",
                hint="the model file is incomplete or from an older version; rerun train-em",
            )
        g = {k: np.asarray(v) for k, v in arrays.items()}

        def s(k):
            v = g[k]
            # HDF5 string scalars come back as one-element arrays of bytes or str.
            v = v.item() if v.ndim == 0 or (v.dtype.kind in "OSU" and v.size == 1) else v
            return v.decode() if isinstance(v, bytes) else v

        own = {k: tuple(np.asarray(g[k], float)) for k in cls._own_arrays}
        opt = {k: t(s(k)) for k, t in (("max_iter", int), ("tol", float), ("resp_truncate", float)) if k in g}
        m = cls(
            noise=str(s("noise")),
            weighting=str(s("weighting")),
            mean_prior_strength=float(s("mean_prior_strength")),
            **opt,
            **own,
        )
        theta_t = np.ascontiguousarray(np.asarray(g["theta"]).T)
        if theta_t.dtype not in (np.float32, np.float64):
            theta_t = theta_t.astype(np.float32)
        m._theta_t = theta_t
        m.weights_ = np.asarray(g["weights"], float)
        m.counts_ = np.asarray(g["counts"], float)
        m.n_features_in_ = theta_t.shape[0]
        m.feature_mean_ = np.asarray(g["feature_mean"], float)
        labels = g["block_labels"]
        m.block_labels_ = np.array([x.decode() if isinstance(x, bytes) else str(x) for x in labels.ravel()])
        m.block_of_feature_ = np.asarray(g["block_of_feature"], np.int32)
        m.block_fp_ = np.asarray(g["block_fp"], float)
        m.block_fn_ = np.asarray(g["block_fn"], float)
        m.block_weights_ = np.asarray(g["block_weights"], float)
        m.lower_bounds_ = np.asarray(g["lower_bounds"], float)
        m.lower_bound_ = float(s("lower_bound"))
        m.n_iter_ = int(s("n_iter"))
        m.converged_ = bool(s("converged"))
        m.n_views_ = int(s("n_views"))
        m.per_view_ = bool(s("per_view"))
        m.n_components = "views" if m.per_view_ else int(m.weights_.size)
        if m.block_of_feature_.size != m.n_features_in_ or m.counts_.shape != m.weights_.shape:
            raise DataError(
                "model arrays disagree: theta, block_of_feature, weights and counts do not fit together",
                hint="the model file is corrupt; rerun train-em",
            )
        return m
