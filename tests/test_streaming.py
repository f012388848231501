"""Stages that read and write in pieces (bounded memory on long logs) give the values of one
whole-array pass: the laser log reader's staging blocks, binarise's chunks of laser features
read from features.h5 and its laser blocks written a chunk at a time, build-fim's row groups
transposed straight from binary.h5, and sparse matrices appended a block of rows at a time."""

from __future__ import annotations

import functools

import h5py
import numpy as np
import pytest
import scipy.sparse as sp

from bmmplace import config, schema
from bmmplace.io import laserlog
from bmmplace.stages import binarise, build_fim
from conftest import INTEL, SAMPLE, need


def test_laser_log_read_in_small_staging_blocks_equals_one_block(monkeypatch):
    whole = laserlog.read_laser_log(need(INTEL))
    monkeypatch.setattr(laserlog._ScanStore, "_STAGE", 7)  # 910 scans: 130 blocks, the last one short
    pieces = laserlog.read_laser_log(need(INTEL))
    for key in ("ranges", "max_range", "poses", "timestamps", "line_numbers", "angles"):
        a, b = getattr(whole, key), getattr(pieces, key)
        assert a.dtype == b.dtype and a.shape == b.shape, key
        np.testing.assert_array_equal(a, b, err_msg=key)
    assert whole.ranges.dtype == np.float32 and whole.ranges.shape == (910, 180)
    for key in ("n_invalid", "n_no_return", "n_empty_scans"):
        assert getattr(whole, key) == getattr(pieces, key), key
    assert whole.n_no_return > 0  # the Intel log's 81.83 m readings: the counts are exercised


def test_laser_log_counts_follow_the_readings_across_blocks(tmp_path, monkeypatch):
    monkeypatch.setattr(laserlog._ScanStore, "_STAGE", 2)
    rows = [
        [1.0, 2.0, 3.0],  # valid
        [0.0, -1.0, 90.0],  # two invalid, one no-return: empty scan
        ["nan", 5.0, 81.0],  # one invalid, one no-return (at the maximum), one valid
        [4.0, 4.0, 4.0],
        [82.0, 83.0, 0.0],  # empty again, alone in the last block
    ]
    lines = [f"FLASER 3 {' '.join(str(v) for v in r)} {i} 0 0 {i} 0 0 {i}.5 host 0" for i, r in enumerate(rows)]
    (tmp_path / "a.log").write_text("\n".join(lines) + "\n")
    log = laserlog.read_laser_log(tmp_path / "a.log", flaser_max_range=81.0)
    assert (log.n_invalid, log.n_no_return, log.n_empty_scans) == (4, 4, 2)
    assert log.ranges.shape == (5, 3) and np.isnan(log.ranges[2, 0])
    np.testing.assert_array_equal(log.poses[:, 0], np.arange(5.0))
    np.testing.assert_array_equal(log.timestamps, np.arange(5.0) + 0.5)
    np.testing.assert_array_equal(log.line_numbers, np.arange(1, 6))


def _features(n: int, seed: int = 0) -> dict:
    from bmmplace.features.laser import extract_laser_features

    log = laserlog.read_laser_log(need(INTEL))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, log.n_scans, n)
    cfg = config.defaults()["extract"]["laser"]
    return extract_laser_features(log.ranges[idx], log.angles, log.max_range[idx], cfg)


def test_binarise_reads_laser_features_from_the_file_in_chunks(tmp_path, monkeypatch):
    feats = _features(90)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        g = f.create_group("features")
        for k, v in feats.items():
            g.create_dataset(k, data=v)
    lcfg = config.defaults()["binarise"]["laser"]
    whole = binarise._laser_blocks(feats, lcfg, None)
    monkeypatch.setattr(binarise, "LOCAL_SCANS", 13)  # 7 chunks, the last one short
    with h5py.File(tmp_path / "f.h5", "r") as f:
        lazy = binarise._laser_blocks(f["features"], lcfg, None)
    assert list(lazy) == list(whole) and len(whole) >= 3
    for k in whole:
        assert lazy[k][1] == whole[k][1]
        a, b = whole[k][0], lazy[k][0]
        assert a.shape == b.shape == (90, len(whole[k][1]))
        assert (a != b).nnz == 0 and a.nnz > 0, k


