"""Maps for nightly runs: map build / info / extend, runs against a map (``--map``), the dataset roles."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from bmmplace import config, schema
from bmmplace.cli import main
from bmmplace.errors import ConfigError, DataError
from bmmplace.features.featuredb import binarise_descriptors, continue_database
from bmmplace.io.datasets import split_range
from bmmplace.maps import _concat, _take_views
from conftest import CAMPUS, INTEL, ROOT, SAMPLE, need

SMALL = 12  # views of each sample traversal in the quick map
NO_PEERS = "evaluate.peers=[]"
LASER = "extract.vision.enabled=false"  # the quick map: the sample's laser alone (SIFT: the slow tests)


def cli(*args) -> tuple[int, str]:
    """Run the command line in-process; (exit code, stderr)."""
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exc:
        main([*map(str, args)])
        raise SystemExit(0)
    return int(exc.value.code or 0), err.getvalue()


def ok(*args) -> str:
    code, err = cli(*args)
    assert code == 0, err[-2000:]
    return err


def lp(run: Path) -> np.ndarray:
    with h5py.File(run / "matches.h5", "r") as f:
        return f["log_posterior"][()]


def metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


def sample_args(n=SMALL, *extra):
    out = ["-q", "-c", ROOT / "configs" / "sample.yaml", "--set", NO_PEERS]
    if n:
        out += ["--set", f"dataset.max_views={n}"]
    for e in extra:
        out += ["--set", e]
    return out


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A map of the sample's first SMALL reference views, a run against it and the combined run."""
    tmp = tmp_path_factory.mktemp("maps")
    ok("map", "build", *sample_args(SMALL, LASER), "-o", tmp / "map")
    ok("run", *sample_args(SMALL, LASER), "--map", tmp / "map", "-o", tmp / "night")
    ok("run", *sample_args(SMALL, LASER), "-o", tmp / "combined")
    return tmp


# --------------------------------------------------------------------------- the dataset's roles


def _d(split, end=None, roles=("reference", "working")):
    return {"split": split, "split_end": end, "_roles": roles}


def test_split_range_takes_the_parts_a_map_and_a_night_need():
    assert split_range(90, _d(0.5), "log", "scans", "") == (45, 90)
    assert split_range(90, _d(1 / 3, 2 / 3), "log", "scans", "") == (30, 60)
    assert split_range(90, _d(1.0, roles=("reference",)), "log", "scans", "") == (90, 90)
    assert split_range(90, _d(0.0, roles=("working",)), "log", "scans", "") == (0, 90)
    with pytest.raises(ConfigError, match="dataset.split must be between 0 and 1"):
        split_range(90, _d(0.0), "log", "scans", "")  # a combined run needs both parts
    with pytest.raises(ConfigError, match="dataset.split_end must lie above dataset.split"):
        split_range(90, _d(0.5, 0.4), "log", "scans", "")
    with pytest.raises(DataError, match="no working view"):
        split_range(3, _d(0.5, 0.6), "log", "scans", "")


# --------------------------------------------------------------------------- Algorithm 1 continued


def _frames(rng, n_frames, centres, dim):
    out = []
    for _ in range(n_frames):
        pick = rng.choice(len(centres), size=rng.integers(3, 9), replace=False)
        out.append((centres[pick] + rng.normal(0, 0.02, (len(pick), dim))).astype(np.float32))
    return out


@pytest.mark.parametrize("dim", [7, 32])  # the exact KD-tree levels and the dense exact search
def test_continuing_a_database_gives_the_database_of_one_build(dim):
    rng = np.random.default_rng(3)
    centres = rng.normal(0, 1.0, (60, dim))
    first, second = _frames(rng, 25, centres, dim), _frames(rng, 20, centres, dim)
    cfg = {"match_distance": 0.3, "ratio": 0.8, "min_views": 2, "max_view_fraction": 0.3, "index": "exact"}
    one = binarise_descriptors(first + second, [], cfg)
    part = binarise_descriptors(first, [], cfg)
    grown, bits = continue_database(part.database, second)
    np.testing.assert_array_equal(grown["entries"], one.database["entries"])
    np.testing.assert_array_equal(grown["alias_counts"], one.database["alias_counts"])
    np.testing.assert_array_equal(grown["view_counts"], one.database["view_counts"])
    # Pruning is redone over all 45 views: the kept entries and every view's bits agree.
    np.testing.assert_array_equal(grown["kept"], one.database["kept"])
    assert (bits != one.reference).nnz == 0
    assert len(part.database["kept"]) != len(grown["kept"])


