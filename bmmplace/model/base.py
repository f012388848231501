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

* **Sparse Θ** (``storage``, issue 12): for MAP-EM with a per-block prior, Θ as its stored
  entries plus one background value per (component, block) (``SparseTheta``); the M-step
  then costs O(stored entries), and eq. 1 is a per-component constant, a per-block count term
  and a sparse × sparse product over the stored bits (``SparseOperands``,
  ``sparse_e_step_block``), computed in bounded passes, with the exact closed form for the
  components that share no stored bit with a view.
* **Map-reduce over chunks of views**: the E-step and the M-step statistics of each chunk are
  one job (``sparse_chunk_job`` / ``dense_chunk_job``) whose results add up; ``Chunks`` runs
  the jobs on a thread pool, ``DaskChunks`` as tasks on a dask.distributed cluster.

Array layout: Θ is kept feature-major (N × M) so the E-step's sparse product ``X @ D`` reads
contiguous rows; ``theta_`` exposes the M × N view the paper uses.  The fit's E-step runs that
product feature by feature (through each chunk's transpose, ``gather_by_feature``) while a
chunk's views × M log joint stays in cache: D is then read once, in order.  The truncated
E-step sums each (view, candidate) pair over the component's stored entries, so its fit keeps
Θ, its statistics (``sparse_stats_components``) and ΔD component-major (M × N) from the start
to the end of the fit (``em.ComponentTheta``).
"""

from __future__ import annotations

import json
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
from bmmplace.model.truncated import (
    LowRankSearch,
    TruncatedOperands,
    candidate_sets,
    capped_index,
    pair_sums,
    truncated_e_step_block,
)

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
SPARSE_AUTO_ELEMENTS = 25_000_000  # storage auto: sparse Θ above this many dense elements (N × M)
STORAGE = ("auto", "dense", "sparse")
E_STEP = ("auto", "exact", "truncated")
# e_step auto: the truncated E-step (``truncated``) from this many components on, where the
# exact one's pairs sharing a stored bit grow quadratically (scripts/bench_scale.py).
TRUNCATE_AUTO_COMPONENTS = 20_000
# The candidate search must find the best component of this share of the reference views
# (checked at the end of the fit, ``search_recall_``) for e_step auto to search by it in
# predictions: the capped index first; bits most places share (dense thermometer codes) defeat
# it, and then the low-rank search; failing both, eq. 4 visits every pair.
SEARCH_RECALL_MIN = 0.95
# Reference views the check scores exactly (evenly spaced), each with this share of its bits
# dropped at random, as a working view misses some.
SEARCH_CHECK_VIEWS = 512
SEARCH_CHECK_MISS = 0.3

# With a sparse Θ the E-step gathers from a dense D (N × M, materialised from the sparse
# operands each iteration: one broadcast write and one scatter) while N·M is at most this; beyond
# it, from the pairs (view, component) that share a stored bit (``sparse_e_step_block``).
GATHER_DENSE_ELEMS = 100_000_000

# The E-step's gather runs feature-major while a chunk's log joint (views × M) is at most this
# many bytes (``gather_by_feature``): about the last-level cache of the machines measured.
GATHER_BY_FEATURE_BYTES = 32 << 20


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
    X: sp.csr_matrix,
    ids: np.ndarray,
    n_blocks: int,
    *,
    false_positive: float,
    fn_max: float = 0.95,
    lag: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-block (fp, fn) from reference views ``lag`` apart in the sequence.

    A bit set in view k and seen again in view k+lag was detected twice; the share of set bits
    *not* seen again estimates the false-negative rate, and the share of unset bits that are
    set in view k+lag the false-positive rate (both upper bounds: the robot also moves).  A
    lag of a few views measures the noise a working view meets, a few metres and a moment away
    from the reference view of its place, not the next scan's, which repeats nearly every bit.  The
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
    lag = max(1, min(int(lag), n - 1))
    A, B = X[:-lag], X[lag:]
    seen = np.bincount(ids, weights=np.asarray(A.sum(axis=0)).ravel(), minlength=n_blocks)
    both = np.bincount(ids, weights=np.asarray(A.multiply(B).sum(axis=0)).ravel(), minlength=n_blocks)
    later = np.bincount(ids, weights=np.asarray(B.sum(axis=0)).ravel(), minlength=n_blocks)
    zeros = width * (n - lag) - seen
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


# noise_per_bit: a block's bits are grouped by their reference frequency on a log scale, this
# many groups an octave (a factor 2^(1/2) ≈ 1.41 between neighbouring groups' rates), and the
# ratios are clipped to 2^±FREQUENCY_OCTAVES of the block's mean.
FREQUENCY_STEPS_PER_OCTAVE = 2
FREQUENCY_OCTAVES = 10


def channel_groups(X, ids, labels, fp_b, fn_b, patterns, cap_b):
    """The detector channel's groups of features: ``(group of each feature, block of each
    group, fp per group, fn per group)``.

    A block not named by ``patterns`` (``fnmatch`` patterns of block labels, e.g.
    ``camera*/sift``) is one group with its block's rates.  In a named block the false-positive
    rate is per bit (open problem 1): a bit the place does not show turns up in a view as often
    as its word turns up by chance, which is about as often as it turns up in any reference view.
    So bit d's rate is the block's fp_b times its reference frequency μ_d = (views with d + ½) /
    (views + 1) over the block's mean frequency — the block's mean rate is unchanged, but a
    common word shared with a place counts for little and a rare one for much, as inverse
    document frequency weights them (Sivic & Zisserman 2003).  The bits are grouped by log₂ of
    that ratio in steps of 1/``FREQUENCY_STEPS_PER_OCTAVE`` so that every group has one rate:
    the sparse Θ keeps its closed form per (component, group) (``SparseTheta``), exactly as
    the dense one.  Rates stay within [1e-6, min(``cap_b``, 1 − fn − 10⁻³)].
    """
    from fnmatch import fnmatchcase

    N, nb = ids.size, labels.size
    named = np.array([any(fnmatchcase(str(lab), p) for p in patterns) for lab in labels], bool)
    span = 2 * FREQUENCY_STEPS_PER_OCTAVE * FREQUENCY_OCTAVES + 1
    level = np.zeros(N, np.int64)
    ratio = np.ones(N)
    if named.any():
        n = X.shape[0]
        mu = (np.asarray(X.sum(axis=0), np.float64).ravel() + 0.5) / (n + 1)
        width = np.maximum(np.bincount(ids, minlength=nb), 1)
        mean_b = np.bincount(ids, weights=mu, minlength=nb) / width
        lo, hi = 2.0**-FREQUENCY_OCTAVES, 2.0**FREQUENCY_OCTAVES
        r = np.clip(mu / mean_b[ids], lo, hi)
        step = np.rint(FREQUENCY_STEPS_PER_OCTAVE * np.log2(r)).astype(np.int64)
        on = named[ids]
        level[on] = step[on] + FREQUENCY_STEPS_PER_OCTAVE * FREQUENCY_OCTAVES + 1
        ratio[on] = r[on]
    keys, of_group = np.unique(ids.astype(np.int64) * (span + 1) + level, return_inverse=True)
    of_group = of_group.astype(np.int32)
    group_block = (keys // (span + 1)).astype(np.int32)
    size = np.bincount(of_group, minlength=keys.size)
    mean_ratio = np.bincount(of_group, weights=ratio, minlength=keys.size) / np.maximum(size, 1)
    fp0 = np.asarray(fp_b, float)[group_block]
    fn_g = np.asarray(fn_b, float)[group_block]
    top = np.minimum(np.asarray(cap_b, float)[group_block], np.maximum(1.0 - fn_g - 1e-3, 1e-6))
    fp_g = np.where(named[group_block] & (fp0 > 0), np.clip(fp0 * mean_ratio, 1e-6, top), fp0)
    return of_group, group_block, fp_g, fn_g


def loglik_operands(
    theta_t: np.ndarray, fp: np.ndarray, fn: np.ndarray, w: np.ndarray, noisy: bool
) -> tuple[np.ndarray, np.ndarray]:
    """(D, c) with log P(x | Θ_j) = (x @ D)_j + c_j, through the channel and block weights.

    ``theta_t`` is N × M; D = w·log(p / (1 − p)) is N × M in Θ's dtype and c_j = Σ_d w_d
    log(1 − p_dj) is float64, from 1 − p in double (summed in double: N can be 10⁵).  ``fp``,
    ``fn``, ``w`` are per feature.  The arithmetic of D is the fit's (``em.em_rows``), so
    the operands a fitted model predicts with are those of its last E-step.
    """
    dt = theta_t.dtype
    if noisy:
        p = theta_t * (1.0 - fp - fn)[:, None].astype(dt)
        p += fp[:, None].astype(dt)
    else:
        p = theta_t
    q = np.subtract(1, p)  # 1 − p
    D = np.divide(p, q, out=q)
    np.log(D, out=D)
    unit = bool(np.all(w == 1.0))
    if not unit:
        D *= w.astype(dt)[:, None]
    w64 = np.asarray(w, np.float64)
    c = np.zeros(theta_t.shape[1])
    step = max(1, BLOCK_ELEMS // max(theta_t.shape[1], 1))  # double temporaries of a few rows
    for r in range(0, theta_t.shape[0], step):
        lq = np.log(np.subtract(1, p[r : r + step], dtype=np.float64))
        c += lq.sum(axis=0) if unit else w64[r : r + step] @ lq
    return D, c


# --------------------------------------------------------------------------------------------
# Block-wise E-step and M-step statistics: the row blocks run on a thread pool and their
# results add up.
# --------------------------------------------------------------------------------------------


def gather_by_feature(n_views: int, n_features: int, M: int, itemsize: int) -> bool:
    """Whether the E-step's gather X @ D runs feature by feature (over Xᵀ's rows) rather than
    view by view.  The two add each view's terms in the same order (features ascending), so
    they give the same bits; only the memory traffic differs.  View by view reads a row of D
    per set bit from all of D; feature by feature reads D once, in order, and adds each row
    into the rows of L (views × M) that have the bit: faster while L is the smaller and stays
    in the last-level cache (measured on 2,000 × 20,000 bits, M = 200: 3.5x in float64, 3x
    in float32 at 10,000 × 50,000, M = 500; slower than view by view when views outnumber
    features, e.g. 968 views × 700 features)."""
    return n_views < n_features and n_views * M * itemsize <= GATHER_BY_FEATURE_BYTES


def e_step_block(
    Xc: sp.csr_matrix, D: np.ndarray, offset: np.ndarray, want_resp: bool = True, nk=None, DbgT=None, XTc=None
):
    """E-step of eq. 3 on a block of views.

    Returns ``(resp, log_norm)``: responsibilities Z (n_c × M) and log Σ_j α_j P(x|Θ_j) per
    view (float64).  ``offset`` is c + log α (M,).  With ``want_resp=False`` returns
    ``(L, None)``, the log joint per component, instead.  ``XTc``: the block's transpose as
    CSR (optional), for the feature-major gather (``gather_by_feature``).

    The views are normalised a few hundred rows at a time, so each row block of L is still
    in cache when it is exponentiated (and, view-major, gathered just before).
    """
    n_c, M = Xc.shape[0], D.shape[1]
    dt = np.result_type(D.dtype, np.float32)
    by_feature = XTc is not None and gather_by_feature(n_c, D.shape[0], M, dt.itemsize)
    if by_feature:
        out = XTc.T @ D  # the sparse gather, feature-major: the cost of an iteration
        if out.dtype != dt:
            out = out.astype(dt)
    else:
        out = np.empty((n_c, M), dtype=dt)
    off = offset.astype(out.dtype)
    log_norm = None if not want_resp else np.empty(n_c)
    step = max(16, BLOCK_ELEMS * 4 // max(M, 1))
    # exp of a double far below the row maximum takes a slow path (subnormal results);
    # clipping there changes nothing (e^-700 is far below any responsibility kept).
    lo = -700.0 if out.dtype == np.float64 else -103.0
    for s in range(0, n_c, step):
        e = min(s + step, n_c)
        L = out[s:e]
        if not by_feature:
            L[...] = Xc[s:e] @ D  # sparse gather, view-major
        if nk is None:
            L += off
        else:  # a sparse Θ's background, bits per block × its D (rank B), summed in double
            L += (nk[s:e] @ DbgT + offset).astype(L.dtype, copy=False)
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


# --------------------------------------------------------------------------------------------
# Sparse Θ: cost linear in the nonzeros (issue 12).  With the MAP M-step and a per-block prior
# (mean_prior_strength 0), a feature that component j's statistics never touched (S_dj = 0 in
# every iteration so far) has θ_dj = f(N_j, block): one background value per (component, block).
# Θ is then the stored entries plus that background, and log P(x | Θ_j) of eq. 1 is
#   c_j + Σ_b n_b(x)·Dbg_jb + Σ_{d ∈ x, stored} ΔD_dj,
# a per-component constant, a per-block count term, and a sparse × sparse product.
# --------------------------------------------------------------------------------------------


@dataclass
class SparseTheta:
    """Θ (N × M) as stored entries ``T`` (feature-major CSR, float64) plus ``bg`` (M × B), the
    value of every entry not stored, per component and block (``ids``: block of each feature)."""

    T: sp.csr_matrix
    bg: np.ndarray
    ids: np.ndarray

    def dense(self, dtype=np.float64) -> np.ndarray:
        """Θ as a dense N × M array (only for sizes where that fits)."""
        out = np.ascontiguousarray(self.bg[:, self.ids].T, dtype=dtype)
        rows = np.repeat(np.arange(self.T.shape[0]), np.diff(self.T.indptr))
        out[rows, self.T.indices] = self.T.data
        return out

    @classmethod
    def from_dense(cls, theta_t: np.ndarray, ids: np.ndarray, n_blocks: int) -> SparseTheta:
        """Θ with every entry stored and a background no entry uses (for tests and conversions)."""
        N, M = theta_t.shape
        T = sp.csr_matrix(np.asarray(theta_t, np.float64))
        if T.nnz != N * M:  # θ ≥ THETA_EPS > 0: every entry is nonzero, none is dropped
            raise DataError("theta holds zeros", hint="theta must lie in (0, 1)")
        return cls(T=T, bg=np.full((M, n_blocks), 0.5), ids=np.asarray(ids, np.int32))


@dataclass
class SparseOperands:
    """log P(x | Θ_j) = c_j + Σ_b n_b(x)·Dbg_jb + (x @ dD)_j for a ``SparseTheta``."""

    dD: sp.csr_matrix  # N × M on the stored pattern: D_dj − Dbg_{j, block(d)}
    Dbg: np.ndarray  # M × B: w_b (log p − log(1 − p)) of the background
    c: np.ndarray  # M: Σ_d w_d log(1 − p_dj), float64

    def dense(self, ids: np.ndarray, dtype) -> np.ndarray:
        """D (N × M) with log P(x | Θ_j) = (x @ D)_j + c_j, as ``loglik_operands`` gives it."""
        N, M = self.dD.shape
        out = np.ascontiguousarray(self.Dbg.T, dtype=dtype)[ids]
        rows = np.repeat(np.arange(N), np.diff(self.dD.indptr))
        out[rows, self.dD.indices] += self.dD.data.astype(out.dtype)
        return out

    def constant_bound(self) -> tuple[float, np.ndarray]:
        """(max_j c_j, max_j Dbg_jb per block): bounds the log-likelihood of a component that
        shares no stored bit with a view (used with the log weights added to c)."""
        return float(self.c.max()), self.Dbg.max(axis=0)


def feature_major(tops: TruncatedOperands) -> SparseOperands:
    """The feature-major ``SparseOperands`` of component-major truncated operands (transposed
    once: the fit builds its candidate index from them at the first E-step only)."""
    if tops.ops is None:
        tops.ops = SparseOperands(dD=tops.dDT.T.tocsr(), Dbg=tops.Dbg, c=tops.c)
    return tops.ops


def block_onehot(ids: np.ndarray, n_blocks: int) -> sp.csr_matrix:
    """N × B indicator of each feature's block: X @ it counts a view's bits per block."""
    N = ids.size
    return sp.csr_matrix((np.ones(N), (np.arange(N), ids)), shape=(N, n_blocks))


def sparse_operands(st: SparseTheta, fp_b, fn_b, w_b, noisy: bool) -> SparseOperands:
    """The E-step operands of a sparse Θ through the channel and block weights (as
    ``loglik_operands``; ``fp_b``, ``fn_b``, ``w_b`` are per block)."""
    T, ids = st.T, st.ids
    M, nb = st.bg.shape
    fp_b, fn_b, w_b = (np.asarray(v, np.float64) for v in (fp_b, fn_b, w_b))
    keep_b = 1.0 - fp_b - fn_b
    rows = np.repeat(np.arange(T.shape[0]), np.diff(T.indptr))
    cols = T.indices
    bid = ids[rows]
    p = fp_b[bid] + T.data * keep_b[bid] if noisy else T.data.copy()
    lq = np.log1p(-p)
    lp = np.log(p, out=p)
    pbg = fp_b[None, :] + st.bg * keep_b[None, :] if noisy else st.bg.copy()
    lqbg = np.log1p(-pbg)
    Dbg = w_b[None, :] * (np.log(pbg) - lqbg)
    wd = w_b[bid]
    d = wd * (lp - lq)
    d -= Dbg[cols, bid]
    dD = sp.csr_matrix((d, cols.copy(), T.indptr.copy()), shape=T.shape)
    cnt = np.bincount(cols * nb + bid, minlength=M * nb).reshape(M, nb)
    width = np.bincount(ids, minlength=nb).astype(np.float64)
    c = ((width[None, :] - cnt) * lqbg) @ w_b + np.bincount(cols, weights=wd * lq, minlength=M)
    return SparseOperands(dD=dD, Dbg=Dbg, c=c)


def sparse_log_joint(Xc: sp.csr_matrix, nk: np.ndarray, ops: SparseOperands, offset: np.ndarray):
    """log α_j + log P(x_k | Θ_j) on the (view, component) pairs that share a stored bit.

    Returns ``(C, L)``: ``C`` the n_c × M CSR pattern of those pairs and ``L`` their
    values in C's entry order; every other pair's value is the closed form
    offset_j + nk_k · Dbg_j.  ``nk`` (n_c × B): the views' bits per block.
    """
    C = (Xc @ ops.dD).tocsr()  # a product's CSR: one entry per pair, unsorted within a row
    r = np.repeat(np.arange(C.shape[0]), np.diff(C.indptr))
    j = C.indices
    L = C.data + offset[j]
    if nk.shape[1] == 1:
        L += nk[r, 0] * ops.Dbg[j, 0]
    else:
        L += np.einsum("ij,ij->i", nk[r], ops.Dbg[j])
    return C, L


# A component whose closed-form log joint lies this far below a view's best stored one
# contributes less than e^-40 of the view's likelihood: below double precision's 1e-16.
REMAINDER_GAP = 40.0


# Pairs below the view's best by more than this are left out of Z: e^-50 ≈ 2·10⁻²², far below
# any responsibility ``resp_truncate`` keeps, and below double precision in N_j.
RESP_GAP = 50.0

# Pairs (view, component) held at once by a sparse E-step: the temporaries stay ~0.5 GB.
PAIRS_PER_PASS = 1 << 22


def sparse_e_step_block(Xc: sp.csr_matrix, nk: np.ndarray, ops: SparseOperands, offset: np.ndarray):
    """E-step of eq. 3 on a block of views with a sparse Θ.

    Returns ``(resp, log_norm)``: responsibilities as n_c × M CSR and log Σ_j α_j P(x|Θ_j) per
    view.  Only the pairs that share a stored bit are computed (``sparse_log_joint``), a
    bounded number at a time.  The components that share none with a view are bounded by
    max_j offset_j + nk · max_j Dbg_j; when that bound (times M) lies ``REMAINDER_GAP`` nats
    below the view's best pair they are left out — exactly, to double precision — else the
    view's whole row is computed in closed form.  Pairs more than ``RESP_GAP`` nats below
    the view's best are dropped from ``resp`` (not from ``log_norm``).
    """
    n_c, M = Xc.shape[0], offset.size
    # Pairs each view can form: the sum of its bits' stored-entry counts (an upper bound).
    per_view = Xc @ np.diff(ops.dD.indptr).astype(np.float64)
    cum = np.cumsum(per_view)
    log_norm = np.empty(n_c)
    parts = []
    s = 0
    while s < n_c:
        e = int(np.searchsorted(cum, (cum[s - 1] if s else 0.0) + PAIRS_PER_PASS, side="right"))
        e = min(max(e, s + 1), n_c)
        rr, cc, vv, ln = _sparse_e_rows(Xc[s:e], nk[s:e], ops, offset)
        log_norm[s:e] = ln
        parts.append((rr + s, cc, vv))
        s = e
    rr, cc, vv = (np.concatenate([p[i] for p in parts]) for i in range(3))
    R = sp.csr_matrix((vv, (rr, cc)), shape=(n_c, M))
    return R, log_norm


def _sparse_e_rows(Xc, nk, ops, offset):
    """``sparse_e_step_block`` on a few rows: (rows, columns, responsibilities, log norm)."""
    n_c, M = Xc.shape[0], offset.size
    C, L = sparse_log_joint(Xc, nk, ops, offset)
    cnt = np.diff(C.indptr)
    r = np.repeat(np.arange(n_c), cnt)
    mx = np.full(n_c, -np.inf)
    has = np.flatnonzero(cnt)
    if has.size:
        mx[has] = np.maximum.reduceat(L, C.indptr[:-1][has])
    G, H = float(offset.max()), ops.Dbg.max(axis=0)
    bound = G + nk @ H + np.log(M)
    full = bound > mx - REMAINDER_GAP
    L -= mx[r]
    E = np.exp(L)
    sm = np.zeros(n_c)
    if has.size:
        sm[has] = np.add.reduceat(E, C.indptr[:-1][has])
    with np.errstate(divide="ignore"):
        log_norm = np.log(sm) + mx
    keep = (L > -RESP_GAP) & ~full[r]
    out_r, out_c, out_v = [r[keep]], [C.indices[keep]], [E[keep] / sm[r[keep]]]
    rows_full = np.flatnonzero(full)
    step = max(1, BLOCK_ELEMS * 4 // max(M, 1))
    for s in range(0, rows_full.size, step):
        idx = rows_full[s : s + step]
        Lf = offset[None, :] + nk[idx] @ ops.Dbg.T
        Lf += C[idx].toarray()  # the pairs' stored-bit sums (C holds them without the constants)
        m = Lf.max(axis=1, keepdims=True)
        Lf -= m
        big = Lf > -RESP_GAP
        np.maximum(Lf, -700.0, out=Lf)
        np.exp(Lf, out=Lf)
        tot = Lf.sum(axis=1, keepdims=True)
        Lf /= tot
        log_norm[idx] = (np.log(tot) + m).ravel()
        rr, cc = np.nonzero(big)
        out_r.append(idx[rr])
        out_c.append(cc)
        out_v.append(Lf[rr, cc])
    rr, cc, vv = (np.concatenate(a) for a in (out_r, out_c, out_v))
    return rr, cc, vv, log_norm


def _counts_and_kept(R: sp.csr_matrix, truncate: float):
    """(N_j of every responsibility, R without the entries at or below ``truncate``)."""
    Nk = np.bincount(R.indices, weights=R.data, minlength=R.shape[1])
    if truncate > 0 and R.nnz:
        R = R.copy()
        R.data[R.data <= truncate] = 0.0
        R.eliminate_zeros()
    return Nk, R


def sparse_stats_block(XTc: sp.csr_matrix, R: sp.csr_matrix, truncate: float):
    """(N_j, S = Σ_k x_k z_kjᵀ as N × M CSR) from sparse responsibilities; the entries at or
    below ``truncate`` count in N_j but are left out of S (as ``stats_block``)."""
    Nk, R = _counts_and_kept(R, truncate)
    S = (XTc @ R).tocsr()
    S.sum_duplicates()
    S.sort_indices()
    return Nk, S


def sparse_stats_components(Xc: sp.csr_matrix, R: sp.csr_matrix, truncate: float):
    """``sparse_stats_block`` component-major, the truncated fit's layout: (N_j, Sᵀ = Σ_k z_kj
    x_k as M × N CSR, canonical) from the block's views ``Xc``.  Each entry is the same sum in
    the same order (views ascending) as there; a row of Sᵀ holds the bits of the views a
    component explains, so its accumulator is one of N and its sort a row's."""
    Nk, R = _counts_and_kept(R, truncate)
    ST = (R.T.tocsr() @ Xc).tocsr()
    ST.sum_duplicates()
    ST.sort_indices()
    return Nk, ST


