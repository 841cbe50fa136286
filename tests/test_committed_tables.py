"""Committed tables regenerate from the committed logs: results/at_failure's grid-world cell and Ant study tables,
written again into a temporary file by the command their README gives, equal the committed ones; so do the
tools/report.py tables of results/table1/ and results/ant_first/."""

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


@pytest.mark.parametrize("study", ["table1", "ant_first"])
def test_a_studys_report_tables_regenerate_from_its_runs(tmp_path, study):
    """results/<study>/'s tables are tools/report.py's on results/<study>/runs/ (the command its README gives)."""
    folder = ROOT / "results" / study
    cmd = [sys.executable, str(ROOT / "tools" / "report.py"), "--runs-dir", str(folder / "runs"), "--no-figures"]
    proc = subprocess.run([*cmd, "--out-dir", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    written = sorted(p.name for p in tmp_path.iterdir())
    assert written == sorted(p.name for p in folder.iterdir() if p.suffix in (".md", ".csv") and p.name != "README.md")
    for name in written:
        assert (tmp_path / name).read_text() == (folder / name).read_text(), name
