"""What reproducible numerics cost: each script family's short run with MKL's and ATen's default code paths, then
with the paths that do not depend on the CPU (MKL_CBWR=COMPATIBLE, ATEN_CPU_CAPABILITY=default), side by side.

    python bench/bench_reproducible.py                          # every family below; 2 repeats
    python bench/bench_reproducible.py --family grid --repeats 3
    python bench/bench_reproducible.py --family grid-seeds      # ten seeds in one process (gridworld_seeds.py)

MKL picks its kernels per CPU (MKL_CBWR=AVX2 is honoured on Intel CPUs only), and ATen its vector width, so
the same seed rounds differently on another CPU model. COMPATIBLE is the one MKL branch its documentation
says reproduces across Intel and non-Intel CPUs. This prints, per family and repeat, the training time
(summary.json's wall_time_s) in both modes, their ratio, and whether the two eval.jsonl differ (they should:
the mode takes other code paths).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPRODUCIBLE = {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default"}
ANT = ["--max-episode-steps", "100", "--learning-starts", "1000", "--eval-every", "10", "--eval-episodes", "2"]
ANT += ["--test-episodes", "2"]
FAMILIES = {  # a short run with learning for most of it
    "grid": ["vdn_ca.py", "--total-episodes", "300", "--malfunction-episode", "150"],
    "grid-seeds": ["gridworld_seeds.py", "vdn_ca", "--seeds", *map(str, range(1, 11))]
    + ["--total-episodes", "150", "--malfunction-episode", "75"],
    "qf": ["iqf_mqf_ca.py", "--algo", "mqf", "--total-episodes", "30", "--malfunction-episode", "15", *ANT],
    "maddpg": ["maddpg.py", "--total-episodes", "30", "--malfunction-episode", "15", *ANT],
}


def timed_run(command: list[str], environment: dict) -> tuple[float, bytes]:
    with tempfile.TemporaryDirectory() as tmp:
        script, *options = command
        argv = [sys.executable, os.path.join(ROOT, script), *options, "--checkpoint-every", "0", "--run-name", "r"]
        env = {k: v for k, v in os.environ.items() if k not in REPRODUCIBLE} | environment | {"MUJOCO_GL": "egl"}
        subprocess.run(argv, cwd=tmp, env=env, check=True, stdout=subprocess.DEVNULL)
        runs = sorted(os.listdir(os.path.join(tmp, "runs")))  # r, or r__1 ... r__10 for every seed in one process
        seconds = []
        for run in runs:
            with open(os.path.join(tmp, "runs", run, "summary.json")) as f:
                seconds.append(json.load(f)["wall_time_s"])
        with open(os.path.join(tmp, "runs", runs[0], "eval.jsonl"), "rb") as f:
            return max(seconds), f.read()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--family", nargs="+", choices=sorted(FAMILIES), default=list(FAMILIES))
    parser.add_argument("--repeats", type=int, default=2)
    a = parser.parse_args()
    if a.repeats < 1:
        parser.error("--repeats must be >= 1")
    with open("/proc/cpuinfo") as f:
        cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "?")
    print(f"CPU {cpu}; reproducible mode: {' '.join(f'{k}={v}' for k, v in REPRODUCIBLE.items())}")
    for family in a.family:
        ratios = []
        for repeat in range(a.repeats):
            default_s, default_log = timed_run(FAMILIES[family], {})
            same_s, same_log = timed_run(FAMILIES[family], REPRODUCIBLE)
            ratios.append(same_s / default_s)
            differ = "differ" if same_log != default_log else "are identical"
            print(
                f"{family} repeat {repeat + 1}: default {default_s:.1f} s | reproducible {same_s:.1f} s "
                f"= {same_s / default_s:.2f}x | the two eval.jsonl {differ}"
            )
        print(f"{family}: the reproducible mode costs {min(ratios):.2f}-{max(ratios):.2f}x")


if __name__ == "__main__":
    main()
