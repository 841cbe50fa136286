"""Compare single runs side by side: one row per run, the options that differ between them, and what
they reached (an ablation table; tools/report.py instead pools seeds of one method).

    python tools/compare.py --runs-dir results/ablations/ant_mqf_tau

Per run: the options whose values differ across the compared runs; the greedy test before the
malfunction (team return, origin distance for the Ant); the mean of the last --final-k eval rows; and,
where the run folder holds its TensorBoard events, the largest logged losses/td_loss (a diverging
Q-function shows here first). Writes compare.md and compare.csv into --out-dir (default: --runs-dir).
"""

from __future__ import annotations

import csv
import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import load_runs  # noqa: E402  (the same tolerant log reader as the report)

IGNORED = {"run_name", "exp_name", "resume", "save_model", "capture_video", "log_every", "checkpoint_every"}


@dataclass
class Args:
    runs_dir: str = "runs"
    """folder holding one sub-folder per run (config.json, eval.jsonl, summary.json)"""
    out_dir: str | None = None
    """folder compare.md and compare.csv are written to (default: --runs-dir)"""
    include: tuple[str, ...] = ("*",)
    """use only runs whose folder name matches one of these glob patterns"""
    final_k: int = 3
    """the final level is the mean of the last FINAL_K eval rows"""


def peak_td_loss(run_dir: Path) -> float:
    """The largest losses/td_loss in the run's TensorBoard events, NaN if none were logged."""
    if not any(run_dir.glob("events.out.tfevents.*")):
        return math.nan
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    # A resumed run's events restart at its checkpoint; the accumulator drops the superseded ones (and
    # would log a warning per run saying so).
    logging.getLogger("tensorboard").setLevel(logging.ERROR)
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    if "losses/td_loss" not in events.Tags()["scalars"]:
        return math.nan
    return max(e.value for e in events.Scalars("losses/td_loss"))


def fmt(x) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return str(x) if isinstance(x, int) else f"{x:.4g}"  # 11000 episodes, not 1.1e+04


def main(args: Args) -> None:
    if args.final_k < 1:
        raise ValueError(f"--final-k must be >= 1, got {args.final_k}")
    runs, skipped = load_runs(
        Path(args.runs_dir), list(args.include), lambda m: print("warning:", m, file=sys.stderr)
    )
    if not runs:
        raise ValueError(f"no complete runs under {args.runs_dir}/ (incomplete: {', '.join(skipped)})")
    keys = sorted({k for r in runs for k in r.config} - IGNORED)
    differing = [k for k in keys if len({repr(r.config.get(k)) for r in runs}) > 1]
    header = ["run", *differing, "before_team_return", "before_origin_distance"]
    header += [f"final{args.final_k}_team_return", f"final{args.final_k}_origin_distance", "peak_td_loss"]
    rows = []
    for r in runs:
        before, last = r.summary["before"], r.evals[-args.final_k :]
        final = [float(np.mean([e.get(k, math.nan) for e in last])) if last else math.nan
                 for k in ("team_return", "origin_distance")]  # fmt: skip
        rows.append([r.name, *(r.config.get(k) for k in differing), before.get("team_return"),
                     before.get("origin_distance"), *final, peak_td_loss(Path(args.runs_dir) / r.name)])  # fmt: skip
    out = Path(args.out_dir or args.runs_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(v if isinstance(v, str) else fmt(v) for v in row) + " |" for row in rows]
    (out / "compare.md").write_text("\n".join(md) + "\n")
    with open(out / "compare.csv", "w", newline="") as f:
        csv.writer(f).writerows([header, *rows])
    print("\n".join(md))
    print(f"wrote {out / 'compare.md'}, {out / 'compare.csv'}")


if __name__ == "__main__":
    try:
        main(tyro.cli(Args))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
