"""Stage ``train-em``: the FIM → a fitted, calibrated Bernoulli mixture (``model.h5``).

The mixture of eqs. 1–3 is fitted to the reference views (the FIM's columns, i.e. the
places × features matrix ``FIM.T``) by ``BernoulliMixture`` (EM or variational Bayes), then
calibrated on them (``calibration.Calibration``: learnt block weights, new-place model,
temperature; true places by the reference poses within ``evaluate.radius_m`` when the FIM has
them).  The responsibilities Z of the reference views are stored with it: eq. 4 needs them.
"""

from __future__ import annotations

import inspect
import logging

import numpy as np

from bmmplace import schema
from bmmplace.stages.build_fim import read_fim

log = logging.getLogger(__name__)


def _takes_client(fit) -> bool:
    try:
        return "client" in inspect.signature(fit).parameters
    except (TypeError, ValueError):
        return False


def fit_model(X, blocks, cfg: dict, place_poses=None, *, initial_resp=None, engine=None, place_sequence=None):
    """The mixture of the ``model`` config fitted to places × features ``X`` and calibrated:
    (model, calibration, Z).  ``place_poses``: the reference poses (places × 3), or None;
    ``place_sequence``: each place's position in the scanned sequence (fim.h5's), or None.
    ``initial_resp``: a starting Z (places × components) instead of the config's ``init`` — the
    warm start of ``map extend`` from the components it already has.  ``engine``: a
    ``bmmplace.parallel.Engine``; with ``parallel.engine: dask`` its client runs the estimator's
    E-step, when the estimator takes one.

    The one place a model is made from a config; ``combinations`` fits its subsets with it too.
    """
    from bmmplace.model.calibration import Calibration, split_config
    from bmmplace.model.mixture import BernoulliMixture

    est_cfg, cal_cfg = split_config(cfg["model"])
    model = BernoulliMixture.from_config(est_cfg, seed=cfg["seed"])
    fit_kwargs = {"blocks": blocks, "initial_resp": initial_resp}
    # ---- dask engine -> the estimator's E-step -------------------------------------------
    # An estimator whose ``fit`` takes ``client`` (a dask.distributed Client) maps its E-step
    # over chunks of places on it and reduces the sufficient statistics for the M-step.  The
    # client is asked for (a LocalCluster started, or the scheduler dialled) only then.
    if engine is not None and engine.engine == "dask" and _takes_client(model.fit):
        fit_kwargs["client"] = engine.client()
    # ---------------------------------------------------------------------------------------
    model.fit(X, **fit_kwargs)
    cal = Calibration.fit(
        model,
        X,
        **cal_cfg,
        place_poses=place_poses,
        radius_m=cfg["evaluate"]["radius_m"],
        place_sequence=place_sequence,
        seed=cfg["seed"],
    )
    return model, cal, cal.responsibilities(model, X)


def run(ctx, prov: schema.Provenance) -> None:
    with schema.open_artifact(ctx.path("build-fim"), "fim") as f:
        d = read_fim(f)
    from bmmplace.parallel import Engine

    X = d["fim"].T.tocsr()  # places × features
    with Engine(ctx.cfg) as engine:
        model, cal, Z = fit_model(
            X,
            np.asarray(d["feature_block"], dtype=object),
            ctx.cfg,
            d["place_poses"],
            engine=engine,
            place_sequence=d["place_sequence"],
        )
    write_model(ctx.path("train-em"), prov, model, cal, Z, d["place_ids"], d["feature_block"])


def write_model(path, prov: schema.Provenance, model, cal, Z, place_ids, feature_blocks) -> None:
    """model.h5 of a fitted, calibrated mixture (train-em, and the grown model of ``map extend``)."""

    def fill(h):
        for name, arrays in (("model", model.to_arrays()), ("calibration", cal.to_arrays())):
            g = h.create_group(name)
            for key, value in arrays.items():
                value = np.asarray(value)
                if value.dtype.kind in "OU":
                    schema.write_strings(g, key, value.ravel().tolist())
                else:
                    g.create_dataset(key, data=value)
        h.create_dataset("responsibilities", data=np.asarray(Z, dtype=np.float64))
        schema.write_strings(h, "place_ids", place_ids)
        schema.write_strings(h, "feature_blocks", feature_blocks)

    schema.write_artifact(path, "model", prov, fill)
    log.info(
        "train-em: %d components, %d iterations, converged %s, lower bound %.4g, temperature %.3g",
        len(model.weights_),
        model.n_iter_,
        model.converged_,
        model.lower_bound_,
        cal.temperature,
    )


def read_model(h):
    """(model, calibration, Z, place ids) from an open ``model.h5``."""
    from bmmplace.errors import ArtifactError
    from bmmplace.model.calibration import Calibration
    from bmmplace.model.mixture import BernoulliMixture

    def arrays(name):
        if name not in h:
            raise ArtifactError(
                f"model.h5 has no {name} group",
                path=h.filename,
                hint="it was written by an older version; rerun train-em",
            )
        out = {}
        for key in h[name]:
            ds = h[name][key]
            out[key] = np.asarray(ds.asstr()[()], dtype=object) if ds.dtype.kind == "O" else ds[()]
        return out

    return (
        BernoulliMixture.from_arrays(arrays("model")),
        Calibration.from_arrays(arrays("calibration")),
        h["responsibilities"][()],
        schema.read_strings(h, "place_ids"),
    )
