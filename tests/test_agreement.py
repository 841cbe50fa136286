"""tools/agreement.py: a regenerated Table I against the committed one, cell by cell."""

import csv
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOOL = [sys.executable, str(ROOT / "tools" / "agreement.py")]
RESCUE = ["method", "n", "rescued", "optimal", "first_rescue_median"]


def write(folder: Path, cells: list[tuple], rescue: list[tuple]) -> str:
    folder.mkdir(parents=True)
    with open(folder / "table1.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["phase", "agent", "method", "n", "mean", "ci95_t", "paper_mean", "paper_ci95"])
        w.writerows((phase, agent, method, 10, mean, ci, 0, 0) for phase, agent, method, mean, ci in cells)
    with open(folder / "rescue.csv", "w", newline="") as f:
        csv.writer(f).writerows([RESCUE, *rescue])
    return str(folder)


def test_a_mean_outside_the_committed_interval_and_a_changed_rescue_count_are_named(tmp_path):
    committed = write(
        tmp_path / "old",
        [("after", "sum", "VDN", 20.9, 2.49), ("before", "sum", "VDN", 24.0, 0.0), ("after", "red", "VDN", 6.1, 1.0)],
        [("VDN", 10, 10, 9, 7050)],
    )
    regenerated = write(
        tmp_path / "new",
        [("after", "sum", "VDN", 18.5, 3.0), ("before", "sum", "VDN", 23.9, 0.1), ("after", "red", "VDN", 7.2, 1.0)],
        [("VDN", 10, 4, 3, 7350)],
    )
    proc = subprocess.run([*TOOL, committed, regenerated], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "1 of 3 cells" in out  # 18.5 is inside 20.9 ± 2.49; 23.9 is not 24 ± 0; 7.2 is outside 6.1 ± 1.0
    assert "| after | sum | VDN | 20.90 ± 2.49 | 18.50 ± 3.00 | yes |" in out
    assert "| before | sum | VDN | 24.00 ± 0.00 | 23.90 ± 0.10 | **no** |" in out
    assert "10/10 → 4/10 | 0.01 |" in out  # Fisher's exact test, two-sided: p = 0.0108


def test_a_folder_without_the_tables_is_a_one_line_error(tmp_path):
    proc = subprocess.run([*TOOL, str(tmp_path), str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.startswith("error: no table1.csv") and proc.stderr.count("\n") == 1
