"""The tables of tools/report.py, each as (Markdown, CSV header, CSV rows): Table I (grid-world) and Table II
(Ant) beside the paper's numbers, recovery, rescue, method-against-method comparison, per-seed paired
comparison, IQM aggregate and the per-run rows; with the cell formatting and the Markdown and CSV writers."""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tools/: its modules import as when run as scripts
from report_logs import Run  # noqa: E402
from report_stats import (  # noqa: E402
    _num,
    block_bootstrap_ci,
    bootstrap_ci,
    censored_quantiles,
    compare_two,
    iqm,
    mean_ci,
    recovery_metrics,
    wilson,
)

GRID_METHODS = ("IDQN", "VDN", "CA-VDN")
ANT_METHODS = ("IQF", "MQF", "CA-MQF", "MADDPG")
GRID_AGENTS = ("blue", "red", "orange", "green")
PAPER_ANT_AGENTS = 4  # the paper's "team reward" is the shared episode return summed over 4 agents
CI_NOTE = (
    "± = 95% CI over seeds, Student-t: t<sub>0.975,n−1</sub>·s/√n; with fewer than 5 seeds the per-seed "
    "values instead (a t-interval on 3 values, or on outcomes that fall into two clusters, says little)."
)

# The paper's tables as printed (mean±95% CI). Table I: 10 runs; columns IDQN, VDN, CA-VDN before the
# malfunction, then the same after it. Table II: 3 runs; "team reward" (4x the shared episode return)
# and origin distance (m), before then after.
PAPER_TABLE1_TEXT = """
blue    6.00±0.00   5.80±0.25  5.50±0.64   6.00±2.37  -74.20±18.14   6.90±0.19
red     6.00±0.00   5.50±0.50  5.70±0.40  -2.40±12.36 -63.60±20.26   9.90±0.19
orange  6.00±0.00   5.20±0.67  5.40±0.79   8.10±7.39  -66.50±21.47   9.70±0.40
green   6.00±0.00   5.70±0.40  5.60±0.74 -12.70±6.45  -35.70±28.60  10.50±0.93
sum    24.00±0.00  22.20±1.64 22.20±2.38  -1.00±22.59 -240.00±72.87 37.00±1.49
"""
PAPER_TABLE2_TEXT = """
IQF     568.86±16.06  10.37±0.33  369.95±204.02  8.81±1.65
MADDPG  296.24±15.64  13.81±0.25  340.23±20.02  11.37±0.40
CA-MQF  724.38±19.16  13.20±0.43  768.02±14.55  12.80±0.14
"""


def parse_paper(text: str) -> dict[str, list[tuple[float, float]]]:
    rows = (line.split() for line in text.strip().splitlines())
    return {r[0]: [tuple(map(float, cell.split("±"))) for cell in r[1:]] for r in rows}


_T1, _T2 = parse_paper(PAPER_TABLE1_TEXT), parse_paper(PAPER_TABLE2_TEXT)
PAPER_TABLE1 = {  # [phase][method][agent or "sum"] = (mean, ci)
    phase: {m: {agent: cells[3 * p + i] for agent, cells in _T1.items()} for i, m in enumerate(GRID_METHODS)}
    for p, phase in enumerate(("before", "after"))
}
PAPER_TABLE2 = {  # [phase][method] = ((team reward, ci), (origin distance, ci))
    phase: {m: (cells[2 * p], cells[2 * p + 1]) for m, cells in _T2.items()}
    for p, phase in enumerate(("before", "after"))
}


def fmt(mean, half, n) -> str:
    if n == 0 or not np.isfinite(mean):
        return "—"
    return f"{mean:.2f} (n=1)" if n < 2 else f"{mean:.2f} ± {half:.2f}"


PER_SEED_BELOW = 5  # fewer seeds than this: the values themselves, not an interval


