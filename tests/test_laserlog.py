"""Laser log readers: FLASER, ROBOTLASER1 + g2o, gzip, malformed lines, real logs."""

from __future__ import annotations

import gzip
import math
import re

import numpy as np
import pytest

from bmmplace.errors import ConfigError, DataError
from bmmplace.io.laserlog import is_laser_log, read_laser_log
from conftest import SHARED

DATA = SHARED / "laser"


def flaser(ranges, pose=(1.0, 2.0, 0.5), ts=10.0):
    r = " ".join(f"{v}" for v in ranges)
    return f"FLASER {len(ranges)} {r} {pose[0]} {pose[1]} {pose[2]} 0 0 0 {ts} host {ts}"


def robotlaser(ranges, pose=(1.0, 2.0, 0.5), max_range=50.0, ts=10.0, n=None):
    n = len(ranges) if n is None else n
    r = " ".join(f"{v}" for v in ranges)
    p = f"{pose[0]} {pose[1]} {pose[2]}"
    return f"ROBOTLASER1 0 -1.570796 3.141593 0.017453 {max_range} 0.1 0 {n} {r} 0 {p} {p} 0 0 0 0 0 {ts} host {ts}"


def write(tmp_path, lines, name="log.txt", gz=False):
    p = tmp_path / name
    text = "\n".join(lines) + "\n"
    if gz:
        with gzip.open(p, "wt") as fh:
            fh.write(text)
    else:
        p.write_text(text)
    return p


def test_flaser_basic_fields_and_skipped_lines(tmp_path):
    p = write(
        tmp_path,
        [
            "# message formats defined: PARAM SYNC ODOM FLASER",
            "PARAM robot_frontlaser_offset 0.0 nohost 0",
            "ODOM 0 0 0 0 0 0 0.1 pippo 0.1",
            flaser([1.0, 2.0, 81.83, 0.0], pose=(3, 4, 0.1), ts=5.0),
            "NEFF 1 2 3",
            flaser([1.5, float("nan"), 2.5, 82.0], pose=(5, 6, 0.2), ts=4.0),
        ],
    )
    L = read_laser_log(p)
    assert L.ranges.shape == (2, 4) and L.ranges.dtype == np.float32
    assert L.line_numbers.tolist() == [4, 6]
    np.testing.assert_allclose(L.poses, [[3, 4, 0.1], [5, 6, 0.2]])
    np.testing.assert_allclose(L.timestamps, [5.0, 4.0])
    assert L.n_unordered_timestamps == 1  # counted, not fatal
    assert L.n_no_return == 2 and L.n_invalid == 2  # 81.83, 82.0 / 0.0, nan
    assert L.max_range.tolist() == [81.0, 81.0]
    assert L.angles[0] == pytest.approx(-math.pi / 2)
    assert L.loop_edges.shape == (0, 2) and L.skipped == []


def test_flaser_angles_for_180_and_181_beams(tmp_path):
    for n, last in ((180, 89.0), (181, 90.0)):
        L = read_laser_log(write(tmp_path, [flaser([1.0] * n)], name=f"l{n}"))
        assert np.degrees(L.angles[-1]) == pytest.approx(last)
        assert np.degrees(L.angles[0]) == pytest.approx(-90.0)


def test_flaser_max_range_argument(tmp_path):
    p = write(tmp_path, [flaser([1.0, 30.0, 50.0])])
    assert read_laser_log(p).n_no_return == 0
    assert read_laser_log(p, flaser_max_range=30.0).n_no_return == 2
    with pytest.raises(ConfigError, match="flaser_max_range"):
        read_laser_log(p, flaser_max_range=-1.0)


def test_g2o_vertices_loop_edges_and_gzip(tmp_path):
    p = write(
        tmp_path,
        [
            "VERTEX_SE2 10 7.0 8.0 1.0",
            robotlaser([1.0, 2.0, 50.0]),
            "VERTEX_SE2 11 9.0 9.5 1.5",
            robotlaser([1.0, 2.0, 3.0]),
            robotlaser([1.0, 2.0, 3.0], pose=(0.5, 0.25, 0.0)),  # no vertex: the line's own pose
            "VERTEX2 12 1.0 1.0 0.0",
            robotlaser([1.0, 2.0, 3.0]),
            "#SEQUENTIAL EDGES",
            "EDGE_SE2 10 11 1 0 0 500 0 0 500 0 5000",
            "#LOOP EDGES",
            "EDGE_SE2 10 12 0.1 0 0 500 0 0 500 0 5000",
            "EDGE2 11 12 0.1 0 0 500 0 0 500 0 5000",
        ],
        name="graph.dat",
        gz=True,
    )
    assert is_laser_log(p)
    L = read_laser_log(p)
    assert L.format == "ROBOTLASER1" and L.n_scans == 4
    np.testing.assert_allclose(L.poses, [[7, 8, 1], [9, 9.5, 1.5], [0.5, 0.25, 0], [1, 1, 0]])
    assert L.loop_edges.tolist() == [[0, 3], [1, 3]]  # sequential edges are skipped
    assert L.n_no_return == 1 and L.max_range[0] == 50.0
    assert L.angles[1] - L.angles[0] == pytest.approx(0.017453)


