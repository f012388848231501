"""The parallel engine: every artifact of --jobs 2 and of a dask cluster equals --jobs 1's, value
for value; bad parallel.* values and an unreachable scheduler are one Error: line."""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from bmmplace import config, parallel, schema
from bmmplace.cli import cli
from bmmplace.errors import ConfigError
from conftest import INTEL, SAMPLE, assert_same_h5, need

STAGES = ("extract", "binarise", "build-fim")
FILES = {"extract": "features.h5", "binarise": "binary.h5", "build-fim": "fim.h5"}


def run_stages(out: Path, args: list[str], stages=STAGES) -> None:
    for stage in stages:
        res = CliRunner().invoke(cli, [stage, "-q", *args, "-o", str(out)])
        assert res.exit_code == 0, res.output


def intel_args(n: int = 240) -> list[str]:
    # Small chunks: many checkpoint chunks and many tasks, so the order of results matters.
    return [
        "-c",
        "configs/laser-log.yaml",
        "--set",
        f"dataset.path={need(INTEL)}",
        "--set",
        f"dataset.max_views={n}",
        "--set",
        "extract.chunk_size=50",
        "--set",
        "parallel.chunk_size=16",
        "--set",
        "binarise.laser.polar.enabled=true",
    ]


# --------------------------------------------------------------------------- the engine


def test_settings_resolve_all_cores_and_refuse_bad_values():
    assert parallel.settings(config.defaults())["jobs"] == parallel.cpu_count()
    assert parallel.settings({"parallel": {"jobs": 0}})["jobs"] == parallel.cpu_count()
    assert parallel.settings({"parallel": {"jobs": 3}})["jobs"] == 3
    with pytest.raises(ConfigError, match=r"parallel.jobs must be null or an integer >= 0, not -2"):
        parallel.settings({"parallel": {"jobs": -2}})
    with pytest.raises(ConfigError, match=r"parallel.engine must be one of local, dask, not 'ray'"):
        parallel.settings({"parallel": {"engine": "ray"}})