def cell(values, scale: float = 1.0) -> str:
    """mean ± 95% t-CI for n >= 5 seeds; the per-seed values (in seed order) below that."""
    values = [scale * v for v in values if np.isfinite(v)]
    if 1 < len(values) < PER_SEED_BELOW:
        return " / ".join(f"{v:.2f}" for v in values) + " (per seed)"
    return fmt(*mean_ci(values))


def rate(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return "—" if n == 0 else f"{k}/{n} [{lo:.2f}, {hi:.2f}]"


def episodes_text(times) -> str:
    """Median [IQR] of censored event times, 'not reached' for an infinite quantile, and how many never."""
    if not len(times):
        return "—"
    q1, med, q3 = (("not reached" if math.isinf(q) else f"{q:.0f}") for q in censored_quantiles(times))
    never = int(np.sum(~np.isfinite(np.asarray(times, dtype=float))))
    return f"{med} [{q1}, {q3}]" + (f" ({never} of {len(times)} never)" if never else "")


def fmt_paper(v) -> str:
    return "—" if v is None else f"{v[0]:.2f} ± {v[1]:.2f}"


def seeds_text(rs: list[Run]) -> str:
    seeds = sorted(r.seed for r in rs if r.seed is not None)
    if seeds and seeds == list(range(seeds[0], seeds[0] + len(seeds))) and len(seeds) > 2:
        return f"{seeds[0]}–{seeds[-1]}"
    return ", ".join(map(str, seeds))


def protocol_text(groups: dict) -> str:
    """Seeds and budget of each method, methods that share them named together (the provenance)."""
    shared: dict[str, list[str]] = {}
    for (_, m), rs in groups.items():
        total, malfunction = rs[0].budget
        word = "seed" if len(rs) == 1 else "seeds"
        key = f"{word} {seeds_text(rs)} (n={len(rs)}), {total} episodes, malfunction at episode {malfunction}"
        shared.setdefault(key, []).append(m)
    parts = [f"{', '.join(ms)}: {key}" for key, ms in shared.items()]
    return "Our runs — " + "; ".join(parts) + "." if parts else "Our runs — none found."


def gridworld_only(groups: dict) -> dict:
    return {k: v for k, v in groups.items() if k[0] == "gridworld"}


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(map(str, r)) + " |" for r in rows])


def write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows([[f"{v:.6g}" if isinstance(v, float) else v for v in r] for r in rows])


def table1(groups: dict) -> tuple[str, list[str], list[list]]:
    """Grid-world: each agent's greedy test reward and the sum, before/after, ours vs the paper."""
    grid = {m: rs for (env, m), rs in groups.items() if env == "gridworld"}
    methods = list(GRID_METHODS) + [m for m in grid if m not in GRID_METHODS]
    agents = next((rs[0].agents for rs in grid.values()), list(GRID_AGENTS))
    header = ["Phase", "Agent"] + [f"{m} {w}" for m in methods for w in ("(ours)", "(paper)")]
    rows, csv_rows = [], []
    for phase in ("before", "after"):
        for agent in [*agents, "sum"]:
            row = [phase.capitalize() if agent == agents[0] else "", agent.capitalize()]
            for m in methods:
                rs = grid.get(m, [])
                key = (lambda t: t["team_return"]) if agent == "sum" else (lambda t, a=agent: t["returns"][a])
                values = [_num(key(r.summary[phase])) for r in rs]
                mean, half, n = mean_ci(values)
                paper = PAPER_TABLE1[phase].get(m, {}).get(agent)
                row += [cell(values), fmt_paper(paper)]
                csv_rows.append([phase, agent, m, n, mean, half, *(paper or ("", ""))])
            rows.append(row)
    md = "\n\n".join(
        [
            "**Table I (grid-world): each agent's greedy test reward and their sum, before and after the "
            "green agent's malfunction.**",
            md_table(header, rows),
            f"{CI_NOTE} Values: the greedy test episode right before the malfunction and at the end of "
            f"training (the runs' summary.json). {protocol_text(gridworld_only(groups))} "
            "Paper: its Table I (ten runs, 95% CI of unstated type).",
        ]
    )
    return md, ["phase", "agent", "method", "n", "mean", "ci95_t", "paper_mean", "paper_ci95"], csv_rows


