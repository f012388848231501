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
and never add entries.  A map's binary.h5 has the reference side alone (``work`` None); a run
against a map binarises its working views with the map's databases (``map_blocks``).

Parallel (``bmmplace.parallel``): a database is built in view order (Algorithm 1 is
sequential), then the working descriptors are matched against it in chunks on the workers;
the laser blocks of Tables I and II (``laser.laser_bits``) are computed per chunk of views.
Every block equals the one-process result value for value.

Memory on long logs: the ``laser_bits`` blocks (laser/d2 alone is most of a laser log's
binary.h5) are made while the artifact is written, each chunk of scans appended to the file
as it is made (``write_laser_blocks``), after the other blocks have gone into it; so the
stage holds its artifact (compressed) and a few chunks, not the blocks and the artifact.
On long image folders the camera blocks follow the same rule: the SIFT databases read the
descriptors from features.h5 a block of frames at a time (``featuredb``), and the
``<camera>/whole`` bits (most of an image folder's binary.h5) are coded from the HOG
descriptors in the file a few frames at a time as the artifact is written (``_whole_chunks``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence

import numpy as np
import scipy.sparse as sp

from bmmplace import schema
from bmmplace.errors import DataError
from bmmplace.parallel import trim_heap
from bmmplace.stages.extract import read_sequence

log = logging.getLogger(__name__)


def _database_block(ref_batches, work_batches, cfg, seed, progress, engine=None):
    from bmmplace.features.featuredb import binarise_descriptors

    return binarise_descriptors(ref_batches, work_batches, cfg, seed=seed, progress=progress, engine=engine)


def _slice_laser(features, a: int, b: int) -> dict:
    """Scans ``a:b`` of ``extract_laser_features`` output (ragged ``line_*``/``hu``/``shape`` by their offsets).

    ``features`` is a dict of arrays or the open ``features`` group of ``features.h5``: from a
    group only the slices are read, so a long log is binarised without loading its features.
    """
    spans = {}
    for prefix, key in (("line_", "line_offsets"), ("hu", "hu_offsets"), ("shape", "shape_offsets")):
        off = np.asarray(features[key][a : b + 1], np.int64)
        spans[prefix] = (int(off[0]), int(off[-1]))
    out = {}
    for key in features:
        arr = features[key]
        if key.endswith("_edges"):
            out[key] = np.asarray(arr[()])
        elif key.endswith("_offsets"):
            off = np.asarray(arr[a : b + 1])
            out[key] = off - off[0]
        else:
            span = next((s for prefix, s in spans.items() if key.startswith(prefix)), None)
            out[key] = np.asarray(arr[span[0] : span[1]] if span is not None else arr[a:b])
    return out


def _laser_bits_task(job) -> dict:
    """Worker task: the Table I/II laser blocks of a slice of scans, as sparse rows."""
    from bmmplace.features.laser import laser_bits

    features, lcfg = job
    return {k: (sp.csr_matrix(bits.astype(bool)), names) for k, (bits, names) in laser_bits(features, lcfg).items()}


# Scans binarised at a time in this process: the dense bits of a chunk stay a few MiB.
LOCAL_SCANS = 1024
# Scans of a worker task at most, and tasks on the workers ahead of the one written: the parent
# holds the inputs and results of a few tasks, whatever the log's length.
WORKER_SCANS = 2048
TASKS_AHEAD_PER_WORKER = 2


class _LaserJobs(Sequence):
    """The tasks of ``laser_chunks`` on workers, each chunk's features read when it is sent."""

    def __init__(self, features, bounds: list[tuple[int, int]], lcfg: dict):
        self.features, self.bounds, self.lcfg = features, bounds, lcfg

    def __len__(self) -> int:
        return len(self.bounds)

    def __getitem__(self, i):
        a, b = self.bounds[i]
        return _slice_laser(self.features, a, b), self.lcfg


def laser_chunks(features, lcfg: dict, engine=None) -> Iterator[dict]:
    """``{block: (csr (scans × bits), names)}`` of ``laser_bits`` for each chunk of scans, in order.

    ``features``: a dict of arrays or the open ``features`` group of ``features.h5`` (read a
    chunk at a time).  Every scan's bits depend on that scan alone, so any chunking gives the
    same blocks; stacked, the chunks are the blocks of the whole sequence.  A log of no scans
    gives one chunk of no rows (the blocks' names).  On ``engine``'s workers a few chunks are
    in flight at once (``Engine.imap(ahead=…)``).
    """
    from bmmplace.parallel import chunk_bounds

    n = len(features["line_offsets"]) - 1
    if engine is None or engine.in_process:
        for a, b in chunk_bounds(n, LOCAL_SCANS) or [(0, 0)]:
            yield _laser_bits_task((_slice_laser(features, a, b), lcfg))
        return
    # A few tasks per worker: the bits of a scan are a handful of comparisons, so small tasks
    # would be mostly pickling.
    size = max(engine.chunk_size, min(WORKER_SCANS, -(-n // (4 * engine.workers))))
    jobs = _LaserJobs(features, chunk_bounds(n, size) or [(0, 0)], lcfg)
    yield from engine.imap(_laser_bits_task, jobs, ahead=TASKS_AHEAD_PER_WORKER * engine.workers)


def _laser_blocks(features, lcfg: dict, engine, stacked: bool = True) -> dict:
    """``{block: (csr (scans × bits), names)}`` of ``laser_bits`` over the whole sequence.

    ``stacked=False``: each matrix as its list of CSR row blocks, one per chunk of
    ``laser_chunks`` (``schema.write_csr`` writes such a list without stacking it).
    """
    parts = list(laser_chunks(features, lcfg, engine))
    out = {}
    for k in parts[0]:
        rows = [p[k][0] for p in parts]
        out[k] = (sp.vstack(rows, format="csr") if stacked else rows, parts[0][k][1])
        for p in parts:  # each block's parts freed once it is stacked: one block's copy at a time
            p[k] = None
    trim_heap()  # the chunks' dense bits and features, freed, given back
    return out


def write_laser_blocks(blocks_group, role: str, features, lcfg: dict, engine=None) -> dict:
    """The ``laser_bits`` blocks of one sequence into ``blocks_group/<block>/<role>``, a chunk of
    scans at a time (``laser_chunks``, each chunk's rows appended by ``schema.CsrWriter``).

    The blocks are held only in the file, never whole in memory; the datasets equal those
    ``schema.write_csr`` writes of ``_laser_blocks``' stacked matrices.  Returns
    ``{block: (bit names, views, set bits)}``.
    """
    writers, names, counts = {}, {}, {}
    for chunk in laser_chunks(features, lcfg, engine):
        for block, (rows, bits) in chunk.items():
            if block not in writers:
                bg = blocks_group.require_group(block)
                writers[block] = schema.CsrWriter(bg, role, len(bits), bool)
                names[block], counts[block] = list(bits), [0, 0]
            writers[block].append(rows)
            counts[block][0] += rows.shape[0]
            counts[block][1] += rows.nnz
        chunk = rows = None  # this chunk's rows are in the file: not held while the next is made
        # The chunk's buffers sit in the heap below the file's (longer-lived) new pieces: given
        # back now, or the heap keeps the garbage of every chunk.
        trim_heap()
    for w in writers.values():
        w.close()
    return {block: (names[block], *counts[block]) for block in writers}


# Frames whose whole-image bits are made at a time: dense they are levels bytes per HOG value,
# and a sparse matrix made from a dense one passes through int64 coordinates of every set bit.
WHOLE_FRAMES = 128


def _whole_chunks(x, ok, db: dict) -> Iterator[sp.csr_matrix]:
    """``whole_image_code`` bits of frames ``x`` as CSR row blocks of ``WHOLE_FRAMES`` frames,
    each made when it is asked for (every frame's bits depend on that frame alone).

    ``x``: an array, or the dataset of the open features.h5, read a block of frames at a time.
    """
    from bmmplace.features.vision import whole_image_code
    from bmmplace.parallel import chunk_bounds

    ok = np.asarray(ok, bool)
    for a, b in chunk_bounds(len(x), WHOLE_FRAMES) or [(0, 0)]:
        yield sp.csr_matrix(whole_image_code(np.asarray(x[a:b]), ok[a:b], db))


def _whole_rows(x, ok, db: dict, stacked: bool):
    """``whole_image_code`` bits of frames ``x`` as CSR (``_whole_chunks`` stacked);
    ``stacked=False``: the iterator of row blocks, made as they are written."""
    parts = _whole_chunks(x, ok, db)
    return sp.vstack(list(parts), format="csr") if stacked else parts


def _hu_rows(features, k: int) -> schema.Ragged:
    """Every scan's Hu vectors, their first ``k`` invariants, as one array (``hu_vectors``'
    pieces stacked): the database takes it as it is, without an array object per scan."""
    hu = np.asarray(features["hu"], dtype=np.float32).reshape(-1, 7)
    return schema.Ragged(np.ascontiguousarray(hu[:, :k]), np.asarray(features["hu_offsets"], np.int64))


def compute_blocks(
    ref: dict,
    work: dict,
    cfg: dict,
    *,
    progress: bool = False,
    engine=None,
    stacked: bool = True,
    laser_tables: bool = True,
) -> dict:
    """``{block: {"reference": csr, "working": csr, "bit_names": [...], "database": {...}}}``.

    ``work`` None: the reference alone (a map); its ``working`` matrices have no rows.
    ``engine`` (``bmmplace.parallel.Engine``, None = this process) runs the per-view parts.
    ``stacked=False``: the laser blocks' matrices as lists of CSR row blocks (see
    ``_laser_blocks``), the whole-image blocks' as iterators of them, each block of frames
    read and coded when the iterator is asked for it (``_whole_chunks``; the frames' features
    must still be readable then), so ``schema.write_csr`` writes them as they are made.
    ``laser_tables=False``: the ``laser_bits`` blocks (Tables I and II, ranges, d2, polar) left
    out, for a caller that writes them a chunk at a time (``write_laser_blocks``); ``laser/hu``
    is made either way.
    """

    seed = cfg["seed"]
    bcfg = cfg["binarise"]
    blocks: dict = {}
    cameras = sorted(ref["cameras"]) if bcfg["vision"]["enabled"] else []
    for name in cameras:
        r = ref["cameras"][name]["descriptors"]
        w = work["cameras"][name]["descriptors"] if work is not None else []
        res = _database_block(r, w, bcfg["vision"], seed, progress, engine)
        n_bits = res.reference.shape[1]
        blocks[f"{name}/sift"] = {
            "reference": res.reference,
            "working": res.working,
            "bit_names": [f"{name} entry {i}" for i in range(n_bits)],
            "database": res.database,
        }
        log.info("binarise: %s/sift %s", name, res.info)
        rw = ref["cameras"][name].get("whole")
        wcam = work["cameras"][name] if work is not None else {"whole": rw[:0] if rw is not None else None, "ok": []}
        ww = wcam.get("whole")
        if rw is not None and ww is not None and bcfg["vision"]["whole_image"]["enabled"]:
            from bmmplace.features.vision import whole_image_scale

            db, names = whole_image_scale(rw, ref["cameras"][name]["ok"], bcfg["vision"]["whole_image"])
            trim_heap()  # the reference's HOG values read for the scale, freed, given back
            rb = _whole_rows(rw, ref["cameras"][name]["ok"], db, stacked)
            wb = _whole_rows(ww, wcam["ok"], db, stacked)
            blocks[f"{name}/whole"] = {"reference": rb, "working": wb, "bit_names": names, "database": db}
    if ref["laser"] is not None and laser_tables:
        rb = _laser_blocks(ref["laser"]["features"], bcfg["laser"], engine, stacked)
        wb = _laser_blocks(work["laser"]["features"], bcfg["laser"], engine, stacked) if work is not None else None
        for block, (bits, names) in rb.items():
            blocks[block] = {
                "reference": bits,
                "working": wb[block][0] if wb else sp.csr_matrix((0, len(names)), dtype=bool),
                "bit_names": list(names),
            }
    if ref["laser"] is not None:
        hu_cfg = bcfg["laser"]["hu"]
        if hu_cfg["enabled"]:
            # Hu's first `invariants` (default.yaml: 4; h5-h7 flip sign on near-symmetric pieces).
            k = hu_cfg["invariants"]
            db_cfg = {key: v for key, v in hu_cfg.items() if key not in ("invariants", "enabled")}
            res = _database_block(
                _hu_rows(ref["laser"]["features"], k),
                _hu_rows(work["laser"]["features"], k) if work is not None else [],
                db_cfg,
                seed,
                progress,
                engine,
            )
            n_bits = res.reference.shape[1]
            blocks["laser/hu"] = {
                "reference": res.reference,
                "working": res.working,
                "bit_names": [f"hu entry {i}" for i in range(n_bits)],
                "database": res.database,
            }
            log.info("binarise: laser/hu %s", res.info)
            del res
            trim_heap()
        shape_cfg = bcfg["laser"]["shape"]
        if shape_cfg["enabled"]:
            blocks["laser/shape"] = _shape_block(ref, work, shape_cfg, seed)
    return dict(sorted(blocks.items()))


def _shape_rows(features) -> list[np.ndarray]:
    """Every scan's shape contexts (``laser.shape_vectors``); a log extracted before the block
    existed has none and is told to extract again."""
    from bmmplace.errors import DataError, rerun, setting
    from bmmplace.features.laser import shape_vectors

    if "shape" not in features:
        raise DataError(
            "the laser features have no shape contexts (extracted by an older bmmplace)",
            hint=f"{rerun('extract')}, or {setting('binarise.laser.shape.enabled', 'false')}",
        )
    return shape_vectors(features)


def _shape_block(ref: dict, work: dict | None, shape_cfg: dict, seed: int) -> dict:
    """``laser/shape``: the words of vocabularies fitted on the reference's shape contexts."""
    from bmmplace.features.vocabulary import fit_vocabularies, vocabulary_bits

    ref_rows = _shape_rows(ref["laser"]["features"])
    db = fit_vocabularies(ref_rows, shape_cfg, seed=seed)
    sizes = np.asarray(db["sizes"])
    names = [f"shape vocabulary {v} word {j}" for v, k in enumerate(sizes) for j in range(int(k))]
    work_bits = (
        vocabulary_bits(db, _shape_rows(work["laser"]["features"]))
        if work is not None
        else sp.csr_matrix((0, len(names)), dtype=bool)
    )
    block = {"reference": vocabulary_bits(db, ref_rows), "working": work_bits, "bit_names": names, "database": db}
    log.info(
        "binarise: laser/shape %d words, %.1f bits per reference view",
        len(names),
        block["reference"].sum() / max(1, block["reference"].shape[0]),
    )
    return block


def map_blocks(h, work: dict, cfg: dict) -> dict:
    """Working bits of every block of a map's open binary.h5 ``h``, by the map's databases.

    The same functions give a combined run its working bits (``featuredb.match_descriptors``,
    ``vision.whole_image_code`` by ``_whole_chunks``, ``laser.laser_bits`` by ``laser_chunks``),
    so the two agree bit for bit.
    """
    from bmmplace.errors import DataError
    from bmmplace.features.featuredb import match_descriptors
    from bmmplace.features.laser import hu_vectors

    blocks, laser = {}, None
    for name in schema.read_strings(h, "block_names"):
        sensor, kind = name.split("/", 1)
        dg = h.get(f"databases/{name}")
        db = {k: dg[k][()] for k in dg} if dg is not None else {}
        have = work["laser"] is not None if sensor == "laser" else sensor in work["cameras"]
        if not have:
            raise DataError(
                f"the working sequence has no {sensor}, which the map's block {name} needs",
                path=h.filename,
                hint="give a log with the map's sensors, or build a map without that sensor",
            )
        if sensor == "laser" and kind == "hu":
            k = cfg["binarise"]["laser"]["hu"]["invariants"]
            bits = match_descriptors(db, [v[:, :k] for v in hu_vectors(work["laser"]["features"])])
        elif sensor == "laser" and kind == "shape":
            from bmmplace.features.vocabulary import vocabulary_bits

            bits = vocabulary_bits(db, _shape_rows(work["laser"]["features"]))
        elif sensor == "laser":
            if laser is None:
                # A chunk of scans at a time, as a combined run: the dense bits of a long log
                # (thousands of d2 bits a scan) are never made whole.
                laser = _laser_blocks(work["laser"]["features"], cfg["binarise"]["laser"], None)
            bits = laser[name][0]
        elif kind == "whole":
            cam = work["cameras"][sensor]
            bits = _whole_rows(cam["whole"], cam["ok"], db, stacked=True)  # a few frames' dense bits at a time
        else:
            bits = match_descriptors(db, work["cameras"][sensor]["descriptors"])
        blocks[name] = {
            "reference": None,
            "working": sp.csr_matrix(np.asarray(bits, bool) if not sp.issparse(bits) else bits.astype(bool)),
            "bit_names": schema.read_strings(h["blocks"][name], "bit_names"),
        }
    return blocks


def run(ctx, prov: schema.Provenance) -> None:
    map_build = ctx.roles == ("reference",)
    with schema.open_artifact(ctx.path("extract"), "features") as f:
        if ctx.map_dir is not None:
            work = read_sequence(f, "working", ranges=False)
            with schema.open_artifact(ctx.map_path("binarise"), "binary") as h:
                blocks = map_blocks(h, work, ctx.cfg)
                ref_ids = schema.read_strings(h, "reference_ids")
            _write(ctx, prov, blocks, ref_ids, work["ids"], map_build)
            return
        from bmmplace.parallel import Engine

        # The laser features stay in the file (lazy): the blocks read them a chunk at a time.
        ref = read_sequence(f, "reference", ranges=False, lazy=True)
        work = read_sequence(f, "working", ranges=False, lazy=True) if "working" in ctx.roles else None
        try:
            with Engine(ctx.cfg) as engine:
                # The laser_bits blocks are made while the artifact is written, each chunk of scans
                # going into the file as it is made: the other blocks first, then those.
                blocks = compute_blocks(
                    ref, work, ctx.cfg, progress=ctx.progress, engine=engine, stacked=False, laser_tables=False
                )
                streamed = {}
                if ref["laser"] is not None:
                    streamed["reference"] = ref["laser"]["features"]
                    if not map_build:
                        streamed["working"] = work["laser"]["features"]
                ref_ids, work_ids = ref["ids"], work["ids"] if work is not None else []
                del ref, work  # the camera parts: not held while the artifact is written
                _write(ctx, prov, blocks, ref_ids, work_ids, map_build, streamed, engine)
        except DataError as err:
            # What the features lack for the configured blocks (no shape contexts, no pair
            # histogram) is about the file they were read from.
            if err.path is None:
                err.path = str(ctx.path("extract"))
            raise


# Elements up to which a database array is stored as it is (scalars, a block's few scales).
DATABASE_PLAIN_ELEMENTS = 4096


def _write(ctx, prov, blocks: dict, ref_ids, work_ids, map_build: bool, streamed=None, engine=None) -> None:
    """binary.h5 of ``blocks`` (``compute_blocks`` / ``map_blocks``), and the ``laser_bits``
    blocks of the sequences' laser features ``streamed`` (``{role: features}``) as they are made."""
    summary = {}  # block: (bits, mean set bits per view) of its reference side, else its working
    lcfg = ctx.cfg["binarise"]["laser"]

    def fill(h):
        schema.write_strings(h, "reference_ids", ref_ids)
        schema.write_strings(h, "working_ids", work_ids)
        g = h.create_group("blocks")
        names = list(blocks)
        for name in names:
            # Each block leaves memory once it is in the file: the file and the blocks not
            # yet written are held, never both in full.
            b = blocks.pop(name)
            bg = g.create_group(name)
            counted = None  # (views, set bits) of the side the summary gives
            if b["reference"] is None:  # a run against a map: the map's (schema)
                bg["reference"] = schema.map_link(ctx.map_path("binarise"), f"blocks/{name}/reference")
            else:
                counted = schema.write_csr(bg, "reference", b["reference"], after_part=trim_heap)
            if not map_build:
                work_counts = schema.write_csr(bg, "working", b["working"], after_part=trim_heap)
                counted = work_counts if counted is None else counted
            views, nnz = counted
            summary[name] = (len(b["bit_names"]), nnz / max(1, views))
            schema.write_strings(bg, "bit_names", b["bit_names"])
            database = b.get("database") or {}
            dg = h.create_group(f"databases/{name}") if database else None
            for key in list(database):
                # Each array leaves the block once it is in the file; the larger ones (a SIFT
                # database's entries: whole numbers in float32) compressed, so the file's
                # in-memory image does not hold a second full copy of them.
                arr = np.asarray(database.pop(key))
                if map_build or not key.startswith("reference_"):  # unpruned bits: maps only
                    big = arr.size > DATABASE_PLAIN_ELEMENTS
                    dg.create_dataset(
                        key,
                        data=arr,
                        compression="gzip" if big else None,
                        compression_opts=schema.CSR_GZIP if big else None,
                        shuffle=big and arr.dtype.itemsize > 1,
                    )
                del arr
            del b, database
            trim_heap()
        for role, features in (streamed or {}).items():
            written = write_laser_blocks(g, role, features, lcfg, engine)
            for name, (bits, views, nnz) in written.items():
                if role == "reference":
                    schema.write_strings(g[name], "bit_names", bits)
                    summary[name] = (len(bits), nnz / max(1, views))
                    names.append(name)
        names.sort()  # the blocks in the order of their labels, as compute_blocks gives them
        schema.write_strings(h, "block_names", names)

    schema.write_artifact(ctx.path("binarise"), "binary", prov, fill)
    for name, (n_bits, per_view) in sorted(summary.items()):
        log.info("binarise: %-16s %5d bits, %.1f set per view", name, n_bits, per_view)


def read_blocks(h) -> tuple[list[str], list[str], dict]:
    """``(reference_ids, working_ids, {block: (ref csr, work csr, bit_names)})`` from binary.h5."""
    names = schema.read_strings(h, "block_names")
    blocks = {}
    for name in names:
        bg = h["blocks"][name]
        bits = schema.read_strings(bg, "bit_names")
        # A map's blocks have no working views (schema).
        work = schema.read_csr(bg, "working", bool) if "working" in bg else sp.csr_matrix((0, len(bits)), dtype=bool)
        blocks[name] = (schema.read_csr(bg, "reference", bool), work, bits)
    return schema.read_strings(h, "reference_ids"), schema.read_strings(h, "working_ids"), blocks
