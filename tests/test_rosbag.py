"""ROS bags (dataset.kind rosbag, bmmplace convert), on bags written with rosbags' own writers."""

from __future__ import annotations

import csv
import importlib.util
import math
import shutil
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from bmmplace import config
from bmmplace.cli import main
from bmmplace.errors import ConfigError, DataError
from bmmplace.features.vision import EncodedFrame, extract_sift, read_gray
from bmmplace.io.datasets import list_input_files, load_dataset
from bmmplace.io.laserlog import read_laser_log
from bmmplace.io.rosbag import camera_names
from bmmplace.pipeline import Context, run_all

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data_samples" / "floor"
N = 20  # views of each traversal used (of the sample's 120)


def _load_script():
    spec = importlib.util.spec_from_file_location("sample_to_bag", ROOT / "scripts" / "sample_to_bag.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


s2b = _load_script()


def _bag_name(tmp: Path, role: str, ros: int, tag: str = "") -> Path:
    return tmp / (f"{role}{tag}.bag" if ros == 1 else f"{role}{tag}_ros2")


def _cfg(*sets, base="configs/rosbag.yaml"):
    return config.load(ROOT / base, list(sets))


def _bag_cfg(ref, work, *sets):
    return _cfg(f"dataset.reference={ref}", f"dataset.working={work}", *sets)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """The sample's first N views of both traversals as ROS1 and as ROS2 bags."""
    tmp = tmp_path_factory.mktemp("bags")
    out = {}
    for ros in (1, 2):
        out[ros] = tuple(
            s2b.write_bag(SAMPLE / role, _bag_name(tmp, role, ros), ros=ros, views=N)
            for role in ("reference", "working")
        )
    return out


def _run(cfg, run_dir: Path) -> tuple[np.ndarray, dict]:
    import json

    ctx = Context(cfg=cfg, run_dir=run_dir, progress=False)
    run_all(ctx)
    with h5py.File(run_dir / "matches.h5") as f:
        lp = f["log_posterior"][()]
    return lp, json.loads((run_dir / "metrics.json").read_text())


@pytest.fixture(scope="module")
def folder_run(tmp_path_factory):
    cfg = config.load(
        ROOT / "configs" / "sample.yaml",
        [
            f"dataset.max_views={N}",
            f"dataset.reference={SAMPLE / 'reference'}",
            f"dataset.working={SAMPLE / 'working'}",
        ],
    )
    return _run(cfg, tmp_path_factory.mktemp("folder-run"))


# --------------------------------------------------------------------------- bag = folder


@pytest.mark.slow  # a whole pipeline run
@pytest.mark.parametrize("ros", [1, 2])
def test_a_run_on_the_bags_equals_the_run_on_the_folders(bags, folder_run, tmp_path, ros):
    lp_folder, m_folder = folder_run
    ref, work = bags[ros]
    lp_bag, m_bag = _run(_bag_cfg(ref, work, "evaluate.radius_m=1.0"), tmp_path / "run")
    assert lp_bag.shape == lp_folder.shape == (N, N)
    np.testing.assert_allclose(lp_bag, lp_folder, rtol=0, atol=1e-9)
    for key in ("recall_at_1", "recall_at_5", "auc_pr", "n_queries", "n_places"):
        assert m_bag[key] == m_folder[key]
    with h5py.File(tmp_path / "run" / "features.h5") as f:
        assert f.attrs["dataset_kind"] == "rosbag"
        assert f.attrs["stat_n_unpaired_camera1"] == 0 and f.attrs["stat_n_unpaired_laser"] == 0
        files = [x.decode() for x in f["reference/camera/camera1/files"][()]]
    assert files[0] == f"{ref}:/camera1/image_raw/compressed@0.000000"


def test_the_bag_reads_as_the_folder_reads(bags):
    folder = load_dataset(
        config.load(
            ROOT / "configs" / "sample.yaml",
            [
                f"dataset.max_views={N}",
                f"dataset.reference={SAMPLE / 'reference'}",
                f"dataset.working={SAMPLE / 'working'}",
            ],
        )
    )
    bag = load_dataset(_bag_cfg(*bags[1]))
    for role in ("reference", "working"):
        f, b = getattr(folder, role), getattr(bag, role)
        assert b.ids == f.ids
        np.testing.assert_allclose(b.poses, f.poses, atol=1e-12)
        np.testing.assert_array_equal(b.timestamps, f.timestamps)
        np.testing.assert_array_equal(b.laser.ranges, f.laser.ranges)
        np.testing.assert_array_equal(b.laser.angles, f.laser.angles)
        np.testing.assert_array_equal(b.laser.max_range, f.laser.max_range)
        assert sorted(b.cameras) == sorted(f.cameras) == ["camera1", "camera2"]
        for cam in f.cameras:
            assert [q.data for q in b.cameras[cam]] == [p.read_bytes() for p in f.cameras[cam]]


def test_cache_key_hashes_the_bag_files(bags):
    files = list_input_files(_bag_cfg(*bags[1])["dataset"])
    assert files == list(bags[1])
    ref2, work2 = bags[2]
    files = list_input_files(_bag_cfg(ref2, work2)["dataset"])
    assert files == [
        ref2 / "metadata.yaml",
        ref2 / f"{ref2.name}.db3",
        work2 / "metadata.yaml",
        work2 / f"{work2.name}.db3",
    ]


def test_one_bag_split_in_time(bags):
    d = load_dataset(_cfg(f"dataset.path={bags[2][0]}", "dataset.split=0.25"))
    assert d.reference.ids == [str(i) for i in range(5)]
    assert d.working.ids == [str(i) for i in range(5, N)]
    assert d.working.timestamps[0] == 2.5


def test_a_ros2_mcap_bag_reads_as_the_sqlite3_one(bags, tmp_path):
    bag = s2b.write_bag(SAMPLE / "reference", tmp_path / "mcap", ros=2, views=N, storage="mcap")
    assert list_input_files(_cfg(f"dataset.path={bag}")["dataset"]) == [bag / "metadata.yaml", bag / "mcap.mcap"]
    a, b = load_dataset(_cfg(f"dataset.path={bag}")), load_dataset(_cfg(f"dataset.path={bags[2][0]}"))
    for role in ("reference", "working"):
        x, y = getattr(a, role), getattr(b, role)
        np.testing.assert_array_equal(x.poses, y.poses)
        np.testing.assert_array_equal(x.laser.ranges, y.laser.ranges)
        assert [f.data for f in x.cameras["camera2"]] == [f.data for f in y.cameras["camera2"]]


def test_tf_poses_equal_the_odometry_poses(tmp_path):
    for ros in (1, 2):
        bag = s2b.write_bag(
            SAMPLE / "reference", _bag_name(tmp_path, "ref", ros, "tf"), ros=ros, views=6, poses_as="tf"
        )
        d = load_dataset(_cfg(f"dataset.path={bag}", "dataset.rosbag.pose_topic=tf"))
        poses = np.concatenate([d.reference.poses, d.working.poses])
        times = np.concatenate([d.reference.timestamps, d.working.timestamps])
        with open(SAMPLE / "reference" / "poses.csv") as fh:
            rows = np.array([[float(v) for v in r[1:]] for r in list(csv.reader(fh))[1:7]])
        np.testing.assert_allclose(times, rows[:, 0], atol=1e-9)
        np.testing.assert_allclose(poses[:, :2], rows[:, 1:3], atol=1e-9)
        np.testing.assert_allclose(np.angle(np.exp(1j * (poses[:, 2] - rows[:, 3]))), 0, atol=1e-9)
    # Left null, the pose source is tf when the bag has no pose topic.
    d = load_dataset(_cfg(f"dataset.path={bag}"))
    assert len(d.reference) + len(d.working) == 6
    with pytest.raises(DataError, match="frame odom_combined is not in the bag's tf.*base_link, map, odom"):
        load_dataset(_cfg(f"dataset.path={bag}", "dataset.rosbag.tf_frames=[odom_combined, base_link]"))


@pytest.mark.parametrize("encoding", ["mono8", "mono16", "rgb8", "bgr8"])
def test_raw_images_reach_sift_as_png_of_the_same_pixels(tmp_path, encoding):
    bag = s2b.write_bag(SAMPLE / "reference", tmp_path / "raw.bag", ros=1, views=4, images=encoding)
    d = load_dataset(_cfg(f"dataset.path={bag}"))
    frames = d.reference.cameras["camera1"] + d.working.cameras["camera1"]
    files = sorted((SAMPLE / "reference" / "camera1").iterdir())[:4]
    for frame, f in zip(frames, files):
        assert isinstance(frame, EncodedFrame) and frame.suffix == ".png"
        gray, _ = read_gray(frame)
        colour = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if encoding in ("mono8", "mono16"):
            # mono16 holds gray * 257; reading it as 8 bits keeps the high byte: gray again.
            np.testing.assert_array_equal(gray, cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))
        else:
            want = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY).astype(int)
            assert np.abs(gray.astype(int) - want).max() <= 1  # channel order kept: else errors of ~30
        res = extract_sift([frame], config.defaults()["extract"]["vision"])
        assert len(res.descriptors[0]) > 20
    # convert writes those PNG bytes, so a run on the converted folder sees the same frames.
    main_exit(["convert", str(bag), "-o", str(tmp_path / "out"), "-q"])
    written = sorted((tmp_path / "out" / "camera1").iterdir())
    assert [p.read_bytes() for p in written] == [f.data for f in frames]
    assert [p.name for p in written] == [f.name.replace(".jpg", ".png") for f in files]


