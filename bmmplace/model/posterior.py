"""Matching a working view to the reference places: eq. 4 and its priors.

This module owns the place posterior

    P(V = i | V_obs) ∝ Σ_j P(V = i) z_ij α_j P(V_obs | Θ_j)          (eq. 4)

computed in log space from a fitted mixture (through its public ``log_likelihood``; with a
sparse Θ that is the queries × the stored entries plus per-component and per-block constants,
see ``base.SparseOperands``) and the reference views' responsibilities Z (places × components,
dense or sparse, e.g. ``predict_proba_sparse``), with the priors P(V = i) the paper
allows for ("the prior probability of being at any state i"): uniform, given per place, or a
sequence prior (a discrete Bayes filter along the reference sequence; by default smoothed
forward-backward over the whole working sequence, each view's evidence its scores in units of
their own spread over the places, ``_view_evidence``'s contrast, so that every view speaks
alike and one loud view cannot overrule its neighbours).  The sequence prior's
chain is a map when the reference has poses (a window along it plus the places within a
radius) and a route otherwise: the *directed* chain, whose state is the place and the way the
working views run along it, with its move shares, turn share and window learnt from the
working views themselves (Baum–Welch, the window by BIC: ``learn_directed_moves``,
``candidate_windows``).

What is fitted on top of the model — learnt block weights, a temperature, the new-place
confidence ``p_new`` — lives in ``calibration``, which calls ``match_views`` with its block
weights and temperature; ``match_views`` returns the evidence log Σ_i P(V=i) Σ_j z_ij α_j P(x|Θ_j)
that the new-place model compares against.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from tqdm import tqdm

from bmmplace.config import Config
from bmmplace.errors import ConfigError, DataError, rerun

log = logging.getLogger(__name__)

__all__ = [
    "match_views",
    "match_views_sparse",
    "place_scores",
    "sparse_place_log_scores",
    "place_log_scores",
    "place_neighbourhood",
    "directed_backward_step",
    "directed_prior_step",
    "directed_motion",
    "sequence_evidence_scale",
    "sequence_outlier",
    "sequence_backward_step",
    "sequence_prior_step",
    "sequence_posteriors",
    "sequence_links",
    "sequence_transition",
    "sparse_z",
    "match_settings",
    "MATCH_DEFAULTS",
]

# The schema's defaults (``bmmplace.config``); ``auto`` is resolved by the match stage, so a
# caller of this module that names no prior gets the uniform one.
MATCH_DEFAULTS = {
    **Config().match.model_dump(
        include={
            "adapt_weights",
            "adapt_strength",
            "sequence_window",
            "sequence_radius_m",
            "sequence_motion",
            "sequence_turn",
            "sequence_learn_iter",
            "sequence_learn_strength",
            "sequence_window_max",
            "sequence_learn_max_views",
            "confidence_radius_m",
            "sequence_floor",
            "sequence_smoothing",
            "sequence_outlier",
            "sequence_evidence",
            "sequence_contrast",
            "new_place_prior",
            "z_floor",
            "chunk_size",
        }
    ),
    "prior": "uniform",
    "place_poses": None,
    "ordered": False,  # the working views come in time order (the match stage says so)
}


def sparse_z(Z, z_floor: float) -> sp.csr_matrix:
    """Z (places × M) as CSR without the negligible entries; every place keeps its largest."""
    if sp.issparse(Z):
        Zs = sp.csr_matrix(Z, dtype=np.float64)
        Zd = None
    else:
        Zd = np.asarray(Z, dtype=np.float64)
        if Zd.ndim != 2:
            raise DataError(
                f"Z_ref must be 2-D (places × components), got shape {Zd.shape}",
                hint="pass the model's responsibilities of the reference views",
            )
        keep = Zd > z_floor
        keep[np.arange(Zd.shape[0]), np.argmax(Zd, axis=1)] = True
        r, c = np.nonzero(keep)
        Zs = sp.csr_matrix((Zd[r, c], (r, c)), shape=Zd.shape)
    if Zs.nnz and (np.any(Zs.data < 0) or not np.all(np.isfinite(Zs.data))):
        raise DataError(
            "Z_ref holds negative or non-finite responsibilities", hint="pass predict_proba() of the reference views"
        )
    Zs.eliminate_zeros()
    Zs.sort_indices()
    if np.any(np.diff(Zs.indptr) == 0):
        bad = int(np.flatnonzero(np.diff(Zs.indptr) == 0)[0])
        raise DataError(
            f"Z_ref row {bad} is all zeros: that place belongs to no component",
            hint="pass predict_proba() of the reference views",
        )
    return Zs


def place_log_scores(Lc: np.ndarray, Z, *, z_floor: float = 1e-10, chunk_size: int = 256) -> np.ndarray:
    """log Σ_j z_ij exp(Lc[q, j]) for every query q and place i: eq. 4's numerator, no prior.

    ``Lc`` is (n_q × M) log α_j + log P(x_q | Θ_j).  Z is made sparse (entries below
    ``z_floor`` dropped), and each place's sum is a segment logsumexp over its few components,
    so no term underflows however far it lies below the best place.
    """
    Zs = Z if sp.issparse(Z) and Z.format == "csr" else sparse_z(Z, z_floor)
    nq, M = Lc.shape
    if Zs.shape[1] != M:
        raise DataError(
            f"Z_ref has {Zs.shape[1]} components but the model has {M}",
            hint="use the responsibilities stored with this model",
        )
    K = Zs.shape[0]
    out = np.empty((nq, K))
    if Zs.nnz > 0.05 * K * M and K * M <= 50_000_000:
        # Z far from a hard assignment (e.g. under tempered block weights): the sums are a
        # matrix product in linear space with one shift per query; the few places that
        # underflow there are summed again in log space.
        ZT = np.ascontiguousarray(Zs.toarray().T)
        for s in range(0, nq, chunk_size):
            blk = Lc[s : s + chunk_size]
            mx = blk.max(axis=1, keepdims=True)
            E = np.maximum(blk - mx, -700.0)
            np.exp(E, out=E)
            V = E @ ZT
            low = V < 1e-250
            with np.errstate(divide="ignore"):
                np.log(V, out=V)
            V += mx
            out[s : s + chunk_size] = V
            cols = np.flatnonzero(low.any(axis=0))
            if cols.size:
                out[s : s + chunk_size, cols] = _segment_lse(blk, Zs[cols])
        return out
    counts = np.diff(Zs.indptr)
    logz = np.log(Zs.data)
    starts = Zs.indptr[:-1]
    # Places with one kept component (Z near a hard assignment, always so for one component
    # per view) need no sum: their score is one gathered column.  The rest take the
    # segment logsumexp, on their own columns only.
    one = np.flatnonzero(counts == 1)
    cols1, lz1 = Zs.indices[starts[one]], logz[starts[one]]
    multi = np.flatnonzero(counts > 1)
    sub = Zs[multi] if multi.size else None
    # Memory: a chunk gathers (rows × kept entries) doubles; keep that near 2^24.
    rows = max(1, min(chunk_size, (1 << 24) // max(1, sub.nnz if sub is not None else 1)))
    all_one = one.size == K
    for s in range(0, nq, rows):
        blk = Lc[s : s + rows]
        if all_one:
            np.take(blk, cols1, axis=1, out=out[s : s + rows])
            out[s : s + rows] += lz1
        elif one.size:
            out[s : s + rows, one] = blk[:, cols1] + lz1
        if sub is not None:
            out[s : s + rows, multi] = _segment_lse(blk, sub)
    return out


def sparse_place_log_scores(Lc: sp.csr_matrix, Zs: sp.csr_matrix, gap: float = 50.0) -> sp.csr_matrix:
    """``place_log_scores`` on the candidate pairs of ``Lc`` (n_q × M CSR of log α_j + log
    P(x_q | Θ_j), every row non-empty): log Σ_j z_ij exp(Lc[q, j]) for the places whose
    components hold a candidate, as n_q × K CSR.  Terms more than ``gap`` nats below a query's
    best candidate are left out (e^-50 of it)."""
    Lc = Lc.tocsr()
    nq = Lc.shape[0]
    cnt = np.diff(Lc.indptr)
    r = np.repeat(np.arange(nq), cnt)
    mx = np.maximum.reduceat(Lc.data, Lc.indptr[:-1]) if Lc.nnz else np.zeros(nq)
    d = Lc.data - mx[r]
    keep = d > -gap
    E = sp.csr_matrix((np.exp(d[keep]), (r[keep], Lc.indices[keep])), shape=Lc.shape)
    P = (E @ Zs.T.tocsr()).tocsr()  # Σ_j z_ij exp(L_qj − max_q), one entry per touched place
    P.sum_duplicates()
    P.eliminate_zeros()
    rows = np.repeat(np.arange(nq), np.diff(P.indptr))
    P.data = np.log(P.data) + mx[rows]
    return P


def _segment_lse(blk: np.ndarray, sub: sp.csr_matrix) -> np.ndarray:
    """log Σ_j z_ij exp(blk[:, j]) for each row i of ``sub`` (every row has an entry)."""
    G = blk[:, sub.indices] + np.log(sub.data)
    starts, cnt = sub.indptr[:-1], np.diff(sub.indptr)
    mx = np.maximum.reduceat(G, starts, axis=1)
    G -= np.repeat(mx, cnt, axis=1)
    np.exp(G, out=G)
    return np.log(np.add.reduceat(G, starts, axis=1)) + mx


def _log_normalise(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a − logsumexp(a) per row, the logsumexp per row); one exp pass, chunked."""
    out = np.empty_like(a)
    lse = np.empty(a.shape[0])
    step = 256
    with np.errstate(under="ignore"):
        for s in range(0, a.shape[0], step):
            blk = a[s : s + step]
            mx = blk.max(axis=1, keepdims=True)
            e = np.subtract(blk, mx, out=out[s : s + step])
            # exp of a double below -708 takes a slow (subnormal) path: clip, nothing lost.
            np.maximum(e, -700.0, out=e)
            np.exp(e, out=e)
            ls = np.log(e.sum(axis=1)) + mx[:, 0]
            np.subtract(blk, ls[:, None], out=out[s : s + step])
            lse[s : s + step] = ls
    return out, lse


