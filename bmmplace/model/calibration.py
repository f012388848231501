"""What is fitted on top of the mixture and eq. 4, on the reference sequence: ``Calibration``.

Three things, each by leave-one-out on the reference views (view k is matched against the
other reference places, as a working view is matched against all of them), all beyond the paper:

* **Learnt block weights** (open problem 2, ``model.weighting: learnt``): per-block weights w_b
  on the model's log-likelihood that maximise the mean log posterior mass on view k's true
  places.  The place scores are linear in the weights, P = Σ_b w_b P_b + const, so each block's
  (views × places) score matrix P_b is computed once; the objective and its exact gradient are
  a few passes over them, and L-BFGS on log w (bounded to [2^-6, 2^4]) takes a fraction of a second.
* **The new-place model** ``p_new``: a new-place hypothesis, a component fitted like the others
  to a view that shares no bits (``MixtureBase.empty_view_theta``), through the same channel and
  block weights.  Its log-likelihood ratio d against the places under the prior is hundreds of
  nats wide on real logs, so a plain Bayes ratio saturates at 0 or 1; a logistic fit of
  seen-vs-new on d (balanced classes) gives p_new = σ(a·d + b + logit(new_place_prior)), a > 0.
  A seen pseudo-query is view k against all places but itself; a new one, against the places
  that do not show its place.
* **A temperature** τ (``model.temperature: learnt``): eq. 4 with the place scores divided by τ,
  τ chosen so that the best place's posterior is a calibrated probability that the best place is
  a true one (the log loss of that event over the seen pseudo-queries, minimised over log τ).
  Without it, a wrong match decided by thousands of bits comes out at P ≈ 1.

True places of reference view k: the other reference views within ``radius_m`` (the
evaluation's ``evaluate.radius_m``) when the reference poses are known — so a loop closed inside
the reference counts as true — else the views within ``learn_window`` of k in the sequence.
With ``learn_pairs: revisits`` the weights are learnt only on views the reference passes again
(by pose), each matched against the other passes only: its own pass — the run of consecutive
views around it within the radius — is left out, as a working view taken on another day has no
view of its own pass among the places; ``both`` uses each such view once each way.  With
``learn_pairs: apart`` (the default) a view is matched only against the views more than
``learn_window`` views away from it in the sequence, its true places those within the radius
by pose: matched against every other view, its true place is nearly always the scan taken a
moment before or after, which every block finds, while a working view is never that scan.

This module sits above both the model and ``posterior`` and uses only their public names.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from bmmplace.errors import ConfigError, DataError
from bmmplace.model.base import logsumexp_rows
from bmmplace.model.posterior import (
    match_settings,
    match_views,
    place_log_scores,
    place_scores,
    sequence_links,
    sparse_z,
)

log = logging.getLogger(__name__)

__all__ = ["Calibration", "ReferenceTruth", "split_config", "KEYS"]

# Keys of the ``model`` config section that belong to the calibration, not to the estimator.
KEYS = ("learn_window", "learn_max_views", "learn_pairs", "temperature")
TEMPERATURES = ("learnt", "none")
LEARN_PAIRS = ("neighbours", "apart", "revisits", "both", "auto")
# adapt_weights: at most this many per-block working scores (views × places × blocks) are held.
ADAPT_MAX_ELEMENTS = 30_000_000
# learn_pairs auto: revisit pairs from this many revisited reference views on.
MIN_REVISITED = 30
# learn_pairs apart: pseudo-queries with a true place more than learn_window views away, at least.
MIN_APART = 10


def split_config(model_cfg: dict) -> tuple[dict, dict]:
    """The ``model`` section as (estimator keys, calibration settings for ``Calibration.fit``).

    ``weighting: learnt`` fits the estimator with equal weights and learns the weights here.
    """
    est = {k: v for k, v in model_cfg.items() if k not in KEYS}
    learn = est.get("weighting") == "learnt"
    if learn:
        est["weighting"] = "none"
    cal = {k: model_cfg[k] for k in KEYS if k in model_cfg}
    cal["learn_weights"] = learn
    return est, cal


class ReferenceTruth:
    """Which reference places show the place of reference view k (k itself excluded).

    ``place_poses`` (n × 2 or more, x and y in metres, all finite) with ``radius_m``: the places
    within the radius; otherwise the places within ``window`` views in the sequence.
    ``positions`` (n,): each place's position in the sequence (default 0…n−1); a rendered view
    (``features.render``) has its source's, so it is neither its source's neighbour nor apart
    from it: the same moment, seen the other way.
    """

    def __init__(self, n: int, *, window: int, place_poses=None, radius_m=None, positions=None):
        self.n = n
        self.window = max(1, int(window))
        self.pos = np.arange(n) if positions is None else np.asarray(positions, dtype=np.int64).reshape(-1)
        if self.pos.shape != (n,):
            raise DataError(
                f"{self.pos.size} sequence positions for {n} reference places",
                hint="give one position per reference view",
            )
        self.xy = None
        if place_poses is not None:
            P = np.asarray(place_poses, dtype=np.float64)
            if P.ndim != 2 or P.shape[0] != n or P.shape[1] < 2:
                raise DataError(
                    f"place_poses must be (places × 3) for the {n} reference places, got {P.shape}",
                    hint="give one x, y, theta row per reference view",
                )
            if np.isfinite(P[:, :2]).all():
                if radius_m is None or not radius_m > 0:
                    raise ConfigError(
                        f"true places by pose need a positive radius, not {radius_m!r}", hint="set evaluate.radius_m"
                    )
                self.xy = P[:, :2]
                self.radius = float(radius_m)
        self.source = "poses" if self.xy is not None else "window"

    def _dist(self, idx):
        return np.abs(self.pos[idx][:, None] - self.pos[None, :])

    def true_places(self, idx) -> np.ndarray:
        """(len(idx) × n) bool: place i shows the place of view idx[r]."""
        d = self._dist(idx)
        if self.xy is None:
            return (d > 0) & (d <= self.window)
        geo = np.linalg.norm(self.xy[idx][:, None, :] - self.xy[None, :, :], axis=2)
        return (geo <= self.radius) & (d > 0)

    def same_pass(self, idx) -> np.ndarray:
        """(len(idx) × n) bool: the views of view idx[r]'s own pass — the run of consecutive views
        around it that all lie within the radius of it (by pose), or within ``window`` views."""
        d = self._dist(idx)
        if self.xy is None:
            return d <= self.window
        out = np.zeros((len(idx), self.n), bool)
        for r, k in enumerate(np.asarray(idx)):
            near = np.linalg.norm(self.xy - self.xy[k], axis=1) <= self.radius
            far = np.flatnonzero(~near)
            lo = far[far < k]
            hi = far[far > k]
            out[r, (lo[-1] + 1 if lo.size else 0) : (hi[0] if hi.size else self.n)] = True
        return out

    def revisited(self, chunk: int = 512) -> np.ndarray:
        """(n,) bool: views whose place the reference shows again on another pass (by pose)."""
        if self.xy is None:
            return np.zeros(self.n, bool)
        out = np.zeros(self.n, bool)
        for s in range(0, self.n, chunk):
            idx = np.arange(s, min(s + chunk, self.n))
            out[idx] = (self.true_places(idx) & ~self.same_pass(idx)).any(axis=1)
        return out

    def apart(self) -> np.ndarray:
        """(n,) bool: views with a true place (by pose) more than ``window`` views away from them;
        none without poses, where the true places are the window itself.  From the pairs within
        the radius (a KD-tree), so a day of logging costs its pairs, not views²."""
        out = np.zeros(self.n, bool)
        if self.xy is None:
            return out
        from scipy.spatial import cKDTree

        pairs = cKDTree(self.xy).query_pairs(self.radius, output_type="ndarray")
        far = pairs[np.abs(self.pos[pairs[:, 0]] - self.pos[pairs[:, 1]]) > self.window]
        out[far.ravel()] = True
        return out

    def unrelated_places(self, idx) -> np.ndarray | None:
        """(len(idx) × n) bool: the places a *new* pseudo-query for view idx[r] is matched against.

        By pose: the places outside the radius.  By sequence: the places more than
        10 × window views away (None when the sequence is too short for any).
        """
        if self.xy is None:
            gap = 10 * self.window
            if self.n < 2 * gap + 3:
                return None
            return self._dist(idx) > gap
        geo = np.linalg.norm(self.xy[idx][:, None, :] - self.xy[None, :, :], axis=2)
        return geo > self.radius


def block_log_likelihoods(model, X) -> list[np.ndarray]:
    """Each block's log P(x | Θ_j) alone (views × components, α left out): place scores are
    linear in the block weights, so the weight searches combine these."""
    nb = model.block_labels_.size
    return [model.log_likelihood(X, np.eye(nb)[b], mixing=False) for b in range(nb)]


def main_components(model, Zs) -> tuple[np.ndarray, np.ndarray]:
    """Each place's main component (its largest z; the only one with one component per place)
    and the constant log α_j + log z_ij of its score: (components, constants), one per row of
    the sparse responsibilities ``Zs`` (places × components, no empty row).  With these eq. 4's
    place scores are linear in the block weights, as the weight searches need."""
    rows = np.repeat(np.arange(Zs.shape[0]), np.diff(Zs.indptr))
    main = np.lexsort((-Zs.data, rows))[Zs.indptr[:-1]]  # each row's largest z
    cols = Zs.indices[main]
    return cols, np.log(model.weights_)[cols] + np.log(Zs.data[main])


def coherence_objective(u, const, Pb, A, u0, lam: float) -> tuple[float, np.ndarray]:
    """(J, ∂J/∂u) of ``Calibration.coherent_weights``: J(u) = −mean_q log c_q + λ‖u − u₀‖² with
    c_q = P_q · A P_{q+1}, P_q = softmax(const + Σ_b e^{u_b} Pb[b]_q) over places, rows of the
    ``Pb`` (views × places, one per block) in time order and ``A`` the places linked (CSR)."""
    wv = np.exp(u)
    S = const + sum(a * L for a, L in zip(wv, Pb))
    S -= S.max(axis=1, keepdims=True)
    P = np.exp(S)
    P /= P.sum(axis=1, keepdims=True)
    nxt = np.asarray(A @ P[1:].T).T  # (A P_{q+1})_i
    prv = np.asarray(A.T @ P[:-1].T).T  # (Aᵀ P_q)_j
    c = np.maximum(np.einsum("qi,qi->q", P[:-1], nxt), 1e-300)
    m = c.size
    val = -float(np.mean(np.log(c))) + lam * float(np.sum((u - u0) ** 2))
    # ∂c_q/∂S_q = P_q ∘ (A P_{q+1} − c_q), ∂c_q/∂S_{q+1} = P_{q+1} ∘ (Aᵀ P_q − c_q).
    G = np.zeros_like(P)
    G[:-1] -= P[:-1] * (nxt - c[:, None]) / (m * c[:, None])
    G[1:] -= P[1:] * (prv - c[:, None]) / (m * c[:, None])
    g = np.array([np.sum(G * L) for L in Pb]) * wv + 2 * lam * (u - u0)
    return val, g


@dataclass
class Calibration:
    """Block weights, temperature and new-place model of a fitted mixture (see module docs)."""

    block_weights: np.ndarray
    temperature: float = 1.0
    new_place_scale: float = 1.0
    new_place_offset: float = 0.0
    truth: str = "none"  # how true places were decided: poses | window | none
    learnt_objective: float = float("nan")  # learnt weights: mean log mass on true places
    learnt_objective_equal: float = float("nan")  # the same with equal weights

    # ------------------------------------------------------------------ construction
    @classmethod
    def identity(cls, model) -> Calibration:
        """No calibration: the fit's block weights, τ = 1 and the plain Bayes ratio for p_new."""
        return cls(block_weights=np.asarray(model.block_weights_, float).copy())

    @classmethod
    def fit(
        cls,
        model,
        X,
        *,
        learn_weights: bool = False,
        learn_window: int = 2,
        learn_max_views: int = 400,
        learn_pairs: str = "neighbours",
        temperature: str = "none",
        place_poses=None,
        radius_m=None,
        place_sequence=None,
        seed=None,
    ) -> Calibration:
        """Calibrate ``model`` on its reference views ``X`` (places × features, sequence order).

        ``place_poses`` (places × 3) with ``radius_m`` decide the true places when given and
        finite, else ``learn_window``; ``place_sequence`` (places,) each place's position in the
        scanned sequence (``ReferenceTruth``'s ``positions``; None: 0…n−1).  ``seed`` draws the
        ``learn_max_views`` pseudo-queries.
        """
        if temperature not in TEMPERATURES:
            raise ConfigError(
                f"model.temperature must be one of {', '.join(TEMPERATURES)}, not {temperature!r}",
                hint="set model.temperature to none",
            )
        if learn_pairs not in LEARN_PAIRS:
            raise ConfigError(
                f"model.learn_pairs must be one of {', '.join(LEARN_PAIRS)}, not {learn_pairs!r}",
                hint="set model.learn_pairs to neighbours",
            )
        n = X.shape[0]
        truth = ReferenceTruth(
            n, window=learn_window, place_poses=place_poses, radius_m=radius_m, positions=place_sequence
        )
        cal = cls.identity(model)
        cal.truth = truth.source
        rng = np.random.default_rng(seed)
        idx = np.arange(n) if n <= learn_max_views else np.sort(rng.choice(n, learn_max_views, replace=False))
        if learn_weights:
            widx, revisits, gap = idx, np.zeros(idx.size, bool), 0
            if learn_pairs == "apart":
                apart = np.flatnonzero(truth.apart())
                if apart.size >= MIN_APART:
                    gap = truth.window
                    widx = apart
                    if apart.size > learn_max_views:
                        widx = np.sort(rng.choice(apart, learn_max_views, replace=False))
                else:
                    log.info(
                        "learnt weighting: %d reference views have a true place more than %d views away (by pose); "
                        "matching against neighbours",
                        apart.size,
                        truth.window,
                    )
            if learn_pairs in ("revisits", "auto", "both"):
                rev = np.flatnonzero(truth.revisited())
                if rev.size >= (1 if learn_pairs != "auto" else MIN_REVISITED):
                    ridx = rev
                    if rev.size > learn_max_views:
                        ridx = np.sort(rng.choice(rev, learn_max_views, replace=False))
                    if learn_pairs == "both":
                        widx = np.concatenate([idx, ridx])
                        revisits = np.concatenate([revisits, np.ones(ridx.size, bool)])
                    else:
                        widx, revisits = ridx, np.ones(ridx.size, bool)
                else:
                    log.info("learnt weighting: %d reference views revisited; matching against neighbours", rev.size)
            cal._learn_weights(model, X, widx, truth, revisits=revisits, gap=gap)
        S = cal._fit_new_place(model, X, idx, truth)
        if temperature == "learnt":
            cal._fit_temperature(S, idx, truth)
        return cal

    def _learn_weights(self, model, X, idx, truth: ReferenceTruth, *, revisits=None, gap: int = 0) -> None:
        """Block weights that best match each reference view to its true places (module docs)."""
        nb = model.block_labels_.size
        n = X.shape[0]
        if n < 3:
            log.warning("learnt weighting needs at least 3 reference views; keeping equal weights")
            return
        t0 = time.perf_counter()
        ones = np.ones(nb)
        self.block_weights = ones
        Zs = sparse_z(model.predict_proba(X, ones), 1e-10)
        one = bool(np.all(np.diff(Zs.indptr) == 1))
        logw = np.log(model.weights_)
        Lb = block_log_likelihoods(model, X[idx])
        if one:
            # One component per place: eq. 4's place score is that component's (α, z folded in).
            cols = Zs.indices
            const = logw[cols] + np.log(Zs.data)
            Pb = [L[:, cols] for L in Lb]
        target = truth.true_places(idx)
        other = truth._dist(idx) > 0  # not itself, nor a view of the same moment
        if revisits is not None and np.any(revisits):
            # A working view comes from another pass: its own pass is not among the candidates.
            rv = np.asarray(revisits, bool)
            other[rv] &= ~truth.same_pass(idx[rv])
            target &= other
        if gap > 0:
            # learn_pairs apart: the views next to k in the sequence are left out of its candidates.
            other &= truth._dist(idx) > gap
            target &= other
        has = target.any(axis=1)
        if not has.any():
            log.warning("learnt weighting: no reference view has a true place among the others; keeping equal weights")
            return
        if not has.all():
            # Views with no other view of their place (by pose) cannot rank anything.
            idx, target, other = idx[has], target[has], other[has]
            Lb = [L[has] for L in Lb]
            if one:
                Pb = [P[has] for P in Pb]

        def scores(wv):
            if one:
                return const + sum(wb * L for wb, L in zip(wv, Pb))
            return place_log_scores(sum(wb * L for wb, L in zip(wv, Lb)) + logw, Zs)

        def objective(u):
            wv = np.exp(u)
            P = scores(wv)
            P[~other] = -np.inf
            l_all = logsumexp_rows(P, axis=1)
            A = np.exp(P - l_all[:, None])
            Pt = np.where(target, P, -np.inf)
            l_t = logsumexp_rows(Pt, axis=1)
            T = np.exp(Pt - l_t[:, None])
            val = float(np.mean(l_t - l_all))
            if one:
                g = np.array([np.mean(np.sum((T - A) * L, axis=1)) for L in Pb])
            else:
                # Non-hard Z: the gradient through eq. 4's sum is left to finite differences.
                return -val
            return -val, -g * wv

        bounds = [(np.log(2.0**-6), np.log(2.0**4))] * nb
        u0 = np.zeros(nb)
        base = -objective(u0)[0] if one else -objective(u0)
        with np.errstate(under="ignore", invalid="ignore"):
            res = minimize(objective, u0, jac=one, method="L-BFGS-B", bounds=bounds, options={"maxiter": 100})
        wv = np.exp(res.x)
        best = float(-res.fun)
        if not np.isfinite(best) or best < base:
            wv, best = np.ones(nb), base
        self.block_weights = wv
        self.learnt_objective = best
        self.learnt_objective_equal = base
        log.info(
            "learnt block weights in %.2f s (true places by %s): %s (objective %.4f, equal weights %.4f)",
            time.perf_counter() - t0,
            truth.source,
            ", ".join(f"{lab}={w:.3g}" for lab, w in zip(model.block_labels_, wv)),
            best,
            base,
        )

    def _fit_new_place(self, model, X, idx, truth: ReferenceTruth):
        """Scale and offset of p_new's log-likelihood ratio (module docs); returns the
        pseudo-queries' place scores (len(idx) × n) for the temperature."""
        Xs = X[idx]
        S = place_log_scores(
            model.log_likelihood(Xs, self.block_weights), sparse_z(model.predict_proba(X, self.block_weights), 1e-10)
        )
        far = truth.unrelated_places(idx)
        if far is None:
            return S
        bg = self.new_place_log_likelihood(model, Xs)
        seen_rows = truth.true_places(idx).any(axis=1)
        other = truth._dist(idx) > 0  # not itself, nor a view of the same moment
        d = []
        for rows, mask in ((seen_rows, other), (np.ones(len(idx), bool), far)):
            cnt = mask.sum(axis=1)
            ok = (cnt > 0) & rows
            lref = logsumexp_rows(np.where(mask, S, -np.inf), axis=1) - np.log(np.maximum(cnt, 1))
            d.append((bg - lref)[ok])
        if d[0].size == 0 or d[1].size == 0:
            log.warning(
                "p_new calibration: no %s pseudo-queries; p_new keeps the plain Bayes ratio",
                "seen" if d[0].size == 0 else "new",
            )
            return S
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
        self.new_place_scale = a
        self.new_place_offset = float(res.x[1]) - a * float(np.mean(x))
        log.info(
            "p_new calibration: scale %.4g, offset %.4g (on %d seen and %d new pseudo-queries)",
            self.new_place_scale,
            self.new_place_offset,
            d[0].size,
            d[1].size,
        )
        return S

    def _fit_temperature(self, S, idx, truth: ReferenceTruth) -> None:
        """τ minimising the log loss of "the best place is a true place" under P_best(τ)."""
        target = truth.true_places(idx)
        rows = target.any(axis=1)
        other = truth._dist(idx) > 0  # not itself, nor a view of the same moment
        P = np.where(other, S, -np.inf)[rows]
        best = np.argmax(P, axis=1)
        y = target[rows][np.arange(best.size), best]
        if y.size == 0 or y.all() or not y.any():
            log.info(
                "temperature: the %d leave-one-out matches are all %s; τ stays 1",
                y.size,
                "right" if y.size and y.all() else "wrong",
            )
            return
        gap = P - P[np.arange(best.size), best][:, None]  # ≤ 0, -inf for k itself

        def loss(u):
            g = gap / np.exp(u)
            log_conf = -logsumexp_rows(g, axis=1)  # log P_best
            log_wrong = np.log(-np.expm1(np.minimum(log_conf, -1e-300)))
            return -float(np.mean(np.where(y, log_conf, log_wrong)))

        with np.errstate(under="ignore", divide="ignore"):
            res = minimize_scalar(loss, bounds=(np.log(1e-3), np.log(1e4)), method="bounded")
            before = loss(0.0)
        if res.fun < before:
            self.temperature = float(np.exp(res.x))
        log.info(
            "temperature %.4g (log loss of the best match %.4f, %.4f at τ = 1; %d of %d right)",
            self.temperature,
            min(res.fun, before),
            before,
            int(y.sum()),
            y.size,
        )

    # ------------------------------------------------------------------ use
    def responsibilities(self, model, X) -> np.ndarray:
        """Z of the reference views under the calibrated block weights (eq. 4 needs them)."""
        return model.predict_proba(X, self.block_weights)

    def new_place_log_likelihood(self, model, X) -> np.ndarray:
        """log P(x | a new place): the empty-view component, through the channel and weights."""
        theta = model.empty_view_theta()[:, None]
        return model.theta_log_likelihood(X, theta, self.block_weights).ravel()

    def match(
        self,
        model,
        Z_ref,
        X_query,
        match_cfg: dict,
        *,
        query_order=None,
        progress: bool = False,
        engine=None,
        rescore=None,
    ) -> dict:
        """Eq. 4 under this calibration (``posterior.match_views``) plus ``p_new`` (n_q,).

        ``engine`` (``bmmplace.parallel.Engine``): the place scores of each chunk of working
        views are computed as one task on its workers (they are independent from view to view);
        the prior, which may link the views along the sequence, is applied here after.
        ``rescore``: a function of the (n_q × K) place scores, the engine and the block weights
        they were scored under, returning new scores and a dict of arrays to keep (the geometric
        verification, ``features.scanmatch.verify_scores``), applied before the prior.
        """
        cfg = match_settings(match_cfg)
        weights = np.asarray(self.block_weights, float)
        # Single view only: under the sequence prior the adapted weights lost on three sets
        # (infinite-corridor 0.701 -> 0.658, intel, nordland-a) and won on three.
        if cfg.get("adapt_weights") and cfg.get("ordered") and cfg["prior"] != "sequence":
            adapted = self.coherent_weights(model, Z_ref, X_query, cfg, query_order=query_order)
            if adapted is not None:
                weights = adapted
        scores = None
        if engine is not None and not engine.in_process:
            n = X_query.shape[0]
            size = max(int(engine.chunk_size), -(-n // (4 * engine.workers)))
            chunks = [X_query[s : s + size] for s in range(0, n, size)]
            if len(chunks) >= 2:
                shared = (model, Z_ref, cfg, weights)
                scores = np.vstack(engine.map(_score_task, chunks, shared=shared, desc="eq. 4", progress=progress))
        kept: dict = {}
        if rescore is not None:
            if scores is None:
                scores = place_scores(model, Z_ref, X_query, cfg, block_weights=weights)
            scores, kept = rescore(scores, engine, weights)
        out = match_views(
            model,
            Z_ref,
            X_query,
            cfg,
            block_weights=weights,
            temperature=self.temperature,
            query_order=query_order,
            progress=progress,
            scores=scores,
        )
        nq = out["log_posterior"].shape[0]
        out.update(kept)
        out["block_weights"] = weights
        pn = float(cfg["new_place_prior"])
        if pn <= 0:
            out["p_new"] = np.zeros(nq)
            return out
        bg = model.theta_log_likelihood(X_query, model.empty_view_theta()[:, None], weights).ravel()
        logit = self.new_place_scale * (bg - out["log_evidence"]) + self.new_place_offset + np.log(pn) - np.log1p(-pn)
        out["p_new"] = 0.5 * (1 + np.tanh(0.5 * np.clip(logit, -700, 700)))  # stable sigmoid
        return out

    def coherent_weights(self, model, Z_ref, X_query, match_cfg: dict, *, query_order=None) -> np.ndarray | None:
        """Block weights refined on the time-ordered working views themselves (``adapt_weights``).

        Reference views taken on the same pass as their neighbours flatter the blocks that change
        with the robot's heading or the light; a working log taken on another day says which
        blocks still hold, without labels: consecutive working views q, q+1 should fall on places
        the sequence prior links.  With P_w(· | q) eq. 4's single-view posterior under weights w
        and A the places the sequence prior links (``posterior.sequence_links``: the window along
        the reference, and the places within ``sequence_radius_m`` by pose), the weights minimise

            J(u) = −mean_q log Σ_ij P_w(i | q) A_ij P_w(j | q+1) + λ·‖u − u₀‖²,   w = exp(u),

        u₀ the learnt (reference) log weights and λ = ``adapt_strength``.  The place scores are
        linear in w for one component per place, so each block's (views × places) scores are
        computed once and J with its exact gradient (``coherence_objective``) is a few passes over
        them; a place of several components enters by its main one (largest z), and the weights
        found serve eq. 4's full sum.  Returns None (keep the learnt weights) with fewer than two
        blocks or three views, a place without a component, more than ``ADAPT_MAX_ELEMENTS``
        scores, or no improvement of J.
        """
        cfg = match_settings(match_cfg)
        nb = model.block_labels_.size
        nq, K = X_query.shape[0], Z_ref.shape[0]
        if nb < 2 or nq < 3 or K < 2:
            return None
        if nq * K * nb > ADAPT_MAX_ELEMENTS:
            log.info(
                "adapt_weights: %d views x %d places x %d blocks is too many scores; learnt weights kept", nq, K, nb
            )
            return None
        Zs = sparse_z(Z_ref, 1e-10)
        if np.any(np.diff(Zs.indptr) == 0):
            log.info("adapt_weights: a place without a component; learnt weights kept")
            return None
        t0 = time.perf_counter()
        order = np.arange(nq) if query_order is None else np.asarray(query_order, dtype=np.int64)
        cols, const = main_components(model, Zs)
        Xo = X_query[order]
        Pb = [L[:, cols] for L in block_log_likelihoods(model, Xo)]
        A = sequence_links(K, int(cfg["sequence_window"]), cfg.get("place_poses"), cfg.get("sequence_radius_m"))
        u0 = np.log(np.maximum(np.asarray(self.block_weights, float), 1e-300))
        lam = float(cfg["adapt_strength"])

        def objective(u):
            return coherence_objective(u, const, Pb, A, u0, lam)

        with np.errstate(under="ignore"):
            bounds = [(a - np.log(16.0), a + np.log(16.0)) for a in u0]
            res = minimize(objective, u0, jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": 100})
        if not np.isfinite(res.fun) or res.fun > objective(u0)[0]:
            return None
        wv = np.exp(res.x)
        log.info(
            "adapt_weights in %.2f s on %d working views: %s (coherence %.4f -> %.4f)",
            time.perf_counter() - t0,
            nq,
            ", ".join(f"{lab}={w:.3g}" for lab, w in zip(model.block_labels_, wv)),
            -objective(u0)[0],
            -float(res.fun),
        )
        return wv

    # ------------------------------------------------------------------ persistence
    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "block_weights": np.asarray(self.block_weights, float),
            "temperature": np.float64(self.temperature),
            "new_place_scale": np.float64(self.new_place_scale),
            "new_place_offset": np.float64(self.new_place_offset),
            "truth": np.str_(self.truth),
            "learnt_objective": np.float64(self.learnt_objective),
            "learnt_objective_equal": np.float64(self.learnt_objective_equal),
        }

    @classmethod
    def from_arrays(cls, arrays: dict) -> Calibration:
        need = ("block_weights", "temperature", "new_place_scale", "new_place_offset")
        missing = [k for k in need if k not in arrays]
        if missing:
            raise DataError(
                f"calibration arrays lack {', '.join(missing)}",
                hint="the model file is incomplete or from an older version; rerun train-em",
            )
        g = {k: np.asarray(v) for k, v in arrays.items()}

        def scalar(k, default):
            if k not in g:
                return default
            v = g[k].item() if g[k].size == 1 else g[k]
            return v.decode() if isinstance(v, bytes) else v

        return cls(
            block_weights=np.asarray(g["block_weights"], float),
            temperature=float(scalar("temperature", 1.0)),
            new_place_scale=float(scalar("new_place_scale", 1.0)),
            new_place_offset=float(scalar("new_place_offset", 0.0)),
            truth=str(scalar("truth", "none")),
            learnt_objective=float(scalar("learnt_objective", np.nan)),
            learnt_objective_equal=float(scalar("learnt_objective_equal", np.nan)),
        )


def _score_task(Xc, shared) -> np.ndarray:
    """The place scores of one chunk of working views (a task of ``Calibration.match``)."""
    model, Z_ref, cfg, block_weights = shared
    return place_scores(model, Z_ref, Xc, cfg, block_weights=block_weights)
