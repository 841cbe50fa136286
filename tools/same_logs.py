"""Do two runs have the same numbers? Compares their logs over the stretch both reached.

    python tools/same_logs.py runs/A runs/B
    python tools/same_logs.py results/ablations/torch_threads/runs/ant__maddpg-1thread__1 \
        results/ant_protocol/runs/ant__maddpg__1   # 1 vs 2 torch threads, same seed

The check behind "a refactor must not move numerics" and "same seed, same machine, same result", for runs
of different lengths (one stopped early, one still going): eval.jsonl rows are compared byte for byte over
the shorter log's rows, and TensorBoard scalars (losses, returns, evals) at every (tag, step) both logged,
except the ones that measure the machine rather than the run (charts/SPS). Prints what matched; exits 0
when everything both have is equal, 1 when something differs (the first differences are printed), 2 on
bad input.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tools/, as when run as a script
import logs  # noqa: E402

MACHINE_TAGS = {"charts/SPS"}  # wall-clock measures: they differ between identical runs


@dataclass
class Args:
    run_a: tyro.conf.Positional[Path]
    """a run folder (with eval.jsonl and/or TensorBoard events, or their light form: tools/logs.py)"""
    run_b: tyro.conf.Positional[Path]
    """the run folder to compare it with"""
    show: int = 5
    """differences to print"""


def scalars(run_dir: Path) -> dict[tuple[str, int], float]:
    """(tag, step) -> value of the run's scalars (TensorBoard events or their light form, tools/logs.py), but for
    the machine's measures."""
    return {k: v for k, v in logs.scalars(run_dir).items() if k[0] not in MACHINE_TAGS}


def compare(run_a: Path, run_b: Path) -> tuple[list[str], list[str]]:
    """(what matched, what differed), one line each."""
    for run_dir in (run_a, run_b):
        if not run_dir.is_dir():
            raise ValueError(f"{run_dir} is not a run folder")
    rows_a, rows_b = logs.eval_rows(run_a), logs.eval_rows(run_b)
    a, b = scalars(run_a), scalars(run_b)
    if not (rows_a and rows_b) and not (a and b):
        raise ValueError("the two folders have neither eval.jsonl rows nor TensorBoard scalars in common")
    matched, differed = [], []
    n = min(len(rows_a), len(rows_b))
    bad = [i for i in range(n) if rows_a[i] != rows_b[i]]
    matched.append(f"eval.jsonl: {n - len(bad)} of {n} common rows identical ({len(rows_a)} vs {len(rows_b)} rows)")
    differed += [f"eval.jsonl row {i + 1} differs" for i in bad]
    common = sorted(set(a) & set(b), key=lambda k: (k[1], k[0]))
    bad_scalars = [k for k in common if a[k] != b[k]]
    last = max((step for _, step in common), default=0)
    matched.append(
        f"scalars: {len(common) - len(bad_scalars)} of {len(common)} common (tag, step) equal, up to step {last}"
    )
    differed += [f"{tag} at step {step}: {a[tag, step]!r} vs {b[tag, step]!r}" for tag, step in bad_scalars]
    return matched, differed


def main(args: Args) -> int:
    matched, differed = compare(args.run_a, args.run_b)
    print("\n".join(matched))
    if differed:
        print(f"{len(differed)} differences, the first:\n  " + "\n  ".join(differed[: args.show]))
        return 1
    print("same numbers")
    return 0


if __name__ == "__main__":
    import cli  # tools/cli.py, beside this file

    cli.run(main, Args)