def sequence_prior_step(post: np.ndarray, window: int, floor: float) -> np.ndarray:
    """The predict step of the discrete Bayes filter: log prior over places for the next view.

    The previous posterior (linear, sums to 1) is spread uniformly over ±``window`` places
    along the reference sequence (the robot moves on, at a speed we do not know), then mixed
    with a uniform ``floor`` so the filter can recover when it is lost.
    """
    K = post.size
    lo = np.clip(np.arange(K) - window, 0, K)
    hi = np.clip(np.arange(K) + window + 1, 0, K)
    # Mass reaching place i = Σ_{k: |k − i| ≤ w} post_k / (width of k's window).
    width = hi - lo
    spread = post / width
    cs = np.concatenate([[0.0], np.cumsum(spread)])
    pred = cs[hi] - cs[lo]
    pred = (1.0 - floor) * pred / max(pred.sum(), 1e-300) + floor / K
    with np.errstate(divide="ignore"):
        return np.log(pred)


def sequence_backward_step(msg: np.ndarray, window: int, floor: float) -> np.ndarray:
    """The backward message of ``sequence_prior_step``'s transition T (linear, normalised):
    β(i) = Σ_j T(i → j)·msg_j with T(i → j) = (1 − floor)/width_i over |j − i| ≤ ``window``
    plus floor/K, width_i being the number of places within the window of i."""
    K = msg.size
    lo = np.clip(np.arange(K) - window, 0, K)
    hi = np.clip(np.arange(K) + window + 1, 0, K)
    cs = np.concatenate([[0.0], np.cumsum(msg)])
    out = (1.0 - floor) * (cs[hi] - cs[lo]) / (hi - lo) + floor * cs[-1] / K
    return out / max(out.sum(), 1e-300)


def place_neighbourhood(place_poses, radius_m: float | None) -> sp.csr_matrix | None:
    """(K × K CSR of ones) each place and the places within ``radius_m`` metres of it by the
    reference poses — whose posterior mass a match's confidence sums (``match.confidence_radius_m``);
    None without a radius or with a pose unknown (the confidence is the best place's alone)."""
    if radius_m is None or place_poses is None:
        return None
    P = np.asarray(place_poses, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] < 2 or not np.isfinite(P[:, :2]).all():
        return None
    return sequence_links(P.shape[0], 0, P, float(radius_m))


def _moves(window: int, moves=None) -> np.ndarray:
    """The shares of a move of 0 … ``window`` places per view (uniform when not given)."""
    if moves is None:
        return np.full(int(window) + 1, 1.0 / (int(window) + 1))
    m = np.asarray(moves, dtype=np.float64).ravel()
    if m.size != int(window) + 1 or not np.all(np.isfinite(m)) or np.any(m < 0) or m.sum() <= 0:
        raise ValueError(f"moves must be {int(window) + 1} non-negative shares, not {moves!r}")
    return m / m.sum()