def table2(groups: dict) -> tuple[str, list[str], list[list]]:
    """Ant: plain episode return, the paper's 4x team reward and origin distance, before/after."""
    ant = {k: rs for k, rs in groups.items() if k[0] != "gridworld"}
    env_ids = sorted({env for env, _ in ant})
    keys = [(env, m) for env in (env_ids or ["Ant-4x2"]) for m in ANT_METHODS]
    keys += [k for k in ant if k not in keys]
    header = "Method|Phase|n|Episode return (ours)|Paper ÷ 4|Team reward 4× (ours)|Team reward (paper)"
    header = (header + "|Origin distance m (ours)|Origin distance (paper)").split("|")
    rows, csv_rows = [], []
    for env, m in keys:
        rs = ant.get((env, m), [])
        scale = len(rs[0].agents) if rs and rs[0].agents else PAPER_ANT_AGENTS
        label = m if len(env_ids) <= 1 else f"{m} [{env}]"
        for phase in ("before", "after"):
            rets = [_num(r.summary[phase]["team_return"]) for r in rs]
            dists = [_num(r.summary[phase].get("origin_distance")) for r in rs]
            ret, half, n = mean_ci(rets)
            dist, dhalf, _ = mean_ci(dists)
            p_ret, p_dist = PAPER_TABLE2[phase].get(m, (None, None))
            p_plain = None if p_ret is None else (p_ret[0] / PAPER_ANT_AGENTS, p_ret[1] / PAPER_ANT_AGENTS)
            cells = [cell(rets), fmt_paper(p_plain), cell(rets, scale), fmt_paper(p_ret)]
            rows.append([label if phase == "before" else "", phase, n, *cells, cell(dists), fmt_paper(p_dist)])
            ours = [ret, half, scale * ret, scale * half, dist, dhalf]
            csv_rows.append([m, env, phase, n, *ours, *(p_ret or ("", "")), *(p_dist or ("", ""))])
    md = "\n\n".join(
        [
            "**Table II (Ant): team return and origin distance, before and after the leg malfunction.**",
            md_table(header, rows),
            f"{CI_NOTE} Episode return: the plain shared reward summed over one episode, averaged over "
            "each run's test episodes. Team reward 4×: the paper's scale (the authors summed the identical "
            "team reward over the four agents), i.e. n_agents × episode return. Origin distance: the "
            f"torso's final distance from the origin. {protocol_text(ant)} Paper: its Table II (three runs, "
            "10000 test episodes after 60000 training episodes, malfunction at 30000).",
        ]
    )
    cols = "method env_id phase n episode_return episode_return_ci95_t team_reward_4x team_reward_4x_ci95_t"
    cols += " origin_distance origin_distance_ci95_t paper_team_reward_4x paper_team_reward_ci95"
    cols = (cols + " paper_origin_distance paper_origin_distance_ci95").split()
    return md, cols, csv_rows


RECOVERY_KEYS = ("drop", "final", "episodes_to_target", "auc_per_episode", "first_rescue", "rescue_share")


def target_of(env_id: str, args_target: float, fraction: float) -> float | None:
    """The absolute recovery threshold: a fraction of the post-malfunction optimum, where one is known."""
    return fraction * args_target if env_id == "gridworld" else None


def per_run_metrics(rs: list[Run], opts: dict) -> list[dict]:
    """recovery_metrics of each run, with the report's options (final_k, fraction, optimum, drop_window)."""
    out = []
    for r in rs:
        target = target_of(r.env_id, opts["optimum"], opts["fraction"])
        out.append(
            recovery_metrics(r.evals, r.budget[1], opts["final_k"], target, opts["drop_window"], r.rescue_target)
        )
    return out


