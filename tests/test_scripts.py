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
