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


def test_block_weights_ceiling_by_hand():
    bw = _script("block_weights")
    # Three working views, view i at place i.  Block A wins view 0 by 2 and loses view 1 by 1;
    # block B the other way round; both lose view 2.  Each alone: 1 of 3.
    a = np.array([[0.0, -2, -2], [0, -1, -5], [0, -1, -1]])
    b = np.array([[-1.0, 0, -5], [-2, 0, -2], [0, -1, -1]])
    truth = np.eye(3, dtype=bool)
    const = np.zeros(3)
    for p in (a, b):
        assert bw.recall_at_1(p, truth) == pytest.approx(1 / 3)
    # From A alone, B's weight must lie in (0.5, 2] (view 1 needs > 0.5, view 0 a tie at 2) to win both.
    best, w = bw.weight_ceiling([a, b], const, truth, [np.array([1.0, 0.0])])
    assert best == pytest.approx(2 / 3)
    assert 0.5 < w[1] / w[0] <= 2
    assert bw.recall_at_1(const + w[0] * a + w[1] * b, truth) == pytest.approx(2 / 3)
    # A grid without such a ratio cannot find it: the search keeps the start.
    best, w = bw.weight_ceiling([a, b], const, truth, [np.array([1.0, 0.0])], grid=np.array([0.0, 4.0, 8.0]))
    assert best == pytest.approx(1 / 3) and list(w) == [1.0, 0.0]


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


def _image_set(root: Path, n: int = 3) -> Path:
    import cv2

    rng = np.random.default_rng(1)
    src = root / "walk"
    for side in ("ref", "query"):
        (src / side).mkdir(parents=True)
        for i in range(n):
            img = rng.integers(60, 250, size=(54, 96, 3), dtype=np.uint8)
            cv2.imwrite(str(src / side / f"Image{i:03d}.png"), img)
    (src / "ground_truth.csv").write_text(
        "query,matches\n" + "".join(f"Image{i:03d}.png,Image{i:03d}.png\n" for i in range(n))
    )
    return src


def test_stress_images_writes_each_variant_with_the_set_s_names_and_truth(tmp_path):
    import cv2

    st = _script("stress_images")
    src = _image_set(tmp_path)
    out = tmp_path / "out"
    assert st.main([str(src), "-o", str(out), "--night-size", "48x27", "--small-size", "32x24"]) == 0
    names = sorted(p.name for p in (src / "query").iterdir())
    for variant, qsize, rsize in (
        ("night", (48, 27), (96, 54)),
        ("mixed", (640, 360), (96, 54)),
        ("small", (32, 24), (32, 24)),
    ):
        dst = out / "images" / f"walk-{variant}"
        assert (dst / "ground_truth.csv").read_text() == (src / "ground_truth.csv").read_text()
        for side, size in (("query", qsize), ("ref", rsize)):
            assert sorted(p.name for p in (dst / side).iterdir()) == names
            img = cv2.imread(str(dst / side / names[0]))
            assert (img.shape[1], img.shape[0]) == size
    assert not list((out / "images").glob("*.partial"))
    # Night frames are darker than the day's at the same size; the reference is the day's own.
    day = cv2.resize(cv2.imread(str(src / "query" / names[0])), (48, 27), interpolation=cv2.INTER_AREA)
    dark = cv2.imread(str(out / "images" / "walk-night" / "query" / names[0]))
    assert dark.mean() < 0.6 * day.mean()
    assert (out / "images" / "walk-night" / "ref").resolve() == (src / "ref").resolve()
    # Seeded: a second run writes the same pixels.
    before = cv2.imread(str(out / "images" / "walk-night" / "query" / names[1]))
    assert st.main([str(src), "-o", str(out), "--variants", "night", "--night-size", "48x27"]) == 0
    assert np.array_equal(cv2.imread(str(out / "images" / "walk-night" / "query" / names[1])), before)


def test_stress_images_refuses_a_folder_that_is_not_an_image_set(tmp_path, capsys):
    st = _script("stress_images")
    (tmp_path / "walk" / "ref").mkdir(parents=True)
    assert st.main([str(tmp_path / "walk"), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("Error: ") and "query/" in err
    assert not (tmp_path / "out").exists()