def sparse_chunk_job(Xc, XTc, nk, ops, offset, truncate):
    """One chunk's E-step and statistics: (Σ log norm, N_j, S).  Module-level, so a dask
    worker can run it on its scattered chunk with the broadcast operands."""
    R, ln = sparse_e_step_block(Xc, nk, ops, offset)
    Nk, S = sparse_stats_block(XTc, R, truncate)
    return float(ln.sum()), Nk, S


def dense_chunk_job(Xc, XTc, nk, ops, offset, truncate):
    """The dense path's chunk job (``e_step_block`` + ``stats_block``), for the same map-reduce."""
    R, ln = e_step_block(Xc, ops, offset, XTc=XTc)
    Nk, S = stats_block(XTc, R, truncate)
    return float(ln.sum()), Nk, S


@dataclass
class DeltaOperands:
    """A sparse Θ's operands for the dense gather: ``dD`` dense (N × M, zero off the stored
    pattern) and the background's ``DbgT`` (B × M); log P(x | Θ_j) − c_j = x @ dD + nk · Dbg_j."""

    dD: np.ndarray
    DbgT: np.ndarray


def delta_chunk_job(Xc, XTc, nk, ops, offset, truncate):
    """The chunk job of a sparse Θ gathered from a dense ``DeltaOperands.dD``."""
    R, ln = e_step_block(Xc, ops.dD, offset, nk=nk, DbgT=ops.DbgT, XTc=XTc)
    Nk, S = stats_block(XTc, R, truncate)
    return float(ln.sum()), Nk, S


