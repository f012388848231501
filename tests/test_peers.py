"""Raw-data peers against cases worked out by hand; ``match.prior: auto``; the peers in a run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from bmmplace import config
from bmmplace.cli import cli
from bmmplace.errors import ConfigError
from bmmplace.evaluation import peers
from bmmplace.stages.match import match_config, resolve_prior, time_ordered
from conftest import CAMPUS, INTEL, need

# --------------------------------------------------------------------------- SAD


def _halves(top: float, bottom: float) -> np.ndarray:
    """A 24×32 image whose every 4×4 patch has ``top`` in its upper two rows, ``bottom`` below."""
    patch = np.array([[top] * 4, [top] * 4, [bottom] * 4, [bottom] * 4])
    return np.tile(patch, (6, 8))


def test_sad_thumbnail_normalises_each_patch():
    # A patch of eight 0s and eight 2s: mean 1, standard deviation 1 -> -1 above, +1 below.
    t = peers.sad_thumbnail(_halves(0.0, 2.0)).reshape(24, 32)
    assert np.allclose(t[0::4], -1) and np.allclose(t[1::4], -1)
    assert np.allclose(t[2::4], 1) and np.allclose(t[3::4], 1)
    # A flat patch has no contrast: zeros, not a division by zero.
    assert np.allclose(peers.sad_thumbnail(np.full((24, 32), 7.0)), 0.0)
    # Area shrinking of a 2x nearest-neighbour enlargement gives back the same thumbnail.
    big = np.kron(_halves(0.0, 2.0), np.ones((2, 2)))
    assert np.allclose(peers.sad_thumbnail(big), peers.sad_thumbnail(_halves(0.0, 2.0)))


def test_sad_two_places_by_hand():
    a, b, flat = _halves(0.0, 2.0), _halves(2.0, 0.0), np.full((24, 32), 5.0)
    ref = [peers.sad_thumbnail(a), peers.sad_thumbnail(b)]
    # Working view 0: place 0 under other brightness and contrast; view 1: a flat image.
    work = [peers.sad_thumbnail(10 * a + 5), peers.sad_thumbnail(flat)]
    s = peers.sad_scores(ref, work)
    # |(-1,+1) - (-1,+1)| = 0, |(-1,+1) - (+1,-1)| = 2, |(±1) - 0| = 1 at every pixel.
    np.testing.assert_allclose(s, [[0.0, -2.0], [-1.0, -1.0]])


# --------------------------------------------------------------------------- BoW


def test_kmeans_finds_separated_clusters_and_caps_k():
    rng = np.random.default_rng(1)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    X = np.concatenate([c + 0.1 * rng.standard_normal((30, 2)) for c in centres])
    found = peers.kmeans(X, 3, seed=0)
    assert np.allclose(np.sort(found, axis=0), np.sort(centres, axis=0), atol=0.1)
    assert np.array_equal(found, peers.kmeans(X, 3, seed=0))  # seeded
    assert len(peers.kmeans(X[:2], 500)) == 2  # at most one word per descriptor


def test_bow_tfidf_cosine_by_hand():
    vocab = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])  # words a, b, c
    a, b, c = vocab + 0.2
    ref = [np.array([a, a, b]), np.array([b, c]), np.array([c, c])]
    work = [np.array([a, b]), np.zeros((0, 2))]
    s = peers.bow_scores(ref, work, vocabulary=vocab)
    # N = 3 reference views; a is in 1 of them, b in 2, c in 2.
    ia, ib, ic = math.log(3), math.log(1.5), math.log(1.5)
    vq = np.array([ia / 2, ib / 2, 0])
    vr = [np.array([2 * ia / 3, ib / 3, 0]), np.array([0, ib / 2, ic / 2]), np.array([0, 0, ic])]
    cos = [vq @ v / np.linalg.norm(vq) / np.linalg.norm(v) for v in vr]
    np.testing.assert_allclose(s[0], cos)
    assert s[0, 0] > s[0, 1] > s[0, 2] == 0.0
    np.testing.assert_allclose(s[1], 0.0)  # a view without descriptors


# --------------------------------------------------------------------------- Scan Context


def test_scan_context_cells_by_hand():
    angles = np.deg2rad(np.arange(8) * 45.0)  # 360°, 8 beams: two per sector
    ranges = np.array([[1.2, 1.7, 3.2, 10.0, 0.0, 5.0, 2.5, 0.5]])  # 10.0 = no return
    sc = peers.scan_context(ranges, angles, np.array([10.0]), n_rings=4, n_sectors=4, max_radius=4.0)
    want = np.zeros((4, 4))
    want[1, 0] = 1.7  # beams 0, 1 (0°, 45°) in ring 1: the larger range
    want[3, 1] = 3.2  # beam 2; beam 3 is a no-return
    # sector 2: beam 4 reads 0 (invalid), beam 5 lies beyond 4 m; sector 3: beams 6 and 7
    want[2, 3], want[0, 3] = 2.5, 0.5
    np.testing.assert_allclose(sc[0], want)


def test_scancontext_distance_and_shift_by_hand():
    q = np.array([[1, 0, 1], [0, 1, 1]], float)  # 2 rings × 3 sectors: columns (1,0) (0,1) (1,1)
    c = np.roll(q, 1, axis=1)  # the same place seen from another heading
    d = np.array([[1, 1, 0], [0, 0, 0]], float)  # columns (1,0) (1,0) (0,0)
    s = peers.scancontext_scores(np.stack([c, d]), q[None])
    assert s[0, 0] == pytest.approx(0.0, abs=1e-6)  # shift 1 aligns c with q exactly
    # d, shift 1: columns (1,0) (0,0) (1,0); sectors 0 and 2 occupied in both: cos 1 and 1/√2.
    assert s[0, 1] == pytest.approx(-(1 - (1 + 1 / math.sqrt(2)) / 2), abs=1e-6)


def test_scancontext_finds_a_rotated_scan():
    rng = np.random.default_rng(3)
    angles = np.deg2rad(np.arange(360.0))  # a 360° scan, 6 beams per sector
    place = 2 + 15 * rng.random(360)
    other = 2 + 15 * rng.random(360)
    rotated = np.roll(place, 42)  # 42° = 7 sectors of 6°
    ref = peers.scan_context(np.stack([other, place]), angles, np.full(2, 80.0))
    work = peers.scan_context(rotated[None], angles, np.full(1, 80.0))
    s = peers.scancontext_scores(ref, work)
    assert s[0, 1] == pytest.approx(0.0, abs=1e-6) and s[0, 0] < -0.1


# --------------------------------------------------------------------------- histograms


def test_range_hist_l1_by_hand():
    ref = np.array([[0.5, 0.5, 0.0], [0.0, 0.2, 0.8]])
    work = np.array([[0.5, 0.3, 0.2]])
    np.testing.assert_allclose(peers.range_hist_scores(ref, work), [[-0.4, -1.2]])


def test_d2_three_scans_by_hand():
    four = np.deg2rad([0.0, 90.0, 180.0, 270.0])
    A = np.array([1.0, 1.0, 1.0, 1.0])  # every 2nd return: (1,0), (-1,0): one pair, 2 m -> bin 4
    B = np.array([1.0, 5.0, 3.0, 5.0])  # (1,0), (-3,0): 4 m -> bin 8
    h = peers.d2_histogram(np.stack([A, B]), four, np.array([80.0, 80.0]))
    want = np.zeros((2, 40))
    want[0, 4] = want[1, 8] = 1.0
    np.testing.assert_allclose(h, want)
    # Eight beams at 45°: no-returns (80), a zero and a return beyond 20 m are no end points; valid
    # returns 1, 3, 5, 6, 7 -> every 2nd: beams 1, 5, 7 at 45°, 225°, 315° on the unit circle.
    eight = np.deg2rad(np.arange(8) * 45.0)
    C = np.array([80.0, 1.0, 30.0, 1.0, 0.0, 1.0, 1.0, 1.0])
    hc = peers.d2_histogram(C[None], eight, np.array([80.0]))[0]
    want_c = np.zeros(40)
    want_c[4] = 1 / 3  # beams 1-5: 2 m
    want_c[2] = 2 / 3  # beams 1-7 and 5-7: √2 m
    np.testing.assert_allclose(hc, want_c)
    # Two end points 30 m apart (15 m each side): their one pair lies beyond the bins -> 0.
    far = peers.d2_histogram(np.array([[15.0, 80.0, 15.0, 80.0]]), four, np.array([80.0]))
    np.testing.assert_allclose(far, 0.0)
    # A pair beyond 20 m is left out of the normalisation: beams 0, 2, 4 at (1,0), (0,1), (-19.5,0) -> √2 m and
    # 20.5 m (dropped) from the first, 19.53 m (bin 39) from the second: shares 1/2, 1/2.
    six = np.deg2rad([0.0, 45.0, 90.0, 135.0, 180.0, 225.0])
    hf = peers.d2_histogram(np.array([[1.0, 1.0, 1.0, 1.0, 19.5, 1.0]]), six, np.array([80.0]))[0]
    want_f = np.zeros(40)
    want_f[2] = want_f[39] = 0.5
    np.testing.assert_allclose(hf, want_f)
    # C against A: |1/3 - 1| + 2/3 = 4/3; against B: 1 + 1/3 + 2/3 = 2.
    np.testing.assert_allclose(peers.d2_scores(h, hc[None]), [[-4 / 3, -2.0]])


def test_d2_is_heading_invariant():
    rng = np.random.default_rng(0)
    angles = np.deg2rad(np.arange(0.0, 360.0, 1.0))
    r = 1 + 10 * rng.random(360)
    a = peers.d2_histogram(r[None], angles, np.array([80.0]))
    b = peers.d2_histogram(np.roll(r, 90)[None], angles, np.array([80.0]))  # same returns, turned 90°
    np.testing.assert_allclose(a, b)


# --------------------------------------------------------------------------- SeqSLAM


def test_seqslam_line_search_by_hand():
    # 4 working views × 5 places: the route runs along place = view + 1 (difference 0), everything
    # else differs by 1, except a look-alike of view 3 at place 2.
    D = np.ones((4, 5))
    for q in range(4):
        D[q, q + 1] = 0.0
    D[3, 2] = 0.0
    s = peers.seqslam_scores(D, length=3, velocities=(1.0,))
    # View 3, place 4: cells (3,4) (2,3) (1,2) all 0.  Place 2: (3,2)=0, (2,1)=1, (1,0)=1 -> 2/3.
    assert s[3, 4] == pytest.approx(0.0) and s[3, 2] == pytest.approx(-2 / 3)
    # Place 1: (3,1)=1, (2,0)=1, (1,-1) lies outside -> mean of the two inside: 1.
    assert s[3, 1] == pytest.approx(-1.0)
    # View 0 has no earlier views: the line is its own cell.
    np.testing.assert_allclose(s[0], -D[0])
    # View 1, place 2: (1,2)=0, (0,1)=0.
    assert s[1, 2] == pytest.approx(0.0)
    assert np.argmax(s[3]) == 4 and np.argmax(-D[3]) == 2  # the single view alone is fooled


def test_seqslam_takes_the_best_velocity():
    # A route at 1.2 places per view (rounded: offsets 0, 1, 2, 4, 5 ... over k = 0 … 4).
    n_q, n_p = 5, 12
    D = np.ones((n_q, n_p))
    T, j = 4, 10
    for k in range(5):
        D[T - k, j - int(np.rint(1.2 * k))] = 0.0
    s = peers.seqslam_scores(D, length=5)  # velocities 0.8 … 1.2
    s1 = peers.seqslam_scores(D, length=5, velocities=(1.0,))
    assert s[T, j] == pytest.approx(0.0) and s1[T, j] < -0.1


# --------------------------------------------------------------------------- choice of peers


def test_applicable_and_checked_peers():
    assert peers.applicable_peers(True, True, False, False) == ["sad", "bow"]
    assert peers.applicable_peers(True, False, False, True) == ["sad", "seqslam"]
    assert peers.applicable_peers(False, False, True, True) == ["scancontext", "range-hist", "d2", "seqslam"]
    avail = peers.applicable_peers(False, False, True, True)
    assert peers.check_peers(None, avail) == avail
    assert peers.check_peers([], avail) == []
    with pytest.raises(ConfigError, match="sad"):
        peers.check_peers(["sad"], avail)
    with pytest.raises(ConfigError, match="not a peer"):
        peers.check_peers(["nope"], avail)
    assert (
        peers.best_peer(
            {
                "d2": {"recall_at_1": 0.5, "auc_pr": 0.1},
                "scancontext": {"recall_at_1": 0.6, "auc_pr": 0.0},
                "seqslam": {"recall_at_1": 0.9},
            }
        )
        == "scancontext"
    )


# --------------------------------------------------------------------------- match.prior auto


def _cfg(**dataset):
    cfg = config.defaults()
    cfg["dataset"].update(dataset)
    return cfg


def test_prior_auto_follows_the_data():
    assert config.defaults()["match"]["prior"] == "auto"
    assert resolve_prior(_cfg(kind="laser-log")) == "sequence"
    assert resolve_prior(_cfg(kind="sequences")) == "sequence"
    assert resolve_prior(_cfg(kind="image-folders")) == "uniform"
    assert resolve_prior(_cfg(kind="image-folders", ordered=True)) == "sequence"
    assert time_ordered(_cfg(kind="image-folders", ordered=True))
    for explicit in ("uniform", "sequence"):
        cfg = _cfg(kind="laser-log")
        cfg["match"]["prior"] = explicit
        assert resolve_prior(cfg) == explicit and match_config(cfg, 3)["prior"] == explicit
    assert match_config(_cfg(kind="image-folders"), 3)["prior"] == "uniform"
    with pytest.raises(ConfigError):
        config.load(sets=["match.prior=sometimes"])


@pytest.mark.slow  # a whole pipeline run
def test_run_records_prior_and_peers(tmp_path):
    run = tmp_path / "intel"
    base = [
        "run",
        "-q",
        "-c",
        "configs/laser-log.yaml",
        "--set",
        f"dataset.path={need(INTEL)}",
        "--set",
        "dataset.max_views=160",
        "-o",
        str(run),
    ]
    res = CliRunner().invoke(cli, base)
    assert res.exit_code == 0, res.output
    m = json.loads((run / "metrics.json").read_text())
    assert m["prior_used"] == "sequence"
    assert set(m["baselines"]) == {"scancontext", "range-hist", "d2", "seqslam"}
    for b in m["baselines"].values():
        assert set(b) >= {"recall_at_1", "recall_at_5", "auc_pr", "recall_at_100_precision"}
    assert m["baselines"]["seqslam"]["front_end"] in ("scancontext", "range-hist", "d2")
    assert m["baselines"]["d2"]["recall_at_1"] > 1 / 80  # far better than chance
    res = CliRunner().invoke(
        cli, base + ["--set", "match.prior=uniform", "--set", "evaluate.peers=[d2]", "--combinations"]
    )
    assert res.exit_code == 0, res.output
    m = json.loads((run / "metrics.json").read_text())
    assert m["prior_used"] == "uniform" and list(m["baselines"]) == ["d2"]
    table = (run / "combinations.csv").read_text()
    assert "d2 (raw data),peer" in table
    res = CliRunner().invoke(cli, base + ["--set", "evaluate.peers=[sad]"])
    assert res.exit_code != 0 and "Error:" in res.output and "sad" in res.output


@pytest.mark.slow
def test_image_run_has_image_peers(tmp_path):
    campus = need(CAMPUS)
    run = tmp_path / "campus"
    res = CliRunner().invoke(
        cli,
        [
            "run",
            "-q",
            "-c",
            "configs/image-folders.yaml",
            "--set",
            f"dataset.reference={campus}",
            "--set",
            f"dataset.working={campus / 'holdout'}",
            "--set",
            f"dataset.ground_truth={campus / 'ground_truth.csv'}",
            "-o",
            str(run),
        ],
    )
    assert res.exit_code == 0, res.output
    m = json.loads((run / "metrics.json").read_text())
    assert m["prior_used"] == "uniform"  # image folders are not ordered by default
    assert set(m["baselines"]) == {"sad", "bow"}
