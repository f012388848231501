"""The evaluation scripts use the pipeline's cache check and the configuration's switches."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from bmmplace import config
from bmmplace.evaluation.metrics import evaluate_matches

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_eval_model_options_brings_an_existing_fim_up_to_date(tmp_path, monkeypatch):
    ev = _script("eval_model_options")
    (tmp_path / "sample").mkdir()
    (tmp_path / "sample" / "fim.h5").write_bytes(b"made by another config")  # present, but stale
    calls = []

    def run_all(ctx, until=None):
        calls.append((ctx.run_dir, until))
        raise RuntimeError("stop here")

    monkeypatch.setattr(ev, "run_all", run_all)
    with pytest.raises(RuntimeError, match="stop here"):
        ev.load("sample", tmp_path)
    assert calls == [(tmp_path / "sample", "build-fim")]


def test_eval_model_options_applies_p_new_only_when_configured():
    ev = _script("eval_model_options")
    # Two queries, both right; p_new ranks the first (more confident) one below the second.
    logp = np.log(np.array([[0.9, 0.1], [0.6, 0.4]]))
    truth = np.array([[True, False], [False, False]])
    out = {"log_posterior": logp, "p_new": np.array([0.95, 0.0])}
    on = config.load(None, ["evaluate.use_p_new=true"])
    off = config.load(None, ["evaluate.use_p_new=false"])
    with_p = evaluate_matches(logp, truth, p_new=out["p_new"])["auc_pr"]
    without = evaluate_matches(logp, truth, p_new=None)["auc_pr"]
    assert with_p != without
    assert ev.score(out, truth, on, "csv")[1] == with_p
    assert ev.score(out, truth, off, "csv")[1] == without


def test_sequence_variants_thin_cut_and_reverse_the_working_views(tmp_path):
    sv = _script("sequence_variants")
    v = sv.variants(100)
    assert np.array_equal(v["every view"], np.arange(100))
    assert np.array_equal(v["every 3rd"], np.arange(0, 100, 3))
    assert len(v["40 cut out"]) == 60 and 33 not in v["40 cut out"] and 73 in v["40 cut out"]
    assert np.array_equal(v["second half reversed"][50:], np.arange(99, 49, -1))
    # --shrink writes a set of the same frames at another size, with its ground truth.
    import cv2

    src = tmp_path / "set"
    for sub in ("ref", "query"):
        (src / sub).mkdir(parents=True)
        cv2.imwrite(str(src / sub / "a.png"), np.zeros((54, 96, 3), np.uint8))
    (src / "ground_truth.csv").write_text("query,matches\na.png,a.png\n")
    assert sv.main(["--shrink", "32x24", "--set", str(src), "--out", str(tmp_path / "small")]) == 0
    assert cv2.imread(str(tmp_path / "small" / "query" / "a.png")).shape == (24, 32, 3)
    assert (tmp_path / "small" / "ground_truth.csv").read_text() == "query,matches\na.png,a.png\n"


def test_block_weights_table_by_hand():
    bw = _script("block_weights")
    # Three working views, query i at place i.  Block 0 gets views 0 and 1, block 1 view 2.
    p0 = np.array([[0.0, -1, -1], [-1, 0, -1], [0, -1, -1]])
    p1 = np.array([[-1.0, 0, -1], [-1, -1, 0], [-1, -1, 0]])
    truth = np.eye(3, dtype=bool)
    # Reference pseudo-queries: view i's true place is i + 1 (mod 3) and its own place is not allowed.
    truth_r = np.roll(np.eye(3, dtype=bool), 1, axis=1)
    allowed = ~np.eye(3, dtype=bool)
    const = np.zeros(3)
    rows = bw.block_table([p0, p1], [p0, p1], const, np.array([1.0, 0.5]), truth, truth_r, allowed)
    assert [r["working"] for r in rows] == pytest.approx([2 / 3, 1 / 3, 2 / 3])
    # Block 0 on the reference: view 0 -> place 1 (first of a tie, true), view 1 -> 0, view 2 -> 0 (true).
    assert rows[0]["reference"] == pytest.approx(2 / 3)
    # Each row of p0 has standard deviation sqrt(2/9); the spread is the weight times it.
    assert rows[0]["spread"] == pytest.approx(np.sqrt(2 / 9))
    assert rows[1]["spread"] == pytest.approx(0.5 * np.sqrt(2 / 9))
    # The weights decide the fused row: block 1 heavier, views 0 and 1 are lost and 2 is won.
    flipped = bw.block_table([p0, p1], [p0, p1], const, np.array([0.5, 1.0]), truth, truth_r, allowed)
    assert flipped[-1]["working"] == pytest.approx(1 / 3)
    # Without the reference's mask block 0's pseudo-queries fall to its own place: 1 of 3.
    assert bw.recall_at_1(p0, truth_r) == pytest.approx(1 / 3)
