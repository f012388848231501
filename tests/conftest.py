"""Shared fixtures: where the real data lives, and small run helpers; the Hypothesis profiles."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import settings

# CI (CI=true): the same examples on every run, so a red build is reproducible and never flaky;
# locally Hypothesis keeps exploring new examples.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI") == "true":
    settings.load_profile("ci")

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "datasets"
INTEL = SHARED / "laser" / "intel-corrected.log.gz"
ACES = SHARED / "laser" / "aces-corrected.log.gz"
KILLIAN = SHARED / "laser" / "killian.g2o.gz"
CAMPUS = SHARED / "images" / "campus"
SAMPLE = ROOT / "data_samples" / "floor"


def h5_datasets(path: Path) -> dict:
    """Every dataset of an HDF5 file by its path, plus ``@attrs``: the root attributes but ``created``."""
    out = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = obj.asstr()[()] if obj.dtype.kind == "O" else obj[()]

        f.visititems(visit)
        out["@attrs"] = {k: v for k, v in f.attrs.items() if k != "created"}
    return out


def assert_same_h5(a: Path, b: Path, skip=(), rtol: float = 0.0) -> None:
    """Two artifacts hold the same datasets, dtypes and values (and the same cache key and
    provenance); datasets whose last name is in ``skip`` (e.g. timings) are not compared;
    ``rtol`` > 0 compares floating-point datasets to that relative tolerance (sums formed in
    another order)."""
    da, db = h5_datasets(a), h5_datasets(b)
    assert sorted(da) == sorted(db)
    assert da.pop("@attrs") == db.pop("@attrs")  # same config and inputs: the same cache key
    for key in da:
        if key.split("/")[-1] in skip:
            continue
        assert da[key].dtype == db[key].dtype, key
        if rtol and da[key].dtype.kind == "f":
            np.testing.assert_allclose(da[key], db[key], rtol=rtol, atol=rtol, err_msg=key)
        else:
            np.testing.assert_array_equal(da[key], db[key], err_msg=key)


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} is not available")
    return path


@pytest.fixture
def intel():
    return need(INTEL)


@pytest.fixture
def campus():
    return need(CAMPUS)


@pytest.fixture(autouse=True)
def _one_process_in_the_fast_suite(request, monkeypatch):
    """``make test-fast`` runs the stages in the test's process: a pool of spawned workers costs
    about a second a stage, most of a small run.  ``test_parallel`` keeps its pools, and the full
    suite (``make test``) runs every stage with the default engine."""
    if "not slow" not in (request.config.getoption("markexpr") or "") or request.module.__name__.endswith(
        "test_parallel"
    ):
        return
    from bmmplace import parallel

    monkeypatch.setattr(parallel.Engine, "in_process", property(lambda self: self.engine == "local"))
