"""Does a regenerated grid-world protocol agree with the committed one? Table I cell by cell, the rescue counts,
and which runs wrote the very same log.

    python tools/runner.py --protocol gridworld --workers 3 --workdir /tmp/table1     # the 30 runs again
    python tools/report.py --runs-dir /tmp/table1/runs --out-dir results/table1_batched
    python tools/agreement.py results results/table1_batched --runs results/runs /tmp/table1/runs \
        --out results/table1_batched/agreement.md

Per Table I cell (phase x agent x method): both means with their 95% t intervals over seeds and whether the
regenerated mean falls inside the committed interval (a zero-width interval, where every seed scored the same,
holds only the same value). Per method: rescued and at-the-optimum counts, with Fisher's exact test (two-sided)
of committed against regenerated. With --runs, the number of runs whose eval.jsonl is byte for byte the
committed one (the same numbers need the same CPU model: the runs' config.json records it).
"""

from __future__ import annotations

import csv
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro
from scipy.stats import fisher_exact


@dataclass
class Args:
    committed: tyro.conf.Positional[str]
    """folder with the committed table1.csv and rescue.csv (tools/report.py's output)"""
    regenerated: tyro.conf.Positional[str]
    """folder with the regenerated table1.csv and rescue.csv"""
    runs: tuple[str, str] | None = None
    """the two runs folders (committed, regenerated): count the gridworld__* runs with the same eval.jsonl"""
    out: str | None = None
    """write the markdown here as well as printing it"""


def read(folder: str, name: str) -> list[dict]:
    path = Path(folder) / name
    if not path.is_file():
        raise ValueError(f"no {name} in {folder} (make it with tools/report.py)")
    with open(path) as f:
        return list(csv.DictReader(f))


def table1_rows(committed: list[dict], regenerated: list[dict]) -> tuple[list[str], int]:
    key = lambda r: (r["phase"], r["agent"], r["method"])  # noqa: E731
    new = {key(r): r for r in regenerated}
    lines, inside = [], 0
    lines += [
        "| Phase | Agent | Method | Committed | Regenerated | Inside the committed interval |",
        "|---|---|---|---|---|---|",
    ]
    for r in committed:
        n = new.get(key(r))
        if n is None:
            raise ValueError(f"the regenerated table1.csv has no row for {' / '.join(key(r))}")
        mean, ci, new_mean = float(r["mean"]), float(r["ci95_t"]), float(n["mean"])
        ok = abs(new_mean - mean) <= ci + 1e-9
        inside += ok
        row = f"| {r['phase']} | {r['agent']} | {r['method']} | {mean:.2f} ± {ci:.2f} | {new_mean:.2f} ± "
        lines.append(row + f"{float(n['ci95_t']):.2f} | {'yes' if ok else '**no**'} |")
    return lines, inside


def rescue_rows(committed: list[dict], regenerated: list[dict]) -> list[str]:
    new = {r["method"]: r for r in regenerated}
    lines = ["| Method | Rescued at the end | p | At the optimum (22) | p | First rescue: median |"]
    lines.append("|---|---|---|---|---|---|")
    for r in committed:
        n, cells = new[r["method"]], []
        for column in ("rescued", "optimal"):
            a, b, na, nb = int(r[column]), int(n[column]), int(r["n"]), int(n["n"])
            p = fisher_exact([[a, na - a], [b, nb - b]])[1]
            cells += [f"{a}/{na} → {b}/{nb}", f"{p:.2f}"]
        median = f"{float(r['first_rescue_median']):g} → {float(n['first_rescue_median']):g}"
        lines.append(f"| {r['method']} | {' | '.join(cells)} | {median} |")
    return lines


def same_logs(committed: str, regenerated: str) -> tuple[int, int]:
    runs = sorted(p.name for p in Path(committed).glob("gridworld__*") if (p / "eval.jsonl").is_file())
    same = sum(
        (Path(regenerated) / r / "eval.jsonl").is_file()
        and (Path(committed) / r / "eval.jsonl").read_bytes() == (Path(regenerated) / r / "eval.jsonl").read_bytes()
        for r in runs
    )
    return same, len(runs)


def main(args: Args) -> None:
    table, inside = table1_rows(read(args.committed, "table1.csv"), read(args.regenerated, "table1.csv"))
    lines = [f"**Table I:** {inside} of {len(table) - 2} cells' regenerated means fall inside the committed 95% t"]
    lines += ["interval over seeds.", "", *table, ""]
    lines += ["**The rescue** (Fisher's exact test, two-sided, committed against regenerated):", ""]
    lines += [*rescue_rows(read(args.committed, "rescue.csv"), read(args.regenerated, "rescue.csv")), ""]
    if args.runs:
        same, total = same_logs(*args.runs)
        lines += [f"**Logs:** {same} of {total} runs wrote the committed eval.jsonl byte for byte.", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    try:
        main(tyro.cli(Args))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
