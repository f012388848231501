"""Bad input in unattended runs: one test per mistake a user can make.

Each mistake must end as exactly one ``Error: <file>[:<line>]: <what> (<how to fix>)`` line and a
non-zero exit code (1 for data and artifacts, 2 for configuration), never a traceback.  With
``--on-bad-input skip`` the bad frames and scans are listed in ``features.h5`` ``/skipped`` and the
exit code is 3.  Inputs are small synthetic logs and images written in tmp_path (plus, where it
helps, real lines and photos from ../shared/datasets).
"""

from __future__ import annotations

import gzip
import math
import re
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from bmmplace import schema
from bmmplace.cli import cli
from bmmplace.config import load
from bmmplace.io.datasets import load_dataset
from conftest import CAMPUS, INTEL, need

ROOT = Path(__file__).resolve().parents[1]
FIX_LINE = "(fix or delete the line, or set dataset.on_bad_input: skip)"
FIX_SCAN = "(fix the log, or use --on-bad-input skip to keep the scan with those readings masked)"


# --------------------------------------------------------------------------- helpers


def corridor(x: float, n: int = 180, half_len: float = 10.0, half_width: float = 2.5) -> np.ndarray:
    """Ranges of a 180-degree FLASER scan from (x, 0), heading +x, in a closed rectangular corridor."""
    a = -math.pi / 2 + math.pi / n * np.arange(n)
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 1e-9, (half_len - x) / c, np.where(c < -1e-9, (-half_len - x) / c, np.inf))
        ty = np.where(np.abs(s) > 1e-9, half_width / np.abs(s), np.inf)
    r = np.minimum(tx, ty)
    return np.where(r > 80.0, 81.83, r)


def flaser(ranges, x: float = 0.0, t: float = 0.0) -> str:
    r = " ".join(f"{v:.3f}" if np.isfinite(v) else str(v) for v in ranges)
    return f"FLASER {len(ranges)} {r} {x:.3f} 0 0 {x:.3f} 0 0 {t:.3f} host {t:.3f}"


def scans(n: int = 20) -> list[str]:
    return [flaser(corridor(-8 + 0.8 * i), -8 + 0.8 * i, float(i)) for i in range(n)]


def write_log(tmp_path: Path, lines: list[str], name: str = "scans.log") -> Path:
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def invoke(args: list[str]):
    """(exit code, the Error: lines, all of stderr); never a traceback."""
    res = CliRunner().invoke(cli, args)
    assert "Traceback" not in res.output, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    errors = [line for line in res.stderr.splitlines() if line.startswith("Error:")]
    return res.exit_code, errors, res.stderr


def extract_log(path: Path, run: Path, *extra: str):
    return invoke(
        ["extract", "-q", "-c", "configs/laser-log.yaml", "--set", f"dataset.path={path}", "-o", str(run), *extra]
    )


def one_error(args) -> tuple[int, str]:
    code, errors, stderr = invoke(args)
    assert len(errors) == 1, stderr
    return code, errors[0]


@pytest.fixture(autouse=True)
def _in_repo(monkeypatch):
    monkeypatch.chdir(ROOT)  # the configs/ paths are relative to the project root


def image_folders(tmp_path: Path, n_ref: int = 4, n_work: int = 2) -> tuple[Path, Path]:
    """Small textured images made with cv2 (fast SIFT)."""
    rng = np.random.default_rng(0)
    dirs = []
    for name, n in (("ref", n_ref), ("work", n_work)):
        d = tmp_path / name
        d.mkdir()
        for i in range(n):
            img = cv2.GaussianBlur((rng.random((90, 120)) * 255).astype(np.uint8), (5, 5), 0)
            cv2.imwrite(str(d / f"{i:03d}.png"), img)
        dirs.append(d)
    return dirs[0], dirs[1]


def images_args(ref: Path, work: Path, run: Path) -> list[str]:
    return [
        "-q",
        "-c",
        "configs/image-folders.yaml",
        "--set",
        f"dataset.reference={ref}",
        "--set",
        f"dataset.working={work}",
        "--set",
        "extract.vision.n_features=20",
        "-o",
        str(run),
    ]


# --------------------------------------------------------------------------- images


