"""Shared pytest set-up: the repo root on sys.path (tests import the scripts to compare them) and the
`shared_dir` fixture pointing at ../shared (real motion clips, the released policy), skipped where absent."""
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SHARED = ROOT.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared is not present beside the repo")
    return SHARED


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return ROOT


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long CPU runs, enabled with YAHMP_SLOW=1")
