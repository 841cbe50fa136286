"""tools/report.py: CIs, recovery metrics and the tables/figures, on synthetic logs with known answers."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tools import report  # noqa: E402

GRID = ["blue", "red", "orange", "green"]
ANT = ["agent_0", "agent_1", "agent_2", "agent_3"]


def grid_row(kind, episode, phase, returns, train=None):
    return {
        "kind": kind,
        "episode": episode,
        "global_step": episode * 10,
        "phase": phase,
        "team_return": float(sum(returns)),
        "returns": dict(zip(GRID, returns, strict=True)),
        "train_team_return": float(sum(train or returns)) - 5.0,
        "train_returns": dict(zip(GRID, [r - 1.25 for r in (train or returns)], strict=True)),
        "n_episodes": 1,
    }


def ant_row(kind, episode, phase, ret, dist, traj=True):
    row = {"kind": kind, "episode": episode, "global_step": episode * 100, "phase": phase, "team_return": ret}
    row.update(train_team_return=ret - 10.0, origin_distance=dist, team_return_std=1.0, n_episodes=10)
    if traj:
        row["trajectory"] = [[0.1 * i * dist, 0.05 * i] for i in range(11)]
    return row


def write_run(
    runs,
    name,
    method,
    seed,
    rows,
    before,
    after,
    env_id="gridworld",
    total=200,
    malfunction=100,
    summary=True,
    tail="",
):
    """A run folder in the logging contract's format; `tail` is appended raw to eval.jsonl."""
    d = runs / name
    d.mkdir(parents=True)
    agents = GRID if env_id == "gridworld" else ANT
    config = {"method": method, "env_id": env_id, "agents": agents, "seed": seed, "total_episodes": total}
    config.update(malfunction_episode=malfunction, eval_every=10, run_name=name)
    (d / "config.json").write_text(json.dumps(config))
    (d / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + tail)
    if summary:
        s = {"method": method, "env_id": env_id, "seed": seed, "before": before, "after": after}
        s.update(total_episodes=total, malfunction_episode=malfunction, wall_time_s=1.0)
        (d / "summary.json").write_text(json.dumps(s))
    return d


def grid_run(runs, name, method, seed, before_ret, after_ret, **kw):
    rows = [grid_row("eval", e, "before", [6.0] * 4) for e in range(10, 101, 10)]
    rows += [grid_row("eval", e, "after", [-27.0 + (e - 100) / 5] * 4) for e in range(110, 201, 10)]
    before, after = grid_row("test", 100, "before", before_ret), grid_row("test", 200, "after", after_ret)
    return write_run(runs, name, method, seed, rows, before, after, **kw)