def recovery_table(groups: dict, opts: dict) -> tuple[str, list[str], list[list]]:
    frac, optimum, window = opts["fraction"], opts["optimum"], opts["drop_window"]
    header = ["Method", "Env", "n", f"Drop (window {window})", f"Final level (last {opts['final_k']} evals)"]
    header += [f"Episodes to {frac:g} × optimum: median [IQR]", "Post-malfunction AUC / episode"]
    rows, csv_rows = [], []
    for (env, m), rs in groups.items():
        per_run = per_run_metrics(rs, opts)
        col = {k: [p[k] for p in per_run] for k in RECOVERY_KEYS}
        to_target = episodes_text(col["episodes_to_target"]) if env == "gridworld" else "— (no known optimum)"
        rows.append([m, env, len(rs), cell(col["drop"]), cell(col["final"]), to_target, cell(col["auc_per_episode"])])
        stats_ = [mean_ci([v for v in col[k] if np.isfinite(v)]) for k in ("drop", "final", "auc_per_episode")]
        med = censored_quantiles(col["episodes_to_target"])[1] if env == "gridworld" else math.nan
        csv_rows.append([m, env, len(rs), *(v for st in stats_ for v in st[:2]), med])
    md = "\n\n".join(
        [
            "**Recovery after the malfunction (greedy eval team return; not reported in the paper).**",
            md_table(header, rows),
            f"{CI_NOTE} Drop: the mean eval over the {window} episodes before the malfunction minus the lowest "
            f"eval in the {window} episodes after it (positive = return lost). Final level: mean of the last "
            f"{opts['final_k']} eval rows. Episodes to target: from the malfunction to the first eval whose team "
            f"return reaches {frac:g} × the post-malfunction optimum ({optimum:g} on the grid-world, so "
            f"{frac * optimum:g}); runs that never reach it are censored (counted as later than any run "
            "that did), and the median is 'not reached' when fewer than half did. AUC / episode: the "
            "trapezoidal area under the post-malfunction eval curve divided by the episodes it spans. "
            f"{protocol_text(groups)}",
        ]
    )
    cols = "method env_id n drop drop_ci95_t final final_ci95_t auc_per_episode auc_per_episode_ci95_t"
    cols = (cols + " episodes_to_target_median").split()
    return md, cols, csv_rows


def rescue_table(groups: dict, opts: dict) -> tuple[str, list[str], list[list]]:
    """Grid-world success rates (Wilson), time to the first rescue (censored), share of rescued evals."""
    optimum = opts["optimum"]
    header = [
        "Method",
        "n",
        "Failed agent rescued at the end",
        f"Team at the optimum ({optimum:g}) at the end",
    ]
    header += [
        "Episodes to the first rescue: median [IQR]",
        "Share of post-malfunction evals with the rescue",
    ]
    rows, csv_rows = [], []
    for (env, m), rs in groups.items():
        if env != "gridworld":
            continue
        per_run = per_run_metrics(rs, opts)
        rescued = sum(all(r.summary["after"].get("consumed", {}).get(a) for a in r.failed_agents) for r in rs)
        optimal = sum(_num(r.summary["after"]["team_return"]) >= optimum - 1e-9 for r in rs)
        first = [p["first_rescue"] for p in per_run]
        share = [p["rescue_share"] for p in per_run]
        lo, hi = bootstrap_ci((np.asarray(share),), np.mean) if len(share) >= PER_SEED_BELOW else (math.nan,) * 2
        share_text = cell(share) if len(share) < PER_SEED_BELOW else f"{np.mean(share):.2f} [{lo:.2f}, {hi:.2f}]"
        rows.append([m, len(rs), rate(rescued, len(rs)), rate(optimal, len(rs)), episodes_text(first), share_text])
        q1, med, q3 = censored_quantiles(first)
        counts = [rescued, *wilson(rescued, len(rs)), optimal, *wilson(optimal, len(rs))]
        never = int(np.sum(~np.isfinite(first)))
        csv_rows.append([m, len(rs), *counts, med, q1, q3, never, float(np.mean(share)), lo, hi])
    md = "\n\n".join(
        [
            "**The rescue (grid-world): how often, and how soon, the failed agent is brought to a resource.**",
            md_table(header, rows),
            "Rescued: the failed agent (with several failures: every one) consumed a resource in the run's final "
            "greedy test episode; optimum: the "
            "team return of that episode reached the post-malfunction optimum. Rates k/n with 95% Wilson "
            "intervals. First rescue: episodes from the malfunction (with several: the last) to the first greedy "
            "eval in which the failed agent (every one) consumed a resource; runs that never did are censored "
            "(counted as later than every run that did). Share: the fraction of a run's evals after that "
            "malfunction with the rescue, mean over runs with a "
            f"95% percentile-bootstrap CI over runs. {protocol_text(gridworld_only(groups))}",
        ]
    )
    cols = "method n rescued rescued_lo rescued_hi optimal optimal_lo optimal_hi first_rescue_median first_rescue_q1"
    cols = (cols + " first_rescue_q3 never_rescued rescue_share rescue_share_lo rescue_share_hi").split()
    return md, cols, csv_rows


