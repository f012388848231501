"""MAP-EM for the Bernoulli mixture (eqs. 1-3 of Section IV) with a Beta prior and the channel.

``EMMixture`` supplies ``MixtureBase`` with its M-step and bound:

* M-step: α_j = N_j / n and the MAP of Θ under the per-feature Beta(a_d, b_d) prior,
  θ_dj = (T_dj + a_d − 1) / (N_j + a + b + s − 2), where T are the expected *true*-bit counts:
  without the channel T = S = Σ_k x_k z_kj; with it (open problem 1) the nested E-step gives
  T = r0·N_j + (r1 − r0)·S with r1 = θ(1−fn)/p = P(t=1 | x=1) and r0 = θ·fn/(1−p) = P(t=1 | x=0),
  p = fp + θ(1 − fp − fn), from the previous Θ.
* Bound: the log-likelihood of eq. 1 plus the log prior of Θ (tempered by the block weights
  like the likelihood), per view.  It never decreases.

The M-step and the next E-step's operands (D, c, the log prior) are one cache-blocked pass over
Θ (``em_rows``), the only implementation of this arithmetic in the package; the test suite
holds a plain float64 reference to check it against.  ``n_components="bic"`` fits every M on
a grid and keeps the lowest BIC.

With a sparse Θ (``base.SparseTheta``, issue 12) the same MAP and channel step (``em_theta``)
runs on the stored entries and on the one background value per (component, block)
(``sparse_m_step``): with ``mean_prior_strength`` 0 the prior is the same for every feature, so
a feature with S_dj = 0 whose previous θ_dj was the background gets the new background.  With
the channel, an entry stored once stays stored (its previous θ differs from the background),
so the stored pattern is the union of the supports of S over the iterations; without it, the
pattern is the support of the latest S.

The truncated fit (``base.MixtureBase`` with ``e_step`` truncated) holds Θ component-major
(``ComponentTheta``, M × N), the layout its E-step walks (each candidate component's stored
entries): ``sparse_m_step_components`` runs the same arithmetic and the next E-step's operands
in one pass linear in the stored entries, a cache-sized block of components at a time, with no
sort and no transposition in the loop; the feature-major ``SparseTheta`` is built once, at the
end of the fit.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from bmmplace.config import Config
from bmmplace.errors import ConfigError
from bmmplace.model.base import (
    BLOCK_ELEMS,
    THETA_EPS,
    DeltaOperands,
    FitSetup,
    MixtureBase,
    SparseTheta,
    sparse_operands,
)
from bmmplace.model.truncated import TruncatedOperands

log = logging.getLogger(__name__)

_DEFAULTS = Config().model  # the estimator's defaults are the config schema's

__all__ = [
    "ComponentTheta",
    "EMMixture",
    "EMRowConstants",
    "em_rows",
    "em_theta",
    "sparse_m_step",
    "sparse_m_step_components",
]


@dataclass(frozen=True)
class EMRowConstants:
    """The per-feature (N,) and per-component (M,) constants of one fused EM pass, in Θ's dtype
    unless noted."""

    noisy: bool  # the channel is not the identity
    unit_w: bool  # every block weight is 1
    symmetric: bool  # a_d = b_d: the log prior takes one logarithm
    fp: np.ndarray  # channel false-positive rate
    fn: np.ndarray  # channel false-negative rate
    keep: np.ndarray  # 1 − fp − fn
    one_m_fn: np.ndarray  # 1 − fn
    am1: np.ndarray  # a_d − 1
    w: np.ndarray  # block weight per feature
    w64: np.ndarray  # the same in float64
    pa: np.ndarray  # (a_d − 1)·w_d, float64: the log prior's weight on log θ
    pb: np.ndarray  # (b_d − 1)·w_d, float64: on log(1 − θ)
    Nk: np.ndarray  # N_j, expected views per component (M,)
    invden: np.ndarray  # 1 / (N_j + a + b + s − 2) (M,)

    @classmethod
    def build(cls, dt, fp, fn, a, b, w, Nk, den, noisy: bool) -> EMRowConstants:
        """The constants from the per-feature channel, prior and weights and the per-component
        N_j and denominator ``den`` (all float64), in dtype ``dt``."""
        return cls(
            noisy=noisy,
            unit_w=bool(np.all(w == 1.0)),
            symmetric=bool(np.array_equal(a, b)),
            fp=fp.astype(dt),
            fn=fn.astype(dt),
            keep=(1.0 - fp - fn).astype(dt),
            one_m_fn=(1.0 - fn).astype(dt),
            am1=(a - 1).astype(dt),
            w=w.astype(dt),
            w64=w,
            pa=(a - 1) * w,
            pb=(b - 1) * w,
            Nk=Nk.astype(dt),
            invden=(1.0 / den).astype(dt),
        )


# Entries multiplied together before one logarithm (``_sum_log``): a logarithm costs ~10 times
# a product (glibc's, in double), and the factors here are at least ~THETA_EPS (θ, 1 − θ, their
# product, or 1 − p ≥ fn + THETA_EPS·(1 − fp − fn)), so 16 of them stay far above double
# precision's underflow (1e-308) and 4 above single precision's (1e-38).  The products' rounding
# (group − 1 of them) is that of the logarithms they replace.
LOG_GROUP = {np.dtype(np.float64): 16, np.dtype(np.float32): 4}


def _sum_log(a: np.ndarray, axis: int, group: int) -> np.ndarray:
    """Σ log a along ``axis`` (0: one value per column, 1: one per row; float64), with one
    logarithm for every ``group`` (a power of two) entries: the first half of the rows (or
    columns) is multiplied by the second, and so on, before the logarithm.  ``a`` (k × M,
    entries in (0, 1]) is overwritten."""
    out = np.zeros(a.shape[1 - axis])

    def part(lo, hi):
        return a[lo:hi] if axis == 0 else a[:, lo:hi]

    def add_log(x):
        nonlocal out
        out += np.log(x, out=x).sum(axis=axis, dtype=np.float64)

    n = a.shape[axis]
    while group > 1 and n > 1:
        h = n // 2
        if n % 2:  # the odd one out is a product of as many entries as the others: log it now
            add_log(part(n - 1, n))
        top = part(0, h)
        top *= part(h, 2 * h)
        n, group = h, group // 2
    if n:
        add_log(part(0, n))
    return out


def _weighted_sum_log(a: np.ndarray, wt: np.ndarray, group: int) -> float:
    """Σ_d wt_d Σ_j log a_dj (``a`` is overwritten).  Rows of one weight (the usual case: one
    prior, one weight a block) are multiplied together down the rows, whose slices are
    contiguous; otherwise each row's columns are."""
    if wt.size and np.all(wt == wt[0]):
        return float(wt[0] * _sum_log(a, 0, group).sum())
    return float(_sum_log(a, 1, group) @ wt)