def test_laser_blocks_written_a_chunk_at_a_time_equal_the_stacked_blocks(tmp_path, monkeypatch):
    # binarise's streamed writer against what it replaced: every block stacked, then written whole.
    feats = _features(90, seed=1)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        g = f.create_group("features")
        for k, v in feats.items():
            g.create_dataset(k, data=v)
    lcfg = config.defaults()["binarise"]["laser"]
    lcfg["polar"]["enabled"] = True
    whole = binarise._laser_blocks(feats, lcfg, None)
    with h5py.File(tmp_path / "stacked.h5", "w") as h:
        for block, (m, _names) in whole.items():
            schema.write_csr(h.require_group(block), "reference", m)
    # 7 chunks of scans, the last one short, and HDF5 chunks of 50 entries: the chunks of
    # scans end inside HDF5 chunks.
    monkeypatch.setattr(binarise, "LOCAL_SCANS", 13)
    monkeypatch.setattr(schema, "CSR_CHUNK", 50)
    with h5py.File(tmp_path / "f.h5", "r") as f, h5py.File(tmp_path / "streamed.h5", "w") as h:
        written = binarise.write_laser_blocks(h, "reference", f["features"], lcfg)
    assert list(written) == list(whole) and len(whole) >= 5
    for block, (names, views, nnz) in written.items():
        assert names == whole[block][1] and views == 90 and nnz == whole[block][0].nnz > 0, block
    with h5py.File(tmp_path / "stacked.h5") as a, h5py.File(tmp_path / "streamed.h5") as b:
        for block in whole:
            for key in ("data", "indices", "indptr", "shape"):
                x, y = a[f"{block}/reference/{key}"], b[f"{block}/reference/{key}"]
                assert x.dtype == y.dtype and x.shape == y.shape, (block, key)
                np.testing.assert_array_equal(x[()], y[()], err_msg=f"{block}/{key}")
            got = schema.read_csr(b[block], "reference", bool)
            assert got.shape == whole[block][0].shape and (got != whole[block][0]).nnz == 0


def test_binarise_stage_writes_the_blocks_compute_blocks_stacks(tmp_path, monkeypatch):
    # The stage (laser blocks streamed into the artifact) against the blocks made whole.
    from click.testing import CliRunner

    from bmmplace.cli import cli
    from bmmplace.stages.extract import read_sequence

    monkeypatch.setattr(binarise, "LOCAL_SCANS", 16)
    args = ["-c", "configs/laser-log.yaml", "--set", f"dataset.path={need(INTEL)}", "--set", "dataset.max_views=150"]
    for stage in ("extract", "binarise"):
        res = CliRunner().invoke(cli, [stage, "-q", *args, "-o", str(tmp_path)])
        assert res.exit_code == 0, res.output
    cfg = config.load("configs/laser-log.yaml", [f"dataset.path={INTEL}", "dataset.max_views=150"])
    with h5py.File(tmp_path / "features.h5") as f:
        ref, work = read_sequence(f, "reference", ranges=False), read_sequence(f, "working", ranges=False)
    want = binarise.compute_blocks(ref, work, cfg)
    with h5py.File(tmp_path / "binary.h5") as h:
        ref_ids, work_ids, got = binarise.read_blocks(h)
    assert ref_ids == ref["ids"] and work_ids == work["ids"]
    assert list(got) == list(want) and {"laser/d2", "laser/hu", "laser/lines"} <= set(want)
    for name, (r, w, bits) in got.items():
        assert bits == want[name]["bit_names"], name
        for a, b in ((r, want[name]["reference"]), (w, want[name]["working"])):
            assert a.shape == b.shape and (a != b).nnz == 0, name