def test_camera_blocks_are_named_after_their_topics():
    assert camera_names(["/camera1/image_raw/compressed", "/camera2/image_raw"]) == {
        "/camera1/image_raw/compressed": "camera1",
        "/camera2/image_raw": "camera2",
    }
    assert camera_names(["/front/image_raw", "/front/image_raw/compressed"]) == {
        "/front/image_raw": "front_image_raw",
        "/front/image_raw/compressed": "front_image_raw_compressed",
    }
    assert camera_names(["/robot/left/image_rect_color", "/laser/image"]) == {
        "/robot/left/image_rect_color": "robot_left",
        "/laser/image": "camera_laser",
    }


# --------------------------------------------------------------------------- views and pairing


def test_views_every_metre_or_second(bags):
    ref = bags[1][0]
    every_s = load_dataset(_bag_cfg(ref, ref, "dataset.rosbag.view_every_s=1.0"))
    np.testing.assert_array_equal(every_s.reference.timestamps, np.arange(0, 0.5 * N, 1.0))
    every_m = load_dataset(_bag_cfg(ref, ref, "dataset.rosbag.view_every_m=1.9"))
    steps = np.hypot(*np.diff(every_m.reference.poses[:, :2], axis=0).T)
    assert len(every_m.reference) == 7 and np.all((steps > 1.9) & (steps < 2.0))  # views 0.65 m apart
    assert every_m.reference.laser.ranges.shape == (7, 180)
    with pytest.raises(ConfigError, match="view_every_m and view_every_s are both set"):
        load_dataset(_bag_cfg(ref, ref, "dataset.rosbag.view_every_s=1.0", "dataset.rosbag.view_every_m=1.0"))


