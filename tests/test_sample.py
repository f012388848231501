"""The shipped multi-sensor sample (data_samples/floor) and its simulator (scripts/make_sample.py)."""

from __future__ import annotations

import csv
import hashlib
import importlib.util
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from bmmplace.errors import ConfigError, RunError

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data_samples" / "floor"
RUN_NAMES = ("reference", "working")
CAMS = ("camera1", "camera2")


def _load_script():
    spec = importlib.util.spec_from_file_location("make_sample", ROOT / "scripts" / "make_sample.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


ms = _load_script()


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.suffix != ".md"
    }


def _poses(run_dir: Path) -> tuple[list[str], np.ndarray]:
    with open(run_dir / "poses.csv", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = np.array([[float(v) for v in r] for r in reader])
    return header, rows


def _flaser(run_dir: Path) -> list[list[str]]:
    return [line.split() for line in (run_dir / "laser.log").read_text().splitlines() if line.startswith("FLASER")]


# --- the simulator ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    a, b = tmp_path_factory.mktemp("a"), tmp_path_factory.mktemp("b")
    ms.make_sample(a, seed=0, views=6, progress=False)
    ms.make_sample(b, seed=0, views=6, progress=False)
    return a, b


@pytest.mark.slow
def test_same_seed_writes_byte_identical_files(small):
    a, b = small
    da, db = _digest(a), _digest(b)
    assert len(da) == 2 * (2 * 6 + 2) + 1  # 2 runs x (2 cameras x 6 + csv + log) + map
    assert da == db


@pytest.mark.slow
def test_other_seed_writes_other_files(small, tmp_path):
    ms.make_sample(tmp_path, seed=1, views=6, progress=False)
    other, first = _digest(tmp_path), _digest(small[0])
    assert other.keys() == first.keys()
    changed = [k for k in first if other[k] != first[k]]
    assert any(k.endswith(".jpg") for k in changed)
    assert "reference/laser.log" in changed


@pytest.mark.slow
def test_rerun_replaces_a_previous_sample_with_fewer_views(tmp_path):
    ms.make_sample(tmp_path, seed=0, views=6, progress=False)
    ms.make_sample(tmp_path, seed=0, views=3, progress=False)
    assert len(list((tmp_path / "reference" / "camera1").iterdir())) == 3
    assert not list(tmp_path.glob(".*.tmp"))


def test_refuses_to_replace_a_foreign_folder(tmp_path, capsys):
    (tmp_path / "reference").mkdir()
    (tmp_path / "reference" / "mine.txt").write_text("keep me")
    with pytest.raises(RunError, match="not a sample written by this script"):
        ms.make_sample(tmp_path, seed=0, views=2, progress=False)
    assert ms.main(["--out", str(tmp_path), "--views", "2", "-q"]) == 1
    assert capsys.readouterr().err.startswith("Error: ")
    assert (tmp_path / "reference" / "mine.txt").read_text() == "keep me"


@pytest.mark.slow
def test_cli_prints_what_it_wrote_and_checks_options(tmp_path, capsys):
    assert ms.main(["--out", str(tmp_path), "--views", "2", "--image-size", "64x48", "--format", "png", "-q"]) == 0
    out = capsys.readouterr().out
    assert "reference" in out and "working" in out and "total" in out
    img = cv2.imread(str(next((tmp_path / "working" / "camera2").glob("*.png"))))
    assert img.shape == (48, 64, 3)
    with pytest.raises(SystemExit) as exc:
        ms.main(["--out", str(tmp_path), "--image-size", "64by48"])
    assert exc.value.code == 2
    with pytest.raises(ConfigError, match="--views"):
        ms.make_sample(tmp_path, views=1)


def test_walls_face_free_space():
    solid, x0, y0 = ms.occupancy_grid()
    for p0, p1 in ms.wall_segments(solid, x0, y0):
        p0, p1 = np.array(p0), np.array(p1)
        d = (p1 - p0) / np.linalg.norm(p1 - p0)
        mid = (p0 + p1) / 2
        for side, want_solid in ((np.array([d[1], -d[0]]), False), (np.array([-d[1], d[0]]), True)):
            q = mid + side * ms.GRID_M / 2
            i, j = int((q[0] - x0) // ms.GRID_M), int((q[1] - y0) // ms.GRID_M)
            assert solid[j, i] == want_solid


@pytest.mark.slow  # a whole pipeline run
def test_laser_sees_corridor_walls_and_no_return_down_the_corridor():
    world = ms.build_world(np.random.default_rng(0))
    pose = np.array([15.0, 0.0, 0.0])  # mid south corridor, heading east
    r = ms.laser_scan(world, pose, np.random.default_rng(0))
    assert r.shape == (180,)
    assert abs(r[0] - 1.25) < 0.06 and abs(r[179] - 1.25) < 0.06  # -90 and +89 degrees
    assert r[90] == ms.LASER_NO_RETURN  # 14 m to the east wall


# --- the committed sample --------------------------------------------------------------------
needs_sample = pytest.mark.skipif(not SAMPLE.is_dir(), reason="data_samples/floor not present")


@needs_sample
@pytest.mark.parametrize("run", RUN_NAMES)
def test_committed_sample_layout(run):
    run_dir = SAMPLE / run
    header, poses = _poses(run_dir)
    assert header == ["view", "timestamp", "x", "y", "theta"]
    n = len(poses)
    assert 100 <= n <= 150
    assert np.array_equal(poses[:, 0], np.arange(n))
    stamps = [f"{t:012.6f}" for t in poses[:, 1]]
    for cam in CAMS:
        names = sorted(p.stem for p in (run_dir / cam).iterdir())
        assert names == stamps  # one image a view, named by t
    lines = _flaser(run_dir)
    assert len(lines) == n
    for line, t in zip(lines, poses[:, 1]):
        assert line[1] == "180" and len(line) == 2 + 180 + 6 + 3
        assert float(line[188]) == pytest.approx(t, abs=1e-6)
    ranges = np.array([[float(v) for v in line[2:182]] for line in lines])
    assert np.all(ranges > 0)
    nr = ranges == ms.LASER_NO_RETURN
    assert 0.01 < nr.mean() < 0.3  # long corridors, open doors
    assert ranges[~nr].max() < ms.LASER_MAX_RANGE + 0.1
    laser_pose = np.array([[float(v) for v in line[182:185]] for line in lines])
    assert np.allclose(laser_pose, poses[:, 2:5], atol=1e-5)  # the pose is the true pose
    assert np.diff(poses[:, 1]).min() > 0


@needs_sample
def test_working_run_is_offset_sideways_by_the_intended_amount():
    _, ref = _poses(SAMPLE / "reference")
    _, work = _poses(SAMPLE / "working")
    a, b = ref[:, 2:4], np.roll(ref[:, 2:4], -1, axis=0)  # closed reference path
    dist, side = [], []
    for x, y, _th in work[:, 2:5]:
        p = np.array([x, y])
        ab = b - a
        s = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
        foot = a + s[:, None] * ab
        k = int(np.argmin(np.linalg.norm(p - foot, axis=1)))
        dist.append(np.linalg.norm(p - foot[k]))
        side.append(np.sign(ab[k, 0] * (p - a[k])[1] - ab[k, 1] * (p - a[k])[0]))  # + = left
    dist = np.array(dist)
    assert abs(np.median(dist) - ms.WORKING_OFFSET_M) < 0.05
    assert dist.min() > 0.25 and dist.max() < 0.6
    assert np.mean(np.array(side) < 0) > 0.95  # to the right of travel
    assert work[0, 1] > ref[-1, 1]  # recorded after the reference


@needs_sample
def test_committed_images_have_sift_keypoints():
    sift = cv2.SIFT_create()
    for run in RUN_NAMES:
        for cam in CAMS:
            img = cv2.imread(str(sorted((SAMPLE / run / cam).iterdir())[0]), cv2.IMREAD_GRAYSCALE)
            assert img.shape == (240, 320)
            assert len(sift.detect(img, None)) >= 50


@needs_sample
def test_sift_matches_the_same_place_not_a_far_one():
    _, ref = _poses(SAMPLE / "reference")
    _, work = _poses(SAMPLE / "working")
    sift, bf = cv2.SIFT_create(), cv2.BFMatcher(cv2.NORM_L2)

    def desc(run, t):
        img = cv2.imread(str(SAMPLE / run / "camera1" / f"{t:012.6f}.jpg"), cv2.IMREAD_GRAYSCALE)
        return sift.detectAndCompute(img, None)[1]

    def n_ratio(a, b):
        return sum(m.distance < 0.8 * n.distance for m, n in bf.knnMatch(a, b, k=2))

    for i in (10, 45, 90):
        d = np.hypot(*(ref[:, 2:4] - work[i, 2:4]).T)
        near, far = int(np.argmin(d)), int(np.argmax(d))
        w = desc("working", work[i, 1])
        assert n_ratio(w, desc("reference", ref[near, 1])) > 2 * n_ratio(w, desc("reference", ref[far, 1]))


_PICTURES = (".jpg", ".png")


@needs_sample
@pytest.mark.slow
def test_committed_sample_regenerates(tmp_path):
    # Text files (poses, laser logs) byte for byte.  Encoded pictures depend on the libjpeg /
    # libpng build of the installed OpenCV (not pinned), so they are compared decoded: the
    # simulator draws the same pixels, and the encoders may differ by rounding only.
    ms.make_sample(tmp_path, seed=0, views=120, progress=False)
    new, old = _digest(tmp_path), _digest(SAMPLE)
    assert new.keys() == old.keys()
    text = [k for k in old if not k.endswith(_PICTURES)]
    assert text and all(new[k] == old[k] for k in text)
    for k in old:
        if k.endswith(_PICTURES):
            a = cv2.imread(str(tmp_path / k), cv2.IMREAD_UNCHANGED).astype(np.int16)
            b = cv2.imread(str(SAMPLE / k), cv2.IMREAD_UNCHANGED).astype(np.int16)
            assert a.shape == b.shape, k
            assert np.abs(a - b).mean() < 1.0 and np.abs(a - b).max() <= 32, k