def truncated_chunk_job(Xc, XTc, nk, ops, offset, truncate, cand):
    """The chunk job of the truncated E-step (``truncated``): exact on each view's
    candidate components ``cand``, zero elsewhere; Sᵀ component-major (``sparse_stats_components``)."""
    R, ln = truncated_e_step_block(Xc, nk, ops, offset, cand)
    Nk, S = sparse_stats_components(Xc, R, truncate)
    return float(ln.sum()), Nk, S


def truncated_shrink_job(Xc, XTc, nk, ops, offset, truncate, cand):
    """``truncated_chunk_job`` that also returns the support of its responsibilities (the
    pairs within ``RESP_GAP`` of each view's best), the next iteration's candidates."""
    R, ln = truncated_e_step_block(Xc, nk, ops, offset, cand)
    Nk, S = sparse_stats_components(Xc, R, truncate)
    return float(ln.sum()), Nk, S, sp.csr_matrix((np.ones(R.nnz), R.indices, R.indptr), shape=R.shape)


def _row_softmax(L: sp.csr_matrix, gap: float = RESP_GAP) -> sp.csr_matrix:
    """exp(L − log Σ_row exp L) on a CSR pattern (every row non-empty), dropping entries more
    than ``gap`` nats below their row's best."""
    L = L.tocsr()
    cnt = np.diff(L.indptr)
    r = np.repeat(np.arange(L.shape[0]), cnt)
    mx = np.maximum.reduceat(L.data, L.indptr[:-1]) if L.nnz else np.zeros(0)
    E = np.exp(L.data - mx[r])
    sm = np.add.reduceat(E, L.indptr[:-1]) if L.nnz else np.zeros(0)
    keep = L.data - mx[r] > -gap
    return sp.csr_matrix((E[keep] / sm[r[keep]], (r[keep], L.indices[keep])), shape=L.shape)


