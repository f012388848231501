"""The truncated E-step and the capped candidate search: a cost linear in the views (issue 12).

The exact sparse E-step (``base.sparse_e_step_block``) visits every (view, component) pair that
shares a stored bit.  With a fixed vocabulary a feature is seen in a share of all views, so
those pairs grow as (n · bits)² / features: quadratically in the length of the route.

Truncated EM (Lücke & Eggert 2010, "Expectation truncation"; Lücke 2019, truncated variational
EM) gives every view n a fixed set K_n of candidate components and sets its responsibility to
zero outside it.  The E-step of eq. 3 is then exact on K_n, the bound it reports,
Σ_n log Σ_{j ∈ K_n} α_j P(x_n | Θ_j), is a lower bound of the log-likelihood of eq. 1 (the
free energy of the truncated posterior), and EM on it still rises monotonically while the
K_n stay fixed.  A pair costs the stored entries of its component, so an iteration costs
O(n · C · stored entries per component).

K_n is found once per fit by an impact-ordered inverted index whose posting lists are capped
(the inverted file of FAB-MAP 2.0, Cummins & Newman 2011, and of DBoW2, Gálvez-López & Tardós
2012, with each list cut to its strongest entries as in impact-ordered text retrieval): each
feature keeps only the ``postings`` components for which it speaks loudest (the largest
positive ΔD of eq. 1's log-odds; ties in a fixed pseudo-random order, so no component is
favoured everywhere).  A search costs bits × postings per view, whatever the number of
places.  The candidates of a view are the ``candidates`` components with the largest index
score, plus its start components (the support of the starting Z: its own component under the
``views`` start).  Eq. 4's matching can use the same search (``match.search``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

# Responsibilities this far below a view's best candidate are dropped (as base.RESP_GAP).
RESP_GAP = 50.0

# Rows whose dense indicator is built at once by ``pair_sums`` (rows × features bytes): 64
# keeps it in cache, where 256 rows ran 2.8× slower (8,000 route views × 20,000 features).
PAIR_ROWS = 64


@dataclass
class TruncatedOperands:
    """A sparse Θ's E-step operands component-major: ΔDᵀ (M × N CSR), whose rows the pairs are
    summed from, with ``Dbg`` and ``c`` as in ``base.SparseOperands``.  The fit's M-step writes
    them so (``em.sparse_m_step_components``); ``ops``: the feature-major ``SparseOperands``
    where they were built from one (predictions), else None (``base.feature_major`` builds it)."""

    dDT: sp.csr_matrix
    Dbg: np.ndarray
    c: np.ndarray
    ops: object = None

    @classmethod
    def of(cls, ops) -> TruncatedOperands:
        return cls(dDT=ops.dD.T.tocsr(), Dbg=ops.Dbg, c=ops.c, ops=ops)


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser (Steele et al. 2014): a well-spread hash of 64-bit keys, so the
    ties of the capped index fall on no particular components (a plain multiplicative hash
    favours e.g. the Fibonacci numbers)."""
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def capped_index(dD: sp.csr_matrix, postings: int) -> sp.csr_matrix:
    """Features × M CSR holding, for each feature, its ``postings`` largest positive impacts
    (ties broken by a hash of (feature, component)).

    The impact of feature d for component j is ΔD_dj · log(M / df_d), df_d the components
    that store d: a bit that every place shows adds the same to every score and so says
    nothing about which place it is (the idf of Sparck Jones, as FAB-MAP's and DBoW's
    inverted files weight their words)."""
    F, M = dD.shape
    df = np.diff(dD.indptr)
    rows = np.repeat(np.arange(F, dtype=np.int64), df)
    vals = dD.data * np.log(M / np.maximum(df, 1))[rows]
    pos = vals > 0
    rows, cols, vals = rows[pos], dD.indices[pos].astype(np.int64), vals[pos]
    counts = np.bincount(rows, minlength=F)
    if counts.size and counts.max() > postings:
        tie = _mix(rows.astype(np.uint64) << np.uint64(32) | cols.astype(np.uint64))
        order = np.lexsort((tie, -vals, rows))  # by feature, then the loudest first
        starts = np.cumsum(counts) - counts
        rank = np.arange(order.size) - starts[rows[order]]
        keep = np.sort(order[rank < postings])
        rows, cols, vals = rows[keep], cols[keep], vals[keep]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=F))])
    return sp.csr_matrix((vals, cols, indptr), shape=(F, M))


