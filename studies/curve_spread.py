"""Does one run's learning curve stay within the spread of reference seeds? (e.g. a speed option against fp32)

    python studies/curve_spread.py results/ablations/bf16/runs/ant__mqf-bf16__1 \\
        --reference results/ant_protocol/runs/ant__mqf__1 results/ant_protocol/runs/ant__mqf__2 \\
        results/ant_protocol/runs/ant__mqf__3 --until 8000

Reads the greedy "eval" rows of eval.jsonl (unfinished runs too: no summary.json needed) at the episodes
every run has, up to --until, and prints per metric: how many of the candidate's evals lie inside the
references' [min, max] at the same episode (k/n, Wilson 95%), how many below and above, and its mean rank
among the runs at each eval (1 = lowest). If the candidate were one more reference seed (exchangeable with
them), it would lie inside the range of m references with probability (m - 1) / (m + 1) and its mean rank
would be (m + 2) / 2. p: a one-sided binomial test that it lies inside less often than that (the question
is whether it strays from the spread, not whether it keeps to its middle; evals are autocorrelated, so p
is optimistic). The "test" rows up to --until (the greedy tests at the malfunction and at the end) are
compared the same way.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))  # tools/: report's helpers, cli
import cli  # noqa: E402
import logs  # noqa: E402
from report import read_jsonl, wilson  # noqa: E402


@dataclass
class Args:
    candidate: tyro.conf.Positional[str]
    """the run folder whose curve is checked"""
    reference: list[str] = field(default_factory=list)
    """the reference run folders (at least two), e.g. the fp32 seeds"""
    until: int = 10**9
    """compare evals up to this episode (e.g. the malfunction episode)"""
    metrics: list[str] = field(default_factory=lambda: ["team_return", "origin_distance"])
    """eval-row fields compared"""


def curves(run_dir: Path, kind: str, until: int, metric: str) -> dict[int, float]:
    path = logs.eval_path(run_dir)  # eval.jsonl or its light form
    if path is None:
        raise ValueError(f"{run_dir} has no eval.jsonl")
    rows = read_jsonl(path, lambda msg: print(f"warning: {msg}", file=sys.stderr))
    rows = [r for r in rows if r.get("kind", "eval") == kind and r["episode"] <= until and r.get(metric) is not None]
    return {int(r["episode"]): float(r[metric]) for r in rows}


def spread(candidate: dict[int, float], references: list[dict[int, float]]) -> dict:
    """The candidate against the references at their common episodes: inside / below / above the range,
    mean rank (1 = lowest; ties share the mean rank), and the exchangeable expectations."""
    episodes = sorted(set(candidate).intersection(*references))
    if not episodes:
        raise ValueError("the candidate and the references have no eval episode in common")
    ref = np.array([[r[e] for e in episodes] for r in references])
    cand = np.array([candidate[e] for e in episodes])
    below, above = cand < ref.min(0), cand > ref.max(0)
    ranks = stats.rankdata(np.vstack([cand, ref]), axis=0)[0]
    n, m = len(episodes), len(references)
    inside = int(n - below.sum() - above.sum())
    p = float(stats.binomtest(inside, n, (m - 1) / (m + 1), alternative="less").pvalue)
    return {
        "n": n,
        "inside": inside,
        "below": int(below.sum()),
        "above": int(above.sum()),
        "expected_inside": (m - 1) / (m + 1),
        "p": p,
        "mean_rank": float(ranks.mean()),
        "expected_rank": (m + 2) / 2,
        "first": episodes[0],
        "last": episodes[-1],
    }


def main(args: Args) -> dict:
    if len(args.reference) < 2:
        raise ValueError("give at least two --reference runs (a range needs two)")
    out = {}
    for kind in ("eval", "test"):
        for metric in args.metrics:
            refs = [curves(Path(d), kind, args.until, metric) for d in args.reference]
            cand = curves(Path(args.candidate), kind, args.until, metric)
            if kind == "test" and not (cand and all(refs)):
                continue
            s = out[kind, metric] = spread(cand, refs)
            lo, hi = wilson(s["inside"], s["n"])
            print(
                f"{kind} {metric}, episodes {s['first']}-{s['last']}: inside the references' range "
                f"{s['inside']}/{s['n']} [{lo:.2f}, {hi:.2f}] (an exchangeable seed: {s['expected_inside']:.2f}, "
                f"one-sided binomial p = {s['p']:.2g}), below {s['below']}, above {s['above']}; mean rank "
                f"{s['mean_rank']:.2f} of {len(refs) + 1} (exchangeable: {s['expected_rank']:.2f})"
            )
    return out


if __name__ == "__main__":
    cli.run(main, Args)