def test_binarise_stage_streams_the_camera_blocks_compute_blocks_stacks(tmp_path, monkeypatch):
    # Two cameras and a laser: the SIFT databases built from descriptors read a block at a time
    # from features.h5, the whole-image blocks coded a few frames at a time as they are written.
    from click.testing import CliRunner

    from bmmplace.cli import cli
    from bmmplace.features import vision
    from bmmplace.stages.extract import read_sequence

    need(SAMPLE)
    monkeypatch.setattr(binarise, "WHOLE_FRAMES", 7)
    monkeypatch.setattr(vision, "SCALE_COLUMNS", 100)
    monkeypatch.setattr(schema, "CSR_CHUNK", 1000)
    args = ["-c", "configs/sample.yaml", "--set", "dataset.max_views=40", "--set", "binarise.vision.block_size=300"]
    for stage in ("extract", "binarise"):
        res = CliRunner().invoke(cli, [stage, "-q", *args, "-o", str(tmp_path)])
        assert res.exit_code == 0, res.output
    cfg = config.load("configs/sample.yaml", ["dataset.max_views=40", "binarise.vision.block_size=300"])
    with h5py.File(tmp_path / "features.h5") as f:
        ref, work = read_sequence(f, "reference", ranges=False), read_sequence(f, "working", ranges=False)
        assert isinstance(read_sequence(f, "reference", lazy=True)["cameras"]["camera1"]["whole"], h5py.Dataset)
    want = binarise.compute_blocks(ref, work, cfg)
    assert {"camera1/sift", "camera1/whole", "camera2/sift", "camera2/whole", "laser/hu"} <= set(want)
    with h5py.File(tmp_path / "binary.h5") as h:
        ref_ids, work_ids, got = binarise.read_blocks(h)
        for name in want:
            for key, arr in want[name].get("database", {}).items():
                if not key.startswith("reference_"):
                    np.testing.assert_array_equal(h[f"databases/{name}/{key}"][()], arr, err_msg=f"{name} {key}")
        # A SIFT database's entries compressed in the artifact, its parameters stored plain.
        assert h["databases/camera1/sift/entries"].compression == "gzip"
        assert h["databases/camera1/sift/match_distance"].compression is None
    assert ref_ids == ref["ids"] and work_ids == work["ids"] and len(ref_ids) == 40
    assert list(got) == list(want)
    for name, (r, w, bits) in got.items():
        assert bits == want[name]["bit_names"], name
        for a, b in ((r, want[name]["reference"]), (w, want[name]["working"])):
            assert a.shape == b.shape and (a != b).nnz == 0, name
    assert got["camera1/whole"][0].nnz > 0 and got["camera1/sift"][1].nnz > 0


def _binary_h5(path, rng, with_working=True):
    """A binary.h5-like file: three blocks of random bits, one with constant columns, and a few
    stored zeros (kept as stored ``False`` entries, as ``assemble`` keeps them)."""
    blocks = {}
    with h5py.File(path, "w") as h:
        names = ["camera1/sift", "laser/lines", "laser/ranges"]
        schema.write_strings(h, "block_names", names)
        for name, n_bits, p in zip(names, (40, 9, 25), (0.1, 0.5, 0.3)):
            ref = rng.random((30, n_bits)) < p
            ref[:, 0] = True  # seen at every place: dropped
            ref[:, 1] = False  # seen at no place: dropped
            work = rng.random((17, n_bits)) < p
            ref, work = sp.csr_matrix(ref), sp.csr_matrix(work)
            for m in (ref, work):  # not in the constant columns
                m.data[(rng.random(m.nnz) < 0.05) & (m.indices >= 2)] = False
            bg = h.create_group(f"blocks/{name}")
            schema.write_csr(bg, "reference", ref)
            if with_working:
                schema.write_csr(bg, "working", work)
            bits = [f"{name} bit {i}" for i in range(n_bits)]
            schema.write_strings(bg, "bit_names", bits)
            w = work if with_working else sp.csr_matrix((0, n_bits), dtype=bool)
            blocks[name] = (ref, w, bits)
    return names, blocks


def _scratch_files(monkeypatch, write=None) -> list:
    """The scratch files build-fim makes from now on (to see them used, and closed); their
    ``write(buf)`` made ``write(their write, buf)``."""
    made = []
    make = build_fim.tempfile.TemporaryFile

    def record(*args, **kwargs):
        fh = make(*args, **kwargs)
        if write is not None:
            fh.write = functools.partial(write, fh.write)
        made.append(fh)
        return fh

    monkeypatch.setattr(build_fim.tempfile, "TemporaryFile", record)
    return made


# (READ_ENTRIES, BUILD_ENTRIES): the stage's budgets (one row group a block, filled as the block
# is read); many groups a block (through the scratch file) and many reads a group; every row
# over the budget (a group a row).
BUDGETS = {"default": (None, None), "tiny": (11, 23), "row-per-group": (5, 1)}


