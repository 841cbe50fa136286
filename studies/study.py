"""The Ant study's comparison (issue 36): MQF against CA-MQF branched from the same trained teams, per failure,
seed by seed and pooled, with paired tests across seeds.

    python studies/study.py --runs-dir runs --include "study__*" --out-dir results/ant_study
    python studies/study.py --runs-dir runs --graph-name "all|self,agent_1>agent_1:0,...=healthy-legs"

A run is grouped by its failure (config.json's malfunction agent, mode and strength, and its later
malfunctions: "lock agent_0 + agent_3@8001" is a second leg failing one episode later), its method (MQF, CA-MQF;
a CA-MQF graph other than drop_malfunctioning gets its --graph-name label, else the graph text) and its seed.
From its greedy "eval" rows (origin_distance):

- before: the mean distance of the last 5 evals before the failure (the branch's rows copied from its source);
- drop: before minus the mean of the first 5 evals after it;
- regain: episodes from the failure to the first eval at >= 90% of before; censored (never) if none;
- final: the mean of the last 5 evals;
- final test return: the team return per episode of its last greedy "test" row after the failure (NaN if none).

A run has collapsed if its final test return is below --collapse-return (-100 by default). This measure is
exploratory: its threshold was set after the first 18 runs were seen (their final tests' returns fell into two
clusters, -151 to -170 and -38 to +118). The counts per failure and method, and per method over the failures, get
Wilson 95% intervals.

Only finished runs (with a summary.json) count; --unfinished previews the rest, read to their latest eval and named
above the table. Pooled rows give the mean over seeds with a Student-t 95% CI and each seed's value (the CIs of one
run's evaluations would describe that seed only), and the median regain time over seeds (censored: a seed that
never regains counts as the latest). Paired: each CA variant minus MQF on the same seed and failure (a second graph
also minus CA-MQF's drop_malfunctioning), with a two-sided sign test (ties dropped; two censored times tie, one
censored is the later) and, for the final distance, a Wilcoxon signed-rank test; a variant run on more than one
failure also gets a row "pooled: N failures", whose pairs are every (failure, seed) pair in the order of the rows
above it (five seeds alone cannot give a two-sided p below 2/32 = 0.0625). Writes study.md, study.csv and
fig_study.png (each failure's eval distances after it: a thin line per run, a thick one the mean over the seeds, a
dashed one the runs' mean regain level).
"""

from __future__ import annotations

import csv
import fnmatch
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))  # tools/: report's helpers, cli
import cli  # noqa: E402
import logs  # noqa: E402  (eval.jsonl or its light form)
from report_stats import censored_quantiles, mean_ci, wilson  # noqa: E402

WINDOW, REGAIN = 5, 0.9  # evals averaged before / after the failure and at the end; the share to regain


@dataclass
class Args:
    runs_dir: str = "runs"
    """folder holding the run folders"""
    include: list[str] = field(default_factory=lambda: ["*"])
    """only run folders whose name matches one of these glob patterns"""
    graph_name: list[str] = field(default_factory=list)
    """short labels for CA-MQF graphs, GRAPH=LABEL (the text before the last '=')"""
    out_dir: str = "results/ant_study"
    """folder for study.md, study.csv and fig_study.png"""
    unfinished: bool = False
    """also read runs still in progress (no summary.json), for a preview: their "final" is their latest 5 evals"""
    collapse_return: float = -100.0
    """a run has collapsed if its final greedy test's team return per episode is below this (exploratory)"""


def run_metrics(rows: list[dict], failed_at: int) -> dict:
    """before, drop, regain (NaN: never), final from one run's eval rows (see the module docstring)."""
    evals = sorted((r for r in rows if r.get("kind") == "eval"), key=lambda r: r["episode"])
    before = [r["origin_distance"] for r in evals if r["episode"] <= failed_at][-WINDOW:]
    after = [r for r in evals if r["episode"] > failed_at]
    if not before or not after:
        raise ValueError("needs eval rows before and after the failure")
    level = float(np.mean(before))
    regained = [r["episode"] - failed_at for r in after if r["origin_distance"] >= REGAIN * level]
    tests = [r for r in rows if r.get("kind") == "test" and r["episode"] > failed_at and "team_return" in r]
    return {
        "before": level,
        "drop": level - float(np.mean([r["origin_distance"] for r in after[:WINDOW]])),
        "regain": float(regained[0]) if regained else math.nan,
        "final": float(np.mean([r["origin_distance"] for r in after[-WINDOW:]])),
        "last_episode": after[-1]["episode"],
        "final_test_return": float(max(tests, key=lambda r: r["episode"])["team_return"]) if tests else math.nan,
    }


