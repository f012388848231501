"""Rendered reference views (features/render.py, stages.extract.with_rendered, the peers' side)."""

from __future__ import annotations

import numpy as np
import pytest

from bmmplace.evaluation import peers as P
from bmmplace.features import render as R
from bmmplace.io.datasets import LaserData, Sequence
from bmmplace.stages.extract import with_rendered

CFG = {"headings_deg": [180.0], "radius_m": 10.0, "join_m": 0.3, "join_share": 0.05}
ANGLES = -np.pi / 2 + np.pi / 180 * np.arange(180)  # a CARMEN 180-beam scan


def _box(x0, y0, x1, y1):
    """The four walls of an axis-aligned rectangle as segments."""
    c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
    return np.array([[a[0], a[1], b[0], b[1]] for a, b in zip(c, c[1:])], dtype=float)


def _scan_of(segments, pose, max_range=81.0):
    """A real scan of the walls, the same ray model the renderer uses (checked by hand below)."""
    return R.render_scan(segments, pose, ANGLES, max_range)


def test_render_scan_by_hand_in_a_room():
    walls = _box(-2.0, -3.0, 4.0, 3.0)  # the view at the origin, facing +x
    r = R.render_scan(walls, (0.0, 0.0, 0.0), ANGLES, 81.0)
    i = {round(np.degrees(a)): k for k, a in enumerate(ANGLES)}
    assert r[i[0]] == pytest.approx(4.0)  # straight ahead: the wall x = 4
    assert r[i[-90]] == pytest.approx(3.0)  # right: y = -3
    assert r[i[45]] == pytest.approx(3.0 * np.sqrt(2))  # the corner (3, 3) is nearer than x = 4
    assert r[i[30]] == pytest.approx(4.0 / np.cos(np.radians(30)))
    # Facing -x the same room: ahead is the wall x = -2.
    back = R.render_scan(walls, (0.0, 0.0, np.pi), ANGLES, 81.0)
    assert back[i[0]] == pytest.approx(2.0)
    assert back[i[-90]] == pytest.approx(3.0)  # turned round, the right is +y


def test_render_scan_keeps_the_nearest_wall_and_leaves_unseen_beams_invalid():
    far = np.array([[5.0, -10.0, 5.0, 10.0]])  # a wall x = 5
    near = np.array([[2.0, -0.5, 2.0, 0.5]])  # a pillar in front of it
    r = R.render_scan(np.vstack([far, near]), (0.0, 0.0, 0.0), ANGLES, 81.0)
    i0 = int(np.argmin(np.abs(ANGLES)))
    assert r[i0] == pytest.approx(2.0)
    assert r[i0 + 20] == pytest.approx(5.0 / np.cos(ANGLES[i0 + 20]))
    # Behind the view (bearings beyond +-64 deg miss x = 5 within 10 m of the axis): 0, unknown.
    assert (r[np.abs(ANGLES) > np.radians(64)] == 0).all()
    # The maximum range cuts: nothing within 4 m but the pillar.
    short = R.render_scan(np.vstack([far, near]), (0.0, 0.0, 0.0), ANGLES, 4.0)
    assert (short[r > 4.0] == 0).all() and short[i0] == pytest.approx(2.0)


def test_wall_segments_join_returns_but_not_across_a_depth_jump():
    a = np.radians([0.0, 1.0, 2.0, 3.0])
    r = np.array([2.0, 2.0, 6.0, 6.0])  # a step of 4 m between beams 1 and 2
    seg = R.wall_segments(r, a, 81.0, (1.0, 0.0, 0.0), 0.3, 0.05)
    assert len(seg) == 2  # beams 0-1 and 2-3, not 1-2
    assert seg[0, :2] == pytest.approx([3.0, 0.0])  # in the world frame of the pose
    # A no-return or an invalid reading joins nothing.
    seg = R.wall_segments(np.array([2.0, 81.0, 2.0, 0.0]), a, 81.0, (0.0, 0.0, 0.0), 0.3, 0.05)
    assert len(seg) == 0


