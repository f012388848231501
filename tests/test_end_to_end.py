"""End to end: the whole pipeline on a slice of the real Intel log and on the shipped sample."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from bmmplace import schema
from bmmplace.cli import cli
from conftest import INTEL, SAMPLE, need

# Whole runs on a real log and on the 2 x 120-view sample: minutes, not seconds (`make test-fast` skips them).
pytestmark = pytest.mark.slow

METRIC_KEYS = (
    "recall_at_1",
    "auc_pr",
    "recall_at_100_precision",
    "n_queries",
    "n_queries_with_match",
    "n_places",
    "radius_m",
)


def _run(args):
    res = CliRunner().invoke(cli, ["run", *args])
    assert res.exit_code == 0, res.output
    return res


def test_intel_slice(tmp_path):
    run = tmp_path / "intel"
    _run(
        [
            "-c",
            "configs/laser-log.yaml",
            "--set",
            f"dataset.path={need(INTEL)}",
            "--set",
            "dataset.max_views=300",
            "-o",
            str(run),
        ]
    )
    m = json.loads((run / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in m
    assert m["n_queries"] == 150 and m["n_places"] == 150 and m["radius_m"] == 3.0
    with schema.open_artifact(run / "matches.h5", "matches") as f:
        logp = f["log_posterior"][()]
        assert logp.shape == (150, 150)
        np.testing.assert_allclose(np.exp(logp).sum(axis=1), 1.0, rtol=1e-6)
        assert f["query_ids"].asstr()[0] == "150"
        best = f["best_place"][()]
        conf = f["confidence"][()]
        # The laser log's sequence prior (match.prior auto) verified each view's 20 best places
        # by their submaps' overlap, and the match takes a verified place.
        assert f.attrs["prior_used"] == "sequence"
        ov, cand = f["extra/verify_overlap"][()], f["extra/verify_candidates"][()]
        assert ov.shape == cand.shape == (150, 20)
        assert np.all(ov <= 1.0) and ov.max() > 0.3
        # Each verified score went to the candidate or a view of its submap (within 5 of it).
        moved = np.abs(f["extra/verify_place"][()] - cand)
        assert moved.max() <= 5
    with schema.open_artifact(run / "fim.h5", "fim") as f:
        assert set(f["sensor"].asstr()[()]) == {"laser"}
        assert {"lines", "boundary", "hu", "ranges"} <= set(f["feature_type"].asstr()[()])
        place_poses = f["place_poses"][()]
    # The confidence: the posterior mass of the places within 3 m of the best one.
    near = np.linalg.norm(place_poses[best][:, None, :2] - place_poses[None, :, :2], axis=2) <= 3.0
    np.testing.assert_allclose(conf, (np.exp(logp) * near).sum(axis=1), rtol=1e-9)
    assert np.all(conf >= np.exp(logp[np.arange(150), best]) - 1e-12)
    with schema.open_artifact(run / "features.h5", "features") as f:
        np.testing.assert_array_equal(place_poses, f["reference/poses"][()])  # the reference poses
    with schema.open_artifact(run / "model.h5", "model") as f:
        assert f["calibration/truth"].asstr()[0] == "poses"  # train-em calibrated by them
    # Laser place recognition on real scans is far better than chance (1 / 150).
    assert m["recall_at_1"] > 0.15


def test_shipped_sample(tmp_path):
    need(SAMPLE)
    run = tmp_path / "sample"
    _run(["-c", "configs/sample.yaml", "-o", str(run)])
    m = json.loads((run / "metrics.json").read_text())
    with schema.open_artifact(run / "fim.h5", "fim") as f:
        assert set(f["sensor"].asstr()[()]) == {"camera1", "camera2", "laser"}
    assert m["n_queries_with_match"] > 0
    assert m["recall_at_1"] > 0.5