def run_report(runs, out, *extra):
    cmd = [
        sys.executable,
        str(ROOT / "tools" / "report.py"),
        "--runs-dir",
        str(runs),
        "--out-dir",
        str(out),
        *extra,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------- statistics
@pytest.mark.parametrize(
    "df, expected", [(1, 12.7062), (2, 4.3027), (4, 2.7764), (9, 2.2622), (29, 2.0452), (100, 1.9840)]
)
def test_t_quantile_matches_tables(df, expected):
    assert report.t_quantile(0.975, df) == pytest.approx(expected, abs=1e-4)
    assert report.t_quantile(0.025, df) == pytest.approx(-expected, abs=1e-4)
    assert report.t_cdf(report.t_quantile(0.975, df), df) == pytest.approx(0.975, abs=1e-12)


def test_t_cdf_closed_forms():
    assert report.t_cdf(0.0, 7) == 0.5
    assert report.t_cdf(1.0, 1) == pytest.approx(0.75)  # Cauchy: 1/2 + atan(1)/pi
    assert report.t_cdf(1.0, 2) == pytest.approx(0.5 + 1 / (2 * math.sqrt(3)))  # 1/2 + t/(2 sqrt(t^2+2))


def test_t_quantile_against_scipy():
    stats = pytest.importorskip("scipy.stats")
    for df in [1, 2, 3, 5, 8, 13, 30, 61, 500]:
        for p in (0.6, 0.9, 0.975, 0.995):
            assert report.t_quantile(p, df) == pytest.approx(stats.t.ppf(p, df), abs=1e-8)


def test_mean_ci_hand_computed():
    mean, half, n = report.mean_ci([1, 2, 3, 4, 5])  # s = sqrt(2.5); 2.776445 * s / sqrt(5)
    assert (mean, n) == (3.0, 5) and half == pytest.approx(1.963243, abs=1e-6)
    mean, half, n = report.mean_ci([6.0] * 9 + [4.0])  # s = sqrt(0.4), s / sqrt(10) = 0.2
    assert mean == pytest.approx(5.8) and half == pytest.approx(2.262157 * 0.2, abs=1e-6)
    mean, half, n = report.mean_ci([7.0])
    assert mean == 7.0 and math.isnan(half) and n == 1
    assert report.mean_ci([])[2] == 0


def test_paper_numbers_are_transcribed_consistently():
    for phase, methods in report.PAPER_TABLE1.items():  # each "Sum" row is the sum of the agents' rows
        for m, cells in methods.items():
            assert sum(cells[a][0] for a in GRID) == pytest.approx(cells["sum"][0], abs=0.011), (phase, m)
    assert report.PAPER_TABLE1["after"]["VDN"]["green"] == (-35.70, 28.60)
    assert report.PAPER_TABLE2["after"]["CA-MQF"] == ((768.02, 14.55), (12.80, 0.14))
    assert report.PAPER_TABLE2["before"]["IQF"] == ((568.86, 16.06), (10.37, 0.33))


# ---------------------------------------------------------------- recovery metrics
def curve(before, after, malfunction=100, step=10):
    rows = [
        {"kind": "eval", "episode": step * (i + 1), "phase": "before", "team_return": v} for i, v in enumerate(before)
    ]
    return rows + [
        {"kind": "eval", "episode": malfunction + step * (i + 1), "phase": "after", "team_return": v}
        for i, v in enumerate(after)
    ]


def test_protocol_text_names_each_methods_seeds_and_budget():
    def run(method, seed):
        summary = {"method": method, "seed": seed, "total_episodes": 200, "malfunction_episode": 100}
        return report.Run(f"r{seed}", {}, summary, [])

    groups = {("ant", "MQF"): [run("MQF", s) for s in (1, 2, 3)], ("ant", "MADDPG"): [run("MADDPG", 2)]}
    assert report.protocol_text(groups) == (
        "Our runs — MQF: seeds 1–3 (n=3), 200 episodes, malfunction at episode 100; "
        "MADDPG: seed 2 (n=1), 200 episodes, malfunction at episode 100."
    )


def test_recovery_on_a_ramp():
    # drops from 24 to -100 at episode 110, climbs linearly to 0 at episode 160, stays there
    rows = curve([24.0] * 10, [-100, -80, -60, -40, -20, 0, 0, 0, 0, 0])
    m = report.recovery_metrics(rows, 100, final_k=5, target=-10.0, drop_window=30)
    assert m["drop"] == 124.0 and m["final"] == 0.0  # 24 before, lowest -100 within 30 episodes after
    assert m["episodes_to_target"] == 60.0  # episode 160 is the first at or above -10
    assert m["auc_per_episode"] == pytest.approx(-2500 / 90)  # ramp area 50 * -50, over 110..200
    assert math.isnan(report.recovery_metrics(rows, 100)["episodes_to_target"])  # no target: no metric


def test_drop_is_taken_over_the_stated_window():
    # evals before at episodes 10, 20, 30; after: a mild dip at 110, a collapse at 120
    rows = curve([20.0, 24.0, 28.0], [-50, -300, -250, -240, -240, -240, -240, -240, -240, -240])
    # a 10-episode window: no eval before in it (the last one stands in), only the dip after
    assert report.recovery_metrics(rows, 100, drop_window=10)["drop"] == 28.0 + 50
    # 85 episodes: the evals at 20 and 30 (mean 26) before, the collapse after
    assert report.recovery_metrics(rows, 100, drop_window=85)["drop"] == 26.0 + 300
    m = report.recovery_metrics(rows, 100, final_k=5, target=-245.0)
    assert m["final"] == -240.0 and m["episodes_to_target"] == 10.0  # absolute: the -50 at 110 clears it
    assert math.isnan(report.recovery_metrics(rows, 100, target=0.0)["episodes_to_target"])  # never: censored


def test_recovery_edge_cases():
    flat = report.recovery_metrics(curve([5.0] * 3, [5.0] * 4), 100, final_k=2, target=5.0)
    assert flat["drop"] == 0.0 and flat["episodes_to_target"] == 10.0 and flat["auc_per_episode"] == 5.0
    falling = report.recovery_metrics(curve([5.0] * 3, [4.0, 3.0, 2.0, 1.0]), 100, final_k=2, target=4.5)
    assert math.isnan(falling["episodes_to_target"])  # never reaches 4.5: censored
    nothing_after = report.recovery_metrics(curve([5.0] * 3, []), 100)
    assert all(math.isnan(v) for v in nothing_after.values())


def test_rescue_metrics_from_the_consumed_flags():
    rows = curve([24.0] * 3, [-30.0, -20.0, 22.0, 22.0, 5.0])
    for r, flag in zip(rows[3:], [False, False, True, True, False], strict=True):
        r["consumed"] = {"green": flag, "blue": True}
    m = report.recovery_metrics(rows, 100, agent="green")
    assert m["first_rescue"] == 30.0 and m["rescue_share"] == pytest.approx(2 / 5)
    never = report.recovery_metrics([r | {"consumed": {"green": False}} for r in rows], 100, agent="green")
    assert math.isnan(never["first_rescue"]) and never["rescue_share"] == 0.0


# ---------------------------------------------------------------- statistics for bimodal outcomes
def test_wilson_interval_known_values():
    # 10/10: [0.7225, 1]; 4/10: [0.1682, 0.6873]; 0/10: [0, 0.2775] (Wilson 1927, z = 1.96)
    assert report.wilson(10, 10) == pytest.approx((0.72247, 1.0), abs=1e-4)
    assert report.wilson(4, 10) == pytest.approx((0.16818, 0.68732), abs=1e-4)
    assert report.wilson(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-4)
    assert all(math.isnan(v) for v in report.wilson(0, 0))


def test_censored_median_counts_the_never_rescued_as_latest():
    nan = math.nan
    assert report.censored_quantiles([300.0, 100.0, 200.0, nan]) == [100.0, 200.0, 300.0]
    assert report.censored_quantiles([100.0, 200.0, nan]) == [100.0, 200.0, math.inf]
    assert report.censored_quantiles([100.0, nan, nan])[1] == math.inf  # fewer than half: not reached
    assert report.episodes_text([100.0, nan, nan]) == "not reached [100, not reached] (2 of 3 never)"


def test_iqm_and_bootstrap():
    assert report.iqm(np.arange(1.0, 9.0)) == 4.5  # the middle four of 1..8
    assert report.iqm([1.0, 2.0, 3.0, 1000.0]) == 2.5  # an outlying seed does not move it
    lo, hi = report.bootstrap_ci((np.array([1.0, 2.0, 3.0, 4.0, 5.0]),), np.mean)
    assert 1.0 <= lo < 3.0 < hi <= 5.0


def test_block_length_on_hand_computed_series():
    # 1, 2, 3, 4: deviations -1.5, -0.5, 0.5, 1.5, rho = 1.25 / 5 = 0.25; (0.5 / 0.9375)^(2/3) * 4^(1/3) = 1.04 -> 2
    assert report.block_length([1.0, 2.0, 3.0, 4.0]) == 2
    # 1..10: rho = 57.75 / 82.5 = 0.7; (1.4 / 0.51)^(2/3) * 10^(1/3) = 4.22 -> 5 (= n // 2, the cap)
    assert report.block_length(np.arange(1.0, 11.0)) == 5
    # 1..100: rho = (83325 - 49.5^2 - 49.5) / 83325 = 0.97; (1.94 / 0.0591)^(2/3) * 100^(1/3) = 47.6 -> 48 (cap 50)
    assert report.block_length(np.arange(1.0, 101.0)) == 48
    assert report.block_length([1.0, -1.0, 1.0, -1.0, 1.0, -1.0]) == 1  # negative rho: independent resampling
    assert report.block_length([3.0] * 6) == 1  # no variance


def test_block_bootstrap_keeps_the_autocorrelation():
    """Blocks of 1 are the plain percentile bootstrap (the same draws); on an AR(1) series with phi = 0.9 the
    plain CI is too narrow (its width ~ sqrt((1 - phi) / (1 + phi)) = 0.23 of the honest one) and the block CI
    widens; on independent values the two agree."""
    rng = np.random.default_rng(1)
    iid = rng.normal(size=200)
    lo, hi, length = report.block_bootstrap_ci(iid)
    plain = report.bootstrap_ci((iid,), np.mean)
    assert length <= 2 and 0.8 < (hi - lo) / (plain[1] - plain[0]) < 1.25
    alternating = np.array([1.0, -1.0] * 10) + np.linspace(0, 0.1, 20)
    lo, hi, length = report.block_bootstrap_ci(alternating)
    assert length == 1 and (lo, hi) == pytest.approx(report.bootstrap_ci((alternating,), np.mean), abs=1e-12)
    ar = np.zeros(400)
    for t in range(1, 400):
        ar[t] = 0.9 * ar[t - 1] + rng.normal()
    lo, hi, length = report.block_bootstrap_ci(ar)
    plain = report.bootstrap_ci((ar,), np.mean)
    assert length > 5 and (hi - lo) > 2 * (plain[1] - plain[0]) and lo < ar.mean() < hi
    assert report.block_bootstrap_ci([2.0])[:2] == pytest.approx((math.nan, math.nan), nan_ok=True)


def test_compare_two_methods():
    a, b = [10.0, 11.0, 12.0, 13.0, 14.0], [0.0, 1.0, 2.0, 3.0, 4.0]
    c = report.compare_two(a, b)
    assert c["diff"] == 10.0 and 0 < c["lo"] <= 10.0 <= c["hi"] < 20
    assert c["p"] == pytest.approx(2 / 252, rel=1e-6)  # exact: one of C(10,5) orderings each way
    censored = report.compare_two([100.0, 200.0, 300.0], [math.nan, math.nan, 400.0], np.median)
    assert censored["diff"] == -math.inf  # more than half of B never: an infinite gap in the medians


# ---------------------------------------------------------------- tables and figures
def test_tables_and_figures_on_synthetic_logs(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "results"
    for seed, after in zip(
        [1, 2, 3], [[5.0, 10.0, 10.0, 12.0], [7.0, 10.0, 9.0, 10.0], [6.0, 10.0, 11.0, 11.0]], strict=True
    ):
        grid_run(runs, f"g__ca-vdn__{seed}", "CA-VDN", seed, [6.0] * 4, after)
        grid_run(runs, f"g__vdn__{seed}", "VDN", seed, [6.0] * 4, [-70.0 - seed] * 4)
    for seed, (ret, dist) in zip([1, 2, 3], [(180.0, 12.0), (190.0, 13.0), (200.0, 14.0)], strict=True):
        rows = [ant_row("eval", e, "before" if e <= 100 else "after", ret * e / 200, dist) for e in range(20, 201, 20)]
        before, after = (
            ant_row("test", 100, "before", ret, dist),
            ant_row("test", 200, "after", ret + 10, dist - 1),
        )
        write_run(runs, f"a__ca-mqf__{seed}", "CA-MQF", seed, rows, before, after, env_id="Ant-4x2")
    proc = run_report(runs, out)
    assert proc.returncode == 0, proc.stderr

    t1 = {(r["phase"], r["agent"], r["method"]): r for r in read_csv(out / "table1.csv")}
    blue = t1[("after", "blue", "CA-VDN")]  # 5, 7, 6: mean 6, s = 1, CI = 4.302653 / sqrt(3)
    assert int(blue["n"]) == 3 and float(blue["mean"]) == 6.0
    assert float(blue["ci95_t"]) == pytest.approx(4.302653 / math.sqrt(3), rel=1e-5)
    assert float(t1[("after", "sum", "CA-VDN")]["mean"]) == pytest.approx((37 + 36 + 38) / 3)
    assert float(t1[("after", "sum", "CA-VDN")]["paper_mean"]) == 37.0
    assert float(t1[("after", "sum", "VDN")]["mean"]) == -288.0 and t1[("after", "sum", "IDQN")]["n"] == "0"
    md1 = (out / "table1.md").read_text()
    assert "Student-t" in md1 and "seeds 1–3 (n=3)" in md1 and "200 episodes, malfunction at episode 100" in md1
    assert "-240.00 ± 72.87" in md1  # the paper's VDN sum; ours, with 3 seeds, per seed:
    assert "5.00 / 7.00 / 6.00 (per seed)" in md1

    t2 = {(r["method"], r["phase"]): r for r in read_csv(out / "table2.csv")}
    after = t2[("CA-MQF", "after")]  # 190, 200, 210: mean 200, s = 10
    assert float(after["episode_return"]) == 200.0 and float(after["team_reward_4x"]) == 800.0
    assert float(after["team_reward_4x_ci95_t"]) == pytest.approx(4 * 4.302653 * 10 / math.sqrt(3), rel=1e-5)
    assert float(after["origin_distance"]) == 12.0 and float(after["paper_team_reward_4x"]) == 768.02
    md2 = (out / "table2.md").read_text()
    assert "Team reward 4×" in md2 and "192.00 ± 3.64" in md2  # the paper's 768.02 ± 14.55 on the plain scale

    rec = {r["method"]: r for r in read_csv(out / "recovery.csv")}
    # every grid seed's eval curve: 24 before, -100 at 110 rising by 8 per row to -28 at 200 (final_k=10)
    assert float(rec["VDN"]["drop"]) == 124.0 and float(rec["VDN"]["final"]) == pytest.approx(-64.0)
    assert float(rec["VDN"]["auc_per_episode"]) == pytest.approx(-64.0)  # a straight line: its midpoint
    # the absolute target 0.9 * 22 = 19.8 is never reached by these curves: censored
    assert rec["CA-VDN"]["episodes_to_target_median"] == "inf"
    assert (out / "rescue.md").exists() and (out / "comparison.md").exists() and (out / "aggregate.md").exists()
    assert len(read_csv(out / "runs.csv")) == 9
    for name in ("fig_gridworld_curves.png", "fig_ant_curves.png", "fig_ant_trajectories.png"):
        png = out / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size < 400_000
    assert "Table I" in proc.stdout and "Table II" in proc.stdout  # the tables are printed too


def test_per_seed_paired_comparison_on_known_differences(tmp_path):
    """Seed 1: CA-MQF's post-malfunction evals are MQF's plus 1, 2, ..., 10 (distance plus 0.1 each), its final
    test 30 higher: mean difference 5.5, ahead in 10 of 10, exact Wilcoxon p = 2 / 2^10. Seed 2: identical
    curves: difference 0, no p. With 5 seeds per method there is no per-seed table."""
    runs, out = tmp_path / "runs", tmp_path / "results"
    for seed, gap in ((1, 1.0), (2, 0.0)):
        for method, plus in (("MQF", 0.0), ("CA-MQF", gap)):
            rows = [ant_row("eval", e, "before", 50.0, 8.0) for e in range(10, 101, 10)]
            rows += [
                ant_row("eval", e, "after", 40.0 + plus * k, 9.0 + 0.1 * plus * k)
                for k, e in enumerate(range(110, 201, 10), 1)
            ]
            before, after = (
                ant_row("test", 100, "before", 50.0, 8.0),
                ant_row("test", 200, "after", 60.0 + 30 * plus, 9.0),
            )
            write_run(runs, f"a__{method.lower()}__{seed}", method, seed, rows, before, after, env_id="Ant-4x2")
    proc = run_report(runs, out, "--no-figures")
    assert proc.returncode == 0, proc.stderr
    paired = {(r["seed"], r["metric"]): r for r in read_csv(out / "paired.csv")}
    one = paired[("1", "team_return")]
    assert (one["a"], one["b"], one["n_evals"], one["a_ahead"]) == ("CA-MQF", "MQF", "10", "10")
    assert float(one["mean_diff"]) == pytest.approx(5.5) and float(one["final_test_diff"]) == pytest.approx(30.0)
    assert float(one["ci_lo"]) < 5.5 < float(one["ci_hi"]) and float(one["ci_lo"]) >= 1.0
    assert float(one["wilcoxon_p"]) == pytest.approx(2 / 2**10, rel=1e-5)  # the csv keeps 6 digits
    # the differences 1..10 trend (lag-1 autocorrelation 0.7): blocks of 5, a wider interval than the plain one
    assert one["block_len"] == "5" and float(one["block_ci_lo"]) < float(one["ci_lo"]) < 5.5
    assert float(one["ci_hi"]) < float(one["block_ci_hi"])
    assert float(paired[("1", "origin_distance")]["mean_diff"]) == pytest.approx(0.55)
    two = paired[("2", "team_return")]
    assert float(two["mean_diff"]) == 0.0 and two["a_ahead"] == "0" and two["wilcoxon_p"] == "nan"
    assert "Per seed, method against method" in (out / "paired.md").read_text()
    for seed in (3, 4, 5):  # five seeds each: the comparison table's intervals over seeds take over
        for method in ("MQF", "CA-MQF"):
            rows = [ant_row("eval", e, "before" if e <= 100 else "after", 50.0, 8.0) for e in range(10, 201, 10)]
            before, after = ant_row("test", 100, "before", 50.0, 8.0), ant_row("test", 200, "after", 60.0, 9.0)
            write_run(runs, f"a__{method.lower()}__{seed}", method, seed, rows, before, after, env_id="Ant-4x2")
    (out / "paired.md").unlink()
    assert run_report(runs, out, "--no-figures").returncode == 0 and not (out / "paired.md").exists()


def test_half_written_last_line_is_read_up_to_it(tmp_path):
    runs = tmp_path / "runs"
    grid_run(runs, "g__vdn__1", "VDN", 1, [6.0] * 4, [1.0] * 4, tail='{"kind": "eval", "episode": 21')
    grid_run(runs, "g__vdn__2", "VDN", 2, [6.0] * 4, [3.0] * 4)
    proc = run_report(runs, tmp_path / "out", "--no-figures")
    assert proc.returncode == 0, proc.stderr
    assert "g__vdn__1/eval.jsonl: last line is not complete JSON" in proc.stderr
    rows = {r["run_name"]: r for r in read_csv(tmp_path / "out" / "runs.csv")}
    assert set(rows) == {"g__vdn__1", "g__vdn__2"}  # the run is kept, with its 20 complete rows
    assert rows["g__vdn__1"]["final"] == rows["g__vdn__2"]["final"]
    messages = []
    assert len(report.read_jsonl(runs / "g__vdn__1" / "eval.jsonl", messages.append)) == 20 and len(messages) == 1


def test_empty_or_missing_runs_dir_is_a_one_line_error(tmp_path):
    (tmp_path / "runs" / "not_a_run").mkdir(parents=True)
    for runs in (tmp_path / "runs", tmp_path / "missing"):
        proc = run_report(runs, tmp_path / "out")
        assert proc.returncode == 2
        assert proc.stderr.startswith("error: no run logs") and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_mixed_budgets_are_refused_naming_the_runs(tmp_path):
    runs = tmp_path / "runs"
    grid_run(runs, "long__ca-vdn__1", "CA-VDN", 1, [6.0] * 4, [9.0] * 4, total=20000, malfunction=5000)
    grid_run(runs, "tiny__ca-vdn__1", "CA-VDN", 1, [6.0] * 4, [9.0] * 4)
    proc = run_report(runs, tmp_path / "out")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert (
        "mixed budgets for CA-VDN" in proc.stderr
        and "long__ca-vdn__1" in proc.stderr
        and "tiny__ca-vdn__1" in proc.stderr
    )
    assert run_report(runs, tmp_path / "out", "--include", "tiny__*", "--no-figures").returncode == 0


def test_incomplete_runs_are_skipped_with_a_warning(tmp_path):
    runs = tmp_path / "runs"
    grid_run(runs, "g__idqn__1", "IDQN", 1, [6.0] * 4, [6.0] * 4)
    grid_run(runs, "g__idqn__2", "IDQN", 2, [6.0] * 4, [6.0] * 4, summary=False)
    proc = run_report(runs, tmp_path / "out", "--no-figures")
    assert proc.returncode == 0, proc.stderr
    assert "g__idqn__2: incomplete" in proc.stderr
    assert "Skipped (incomplete, no summary.json): g__idqn__2" in (tmp_path / "out" / "table1.md").read_text()
    assert "6.00 (n=1)" in (tmp_path / "out" / "table1.md").read_text()
    assert not (tmp_path / "out" / "table2.md").exists()  # no Ant runs: no empty Ant table
    (runs / "g__idqn__1" / "summary.json").unlink()
    proc = run_report(runs, tmp_path / "out")
    assert proc.returncode == 2 and "error: no complete runs" in proc.stderr


def test_bad_options_are_one_line_errors(tmp_path):
    runs = tmp_path / "runs"
    grid_run(runs, "g__idqn__1", "IDQN", 1, [6.0] * 4, [6.0] * 4)
    for bad in (["--final-k", "0"], ["--recovery-fraction", "1.5"]):
        proc = run_report(runs, tmp_path / "out", *bad)
        assert proc.returncode == 2 and proc.stderr.startswith("error: ")


# ---------------------------------------------------------------- end to end on a real run
MISSING = [s for s in ("vdn_ca.py", "iqf_mqf_ca.py") if not (ROOT / s).exists()]


@pytest.mark.skipif(bool(MISSING), reason=f"training scripts not written yet: {MISSING}")
def test_runner_and_report_on_tiny_real_runs(tmp_path):
    """CA-VDN x 2 seeds through the runner (the gridworld protocol: one process for both), one CA-MQF run beside
    it: every table and figure file."""
    ant = ["--total-episodes", "4", "--malfunction-episode", "2", "--eval-every", "2", "--eval-episodes", "1"]
    ant += [
        "--test-episodes",
        "1",
        "--learning-starts",
        "100",
        "--batch-size",
        "32",
        "--n-action-samples",
        "64",
    ]
    ant += ["--hidden-size", "32", "--max-episode-steps", "50", "--run-name", "tiny__ca-mqf__1"]
    ant_proc = subprocess.Popen(
        [sys.executable, str(ROOT / "iqf_mqf_ca.py"), *ant],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    # the grid-world protocol's CA-VDN: both seeds in one gridworld_seeds.py process
    cmd = [sys.executable, str(ROOT / "tools" / "runner.py"), "--protocol", "gridworld", "--methods", "ca-vdn"]
    cmd += ["--seeds", "1", "2"]
    cmd += ["--name-prefix", "tiny", "--workers", "2", "--workdir", str(tmp_path), "--"]
    cmd += [
        "--total-episodes",
        "40",
        "--malfunction-episode",
        "20",
        "--eval-every",
        "10",
        "--log-every",
        "20",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert ant_proc.wait(timeout=300) == 0, ant_proc.stdout.read()[-2000:]

    out = tmp_path / "results"
    proc = run_report(tmp_path / "runs", out)
    assert proc.returncode == 0, proc.stderr
    for name in (
        "table1.md",
        "table1.csv",
        "table2.md",
        "table2.csv",
        "recovery.md",
        "recovery.csv",
        "runs.csv",
    ):
        assert (out / name).stat().st_size > 0
    for name in ("fig_gridworld_curves.png", "fig_ant_curves.png", "fig_ant_trajectories.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    summaries = [json.loads((tmp_path / "runs" / f"tiny__ca-vdn__{s}" / "summary.json").read_text()) for s in (1, 2)]
    configs = [json.loads((tmp_path / "runs" / f"tiny__ca-vdn__{s}" / "config.json").read_text()) for s in (1, 2)]
    assert [c["seeds_in_process"] for c in configs] == [[1, 2], [1, 2]]
    t1 = {(r["phase"], r["agent"], r["method"]): r for r in read_csv(out / "table1.csv")}
    for phase, agent in (("after", "sum"), ("before", "green")):
        values = [s[phase]["team_return"] if agent == "sum" else s[phase]["returns"][agent] for s in summaries]
        mean, half, n = report.mean_ci(values)
        row = t1[(phase, agent, "CA-VDN")]
        assert int(row["n"]) == 2 and float(row["mean"]) == pytest.approx(mean)
        assert float(row["ci95_t"]) == pytest.approx(half, abs=1e-4)
    t2 = {(r["method"], r["phase"]): r for r in read_csv(out / "table2.csv")}
    summary = json.loads((tmp_path / "runs" / "tiny__ca-mqf__1" / "summary.json").read_text())
    assert float(t2[("CA-MQF", "after")]["team_reward_4x"]) == pytest.approx(
        4 * summary["after"]["team_return"], rel=1e-5
    )


# ---------------------------------------------------------------- tools/compare.py (ablation table)
def test_compare_lists_differing_options_final_levels_and_peak_td_loss(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    runs = tmp_path / "runs"
    for name, lr, later, rets in (
        ("slow", 1e-4, [], [-50.0, -40.0, -30.0, -20.0]),
        ("fast", 1e-3, ["agent_2@300"], [-10.0, 0.0, 5.0, 8.0]),
    ):
        rows = [ant_row("eval", 100 * (i + 1), "before", r, 1.0 + i) for i, r in enumerate(rets)]
        d = write_run(
            runs,
            name,
            "MQF",
            1,
            rows,
            ant_row("test", 400, "before", -1.0, 2.0),
            ant_row("test", 400, "after", -2.0, 3.0),
            env_id="Ant-4x2",
            total=400,
            malfunction=399,
        )
        config = json.loads((d / "config.json").read_text()) | {"learning_rate": lr, "tau": 0.01}
        config["later_malfunctions"] = later  # a list-valued option that differs: printed as it is
        (d / "config.json").write_text(json.dumps(config))
    with SummaryWriter(runs / "fast") as writer:  # only one run logged a TD loss; the malfunction: step 40000
        for step, loss, mse, q, norm in [
            (0, 3.0, 6.0, -5.0, 1.0),
            (40000, 7e5, 9e5, -80.0, 30.0),
            (40001, 12.0, 20.0, 60.0, 2.0),
        ]:
            writer.add_scalar("losses/td_loss", loss, step)
            writer.add_scalar("losses/td_loss_mse", mse, step)
            writer.add_scalar("losses/q_taken_mean", q, step)
            writer.add_scalar("losses/grad_norm", norm, step)
    cmd = [sys.executable, str(ROOT / "tools" / "compare.py"), "--runs-dir", str(runs), "--final-k", "2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rows = {r["run"]: r for r in read_csv(runs / "compare.csv")}
    # learning_rate and later_malfunctions differ, so they are columns; tau, the seed, the method are shared
    assert set(rows["fast"]) == {
        "run",
        "later_malfunctions",
        "learning_rate",
        "before_team_return",
        "before_origin_distance",
        "final2_team_return",
        "final2_origin_distance",
        "peak_td_loss",
        "peak_td_mse_before",
        "peak_td_mse_after",
        "peak_abs_q_taken",
        "peak_grad_norm",
    }
    assert float(rows["fast"]["learning_rate"]) == 1e-3 and float(rows["slow"]["learning_rate"]) == 1e-4
    assert float(rows["slow"]["final2_team_return"]) == -25.0 and float(rows["fast"]["final2_team_return"]) == 6.5
    assert float(rows["slow"]["final2_origin_distance"]) == 3.5
    assert float(rows["fast"]["before_team_return"]) == -1.0
    assert float(rows["fast"]["peak_td_loss"]) == 7e5 and rows["slow"]["peak_td_loss"] == "nan"
    fast = {k: float(v) for k, v in rows["fast"].items() if k.startswith("peak")}
    assert (fast["peak_td_mse_before"], fast["peak_td_mse_after"]) == (9e5, 20.0)  # split at the test's step
    assert (fast["peak_abs_q_taken"], fast["peak_grad_norm"]) == (80.0, 30.0)
    assert "| fast | ['agent_2@300'] | 0.001 |" in (runs / "compare.md").read_text()
    (runs / "fast").rename(tmp_path / "fast")  # two folders pooled: each run's diagnostics from its own folder
    other = tmp_path / "other"
    other.mkdir()
    (tmp_path / "fast").rename(other / "fast")
    cmd = [*cmd[:3], str(runs), str(other), "--out-dir", str(tmp_path / "out"), "--final-k", "2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    pooled = {r["run"]: r for r in read_csv(tmp_path / "out" / "compare.csv")}
    assert set(pooled) == {"slow", "fast"} and float(pooled["fast"]["peak_td_loss"]) == 7e5


def test_compare_partial_lists_runs_still_going(tmp_path):
    runs = tmp_path / "runs"
    kw = {"env_id": "Ant-4x2", "total": 800, "malfunction": 400}
    test_before, test_after = ant_row("test", 400, "before", 5.0, 6.0), ant_row("test", 800, "after", 7.0, 8.0)
    evals = [ant_row("eval", 100 * (i + 1), "before", -10.0 + i, 1.0 + i) for i in range(4)]
    write_run(runs, "done", "IQF", 1, [*evals, test_before], test_before, test_after, **kw)
    write_run(runs, "early", "IQF", 2, evals[:2], None, None, summary=False, **kw)  # not yet at the malfunction
    after = [ant_row("eval", 500, "after", -3.0, 2.5), ant_row("eval", 600, "after", -1.0, 3.5)]
    write_run(runs, "past", "IQF", 3, [*evals, test_before, *after], None, None, summary=False, **kw)
    write_run(runs, "tangled", "IQF", 4, evals[2:] + evals[:2], None, None, summary=False, **kw)  # two writers
    cmd = [sys.executable, str(ROOT / "tools" / "compare.py"), "--runs-dir", str(runs), "--final-k", "2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert [r["run"] for r in read_csv(runs / "compare.csv")] == ["done"]  # without --partial: complete runs only
    proc = subprocess.run([*cmd, "--partial"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rows = {r["run"]: r for r in read_csv(runs / "compare.csv")}
    assert set(rows) == {"done", "early", "past"}  # the out-of-order log stays out
    assert [int(rows[n]["last_eval_episode"]) for n in ("done", "early", "past")] == [400, 200, 600]
    assert rows["early"]["before_team_return"] == "" and float(rows["past"]["before_team_return"]) == 5.0
    assert float(rows["past"]["final2_team_return"]) == -2.0 and float(rows["early"]["final2_origin_distance"]) == 1.5
    assert "tangled" in proc.stderr and "incomplete" not in proc.stderr
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(runs / "past") as writer:  # global step = 100 x episode in these rows
        for step, q in [(10000, -4.0), (50000, 90.0)]:
            writer.add_scalar("losses/q_taken_mean", q, step)
    proc = subprocess.run([*cmd, "--partial", "--until-episode", "200"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rows = {r["run"]: r for r in read_csv(runs / "compare.csv")}  # every run cut at episode 200
    assert [int(rows[n]["last_eval_episode"]) for n in ("done", "early", "past")] == [200, 200, 200]
    assert float(rows["past"]["final2_team_return"]) == -9.5 and rows["done"]["before_team_return"] == ""
    assert float(rows["past"]["peak_abs_q_taken"]) == 4.0  # the peak at episode 500 is past the cut


def test_compare_without_runs_is_a_one_line_error(tmp_path):
    cmd = [sys.executable, str(ROOT / "tools" / "compare.py"), "--runs-dir", str(tmp_path / "none")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines()[-1].startswith("error: no run logs")


def test_report_refuses_to_overwrite_the_default_results_unless_told(tmp_path):
    table1 = tmp_path / "results" / "table1"  # the default --out-dir: Table I's committed tables
    grid_run(tmp_path / "runs", "gridworld__vdn__1", "VDN", 1, [6.0] * 4, [6.0] * 4)  # the default --runs-dir
    table1.mkdir(parents=True)
    (table1 / "table1.md").write_text("committed")
    cmd = [sys.executable, str(ROOT / "tools" / "report.py"), "--no-figures"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2 and "results/table1/ already holds tables (table1.md)" in proc.stderr.splitlines()[-1]
    assert (table1 / "table1.md").read_text() == "committed"
    proc = subprocess.run([*cmd, "--force"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0 and (table1 / "table1.md").read_text() != "committed"


def test_report_skips_a_run_whose_log_has_duplicated_or_backward_rows(tmp_path):
    runs = tmp_path / "runs"
    grid_run(runs, "gridworld__vdn__1", "VDN", 1, [6.0] * 4, [6.0] * 4)
    twice = json.dumps(grid_row("eval", 10, "before", [6.0] * 4)) + "\n"  # a second writer's rows
    grid_run(runs, "gridworld__vdn__2", "VDN", 2, [6.0] * 4, [6.0] * 4, tail=twice)
    proc = run_report(runs, tmp_path / "out", "--no-figures")
    assert proc.returncode == 0, proc.stderr
    assert "gridworld__vdn__2: eval.jsonl has episode 10 after episode 200" in proc.stderr
    rows = read_csv(tmp_path / "out" / "runs.csv")
    assert [r["run_name"] for r in rows] == ["gridworld__vdn__1"]


# ---------------------------------------------------------------- malformed logs: a warning or a one-line error
def no_traceback(proc):
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc


def test_an_eval_line_that_is_json_but_not_an_object_is_ignored_with_a_warning(tmp_path):
    runs = tmp_path / "runs"
    grid_run(runs, "g__vdn__1", "VDN", 1, [6.0] * 4, [1.0] * 4, tail="[1, 2]\n3\n")
    grid_run(runs, "g__vdn__2", "VDN", 2, [6.0] * 4, [3.0] * 4)
    proc = no_traceback(run_report(runs, tmp_path / "out", "--no-figures"))
    assert proc.returncode == 0, proc.stderr
    assert "g__vdn__1/eval.jsonl: line 21 is a JSON list, not an object; ignored" in proc.stderr
    assert "g__vdn__1/eval.jsonl: line 22 is a JSON number, not an object; ignored" in proc.stderr
    rows = {r["run_name"]: r for r in read_csv(tmp_path / "out" / "runs.csv")}
    assert set(rows) == {"g__vdn__1", "g__vdn__2"}  # the run is kept, with its 20 rows
    assert rows["g__vdn__1"]["final"] == rows["g__vdn__2"]["final"]
    messages = []
    assert len(report.read_jsonl(runs / "g__vdn__1" / "eval.jsonl", messages.append)) == 20 and len(messages) == 2


def test_a_row_whose_episode_is_not_a_number_skips_the_run_with_a_warning(tmp_path):
    runs = tmp_path / "runs"
    grid_run(runs, "g__vdn__1", "VDN", 1, [6.0] * 4, [1.0] * 4)
    d = grid_run(runs, "g__vdn__2", "VDN", 2, [6.0] * 4, [3.0] * 4)
    lines = (d / "eval.jsonl").read_text().splitlines()
    lines[10] = json.dumps(json.loads(lines[10]) | {"episode": "110"})
    (d / "eval.jsonl").write_text("\n".join(lines) + "\n")
    proc = no_traceback(run_report(runs, tmp_path / "out", "--no-figures"))
    assert proc.returncode == 0, proc.stderr
    assert 'g__vdn__2: eval.jsonl has a non-numeric episode "110" in row 11; run skipped' in proc.stderr
    assert [r["run_name"] for r in read_csv(tmp_path / "out" / "runs.csv")] == ["g__vdn__1"]
    assert "Skipped (incomplete, no summary.json): g__vdn__2" in (tmp_path / "out" / "table1.md").read_text()
    assert report.out_of_order([{"episode": 10}, {"episode": None}]) == "a non-numeric episode null in row 2"


@pytest.mark.parametrize("log", ["config.json", "summary.json"])
def test_a_config_or_summary_that_is_not_a_json_object_skips_the_run_with_a_warning(tmp_path, log):
    runs = tmp_path / "runs"
    grid_run(runs, "g__vdn__1", "VDN", 1, [6.0] * 4, [1.0] * 4)
    d = grid_run(runs, "g__vdn__2", "VDN", 2, [6.0] * 4, [3.0] * 4)
    (d / log).write_text("[1, 2]\n")
    proc = no_traceback(run_report(runs, tmp_path / "out", "--no-figures"))
    assert proc.returncode == 0, proc.stderr
    assert f"g__vdn__2/{log}: a JSON list, not an object; run skipped" in proc.stderr
    assert [r["run_name"] for r in read_csv(tmp_path / "out" / "runs.csv")] == ["g__vdn__1"]
    (runs / "g__vdn__1" / log).write_text("3\n")  # every run bad: the one-line error of "no complete runs"
    proc = no_traceback(run_report(runs, tmp_path / "out", "--no-figures"))
    assert proc.returncode == 2 and proc.stderr.splitlines()[-1].startswith("error: no complete runs")
    assert f"g__vdn__1/{log}: a JSON number, not an object; run skipped" in proc.stderr


def test_with_two_failures_a_rescue_needs_both_agents():
    def run(name, consumed, later=("blue@150",)):
        rows = [grid_row("eval", 90, "before", [6.0] * 4), grid_row("eval", 200, "after", [1.0] * 4)]
        after = grid_row("test", 200, "after", [1.0] * 4) | {"consumed": dict(zip(GRID, consumed, strict=True))}
        config = {"agents": GRID, "malfunction_agent": "green", "later_malfunctions": list(later)}
        summary = {"method": "CA-VDN", "env_id": "gridworld", "seed": 1, "before": rows[0], "after": after}
        summary |= {"malfunction_episode": 100, "total_episodes": 200}
        return report.Run(name, config | {"malfunction_episode": 100}, summary, rows)

    both, green_only = run("a", [True, True, True, True]), run("b", [False, True, True, True])
    assert both.failed_agents == ["green", "blue"] and run("c", [True] * 4, later=()).failed_agents == ["green"]
    opts = {"final_k": 1, "fraction": 0.9, "optimum": 22.0, "drop_window": 50}
    _, _, rows = report.rescue_table({("gridworld", "CA-VDN"): [both, green_only]}, opts)
    assert rows[0][2] == 1  # rescued: 1 of 2 runs (the second left blue behind)


def test_after_two_failures_the_rescue_counts_from_the_last_one():
    def row(episode, green, blue):
        consumed = {"blue": blue, "red": True, "orange": True, "green": green}
        return {"kind": "eval", "episode": episode, "phase": "after", "team_return": 1.0, "consumed": consumed}

    rows = [row(110, True, True), row(160, True, False), row(180, True, True), row(200, False, True)]
    m = report.recovery_metrics(rows, 100, agent=(["green", "blue"], 150))
    assert m["first_rescue"] == 30.0 and m["rescue_share"] == pytest.approx(1 / 3)  # evals 160, 180, 200
    assert report.recovery_metrics(rows, 100, agent="green")["first_rescue"] == 10.0
