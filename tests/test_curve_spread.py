"""studies/curve_spread.py on hand-made curves: inside / below / above the references' range, the mean rank,
the exchangeable expectations, and one-line errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))
from curve_spread import spread  # noqa: E402


def write_run(d: Path, values, test=None):
    d.mkdir(parents=True)
    rows = [{"kind": "eval", "episode": 100 * (i + 1), "team_return": v} for i, v in enumerate(values)]
    rows += [{"kind": "test", "episode": 100 * len(values), "team_return": test}] if test is not None else []
    (d / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_counts_ranks_and_expectations():
    refs = [{e: 0.0 for e in (1, 2, 3, 4)}, {e: 1.0 for e in (1, 2, 3, 4)}, {e: 2.0 for e in (1, 2, 3, 4, 5)}]
    s = spread({1: 1.5, 2: -1.0, 3: 3.0, 4: 0.5, 5: 9.0}, refs)  # episode 5: not in every reference
    assert (s["n"], s["inside"], s["below"], s["above"]) == (4, 2, 1, 1)
    assert s["mean_rank"] == pytest.approx((3 + 1 + 4 + 2) / 4)
    assert s["expected_inside"] == pytest.approx(0.5) and s["expected_rank"] == pytest.approx(2.5)
    assert s["p"] == pytest.approx(11 / 16)  # P(at most 2 of 4 inside) at rate 0.5


def test_the_cli_reads_unfinished_runs_and_stops_at_until(tmp_path):
    for i, base in enumerate((0.0, 10.0)):
        write_run(tmp_path / f"ref{i}", [base + k for k in range(6)], test=base)
    write_run(tmp_path / "cand", [5.0, 5.0, 5.0, 50.0, 50.0, 50.0], test=5.0)
    cmd = [
        sys.executable,
        str(ROOT / "studies" / "curve_spread.py"),
        str(tmp_path / "cand"),
        "--reference",
        str(tmp_path / "ref0"),
        str(tmp_path / "ref1"),
        "--until",
        "300",
        "--metrics",
        "team_return",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "eval team_return, episodes 100-300: inside the references' range 3/3" in proc.stdout
    assert "test team_return" not in proc.stdout  # the tests sit at episode 600, past --until
    bad = subprocess.run(cmd[:3] + ["--reference", str(tmp_path / "ref0")], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.startswith("error: give at least two --reference runs")
