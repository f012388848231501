"""Tests of image listing, reading and SIFT extraction, including bad input."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from bmmplace.config import section_defaults
from bmmplace.errors import ConfigError, DataError
from bmmplace.features.vision import PCA, extract_sift, list_images, read_gray
from conftest import CAMPUS

CFG = section_defaults("extract.vision", {"n_features": 50})


def textured(seed=0, size=(120, 160)):
    rng = np.random.default_rng(seed)
    img = cv2.resize(
        rng.integers(0, 256, (size[0] // 8, size[1] // 8), dtype=np.uint8),
        (size[1], size[0]),
        interpolation=cv2.INTER_CUBIC,
    )
    return img


@pytest.fixture
def folder(tmp_path):
    cv2.imwrite(str(tmp_path / "b.png"), textured(1))
    cv2.imwrite(str(tmp_path / "a.jpg"), textured(2))
    cv2.imwrite(str(tmp_path / "c.png"), np.full((60, 80), 128, np.uint8))  # no keypoints
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "sub").mkdir()
    cv2.imwrite(str(tmp_path / "sub" / "d.png"), textured(3))
    return tmp_path


def test_list_images_sorted_top_level_only(folder):
    assert [p.name for p in list_images(folder)] == ["a.jpg", "b.png", "c.png"]


def test_empty_or_missing_folder_is_data_error(tmp_path):
    with pytest.raises(DataError, match="no images in folder") as err:
        list_images(tmp_path)
    assert str(tmp_path) in str(err.value)
    with pytest.raises(DataError, match="does not exist"):
        list_images(tmp_path / "nope")


def test_extract_shapes_and_blank_image(folder):
    r = extract_sift(list_images(folder), CFG)
    assert r.ok.tolist() == [True, True, True] and r.skipped == []
    for k, d in zip(r.keypoints, r.descriptors):
        assert k.shape[1] == 6 and d.shape[1] == 128 and len(k) == len(d) <= 50
        assert k.dtype == np.float32 and d.dtype == np.float32
    assert len(r.descriptors[0]) > 10 and len(r.descriptors[2]) == 0
    assert r.descriptors[0].max() <= 255 and np.all(r.descriptors[0] == np.round(r.descriptors[0]))


def test_extract_is_deterministic_and_resize_keeps_original_coordinates(folder):
    paths = list_images(folder)[:2]
    a, b = extract_sift(paths, CFG), extract_sift(paths, CFG)
    for x, y in zip(a.descriptors, b.descriptors):
        np.testing.assert_array_equal(x, y)
    small = extract_sift(paths, dict(CFG, resize_max_side=80))
    k = small.keypoints[1]
    assert len(k) and k[:, 0].max() > 80  # x in pixels of the 160-wide original


def bad_files(tmp_path):
    png = cv2.imencode(".png", textured(4))[1].tobytes()
    jpg = cv2.imencode(".jpg", textured(5))[1].tobytes()
    files = {
        "p_trunc.png": png[: len(png) // 2],
        "j_trunc.jpg": jpg[: len(jpg) // 2],
        "text.png": b"hello, this is text\n",
        "empty.png": b"",
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    return files


@pytest.mark.parametrize("name", ["p_trunc.png", "j_trunc.jpg", "text.png", "empty.png"])
def test_bad_image_fails_naming_the_file(tmp_path, name):
    bad_files(tmp_path)
    with pytest.raises(DataError) as err:
        extract_sift([tmp_path / name], CFG)
    assert name in str(err.value) and "Traceback" not in str(err.value)


def test_bad_images_skipped_and_listed(tmp_path):
    files = bad_files(tmp_path)
    cv2.imwrite(str(tmp_path / "z_good.png"), textured(6))
    paths = sorted(tmp_path.iterdir())
    r = extract_sift(paths, CFG, on_bad_input="skip")
    assert r.ok.tolist() == [p.name == "z_good.png" for p in paths]
    assert sorted(Path(p).name for p, _ in r.skipped) == sorted(files)
    assert all(len(d) == 0 for d, ok in zip(r.descriptors, r.ok) if not ok)
    assert len(r.descriptors[-1]) > 0


def test_config_errors():
    with pytest.raises(ConfigError, match="n_features"):
        extract_sift([], dict(CFG, n_features=0))
    with pytest.raises(ConfigError, match="on_bad_input"):
        extract_sift([], CFG, on_bad_input="ignore")


def test_pca_keeps_distances_when_variance_is_kept():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 3)) @ rng.normal(size=(3, 20)) + rng.normal(size=(500, 20)) * 1e-3
    p = PCA.fit(x, 3)
    assert p.variance_kept > 0.999
    y = p.transform(x)
    d0 = np.linalg.norm(x[:50] - x[50:100], axis=1)
    np.testing.assert_allclose(np.linalg.norm(y[:50] - y[50:100], axis=1), d0, rtol=1e-3)
    np.testing.assert_array_equal(PCA.fit(x, 3).components, p.components)


@pytest.mark.skipif(not CAMPUS.is_dir(), reason="shared campus photos absent")
def test_campus_photos_read():
    paths = list_images(CAMPUS)
    assert len(paths) == 20
    img, scale = read_gray(paths[0], 320)
    assert max(img.shape) == 320 and scale == pytest.approx(0.5)


def test_whole_image_descriptor_hog_by_hand_and_size_free():
    from bmmplace.features.vision import whole_image_descriptor, whole_image_dim

    # A vertical step edge: every gradient is horizontal (orientation bin 0), so each 2x2-cell block
    # that sees the edge holds its energy in bin 0 of its cells only, and blocks away from it are zero.
    img = np.zeros((48, 64), np.uint8)
    img[:, 32:] = 200
    d = whole_image_descriptor(img, 64, 48, 8)
    assert d.shape == (whole_image_dim(64, 48, 8),) == (7 * 5 * 36,)
    blocks = d.reshape(5, 7, 4, 9)
    assert np.all(blocks[..., 1:8] == 0)  # only orientation bins 0 (and 8 by wrap) see energy
    assert np.all(blocks[:, :2] == 0) and np.all(blocks[:, 5:] == 0)  # far from the edge: nothing
    assert np.all(np.linalg.norm(blocks[:, 3].reshape(5, -1), axis=1) == pytest.approx(1.0, abs=1e-3))
    # The same scene at another resolution gives (almost) the same descriptor: the grid is fixed.
    big = cv2.resize(img, (640, 480), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_allclose(whole_image_descriptor(big, 64, 48, 8), d, atol=0.05)


def test_whole_image_bits_are_thermometer_codes_of_z_scores():
    from bmmplace.features.vision import whole_image_bits

    ref = np.array([[0.0, 1.0], [2.0, 1.0], [4.0, 1.0]])  # dim 0: mean 2, std 1.633; dim 1 constant
    work = np.array([[2.0, 1.0], [9.0, 0.0]])
    rb, wb, names, db = whole_image_bits(
        ref, work, np.ones(3, bool), np.array([True, False]), {"levels": 3, "z_max": 1.0}
    )
    np.testing.assert_allclose(db["thresholds"], [-1.0, 0.0, 1.0])
    # ref dim 0 z = -1.22, 0, 1.22 -> bits [0,0,0], [1,1,0], [1,1,1]; dim 1: z = 0 -> [1, 1, 0]
    assert rb.astype(int).tolist() == [[0, 0, 0, 1, 1, 0], [1, 1, 0, 1, 1, 0], [1, 1, 1, 1, 1, 0]]
    assert wb[0].astype(int).tolist() == [1, 1, 0, 1, 1, 0]
    assert not wb[1].any()  # an unreadable frame has no bits
    assert len(names) == 6


def test_extract_sift_gives_whole_image_descriptors_for_every_frame(tmp_path):
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), textured(1))
    res = extract_sift([p, p], CFG)
    assert res.whole.shape == (2, 1260) and np.all(res.whole[0] == res.whole[1]) and res.whole.any()
    off = extract_sift([p], {**CFG, "whole_image": {**CFG["whole_image"], "enabled": False}})
    assert off.whole is None


def test_small_frames_are_doubled_for_sift_and_keypoints_stay_in_original_pixels(tmp_path):
    img = textured(6, size=(48, 96))
    cv2.imwrite(str(tmp_path / "small.png"), img)
    paths = [tmp_path / "small.png"]
    plain = extract_sift(paths, dict(CFG, upsample_below=None))
    doubled = extract_sift(paths, dict(CFG, upsample_below=320))
    assert len(doubled.keypoints[0]) and not np.array_equal(doubled.keypoints[0][:, :2], plain.keypoints[0][:, :2])
    # The same keypoints as OpenCV SIFT on the doubled frame, halved.
    sift = cv2.SIFT_create(nfeatures=CFG["n_features"], contrastThreshold=CFG["contrast_threshold"])
    kps, desc = sift.detectAndCompute(cv2.resize(img, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR), None)
    want = np.array(sorted((kp.pt[0] / 2, kp.pt[1] / 2) for kp in kps))
    got = np.array(sorted(map(tuple, doubled.keypoints[0][:, :2].astype(np.float64))))
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert got[:, 0].max() < 96 and got[:, 1].max() < 48
    # At or above the threshold the frame is taken as it is.
    same = extract_sift(paths, dict(CFG, upsample_below=96))
    np.testing.assert_array_equal(same.descriptors[0], plain.descriptors[0])


@pytest.mark.parametrize("columns", [1, 2, 5, 128])  # 1: taken as 2; 5 of 11: a last one merged
@pytest.mark.parametrize("width", [1, 11, 1260])
def test_whole_image_scale_a_few_columns_at_a_time_equals_the_whole_reference(monkeypatch, tmp_path, columns, width):
    # The scale made SCALE_COLUMNS HOG dimensions at a time (the reference read from the open
    # features.h5) is the one of the whole float64 reference, to the last bit.
    import h5py

    from bmmplace.features import vision

    rng = np.random.default_rng(width)
    ref = (rng.gamma(2.0, size=(300, width)) * rng.random(width) * 1e3).astype(np.float32)
    ok = rng.random(300) > 0.1
    x = ref.astype(np.float64)[ok]
    std = x.std(axis=0)
    want = {"mean": x.mean(axis=0), "std": np.where(std > 1e-9, std, 1.0)}
    monkeypatch.setattr(vision, "SCALE_COLUMNS", columns)
    cfg = {"levels": 6, "z_max": 1.5}
    with h5py.File(tmp_path / "f.h5", "w") as f:
        f["whole"] = ref
    with h5py.File(tmp_path / "f.h5", "r") as f:
        for got, _names in (vision.whole_image_scale(ref, ok, cfg), vision.whole_image_scale(f["whole"], ok, cfg)):
            for key in ("mean", "std"):
                assert got[key].dtype == np.float64
                np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    all_ok, _ = vision.whole_image_scale(ref, np.ones(300, bool), cfg)
    np.testing.assert_array_equal(all_ok["mean"], ref.astype(np.float64).mean(axis=0))
    none_ok, _ = vision.whole_image_scale(ref, np.zeros(300, bool), cfg)
    assert not none_ok["mean"].any() and (none_ok["std"] == 1).all()
