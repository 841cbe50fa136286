"""Choose the return detector's threshold offline, from the per-episode training team returns of runs.

    python studies/return_calibration.py results/detection_return/calibration/*.txt --failure-episode 5000 \\
        --out results/detection_return/calibration.md

Each file holds one run's training team returns, one per line in episode order, from a run in which the
team was never told of the failure and never raised an alarm (`--detection return --return-threshold 1e9`;
docs/detection.md says how the returns were written). Until its first alarm a run with threshold h trains
exactly as that run did, so replaying detection.ReturnDetector over its returns gives, for every h at once,
where the run with h would raise its first alarm: before the failure (a false alarm) or that many episodes
after it. The rule printed with the table: the smallest candidate at least --margin times the largest
statistic any healthy phase reached.

A run folder may stand in for a file: its TensorBoard `charts/episodic_return`, one value per training
episode (a resumed run's repeated episodes count once). That is the never-told series wherever the oracle
changes nothing in training, as for MQF and IQF on the Ant (no graph switch, no exploration reset):

    python studies/return_calibration.py results/ant_protocol_max/runs/ant__mqf__{1,2} --failure-episode 8000

--statistic drought replays another statistic instead, one the scripts do not have yet: a Bernoulli CUSUM of
"the best episodes have stopped coming", each episode an event "its return is above the 90th percentile of
the --window episodes before it" (rate 0.1 while nothing changes) against a rate of 0.01,
    S <- max(0, S + log(0.01 / 0.1)) after such an episode,  S <- max(0, S + log(0.99 / 0.9)) after any other,
so S grows by 0.095 an episode while no episode reaches the recent top decile. It is 0 for the first
--window episodes.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tools")]  # the repository's modules, and tools/cli.py
import cli  # noqa: E402

import detection  # noqa: E402


def statistic(returns: list[float]) -> list[float]:
    """The ReturnDetector's CUSUM after each episode (its threshold plays no part in the statistic)."""
    detector, out = detection.ReturnDetector(math.inf), []
    for value in returns:
        detector.update(value)
        out.append(detector.stat)
    return out


def drought_statistic(returns: list[float], window: int = 1000, p0: float = 0.1, p1: float = 0.01) -> list[float]:
    """The top-decile drought CUSUM after each episode (see the module docstring)."""
    top, other = math.log(p1 / p0), math.log((1 - p1) / (1 - p0))
    out, stat = [0.0] * min(window, len(returns)), 0.0
    for t in range(window, len(returns)):
        high = returns[t] > np.percentile(returns[t - window : t], 100 * (1 - p0))
        stat = max(0.0, stat + (top if high else other))
        out.append(stat)
    return out


def first_crossing(stat: list[float], threshold: float, start: int) -> float:
    """Episodes after ``start`` until the statistic first exceeds the threshold (1: the first episode after;
    inf: never)."""
    return next((i - start + 1 for i in range(start, len(stat)) if stat[i] > threshold), math.inf)


def tensorboard_returns(run_dir: str) -> list[float]:
    """A run folder's charts/episodic_return in step order, each step once (a resumed run logs the episodes
    after its checkpoint again; the superseded ones are dropped), from its events or their light form."""
    import logs  # tools/logs.py

    values = {step: v for (tag, step), v in logs.scalars(Path(run_dir)).items() if tag == "charts/episodic_return"}
    if not values:
        raise ValueError(f"{run_dir}: no charts/episodic_return in its TensorBoard logs")
    return [values[step] for step in sorted(values)]


def calibrate(runs: dict[str, list[float]], failure: int, candidates: list[float], margin: float, replay=statistic):
    """Per run: the healthy peak and the delays; then the threshold the rule chooses (None: no candidate fits).
    `replay`: the statistic replayed (statistic, the ReturnDetector's; or drought_statistic)."""
    rows = []
    for name, returns in runs.items():
        stat = replay(returns)
        peak = max(stat[:failure])
        false = [first_crossing(stat, h, 0) for h in candidates]  # an alarm before the failure is a false one
        rows.append(
            [name, failure, round(peak, 2), stat.index(peak) + 1]
            + [
                f"false alarm at {f}" if f <= failure else first_crossing(stat, h, failure)
                for f, h in zip(false, candidates, strict=True)
            ]
        )
    worst = max(r[2] for r in rows)
    chosen = next((h for h in sorted(candidates) if h >= margin * worst), None)
    return rows, worst, chosen


def main(argv=None) -> int:
    """The command line (argv: sys.argv's); bad input raises ValueError or OSError."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "files", nargs="+", help="one run's training team returns per file (one per line) or run folder"
    )
    parser.add_argument("--failure-episode", type=int, default=5000, help="episodes before the failure")
    parser.add_argument("--candidates", type=float, nargs="+", default=[10, 15, 20, 30, 50])
    parser.add_argument("--margin", type=float, default=2.0, help="the chosen threshold is >= margin x peak")
    parser.add_argument(
        "--statistic",
        choices=("drop", "drought"),
        default="drop",
        help="drop: detection.ReturnDetector's (the scripts'); drought: the top-decile CUSUM above",
    )
    parser.add_argument("--window", type=int, default=1000, help="drought: the episodes its percentile looks back on")
    parser.add_argument("--out", help="also write the table (markdown) here")
    args = parser.parse_args(argv)
    runs = {
        f.rstrip("/") if os.path.isdir(f) else os.path.basename(f).removesuffix(".txt"): tensorboard_returns(f)
        if os.path.isdir(f)
        else [float(x) for x in open(f).read().split()]
        for f in args.files
    }
    short = [n for n, r in runs.items() if len(r) <= args.failure_episode]
    if short or args.failure_episode < 1:
        raise ValueError(f"runs without episodes after the failure episode {args.failure_episode}: {short}")
    if args.window < 10:
        raise ValueError("--window must be >= 10")
    replay = statistic if args.statistic == "drop" else lambda r: drought_statistic(r, args.window)
    rows, worst, chosen = calibrate(runs, args.failure_episode, args.candidates, args.margin, replay)
    head = ["run", "healthy episodes", "peak statistic", "at episode"]
    head += [f"h={h:g}: episodes after the failure to the alarm" for h in args.candidates]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join("never" if v == math.inf else str(v) for v in r) + " |" for r in rows]
    lines += [
        "",
        f"Largest healthy statistic {worst:.2f}; the smallest candidate >= {args.margin:g} x that: "
        + ("none" if chosen is None else f"h = {chosen:g}")
        + ".",
    ]
    print("\n".join(lines))
    if args.out:
        with open(args.out, "w") as f:
            f.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    cli.run(main)
