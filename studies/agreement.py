"""Does a regenerated grid-world protocol agree with the committed one? Table I cell by cell, the rescue counts,
and which runs wrote the very same log.

    python tools/runner.py --protocol gridworld --workers 3 --workdir /tmp/table1     # the 30 runs again
    python tools/report.py --runs-dir /tmp/table1/runs --out-dir results/table1_batched
    python studies/agreement.py results/table1 results/table1_batched --runs results/table1/runs /tmp/table1/runs \
        --out results/table1_batched/agreement.md

Per Table I cell (phase x agent x method): both means with their 95% t intervals over seeds and whether the
regenerated mean falls inside the committed interval (a zero-width interval, where every seed scored the same,
holds only the same value); with --runs also the two-sided Mann-Whitney U test of the per-seed values (each
run's summary.json), since a mean outside the other sample's interval is common by chance alone. Per method:
the rescued and at-the-optimum counts with Fisher's exact test, and the episodes to the first rescue
(runs.csv) with the Mann-Whitney U test. With --runs, the number of runs whose eval.jsonl is byte for byte
the committed one (the same numbers need the same CPU model: the runs' config.json records it).
"""

from __future__ import annotations

import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro
from scipy.stats import fisher_exact, mannwhitneyu

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))  # tools/: report's helpers, cli
import cli  # noqa: E402
import logs  # noqa: E402


@dataclass
class Args:
    committed: tyro.conf.Positional[str]
    """folder with the committed table1.csv, rescue.csv and runs.csv (tools/report.py's output)"""
    regenerated: tyro.conf.Positional[str]
    """folder with the regenerated table1.csv, rescue.csv and runs.csv"""
    runs: tuple[str, str] | None = None
    """the two runs folders (committed, regenerated): per-seed tests of each cell, and the gridworld__* runs that
    wrote the same eval.jsonl"""
    out: str | None = None
    """write the markdown here as well as printing it"""


def read(folder: str, name: str) -> list[dict]:
    path = Path(folder) / name
    if not path.is_file():
        raise ValueError(f"no {name} in {folder} (make it with tools/report.py)")
    with open(path) as f:
        return list(csv.DictReader(f))


def per_seed(runs_dir: str) -> dict[tuple[str, str, str], list[float]]:
    """(phase, agent or "sum", method) -> the greedy test values of every gridworld__* run's summary.json."""
    values: dict[tuple[str, str, str], list[float]] = {}
    for path in sorted(Path(runs_dir).glob("gridworld__*/summary.json")):
        try:
            summary = json.loads(path.read_text())
            for phase in ("before", "after"):
                test = summary[phase]
                for agent, value in [*test["returns"].items(), ("sum", test["team_return"])]:
                    values.setdefault((phase, agent, summary["method"]), []).append(float(value))
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"{path} is not a grid-world summary.json ({type(e).__name__}: {e})") from None
    if not values:
        raise ValueError(f"no gridworld__*/summary.json under {runs_dir}")
    return values


def mann_whitney(a: list[float], b: list[float]) -> float:
    if len(set(a) | set(b)) == 1:
        return 1.0  # every seed of both the same value: no difference to test
    return float(mannwhitneyu(a, b, alternative="two-sided").pvalue)


def table1_rows(committed: list[dict], regenerated: list[dict], seeds=None) -> tuple[list[str], int, list[float]]:
    key = lambda r: (r["phase"], r["agent"], r["method"])  # noqa: E731
    new = {key(r): r for r in regenerated}
    lines, inside, ps = [], 0, []
    header = "| Phase | Agent | Method | Committed | Regenerated | Inside the committed interval |"
    lines += [header + (" Mann-Whitney p |" if seeds else ""), "|---|---|---|---|---|---|" + ("---|" if seeds else "")]
    for r in committed:
        n = new.get(key(r))
        if n is None:
            raise ValueError(f"the regenerated table1.csv has no row for {' / '.join(key(r))}")
        mean, ci, new_mean = float(r["mean"]), float(r["ci95_t"]), float(n["mean"])
        ok = abs(new_mean - mean) <= ci + 1e-9
        inside += ok
        row = f"| {r['phase']} | {r['agent']} | {r['method']} | {mean:.2f} ± {ci:.2f} | {new_mean:.2f} ± "
        row += f"{float(n['ci95_t']):.2f} | {'yes' if ok else '**no**'} |"
        if seeds:
            ps.append(mann_whitney(*(s[key(r)] for s in seeds)))
            row += f" {ps[-1]:.2f} |"
        lines.append(row)
    return lines, inside, ps


