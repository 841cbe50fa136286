"""Turn the training logs of a runs folder into the paper's tables, recovery metrics and figures, offline.

    python tools/report.py --out-dir my_results     # your runs (runs/, where the scripts and tools/runner.py write)
    python tools/report.py --include "gridworld__*" --out-dir my_results/grid
    python tools/report.py --runs-dir results/table1/runs --out-dir results/table1    # Table I, from its logs
    python tools/report.py --runs-dir results/ant_first/runs --out-dir results/ant_first   # the first Ant runs

Reads every <runs-dir>/<run_name>/ (config.json, eval.jsonl or its light form eval.jsonl.xz, summary.json; the
logging contract) and writes
  table1.md/.csv    grid-world: each agent's greedy reward and the sum, before/after the malfunction
  table2.md/.csv    Ant: episode return, the paper's 4x "team reward" and origin distance, before/after
  recovery.md/.csv  drop at the malfunction, episodes to recover, post-malfunction area under the curve
  paired.md/.csv    where a method has fewer than 5 seeds: per seed, method against method, paired by eval
  runs.csv          the per-run numbers behind every mean (for auditing)
  fig_gridworld_curves.png, fig_ant_curves.png, fig_ant_trajectories.png
with the paper's numbers side by side. Every "±" is a 95% Student-t confidence interval over seeds:
t_{0.975, n-1} * s / sqrt(n) (s: sample standard deviation, n: number of seeds).

Definitions (per run, on the greedy "eval" rows' team_return; then mean ± CI over seeds):
  drop        = last eval before the malfunction - first eval after it (positive: return lost).
  final level = mean of the last --final-k eval rows (all after the malfunction).
  recovery    = episodes from the malfunction episode to the first eval row, at or after the
                post-malfunction minimum "low", that reaches low + f * (final - low), f = 0.9.
                Measuring the way back from the low point (not "90% of final") keeps the metric
                meaningful when returns are negative. It is relative: a method that settles on a
                poor level "recovers" quickly to it, so read it next to the final level. NaN (not
                recovered; the table counts such runs) if no eval from the minimum on reaches it.
  AUC/episode = trapezoidal area under the post-malfunction eval curve divided by the episodes it
                spans: the time-averaged post-malfunction return.
Runs without summary.json (unfinished or killed) are skipped with a warning. A truncated last line of
eval.jsonl (a run killed mid-write), or a line that is JSON but not an object, is ignored with a warning;
the rest of the log is used. A run whose config.json or summary.json is unreadable or not a JSON object,
or whose eval.jsonl has a row without a numeric episode or rows out of order, is skipped with a warning
naming the file. Runs of one method with different budgets (total_episodes, malfunction_episode) are
refused (exit 2, naming the runs); select one budget with --include. No run logs, no complete run, or a
bad option: a one-line "error: ..." and exit status 2.

The work is split by what it makes: report_stats.py (t CIs, Wilson, bootstraps, censored quantiles, IQM,
the recovery metrics), report_logs.py (Run, reading and grouping the logs), report_tables.py (the tables,
Markdown and CSV) and report_figures.py (the PNGs). This module is the command line, and re-exports their
names: `from report import X` (tools/ on sys.path, as studies/ have it) and, from the checkout's root,
`from tools.report import X` both work.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

# tools/ on sys.path, so that its modules import alike when this is run as a script and imported as tools.report.
# Everything below is re-exported (F401): compare.py, studies/sensitivity.py, studies/curve_spread.py,
# studies/detection_report.py and the tests import these names from report / tools.report.
sys.path.insert(0, str(Path(__file__).resolve().parent))
import cli  # noqa: E402
from report_figures import (  # noqa: E402, F401
    AGENT_COLORS,
    METHOD_COLORS,
    aligned,
    ant_curves,
    ant_trajectories,
    band,
    figures,
    grid_curves,
    profiles,
    trajectory,
)
from report_logs import (  # noqa: E402, F401
    METHOD_ORDER,
    Run,
    bad_episode,
    group_runs,
    json_type,
    load_runs,
    out_of_order,
    read_jsonl,
)
from report_stats import (  # noqa: E402, F401
    block_bootstrap_ci,
    block_length,
    bootstrap_ci,
    censored_quantiles,
    compare_two,
    iqm,
    mean_ci,
    recovery_metrics,
    t_cdf,
    t_quantile,
    wilson,
)
from report_tables import (  # noqa: E402, F401
    ANT_METHODS,
    CI_NOTE,
    GRID_AGENTS,
    GRID_METHODS,
    PAIRED_CSV_KEYS,
    PAIRS,
    PAPER_ANT_AGENTS,
    PAPER_TABLE1,
    PAPER_TABLE1_TEXT,
    PAPER_TABLE2,
    PAPER_TABLE2_TEXT,
    PER_SEED_BELOW,
    RECOVERY_KEYS,
    aggregate_table,
    cell,
    comparison_table,
    episodes_text,
    fmt,
    fmt_paper,
    gridworld_only,
    md_table,
    paired_by_eval,
    paired_table,
    parse_paper,
    per_run_metrics,
    protocol_text,
    rate,
    recovery_table,
    rescue_table,
    runs_rows,
    seeds_text,
    table1,
    table2,
    target_of,
    write_csv,
)

DEFAULT_OUT_DIR = "results/table1"  # Table I's committed tables: the protocol's runs/ reported where the paper's are


@dataclass
class Args:
    runs_dir: str = "runs"
    """folder holding one sub-folder per run (config.json, eval.jsonl, summary.json): runs/ is where the scripts
    and tools/runner.py write them; Table I's committed runs are in results/table1/runs"""
    out_dir: str | None = None
    """folder the tables (Markdown and CSV) and figures (PNG) are written to (default: results/table1/, which
    holds Table I's committed tables: refused there unless given explicitly or with --force)"""
    force: bool = False
    """if toggled, overwrite the tables in the default --out-dir results/table1/"""
    include: list[str] = field(default_factory=lambda: ["*"])
    """use only runs whose folder name matches one of these glob patterns, e.g. "gridworld__*" """
    final_k: int = 10
    """the final level of a learning curve is the mean of its last FINAL_K eval rows"""
    recovery_fraction: float = 0.9
    """recovered = the greedy team return first reaches this fraction of the post-malfunction optimum"""
    gridworld_optimum_after: float = 22.0
    """the grid-world's best team return after the malfunction (22: the rescue, with push reward 1)"""
    drop_window: int = 500
    """drop = mean eval over this many episodes before the malfunction - lowest eval this many after"""
    figures: bool = True
    """draw the PNG figures (--no-figures: tables only)"""
    dpi: int = 100
    """resolution of the PNG figures"""