def _move_reach(K: int, moves: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Share of the moves that stay on the reference from each place, running up and down: a
    move past an end is not taken, the others share its mass (the chain loses no belief)."""
    cs = np.cumsum(moves)
    i = np.arange(K)
    W = moves.size - 1
    return cs[np.minimum(W, K - 1 - i)], cs[np.minimum(W, i)]


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """Σ a·b over two equally shaped strided views, without copying them."""
    return float(np.einsum("qi,qi->", a, b))


class _DirectedChain:
    """The directed chain's transition for K places (``directed_prior_step``), its moves'
    reach computed once; each step is two short convolutions along the places."""

    def __init__(self, K: int, window: int, floor: float, turn: float, moves=None):
        self.K, self.floor, self.turn = K, float(floor), float(turn)
        self.m = _moves(window, moves)
        self.reach_up, self.reach_down = _move_reach(K, self.m)

    def _ahead(self, x):  # y[j] = Σ_k m_k x[j − k]: moving up the reference
        return np.convolve(x, self.m)[: self.K]

    def _behind(self, x):  # y[j] = Σ_k m_k x[j + k]: moving down it
        return np.convolve(x[::-1], self.m)[: self.K][::-1]

    def predict(self, post: np.ndarray) -> np.ndarray:
        """The linear prior of the next view (2 × K) from the belief ``post`` (sums to 1)."""
        t = self.turn
        up = ((1.0 - t) * post[0] + t * post[1]) / self.reach_up
        down = ((1.0 - t) * post[1] + t * post[0]) / self.reach_down
        pred = np.stack([self._ahead(up), self._behind(down)])
        return (1.0 - self.floor) * pred / max(pred.sum(), 1e-300) + self.floor / (2 * self.K)

    def backward(self, msg: np.ndarray) -> np.ndarray:
        """β(s) = Σ_s' T(s → s')·msg(s'), normalised."""
        t = self.turn
        up = self._behind(msg[0]) / self.reach_up  # running up from i
        down = self._ahead(msg[1]) / self.reach_down  # running down from i
        out = np.stack([(1.0 - t) * up + t * down, (1.0 - t) * down + t * up])
        out = (1.0 - self.floor) * out + self.floor * msg.sum() / (2 * self.K)
        return out / max(out.sum(), 1e-300)

    def counts(self, post: np.ndarray, msg: np.ndarray, prior_next: np.ndarray) -> tuple[np.ndarray, float]:
        """Baum–Welch's expected transitions between consecutive working views q, q+1.

        ``post``: the filter's belief at view q, ``msg``: view q+1's evidence times its backward
        message, ``prior_next``: the predicted (linear) prior of view q+1 — each 2 × K, or
        n × 2 × K for n pairs at once (their counts summed).  Returns (expected moves of
        k = 0 … window places, expected turns): the share of P(s_q, s_q+1 | every view) that
        took each; the ``floor``'s jumps are counted in neither."""
        post, msg, prior_next = (
            np.asarray(x, dtype=np.float64).reshape(-1, 2, self.K) for x in (post, msg, prior_next)
        )
        K, t = self.K, self.turn
        z = np.maximum((prior_next * msg).sum(axis=(1, 2)), 1e-300)
        # Σ_i a[i]·b[i + k] (up) and Σ_i a[i]·b[i − k] (down), per move k, for the sources
        # that keep their direction and those that turn; each pair of views weighs 1 / z.
        keep_up, keep_down = post[:, 0] / self.reach_up / z[:, None], post[:, 1] / self.reach_down / z[:, None]
        flip_up, flip_down = post[:, 1] / self.reach_up / z[:, None], post[:, 0] / self.reach_down / z[:, None]
        counts = np.zeros(self.m.size)
        turned = 0.0
        for k, share in enumerate(self.m):
            n = K - k
            if n <= 0:
                break
            keep = _dot(keep_up[:, :n], msg[:, 0, k:]) + _dot(keep_down[:, k:], msg[:, 1, :n])
            flip = _dot(flip_up[:, :n], msg[:, 0, k:]) + _dot(flip_down[:, k:], msg[:, 1, :n])
            counts[k] = (1.0 - self.floor) * share * ((1.0 - t) * keep + t * flip)
            turned += (1.0 - self.floor) * share * t * flip
        return counts, float(turned)


def directed_prior_step(post: np.ndarray, window: int, floor: float, turn: float, moves=None) -> np.ndarray:
    """The predict step of the directed chain (``match.sequence_motion: directed``).

    ``post`` (2 × K, sums to 1): the belief over (direction, place), row 0 running up the
    reference sequence, row 1 down it.  A state keeps its direction with probability 1 − ``turn``
    and moves k = 0 … ``window`` places that way with share ``moves[k]`` (uniform when None;
    learnt from the working views by ``learn_directed_moves``), the moves past an end left out;
    with ``turn`` it turns round and moves the other way.  Then the uniform ``floor`` over the
    2K states.  Returns the log prior (2 × K).
    """
    pred = _DirectedChain(post.shape[1], window, floor, turn, moves).predict(post)
    with np.errstate(divide="ignore"):
        return np.log(pred)


def directed_backward_step(msg: np.ndarray, window: int, floor: float, turn: float, moves=None) -> np.ndarray:
    """The backward message of ``directed_prior_step``'s transition T (2 × K, normalised):
    β(s) = Σ_s' T(s → s')·msg(s')."""
    return _DirectedChain(msg.shape[1], window, floor, turn, moves).backward(msg)


def sequence_transition(window: int, place_poses=None, radius_m: float | None = None) -> sp.csr_matrix | None:
    """The sequence prior's transition T(i → j) (K × K CSR, rows sum to 1) over the places within
    ``window`` of i along the reference *or* within ``radius_m`` metres of it by the reference
    poses, uniform over them; None (the plain window along the sequence, ``sequence_prior_step``)
    without finite poses or a radius.

    The reference poses turn the chain of reference views into a map: where the reference passes
    a place twice (a loop inside the reference), the belief flows from one pass to the other as
    the working view moves on, instead of only along the pass it happens to be on.
    """
    if radius_m is None or place_poses is None:
        return None
    P = np.asarray(place_poses, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] < 2 or not np.isfinite(P[:, :2]).all() or not radius_m > 0:
        return None
    A = sequence_links(P.shape[0], window, P, radius_m)
    deg = np.asarray(A.sum(axis=1)).ravel()
    return sp.csr_matrix(sp.diags(1.0 / deg) @ A)


def sequence_links(K: int, window: int, place_poses=None, radius_m: float | None = None) -> sp.csr_matrix:
    """(K × K CSR of ones) the places the sequence prior links: within ``window`` along the
    reference, and within ``radius_m`` metres by the reference poses when those are all known."""
    pairs = np.zeros((0, 2), np.int64)
    P = None if place_poses is None else np.asarray(place_poses, dtype=np.float64)
    if radius_m is not None and P is not None and P.ndim == 2 and P.shape[1] >= 2 and np.isfinite(P[:, :2]).all():
        from scipy.spatial import cKDTree

        pairs = cKDTree(P[:, :2]).query_pairs(float(radius_m), output_type="ndarray")
    d = np.arange(-int(window), int(window) + 1)
    ii = np.repeat(np.arange(K), d.size)
    jj = ii + np.tile(d, K)
    ok = (jj >= 0) & (jj < K)
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], ii[ok]])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], jj[ok]])
    A = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(K, K))
    A.data[:] = 1.0  # a pair found both ways counts once
    return A