def test_views_taken_and_joined_keep_ragged_and_offset_arrays_in_step():
    seq = {
        "ids": np.array(["a", "b", "c"], dtype=object),
        "poses": np.arange(9.0).reshape(3, 3),
        "camera": {"c1": {"descriptors": {"data": np.arange(6.0).reshape(6, 1), "offsets": np.array([0, 1, 1, 6])}}},
        "laser": {
            "angles": np.zeros(3),
            "features": {"hu": np.arange(4.0), "hu_offsets": np.array([0, 2, 3, 4]), "d2_edges": np.arange(3.0)},
        },
    }
    part = _take_views(seq, np.array([0, 2]))
    assert list(part["ids"]) == ["a", "c"]
    np.testing.assert_array_equal(part["camera"]["c1"]["descriptors"]["offsets"], [0, 1, 6])
    np.testing.assert_array_equal(part["laser"]["features"]["hu"], [0.0, 1.0, 3.0])
    np.testing.assert_array_equal(part["laser"]["features"]["hu_offsets"], [0, 2, 3])
    both = _concat(seq, part)
    assert list(both["ids"]) == ["a", "b", "c", "a", "c"]
    np.testing.assert_array_equal(both["laser"]["features"]["hu_offsets"], [0, 2, 3, 4, 6, 7])
    np.testing.assert_array_equal(both["camera"]["c1"]["descriptors"]["offsets"], [0, 1, 1, 6, 7, 12])
    np.testing.assert_array_equal(both["laser"]["features"]["d2_edges"], [0.0, 1.0, 2.0])


# --------------------------------------------------------------------------- build, info, --map


def test_a_map_holds_the_reference_alone(small):
    manifest = json.loads((small / "map" / "map.json").read_text())
    gen = small / "map" / manifest["generation"]
    assert manifest["places"] == SMALL and manifest["history"][0]["action"] == "build"
    with h5py.File(gen / "features.h5", "r") as f:
        assert "reference" in f and "working" not in f
        assert len(f["reference/ids"]) == SMALL
    with h5py.File(gen / "binary.h5", "r") as h:
        assert "working" not in h["blocks/laser/hu"]
        assert "reference_indptr" in h["databases/laser/hu"]  # what extend needs to prune again
    with h5py.File(gen / "fim.h5", "r") as f:
        assert int(f["working/shape"][1]) == 0 and len(f["feature_column"]) == int(f["fim/shape"][0])


def test_a_run_against_a_map_links_the_reference_and_matches_as_the_combined_run(small):
    np.testing.assert_allclose(lp(small / "night"), lp(small / "combined"), rtol=0, atol=1e-9)
    assert metrics(small / "night")["recall_at_1"] == metrics(small / "combined")["recall_at_1"]
    assert not (small / "night" / "model.h5").exists()
    with h5py.File(small / "night" / "features.h5", "r") as f:
        link = f.get("reference", getlink=True)
        assert isinstance(link, h5py.ExternalLink) and Path(link.filename).parent.parent == (small / "map").resolve()
        assert len(f["working/ids"]) == SMALL and len(f["reference/ids"]) == SMALL
        inputs = json.loads(f.attrs["inputs_json"])
    # Only the working folder was read (and hashed): the reference side is the map's.
    assert any("working" in k for k in inputs) and not any("floor/reference" in k for k in inputs)
    assert "map:features.h5" in inputs


def test_map_info_lists_places_sensors_blocks_size_and_history(small):
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        ok("map", "info", small / "map")
    text = out.getvalue()
    assert f"places:      {SMALL}" in text
    assert "sensors:     laser" in text and "laser/hu" in text and "MB" in text
    assert "build  gen-0001" in text and "reference=" in text