# Small bags of chosen messages, for pairing, scan values and bad input.


def _typestore(ros):
    return s2b._typestore(ros)


def _header(T, ros, t, frame="base_link"):
    sec, ns = s2b._stamp_parts(t)
    kw = {"seq": 0} if ros == 1 else {}
    return T["std_msgs/msg/Header"](**kw, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns), frame_id=frame)


def _pose_stamped(T, ros, t, x):
    return T["geometry_msgs/msg/PoseStamped"](
        header=_header(T, ros, t, "map"),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=0.0, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        ),
    )


def _scan(T, ros, t, ranges, range_min=0.0, range_max=30.0):
    n = len(ranges)
    return T["sensor_msgs/msg/LaserScan"](
        header=_header(T, ros, t, "laser"),
        angle_min=-math.pi / 2,
        angle_max=math.pi / 2 - math.pi / n,
        angle_increment=math.pi / n,
        time_increment=0.0,
        scan_time=0.0,
        range_min=range_min,
        range_max=range_max,
        ranges=np.asarray(ranges, np.float32),
        intensities=np.zeros(0, np.float32),
    )


def _jpeg(T, ros, t, i):
    data = (SAMPLE / "reference" / "camera1" / f"{0.5 * i:012.6f}.jpg").read_bytes()
    return T["sensor_msgs/msg/CompressedImage"](
        header=_header(T, ros, t, "cam"), format="jpeg", data=np.frombuffer(data, np.uint8)
    )


