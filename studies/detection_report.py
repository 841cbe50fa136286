"""Detection quality from run folders trained with --detection: delay, the agent named, false alarms.

    python studies/detection_report.py --runs-dir results/detection/runs --out-dir results/detection
    python studies/detection_report.py --runs-dir results/detection/runs results/detection_return/runs \
        --out-dir results/detection_overview

For every run with a config.json whose "detection" is not "oracle": the scheduled failure (episode and env
step: the "test" row written right before it), the alarm row ("kind": "alarm"), the delay in episodes and
env steps (behaviour: to the step its statistic crossed the threshold; return: to the alarm episode's last
step), whether the alarm named the
failed agent, and whether it came before the failure (a false alarm). Writes detection.md / detection.csv (per
run, then per malfunction mode: the share named right with a Wilson interval, the delays' median and IQR,
false alarms per 1000 healthy episodes) and fig_detection.png (alarm against failure episode, per seed).
"""

import argparse
import csv
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tools"))
import cli  # noqa: E402
import logs  # noqa: E402
from report import md_table, wilson  # noqa: E402


def read_run(run_dir: str) -> dict | None:
    with open(os.path.join(run_dir, "config.json")) as f:
        config = json.load(f)
    if config.get("detection", "oracle") == "oracle" or not os.path.exists(os.path.join(run_dir, "summary.json")):
        return None
    rows = [json.loads(line) for line in logs.eval_rows(Path(run_dir))]  # eval.jsonl or eval.jsonl.xz
    failure = next(r for r in rows if r["kind"] == "test")  # written right before the failure
    alarm = next((r for r in rows if r["kind"] == "alarm"), None)
    row = {"run": os.path.basename(run_dir), "seed": config["seed"], "mode": config.get("malfunction_mode", "")}
    row |= {"detection": config["detection"], "failed": config["malfunction_agent"]}
    row |= {"failure_episode": failure["episode"], "failure_step": failure["global_step"]}
    row |= {"healthy_episodes": failure["episode"] if alarm is None else min(alarm["episode"], failure["episode"])}
    if alarm is None:
        return row | {"alarm_episode": None, "named": None, "false_alarm": False, "delay_episodes": None}
    row |= {"alarm_episode": alarm["episode"], "named": alarm["agent"], "false_alarm": alarm["phase"] == "before"}
    row |= {"delay_episodes": alarm["episode"] - failure["episode"]}
    # behaviour: the env step its statistic crossed the threshold; return: the alarm episode's last step
    crossed = alarm.get("crossed_at_step") if config["detection"] == "behaviour" else alarm["global_step"]
    return row | {"delay_steps": None if crossed is None else crossed - row["failure_step"]}


def summarize(runs: list[dict]) -> list[dict]:
    out = []
    for mode, det in sorted({(r["mode"], r["detection"]) for r in runs}):
        group = [r for r in runs if (r["mode"], r["detection"]) == (mode, det)]
        right = sum(r["named"] == r["failed"] and not r["false_alarm"] for r in group)
        lo, hi = wilson(right, len(group))
        delays = [r["delay_episodes"] for r in group if r["named"] is not None and not r["false_alarm"]]
        steps = [r["delay_steps"] for r in group if r.get("delay_steps") is not None and not r["false_alarm"]]
        q = np.percentile(delays, [25, 50, 75]) if delays else [float("nan")] * 3
        qs = np.percentile(steps, [25, 50, 75]) if steps else [float("nan")] * 3
        healthy = sum(r["healthy_episodes"] for r in group)
        false = sum(r["false_alarm"] for r in group)
        out.append(
            {
                "mode": mode,
                "detection": det,
                "runs": len(group),
                "named_right": right,
                "named_right_ci": f"[{lo:.2f}, {hi:.2f}]",
                "missed": sum(r["named"] is None for r in group),
                "delay_episodes_median": q[1],
                "delay_episodes_iqr": f"{q[0]:.0f}-{q[2]:.0f}",
                "delay_steps_median": qs[1],
                "delay_steps_iqr": f"{qs[0]:.0f}-{qs[2]:.0f}",
                "false_alarms": false,
                "healthy_episodes": healthy,
                "false_alarms_per_1000": 1000 * false / max(healthy, 1),
            }
        )
    return out


def table(rows: list[dict]) -> str:
    """A markdown table of dict rows (the keys of the first one), floats to one decimal."""
    keys = list(rows[0])
    return md_table(keys, [[f"{v:.1f}" if isinstance(v := r.get(k), float) else v for k in keys] for r in rows])


def main() -> None:
    """The command line: read the runs, write detection.md, detection.csv and fig_detection.png."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs-dir", nargs="+", default=["runs"], help="folders of run folders (several: pooled)")
    p.add_argument("--out-dir", required=True)
    opt = p.parse_args()
    missing = [d for d in opt.runs_dir if not os.path.isdir(d)]
    if missing:
        raise ValueError(f"no run folder {', '.join(missing)}")
    runs = [
        r
        for top in opt.runs_dir
        for d in sorted(os.listdir(top))
        if os.path.exists(os.path.join(top, d, "config.json")) and (r := read_run(os.path.join(top, d))) is not None
    ]
    if not runs:
        raise ValueError(f"no finished run with --detection in {', '.join(opt.runs_dir)}")
    runs.sort(key=lambda r: (r["mode"], r["detection"], r["seed"]))
    summary = summarize(runs)
    os.makedirs(opt.out_dir, exist_ok=True)
    with open(os.path.join(opt.out_dir, "detection.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(runs[0]) + ["delay_steps"], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(runs)
    text = f"# Detection quality\n\nPer run:\n\n{table(runs)}\n\nPer malfunction mode:\n\n{table(summary)}\n"
    with open(os.path.join(opt.out_dir, "detection.md"), "w") as f:
        f.write(text)
    print(text)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    for k, (mode, det) in enumerate(sorted({(r["mode"], r["detection"]) for r in runs})):
        group = [r for r in runs if (r["mode"], r["detection"]) == (mode, det) and r["alarm_episode"] is not None]
        ax.scatter(
            [r["seed"] + 0.2 * k for r in group],
            [r["alarm_episode"] - r["failure_episode"] for r in group],
            label=f"{mode} ({det})",
            s=18,
        )
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("seed")
    ax.set_ylabel("alarm episode - failure episode")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(opt.out_dir, "fig_detection.png"), dpi=120)


if __name__ == "__main__":
    cli.run(main)