def sparse_start_stats(XTc: sp.csr_matrix, R, truncate: float):
    """Statistics of a starting Z (dense or sparse rows of one chunk)."""
    R = sp.csr_matrix(R, dtype=np.float64)
    R.eliminate_zeros()
    return sparse_stats_block(XTc, R, truncate)


def sparse_start_stats_components(Xc: sp.csr_matrix, R, truncate: float):
    """``sparse_start_stats`` component-major (``sparse_stats_components``) from the chunk's views."""
    R = sp.csr_matrix(R, dtype=np.float64)
    R.eliminate_zeros()
    return sparse_stats_components(Xc, R, truncate)


class Chunks:
    """A view matrix cut into row blocks (with each block's transpose) for threaded steps.

    ``e_stats`` runs a chunk job (``sparse_chunk_job`` / ``dense_chunk_job``) on every block
    with the iteration's operands; ``DaskChunks`` runs the same jobs on a dask cluster.
    """

    def __init__(self, X: sp.csr_matrix, n_threads: int, with_transpose: bool, ids=None, n_blocks: int = 1):
        n = X.shape[0]
        k = max(1, min(n_threads, n))
        edges = np.concatenate([[0], np.cumsum([len(a) for a in np.array_split(np.arange(n), k)])])  # as np.array_split
        self.edges = edges
        self.blocks = [X[a:b] for a, b in zip(edges[:-1], edges[1:])]
        self.T = [b.T.tocsr() for b in self.blocks] if with_transpose else None
        # Bits per block of every view: the count term of the sparse log-likelihood.
        if ids is not None:
            onehot = block_onehot(ids, n_blocks)
            self.nk = [np.asarray((b @ onehot).toarray(), np.float64) for b in self.blocks]
        else:
            self.nk = [None] * len(self.blocks)
        self.n_threads = k
        self.pool = ThreadPoolExecutor(k) if k > 1 else None
        # The truncated E-step's per-block state: the start's rows and the candidate sets.
        self.start = None
        self.cand = None

    def map(self, fn, *iters):
        if self.pool is None:
            return [fn(*a) for a in zip(*iters)]
        return list(self.pool.map(fn, *iters))

    def split_rows(self, R):
        """A view-row matrix (dense or sparse) cut at the blocks' edges."""
        return [R[a:b] for a, b in zip(self.edges[:-1], self.edges[1:])]

    def e_stats(self, job, ops, offset, truncate, extra=None):
        """``job(Xc, XTc, nk, ops, offset, truncate[, extra_i])`` on every block, results in
        block order (``extra``: one more argument per block, e.g. its candidate sets)."""
        if extra is not None:
            return self.map(
                lambda Xc, XTc, nk, e: job(Xc, XTc, nk, ops, offset, truncate, e), self.blocks, self.T, self.nk, extra
            )
        return self.map(lambda Xc, XTc, nk: job(Xc, XTc, nk, ops, offset, truncate), self.blocks, self.T, self.nk)

    def close(self):
        if self.pool is not None:
            self.pool.shutdown()


def _run_on_chunk(chunk, job, ops, offset, truncate, *extra):
    Xc, XTc, nk = chunk
    return job(Xc, XTc, nk, ops, offset, truncate, *extra)


def _add_results(a, b):
    """Two chunks' (Σ log norm, N_j, S) added: the reduce of the map-reduce."""
    S = a[2] + b[2] if sp.issparse(a[2]) and sp.issparse(b[2]) else add_stats([(a[1], a[2]), (b[1], b[2])])[1]
    return a[0] + b[0], a[1] + b[1], S


class DaskChunks(Chunks):
    """``Chunks`` whose E-step and statistics run as tasks on a dask.distributed ``Client``.

    The view blocks (with their transposes and per-block counts) are scattered to the workers
    once per fit; each iteration broadcasts its operands, runs one task per block (the E-step
    on the workers) and adds the blocks' statistics pairwise on the workers (the reduce), so
    the client receives one (Σ log norm, N_j, S) for the M-step.  The M-step's threaded row
    passes stay local (``map``).
    """

    def __init__(self, X, client, n_threads, with_transpose, ids=None, n_blocks=1, n_chunks=None):
        n_workers = max(1, len(client.scheduler_info().get("workers", {})))
        super().__init__(X, n_chunks or 2 * n_workers, with_transpose, ids, n_blocks)
        self.client = client
        self.chunk_futures = client.scatter(list(zip(self.blocks, self.T, self.nk)))
        k = max(1, min(n_threads, X.shape[0]))
        if self.pool is not None:
            self.pool.shutdown()
        self.pool = ThreadPoolExecutor(k) if k > 1 else None
        self.n_threads = k

    def e_stats(self, job, ops, offset, truncate, extra=None):
        c = self.client
        ops_f = c.scatter(ops, broadcast=True)
        off_f = c.scatter(offset, broadcast=True)
        if extra is None:
            parts = [c.submit(_run_on_chunk, ch, job, ops_f, off_f, truncate, pure=False) for ch in self.chunk_futures]
        else:
            # The per-block extra (candidate sets) is fixed for a fit: scattered once.
            if getattr(self, "_extra", (None, None))[0] is not extra:
                self._extra = (extra, c.scatter(list(extra)))
            parts = [
                c.submit(_run_on_chunk, ch, job, ops_f, off_f, truncate, e, pure=False)
                for ch, e in zip(self.chunk_futures, self._extra[1])
            ]
        # Pairwise reduce on the workers, in block order (a fixed order: the sums are reproducible).
        while len(parts) > 1:
            nxt = [c.submit(_add_results, a, b, pure=False) for a, b in zip(parts[::2], parts[1::2])]
            if len(parts) % 2:
                nxt.append(parts[-1])
            parts = nxt
        out = parts[0].result()
        del parts, ops_f, off_f
        return [out]

    def close(self):
        super().close()
        self.client.cancel(self.chunk_futures)
        self.chunk_futures = []  # the last references: the workers drop the blocks