def _corridor_run(n=12):
    """A robot driving +x along a 3 m wide corridor closed at x = -1 and x = 20, scanning ahead."""
    walls = np.vstack(
        [[[-1.0, -1.5, 20.0, -1.5]], [[-1.0, 1.5, 20.0, 1.5]], [[-1.0, -1.5, -1.0, 1.5]], [[20.0, -1.5, 20.0, 1.5]]]
    )
    poses = np.column_stack([np.linspace(0.0, 11.0, n), np.zeros(n), np.zeros(n)])
    ranges = np.array([_scan_of(walls, p) for p in poses], dtype=np.float32)
    return walls, poses, ranges


def test_render_reference_shows_what_lay_behind_the_scans():
    walls, poses, ranges = _corridor_run()
    mr = np.full(len(poses), 81.0, np.float32)
    r, m, p, src = R.render_reference(ranges, ANGLES, mr, poses, CFG)
    assert src.tolist() == list(range(len(poses)))
    assert p[:, 2] == pytest.approx(np.full(len(poses), np.pi))  # heading + 180 deg, wrapped
    assert m.tolist() == mr.tolist()
    i0 = int(np.argmin(np.abs(ANGLES)))
    k = 8  # at x = 8 facing back: the side walls the earlier scans saw, 1.5 m either side
    assert r[k, 0] == pytest.approx(1.5, abs=1e-6) and r[k, -1] == pytest.approx(1.5, abs=0.01)
    # Straight back, 9 m to the end wall x = -1: no scan within 10 m saw it (they all faced
    # +x), so the beam is unknown (0), not free space.
    assert r[k, i0] == 0
    # Whatever a rendered beam shows lies on a real wall: the real scan from that pose agrees.
    truth = _scan_of(walls, p[k])
    seen = r[k] > 0
    assert seen.mean() > 0.8
    assert r[k][seen] == pytest.approx(truth[seen], abs=1e-6)


def test_render_reference_draws_only_on_scans_within_the_radius_and_segment():
    walls, poses, ranges = _corridor_run()
    mr = np.full(len(poses), 81.0, np.float32)
    few = R.render_reference(ranges, ANGLES, mr, poses, {**CFG, "radius_m": 0.5})[0]
    # Alone, a forward scan shows nothing behind it.
    assert (few == 0).all()
    seg = np.arange(len(poses)) % 2  # alternate views from two nights: half the scans to draw on
    alone = R.render_reference(ranges, ANGLES, mr, poses, CFG, segment=np.zeros(len(poses)))[0]
    split = R.render_reference(ranges, ANGLES, mr, poses, CFG, segment=seg)[0]
    assert (split > 0).sum() <= (alone > 0).sum()
    poses2 = poses.copy()
    poses2[3] = np.nan  # an unknown pose: not rendered, and draws nothing
    r, _, _, src = R.render_reference(ranges, ANGLES, mr, poses2, CFG)
    assert 3 not in src.tolist() and len(src) == len(poses) - 1
    assert R.render_reference(ranges, ANGLES, mr, poses, {**CFG, "headings_deg": []})[3].size == 0


def _sequence():
    _, poses, ranges = _corridor_run(6)
    return Sequence(
        ids=[str(i) for i in range(6)],
        poses=poses,
        timestamps=np.arange(6.0),
        laser=LaserData(ranges=ranges, angles=ANGLES, max_range=np.full(6, 81.0, np.float32)),
    )


def test_with_rendered_puts_each_rendered_view_after_its_source():
    seq = _sequence()
    out, rf = with_rendered(seq, {**CFG, "headings_deg": [180.0, 90.0]})
    assert len(out) == 18
    assert out.ids[:4] == ["0", "0@180", "0@90", "1"]
    assert rf[:4].tolist() == [-1, 0, 0, -1] and rf[-3:].tolist() == [-1, 15, 15]
    assert out.timestamps[:4].tolist() == [0.0, 0.0, 0.0, 1.0]
    assert out.poses[1, 2] == pytest.approx(np.pi) and out.poses[2, 2] == pytest.approx(np.pi / 2)
    # The scanned views are kept as they were.
    scanned = rf < 0
    assert np.array_equal(out.laser.ranges[scanned], seq.laser.ranges)
    r, _, _, _ = R.render_reference(seq.laser.ranges, ANGLES, seq.laser.max_range, seq.poses, CFG)
    assert np.array_equal(out.laser.ranges[1], r[0])
    # Off, or with a camera (a rendered view would have no frame): the sequence as it was.
    same, none = with_rendered(seq, {**CFG, "headings_deg": []})
    assert same is seq and none is None
    cam = Sequence(ids=seq.ids, poses=seq.poses, timestamps=seq.timestamps, laser=seq.laser, cameras={"c": [None] * 6})
    same, none = with_rendered(cam, CFG)
    assert same is cam and none is None


