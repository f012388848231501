"""Tests of the Algorithm 1 feature database, matching, presence bits and pruning."""

import cv2
import numpy as np
import pytest
from scipy.spatial.distance import cdist

from bmmplace.errors import ConfigError, DataError
from bmmplace.features.featuredb import FeatureDatabase, binarise_descriptors
from conftest import CAMPUS


def literal_algorithm1(batches, match_distance, ratio):
    """Algorithm 1 written plainly: per frame, exact search of the entries so far, then insert."""
    entries, ids = [], []
    for frame in batches:
        e = np.asarray(entries, float).reshape(-1, frame.shape[1])
        d = cdist(frame.astype(float), e) if len(e) else np.full((len(frame), 0), np.inf)
        out = np.empty(len(frame), np.int64)
        fresh = []
        for j in range(len(frame)):
            order = np.argsort(d[j], kind="stable")
            d1 = d[j, order[0]] if len(order) else np.inf
            d2 = d[j, order[1]] if len(order) > 1 else np.inf
            if d1 < match_distance and d1 < ratio * d2:
                out[j] = order[0]
            else:
                out[j] = len(entries) + len(fresh)
                fresh.append(frame[j])
        entries.extend(fresh)
        ids.append(out)
    return np.asarray(entries), ids


def clustered_frames(seed, n_frames=30, per_frame=25, d=16, n_centres=60, spread=0.15):
    """Frames drawn around shared centres, so descriptors recur across frames like SIFT keys."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_centres, d)) * 3
    frames = []
    for _ in range(n_frames):
        c = rng.integers(0, n_centres, per_frame)
        frames.append((centres[c] + rng.normal(size=(per_frame, d)) * spread).astype(np.float32))
    return frames


@pytest.mark.parametrize("block_size", [1, 40, 10_000])
@pytest.mark.parametrize("ratio", [0.8, 1.0])
@pytest.mark.parametrize("index", ["auto", "exact"])
def test_build_equals_literal_algorithm(block_size, ratio, index):
    frames = clustered_frames(1)
    entries, ids = literal_algorithm1(frames, 1.5, ratio)
    # index_buffer=50: in 16-d, exact search runs on several exact KD-tree levels.
    db = FeatureDatabase(1.5, ratio, block_size=block_size, index=index, index_buffer=50)
    got = db.build(frames)
    assert len(db.entries_) == len(entries)
    np.testing.assert_allclose(db.entries_, entries, rtol=0, atol=1e-6)
    for a, b in zip(got, ids):
        np.testing.assert_array_equal(a, b)
    # Aliases are counted: every descriptor is its entry's creator or one of its aliases.
    assert db.alias_counts_.sum() + len(db.entries_) == sum(len(f) for f in frames)
    assert db.alias_counts_.max() > 0
    np.testing.assert_array_equal(db.alias_counts_ + 1, np.bincount(np.concatenate(ids)))


def test_same_frame_descriptors_never_alias_each_other():
    x = np.array([[0.0, 0.0], [0.01, 0.0]], np.float32)
    db = FeatureDatabase(1.0, 1.0)
    ids = db.build([x, x[:1]])
    assert ids[0].tolist() == [0, 1]  # two entries, although 0.01 apart
    assert ids[1].tolist() == [0]  # the next frame's copy is an alias of entry 0


def test_ratio_test_rejects_ambiguous_matches():
    frame0 = np.array([[0.0, 0.0], [2.0, 0.0]])
    db = FeatureDatabase(5.0, 0.8)
    ids = db.build([frame0, np.array([[1.0, 0.0], [0.1, 0.0]])])
    assert ids[1][0] == 2  # equidistant from both entries: new entry
    assert ids[1][1] == 0  # clearly nearest entry 0: alias


def test_match_uses_the_same_rule_and_never_adds_entries():
    frames = clustered_frames(2)
    db = FeatureDatabase(1.5, 0.8)
    db.build(frames)
    n = len(db.entries_)
    work = clustered_frames(3, n_frames=3)
    got = db.match(np.concatenate(work))
    assert len(db.entries_) == n
    # Reference: extend the literal algorithm by one frame, look at which queries alias.
    entries = db.entries_.astype(float)
    d = np.sqrt(((np.concatenate(work)[:, None].astype(float) - entries[None]) ** 2).sum(-1))
    s = np.sort(d, axis=1)
    want = np.where((s[:, 0] < 1.5) & (s[:, 0] < 0.8 * s[:, 1]), d.argmin(axis=1), -1)
    np.testing.assert_array_equal(got, want)
    far = db.match(np.full((2, 16), 1e3, np.float32))
    assert far.tolist() == [-1, -1]


def test_round_trip_through_arrays():
    frames = clustered_frames(4)
    db = FeatureDatabase(1.5, 0.8)
    db.build(frames)
    again = FeatureDatabase.from_arrays(db.to_arrays())
    q = np.concatenate(clustered_frames(5, n_frames=2))
    np.testing.assert_array_equal(again.match(q), db.match(q))


def test_noise_is_seeded():
    frames = clustered_frames(6)
    runs = [FeatureDatabase(1.5, 0.8, seed=s, noise=0.004).build(frames) for s in (7, 7, 8)]
    for a, b in zip(runs[0], runs[1]):
        np.testing.assert_array_equal(a, b)


def test_bad_parameters_are_config_errors():
    with pytest.raises(ConfigError, match="match_distance"):
        FeatureDatabase(0.0)
    with pytest.raises(ConfigError, match="ratio"):
        FeatureDatabase(1.0, 1.5)
    with pytest.raises(ConfigError, match="min_views"):
        binarise_descriptors([], [], {"min_views": 0})
    with pytest.raises(ConfigError, match="index must be one of"):
        FeatureDatabase(1.0, index="kdtree")
    with pytest.raises(ConfigError, match="flann_checks"):
        binarise_descriptors([], [], {"flann_checks": 0})
    with pytest.raises(DataError, match="different dimensions"):
        FeatureDatabase(1.0).build([np.zeros((2, 3)), np.zeros((2, 4))])


def cfg(**kw):
    c = {"match_distance": 1.5, "ratio": 0.8, "min_views": 1, "max_view_fraction": 1.0, "pca_dim": None}
    c.update(kw)
    return c


def test_binarise_bits_follow_the_build_and_working_views_add_nothing():
    ref = clustered_frames(7)
    work = clustered_frames(8, n_frames=5)
    ref.insert(3, np.zeros((0, 16), np.float32))  # an image with no keypoints
    bits = binarise_descriptors(ref, work, cfg())
    db = FeatureDatabase(1.5, 0.8)
    ids = db.build(ref)
    assert bits.reference.shape == (len(ref), len(db.entries_))
    assert bits.working.shape == (5, len(db.entries_))
    assert bits.reference[3].nnz == 0
    for v, i in enumerate(ids):
        assert sorted(bits.reference[v].indices) == sorted(set(i.tolist()))
    m = db.match(work[0])
    assert sorted(bits.working[0].indices) == sorted(set(m[m >= 0].tolist()))
    assert bits.info["n_entries"] == len(db.entries_) and bits.info["n_pruned"] == 0
    # Same seed, same result.
    again = binarise_descriptors(ref, work, cfg())
    assert (again.reference != bits.reference).nnz == 0 and (again.working != bits.working).nnz == 0


def test_pruning_drops_rare_and_stop_word_entries():
    ref = clustered_frames(9)
    full = binarise_descriptors(ref, ref[:2], cfg())
    counts = full.database["view_counts"]
    pruned = binarise_descriptors(ref, ref[:2], cfg(min_views=2, max_view_fraction=0.3))
    keep = (counts >= 2) & (counts <= 0.3 * len(ref))
    np.testing.assert_array_equal(pruned.database["kept"], np.flatnonzero(keep))
    assert pruned.reference.shape[1] == keep.sum() and pruned.info["n_pruned"] == (~keep).sum()
    assert 0 < keep.sum() < len(counts)
    np.testing.assert_array_equal(pruned.reference.toarray(), full.reference.toarray()[:, keep])


def test_pca_projection_is_stored_and_used():
    ref = clustered_frames(10, d=32)
    bits = binarise_descriptors(ref, ref[:3], cfg(pca_dim=8))
    db = bits.database
    assert db["pca_components"].shape == (8, 32) and db["entries"].shape[1] == 8
    assert int(db["pca_dim"]) == 8 and bits.info["pca_variance_kept"] > 0.5
    with pytest.raises(ConfigError, match="pca_dim"):
        binarise_descriptors(ref, [], cfg(pca_dim=64))


def test_hu_like_low_dimensional_float64_vectors():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(20, 7))
    frames = [base[rng.integers(0, 20, 4)] + rng.normal(size=(4, 7)) * 1e-3 for _ in range(40)]
    entries, ids = literal_algorithm1(frames, 0.05, 0.8)
    db = FeatureDatabase(0.05, 0.8)
    got = db.build(frames)
    assert db.entries_.dtype == np.float64 and len(db.entries_) == len(entries)
    for a, b in zip(got, ids):
        np.testing.assert_array_equal(a, b)


def test_hu_like_vectors_on_exact_kdtree_levels_and_auto_stays_exact():
    rng = np.random.default_rng(1)
    base = rng.normal(size=(60, 7))
    frames = [base[rng.integers(0, 60, 6)] + rng.normal(size=(6, 7)) * 0.02 for _ in range(120)]
    entries, ids = literal_algorithm1(frames, 0.1, 0.8)
    # auto_threshold=0: any N is "large", yet 7-d vectors stay exact (KD-tree levels).
    db = FeatureDatabase(0.1, 0.8, index="auto", auto_threshold=0, index_buffer=16, block_size=30)
    got = db.build(frames)
    assert db.index_used_ == "exact" and len(db.entries_) == len(entries) > 100
    for a, b in zip(got, ids):
        np.testing.assert_array_equal(a, b)
    assert FeatureDatabase(1.0, auto_threshold=10).resolve_index(11, 128) == "flann"
    assert FeatureDatabase(1.0, auto_threshold=10).resolve_index(9, 128) == "exact"


def augmented_sift(n_photos=12, per_photo=4, seed=0):
    """Real SIFT frames: campus photos, each seen several times rotated, scaled and cropped."""
    from bmmplace.features.vision import list_images

    if not CAMPUS.is_dir():
        pytest.skip("campus photos absent (../shared/datasets)")
    rng = np.random.default_rng(seed)
    sift = cv2.SIFT_create(nfeatures=150)
    frames = []
    for p in list_images(CAMPUS)[:n_photos]:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2))
        h, w = img.shape
        for _ in range(per_photo):
            m = cv2.getRotationMatrix2D((w / 2, h / 2), rng.uniform(-20, 20), rng.uniform(0.7, 1.1))
            warped = cv2.warpAffine(img, m, (w, h), borderMode=cv2.BORDER_REFLECT)
            _, d = sift.detectAndCompute(warped[: int(h * 0.9), : int(w * 0.9)], None)
            frames.append(d.astype(np.float32))
    return frames


def creators(ids):
    """Per descriptor, the index of the descriptor that created its entry (numbering-free)."""
    flat = np.concatenate(ids)
    first = np.full(flat.max() + 1, -1, np.int64)
    first[flat[::-1]] = np.arange(len(flat))[::-1]
    return first[flat]


# Real SIFT from the campus photos (seconds of feature extraction): `make test` only; the literal
# comparisons above run on synthetic descriptors in the fast suite too.
@pytest.fixture(scope="module")
def real_sift():
    frames = augmented_sift()
    entries, ids = literal_algorithm1(frames, 250.0, 0.8)
    return frames, entries, ids


@pytest.mark.slow
def test_exact_equals_literal_on_real_sift(real_sift):
    frames, entries, ids = real_sift
    db = FeatureDatabase(250.0, 0.8, index="exact", block_size=1000)
    got = db.build(frames)
    assert len(db.entries_) == len(entries) and db.index_used_ == "exact"
    for a, b in zip(got, ids):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_flann_agrees_with_literal_on_real_sift(real_sift):
    frames, entries, ids = real_sift
    n = sum(map(len, frames))
    # A small buffer so that most entries are found through several FLANN levels.
    db = FeatureDatabase(250.0, 0.8, index="flann", block_size=1000, index_buffer=400)
    got = db.build(frames)
    assert db.index_used_ == "flann" and n > 4000 and len(entries) < 0.8 * n
    # Tolerances stated in bmmplace/default.yaml and scripts/bench_vision.py: entries within
    # 1 % of the literal algorithm's, and few descriptors on a different entry.
    assert abs(len(db.entries_) - len(entries)) <= 0.01 * len(entries)
    assert np.mean(creators(got) != creators(ids)) < 0.03
    # Working views never add entries, and flann matching agrees with exact matching.
    work = augmented_sift(n_photos=3, per_photo=1, seed=5)
    q = np.concatenate(work)
    before = db.entries_.copy()
    m = db.match(q)
    np.testing.assert_array_equal(db.entries_, before)
    exact = FeatureDatabase.from_arrays({**db.to_arrays(), "index": np.bytes_(b"exact")})
    assert exact.index_used_ == "exact"
    me = exact.match(q)
    assert (m >= 0).sum() > 50 and np.mean(m != me) < 0.03
    # Same seed, same database and ids; a stored flann database matches the same way.
    again = FeatureDatabase(250.0, 0.8, index="flann", block_size=1000, index_buffer=400)
    for a, b in zip(again.build(frames), got):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(FeatureDatabase.from_arrays(db.to_arrays()).match(q), m)


@pytest.mark.slow
def test_binarise_descriptors_with_flann_index_is_reproducible(real_sift):
    frames = real_sift[0]
    c = cfg(match_distance=250.0, index="flann", index_buffer=400, block_size=1000)
    a = binarise_descriptors(frames, frames[:3], c, seed=3)
    b = binarise_descriptors(frames, frames[:3], c, seed=3)
    assert a.info["index"] == "flann" and a.database["index"] == b"flann"
    assert (a.reference != b.reference).nnz == 0 and (a.working != b.working).nnz == 0
    np.testing.assert_array_equal(a.database["entries"], b.database["entries"])


def test_ratio_distinct_lets_a_near_duplicate_entry_not_silence_a_working_match():
    # Frame 0 records one feature twice (e0, e1: 0.4 apart, one frame never matches itself),
    # frame 1 two distinct features (e2, e3: 2.0 apart, more than match_distance).
    frames = [np.array([[0.0, 0.0], [0.4, 0.0]]), np.array([[5.0, 0.0], [5.0, 2.0]])]
    queries = np.array([[0.2, 0.5], [5.0, 1.0], [0.0, 0.05]])
    plain = FeatureDatabase(1.5, 0.8)
    plain.build(frames)
    assert len(plain.entries_) == 4
    # Equidistant from the two copies: Lowe's test rejects it; between two distinct features: too.
    np.testing.assert_array_equal(plain.match(queries), [-1, -1, 0])
    distinct = FeatureDatabase(1.5, 0.8, ratio_distinct=True)
    distinct.build(frames)
    np.testing.assert_array_equal(distinct.entries_, plain.entries_)  # the build is Algorithm 1 as is
    ids = distinct.match(queries)
    assert ids[0] in (0, 1) and ids[1] == -1 and ids[2] == 0
    again = FeatureDatabase.from_arrays(distinct.to_arrays())
    np.testing.assert_array_equal(again.match(queries), ids)


@pytest.mark.parametrize(
    "dtype, kw",
    [
        (np.float32, {"index_buffer": 50, "block_size": 40}),  # 16-d: exact KD-tree levels
        (np.float32, {"index": "flann", "index_buffer": 50, "block_size": 40}),
        (np.float64, {"noise": 0.004, "block_size": 1}),
    ],
)
def test_build_reads_rows_stored_in_the_file_a_block_at_a_time(tmp_path, dtype, kw):
    # The descriptors as binarise hands them over (a Ragged over the open features.h5 dataset)
    # give the database of the frames in memory, without being read into one array.
    import h5py

    from bmmplace import schema

    frames = [f.astype(dtype) for f in clustered_frames(3, n_frames=40)]
    frames[5] = frames[5][:0]  # a frame without descriptors
    want = FeatureDatabase(1.5, 0.8, seed=3, **kw)
    want_ids = want.build(frames)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        schema.write_ragged(f, "descriptors", frames, 16, dtype)
    with h5py.File(tmp_path / "f.h5", "r") as f:
        stored = schema.read_ragged(f, "descriptors", lazy=True)
        assert not isinstance(stored.data, np.ndarray)
        got = FeatureDatabase(1.5, 0.8, seed=3, **kw)
        got_ids = got.build(stored)
    assert got.entries_.dtype == want.entries_.dtype == dtype and got.entries_.flags.owndata
    np.testing.assert_array_equal(got.entries_, want.entries_)
    np.testing.assert_array_equal(got.alias_counts_, want.alias_counts_)
    np.testing.assert_array_equal(got.center_, want.center_)
    assert len(got_ids) == len(want_ids) == 40
    for a, b in zip(got_ids, want_ids):
        np.testing.assert_array_equal(a, b)
    assert 0 < len(want.entries_) < sum(len(f) for f in frames)  # some descriptors matched


def test_stored_rows_with_nan_are_a_data_error(tmp_path):
    import h5py

    from bmmplace import schema

    frames = clustered_frames(4, n_frames=5)
    frames[3][2, 7] = np.nan
    with h5py.File(tmp_path / "f.h5", "w") as f:
        schema.write_ragged(f, "descriptors", frames, 16, np.float32)
    with h5py.File(tmp_path / "f.h5", "r") as f, pytest.raises(DataError, match="NaN"):
        FeatureDatabase(1.5, 0.8).build(schema.read_ragged(f, "descriptors", lazy=True))