def _write(path: Path, ros: int, messages) -> Path:
    """``messages``: (topic, time s, message) in any order."""
    from rosbags.rosbag1 import Writer as W1
    from rosbags.rosbag2 import Writer as W2

    ts = _typestore(ros)
    ser = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr
    with W1(path) if ros == 1 else W2(path, version=9) as w:
        conns = {}
        for topic, t, msg in sorted(messages, key=lambda m: m[1]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=ts)
            w.write(conns[topic], int(round(t * 1e9)), ser(msg, msg.__msgtype__))
    return path


def _scan_180(value=2.0):
    return np.full(180, value, np.float32)


def test_sensors_farther_than_the_tolerance_are_counted_and_give_no_features(tmp_path):
    T = _typestore(2).types
    msgs = [("/pose", 1.0 * i, _pose_stamped(T, 2, 1.0 * i, 0.5 * i)) for i in range(6)]
    msgs += [
        (
            "/cam/image_raw/compressed",
            1.0 * i + (0.3 if i == 2 else 0.05),
            _jpeg(T, 2, 1.0 * i + (0.3 if i == 2 else 0.05), i),
        )
        for i in range(6)
    ]
    msgs += [("/scan", 1.0 * i - 0.02, _scan(T, 2, 1.0 * i - 0.02, _scan_180(1.0 + i))) for i in range(6) if i != 4]
    bag = _write(tmp_path / "gaps", 2, msgs)
    d = load_dataset(_cfg(f"dataset.path={bag}", "dataset.split=0.5"))
    assert d.stats["n_unpaired_cam"] == 1 and d.stats["n_unpaired_laser"] == 1
    frames = d.reference.cameras["cam"] + d.working.cameras["cam"]
    assert [f is None for f in frames] == [False, False, True, False, False, False]
    assert frames[3].name.endswith("/cam/image_raw/compressed@3.050000")
    scans = np.concatenate([d.reference.laser.ranges, d.working.laser.ranges])
    assert np.isnan(scans[4]).all() and np.all(scans[[0, 1, 2, 3, 5], 0] == [1, 2, 3, 4, 6])
    res = extract_sift(frames, config.defaults()["extract"]["vision"])
    assert len(res.descriptors[2]) == 0 and not res.ok[2] and res.skipped == []
    assert all(len(res.descriptors[i]) > 20 for i in (0, 1, 3, 4, 5))
    from bmmplace.features.laser import extract_laser_features, laser_bits

    cfg = config.defaults()
    feats = extract_laser_features(scans, d.reference.laser.angles, np.full(6, 30.0), cfg["extract"]["laser"])
    bits = laser_bits(feats, cfg["binarise"]["laser"])
    assert not bits["laser/ranges"][0][4].any() and bits["laser/ranges"][0][3].any()
    assert not bits["laser/lines"][0][4].any() and np.diff(feats["hu_offsets"])[4] == 0
    # A wider tolerance pairs them.
    d = load_dataset(_cfg(f"dataset.path={bag}", "dataset.sync_tolerance_s=0.5"))
    assert d.stats["n_unpaired_cam"] == 0


def test_an_image_in_an_unknown_encoding_fails_or_is_skipped(tmp_path):
    T = _typestore(1).types
    depth = np.zeros((4, 6), np.float32)
    img = T["sensor_msgs/msg/Image"](
        header=_header(T, 1, 1.0),
        height=4,
        width=6,
        encoding="32FC1",
        is_bigendian=0,
        step=24,
        data=np.frombuffer(depth.tobytes(), np.uint8),
    )
    msgs = [("/pose", t, _pose_stamped(T, 1, t, t)) for t in (0.0, 1.0)]
    gray = cv2.imread(str(SAMPLE / "reference" / "camera1" / "00000.000000.jpg"), cv2.IMREAD_GRAYSCALE)
    ok = T["sensor_msgs/msg/Image"](
        header=_header(T, 1, 0.0),
        height=240,
        width=320,
        encoding="mono8",
        is_bigendian=0,
        step=320,
        data=np.frombuffer(gray.tobytes(), np.uint8),
    )
    msgs += [("/cam/image_raw", 0.0, ok), ("/cam/image_raw", 1.0, img)]
    bag = _write(tmp_path / "depth.bag", 1, msgs)
    with pytest.raises(DataError, match=r"image /cam/image_raw@1.000000: unsupported image encoding '32FC1'"):
        load_dataset(_cfg(f"dataset.path={bag}"))
    d = load_dataset(_cfg(f"dataset.path={bag}", "dataset.on_bad_input=skip"))
    assert d.skipped == [
        f"{bag}: image /cam/image_raw@1.000000: unsupported image encoding '32FC1' "
        f"(supported: {', '.join(__import__('bmmplace.io.rosbag').io.rosbag._ENCODINGS)})"
    ]
    assert d.reference.cameras["cam"][0] is not None and d.working.cameras["cam"] == [None]
    assert d.stats["n_unpaired_cam"] == 1


