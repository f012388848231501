"""Stage ``binarise``: per-view features → blocks of binary features (``binary.h5``).

The paper's three ways of making bits (Fig. 1a):
* matching against a feature database — SIFT descriptors per camera (block
  ``<camera>/sift``) and laser Hu-moment vectors (``laser/hu``), both through the same
  Algorithm 1 database code in ``featuredb``;
* categorising — long lines by count and distance (Table I, ``laser/lines``);
* discretising continuous values — scan area and principal dimensions (Table II,
  ``laser/boundary``), and the range distribution and polar occupancy (``laser/ranges``,
  ``laser/polar``, the latter off by default).
Every block can be switched off: ``binarise.vision.enabled`` (the camera SIFT blocks) and
``binarise.laser.<lines|boundary|ranges|polar|hu>.enabled``.
Databases are built on the reference sequence only; working views are matched against them
and never add entries.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from bmmplace import schema
from bmmplace.stages.extract import read_sequence

log = logging.getLogger(__name__)


def _database_block(ref_batches, work_batches, cfg, seed, progress):
    from bmmplace.features.featuredb import binarise_descriptors

    return binarise_descriptors(ref_batches, work_batches, cfg, seed=seed, progress=progress)


def compute_blocks(ref: dict, work: dict, cfg: dict, *, progress: bool = False) -> dict:
    """``{block: {"reference": csr, "working": csr, "bit_names": [...], "database": {...}}}``."""
    from bmmplace.features.laser import hu_vectors, laser_bits

    seed = cfg["seed"]
    bcfg = cfg["binarise"]
    blocks: dict = {}
    cameras = sorted(ref["cameras"]) if bcfg["vision"]["enabled"] else []
    for name in cameras:
        r = ref["cameras"][name]["descriptors"]
        w = work["cameras"][name]["descriptors"]
        res = _database_block(r, w, bcfg["vision"], seed, progress)
        n_bits = res.reference.shape[1]
        blocks[f"{name}/sift"] = {
            "reference": res.reference,
            "working": res.working,
            "bit_names": [f"{name} entry {i}" for i in range(n_bits)],
            "database": res.database,
        }
        log.info("binarise: %s/sift %s", name, res.info)
        rw, ww = ref["cameras"][name].get("whole"), work["cameras"][name].get("whole")
        if rw is not None and ww is not None and bcfg["vision"]["whole_image"]["enabled"]:
            from bmmplace.features.vision import whole_image_bits

            rb, wb, names, db = whole_image_bits(
                rw, ww, ref["cameras"][name]["ok"], work["cameras"][name]["ok"], bcfg["vision"]["whole_image"]
            )
            blocks[f"{name}/whole"] = {
                "reference": sp.csr_matrix(rb),
                "working": sp.csr_matrix(wb),
                "bit_names": names,
                "database": db,
            }
    if ref["laser"] is not None:
        rb = laser_bits(ref["laser"]["features"], bcfg["laser"])
        wb = laser_bits(work["laser"]["features"], bcfg["laser"])
        for block, (bits, names) in rb.items():
            blocks[block] = {
                "reference": sp.csr_matrix(bits.astype(bool)),
                "working": sp.csr_matrix(wb[block][0].astype(bool)),
                "bit_names": list(names),
            }
        hu_cfg = bcfg["laser"]["hu"]
        if hu_cfg["enabled"]:
            # Hu's first `invariants` (default.yaml: 4; h5-h7 flip sign on near-symmetric pieces).
            k = hu_cfg["invariants"]
            db_cfg = {key: v for key, v in hu_cfg.items() if key not in ("invariants", "enabled")}
            res = _database_block(
                [h[:, :k] for h in hu_vectors(ref["laser"]["features"])],
                [h[:, :k] for h in hu_vectors(work["laser"]["features"])],
                db_cfg,
                seed,
                progress,
            )
            n_bits = res.reference.shape[1]
            blocks["laser/hu"] = {
                "reference": res.reference,
                "working": res.working,
                "bit_names": [f"hu entry {i}" for i in range(n_bits)],
                "database": res.database,
            }
            log.info("binarise: laser/hu %s", res.info)
    return dict(sorted(blocks.items()))


def run(ctx, prov: schema.Provenance) -> None:
    with schema.open_artifact(ctx.path("extract"), "features") as f:
        ref = read_sequence(f, "reference")
        work = read_sequence(f, "working")
    blocks = compute_blocks(ref, work, ctx.cfg, progress=ctx.progress)

    def fill(h):
        schema.write_strings(h, "reference_ids", ref["ids"])
        schema.write_strings(h, "working_ids", work["ids"])
        schema.write_strings(h, "block_names", list(blocks))
        g = h.create_group("blocks")
        for name, b in blocks.items():
            bg = g.create_group(name)
            schema.write_csr(bg, "reference", b["reference"])
            schema.write_csr(bg, "working", b["working"])
            schema.write_strings(bg, "bit_names", b["bit_names"])
            if b.get("database"):
                dg = h.create_group(f"databases/{name}")
                for key, arr in b["database"].items():
                    dg.create_dataset(key, data=np.asarray(arr))

    schema.write_artifact(ctx.path("binarise"), "binary", prov, fill)
    for name, b in blocks.items():
        nnz = b["reference"].nnz / max(1, b["reference"].shape[0])
        log.info("binarise: %-16s %5d bits, %.1f set per reference view", name, b["reference"].shape[1], nnz)


def read_blocks(h) -> tuple[list[str], list[str], dict]:
    """``(reference_ids, working_ids, {block: (ref csr, work csr, bit_names)})`` from binary.h5."""
    names = schema.read_strings(h, "block_names")
    blocks = {}
    for name in names:
        bg = h["blocks"][name]
        blocks[name] = (
            schema.read_csr(bg, "reference", bool),
            schema.read_csr(bg, "working", bool),
            schema.read_strings(bg, "bit_names"),
        )
    return schema.read_strings(h, "reference_ids"), schema.read_strings(h, "working_ids"), blocks
