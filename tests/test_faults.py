"""Faults in unattended runs: SIGKILL at several points, two runs at once, a full disk, a
read-only run directory.

Every test drives real ``bmmplace`` subprocesses.  A kill is timed on what the run shows — a
stage's ``running`` log line on stderr, or extraction checkpoints appearing on disk — never on
a hook in the code.  After a fault every ``.h5`` under a final name must open as a valid
artifact of its kind, and a resumed ``run`` must end with the same results as an uninterrupted
one (``matches.h5`` ``log_posterior``; ``features.h5`` dataset by dataset).
"""

from __future__ import annotations

import math
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bmmplace import pipeline, schema
from conftest import CAMPUS, KILLIAN, assert_same_h5, need

ROOT = Path(__file__).resolve().parents[1]
FILES = ["features.h5", "binary.h5", "fim.h5", "model.h5", "matches.h5", "metrics.json"]
RUNNING = re.compile(r"INFO\s+(\S+)\s+running -> ")


def bmm(*args: str) -> list[str]:
    return [sys.executable, "-m", "bmmplace.cli", *args]


def killian_args(run: Path) -> list[str]:
    return [
        "run",
        "-c",
        "configs/laser-log.yaml",
        "--set",
        f"dataset.path={need(KILLIAN)}",
        "--set",
        "dataset.max_views=2400",
        # The geometric verification would add a minute to each of these runs and is not what
        # they test (test_scanmatch, test_end_to_end); without it match still takes seconds.
        "--set",
        "match.verify.enabled=false",
        "-o",
        str(run),
    ]


def corridor_log(path: Path, n: int = 24) -> Path:
    """A small synthetic FLASER log: a robot driving down a closed rectangular corridor."""
    rows = []
    a = -math.pi / 2 + math.pi / 180 * np.arange(180)
    c, s = np.cos(a), np.sin(a)
    for i in range(n):
        x = -8 + 16 * i / n
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(c > 1e-9, (10 - x) / c, np.where(c < -1e-9, (-10 - x) / c, np.inf))
            ty = np.where(np.abs(s) > 1e-9, (2.0 + (i % 3) * 0.5) / np.abs(s), np.inf)
        r = np.minimum(tx, ty)
        r = " ".join(f"{v:.3f}" for v in np.where(r > 80, 81.83, r))
        rows.append(f"FLASER 180 {r} {x:.3f} 0 0 {x:.3f} 0 0 {i}.0 host {i}.0")
    path.write_text("\n".join(rows) + "\n")
    return path


def check_run_dir(run: Path) -> list[str]:
    """Every .h5 under a final name opens as its kind; checkpoints are readable. Returns the names."""
    present = []
    for p in sorted(run.iterdir()):
        if p.name in ("peers.h5", "combinations.h5"):
            # evaluate's tables (checkpoint format, no kind): written atomically, so readable.
            assert schema.read_checkpoint(p) is not None, f"unreadable {p}"
        elif p.suffix == ".h5":
            assert p.name in schema.KIND_BY_FILE, f"unexpected {p}"
            schema.open_artifact(p, schema.KIND_BY_FILE[p.name].name).close()
            present.append(p.name)
        elif p.name == "metrics.json":
            assert pipeline.artifact_key(p) is not None
            present.append(p.name)
    for p in (run / ".partial").rglob("*.h5") if (run / ".partial").exists() else ():
        assert schema.read_checkpoint(p) is not None, f"unreadable checkpoint {p}"
    return present


def log_posterior(run: Path) -> np.ndarray:
    with schema.open_artifact(run / "matches.h5", "matches") as f:
        return f["log_posterior"][()]