def load(args: Args) -> list[dict]:
    labels = dict(entry.rsplit("=", 1) for entry in args.graph_name if "=" in entry)  # graph -> label
    out = []
    for folder in sorted(Path(args.runs_dir).iterdir()):
        if not folder.is_dir() or not any(fnmatch.fnmatch(folder.name, p) for p in args.include):
            continue
        if not (folder / "config.json").is_file() or logs.eval_path(folder) is None:
            continue
        finished = (folder / "summary.json").is_file()
        if not finished and not args.unfinished:
            print(f"skipped {folder.name}: unfinished (no summary.json; --unfinished reads it)", file=sys.stderr)
            continue
        config = json.loads((folder / "config.json").read_text())
        if config.get("env_id", "").startswith("gridworld") or "malfunction_mode" not in config:
            continue
        method, graph = config.get("method"), config.get("relational_graph")
        if method == "CA-MQF" and graph != "drop_malfunctioning":
            method = f"CA-MQF [{labels.get(graph, graph)}]"
        strength = config.get("malfunction_strength")
        failure = config["malfunction_mode"] + ("" if strength is None else f" {strength:g}")
        rows = [json.loads(line) for line in logs.eval_rows(folder) if line.strip()]
        try:
            metrics = run_metrics(rows, config["malfunction_episode"])
        except ValueError as e:  # a run still before its failure, say
            print(f"skipped {folder.name}: {e}", file=sys.stderr)
            continue
        legs = " + ".join([config["malfunction_agent"], *config.get("later_malfunctions", [])])
        labelled = {"run": folder.name, "failure": f"{failure} {legs}", "method": method, "finished": finished}
        curve = [
            (r["episode"] - config["malfunction_episode"], r["origin_distance"])
            for r in rows
            if r.get("kind") == "eval"
        ]
        out.append(labelled | {"seed": config["seed"]} | metrics | {"_curve": curve})  # "_": not a column
    return out


def sign_test(diffs) -> float:
    """Two-sided sign test over the non-zero differences (NaN if there are none)."""
    signs = [d for d in diffs if d != 0 and not math.isnan(d)]
    if not signs:
        return math.nan
    return float(stats.binomtest(sum(d > 0 for d in signs), len(signs), 0.5).pvalue)


def censored_diff(a: float, b: float) -> float:
    """a - b for regain times where NaN means never: never vs never ties (0), never is later than any time."""
    a, b = (math.inf if math.isnan(x) else x for x in (a, b))
    return 0.0 if a == b else a - b


def collapses(runs: list[dict], threshold: float) -> list[dict]:
    """Collapsed runs per (failure, method), then per method over its failures: seeds, tested, Wilson 95% CI."""
    tested = [r for r in runs if not math.isnan(r["final_test_return"])]
    groups = {}
    for r in sorted(tested, key=lambda r: (r["failure"], r["method"])):
        groups.setdefault((r["failure"], r["method"]), []).append(r)
    for method in sorted({r["method"] for r in tested}):
        group = [r for r in tested if r["method"] == method]
        failures = {r["failure"] for r in group}
        if len(failures) > 1:
            groups[(f"pooled: {len(failures)} failures", method)] = group
    out = []
    for (failure, method), group in groups.items():
        collapsed = sorted(r["seed"] for r in group if r["final_test_return"] < threshold)
        low, high = wilson(len(collapsed), len(group))
        out.append({"failure": failure, "method": method, "collapsed": collapsed, "tested": len(group)})
        out[-1] |= {"low": low, "high": high}
    return out