def _block_entries(S: sp.csr_matrix, r: int, e: int, M: int) -> tuple[np.ndarray, np.ndarray]:
    """The stored entries of rows r:e of the CSR ``S``: (flat index into the (e − r) × M block,
    value), in S's order (no index repeats in a canonical CSR)."""
    lo, hi = S.indptr[r], S.indptr[e]
    rows = np.repeat(np.arange(e - r, dtype=np.int64) * M, np.diff(S.indptr[r : e + 1]))
    rows += S.indices[lo:hi]
    return rows, S.data[lo:hi]


def _dense_rows(S: sp.csr_matrix, r: int, e: int, out: np.ndarray) -> np.ndarray:
    """Rows r:e of the CSR ``S``, dense, written into ``out`` (e − r × M): the block is built
    from S's arrays directly, which costs a third of scipy's row slicing with its checks."""
    lo, hi = S.indptr[r], S.indptr[e]
    blk = sp.csr_matrix((S.data[lo:hi], S.indices[lo:hi], S.indptr[r : e + 1] - lo), shape=out.shape)
    if blk.dtype != out.dtype or not out.flags.c_contiguous:
        out[...] = blk.toarray()
        return out
    return blk.toarray(out=out)


def em_rows(lo, hi, S, th_prev, th_out, D_out, co: EMRowConstants):
    """Rows lo:hi of the fused EM pass (see ``EMMixture._step``).

    Writes the new Θ rows into ``th_out`` (which may be ``th_prev`` itself: updated in place)
    and their D rows into ``D_out``; returns this range's share of c_j = Σ_d w_d log(1 − p_dj)
    (float64, M) and of the log prior.

    Per entry this takes one logarithm (D = w·log(p / (1 − p))) and a small share of one for
    each of c and the log prior (``_sum_log``, ``LOG_GROUP``), where log p, log1p(−p) and
    log θ(1 − θ) took three.  c is summed from 1 − p in double whatever Θ's dtype: in
    single precision 1 − p would be rounded by up to 3·10⁻⁸, and every feature a component
    never saw shares one p, so those roundings would add up in c_j instead of cancelling.
    """
    M = th_out.shape[1]
    step = max(1, BLOCK_ELEMS // max(M, 1))
    c = np.zeros(M)
    extra = 0.0
    sparse_S = sp.issparse(S)
    Nk, invden = co.Nk[None, :], co.invden[None, :]
    # Scratch rows reused by every row block of the range (no allocation inside the loop).
    rows = min(step, max(hi - lo, 0))
    buf_p = np.empty((rows, M), th_out.dtype)
    buf_q = np.empty((rows, M), th_out.dtype)
    buf_64 = buf_q if th_out.dtype == np.float64 else np.empty((rows, M), np.float64)
    buf_q2 = np.empty((rows, M), th_out.dtype) if sparse_S and not th_out.flags.c_contiguous else None
    group = LOG_GROUP[th_out.dtype]
    # c's factors 1 − p are at least fn + THETA_EPS·keep (halved for rounding): 16 of them
    # multiplied stay normal in double unless the channel is extreme (fp near 1).
    q_min = 0.5 * float(np.min(co.fn + THETA_EPS * co.keep, initial=1.0))
    group_c = LOG_GROUP[np.dtype(np.float64)] if q_min ** LOG_GROUP[np.dtype(np.float64)] > 1e-300 else 1
    # Per-feature constants holding one value over the range (one sensor block, one channel)
    # are taken as scalars: numpy's loops over a stride-0 column cost ~2.5 times a scalar's.
    uniform = hi > lo and all(
        bool(np.all(v[lo:hi] == v[lo])) for v in (co.fp, co.fn, co.keep, co.one_m_fn, co.am1, co.w)
    )

    def col(v, r, e):
        return v[lo] if uniform else v[r:e, None]

    for r in range(lo, hi, step):
        e = min(r + step, hi)
        k = e - r
        th = th_out[r:e]
        if co.noisy and th_prev is not None:
            # Channel step (open problem 1): T = r0·N_j + (r1 − r0)·S.
            old = th_prev[r:e]
            fnb = col(co.fn, r, e)
            p1 = np.multiply(old, col(co.keep, r, e), out=buf_p[:k])
            p1 += col(co.fp, r, e)  # p = P(x=1 | θ)
            r1 = np.multiply(old, col(co.one_m_fn, r, e), out=buf_q[:k])
            r1 /= p1  # r1 = P(t=1 | x=1)
            np.subtract(1, p1, out=p1)
            r0 = np.multiply(old, fnb, out=th)  # old is not read after this: th may be old
            r0 /= p1  # r0 = P(t=1 | x=0)
            if sparse_S and th.flags.c_contiguous:
                # (r1 − r0)·S on S's stored entries only (the rest adds 0): no dense copy of S.
                flat, sv = _block_entries(S, r, e, M)
                d = r1.reshape(-1)[flat]
                d -= r0.reshape(-1)[flat]
                d *= sv
                r0 *= Nk
                r0.reshape(-1)[flat] += d
            else:
                r1 -= r0
                r1 *= _dense_rows(S, r, e, buf_q2[:k]) if sparse_S else S[r:e]
                r0 *= Nk
                r0 += r1
        elif sparse_S:
            _dense_rows(S, r, e, th)
        else:
            th[...] = S[r:e]
        th += col(co.am1, r, e)
        th *= invden
        np.clip(th, THETA_EPS, 1 - THETA_EPS, out=th)
        # Operands of the next E-step (base.loglik_operands) and the MAP objective's log prior.
        if co.noisy:
            p = np.multiply(th, col(co.keep, r, e), out=buf_p[:k])
            p += col(co.fp, r, e)
        else:
            p = th
        q = np.subtract(1, p, out=buf_q[:k])  # 1 − p
        Db = D_out[r:e]
        np.divide(p, q, out=Db)
        np.log(Db, out=Db)
        q64 = q if q.dtype == np.float64 else np.subtract(1, p, out=buf_64[:k], dtype=np.float64)
        if co.unit_w:
            c += _sum_log(q64, 0, group_c)
        else:
            Db *= col(co.w, r, e)
            c += co.w64[r:e] @ np.log(q64, out=q64)
        pa, pb = co.pa[r:e], co.pb[r:e]
        if co.symmetric:
            # (a−1)·[log θ + log(1−θ)] = (a−1)·log(θ(1−θ)).
            t = np.subtract(1, th, out=buf_q[:k])
            t *= th
            extra += _weighted_sum_log(t, pa, group)
        else:
            lt = buf_q[:k]
            lt[...] = th
            extra += _weighted_sum_log(lt, pa, group)
            if th.dtype == np.float64:
                lt = np.subtract(1, th, out=lt)
                extra += _weighted_sum_log(lt, pb, group)
            else:  # 1 − θ in single precision would round away a small θ: log1p of each entry
                np.negative(th, out=lt)
                np.log1p(lt, out=lt)
                extra += float(lt.sum(axis=1, dtype=np.float64) @ pb)
    return c, extra


def em_theta(S, old, Nk, invden, am1, fp, fn, noisy: bool):
    """θ = (T + a − 1)/(N_j + a + b − 2), clipped, elementwise on aligned 1-D or 2-D arrays
    (the arithmetic of ``em_rows``): T = S, or with the channel step from the previous θ
    ``old``, T = r0·N_j + (r1 − r0)·S."""
    if noisy and old is not None:
        keep = 1.0 - fp - fn
        p1 = fp + old * keep  # p = P(x=1 | θ)
        r1 = old * (1.0 - fn) / p1  # P(t=1 | x=1)
        r0 = old * fn / (1.0 - p1)  # P(t=1 | x=0)
        T = r0 * Nk + (r1 - r0) * S
    else:
        T = np.zeros(np.broadcast(S, Nk, fp).shape)
        T += S
    T += am1
    T *= invden
    return np.clip(T, THETA_EPS, 1 - THETA_EPS, out=T)


def _keys(A: sp.csr_matrix) -> np.ndarray:
    """row·M + column of each entry of a canonical CSR matrix (sorted: rows, then columns)."""
    rows = np.repeat(np.arange(A.shape[0], dtype=np.int64), np.diff(A.indptr))
    return rows * A.shape[1] + A.indices


def sparse_m_step(Nk, S: sp.csr_matrix, prev: SparseTheta | None, setup: FitSetup, a0: float, b0: float):
    """The M-step of a sparse Θ: (new ``SparseTheta``, its MAP objective's log prior).

    ``S`` (N × M CSR) holds the observed counts; ``prev`` is the previous Θ (None at the start).
    """
    N, M = S.shape
    ids, nb = setup.ids, setup.fp_b.size
    fp_b, fn_b, w_b = setup.fp_b, setup.fn_b, setup.w_b
    den = np.maximum(Nk + a0 + b0 - 2, 1e-12)
    invden = 1.0 / den
    noisy = setup.noisy and prev is not None
    S = S.tocsr()
    S.sum_duplicates()
    S.sort_indices()
    ks = _keys(S)
    if noisy:
        # The pattern keeps every entry stored before (channel step: see the module docs).
        kp = _keys(prev.T)
        cat = np.concatenate([kp, ks])
        # Two sorted runs: a stable argsort merges them in linear time, and each entry's place
        # in the union follows from the merge (no binary searches over the union).
        order = np.argsort(cat, kind="stable")
        sk = cat[order]
        new = np.ones(sk.size, dtype=bool)
        new[1:] = sk[1:] != sk[:-1]
        keys = sk[new]
        pos = np.empty(cat.size, dtype=np.int64)
        pos[order] = np.cumsum(new) - 1
        rows, cols = keys // M, keys % M
        bid = ids[rows]
        old = prev.bg[cols, bid]
        old[pos[: kp.size]] = prev.T.data
        Sv = np.zeros(keys.size)
        Sv[pos[kp.size :]] = S.data
    else:
        keys = ks
        rows = np.repeat(np.arange(N, dtype=np.int64), np.diff(S.indptr))
        cols = S.indices.astype(np.int64)
        bid = ids[rows]
        old, Sv = None, S.data
    # a − 1 and b − 1 as the dense pass takes them (setup.a, setup.b: one value with s = 0).
    a0m1, b0m1 = float((setup.a - 1)[0]), float((setup.b - 1)[0])
    th = em_theta(Sv, old, Nk[cols], invden[cols], a0m1, fp_b[bid], fn_b[bid], noisy)
    old_bg = prev.bg if noisy else None
    bg = em_theta(0.0, old_bg, Nk[:, None], invden[:, None], a0m1, fp_b[None, :], fn_b[None, :], noisy)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=N))]).astype(np.int64)
    T = sp.csr_matrix((th, cols.astype(np.int32), indptr), shape=(N, M))

    # The log prior Σ_dj w_d[(a−1) log θ_dj + (b−1) log(1 − θ_dj)]: stored entries plus the
    # background of the (width_b − stored_jb) entries of each (component, block).
    def lp(t):
        return a0m1 * np.log(t) + b0m1 * np.log1p(-t)

    cnt = np.bincount(cols * nb + bid, minlength=M * nb).reshape(M, nb)
    width = np.bincount(ids, minlength=nb).astype(np.float64)
    extra = float(np.dot(w_b[bid], lp(th)) + (((width[None, :] - cnt) * lp(bg)) @ w_b).sum())
    return SparseTheta(T=T, bg=bg, ids=ids), extra