def test_truncated_real_png(tmp_path):
    src = sorted(need(CAMPUS).glob("*.png"))[0]
    ref, work = image_folders(tmp_path)
    bad = ref / "zz_truncated.png"
    data = src.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    code, err = one_error(["extract", *images_args(ref, work, tmp_path / "run")])
    assert code == 1
    assert err == (
        f"Error: {bad}: truncated PNG (no IEND chunk at the end) "
        "(re-export the frame, or set dataset.on_bad_input: skip)"
    )
    assert not (tmp_path / "run" / "features.h5").exists()


def test_corrupt_image(tmp_path):
    ref, work = image_folders(tmp_path)
    bad = ref / "001.png"
    b = bytearray(bad.read_bytes())
    for i in range(60, len(b) - 40):  # keep the signature and IEND: only the pixels are garbage
        b[i] ^= 0x5A
    bad.write_bytes(bytes(b))
    code, err = one_error(["extract", *images_args(ref, work, tmp_path / "run")])
    assert code == 1
    assert err == f"Error: {bad}: cannot decode image (re-export the frame, or set dataset.on_bad_input: skip)"


def test_empty_image_folder(tmp_path):
    ref, work = image_folders(tmp_path)
    for p in ref.iterdir():
        p.unlink()
    (ref / "notes.txt").write_text("not an image\n")
    code, err = one_error(["extract", *images_args(ref, work, tmp_path / "run")])
    assert code == 1
    assert err == (
        f"Error: {ref}: no images in folder (expected files ending in .png, .jpg, .jpeg, .bmp, .tif, .tiff, .pgm, .ppm)"
    )


def test_bad_frame_is_skipped_listed_and_exit_code_3(tmp_path):
    ref, work = image_folders(tmp_path)
    bad = ref / "002.png"
    bad.write_bytes(bad.read_bytes()[:100])
    run = tmp_path / "run"
    code, errors, stderr = invoke(["extract", *images_args(ref, work, run), "--on-bad-input", "skip"])
    assert code == 3 and errors == []
    assert "Warning: 1 bad input(s) skipped" in stderr and str(bad) in stderr
    with schema.open_artifact(run / "features.h5", "features") as f:
        assert schema.read_strings(f, "skipped") == [f"{bad}: truncated PNG (no IEND chunk at the end)"]
        assert f["reference/camera/camera1/ok"][()].tolist() == [True, True, False, True]
        assert f["reference/ids"].shape == (4,)  # the frame keeps its place, without features


# --------------------------------------------------------------------------- laser logs


def test_log_with_garbage_lines_real_intel(tmp_path):
    lines = [line.rstrip("\n") for line in gzip.open(need(INTEL), "rt") if line.startswith(("FLASER", "ODOM"))][:40]
    lines.insert(17, "\x7f\x03ELF garbage 12 ab")
    p = write_log(tmp_path, lines)
    code, errors, _ = extract_log(p, tmp_path / "run")
    assert code == 1
    assert errors == [
        f"Error: {p}:18: not a log record: '\\x7f\\x03ELF' is not a message name such as FLASER {FIX_LINE}"
    ]


