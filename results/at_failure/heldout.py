"""Deliverable 4's held-out choice, by the rule results/at_failure/README.md fixed before its runs: per run the drop,
the strict regain, the final distance (last 5 evals), the collapse and peak |mean Q| after the failure; per remedy
the mean final distance over its 4 runs (a collapse counting as 0); the chosen learning rate (not the base's).

    python results/at_failure/heldout.py [OUT]  # writes results/at_failure/heldout.md (or OUT) from the logs
"""

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from ant_study import ROOT, measures  # noqa: E402  (the same measures as the study's)

RUN = "results/at_failure/runs/heldout-{r}-lock-agent_1+agent_2__iqf_mqf_ca-{m}__{s}"
REMEDIES = {"base": "base (empty memory, new Adam at 1e-3)", "lr3e-4": "Adam at 3e-4", "lr1e-4": "Adam at 1e-4"}
CANDIDATES, METHODS, SEEDS = ("lr3e-4", "lr1e-4"), {"mqf": "MQF", "ca-mqf": "CA-MQF"}, (4, 5)


def main() -> None:
    runs = {(r, m, s): measures(ROOT / RUN.format(r=r, m=m, s=s)) for r in REMEDIES for m in METHODS for s in SEEDS}
    lines = ["# Deliverable 4: the held-out choice of one more remedy", ""]
    lines += ["Made by `python results/at_failure/heldout.py` from the committed logs, by the rule of README.md:"]
    lines += ["agent_1 + agent_2 locked, teams 4 and 5, 2000 episodes after the failure. Distances in m; regain: the"]
    lines += ["strict rule against 0.9 × D0 (– within 2000); score: the final distance, 0 for a collapse.", ""]
    lines += ["| remedy | method | seed | D0 | drop | regain | final | collapse | peak abs. mean Q | score |"]
    lines += ["|---" * 10 + "|"]
    scores = {}
    for r, name in REMEDIES.items():
        for m, method in METHODS.items():
            for s in SEEDS:
                run = runs[(r, m, s)]
                if run is None:
                    lines += [f"| {name} | {method} | {s} |" + " pending |" * 7]
                    continue
                score = 0.0 if run["collapse"] else run["final"]
                scores.setdefault(r, []).append(score)
                regain = "–" if run["regain"] is None else str(run["regain"])
                cells = [f"{run['D0']:.2f}", f"{run['drop']:.2f}", regain, f"{run['final']:.2f}"]
                cells += ["yes" if run["collapse"] else "no", f"{run['peak |Q|']:.0f}", f"{score:.2f}"]
                lines += [f"| {name} | {method} | {s} | " + " | ".join(cells) + " |"]
    lines += [""]
    for r, name in REMEDIES.items():
        done = scores.get(r, [])
        mean = f"{np.mean(done):.2f} m over {len(done)} runs" if done else "pending"
        lines += [f"- {name}: mean score {mean}" + ("" if len(done) in (0, 4) else " (not all 4 finished)")]
    complete = all(len(scores.get(r, [])) == 4 for r in CANDIDATES)
    chosen = max(CANDIDATES, key=lambda r: np.mean(scores[r])) if complete else None
    verdict = REMEDIES[chosen] if chosen else "pending (waits for both candidates' 4 runs)"
    lines += ["", f"Chosen: {verdict}.", ""]
    (Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "heldout.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