# Stored entries of a component-major Θ processed at once by ``sparse_m_step_components``: the
# dozen temporaries of a block (256 KiB each) stay in the 1 MiB L2 of the machines measured.
M_STEP_ENTRIES = 1 << 15


@dataclass
class ComponentTheta:
    """A sparse Θ held component-major, the truncated fit's layout: ``TT`` (M × N CSR, float64)
    is ``SparseTheta.T`` transposed; ``bg`` (M × B) and ``ids`` as there."""

    TT: sp.csr_matrix
    bg: np.ndarray
    ids: np.ndarray

    def sparse_theta(self) -> SparseTheta:
        """The feature-major ``SparseTheta`` (one transposition, once per fit)."""
        return SparseTheta(T=self.TT.T.tocsr(), bg=self.bg, ids=self.ids)


def _flagged(A: sp.csr_matrix, flag: int) -> sp.csr_matrix:
    """A's pattern with every stored value ``flag`` (int8; A canonical)."""
    return sp.csr_matrix((np.full(A.nnz, flag, np.int8), A.indices, A.indptr), shape=A.shape)


def _row_blocks(indptr: np.ndarray, entries: int) -> np.ndarray:
    """Row bounds (ascending, 0 … rows) cutting a CSR into blocks of about ``entries`` stored
    entries (a row holding more is a block of its own)."""
    rows = indptr.size - 1
    cuts = np.searchsorted(indptr, np.arange(entries, int(indptr[-1]), entries), side="right") - 1
    return np.unique(np.concatenate([[0], cuts, [rows]]))