def test_chunk_bounds_and_split_even_cover_every_row_once():
    assert parallel.chunk_bounds(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert parallel.chunk_bounds(0, 4) == []
    for n, parts, mult in ((1000, 2, 256), (5, 3, 1), (257, 2, 256), (4096, 7, 256)):
        cuts = parallel.split_even(n, parts, mult)
        assert len(cuts) <= parts
        assert cuts[0][0] == 0 and cuts[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(cuts, cuts[1:]))
        assert all(a % mult == 0 for a, _ in cuts)  # cut only at the function's block bounds


def test_pool_map_returns_results_in_item_order():
    items = [np.arange(k, dtype=np.int64) for k in (50, 3, 20, 0, 7, 1)]
    cfg = {"parallel": {"jobs": 2}}
    with parallel.Engine(cfg) as eng:
        got = eng.map(np.cumsum, items)
        shared = eng.map(math.fsum, [[1.0, 2.0], [3.0]])
    assert [g.tolist() for g in got] == [np.cumsum(i).tolist() for i in items]
    assert shared == [3.0, 3.0]
    with parallel.Engine({"parallel": {"jobs": 1}}) as eng:
        assert eng.in_process and eng.map(np.cumsum, items[:2])[0].tolist() == np.cumsum(items[0]).tolist()


def test_jobs_1_holds_opencv_to_one_thread_while_the_engine_is_open():
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(2)
    try:
        with parallel.Engine({"parallel": {"jobs": 1}}) as eng:
            assert eng.in_process and cv2.getNumThreads() == 1
        assert cv2.getNumThreads() == 2  # given back when the stage ends
        with parallel.Engine({"parallel": {"jobs": 2}}):
            assert cv2.getNumThreads() == 2  # the pool's workers hold their own threads
    finally:
        cv2.setNumThreads(before)


def _env_and_threads(name):
    import cv2

    return os.environ.get(name), cv2.getNumThreads()


def test_pool_workers_start_with_one_thread_each_and_the_parent_keeps_its_environment(monkeypatch):
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "7")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with parallel.Engine({"parallel": {"jobs": 2}}) as eng:
        got = eng.map(_env_and_threads, ["OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "HOME"])
    assert got[:3] == [("1", 1)] * 3
    assert got[3][0] == os.environ.get("HOME")
    assert os.environ["OPENBLAS_NUM_THREADS"] == "7" and "OMP_NUM_THREADS" not in os.environ


def _touch(path):
    Path(path).write_text("done")
    return path


def test_a_pool_map_runs_before_its_results_are_read(tmp_path):
    # Tasks are queued by imap itself: a stage can start every map, then write results in order.
    paths = [tmp_path / f"t{i}" for i in range(6)]
    with parallel.Engine({"parallel": {"jobs": 2}}) as eng:
        results = eng.imap(_touch, [str(p) for p in paths])
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not all(p.exists() for p in paths):
            time.sleep(0.05)
        assert all(p.exists() for p in paths), "tasks waited for their results to be read"
        assert list(results) == [str(p) for p in paths]


class _Items:
    """A sequence that records which of its items were taken (a map's lazily read inputs)."""

    def __init__(self, n):
        self.n, self.taken = n, []

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if i >= self.n:
            raise IndexError(i)
        self.taken.append(i)
        return np.arange(i + 1, dtype=np.int64)


def test_a_pool_map_with_ahead_takes_its_items_as_results_are_read():
    items = _Items(7)
    with parallel.Engine({"parallel": {"jobs": 2}}) as eng:
        results = eng.imap(np.cumsum, items, ahead=2)
        assert items.taken == [0, 1]  # the first two submitted by imap itself
        got = [next(results).tolist()]
        assert items.taken == [0, 1, 2]  # one more for each result read
        got += [r.tolist() for r in results]
    assert got == [np.cumsum(np.arange(i + 1)).tolist() for i in range(7)]
    with parallel.Engine({"parallel": {"jobs": 1}}) as eng:  # in this process: each when read
        items = _Items(3)
        results = eng.imap(np.cumsum, items, ahead=2)
        assert items.taken == [] and len(list(results)) == 3 and items.taken == [0, 1, 2]


def test_append_rows_in_chunks_equals_one_write(tmp_path):
    rng = np.random.default_rng(0)
    parts = [rng.random((k, 7)).astype(np.float32) for k in (5, 0, 300, 1)]
    offsets = [np.array([0, 2, 5]), np.array([0]), np.array([0, 1, 1, 300]), np.array([0, 1])]
    path = tmp_path / "a.h5"
    with h5py.File(path, "w") as f:
        for p, o in zip(parts, offsets):
            schema.append_rows(f, "x/data", p)
            schema.append_offsets(f, "x/offsets", o)
        schema.append_rows(f, "names", np.asarray(["a", "bé"], dtype=object))
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["x/data"][()], np.concatenate(parts))
        np.testing.assert_array_equal(f["x/offsets"][()], [0, 2, 5, 6, 6, 305, 306])
        assert f["x/data"].chunks is not None and f["x/data"].maxshape == (None, 7)
        assert f["names"].asstr()[()].tolist() == ["a", "bé"]
    # Zero-width rows (a feature switched off, e.g. no pair histogram): only the count grows.
    with h5py.File(path, "a") as f:
        for k in (4, 0, 3):
            schema.append_rows(f, "empty", np.zeros((k, 0), np.float32))
    with h5py.File(path, "r") as f:
        assert f["empty"].shape == (7, 0) and f["empty"].dtype == np.float32


# --------------------------------------------------------------------------- artifacts


def test_jobs_2_artifacts_equal_jobs_1_on_a_real_laser_log(tmp_path):
    args = intel_args(120)  # 60 scans a sequence: two checkpoint chunks of 50, tasks of 16
    run_stages(tmp_path / "j1", [*args, "--set", "parallel.jobs=1"])
    run_stages(tmp_path / "j2", [*args, "--set", "parallel.jobs=2"])
    for name in FILES.values():
        assert_same_h5(tmp_path / "j1" / name, tmp_path / "j2" / name)
    with h5py.File(tmp_path / "j2" / "features.h5") as f:
        # Streamed in chunks of 50 scans: chunked datasets, and the bin edges once, not per chunk.
        assert f["reference/laser/features/hu"].chunks is not None
        assert f["reference/laser/features/polar_ring_edges"].shape == (
            len(config.defaults()["extract"]["laser"]["polar_ring_edges"]),
        )
        assert f["reference/laser/features/line_offsets"].shape == (61,)


@pytest.mark.slow
def test_jobs_2_artifacts_equal_jobs_1_on_the_shipped_sample(tmp_path):
    need(SAMPLE)
    # Cameras (SIFT, whole-image HOG, the Algorithm 1 database) and laser together.
    args = ["-c", "configs/sample.yaml", "--set", "parallel.chunk_size=8"]
    run_stages(tmp_path / "j1", [*args, "--set", "parallel.jobs=1"])
    run_stages(tmp_path / "j2", [*args, "--set", "parallel.jobs=2"])
    for name in FILES.values():
        assert_same_h5(tmp_path / "j1" / name, tmp_path / "j2" / name)


@pytest.mark.slow
def test_combination_fits_on_workers_equal_one_process(tmp_path):
    args = [*intel_args(160), "--combinations"]
    for jobs in (1, 2):
        res = CliRunner().invoke(cli, ["run", "-q", *args, "--jobs", str(jobs), "-o", str(tmp_path / f"j{jobs}")])
        assert res.exit_code == 0, res.output
    for name in ("model.h5", "matches.h5"):
        assert_same_h5(tmp_path / "j1" / name, tmp_path / "j2" / name)
    # The table's posteriors: a subset's fit runs in a worker with --jobs 2, where its BLAS
    # products (the laser/shape rows make some thousands of bits) may sum in another order, so
    # they agree to rounding; its figures are the same exactly (the timing column aside).
    assert_same_h5(
        tmp_path / "j1" / "combinations.h5", tmp_path / "j2" / "combinations.h5", skip=("seconds",), rtol=1e-12
    )

    def figures(run):
        with (run / "combinations.csv").open(newline="") as fh:
            return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(fh)]

    assert figures(tmp_path / "j1") == figures(tmp_path / "j2")
    rows1 = (tmp_path / "j1" / "combinations.md").read_text().count("\n")
    assert rows1 > 5


