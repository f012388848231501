"""Stage ``train-em``: the FIM → a fitted Bernoulli mixture (``model.h5``).

The mixture of eqs. 1–3 is fitted to the reference views (the FIM's columns, i.e. the
places × features matrix ``FIM.T``) by ``BernoulliMixture`` (EM or variational Bayes).
The responsibilities Z of the reference views are stored with it: eq. 4 needs them.
"""
from __future__ import annotations

import logging

import numpy as np

from bmmplace import schema
from bmmplace.stages.build_fim import read_fim

log = logging.getLogger(__name__)


def fit_model(X, blocks, cfg: dict):
    """The mixture of the ``model`` config fitted to places × features ``X``: (model, Z).

    The one place a model is made from a config; ``combinations`` fits its subsets with it too.
    """
    from bmmplace.model.mixture import BernoulliMixture

    model = BernoulliMixture.from_config(cfg["model"], seed=cfg["seed"])
    model.fit(X, blocks=blocks)
    return model, model.predict_proba(X)


def run(ctx, prov: schema.Provenance) -> None:
    with schema.open_artifact(ctx.path("build-fim"), "fim") as f:
        d = read_fim(f)
    X = d["fim"].T.tocsr()                       # places × features
    model, Z = fit_model(X, np.asarray(d["feature_block"], dtype=object), ctx.cfg)
    arrays = model.to_arrays()

    def fill(h):
        g = h.create_group("model")
        for key, value in arrays.items():
            value = np.asarray(value)
            if value.dtype.kind in "OU":
                schema.write_strings(g, key, value.ravel().tolist())
            else:
                g.create_dataset(key, data=value)
        h.create_dataset("responsibilities", data=np.asarray(Z, dtype=np.float64))
        schema.write_strings(h, "place_ids", d["place_ids"])
        schema.write_strings(h, "feature_blocks", d["feature_block"])

    schema.write_artifact(ctx.path("train-em"), "model", prov, fill)
    log.info("train-em: %d components, %d iterations, converged %s, lower bound %.4g",
             len(model.weights_), model.n_iter_, model.converged_, model.lower_bound_)


def read_model(h):
    from bmmplace.model.mixture import BernoulliMixture

    g = h["model"]
    arrays = {}
    for key in g:
        ds = g[key]
        arrays[key] = np.asarray(ds.asstr()[()], dtype=object) if ds.dtype.kind == "O" else ds[()]
    return BernoulliMixture.from_arrays(arrays), h["responsibilities"][()], schema.read_strings(h, "place_ids")
