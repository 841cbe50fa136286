"""The verdict at the end of every run: one line naming who failed and the outcome (grid-world: the greedy team
return before the failure and at the end, and whether the failed agent reached a resource; Ant: the distance
from the origin), the same in summary.json. Tiny runs (tests/test_shell.py's budgets)."""

import json

import pytest
from test_shell import options, read_rows, run_script


def first_and_last_test(run_dir) -> tuple[dict, dict]:
    tests = [row for row in read_rows(run_dir) if row["kind"] == "test"]
    return tests[0], tests[-1]


@pytest.mark.parametrize("script", ["idqn.py", "vdn_ca.py", "iqf_mqf_ca.py", "maddpg.py"])
def test_a_run_ends_with_its_verdict_and_summary_json_holds_it(tmp_path, script):
    code, out, err = run_script(script, tmp_path, *options(script), "--run-name", "x")
    assert code == 0, err[-3000:]
    run_dir = tmp_path / "runs" / "x"
    summary = json.loads((run_dir / "summary.json").read_text())
    before, end = first_and_last_test(run_dir)
    assert out.strip().splitlines()[-1] == f"x: verdict: {summary['verdict']}"
    if script in ("idqn.py", "vdn_ca.py"):
        reached = "reached" if end["consumed"]["green"] else "did not reach"
        expected = f"green failed (immobile) from episode 20; greedy team return {before['team_return']:+.0f} "
        expected += f"before, {end['team_return']:+.0f} at the end; green {reached} a resource"
    else:
        expected = f"agent_1 failed (zero) from episode 3; distance {before['origin_distance']:.2f} m before, "
        expected += f"{end['origin_distance']:.2f} m at the end"
    assert summary["verdict"] == expected and summary["failed"] == [summary["verdict"].split(" ")[0]]


def test_each_seed_of_gridworld_seeds_ends_with_its_verdict(tmp_path):
    argv = ["vdn_ca", "--seeds", "1", "2", *options("vdn_ca.py"), "--run-name", "b"]
    code, out, err = run_script("gridworld_seeds.py", tmp_path, *argv)
    assert code == 0, err[-3000:]
    for seed in (1, 2):
        summary = json.loads((tmp_path / "runs" / f"b__{seed}" / "summary.json").read_text())
        assert f"b__{seed}: verdict: {summary['verdict']}" in out.splitlines()
