"""scripts/results.py: datasets found by their layout, and the table's ratios."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("results_script", ROOT / "scripts" / "results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _touch(path: Path, text: str = "x") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_sets_are_found_by_layout(tmp_path):
    r = _script()
    _touch(tmp_path / "laser" / "hall-corrected.log.gz")
    _touch(tmp_path / "laser" / "yard.g2o.gz")
    _touch(tmp_path / "laser" / "notes.txt")
    for role in ("ref", "query"):
        _touch(tmp_path / "images" / "walk" / role / "a.png")
    _touch(tmp_path / "images" / "walk" / "ground_truth.csv", "query,matches\n")
    _touch(tmp_path / "images" / "photos" / "p1.png")
    _touch(tmp_path / "images" / "photos" / "holdout" / "q1.png")
    _touch(tmp_path / "images" / "photos" / "ground_truth.csv", "query,matches\n")
    _touch(tmp_path / "images" / "unlabelled" / "ref" / "a.png")  # no ground_truth.csv
    sets = {s["name"]: s for s in r.find_sets(tmp_path)}
    assert set(sets) == {"hall", "yard", "walk", "photos"}
    assert sets["hall"]["kind"] == "laser" and "dataset.split=0.5" in sets["hall"]["sets"]
    assert "evaluate.radius_m=3.0" in sets["yard"]["sets"]
    walk, photos = sets["walk"], sets["photos"]
    assert walk["ordered"] and "dataset.ordered=true" in walk["sets"]
    assert f"dataset.working={tmp_path / 'images' / 'walk' / 'query'}" in walk["sets"]
    assert not photos["ordered"] and "dataset.ordered=false" in photos["sets"]
    assert f"dataset.reference={tmp_path / 'images' / 'photos'}" in photos["sets"]
    assert f"dataset.working={tmp_path / 'images' / 'photos' / 'holdout'}" in photos["sets"]


def test_rows_take_the_best_single_view_peer_and_the_geometric_mean():
    r = _script()
    sets = [{"name": "a", "kind": "laser", "ordered": True}, {"name": "b", "kind": "images", "ordered": False}]
    peers_a = {
        "d2": {"recall_at_1": 0.4},
        "range-hist": {"recall_at_1": 0.2},
        "seqslam": {"recall_at_1": 0.5, "front_end": "d2"},
    }
    results = {
        "a": {
            "uniform": {"recall_at_1": 0.6, "baselines": peers_a, "prior_used": "uniform"},
            "sequence": {"recall_at_1": 1.0, "baselines": peers_a, "prior_used": "sequence"},
            "seconds": 1.0,
        },
        "b": {
            "uniform": {"recall_at_1": 0.3, "baselines": {"sad": {"recall_at_1": 0.6}}},
            "sequence": None,
            "seconds": 2.0,
        },
    }
    rows = r.table_rows(sets, results)
    assert rows[0]["best_peer"] == "d2" and math.isclose(rows[0]["ratio_single"], 1.5)
    assert math.isclose(rows[0]["ratio_sequence"], 2.0) and rows[0]["seqslam_front_end"] == "d2"
    assert rows[1]["best_peer"] == "sad" and math.isclose(rows[1]["ratio_single"], 0.5)
    assert rows[1]["ratio_sequence"] is None
    md = r.markdown(rows, 60.0)
    # sqrt(1.5 * 0.5) = 0.866; one set with a sequence ratio.
    assert "**0.87×** (2 sets)" in md and "**2.00×** (1 set)" in md


def _fake_bmmplace(mod, monkeypatch, combinations_csv: str | None = None) -> list:
    """``subprocess.run`` of the script replaced: each call is recorded and writes a
    ``metrics.json`` (and, under ``--combinations``, ``combinations_csv``) into its ``-o``."""
    import json

    calls = []

    class Done:
        returncode = 0
        stderr = ""

    def fake_run(cmd, **kw):
        calls.append(cmd)
        out = Path(cmd[cmd.index("-o") + 1])
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps({"recall_at_1": 0.5}))
        if combinations_csv is not None and "--combinations" in cmd:
            (out / "combinations.csv").write_text(combinations_csv)
        return Done()

    monkeypatch.setattr(mod.subprocess, "run", fake_run)
    return calls


def test_run_set_passes_overrides_and_can_skip_the_sequence_run(tmp_path, monkeypatch):
    mod = _script()
    calls = _fake_bmmplace(mod, monkeypatch)
    s = {"name": "log", "config": "configs/laser-log.yaml", "sets": ["dataset.path=x"], "ordered": True}
    r = mod.run_set(s, tmp_path / "log", "bmmplace", ["model.max_iter=3"])
    assert "match.prior=uniform" in calls[0]
    assert len(calls) == 2 and all("model.max_iter=3" in c for c in calls)
    assert "match.prior=sequence" in calls[1] and r["sequence"] == {"recall_at_1": 0.5}
    calls.clear()
    r = mod.run_set(s, tmp_path / "log", "bmmplace", [], single_only=True)
    assert len(calls) == 1 and "match.prior=uniform" in calls[0] and r["sequence"] is None


def _table(rows):
    head = ["name", "method", "recall_at_1", "auc_pr", "blocks"]
    return [dict(zip(head, r)) for r in rows]


def test_fusion_figures_compare_all_blocks_with_the_best_block_and_cosine():
    r = _script()
    table = _table(
        [
            ("laser/d2", "mixture", "0.5", "0.2", "laser/d2"),
            ("laser/pairs", "mixture", "0.6", "0.3", "laser/pairs"),
            ("laser/d2+pairs", "mixture", "0.7", "0.1", "laser/d2;laser/pairs"),  # a pair, not all blocks
            ("laser", "mixture", "0.55", "0.4", "laser/d2;laser/pairs;laser/hu"),
            ("cosine (laser/pairs)", "cosine", "0.9", "0.9", "laser/pairs"),  # a subset's baseline
            ("cosine (laser)", "cosine", "0.55", "0.35", "laser/d2;laser/pairs;laser/hu"),
            ("d2 (raw data)", "peer", "0.9", "0.9", ""),  # peers take no part
            ("laser/hu", "mixture", "", "", "laser/hu"),  # not fitted: left out
        ]
    )
    f = r.fusion_figures(table)
    assert f["all_recall_at_1"] == 0.55 and f["all_auc_pr"] == 0.4
    assert f["best_block"] == "laser/pairs" and f["best_block_recall_at_1"] == 0.6
    assert f["all_ge_block"] is False
    # A tie at recall@1 holds; AUC-PR must be above cosine's.
    assert f["mixture_ge_cosine"] is True
    table[5]["auc_pr"] = "0.4"
    assert r.fusion_figures(table)["mixture_ge_cosine"] is False
    table[5]["auc_pr"], table[5]["recall_at_1"] = "0.1", "0.6"
    assert r.fusion_figures(table)["mixture_ge_cosine"] is False
    table[3]["recall_at_1"] = "0.6"
    g = r.fusion_figures(table)
    assert g["all_ge_block"] is True and g["mixture_ge_cosine"] is True
    assert r.fusion_figures(_table([("cosine (laser)", "cosine", "0.5", "0.1", "laser/d2")])) is None


def test_run_set_keeps_the_single_view_combination_table(tmp_path, monkeypatch):
    mod = _script()
    calls = _fake_bmmplace(
        mod,
        monkeypatch,
        "name,method,recall_at_1,auc_pr,blocks\n"
        "laser/d2,mixture,0.4,0.2,laser/d2\n"
        "laser,mixture,0.5,0.3,laser/d2;laser/hu\n"
        "cosine (laser),cosine,0.45,0.25,laser/d2;laser/hu\n",
    )
    s = {"name": "log", "config": "configs/laser-log.yaml", "sets": ["dataset.path=x"], "ordered": True}
    res = mod.run_set(s, tmp_path / "log", "bmmplace")
    assert "--combinations" in calls[0] and "--combinations" not in calls[1]
    assert (tmp_path / "log" / "combinations-uniform.csv").exists()
    assert res["fusion"]["best_block"] == "laser/d2" and res["fusion"]["all_ge_block"] is True
    assert res["fusion"]["mixture_ge_cosine"] is True
    sets = [dict(s, kind="laser")]
    md = mod.markdown(mod.table_rows(sets, {"log": res}), 1.0)
    assert "| log | 0.500 | 0.300 | 0.450 | 0.250 | laser/d2 0.400 | yes | yes |" in md
    assert "on 1 of 1 sets; the mixture at least cosine NN on its FIM (recall@1, and AUC-PR above) on 1 of 1" in md
    calls.clear()
    res = mod.run_set(s, tmp_path / "other", "bmmplace", combinations=False)
    assert all("--combinations" not in c for c in calls) and res["fusion"] is None
    assert "Fusion" not in mod.markdown(mod.table_rows(sets, {"log": res}), 1.0)