def test_torn_line_in_the_middle_of_a_log(tmp_path):
    lines = scans()
    lines[6] = lines[6][: len(lines[6]) // 3]  # a write cut short
    p = write_log(tmp_path, lines)
    code, errors, _ = extract_log(p, tmp_path / "run")
    assert code == 1 and len(errors) == 1
    assert re.fullmatch(
        rf"Error: {re.escape(str(p))}:7: FLASER announces 180 ranges but has \d+ {re.escape(FIX_LINE)}", errors[0]
    )


def test_scan_with_fewer_ranges_than_it_announces(tmp_path):
    lines = scans()
    lines[4] = "FLASER 180 1.0 2.0 3.0 0 0 0 0 0 0 4.0 host 4.0"
    p = write_log(tmp_path, lines)
    code, errors, _ = extract_log(p, tmp_path / "run")
    assert code == 1
    assert errors == [f"Error: {p}:5: FLASER announces 180 ranges but has 12 {FIX_LINE}"]


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_nan_or_inf_reading_fails_at_its_line(tmp_path, value):
    lines = scans()
    r = corridor(0.0)
    r[[10, 11]] = float(value)
    lines[5] = flaser(r, 0.0, 5.0)
    p = write_log(tmp_path, lines)
    code, errors, _ = extract_log(p, tmp_path / "run")
    assert code == 1
    assert errors == [f"Error: {p}:6: scan 5 has 2 NaN/inf readings {FIX_SCAN}"]


def test_scan_that_is_all_no_return_fails_at_its_line(tmp_path):
    lines = scans()
    lines[7] = flaser(np.full(180, 81.83), 0.0, 7.0)
    p = write_log(tmp_path, lines)
    code, errors, _ = extract_log(p, tmp_path / "run")
    assert code == 1
    assert errors == [
        f"Error: {p}:8: scan 7 has no valid return (every reading is no-return, zero, negative, NaN or inf) {FIX_SCAN}"
    ]


def test_zero_and_negative_readings_are_counted_not_errors(tmp_path):
    lines = scans()
    r = corridor(0.0)
    r[:5] = 0.0
    r[5:8] = -1.0
    lines[3] = flaser(r, 0.0, 3.0)
    p = write_log(tmp_path, lines)
    run = tmp_path / "run"
    code, errors, _ = extract_log(p, run)
    assert code == 0 and errors == []
    with schema.open_artifact(run / "features.h5", "features") as f:
        assert int(f.attrs["stat_n_invalid_readings"]) == 8
        assert schema.read_strings(f, "skipped") == []


def test_bad_scans_are_kept_masked_and_listed_in_skip_mode(tmp_path):
    lines = scans()
    r = corridor(0.0)
    r[3] = float("nan")
    lines[5] = flaser(r, 0.0, 5.0)
    lines[7] = flaser(np.full(180, 81.83), 0.0, 7.0)
    lines.insert(9, "garbage")
    p = write_log(tmp_path, lines)
    run = tmp_path / "run"
    code, errors, stderr = extract_log(p, run, "--on-bad-input", "skip")
    assert code == 3 and errors == []
    assert "Warning: 3 bad input(s) skipped" in stderr
    with schema.open_artifact(run / "features.h5", "features") as f:
        assert schema.read_strings(f, "skipped") == [
            f"{p}:10: not a log record: 'garbage' is not a message name such as FLASER",
            f"{p}:6: scan 5 has 1 NaN/inf readings (kept, invalid readings masked)",
            f"{p}:8: scan 7 has no valid return (every reading is no-return, zero, negative, NaN or inf) "
            "(kept, invalid readings masked)",
        ]
        assert f["reference/ids"].shape == (10,) and f["working/ids"].shape == (10,)
        for key, ds in f["reference/laser/features"].items():  # masked: no NaN leaks into features
            if ds.dtype.kind == "f":
                assert not np.isnan(ds[()]).any(), key


def test_skip_mode_full_run_exits_3_with_every_artifact(tmp_path):
    lines = scans()
    lines.insert(3, "FLASER 180 1 2 3")
    p = write_log(tmp_path, lines)
    run = tmp_path / "run"
    code, errors, stderr = invoke(
        [
            "run",
            "-q",
            "-c",
            "configs/laser-log.yaml",
            "--set",
            f"dataset.path={p}",
            "--on-bad-input",
            "skip",
            "-o",
            str(run),
        ]
    )
    assert code == 3 and errors == [], stderr
    assert f"  {p}:4: FLASER announces 180 ranges but has 3" in stderr
    for name in ("features.h5", "binary.h5", "fim.h5", "model.h5", "matches.h5", "metrics.json"):
        assert (run / name).exists(), name
    # Up to date: still exit code 3, the skipped input is still there.
    code, _, _ = invoke(
        [
            "run",
            "-q",
            "-c",
            "configs/laser-log.yaml",
            "--set",
            f"dataset.path={p}",
            "--on-bad-input",
            "skip",
            "-o",
            str(run),
        ]
    )
    assert code == 3


def test_out_of_order_timestamps_in_a_laser_log_are_a_warning(tmp_path):
    lines = [
        flaser(corridor(-8 + 0.8 * i), -8 + 0.8 * i, t)
        for i, t in enumerate([0, 1, 2, 0, 0, 5, 6, 3, 8, 9, 10, 11, 1e9, 13, 14, 15, 16, 17, 18, 19])
    ]
    p = write_log(tmp_path, lines)
    run = tmp_path / "run"
    code, errors, stderr = extract_log(p, run)
    assert code == 0 and errors == []
    assert f"{p}: 3 timestamps are earlier than the one before; keeping file order" in stderr
    with schema.open_artifact(run / "features.h5", "features") as f:
        assert int(f.attrs["stat_n_unordered_timestamps"]) == 3
        assert f["reference/ids"].asstr()[()].tolist() == [str(i) for i in range(10)]  # file order


def test_real_intel_log_with_unordered_timestamps_loads_by_default():
    cfg = load(ROOT / "configs" / "laser-log.yaml", [f"dataset.path={need(INTEL)}"])
    d = load_dataset(cfg)
    assert d.stats["n_unordered_timestamps"] == 4 and d.skipped == []
    assert len(d.reference) + len(d.working) == 910


def _sequence(folder: Path, stamps: list[float]) -> None:
    folder.mkdir()
    rows = ["view,timestamp,x,y,theta"] + [f"v{i},{t},{0.8 * i - 8:.2f},0,0" for i, t in enumerate(stamps)]
    (folder / "poses.csv").write_text("\n".join(rows) + "\n")
    (folder / "laser.log").write_text(
        "\n".join(flaser(corridor(0.8 * i - 8), 0.8 * i - 8, t) for i, t in enumerate(sorted(stamps))) + "\n"
    )


def test_sequences_poses_csv_timestamps_going_backwards(tmp_path):
    _sequence(tmp_path / "ref", [0.0, 0.5, 1.5, 1.0, 2.0, 2.5])
    _sequence(tmp_path / "work", [10.0, 10.5, 11.0, 11.5])
    code, err = one_error(
        [
            "extract",
            "-q",
            "-c",
            "configs/sample.yaml",
            "--set",
            f"dataset.reference={tmp_path / 'ref'}",
            "--set",
            f"dataset.working={tmp_path / 'work'}",
            "-o",
            str(tmp_path / "run"),
        ]
    )
    assert code == 1
    assert err == (
        f"Error: {tmp_path / 'ref' / 'poses.csv'}:5: timestamp 1 is earlier than the previous row's 1.5 "
        "(sort the rows by time; views are paired with images and scans by time)"
    )


def test_sequences_with_sorted_poses_extract(tmp_path):
    _sequence(tmp_path / "ref", [0.0, 0.5, 1.0, 1.0, 2.0, 2.5])  # equal times are fine
    _sequence(tmp_path / "work", [10.0, 10.5, 11.0, 11.5])
    code, errors, stderr = invoke(
        [
            "extract",
            "-q",
            "-c",
            "configs/sample.yaml",
            "--set",
            f"dataset.reference={tmp_path / 'ref'}",
            "--set",
            f"dataset.working={tmp_path / 'work'}",
            "-o",
            str(tmp_path / "run"),
        ]
    )
    assert code == 0 and errors == [], stderr


# --------------------------------------------------------------------------- configuration


def config_error(tmp_path, text: str) -> tuple[int, str, Path]:
    c = tmp_path / "c.yaml"
    c.write_text(text)
    code, err = one_error(["run", "-c", str(c), "-o", str(tmp_path / "run")])
    return code, err, c


def test_config_that_is_not_yaml(tmp_path):
    code, err, c = config_error(tmp_path, "dataset: [unclosed\n  kind: x\n")
    assert code == 2
    assert err == f"Error: {c}:2: not valid YAML (fix the syntax; see configs/default.yaml)"


def test_config_that_is_not_a_mapping(tmp_path):
    code, err, c = config_error(tmp_path, "- dataset\n- model\n")
    assert code == 2
    assert err == (
        f"Error: {c}: the config must be a mapping of keys to values, not a list "
        "(see configs/default.yaml for the layout)"
    )


def test_config_with_wrong_types(tmp_path):
    code, err, c = config_error(tmp_path, "model:\n  max_iter: many\n")
    assert code == 2
    assert err == f"Error: {c}: model.max_iter must be an integer, not str 'many' (e.g. --set model.max_iter=100)"
    code, err, c = config_error(tmp_path, "model: 3\n")
    assert err == f"Error: {c}: model must be a mapping, not int 3 (see configs/default.yaml for its keys)"


def test_config_with_unknown_keys(tmp_path):
    code, err, c = config_error(tmp_path, "modell:\n  method: em\n")
    assert code == 2
    assert err == (
        f"Error: {c}: unknown key 'modell' (known keys: binarise, dataset, evaluate, extract, fim, map, match, model, "
        "parallel, seed)"
    )


def test_set_on_a_key_that_does_not_exist(tmp_path):
    code, err = one_error(["run", "--set", "extract.laser.no_such_key=1", "-o", str(tmp_path / "run")])
    assert code == 2
    assert err.startswith("Error: --set: unknown key 'extract.laser.no_such_key' (known keys under extract.laser: ")
    code, err = one_error(["run", "--set", "model.max_iter.deeper=1", "-o", str(tmp_path / "run")])
    assert code == 2
    assert (
        err == "Error: --set: model.max_iter must be an integer, not dict {'deeper': 1} (e.g. --set model.max_iter=100)"
    )


# --------------------------------------------------------------------------- artifacts


def test_artifact_of_another_kind(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    schema.write_artifact(run / "binary.h5", "matches", schema.Provenance({}, {}), lambda f: None)
    code, err = one_error(["build-fim", "-o", str(run)])
    assert code == 1
    assert err == (
        f"Error: {run / 'binary.h5'}: is a matches artifact, expected binary "
        "(give the binary.h5 written by `bmmplace binarise`)"
    )


def test_artifact_of_a_newer_schema(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    schema.write_artifact(run / "fim.h5", "fim", schema.Provenance({}, {}), lambda f: None)
    with h5py.File(run / "fim.h5", "a") as f:
        f.attrs["schema_version"] = schema.SCHEMA_VERSION + 1
    code, err = one_error(["train-em", "-o", str(run)])
    assert code == 1
    assert err == (
        f"Error: {run / 'fim.h5'}: schema version {schema.SCHEMA_VERSION + 1} is newer than this "
        f"bmmplace knows ({schema.SCHEMA_VERSION}) (upgrade bmmplace, or rerun `bmmplace build-fim` with --force)"
    )


def test_not_an_hdf5_file_under_an_artifact_name(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "fim.h5").write_bytes(b"half a file")
    code, err = one_error(["train-em", "-o", str(run)])
    assert code == 1
    assert err.startswith(f"Error: {run / 'fim.h5'}")


def test_artifact_whose_upstream_changed_since_it_was_made(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    old = schema.write_artifact(run / "binary.h5", "binary", schema.Provenance({"v": 1}, {}), lambda f: None)
    schema.write_artifact(run / "fim.h5", "fim", schema.Provenance({}, {"binary.h5": old}), lambda f: None)
    schema.write_artifact(run / "binary.h5", "binary", schema.Provenance({"v": 2}, {}), lambda f: None)
    code, err = one_error(["match", "-o", str(run)])
    assert code == 1
    assert err == (
        f"Error: {run / 'fim.h5'}: fim.h5 is stale: binary.h5 changed since it was made "
        "(rerun `bmmplace build-fim` (or `bmmplace run`))"
    )


# --------------------------------------------------------------------------- security


def test_paths_with_dotdot_write_only_inside_the_run_dir(tmp_path, monkeypatch):
    (tmp_path / "data" / "deep").mkdir(parents=True)
    write_log(tmp_path / "data", scans())
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    cfg = tmp_path / "data" / "deep" / "c.yaml"
    cfg.write_text(
        "dataset:\n  kind: laser-log\n  path: ../../data/deep/../scans.log\n"
        "  ground_truth: null\nmatch:\n  prior_file: ../../../../../../etc/x.csv\n"
    )
    before = {p for p in tmp_path.rglob("*")}
    monkeypatch.chdir(tmp_path / "data" / "deep")
    run = tmp_path / "runs" / "a" / ".." / "r"
    code, errors, stderr = invoke(["run", "-q", "-c", str(cfg), "-o", str(run)])
    assert code == 0, stderr
    new = {p for p in tmp_path.rglob("*")} - before
    inside = (tmp_path / "runs" / "r").resolve()
    outside = [str(p) for p in new if p.resolve() != inside and inside not in p.resolve().parents]
    # The only thing outside RUN_DIR is the folders on the way to it that -o names.
    assert sorted(outside) == [str(tmp_path / "runs"), str(tmp_path / "runs" / "a")], outside
    assert list(cwd.iterdir()) == []


def test_no_pickle_and_only_safe_yaml_in_the_code():
    for src in sorted((ROOT / "bmmplace").glob("*.py")) + sorted((ROOT / "scripts").glob("*.py")):
        text = src.read_text()
        assert not re.search(r"\b(c?pickle|joblib|dill|shelve|marshal)\b", text), src
        assert not re.search(r"yaml\.(unsafe_)?load\(|yaml\.load_all\(|Loader\s*=", text), src
        for call in re.findall(r"np\.load\([^\n]*", text):
            assert "allow_pickle=False" in call, (src, call)
        assert "eval(" not in text.replace("literal_eval(", ""), src