def start_responsibilities(X: sp.csr_matrix, M: int, rng, kind: str, dt, *, sparse: bool = False):
    """A starting Z (views × M) of kind ``views`` (one component per view), ``random``, or
    ``kmeans++`` (seeding on Hamming distance, then a hard assignment to the nearest seed).
    ``sparse``: the hard starts as CSR (the identity of ``views`` would be n² dense)."""
    n = X.shape[0]
    if kind == "views":
        return sp.identity(n, dtype=dt, format="csr") if sparse else np.eye(n, dtype=dt)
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
    # A seed is always its own nearest seed.
    assign[seeds] = np.arange(M)
    if sparse:
        return sp.csr_matrix((np.ones(n, dtype=dt), (np.arange(n), assign)), shape=(n, M))
    R = np.zeros((n, M), dtype=dt)
    R[np.arange(n), assign] = 1.0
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
    # The sparse Θ path (``SparseTheta``): per-block channel, weights and block of each feature.
    sparse: bool = False
    gather_dense: bool = True  # the E-step gathers from a dense D (else from the stored pairs)
    truncated: bool = False  # the truncated E-step on candidate components (``truncated``)
    ids: np.ndarray | None = None
    fp_b: np.ndarray | None = None
    fn_b: np.ndarray | None = None
    w_b: np.ndarray | None = None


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
    noise : "estimated" (fp, fn per block from reference views ``noise_lag`` apart), "fixed", or "none".
    false_positive, false_negative : channel rates for ``fixed`` (scalars or {block: rate});
        ``false_positive`` also bounds the estimate for ``estimated``.
    noise_per_bit : block label patterns (``fnmatch``) whose false-positive rate is per bit,
        the block's rate times the bit's reference frequency over the block's mean
        (``channel_groups``); empty = one rate per block.
    weighting : "none" or "per-bit" (block weights of the fitted log-likelihood).
    resp_truncate : responsibilities below this are dropped from the M-step statistics.
    threads : worker threads for the sparse products (0 = all cores).
    precision : "auto" (float64 while N·M ≤ 4·10⁶, else float32), "float32" or "float64":
        the dense Θ's.  A sparse Θ is float64; this is the precision of its dense D's gather
        (auto: float32).
    storage : "auto", "dense" or "sparse": Θ as an N × M array, or as ``SparseTheta`` (stored
        entries plus a background per component and block), where the cost of an iteration
        and of eq. 4 grows with the nonzeros of the FIM and of Z.  The sparse form is exact
        for MAP-EM with ``mean_prior_strength`` 0; ``auto`` takes it there when M > 64.  The
        M-step then costs O(stored entries); the E-step gathers from a dense D while N·M ≤
        ``GATHER_DENSE_ELEMS`` and from the pairs that share a stored bit beyond.
    e_step : "auto", "exact" or "truncated": with a sparse Θ, the E-step over every pair that
        shares a stored bit, or the truncated one over ``candidates`` components per view,
        found once per fit by an inverted index capped at ``postings`` components per
        feature (``bmmplace.model.truncated``: linear in the views).  ``auto``: truncated
        from ``TRUNCATE_AUTO_COMPONENTS`` components on.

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
        noise_lag=_DEFAULTS.noise_lag,
        noise_per_bit=tuple(_DEFAULTS.noise_per_bit),
        weighting="none",
        resp_truncate=_DEFAULTS.resp_truncate,
        threads=_DEFAULTS.threads,
        precision=_DEFAULTS.precision,
        storage=_DEFAULTS.storage,
        e_step=_DEFAULTS.e_step,
        candidates=_DEFAULTS.candidates,
        postings=_DEFAULTS.postings,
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
        self.noise_lag = noise_lag
        self.noise_per_bit = noise_per_bit
        self.weighting = weighting
        self.resp_truncate = resp_truncate
        self.threads = threads
        self.precision = precision
        self.storage = storage
        self.e_step = e_step
        self.candidates = candidates
        self.postings = postings
        self.verbose = verbose
        self._ops = None

    # ---------------------------------------------------------------- checks
    def _check_params(self, n_views: int) -> int | str:
        for key, val, allowed in (
            ("noise", self.noise, NOISE),
            ("weighting", self.weighting, WEIGHTING),
            ("init", self.init, INIT),
            ("precision", self.precision, PRECISION),
            ("storage", self.storage, STORAGE),
            ("e_step", self.e_step, E_STEP),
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
        if self.storage == "sparse" and not self._sparse_exact():
            raise ConfigError(
                f"model.storage sparse is exact only for method em with mean_prior_strength 0 "
                f"(here method {self.method}, mean_prior_strength {self.mean_prior_strength})",
                hint="set model.storage to auto",
            )
        pats = self.noise_per_bit
        if isinstance(pats, str) or not all(isinstance(x, str) for x in (pats or ())):
            raise ConfigError(
                f"model.noise_per_bit must be a list of block names or patterns, not {pats!r}",
                hint="e.g. model.noise_per_bit [laser/shape, 'camera*/sift'], or [] for none",
            )
        for key in ("candidates", "postings", "noise_lag"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"model.{key} must be a positive integer, not {v!r}", hint=f"e.g. model.{key} 32")
        if self.e_step == "truncated" and self.storage == "dense":
            raise ConfigError(
                "model.e_step truncated needs the sparse Θ, but model.storage is dense",
                hint="set model.storage to auto or sparse",
            )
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

    def _sparse_exact(self) -> bool:
        """Whether this method's Θ has the sparse form (a background per component and block)."""
        return False

    def _sparse_for(self, M: int, N: int) -> bool:
        if self.storage == "auto" and self.e_step == "truncated":
            return self._sparse_exact()  # the truncated E-step works on the sparse Θ only
        if self.storage == "auto":
            # The sparse form pays off once the dense Θ is large: dense was faster on killian
            # (1,936 views × ~700 features: 27 s vs 38 s for train-em) and on the sample, sparse
            # at 4,000 views × 20,000 features (4.4 vs 9.7 s an iteration, scripts/bench_scale.py).
            return self._sparse_exact() and M > 64 and N * M > SPARSE_AUTO_ELEMENTS
        return self.storage == "sparse"

    def _check_bic(self) -> None:
        raise ConfigError(
            f"model.n_components bic is a model selection for method em, not {self.method}",
            hint="give model.n_components a number or views",
        )

    # ---------------------------------------------------------------- fitting
    def fit(self, X, blocks=None, *, initial_resp=None, client=None):
        """Fit on ``X`` (reference views × features, in sequence order); returns self.

        ``blocks``: one block label per feature column (e.g. ``laser/lines``), or None.
        ``initial_resp``: an explicit starting Z (views × M, dense or sparse), overriding ``init``.
        ``client``: a ``dask.distributed.Client``; the E-step and the M-step statistics of each
        chunk of views then run as tasks on its workers (map), their sums are formed there
        (reduce) and the M-step runs here on the reduced statistics (``DaskChunks``).  The
        result equals the local one up to the order of floating-point sums.
        Nothing on ``self`` changes until the best start is known.
        """
        X = as_binary_csr(X)
        _check_fit_input(X)
        n, N = X.shape
        M = self._check_params(n)
        labels, of_feature = block_ids(blocks, N)
        feature_mean = np.asarray(X.mean(axis=0)).ravel()
        fp_b, fn_b = self._noise_rates(X, labels, of_feature)
        # The channel's groups (``channel_groups``): the blocks, or finer where fp is per bit.
        # Everything below the labels — the channel, Θ's background, D's block terms — is per group.
        of_group, group_block, fp_g, fn_g = channel_groups(
            X,
            of_feature,
            labels,
            fp_b,
            fn_b,
            tuple(self.noise_per_bit or ()) if self.noise != "none" else (),
            self._per_block(self.false_positive, "false_positive", labels) if self.noise == "estimated" else fp_b,
        )
        w_b = self._fit_block_weights(labels, of_feature, N)
        a, b = self._prior_from(feature_mean)
        sparse = M != "bic" and self._sparse_for(M, N)
        truncated = sparse and (self.e_step == "truncated" or (self.e_step == "auto" and M >= TRUNCATE_AUTO_COMPONENTS))
        if self.e_step == "truncated" and not sparse:
            raise ConfigError(
                f"model.e_step truncated needs the sparse Θ, which this fit does not use "
                f"(method {self.method}, mean_prior_strength {self.mean_prior_strength}, storage {self.storage})",
                hint="set model.e_step to auto, or model.storage to sparse",
            )
        gather_dense = (not sparse or N * M <= GATHER_DENSE_ELEMS) and not truncated
        # The dtype of X and of a dense D (a sparse Θ's own arithmetic is float64).
        dt = self._choose_dtype(N, n if M == "bic" else M, sparse) if gather_dense else np.dtype(np.float64)
        setup = FitSetup(
            dtype=dt,
            fp=fp_g[of_group],
            fn=fn_g[of_group],
            w=w_b[of_feature],
            a=a,
            b=b,
            noisy=bool(np.any(fp_b > 0) or np.any(fn_b > 0)),
            sparse=sparse,
            gather_dense=gather_dense,
            truncated=truncated,
            ids=of_group,
            fp_b=np.asarray(fp_g, float),
            fn_b=np.asarray(fn_g, float),
            w_b=np.asarray(w_b, float)[group_block],
        )
        rng = np.random.default_rng(self.random_state)
        n_threads = self.threads or os.cpu_count() or 1
        ids = of_group if sparse else None
        if client is not None:
            chunks = DaskChunks(X.astype(dt), client, n_threads, True, ids, group_block.size)
        else:
            chunks = Chunks(X.astype(dt), n_threads, with_transpose=True, ids=ids, n_blocks=group_block.size)
        log.info(
            "fitting %s components on %d views × %d features: %s Θ, %d chunk(s)%s",
            M,
            n,
            N,
            (
                f"sparse, truncated to {self.candidates} candidates"
                if truncated
                else "sparse, pairs"
                if not gather_dense
                else f"sparse, dense {dt} D"
            )
            if sparse
            else f"dense {dt}",
            len(chunks.blocks),
            " on a dask cluster" if client is not None else "",
        )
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
        self.channel_of_feature_, self.channel_block_ = of_group, group_block
        self.channel_fp_, self.channel_fn_ = np.asarray(fp_g, float), np.asarray(fn_g, float)
        self.block_weights_ = np.asarray(w_b, float)
        if selection is not None:
            self.bic_candidates_, self.bic_values_ = selection
        self.lower_bound_ = float(best["lb"])
        self.lower_bounds_ = np.asarray(best["lbs"], float)
        self.n_iter_ = int(best["n_iter"])
        self.iter_times_ = np.asarray(best["times"], float)  # seconds per M-step + E-step
        self.converged_ = bool(best["converged"])
        self.counts_ = np.asarray(best["params"]["Nk"], float)
        for stale in ("_theta_t", "_sparse_theta"):
            self.__dict__.pop(stale, None)
        self._set_components(best["params"], dt)
        self._ops = None
        self.search_recall_ = float("nan")
        self.search_kind_ = "exact"
        if sparse and (self.e_step == "truncated" or (self.e_step == "auto" and M >= TRUNCATE_AUTO_COMPONENTS)):
            self.search_kind_, self.search_recall_ = self._search_check(X)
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

    def _choose_dtype(self, N, M, sparse: bool = False):
        if self.precision == "float32":
            return np.dtype(np.float32)
        if self.precision == "float64":
            return np.dtype(np.float64)
        if sparse:
            # A sparse Θ, its M-step and the bound's sums are float64 whatever this says; only
            # the gather X @ D (and Z) is single precision, which halves its memory traffic.
            return np.dtype(np.float32)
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
            fp, fn = estimate_noise(X, ids, nb, false_positive=1.0, lag=self.noise_lag)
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
            if sp.issparse(initial_resp):
                R = sp.csr_matrix(initial_resp, dtype=setup.dtype)
                if not setup.sparse:
                    R = R.toarray()
            else:
                R = np.asarray(initial_resp, dtype=setup.dtype)
            if R.shape != (n, M):
                raise DataError(
                    f"initial_resp has shape {R.shape}, expected {(n, M)}",
                    hint="give one row per view and one column per component",
                )
        else:
            R = start_responsibilities(X, M, rng, self._init_kind(M, n), setup.dtype, sparse=setup.sparse)
        Rs = chunks.split_rows(R)
        if setup.truncated:
            chunks.start, chunks.cand = Rs, None  # candidates are searched at the first E-step
        if setup.truncated:  # the statistics component-major (M × N), as its M-step takes them
            tr = self.resp_truncate
            stats = add_stats(chunks.map(lambda Xc, r: sparse_start_stats_components(Xc, r, tr), chunks.blocks, Rs))
        elif setup.sparse:
            stats = add_stats(chunks.map(lambda T, r: sparse_start_stats(T, r, self.resp_truncate), chunks.T, Rs))
        else:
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
        if isinstance(D, TruncatedOperands):
            if chunks.cand is None:
                index = capped_index(feature_major(D).dD, int(self.postings))
                k = int(self.candidates)
                chunks.cand = chunks.map(
                    lambda Xc, nk, z0: candidate_sets(Xc, nk, D, offset, index, k, z0),
                    chunks.blocks,
                    chunks.nk,
                    chunks.start,
                )
                per = np.mean([np.diff(c.indptr).mean() for c in chunks.cand])
                log.info("truncated E-step: %.1f candidate components a view", per)
            if isinstance(chunks, DaskChunks):
                out = chunks.e_stats(truncated_chunk_job, D, offset, self.resp_truncate, chunks.cand)
            else:
                # The candidates shrink to the support of the responsibilities: a component
                # e^-50 below a view's best gives up less than 10^-21 of the view's likelihood,
                # and the views seldom return to one they left (Lücke's truncated EM updates
                # K_n only towards higher free energy; this drops only what is negligible).
                out = chunks.e_stats(truncated_shrink_job, D, offset, self.resp_truncate, chunks.cand)
                chunks.cand = [o[3] for o in out]
            ll = float(sum(o[0] for o in out))
            return (ll + extra) / n, add_stats([(o[1], o[2]) for o in out])
        job = (
            sparse_chunk_job
            if isinstance(D, SparseOperands)
            else delta_chunk_job
            if isinstance(D, DeltaOperands)
            else dense_chunk_job
        )
        out = chunks.e_stats(job, D, offset, self.resp_truncate)
        ll = float(sum(o[0] for o in out))
        stats = add_stats([(o[1], o[2]) for o in out])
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
        """Θ as M × N (a transposed view of the feature-major array; a sparse Θ is expanded)."""
        self._check_fitted()
        if self.sparse_theta_ is not None:
            return self.sparse_theta_.dense().T
        return self._theta_t.T

    @property
    def sparse_theta_(self) -> SparseTheta | None:
        """Θ as ``SparseTheta`` (stored entries and background) when fitted so, else None."""
        return getattr(self, "_sparse_theta", None)

    @property
    def _theta_dtype(self):
        return np.dtype(np.float64) if self.sparse_theta_ is not None else self._theta_t.dtype

    def _check_fitted(self):
        if not (hasattr(self, "_theta_t") or hasattr(self, "_sparse_theta")):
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

    def _channel_per_feature(self) -> tuple[np.ndarray, np.ndarray]:
        """(fp, fn) of every feature: its channel group's (``channel_groups``)."""
        return self.channel_fp_[self.channel_of_feature_], self.channel_fn_[self.channel_of_feature_]

    def _channel_onehot(self) -> sp.csr_matrix:
        """Features × channel groups indicator: X @ it counts a view's bits per group (the
        sparse Θ's closed form is per component and group)."""
        return block_onehot(self.channel_of_feature_, self.channel_block_.size)

    def channel_counts(self, X) -> np.ndarray:
        """Bits of each view per channel group (n × G, float64): the counts the sparse
        operands' background terms ``Dbg`` (M × G) take."""
        self._check_fitted()
        X = as_binary_csr(X, n_features=self.n_features_in_)
        return np.asarray((X @ self._channel_onehot()).toarray(), np.float64)

    def _operands_for(self, theta_t, block_weights):
        fp, fn = self._channel_per_feature()
        return loglik_operands(theta_t, fp, fn, self._block_weight_per_feature(block_weights), self._noisy)

    def sparse_operands(self, block_weights=None) -> SparseOperands:
        """The sparse log-likelihood operands of a sparse Θ (cached per block weights):
        log P(x | Θ_j) = c_j + Σ_b n_b(x)·Dbg_jb + (x @ dD)_j."""
        self._check_fitted()
        if self.sparse_theta_ is None:
            raise DataError("this model's Θ is dense", hint="fit with model.storage sparse")
        return self._cached_ops(block_weights)[0]

    def block_counts(self, X) -> np.ndarray:
        """Bits of each view per block (n × B, float64), in ``block_labels_`` order."""
        self._check_fitted()
        X = as_binary_csr(X, n_features=self.n_features_in_)
        return np.asarray((X @ block_onehot(self.block_of_feature_, self.block_labels_.size)).toarray(), np.float64)

    def _cached_ops(self, block_weights):
        key = None if block_weights is None else tuple(np.asarray(block_weights, float).tolist())
        if self._ops is None or self._ops[0] != key:
            if self.sparse_theta_ is not None:
                w = self.block_weights_ if block_weights is None else np.asarray(block_weights, float)
                self._block_weight_per_feature(block_weights)  # checks the shape
                D = sparse_operands(
                    self.sparse_theta_, self.channel_fp_, self.channel_fn_, w[self.channel_block_], self._noisy
                )
                c = D.c
            else:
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
        if isinstance(D, SparseOperands):
            return self._sparse_log_likelihood(X, D, off if mixing else c)
        out = np.empty((X.shape[0], D.shape[1]))
        step = 4096
        for s in range(0, X.shape[0], step):
            out[s : s + step] = X[s : s + step] @ D
        out += off if mixing else c
        return out

    def _sparse_log_likelihood(self, X, ops: SparseOperands, offset):
        """Eq. 1's terms from a sparse Θ: the closed form for every pair, plus the stored bits'
        sparse product; a few hundred views at a time, so the temporaries stay small."""
        n, M = X.shape[0], offset.size
        out = np.empty((n, M))
        onehot = self._channel_onehot()
        DbgT = np.ascontiguousarray(ops.Dbg.T)
        step = max(1, (1 << 22) // max(M, 1))
        for s in range(0, n, step):
            Xc = X[s : s + step]
            blk = out[s : s + step]
            nk = np.asarray((Xc @ onehot).toarray(), np.float64)
            np.matmul(nk, DbgT, out=blk)
            blk += offset
            C = (Xc @ ops.dD).tocoo()
            blk[C.row, C.col] += C.data  # one entry per (view, component): C is summed
        return out

    def theta_log_likelihood(self, X, theta, block_weights=None) -> np.ndarray:
        """log P(x | θ) for given Bernoulli vectors ``theta`` (N × k) through the model's channel."""
        self._check_fitted()
        X = as_binary_csr(X, n_features=self.n_features_in_)
        th = np.asarray(theta, dtype=self._theta_dtype)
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
        fp, fn = self._channel_per_feature()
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

    def truncated_search(self) -> bool:
        """Whether predictions search candidate components rather than visit every pair:
        ``e_step`` truncated, or auto with at least ``TRUNCATE_AUTO_COMPONENTS`` components
        where the fit's check found a reliable search (``search_kind_``, ``search_recall_``)."""
        self._check_fitted()
        if self.sparse_theta_ is None:
            return False
        e = getattr(self, "e_step", "auto")
        if e == "truncated":
            return True
        kind = getattr(self, "search_kind_", "exact")
        return e == "auto" and self.weights_.size >= TRUNCATE_AUTO_COMPONENTS and kind != "exact"

    def _search_check(self, X) -> tuple[str, float]:
        """(search, recall): the share of (evenly spaced) reference views, a share of their bits
        dropped, whose best component under the exact eq. 1 is among the candidates a search
        finds for them, for the capped index and, where that falls short of
        ``SEARCH_RECALL_MIN``, the low-rank search; the first that reaches it is chosen, else
        ``exact`` (e_step auto) or the better one with a warning (e_step truncated)."""
        n = X.shape[0]
        idx = np.unique(np.linspace(0, n - 1, min(n, SEARCH_CHECK_VIEWS)).astype(np.int64))
        Xs = as_binary_csr(X[idx], n_features=self.n_features_in_).copy()
        # Re-observations rather than the views themselves, whose own component is too easy
        # to find: each bit kept with probability 1 − SEARCH_CHECK_MISS (a fixed seed).
        keep = np.random.default_rng(0).random(Xs.nnz) >= SEARCH_CHECK_MISS
        Xs.data = keep.astype(Xs.data.dtype)
        Xs.eliminate_zeros()
        nk = np.asarray((Xs @ self._channel_onehot()).toarray(), np.float64)
        tried = {}
        best = None
        for kind in ("index", "low-rank"):
            self.search_kind_ = kind
            D, off, search, _ = self._search_ops(None)
            if best is None:
                R, _ = sparse_e_step_block(Xs, nk, D, off)
                best = np.asarray(R.argmax(axis=1)).ravel()
            K = candidate_sets(Xs, nk, D, off, search, int(self.candidates))
            hit = np.array([best[i] in K.indices[K.indptr[i] : K.indptr[i + 1]] for i in range(idx.size)])
            tried[kind] = float(hit.mean()) if hit.size else 0.0
            log.info(
                "the %s candidate search finds the best component of %.1f%% of %d reference views",
                kind,
                100 * tried[kind],
                idx.size,
            )
            if tried[kind] >= SEARCH_RECALL_MIN:
                return kind, tried[kind]
        kind = max(tried, key=tried.get)
        msg = (
            f"neither candidate search finds the best component of {SEARCH_RECALL_MIN:.0%} of {idx.size} "
            f"reference views (capped index {tried['index']:.1%}, low rank {tried['low-rank']:.1%}; "
            f"model.candidates {self.candidates}, model.postings {self.postings})"
        )
        if self.e_step == "truncated":
            warnings.warn(
                f"{msg}: eq. 4 will miss places; raise model.candidates, or set model.e_step to auto", stacklevel=3
            )
            self.search_kind_ = kind
            return kind, tried[kind]
        log.warning("%s: eq. 4 visits every (view, component) pair instead (slower, exact)", msg)
        self.search_kind_ = "exact"
        return "exact", tried[kind]

    def _search_ops(self, block_weights):
        """(SparseOperands, offset, search, TruncatedOperands) for the candidate search —
        the capped index (CSR) or a ``LowRankSearch``, after ``search_kind_`` — built once
        per block weights."""
        D, _, off = self._cached_ops(block_weights)
        if not isinstance(D, SparseOperands):
            raise DataError("this model's Θ is dense: it has no candidate search", hint="fit with model.storage sparse")
        kind = getattr(self, "search_kind_", "index")
        cached = getattr(self, "_search", None)
        if cached is None or cached[0] is not D or cached[1] != kind:
            if kind == "low-rank":
                search = LowRankSearch.build(D, self.channel_of_feature_)
            else:
                search = capped_index(D.dD, int(self.postings))
            self._search = (D, kind, search, TruncatedOperands.of(D))
        return D, off, self._search[2], self._search[3]

    def candidate_log_likelihood(self, X, block_weights=None, *, mixing: bool = True) -> sp.csr_matrix:
        """log α_j + log P(x | Θ_j) of each view on its ``candidates`` components found by the
        capped inverted index (``truncated``), as n × M CSR; every other pair is left out.

        The search and scoring cost O(bits × postings + candidates × stored entries) a view,
        whatever M: eq. 4 against 10⁵ places (``posterior.match_views_sparse``).
        """
        self._check_fitted()
        X = as_binary_csr(X, n_features=self.n_features_in_)
        D, off, index, tops = self._search_ops(block_weights)
        offset = off if mixing else D.c
        onehot = self._channel_onehot()
        parts = []
        for s in range(0, X.shape[0], 4096):
            Xc = X[s : s + 4096]
            nk = np.asarray((Xc @ onehot).toarray(), np.float64)
            K = candidate_sets(Xc, nk, D, offset, index, int(self.candidates))
            pr = np.repeat(np.arange(Xc.shape[0]), np.diff(K.indptr))
            L = pair_sums(Xc, tops.dDT, pr, K.indices) + offset[K.indices]
            L += np.einsum("ij,ij->i", nk[pr], D.Dbg[K.indices])
            parts.append(sp.csr_matrix((L, K.indices, K.indptr), shape=K.shape))
        if not parts:
            return sp.csr_matrix((0, off.size))
        return sp.vstack(parts, format="csr")

    def predict_proba_sparse(self, X, block_weights=None) -> sp.csr_matrix:
        """Responsibilities Z as CSR (n × M) without the pairs that are zero to double precision.

        With a sparse Θ only the (view, component) pairs sharing a stored bit are computed
        (``sparse_e_step_block``): memory linear in the nonzeros, where ``predict_proba``'s
        n × M would not fit (e.g. one component per view for 10⁵ views).  Under the truncated
        search (``truncated_search``) only each view's candidate components are, as in the fit.
        """
        self._check_fitted()
        D, _, off = self._cached_ops(block_weights)
        if not isinstance(D, SparseOperands):
            Z = sp.csr_matrix(self.predict_proba(X, block_weights))
            Z.eliminate_zeros()
            return Z
        if self.truncated_search():
            L = self.candidate_log_likelihood(X, block_weights)
            return _row_softmax(L)
        X = as_binary_csr(X, n_features=self.n_features_in_)
        onehot = self._channel_onehot()
        parts = []
        for s in range(0, X.shape[0], 8192):
            Xc = X[s : s + 8192]
            nk = np.asarray((Xc @ onehot).toarray(), np.float64)
            parts.append(sparse_e_step_block(Xc, nk, D, off)[0])
        return sp.vstack(parts, format="csr")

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
        st = self.sparse_theta_
        if st is not None:
            # The sparse Θ as CSR (feature-major) plus its background (M × B).
            theta = {
                "theta_data": st.T.data,
                "theta_indices": st.T.indices,
                "theta_indptr": st.T.indptr,
                "theta_background": st.bg,
            }
        else:
            theta = {"theta": np.ascontiguousarray(self.theta_, dtype=self._theta_t.dtype)}
        out = {
            **theta,
            "weights": np.asarray(self.weights_, float),
            "counts": np.asarray(self.counts_, float),
            "feature_mean": np.asarray(self.feature_mean_, float),
            "block_labels": np.asarray(self.block_labels_, dtype=str),
            "block_of_feature": np.asarray(self.block_of_feature_, np.int32),
            "block_fp": self.block_fp_,
            "block_fn": self.block_fn_,
            "channel_of_feature": np.asarray(self.channel_of_feature_, np.int32),
            "channel_block": np.asarray(self.channel_block_, np.int32),
            "channel_fp": np.asarray(self.channel_fp_, float),
            "channel_fn": np.asarray(self.channel_fn_, float),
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
            # The per-bit pattern list as JSON (an empty list is a valid value): a refit of a
            # reloaded model, e.g. ``map extend``'s warm start, groups the bits as the fit did.
            "noise_per_bit": np.str_(json.dumps(list(self.noise_per_bit or ()))),
            "mean_prior_strength": np.float64(self.mean_prior_strength),
            "max_iter": np.int64(self.max_iter),
            "tol": np.float64(self.tol),
            "resp_truncate": np.float64(self.resp_truncate),
            # The search of predictions (``truncated_search``): kept so eq. 4 searches as the fit did.
            "e_step": np.str_(self.e_step),
            "search_recall": np.float64(getattr(self, "search_recall_", float("nan"))),
            "search_kind": np.str_(getattr(self, "search_kind_", "exact")),
            "candidates": np.int64(self.candidates),
            "postings": np.int64(self.postings),
        }
        for key in self._own_arrays:
            out[key] = np.asarray(getattr(self, key), float)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict):
        """Restore a model written by ``to_arrays`` (values may be h5py datasets or numpy)."""
        need = cls._FITTED + ("method", "noise", "weighting", "mean_prior_strength") + cls._own_arrays
        sparse_keys = ("theta_data", "theta_indices", "theta_indptr", "theta_background")
        if "theta" not in arrays and all(k in arrays for k in sparse_keys):
            need = tuple(k for k in need if k != "theta") + sparse_keys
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
        opt = {
            k: t(s(k))
            for k, t in (
                ("max_iter", int),
                ("tol", float),
                ("resp_truncate", float),
                ("e_step", str),
                ("candidates", int),
                ("postings", int),
            )
            if k in g
        }
        if "noise_per_bit" in g:
            opt["noise_per_bit"] = tuple(json.loads(str(s("noise_per_bit"))))
        m = cls(
            noise=str(s("noise")),
            weighting=str(s("weighting")),
            mean_prior_strength=float(s("mean_prior_strength")),
            **opt,
            **own,
        )
        labels = g["block_labels"]
        m.block_labels_ = np.array([x.decode() if isinstance(x, bytes) else str(x) for x in labels.ravel()])
        m.block_of_feature_ = np.asarray(g["block_of_feature"], np.int32)
        m.weights_ = np.asarray(g["weights"], float)
        m.counts_ = np.asarray(g["counts"], float)
        m.block_fp_ = np.asarray(g["block_fp"], float)
        m.block_fn_ = np.asarray(g["block_fn"], float)
        if all(k in g for k in ("channel_of_feature", "channel_block", "channel_fp", "channel_fn")):
            m.channel_of_feature_ = np.asarray(g["channel_of_feature"], np.int32)
            m.channel_block_ = np.asarray(g["channel_block"], np.int32)
            m.channel_fp_ = np.asarray(g["channel_fp"], float)
            m.channel_fn_ = np.asarray(g["channel_fn"], float)
        else:  # a model fitted before per-bit rates: one channel group per block
            m.channel_of_feature_ = m.block_of_feature_
            m.channel_block_ = np.arange(m.block_labels_.size, dtype=np.int32)
            m.channel_fp_, m.channel_fn_ = m.block_fp_, m.block_fn_
        G = m.channel_block_.size
        if (
            m.channel_of_feature_.size != m.block_of_feature_.size
            or m.channel_fp_.shape != (G,)
            or m.channel_fn_.shape != (G,)
            or (m.channel_of_feature_.size and (m.channel_of_feature_.min() < 0 or m.channel_of_feature_.max() >= G))
            or np.any(m.block_of_feature_ != m.channel_block_[m.channel_of_feature_] if G else False)
        ):
            raise DataError(
                "model arrays disagree: the channel groups do not fit the blocks",
                hint="the model file is corrupt; rerun train-em",
            )
        if "theta" in g:
            theta_t = np.ascontiguousarray(np.asarray(g["theta"]).T)
            if theta_t.dtype not in (np.float32, np.float64):
                theta_t = theta_t.astype(np.float32)
            m._theta_t = theta_t
            m.n_features_in_ = theta_t.shape[0]
        else:
            bg = np.asarray(g["theta_background"], np.float64)
            indptr = np.asarray(g["theta_indptr"], np.int64)
            nf = indptr.size - 1
            if bg.ndim != 2 or bg.shape != (m.weights_.size, G) or nf != m.block_of_feature_.size:
                raise DataError(
                    "model arrays disagree: the sparse theta does not fit the weights and blocks",
                    hint="the model file is corrupt; rerun train-em",
                )
            T = sp.csr_matrix(
                (np.asarray(g["theta_data"], np.float64), np.asarray(g["theta_indices"]), indptr),
                shape=(nf, bg.shape[0]),
            )
            m._sparse_theta = SparseTheta(T=T, bg=bg, ids=m.channel_of_feature_)
            m.n_features_in_ = nf
        m.feature_mean_ = np.asarray(g["feature_mean"], float)
        m.block_weights_ = np.asarray(g["block_weights"], float)
        m.lower_bounds_ = np.asarray(g["lower_bounds"], float)
        m.lower_bound_ = float(s("lower_bound"))
        m.n_iter_ = int(s("n_iter"))
        m.converged_ = bool(s("converged"))
        m.n_views_ = int(s("n_views"))
        m.per_view_ = bool(s("per_view"))
        m.n_components = "views" if m.per_view_ else int(m.weights_.size)
        m.search_recall_ = float(s("search_recall")) if "search_recall" in g else float("nan")
        m.search_kind_ = str(s("search_kind")) if "search_kind" in g else "exact"
        if m.block_of_feature_.size != m.n_features_in_ or m.counts_.shape != m.weights_.shape:
            raise DataError(
                "model arrays disagree: theta, block_of_feature, weights and counts do not fit together",
                hint="the model file is corrupt; rerun train-em",
            )
        return m