def pooled(runs: list[dict]) -> tuple[list[dict], list[dict]]:
    groups, pairs = {}, []
    for r in runs:
        groups.setdefault((r["failure"], r["method"]), []).append(r)
    summary = []
    for (failure, method), group in sorted(groups.items()):
        group = sorted(group, key=lambda r: r["seed"])
        row = {"failure": failure, "method": method, "seeds": [r["seed"] for r in group]}
        for key in ("before", "drop", "final"):
            mean, half, _ = mean_ci([r[key] for r in group])
            row |= {key: float(mean), f"{key}_half": float(half), f"{key}_per_seed": [r[key] for r in group]}
        times = [math.inf if math.isnan(r["regain"]) else r["regain"] for r in group]
        row |= {"regain_median": censored_quantiles(times, (0.5,))[0], "regain_per_seed": times}
        row["never"] = sum(math.isinf(t) for t in times)
        summary.append(row)
    pooled_by = {}  # (method, against) -> [(failure, seed, run, baseline run)] over every failure they share
    for (failure, method), group in sorted(groups.items()):
        for against in baselines(method):
            baseline = {r["seed"]: r for r in groups.get((failure, against), [])}
            if not baseline:
                continue
            matched = [(failure, r["seed"], r, baseline[r["seed"]]) for r in group if r["seed"] in baseline]
            matched.sort(key=lambda m: m[1])
            pairs.append(paired(failure, method, against, matched))
            pooled_by.setdefault((method, against), []).extend(matched)
    for (method, against), matched in sorted(pooled_by.items()):
        failures = sorted({m[0] for m in matched})
        if len(failures) > 1:  # each (failure, seed) one pair: 5 seeds alone cannot go below p = 0.0625
            pairs.append(paired(f"pooled: {len(failures)} failures", method, against, matched))
    return summary, pairs


def baselines(method: str) -> list[str]:
    """What a method is paired against: every CA variant against MQF, a second graph also against CA-MQF's."""
    if method == "MQF":
        return []
    return ["MQF", "CA-MQF"] if method.startswith("CA-MQF [") else ["MQF"]


def paired(failure: str, method: str, against: str, matched: list[tuple]) -> dict:
    """method minus against over matched (failure, seed, run, baseline run): final distance and regain time."""
    final = [run["final"] - base["final"] for _, _, run, base in matched]
    regain = [censored_diff(run["regain"], base["regain"]) for _, _, run, base in matched]
    wilcoxon = float(stats.wilcoxon(final).pvalue) if len(final) >= 2 and np.any(final) else math.nan
    pair = {"failure": failure, "method": method, "against": against, "seeds": [seed for _, seed, _, _ in matched]}
    pair |= {"final_diff": final, "final_sign_p": sign_test(final), "final_wilcoxon_p": wilcoxon}
    return pair | {"regain_diff": regain, "regain_sign_p": sign_test(regain)}


def fmt(value: float, half: float = math.nan) -> str:
    if math.isinf(value):
        return "never"
    return f"{value:.2f}" if math.isnan(half) else f"{value:.2f} ± {half:.2f}"


def episodes(t: float) -> str:
    return "never" if math.isinf(t) else f"{t:.0f}"


def write(
    runs: list[dict], summary: list[dict], pairs: list[dict], out: Path, collapsed=(), threshold: float = -100.0
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "study.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[k for k in runs[0] if not k.startswith("_")], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(runs)
    lines = ["# The Ant study: MQF and CA-MQF after the same failures of the same trained teams", ""]
    lines += [
        f"Distances in m (greedy evals' origin_distance); before / drop / final over {WINDOW} evals; regain:",
        f"episodes to the first eval at {REGAIN:.0%} of before (never: censored). Mean over seeds ± Student-t",
        "95% CI [each seed]; regain: median over seeds [each seed].",
        "",
    ]
    partial = [r["run"] for r in runs if not r["finished"]]
    if partial:
        lines += [f"**A preview**: still in progress, read to their latest eval: {', '.join(partial)}."]
        lines += [""]
    lines += ["| failure | method | seeds | before | drop | final | regain |", "|---|---|---|---|---|---|---|"]
    for r in summary:
        cells = [r["failure"], r["method"], ", ".join(map(str, r["seeds"]))]
        for key in ("before", "drop", "final"):
            seeds = ", ".join(f"{v:.2f}" for v in r[f"{key}_per_seed"])
            cells.append(f"{fmt(r[key], r[f'{key}_half'])} [{seeds}]")
        times = [episodes(t) for t in [r["regain_median"], *r["regain_per_seed"]]]
        cells.append(f"{times[0]} [{', '.join(times[1:])}]")
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Paired by seed, method − against (two-sided sign test; Wilcoxon signed-rank for the final distance):",
        "",
    ]
    lines += [
        "| failure | method | against | seeds | final distance difference | sign p | Wilcoxon p "
        "| regain difference | sign p |"
    ]
    lines += ["|---|---|---|---|---|---|---|---|---|"]
    for p in pairs:
        final = ", ".join(f"{d:+.2f}" for d in p["final_diff"])
        never = {-math.inf: f"{p['against']} never", math.inf: "it never"}
        regain = ", ".join(never.get(d, f"{d:+.0f}") for d in p["regain_diff"])
        cells = [p["failure"], p["method"], p["against"], ", ".join(map(str, p["seeds"])), final]
        cells += [fmt(p["final_sign_p"]), fmt(p["final_wilcoxon_p"]), regain, fmt(p["regain_sign_p"])]
        lines.append("| " + " | ".join(cells) + " |")
    if collapsed:
        lines += [
            "",
            f"Collapsed runs (exploratory): the final greedy test's team return below {threshold:g} per episode;",
        ]
        lines += ["Wilson 95% CI of the share.", "", "| failure | method | collapsed | seeds | share (95% CI) |"]
        lines += ["|---|---|---|---|---|"]
        for c in collapsed:
            seeds = "the rows above" if c["failure"].startswith("pooled") else ", ".join(map(str, c["collapsed"]))
            seeds = seeds or "none"
            share = f"{len(c['collapsed']) / c['tested']:.2f} ({c['low']:.2f}–{c['high']:.2f})"
            lines.append(
                f"| {c['failure']} | {c['method']} | {len(c['collapsed'])} of {c['tested']} | {seeds} | {share} |"
            )
    (out / "study.md").write_text("\n".join(lines) + "\n")