PAIRS = {
    "gridworld": [("CA-VDN", "VDN"), ("CA-VDN", "IDQN"), ("VDN", "IDQN")],
    "ant": [("CA-MQF", "MQF"), ("CA-MQF", "IQF"), ("CA-MQF", "MADDPG")],
}


def comparison_table(groups: dict, opts: dict) -> tuple[str, list[str], list[list]]:
    """Method A against method B on each env: difference, bootstrap CI and Mann-Whitney p per metric."""
    header = ["A vs B", "Env", "n (A, B)", "Metric", "A − B", "95% bootstrap CI", "Mann–Whitney p"]
    metrics = [
        ("auc_per_episode", "post-malfunction AUC / episode", np.mean),
        ("final", "final level", np.mean),
        ("first_rescue", "episodes to the first rescue (median)", np.median),
        ("rescue_share", "share of evals with the rescue", np.mean),
    ]
    rows, csv_rows = [], []
    envs = sorted({env for env, _ in groups})
    for env in envs:
        per_method = {m: per_run_metrics(rs, opts) for (e, m), rs in groups.items() if e == env}
        for a, b in PAIRS["gridworld" if env == "gridworld" else "ant"]:
            if a not in per_method or b not in per_method:
                continue
            for key, label, statistic in metrics:
                va, vb = [p[key] for p in per_method[a]], [p[key] for p in per_method[b]]
                if key in ("first_rescue", "rescue_share") and env != "gridworld":
                    continue
                if key != "first_rescue":
                    va, vb = [v for v in va if np.isfinite(v)], [v for v in vb if np.isfinite(v)]
                c = compare_two(va, vb, statistic)
                ci = "—" if not np.isfinite(c["lo"]) else f"[{c['lo']:.2f}, {c['hi']:.2f}]"
                if len(va) < PER_SEED_BELOW or len(vb) < PER_SEED_BELOW:
                    ci = "— (fewer than 5 seeds)"
                p = "—" if not np.isfinite(c["p"]) else f"{c['p']:.3f}"
                rows.append([f"{a} vs {b}", env, f"{len(va)}, {len(vb)}", label, f"{c['diff']:.2f}", ci, p])
                csv_rows.append([a, b, env, len(va), len(vb), key, c["diff"], c["lo"], c["hi"], c["p"]])
    md = "\n\n".join(
        [
            "**Method against method: the difference, its bootstrap CI and a rank test.**",
            md_table(header, rows),
            "A − B: the difference of the means (of the medians for the episodes to the first rescue, where a run "
            "that never rescued counts as infinitely late: an infinite difference means more than half of one "
            "method's runs never did). CI: 95% percentile bootstrap, resampling each method's runs separately "
            "(10000 resamples, seed 0). p: two-sided Mann–Whitney U test on the per-run values (ranks, so a "
            "never-rescued run is the latest). Per-run values are those of the recovery and rescue tables.",
        ]
    )
    cols = ["a", "b", "env_id", "n_a", "n_b", "metric", "diff", "ci_lo", "ci_hi", "mannwhitney_p"]
    return md, cols, csv_rows