@pytest.mark.parametrize("budget", list(BUDGETS))
def test_build_fim_row_groups_from_the_file_equal_assemble(tmp_path, monkeypatch, budget):
    read, build = BUDGETS[budget]
    if read is not None:
        monkeypatch.setattr(build_fim, "READ_ENTRIES", read)
        monkeypatch.setattr(build_fim, "BUILD_ENTRIES", build)
    scratch = _scratch_files(monkeypatch)
    rng = np.random.default_rng(3)
    for with_working in (True, False):  # a map's blocks have no working views
        path = tmp_path / f"b{with_working}.h5"
        names, blocks = _binary_h5(path, rng, with_working)
        n_work = 17 if with_working else 0
        for drop in (True, False):
            fim, work, _s, _t, fname, bnames, columns = build_fim.assemble(blocks, names, drop, with_columns=True)
            with h5py.File(path, "r") as h, h5py.File(tmp_path / "fim.h5", "w") as f:
                plan = build_fim._plan(h, names, drop)
                build_fim._write_transposed(f, "fim", h, plan, "reference", 30, tmp_path / "fim.h5")
                build_fim._write_transposed(f, "working", h, plan, "working", n_work, tmp_path / "fim.h5")
                got_fim, got_work = schema.read_csr(f, "fim", bool), schema.read_csr(f, "working", bool)
                assert f["fim/data"].dtype == np.uint8 and f["fim/indices"].dtype == np.int32
            np.testing.assert_array_equal(np.concatenate([p["keep"] for p in plan]), columns)
            assert [p["bits"][i] for p in plan for i in p["keep"]] == fname
            assert [p["name"] for p in plan for _ in p["keep"]] == bnames
            for got, want in ((got_fim, fim), (got_work, work)):
                assert got.shape == want.shape and got.dtype == want.dtype
                np.testing.assert_array_equal(got.indptr, want.indptr)
                np.testing.assert_array_equal(got.indices, want.indices)
                np.testing.assert_array_equal(got.data, want.data)
            assert not fim.data.all()  # the stored zeros went through
            # The two constant columns of each block dropped (and any random column seen at no place).
            assert fim.shape[0] <= 74 - 6 if drop else fim.shape[0] == 74
    # A block of one row group is filled as it is read; longer ones go through a scratch file,
    # closed (and so gone: it has no name) once the block is written.
    assert bool(scratch) == (budget != "default")
    assert all(fh.closed for fh in scratch)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bFalse.h5", "bTrue.h5", "fim.h5"]


def _binarised_run(tmp_path) -> tuple[list[str], object]:
    """A laser-log run of 200 Intel scans through binarise; the build-fim arguments."""
    from click.testing import CliRunner

    from bmmplace.cli import cli

    run = tmp_path / "run"
    args = ["-c", "configs/laser-log.yaml", "--set", f"dataset.path={need(INTEL)}"]
    args += ["--set", "dataset.max_views=200", "-o", str(run), "-q"]
    for stage in ("extract", "binarise"):
        res = CliRunner().invoke(cli, [stage, *args])
        assert res.exit_code == 0, res.output
    return ["build-fim", *args], run


def test_build_fim_through_its_scratch_file_writes_the_same_artifact(tmp_path, monkeypatch):
    from click.testing import CliRunner

    from bmmplace.cli import cli
    from conftest import assert_same_h5

    args, run = _binarised_run(tmp_path)
    assert CliRunner().invoke(cli, args).exit_code == 0
    whole = tmp_path / "fim-default.h5"
    (run / "fim.h5").rename(whole)
    monkeypatch.setattr(build_fim, "READ_ENTRIES", 1000)
    monkeypatch.setattr(build_fim, "BUILD_ENTRIES", 3000)
    # Writes of at most 7 bytes (as on a nearly full disk): each piece is written in parts.
    scratch = _scratch_files(monkeypatch, write=lambda write, buf: write(buf[:7]))
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    assert len(scratch) > 1 and all(fh.closed for fh in scratch)  # the blocks went through scratch files
    assert_same_h5(run / "fim.h5", whole)


@pytest.mark.parametrize("fault", ["disk-full", "interrupt"])
def test_a_scratch_file_that_cannot_be_written_is_one_error_line(tmp_path, monkeypatch, fault):
    import errno

    from click.testing import CliRunner

    from bmmplace.cli import cli

    args, run = _binarised_run(tmp_path)
    before = sorted(p.name for p in run.iterdir())
    monkeypatch.setattr(build_fim, "BUILD_ENTRIES", 3000)

    def fail(_write, _buf):
        if fault == "interrupt":
            raise KeyboardInterrupt
        raise OSError(errno.ENOSPC, "No space left on device")

    scratch = _scratch_files(monkeypatch, write=fail)
    res = CliRunner().invoke(cli, args)
    if fault == "interrupt":
        assert res.exit_code == 130
        assert res.stderr.strip() == "Error: interrupted (finished artifacts are kept; rerun to resume)"
    else:
        assert res.exit_code == 1
        assert res.stderr.strip() == (
            f"Error: {run / 'fim.h5'}: cannot write build-fim's scratch file: No space left on device "
            "(check free disk space and that the run directory is writable)"
        )
    assert len(scratch) == 1 and scratch[0].closed
    # No artifact, no temporary file, nothing else left behind.
    assert sorted(p.name for p in run.iterdir()) == before and "fim.h5" not in before