def top_candidates(Xc: sp.csr_matrix, index: sp.csr_matrix, k: int) -> sp.csr_matrix:
    """For each view of ``Xc``, the ``k`` components with the largest index score (the sum of
    the capped ΔD over its bits), as an n_c × M CSR pattern (data 1)."""
    S = (Xc.astype(np.float64) @ index).tocsr()
    n_c, M = S.shape
    cnt = np.diff(S.indptr)
    r = np.repeat(np.arange(n_c), cnt)
    if cnt.size and cnt.max() > k:
        # The rows padded into one array (-inf beyond each row's entries) and partitioned:
        # linear in the entries, where a sort of all of them is not.
        width = int(cnt.max())
        col = np.arange(S.nnz) - np.repeat(S.indptr[:-1], cnt)
        A = np.full((n_c, width), -np.inf)
        A[r, col] = S.data
        part = np.argpartition(-A, k - 1, axis=1)[:, :k]
        ok = np.take_along_axis(A, part, axis=1) > -np.inf
        rows = np.broadcast_to(np.arange(n_c)[:, None], part.shape)[ok]
        src = S.indptr[:-1][rows] + part[ok]
        r, cols = rows, S.indices[src]
    else:
        cols = S.indices
    return sp.csr_matrix((np.ones(r.size), (r, cols)), shape=(n_c, M))


# Views searched at once by ``candidate_sets``: the index scores of a slice stay ~100 MB.
SEARCH_ROWS = 1024


def candidate_sets(Xc, nk, ops, offset, index, k: int, start=None) -> sp.csr_matrix:
    """K_n for each view of a chunk: the index's top ``k``, the support of ``start`` (the
    starting Z's rows, sparse), and for a view neither gives any (no bit in the index) the
    component of largest closed-form log joint offset_j + nk · Dbg_j."""
    parts = []
    for s in range(0, Xc.shape[0], SEARCH_ROWS):
        z0 = None if start is None else start[s : s + SEARCH_ROWS]
        parts.append(_candidate_rows(Xc[s : s + SEARCH_ROWS], nk[s : s + SEARCH_ROWS], ops, offset, index, k, z0))
    if not parts:
        return sp.csr_matrix((0, offset.size))
    return sp.vstack(parts, format="csr")


def _candidate_rows(Xc, nk, ops, offset, index, k, start):
    K = index.top(Xc, offset, k) if isinstance(index, LowRankSearch) else top_candidates(Xc, index, k)
    if start is not None:
        Z0 = sp.csr_matrix(start)
        Z0.eliminate_zeros()
        K = K + sp.csr_matrix((np.ones(Z0.nnz), Z0.indices, Z0.indptr), shape=K.shape)
    K = K.tocsr()
    K.sum_duplicates()
    empty = np.flatnonzero(np.diff(K.indptr) == 0)
    if empty.size:
        best = np.argmax(offset[None, :] + nk[empty] @ ops.Dbg.T, axis=1)
        K = (K + sp.csr_matrix((np.ones(empty.size), (empty, best)), shape=K.shape)).tocsr()
    K.data[:] = 1.0
    K.sort_indices()
    return K


# Rank of the low-rank search, and the rows scored at once (rows × M doubles stay ~32 MB).
LOW_RANK = 64
LOW_RANK_ROWS = 32


@dataclass
class LowRankSearch:
    """Candidate search for bits that most places share (dense codes such as the thermometer
    bits of laser histograms), where a capped inverted index cannot tell places apart.

    eq. 1's log joint is linear in the view, offset_j + x · A_j with A = the per-feature
    log-odds (background plus ΔD); A − μ1ᵀ (μ its mean over components) is replaced by its
    best rank-``LOW_RANK`` approximation U S Vᵀ (a randomized SVD, Halko, Martinsson & Tropp
    2011, built from the sparse operands without forming A), so a view's approximate scores
    against all M components cost rank × M, and its candidates are the top ones of those.
    """

    U: np.ndarray  # F × r
    SVt: np.ndarray  # r × M
    mu: np.ndarray  # F

    @classmethod
    def build(cls, ops, ids: np.ndarray, rank: int = LOW_RANK, seed: int = 0) -> LowRankSearch:
        F, M = ops.dD.shape
        B = ops.Dbg.shape[1]
        onehot = sp.csr_matrix((np.ones(F), (np.arange(F), ids)), shape=(F, B))
        dD = ops.dD.tocsr()
        mu = np.asarray(dD.sum(axis=1)).ravel() / M + ops.Dbg.mean(axis=0)[ids]
        DbgT = np.ascontiguousarray(ops.Dbg.T)  # B × M

        def times(W):  # (A − μ1ᵀ) @ W for W (M × k)
            return dD @ W + (DbgT @ W)[ids] - np.outer(mu, W.sum(axis=0))

        def times_t(Q):  # (A − μ1ᵀ)ᵀ @ Q for Q (F × k)
            return dD.T @ Q + DbgT.T @ (onehot.T @ Q) - np.outer(np.ones(M), mu @ Q)

        k = min(rank + 10, F, M)
        W = np.random.default_rng(seed).standard_normal((M, k))
        Q, _ = np.linalg.qr(times(W))
        Q, _ = np.linalg.qr(times(times_t(Q)))  # one power iteration: a faster-falling spectrum
        Bt = times_t(Q)  # M × k: (Qᵀ (A − μ1ᵀ))ᵀ
        Ub, S, Vt = np.linalg.svd(Bt.T, full_matrices=False)
        r = min(rank, S.size)
        return cls(U=Q @ Ub[:, :r], SVt=S[:r, None] * Vt[:r], mu=mu)

    def top(self, Xc: sp.csr_matrix, offset: np.ndarray, k: int) -> sp.csr_matrix:
        """The ``k`` components of largest approximate log joint for each view (n_c × M pattern)."""
        n_c, M = Xc.shape[0], self.SVt.shape[1]
        k = min(k, M)
        XU = np.asarray(Xc @ self.U)
        xm = np.asarray(Xc @ self.mu).ravel()
        cols = np.empty((n_c, k), np.int64)
        for s in range(0, n_c, LOW_RANK_ROWS):
            L = XU[s : s + LOW_RANK_ROWS] @ self.SVt
            L += offset
            L += xm[s : s + LOW_RANK_ROWS, None]
            cols[s : s + LOW_RANK_ROWS] = np.argpartition(-L, k - 1, axis=1)[:, :k]
        rows = np.repeat(np.arange(n_c), k)
        return sp.csr_matrix((np.ones(rows.size), (rows, cols.ravel())), shape=(n_c, M))


