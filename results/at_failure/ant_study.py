"""The Ant study with an empty memory at the failure, by the rule results/at_failure/README.md fixed before its runs
finished: each run's drop, strict regain, final distance, collapse and peak |mean Q| after the failure, and the
paired tests (empty minus kept memory per method; CA-MQF minus MQF under the better protocol).

    python results/at_failure/ant_study.py [OUT]  # writes results/at_failure/ant_study.md (or OUT) from the logs

Kept memory: the Ant study's branches (results/ant_study/runs/study-*); empty memory: results/at_failure/runs/
empty-*; the crippled-from-scratch reference: results/at_failure/runs/crippled-*. A pair with a run still missing is
listed as pending and left out of the tests.
"""

import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.stats import binomtest, wilcoxon

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))
from tools.logs import eval_rows, scalars  # noqa: E402  (eval.jsonl, events, or their light form)

FAILURES = {"A": "agent_0+agent_3", "B": "agent_0+agent_1"}
METHODS = {"mqf": "MQF", "ca-mqf": "CA-MQF"}
SEEDS = (4, 5, 6, 7, 8)
PROTOCOLS = {"kept": "results/ant_study/runs/study-lock-{f}__iqf_mqf_ca-{m}__{s}"}
PROTOCOLS["empty"] = "results/at_failure/runs/empty-lock-{f}__iqf_mqf_ca-{m}__{s}"
REFERENCE, REFERENCE_SEEDS = "results/at_failure/runs/crippled-lock-{f}__iqf_mqf_ca__{s}", (4, 5, 6)
COLLAPSE, BUDGET, AIM_BUDGET = -100.0, 4000, 2000


def regain(evals: list[tuple[int, float]], threshold: float) -> int | None:
    """Episodes from the failure to the first of two successive evals at or above threshold; None if never.

    evals: (episodes since the failure, mean distance) of every eval after the failure, in order."""
    return next((evals[i][0] for i in range(len(evals) - 1) if min(evals[i][1], evals[i + 1][1]) >= threshold), None)


def measures(run_dir: Path) -> dict | None:
    """The rule's measures of one run, or None if it has not finished."""
    if not (run_dir / "summary.json").exists():
        return None
    rows = [json.loads(line) for line in eval_rows(run_dir)]
    before = next(r for r in rows if r["kind"] == "test" and r["phase"] == "before")
    failure, d0 = before["episode"], before["origin_distance"]
    evals = [r for r in rows if r["kind"] == "eval" and r["episode"] > failure]
    distances = [r["origin_distance"] for r in evals]
    after = [(r["episode"] - failure, r["origin_distance"]) for r in evals]
    final_test = [r for r in rows if r["kind"] == "test" and r["episode"] == evals[-1]["episode"]][-1]
    q = [
        abs(v)
        for (tag, step), v in scalars(run_dir).items()
        if tag == "losses/q_taken_mean" and step > before["global_step"]
    ]
    return {
        "D0": d0,
        "drop": d0 - float(np.mean(distances[:5])),
        "regain": regain(after, 0.9 * d0),
        "final": float(np.mean(distances[-5:])),
        "collapse": final_test["team_return"] < COLLAPSE,
        "peak |Q|": max(q) if q else math.nan,
        "evals": after,
        "test": final_test["team_return"],
    }


