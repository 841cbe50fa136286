"""Every seed in one process against a process per seed: the wall time of gridworld_seeds.py with S seeds and of
the one-seed script, side by side in one run (the machine may be shared: compare within a run).

    python bench/bench_seeds.py                        # CA-VDN, 10 seeds, 300 episodes each, 2 repeats
    python bench/bench_seeds.py --method idqn --n-seeds 5 --episodes 200
    python bench/bench_seeds.py --per-process 10 5 3 2   # the 10 seeds in processes of 10, 5, 3 or 2 seeds

It prints, per repeat, one seed's training time (summary.json's wall_time_s: imports and setup excluded), the
batch's (its slowest seed's), their ratio (the target: 10 seeds within 2x one seed), the speed-up over running
the seeds one after another (S x one seed) and whether seed 1 logged the same in both. An update costs the same
in every episode (10 gradient steps at each episode's end), so a short budget gives the rate of the whole run;
with 10 seeds the last line scales it to Table I: 3 methods x 10 seeds x 20000 episodes, the three processes
sharing --workers cores. --per-process G splits the seeds into processes of G seeds (the last may hold fewer), run
one after another, and gives their summed time: what a method's seeds cost in CPU time at that grouping.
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
    parser.add_argument("--per-process", type=int, nargs="+", help="seeds per process (default: all of them)")
    a = parser.parse_args()
    if a.n_seeds < 1 or a.episodes < 2 or a.repeats < 1 or a.workers < 1:
        parser.error("--n-seeds, --repeats and --workers must be >= 1, --episodes >= 2")
    groupings = a.per_process or [a.n_seeds]
    if min(groupings) < 1 or max(groupings) > a.n_seeds:
        parser.error(f"--per-process takes sizes from 1 to --n-seeds ({a.n_seeds})")
    script, *options = METHODS[a.method]
    budget = ["--total-episodes", str(a.episodes), "--malfunction-episode", str(a.episodes // 2)]
    budget += ["--checkpoint-every", "0", "--log-every", str(a.episodes)]
    seeds = [str(s) for s in range(1, a.n_seeds + 1)]
    with open("/proc/cpuinfo") as f:
        cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "?")
    print(f"{a.method}, {a.episodes} episodes per seed, torch 1 thread, CPU {cpu}")
    ratios, seconds = {size: [] for size in groupings}, {size: [] for size in groupings}  # repeat by repeat
    for repeat in range(a.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            one = [os.path.join(ROOT, f"{script}.py"), *options, *budget, "--seed", "1", "--run-name", "one"]
            one_s = train_seconds(one, tmp, ["one"])
            print(f"repeat {repeat + 1}: one seed {one_s:.1f} s")
            for size in groupings:
                batch_s, name = 0.0, f"b{size}"
                for start in range(0, a.n_seeds, size):  # processes of `size` seeds, one after another
                    chunk = seeds[start : start + size]
                    batch = [os.path.join(ROOT, "gridworld_seeds.py"), script, *options, *budget, "--seeds", *chunk]
                    batch_s += train_seconds([*batch, "--run-name", name], tmp, [f"{name}__{s}" for s in chunk])
                same = (
                    open(os.path.join(tmp, "runs", "one", "eval.jsonl"), "rb").read()
                    == open(os.path.join(tmp, "runs", f"{name}__1", "eval.jsonl"), "rb").read()
                )
                where = "one process" if size == a.n_seeds else f"processes of {size}"
                print(
                    f"  {a.n_seeds} seeds in {where}: {batch_s:.1f} s = {batch_s / one_s:.2f}x one seed, "
                    f"{a.n_seeds * one_s / batch_s:.2f}x faster than one after another; seed 1's eval.jsonl "
                    f"{'identical to' if same else 'DIFFERS from'} the one-seed run's"
                )
                ratios[size].append(batch_s / one_s)
                seconds[size].append(batch_s)
    for size, r in ratios.items():
        where = "one process" if size == a.n_seeds else f"processes of {size}"
        line = f"{a.n_seeds} seeds in {where} / one seed: {min(r):.2f}-{max(r):.2f}"
        if a.n_seeds == 10:  # three methods (IDQN, VDN, CA-VDN), their processes sharing the cores
            table = 3 * min(seconds[size]) / a.episodes * 20000 / min(a.workers, 3 * -(-a.n_seeds // size))
            at = f"3 methods x 10 seeds x 20000 episodes, {a.workers} cores"
            line += f" | Table I at this rate ({at}): ~{table / 60:.0f} min"
        print(line)


if __name__ == "__main__":
    main()
