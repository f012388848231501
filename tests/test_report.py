"""The report: valid, non-trivial PNGs and an HTML page whose images all exist."""

from __future__ import annotations

import shutil
import struct
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from bmmplace.cli import cli
from bmmplace.evaluation.report import plot_fim, plot_posteriors, plot_pr_curves, plot_trajectory
from conftest import CAMPUS, INTEL

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def assert_real_picture(path: Path, min_side: int = 300) -> None:
    """A PNG that matplotlib drew something into: a sensible size and more than one colour."""
    import matplotlib.image as mpimg

    w, h = png_size(path)
    assert min(w, h) >= min_side and max(w, h) <= 4000, (path, w, h)
    img = mpimg.imread(path)
    assert img.ndim == 3
    rgb = img[..., :3].reshape(-1, 3)
    # Not blank: many non-white pixels, and several distinct colours (text, lines, fills).
    assert (rgb.min(axis=1) < 0.9).mean() > 0.01, path
    packed = (rgb * 255).astype(np.uint32) @ np.array([1 << 16, 1 << 8, 1], dtype=np.uint32)
    assert len(np.unique(packed)) > 8, path


class Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.imgs, self.links, self.tables, self.rows, self.text = [], [], 0, 0, []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src"))
        elif tag == "a":
            self.links.append(a.get("href"))
        elif tag == "table":
            self.tables += 1
        elif tag == "tr":
            self.rows += 1

    def handle_data(self, data):
        self.text.append(data)


def parse(path: Path) -> Page:
    p = Page()
    p.feed(path.read_text(encoding="utf-8"))
    p.close()
    return p


def _invoke(args):
    return CliRunner().invoke(cli, args)


@pytest.fixture(scope="module")
def intel_run(tmp_path_factory):
    if not INTEL.exists():
        pytest.skip(f"{INTEL} is not available")
    out = tmp_path_factory.mktemp("intel") / "run"
    res = _invoke(
        [
            "run",
            "-q",
            "-c",
            "configs/laser-log.yaml",
            "--set",
            f"dataset.path={INTEL}",
            "--set",
            "dataset.max_views=200",
            "--set",
            "binarise.laser.polar.enabled=true",
            "-o",
            str(out),
            "--combinations",
        ]
    )
    assert res.exit_code == 0, res.output
    res = _invoke(["report", "-q", str(out)])
    assert res.exit_code == 0, res.output
    return out, res


@pytest.mark.slow
def test_report_files_are_real_pictures(intel_run):
    run, _ = intel_run
    rep = run / "report"
    names = sorted(p.name for p in rep.glob("*.png"))
    assert "fim_laser.png" in names and "pr_curves.png" in names and "trajectory.png" in names
    posts = [n for n in names if n.startswith("posterior_")]
    assert len(posts) == 3
    for n in names:
        assert_real_picture(rep / n)
    # One panel per combination: the posterior picture grows with the table.
    assert png_size(rep / posts[0])[1] > 1500


@pytest.mark.slow
def test_html_links_only_files_that_exist(intel_run):
    run, _ = intel_run
    page = parse(run / "report" / "report.html")
    assert len(page.imgs) == len(list((run / "report").glob("*.png")))
    for src in page.imgs + page.links:
        assert not src.startswith(("/", "http:", "https:", "file:", "..")), src
        assert (run / "report" / src).is_file(), src
    # The metrics table and the combination table (16 rows + header).
    assert page.tables == 2
    n_rows = len((run / "combinations.csv").read_text().strip().splitlines())  # header + rows
    metrics_rows = sum(
        1
        for line in (run / "metrics.json").read_text().splitlines()
        if line.startswith('  "') and not line.startswith('  "provenance"')
    )
    assert page.rows == n_rows + metrics_rows + 1
    text = "".join(page.text)
    assert "laser/boundary+hu+lines" in text and "tfidf-l1 (laser)" in text


@pytest.mark.slow
def test_report_command_prints_the_table_and_the_path(intel_run):
    run, res = intel_run
    lines = res.output.strip().splitlines()
    assert lines[0].startswith("| combination | method | bits | recall@1")
    assert lines[-1] == f"report: {run / 'report' / 'report.html'}"
    # The laser rows of the table of the eight blocks (polar on, with D2, the pairs and the
    # shape contexts): each alone, each left out, the paper's three, all.
    assert sum(1 for line in lines if line.startswith("| laser")) == 18


@pytest.mark.slow
def test_queries_by_id_and_position(intel_run, tmp_path):
    run = tmp_path / "copy"
    shutil.copytree(intel_run[0], run)
    res = _invoke(["report", "-q", str(run), "--queries", "5,107"])  # position 5; id '107'
    assert res.exit_code == 0, res.output
    posts = sorted(p.name for p in (run / "report").glob("posterior_*.png"))
    assert posts == ["posterior_0005_105.png", "posterior_0007_107.png"]  # earlier pictures removed
    res = _invoke(["report", "-q", str(run), "--queries", "500"])
    assert res.exit_code == 2
    assert res.stderr.strip() == "Error: config: working view position 500 is out of range (give positions 0..99)"


