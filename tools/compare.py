"""Compare single runs side by side: one row per run, the options that differ between them, and what
they reached (an ablation table; tools/report.py instead pools seeds of one method).

    python tools/compare.py --runs-dir results/ablations/ant_mqf_tau
    python tools/compare.py --runs-dir results/ablations/bf16/runs results/ant_protocol/runs --include "ant__mqf*" \
        --out-dir results/ablations/bf16                     # several folders are pooled
    python tools/compare.py --runs-dir runs --partial        # also the runs still going (a probe to watch)
    python tools/compare.py --runs-dir runs --partial --until-episode 4000   # every run cut at one budget

Per run: the options whose values differ across the compared runs; the greedy test before the malfunction (team
return, origin distance for the Ant); the mean of the last --final-k eval rows; and, where the run folder holds its
TensorBoard scalars (events, or scalars.jsonl.xz: tools/logs.py), the peaks of the learning diagnostics: the loss, the
squared-error TD loss before and after the malfunction, |mean Q_tot| and the gradient norm (a diverging Q-function
shows here first). With --partial, runs without a summary.json (still going, or stopped) are listed too, with the
episode their eval log reaches; --until-episode cuts every run's log (eval rows and diagnostics) at one episode, so
runs of different lengths compare at a common budget. Writes compare.md and compare.csv into --out-dir (default: the
first --runs-dir).
"""

from __future__ import annotations

import csv
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import cli  # noqa: E402
import logs  # noqa: E402
from report import Run, load_runs, out_of_order, read_jsonl  # noqa: E402  (the same tolerant log reader as the report)

IGNORED = {"run_name", "exp_name", "resume", "save_model", "capture_video", "log_every", "checkpoint_every"}
IGNORED |= {"provenance", "keep_checkpoint", "branch_from", "malfunction_checkpoint", "print_every"}


@dataclass
class Args:
    runs_dir: list[str] = field(default_factory=lambda: ["runs"])
    """folders holding one sub-folder per run (config.json, eval.jsonl, summary.json); several are pooled"""
    out_dir: str | None = None
    """folder compare.md and compare.csv are written to (default: the first --runs-dir)"""
    include: tuple[str, ...] = ("*",)
    """use only runs whose folder name matches one of these glob patterns"""
    final_k: int = 3
    """the final level is the mean of the last FINAL_K eval rows"""
    partial: bool = False
    """also list runs without a summary.json (still going or stopped), with the last episode they logged"""
    until_episode: int | None = None
    """use only what each run logged up to this episode (its eval rows, and its diagnostics up to the last kept
    eval row's global step)"""


DIAGNOSTICS = (
    "peak_td_loss",
    "peak_td_mse_before",
    "peak_td_mse_after",
    "peak_abs_q_taken",
    "peak_grad_norm",
)


def diagnostics(run_dir: Path, split_step: int | None, until_step: float = math.inf) -> dict[str, float]:
    """Peaks of the run's TensorBoard diagnostics up to until_step, NaN where not logged: the loss; the
    squared-error TD loss (losses/td_loss_mse, else losses/td_loss of a squared-loss run) up to the
    malfunction's global step and after it; the largest |mean Q_tot of the taken actions|; the largest
    gradient norm."""
    peaks = dict.fromkeys(DIAGNOSTICS, math.nan)
    values = logs.scalars(run_dir)  # TensorBoard events or their light form (a resumed run's superseded dropped)
    if not values:
        return peaks
    series = {}
    for (tag, step), value in values.items():
        if tag.startswith("losses/") and step <= until_step:
            series.setdefault(tag, []).append((step, value))

    def peak(tag, keep=lambda step: True, f=lambda v: v):
        values = [f(v) for step, v in series.get(tag, []) if keep(step)]
        return max(values) if values else math.nan

    mse = "losses/td_loss_mse" if "losses/td_loss_mse" in series else "losses/td_loss"
    split = math.inf if split_step is None else split_step
    peaks["peak_td_loss"] = peak("losses/td_loss")
    peaks["peak_td_mse_before"] = peak(mse, lambda step: step <= split)
    peaks["peak_td_mse_after"] = peak(mse, lambda step: step > split)
    peaks["peak_abs_q_taken"] = peak("losses/q_taken_mean", f=abs)
    peaks["peak_grad_norm"] = peak("losses/grad_norm")
    return peaks