def test_a_map_made_with_other_bit_definitions_is_refused_naming_the_key(small, tmp_path):
    args = sample_args(SMALL, LASER, "binarise.laser.hu.ratio=0.7")
    code, err = cli("run", *args, "--map", small / "map", "-o", tmp_path)
    assert code == 2
    assert err.strip().splitlines()[-1] == (
        f"Error: {small / 'map'}: the config's binarise.laser.hu.ratio is 0.7, the map was made with 1.0 "
        "(set binarise.laser.hu.ratio to the map's value, or build a new map with this config)"
    )
    args = sample_args(SMALL, LASER, "model.mean_prior_strength=2.0")
    code, err = cli("run", *args, "--map", small / "map", "-o", tmp_path)
    assert code == 2 and "model.mean_prior_strength" in err
    # Keys of speed only, and the match and evaluation, may differ.
    ok(
        "run",
        *sample_args(SMALL, LASER, "model.threads=1", "match.prior=uniform"),
        "--map",
        small / "map",
        "-o",
        tmp_path,
    )


def test_not_a_map_and_the_map_owned_stage_are_one_error_line(small, tmp_path):
    code, err = cli("run", *sample_args(SMALL, LASER), "--map", tmp_path, "-o", tmp_path / "run")
    assert code != 0 and err.strip() == (
        f"Error: {tmp_path}: not a map: no map.json (give a folder written by `bmmplace map build`)"
    )
    code, err = cli("train-em", *sample_args(SMALL, LASER), "--map", small / "map", "-o", tmp_path / "run")
    assert code == 2 and "train-em is not run against a map" in err and "Traceback" not in err
    code, err = cli("map", "build", *sample_args(SMALL, LASER), "-o", small / "map")
    assert code == 2 and "already a map" in err
    code, err = cli("map", "extend", small / "map", "--from", small / "combined")
    assert code == 2 and "not a run against a map" in err


@pytest.mark.slow  # a run, two extends and a run
def test_extend_adds_the_nights_views_and_keeps_a_history(small, tmp_path):
    import shutil

    grown = tmp_path / "map"
    shutil.copytree(small / "map", grown)
    night = tmp_path / "night"
    ok("run", *sample_args(SMALL, LASER), "--map", grown, "-o", night)
    # No view is surely new: --new-only at threshold 1 adds nothing and keeps the generation.
    ok("map", "extend", "-q", grown, "--from", night, "--new-only", "--set", "map.new_place_threshold=1.0")
    assert json.loads((grown / "map.json").read_text())["generation"] == "gen-0001"
    ok("map", "extend", "-q", grown, "--from", night)
    manifest = json.loads((grown / "map.json").read_text())
    assert manifest["generation"] == "gen-0002" and manifest["places"] == 2 * SMALL
    last = manifest["history"][-1]
    assert last["action"] == "extend" and last["added"] == SMALL and last["source"]["run"] == str(night.resolve())
    with h5py.File(grown / "gen-0002" / "binary.h5", "r") as h:
        ids = schema.read_strings(h, "reference_ids")
        n_old = len(h5py.File(grown / "gen-0001" / "binary.h5", "r")["databases/laser/hu/entries"])
        assert len(h["databases/laser/hu/entries"]) > n_old  # new entries for the new places
    assert len(set(ids)) == 2 * SMALL
    # The night's views are a segment of their own (its poses are in that night's frame).
    with h5py.File(grown / "gen-0002" / "features.h5", "r") as f:
        assert f["reference/segment"][()].tolist() == [0] * SMALL + [1] * SMALL
    # The same night twice is refused; the grown map matches the night's views to themselves.
    code, err = cli("map", "extend", grown, "--from", night)
    assert code == 2 and "already in the map" in err
    again = tmp_path / "again"
    ok("run", *sample_args(SMALL, LASER), "--map", grown, "-o", again)
    with h5py.File(again / "matches.h5", "r") as g:
        best = g["best_place"][()]
    assert np.mean(best >= SMALL) > 0.8  # the newest places are the same views
    # The run of the night before still reads: its generation is kept.
    with h5py.File(night / "fim.h5", "r") as f:
        assert f["fim"]["shape"][1] == SMALL


# --------------------------------------------------------------------------- the checks of the issue


@pytest.mark.slow  # two whole runs of the sample
def test_the_sample_against_a_map_equals_the_combined_run(tmp_path):
    ok("map", "build", *sample_args(None), "-o", tmp_path / "map")
    ok("run", *sample_args(None), "--map", tmp_path / "map", "-o", tmp_path / "night")
    ok("run", *sample_args(None), "-o", tmp_path / "combined")
    assert lp(tmp_path / "night").shape == (120, 120)
    np.testing.assert_allclose(lp(tmp_path / "night"), lp(tmp_path / "combined"), rtol=0, atol=1e-9)


