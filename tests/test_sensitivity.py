"""studies/sensitivity.py on synthetic logs with known answers: cells, rescue and collapse counts, the censored
median of the first rescue, Fisher's p, the paper's-picture flag, and refusal of mixed protocols."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GRID = ["blue", "red", "orange", "green"]


def fake_run(runs, name, method, seed, lr, rescue_at=None, final=22.0, **config):
    """A grid-world run (malfunction at 100, evals every 10 to 200) whose green is first rescued at eval
    episode `rescue_at` (None: never) and whose final test team return is `final`."""
    d = runs / name
    d.mkdir(parents=True)
    cfg = {"method": method, "env_id": "gridworld", "agents": GRID, "seed": seed, "learning_rate": lr}
    cfg |= {"total_episodes": 200, "malfunction_episode": 100, "malfunction_agent": "green"} | config
    (d / "config.json").write_text(json.dumps(cfg))

    def row(kind, episode, phase, rescued, team):
        consumed = {"blue": True, "red": True, "orange": True, "green": rescued}
        return {"kind": kind, "episode": episode, "phase": phase, "team_return": team, "consumed": consumed}

    rows = [row("eval", e, "before", True, 24.0) for e in range(10, 101, 10)]
    rows += [row("eval", e, "after", rescue_at is not None and e >= rescue_at, 10.0) for e in range(110, 201, 10)]
    (d / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    after = row("test", 200, "after", rescue_at is not None, final)
    summary = {"method": method, "env_id": "gridworld", "seed": seed, "before": row("test", 100, "before", True, 24.0)}
    (d / "summary.json").write_text(
        json.dumps(summary | {"after": after, "total_episodes": 200, "malfunction_episode": 100})
    )


def run_tool(runs, out):
    cmd = [sys.executable, str(ROOT / "studies" / "sensitivity.py"), "--runs-dir", str(runs), "--out-dir", str(out)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_cells_counts_and_the_papers_picture(tmp_path):
    runs = tmp_path / "runs"
    for seed in range(1, 5):  # lr 1e-3: VDN collapses in 3 of 4 runs, CA-VDN rescues all, at 110-140
        collapsed = seed <= 3
        fake_run(runs, f"v3_{seed}", "VDN", seed, 1e-3, None if collapsed else 150, -40.0 if collapsed else 22.0)
        fake_run(runs, f"c3_{seed}", "CA-VDN", seed, 1e-3, 100 + 10 * seed)
        fake_run(runs, f"v4_{seed}", "VDN", seed, 1e-4, 150)  # lr 1e-4: both rescue, VDN later
        fake_run(runs, f"c4_{seed}", "CA-VDN", seed, 1e-4, 120, td_loss="squared")
    proc = run_tool(runs, tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    rows = {(r["learning_rate"], r["method"]): r for r in csv_rows(tmp_path / "out" / "sensitivity.csv")}
    assert rows["0.001", "VDN"]["rescued"] == "1" and rows["0.001", "VDN"]["collapsed"] == "3"
    assert rows["0.001", "VDN"]["never_rescued"] == "3" and rows["0.001", "VDN"]["first_rescue_median"] == "inf"
    assert rows["0.001", "CA-VDN"]["first_rescue_median"] == "20"  # rescues 10, 20, 30, 40 after: inverted-CDF median
    assert float(rows["0.001", "CA-VDN"]["rescued_lo"]) == pytest.approx(0.5101, abs=1e-3)  # Wilson 4/4
    versus = {r["learning_rate"]: r for r in csv_rows(tmp_path / "out" / "versus.csv")}
    assert float(versus["0.001"]["fisher_p"]) == pytest.approx(10 / 70)  # [[4, 0], [1, 3]], by hand
    assert versus["0.001"]["paper_picture"] == "True" and versus["0.0001"]["paper_picture"] == "False"
    assert versus["0.0001"]["ca_first_rescue_median"] == "20" and versus["0.0001"]["vdn_first_rescue_median"] == "50"
    assert float(versus["0.0001"]["mann_whitney_p"]) < 0.05
    assert (tmp_path / "out" / "fig_sensitivity.png").stat().st_size > 1000
    pooled = {r["pairs_of"]: r for r in csv_rows(tmp_path / "out" / "pooled.csv")}
    every = pooled["every cell"]  # 8 pairs: CA-VDN alone rescues in 3 (lr 1e-3 seeds 1-3), both in 5
    assert [every[k] for k in ("pairs", "both", "ca_only", "vdn_only", "neither")] == ["8", "5", "3", "0", "0"]
    assert float(every["mcnemar_p"]) == pytest.approx(2 * 0.5**3)  # 3 discordant pairs, all one way
    assert (every["ca_first"], every["vdn_first"], every["ties"]) == ("8", "0", "0")  # 110-140 against 150/never
    assert float(every["sign_p"]) == pytest.approx(2 * 0.5**8)
    assert (every["ca_only_collapsed"], every["vdn_only_collapsed"]) == ("0", "3")  # VDN's -40 at lr 1e-3
    assert float(every["collapse_mcnemar_p"]) == pytest.approx(2 * 0.5**3)
    other = pooled["the non-default cells"]  # lr 1e-4, squared, push 1 is the default cell
    assert other["pairs"] == "4" and float(other["sign_p"]) == pytest.approx(2 * 0.5**4)


def csv_rows(path):
    import csv

    with open(path) as f:
        return list(csv.DictReader(f))


def test_mixed_protocols_are_refused(tmp_path):
    runs = tmp_path / "runs"
    fake_run(runs, "a", "VDN", 1, 1e-3, 150)
    fake_run(runs, "b", "VDN", 2, 1e-3, 150, malfunction_mode="random")
    proc = run_tool(runs, tmp_path / "out")
    assert proc.returncode == 2 and proc.stderr.startswith("error: b has another protocol than a")


def test_runs_from_before_the_malfunction_options_pool_with_their_defaults(tmp_path):
    """A config.json written before --malfunction-mode / --detection existed is the immobile oracle protocol."""
    runs = tmp_path / "runs"
    fake_run(runs, "a", "VDN", 1, 1e-4, 150, malfunction_mode="immobile", detection="oracle")
    fake_run(runs, "b", "VDN", 2, 1e-4, 150)
    proc = run_tool(runs, tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    (row,) = csv_rows(tmp_path / "out" / "sensitivity.csv")
    assert (row["method"], row["n"], row["rescued"]) == ("VDN", "2", "2")


def test_a_vdn_that_lost_the_optimum_before_the_malfunction_is_not_the_papers_collapse(tmp_path):
    """The paper's picture needs VDN healthy at the malfunction and below 0 at the end: runs whose before-test
    is already below 0 (lost the optimum before any malfunction) collapse, but not as the paper's VDN did."""
    runs = tmp_path / "runs"
    for seed in range(1, 4):
        fake_run(runs, f"v_{seed}", "VDN", seed, 1e-3, None, -40.0)
        fake_run(runs, f"c_{seed}", "CA-VDN", seed, 1e-3, 120)
    for d in runs.glob("v_*"):  # before-test below 0 too
        summary = json.loads((d / "summary.json").read_text())
        summary["before"]["team_return"] = -60.0
        (d / "summary.json").write_text(json.dumps(summary))
    proc = run_tool(runs, tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    (versus,) = csv_rows(tmp_path / "out" / "versus.csv")
    assert versus["vdn_collapses"] == "False" and versus["paper_picture"] == "False"
    assert "| lr 0.001, squared, push 1 | VDN | 3 | 0/3 " in (tmp_path / "out" / "sensitivity.md").read_text()


def test_pairs_tie_when_neither_or_both_rescue_at_the_same_eval():
    sys.path.insert(0, str(ROOT / "studies"))
    from sensitivity import paired_outcomes

    nan = float("nan")

    def out(seed, rescued, first):
        return {"seed": seed, "rescued": rescued, "first_rescue": first, "before": 24.0, "collapsed": not rescued}

    cells = {
        (1e-3, "squared", 1.0): {
            "CA-VDN": [out(1, False, nan), out(2, True, 50.0), out(3, False, 90.0)],
            "VDN": [out(1, False, nan), out(2, True, 50.0), out(3, True, 40.0), out(4, True, 1.0)],
        }
    }
    o = paired_outcomes(cells)  # seed 4 has no CA-VDN run: unpaired, left out
    assert (o["pairs"], o["both"], o["ca_only"], o["vdn_only"], o["neither"]) == (3, 1, 0, 1, 1)
    assert (o["ca_first"], o["vdn_first"], o["ties"]) == (0, 1, 2) and o["sign_p"] == 1.0 and o["mcnemar_p"] == 1.0
    assert (o["ca_only_collapsed"], o["vdn_only_collapsed"]) == (1, 0)  # seed 3
