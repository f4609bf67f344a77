"""Shared fixtures: the repo root and the real data in ../shared/data (skipped cleanly when absent)."""
from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: spinning threads stall on shared cores

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture
def repo() -> Path:
    return REPO


@pytest.fixture
def shared_data():
    """Return a function name -> Path of ../shared/data/<name>, skipping the test when absent."""
    def get(name: str) -> Path:
        p = SHARED_DATA / name
        if not p.is_dir():
            pytest.skip(f"real data {p} not present")
        return p
    return get