def wilson(k: int, n: int) -> str:
    if n == 0:
        return "–"
    z, p = 1.959964, k / n
    centre, half = (p + z * z / (2 * n)) / (1 + z * z / n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return f"{k}/{n} [{max(0.0, centre - half / (1 + z * z / n)):.2f}, {min(1.0, centre + half / (1 + z * z / n)):.2f}]"


def paired(diffs: list[float]) -> str:
    d = np.array(diffs)
    if len(d) == 0:
        return "no complete pair yet"
    p = wilcoxon(d).pvalue if len(d) > 1 and np.any(d != 0) else math.nan
    return f"n = {len(d)}, median {np.median(d):+.2f} m, {int((d > 0).sum())} of {len(d)} above 0, Wilcoxon p = {p:.3f}"


def mcnemar(a: list[bool], b: list[bool]) -> str:
    only_a, only_b = (
        sum(x and not y for x, y in zip(a, b, strict=True)),
        sum(y and not x for x, y in zip(a, b, strict=True)),
    )
    p = binomtest(min(only_a, only_b), only_a + only_b).pvalue if only_a + only_b else 1.0
    return f"{only_a} pairs only kept, {only_b} only empty: exact McNemar p = {p:.3f}"


def spread(values: list[float], fmt: str = ".2f") -> str:
    return f"{np.median(values):{fmt}} [{min(values):{fmt}}–{max(values):{fmt}}]"


def pooled_section(runs: dict) -> list[str]:
    """Each protocol and method pooled over its finished (failure, seed) pairs: the median [min–max] of the drop,
    the final distance and the peak |mean Q|; regains and collapses as counts with Wilson intervals."""
    lines = ["", "## Pooled over the (failure, seed) pairs", ""]
    lines += ["median [min–max] over the finished runs; counts with 95% Wilson intervals.", ""]
    lines += ["| memory | method | runs | drop (m) | regains (strict rule) | final (m) | collapses | peak \\|Q\\| |"]
    lines += ["|---|---|---|---|---|---|---|---|"]
    for proto in PROTOCOLS:
        for m, name in METHODS.items():
            done = [r for (p, _, q, _), r in runs.items() if p == proto and q == m and r]
            if not done:
                lines += [f"| {proto} | {name} | 0 | pending | pending | pending | pending | pending |"]
                continue
            n, regained = len(done), sum(r["regain"] is not None for r in done)
            cells = [spread([r["drop"] for r in done]), wilson(regained, n), spread([r["final"] for r in done])]
            cells += [wilson(sum(r["collapse"] for r in done), n), spread([r["peak |Q|"] for r in done], ".0f")]
            lines += [f"| {proto} | {name} | {n} | " + " | ".join(cells) + " |"]
    return lines


def reference_run(fail: str, seed: int) -> dict | None:
    return measures(ROOT / REFERENCE.format(f=FAILURES[fail], s=seed))


def reference_sections(runs: dict, references: dict) -> list[str]:
    """The crippled-from-scratch reference R of each failure (the mean final distance of its seeds; references: the
    measures of each (failure, seed)'s run, None while pending), every study run against it, README's rule for a
    further remedy and the issue's aim; "pending" until a failure's seeds are done."""
    lines = ["", "## The crippled-from-scratch reference", ""]
    lines += ["A fresh MQF team with the failure from its first episodes, 8000 episodes; R = the mean final distance"]
    lines += ["(last 5 evals) of the failure's seeds; episodes to 90%: to the first of two successive evals at 0.9 ×"]
    lines += ["that seed's own final distance.", ""]
    lines += [
        "| failure | seed | final distance | episodes to 90% of it | final test return |",
        "|---|---|---|---|---|",
    ]
    reference = {}
    for fail in FAILURES:
        finished = []
        for s in REFERENCE_SEEDS:
            r = references[(fail, s)]
            if r is None:
                lines += [f"| {fail} | {s} | pending | pending | pending |"]
                continue
            finished.append(r["final"])
            took = regain(r["evals"], 0.9 * r["final"])
            lines += [f"| {fail} | {s} | {r['final']:.2f} | {'–' if took is None else took} | {r['test']:.1f} |"]
        if len(finished) == len(REFERENCE_SEEDS):
            reference[fail] = float(np.mean(finished))
    lines += [""] + [
        f"- R of failure {f}: " + (f"{reference[f]:.2f} m" if f in reference else "pending") for f in FAILURES
    ]
    lines += ["", "## Every study run against the reference", ""]
    lines += ["regain to 0.9 × R: the strict rule against 0.9 × R instead of 0.9 × D0 (– within 4000 episodes).", ""]
    lines += [
        "| failure | method | seed | final / R: kept / empty | regain to 0.9 × R: kept / empty |",
        "|---|---|---|---|---|",
    ]
    for fail in FAILURES:
        for m, name in METHODS.items():
            for s in SEEDS:
                pair = [runs[(p, fail, m, s)] for p in PROTOCOLS]
                if fail not in reference:
                    lines += [f"| {fail} | {name} | {s} | pending | pending |"]
                    continue
                shares = " / ".join("pending" if r is None else f"{r['final'] / reference[fail]:.2f}" for r in pair)
                took = [None if r is None else regain(r["evals"], 0.9 * reference[fail]) for r in pair]
                shown = " / ".join(
                    "pending" if r is None else ("–" if t is None else str(t)) for r, t in zip(pair, took, strict=True)
                )
                lines += [f"| {fail} | {name} | {s} | {shares} | {shown} |"]
    empty = [(f, runs[("empty", f, m, s)]) for f in FAILURES for m in METHODS for s in SEEDS]
    lines += ["", "## README's rule for a further remedy (deliverable 4)", ""]
    if len(reference) < len(FAILURES) or any(r is None for _, r in empty):
        lines += ["- waits for the 20 empty-memory runs and the reference"]
    else:
        regained = sum(regain(r["evals"], min(0.9 * r["D0"], 0.9 * reference[f])) is not None for f, r in empty)
        collapsed = sum(r["collapse"] for _, r in empty)
        recovers = regained >= 11 and collapsed <= 2
        lines += [
            f"- regain (strict rule, to min(0.9 × D0, 0.9 × R), within {BUDGET} episodes): {wilson(regained, 20)}"
        ]
        lines += [f"- collapses: {wilson(collapsed, 20)}"]
        lines += [
            f"- the empty memory makes the team recover (≥ 11 regain, ≤ 2 collapse): {'yes' if recovers else 'no'}"
        ]
    lines += ["", f"## The aim: 90% of R within {AIM_BUDGET} episodes in ≥ 8 of 10 pairs, 0 collapses", ""]
    for proto in PROTOCOLS:
        for m, name in METHODS.items():
            done = [(f, runs[(proto, f, m, s)]) for f in FAILURES for s in SEEDS]
            if len(reference) < len(FAILURES) or any(r is None for _, r in done):
                lines += [f"- {proto} memory, {name}: pending"]
                continue
            met = sum((t := regain(r["evals"], 0.9 * reference[f])) is not None and t <= AIM_BUDGET for f, r in done)
            collapsed = sum(r["collapse"] for _, r in done)
            lines += [f"- {proto} memory, {name}: {wilson(met, 10)} pairs regain 90% of R within {AIM_BUDGET}; "]
            lines[-1] += f"{collapsed} of 10 collapse; the aim is {'met' if met >= 8 and collapsed == 0 else 'not met'}"
    return lines


def main() -> None:
    runs = {
        (proto, fail, m, s): measures(ROOT / path.format(f=FAILURES[fail], m=m, s=s))
        for proto, path in PROTOCOLS.items()
        for fail in FAILURES
        for m in METHODS
        for s in SEEDS
    }
    keys = ["D0", "drop", "regain", "final", "collapse", "peak |Q|"]
    lines = ["# The Ant study with an empty memory at the failure, against the kept memory", ""]
    lines += ["Made by `python results/at_failure/ant_study.py` from the committed logs, by the rule of README.md."]
    lines += ["Distances in m (from the origin, mean of the evals' 20 episodes); regain: episodes from the failure to"]
    lines += [
        f"the first of two successive evals at 0.9 × D0 (– within {BUDGET}); collapse: final test return < −100.",
        "",
    ]
    header = [k.replace("|", "\\|") + ": kept / empty" for k in keys]  # a bare | would split the markdown cell
    lines += ["| failure | method | seed | " + " | ".join(header) + " |"]
    lines += ["|---" * (3 + len(keys)) + "|"]
    fmt = {"regain": lambda v: "–" if v is None else str(v), "collapse": lambda v: "yes" if v else "no"}
    fmt["peak |Q|"] = lambda v: f"{v:.0f}"
    for fail in FAILURES:
        for m, name in METHODS.items():
            for s in SEEDS:
                pair = [runs[(p, fail, m, s)] for p in PROTOCOLS]
                cells = []
                for k in keys:
                    show = fmt.get(k, lambda v: f"{v:.2f}")
                    cells.append(" / ".join("pending" if r is None else show(r[k]) for r in pair))
                lines += [f"| {fail} | {name} | {s} | " + " | ".join(cells) + " |"]
    lines += pooled_section(runs)
    lines += ["", "## Test 1: empty minus kept memory (pairs by failure and seed)", ""]
    for m, name in METHODS.items():
        pairs = [(runs[("kept", f, m, s)], runs[("empty", f, m, s)]) for f in FAILURES for s in SEEDS]
        done = [(k, e) for k, e in pairs if k and e]
        lines += [f"- {name}, final distance: {paired([e['final'] - k['final'] for k, e in done])}"]
        kept_c, empty_c = [k["collapse"] for k, _ in done], [e["collapse"] for _, e in done]
        lines += [f"  - collapses: kept {wilson(sum(kept_c), len(done))}, empty {wilson(sum(empty_c), len(done))}; "]
        lines[-1] += mcnemar(kept_c, empty_c)
        regained = [[r["regain"] is not None for r in pair] for pair in done]
        lines += [f"  - regains (strict rule): kept {wilson(sum(a for a, _ in regained), len(done))}, "]
        lines[-1] += f"empty {wilson(sum(b for _, b in regained), len(done))}"
    medians = {p: np.median([r["final"] for (q, *_), r in runs.items() if q == p and r]) for p in PROTOCOLS}
    better = max(medians, key=lambda p: medians[p] if not math.isnan(medians[p]) else -math.inf)
    diffs = [
        runs[(better, f, "ca-mqf", s)]["final"] - runs[(better, f, "mqf", s)]["final"]
        for f in FAILURES
        for s in SEEDS
        if runs[(better, f, "ca-mqf", s)] and runs[(better, f, "mqf", s)]
    ]
    lines += ["", "## Test 2: CA-MQF minus MQF under the better protocol", ""]
    lines += [f"- median final distance over each protocol's finished runs: kept {medians['kept']:.2f} m, "]
    lines[-1] += f"empty {medians['empty']:.2f} m; the better: {better}"
    lines += [f"- CA-MQF − MQF, final distance: {paired(diffs)}"]
    references = {(f, s): reference_run(f, s) for f in FAILURES for s in REFERENCE_SEEDS}
    lines += reference_sections(runs, references)
    missing = sorted(f"{f} {m} {s}" for (p, f, m, s), r in runs.items() if r is None)
    missing += [f"reference {f} {s}" for (f, s), r in references.items() if r is None]
    lines += ["", f"Pending runs: {', '.join(missing) if missing else 'none'}.", ""]
    (Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "ant_study.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