def partial_run(run_dir: Path, warn) -> Run | None:
    """A run without a summary.json: its config and eval rows, the before-malfunction test once eval.jsonl
    holds it (None if its config is unreadable or its eval log out of order, as load_runs skips them)."""
    try:
        config = json.loads((run_dir / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    rows = read_jsonl(path, warn) if (path := logs.eval_path(run_dir)) else []
    if out_of_order(rows):
        return None
    tests = [r for r in rows if r.get("kind") == "test" and r.get("phase") == "before"]
    return Run(run_dir.name, config, {"before": tests[0] if tests else {}}, rows)


def fmt(x) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    if not isinstance(x, float):  # ints (11000 episodes, not 1.1e+04), and options that are lists or text
        return str(x)
    return f"{x:.4g}"


def main(args: Args) -> None:
    if args.final_k < 1:
        raise ValueError(f"--final-k must be >= 1, got {args.final_k}")
    if args.until_episode is not None and args.until_episode < 1:
        raise ValueError(f"--until-episode must be >= 1, got {args.until_episode}")
    runs, skipped, folder = [], [], {}

    def warn(message: str) -> None:
        if not (args.partial and ": incomplete (" in message):
            print("warning:", message, file=sys.stderr)

    for d in args.runs_dir:
        found, missing = load_runs(Path(d), list(args.include), warn)
        if args.partial:
            found += [r for name in missing if (r := partial_run(Path(d) / name, warn)) is not None]
            missing = [name for name in missing if name not in {r.name for r in found}]
        runs, skipped, folder = runs + found, skipped + missing, folder | {id(r): Path(d) / r.name for r in found}
    if not runs:
        raise ValueError(f"no complete runs under {', '.join(args.runs_dir)} (incomplete: {', '.join(skipped)})")
    keys = sorted({k for r in runs for k in r.config} - IGNORED)
    differing = [k for k in keys if len({repr(r.config.get(k)) for r in runs}) > 1]
    header = ["run", *differing, "before_team_return", "before_origin_distance"]
    header += [f"final{args.final_k}_team_return", f"final{args.final_k}_origin_distance", *DIAGNOSTICS]
    header += ["last_eval_episode"] if args.partial else []
    rows = []
    for r in runs:
        until_step = math.inf
        if args.until_episode is not None:
            r.rows = [row for row in r.rows if row.get("episode", 0) <= args.until_episode]
            until_step = max((row.get("global_step", 0) for row in r.rows), default=0)
        before, last = r.summary["before"], r.evals[-args.final_k :]
        before = {} if before.get("episode", 0) > (args.until_episode or math.inf) else before
        final = [
            float(np.mean([e.get(k, math.nan) for e in last])) if last else math.nan
            for k in ("team_return", "origin_distance")
        ]
        rows.append(
            [
                r.name,
                *(r.config.get(k) for k in differing),
                before.get("team_return"),
                before.get("origin_distance"),
                *final,
                *diagnostics(folder[id(r)], before.get("global_step"), until_step).values(),
            ]
        )
        rows[-1] += [last[-1]["episode"] if last else 0] if args.partial else []
    out = Path(args.out_dir or args.runs_dir[0])
    out.mkdir(parents=True, exist_ok=True)
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(v if isinstance(v, str) else fmt(v) for v in row) + " |" for row in rows]
    (out / "compare.md").write_text("\n".join(md) + "\n")
    with open(out / "compare.csv", "w", newline="") as f:
        csv.writer(f).writerows([header, *rows])
    print("\n".join(md))
    print(f"wrote {out / 'compare.md'}, {out / 'compare.csv'}")


if __name__ == "__main__":
    cli.run(main, Args)
