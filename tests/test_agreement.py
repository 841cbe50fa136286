"""studies/agreement.py: a regenerated Table I against the committed one, cell by cell."""

import csv
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOOL = [sys.executable, str(ROOT / "studies" / "agreement.py")]
RESCUE = ["method", "n", "rescued", "optimal", "first_rescue_median"]


def write(folder: Path, cells: list[tuple], rescue: list[tuple], first_rescues: list[float]) -> str:
    """A report folder's table1.csv, rescue.csv and runs.csv (only the columns the tool reads)."""
    folder.mkdir(parents=True)
    with open(folder / "runs.csv", "w", newline="") as f:
        csv.writer(f).writerows(
            [["method", "env_id", "first_rescue"], *(("VDN", "gridworld", t) for t in first_rescues)]
        )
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
        [7050] * 5 + [7100] * 5,
    )
    regenerated = write(
        tmp_path / "new",
        [("after", "sum", "VDN", 18.5, 3.0), ("before", "sum", "VDN", 23.9, 0.1), ("after", "red", "VDN", 7.2, 1.0)],
        [("VDN", 10, 4, 3, 7350)],
        [2000] * 4 + ["nan"] * 6,  # four rescued early, six never: the never-rescued rank last
    )
    proc = subprocess.run([*TOOL, committed, regenerated], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "1 of 3 cells" in out  # 18.5 is inside 20.9 ± 2.49; 23.9 is not 24 ± 0; 7.2 is outside 6.1 ± 1.0
    assert "| after | sum | VDN | 20.90 ± 2.49 | 18.50 ± 3.00 | yes |" in out
    assert "| before | sum | VDN | 24.00 ± 0.00 | 23.90 ± 0.10 | **no** |" in out
    assert "10/10 → 4/10 | 0.01 |" in out  # Fisher's exact test, two-sided: p = 0.0108
    # Mann-Whitney: each of the ten beats the four early rescues and precedes the six that never came (they rank
    # last), U = 40 of 100, p = 0.46 (normal approximation with ties); a never counted as NaN would give nan
    assert out.rstrip().endswith("| 7050 → 7350 | 0.46 |")


def test_per_seed_tests_and_identical_logs_come_from_the_runs(tmp_path):
    """With --runs: the Mann-Whitney p of each cell from the summary.json files, and the same-log count."""
    folders = []
    for name, greens in (("old", [6, 6, 6, 6]), ("new", [6, 6, 6, -2])):
        runs = tmp_path / name / "runs"
        for seed, green in enumerate(greens, 1):
            run = runs / f"gridworld__vdn__{seed}"
            run.mkdir(parents=True)
            test = {"team_return": 18 + green, "returns": {"blue": 6, "red": 6, "green": green}}
            summary = {
                "method": "VDN",
                "before": test | {"team_return": 24, "returns": dict.fromkeys(test["returns"], 6)},
            }
            (run / "summary.json").write_text(json.dumps(summary | {"after": test}))
            (run / "eval.jsonl").write_text(f"{seed}\n" if seed < 3 else f"{name}\n")
        cells = [("after", "green", "VDN", 6.0, 0.0), ("before", "green", "VDN", 6.0, 0.0)]
        folders.append(write(tmp_path / name / "report", cells, [("VDN", 4, 4, 4, 50)], [50] * 4))
    proc = subprocess.run(
        [*TOOL, *folders, "--runs", str(tmp_path / "old" / "runs"), str(tmp_path / "new" / "runs")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert "| after | green | VDN | 6.00 ± 0.00 | 6.00 ± 0.00 | yes | 0.45 |" in proc.stdout  # U = 10 of 16
    assert "| before | green | VDN | 6.00 ± 0.00 | 6.00 ± 0.00 | yes | 1.00 |" in proc.stdout  # all the same
    assert "2 of 4 runs wrote the committed eval.jsonl byte for byte" in proc.stdout


def test_a_folder_without_the_tables_is_a_one_line_error(tmp_path):
    proc = subprocess.run([*TOOL, str(tmp_path), str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.startswith("error: no table1.csv") and proc.stderr.count("\n") == 1


def test_a_summary_that_is_not_a_grid_world_one_is_a_one_line_error(tmp_path):
    report = write(tmp_path / "report", [("after", "sum", "VDN", 20.9, 2.49)], [("VDN", 10, 10, 9, 7050)], [7050])
    run = tmp_path / "runs" / "gridworld__vdn__1"
    run.mkdir(parents=True)
    (run / "summary.json").write_text('{"method": "VDN"}')
    proc = subprocess.run(
        [*TOOL, report, report, "--runs", str(tmp_path / "runs"), str(tmp_path / "runs")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "is not a grid-world summary.json" in proc.stderr