def test_scan_readings_follow_rep_117_and_convert_keeps_them(tmp_path):
    T = _typestore(1).types
    r = _scan_180(3.0)
    r[:4] = [np.inf, np.nan, -np.inf, 0.05]  # no return, erroneous, too close, below range_min
    r[4] = 35.0  # beyond range_max: a no-return too
    msgs = [("/odom_pose", t, _pose_stamped(T, 1, t, t)) for t in (0.0, 1.0)]
    msgs += [("/scan", t, _scan(T, 1, t, r, range_min=0.1, range_max=30.0)) for t in (0.0, 1.0)]
    bag = _write(tmp_path / "rep117.bag", 1, msgs)
    d = load_dataset(_cfg(f"dataset.path={bag}"))
    got = d.reference.laser.ranges[0]
    np.testing.assert_array_equal(got[:6], [30.0, 0.0, 0.0, 0.0, 35.0, 3.0])
    assert d.reference.laser.max_range[0] == 30.0
    main_exit(["convert", str(bag), "-o", str(tmp_path / "out"), "-q"])
    back = read_laser_log(tmp_path / "out" / "laser.log")
    assert back.format == "FLASER" and back.n_scans == 2
    # FLASER carries no maximum range: no-returns are written at flaser_max_range or beyond.
    valid = (back.ranges > 0) & (back.ranges < back.max_range[:, None])
    np.testing.assert_array_equal(valid[0], (got > 0) & (got < 30.0))
    np.testing.assert_array_equal(back.ranges[0][5:], got[5:])
    np.testing.assert_array_equal(back.angles, d.reference.laser.angles)


def test_convert_writes_robotlaser1_for_a_laser_flaser_cannot_describe(tmp_path):
    T = _typestore(2).types
    n = 541  # 270 degrees in 0.5 degree steps
    r = np.linspace(1.0, 25.0, n).astype(np.float32)
    r[7] = np.inf
    scan = T["sensor_msgs/msg/LaserScan"](
        header=_header(T, 2, 0.5),
        angle_min=-3 * math.pi / 4,
        angle_max=3 * math.pi / 4,
        angle_increment=math.radians(0.5),
        time_increment=0.0,
        scan_time=0.0,
        range_min=0.02,
        range_max=30.0,
        ranges=r,
        intensities=np.zeros(0, np.float32),
    )
    bag = _write(tmp_path / "wide", 2, [("/odom", 0.5, _pose_stamped(T, 2, 0.5, 1.0)), ("/scan", 0.5, scan)])
    tr = load_dataset(_cfg(f"dataset.reference={bag}", f"dataset.working={bag}")).reference
    np.testing.assert_allclose(tr.laser.angles[[0, -1]], [-3 * math.pi / 4, 3 * math.pi / 4], atol=1e-6)
    main_exit(["convert", str(bag), "-o", str(tmp_path / "out"), "-q"])
    back = read_laser_log(tmp_path / "out" / "laser.log")
    assert back.format == "ROBOTLASER1"
    np.testing.assert_array_equal(back.angles, tr.laser.angles)
    np.testing.assert_array_equal(back.ranges, tr.laser.ranges)
    np.testing.assert_array_equal(back.max_range, [30.0])
    np.testing.assert_allclose(back.poses, [[1.0, 0.0, 0.0]])


# --------------------------------------------------------------------------- convert


def main_exit(argv) -> int:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    return exc.value.code