def paired_by_eval(a: Run, b: Run, key: str) -> dict:
    """Two runs of one seed (B's pre-malfunction training shared, as a branch shares it): A - B at every
    post-malfunction eval episode both logged, its mean, the percentile bootstrap CI over those evals (as if
    independent), the block bootstrap CI (keeping their autocorrelation) and the Wilcoxon signed-rank p; and
    the difference of the final greedy tests."""
    after_a = {r["episode"]: r[key] for r in a.evals if r.get("phase") == "after" and key in r}
    after_b = {r["episode"]: r[key] for r in b.evals if r.get("phase") == "after" and key in r}
    diff = np.array([after_a[e] - after_b[e] for e in sorted(set(after_a) & set(after_b))], dtype=float)
    tests = [(run.summary.get("after") or {}).get(key) for run in (a, b)]
    out = {"n": len(diff), "ahead": int((diff > 0).sum()), "mean": float(diff.mean()) if len(diff) else math.nan}
    out["lo"], out["hi"] = bootstrap_ci((diff,), np.mean) if len(diff) >= 2 else (math.nan, math.nan)
    out["block_lo"], out["block_hi"], out["block_len"] = block_bootstrap_ci(diff)
    out["p"] = float(stats.wilcoxon(diff).pvalue) if len(diff) >= 2 and np.any(diff) else math.nan
    out["test"] = tests[0] - tests[1] if None not in tests else math.nan
    return out


PAIRED_CSV_KEYS = ("test", "n", "ahead", "mean", "lo", "hi", "p", "block_len", "block_lo", "block_hi")


def paired_table(groups: dict) -> tuple[str, list[str], list[list]] | None:
    """Where a method has fewer than PER_SEED_BELOW seeds: per seed, A against B paired by eval episode after
    the malfunction (None: every method has enough seeds for the comparison table)."""
    header = "A vs B|Env|Seed|Metric|final test A − B|evals (A ahead)|mean A − B over evals|95% bootstrap CI"
    header = (header + "|Wilcoxon p|95% block-bootstrap CI (block)").split("|")
    rows, csv_rows = [], []
    for env in sorted({env for env, _ in groups}):
        by_method = {m: {r.seed: r for r in rs} for (e, m), rs in groups.items() if e == env}
        if all(len(runs) >= PER_SEED_BELOW for runs in by_method.values()):
            continue
        keys = ("team_return",) if env == "gridworld" else ("team_return", "origin_distance")
        for a, b in PAIRS["gridworld" if env == "gridworld" else "ant"]:
            for seed in sorted(set(by_method.get(a, {})) & set(by_method.get(b, {})), key=str):
                for key in keys:
                    c = paired_by_eval(by_method[a][seed], by_method[b][seed], key)
                    ci = "—" if not np.isfinite(c["lo"]) else f"[{c['lo']:.2f}, {c['hi']:.2f}]"
                    p = "—" if not np.isfinite(c["p"]) else f"{c['p']:.3f}"
                    block = "—"
                    if np.isfinite(c["block_lo"]):
                        block = f"[{c['block_lo']:.2f}, {c['block_hi']:.2f}] ({c['block_len']})"
                    cells = [f"{c['test']:.2f}", f"{c['n']} ({c['ahead']})", f"{c['mean']:.2f}", ci, p, block]
                    rows.append([f"{a} vs {b}", env, str(seed), key, *cells])
                    csv_rows.append([a, b, env, seed, key, *(c[k] for k in PAIRED_CSV_KEYS)])
    if not rows:
        return None
    md = "\n\n".join(
        [
            "**Per seed, method against method after the malfunction (too few seeds for an interval over seeds).**",
            md_table(header, rows),
            "Final test: the difference of the two runs' greedy tests at the end (their episodes' standard "
            "deviations are in the runs' logs). Evals: the post-malfunction eval episodes both runs logged, paired "
            "by episode; mean, 95% percentile bootstrap CI over those evals (10000 resamples, seed 0) and the "
            "two-sided Wilcoxon signed-rank p, both of which treat the evals as independent. Successive evals of "
            "one run are autocorrelated, which makes that CI and p too narrow; the block-bootstrap CI keeps the "
            "autocorrelation (circular blocks of the number of successive evals in brackets, from the lag-1 "
            "autocorrelation of the differences by Carlstein's AR(1) rule; 10000 resamples, seed 0) and is the "
            "one to read. Either says whether one seed's two curves can be told apart, not how the methods "
            "compare in general.",
        ]
    )
    cols = "a b env_id seed metric final_test_diff n_evals a_ahead mean_diff ci_lo ci_hi wilcoxon_p block_len"
    cols = (cols + " block_ci_lo block_ci_hi").split()
    return md, cols, csv_rows