def pair_sums(Xc: sp.csr_matrix, dDT: sp.csr_matrix, pr: np.ndarray, pc: np.ndarray) -> np.ndarray:
    """Σ_{d ∈ x_r} ΔD_dj for each pair (``pr[i]``, ``pc[i]``), ``pr`` ascending: each pair walks
    its component's stored entries (a row gather of ``dDT``) against a dense indicator of its
    view's bits, ``PAIR_ROWS`` views at a time.  The indicator is one flat buffer, set from the
    block's bits and cleared by them again (not re-zeroed), and the gathers index the CSR arrays
    directly (no scipy slicing per block)."""
    out = np.zeros(pr.size)
    n_c, F = Xc.shape
    if pr.size == 0:
        return out
    ind = np.zeros(PAIR_ROWS * F, dtype=bool)
    xp, xi = Xc.indptr, Xc.indices
    dp, di, dv = dDT.indptr, dDT.indices, dDT.data
    bounds = np.searchsorted(pr, np.arange(0, n_c + PAIR_ROWS, PAIR_ROWS)).tolist()
    for b, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
        if lo == hi:
            continue
        r0 = b * PAIR_ROWS
        r1 = min(r0 + PAIR_ROWS, n_c)
        bits = np.repeat(np.arange(r1 - r0, dtype=np.int64) * F, np.diff(xp[r0 : r1 + 1]))
        bits += xi[xp[r0] : xp[r1]]
        ind[bits] = True
        starts = dp[pc[lo:hi]].astype(np.int64)
        lens = dp[pc[lo:hi] + 1] - starts  # the pairs' components' entries, one run each
        seg = np.cumsum(lens) - lens  # where each pair's run starts among the gathered entries
        pos = np.repeat(starts - seg, lens)
        pos += np.arange(pos.size)
        hit = ind[np.repeat((pr[lo:hi] - r0) * F, lens) + di[pos]]
        v = np.append(np.where(hit, dv[pos], 0.0), 0.0)  # the 0 closes a trailing empty run
        s = np.add.reduceat(v, seg)
        s[lens == 0] = 0.0  # reduceat gives an empty segment its next element
        out[lo:hi] = s
        ind[bits] = False
    return out


def truncated_e_step_block(Xc, nk, tops: TruncatedOperands, offset, cand: sp.csr_matrix):
    """The E-step of eq. 3 on a chunk of views, exact on each view's candidates ``cand`` and
    zero elsewhere: (responsibilities as n_c × M CSR, log Σ_{j ∈ K_n} α_j P(x_n | Θ_j))."""
    n_c, M = cand.shape
    cnt = np.diff(cand.indptr)
    pr = np.repeat(np.arange(n_c), cnt)
    pc = cand.indices
    L = pair_sums(Xc, tops.dDT, pr, pc) + offset[pc]
    if nk.shape[1] == 1:
        L += nk[pr, 0] * tops.Dbg[pc, 0]
    else:
        L += np.einsum("ij,ij->i", nk[pr], tops.Dbg[pc])
    starts = cand.indptr[:-1]
    mx = np.maximum.reduceat(L, starts)  # every view has a candidate (candidate_sets)
    L -= mx[pr]
    E = np.exp(L)
    sm = np.add.reduceat(E, starts)
    log_norm = np.log(sm) + mx
    keep = L > -RESP_GAP
    R = sp.csr_matrix((E[keep] / sm[pr[keep]], (pr[keep], pc[keep])), shape=(n_c, M))
    return R, log_norm
