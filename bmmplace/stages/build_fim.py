"""Stage ``build-fim``: blocks of bits → the Feature Incidence Matrix (``fim.h5``).

The FIM (Fig. 1b) has one row per binary feature and one column per reference view (place);
a one means the feature was observed at that place.  Rows of every selected block are
stacked, each labelled with its sensor (``camera1``, ``laser``) and feature type (``sift``,
``lines``, …), so any combination of sensors can be fitted and compared.  The working views
are stored in the same rows, as the observations matched later by eq. 4.  The reference
views' poses (from ``features.h5``, NaN where unknown) go along as ``place_poses``: the
calibration of train-em decides true places by them.  Each row also records its column within
its block (``feature_column``), so the working views of a run against a map are stacked in the
map's rows without recomputing the map's FIM (``map_working``).
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from bmmplace import schema
from bmmplace.errors import ConfigError
from bmmplace.stages.binarise import read_blocks
from bmmplace.stages.extract import read_poses

log = logging.getLogger(__name__)


def select_blocks(available: list[str], wanted) -> list[str]:
    """Blocks named by ``fim.blocks`` (a block label, or a sensor name meaning all its blocks)."""
    if wanted is None:
        return list(available)
    if isinstance(wanted, str):
        wanted = [wanted]
    out = []
    for w in wanted:
        hits = [b for b in available if b == w or b.split("/", 1)[0] == w]
        if not hits:
            raise ConfigError(
                f"fim.blocks names {w!r}, which this run does not have",
                path="config",
                hint=f"available blocks: {', '.join(available) or 'none'}",
            )
        out += [h for h in hits if h not in out]
    return out


def assemble(blocks: dict, names: list[str], drop_constant: bool, *, with_columns: bool = False):
    """Stack blocks into (fim features × places, working features × queries, labels).

    ``with_columns``: also return each row's column within its block (``feature_column``).
    """
    ref_parts, work_parts, sensor, ftype, fname, bnames, columns = [], [], [], [], [], [], []
    for name in names:
        r, w, bits = blocks[name]
        keep = np.ones(r.shape[1], dtype=bool)
        if drop_constant and r.shape[0] > 0:
            counts = np.asarray(r.sum(axis=0)).ravel()
            # A row seen at no place, or at every place, carries no information about which
            # place a view is (e.g. Table II row 6, MaxDim/MinDim >= 1, is always true).
            keep = (counts > 0) & (counts < r.shape[0])
        idx = np.flatnonzero(keep)
        # Every row kept: the block itself, not a copy (memory on long logs).
        ref_parts.append(r if len(idx) == r.shape[1] else r[:, idx])
        work_parts.append(w if len(idx) == w.shape[1] else w[:, idx])
        s, t = (name.split("/", 1) + [""])[:2]
        sensor += [s] * len(idx)
        ftype += [t] * len(idx)
        fname += [bits[i] for i in idx]
        bnames += [name] * len(idx)
        columns.append(idx)
    n_ref = next(iter(blocks.values()))[0].shape[0] if blocks else 0
    n_work = next(iter(blocks.values()))[1].shape[0] if blocks else 0
    ref = sp.hstack(ref_parts, format="csr") if ref_parts else sp.csr_matrix((n_ref, 0), dtype=bool)
    work = sp.hstack(work_parts, format="csr") if work_parts else sp.csr_matrix((n_work, 0), dtype=bool)
    del ref_parts, work_parts
    out = (
        ref.T.tocsr().astype(bool, copy=False),
        work.T.tocsr().astype(bool, copy=False),
        sensor,
        ftype,
        fname,
        bnames,
    )
    if with_columns:
        return (*out, np.concatenate(columns).astype(np.int64) if columns else np.zeros(0, np.int64))
    return out


def map_working(map_fim, work_blocks: dict) -> sp.csr_matrix:
    """The working views (features × queries) in the rows of a map's FIM (its open fim.h5).

    Row r is column ``feature_column[r]`` of block ``feature_block[r]``: the rows ``assemble``
    kept when the map was built, so the matrix is the one a combined run stacks.
    """
    from bmmplace.errors import ArtifactError

    if "feature_column" not in map_fim:
        raise ArtifactError("the map's fim.h5 has no feature_column", path=map_fim.filename, hint="rebuild the map")
    rows_block = schema.read_strings(map_fim, "feature_block")
    cols = map_fim["feature_column"][()]
    parts = []
    for name in schema.read_strings(map_fim, "block_names"):
        sel = np.flatnonzero(np.asarray(rows_block, dtype=object) == name)
        parts.append(work_blocks[name][1][:, cols[sel]])
    n_work = next(iter(work_blocks.values()))[1].shape[0] if work_blocks else 0
    work = sp.hstack(parts, format="csr") if parts else sp.csr_matrix((n_work, 0), dtype=bool)
    return work.T.tocsr().astype(bool)


def run(ctx, prov: schema.Provenance) -> None:
    if ctx.map_dir is not None:
        return _run_against_map(ctx, prov)
    with schema.open_artifact(ctx.path("binarise"), "binary") as h:
        ref_ids, work_ids, blocks = read_blocks(h)
    with schema.open_artifact(ctx.path("extract"), "features") as f:
        place_poses = _poses_of(ref_ids, *read_poses(f, "reference"))
    names = select_blocks(list(blocks), ctx.cfg["fim"]["blocks"])
    fim, work, sensor, ftype, fname, bnames, columns = assemble(
        blocks, names, ctx.cfg["fim"]["drop_constant"], with_columns=True
    )
    blocks.clear()  # the stacked copy is all that is written
    if fim.shape[0] == 0:
        from bmmplace.errors import DataError

        raise DataError(
            "the FIM has no informative feature rows (every bit is constant over the reference)",
            path=ctx.path("binarise"),
            hint="check the input data, or set fim.drop_constant=false",
        )

    def fill(f):
        schema.write_csr(f, "fim", fim)
        schema.write_csr(f, "working", work)
        schema.write_strings(f, "sensor", sensor)
        schema.write_strings(f, "feature_type", ftype)
        schema.write_strings(f, "feature_name", fname)
        schema.write_strings(f, "feature_block", bnames)
        f.create_dataset("feature_column", data=columns)
        schema.write_strings(f, "block_names", names)
        schema.write_strings(f, "place_ids", ref_ids)
        schema.write_strings(f, "query_ids", work_ids)
        f.create_dataset("place_poses", data=place_poses)

    schema.write_artifact(ctx.path("build-fim"), "fim", prov, fill)
    log.info(
        "build-fim: %d features x %d places (%.2f%% ones), %d working views, blocks %s",
        fim.shape[0],
        fim.shape[1],
        100.0 * fim.nnz / max(1, fim.shape[0] * fim.shape[1]),
        work.shape[1],
        ", ".join(names),
    )


def _run_against_map(ctx, prov: schema.Provenance) -> None:
    """fim.h5 of a run against a map: the working views in the map's rows, the FIM linked (schema)."""
    with schema.open_artifact(ctx.path("binarise"), "binary") as h:
        work_ids = schema.read_strings(h, "working_ids")
        names = schema.read_strings(h, "block_names")
        blocks = {n: (None, schema.read_csr(h["blocks"][n], "working", bool), None) for n in names}
    with schema.open_artifact(ctx.map_path("build-fim"), "fim") as m:
        work = map_working(m, blocks)
        copied = {k: schema.read_strings(m, k) for k in ("sensor", "feature_type", "feature_name", "feature_block")}
        copied["block_names"] = schema.read_strings(m, "block_names")
        copied["place_ids"] = schema.read_strings(m, "place_ids")
        columns, poses, shape = m["feature_column"][()], m["place_poses"][()], m["fim"]["shape"][()]

    def fill(f):
        f["fim"] = schema.map_link(ctx.map_path("build-fim"), "fim")
        schema.write_csr(f, "working", work)
        for key, values in copied.items():
            schema.write_strings(f, key, values)
        f.create_dataset("feature_column", data=columns)
        schema.write_strings(f, "query_ids", work_ids)
        f.create_dataset("place_poses", data=poses)

    schema.write_artifact(ctx.path("build-fim"), "fim", prov, fill)
    log.info("build-fim: %d working views in the map's %d features x %d places", work.shape[1], *shape)


def _poses_of(ids, seq_ids, seq_poses) -> np.ndarray:
    """The poses (n × 3) of views ``ids`` given a sequence's ids and poses; NaN for an unknown id."""
    at = {str(v): i for i, v in enumerate(seq_ids)}
    out = np.full((len(ids), 3), np.nan)
    for k, v in enumerate(ids):
        i = at.get(str(v))
        if i is not None:
            out[k] = seq_poses[i]
    return out


def read_fim(f) -> dict:
    return {
        "fim": schema.read_csr(f, "fim", bool),
        "working": schema.read_csr(f, "working", bool),
        "sensor": schema.read_strings(f, "sensor"),
        "feature_type": schema.read_strings(f, "feature_type"),
        "feature_block": schema.read_strings(f, "feature_block"),
        "block_names": schema.read_strings(f, "block_names"),
        "place_ids": schema.read_strings(f, "place_ids"),
        "query_ids": schema.read_strings(f, "query_ids"),
        "place_poses": f["place_poses"][()] if "place_poses" in f else None,
    }