@pytest.mark.slow
def test_dask_local_cluster_artifacts_equal_local_engine(tmp_path):
    distributed = pytest.importorskip("distributed")
    args = intel_args(200)
    stages = (*STAGES, "train-em", "match")
    run_stages(tmp_path / "local", [*args, "--set", "parallel.jobs=2"], stages)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        dask = ["--set", "parallel.engine=dask", "--set", f"parallel.scheduler={cluster.scheduler_address}"]
        run_stages(tmp_path / "dask", [*args, *dask], stages)
        # The stages' tasks ran on the cluster: its scheduler saw the extraction's, the
        # binarisation's and eq. 4's task functions.
        prefixes = set(cluster.scheduler.task_prefixes)
        assert {"laser_task", "laser_bits_task", "run_on_chunk", "score_task"} <= prefixes, prefixes
    for name in FILES.values():
        assert_same_h5(tmp_path / "local" / name, tmp_path / "dask" / name)
    # The EM's statistics are summed on the workers in another order: equal to rounding.
    for name in ("model.h5", "matches.h5"):
        assert_same_h5(tmp_path / "local" / name, tmp_path / "dask" / name, rtol=1e-9)


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "option, message",
    [
        (["--jobs", "-1"], "Error: --set: parallel.jobs must be at least 0, not -1 (e.g. --set parallel.jobs=null"),
        (
            ["--set", "parallel.engine=spark"],
            "Error: --set: parallel.engine must be one of local, dask, not 'spark' (e.g. --set parallel.engine=local)",
        ),
        (["--set", "parallel.chunk_size=0"], "Error: --set: parallel.chunk_size must be at least 1, not 0"),
        (["--set", "parallel.jobs=two"], "Error: --set: parallel.jobs must be"),
        (["--set", "parallel.workers=2"], "Error: --set: unknown key 'parallel.workers' (known keys under parallel: "),
    ],
)
def test_bad_parallel_values_are_one_error_line(tmp_path, option, message):
    res = CliRunner().invoke(cli, ["run", "-c", "configs/sample.yaml", *option, "-o", str(tmp_path / "run")])
    assert res.exit_code == 2, res.output
    assert res.stderr.strip().splitlines() == [res.stderr.strip()]
    assert res.stderr.startswith(message), res.stderr


