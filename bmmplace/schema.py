"""The HDF5 artifact schema: what every stage writes, and how it is written and read.

This module is the one place that knows the files' layout.  Stages call
``write_artifact`` / ``open_artifact`` and the small helpers for strings, ragged arrays
and sparse matrices; nothing else opens an ``.h5`` file directly.

Root attributes of every artifact
---------------------------------
``bmmplace_kind``        one of ``KINDS`` (features, binary, fim, model, matches)
``schema_version``       ``SCHEMA_VERSION``; readers refuse any other
``bmmplace_version``     the package version that wrote it
``config_json``          the stage's effective config section(s), canonical JSON
``config_sha256``        sha256 of ``config_json``
``inputs_json``          canonical JSON ``{name: key}``: upstream artifacts' ``cache_key`` and
                         sha256 content hashes of raw input files
``cache_key``            sha256 over kind, schema and package version, config and inputs; a stage is skipped
                         exactly when the key it would write equals this one
``created``              ISO-8601 UTC creation time
``libraries_json``       versions of numpy, scipy, h5py, opencv

Datasets per kind (``<seq>`` is ``reference`` or ``working``)
-------------------------------------------------------------
features.h5 (extract)
    ``<seq>/ids`` str (n,) view ids — a laser scan's 0-based position in its log, or an image's
    file name relative to its folder, or the ``view`` column of ``poses.csv``;
    ``<seq>/poses`` float64 (n, 3) x, y, theta (NaN when unknown); ``<seq>/timestamps`` (n,);
    in a map grown by ``map extend``, ``reference/segment`` int64 (n,): the night each view came
    from (0 for the map's first build), its poses in that night's frame;
    with rendered views (``extract.laser.render``, ``features.render``), ``reference/rendered_from``
    int64 (n,): -1 for a scanned view, else the index of the scanned view it was rendered from
    (it follows that view; its id is ``<id>@<offset deg>``, its scan the rendered ranges);
    ``<seq>/camera/<name>/files`` str (n,); ``…/keypoints`` and ``…/descriptors`` ragged
    (see ``write_ragged``); ``…/ok`` bool (n,) false for a skipped frame or a view with no frame
    within ``dataset.sync_tolerance_s`` (its ``files`` entry is empty);
    ``<seq>/laser/ranges`` float32 (n, beams), ``<seq>/laser/max_range`` (n,),
    ``laser/angles`` (beams,), and the laser feature arrays of ``laser.extract_laser_features``
    under ``<seq>/laser/features/``;
    ``truth/loop_edges`` str (e, 2) view-id pairs from g2o ``#LOOP EDGES``;
    ``skipped`` str (s,) one line per skipped frame or log line; root attributes ``stat_<name>``
    the dataset's counts, e.g. ``stat_unsynced_working_camera1``: views with no frame of that
    sensor within ``dataset.sync_tolerance_s``.
Sparse matrices (``write_csr``, ``CsrWriter``) are CSR groups ``data`` (uint8 for bool),
``indices`` (int32), ``indptr`` (int64), ``shape``; ``data`` and ``indices`` chunked and
gzip-compressed (``indices`` shuffled), so they can be appended a block of rows at a time.
binary.h5 (binarise)
    ``blocks/<sensor>/<type>/reference`` and ``…/working``: sparse bool (views × bits);
    ``…/bit_names`` str (bits,); ``block_names`` str: the block labels in order;
    ``databases/<sensor>/<type>/…`` the feature database of a database-binarised block
    (Algorithm 1 entries, alias counts, build parameters); ``reference_ids``, ``working_ids``.
fim.h5 (build-fim)
    ``fim``: sparse bool, features × places (rows = features, columns = reference views), stored
    as CSR (``data``, ``indices``, ``indptr``, ``shape``); ``working``: the working views in the
    same feature rows (features × queries); ``sensor``, ``feature_type``, ``feature_name``
    str per row; ``feature_column`` int64 per row, the bit's column within its block of
    binary.h5; ``place_ids``, ``query_ids``; ``block_names`` str; ``place_poses`` float64
    (places × 3) x, y, theta of the reference views from features.h5 (NaN when unknown);
    ``place_sequence`` int64 (places,): each place's position among the scanned reference views
    (0, 1, …; a rendered view its source's), the sequence the learnt weights' windows count in.
model.h5 (train-em)
    ``model/…`` the arrays of ``MixtureBase.to_arrays()`` (``method`` names the estimator);
    ``calibration/…`` those of ``Calibration.to_arrays()`` (block weights, temperature, p_new's
    scale and offset); ``responsibilities`` Z (places × M) under the calibrated block weights;
    ``place_ids``; ``feature_blocks`` str per feature.
matches.h5 (match)
    ``query_ids``, ``place_ids`` str; ``log_posterior`` float64 (queries × places), eq. 4 in log
    space; ``best_place`` int64 index into ``place_ids``; ``confidence`` float64 posterior of
    ``best_place``; ``p_new`` float64 confidence that the view is a place not in the reference.
    ``extra/`` what the match learnt or measured on the way: ``log_likelihood`` (eq. 4's
    scores before the prior), ``block_weights``, the sequence prior's ``sequence_*``, and with
    ``match.verify`` ``verify_candidates`` int64 (queries × k, indices into ``place_ids``, best
    first), ``verify_overlap`` float64 (the same shape: each candidate's submap overlap less
    its free-space violations) and ``verify_place`` int64 (the same shape: the view of the
    candidate's submap nearest where its alignment stands the working view, which takes the
    verified score with ``match.verify.relocate``); a single-view run under ``auto`` also ``verify_reference_gain``
    float64 (3,): the reference pseudo-queries' mean reciprocal rank without and with the
    verification and the standard error of the gain — the candidates and overlaps are there
    only when the gain is more than its standard error.

Runs against a map (``bmmplace run --map``)
------------------------------------------
The reference side of such a run is the map's and is never copied: in the run's features.h5
``reference`` is an HDF5 external link to the map generation's ``features.h5:/reference``; in
binary.h5 ``blocks/<sensor>/<type>/reference`` links to the map's, ``reference_ids`` is the map's
place ids; in fim.h5 ``fim`` links to the map's FIM, whose ``feature_block`` and
``feature_column`` (the bit's column within its block) give the rows the working views are
stacked in.  There is no model.h5 in the run: match reads the map's.  A map's own features.h5
has no ``working`` group, its binary.h5 no working blocks and its fim.h5 a working matrix of
no columns; its binary.h5 also keeps, per database block, ``databases/<block>/reference_indptr``
and ``reference_indices``: every reference view's entries before pruning (CSR), what
``map extend`` needs to prune again over the grown map.

Map directories (``bmmplace map build|info|extend``)
----------------------------------------------------
``MAP_DIR/map.json``      the manifest (``write_map_manifest``): ``bmmplace_map`` (``MAP_VERSION``),
                          ``schema_version``, ``generation`` (the folder in use), ``places``,
                          ``history`` (one entry per build or extend: what was added from where);
                          replacing it is the one step that commits a build or an extend.
``MAP_DIR/gen-NNNN/``     one generation: features.h5, binary.h5, fim.h5, model.h5 as above.
                          A generation is never changed once the manifest names it, so a run's
                          links stay valid while ``map.keep_generations`` keeps it.
``MAP_DIR/.lock``         held by a build or an extend (``pipeline.RunLock``).

Version history: 1 — first schema.
"""