def first_rescues(runs: list[dict]) -> dict[str, list[float]]:
    """Per method, each gridworld run's episodes to the first rescue (runs.csv; never: inf, the latest rank)."""
    times: dict[str, list[float]] = {}
    for r in runs:
        if r["env_id"] == "gridworld":
            value = float(r["first_rescue"])
            times.setdefault(r["method"], []).append(value if value == value else float("inf"))
    return times


def rescue_rows(committed: list[dict], regenerated: list[dict], times: tuple[dict, dict]) -> list[str]:
    new = {r["method"]: r for r in regenerated}
    header = "| Method | Rescued at the end | p | At the optimum (22) | p | First rescue: median | Mann-Whitney p |"
    lines = [header, "|---|---|---|---|---|---|---|"]
    for r in committed:
        if r["method"] not in new or r["method"] not in times[0] or r["method"] not in times[1]:
            raise ValueError(f"{r['method']} is missing from the regenerated rescue.csv or one of the runs.csv")
        n, cells = new[r["method"]], []
        for column in ("rescued", "optimal"):
            a, b, na, nb = int(r[column]), int(n[column]), int(r["n"]), int(n["n"])
            p = fisher_exact([[a, na - a], [b, nb - b]])[1]
            cells += [f"{a}/{na} → {b}/{nb}", f"{p:.2f}"]
        cells.append(f"{float(r['first_rescue_median']):g} → {float(n['first_rescue_median']):g}")
        cells.append(f"{mann_whitney(times[0][r['method']], times[1][r['method']]):.2f}")
        lines.append(f"| {r['method']} | {' | '.join(cells)} |")
    return lines


def same_logs(committed: str, regenerated: str) -> tuple[int, int]:
    runs = sorted(p.name for p in Path(committed).glob("gridworld__*") if logs.eval_path(p))
    # eval_bytes: the bytes the script wrote, whether a folder holds eval.jsonl or its light form
    same = sum(
        logs.eval_path(Path(regenerated) / r) is not None
        and logs.eval_bytes(Path(committed) / r) == logs.eval_bytes(Path(regenerated) / r)
        for r in runs
    )
    return same, len(runs)


def main(args: Args) -> None:
    seeds = [per_seed(d) for d in args.runs] if args.runs else None
    table, inside, ps = table1_rows(read(args.committed, "table1.csv"), read(args.regenerated, "table1.csv"), seeds)
    lines = [f"**Table I:** {inside} of {len(table) - 2} cells' regenerated means fall inside the committed 95% t"]
    lines += ["interval over seeds."]
    if ps:
        low = sum(p < 0.05 for p in ps)
        lines[-1] += f" Per seed, the Mann-Whitney U test gives p < 0.05 in {low} of {len(ps)} cells (smallest p"
        lines += [
            f"{min(ps):.3f}; by chance alone about {0.05 * len(ps):.1f} of {len(ps)} would, were every cell a test)."
        ]
    lines += ["", *table, ""]
    lines += [
        "**The rescue**, committed → regenerated (two-sided tests: Fisher's exact for the counts, Mann-Whitney U for"
    ]
    lines += ["the episodes to the first rescue, a run that never rescued counted as the latest):", ""]
    times = (first_rescues(read(args.committed, "runs.csv")), first_rescues(read(args.regenerated, "runs.csv")))
    lines += [*rescue_rows(read(args.committed, "rescue.csv"), read(args.regenerated, "rescue.csv"), times), ""]
    if args.runs:
        same, total = same_logs(*args.runs)
        lines += [f"**Logs:** {same} of {total} runs wrote the committed eval.jsonl byte for byte.", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    cli.run(main, Args)
