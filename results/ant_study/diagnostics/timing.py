"""When a collapsed study run's Q-function diverges, against when its greedy return falls (docs/results.md).

    python results/ant_study/diagnostics/timing.py > results/ant_study/diagnostics/timing.md

For each run whose TensorBoard |mean Q(s, a)| (losses/q_taken_mean) passes 400 after the failure (the runs that do
not collapse peak at 271-309): the env step where it first does, the greedy eval just before that step, and the
first eval after the failure whose team return is below -100 per episode.
"""

import json
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

RUNS, Q_ALARM, RETURN_ALARM = Path(__file__).resolve().parents[1] / "runs", 400.0, -100.0

print("| run | Q passes 400 at env step | eval before it: episode, distance (m), return | first eval return < -100 |")
print("|---|---|---|---|")
for run in sorted(RUNS.glob("study-*")):
    config = json.loads((run / "config.json").read_text())
    rows = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines() if line.strip()]
    evals = [r for r in rows if r["kind"] == "eval" and r["episode"] > config["malfunction_episode"]]
    q = []
    for events in sorted(run.glob("events.out.tfevents.*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        if "losses/q_taken_mean" in acc.Tags()["scalars"]:
            q += acc.Scalars("losses/q_taken_mean")
    after = sorted((e for e in q if e.step > evals[0]["global_step"] - 1), key=lambda e: e.step)
    alarm = next((e.step for e in after if abs(e.value) > Q_ALARM), None)
    if alarm is None:
        continue
    before = [r for r in evals if r["global_step"] <= alarm][-1]
    low = next((r for r in evals if r["team_return"] < RETURN_ALARM), None)
    low_text = f"episode {low['episode']} (step {low['global_step']})" if low else "none"
    seen = f"{before['episode']}, {before['origin_distance']:.2f}, {before['team_return']:.0f}"
    print(f"| {run.name} | {alarm} | {seen} | {low_text} |")
