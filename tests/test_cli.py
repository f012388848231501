"""The command-line contract: exit codes and the exact ``Error:`` lines."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from bmmplace import schema
from bmmplace.cli import cli, main


def invoke(args):
    return CliRunner().invoke(cli, args)


def run_main(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main(args)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def test_unknown_config_key(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("dataset:\n  kind: laser-log\n  splitt: 0.5\n")
    res = invoke(["extract", "-c", str(cfg), "-o", str(tmp_path / "run")])
    assert res.exit_code == 2
    assert res.stderr.strip() == (
        f"Error: {cfg}: unknown key 'dataset.splitt' (known keys under dataset: "
        "ground_truth, kind, max_views, on_bad_input, ordered, path, reference, rosbag, split, "
        "split_end, stride, sync_tolerance_s, working)"
    )


def test_set_of_a_key_that_does_not_exist(tmp_path):
    res = invoke(["run", "--set", "model.n_componentz=3", "-o", str(tmp_path / "run")])
    assert res.exit_code == 2
    assert res.stderr.startswith("Error: --set: unknown key 'model.n_componentz' (known keys under model: ")
    assert "Traceback" not in res.output


def test_missing_input_file(tmp_path):
    missing = tmp_path / "nope.log.gz"
    res = invoke(
        ["run", "-c", "configs/laser-log.yaml", "--set", f"dataset.path={missing}", "-o", str(tmp_path / "run")]
    )
    assert res.exit_code == 2
    assert res.stderr.strip() == (
        f"Error: {missing}: dataset.path does not exist (check the path given as dataset.path)"
    )


def test_missing_required_path(tmp_path):
    res = invoke(["extract", "-c", "configs/laser-log.yaml", "-o", str(tmp_path / "run")])
    assert res.exit_code == 2
    assert res.stderr.strip().startswith("Error: config: dataset.path is not set (give it, e.g. --set dataset.path=")


def test_artifact_of_the_wrong_kind(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    # A model artifact where train-em expects the FIM.
    schema.write_artifact(run / "fim.h5", "model", schema.Provenance({}, {}), lambda f: None)
    res = invoke(["train-em", "-o", str(run)])
    assert res.exit_code == 1
    assert res.stderr.strip() == (
        f"Error: {run / 'fim.h5'}: is a model artifact, expected fim (give the fim.h5 written by `bmmplace build-fim`)"
    )


def test_missing_upstream_names_the_stage(tmp_path):
    res = invoke(["match", "-o", str(tmp_path / "run")])
    assert res.exit_code == 1
    assert "fim.h5 not found or unreadable (run `bmmplace build-fim` (or `bmmplace run`) first)" in res.stderr


def test_usage_error_is_one_error_line(capsys, tmp_path):
    code, out, err = run_main(["run", "--no-such-option"], capsys)
    assert code == 2
    assert err.strip().splitlines() == [err.strip()]
    assert err.startswith("Error: No such option")


def test_config_show_prints_effective_config():
    res = invoke(["config", "show", "-c", "configs/laser-log.yaml", "--set", "model.method=vb"])
    assert res.exit_code == 0
    assert "method: vb" in res.output and "kind: laser-log" in res.output and "_config_dir" not in res.output


def test_inspect_shows_kind_and_datasets(tmp_path):
    p = tmp_path / "matches.h5"
    schema.write_artifact(
        p,
        "matches",
        schema.Provenance({"a": 1}, {"model.h5": "abc"}),
        lambda f: f.create_dataset("confidence", data=[0.5, 0.25]),
    )
    res = invoke(["inspect", str(p)])
    assert res.exit_code == 0
    assert "kind:            matches" in res.output
    assert "model.h5: abc" in res.output
    assert "confidence  (2,)  float64" in res.output
    res = invoke(["inspect", str(tmp_path / "nothing.h5")])
    assert res.exit_code == 1 and res.stderr.startswith("Error: ")


def test_pairs_block_without_a_pair_histogram_is_one_error_line(tmp_path):
    from conftest import SHARED

    log = SHARED / "laser" / "edmonton-corrected.log.gz"
    if not log.exists():
        pytest.skip("shared datasets absent")
    run = tmp_path / "run"
    common = ["-c", "configs/laser-log.yaml", "-o", str(run), "--set", f"dataset.path={log}"]
    common += ["--set", "dataset.max_views=60", "--set", "extract.laser.pair_angle_bins=0"]
    assert invoke(["extract", *common]).exit_code == 0
    res = invoke(["binarise", *common])
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert res.stderr.strip().splitlines()[-1] == (
        f"Error: {run / 'features.h5'}: binarise.laser.pairs is enabled but the laser features have no pair "
        "histogram (--set extract.laser.pair_angle_bins=6 and rerun `bmmplace extract` with --force, or "
        "--set binarise.laser.pairs.enabled=false)"
    )
    assert not (run / "binary.h5").exists()
    res = invoke(["binarise", *common, "--set", "binarise.laser.pairs.enabled=false"])
    assert res.exit_code == 0 and (run / "binary.h5").exists()