def test_a_csr_written_from_its_row_blocks_equals_the_stacked_one(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    parts = [sp.csr_matrix(rng.random((k, 12)) < 0.3) for k in (5, 0, 9, 1)]
    whole = sp.vstack(parts, format="csr")
    rows = list(parts)
    monkeypatch.setattr(schema, "CSR_CHUNK", 4)  # parts of 0 to 41 entries across chunks of 4
    with h5py.File(tmp_path / "c.h5", "w") as f:
        schema.write_csr(f, "stacked", whole)
        assert schema.write_csr(f, "parts", rows) == (15, whole.nnz)
        assert rows == []  # taken out of the list as written
        made = []

        def blocks():  # each block made when the writer asks for it
            for p in parts:
                made.append(p.shape[0])
                yield p

        it = blocks()
        assert schema.write_csr(f, "made", it) == (15, whole.nnz) and made == [5, 0, 9, 1]
        assert next(it, None) is None
        w = schema.CsrWriter(f, "entries", 12)
        for p in parts:
            p = sp.csr_matrix(p)
            w.append_entries(p.indices, p.data.view(np.uint8), np.diff(p.indptr))
        w.close()
        schema.write_csr(f, "empty", sp.csr_matrix((0, 12), dtype=bool))
        assert schema.write_csr(f, "none", iter([])) == (0, 0)
        assert schema.read_csr(f, "none", bool).shape == (0, 0)
        for name in ("parts", "made", "entries"):
            for key in ("data", "indices", "indptr", "shape"):
                a, b = f["stacked"][key], f[name][key]
                assert a.dtype == b.dtype and a.chunks == b.chunks, key
                np.testing.assert_array_equal(a[()], b[()], err_msg=key)
        # Compressed in the file; read back as the matrix.
        assert f["stacked/indices"].compression == "gzip" and f["stacked/indices"].shuffle
        assert (schema.read_csr(f, "stacked", bool) != whole).nnz == 0
        assert schema.read_csr(f, "empty", bool).shape == (0, 12)
        with pytest.raises(ValueError, match="columns"):
            schema.CsrWriter(f, "bad", 5).append(whole)


def test_descriptors_left_in_the_file_give_the_bits_of_per_view_lists(tmp_path, monkeypatch):
    from bmmplace.features import featuredb

    # Match blocks of 256 rows (the least), for both reads: 750 working rows are 3 blocks.
    monkeypatch.setattr(featuredb, "_CHUNK_ELEMENTS", 1)
    rng = np.random.default_rng(5)
    base = rng.random((40, 16)).astype(np.float32) * 10
    views = [base[rng.integers(0, 40, k)] + rng.normal(0, 0.05, (k, 16)).astype(np.float32) for k in (3, 0, 7, 5)]
    ref, work = views * 3, views[::-1] * 50  # 200 working views, 750 descriptors
    cfg = {"match_distance": 1.0, "ratio": 0.9, "min_views": 1, "max_view_fraction": 1.0, "pca_dim": None}
    want = featuredb.binarise_descriptors(ref, work, cfg)
    with h5py.File(tmp_path / "d.h5", "w") as f:
        for role, vs in (("ref", ref), ("work", work)):
            schema.append_rows(f, f"{role}/data", np.concatenate(vs))
            schema.append_offsets(f, f"{role}/offsets", np.concatenate([[0], np.cumsum([len(v) for v in vs])]))
    # Pieces of one match block: 3 reads of the working rows.
    monkeypatch.setattr(featuredb, "MATCH_PIECE_ROWS", 1)
    calls = []
    real = featuredb.FeatureDatabase.match_parallel
    monkeypatch.setattr(
        featuredb.FeatureDatabase, "match_parallel", lambda self, q, engine=None: calls.append(len(q)) or real(self, q)
    )
    with h5py.File(tmp_path / "d.h5", "r") as f:
        r, w = schema.read_ragged(f, "ref", lazy=True), schema.read_ragged(f, "work", lazy=True)
        assert isinstance(w.data, h5py.Dataset) and len(w) == 200
        got = featuredb.binarise_descriptors(r, w, cfg)
    assert calls == [256, 256, 238]
    assert want.working.nnz > 0
    for a, b in ((want.reference, got.reference), (want.working, got.working)):
        assert a.shape == b.shape and (a != b).nnz == 0
    np.testing.assert_array_equal(want.database["entries"], got.database["entries"])
