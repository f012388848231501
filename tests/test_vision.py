"""Tests of image listing, reading and SIFT extraction, including bad input."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from bmmplace.errors import ConfigError, DataError
from bmmplace.features.vision import PCA, extract_sift, list_images, read_gray

from conftest import CAMPUS

CFG = {"n_features": 50, "resize_max_side": None, "contrast_threshold": 0.04,
       "edge_threshold": 10.0, "sigma": 1.6}


def textured(seed=0, size=(120, 160)):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 256, (size[0] // 8, size[1] // 8), dtype=np.uint8),
                     (size[1], size[0]), interpolation=cv2.INTER_CUBIC)
    return img


@pytest.fixture
def folder(tmp_path):
    cv2.imwrite(str(tmp_path / "b.png"), textured(1))
    cv2.imwrite(str(tmp_path / "a.jpg"), textured(2))
    cv2.imwrite(str(tmp_path / "c.png"), np.full((60, 80), 128, np.uint8))   # no keypoints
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
    assert len(k) and k[:, 0].max() > 80       # x in pixels of the 160-wide original


def bad_files(tmp_path):
    png = cv2.imencode(".png", textured(4))[1].tobytes()
    jpg = cv2.imencode(".jpg", textured(5))[1].tobytes()
    files = {"p_trunc.png": png[: len(png) // 2], "j_trunc.jpg": jpg[: len(jpg) // 2],
             "text.png": b"hello, this is text\n", "empty.png": b""}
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