from __future__ import annotations

import datetime as _dt
import io
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import scipy.sparse as sp

from bmmplace import __version__
from bmmplace.config import canonical_json, sha256_text
from bmmplace.errors import ArtifactError, RunError, rerun

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Kind:
    name: str
    filename: str
    stage: str  # the CLI command that writes it


KINDS = {
    "features": Kind("features", "features.h5", "extract"),
    "binary": Kind("binary", "binary.h5", "binarise"),
    "fim": Kind("fim", "fim.h5", "build-fim"),
    "model": Kind("model", "model.h5", "train-em"),
    "matches": Kind("matches", "matches.h5", "match"),
}
KIND_BY_FILE = {k.filename: k for k in KINDS.values()}
# What the evaluate stage writes: JSON, not an HDF5 artifact (``write_json_atomic``).
METRICS = Kind("metrics", "metrics.json", "evaluate")
# Every stage's output, the table ``pipeline.STAGES`` takes its command names and file names from.
OUTPUTS = {**KINDS, "metrics": METRICS}

STR = h5py.string_dtype("utf-8")


def library_versions() -> dict:
    import cv2
    import scipy

    return {
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "h5py": h5py.__version__,
        "opencv": cv2.__version__,
        "python": ".".join(map(str, __import__("sys").version_info[:3])),
    }