def aggregate_table(groups: dict, opts: dict) -> tuple[str, list[str], list[list]]:
    """IQM of each run's final level with a bootstrap CI (Agarwal et al., 2021), per method and env."""
    header = ["Method", "Env", "n", "IQM of the final level", "95% bootstrap CI", "Mean", "Median"]
    rows, csv_rows = [], []
    for (env, m), rs in groups.items():
        finals = np.array([p["final"] for p in per_run_metrics(rs, opts)], dtype=float)
        finals = finals[np.isfinite(finals)]
        if not finals.size:
            continue
        lo, hi = bootstrap_ci((finals,), iqm) if finals.size >= PER_SEED_BELOW else (math.nan, math.nan)
        ci = f"[{lo:.2f}, {hi:.2f}]"
        if not np.isfinite(lo):
            ci = "— (per seed: " + ", ".join(f"{v:.2f}" for v in finals) + ")"
        rows.append([m, env, finals.size, f"{iqm(finals):.2f}", ci, f"{finals.mean():.2f}", f"{np.median(finals):.2f}"])
        csv_rows.append([m, env, finals.size, iqm(finals), lo, hi, finals.mean(), float(np.median(finals))])
    md = "\n\n".join(
        [
            f"**Final level (mean of each run's last {opts['final_k']} evals): interquartile mean over runs.**",
            md_table(header, rows),
            "IQM: the mean of the middle 50% of the runs' values (robust to one outlying seed, less noisy than "
            "the median). CI: 95% percentile bootstrap over runs (10000 resamples, seed 0; each method and env "
            "is one stratum), shown from 5 runs on. The performance profile (fig_profiles.png) draws, for "
            "every threshold τ, the share of runs whose final level exceeds τ.",
        ]
    )
    return md, ["method", "env_id", "n", "iqm", "iqm_lo", "iqm_hi", "mean", "median"], csv_rows


def runs_rows(groups: dict, opts: dict) -> tuple[list[str], list[list]]:
    header = "run_name method env_id seed total_episodes malfunction_episode before_team_return after_team_return"
    header = header.split() + list(RECOVERY_KEYS)
    rows = []
    for rs in groups.values():
        for r, rec in zip(rs, per_run_metrics(rs, opts), strict=True):
            tests = [_num(r.summary[phase]["team_return"]) for phase in ("before", "after")]
            rows.append([r.name, r.method, r.env_id, r.seed, *r.budget, *tests, *(rec[k] for k in RECOVERY_KEYS)])
    return header, rows
