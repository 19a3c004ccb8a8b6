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


def formats_sections() -> dict:
    """FORMATS.md as {heading: [table, ...]}, a table being its rows (lists of cell strings, header first, the
    |---| line dropped); every ## and ### heading starts a section. Tests compare these tables with the code."""
    sections, name = {}, None
    for line in (ROOT / "FORMATS.md").read_text().splitlines():
        if line.startswith("#"):
            name = line.lstrip("#").strip()
            sections[name], table = [], None
            continue
        if name is None:
            continue
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").replace("\\|", "\0").split("|")]
            cells = [c.replace("\0", "|") for c in cells]
            if set("".join(cells)) <= set("-: "):
                continue
            if table is None:
                table = []
                sections[name].append(table)
            table.append(cells)
        else:
            table = None
    return sections


def backticked(cell: str) -> list:
    """The `names` of a table cell (a cell may list several keys)."""
    return cell.split("`")[1::2]
