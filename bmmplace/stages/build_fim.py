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

Memory and time on long logs: the FIM and the working matrix are transposed from binary.h5 a
group of rows at a time (``_write_transposed``), each group appended to the artifact
(compressed) as it is made, so the stage holds neither the blocks nor the whole matrices.
Each block is transposed in one pass: a block of several groups has its entries sent to the
groups' regions of an unnamed scratch file in the run directory (``_Regions``) as it is read,
and each group is filled from its region, so the stage's time is linear in the log's length.
"""

from __future__ import annotations

import errno
import logging
import tempfile
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from bmmplace import schema
from bmmplace.errors import ConfigError, RunError
from bmmplace.parallel import trim_heap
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


# Stored entries of binary.h5 read at a time, and entries of the FIM built at a time (its rows
# are made a group of columns of a block at once): what build-fim holds besides its artifact.
# On 100,000 scans (laser/pairs 67 M entries a sequence, 16 groups) the stage peaked at 255 MiB.
READ_ENTRIES = 1 << 18
BUILD_ENTRIES = 1 << 22


def run(ctx, prov: schema.Provenance) -> None:
    if ctx.map_dir is not None:
        return _run_against_map(ctx, prov)
    with schema.open_artifact(ctx.path("binarise"), "binary") as h:
        ref_ids, work_ids = schema.read_strings(h, "reference_ids"), schema.read_strings(h, "working_ids")
        with schema.open_artifact(ctx.path("extract"), "features") as f:
            place_poses = _poses_of(ref_ids, *read_poses(f, "reference"))
            place_sequence = sequence_positions(ref_ids, f["reference"])
        names = select_blocks(schema.read_strings(h, "block_names"), ctx.cfg["fim"]["blocks"])
        plan = _plan(h, names, ctx.cfg["fim"]["drop_constant"])
        n_rows = sum(len(p["keep"]) for p in plan)
        if n_rows == 0:
            from bmmplace.errors import DataError

            raise DataError(
                "the FIM has no informative feature rows (every bit is constant over the reference)",
                path=ctx.path("binarise"),
                hint="check the input data, or set fim.drop_constant=false",
            )
        nnz = {role: sum(int(p[role].sum()) for p in plan) for role in ("reference", "working")}

        def fill(f):
            # The FIM and the working matrix are written straight from binary.h5, a group of
            # rows at a time: neither the blocks nor the stacked matrices are ever held whole.
            _write_transposed(f, "fim", h, plan, "reference", len(ref_ids), ctx.path("build-fim"))
            _write_transposed(f, "working", h, plan, "working", len(work_ids), ctx.path("build-fim"))
            labels = {"sensor": [], "feature_type": [], "feature_name": [], "feature_block": []}
            for p in plan:
                s, t = (p["name"].split("/", 1) + [""])[:2]
                n = len(p["keep"])
                labels["sensor"] += [s] * n
                labels["feature_type"] += [t] * n
                labels["feature_name"] += [p["bits"][i] for i in p["keep"]]
                labels["feature_block"] += [p["name"]] * n
            for key, values in labels.items():
                schema.write_strings(f, key, values)
            columns = [p["keep"] for p in plan]
            f.create_dataset("feature_column", data=np.concatenate(columns).astype(np.int64))
            schema.write_strings(f, "block_names", names)
            schema.write_strings(f, "place_ids", ref_ids)
            schema.write_strings(f, "query_ids", work_ids)
            f.create_dataset("place_poses", data=place_poses)
            f.create_dataset("place_sequence", data=place_sequence)

        schema.write_artifact(ctx.path("build-fim"), "fim", prov, fill)
    log.info(
        "build-fim: %d features x %d places (%.2f%% ones), %d working views, blocks %s",
        n_rows,
        len(ref_ids),
        100.0 * nnz["reference"] / max(1, n_rows * len(ref_ids)),
        len(work_ids),
        ", ".join(names),
    )


def _column_counts(g, n_cols: int, true_ones: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Entries stored in each column of the CSR group ``g``, read in pieces, and (``true_ones``,
    from the same reads) the true ones among them."""
    counts = np.zeros(n_cols, np.int64)
    ones = np.zeros(n_cols, np.int64) if true_ones else None
    n = int(g["indices"].shape[0])
    for a in range(0, n, READ_ENTRIES):
        idx = g["indices"][a : a + READ_ENTRIES]
        counts += np.bincount(idx, minlength=n_cols)
        if true_ones:
            ones += np.bincount(idx[g["data"][a : a + READ_ENTRIES] != 0], minlength=n_cols)
    return counts, ones


