"""Committed tables regenerate from the committed logs: results/at_failure's grid-world cell and Ant study tables,
written again into a temporary file by the command their README gives, equal the committed ones."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("table", ["grid_cell", "ant_study"])
def test_a_committed_table_regenerates_from_the_committed_logs(tmp_path, table):
    out = tmp_path / f"{table}.md"
    script = ROOT / "results" / "at_failure" / f"{table}.py"
    proc = subprocess.run([sys.executable, str(script), str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert out.read_text() == (ROOT / "results" / "at_failure" / f"{table}.md").read_text()