def report(args: Args) -> list[Path]:
    """Write every table and figure; returns the paths written. Raises ValueError on bad input."""
    if args.final_k < 1:
        raise ValueError(f"--final-k must be >= 1, got {args.final_k}")
    if not 0.0 < args.recovery_fraction <= 1.0:
        raise ValueError(f"--recovery-fraction must be in (0, 1], got {args.recovery_fraction}")

    def warn(msg):
        print(f"warning: {msg}", file=sys.stderr)

    runs, incomplete = load_runs(Path(args.runs_dir), args.include, warn)
    if not runs:
        raise ValueError(
            f"no complete runs (summary.json) under {args.runs_dir}/; {len(incomplete)} incomplete skipped"
        )
    groups = group_runs(runs)
    out = Path(args.out_dir or DEFAULT_OUT_DIR)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out-dir {out} is a file, not a folder")
    held = [f for f in ("table1.md", "table2.md", "recovery.md", "runs.csv") if (out / f).exists()]
    if args.out_dir is None and held and not args.force:
        hint = f"pass --out-dir {out} to overwrite them, another --out-dir, or --force"
        raise ValueError(f"{out}/ already holds tables ({', '.join(held)}); {hint}")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    tables = {}  # a table only for the environments that have runs, so no empty table is written
    if any(env == "gridworld" for env, _ in groups):
        tables["table1"] = table1(groups)
    if any(env != "gridworld" for env, _ in groups):
        tables["table2"] = table2(groups)
    opts = {"final_k": args.final_k, "fraction": args.recovery_fraction, "optimum": args.gridworld_optimum_after}
    opts["drop_window"] = args.drop_window
    tables["recovery"] = recovery_table(groups, opts)
    if any(env == "gridworld" for env, _ in groups):
        tables["rescue"] = rescue_table(groups, opts)
    tables["comparison"] = comparison_table(groups, opts)
    if (paired := paired_table(groups)) is not None:
        tables["paired"] = paired
    tables["aggregate"] = aggregate_table(groups, opts)
    for name, (md, header, rows) in tables.items():
        if incomplete:
            md += f"\n\nSkipped (incomplete, no summary.json): {', '.join(incomplete)}."
        (out / f"{name}.md").write_text(md + "\n")
        write_csv(out / f"{name}.csv", header, rows)
        written += [out / f"{name}.md", out / f"{name}.csv"]
        print(md + "\n")
    write_csv(out / "runs.csv", *runs_rows(groups, opts))
    written.append(out / "runs.csv")
    if args.figures:
        written += figures(groups, out, args.dpi, opts)
    print("wrote " + ", ".join(str(p) for p in written))
    return written


if __name__ == "__main__":
    cli.run(report, Args)
