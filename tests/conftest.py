"""Shared pytest set-up: the repo root on sys.path (tests import the scripts to compare them) and the
`shared_dir` fixture pointing at ../shared (real motion clips, the released policy), skipped where absent."""
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SHARED = Path(os.environ.get("YAHMP_SHARED", ROOT.parent / "shared"))  # data that does not ship with the repo


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The folder of files the repo does not ship: policies/ (the released g1_yahmp.onnx, twist2_1017_25k.onnx) and
    motions/ (real retargeted clips and their originals); $YAHMP_SHARED, default ../shared beside the repo."""
    if not SHARED.is_dir():
        pytest.skip(f"needs {SHARED} (YAHMP_SHARED): the released policies (policies/g1_yahmp.onnx, "
                    "policies/twist2_1017_25k.onnx) and real clips (motions/); not present")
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


def skip_without_gl():
    """Skips the calling test, saying why and what would help (the scripts' gl_help), only where no offscreen GL
    backend can make a context here: neither EGL (a GPU's driver, or Mesa on the CPU) nor OSMesa."""
    import yahmp_eval
    if all(yahmp_eval.gl_probe(b) for b in ("egl", "osmesa")):
        pytest.skip(f"needs offscreen OpenGL: {yahmp_eval.gl_help()}")


def spawned_children(pid: int) -> list:
    """The multiprocessing spawn workers among the children of process `pid` (from /proc)."""
    kids = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid and \
                    b"spawn_main" in (d / "cmdline").read_bytes():
                kids.append(int(d.name))
        except (OSError, ValueError, IndexError):
            pass
    return kids
