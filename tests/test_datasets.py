"""Dataset layouts: laser-log split, image folders, and the multi-sensor ``sequences`` layout."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from bmmplace import config
from bmmplace.errors import ConfigError, DataError
from bmmplace.io.datasets import list_input_files, load_dataset
from conftest import INTEL, need


def _cfg(**dataset):
    sets = [f"dataset.{k}={v}" for k, v in dataset.items()]
    return config.load(None, sets)


def test_laser_log_split_in_time_with_ids_as_scan_positions():
    cfg = _cfg(kind="laser-log", path=need(INTEL), split=0.5, max_views=100, stride=2)
    d = load_dataset(cfg)
    assert len(d.reference) == 25 and len(d.working) == 25
    assert d.reference.ids[:3] == ["0", "2", "4"] and d.working.ids[0] == "50"
    assert d.reference.laser.ranges.shape == (25, 180)
    assert np.isfinite(d.reference.poses).all()


def test_laser_log_bad_split():
    with pytest.raises(ConfigError, match="dataset.split must be between 0 and 1"):
        load_dataset(_cfg(kind="laser-log", path=need(INTEL), split=1.0))


def _write_sequence(folder, n, cams=("camera1", "camera2"), laser=True, t0=0.0):
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    lines = ["view,timestamp,x,y,theta"]
    for i in range(n):
        lines.append(f"{i},{t0 + 0.5 * i:.3f},{i * 0.5:.2f},0.0,0.0")
    (folder / "poses.csv").write_text("\n".join(lines) + "\n")
    for cam in cams:
        (folder / cam).mkdir()
        for i in range(n):
            img = (rng.random((48, 64)) * 255).astype(np.uint8)
            cv2.imwrite(str(folder / cam / f"{t0 + 0.5 * i:012.6f}.png"), img)
    if laser:
        rows = []
        for i in range(n):
            r = " ".join(["2.5"] * 180)
            t = t0 + 0.5 * i
            rows.append(f"FLASER 180 {r} {i * 0.5} 0 0 {i * 0.5} 0 0 {t} host {t}")
        (folder / "laser.log").write_text("\n".join(rows) + "\n")


def test_sequences_pair_images_and_scans_by_time(tmp_path):
    _write_sequence(tmp_path / "ref", 4)
    _write_sequence(tmp_path / "work", 3, t0=100.0)
    cfg = _cfg(kind="sequences", reference=tmp_path / "ref", working=tmp_path / "work")
    d = load_dataset(cfg)
    assert d.reference.ids == ["0", "1", "2", "3"]
    assert sorted(d.reference.cameras) == ["camera1", "camera2"]
    assert [p.name for p in d.working.cameras["camera2"]] == [
        "00100.000000.png",
        "00100.500000.png",
        "00101.000000.png",
    ]
    assert d.working.laser.ranges.shape == (3, 180)
    files = list_input_files(cfg["dataset"])
    assert len(files) == 2 * (1 + 1) + 2 * 4 + 2 * 3


def test_sequences_need_the_same_sensors(tmp_path):
    _write_sequence(tmp_path / "ref", 3)
    _write_sequence(tmp_path / "work", 3, cams=("camera1",))
    with pytest.raises(DataError, match="the working sequence has sensors"):
        load_dataset(_cfg(kind="sequences", reference=tmp_path / "ref", working=tmp_path / "work"))


def test_sequences_bad_poses_csv(tmp_path):
    _write_sequence(tmp_path / "ref", 3)
    (tmp_path / "ref" / "poses.csv").write_text("view,timestamp,x,y,theta\n0,0.0,1.0,oops,0\n")
    _write_sequence(tmp_path / "work", 3)
    with pytest.raises(DataError, match=r"poses.csv:2: expected view,timestamp,x,y,theta with numbers"):
        load_dataset(_cfg(kind="sequences", reference=tmp_path / "ref", working=tmp_path / "work"))


def test_image_folders_ignore_subfolders(tmp_path, campus):
    d = load_dataset(_cfg(kind="image-folders", reference=campus, working=campus / "holdout"))
    assert len(d.reference) == 20 and len(d.working) == 5
    assert d.working.ids[0] == "P1070492.png"


def _sequence(folder, view_times, image_times):
    folder.mkdir(parents=True)
    rows = [f"{i},{t},{float(i)},0.0,0.0" for i, t in enumerate(view_times)]
    (folder / "poses.csv").write_text("view,timestamp,x,y,theta\n" + "\n".join(rows) + "\n")
    cam = folder / "camera1"
    cam.mkdir()
    for t in image_times:
        (cam / f"{t:012.6f}.png").write_bytes(b"")  # pairing looks at names only


def test_a_gap_in_a_camera_stream_leaves_those_views_without_an_image(tmp_path, caplog):
    # Views every 0.5 s; the working camera stops after 1.0 s.  Nearest-in-time alone would
    # give views 3-5 the 1.0 s frame; within sync_tolerance_s they get none, and are counted.
    times = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]
    _sequence(tmp_path / "ref", times, times)
    _sequence(tmp_path / "work", times, [0.02, 0.5, 1.0])
    d = load_dataset(_cfg(kind="sequences", reference=tmp_path / "ref", working=tmp_path / "work"))
    work = d.working.cameras["camera1"]
    assert [p.name if p else None for p in work] == [
        "00000.020000.png",
        "00000.500000.png",
        "00001.000000.png",
        None,
        None,
        None,
    ]
    assert all(p is not None for p in d.reference.cameras["camera1"])
    assert d.stats["unsynced_working_camera1"] == 3 and d.stats["unsynced_reference_camera1"] == 0
    assert "3 of 6 views have no camera1 frame" in caplog.text
    # null: no limit (the old nearest-in-time pairing)
    d = load_dataset(
        _cfg(kind="sequences", reference=tmp_path / "ref", working=tmp_path / "work", sync_tolerance_s="null")
    )
    assert [p.name for p in d.working.cameras["camera1"]][3:] == ["00001.000000.png"] * 3
    assert d.stats["unsynced_working_camera1"] == 0
    # a tighter tolerance also drops the 0.02 s frame of view 0
    d = load_dataset(
        _cfg(kind="sequences", reference=tmp_path / "ref", working=tmp_path / "work", sync_tolerance_s=0.01)
    )
    assert d.working.cameras["camera1"][0] is None and d.stats["unsynced_working_camera1"] == 4


def test_a_view_without_a_frame_in_sync_gets_no_sift_and_is_not_ok(tmp_path):
    from bmmplace.stages.extract import _camera_arrays

    img = tmp_path / "a.png"
    rng = np.random.default_rng(0)
    cv2.imwrite(str(img), cv2.GaussianBlur(rng.integers(0, 255, (120, 160), dtype=np.uint8), (5, 5), 0))
    arrays = _camera_arrays([img, None, img], config.defaults(), "fail", False)
    counts = np.diff(arrays["feature_offsets"])
    assert arrays["ok"].tolist() == [True, False, True]
    assert counts[1] == 0 and counts[0] == counts[2] > 0
    assert len(arrays["descriptors"]) == counts.sum()