@pytest.mark.parametrize("ros", [1, 2])
def test_convert_reproduces_the_folder(bags, tmp_path, ros):
    out = tmp_path / "conv"
    assert main_exit(["convert", str(bags[ros][0]), "-o", str(out), "-q"]) == 0
    with open(out / "poses.csv") as fh:
        got = list(csv.reader(fh))
    with open(SAMPLE / "reference" / "poses.csv") as fh:
        want = list(csv.reader(fh))[: N + 1]
    assert got[0] == want[0] and [r[0] for r in got] == [r[0] for r in want]
    np.testing.assert_allclose(np.array(got[1:], float), np.array(want[1:], float), rtol=0, atol=1e-9)
    a, b = read_laser_log(out / "laser.log"), read_laser_log(SAMPLE / "reference" / "laser.log")
    assert a.format == "FLASER"
    np.testing.assert_array_equal(a.ranges, b.ranges[:N])
    np.testing.assert_array_equal(a.angles, b.angles)
    np.testing.assert_array_equal(a.timestamps, b.timestamps[:N])
    for cam in ("camera1", "camera2"):
        names = sorted(p.name for p in (out / cam).iterdir())
        assert names == sorted(p.name for p in (SAMPLE / "reference" / cam).iterdir())[:N]
        assert all((out / cam / n).read_bytes() == (SAMPLE / "reference" / cam / n).read_bytes() for n in names)


