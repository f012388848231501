"""laser/shape: local shape contexts of the scan contour and the vocabularies that code them."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from bmmplace.config import section_defaults
from bmmplace.errors import ConfigError, DataError
from bmmplace.features.laser import extract_laser_features, shape_contexts, shape_vectors
from bmmplace.features.vocabulary import fit_vocabularies, kmeans, vocabulary_bits

# Three rings: mid-radii 0.1, 0.4 and 0.825 m (the ring edges 0.2, 0.6; the grid ends at 1.05 m,
# between two of the 0.1 m samples).
RADII = [0.2, 0.6, 1.05]


def _cfg(**over):
    cfg = section_defaults("extract.laser", {})
    cfg.update({"shape_radii": RADII, **over})
    return cfg


def _wall(x=2.0, half=3.0, dy=0.05):
    """A straight wall at x metres in front of the scanner, returns every dy along it (beam order)."""
    y = np.round(np.arange(-half, half + dy / 2, dy), 10)
    return np.full_like(y, x), y


def test_a_straight_wall_puts_its_length_beside_the_key_point_by_ring():
    px, py = _wall()
    D = shape_contexts(px, py, _cfg())
    # 6 m of wall resampled every 0.1 m: 61 samples, a key point every 5 from the first: 13.
    assert D.shape == (13, 3 * 12)
    mid = D[6].reshape(3, 12)  # the key point straight ahead, at (2, 0)
    # The normal points at the scanner (-x); the wall runs at +-90 deg from it, the centres of
    # sectors 3 and 9 of 12.  The samples 0.1 ... 1.0 m away on each side, 0.1 m of contour each,
    # are split between the two rings whose mid-radii they lie between: 0.1 all to ring 0; 0.2
    # and 0.3 thirds between rings 0 and 1; 0.4 all to ring 1; 0.5 ... 0.8 in 17ths (4, 8, 12, 16
    # to ring 2); 0.9 and 1.0 all to ring 2.  Ring 0: 2 samples, ring 1: 62/17, ring 2: 74/17.
    want = np.sqrt(np.array([2, 62 / 17, 74 / 17]) * 0.1)
    np.testing.assert_allclose(mid[:, 3], want, atol=1e-9)
    np.testing.assert_allclose(mid[:, 9], want, atol=1e-9)
    mid[:, [3, 9]] = 0
    assert not mid.any()
    # At the wall's end the key point sees it on one side only.
    end = D[0].reshape(3, 12)
    assert end[:, 3].sum() == 0 and end[:, 9].sum() > 0


def test_shape_contexts_do_not_depend_on_the_heading():
    # An L-shaped corner and a pillar; the robot turned by 50 deg sees the same contour, rotated.
    wx, wy = _wall(x=2.0, half=1.5)
    cx = np.round(np.arange(2.0, -1.0, -0.05), 10)
    lx, ly = np.concatenate([wx, cx]), np.concatenate([wy, np.full_like(cx, 1.5)])
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    px, py = np.concatenate([lx, 0.8 + 0.1 * np.cos(t)]), np.concatenate([ly, -0.5 + 0.1 * np.sin(t)])
    order = np.argsort(np.arctan2(py, px))
    px, py = px[order], py[order]
    a = np.deg2rad(50.0)
    rx, ry = np.cos(a) * px - np.sin(a) * py, np.sin(a) * px + np.cos(a) * py
    D0, D1 = shape_contexts(px, py, _cfg()), shape_contexts(rx, ry, _cfg())
    assert len(D0) > 5
    np.testing.assert_allclose(D0, D1, atol=1e-6)  # sqrt of a ~1e-16 share of a sample: 1e-8


def test_a_doorway_breaks_the_contour_and_shows_as_a_hole():
    px, py = _wall(half=1.0)
    door = np.abs(py) < 0.4  # 0.8 m wide: more than shape_gap (0.6 m)
    D = shape_contexts(px[~door], py[~door], _cfg())
    # Two pieces of 0.6 m, 7 samples each; key points at samples 0 and 5 of each piece:
    # y = -1.0, -0.5, 0.4, 0.9.
    assert len(D) == 4
    edge = D[2].reshape(3, 12)  # the key point at the doorway's far jamb, (2, 0.4)
    # Along its own piece (+y, sector 9): samples 0.1 ... 0.6 m away, split by ring as on a
    # straight wall: ring 0 gets 2 samples, ring 1 2 + 22/17, ring 2 12/17.
    np.testing.assert_allclose(edge[:, 9], np.sqrt(np.array([2, 2 + 22 / 17, 12 / 17]) * 0.1), atol=1e-9)
    # Across the doorway (-y, sector 3) nothing nearer than 0.8 m: the hole is in the
    # descriptor.  y = -0.4 (0.8 m: 1/17 to ring 1), -0.5 and -0.6 (ring 2); -0.7 is past 1.05 m.
    np.testing.assert_allclose(edge[:, 3], np.sqrt(np.array([0, 1 / 17, 2 + 16 / 17]) * 0.1), atol=1e-9)


def test_extraction_stores_every_scans_shape_contexts_in_its_ragged_layout():
    angles = np.deg2rad(np.linspace(-90, 90, 181))
    wall = 2.0 / np.maximum(np.cos(angles), 1e-3)  # the wall at x = 2 m, out of range at the sides
    ranges = np.stack([wall, np.full_like(wall, 100.0)])  # the second scan has no return
    out = extract_laser_features(ranges, angles, 81.0, section_defaults("extract.laser", {}))
    rows = shape_vectors(out)
    assert len(rows) == 2 and len(rows[1]) == 0 and len(rows[0]) > 10
    assert out["shape"].dtype == np.float32 and out["shape"].shape[1] == 5 * 12  # the default grid
    assert list(out["shape_offsets"]) == [0, len(rows[0]), len(rows[0])]


def test_bad_shape_radii_are_one_config_error():
    cfg = _cfg(shape_radii=[1.0, 0.5])
    ranges = np.full((1, 181), 2.0)
    with pytest.raises(ConfigError, match="shape_radii"):
        extract_laser_features(ranges, np.deg2rad(np.linspace(-90, 90, 181)), 81.0, cfg)


def test_vocabulary_bits_set_the_nearest_word_of_every_vocabulary():
    db = {"centres": np.array([[0, 0], [10, 0], [0, 5]], np.float32), "sizes": np.array([2, 1])}
    views = [np.array([[1.0, 0.0]]), np.array([[9.0, 0.0], [0.0, 1.0]]), np.zeros((0, 2))]
    B = vocabulary_bits(db, views)
    assert sp.issparse(B) and B.dtype == bool
    assert B.toarray().tolist() == [[True, False, True], [True, True, True], [False, False, False]]


def test_vocabularies_are_fitted_each_with_its_own_seeding_and_on_a_capped_sample():
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal(c, 0.1, (200, 2)) for c in ((0, 0), (5, 0), (0, 5))])
    views = [X[i : i + 10] for i in range(0, len(X), 10)]
    db = fit_vocabularies(views, {"words": 3, "vocabularies": 2, "fit_max_descriptors": 10_000}, seed=1)
    assert db["sizes"].tolist() == [3, 3] and db["centres"].shape == (6, 2)
    for v in range(2):
        c = db["centres"][3 * v : 3 * v + 3]
        assert sorted(np.round(c).astype(int).tolist()) == [[0, 0], [0, 5], [5, 0]]
    # Two descriptors of one cluster share their word in both vocabularies.
    B = vocabulary_bits(db, [X[:1], X[1:2]]).toarray()
    assert (B[0] == B[1]).all() and B[0].sum() == 2
    capped = fit_vocabularies(views, {"words": 50, "vocabularies": 1, "fit_max_descriptors": 20}, seed=0)
    assert capped["sizes"].tolist() == [20]  # k is capped by the sample's size
    np.testing.assert_array_equal(kmeans(X, 3, seed=4), kmeans(X, 3, seed=4))


def test_vocabulary_errors_are_one_line_each():
    with pytest.raises(DataError, match="no reference descriptors"):
        fit_vocabularies([np.zeros((0, 2))], {"words": 3, "vocabularies": 1, "fit_max_descriptors": 10})
    with pytest.raises(ConfigError, match="words"):
        fit_vocabularies([np.ones((4, 2))], {"words": 0, "vocabularies": 1, "fit_max_descriptors": 10})
    with pytest.raises(DataError, match="malformed"):
        vocabulary_bits({"centres": np.zeros((3, 2)), "sizes": np.array([2])}, [np.zeros((1, 2))])
