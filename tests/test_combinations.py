"""Sensor combinations: the subset plan, and the table of a real (small) run."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from bmmplace import schema
from bmmplace.cli import cli
from bmmplace.errors import ConfigError
from bmmplace.evaluation.combinations import choose_queries, plan_subsets, read_combinations, subset_name
from conftest import CAMPUS, INTEL

LASER = ["laser/boundary", "laser/hu", "laser/lines", "laser/polar", "laser/ranges"]
# The blocks of the intel run below (polar on): the default laser blocks plus the D2 and pairs blocks.
RUN_LASER = [
    "laser/boundary",
    "laser/d2",
    "laser/hu",
    "laser/lines",
    "laser/pairs",
    "laser/polar",
    "laser/ranges",
    "laser/shape",
]
ALL = ["camera1/sift", "camera2/sift", *LASER]


# --------------------------------------------------------------------------- the plan


def test_auto_plan_for_two_cameras_and_a_laser():
    subs = plan_subsets(ALL)
    names = [s.name for s in subs]
    assert len(subs) == 19 == len({s.blocks for s in subs})
    # 1. every subset of the sensors (Fig. 6), the full set last
    for n in ("camera1", "camera2", "laser", "camera1 + camera2", "camera1 + laser", "camera2 + laser"):
        assert n in names
    assert subs[-1].name == "camera1 + camera2 + laser" and subs[-1].blocks == tuple(ALL)
    # 2. each laser type alone and all but one
    for b in LASER:
        assert (b,) in [s.blocks for s in subs]
        assert tuple(x for x in LASER if x != b) in [s.blocks for s in subs]
    # 3. the paper's laser, alone and with the cameras
    assert "laser/boundary+hu+lines" in names
    assert "camera1 + camera2 + laser/boundary+hu+lines" in names


def test_auto_plan_for_a_laser_log_and_for_one_camera():
    subs = plan_subsets(LASER)
    assert len(subs) == 12 and subs[-1].name == "laser"
    assert [s.name for s in plan_subsets(["camera1/sift"])] == ["camera1"]
    # Two laser types: no leave-one-out (it would repeat the singles); no paper types: no paper row.
    assert [s.name for s in plan_subsets(["laser/polar", "laser/ranges"])] == ["laser/polar", "laser/ranges", "laser"]


def test_explicit_units_give_every_subset():
    subs = plan_subsets(ALL, ["camera1", "laser/lines+laser/hu", "camera2/sift"])
    assert len(subs) == 7
    assert ("camera1/sift", "laser/hu", "laser/lines") in [s.blocks for s in subs]
    assert subs[-1].blocks == ("camera1/sift", "camera2/sift", "laser/hu", "laser/lines")


def test_explicit_units_refused():
    with pytest.raises(ConfigError, match="'laser/sift', which this run's FIM does not have"):
        plan_subsets(ALL, ["laser/sift"])
    with pytest.raises(ConfigError, match="127 subsets, more than evaluate.max_combinations \\(64\\)"):
        plan_subsets(ALL, ALL)
    with pytest.raises(ConfigError, match="null or a non-empty list"):
        plan_subsets(ALL, "laser")
    with pytest.raises(ConfigError, match="more than evaluate.max_combinations \\(5\\)"):
        plan_subsets(ALL, None, max_subsets=5)


def test_subset_names():
    assert subset_name(["camera1/sift", "laser/hu", "laser/lines"], ALL) == "camera1 + laser/hu+lines"
    assert subset_name(LASER, ALL) == "laser"


def test_choose_queries():
    truth = np.zeros((12, 4), bool)
    truth[6:, 0] = True  # only views 6..11 have a true place
    assert choose_queries(12, truth) == [7, 9, 11]
    assert choose_queries(3, None) == [0, 1, 2]
    assert choose_queries(5, None, ["b", "3", 0], query_ids=["a", "b", "c", "d", "e"]) == [1, 3, 0]
    with pytest.raises(ConfigError, match="position 9 is out of range"):
        choose_queries(5, None, [9])
    with pytest.raises(ConfigError, match="'zz' is neither a view id nor a position"):
        choose_queries(5, None, ["zz"], query_ids=["a"])


# --------------------------------------------------------------------------- real runs


def _run(args):
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    return res


# 200 views of the Intel log with the polar block: the runs of this module.
INTEL_200 = (
    "-c",
    "configs/laser-log.yaml",
    "--set",
    f"dataset.path={INTEL}",
    "--set",
    "dataset.max_views=200",
    "--set",
    "binarise.laser.polar.enabled=true",
)


def _intel_run_args(out, *more: str) -> list[str]:
    """``bmmplace run -q --combinations`` on ``INTEL_200`` into ``out``."""
    return ["run", "-q", *INTEL_200, *more, "-o", str(out), "--combinations"]


@pytest.fixture(scope="module")
def intel_run(tmp_path_factory):
    if not INTEL.exists():
        pytest.skip(f"{INTEL} is not available")
    out = tmp_path_factory.mktemp("intel") / "run"
    # Without the geometric verification, so the table's full-set row is the run's own.
    _run(_intel_run_args(out, "--set", "match.verify.enabled=false"))
    return out


def _csv(run):
    with (run / "combinations.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_table_has_one_row_per_subset_and_baseline(intel_run):
    rows = _csv(intel_run)
    fim_blocks = sorted({r["blocks"] for r in rows if r["method"] == "mixture"})
    plan = plan_subsets(RUN_LASER)
    assert [r["name"] for r in rows if r["method"] == "mixture"] == [s.name for s in plan]
    assert len(fim_blocks) == len(plan)
    base = [r for r in rows if r["method"] not in ("mixture", "peer")]
    assert [r["method"] for r in base] == ["cosine", "jaccard", "tfidf", "tfidf-l1"]
    assert all(r["blocks"] == ";".join(RUN_LASER) for r in base)
    # The raw-data peers of a laser log (evaluate.peers: null), after the FIM baselines, on no FIM rows.
    peer_rows = [r for r in rows if r["method"] == "peer"]
    assert [r["name"].split(" ")[0] for r in peer_rows] == ["scancontext", "range-hist", "d2", "seqslam"]
    assert rows[-len(peer_rows) :] == peer_rows and all(r["blocks"] == "" for r in peer_rows)
    for r in rows:
        assert r["status"] in ("ok", "from run"), r
        for k in ("recall_at_1", "recall_at_5", "recall_at_10", "auc_pr", "recall_at_100_precision"):
            assert 0.0 <= float(r[k]) <= 1.0
        assert float(r["recall_at_1"]) <= float(r["recall_at_5"]) <= float(r["recall_at_10"])
        assert int(r["n_queries"]) == 100
    # The Markdown table: one line per row (plus header and rule).
    md = (intel_run / "combinations.md").read_text()
    assert sum(1 for line in md.splitlines() if line.startswith("| ")) == len(rows) + 1


@pytest.mark.slow
def test_full_set_row_is_the_run(intel_run):
    rows = _csv(intel_run)
    metrics = json.loads((intel_run / "metrics.json").read_text())
    run_row = [r for r in rows if r["status"] == "from run"]
    assert len(run_row) == 1 and run_row[0]["name"] == "laser"
    for k in ("recall_at_1", "recall_at_5", "recall_at_10", "auc_pr", "recall_at_100_precision"):
        assert float(run_row[0][k]) == pytest.approx(metrics[k])
    assert metrics["combinations"] == "combinations.csv"
    # n_bits add up: the singles partition the FIM's rows.
    singles = [r for r in rows if r["method"] == "mixture" and r["blocks"].count(";") == 0 and r["name"] != "laser"]
    assert sum(int(r["n_bits"]) for r in singles) == int(run_row[0]["n_bits"])


@pytest.mark.slow
def test_subset_row_equals_a_run_on_those_blocks(intel_run, tmp_path):
    """A combination row is what train-em, match and evaluate give with fim.blocks set to it."""
    out = tmp_path / "ranges"
    _run(
        [
            "run",
            "-q",
            *INTEL_200,
            "--set",
            "fim.blocks=[laser/ranges]",
            "--set",
            "match.verify.enabled=false",
            "-o",
            str(out),
        ]
    )
    metrics = json.loads((out / "metrics.json").read_text())
    row = next(r for r in _csv(intel_run) if r["name"] == "laser/ranges" and r["method"] == "mixture")
    for k in ("recall_at_1", "recall_at_5", "auc_pr", "recall_at_100_precision"):
        assert float(row[k]) == pytest.approx(metrics[k], abs=1e-12), k


@pytest.mark.slow
def test_a_verified_run_fits_its_full_set_as_the_others(intel_run, tmp_path):
    """match.verify re-scores the run's matches by the scans' geometry, which is no block's: the
    table then fits the full set again, so its row is the unverified run's, not the run's."""
    out = tmp_path / "verified"
    _run(_intel_run_args(out))
    with schema.open_artifact(out / "matches.h5", "matches") as g:
        assert "verify_overlap" in g["extra"]
    full = next(r for r in _csv(out) if r["name"] == "laser" and r["method"] == "mixture")
    unverified = next(r for r in _csv(intel_run) if r["name"] == "laser" and r["method"] == "mixture")
    assert full["status"] == "ok" and unverified["status"] == "from run"
    for k in ("recall_at_1", "recall_at_5", "auc_pr"):
        assert float(full[k]) == pytest.approx(float(unverified[k]), abs=1e-12), k


@pytest.mark.slow
def test_stored_arrays(intel_run):
    c = read_combinations(intel_run)
    n = len(c["rows"])
    assert c["best_place"].shape == (n, 100) and c["confidence"].shape == (n, 100)
    assert c["truth"].shape == (100, 100)
    mix = [i for i, m in enumerate(c["methods"]) if m == "mixture"]
    assert c["posterior_of"].tolist() == mix
    assert c["posterior"].shape == (len(mix), 100, 100)
    np.testing.assert_allclose(c["posterior"].sum(axis=2), 1.0, rtol=1e-4)
    # The stored best place is the posterior's argmax (up to float32 rounding of near-ties, e.g.
    # places with identical bits in a 6-bit block), and 'correct' at 1 matches recall@1.
    for slab, row in enumerate(c["posterior_of"]):
        post = c["posterior"][slab]
        at_best = post[np.arange(100), c["best_place"][row]]
        np.testing.assert_allclose(at_best, post.max(axis=1), rtol=1e-5, atol=1e-7)
        has = c["truth"].any(axis=1)
        hits = c["truth"][np.arange(100), c["best_place"][row]][has].mean()
        assert hits == pytest.approx(float(c["rows"][row]["recall_at_1"]))
    assert c["cache_key"] == json.loads((intel_run / "metrics.json").read_text())["provenance"]["cache_key"]


@pytest.mark.slow
def test_explicit_units_and_per_subset_baselines_rerun_only_evaluate(intel_run, tmp_path):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(intel_run, run)
    res = CliRunner().invoke(
        cli,
        [
            "run",
            *INTEL_200,
            "--set",
            "match.verify.enabled=false",
            "-o",
            str(run),
            "--combinations",
            "--set",
            "evaluate.combination_blocks=[laser/lines, laser/polar]",
            "--set",
            "evaluate.baselines_per_subset=true",
            "--set",
            "evaluate.baselines=[jaccard]",
        ],
    )
    assert res.exit_code == 0, res.output
    for stage in ("extract", "binarise", "build-fim", "train-em", "match"):
        assert f"  {stage:<10} up to date" in res.stderr
    assert "  evaluate   up to date" not in res.stderr
    rows = [r for r in _csv(run) if r["method"] != "peer"]
    assert [(r["name"], r["method"]) for r in rows] == [
        ("laser/lines", "mixture"),
        ("laser/polar", "mixture"),
        ("laser/lines+polar", "mixture"),
        ("jaccard (laser/lines)", "jaccard"),
        ("jaccard (laser/polar)", "jaccard"),
        ("jaccard (laser/lines+polar)", "jaccard"),
        ("jaccard (laser)", "jaccard"),
    ]


@pytest.mark.slow
def test_bad_baseline_name_is_a_usage_error(intel_run, tmp_path):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(intel_run, run)
    res = CliRunner().invoke(
        cli,
        [
            "evaluate",
            "-q",
            *INTEL_200,
            "-o",
            str(run),
            "--combinations",
            "--set",
            "evaluate.baselines=[cosine, bm25]",
        ],
    )
    assert res.exit_code == 2
    assert res.stderr.strip() == (
        "Error: config: evaluate.baselines names 'bm25', which is not a baseline "
        "(choose from cosine, jaccard, tfidf, tfidf-l1)"
    )


@pytest.mark.slow
def test_campus_one_camera(tmp_path):
    if not CAMPUS.exists():
        pytest.skip(f"{CAMPUS} is not available")
    out = tmp_path / "campus"
    _run(
        [
            "run",
            "-q",
            "-c",
            "configs/image-folders.yaml",
            "--set",
            f"dataset.reference={CAMPUS}",
            "--set",
            f"dataset.working={CAMPUS / 'holdout'}",
            "--set",
            f"dataset.ground_truth={CAMPUS / 'ground_truth.csv'}",
            "-o",
            str(out),
            "--combinations",
        ]
    )
    rows = _csv(out)
    # camera1 has two blocks: SIFT entries (Algorithm 1) and the whole-image HOG bits.
    assert [r["name"] for r in rows] == [
        "camera1/sift",
        "camera1/whole",
        "camera1",
        "cosine (camera1)",
        "jaccard (camera1)",
        "tfidf (camera1)",
        "tfidf-l1 (camera1)",
        "sad (raw data)",
        "bow (raw data)",
    ]
    assert all(int(r["n_queries"]) == 5 for r in rows)


# --------------------------------------------------------------------------- failures


def _tiny_run(run):
    import scipy.sparse as sp

    from bmmplace import schema

    rng = np.random.default_rng(0)
    fim = sp.csr_matrix(rng.random((12, 6)) < 0.4)  # 12 bits x 6 places
    work = sp.csr_matrix(rng.random((12, 4)) < 0.4)  # the same rows x 4 queries
    blocks = ["laser/lines"] * 6 + ["laser/boundary"] * 6

    def fill_fim(f):
        schema.write_csr(f, "fim", fim)
        schema.write_csr(f, "working", work)
        for key, values in (
            ("sensor", ["laser"] * 12),
            ("feature_type", [b.split("/")[1] for b in blocks]),
            ("feature_name", [f"bit {i}" for i in range(12)]),
            ("feature_block", blocks),
            ("block_names", ["laser/boundary", "laser/lines"]),
            ("place_ids", [str(i) for i in range(6)]),
            ("query_ids", [str(i) for i in range(4)]),
        ):
            schema.write_strings(f, key, values)

    def fill_matches(g):
        schema.write_strings(g, "query_ids", [str(i) for i in range(4)])
        schema.write_strings(g, "place_ids", [str(i) for i in range(6)])
        g.create_dataset("log_posterior", data=np.log(np.full((4, 6), 1 / 6)))
        g.create_dataset("best_place", data=np.zeros(4, np.int64))
        g.create_dataset("confidence", data=np.full(4, 1 / 6))
        g.create_dataset("p_new", data=np.zeros(4))

    run.mkdir()
    schema.write_artifact(run / "fim.h5", "fim", schema.Provenance({}, {}), fill_fim)
    schema.write_artifact(run / "matches.h5", "matches", schema.Provenance({}, {}), fill_matches)


def test_an_unexpected_error_in_a_subset_fit_propagates(tmp_path, monkeypatch):
    from bmmplace import config
    from bmmplace.evaluation import combinations
    from bmmplace.pipeline import Context

    _tiny_run(tmp_path / "run")
    # parallel.jobs=1: the fits run in this process, where the patch below is seen.
    cfg = config.load(None, ["evaluate.baselines=[]", "parallel.jobs=1"])
    ctx = Context(cfg=cfg, run_dir=tmp_path / "run", progress=False)

    def broken(*args, **kwargs):
        raise FloatingPointError("overflow in the E-step")

    monkeypatch.setattr(combinations, "_fit_and_match", broken)
    truth = np.eye(4, 6, dtype=bool)
    with pytest.raises(FloatingPointError, match="overflow"):
        combinations.write_combinations(ctx, truth=truth, source="poses", cache_key="k")
    assert not (tmp_path / "run" / "combinations.csv").exists()


def test_only_a_subset_that_cannot_be_fitted_becomes_a_failed_row():
    import scipy.sparse as sp

    from bmmplace.evaluation.combinations import unfittable

    assert unfittable(sp.csr_matrix((5, 0), dtype=bool)) == "no bits in these blocks"
    assert unfittable(sp.csr_matrix((5, 3), dtype=bool)) == "no reference view has a bit set in these blocks"
    assert unfittable(sp.csr_matrix(np.eye(5, 3, dtype=bool))) is None
