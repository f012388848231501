"""Laser features (Section III): geometry with known answers on synthetic scans."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from bmmplace import config
from bmmplace.errors import ConfigError, DataError
from bmmplace.features.laser import extract_laser_features, hu_invariants, hu_vectors, laser_bits
from conftest import SHARED

ANGLES = -math.pi / 2 + math.pi / 180 * np.arange(180)  # 1 deg, -90..+89, as the real logs
DATA = SHARED / "laser"


@pytest.fixture
def cfg():
    d = config.defaults()
    return copy.deepcopy(d["extract"]["laser"]), copy.deepcopy(d["binarise"]["laser"])


def cast(walls, angles=ANGLES, max_range=30.0):
    """Ranges from the origin to axis-aligned walls ('x', c) / ('y', c); max_range where nothing."""
    c, s = np.cos(angles), np.sin(angles)
    r = np.full(len(angles), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, v in walls:
            t = v / (c if axis == "x" else s)
            r = np.where((t > 1e-9) & (t < r), t, r)
    return np.minimum(r, max_range)


def room(max_range=30.0):
    # visible part: x in [0, 10], y in [-1.5, 1.5]
    return cast([("x", 10.0), ("x", -2.0), ("y", 1.5), ("y", -1.5)], max_range=max_range)


def feats(ranges, ext, max_range=30.0):
    R = np.atleast_2d(np.asarray(ranges, np.float32))
    return extract_laser_features(R, ANGLES, np.full(len(R), max_range, np.float32), ext)


def scan_lines(F, i=0):
    o = F["line_offsets"]
    return np.sort(F["line_distance"][o[i] : o[i + 1]]), F["line_length"][o[i] : o[i + 1]]


def test_room_boundary_area_and_principal_dimensions(cfg):
    F = feats(room(), cfg[0])
    area, max_dim, min_dim = F["boundary"][0]
    assert area == pytest.approx(30.0, abs=0.3)  # 10 x 3 minus the chords cut at corners
    assert max_dim == pytest.approx(10.0, abs=0.1)
    assert min_dim == pytest.approx(3.0, abs=0.1)


def test_room_lines_count_and_distances(cfg):
    F = feats(room(), cfg[0])
    dist, length = scan_lines(F)
    assert len(dist) == 3
    np.testing.assert_allclose(dist, [1.5, 1.5, 10.0], atol=0.02)
    assert np.all(length >= 2.0)
    bits, names = laser_bits(F, cfg[1])["laser/lines"]
    assert names[0] == ">=1 lines at 4+ m" and len(names) == 9
    # 1 line at 4+ m, none at 2-4 m, 2 under 2 m (Table I)
    assert bits[0].tolist() == [True, False, False, False, False, False, True, True, False]


def test_room_lines_survive_sensor_noise(cfg):
    rng = np.random.default_rng(0)
    r = room() + rng.normal(0, 0.01, 180)
    dist, _ = scan_lines(feats(r, cfg[0]))
    assert len(dist) == 3
    np.testing.assert_allclose(dist, [1.5, 1.5, 10.0], atol=0.05)


def test_boundary_bits_table_ii(cfg):
    F = feats(room(), cfg[0])
    bits, names = laser_bits(F, cfg[1])["laser/boundary"]
    assert names == [
        "area >= 2 m2",
        "area >= 4 m2",
        "area >= 8 m2",
        "MaxDim >= 4 m",
        "MaxDim >= 8 m",
        "MaxDim >= 16 m",
        "MaxDim/MinDim >= 1",
        "MaxDim/MinDim >= 4",
        "MaxDim/MinDim >= 8",
    ]
    # area 30, MaxDim 10, ratio 3.3
    assert bits[0].tolist() == [True, True, True, True, True, False, True, False, False]


def test_corridor_with_open_ends(cfg):
    r = cast([("y", 1.0), ("y", -1.0)], max_range=30.0)  # walls to the horizon: no-returns ahead
    F = feats(r, cfg[0], max_range=30.0)
    dist, length = scan_lines(F)
    assert len(dist) == 2
    np.testing.assert_allclose(dist, [1.0, 1.0], atol=0.02)
    # beyond x ~ 7.5 m consecutive wall points lie more than segment_max_gap (1 m) apart
    assert np.all((length > 6.5) & (length < 7.6))
    area, max_dim, min_dim = F["boundary"][0]
    assert max_dim == pytest.approx(20.0, abs=0.1)  # clipped at boundary_cap
    assert min_dim == pytest.approx(2.0, abs=0.05)
    bits, _ = laser_bits(F, cfg[1])["laser/boundary"]
    assert bits[0, 7] and bits[0, 8]  # MaxDim/MinDim >= 4 and >= 8


def test_no_return_gap_cap_versus_drop(cfg):
    ext = cfg[0]
    r = cast([("x", 4.0), ("y", 2.0), ("y", -2.0)], max_range=30.0)
    door = np.abs(np.tan(ANGLES) * 4.0) < 0.5  # an opening in the front wall
    r[door] = 30.0  # ... seen as no-return
    ext["boundary_no_return"] = "drop"
    area_drop = feats(r, ext)["boundary"][0, 0]
    ext["boundary_no_return"] = "cap"
    area_cap = feats(r, ext)["boundary"][0, 0]
    assert area_drop == pytest.approx(16.0, abs=0.2)  # the polygon closes along the wall
    assert area_cap > area_drop + 5  # the opening counts as free space
    # The schema owns the valid words: a bad one never reaches the feature code.
    with pytest.raises(ConfigError, match="extract.laser.boundary_no_return must be one of cap, drop"):
        config.load(None, ["extract.laser.boundary_no_return=sideways"])


def test_invalid_and_empty_scans_are_harmless(cfg):
    r = room()
    r[10:20] = np.nan
    r[30:35] = 0.0
    r[40:42] = -1.0
    empty = np.full(180, 30.0)  # all no-return
    F = feats(np.stack([r, empty, np.full(180, np.nan)]), cfg[0])
    assert np.all(np.isfinite(F["boundary"]))
    assert len(F["line_offsets"]) == 4 and F["line_offsets"][-1] == F["line_offsets"][1]
    assert F["range_hist"][1].sum() == 0 and F["range_hist"][2].sum() == 0
    assert F["boundary"][2].tolist() == [0.0, 0.0, 0.0]
    bits = laser_bits(F, cfg[1])
    assert bits["laser/boundary"][0][:, 6].all()  # row 6 is always true
    assert not bits["laser/ranges"][0][1:].any()


def test_hu_invariant_to_rotating_the_scan(cfg):
    r = room() + np.random.default_rng(1).normal(0, 0.01, 180)
    R = np.atleast_2d(r).astype(np.float32)
    F1 = extract_laser_features(R, ANGLES, [30.0], cfg[0])
    F2 = extract_laser_features(R, ANGLES + 0.7, [30.0], cfg[0])
    h1, h2 = hu_vectors(F1)[0], hu_vectors(F2)[0]
    assert h1.shape[0] >= 1 and h1.shape[1] == 7
    np.testing.assert_allclose(h1[:, :4], h2[:, :4], atol=1e-3)


def test_hu_invariants_rigid_motion_and_known_line():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(40, 2)) * [3.0, 1.0]
    w = rng.uniform(0.5, 1.5, 40)
    th = 1.1
    rot = pts @ np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]]).T + [5.0, -2.0]
    pid = np.zeros(40, np.int64)
    np.testing.assert_allclose(
        hu_invariants(pts[:, 0], pts[:, 1], w, pid), hu_invariants(rot[:, 0], rot[:, 1], w, pid), rtol=1e-6, atol=1e-6
    )
    # a uniform straight piece of length L: h1 = eta20 = (L^3/12) / L^2 = L/12
    x = np.linspace(0, 3.0, 301)
    wl = np.full(301, 0.01)
    wl[[0, -1]] = 0.005
    h = hu_invariants(x, 0 * x, wl, np.zeros(301, np.int64))
    assert h[0, 0] == pytest.approx(-math.log10(3.0 / 12), abs=1e-3)


def test_hu_pieces_split_at_range_jumps(cfg):
    r = np.full(180, 3.0)
    r[60:120] = 6.0  # a jump of 3 m each side
    F = feats(r, cfg[0])
    assert np.diff(F["hu_offsets"]).tolist() == [3]
    cfg[0]["hu_min_points"] = 61
    assert np.diff(feats(r, cfg[0])["hu_offsets"]).tolist() == [0]


def test_range_histogram_and_thermometer_bits(cfg):
    r = np.full(180, 30.0)
    r[:90] = 1.2  # half the beams at 1.2 m
    r[90:92] = 7.7  # 2 of 92 returns at 7.7 m
    F = feats(r, cfg[0])
    h = F["range_hist"][0]
    assert h[2] == pytest.approx(90 / 92) and h[15] == pytest.approx(2 / 92) and h.sum() == pytest.approx(1)
    cfg[1]["ranges"].update(soft=False, shares=[0.01, 0.03, 0.06], scales=[1])
    bits, names = laser_bits(F, cfg[1])["laser/ranges"]
    assert bits.shape == (1, 120)
    assert bits[0, 6:9].tolist() == [True, True, True]  # bin 1.0-1.5 m
    assert bits[0, 45:48].tolist() == [True, False, False]  # bin 7.5-8.0 m: 2.2 %
    assert names[45] == "ranges 7.5-8 m >= 1 %"


def test_polar_bits_tolerate_small_rotation(cfg):
    r = room()
    F1 = feats(r, cfg[0])
    F2 = extract_laser_features(np.atleast_2d(np.roll(r, 3)).astype(np.float32), ANGLES, [30.0], cfg[0])
    cfg[1]["polar"].update(enabled=True, min_share=[0.2])
    b1, names = laser_bits(F1, cfg[1])["laser/polar"]
    b2, _ = laser_bits(F2, cfg[1])["laser/polar"]
    assert b1.shape == (1, 72) and len(names) == 72
    jac = (b1 & b2).sum() / (b1 | b2).sum()
    assert jac > 0.8
    cfg[1]["polar"]["dilate"] = 0
    raw = laser_bits(F1, cfg[1])["laser/polar"][0]
    assert raw.sum() < b1.sum()


def test_soft_range_histogram_splits_a_return_between_bin_centres(cfg):
    r = np.full(180, 30.0)
    r[:100] = 1.25  # centre of bin 2 (1.0-1.5 m)
    r[100:150] = 1.5  # edge of bins 2 and 3
    F = feats(r, cfg[0])
    soft, hard = F["range_hist_soft"][0], F["range_hist"][0]
    assert hard[3] == pytest.approx(50 / 150) and hard[2] == pytest.approx(100 / 150)
    assert soft[2] == pytest.approx(125 / 150) and soft[3] == pytest.approx(25 / 150)
    assert soft.sum() == pytest.approx(1.0)


def test_soft_range_bits_change_less_under_a_small_move(cfg):
    # a corridor seen from two poses 10 cm apart: walls cross bin edges
    rng = np.random.default_rng(4)
    flips = {True: 0, False: 0}
    for _ in range(20):
        w = rng.uniform(0.8, 3.0)
        a = cast([("y", w), ("y", -w - 0.4), ("x", rng.uniform(6, 15))])
        b = cast([("y", w + 0.1), ("y", -w - 0.3), ("x", rng.uniform(6, 15))])
        F = feats(np.stack([a, b]), cfg[0])
        for soft in (True, False):
            cfg[1]["ranges"]["soft"] = soft
            bits = laser_bits(F, cfg[1])["laser/ranges"][0]
            flips[soft] += int((bits[0] != bits[1]).sum())
    assert flips[True] < flips[False]


def test_coarse_range_scale_merges_bins(cfg):
    r = np.full(180, 30.0)
    r[:90] = 1.25
    r[90:180] = 1.75  # half in bin 2, half in bin 3
    F = feats(r, cfg[0])
    cfg[1]["ranges"].update(scales=[1, 4], shares=[0.05, 0.2, 0.3])
    bits, names = laser_bits(F, cfg[1])["laser/ranges"]
    assert bits.shape == (1, 40 * 3 + 10 * 3) and len(names) == bits.shape[1]
    fine, coarse = bits[0, :120].reshape(40, 3), bits[0, 120:].reshape(10, 3)
    assert fine[2].all() and fine[3].all() and fine.sum() == 6
    # 0-2 m (fine bins 0-3) holds every return; its thresholds are 4 x (5, 20, 30 %)
    assert coarse[0].tolist() == [True, True, False] and not coarse[1:].any()
    assert names[120] == "ranges 0-2 m >= 20 %"
    cfg[1]["ranges"]["scales"] = [0]
    with pytest.raises(ConfigError, match="scales"):
        laser_bits(F, cfg[1])


def test_threshold_ladders_are_thermometers(cfg):
    rng = np.random.default_rng(5)
    R = np.stack([room() + rng.normal(0, 0.05, 180) for _ in range(5)])
    F = feats(R, cfg[0])
    cfg[1]["ranges"]["shares"] = [0.005, 0.01, 0.02, 0.04]
    cfg[1]["ranges"]["scales"] = [1]
    cfg[1]["polar"].update(enabled=True, min_share=[0.05, 0.1, 0.2, 0.4])
    B = laser_bits(F, cfg[1])
    for block, k in (("laser/ranges", 4), ("laser/polar", 4)):
        bits, names = B[block]
        assert bits.shape[1] == len(names) and bits.shape[1] % k == 0
        t = bits.reshape(len(R), -1, k)
        # a higher share implies every lower one
        assert np.all(t[:, :, 1:] <= t[:, :, :-1]) and t[:, :, 0].any()
    assert B["laser/polar"][1][1].endswith(">= 10 %")
    with pytest.raises(ConfigError, match="binarise.laser.ranges.soft must be true or false"):
        config.load(None, ["binarise.laser.ranges.soft=sometimes"])


def test_features_without_soft_histogram_are_a_clean_error(cfg):
    F = feats(room(), cfg[0])
    del F["range_hist_soft"]  # as extracted by an older version
    with pytest.raises(DataError, match="range_hist_soft"):
        laser_bits(F, cfg[1])
    cfg[1]["ranges"]["soft"] = False
    assert laser_bits(F, cfg[1])["laser/ranges"][0].any()


def test_deterministic_and_chunk_independent(cfg):
    rng = np.random.default_rng(3)
    R = np.stack([room() + rng.normal(0, 0.02, 180) for _ in range(700)]).astype(np.float32)
    F = extract_laser_features(R, ANGLES, np.full(700, 30.0), cfg[0])
    G = extract_laser_features(R, ANGLES, np.full(700, 30.0), cfg[0])
    H = extract_laser_features(R[600:], ANGLES, np.full(100, 30.0), cfg[0])
    for k in F:
        np.testing.assert_array_equal(F[k], G[k])
    o = F["line_offsets"]
    np.testing.assert_array_equal(F["line_distance"][o[600] :], H["line_distance"])
    np.testing.assert_array_equal(F["boundary"][600:], H["boundary"])


def test_bad_binarise_config(cfg):
    F = feats(room(), cfg[0])
    cfg[1]["lines"]["distance_bounds"] = [4.0, 2.0]
    with pytest.raises(ConfigError, match="distance_bounds"):
        laser_bits(F, cfg[1])


@pytest.mark.skipif(not (DATA / "intel-corrected.log.gz").exists(), reason="shared datasets absent")
def test_real_log_features_shapes(cfg):
    from bmmplace.io.laserlog import read_laser_log

    L = read_laser_log(DATA / "intel-corrected.log.gz")
    F = extract_laser_features(L.ranges, L.angles, L.max_range, cfg[0])
    B = laser_bits(F, cfg[1])
    default = {"laser/lines", "laser/boundary", "laser/ranges", "laser/d2", "laser/pairs"}
    assert set(B) == default  # polar is off by default
    cfg[1]["polar"]["enabled"] = True
    B = laser_bits(F, cfg[1])
    assert set(B) == default | {"laser/polar"}
    assert all(b.shape[0] == 910 and b.dtype == bool and b.shape[1] == len(n) for b, n in B.values())
    assert len(hu_vectors(F)) == 910
    assert 0.5 < len(F["line_distance"]) / 910 < 5


def _eval_script():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / "eval_laser.py"
    spec = importlib.util.spec_from_file_location("eval_laser", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_identical_bits_give_uniform_posterior_and_chance_recall():
    import scipy.sparse as sp

    from bmmplace.stages.train_em import fit_model

    ev = _eval_script()
    d = config.defaults()
    X = sp.csr_matrix(np.tile([1, 0, 1, 1, 0], (30, 1)).astype(bool))  # every view the same
    model, cal, Z = fit_model(X, None, d)
    lp = cal.match(model, Z, X[:10], {**d["match"], "prior": "uniform"})["log_posterior"]
    assert np.ptp(lp, axis=1).max() == 0.0  # uniform posterior
    truth = np.zeros((10, 30), bool)
    truth[:, 0] = True  # place 0 is the true place
    fair, tied = ev.fair_recall_at_1(lp, truth)
    assert fair == pytest.approx(1 / 30) and tied == 1.0  # chance, not a lucky index 0


def test_range_hist_l1_baseline_ranks_the_same_histogram_first():
    ev = _eval_script()
    rng = np.random.default_rng(6)
    R = rng.random((20, 40))
    s = ev.range_hist_l1_scores(R, 3.0 * R[[4, 7]])  # normalised: scale is irrelevant
    assert s.argmax(axis=1).tolist() == [4, 7]
    assert s.max(axis=1) == pytest.approx([0.0, 0.0], abs=1e-12)


def test_polar_is_off_and_every_block_can_be_switched_off(cfg):
    # The schema's defaults (default.yaml: polar off) are the library's: no block is on by a
    # default of its own.
    F = feats(room(), cfg[0])
    assert set(laser_bits(F, cfg[1])) == {"laser/lines", "laser/boundary", "laser/ranges", "laser/d2", "laser/pairs"}
    for block in ("lines", "boundary", "ranges", "d2", "pairs"):
        off = config.section_defaults("binarise.laser", {block: {"enabled": False}})
        assert f"laser/{block}" not in laser_bits(F, off)
    on = config.section_defaults("binarise.laser", {"polar": {"enabled": True}})
    assert "laser/polar" in laser_bits(F, on)


def test_hu_and_the_camera_blocks_switch_off_from_the_config(cfg):
    from bmmplace.stages.binarise import compute_blocks

    seq = {"cameras": {}, "laser": {"features": feats(np.stack([room(), room()]), cfg[0])}}
    blocks = compute_blocks(seq, seq, config.load(None, []))
    every = {"laser/boundary", "laser/hu", "laser/lines", "laser/ranges", "laser/d2", "laser/pairs", "laser/shape"}
    assert set(blocks) == every
    off = config.load(
        None,
        [
            "binarise.laser.hu.enabled=false",
            "binarise.laser.lines.enabled=false",
            "binarise.laser.shape.enabled=false",
        ],
    )
    assert set(compute_blocks(seq, seq, off)) == {"laser/boundary", "laser/ranges", "laser/d2", "laser/pairs"}
    # Hu's first `invariants` (the schema's 4) are what the database matches on.
    db = compute_blocks(seq, seq, config.load(None, []))["laser/hu"]["database"]
    assert np.asarray(db["entries"]).shape[1] == config.Config().binarise.laser.hu.invariants == 4


def test_d2_histogram_of_three_points_by_hand(cfg):
    # Three returns (every one used: d2_step 1) at (1, 0), (0, 1), (-1, 0) — bearings 0, 90, 180
    # degrees at range 1: pair distances sqrt(2), sqrt(2), 2.  With 0.5 m bins soft-binned between
    # bin centres (0.25, 0.75, ...): sqrt(2) = 1.414 lies between centres 1.25 and 1.75 at 0.328
    # of the way -> 0.672 to bin 2, 0.328 to bin 3; 2.0 lies between 1.75 and 2.25 halfway -> 0.5
    # to bins 3 and 4.  Shares over 3 pairs.
    ext = dict(cfg[0], d2_step=1, d2_bins=40, d2_max_range=20.0)
    angles = np.array([0.0, np.pi / 2, np.pi])
    F = extract_laser_features(np.ones((1, 3), np.float32), angles, [30.0], ext)
    f = (np.sqrt(2) / 0.5 - 0.5) - 2
    want = np.zeros(40)
    want[2] += 2 * (1 - f)
    want[3] += 2 * f + 0.5
    want[4] += 0.5
    np.testing.assert_allclose(F["d2"][0], want / 3, atol=1e-6)
    np.testing.assert_allclose(F["d2_edges"], np.linspace(0, 20, 41))


def test_d2_pairs_off_either_end_of_the_bins_by_hand(cfg):
    # Bins of 5 m over [0, 20).  Returns at (1, 0), (cos 60°, sin 60°) and (-19, 0): pair
    # distances 1.0, 20.0 and 19.519.  1.0 lies below the first bin centre (2.5): 0.7 to bin 0,
    # the rest off the low end; 20.0 is halfway from centre 17.5 to 22.5: 0.5 to bin 3, the rest
    # off the high end; 19.519 gives bin 3 the share 1 - 0.4038.
    ext = dict(cfg[0], d2_step=1, d2_bins=4, d2_max_range=20.0)
    angles = np.array([0.0, np.pi / 3, np.pi])
    F = extract_laser_features(np.array([[1.0, 1.0, 19.0]], np.float32), angles, [30.0], ext)
    far = np.hypot(19.0 + 0.5, np.sin(np.pi / 3)) / 5 - 0.5 - 3
    want = np.array([0.7, 0.0, 0.0, 0.5 + (1 - far)]) / 3
    np.testing.assert_allclose(F["d2"][0], want, atol=1e-6)


def test_pair_angles_of_three_points_on_a_wall_by_hand(cfg):
    # Returns at (1, -0.1), (1, 0), (1, 0.1): a wall along y.  Only the middle one has a tangent
    # (the two others lack a neighbour on one side), along the wall.  Pairs (0, 1) and (1, 2),
    # 0.1 m long, lie along the wall: their middle ends fall in angle bin 0 (0-15 deg); pair
    # (0, 2) has no end with a tangent.  0.1 m lies below the first centre (0.125 m of 0.25 m
    # bins): 0.9 of each end to bin 0, the rest off the low end.  Shares over the 2 ends.
    ext = dict(cfg[0], d2_step=1, d2_bins=80, d2_max_range=20.0, pair_angle_bins=6)
    angles = np.arctan2([-0.1, 0.0, 0.1], 1.0)
    F = extract_laser_features(np.hypot(1.0, [[-0.1, 0.0, 0.1]]).astype(np.float32), angles, [30.0], ext)
    want = np.zeros((6, 80))
    want[0, 0] = 2 * 0.9
    assert F["pairs"].shape == (1, 6 * 80)
    np.testing.assert_allclose(F["pairs"][0].reshape(6, 80), want / 2, atol=1e-6)
    # A fourth return across the room at (-1, 0): the pair from the middle of the wall to it, 2 m
    # long, is perpendicular to the wall (angle bin 5, 75-90 deg); 2.0 m lies halfway between
    # centres 1.875 and 2.125: 0.5 to bins 7 and 8.  The far return and the last on the wall
    # (whose next return is 2 m away, past pair_tangent_gap) have no tangent: 3 ends in all.
    angles = np.array([*angles, np.pi])
    ranges = np.array([[*np.hypot(1.0, [-0.1, 0.0, 0.1]), 1.0]], np.float32)
    F = extract_laser_features(ranges, angles, [30.0], ext)
    want[5, 7] = want[5, 8] = 0.5
    np.testing.assert_allclose(F["pairs"][0].reshape(6, 80), want / 3, atol=1e-6)
    # A gap longer than pair_tangent_gap: the middle return's neighbours lie on other surfaces.
    F = extract_laser_features(ranges, angles, [30.0], dict(ext, pair_tangent_gap=0.05))
    assert not F["pairs"].any() and F["d2"].any()
    F0 = extract_laser_features(ranges, angles, [30.0], dict(ext, pair_angle_bins=0))
    assert F0["pairs"].shape == (1, 0)
    # No pair histogram extracted while the block is on: one error naming both settings, not a
    # block silently missing from the FIM; with the block off, the other blocks as ever.
    with pytest.raises(DataError, match="no pair histogram") as err:
        laser_bits(F0, cfg[1])
    assert "pair_angle_bins" in str(err.value.hint) and "pairs.enabled" in str(err.value.hint)
    off = {**cfg[1], "pairs": {**cfg[1]["pairs"], "enabled": False}}
    assert "laser/pairs" not in laser_bits(F0, off) and "laser/d2" in laser_bits(F0, off)


def test_pairs_are_invariant_to_heading_and_their_bits_measure_l1(cfg):
    r = room() + np.random.default_rng(5).normal(0, 0.01, 180)
    R = np.atleast_2d(r).astype(np.float32)
    F1 = extract_laser_features(R, ANGLES, [30.0], cfg[0])
    F2 = extract_laser_features(R, ANGLES - 2.3, [30.0], cfg[0])  # the robot turned
    np.testing.assert_allclose(F1["pairs"], F2["pairs"], atol=1e-6)
    assert F1["pairs"].sum() == pytest.approx(1.0, abs=0.02)  # a few distances fall off the bins
    # Most pairs of a rectangular room lie along a wall or across it (the first and the last
    # angle bins), few at 30-60 degrees.
    by_angle = F1["pairs"][0].reshape(cfg[0]["pair_angle_bins"], -1).sum(axis=1)
    assert by_angle[0] + by_angle[-1] > 2 * by_angle[2:4].sum()
    levels, top = cfg[1]["pairs"]["levels"], cfg[1]["pairs"]["top"]
    F3 = feats(cast([("x", 6.0), ("x", -3.0), ("y", 2.5), ("y", -1.0)]), cfg[0])
    b1, names = laser_bits(F1, cfg[1])["laser/pairs"]
    b3 = laser_bits(F3, cfg[1])["laser/pairs"][0]
    assert b1.shape == (1, len(names)) == (1, F1["pairs"].shape[1] * levels)
    assert names[0] == f"pairs 0-15 deg 0-0.25 m >= {100 * top / levels:g} %"
    step = top / levels
    q1 = np.minimum(np.floor(F1["pairs"][0] / step + 1e-12), levels)
    q3 = np.minimum(np.floor(F3["pairs"][0] / step + 1e-12), levels)
    assert int(np.sum(b1[0] != b3[0])) == int(np.abs(q1 - q3).sum()) > 0
    assert "laser/pairs" not in laser_bits(F1, {**cfg[1], "pairs": {**cfg[1]["pairs"], "enabled": False}})


def test_d2_is_invariant_to_heading_and_its_bits_measure_l1(cfg):
    r = room() + np.random.default_rng(4).normal(0, 0.01, 180)
    R = np.atleast_2d(r).astype(np.float32)
    F1 = extract_laser_features(R, ANGLES, [30.0], cfg[0])
    F2 = extract_laser_features(R, ANGLES + 1.1, [30.0], cfg[0])  # the robot turned
    np.testing.assert_allclose(F1["d2"], F2["d2"], atol=1e-6)
    assert F1["d2"].shape == (1, cfg[0]["d2_bins"]) and F1["d2"].sum() <= 1 + 1e-9
    # Uniform thermometer bits: Hamming distance = L1 distance of the histograms in steps.
    from bmmplace.features.laser import uniform_ladder

    levels, top = cfg[1]["d2"]["levels"], cfg[1]["d2"]["top"]
    assert uniform_ladder(4, 0.2) == pytest.approx([0.05, 0.1, 0.15, 0.2])
    F3 = feats(cast([("x", 6.0), ("x", -3.0), ("y", 2.5), ("y", -1.0)]), cfg[0])
    b1 = laser_bits(F1, cfg[1])["laser/d2"][0][0]
    b3 = laser_bits(F3, cfg[1])["laser/d2"][0][0]
    step = top / levels
    q1 = np.minimum(np.floor(F1["d2"][0] / step + 1e-12), levels)
    q3 = np.minimum(np.floor(F3["d2"][0] / step + 1e-12), levels)
    assert int(np.sum(b1 != b3)) == int(np.abs(q1 - q3).sum()) > 0
    assert laser_bits(F1, {**cfg[1], "d2": {**cfg[1]["d2"], "enabled": False}}).keys() >= {"laser/ranges"}
    assert "laser/d2" not in laser_bits(F1, {**cfg[1], "d2": {**cfg[1]["d2"], "enabled": False}})
