"""Variational Bayes for the Bernoulli mixture (beyond the paper, which fits by EM only).

``VBMixture`` supplies ``MixtureBase`` with the mean-field updates of q(z) q(α) q(Θ)
(Bishop §10.2): q(Θ_dj) = Beta(A, B) with A = a_d + T, B = b_d + N_j − T, q(α) = Dirichlet(γ)
with γ = α0 + N_j, and the ELBO as bound.  With the detector channel the expected true-bit
counts T come from the geometric means exp E[log θ], exp E[log(1 − θ)] under q (the VB form
of EM's nested channel step).

Its Beta prior ``vb_beta_prior`` defaults to Beta(0.01, 0.01): the posterior mean
(T + 0.01)/(N_j + 0.02) is EM's MAP under Beta(1.01, 1.01) for the same counts.  A flat prior
lets the ELBO merge all views into one component (a one-view component predicts a bit it has
with 2/3 only), which leaves eq. 4 nothing to tell places apart by.  Components with fewer
expected views than ``prune_threshold`` are dropped after the fit.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from scipy.special import betaln, digamma, gammaln

from bmmplace.config import Config
from bmmplace.errors import ConfigError
from bmmplace.model.base import THETA_EPS, FitSetup, MixtureBase

log = logging.getLogger(__name__)

_DEFAULTS = Config().model  # the estimator's defaults are the config schema's

__all__ = ["VBMixture"]


class VBMixture(MixtureBase):
    """Bernoulli mixture fitted by variational Bayes.

    Parameters beyond ``MixtureBase``'s
    -----------------------------------
    vb_beta_prior : (a, b) > 0 of the Beta prior on each θ.  A sparse prior (a, b ≪ 1): under a
        near-uniform one a component fitted to one view predicts its bits with probability
        (1 + a)/(1 + a + b) ≈ 2/3, and the ELBO prefers to merge all views into one component
        (on the intel log: M = 455 → 1, every place alike).
    weight_concentration : Dirichlet prior α0 on α (default 1/M; small values prune).
    prune_threshold : drop components with fewer expected views than this.

    Fitted beyond the base's: ``beta_a_``, ``beta_b_`` (N × M, q(Θ)) and
    ``weight_concentration_`` (M, q(α)).
    """

    method = "vb"
    _own_arrays = ("vb_beta_prior",)

    def __init__(
        self,
        n_components=_DEFAULTS.n_components,
        *,
        vb_beta_prior=tuple(_DEFAULTS.vb_beta_prior),
        weight_concentration=_DEFAULTS.weight_concentration,
        prune_threshold=_DEFAULTS.prune_threshold,
        **params,
    ):
        super().__init__(n_components, **params)
        self.vb_beta_prior = tuple(vb_beta_prior)
        self.weight_concentration = weight_concentration
        self.prune_threshold = prune_threshold

    def _check_own_params(self):
        va, vb = self.vb_beta_prior
        if not (va > 0 and vb > 0):
            raise ConfigError(
                f"model.vb_beta_prior must be two positive numbers, not {self.vb_beta_prior!r}",
                hint="e.g. model.vb_beta_prior [0.01, 0.01]",
            )

    def _beta_prior(self):
        return self.vb_beta_prior

    def _point_estimate(self, T, n_j, a, b):
        # Predictions use the posterior mean (see _set_components).
        return (T + a) / (n_j + a + b)

    def _alpha0(self, M):
        return self.weight_concentration if self.weight_concentration is not None else 1.0 / M

    def _expected_true(self, Nk, S, params, setup: FitSetup):
        """Expected true-bit counts T (N × M) behind the observed counts S (channel step).

        Under q: an observed 1 was a true 1 with r1 = g1(1−fn) / (g1(1−fn) + g0·fp), an observed
        0 with r0 = g1·fn / (g1·fn + g0(1−fp)), g1 = exp E[log θ], g0 = exp E[log(1−θ)];
        T = r0·N_j + (r1 − r0)·S.  Without noise, or before the first q(Θ) exists, T = S.
        """
        if not (setup.noisy and params is not None):
            return S.toarray() if sp.issparse(S) else S.copy()
        dt = setup.dtype
        fpf, fnf = setup.fp[:, None].astype(dt), setup.fn[:, None].astype(dt)
        A, B = params["A"], params["B"]
        dab = digamma(A + B)
        g1 = np.exp(digamma(A) - dab).astype(dt)
        g0 = np.exp(digamma(B) - dab).astype(dt)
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

    def _step(self, stats, params, state, chunks, setup: FitSetup):
        """The q(Θ), q(α) updates, then the E-step operands and the ELBO's KL terms."""
        Nk, S = stats
        T = self._expected_true(Nk, S, params, setup)
        a, b = setup.a, setup.b
        A = T.astype(np.float64) + a[:, None]
        B = (Nk[None, :] - T).astype(np.float64)
        np.maximum(B, 0, out=B)
        B += b[:, None]
        params = {"A": A, "B": B, "gamma": self._alpha0(Nk.size) + Nk, "Nk": Nk}
        return params, self._operands(params, setup)

    def _operands(self, params, setup: FitSetup):
        """(D, c + E[log α], −KL(q(α) ‖ p(α)) − KL(q(Θ) ‖ p(Θ))): expectations under q."""
        dt = setup.dtype
        w, fp, fn, a, b = setup.w, setup.fp, setup.fn, setup.a, setup.b
        A, B = params["A"], params["B"]
        dab = digamma(A + B)
        elt = (digamma(A) - dab).astype(dt)
        el1 = (digamma(B) - dab).astype(dt)
        if setup.noisy:
            g1, g0 = np.exp(elt), np.exp(el1)
            fpf, fnf = fp[:, None].astype(dt), fn[:, None].astype(dt)
            l_one = np.log(g1 * (1 - fnf) + g0 * fpf)
            l_zero = np.log(g1 * fnf + g0 * (1 - fpf))
        else:
            l_one, l_zero = elt, el1
        wf = w[:, None].astype(dt)
        D = ((l_one - l_zero) * wf).astype(dt)
        c = (l_zero * wf).sum(axis=0, dtype=np.float64)
        gam = params["gamma"]
        elog_pi = digamma(gam) - digamma(gam.sum())
        a0 = self._alpha0(gam.size)
        kl_pi = (
            gammaln(gam.sum())
            - gammaln(gam).sum()
            - gammaln(a0 * gam.size)
            + gam.size * gammaln(a0)
            + ((gam - a0) * elog_pi).sum()
        )
        aa, bb = a[:, None], b[:, None]
        kl_th = betaln(aa, bb) - betaln(A, B) + (A - aa) * elt + (B - bb) * el1
        kl_th = float((kl_th * w[:, None]).sum())
        return D, c + elog_pi, -(kl_pi + kl_th)

    def _set_components(self, params, dt):
        # Predictions use the posterior means: for one new view this is the exact predictive
        # under q (the features are independent under q(Θ_j), and the channel is linear in θ),
        # P(x_d = 1 | j) = fp + E[θ_jd]·(1 − fp − fn); likewise E[α_j].  The fit's q(z) uses
        # exp E[log θ] instead (Bishop §10.2), as the ELBO requires.
        A, B = params["A"], params["B"]
        self._theta_t = np.clip(A / (A + B), THETA_EPS, 1 - THETA_EPS).astype(dt)
        self.weights_ = params["gamma"] / params["gamma"].sum()
        self.beta_a_, self.beta_b_, self.weight_concentration_ = A, B, params["gamma"]

    def _finish(self):
        keep = self.counts_ >= self.prune_threshold
        if keep.all():
            return
        if not keep.any():
            keep[np.argmax(self.counts_)] = True
        log.info("variational Bayes pruned %d of %d components", int((~keep).sum()), keep.size)
        self._theta_t = np.ascontiguousarray(self._theta_t[:, keep])
        self.weights_ = self.weights_[keep] / self.weights_[keep].sum()
        self.counts_ = self.counts_[keep]
        self.beta_a_, self.beta_b_ = self.beta_a_[:, keep], self.beta_b_[:, keep]
        self.weight_concentration_ = self.weight_concentration_[keep]
        self.per_view_ = False
        self._ops = None