def _plan(h, names: list[str], drop_constant: bool) -> list[dict]:
    """Per block: its kept columns (``assemble``'s rule) and their entries in each sequence.

    A block's ``reference``/``working`` entry is the number of stored entries of each kept
    column: the lengths of the rows it becomes in the FIM and the working matrix.
    """
    plan = []
    for name in names:
        bg = h["blocks"][name]
        bits = schema.read_strings(bg, "bit_names")
        n_cols = len(bits)
        ref = bg["reference"]
        n_ref = int(ref["shape"][0])
        drop = drop_constant and n_ref > 0
        stored, seen = _column_counts(ref, n_cols, true_ones=drop)
        keep = np.arange(n_cols)
        if drop:
            # A row seen at no place, or at every place, carries no information about which
            # place a view is (e.g. Table II row 6, MaxDim/MinDim >= 1, is always true).
            keep = np.flatnonzero((seen > 0) & (seen < n_ref))
        entry = {"name": name, "bits": bits, "keep": keep, "n_cols": n_cols}
        entry["reference"] = stored[keep]
        # A map's blocks have no working views (schema).
        work = _column_counts(bg["working"], n_cols)[0] if "working" in bg else np.zeros(n_cols, int)
        entry["working"] = work[keep]
        plan.append(entry)
    return plan


def _write_transposed(f, name: str, h, plan: list[dict], role: str, n_views: int, artifact) -> None:
    """``name`` in ``f``: the CSR (kept columns of every block, stacked) × views of ``role``.

    The same matrix as ``assemble``'s (the blocks' columns selected and stacked, transposed,
    as bool), built a group of its rows at a time: a group is consecutive kept columns of one
    block with at most ``BUILD_ENTRIES`` entries.  Each block is read once, in view order and
    in pieces (``_placed``), each entry given its place in the block's rows (after the entries
    of the earlier views in its row).  A block of one group is filled straight from the pieces;
    a longer one's entries go to their groups' regions of a scratch file (``_Regions``) as they
    are read, and each group is then filled from its region.
    """
    counts = np.concatenate([p[role] for p in plan]) if plan else np.zeros(0, np.int64)
    # The row groups are made in row order: each is appended to the (compressed) datasets as
    # it is made, so the artifact's image holds the matrix compressed and no group twice.
    out = schema.CsrWriter(f, name, n_views)
    row0 = 0
    for p in plan:
        kept = len(p["keep"])
        lengths = counts[row0 : row0 + kept]
        row0 += kept
        src = h["blocks"][p["name"]][role] if role in h["blocks"][p["name"]] else None
        if src is None or not lengths.any():
            out.append_entries(np.zeros(0, np.int32), np.zeros(0, np.uint8), lengths)
            continue
        bounds = _row_groups(lengths)
        # Row of the FIM (within the block) of each column of the block; -1 for a dropped column.
        row_of = np.full(p["n_cols"], -1, np.int64)
        row_of[p["keep"]] = np.arange(kept)
        pieces = _placed(src, row_of, lengths)
        if len(bounds) == 2:
            _append_group(out, lengths, pieces)
            continue
        # First entry (within the block) of each group, and the end.
        firsts = np.concatenate([[0], np.cumsum(lengths)])[bounds]
        with _Regions(artifact, np.diff(firsts)) as regions:
            for at, views, bits in pieces:
                # ``at`` increases: the piece's entries of each group are one run.
                cut = np.searchsorted(at, firsts)
                for g in np.flatnonzero(np.diff(cut)):
                    a, b = cut[g], cut[g + 1]
                    regions.append(g, at[a:b] - firsts[g], views[a:b], bits[a:b])
            for g in range(len(bounds) - 1):
                _append_group(out, lengths[bounds[g] : bounds[g + 1]], regions.read(g))
    out.close()


