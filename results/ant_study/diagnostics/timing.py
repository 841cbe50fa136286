"""When a collapsed study run's Q-function diverges, against when its greedy return falls (docs/results.md).

    python results/ant_study/diagnostics/timing.py > results/ant_study/diagnostics/timing.md

For each run whose TensorBoard |mean Q(s, a)| (losses/q_taken_mean) passes 400 after the failure (the runs that do
not collapse peak at 265-309): the env step where it first does, the greedy eval just before that step, and the
first eval after the failure whose team return is below -100 per episode. A run whose return falls below -100 while
its Q stays under 400 gets a row too, with its peak |mean Q| and where it was.
"""

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "tools"))
from logs import eval_rows, scalars  # noqa: E402  (the project's log readers: events or their light form)

RUNS, Q_ALARM, RETURN_ALARM = ROOT / "results" / "ant_study" / "runs", 400.0, -100.0

print("| run | Q passes 400 at env step | eval before it: episode, distance (m), return | first eval return < -100 |")
print("|---|---|---|---|")
for run in sorted(RUNS.glob("study-*")):
    config = json.loads((run / "config.json").read_text())
    rows = [json.loads(line) for line in eval_rows(run) if line.strip()]
    evals = [r for r in rows if r["kind"] == "eval" and r["episode"] > config["malfunction_episode"]]
    failed_at = max(r["global_step"] for r in rows if r["episode"] <= config["malfunction_episode"])
    q = sorted(
        (step, v) for (tag, step), v in scalars(run).items() if tag == "losses/q_taken_mean" and step > failed_at
    )
    alarm = next((step for step, v in q if abs(v) > Q_ALARM), None)
    low = next((r for r in evals if r["team_return"] < RETURN_ALARM), None)
    if alarm is None and low is None:
        continue
    low_text = f"episode {low['episode']} (step {low['global_step']})" if low else "none"
    if alarm is None:  # its return fell, its Q did not pass the alarm: say how high it got, and when
        step, peak = max(q, key=lambda sv: abs(sv[1]))
        print(f"| {run.name} | never (peak {abs(peak):.0f} at step {step}) | — | {low_text} |")
        continue
    before = [r for r in evals if r["global_step"] <= alarm][-1]
    seen = f"{before['episode']}, {before['origin_distance']:.2f}, {before['team_return']:.0f}"
    print(f"| {run.name} | {alarm} | {seen} | {low_text} |")