@pytest.mark.slow
def test_stale_table_is_left_out(intel_run, tmp_path):
    run = tmp_path / "copy"
    shutil.copytree(intel_run[0], run)
    res = _invoke(
        [
            "evaluate",
            "-q",
            "-c",
            "configs/laser-log.yaml",
            "--set",
            f"dataset.path={INTEL}",
            "--set",
            "dataset.max_views=200",
            "--set",
            "binarise.laser.polar.enabled=true",
            "--set",
            "evaluate.radius_m=2.0",
            "-o",
            str(run),
        ]
    )
    assert res.exit_code == 0, res.output
    res = _invoke(["report", str(run)])
    assert res.exit_code == 0, res.output
    assert "from another evaluation than metrics.json" in res.stderr
    assert "| combination |" not in res.stdout
    page = parse(run / "report" / "report.html")
    assert page.tables == 1
    assert not (run / "report" / "combinations.csv").exists()
    assert "bmmplace evaluate --combinations" in "".join(page.text)


def test_report_errors(tmp_path):
    res = _invoke(["report", str(tmp_path / "nope")])
    assert res.exit_code == 2
    assert res.stderr.strip() == (
        f"Error: {tmp_path / 'nope'}: run directory not found "
        "(give the -o/--out directory of a finished `bmmplace run`)"
    )
    (tmp_path / "empty").mkdir()
    res = _invoke(["report", str(tmp_path / "empty")])
    assert res.exit_code == 1
    assert res.stderr.strip() == (
        f"Error: {tmp_path / 'empty' / 'metrics.json'}: metrics.json not found "
        f"(run `bmmplace run -o {tmp_path / 'empty'}` (or `bmmplace evaluate`) first)"
    )


@pytest.mark.slow
def test_campus_without_poses_or_combinations(tmp_path):
    if not CAMPUS.exists():
        pytest.skip(f"{CAMPUS} is not available")
    out = tmp_path / "campus"
    res = _invoke(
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
        ]
    )
    assert res.exit_code == 0, res.output
    res = _invoke(["report", "-q", str(out), "--queries", "P1070508.png"])
    assert res.exit_code == 0, res.output
    names = sorted(p.name for p in (out / "report").glob("*.png"))
    assert names == ["fim_camera1.png", "posterior_0002_P1070508.png", "pr_curves.png"]  # no poses: no trajectory
    for n in names:
        assert_real_picture(out / "report" / n, min_side=250)
    page = parse(out / "report" / "report.html")
    assert all((out / "report" / s).is_file() for s in page.imgs) and len(page.imgs) == 3


# --------------------------------------------------------------------------- plots alone


def test_plot_functions_on_synthetic_data(tmp_path):
    import scipy.sparse as sp

    rng = np.random.default_rng(0)
    fim = sp.csr_matrix(rng.random((3000, 50)) < 0.05)
    blocks = ["camera1/sift"] * 2990 + ["laser/lines"] * 10  # a 10-bit block beside 2990
    assert_real_picture(plot_fim(tmp_path / "f.png", fim, blocks, title="synthetic"))
    truth = np.zeros(50, bool)
    truth[[10, 11]] = True
    post = np.full(50, 0.01)
    post[11] = 0.51
    assert_real_picture(
        plot_posteriors(tmp_path / "p.png", [("a", post, 11), ("b", post[::-1], 38)], truth, title="synthetic")
    )
    curves = [
        ("a", np.array([0.1, 0.5]), np.array([1.0, 0.6]), "mixture"),
        ("laser/x", np.array([0.2]), np.array([0.5]), "mixture"),
        ("all", np.array([0.3, 0.6]), np.array([1.0, 0.7]), "run"),
        ("cosine (all)", np.array([0.2, 0.55]), np.array([0.9, 0.6]), "cosine"),
    ]
    assert_real_picture(plot_pr_curves(tmp_path / "r.png", curves, title="synthetic"))
    ref = np.c_[np.arange(50.0), np.zeros(50), np.zeros(50)]
    t = np.zeros((40, 50), bool)
    t[np.arange(40), np.arange(40)] = True
    best = np.arange(40)
    best[::5] = 49
    assert_real_picture(plot_trajectory(tmp_path / "t.png", ref, ref[:40] + [0, 1, 0], best, t, title="synthetic"))


@pytest.mark.slow
def test_unlabelled_image_folders(tmp_path):
    """No ground truth at all: the report still draws the FIM and the posteriors."""
    if not CAMPUS.exists():
        pytest.skip(f"{CAMPUS} is not available")
    out = tmp_path / "campus"
    res = _invoke(
        [
            "run",
            "-q",
            "-c",
            "configs/image-folders.yaml",
            "--set",
            f"dataset.reference={CAMPUS}",
            "--set",
            f"dataset.working={CAMPUS / 'holdout'}",
            "-o",
            str(out),
        ]
    )
    assert res.exit_code == 0, res.output
    res = _invoke(["report", "-q", str(out)])
    assert res.exit_code == 0, res.output
    names = sorted(p.name for p in (out / "report").glob("*.png"))
    assert "fim_camera1.png" in names and "pr_curves.png" not in names
    assert len([n for n in names if n.startswith("posterior_")]) == 3