def laser_args(log, *extra):
    out = ["-q", "-c", ROOT / "configs" / "laser-log.yaml", "--set", f"dataset.path={log}", "--set", NO_PEERS]
    for e in extra:
        out += ["--set", e]
    return out


@pytest.mark.slow  # whole runs of a real log
def test_a_real_laser_log_against_a_map_equals_the_combined_run(tmp_path):
    log = need(INTEL)
    ok("map", "build", *laser_args(log), "-o", tmp_path / "map")
    ok("run", *laser_args(log), "--map", tmp_path / "map", "-o", tmp_path / "night")
    ok("run", *laser_args(log), "-o", tmp_path / "combined")
    assert lp(tmp_path / "night").shape == (455, 455)
    np.testing.assert_allclose(lp(tmp_path / "night"), lp(tmp_path / "combined"), rtol=0, atol=1e-9)
    assert metrics(tmp_path / "night")["auc_pr"] == metrics(tmp_path / "combined")["auc_pr"]


@pytest.mark.slow  # five whole runs of a real log
def test_a_grown_map_scores_as_a_map_built_from_scratch(tmp_path):
    log = need(INTEL)
    third, two = "dataset.split=0.3333333333333333", "dataset.split=0.6666666666666666"
    ok("map", "build", *laser_args(log, third), "-o", tmp_path / "grown")
    ok(
        "run",
        *laser_args(log, third, "dataset.split_end=0.6666666666666666"),
        "--map",
        tmp_path / "grown",
        "-o",
        tmp_path / "mid",
    )
    ok("map", "extend", "-q", tmp_path / "grown", "--from", tmp_path / "mid")
    ok("map", "build", *laser_args(log, two), "-o", tmp_path / "scratch")
    for name in ("grown", "scratch"):
        ok("run", *laser_args(log, two), "--map", tmp_path / name, "-o", tmp_path / f"last-{name}")
    g, s = metrics(tmp_path / "last-grown"), metrics(tmp_path / "last-scratch")
    assert g["n_places"] == s["n_places"] == 607
    assert abs(g["recall_at_1"] - s["recall_at_1"]) <= 0.02
    assert abs(g["auc_pr"] - s["auc_pr"]) <= 0.02

    # Algorithm 1 continued gives the scratch map's databases and FIM rows; the laser/shape
    # vocabulary is the first build's, its words now coding the added scans too.
    def rows_per_block(path):
        with schema.open_artifact(path, "fim") as h:
            blocks = schema.read_strings(h, "feature_block")
        return {b: blocks.count(b) for b in set(blocks)}

    grown = rows_per_block(tmp_path / "grown" / "gen-0002" / "fim.h5")
    scratch = rows_per_block(tmp_path / "scratch" / "gen-0001" / "fim.h5")
    assert grown.pop("laser/shape") > 0 and scratch.pop("laser/shape") > 0
    assert grown == scratch
    key = "databases/laser/shape/centres"
    with (
        h5py.File(tmp_path / "grown" / "gen-0001" / "binary.h5") as a,
        h5py.File(tmp_path / "grown" / "gen-0002" / "binary.h5") as b,
    ):
        np.testing.assert_array_equal(a[key][()], b[key][()])


def _bmm():
    return [str(Path(sys.executable).parent / "bmmplace")]