def _row_groups(lengths: np.ndarray) -> np.ndarray:
    """Bounds of the row groups of one block: consecutive rows of at most ``BUILD_ENTRIES``
    entries in all (at least one row each)."""
    ends = np.cumsum(lengths)
    bounds = [0]
    while bounds[-1] < len(lengths):
        a = bounds[-1]
        start = ends[a - 1] if a else 0
        b = a + max(1, int(np.searchsorted(ends[a:] - start, BUILD_ENTRIES, "right")))
        bounds.append(min(b, len(lengths)))
    return np.asarray(bounds, np.int64)


def _placed(src, row_of, lengths):
    """The entries of the block's CSR group ``src`` (views × columns) that are FIM rows, read once
    in view order, at most ``READ_ENTRIES`` at a time: (place, view, bit) arrays, by place.

    An entry's place is its index in the block's rows (of ``lengths`` entries) stacked: after
    its row's entries of the earlier views, so the views increase along each row.
    """
    cursor = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)  # next free place of each row
    # The rows as the smallest unsigned type: numpy's stable sort of keys of 16 bits or less (up
    # to 65,536 rows a block) is a radix sort, linear, and this sort is the stage's inner loop.
    key_type = np.min_scalar_type(max(len(lengths) - 1, 0))
    src_ptr = src["indptr"][()]
    n_views = len(src_ptr) - 1
    v0 = 0
    while v0 < n_views:
        # Views whose entries fit one read (at least one view).
        v1 = int(np.searchsorted(src_ptr, src_ptr[v0] + READ_ENTRIES, "right")) - 1
        v1 = min(n_views, max(v1, v0 + 1))
        lo, hi = int(src_ptr[v0]), int(src_ptr[v1])
        if hi > lo:
            rows = row_of[src["indices"][lo:hi]]
            sel = rows >= 0
            if sel.any():
                views = np.repeat(np.arange(v0, v1, dtype=np.int32), np.diff(src_ptr[v0 : v1 + 1]))[sel]
                bits = src["data"][lo:hi][sel] != 0
                rows = rows[sel]
                # Stable by row: within a row, the views stay in increasing order.
                order = np.argsort(rows.astype(key_type), kind="stable")
                rows, views, bits = rows[order], views[order], bits[order]
                # Runs of one row: the k-th entry of a run goes k places after its row's cursor.
                starts = np.flatnonzero(np.concatenate([[True], rows[1:] != rows[:-1]]))
                runs = np.diff(np.append(starts, len(rows)))
                at = np.arange(len(rows)) - np.repeat(starts - cursor[rows[starts]], runs)
                cursor[rows[starts]] += runs
                yield at, views, bits
        v0 = v1


def _append_group(out, lengths: np.ndarray, pieces) -> None:
    """One row group (rows of ``lengths``) into ``out``, from its entries and their places in it."""
    size = int(lengths.sum())
    out_idx = np.empty(size, np.int32)
    out_data = np.empty(size, np.uint8)
    for at, views, bits in pieces:
        out_idx[at] = views
        out_data[at] = bits
    out.append_entries(out_idx, out_data, lengths)
    del out_idx, out_data
    # The group's buffers, freed below the image's newer pieces, given back.
    trim_heap()