def test_peers_score_the_scanned_views_and_rendered_places_take_their_sources_score():
    seq = _sequence()
    out, rf = with_rendered(seq, CFG)
    las = {"ranges": out.laser.ranges, "angles": ANGLES, "max_range": out.laser.max_range, "range_hist": None}
    ref = {"n": len(out), "cameras": {}, "laser": las, "rendered_from": rf}
    work = {"n": 6, "cameras": {}, "laser": {**las, "ranges": seq.laser.ranges, "max_range": seq.laser.max_range}}
    truth = np.zeros((6, len(out)), bool)
    truth[np.arange(6), np.flatnonzero(rf < 0)] = True
    got = P.compute_peers({"reference": ref, "working": work}, ["d2", "seqslam"], truth)
    plain = P.d2_scores(
        P.d2_histogram(seq.laser.ranges, ANGLES, seq.laser.max_range),
        P.d2_histogram(seq.laser.ranges, ANGLES, seq.laser.max_range),
    )
    s = got["d2"]["scores"]
    assert s.shape == (6, 12)
    assert np.array_equal(s[:, 0::2], plain) and np.array_equal(s[:, 1::2], plain)
    # SeqSLAM searches the scanned reference (one place per view), then hands out the columns.
    seq_s = P.seqslam_scores(-plain)
    assert np.array_equal(got["seqslam"]["scores"][:, 0::2], seq_s)
    assert np.array_equal(got["seqslam"]["scores"][:, 1::2], seq_s)


def test_a_run_with_rendered_views_through_the_command_line(tmp_path):
    from click.testing import CliRunner

    from bmmplace import schema
    from bmmplace.cli import cli

    # A corridor driven +x (the reference), then back -x (the working half).
    walls = np.vstack([_box(-1.0, -1.5, 20.0, 1.5), [[6.0, 1.5, 6.0, 0.9]], [[12.0, -1.5, 12.0, -0.7]]])
    xs = np.linspace(0.0, 15.0, 16)
    poses = [(x, 0.0, 0.0) for x in xs] + [(x, 0.0, np.pi) for x in xs[::-1]]
    lines = []
    for t, p in enumerate(poses):
        r = " ".join(f"{v:.3f}" if v > 0 else "81.830" for v in _scan_of(walls, p))
        lines.append(f"FLASER 180 {r} {p[0]:.3f} {p[1]:.3f} {p[2]:.6f} {p[0]:.3f} {p[1]:.3f} {p[2]:.6f} {t}.0 h {t}.0")
    log = tmp_path / "corridor.log"
    log.write_text("\n".join(lines) + "\n")
    run = tmp_path / "run"
    args = ["run", "-q", "-c", "configs/laser-log.yaml", "--set", f"dataset.path={log}", "-o", str(run)]
    res = CliRunner().invoke(cli, [*args, "--set", "extract.laser.render.headings_deg=[180.0]"])
    assert res.exit_code == 0, res.output
    with schema.open_artifact(run / "features.h5", "features") as f:
        ids = f["reference/ids"].asstr()[()].tolist()
        assert ids[:4] == ["0", "0@180", "1", "1@180"] and len(ids) == 32
        assert f["reference/rendered_from"][()].tolist() == [x for k in range(16) for x in (-1, 2 * k)]
        assert f["working/ids"].shape == (16,)
    with schema.open_artifact(run / "fim.h5", "fim") as f:
        assert f["place_sequence"][()].tolist() == [k for k in range(16) for _ in range(2)]
    with schema.open_artifact(run / "matches.h5", "matches") as f:
        logp = f["log_posterior"][()]
        assert logp.shape == (16, 32) and f.attrs["prior_used"] == "sequence"
        np.testing.assert_allclose(np.exp(logp).sum(axis=1), 1.0, rtol=1e-9)
    # The peers scored the scanned views alone: a rendered place ties its source, which ranks first.
    cached = P.read_peers(run)
    assert cached is not None and len(cached["names"]) >= 2
    assert (np.asarray(cached["best_place"]) % 2 == 0).all()