def run_until(args: list[str], stage: str, *, after: float = 0.0) -> subprocess.Popen:
    """Start ``bmmplace``; SIGKILL it once ``stage`` logs ``running`` (plus ``after`` seconds)."""
    proc = subprocess.Popen(bmm(*args), cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    seen = []
    for line in proc.stderr:
        seen.append(line)
        m = RUNNING.search(line)
        if m and m.group(1) == stage:
            time.sleep(after)
            proc.send_signal(signal.SIGKILL)
            break
    proc.stderr.close()
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "".join(seen)
    return proc


@pytest.fixture(scope="module")
def killian_reference(tmp_path_factory):
    run = tmp_path_factory.mktemp("uninterrupted") / "run"
    res = subprocess.run(bmm(*killian_args(run), "-q"), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return run


# --------------------------------------------------------------------------- SIGKILL


@pytest.mark.slow
@pytest.mark.parametrize("stage, after", [("binarise", 0.0), ("train-em", 0.1), ("match", 0.0), ("evaluate", 0.0)])
def test_sigkill_during_a_stage_then_resume(killian_reference, tmp_path, stage, after):
    run = tmp_path / "run"
    run_until(killian_args(run), stage, after=after)
    present = check_run_dir(run)
    order = [s.name for s in pipeline.STAGES]
    done = [s.filename for s in pipeline.STAGES[: order.index(stage)]]
    assert set(done) <= set(present)
    if stage == "train-em":  # train-em takes about a second here: killed inside it
        assert "model.h5" not in present
    first_missing = next(s.name for s in pipeline.STAGES if s.filename not in present)
    res = subprocess.run(bmm(*killian_args(run)), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    ran = RUNNING.findall(res.stderr)
    assert ran[0] == first_missing, res.stderr  # resumes at the first incomplete stage
    assert check_run_dir(run) == sorted(FILES)
    np.testing.assert_array_equal(log_posterior(run), log_posterior(killian_reference))


@pytest.mark.slow
def test_sigkill_during_extract_resumes_from_checkpoints(tmp_path):
    campus = need(CAMPUS)
    args = [
        "extract",
        "-c",
        "configs/image-folders.yaml",
        "--set",
        f"dataset.reference={campus}",
        "--set",
        f"dataset.working={campus / 'holdout'}",
        "--set",
        "extract.vision.n_features=60",
        "--set",
        "extract.chunk_size=2",
    ]
    run, whole = tmp_path / "run", tmp_path / "whole"
    proc = subprocess.Popen(bmm(*args, "-o", str(run)), cwd=ROOT, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if len(list(run.glob(".partial/extract-*/*.h5"))) >= 3:
                break
            time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "extract finished before it could be killed"
    check_run_dir(run)
    assert not (run / "features.h5").exists()
    done = sorted(run.glob(".partial/extract-*/*.h5"))
    assert len(done) >= 3
    res = subprocess.run(bmm(*args, "-o", str(run)), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stderr.count("from checkpoint") >= len(done), res.stderr
    assert not list(run.glob(".partial/extract-*"))  # cleaned up once features.h5 is written
    res = subprocess.run(bmm(*args, "-q", "-o", str(whole)), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert_same_h5(run / "features.h5", whole / "features.h5")


# --------------------------------------------------------------------------- concurrency


@pytest.mark.slow
def test_two_runs_on_one_run_dir_never_both_write(killian_reference, tmp_path):
    # The second run starts once the first has taken the lock and is running a stage, so the
    # two overlap for certain: RunLock (no wait) must refuse the second, and the first finishes
    # as if alone.
    run = tmp_path / "run"
    first = subprocess.Popen(
        bmm(*killian_args(run)), cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True
    )
    seen = []
    for line in first.stderr:
        seen.append(line)
        if RUNNING.search(line):
            break
    assert first.poll() is None, "".join(seen)
    second = subprocess.run(bmm(*killian_args(run), "-q"), cwd=ROOT, capture_output=True, text=True, timeout=300)
    seen += first.stderr.read()
    first.stderr.close()
    assert first.wait(timeout=300) == 0, "".join(seen)
    assert second.returncode == 1, second.stderr
    assert second.stderr.strip() == (
        f"Error: {run}: run directory is in use by process {first.pid} (wait for it to finish, or use another -o/--out)"
    )
    assert check_run_dir(run) == sorted(FILES)
    np.testing.assert_array_equal(log_posterior(run), log_posterior(killian_reference))


# --------------------------------------------------------------------------- disk full, read-only


def _fsize_limit(n: int):
    def apply():
        # CPython ignores SIGXFSZ, so a write past the limit fails with EFBIG, as on a full disk.
        resource.setrlimit(resource.RLIMIT_FSIZE, (n, n))

    return apply


def _small_run(tmp_path: Path) -> tuple[list[str], Path]:
    log = corridor_log(tmp_path / "corridor.log")
    run = tmp_path / "run"
    args = ["run", "-c", "configs/laser-log.yaml", "--set", f"dataset.path={log}", "-o", str(run)]
    res = subprocess.run(bmm(*args, "-q"), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return args, run


@pytest.mark.slow
@pytest.mark.parametrize("limit", ["tiny", "below-largest"])
def test_disk_full_is_one_clean_error_and_keeps_previous_artifacts(tmp_path, limit):
    args, run = _small_run(tmp_path)
    before = {name: pipeline.artifact_key(run / name) for name in FILES}
    sizes = sorted((run / name).stat().st_size for name in FILES if name.endswith(".h5"))
    n = 2048 if limit == "tiny" else sizes[-1] // 2  # the smaller artifacts still fit
    assert limit == "tiny" or sizes[0] < n
    # Another config value: every stage reruns and writes again.
    res = subprocess.run(
        bmm(*args, "-q", "--set", "extract.laser.hist_bins=31"),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=_fsize_limit(n),
    )
    assert res.returncode == 1, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.stderr
    assert re.fullmatch(
        rf"Error: {re.escape(str(run))}/\S+: cannot write (artifact|checkpoint|file): File too large "
        r"\(check free disk space and that the run directory is writable\)",
        lines[0],
    ), lines[0]
    assert not list(run.rglob("*.tmp"))
    check_run_dir(run)
    after = {name: pipeline.artifact_key(run / name) for name in FILES}
    changed = [name for name in FILES if after[name] != before[name]]
    assert len(changed) < len(FILES)  # at least the failed stage kept its old artifact
    for name in FILES:  # each is either the old one or a complete new one
        assert after[name] is not None, name


@pytest.mark.slow
def test_read_only_run_dir(tmp_path):
    args, run = _small_run(tmp_path)
    before = {name: (run / name).read_bytes() for name in FILES}
    script = f'mount --bind {run} {run} && mount -o remount,bind,ro {run} && exec "$@"'
    probe = subprocess.run(["unshare", "-m", "sh", "-c", script, "sh", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot make a read-only bind mount here: {probe.stderr.strip()}")
    res = subprocess.run(
        ["unshare", "-m", "sh", "-c", script, "sh", *bmm(*args, "-q", "--force")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 1, res.stderr
    assert res.stderr.strip() == (
        f"Error: {run / '.lock'}: cannot create the run directory's lock: "
        "Read-only file system (check that the run directory is writable)"
    )
    assert {name: (run / name).read_bytes() for name in FILES} == before


def test_run_dir_that_is_a_file(tmp_path):
    log = corridor_log(tmp_path / "corridor.log")
    target = tmp_path / "not-a-dir"
    target.write_text("x")
    res = subprocess.run(
        bmm("run", "-c", "configs/laser-log.yaml", "--set", f"dataset.path={log}", "-o", str(target)),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2
    assert res.stderr.strip() == (
        f"Error: Invalid value for '-o' / '--out': Directory '{target}' is a file. (see `bmmplace run --help`)"
    )
    assert target.read_text() == "x"