class _Regions:
    """A scratch file of one block's entries, a region for each row group (sizes known ahead).

    Each piece of the block is distributed to the groups' regions as it is read, and each group
    is then read back alone: one pass over the block however many groups it has.  The file is
    made in the folder of the artifact, not the system's temporary folder (often a small
    tmpfs, i.e. memory), and has no name there (``tempfile.TemporaryFile``: ``O_TMPFILE`` or
    unlinked at once), so no exit, not even a kill, leaves it behind.  A failure to write it
    (a full disk) is one ``RunError`` naming the artifact.
    """

    # An entry: its place in its group, its view, its bit.
    RECORD = np.dtype([("at", "<i4"), ("view", "<i4"), ("bit", "u1")])

    def __init__(self, artifact, sizes: np.ndarray):
        self._artifact = Path(artifact)
        self._sizes = np.asarray(sizes, np.int64)
        self._start = np.concatenate([[0], np.cumsum(self._sizes)[:-1]]).astype(np.int64)
        self._filled = np.zeros(len(self._sizes), np.int64)
        try:
            self._fh = tempfile.TemporaryFile(dir=self._artifact.parent, prefix=".build-fim-", buffering=0)
        except OSError as err:
            raise self._error("write", err) from err

    def __enter__(self) -> _Regions:
        return self

    def __exit__(self, *exc) -> None:
        self._fh.close()

    def append(self, g: int, at, views, bits) -> None:
        """Entries of group ``g`` after the ones already in its region."""
        rec = np.empty(len(at), self.RECORD)
        rec["at"], rec["view"], rec["bit"] = at, views, bits
        self._io("write", rec, self._start[g] + self._filled[g])
        self._filled[g] += len(rec)

    def read(self, g: int):
        """Group ``g``'s entries, ``READ_ENTRIES`` at a time (as ``_placed``, places in the group)."""
        assert self._filled[g] == self._sizes[g], "a group's region read before it was filled"
        for a in range(0, int(self._sizes[g]), READ_ENTRIES):
            rec = np.empty(min(READ_ENTRIES, int(self._sizes[g]) - a), self.RECORD)
            self._io("read", rec, self._start[g] + a)
            yield rec["at"], rec["view"], rec["bit"]

    def _io(self, what: str, rec: np.ndarray, entry: int) -> None:
        # An unbuffered file's write and readinto may move fewer bytes than asked (a signal, a
        # nearly full disk).
        buf = memoryview(rec.view(np.uint8))
        move = self._fh.write if what == "write" else self._fh.readinto
        try:
            self._fh.seek(int(entry) * self.RECORD.itemsize)
            while len(buf):
                n = move(buf)
                if not n:
                    raise OSError(errno.EIO, "scratch file ended early")
                buf = buf[n:]
        except OSError as err:
            raise self._error(what, err) from err

    def _error(self, what: str, err: OSError) -> RunError:
        return RunError(
            f"cannot {what} build-fim's scratch file: {err.strerror or err}",
            path=self._artifact,
            hint="check free disk space and that the run directory is writable",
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
        sequence = m["place_sequence"][()] if "place_sequence" in m else None

    def fill(f):
        f["fim"] = schema.map_link(ctx.map_path("build-fim"), "fim")
        schema.write_csr(f, "working", work)
        for key, values in copied.items():
            schema.write_strings(f, key, values)
        f.create_dataset("feature_column", data=columns)
        schema.write_strings(f, "query_ids", work_ids)
        f.create_dataset("place_poses", data=poses)
        if sequence is not None:
            f.create_dataset("place_sequence", data=sequence)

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


def scanned_positions(rendered_from) -> np.ndarray:
    """(n,) int64 positions of a reference sequence's views among its scanned ones; a rendered
    view takes its source's (``rendered_from``: -1 for a scanned view, else its source's index)."""
    rf = np.asarray(rendered_from, dtype=np.int64).reshape(-1)
    scanned = np.cumsum(rf < 0) - 1
    return np.where(rf < 0, scanned, scanned[np.maximum(rf, 0)]).astype(np.int64)


def sequence_positions(ids, ref_group) -> np.ndarray:
    """(len(ids),) int64: each of the places ``ids``' position in the reference as scanned — 0,
    1, … over the scanned views in order; a rendered view (``reference/rendered_from``) takes its
    source's position, the moment it shows.  Places not in the group keep their own index."""
    seq_ids = schema.read_strings(ref_group, "ids")
    pos = scanned_positions(
        ref_group["rendered_from"][()] if "rendered_from" in ref_group else np.full(len(seq_ids), -1)
    )
    at = {str(v): i for i, v in enumerate(seq_ids)}
    return np.array([pos[at[str(v)]] if str(v) in at else k for k, v in enumerate(ids)], dtype=np.int64)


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
        "place_sequence": f["place_sequence"][()] if "place_sequence" in f else None,
    }