def cache_key(kind: str, config_json: str, inputs: dict) -> str:
    """The key that decides whether a stage is up to date (see module docstring)."""
    # The package version is part of the key: artifacts made by another release are redone.
    return sha256_text(
        canonical_json(
            {
                "kind": kind,
                "schema_version": SCHEMA_VERSION,
                "bmmplace_version": __version__,
                "config": config_json,
                "inputs": inputs,
            }
        )
    )


@dataclass
class Provenance:
    """What a stage records about how its artifact was made."""

    config: dict
    inputs: dict

    @property
    def config_json(self) -> str:
        return canonical_json(self.config)

    def key(self, kind: str) -> str:
        return cache_key(kind, self.config_json, self.inputs)


# --------------------------------------------------------------------------- writing


def write_artifact(path, kind: str, prov: Provenance, fill) -> str:
    """Write an artifact atomically: ``fill(h5file)`` into ``path.tmp``, then rename.

    An exception inside ``fill`` (or a crash) leaves any previous artifact at ``path`` intact
    and no file under the final name.  Returns the artifact's cache key.

    The file is built in memory (see ``_h5_image``) and then written with plain file I/O, so a
    full disk is one clean ``OSError`` rather than a failure deep inside HDF5.
    """
    path = Path(path)
    key = prov.key(kind)

    def fill_all(f):
        f.attrs["bmmplace_kind"] = kind
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["bmmplace_version"] = __version__
        f.attrs["config_json"] = prov.config_json
        f.attrs["config_sha256"] = sha256_text(prov.config_json)
        f.attrs["inputs_json"] = canonical_json(prov.inputs)
        f.attrs["cache_key"] = key
        f.attrs["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        f.attrs["libraries_json"] = canonical_json(library_versions())
        fill(f)

    replace_atomically(path, _h5_image(fill_all), "artifact")
    return key


def write_json_atomic(path, obj) -> None:
    """Write a JSON file by temporary file and rename (as ``write_artifact``)."""
    replace_atomically(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode(), "file")


def replace_atomically(path, data: bytes | memoryview, what: str) -> None:
    """``data`` into ``path.tmp``, fsync, rename over ``path``; a failure leaves ``path`` as it was.

    Any OSError (disk full, file too large, read-only folder) becomes one ``RunError``.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        _write_bytes(tmp, data)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as err:
        _unlink(tmp)
        raise RunError(
            f"cannot write {what}: {err.strerror or err}",
            path=path,
            hint="check free disk space and that the run directory is writable",
        ) from err
    except BaseException:
        _unlink(tmp)
        raise


def _h5_image(fill) -> memoryview:
    """The bytes of an HDF5 file made by ``fill(h5file)``, built entirely in memory.

    HDF5 reports a failed write (disk full, file size limit) from wherever its caches happen to
    flush — sometimes as a RuntimeError from a destructor, sometimes by crashing the process —
    so artifacts are never written through it: HDF5 writes the file into an ``io.BytesIO``,
    whose buffer is handed, without a copy, to ``_write_bytes``.  Peak memory is the artifact's
    (compressed) size on top of the arrays the stage holds; the ``core`` driver's
    ``get_file_image`` would copy the image once more at the end, twice the artifact at once.
    """
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        fill(f)
    return buf.getbuffer()


def _write_bytes(path, data) -> None:
    """Write ``data`` to ``path`` and fsync it; raises OSError (e.g. EFBIG, ENOSPC, EROFS)."""
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _fsync_dir(path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _unlink(path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    except OSError:
        pass


# --------------------------------------------------------------------------- reading


def read_attrs(path) -> dict | None:
    """Root attributes of an artifact, or None if the file is missing or unreadable."""
    try:
        with h5py.File(path, "r") as f:
            return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    except (OSError, KeyError):
        return None


def open_artifact(path, kind: str) -> h5py.File:
    """Open an artifact for reading after checking its kind and schema version."""
    path = Path(path)
    info = KINDS[kind]
    if not path.exists():
        raise ArtifactError(
            f"{info.filename} not found", path=path, hint=f"run `bmmplace {info.stage}` (or `bmmplace run`) first"
        )
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ArtifactError(
            "not a readable HDF5 file", path=path, hint=f"delete it and rerun `bmmplace {info.stage}`"
        ) from err
    try:
        found = f.attrs.get("bmmplace_kind")
        if isinstance(found, bytes):
            found = found.decode()
        if found is None:
            raise ArtifactError(
                "not a bmmplace artifact (no bmmplace_kind attribute)",
                path=path,
                hint=f"give the {info.filename} written by `bmmplace {info.stage}`",
            )
        if found != kind:
            raise ArtifactError(
                f"is a {found} artifact, expected {kind}",
                path=path,
                hint=f"give the {info.filename} written by `bmmplace {info.stage}`",
            )
        version = int(f.attrs.get("schema_version", -1))
        if version > SCHEMA_VERSION:
            raise ArtifactError(
                f"schema version {version} is newer than this bmmplace knows ({SCHEMA_VERSION})",
                path=path,
                hint=f"upgrade bmmplace, or {rerun(info.stage)}",
            )
        if version != SCHEMA_VERSION:
            raise ArtifactError(
                f"schema version {version} is stale (current {SCHEMA_VERSION})",
                path=path,
                hint=rerun(info.stage),
            )
    except BaseException:
        f.close()
        raise
    return f


# --------------------------------------------------------------------------- maps

MAP_MANIFEST = "map.json"
MAP_VERSION = 1
MAP_ARTIFACTS = ("features.h5", "binary.h5", "fim.h5", "model.h5")


def generation_name(number: int) -> str:
    return f"gen-{number:04d}"


def map_link(path, name: str) -> h5py.ExternalLink:
    """A link to group or dataset ``name`` of the map artifact ``path`` (absolute: runs move less than maps)."""
    return h5py.ExternalLink(str(Path(path).resolve()), "/" + name)


def write_map_manifest(map_dir, manifest: dict) -> None:
    """Commit a map: its manifest, written atomically (see the module docstring)."""
    write_json_atomic(Path(map_dir) / MAP_MANIFEST, {"bmmplace_map": MAP_VERSION, **manifest})


def read_map_manifest(map_dir) -> dict:
    """A map's manifest, checked: a map of this version whose generation folder holds every artifact."""
    map_dir = Path(map_dir)
    path = map_dir / MAP_MANIFEST
    hint = "give a folder written by `bmmplace map build`"
    if not path.is_file():
        raise ArtifactError(f"not a map: no {MAP_MANIFEST}", path=map_dir, hint=hint)
    try:
        manifest = json.loads(path.read_text())
        version = int(manifest["bmmplace_map"])
        schema_version = int(manifest["schema_version"])
        gen = str(manifest["generation"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ArtifactError(f"unreadable map manifest ({err})", path=path, hint=hint) from err
    if version != MAP_VERSION or schema_version != SCHEMA_VERSION:
        raise ArtifactError(
            f"map version {version} / schema {schema_version}, this bmmplace reads map {MAP_VERSION} / "
            f"schema {SCHEMA_VERSION}",
            path=path,
            hint="rebuild the map with `bmmplace map build`",
        )
    for name in MAP_ARTIFACTS:
        if not (map_dir / gen / name).is_file():
            raise ArtifactError(f"the map's generation {gen} has no {name}", path=map_dir / gen, hint="rebuild the map")
    manifest["path"] = map_dir / gen
    return manifest


# --------------------------------------------------------------------------- helpers


def write_checkpoint(path, arrays: dict) -> None:
    """An internal checkpoint (no kind): a flat dict of arrays, written atomically."""

    def fill(f):
        for key, value in arrays.items():
            value = np.asarray(value)
            if value.dtype.kind in "OU":
                write_strings(f, key, value.ravel().tolist())
            else:
                f.create_dataset(key, data=value)

    replace_atomically(path, _h5_image(fill), "checkpoint")


def read_checkpoint(path) -> dict | None:
    """The arrays of a checkpoint, or None when it is missing or unreadable (then recompute)."""
    try:
        with h5py.File(path, "r") as f:
            return {k: (np.asarray(f[k].asstr()[()], dtype=object) if f[k].dtype.kind == "O" else f[k][()]) for k in f}
    except (OSError, KeyError):
        return None


def write_strings(group: h5py.Group, name: str, values) -> None:
    arr = np.asarray([str(v) for v in values], dtype=object)
    group.create_dataset(name, data=arr, dtype=STR, shape=arr.shape)


def read_strings(group: h5py.Group, name: str) -> list[str]:
    ds = group[name]
    if ds.shape == (0,) or ds.size == 0:
        return []
    return [s for s in ds.asstr()[()].tolist()]


def write_ragged(group: h5py.Group, name: str, arrays, width: int, dtype) -> None:
    """A list of (k_i, width) arrays as ``name/data`` (sum k_i, width) and ``name/offsets`` (n+1).

    Row block i is ``data[offsets[i]:offsets[i+1]]`` (CSR-style).
    """
    g = group.create_group(name)
    counts = np.array([len(a) for a in arrays], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    if counts.sum():
        data = np.concatenate([np.asarray(a, dtype=dtype).reshape(-1, width) for a in arrays])
    else:
        data = np.zeros((0, width), dtype=dtype)
    g.create_dataset("data", data=data, compression="gzip" if data.size > 4096 else None)
    g.create_dataset("offsets", data=offsets)


# Target bytes of one HDF5 chunk of a growable dataset: small enough that appending a few rows
# compresses little at a time, large enough that gzip and the chunk index stay efficient.
_CHUNK_BYTES = 1 << 18


def append_rows(group: h5py.Group, name: str, rows, *, compression: str | None = "gzip") -> None:
    """Append ``rows`` along axis 0 to ``group/name``, a chunked dataset growable in its first axis.

    The first call creates it (dtype and trailing shape from ``rows``); later calls must match.
    Stages that stream their views write each chunk of views this way, so the whole array is
    never held at once.  Strings (dtype object or str) are stored as UTF-8 strings.
    """
    rows = np.asarray(rows)
    is_str = rows.dtype.kind in "OU"
    if is_str:
        rows = np.asarray([str(v) for v in rows.ravel()], dtype=object)
    if name not in group:
        tail = rows.shape[1:]
        if any(d == 0 for d in tail):  # zero-width rows (no pair histogram) hold no bytes: not chunked
            group.create_dataset(name, data=rows)
            return
        row_bytes = max(1, int(np.prod(tail, dtype=np.int64)) * (8 if is_str else rows.dtype.itemsize))
        chunk = (max(1, min(1 << 16, _CHUNK_BYTES // row_bytes)), *tail)
        group.create_dataset(
            name,
            shape=(0, *tail),
            maxshape=(None, *tail),
            dtype=STR if is_str else rows.dtype,
            chunks=chunk,
            compression=None if is_str else compression,
        )
    ds = group[name]
    n = ds.shape[0]
    if len(rows) and any(d == 0 for d in ds.shape[1:]):
        # Zero-width rows (e.g. no pair histogram) hold no bytes, and HDF5 cannot chunk (nor so
        # resize) a dataset with a zero dimension: only the row count grows, by re-creating it.
        dtype, tail = ds.dtype, ds.shape[1:]
        del group[name]
        group.create_dataset(name, data=np.zeros((n + len(rows), *tail), dtype=dtype))
    elif len(rows):
        ds.resize(n + len(rows), axis=0)
        ds[n:] = rows


def append_offsets(group: h5py.Group, name: str, offsets) -> None:
    """Append one chunk's CSR-style ``offsets`` (its own, starting at 0) to ``group/name``.

    The stored offsets stay those of the whole sequence: the chunk's are shifted by the last
    stored one and its leading 0 dropped.
    """
    offsets = np.asarray(offsets, np.int64)
    if name not in group:
        append_rows(group, name, offsets, compression=None)
        return
    base = int(group[name][-1])
    append_rows(group, name, offsets[1:] + base, compression=None)


class Ragged(Sequence):
    """A ragged array as stored (``data`` rows, CSR-style ``offsets``): a sequence of the row
    blocks ``data[offsets[i]:offsets[i+1]]`` (views), that also hands over ``data`` and
    ``offsets`` themselves, so a consumer of all rows (a feature database) uses them without
    stacking the blocks into a copy."""

    def __init__(self, data: np.ndarray, offsets: np.ndarray):
        self.data = data
        self.offsets = np.asarray(offsets, np.int64)

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        return self.data[self.offsets[i] : self.offsets[i + 1]]


def read_ragged(group: h5py.Group, name: str, *, lazy: bool = False) -> Ragged:
    """``group/name`` as a ``Ragged``; ``lazy``: its rows left in the (open) file, read when used."""
    g = group[name]
    return Ragged(g["data"] if lazy else g["data"][()], g["offsets"][()])


def write_csr(group: h5py.Group, name: str, matrix, *, after_part=None) -> tuple[int, int]:
    """A sparse matrix as ``name/{data,indices,indptr,shape}`` (CSR), written by ``CsrWriter``.

    ``matrix`` may also be a list of CSR row blocks, the matrix being their vertical stack: they
    are written one after the other into the same datasets and taken out of the list as they
    go, so a long log's matrix is never held twice (stacked and in the file); or an iterator of
    such blocks (a generator making each as it is asked for), so the matrix is held only in the
    file.  An empty list or iterator is a matrix of no rows and no columns.  ``after_part()``
    is called once each block is written and released (e.g. to give its memory back).
    Returns (rows, stored entries) of the matrix written.
    """
    if not isinstance(matrix, (list, Iterator)):
        m = sp.csr_matrix(matrix)
        w = CsrWriter(group, name, m.shape[1], m.dtype)
        w.append(m)
        w.close()
        return m.shape[0], m.nnz
    parts = _taken(matrix) if isinstance(matrix, list) else matrix
    part = next(parts, None)
    w = CsrWriter(group, name, part.shape[1] if part is not None else 0, part.dtype if part is not None else bool)
    rows = nnz = 0
    while part is not None:
        w.append(part)
        rows, nnz = rows + part.shape[0], nnz + part.nnz
        part = None  # released before the next block is made
        if after_part is not None:
            after_part()
        part = next(parts, None)
    w.close()
    return rows, nnz


def _taken(parts: list) -> Iterator:
    """The items of ``parts``, each taken out of the list as it is handed over."""
    while parts:
        yield parts.pop(0)


# Elements of one HDF5 chunk of a CSR matrix's ``data`` and ``indices``, and its gzip level.  A
# bool matrix's ``data`` is all ones and its (shuffled) ``indices`` are runs of close columns:
# level 1 already takes a laser block to a tenth of its bytes, at a few hundred MB/s.
CSR_CHUNK = 1 << 16
CSR_GZIP = 1


class CsrWriter:
    """A sparse matrix (CSR) written into ``group/name`` a block of rows at a time.

    ``append`` takes the next rows (a CSR matrix of ``n_cols`` columns), ``append_entries``
    the next rows as their entries and lengths; ``close`` writes ``indptr`` and ``shape``.  The
    stage that makes a long log's matrix a chunk of views at a time writes each chunk as it is
    made, so the matrix is held only in the file.  ``data`` (bool stored as uint8) and
    ``indices`` (int32) are chunked and compressed (gzip, indices shuffled): a matrix in an
    artifact's in-memory image (``write_artifact``) takes its compressed size, not its arrays'.
    Entries are written in whole HDF5 chunks, the tail kept until the next rows or ``close``,
    so no chunk is compressed twice.
    """

    def __init__(self, group: h5py.Group, name: str, n_cols: int, dtype=bool):
        self._g = group.create_group(name)
        self._g.attrs["format"] = "csr"
        self._bool = np.dtype(dtype).kind == "b"
        self._n_cols = int(n_cols)
        self._data = _ChunkedVector(self._g, "data", np.uint8 if self._bool else np.dtype(dtype))
        self._indices = _ChunkedVector(self._g, "indices", np.int32)
        self._lengths: list[np.ndarray] = []
        self._nnz = 0

    def append(self, rows) -> None:
        m = sp.csr_matrix(rows)
        if m.shape[1] != self._n_cols:
            raise ValueError(f"rows of {m.shape[1]} columns appended to a CSR matrix of {self._n_cols}")
        m.sort_indices()
        self.append_entries(m.indices, m.data, np.diff(m.indptr))

    def append_entries(self, indices, data, lengths) -> None:
        """Rows given as their entries in row order (``indices``, ``data``) and their ``lengths``."""
        lengths = np.asarray(lengths, np.int64)
        if int(lengths.sum()) != len(indices) or len(indices) != len(data):
            raise ValueError("row lengths do not add up to the entries appended")
        data = np.asarray(data)
        self._data.append(data.view(np.uint8) if self._bool and data.dtype == bool else data)
        self._indices.append(indices)
        self._lengths.append(lengths)
        self._nnz += len(indices)

    def close(self) -> None:
        self._data.close()
        self._indices.close()
        lengths = np.concatenate(self._lengths) if self._lengths else np.zeros(0, np.int64)
        indptr = np.zeros(len(lengths) + 1, np.int64)
        np.cumsum(lengths, out=indptr[1:])
        self._g.create_dataset("indptr", data=indptr)
        self._g.create_dataset("shape", data=np.asarray((len(lengths), self._n_cols), dtype=np.int64))
        self._lengths = []


class _ChunkedVector:
    """A 1-D chunked, compressed dataset grown by appends, each HDF5 chunk written once and whole."""

    def __init__(self, group: h5py.Group, name: str, dtype):
        self.dtype = np.dtype(dtype)
        self._ds = group.create_dataset(
            name,
            shape=(0,),
            maxshape=(None,),
            dtype=self.dtype,
            chunks=(CSR_CHUNK,),
            compression="gzip",
            compression_opts=CSR_GZIP,
            shuffle=self.dtype.itemsize > 1,
        )
        self._tail = np.zeros(0, self.dtype)

    def append(self, values) -> None:
        values = np.asarray(values).astype(self.dtype, copy=False)
        if len(self._tail):
            values = np.concatenate([self._tail, values])
        whole = len(values) // CSR_CHUNK * CSR_CHUNK
        if whole:
            self._write(values[:whole])
        # A copy: the tail must not keep the caller's (large) array alive.
        self._tail = values[whole:].copy()

    def close(self) -> None:
        if len(self._tail):
            self._write(self._tail)
        self._tail = np.zeros(0, self.dtype)

    def _write(self, values: np.ndarray) -> None:
        n = self._ds.shape[0]
        self._ds.resize((n + len(values),))
        self._ds[n:] = values


def read_csr(group: h5py.Group, name: str, dtype=None) -> sp.csr_matrix:
    g = group[name]
    shape = tuple(int(x) for x in g["shape"][()])
    m = sp.csr_matrix((g["data"][()], g["indices"][()], g["indptr"][()]), shape=shape)
    return m.astype(dtype) if dtype is not None else m


def describe(path) -> str:
    """A human-readable listing of an artifact: kind, version, provenance, datasets, shapes."""
    path = Path(path)
    if not path.exists():
        raise ArtifactError("file not found", path=path, hint="give the path of a .h5 artifact")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ArtifactError(
            "not a readable HDF5 file", path=path, hint="give a .h5 artifact written by bmmplace"
        ) from err
    lines = []
    with f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        if "bmmplace_kind" not in attrs:
            raise ArtifactError(
                "not a bmmplace artifact (no bmmplace_kind attribute)",
                path=path,
                hint="give a .h5 artifact written by bmmplace",
            )
        lines.append(f"{path}")
        lines.append(f"  kind:            {attrs.get('bmmplace_kind')}")
        lines.append(f"  schema_version:  {attrs.get('schema_version')}")
        lines.append(f"  bmmplace:        {attrs.get('bmmplace_version')}")
        lines.append(f"  created:         {attrs.get('created')}")
        lines.append(f"  cache_key:       {attrs.get('cache_key')}")
        lines.append(f"  config_sha256:   {attrs.get('config_sha256')}")
        lines.append("  inputs:")
        for name, key in json.loads(attrs.get("inputs_json", "{}")).items():
            lines.append(f"    {name}: {key}")
        lines.append(f"  libraries:       {attrs.get('libraries_json')}")
        lines.append(f"  config:          {attrs.get('config_json')}")
        lines.append("  datasets:")

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                lines.append(f"    {name}  {obj.shape}  {obj.dtype}")

        f.visititems(visit)
    return "\n".join(lines)
