"""studies/study.py: the Ant study's per-seed metrics, pooled rows and paired tests, on synthetic logs with
hand-computed numbers."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))
import study  # noqa: E402

GRAPH2 = "all|self,agent_1>agent_1:0,agent_1>agent_0:0.3333333333"


def write_run(
    runs: Path, name: str, method: str, seed: int, after: list[float], graph="drop_malfunctioning", later=(), tests=()
):
    """Evals every 100 episodes: 5 before the failure at episode 500 at 10 m, then `after`."""
    folder = runs / name
    folder.mkdir(parents=True)
    config = {"method": method, "seed": seed, "relational_graph": graph, "malfunction_episode": 500}
    config |= {"malfunction_agent": "agent_2", "malfunction_mode": "lock", "malfunction_strength": None}
    config |= {"later_malfunctions": list(later)}
    (folder / "config.json").write_text(json.dumps(config | {"env_id": "Ant-4x2"}))
    distances = [10.0] * 5 + after
    rows = [{"kind": "eval", "episode": 100 * (k + 1), "origin_distance": d} for k, d in enumerate(distances)]
    rows.insert(5, {"kind": "test", "episode": 500, "origin_distance": -99.0})  # tests do not count
    for episode, team_return in tests:  # greedy tests after the failure: (episode, team return per episode)
        rows.append({"kind": "test", "episode": episode, "origin_distance": -99.0, "team_return": team_return})
    (folder / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (folder / "summary.json").write_text("{}")  # a finished run


def test_run_metrics_by_hand():
    rows = [
        {"kind": "eval", "episode": 100 * (k + 1), "origin_distance": d} for k, d in enumerate([2.0] * 3 + [10.0] * 5)
    ]
    rows += [
        {"kind": "eval", "episode": 900 + 100 * k, "origin_distance": d} for k, d in enumerate([4, 6, 8, 9, 9.5, 7])
    ]
    m = study.run_metrics(rows, 800)
    assert m["before"] == 10.0  # the last five before the failure, not the early 2 m
    assert m["drop"] == pytest.approx(10 - (4 + 6 + 8 + 9 + 9.5) / 5)
    assert m["regain"] == 400.0  # 9 m >= 0.9 x 10 m first at episode 1200
    assert m["final"] == pytest.approx((6 + 8 + 9 + 9.5 + 7) / 5)
    never = study.run_metrics(rows[:8] + [{"kind": "eval", "episode": 900, "origin_distance": 3.0}], 800)
    assert math.isnan(never["regain"])
    with pytest.raises(ValueError):
        study.run_metrics(rows[:8], 800)  # nothing after the failure yet


def test_censored_differences_and_the_sign_test():
    assert study.censored_diff(math.nan, math.nan) == 0.0
    assert study.censored_diff(math.nan, 300.0) == math.inf and study.censored_diff(200.0, 300.0) == -100.0
    assert study.sign_test([1.0, 2.0, 3.0]) == pytest.approx(0.25)  # 2 x 0.5^3
    assert study.sign_test([1.0, 0.0, -1.0, 2.0]) == pytest.approx(1.0)  # ties dropped: 2 of 3
    assert math.isnan(study.sign_test([0.0]))


def test_the_study_pairs_each_ca_variant_with_mqf_seed_by_seed(tmp_path):
    runs = tmp_path / "runs"
    for seed in (1, 2, 3):
        write_run(runs, f"study__mqf__{seed}", "MQF", seed, [4.0, 5.0, 6.0, 7.0, 8.0, 8.0])  # never regains 9 m
        write_run(runs, f"study__ca__{seed}", "CA-MQF", seed, [4.0, 6.0, 9.0, 9.0, 9.0, 9.0 + seed])
        write_run(runs, f"study__g2__{seed}", "CA-MQF", seed, [9.0] * 6, graph=GRAPH2)
    write_run(runs, "other__mqf__1", "MQF", 1, [1.0] * 6)
    out = tmp_path / "out"
    cmd = [sys.executable, str(ROOT / "studies" / "study.py"), "--runs-dir", str(runs), "--include", "study__*"]
    proc = subprocess.run(
        [*cmd, "--graph-name", f"{GRAPH2}=healthy-legs", "--out-dir", str(out)], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(open(out / "study.csv")))
    assert len(rows) == 9 and {r["method"] for r in rows} == {"MQF", "CA-MQF", "CA-MQF [healthy-legs]"}
    args = study.Args(runs_dir=str(runs), include=["study__*"], graph_name=[f"{GRAPH2}=healthy-legs"])
    summary, pairs = study.pooled(study.load(args))
    by = {(r["method"]): r for r in summary}
    assert by["MQF"]["never"] == 3 and math.isinf(by["MQF"]["regain_median"])
    assert by["CA-MQF"]["regain_per_seed"] == [300.0] * 3  # 9 m at the third eval after the failure
    assert by["CA-MQF"]["final_per_seed"] == pytest.approx([(6 + 9 * 3 + 9 + s) / 5 for s in (1, 2, 3)])
    assert by["CA-MQF"]["final"] == pytest.approx(8.8)  # the mean of 8.6, 8.8, 9.0
    pair = {p["method"]: p for p in pairs}["CA-MQF"]
    assert pair["final_diff"] == pytest.approx([(42 + s) / 5 - 6.8 for s in (1, 2, 3)])  # MQF: 5, 6, 7, 8, 8
    assert pair["final_sign_p"] == pytest.approx(0.25) and pair["regain_sign_p"] == pytest.approx(0.25)
    assert pair["regain_diff"] == [-math.inf] * 3  # CA regains, MQF never
    g2 = {(p["method"], p["against"]): p for p in pairs}[("CA-MQF [healthy-legs]", "CA-MQF")]
    assert g2["regain_diff"] == [-200.0] * 3 and g2["regain_sign_p"] == pytest.approx(0.25)  # 100 against 300
    table = (out / "study.md").read_text()
    assert "CA-MQF [healthy-legs]" in table and "never" in table
    assert "_curve" not in open(out / "study.csv").readline() and (out / "fig_study.png").stat().st_size > 0


def test_a_second_leg_failing_later_is_another_failure(tmp_path):
    runs = tmp_path / "runs"
    write_run(runs, "one__mqf__1", "MQF", 1, [4.0] * 6)
    write_run(runs, "two__mqf__1", "MQF", 1, [2.0] * 6, later=["agent_3@501"])
    rows = study.load(study.Args(runs_dir=str(runs), include=["*"]))
    assert {r["run"]: r["failure"] for r in rows} == {
        "one__mqf__1": "lock agent_2",
        "two__mqf__1": "lock agent_2 + agent_3@501",
    }


def test_a_variant_on_two_failures_gets_a_pooled_row_of_every_pair(tmp_path):
    runs = tmp_path / "runs"
    for seed in (1, 2, 3):  # CA-MQF ends `seed` m ahead of MQF on the one-leg failure, 1 m behind on the two-leg one
        write_run(runs, f"a__mqf__{seed}", "MQF", seed, [5.0] * 6)
        write_run(runs, f"a__ca__{seed}", "CA-MQF", seed, [5.0 + seed] * 6)
        write_run(runs, f"b__mqf__{seed}", "MQF", seed, [4.0] * 6, later=["agent_3@501"])
        write_run(runs, f"b__ca__{seed}", "CA-MQF", seed, [3.0] * 6, later=["agent_3@501"])
    write_run(runs, "b__g2__1", "CA-MQF", 1, [9.0] * 6, graph=GRAPH2, later=["agent_3@501"])  # one failure: no pool
    _, pairs = study.pooled(study.load(study.Args(runs_dir=str(runs))))
    assert [(p["failure"], p["method"], p["against"]) for p in pairs] == [
        ("lock agent_2", "CA-MQF", "MQF"),
        ("lock agent_2 + agent_3@501", "CA-MQF", "MQF"),
        ("lock agent_2 + agent_3@501", f"CA-MQF [{GRAPH2}]", "MQF"),
        ("lock agent_2 + agent_3@501", f"CA-MQF [{GRAPH2}]", "CA-MQF"),  # the second graph against the first
        ("pooled: 2 failures", "CA-MQF", "MQF"),
    ]
    second = pairs[3]
    assert second["seeds"] == [1] and second["final_diff"] == pytest.approx([9.0 - 3.0])
    assert second["regain_diff"] == [-math.inf]  # it regains 9 m at its first eval, CA-MQF never
    pool = pairs[-1]
    assert pool["seeds"] == [1, 2, 3, 1, 2, 3] and pool["final_diff"] == pytest.approx([1, 2, 3, -1, -1, -1])
    assert pool["final_sign_p"] == pytest.approx(1.0)  # 3 of 6 positive
    # Wilcoxon: |d| = 1, 2, 3, 1, 1, 1 ranks 2.5, 5, 6, 2.5, 2.5, 2.5 (ties averaged); W+ = 13.5, 10.5 expected; of the
    # 2^6 sign flips, 42 put W+ at least 3 from 10.5: p = 42/64
    assert pool["final_wilcoxon_p"] == pytest.approx(42 / 64)
    assert pairs[0]["final_sign_p"] == pytest.approx(0.25) and pool["regain_diff"] == [0.0] * 6  # all never: ties


def test_an_unfinished_run_is_skipped_unless_asked_for(tmp_path):
    runs = tmp_path / "runs"
    write_run(runs, "done__mqf__1", "MQF", 1, [4.0] * 6)
    write_run(runs, "going__mqf__2", "MQF", 2, [2.0] * 3)
    (runs / "going__mqf__2" / "summary.json").unlink()
    assert [r["run"] for r in study.load(study.Args(runs_dir=str(runs)))] == ["done__mqf__1"]
    preview = study.load(study.Args(runs_dir=str(runs), unfinished=True))
    assert [(r["run"], r["finished"], r["final"]) for r in preview] == [
        ("done__mqf__1", True, 4.0),
        ("going__mqf__2", False, 2.0),
    ]
    study.write(preview, *study.pooled(preview), tmp_path / "out")
    assert (
        "**A preview**: still in progress, read to their latest eval: going__mqf__2."
        in (tmp_path / "out" / "study.md").read_text()
    )


def test_collapses_count_runs_whose_final_test_return_falls_below_the_threshold(tmp_path):
    runs = tmp_path / "runs"
    # MQF: seed 1 collapses (final test -150 < -100); its earlier test at episode 600 (+50) is not the final one
    write_run(runs, "a__mqf__1", "MQF", 1, [5.0] * 6, tests=[(600, 50.0), (1100, -150.0)])
    write_run(runs, "a__mqf__2", "MQF", 2, [5.0] * 6, tests=[(1100, -99.0)])  # just above the threshold
    write_run(runs, "a__ca__1", "CA-MQF", 1, [5.0] * 6, tests=[(1100, -120.0)])
    write_run(runs, "a__ca__2", "CA-MQF", 2, [5.0] * 6)  # no test after the failure: not counted
    write_run(runs, "b__ca__1", "CA-MQF", 1, [5.0] * 6, later=["agent_3@501"], tests=[(1100, 10.0)])
    loaded = study.load(study.Args(runs_dir=str(runs)))
    assert {r["run"]: r["final_test_return"] for r in loaded}["a__mqf__1"] == -150.0
    assert math.isnan({r["run"]: r["final_test_return"] for r in loaded}["a__ca__2"])
    rows = {(c["failure"], c["method"]): c for c in study.collapses(loaded, -100.0)}
    assert rows[("lock agent_2", "MQF")]["collapsed"] == [1] and rows[("lock agent_2", "MQF")]["tested"] == 2
    assert rows[("lock agent_2", "CA-MQF")]["collapsed"] == [1] and rows[("lock agent_2", "CA-MQF")]["tested"] == 1
    pool = rows[("pooled: 2 failures", "CA-MQF")]  # CA-MQF ran on both failures, MQF on one: no MQF pool
    assert pool["collapsed"] == [1] and pool["tested"] == 2 and ("pooled: 2 failures", "MQF") not in rows
    # Wilson 95% for 1 of 2: (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), z = 1.959964
    z = 1.959963984540054
    centre, half = 0.5 + z * z / 4, z * math.sqrt(0.25 / 2 + z * z / 16)
    assert (pool["low"], pool["high"]) == pytest.approx(
        ((centre - half) / (1 + z * z / 2), (centre + half) / (1 + z * z / 2))
    )
    study.write(loaded, *study.pooled(loaded), tmp_path / "out", study.collapses(loaded, -100.0), -100.0)
    assert "| lock agent_2 | MQF | 1 of 2 | 1 | 0.50 (0.09–0.91) |" in (tmp_path / "out" / "study.md").read_text()


def test_no_matching_run_is_a_one_line_error(tmp_path):
    (tmp_path / "runs").mkdir()
    cmd = [sys.executable, str(ROOT / "studies" / "study.py"), "--runs-dir", str(tmp_path / "runs")]
    proc = subprocess.run([*cmd, "--out-dir", str(tmp_path / "out")], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1
    assert not (tmp_path / "out").exists()