def test_unreachable_scheduler_is_one_error_line(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(parallel, "CONNECT_TIMEOUT", "1s")
    args = intel_args(60)
    res = CliRunner().invoke(
        cli, ["extract", "-q", *args, "--engine", "dask", "--scheduler", "tcp://127.0.0.1:9", "-o", str(tmp_path)]
    )
    assert res.exit_code == 1, res.output
    line = res.stderr.strip()
    assert line.splitlines() == [line]
    assert line.startswith("Error: config: cannot reach the dask scheduler at tcp://127.0.0.1:9: ")
    assert line.endswith("leave it null for a LocalCluster)")
    assert not (tmp_path / "features.h5").exists()


# --------------------------------------------------------------------------- train-em hook


def test_train_em_hands_the_dask_client_only_to_an_estimator_that_takes_one(monkeypatch):
    from bmmplace.model.mixture import BernoulliMixture
    from bmmplace.stages import train_em

    seen = []
    original = BernoulliMixture.from_config

    def estimator(takes_client):
        def make(*a, **k):
            model = original(*a, **k)
            base = type(model)

            if takes_client:

                class Spy(base):
                    def fit(self, X, blocks=None, initial_resp=None, client=None):
                        seen.append(client)
                        return base.fit(self, X, blocks=blocks, initial_resp=initial_resp)
            else:

                class Spy(base):
                    def fit(self, X, blocks=None, initial_resp=None):
                        seen.append("no client argument")
                        return base.fit(self, X, blocks=blocks, initial_resp=initial_resp)

            model.__class__ = Spy
            return model

        return staticmethod(make)

    class FakeEngine:
        engine = "dask"

        def client(self):
            return "the-client"

    rng = np.random.default_rng(0)
    import scipy.sparse as sp

    X = sp.csr_matrix(rng.random((12, 30)) < 0.3)
    blocks = np.asarray(["laser/lines"] * 30, dtype=object)
    cfg = config.defaults()
    # The package's own estimator runs its E-step on a dask client.
    from bmmplace.model.calibration import split_config

    assert train_em._takes_client(original(split_config(cfg["model"])[0], seed=0).fit)
    monkeypatch.setattr(BernoulliMixture, "from_config", estimator(False))
    train_em.fit_model(X, blocks, cfg, engine=FakeEngine())
    monkeypatch.setattr(BernoulliMixture, "from_config", estimator(True))
    train_em.fit_model(X, blocks, cfg, engine=FakeEngine())
    FakeEngine.engine = "local"
    train_em.fit_model(X, blocks, cfg, engine=FakeEngine())
    assert seen == ["no client argument", "the-client", None]


ORPHAN_SCRIPT = """
import sys, time
from bmmplace.parallel import Engine
eng = Engine({"parallel": {"jobs": 2}})
pool = eng._executor()
futures = [pool.submit(time.sleep, 60) for _ in range(2)]
while len(pool._processes) < 2:
    time.sleep(0.05)
print(" ".join(str(p) for p in pool._processes), flush=True)
futures[0].result()
"""


def test_pool_workers_leave_when_the_run_is_killed(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-c", ORPHAN_SCRIPT], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        try:  # a zombie of an exited worker counts as gone
            return open(f"/proc/{pid}/stat").read().split()[2] != "Z"
        except OSError:
            return False

    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.2)
    assert not any(alive(p) for p in pids), "pool workers outlived the killed run"


def test_an_error_in_a_worker_reaches_the_caller_as_itself():
    # A subset fit or a frame that fails in a worker process stops the stage with its own error.
    with parallel.Engine({"parallel": {"jobs": 2}}) as eng:
        with pytest.raises(ValueError, match="math domain error"):
            eng.map(math.sqrt, [4.0, -1.0, 9.0])