def sparse_m_step_components(Nk, ST: sp.csr_matrix, prev: ComponentTheta | None, setup: FitSetup, a0, b0):
    """``sparse_m_step`` and the next E-step's operands (``base.sparse_operands``) in one pass
    over a component-major Θ, the truncated E-step's layout (it walks each component's stored
    entries): ``ST`` (M × N CSR) holds the observed counts Sᵀ.

    Returns (``ComponentTheta``, the MAP objective's log prior, (ΔDᵀ as M × N CSR on Θ's
    pattern, Dbg, c)), entry for entry the arithmetic of the two feature-major functions.  The
    cost is linear in the stored entries: the pattern union with the previous Θ is one merge of
    two canonical CSR patterns (no sort of keys), each component's row is contiguous (c, the
    counts per block and the background are per-row sums and repeats, no scatter over M), and
    the entries are taken ``M_STEP_ENTRIES`` at a time so their temporaries stay in cache.
    """
    M, N = ST.shape
    ids, nb = setup.ids, setup.fp_b.size
    fp_b, fn_b, w_b = setup.fp_b, setup.fn_b, setup.w_b
    den = np.maximum(Nk + a0 + b0 - 2, 1e-12)
    invden = 1.0 / den
    noisy = setup.noisy and prev is not None  # the channel step of the M-step
    chan = setup.noisy  # the channel of the operands
    ST = ST.tocsr()
    ST.sum_duplicates()
    ST.sort_indices()
    if noisy:
        # The pattern keeps every entry stored before (channel step: see the module docs);
        # flag 1: stored before, 2: observed now, 3: both.
        U = _flagged(prev.TT, 1) + _flagged(ST, 2)
        indices, indptr, flags = U.indices, U.indptr, U.data
        prev_data = prev.TT.data
    else:
        indices, indptr, flags = ST.indices, ST.indptr, None
    a0m1, b0m1 = float((setup.a - 1)[0]), float((setup.b - 1)[0])
    old_bg = prev.bg if noisy else None
    bg = em_theta(0.0, old_bg, Nk[:, None], invden[:, None], a0m1, fp_b[None, :], fn_b[None, :], noisy)
    keep_b = 1.0 - fp_b - fn_b
    pbg = fp_b[None, :] + bg * keep_b[None, :] if chan else bg.copy()
    lqbg = np.log1p(-pbg)
    Dbg = w_b[None, :] * (np.log(pbg) - lqbg)

    def lp(t):
        return a0m1 * np.log(t) + b0m1 * np.log1p(-t)

    def lp_sum(t):  # Σ lp(t); with a = b one logarithm an entry: (a−1)·log(θ(1 − θ)) (as em_rows)
        if a0m1 == b0m1:
            u = np.subtract(1.0, t)
            u *= t
            return a0m1 * float(np.log(u, out=u).sum())
        return float(lp(t).sum())

    nnz = indices.size
    th = np.empty(nnz)
    dd = np.empty(nnz)
    c_st = np.zeros(M)  # Σ over a component's stored entries of w_d log(1 − p_dj)
    cnt = np.zeros((M, nb), np.int64)
    extra = 0.0
    one = nb == 1  # one block: its constants are scalars (no gathers)
    per_row = np.diff(indptr)
    if one:
        cnt[:, 0] = per_row
    p1 = p2 = 0  # read positions in the previous Θ's and in Sᵀ's entries
    bounds = _row_blocks(indptr, M_STEP_ENTRIES)
    for r0, r1 in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
        lo, hi = int(indptr[r0]), int(indptr[r1])
        if lo == hi:
            continue
        rc = per_row[r0:r1]
        local = np.repeat(np.arange(r1 - r0), rc)
        if one:
            fpv, fnv, kv, wv = fp_b[0], fn_b[0], keep_b[0], w_b[0]
            bid = None
        else:
            bid = ids[indices[lo:hi]]
            fpv, fnv, kv, wv = fp_b[bid], fn_b[bid], keep_b[bid], w_b[bid]
            cnt[r0:r1] = np.bincount(local * nb + bid, minlength=(r1 - r0) * nb).reshape(r1 - r0, nb)
        nkv = np.repeat(Nk[r0:r1], rc)
        idv = np.repeat(invden[r0:r1], rc)
        if noisy:
            fl = flags[lo:hi]
            old = np.repeat(prev.bg[r0:r1, 0], rc) if one else prev.bg[local + r0, bid]
            was = (fl & 1).astype(bool)
            k = int(np.count_nonzero(was))
            old[was] = prev_data[p1 : p1 + k]
            p1 += k
            now = fl >= 2
            k = int(np.count_nonzero(now))
            Sv = np.zeros(hi - lo)
            Sv[now] = ST.data[p2 : p2 + k]
            p2 += k
        else:
            old, Sv = None, ST.data[lo:hi]
        t = th[lo:hi]
        t[...] = em_theta(Sv, old, nkv, idv, a0m1, fpv, fnv, noisy)
        extra += float(wv) * lp_sum(t) if one else float(np.dot(wv, lp(t)))
        # The operands (base.sparse_operands) of the new entries.
        p = fpv + t * kv if chan else t.copy()
        lq = np.log1p(-p)
        lpv = np.log(p, out=p)
        d = dd[lo:hi]
        np.multiply(wv, lpv - lq, out=d)
        d -= np.repeat(Dbg[r0:r1, 0], rc) if one else Dbg[local + r0, bid]
        c_st[r0:r1] += np.bincount(local, weights=wv * lq, minlength=r1 - r0)
    width = np.bincount(ids, minlength=nb).astype(np.float64)
    extra += float((((width[None, :] - cnt) * lp(bg)) @ w_b).sum())
    c = ((width[None, :] - cnt) * lqbg) @ w_b + c_st
    TT = sp.csr_matrix((th, indices, indptr), shape=(M, N))
    dDT = sp.csr_matrix((dd, indices.copy(), indptr.copy()), shape=(M, N))
    return ComponentTheta(TT=TT, bg=bg, ids=ids), extra, (dDT, Dbg, c)


