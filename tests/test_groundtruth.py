"""Ground truth: poses within a radius (and heading), g2o loop edges, the query,matches CSV."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from bmmplace.errors import ConfigError, DataError
from bmmplace.evaluation.groundtruth import (
    build_truth,
    match_view_id,
    truth_from_csv,
    truth_from_edges,
    truth_from_poses,
)
from conftest import CAMPUS, SHARED

# --------------------------------------------------------------------------- poses


def test_radius_is_inclusive_at_the_boundary():
    places = np.array([[3.0, 0.0], [0.0, -3.0 - 1e-9], [0.0, 2.0], [10.0, 10.0]])
    truth = truth_from_poses([[0.0, 0.0]], places, 3.0)
    assert truth.dtype == bool and truth.shape == (1, 4)
    assert truth.tolist() == [[True, False, True, False]]


def test_radius_matches_brute_force_on_random_poses():
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 20, size=(300, 3))
    p = rng.uniform(0, 20, size=(250, 3))
    truth = truth_from_poses(q, p, 2.5)
    d = np.hypot(q[:, None, 0] - p[None, :, 0], q[:, None, 1] - p[None, :, 1])
    np.testing.assert_array_equal(truth, d <= 2.5)
    assert 0 < truth.sum() < truth.size


def test_heading_difference_wraps_around_180_degrees():
    q = np.array([[0.0, 0.0, np.radians(179.0)]])
    p = np.array(
        [
            [0.5, 0.0, np.radians(-179.0)],  # 2 degrees away across the wrap
            [0.5, 0.0, np.radians(170.0)],  # 9 degrees away
            [0.5, 0.0, np.radians(0.0)],
        ]
    )  # 179 degrees away
    assert truth_from_poses(q, p, 3.0, heading_deg=5.0).tolist() == [[True, False, False]]
    assert truth_from_poses(q, p, 3.0, heading_deg=9.5).tolist() == [[True, True, False]]
    assert truth_from_poses(q, p, 3.0, heading_deg=180.0).tolist() == [[True, True, True]]
    assert truth_from_poses(q, p, 3.0).tolist() == [[True, True, True]]


def test_heading_in_degrees_and_inclusive_tolerance():
    q = np.array([[0.0, 0.0, 350.0]])
    p = np.array([[0.0, 0.0, 20.0], [0.0, 0.0, 21.0]])  # 30 and 31 degrees away
    assert truth_from_poses(q, p, 1.0, heading_deg=30.0, heading_unit="deg").tolist() == [[True, False]]


def test_heading_and_radius_both_required():
    q = np.array([[0.0, 0.0, 0.0]])
    p = np.array([[5.0, 0.0, 0.0], [1.0, 0.0, np.pi]])
    assert truth_from_poses(q, p, 3.0, heading_deg=10.0).tolist() == [[False, False]]


def test_heading_without_theta_is_a_data_error():
    with pytest.raises(DataError, match="no heading"):
        truth_from_poses([[0.0, 0.0]], [[9.0, 9.0]], 3.0, heading_deg=10.0)


@pytest.mark.parametrize("radius", [0.0, -1.0, "3", True, None])
def test_bad_radius_is_a_config_error(radius):
    with pytest.raises(ConfigError, match="radius_m"):
        truth_from_poses([[0.0, 0.0]], [[0.0, 0.0]], radius)


def test_bad_heading_tolerance_is_a_config_error():
    with pytest.raises(ConfigError, match="heading_deg"):
        truth_from_poses([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 3.0, heading_deg=-1.0)


def test_non_finite_pose_names_the_view():
    with pytest.raises(DataError, match="view 1 is not finite"):
        truth_from_poses([[0.0, 0.0], [np.nan, 1.0]], [[0.0, 0.0]], 3.0)


def test_wrong_pose_shape_is_a_data_error():
    with pytest.raises(DataError, match=r"\(n, 2\)"):
        truth_from_poses([1.0, 2.0], [[0.0, 0.0]], 3.0)


def test_empty_sides_give_empty_matrices():
    assert truth_from_poses(np.zeros((0, 3)), [[0.0, 0.0, 0.0]], 3.0).shape == (0, 1)
    assert truth_from_poses([[0.0, 0.0]], np.zeros((0, 2)), 3.0).shape == (1, 0)


def test_query_without_true_place_is_kept_as_new_place():
    truth = truth_from_poses([[0.0, 0.0], [100.0, 100.0]], [[1.0, 0.0]], 3.0)
    assert truth.shape == (2, 1) and truth.tolist() == [[True], [False]]


# --------------------------------------------------------------------------- loop edges


def test_edges_in_either_order_map_to_query_and_place():
    queries, places = ["10", "11", "12"], ["0", "1", "2", "3"]
    edges = [("1", "10"), ("11", "3"), ("10", "11"), ("0", "2"), ("99", "1"), ("12", "0")]
    truth = truth_from_edges(edges, queries, places)
    expected = np.zeros((3, 4), dtype=bool)
    expected[0, 1] = expected[1, 3] = expected[2, 0] = True
    np.testing.assert_array_equal(truth, expected)


def test_edges_as_integer_array_compare_as_strings():
    edges = np.array([[130, 285], [5, 6]])
    truth = truth_from_edges(edges, ["285", "286"], ["130", "131"])
    assert truth.tolist() == [[True, False], [False, False]]


def test_no_edges_give_all_new_places():
    assert not truth_from_edges([], ["a"], ["b"]).any()


def test_malformed_edges_are_a_data_error():
    with pytest.raises(DataError, match="pairs of view ids"):
        truth_from_edges(np.array([["a", "b", "c"]]), ["a"], ["b"])


def test_duplicate_view_ids_are_a_data_error():
    with pytest.raises(DataError, match="occurs twice"):
        truth_from_edges([("a", "b")], ["a", "a"], ["b"])


# --------------------------------------------------------------------------- CSV


def _write(tmp_path, text, name="gt.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_match_view_id_prefers_exact_then_longest_suffix():
    index = {"P1.png": 0, "b/P1.png": 1, "x.png": 2}
    assert match_view_id("P1.png", index) == 0
    assert match_view_id("a/b/P1.png", index) == 1
    assert match_view_id("c/P1.png", index) == 0
    assert match_view_id(r"holdout\x.png", index) == 2
    assert match_view_id("./x.png", index) == 2
    assert match_view_id("P1.png/extra", index) is None
    assert match_view_id("xx.png", index) is None  # components, not characters


@pytest.mark.skipif(not (CAMPUS / "ground_truth.csv").exists(), reason="shared datasets absent")
def test_campus_csv_with_ids_relative_to_their_folders():
    queries = sorted(p.name for p in (CAMPUS / "holdout").glob("*.png"))
    places = sorted(p.name for p in CAMPUS.glob("*.png"))
    truth = truth_from_csv(CAMPUS / "ground_truth.csv", queries, places)
    assert truth.shape == (5, 20)
    assert truth.sum(axis=1).tolist() == [2, 2, 2, 2, 2]
    got = {queries[q]: [places[p] for p in np.flatnonzero(truth[q])] for q in range(5)}
    assert got["P1070492.png"] == ["P1070491.png", "P1070493.png"]
    assert got["P1070513.png"] == ["P1070512.png", "P1070514.png"]
    # Exact ids relative to the parent folder match too.
    truth2 = truth_from_csv(CAMPUS / "ground_truth.csv", [f"holdout/{q}" for q in queries], places)
    np.testing.assert_array_equal(truth, truth2)


def test_csv_empty_matches_unlisted_queries_duplicates_and_bom(tmp_path):
    path = tmp_path / "gt.csv"
    path.write_bytes("\ufeffquery,matches\nq1.png,p1.png; p2.png;\nq2.png,\n\nq1.png,p3.png\n".encode("utf-8"))
    truth = truth_from_csv(path, ["q1.png", "q2.png", "q3.png"], ["p1.png", "p2.png", "p3.png"])
    assert truth.tolist() == [[True, True, True], [False, False, False], [False, False, False]]


def test_csv_extra_columns_in_any_order(tmp_path):
    path = _write(tmp_path, "note,matches,Query\nhi,p2,q1\n")
    assert truth_from_csv(path, ["q1"], ["p1", "p2"]).tolist() == [[False, True]]


@pytest.mark.parametrize(
    "text, message, line",
    [
        ("", "is empty", None),
        ("q1.png,p1.png\n", "no header query,matches", 1),
        ("query,match\nq1.png,p1.png\n", "no header query,matches", 1),
        ("query,matches\nq1.png,p1.png,p2.png\n", "row has 3 fields", 2),
        ("query,matches\n,p1.png\n", "empty query field", 2),
        ("query,matches\nq1.png,p1.png\nq9.png,p1.png\n", "'q9.png' names no working view", 3),
        ("query,matches\nq1.png,p1.png;p9.png\n", "'p9.png' names no reference view", 2),
        ("query,matches\nq1.png,q1.png\n", "names a working view, not a reference view", 2),
        ("query,matches\np1.png,p1.png\n", "names a reference view, not a working view", 2),
        ('query,matches\n"q1.png,p1.png\n', "not a valid CSV", None),
    ],
)
def test_malformed_csv_is_a_data_error_with_file_and_line(tmp_path, text, message, line):
    path = _write(tmp_path, text)
    with pytest.raises(DataError, match=message) as err:
        truth_from_csv(path, ["q1.png"], ["p1.png"])
    assert err.value.path == str(path)
    if line is not None:
        assert err.value.line == line
        assert str(err.value).startswith(f"{path}:{line}: ")
    assert err.value.hint


def test_unknown_entry_hint_lists_known_ids(tmp_path):
    path = _write(tmp_path, "query,matches\nq1.png,nope.png\n")
    with pytest.raises(DataError, match=r"known: 'p1.png'"):
        truth_from_csv(path, ["q1.png"], ["p1.png"])


def test_unknown_entries_can_be_ignored(tmp_path):
    path = _write(tmp_path, "query,matches\nq9.png,p1.png\nq1.png,p1.png;p9.png\n")
    truth = truth_from_csv(path, ["q1.png"], ["p1.png"], on_unknown="ignore")
    assert truth.tolist() == [[True]]


def test_missing_csv_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="not found") as err:
        truth_from_csv(tmp_path / "none.csv", ["q"], ["p"])
    assert "dataset.ground_truth" in err.value.hint


def test_non_utf8_csv_is_a_data_error(tmp_path):
    path = tmp_path / "gt.csv"
    path.write_bytes(b"query,matches\nq\xff,p\n")
    with pytest.raises(DataError, match="not UTF-8"):
        truth_from_csv(path, ["q"], ["p"])


# --------------------------------------------------------------------------- build_truth

CFG = {"radius_m": 3.0, "heading_deg": None, "truth": "auto", "add_loops": False}


def test_auto_prefers_csv_then_poses_then_loops(tmp_path):
    csv_path = _write(tmp_path, "query,matches\nq,p1\n")
    kw = dict(
        query_ids=["q"],
        place_ids=["p0", "p1"],
        query_poses=[[0.0, 0.0]],
        place_poses=[[0.0, 0.0], [50.0, 0.0]],
        loop_edges=[("p1", "q")],
    )
    truth, source = build_truth(CFG, csv_path=csv_path, **kw)
    assert source == "csv" and truth.tolist() == [[False, True]]
    truth, source = build_truth(CFG, **kw)
    assert source == "poses" and truth.tolist() == [[True, False]]
    truth, source = build_truth(CFG, query_ids=["q"], place_ids=["p0", "p1"], loop_edges=[("p1", "q")])
    assert source == "loops" and truth.tolist() == [[False, True]]
    truth, source = build_truth({**CFG, "add_loops": True}, **kw)
    assert source == "poses+loops" and truth.tolist() == [[True, True]]
    truth, source = build_truth({**CFG, "truth": "loops"}, **kw)
    assert source == "loops" and truth.tolist() == [[False, True]]


def test_explicit_source_the_dataset_lacks_is_a_config_error():
    with pytest.raises(ConfigError, match="evaluate.truth is poses, but the dataset has no poses"):
        build_truth({**CFG, "truth": "poses"}, query_ids=["q"], place_ids=["p"], loop_edges=[])
    with pytest.raises(ConfigError, match="no ground-truth CSV"):
        build_truth({**CFG, "truth": "csv"}, query_ids=["q"], place_ids=["p"])
    with pytest.raises(ConfigError, match="no ground truth available"):
        build_truth(CFG, query_ids=["q"], place_ids=["p"])
    with pytest.raises(ConfigError, match="must be one of"):
        build_truth({**CFG, "truth": "gps"}, query_ids=["q"], place_ids=["p"])


def test_pose_count_mismatch_is_a_data_error():
    with pytest.raises(DataError, match="1 query poses for 2 working views"):
        build_truth(CFG, query_ids=["a", "b"], place_ids=["p"], query_poses=[[0.0, 0.0]], place_poses=[[0.0, 0.0]])


def test_build_truth_passes_radius_and_heading():
    kw = dict(query_ids=["q"], place_ids=["p"], query_poses=[[0.0, 0.0, 0.0]], place_poses=[[2.0, 0.0, np.pi / 2]])
    assert build_truth(CFG, **kw)[0].tolist() == [[True]]
    assert build_truth({**CFG, "radius_m": 1.5}, **kw)[0].tolist() == [[False]]
    assert build_truth({**CFG, "heading_deg": 45.0}, **kw)[0].tolist() == [[False]]


# --------------------------------------------------------------------------- real logs


def _flaser_poses(path: Path) -> np.ndarray:
    """x, y, theta of each FLASER line (the fields after the n ranges)."""
    poses = []
    with gzip.open(path, "rt") as fh:
        for line in fh:
            if line.startswith("FLASER"):
                f = line.split()
                n = int(f[1])
                poses.append([float(f[2 + n]), float(f[3 + n]), float(f[4 + n])])
    return np.array(poses)


@pytest.mark.parametrize("name, n_scans, n_with_place", [("intel", 910, 355), ("aces", 440, 75)])
def test_split_laser_logs_have_revisits_within_3m(name, n_scans, n_with_place):
    path = SHARED / "laser" / f"{name}-corrected.log.gz"
    if not path.exists():
        pytest.skip("shared datasets absent")
    poses = _flaser_poses(path)
    assert len(poses) == n_scans
    half = n_scans // 2
    truth = truth_from_poses(poses[half:], poses[:half], 3.0)
    d = np.hypot(poses[half:, None, 0] - poses[None, :half, 0], poses[half:, None, 1] - poses[None, :half, 1])
    np.testing.assert_array_equal(truth, d <= 3.0)
    assert int(truth.any(axis=1).sum()) == n_with_place


# --------------------------------------------------------------------------- the evaluate stage


def _features_h5(run, ref_poses, work_poses):
    from bmmplace import schema

    def fill(f):
        for role, poses in (("reference", ref_poses), ("working", work_poses)):
            g = f.create_group(role)
            schema.write_strings(g, "ids", [f"{role[0]}{i}" for i in range(len(poses))])
            g.create_dataset("poses", data=np.asarray(poses, dtype=np.float64))
            g.create_dataset("timestamps", data=np.arange(len(poses), dtype=np.float64))
        t = f.create_group("truth")
        t.create_dataset("loop_edges", data=np.zeros((0, 2), dtype=object), dtype=schema.STR, shape=(0, 2))
        schema.write_strings(f, "skipped", [])

    run.mkdir(exist_ok=True)
    schema.write_artifact(run / "features.h5", "features", schema.Provenance({}, {}), fill)


def test_a_nan_pose_is_an_error_naming_the_view_not_a_silent_loss_of_truth(tmp_path):
    from bmmplace import config
    from bmmplace.pipeline import Context
    from bmmplace.stages.evaluate import load_truth

    nan = float("nan")
    ctx = Context(cfg=config.defaults(), run_dir=tmp_path)
    ref = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]
    _features_h5(tmp_path, ref, [[0.5, 0.0, 0.0], [nan, nan, nan], [9.0, 0.0, 0.0]])
    with pytest.raises(DataError, match=r"working view 'w1' has no pose \(NaN\), and 0 more of 3"):
        load_truth(ctx, ["w0", "w1", "w2"], ["r0", "r1"])
    # Every pose known: pose truth.
    _features_h5(tmp_path, ref, [[0.5, 0.0, 0.0], [9.0, 0.0, 0.0]])
    truth, source = load_truth(ctx, ["w0", "w1"], ["r0", "r1"])
    assert source == "poses" and truth.tolist() == [[True, False], [False, True]]
    # No pose at all (an image folder): no pose truth, and no error.
    _features_h5(tmp_path, [[nan] * 3] * 2, [[nan] * 3] * 2)
    assert load_truth(ctx, ["w0", "w1"], ["r0", "r1"]) == (None, "none")
