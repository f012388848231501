"""Caching, staleness and locking of the staged pipeline (on the real campus photos)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import pytest
from click.testing import CliRunner

from bmmplace import pipeline, schema
from bmmplace.cli import cli
from conftest import CAMPUS, need

FILES = ["features.h5", "binary.h5", "fim.h5", "model.h5", "matches.h5", "metrics.json"]


def campus_args(run):
    c = need(CAMPUS)
    return [
        "-c",
        "configs/image-folders.yaml",
        "--set",
        f"dataset.reference={c}",
        "--set",
        f"dataset.working={c / 'holdout'}",
        "--set",
        f"dataset.ground_truth={c / 'ground_truth.csv'}",
        "--set",
        "extract.vision.n_features=80",
        "-o",
        str(run),
    ]


def keys(run):
    return {name: pipeline.artifact_key(run / name) for name in FILES}


@pytest.fixture(scope="module")
def campus_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("campus") / "run"
    res = CliRunner().invoke(cli, ["run", *campus_args(run)])
    assert res.exit_code == 0, res.output
    return run


@pytest.mark.slow
def test_run_writes_every_artifact_with_provenance(campus_run):
    for name in FILES:
        assert (campus_run / name).exists(), name
    with schema.open_artifact(campus_run / "matches.h5", "matches") as f:
        assert f["log_posterior"].shape == (5, 20)
        assert f["best_place"].shape == (5,) and f["confidence"].shape == (5,) and f["p_new"].shape == (5,)
        assert sorted(f["query_ids"].asstr()[()])[0] == "P1070492.png"
    with schema.open_artifact(campus_run / "fim.h5", "fim") as f:
        assert set(f["sensor"].asstr()[()]) == {"camera1"}
        assert f["fim"]["shape"][1] == 20


@pytest.mark.slow
def test_second_run_skips_every_stage(campus_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(campus_run, run)
    before = {n: (run / n).stat().st_mtime_ns for n in FILES}
    res = CliRunner().invoke(cli, ["run", *campus_args(run)])
    assert res.exit_code == 0, res.output
    assert res.stderr.count("up to date") >= len(FILES)
    assert {n: (run / n).stat().st_mtime_ns for n in FILES} == before


@pytest.mark.slow
def test_changing_a_binarise_value_reruns_binarise_and_after_only(campus_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(campus_run, run)
    old = keys(run)
    res = CliRunner().invoke(cli, ["run", *campus_args(run), "--set", "binarise.vision.ratio=0.7"])
    assert res.exit_code == 0, res.output
    new = keys(run)
    assert new["features.h5"] == old["features.h5"]
    for name in FILES[1:]:
        assert new[name] != old[name], name


@pytest.mark.slow
def test_changing_a_model_value_leaves_upstream_alone(campus_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(campus_run, run)
    old = keys(run)
    res = CliRunner().invoke(cli, ["run", *campus_args(run), "--set", "model.max_iter=5"])
    assert res.exit_code == 0, res.output
    new = keys(run)
    assert [new[n] == old[n] for n in FILES] == [True, True, True, False, False, False]


@pytest.mark.slow
def test_force_reruns(campus_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(campus_run, run)
    before = (run / "fim.h5").stat().st_mtime_ns
    res = CliRunner().invoke(cli, ["build-fim", *campus_args(run), "--force"])
    assert res.exit_code == 0, res.output
    assert (run / "fim.h5").stat().st_mtime_ns != before
    # Same inputs and config: the same key, so downstream stays valid.
    assert pipeline.artifact_key(run / "fim.h5") == pipeline.artifact_key(campus_run / "fim.h5")


@pytest.mark.slow
def test_stale_upstream_is_refused_with_the_stage_to_rerun(campus_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(campus_run, run)
    res = CliRunner().invoke(cli, ["binarise", *campus_args(run), "--set", "binarise.vision.ratio=0.6"])
    assert res.exit_code == 0
    # fim.h5 was made from the old binary.h5: match must not use it.
    res = CliRunner().invoke(cli, ["match", *campus_args(run), "--force"])
    assert res.exit_code == 1
    assert "fim.h5 is stale: binary.h5 changed since it was made (rerun `bmmplace build-fim`" in res.stderr


@pytest.mark.slow
def test_changing_an_input_file_reruns_extract(tmp_path):
    c = need(CAMPUS)
    ref = tmp_path / "ref"
    ref.mkdir()
    for name in sorted(os.listdir(c))[:6]:
        if name.endswith(".png"):
            shutil.copy(c / name, ref / name)
    run = tmp_path / "run"
    args = [
        "-c",
        "configs/image-folders.yaml",
        "--set",
        f"dataset.reference={ref}",
        "--set",
        f"dataset.working={c / 'holdout'}",
        "--set",
        "extract.vision.n_features=50",
        "-o",
        str(run),
    ]
    assert CliRunner().invoke(cli, ["extract", *args]).exit_code == 0
    k1 = pipeline.artifact_key(run / "features.h5")
    assert "up to date" in CliRunner().invoke(cli, ["extract", *args]).stderr
    assert pipeline.artifact_key(run / "features.h5") == k1
    first = sorted(ref.iterdir())[0]
    shutil.copy(sorted(ref.iterdir())[1], first)  # same name, other content
    assert CliRunner().invoke(cli, ["extract", *args]).exit_code == 0
    assert pipeline.artifact_key(run / "features.h5") != k1


def test_second_process_on_the_same_run_dir_fails_at_once(tmp_path):
    run = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import sys, time; from pathlib import Path; from bmmplace.pipeline import RunLock\n"
                f"with RunLock(Path({str(run)!r})):\n    print('locked', flush=True); time.sleep(30)\n"
            ),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        t0 = time.monotonic()
        res = subprocess.run(
            [sys.executable, "-m", "bmmplace.cli", "build-fim", "-o", str(run)], capture_output=True, text=True
        )
        assert time.monotonic() - t0 < 20
        assert res.returncode == 1
        assert res.stderr.strip() == (
            f"Error: {run}: run directory is in use by process {holder.pid} "
            "(wait for it to finish, or use another -o/--out)"
        )
    finally:
        holder.kill()
        holder.wait()
    # The lock of a killed process is taken over.
    with pipeline.RunLock(run):
        assert (run / ".lock").read_text().strip() == str(os.getpid())


@pytest.mark.slow
def test_same_config_gives_identical_artifacts(campus_run, tmp_path):
    import h5py
    import numpy as np

    run = tmp_path / "again"
    res = CliRunner().invoke(cli, ["run", *campus_args(run)])
    assert res.exit_code == 0, res.output
    assert keys(run) == keys(campus_run)
    for name in ("binary.h5", "fim.h5", "model.h5", "matches.h5"):
        with h5py.File(run / name) as a, h5py.File(campus_run / name) as b:
            names = []
            a.visititems(lambda n, o, names=names: names.append(n) if isinstance(o, h5py.Dataset) else None)
            for n in names:
                np.testing.assert_array_equal(a[n][()], b[n][()], err_msg=f"{name}:{n}")


@pytest.mark.slow
def test_unlabelled_image_folders_still_match(tmp_path):
    import json

    c = need(CAMPUS)
    run = tmp_path / "run"
    res = CliRunner().invoke(
        cli,
        [
            "run",
            "-c",
            "configs/image-folders.yaml",
            "--set",
            f"dataset.reference={c}",
            "--set",
            f"dataset.working={c / 'holdout'}",
            "--set",
            "extract.vision.n_features=50",
            "-o",
            str(run),
        ],
    )
    assert res.exit_code == 0, res.output
    m = json.loads((run / "metrics.json").read_text())
    assert m["truth_source"] == "none" and m["recall_at_1"] is None and m["n_queries"] == 5
    assert (run / "matches.h5").exists()