class _DeltaBuffer:
    """A sparse Θ's dD as a dense N × M array, zero off the stored pattern, updated in place:
    each iteration clears the previous pattern and scatters the new entries (O(stored))."""

    def __init__(self, N, M, dt):
        self.dD = np.zeros((N, M), dt)
        self.rows = self.cols = None

    def update(self, dD: sp.csr_matrix) -> np.ndarray:
        if self.rows is not None:
            self.dD[self.rows, self.cols] = 0
        self.rows = np.repeat(np.arange(dD.shape[0]), np.diff(dD.indptr))
        self.cols = dD.indices.copy()
        self.dD[self.rows, self.cols] = dD.data
        return self.dD


class _Buffers:
    """Θ and D, allocated once per EM start.  One Θ buffer, updated in place: each row block of
    ``em_rows`` reads its previous Θ before writing the new one over it, so a second N × M
    buffer is not needed (its memory, and the writes to lines not in cache: ~2 % of the pass)."""

    def __init__(self, N, M, dt):
        self.theta = np.empty((N, M), dt)
        self.D = np.empty((N, M), dt)


class EMMixture(MixtureBase):
    """Bernoulli mixture fitted by MAP-EM (eqs. 1-3).

    Parameters beyond ``MixtureBase``'s
    -----------------------------------
    beta_prior : (a, b) of the Beta prior on each θ (MAP smoothing, keeps Θ off 0 and 1); a, b ≥ 1.
    bic_range : (low, high) of the doubling grid of M tried for ``n_components="bic"``.
    """

    method = "em"
    _own_arrays = ("beta_prior",)

    def __init__(
        self,
        n_components=_DEFAULTS.n_components,
        *,
        beta_prior=tuple(_DEFAULTS.beta_prior),
        bic_range=tuple(_DEFAULTS.bic_range),
        **params,
    ):
        super().__init__(n_components, **params)
        self.beta_prior = tuple(beta_prior)
        self.bic_range = tuple(bic_range)

    def _check_own_params(self):
        a, b = self.beta_prior
        if not (a > 0 and b > 0):
            raise ConfigError(
                f"model.beta_prior must be two positive numbers, not {self.beta_prior!r}",
                hint="e.g. model.beta_prior [1.01, 1.01]",
            )
        if a < 1 or b < 1:
            raise ConfigError(
                "model.beta_prior below 1 has no MAP estimate for EM", hint="use a, b >= 1 with method em, or method vb"
            )

    def _check_bic(self):
        lo, hi = self.bic_range
        if not (1 <= lo <= hi):
            raise ConfigError(
                f"model.bic_range must be [low, high] with 1 <= low <= high, not {self.bic_range}",
                hint="e.g. model.bic_range [2, 64]",
            )

    def _beta_prior(self):
        return self.beta_prior

    def _point_estimate(self, T, n_j, a, b):
        return (T + a - 1) / (n_j + a + b - 2)  # the MAP

    def _sparse_exact(self):
        # The prior Beta(a + s·μ_d, b + s·(1 − μ_d)) differs per feature when s > 0: no
        # background value per (component, block), so the dense path is the exact one there.
        return self.mean_prior_strength == 0

    def _new_state(self, N, M, setup):
        if setup.sparse:
            return _DeltaBuffer(N, M, setup.dtype) if setup.gather_dense else None

        return _Buffers(N, M, setup.dtype)

    def _step(self, stats, params, state, chunks, setup: FitSetup):
        """EM's M-step and the next E-step's operands in one cache-blocked pass over Θ.

        Row block by row block (so the temporaries stay in cache, on the thread pool): the
        channel step, the MAP with the Beta prior, D, c and the log prior; the results land in
        preallocated buffers (no fresh N × M arrays, hence no page faults).
        Returns (params, (D, c + log α, log prior)).
        """
        Nk, S = stats
        if setup.sparse:
            return self._sparse_step(Nk, S, params, state, setup)
        N, M = state.D.shape
        dt = setup.dtype
        th_prev = None if params is None else params["theta_t"]
        th_out = state.theta  # the previous Θ (th_prev, if any) is overwritten row block by row block
        a, b, w, fp, fn = setup.a, setup.b, setup.w, setup.fp, setup.fn
        a0, b0 = self.beta_prior
        # a_d + b_d = a + b + s for every feature: the denominator is per component.
        den = np.maximum(Nk + a0 + b0 + self.mean_prior_strength - 2, 1e-12)
        co = EMRowConstants.build(dt, fp, fn, a, b, w, Nk, den, setup.noisy)
        if sp.issparse(S):
            S = S.tocsr()
            S.sum_duplicates()  # em_rows adds S's stored entries by position: one entry each
        edges = np.linspace(0, N, chunks.n_threads + 1).astype(np.int64)
        parts = chunks.map(lambda lo, hi: em_rows(lo, hi, S, th_prev, th_out, state.D, co), edges[:-1], edges[1:])
        c = sum(p[0] for p in parts)
        extra = float(sum(p[1] for p in parts))
        wk = Nk + 10 * np.finfo(float).eps
        log_weights = np.log(wk / wk.sum())
        params = {"theta_t": th_out, "log_weights": log_weights, "Nk": Nk}
        return params, (state.D, c + log_weights, extra)

    def _sparse_step(self, Nk, S, params, state, setup: FitSetup):
        """The M-step and next E-step operands with a sparse Θ (module docs); the operands are
        a dense D (``state``) while N·M is small enough, else the sparse ones."""
        a0, b0 = self.beta_prior
        if not sp.issparse(S):
            S = sp.csr_matrix(S)
        if setup.truncated:
            # Component-major (S is M × N): the truncated E-step walks each component's entries.
            prev = None if params is None else params["theta"]
            th, extra, (dDT, Dbg, c) = sparse_m_step_components(Nk, S, prev, setup, a0, b0)
            wk = Nk + 10 * np.finfo(float).eps
            log_weights = np.log(wk / wk.sum())
            params = {"theta": th, "log_weights": log_weights, "Nk": Nk}
            return params, (TruncatedOperands(dDT=dDT, Dbg=Dbg, c=c), c + log_weights, extra)
        st, extra = sparse_m_step(Nk, S, None if params is None else params["theta"], setup, a0, b0)
        ops = sparse_operands(st, setup.fp_b, setup.fn_b, setup.w_b, setup.noisy)
        wk = Nk + 10 * np.finfo(float).eps
        log_weights = np.log(wk / wk.sum())
        params = {"theta": st, "log_weights": log_weights, "Nk": Nk}
        if setup.gather_dense:
            dD = state.update(ops.dD)
            return params, (DeltaOperands(dD=dD, DbgT=ops.Dbg.T.copy()), ops.c + log_weights, extra)
        return params, (ops, ops.c + log_weights, extra)

    def _set_components(self, params, dt):
        if isinstance(params.get("theta"), ComponentTheta):
            self._sparse_theta = params["theta"].sparse_theta()
        elif "theta" in params:
            self._sparse_theta = params["theta"]
        else:
            self._theta_t = np.ascontiguousarray(params["theta_t"], dtype=dt)
        self.weights_ = np.exp(params["log_weights"])

    def _select_n_components(self, X, chunks, rng, setup):
        """M on a doubling grid in ``bic_range`` with the lowest BIC: (M, (grid, BIC values)).

        Each candidate is a full fit whose result stays local (nothing on ``self`` changes).
        """
        n, N = X.shape
        lo, hi = self.bic_range
        hi = min(hi, n)
        lo = min(lo, hi)
        grid = sorted({int(round(m)) for m in np.geomspace(lo, hi, max(2, int(np.log2(hi / lo)) + 2))})
        vals = []
        for m in grid:
            res = self._fit_one(X, chunks, m, rng, None, setup)
            ll = res["lb"] * n  # the MAP bound ≈ log-likelihood for a weak prior
            vals.append(-2 * ll + (m * N + m - 1) * math.log(n))
            log.info("BIC M=%d: %.1f", m, vals[-1])
        return int(grid[int(np.argmin(vals))]), (np.asarray(grid), np.asarray(vals))