def figure(runs: list[dict], out: Path) -> None:
    """A panel per failure: eval distance against episodes since the failure, from 1000 before it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    failures = sorted({r["failure"] for r in runs})
    methods = sorted({r["method"] for r in runs}, key=lambda m: (m != "MQF", m))
    colours = dict(zip(methods, ["#666666", "#1f77b4", "#d62728", "#2ca02c", "#9467bd"], strict=False))
    fig, axes = plt.subplots(1, len(failures), figsize=(6 * len(failures), 4), sharey=True, squeeze=False)
    for ax, failure in zip(axes[0], failures, strict=True):
        for method in methods:
            group = [r for r in runs if r["failure"] == failure and r["method"] == method]
            if not group:
                continue
            curves = [dict((e, d) for e, d in r["_curve"] if e >= -1000) for r in group]
            for c in curves:
                ax.plot(list(c), list(c.values()), color=colours.get(method, "k"), lw=0.6, alpha=0.5)
            common = sorted(set.intersection(*(set(c) for c in curves)))
            mean = [float(np.mean([c[e] for c in curves])) for e in common]
            ax.plot(common, mean, color=colours.get(method, "k"), lw=2, label=f"{method} ({len(group)} seeds)")
        ax.axvline(0, color="k", lw=0.8, ls=":")
        level = REGAIN * float(np.mean([r["before"] for r in runs if r["failure"] == failure]))
        ax.axhline(level, color="k", lw=0.8, ls="--", label=f"{REGAIN:.0%} of before (mean over the runs)")
        ax.set_title(failure, fontsize=9)
        ax.set_xlabel("episodes since the failure")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("greedy eval distance from the origin (m)")
    fig.tight_layout()
    fig.savefig(out / "fig_study.png", dpi=120)


def main(args: Args) -> None:
    if not math.isfinite(args.collapse_return):
        raise ValueError(f"--collapse-return must be a finite number, got {args.collapse_return}")
    unlabelled = [entry for entry in args.graph_name if "=" not in entry]
    if unlabelled:
        raise ValueError(f"--graph-name takes GRAPH=LABEL, got {unlabelled[0]!r}")
    runs = load(args)
    if not runs:
        raise ValueError(f"no Ant run with eval rows in {args.runs_dir} matches {args.include}")
    summary, pairs = pooled(runs)
    collapsed = collapses(runs, args.collapse_return)
    write(runs, summary, pairs, Path(args.out_dir), collapsed, args.collapse_return)
    figure(runs, Path(args.out_dir))
    print(f"wrote {args.out_dir}/study.md, study.csv and fig_study.png ({len(runs)} runs)")


if __name__ == "__main__":
    cli.run(main, Args, (ValueError, OSError, KeyError))