@pytest.mark.slow  # three nights of runs, extends and a killed extend
def test_three_nights_with_a_killed_extend_in_between(tmp_path):
    log = need(INTEL)
    base = [str(a) for a in laser_args(log, "dataset.max_views=480")]
    map_dir = tmp_path / "map"
    ok("map", "build", *base, "--set", "dataset.split=0.25", "-o", map_dir)
    nights = [("0.25", "0.5"), ("0.5", "0.75"), ("0.75", None)]

    def night(i: int) -> Path:
        split, end = nights[i]
        extra = ["--set", f"dataset.split={split}"] + (["--set", f"dataset.split_end={end}"] if end else [])
        run = tmp_path / f"night-{i + 1}"
        ok("run", *base, *extra, "--map", map_dir, "-o", run)
        return run

    run1 = night(0)
    # Night 1's extend is killed once it has started writing the new generation.
    proc = subprocess.Popen([*_bmm(), "map", "extend", "-q", str(map_dir), "--from", str(run1)], stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (map_dir / "gen-0002" / "features.h5").exists():
        time.sleep(0.05)
    assert proc.poll() is None, "the extend ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert json.loads((map_dir / "map.json").read_text())["generation"] == "gen-0001"
    ok("map", "info", map_dir)  # still a valid map
    run2 = night(1)  # the next night runs against the map as it was
    assert metrics(run2)["n_places"] == 120
    ok("map", "extend", "-q", map_dir, "--from", run2)  # and grows it (the killed leftovers are dropped)
    run3 = night(2)
    assert metrics(run3)["n_places"] == 240 and metrics(run3)["n_queries"] == 120
    assert json.loads((map_dir / "map.json").read_text())["generation"] == "gen-0002"


@pytest.mark.slow  # whole runs on bags and folders
def test_bags_and_folders_work_as_map_and_as_nightly_log(tmp_path):
    spec = importlib.util.spec_from_file_location("sample_to_bag", ROOT / "scripts" / "sample_to_bag.py")
    s2b = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(s2b)
    n = 16
    bags = [s2b.write_bag(SAMPLE / r, tmp_path / f"{r}.bag", ros=1, views=n) for r in ("reference", "working")]
    bag = ["-q", "-c", ROOT / "configs" / "rosbag.yaml", "--set", NO_PEERS, "--set", "evaluate.radius_m=1.0"]
    ok("map", "build", *bag, "--set", f"dataset.reference={bags[0]}", "-o", tmp_path / "bagmap")
    # The nightly config names tonight's bag alone.
    night = ["--set", f"dataset.working={bags[1]}", "--set", "evaluate.peers=[sad]"]  # SAD reads both bags' frames
    ok("run", *bag, *night, "--map", tmp_path / "bagmap", "-o", tmp_path / "bagnight")
    assert "sad" in json.dumps(metrics(tmp_path / "bagnight").get("baselines", {}))
    ok(
        "run",
        *bag,
        "--set",
        f"dataset.reference={bags[0]}",
        "--set",
        f"dataset.working={bags[1]}",
        "-o",
        tmp_path / "bagcomb",
    )
    np.testing.assert_allclose(lp(tmp_path / "bagnight"), lp(tmp_path / "bagcomb"), rtol=0, atol=1e-9)
    # The sample as folders: a map of the folder, the bag's night matched against it.
    ok("map", "build", *sample_args(n, "evaluate.radius_m=1.0"), "-o", tmp_path / "foldermap")
    ok("run", *sample_args(n), "--map", tmp_path / "foldermap", "-o", tmp_path / "foldernight")
    np.testing.assert_allclose(lp(tmp_path / "foldernight"), lp(tmp_path / "bagnight"), rtol=0, atol=1e-9)
    ok("map", "extend", "-q", tmp_path / "bagmap", "--from", tmp_path / "bagnight")
    assert json.loads((tmp_path / "bagmap" / "map.json").read_text())["places"] == 2 * n


@pytest.mark.slow  # SIFT on real photos
def test_image_folders_work_as_map_and_as_nightly_log(tmp_path):
    campus = need(CAMPUS)
    args = ["-q", "-c", ROOT / "configs" / "image-folders.yaml", "--set", NO_PEERS]
    ok("map", "build", *args, "--set", f"dataset.reference={campus}", "-o", tmp_path / "map")
    ok("run", *args, "--set", f"dataset.working={campus / 'holdout'}", "--map", tmp_path / "map", "-o", tmp_path / "n")
    both = ["--set", f"dataset.reference={campus}", "--set", f"dataset.working={campus / 'holdout'}"]
    ok("run", *args, *both, "-o", tmp_path / "c")
    np.testing.assert_allclose(lp(tmp_path / "n"), lp(tmp_path / "c"), rtol=0, atol=1e-9)
    assert lp(tmp_path / "n").shape == (5, 20)
    ok("map", "extend", "-q", tmp_path / "map", "--from", tmp_path / "n")
    assert json.loads((tmp_path / "map" / "map.json").read_text())["places"] == 25


def test_config_loads_the_map_section():
    cfg = config.load(None, ["map.keep_generations=3", "dataset.split_end=0.9"])
    assert cfg["map"]["keep_generations"] == 3 and cfg["dataset"]["split_end"] == 0.9
