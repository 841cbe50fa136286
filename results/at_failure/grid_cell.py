"""The grid-world cell of results/at_failure/: Table I's VDN and CA-VDN with --at-failure empty-memory, paired by
seed with Table I's runs (results/table1_batched/runs/, the same options but for --at-failure keep).

    python results/at_failure/grid_cell.py [OUT]  # writes results/at_failure/grid_cell.md (or OUT) from the logs

Per seed: the lowest greedy team return in the 500 episodes after the failure (the report's drop window), the
lowest after the failure at all, the episodes from the failure to the first greedy episode in which green reaches
a resource, and the final level (the mean of the last 10 greedy evals); per method, the empty-memory minus
kept-memory differences over the 10 seeds with a two-sided Wilcoxon signed-rank p (ties dropped, exact where
scipy can). Exploratory: these statistics were chosen after the runs' logs were first read.
"""

import json
import os
import sys
from pathlib import Path

import numpy as np
from scipy.stats import wilcoxon

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(ROOT, "tools"))
from logs import eval_rows  # noqa: E402  (eval.jsonl or its light form, eval.jsonl.xz)

FAILURE, SEEDS = 5000, range(1, 11)
LOGS = {
    "kept": "results/table1_batched/runs/gridworld__{m}__{s}",
    "empty": "results/at_failure/runs/empty-memory__{m}__{s}",
}


def measures(folder: str) -> dict:
    evals = [row for row in map(json.loads, eval_rows(Path(ROOT, folder))) if row["kind"] == "eval"]
    after = [row for row in evals if row["episode"] > FAILURE]
    rescued = [row["episode"] - FAILURE for row in after if row["consumed"]["green"]]
    return {
        "lowest 500": min(row["team_return"] for row in after if row["episode"] <= FAILURE + 500),
        "lowest": min(row["team_return"] for row in after),
        "first rescue": rescued[0] if rescued else None,
        "final": float(np.mean([row["team_return"] for row in after[-10:]])),
    }


def main() -> None:
    lines = ["# The grid-world with an empty memory at the failure, against Table I's kept memory", ""]
    lines += ["Made by `python results/at_failure/grid_cell.py` from the committed logs; 10 seeds, 20000 episodes,"]
    lines += ["green fails at episode 5000; greedy evals every 50 episodes (one deterministic episode each).", ""]
    for method, name in (("vdn", "VDN"), ("ca-vdn", "CA-VDN")):
        table = {kind: [measures(path.format(m=method, s=s)) for s in SEEDS] for kind, path in LOGS.items()}
        lines += [f"## {name}", "", "| seed | " + " | ".join(f"{k}: kept / empty" for k in table["kept"][0]) + " |"]
        lines += ["|---" * (1 + len(table["kept"][0])) + "|"]
        for i, seed in enumerate(SEEDS):
            cells = [f"{table['kept'][i][k]} / {table['empty'][i][k]}" for k in table["kept"][0]]
            lines += [f"| {seed} | " + " | ".join(cells) + " |"]
        lines += [""]
        for key in ("lowest 500", "lowest", "final"):
            diff = np.array([e[key] - k[key] for k, e in zip(table["kept"], table["empty"], strict=True)])
            p = wilcoxon(diff).pvalue if np.any(diff != 0) else 1.0
            lines += [f"- {key}: empty − kept median {np.median(diff):+.1f} (range {diff.min():+.1f} to "]
            lines[-1] += f"{diff.max():+.1f}; {int((diff < 0).sum())} seeds lower, {int((diff > 0).sum())} higher), "
            lines[-1] += f"Wilcoxon p = {p:.3f}"
        never = {kind: sum(m["first rescue"] is None for m in rows) for kind, rows in table.items()}
        lines += [f"- first rescue never reached: kept {never['kept']}/10, empty {never['empty']}/10", ""]
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(HERE, "grid_cell.md")  # tests write elsewhere
    with open(out, "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
