"""Every seed in one process against a process per seed: the wall time of gridworld_seeds.py with S seeds and of
the one-seed script, side by side in one run (the machine may be shared: compare within a run).

    python bench/bench_seeds.py                        # CA-VDN, 10 seeds, 300 episodes each, 2 repeats
    python bench/bench_seeds.py --method idqn --n-seeds 5 --episodes 200

It prints, per repeat, one seed's training time (summary.json's wall_time_s: imports and setup excluded), the
batch's (its slowest seed's), their ratio (the target: 10 seeds within 2x one seed), the speed-up over running
the seeds one after another (S x one seed) and whether seed 1 logged the same in both. An update costs the same
in every episode (10 gradient steps at each episode's end), so a short budget gives the rate of the whole run;
with 10 seeds the last line scales it to Table I: 3 methods x 10 seeds x 20000 episodes, the three processes
sharing --workers cores.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METHODS = {"idqn": ["idqn"], "vdn": ["vdn_ca", "--relational-graph", "vdn"], "ca-vdn": ["vdn_ca"]}


def train_seconds(command: list[str], cwd: str, run_names: list[str]) -> float:
    subprocess.run([sys.executable, *command], cwd=cwd, check=True, stdout=subprocess.DEVNULL)
    times = []
    for name in run_names:
        with open(os.path.join(cwd, "runs", name, "summary.json")) as f:
            times.append(json.load(f)["wall_time_s"])
    return max(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--method", choices=sorted(METHODS), default="ca-vdn")
    parser.add_argument("--n-seeds", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2, help="cores for the Table I estimate")
    a = parser.parse_args()
    if a.n_seeds < 1 or a.episodes < 2 or a.repeats < 1 or a.workers < 1:
        parser.error("--n-seeds, --repeats and --workers must be >= 1, --episodes >= 2")
    script, *options = METHODS[a.method]
    budget = ["--total-episodes", str(a.episodes), "--malfunction-episode", str(a.episodes // 2)]
    budget += ["--checkpoint-every", "0", "--log-every", str(a.episodes)]
    seeds = [str(s) for s in range(1, a.n_seeds + 1)]
    with open("/proc/cpuinfo") as f:
        cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "?")
    print(f"{a.method}, {a.episodes} episodes per seed, torch 1 thread, CPU {cpu}")
    ratios = []
    for repeat in range(a.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            one = [os.path.join(ROOT, f"{script}.py"), *options, *budget, "--seed", "1", "--run-name", "one"]
            one_s = train_seconds(one, tmp, ["one"])
            batch = [os.path.join(ROOT, "gridworld_seeds.py"), script, *options, *budget, "--seeds", *seeds]
            batch_s = train_seconds([*batch, "--run-name", "b"], tmp, [f"b__{s}" for s in seeds])
            logs = [open(os.path.join(tmp, "runs", name, "eval.jsonl"), "rb").read() for name in ("one", "b__1")]
        ratios.append(batch_s / one_s)
        print(
            f"repeat {repeat + 1}: one seed {one_s:.1f} s | {a.n_seeds} seeds in one process {batch_s:.1f} s "
            f"= {batch_s / one_s:.2f}x one seed | {a.n_seeds * one_s / batch_s:.2f}x faster than one after another"
            f" | seed 1's eval.jsonl {'identical' if logs[0] == logs[1] else 'DIFFERS'} in both"
        )
    print(f"ratio (batch / one seed): {min(ratios):.2f}-{max(ratios):.2f}")
    if a.n_seeds == 10:  # three such processes (IDQN, VDN, CA-VDN) share the cores
        table = 3 * batch_s / a.episodes * 20000 / min(a.workers, 3)
        print(
            f"Table I at this rate (3 methods x 10 seeds x 20000 episodes on {a.workers} cores): ~{table / 60:.0f} min"
        )


if __name__ == "__main__":
    main()
