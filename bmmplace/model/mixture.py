"""The public entry to the Bernoulli mixture of Section IV: ``BernoulliMixture``.

``BernoulliMixture(n_components, method="em" | "vb", **params)`` makes the estimator of that
method — ``em.EMMixture`` (MAP-EM, eqs. 1-3) or ``vb.VBMixture`` (variational Bayes), both
``base.MixtureBase`` — and ``BernoulliMixture.from_config`` / ``from_arrays`` make one from the
``model`` config section or from stored arrays.  The fitted estimator offers ``fit``,
``predict_proba``, ``log_likelihood(X, block_weights=…)``, ``prior()``, ``score_samples``,
``predict``, ``score``, ``to_arrays``.  See ``base`` for the model and what goes beyond the paper.
"""

from __future__ import annotations

import inspect

import numpy as np

from bmmplace.errors import ConfigError, DataError
from bmmplace.model.base import ConvergenceWarning, MixtureBase
from bmmplace.model.em import EMMixture
from bmmplace.model.vb import VBMixture

__all__ = ["BernoulliMixture", "ConvergenceWarning", "MixtureBase", "EMMixture", "VBMixture", "ESTIMATORS"]

ESTIMATORS: dict[str, type[MixtureBase]] = {"em": EMMixture, "vb": VBMixture}


def _params(cls) -> set[str]:
    out = set()
    for klass in cls.__mro__:
        if "__init__" in vars(klass):
            out |= {p for p in inspect.signature(klass.__init__).parameters if p not in ("self", "params")}
    return out


def _estimator_class(method) -> type[MixtureBase]:
    if method not in ESTIMATORS:
        raise ConfigError(f"model.method must be em or vb, not {method!r}", hint="set model.method to em")
    return ESTIMATORS[method]


class BernoulliMixture:
    """Bernoulli mixture model of a FIM: ``BernoulliMixture(M, method="em", ...)`` returns an
    ``EMMixture`` (MAP-EM, eqs. 1-3), ``method="vb"`` a ``VBMixture``; see those for parameters."""

    def __new__(cls, n_components="views", *, method="em", **params) -> MixtureBase:
        return _estimator_class(method)(n_components, **params)

    @staticmethod
    def from_config(model_cfg: dict, *, seed: int) -> MixtureBase:
        """An unfitted estimator from the estimator's keys of the ``model`` config section.

        The section names the settings of both methods; those of the other method are left
        out.  (The keys of ``calibration`` — learnt weights, temperature — are not the
        estimator's: ``calibration.split_config`` separates them.)
        """
        c = dict(model_cfg)
        cls = _estimator_class(c.pop("method", "em"))
        everything = set().union(*(_params(k) for k in ESTIMATORS.values())) - {"random_state", "verbose"}
        unknown = sorted(set(c) - everything)
        if unknown:
            raise ConfigError(
                f"unknown key(s) in the model section: {', '.join(unknown)}",
                hint=f"known keys: {', '.join(sorted(everything | {'method'}))}",
            )
        own = _params(cls)
        kw = {
            k: (tuple(v) if k in ("beta_prior", "vb_beta_prior", "bic_range") else v) for k, v in c.items() if k in own
        }
        n_comp = kw.pop("n_components", "views")
        return cls(n_comp, random_state=seed, **kw)

    @staticmethod
    def from_arrays(arrays: dict) -> MixtureBase:
        """Restore a model written by ``to_arrays`` (values may be h5py datasets or numpy)."""
        if "method" not in arrays:
            raise DataError("model arrays lack method", hint="the model file is incomplete; rerun train-em")
        method = np.asarray(arrays["method"])
        method = method.item() if method.size == 1 else method
        method = method.decode() if isinstance(method, bytes) else str(method)
        if method not in ESTIMATORS:
            raise DataError(
                f"model arrays name an unknown method {method!r}",
                hint="the model file is from another tool; rerun train-em",
            )
        return ESTIMATORS[method].from_arrays(arrays)