@pytest.mark.parametrize(
    "line, match",
    [
        ("FLASER", "without a beam count"),
        ("FLASER x 1 2", "not an integer"),
        ("FLASER 4 1.0 2.0", "announces 4 ranges but has 2"),
        ("FLASER 3 1.0 2.0 3.0 1 2", "needs at least 11"),
        ("FLASER 3 1.0 abc 3.0 1 2 3 0 0 0 1 h 1", "'abc' is not a number"),
        ("FLASER 2 1.0 2.0 1 2 3 0 0 0 1 h 1", "has 2 beams, the log's first scan has 3"),
        ("ROBOTLASER1 0 -1.57 3.14 0.0174 50 0.1 0 5 1 2", "announces 5 ranges"),
        ("VERTEX_SE2 3 1.0", "needs 5"),
    ],
)
def test_malformed_lines_fail_with_line_number_or_skip(tmp_path, line, match):
    good = flaser([1.0, 2.0, 3.0])
    p = write(tmp_path, [good, line, good])
    with pytest.raises(DataError, match=match) as err:
        read_laser_log(p)
    assert err.value.line == 2 and str(p) in str(err.value)
    assert f"{p}:2: " in str(err.value)
    L = read_laser_log(p, on_bad_input="skip")
    assert L.n_scans == 2 and len(L.skipped) == 1 and L.skipped[0][0] == 2
    assert re.search(match, L.skipped[0][1])


def test_loop_edge_to_unknown_vertex(tmp_path):
    p = write(tmp_path, ["VERTEX_SE2 0 0 0 0", robotlaser([1.0, 2.0]), "#LOOP EDGES", "EDGE_SE2 0 99 0 0 0"])
    with pytest.raises(DataError, match="vertex 99"):
        read_laser_log(p)
    L = read_laser_log(p, on_bad_input="skip")
    assert L.loop_edges.shape == (0, 2) and L.skipped[0][0] == 4


def test_skip_mode_counts_every_bad_line(tmp_path):
    good = flaser([1.0, 2.0, 3.0])
    p = write(tmp_path, [good, "FLASER 3 1", good, "FLASER 3 a b c 1 2 3 0 0 0", good, "FLASER 2 1 1 0 0 0 0 0 0"])
    L = read_laser_log(p, on_bad_input="skip")
    assert L.n_scans == 3 and [s[0] for s in L.skipped] == [2, 4, 6]


def test_no_scans_is_an_error(tmp_path):
    p = write(tmp_path, ["# nothing", "ODOM 0 0 0 0 0 0 0.1 pippo 0.1"])
    with pytest.raises(DataError, match="no laser scans"):
        read_laser_log(p)
    assert not is_laser_log(p)
    with pytest.raises(DataError, match="no such laser log"):
        read_laser_log(tmp_path / "missing.log")
    assert not is_laser_log(tmp_path / "missing.log")
    with pytest.raises(ConfigError, match="on_bad_input"):
        read_laser_log(p, on_bad_input="ignore")


def test_scan_without_any_return_is_kept_and_counted(tmp_path):
    p = write(tmp_path, [flaser([1.0, 2.0, 3.0]), flaser([81.83, 0.0, 90.0])])
    L = read_laser_log(p)
    assert L.n_scans == 2 and L.n_empty_scans == 1


def test_format_is_sniffed_from_content_not_name(tmp_path):
    p = write(tmp_path, [flaser([1.0, 2.0])], name="scans.g2o", gz=True)
    assert is_laser_log(p) and read_laser_log(p).format == "FLASER"
    q = tmp_path / "notes.log.gz"
    q.write_text("just text\n")
    assert not is_laser_log(q)
    assert not is_laser_log(tmp_path)


@pytest.mark.parametrize(
    "name, scans, edges",
    [
        ("intel-corrected.log.gz", 910, 0),
        ("aces-corrected.log.gz", 440, 0),
        ("killian.g2o.gz", 3873, 1115),
    ],
)
def test_real_logs(name, scans, edges):
    path = DATA / name
    if not path.exists():
        pytest.skip("shared datasets absent")
    assert is_laser_log(path)
    L = read_laser_log(path)
    assert L.n_scans == scans and L.ranges.shape == (scans, 180)
    assert L.loop_edges.shape == (edges, 2)
    assert L.skipped == [] and L.n_invalid == 0
    assert np.all(np.diff(L.line_numbers) > 0)
    if edges:
        assert L.loop_edges.max() < scans and L.max_range[0] == 50.0
        # VERTEX_SE2 poses replace the line's own: the first is the vertex 0 pose
        np.testing.assert_allclose(L.poses[0], [1.96, 37.867, -2.01239])
