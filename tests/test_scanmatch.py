"""Geometric verification (features/scanmatch.py): ICP, submaps, free space, the re-scoring."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from bmmplace.features import scanmatch as SM


def _room(step=0.05):
    """Points on the walls of an L-shaped room (no symmetry, so one pose aligns it)."""
    corners = [(0, 0), (6, 0), (6, 3), (3, 3), (3, 5), (0, 5), (0, 0)]
    pts = []
    for (x0, y0), (x1, y1) in zip(corners, corners[1:]):
        n = int(np.hypot(x1 - x0, y1 - y0) / step)
        t = np.linspace(0, 1, n, endpoint=False)[:, None]
        pts.append(np.column_stack((x0 + t[:, 0] * (x1 - x0), y0 + t[:, 0] * (y1 - y0))))
    return np.vstack(pts)


def _moved(p, theta, t):
    c, s = np.cos(theta), np.sin(theta)
    return p @ np.array([[c, -s], [s, c]]).T + t


def test_scan_points_keep_valid_returns_in_the_sensor_frame():
    a = np.deg2rad([-90.0, 0.0, 45.0, 90.0])
    p = SM.scan_points([2.0, 1.0, 81.0, 0.0], a, 80.0)  # 81 m: no return; 0: none either
    np.testing.assert_allclose(p, [[0.0, -2.0], [1.0, 0.0]], atol=1e-12)


def test_relative_puts_a_point_in_another_pose_frame():
    # A point 1 m ahead of a robot at (1, 0) facing +y is at (1, 1) in the world; seen from
    # the origin facing +x it is at (1, 1), from (2, 1) facing -x at (1, 0).
    p = np.array([[1.0, 0.0]])
    np.testing.assert_allclose(SM.relative(p, (1, 0, np.pi / 2), (0, 0, 0)), [[1.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(SM.relative(p, (1, 0, np.pi / 2), (2, 1, np.pi)), [[1.0, 0.0]], atol=1e-12)


def test_thin_keeps_one_point_per_cell():
    p = np.array([[0.01, 0.01], [0.04, 0.02], [0.15, 0.0], [-0.01, 0.0]])
    np.testing.assert_allclose(SM.thin(p, 0.1), [[-0.05, 0.05], [0.05, 0.05], [0.15, 0.05]])


@pytest.mark.parametrize("theta", [0.3, np.pi - 0.2, -2.0])
def test_align_recovers_a_rotated_and_shifted_room(theta):
    dst = _room()
    src = _moved(dst, -theta, (0.4, -0.3))[::3]  # every third point, moved away
    score, aligned, _ = SM.align(src, cKDTree(dst), dst, iterations=30, inlier_m=0.05)
    assert score == 1.0
    # Aligned back onto the walls (point-to-point ICP creeps along them, so within 5 cm), and
    # far from them before.
    assert cKDTree(dst).query(aligned)[0].max() < 0.05
    assert cKDTree(dst).query(src)[0].mean() > 0.2


@pytest.mark.parametrize(("theta", "at"), [(0.3, (2.0, -1.5)), (np.pi - 0.2, (-2.4, 0.9)), (-2.0, (1.2, 2.2))])
def test_align_finds_a_view_metres_away_and_its_pose(theta, at):
    # The room seen from a robot standing at `at` with heading theta in dst's frame: its points
    # in that robot's frame.  The search returns that pose.
    dst = _room()
    c, s = np.cos(theta), np.sin(theta)
    src = (dst[::3] - at) @ np.array([[c, -s], [s, c]])
    score, aligned, pose = SM.align(src, cKDTree(dst), dst, iterations=30, inlier_m=0.05)
    assert score == 1.0
    np.testing.assert_allclose(pose[:2], at, atol=0.1)  # ICP creeps along walls a little
    assert abs(np.angle(np.exp(1j * (pose[2] - theta)))) < 0.02
    assert cKDTree(dst).query(aligned)[0].max() < 0.05


def test_search_grid_marks_cells_next_to_points():
    near, lo, shape, r, offsets, shifts, cell = SM.search_grid(np.array([[0.0, 0.0]]), 0.5, 1.0)
    grid = near.reshape(shape)
    assert r == 2 and grid.sum() == 5  # the point's cell and its four edge neighbours
    i, j = np.floor((np.zeros(2) - lo) / cell).astype(int)
    assert grid[i, j] and grid[i + 1, j] and grid[i, j - 1] and not grid[i + 1, j + 1]
    assert len(offsets) == len(shifts) == 25 and np.abs(shifts).max() == 1.0
    # The border is empty for 2r + 1 cells, so a point clipped into it misses at every shift.
    assert not grid[: 2 * r + 1].any() and not grid[:, -(2 * r + 1) :].any()
    assert grid[2 * r + 1].any()


def test_overlap_of_another_room_is_low():
    dst = _room()
    # A corridor 1 m wide and 6 m long: no two walls of the room are 1 m apart, so at most one of
    # its walls (half its points) and a little of the other fit, wherever it is put.
    x = np.linspace(0, 6, 120)
    other = np.vstack((np.column_stack((x, np.zeros(120))), np.column_stack((x, np.ones(120)))))
    assert SM.overlap(other, cKDTree(dst), dst, inlier_m=0.2) < 0.6
    assert SM.overlap(dst[::2], cKDTree(dst), dst, inlier_m=0.2) == 1.0


def test_submaps_place_neighbour_scans_by_pose():
    # Two scans of one point 2 m ahead; the second taken 1 m further on, so its point is the
    # first's point 3 m ahead: in view 0's frame the submap holds (2, 0) and (3, 0).
    angles = np.array([-0.1, 0.0, 0.1])
    ranges = np.array([[np.inf, 2.0, np.inf], [np.inf, 2.0, np.inf]])
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    sm = SM.Submaps(ranges, angles, [10.0, 10.0], poses, half=1, grid_m=0.01)
    pts, _ = sm.get(0)
    np.testing.assert_allclose(np.sort(pts[:, 0]), [2.005, 3.005], atol=1e-9)
    alone = SM.Submaps(ranges, angles, [10.0, 10.0], np.full((2, 3), np.nan), half=1, grid_m=0.01)
    assert len(alone.get(0)[0]) == 1  # without poses a submap is the scan alone


def test_submaps_keep_only_the_most_recently_used():
    angles = np.array([-0.1, 0.0, 0.1])
    ranges = np.array([[np.inf, 2.0, np.inf], [np.inf, 3.0, np.inf], [np.inf, 4.0, np.inf]])
    poses = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    sm = SM.Submaps(ranges, angles, np.full(3, 10.0), poses, half=0, grid_m=0.01, cache=2)
    first = sm.get(0)
    assert sm.get(0) is first  # kept
    sm.get(1)
    sm.get(0)  # 0 is now the most recent, so 2 pushes out 1
    sm.get(2)
    assert list(sm._cache) == [0, 2] and sm.get(0) is first
    g = sm.grid(1, 0.4, 2.8)
    assert len(sm._cache) == 2 and len(sm._grids) == 1
    for i in (0, 2):
        sm.grid(i, 0.4, 2.8)
    assert len(sm._grids) == 2 and (1, 0.4, 2.8) not in sm._grids
    again = sm.grid(1, 0.4, 2.8)  # rebuilt the same
    assert again is not g and all(np.array_equal(a, b) for a, b in zip(again, g) if isinstance(a, np.ndarray))
    np.testing.assert_allclose(sm.get(1)[0], [[3.005, 0.005]], atol=1e-9)
    import pickle

    copy = pickle.loads(pickle.dumps(sm))  # a worker's copy starts empty, with the same bound
    assert len(copy._cache) == 0 and copy._cache.size == 2 and copy.get(2)[0].shape == (1, 2)


def test_submaps_do_not_join_scans_across_segments():
    # Views 0-1 are one night, 2-3 another whose poses are in a frame of their own: view 1's
    # submap holds its own point and view 0's, never view 2's (which would land at (102, ...)).
    angles = np.array([-0.1, 0.0, 0.1])
    ranges = np.tile([np.inf, 2.0, np.inf], (4, 1))
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-100.0, 0.0, 0.0], [-99.0, 0.0, 0.0]])
    joined = SM.Submaps(ranges, angles, np.full(4, 10.0), poses, half=1, grid_m=0.01)
    assert len(joined.get(1)[0]) == 3
    split = SM.Submaps(ranges, angles, np.full(4, 10.0), poses, half=1, grid_m=0.01, segments=[0, 0, 1, 1])
    np.testing.assert_allclose(np.sort(split.get(1)[0][:, 0]), [1.005, 2.005], atol=1e-9)
    np.testing.assert_allclose(np.sort(split.get(2)[0][:, 0]), [2.005, 3.005], atol=1e-9)
    # Free space too: (-100, 0) in view 1's frame is 1 m ahead of view 2, short of its return,
    # and behind views 0 and 1: free only when view 2's beams are (wrongly) joined.
    far = np.array([[-100.0, 0.0]])
    assert joined.free_space(far, 1, 0.3).tolist() == [True]
    assert split.free_space(far, 1, 0.3).tolist() == [False]


def test_nearest_is_the_submap_view_where_the_alignment_stands():
    # Views along a corridor at x = 0, 1.5, 3 facing +x, and a fourth facing back (-x) at 4.5.
    angles = np.array([0.0])
    ranges = np.full((4, 1), 2.0)
    poses = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [3.0, 0.0, 0.0], [4.5, 0.0, np.pi]])
    sm = SM.Submaps(ranges, angles, np.full(4, 10.0), poses, half=1, grid_m=0.1)
    assert sm.nearest(1, (0.1, 0.0)) == 1
    assert sm.nearest(1, (1.4, 0.0)) == 2  # 1.4 m ahead of view 1: x = 2.9
    assert sm.nearest(1, (-1.0, 0.0)) == 0
    assert sm.nearest(3, (1.0, 0.0)) == 2  # 1 m ahead of the view facing back: x = 3.5
    assert sm.nearest(1, (5.0, 0.0)) == 2  # only the submap's own views
    alone = SM.Submaps(ranges, angles, np.full(4, 10.0), poses, half=0, grid_m=0.1)
    assert alone.nearest(1, (1.4, 0.0)) == 1


def test_free_space_is_short_of_a_reference_return():
    angles = np.deg2rad(np.arange(-90.0, 90.0, 1.0))
    ranges = np.full((1, len(angles)), 4.0)  # a circle of wall 4 m round the sensor
    ranges[0, 90] = np.inf  # straight ahead: no return, nothing known
    sm = SM.Submaps(ranges, angles, [10.0], np.zeros((1, 3)), half=0, grid_m=0.1)
    d = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4)])  # 45 degrees to the left
    pts = np.array([2.0 * d, 3.9 * d, 4.5 * d, [2.0, 0.0], [-1.0, 0.0]])
    # 2 m out: seen through (the wall is at 4); 3.9: within the margin; 4.5: behind the wall;
    # ahead: no return on that beam; behind the sensor: outside the field of view.
    np.testing.assert_array_equal(sm.free_space(pts, 0, 0.3), [True, False, False, False, False])


def test_rescore_by_hand():
    S = np.array([[0.0, -1.0, -2.0, -3.0]])  # std over the 4 places: sqrt(1.25)
    cand = np.array([[0, 1, 2]])
    ov = np.array([[0.2, 0.6, 0.4]])
    out = SM.rescore(S, cand, ov, 4.0)
    sd = np.sqrt(1.25)
    # gains 4 * sd * (ov - 0.2): 0, 1.6 sd, 0.8 sd; the place not verified keeps its score.
    np.testing.assert_allclose(out, [[0.0, -1.0 + 1.6 * sd, -2.0 + 0.8 * sd, -3.0]])
    assert np.argmax(out) == 1
    np.testing.assert_array_equal(SM.rescore(S, cand, ov, 0.0), S)


def test_rescore_hands_a_verified_score_to_where_the_alignment_stands():
    S = np.array([[0.0, -1.0, -2.0, -3.0, -np.inf]])
    cand = np.array([[0, 1, 2]])
    ov = np.array([[0.2, 0.6, 0.4]])
    sd = np.sqrt(1.25)  # the spread of the four places in play
    # Candidate 1 stands the view at place 3 (not a candidate), candidate 2 at place 4 (ruled out,
    # so it keeps it), candidate 0 at itself.
    out = SM.rescore(S, cand, ov, 4.0, places=np.array([[0, 3, 4]]))
    np.testing.assert_allclose(out, [[0.0, -1.0, -2.0 + 0.8 * sd, -1.0 + 1.6 * sd, -np.inf]])
    assert np.argmax(out) == 3
    # Two candidates on one place: the better verified score.
    out = SM.rescore(S, cand, ov, 4.0, places=np.array([[2, 2, 2]]))
    np.testing.assert_allclose(out, [[0.0, -1.0, -1.0 + 1.6 * sd, -3.0, -np.inf]])
    np.testing.assert_array_equal(SM.rescore(S, cand, ov, 4.0, places=cand), SM.rescore(S, cand, ov, 4.0))


def test_rescore_leaves_ruled_out_places_out_of_the_spread():
    # A pseudo-query's own neighbours are -inf: the spread is that of the three others (std sqrt(2/3)).
    S = np.array([[0.0, -1.0, -np.inf, -2.0]])
    out = SM.rescore(S, np.array([[0, 1]]), np.array([[0.1, 0.4]]), 2.0)
    sd = np.sqrt(2.0 / 3.0)
    np.testing.assert_allclose(out, [[0.0, -1.0 + 0.6 * sd, -np.inf, -2.0]])


def test_top_candidates_best_first():
    S = np.array([[0.1, 0.9, 0.5, 0.7], [3.0, 2.0, 1.0, 0.0]])
    np.testing.assert_array_equal(SM.top_candidates(S, 3), [[1, 3, 2], [0, 1, 2]])
    assert SM.top_candidates(S, 10).shape == (2, 4)


def test_verify_scores_lift_the_place_whose_geometry_matches():
    # Three reference rooms; the working scan is room 2, but eq. 4 ranks room 0 first.
    rng = np.random.default_rng(0)
    angles = np.deg2rad(np.arange(-90.0, 90.0, 1.0))

    def scan(width):
        # A corridor of the given width and a wall 5 m ahead, seen from its middle.
        r = np.minimum(5.0 / np.maximum(np.cos(angles), 1e-9), (width / 2) / np.maximum(np.abs(np.sin(angles)), 1e-9))
        return r + rng.normal(0, 0.005, len(r))

    ref = np.stack([scan(1.5), scan(3.0), scan(6.0)])
    work = np.stack([scan(6.0)])
    rs = SM.Submaps(ref, angles, np.full(3, 30.0), np.zeros((3, 3)), half=0, grid_m=0.05)
    ws = SM.Submaps(work, angles, [30.0], np.zeros((1, 3)), half=0, grid_m=0.05)
    S = np.array([[0.0, -0.5, -1.0]])
    out, kept = SM.verify_scores(S, rs, ws, candidates=3, weight=5.0, violation=1.0)
    assert kept["verify_candidates"].tolist() == [[0, 1, 2]]
    assert np.argmax(kept["verify_overlap"][0]) == 2
    assert np.argmax(out[0]) == 2


def _cast(pose, angles, corners=((0, 0), (6, 0), (6, 3), (3, 3), (3, 5), (0, 5), (0, 0))):
    """Ranges of a scanner at ``pose`` (x, y, θ) inside the L-shaped room of ``_room``."""
    x, y, th = pose
    out = np.full(len(angles), np.inf)
    for k, a in enumerate(angles):
        d = np.array([np.cos(th + a), np.sin(th + a)])
        for (x0, y0), (x1, y1) in zip(corners, corners[1:]):
            e = np.array([x1 - x0, y1 - y0], float)
            m = np.array([d, -e]).T
            if abs(np.linalg.det(m)) < 1e-12:
                continue
            t, u = np.linalg.solve(m, [x0 - x, y0 - y])
            if t > 1e-9 and 0 <= u <= 1:
                out[k] = min(out[k], t)
    return out


def test_verify_scores_relocate_to_the_view_where_the_scan_stands():
    # Three reference views 1.2 m apart along the room and a fourth of a round room elsewhere (a
    # night of its own); the working scan is taken at view 2 (a little off and turned), but eq. 4
    # offers views 0 and 3 only.  View 0's submap holds views 0-2.
    angles = np.deg2rad(np.arange(-180.0, 180.0, 1.0))
    poses = np.array([[1.0, 1.5, 0.0], [2.2, 1.5, 0.0], [3.4, 1.5, 0.0], [100.0, 100.0, 0.0]])
    ref = np.stack([_cast(p, angles) for p in poses[:3]] + [np.full(len(angles), 1.5)])
    work = _cast((3.45, 1.6, 0.3), angles)[None]
    rs = SM.Submaps(ref, angles, np.full(4, 30.0), poses, half=2, grid_m=0.05, segments=[0, 0, 0, 1])
    ws = SM.Submaps(work, angles, [30.0], np.zeros((1, 3)), half=0, grid_m=0.05)
    S = np.array([[0.0, -5.0, -6.0, -1.0]])
    out, kept = SM.verify_scores(S, rs, ws, candidates=2, weight=4.0, violation=1.0)
    assert kept["verify_candidates"].tolist() == [[0, 3]]
    assert kept["verify_overlap"][0, 0] > 0.9  # the search found the pose 2.4 m from view 0
    assert kept["verify_place"].tolist() == [[2, 3]]
    assert np.argmax(out[0]) == 2
    plain, _ = SM.verify_scores(S, rs, ws, candidates=2, weight=4.0, violation=1.0, relocate=False)
    assert np.argmax(plain[0]) == 0


@pytest.mark.parametrize(
    ("mode", "prior", "kind", "on"),
    [
        ("auto", "auto", "laser-log", True),
        ("auto", "uniform", "laser-log", True),
        ("true", "uniform", "laser-log", True),
        ("false", "sequence", "laser-log", False),
    ],
)
def test_verify_runs_unless_told(mode, prior, kind, on):
    from bmmplace.config import load
    from bmmplace.stages.match import verify_enabled

    cfg = load(None, [f"match.verify.enabled={mode}", f"match.prior={prior}", f"dataset.kind={kind}"])
    assert verify_enabled(cfg) is on


@pytest.mark.slow
def test_verify_scores_on_workers_equal_one_process(intel):
    """Pieces of the working views on two workers give the overlaps of one process, in order."""
    from bmmplace import parallel
    from bmmplace.io.laserlog import read_laser_log

    log = read_laser_log(intel)
    ranges, angles, poses, mr = log.ranges[:160], log.angles, log.poses[:160], log.max_range[:160]
    ref = SM.Submaps(ranges[:80], angles, mr[:80], poses[:80], half=2, grid_m=0.1)
    work = SM.Submaps(ranges[80:], angles, mr[80:], poses[80:], half=2, grid_m=0.1)
    S = np.random.default_rng(1).normal(size=(80, 80))
    one, kept_one = SM.verify_scores(S, ref, work, candidates=3, weight=1.5, violation=1.0)
    with parallel.Engine({"parallel": {"jobs": 2}}) as eng:
        two, kept_two = SM.verify_scores(S, ref, work, candidates=3, weight=1.5, violation=1.0, engine=eng)
    np.testing.assert_array_equal(kept_one["verify_overlap"], kept_two["verify_overlap"])
    np.testing.assert_array_equal(kept_one["verify_place"], kept_two["verify_place"])
    assert kept_one["verify_place"].dtype == np.int64
    # Each place is its candidate's or a view of that candidate's submap (within 2 of it).
    assert np.abs(kept_one["verify_place"] - kept_one["verify_candidates"]).max() <= 2
    np.testing.assert_array_equal(one, two)
    assert kept_one["verify_overlap"].max() > 0.3


@pytest.mark.slow
def test_single_view_verifies_where_the_reference_gains(intel, tmp_path):
    """A single-view run of the Intel slice under ``auto`` tests the verification on the reference's own
    pseudo-queries and, as the building's scans line up, verifies; with the reference scans
    shuffled among the views (the geometry no longer belongs to the places) it would not."""
    from click.testing import CliRunner

    from bmmplace import schema
    from bmmplace.cli import cli
    from bmmplace.config import load
    from bmmplace.pipeline import Context
    from bmmplace.stages import match
    from bmmplace.stages.build_fim import read_fim
    from bmmplace.stages.extract import read_sequence
    from bmmplace.stages.train_em import read_model

    sets = [f"dataset.path={intel}", "dataset.max_views=300", "match.prior=uniform", "match.verify.enabled=auto"]
    args = ["run", "-c", "configs/laser-log.yaml", "-o", str(tmp_path)]
    res = CliRunner().invoke(cli, args + [a for s in sets for a in ("--set", s)])
    assert res.exit_code == 0, res.output
    with schema.open_artifact(tmp_path / "matches.h5", "matches") as f:
        assert f.attrs["prior_used"] == "uniform"
        before, after, se = f["extra/verify_reference_gain"][()]
        assert 0 < before < after <= 1 and after - before > se > 0
        assert f["extra/verify_overlap"].shape == (150, 20)
        weights = f["extra/block_weights"][()]  # adapted on the working log, as the pseudo-queries'

    ctx = Context(load("configs/laser-log.yaml", sets), tmp_path, progress=False)
    with schema.open_artifact(ctx.path("build-fim"), "fim") as f:
        d = read_fim(f)
    with schema.open_artifact(ctx.path("train-em"), "model") as h:
        model, _, Z, _ = read_model(h)
    with schema.open_artifact(ctx.path("extract"), "features") as f:
        ref = read_sequence(f, "reference")
    order = np.arange(len(ref["ids"]))
    shuffled = ref["laser"]["ranges"][np.random.default_rng(1).permutation(len(order))]
    seq = dict(ref, laser=dict(ref["laser"], ranges=shuffled))
    submaps = match._laser_submaps(seq, order, half=5, grid_m=0.1)
    args = (ctx, model, weights, Z, d["fim"].T.tocsr(), d["place_poses"], submaps, seq, order, None)
    yes, (b, a, _) = match._reference_gain(*args)
    assert not yes and a <= b == pytest.approx(before)