def _transition_forward(post: np.ndarray, T: sp.csr_matrix, floor: float) -> np.ndarray:
    """``sequence_prior_step`` through a transition matrix: Σ_i post_i T(i → j), then the floor."""
    K = post.size
    pred = T.T @ post
    pred = (1.0 - floor) * pred / max(pred.sum(), 1e-300) + floor / K
    with np.errstate(divide="ignore"):
        return np.log(pred)


def _transition_backward(msg: np.ndarray, T: sp.csr_matrix, floor: float) -> np.ndarray:
    """``sequence_backward_step`` through a transition matrix: β(i) = Σ_j T'(i → j) msg_j."""
    K = msg.size
    out = (1.0 - floor) * (T @ msg) + floor * msg.sum() / K
    return out / max(out.sum(), 1e-300)


def sequence_posteriors(
    S: np.ndarray,
    order,
    *,
    window: int,
    floor: float,
    outlier: float,
    smoothing: bool,
    progress: bool = False,
    transition: sp.csr_matrix | None = None,
    turn: float | None = None,
    learn: tuple | None = None,
    info: dict | None = None,
    contrast: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The sequence prior's place posteriors and the log prior each view was matched under.

    ``S`` (n_q × K) are eq. 4's place scores, ``order`` the working views in time order.  The
    hidden state is the place; the transition is ``sequence_prior_step`` (a symmetric spread
    of ±``window`` places plus a uniform ``floor``).  A view's evidence is its single-view
    posterior p_q(i) ∝ exp(S_qi) mixed with an outlier share, e_q(i) = (1 − ε)·p_q(i) + ε: a
    view the model explains badly (a detector failure, an occlusion, a place it has never
    seen) then scales the belief by at most (1 − ε + ε)/ε instead of by exp of thousands of
    bits' log-likelihood differences (open problem 1, the noise of binary observations, at the
    level of whole views).  ε = 0 is the plain filter of eq. 4's likelihoods.

    ``smoothing``: forward-backward, P(V_q = i | every working view) — the answer a batch run
    over a finished log wants; else the forward filter, P(V_q = i | views up to q).
    ``transition``: a K × K row-stochastic T (``sequence_transition``) in place of the window
    along the sequence.  ``turn``: the directed chain instead (``directed_prior_step``), whose
    state is the place and the direction the working views run along the reference.  ``learn``
    (directed, smoothing): (iterations, strength[, window_max[, max_views]]) — the chain's move
    and turn shares re-estimated on the working views (``learn_directed_moves``) and, with
    ``window_max``, its window chosen by BIC (``_directed_posteriors``); ``info`` receives the
    window, shares and turn used.
    ``contrast`` c: a view's log evidence is c × its scores in units of their own standard
    deviation over the places (``_view_evidence``) instead of its posterior; None = the posterior.
    Returns (log posterior rows, forward log prior rows), both n_q × K.
    """
    if turn is not None:
        return _directed_posteriors(
            S, order, window, floor, outlier, smoothing, float(turn), progress, learn, info, contrast
        )
    n, K = S.shape
    E = _view_evidence(S, outlier, contrast)
    log_prior = np.empty_like(S)
    log_post = np.empty_like(S)
    lp = np.full(K, -np.log(K))
    for q in tqdm(order, disable=not progress, desc="sequence filter", unit="view"):
        log_prior[q] = lp
        row = E[q] + lp
        row -= row.max()
        row -= np.log(np.exp(row).sum())
        log_post[q] = row
        if transition is None:
            lp = sequence_prior_step(np.exp(row), window, floor)
        else:
            lp = _transition_forward(np.exp(row), transition, floor)
    if smoothing:
        # Backward messages β_q = T(e_{q+1} ∘ β_{q+1}), each normalised (the scale of β does
        # not change the posterior).
        lb = np.zeros(K)
        for q in tqdm(order[::-1], disable=not progress, desc="sequence smoother", unit="view"):
            row = E[q] + log_prior[q] + lb
            row -= row.max()
            row -= np.log(np.exp(row).sum())
            log_post[q] = row
            b = E[q] + lb
            b = np.exp(b - b.max())
            with np.errstate(divide="ignore"):
                if transition is None:
                    lb = np.log(sequence_backward_step(b / b.sum(), window, floor))
                else:
                    lb = np.log(_transition_backward(b / b.sum(), transition, floor))
    return log_post, log_prior


def _view_evidence(S: np.ndarray, outlier: float, contrast: float | None = None) -> np.ndarray:
    """log e_q(i): eq. 4's scores, each row shifted to max 0, mixed with the outlier share.

    With ``contrast`` c, a view's scores are first put in units of their own standard deviation
    over the places and scaled by c, log e_q(i) = c (S_qi − max_j S_qj) / sd_j(S_qj): the local
    contrast normalisation of SeqSLAM (Milford & Wyeth 2012), in which every view speaks with
    the same strength — a few nats between its best and its typical place — however many bits
    it has, so the chain weighs a run of views rather than the loudest one.  A view whose scores
    do not vary over the places says nothing (a flat row)."""
    E = S - S.max(axis=1, keepdims=True)
    if contrast is not None:
        finite = np.isfinite(E)
        kept = E if finite.all() else np.where(finite, E, np.nan)
        sd = np.nanstd(kept, axis=1, keepdims=True)
        ok = np.isfinite(sd) & (sd > 0)
        E = np.where(ok, E / np.where(ok, sd, 1.0) * float(contrast), np.where(finite, 0.0, -np.inf))
    if outlier > 0:
        P = np.exp(E)
        P /= P.sum(axis=1, keepdims=True)
        with np.errstate(divide="ignore"):
            E = np.log((1.0 - outlier) * P + outlier)
    return E


def _directed_pass(E, order, window, floor, turn, moves, smoothing, progress, count: bool = False, posteriors=True):
    """One forward(-backward) pass of the directed chain: (log posterior, log prior, Baum–Welch's
    expected moves and turns summed over the sequence when ``count``, see
    ``_DirectedChain.counts``, and the log-likelihood of the working views' evidence under the
    chain, Σ_q log Σ_s prior_q(s)·e_q(s)).  In linear space (each row of E has its maximum at
    0, and the floor keeps every prior positive); without ``posteriors`` the two posterior
    arrays are None (learning passes need only the counts and the likelihood)."""
    K = E.shape[1]
    order = np.asarray(order)
    m = order.size  # the views of this pass, by position in ``order``
    chain = _DirectedChain(K, window, floor, turn, moves)
    prior = np.empty((m, 2, K))
    filt = np.empty((m, 2, K))
    log_post = np.empty_like(E) if posteriors else None
    log_prior = np.empty_like(E) if posteriors else None
    msgs = np.empty((m, 2, K)) if count and smoothing else None  # e_q ∘ β_q, for the counts
    pr = np.full((2, K), 1.0 / (2 * K))
    loglik = 0.0
    for pos in tqdm(range(m), disable=not progress, desc="sequence filter", unit="view"):
        prior[pos] = pr
        a = np.exp(E[order[pos]])[None, :] * pr
        z = max(float(a.sum()), 1e-300)
        loglik += float(np.log(z))
        a /= z
        filt[pos] = a
        pr = chain.predict(a)
    counts, turned = np.zeros(window + 1), 0.0
    with np.errstate(divide="ignore"):
        if smoothing:
            beta = np.ones((2, K))
            for pos in tqdm(range(m - 1, -1, -1), disable=not progress, desc="sequence smoother", unit="view"):
                q = order[pos]
                if posteriors:
                    g = filt[pos] * beta
                    log_post[q] = np.log(g.sum(axis=0) / g.sum())
                b = np.exp(E[q])[None, :] * beta
                b /= max(float(b.sum()), 1e-300)
                if count:
                    msgs[pos] = b
                beta = chain.backward(b)
            if count and m > 1:
                counts, turned = chain.counts(filt[:-1], msgs[1:], prior[1:])
        elif posteriors:
            log_post[order] = np.log(filt.sum(axis=1))
        if posteriors:
            log_prior[order] = np.log(prior.sum(axis=1))
    return log_post, log_prior, counts, turned, loglik


def learn_directed_moves(
    E, order, window: int, floor: float, turn: float, *, iterations: int, strength: float, progress=False
):
    """The directed chain's move shares and turn share, re-estimated by Baum–Welch (EM) on the
    working views themselves (``match.sequence_learn_iter``): how many places of the reference
    the working views advance per view is the ratio of the two logs' speeds and frame rates,
    which no default knows.  ``strength`` s: a Dirichlet prior of s·(n − 1) pseudo-transitions
    at the uniform moves and the configured ``turn``, so a short or ambiguous log stays near
    them.  Stops early once no share moves by ``LEARN_TOL`` in a pass.  Returns (moves, turn)."""
    n = len(order)
    m0 = _moves(window)
    moves, t = m0.copy(), float(turn)
    pseudo = float(strength) * max(n - 1, 0)
    for _ in tqdm(range(int(iterations)), disable=not progress, desc="sequence moves (Baum-Welch)", unit="pass"):
        _, _, counts, turned, _ = _directed_pass(
            E, order, window, floor, t, moves, True, False, count=True, posteriors=False
        )
        total = counts.sum()
        if not total + pseudo > 0:
            break
        new_moves = (counts + pseudo * m0) / (total + pseudo)
        new_t = float((turned + pseudo * turn) / (total + pseudo))
        moved = max(float(np.abs(new_moves - moves).max()), abs(new_t - t))
        moves, t = new_moves, new_t
        if moved < LEARN_TOL:
            break  # EM has settled: a further pass would not move any share by LEARN_TOL
    return moves, t


# learn_directed_moves: EM stops when no share moves by more than this in a pass.
LEARN_TOL = 1e-3
# Windows the directed chain tries when it learns its moves (``match.sequence_window_max``).
WINDOW_CANDIDATES = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32)


def candidate_windows(window: int, window_max: int | None) -> list[int]:
    """The configured window and every ``WINDOW_CANDIDATES`` entry above it up to ``window_max``:
    the search only widens the window, as a log advancing fewer places a view than the
    window reaches is followed by the learnt shares of the shorter moves already."""
    out = {int(window)}
    if window_max is not None and int(window_max) > 0:
        out |= {w for w in WINDOW_CANDIDATES if int(window) < w <= int(window_max)}
    return sorted(out)


def _directed_posteriors(
    S,
    order,
    window: int,
    floor: float,
    outlier: float,
    smoothing: bool,
    turn: float,
    progress,
    learn=None,
    info=None,
    contrast=None,
):
    """``sequence_posteriors`` on the directed chain: states (direction, place), a place's
    evidence shared by both directions; a place's posterior and prior sum the two.

    ``learn`` (smoothing only: it reads the whole working sequence): (iterations, strength,
    window_max[, max_views]) — on at most ``max_views`` consecutive views from the middle of
    the log (0 = all), for each of ``candidate_windows`` the moves and turn of
    ``learn_directed_moves``, and the window whose learnt chain explains the working views best
    by BIC: the log-likelihood of their evidence less ½·log(n − 1) per move share (times the
    contrast c with ``contrast`` evidence), so a wider
    window wins only when the views advance further than the narrower one reaches (a working
    log at a third of the reference's frame rate moves three places a view).  The window,
    moves and turn used go into ``info``."""
    E = _view_evidence(S, outlier, contrast)
    moves, t, w = None, turn, int(window)
    n = len(order)
    if learn is not None and smoothing and int(learn[0]) > 0 and n > 1:
        iterations, strength = int(learn[0]), float(learn[1])
        windows = candidate_windows(window, learn[2] if len(learn) > 2 else None)
        cap = int(learn[3]) if len(learn) > 3 and learn[3] else 0
        full_order, order = order, order
        if cap and n > cap:
            # The moves are a property of the two logs, not of every view: learn them on the
            # middle run of ``cap`` consecutive views, apply them to all.
            lo = (n - cap) // 2
            order = full_order[lo : lo + cap]
        best = None
        for cand in tqdm(windows, disable=not progress or len(windows) < 2, desc="sequence windows", unit="window"):
            m, tc = learn_directed_moves(
                E,
                order,
                cand,
                floor,
                turn,
                iterations=iterations,
                strength=strength,
                progress=progress and len(windows) < 2,
            )
            ll = _directed_pass(E, order, cand, floor, tc, m, False, False, posteriors=False)[4]
            # Contrast evidence is a tempered likelihood (c nats per standard deviation), so the
            # penalty per move share is tempered alike: ½·c·log(n − 1).  Untempered, it kept the
            # window of 2 on a night copy of the walk at every 5th frame (0.05 against 0.97).
            scale = 1.0 if contrast is None else float(contrast)
            bic = ll - scale * 0.5 * cand * np.log(max(len(order) - 1, 2))
            log.debug("sequence prior: window %d, log-likelihood %.1f, BIC %.1f", cand, ll, bic)
            if best is None or bic > best[0]:
                best = (bic, cand, m, tc)
        _, w, moves, t = best
        order = full_order
        log.info(
            "sequence prior: window %d of %s; moves of 0..%d places learnt from the working views %s, turn %.3f",
            w,
            windows,
            w,
            np.array2string(moves, precision=3),
            t,
        )
    if info is not None:
        info["sequence_window"] = np.int64(w)
        info["sequence_moves"] = _moves(w, moves)
        info["sequence_turn"] = np.float64(t)
    log_post, log_prior, _, _, _ = _directed_pass(E, order, w, floor, t, moves, smoothing, progress)
    return log_post, log_prior


def directed_motion(cfg: dict, transition: sp.csr_matrix | None) -> bool:
    """Whether the sequence prior runs the directed chain: ``sequence_motion`` directed, or auto
    without the reference poses and radius that make the reference a map (``transition``, the
    config's ``sequence_transition``, is None: a route, then)."""
    motion = cfg.get("sequence_motion", "auto")
    return motion == "directed" or (motion == "auto" and transition is None)


# sequence_outlier auto: the share on the directed chain (a route) and on the window chain (a map).
OUTLIER_ROUTE = 0.1
OUTLIER_MAP = 0.01


# sequence_contrast auto: nats per standard deviation of a view's scores on the directed chain
# (a route) and on the window chain (a map).
CONTRAST_ROUTE = 0.3
CONTRAST_MAP = 12.0


def sequence_evidence_scale(cfg: dict, directed: bool) -> float | None:
    """The contrast c of a view's evidence (``match.sequence_evidence``, ``sequence_contrast``),
    or None where the evidence is the view's posterior (``sequence_evidence: posterior``).

    ``sequence_contrast: auto`` is c = 0.3 on the directed chain and 12 on the window chain.
    Along a route the chain can weigh a run of views, and a weak voice per view lets it: on the
    image sets and their harder copies (night, 640x360, 160x120) the sequence prior rose on
    every one, none fell.  Over a map the belief spreads through the radius links and needs
    each view's (verified) evidence to settle it, so a view speaks far louder there — but every
    view alike: at 12 the laser logs' sequence prior rose on 4 of 10 (fhw 0.688 -> 0.738) and
    fell on none, where at 0.3 it fell on 5 of 6 (fhw 0.489) and at 10 or 15 it lost a query on
    one or two logs."""
    if cfg.get("sequence_evidence", "contrast") == "posterior":
        return None
    value = cfg.get("sequence_contrast", "auto")
    if value == "auto":
        return CONTRAST_ROUTE if directed else CONTRAST_MAP
    return float(value)


def sequence_outlier(cfg: dict, directed: bool) -> float:
    """The outlier share ε of a view's evidence (``match.sequence_outlier``; ``auto`` by chain).

    On the directed chain the learnt moves and window hold the belief to the route, and a view
    whose evidence disagrees with it is more often wrong than the chain: ε = 0.1 caps a view's
    pull at 11:1 on the posterior evidence; the contrast evidence (``sequence_evidence_scale``)
    bounds each view's pull by itself there, so ``auto`` mixes in no share (0.1 of a near-flat
    contrast row would drown it).  On the window chain over a map, with the radius links, the
    belief spreads and needs the views' evidence to settle: ε = 0.01 (100:1) on either."""
    value = cfg.get("sequence_outlier", "auto")
    if value == "auto":
        if not directed:
            return OUTLIER_MAP
        return 0.0 if sequence_evidence_scale(cfg, directed) is not None else OUTLIER_ROUTE
    return float(value)


def _positive(value) -> bool:
    try:
        return float(value) > 0
    except (TypeError, ValueError):
        return False


class PlaceViews:
    """The reference views of each place: a scanned view and the views rendered from it share a
    place (``place_sequence``, fim.h5: its position among the scanned views).  Without rendered
    views every view is its own place and both maps are the identity."""

    def __init__(self, place_sequence, n_views: int):
        g = np.arange(n_views) if place_sequence is None else np.asarray(place_sequence, dtype=np.int64)
        if g.shape != (n_views,):
            raise DataError(
                f"{g.size} place positions for {n_views} reference views",
                hint=rerun("build-fim"),
            )
        self.group = np.unique(g, return_inverse=True)[1].reshape(-1)
        self.n = int(self.group.max(initial=-1)) + 1
        self.identity = self.n == n_views
        order = np.argsort(self.group, kind="stable")
        starts = np.searchsorted(self.group[order], np.arange(self.n))
        # Each place's first view (its scanned one: the rendered ones follow it) gives its pose.
        self.first = order[starts]
        self.rank = np.empty(n_views, np.int64)
        self.rank[order] = np.arange(n_views) - starts[self.group[order]]
        self.size = np.bincount(self.group, minlength=self.n)

    def places(self, S: np.ndarray) -> np.ndarray:
        """(n_q × places) the log-sum over each place's views of ``S`` (n_q × views)."""
        if self.identity:
            return S
        out = np.full((S.shape[0], self.n), -np.inf)
        for k in range(int(self.size.max())):  # the k-th view of every place that has one
            sel = np.flatnonzero(self.rank == k)
            out[:, self.group[sel]] = np.logaddexp(out[:, self.group[sel]], S[:, sel])
        return out

    def expand(self, S: np.ndarray, log_post: np.ndarray, log_prior: np.ndarray):
        """The places' log posterior and log prior back on the views: a place's posterior split in
        proportion to its views' exp(S), its prior evenly (so each still sums to 1 over views)."""
        if self.identity:
            return log_post, log_prior
        size = np.log(self.size)[self.group][None, :]
        with np.errstate(invalid="ignore"):
            share = S - self.places(S)[:, self.group]
        share = np.where(np.isfinite(share), share, -size)
        return log_post[:, self.group] + share, log_prior[:, self.group] - size


def match_settings(match_cfg: dict) -> dict:
    """The ``match`` section with its defaults filled in, checked."""
    cfg = dict(MATCH_DEFAULTS)
    cfg.update(
        {
            k: v
            for k, v in (match_cfg or {}).items()
            if v is not None
            or k in ("prior_weights", "place_poses", "place_sequence", "sequence_radius_m", "confidence_radius_m")
        }
    )
    if cfg["prior"] not in ("uniform", "sequence", "file"):
        raise ConfigError(
            f"match.prior must be uniform, sequence or file, not {cfg['prior']!r}", hint="set match.prior to uniform"
        )
    if not (0.0 <= float(cfg["sequence_floor"]) <= 1.0):
        raise ConfigError(
            f"match.sequence_floor must lie in [0, 1], not {cfg['sequence_floor']!r}",
            hint="e.g. match.sequence_floor 0.01",
        )
    if cfg["sequence_outlier"] != "auto" and not (0.0 <= float(cfg["sequence_outlier"]) < 1.0):
        raise ConfigError(
            f"match.sequence_outlier must lie in [0, 1), not {cfg['sequence_outlier']!r}",
            hint="e.g. match.sequence_outlier auto (or 0.01)",
        )
    if cfg["sequence_evidence"] not in ("contrast", "posterior"):
        raise ConfigError(
            f"match.sequence_evidence must be contrast or posterior, not {cfg['sequence_evidence']!r}",
            hint="set match.sequence_evidence to contrast",
        )
    if cfg["sequence_contrast"] != "auto" and not _positive(cfg["sequence_contrast"]):
        raise ConfigError(
            f"match.sequence_contrast must be auto or > 0, not {cfg['sequence_contrast']!r}",
            hint="e.g. match.sequence_contrast auto (or 0.3)",
        )
    if cfg["sequence_motion"] not in ("auto", "window", "directed"):
        raise ConfigError(
            f"match.sequence_motion must be auto, window or directed, not {cfg['sequence_motion']!r}",
            hint="set match.sequence_motion to auto",
        )
    if not (0.0 <= float(cfg["sequence_turn"]) <= 1.0):
        raise ConfigError(
            f"match.sequence_turn must lie in [0, 1], not {cfg['sequence_turn']!r}",
            hint="e.g. match.sequence_turn 0.05",
        )
    if int(cfg["sequence_learn_iter"]) < 0:
        raise ConfigError(
            f"match.sequence_learn_iter must be >= 0, not {cfg['sequence_learn_iter']!r}",
            hint="e.g. match.sequence_learn_iter 10 (0 = the uniform moves)",
        )
    if not float(cfg["sequence_learn_strength"]) >= 0:
        raise ConfigError(
            f"match.sequence_learn_strength must be >= 0, not {cfg['sequence_learn_strength']!r}",
            hint="e.g. match.sequence_learn_strength 0.1",
        )
    if cfg.get("sequence_learn_max_views") is not None and int(cfg["sequence_learn_max_views"]) < 0:
        raise ConfigError(
            f"match.sequence_learn_max_views must be >= 0, not {cfg['sequence_learn_max_views']!r}",
            hint="e.g. match.sequence_learn_max_views 2000 (0 = every view)",
        )
    if cfg.get("sequence_window_max") is not None and int(cfg["sequence_window_max"]) < 0:
        raise ConfigError(
            f"match.sequence_window_max must be >= 0, not {cfg['sequence_window_max']!r}",
            hint="e.g. match.sequence_window_max 8 (0 = sequence_window only)",
        )
    if int(cfg["sequence_window"]) < 0:
        raise ConfigError("match.sequence_window must be >= 0", hint="e.g. match.sequence_window 5")
    r = cfg.get("confidence_radius_m")
    if r is not None and not float(r) > 0:
        raise ConfigError(
            f"match.confidence_radius_m must be > 0 or null, not {r!r}", hint="e.g. match.confidence_radius_m 3.0"
        )
    r = cfg.get("sequence_radius_m")
    if r is not None and not float(r) > 0:
        raise ConfigError(
            f"match.sequence_radius_m must be > 0 or null, not {r!r}", hint="e.g. match.sequence_radius_m 2.0"
        )
    if not (0.0 <= float(cfg["new_place_prior"]) < 1.0):
        raise ConfigError(
            f"match.new_place_prior must lie in [0, 1), not {cfg['new_place_prior']!r}",
            hint="e.g. match.new_place_prior 0.1",
        )
    return cfg


def _file_prior(weights, K: int) -> np.ndarray:
    if weights is None:
        raise ConfigError(
            "match.prior is file but no prior weights were given",
            hint="set match.prior_file to a CSV of one weight per reference place",
        )
    w = np.asarray(weights, dtype=np.float64).ravel()
    if w.size != K:
        raise DataError(
            f"the prior gives {w.size} weights for {K} reference places",
            hint="give one weight per reference place, in place order",
        )
    if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise DataError("prior weights must be finite, >= 0 and not all zero", hint="check the prior file")
    with np.errstate(divide="ignore"):
        return np.log(w / w.sum())


def place_scores(model, Z_ref, X_query, match_cfg: dict, *, block_weights=None) -> np.ndarray:
    """log Σ_j z_ij α_j P(x_q | Θ_j) for every working view q and place i (n_q × K): eq. 4's
    likelihood term, the costly part of matching, independent from one view to the next."""
    cfg = match_settings(match_cfg)
    Lc = model.log_likelihood(X_query, block_weights)
    return place_log_scores(Lc, Z_ref, z_floor=float(cfg["z_floor"]), chunk_size=int(cfg["chunk_size"]))


def match_views_sparse(
    model,
    Z_ref,
    X_query,
    match_cfg: dict,
    *,
    block_weights=None,
    temperature: float = 1.0,
) -> dict:
    """Eq. 4 against many places by the capped candidate search (``model.candidate_log_likelihood``).

    Each working view is scored exactly on its candidate components only (the truncated
    posterior of ``bmmplace.model.truncated``), so a query costs the same against 10³ or 10⁵
    places.  Returns ``log_posterior`` as n_q × K CSR (the places with a candidate component;
    every other place has posterior 0 under the truncation), ``best_place``, ``confidence`` and
    ``log_evidence``.  Priors ``uniform`` and ``file``; the sequence prior needs the dense
    ``match_views``.
    """
    cfg = match_settings(match_cfg)
    tau = _temperature(temperature)
    if cfg["prior"] not in ("uniform", "file"):
        raise ConfigError(
            f"the candidate search of eq. 4 takes the uniform or the file prior, not {cfg['prior']}",
            hint="set match.prior to uniform",
        )
    Zs = Z_ref if sp.issparse(Z_ref) and Z_ref.format == "csr" else sparse_z(Z_ref, float(cfg["z_floor"]))
    K = Zs.shape[0]
    L = model.candidate_log_likelihood(X_query, block_weights)
    S = sparse_place_log_scores(L, Zs)
    nq = S.shape[0]
    St = S.data / tau
    lp = None
    if cfg["prior"] == "file":
        lp = _file_prior(cfg.get("prior_weights"), K)[S.indices]
        St = St + lp
    log_post_data, lse, best, conf = _csr_row_normalise(St, S.indptr, S.indices)
    # The evidence in the model's own units (untempered), as ``match_views`` gives it.
    if tau == 1.0:
        log_ev = lse - (np.log(K) if lp is None else 0.0)
    else:
        log_ev = _csr_row_normalise(S.data if lp is None else S.data + lp, S.indptr, S.indices)[1]
        log_ev -= np.log(K) if lp is None else 0.0
    log_post = sp.csr_matrix((log_post_data, S.indices.copy(), S.indptr.copy()), shape=(nq, K))
    return {"log_posterior": log_post, "best_place": best, "confidence": conf, "log_evidence": log_ev}


def _temperature(temperature) -> float:
    """τ of eq. 4's tempered scores, checked (a corrupt calibration is one clear error)."""
    tau = float(temperature)
    if not (np.isfinite(tau) and tau > 0):
        raise DataError(
            f"the temperature must be a positive number, not {temperature!r}",
            hint="the calibration is corrupt; rerun train-em",
        )
    return tau


def _csr_row_normalise(v, indptr, indices):
    """Per CSR row of values ``v``: (v − logsumexp(row), the logsumexp, the column of the
    row's largest value, exp of its normalised value); an empty row has logsumexp −inf,
    place 0 and confidence 0."""
    n = indptr.size - 1
    cnt = np.diff(indptr)
    has = np.flatnonzero(cnt)
    lse = np.full(n, -np.inf)
    best = np.zeros(n, np.int64)
    conf = np.zeros(n)
    if not has.size:
        return v.copy(), lse, best, conf
    starts = indptr[:-1][has]
    rows = np.repeat(np.arange(n), cnt)
    with np.errstate(invalid="ignore"):
        mx = np.full(n, -np.inf)
        mx[has] = np.maximum.reduceat(v, starts)
        e = np.exp(v - mx[rows])
    e[~np.isfinite(e)] = 0.0
    sm = np.zeros(n)
    sm[has] = np.add.reduceat(e, starts)
    with np.errstate(divide="ignore"):
        lse[has] = np.log(sm[has]) + mx[has]
    out = v - lse[rows]
    # The first entry of each row at the row's maximum.
    at = np.flatnonzero(v == mx[rows])
    first = np.unique(rows[at], return_index=True)[1]
    best[rows[at[first]]] = indices[at[first]]
    conf[has] = np.exp(mx[has] - lse[has])
    return out, lse, best, conf


def match_views(
    model,
    Z_ref,
    X_query,
    match_cfg: dict,
    *,
    block_weights=None,
    temperature: float = 1.0,
    query_order=None,
    progress: bool = False,
    scores=None,
) -> dict[str, np.ndarray]:
    """Eq. 4 for every working view.

    Returns ``log_posterior`` (n_q × K, each row's logsumexp = 0), ``log_likelihood`` (n_q × K,
    log Σ_j z_ij α_j P(x | Θ_j) before the prior), ``log_evidence`` (n_q,: log Σ_i P(V=i) of that,
    untempered), ``best_place`` and ``confidence`` (posterior of the best place).

    ``block_weights``: per-block weights of the model's log-likelihood (None = the fit's).
    ``temperature`` τ: the place scores enter as exp(log-likelihood / τ) (τ = 1: eq. 4 as is).
    ``query_order``: the working views' indices in time order, for the sequence prior
    (default: the given order).  ``match_cfg["prior_weights"]``: one weight per place when
    ``prior`` is ``file``.  ``scores``: the place scores (``place_scores``) when already
    computed, e.g. per chunk of working views on worker processes.
    """
    cfg = match_settings(match_cfg)
    tau = _temperature(temperature)
    S = place_scores(model, Z_ref, X_query, cfg, block_weights=block_weights) if scores is None else scores
    nq = S.shape[0]
    K = S.shape[1]
    St = S if tau == 1.0 else S / tau
    extra: dict = {}  # what the sequence prior learnt on the working views (its move shares)
    # log_ref: log Σ_i P(V=i) exp(St_i), the normaliser of eq. 4.
    if cfg["prior"] == "uniform":
        log_post, log_ref = _log_normalise(St)
        log_ref -= np.log(K)
        log_prior = None
    elif cfg["prior"] == "file":
        lp = _file_prior(cfg.get("prior_weights"), K)
        log_post, log_ref = _log_normalise(St + lp)
        log_prior = lp[None, :]
    else:
        order = np.arange(nq) if query_order is None else np.asarray(query_order, dtype=np.int64)
        if order.shape != (nq,) or not np.array_equal(np.sort(order), np.arange(nq)):
            raise DataError(
                f"query_order must be a permutation of the {nq} working views",
                hint="pass each working view's index once, in time order",
            )
        # Rendered reference views (``features.render``) share their source's place: the chain
        # runs over places, each place's evidence the log-sum of its views' scores (eq. 4 sums
        # over a place's views), and a place's posterior is shared out by those scores after.
        views = PlaceViews(cfg.get("place_sequence"), K)
        poses = cfg.get("place_poses")
        poses = None if poses is None else np.asarray(poses)[views.first]
        T = sequence_transition(int(cfg["sequence_window"]), poses, cfg.get("sequence_radius_m"))
        directed = directed_motion(cfg, T)
        contrast = sequence_evidence_scale(cfg, directed)
        info: dict = {}
        log_post, log_prior = sequence_posteriors(
            views.places(St),
            order,
            window=int(cfg["sequence_window"]),
            floor=float(cfg["sequence_floor"]),
            outlier=sequence_outlier(cfg, directed),
            smoothing=bool(cfg["sequence_smoothing"]),
            progress=progress,
            transition=None if directed else T,
            turn=float(cfg["sequence_turn"]) if directed else None,
            learn=(
                int(cfg["sequence_learn_iter"]),
                float(cfg["sequence_learn_strength"]),
                int(cfg["sequence_window_max"] or 0),
                int(cfg["sequence_learn_max_views"] or 0),
            ),
            info=info,
            contrast=contrast,
        )
        log_post, log_prior = views.expand(St, log_post, log_prior)
        extra.update(info)
        extra["sequence_contrast"] = np.float64(contrast or 0.0)  # 0: the posteriors were the evidence
        log_ref = None
    if log_ref is None or tau != 1.0:
        # The evidence in the model's own units (the new-place model compares against it).
        if log_prior is None:
            log_ref = _log_normalise(S)[1] - np.log(K)
        else:
            log_ref = _log_normalise(S + log_prior)[1]
    best = np.argmax(log_post, axis=1)
    return {
        "log_posterior": log_post,
        "log_likelihood": S,
        "log_evidence": log_ref,
        "best_place": best.astype(np.int64),
        "confidence": np.exp(log_post[np.arange(nq), best]),
        **extra,
    }
