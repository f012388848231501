"""Shared fixtures: where the real data lives, and small run helpers."""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "datasets"
INTEL = SHARED / "laser" / "intel-corrected.log.gz"
ACES = SHARED / "laser" / "aces-corrected.log.gz"
KILLIAN = SHARED / "laser" / "killian.g2o.gz"
CAMPUS = SHARED / "images" / "campus"
SAMPLE = ROOT / "data_samples" / "floor"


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