def test_convert_refuses_a_non_empty_folder_unless_forced(bags, tmp_path, capsys):
    out = tmp_path / "conv"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main_exit(["convert", str(bags[2][0]), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"Error: {out}: the output folder is not empty (give a new folder, or --force to replace "
        f"what an earlier convert wrote)"
    ]
    (out / "camera1").mkdir()
    (out / "camera1" / "99999.000000.jpg").write_bytes(b"old")
    assert main_exit(["convert", str(bags[2][0]), "-o", str(out), "--force", "-q", "--set", "dataset.max_views=3"]) == 0
    assert (out / "notes.txt").read_text() == "mine"  # not written by convert: kept
    assert sorted(p.name for p in (out / "camera1").iterdir()) == [
        "00000.000000.jpg",
        "00000.500000.jpg",
        "00001.000000.jpg",
    ]
    assert len((out / "poses.csv").read_text().splitlines()) == 4
    assert not list(tmp_path.glob(".conv.partial-*"))


# --------------------------------------------------------------------------- bad bags


def _error_line(argv, capsys) -> tuple[int, str]:
    code = main_exit(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("Error: "), err
    return code, err[0]


def test_a_truncated_bag_is_one_error_line(bags, tmp_path, capsys):
    ros1 = tmp_path / "cut.bag"
    data = bags[1][0].read_bytes()
    ros1.write_bytes(data[: len(data) // 2])
    ros2 = tmp_path / "cut2"
    shutil.copytree(bags[2][0], ros2)
    db = next(ros2.glob("*.db3"))
    db.write_bytes(db.read_bytes()[: db.stat().st_size // 2])
    for bag in (ros1, ros2):
        code, line = _error_line(["convert", str(bag), "-o", str(tmp_path / "out")], capsys)
        assert code == 1
        assert line.startswith(f"Error: {bag}: cannot read the bag: ") and "truncated or damaged" in line
    with pytest.raises(DataError, match="cannot read the bag"):
        load_dataset(_bag_cfg(ros1, bags[1][1]))


def test_a_named_topic_of_another_type_or_missing(bags, tmp_path, capsys):
    bag = bags[1][0]
    code, line = _error_line(
        ["convert", str(bag), "-o", str(tmp_path / "o"), "--set", "dataset.rosbag.laser_topic=/odom"], capsys
    )
    assert code == 2
    assert (
        "topic /odom named by dataset.rosbag.laser_topic has message type nav_msgs/Odometry, "
        "not sensor_msgs/LaserScan" in line
    )
    code, line = _error_line(
        ["convert", str(bag), "-o", str(tmp_path / "o"), "--set", "dataset.rosbag.pose_topic=/amcl_pose"], capsys
    )
    assert code == 2
    assert line == (
        f"Error: {bag}: topic /amcl_pose named by dataset.rosbag.pose_topic is not in the bag "
        f"(the bag has: /camera1/image_raw/compressed (sensor_msgs/CompressedImage), "
        f"/camera2/image_raw/compressed (sensor_msgs/CompressedImage), /odom (nav_msgs/Odometry), "
        f"/scan (sensor_msgs/LaserScan))"
    )
    with pytest.raises(ConfigError, match="camera_topics has message type sensor_msgs/LaserScan"):
        load_dataset(_bag_cfg(bag, bag, "dataset.rosbag.camera_topics=[/scan]"))


def test_no_pose_source_and_several_candidates(tmp_path, capsys):
    T = _typestore(2).types
    msgs = [("/scan", t, _scan(T, 2, t, _scan_180())) for t in (0.0, 1.0)]
    bag = _write(tmp_path / "noposes", 2, msgs)
    code, line = _error_line(["convert", str(bag), "-o", str(tmp_path / "o")], capsys)
    assert code == 1
    assert (
        line.startswith(
            f"Error: {bag}: no pose source: the bag has no Odometry, PoseStamped or "
            f"PoseWithCovarianceStamped topic and no tf"
        )
        and "/scan (sensor_msgs/LaserScan)" in line
    )
    msgs += [("/front_scan", t, _scan(T, 2, t, _scan_180())) for t in (0.0, 1.0)]
    msgs += [("/pose", t, _pose_stamped(T, 2, t, t)) for t in (0.0, 1.0)]
    bag = _write(tmp_path / "two_lasers", 2, msgs)
    with pytest.raises(
        ConfigError,
        match=r"2 LaserScan topics: /front_scan, /scan \(choose one with dataset.rosbag.laser_topic: /front_scan\)",
    ) as exc:
        load_dataset(_cfg(f"dataset.path={bag}"))
    assert exc.value.format(cli=True).endswith("(choose one with --set dataset.rosbag.laser_topic=/front_scan)")
    d = load_dataset(_cfg(f"dataset.path={bag}", "dataset.rosbag.laser_topic=/scan", "dataset.split=0.5"))
    assert len(d.reference) == 1 and d.reference.cameras == {}


def test_a_bag_path_that_is_not_a_bag(tmp_path):
    (tmp_path / "run.db3").write_bytes(b"x")
    with pytest.raises(ConfigError, match="not a ROS bag"):
        load_dataset(_cfg(f"dataset.path={tmp_path / 'run.db3'}"))
    with pytest.raises(DataError, match="not a ROS2 bag folder: no metadata.yaml"):
        load_dataset(_cfg(f"dataset.path={tmp_path}"))
    with pytest.raises(ConfigError, match="the bag does not exist"):
        list_input_files(_cfg(f"dataset.path={tmp_path / 'nope.bag'}")["dataset"])


def test_a_message_that_does_not_decode_fails_or_is_skipped(tmp_path):
    from rosbags.rosbag2 import Writer as W2

    ts = _typestore(2)
    T = ts.types
    bag = tmp_path / "garbage"
    with W2(bag, version=9) as w:
        pose = w.add_connection("/pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        cam = w.add_connection("/cam/image_raw/compressed", "sensor_msgs/msg/CompressedImage", typestore=ts)
        for i in range(3):
            w.write(
                pose,
                i * 10**9,
                ts.serialize_cdr(_pose_stamped(T, 2, float(i), float(i)), "geometry_msgs/msg/PoseStamped"),
            )
            raw = (
                b"\x00\x01\x00\x00\xff"
                if i == 1
                else ts.serialize_cdr(_jpeg(T, 2, float(i), i), "sensor_msgs/msg/CompressedImage")
            )
            w.write(cam, i * 10**9, raw)
    with pytest.raises(
        DataError, match="cannot decode a sensor_msgs/CompressedImage message on /cam/image_raw/compressed"
    ):
        load_dataset(_cfg(f"dataset.path={bag}"))
    d = load_dataset(_cfg(f"dataset.path={bag}", "dataset.on_bad_input=skip", "dataset.split=0.34"))
    assert len(d.skipped) == 1 and "(message at 1.000000)" in d.skipped[0]
    frames = d.reference.cameras["cam"] + d.working.cameras["cam"]
    assert frames[1] is None and frames[2].name.endswith("@2.000000")  # later frames keep their views
    assert frames[2].data == (SAMPLE / "reference" / "camera1" / "00001.000000.jpg").read_bytes()
