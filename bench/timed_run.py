"""Run one training script with timers around the environment and the evaluation: where a run's time goes.

    python bench/timed_run.py split.json iqf_mqf_ca.py --algo mqf --total-episodes 40 ...

The script runs unchanged, in this process, with ant_env.MaMuJoCoTeam.step / envs.GridWorld.step_array (the
env) and ant_env.evaluate_team / envs.greedy_episode (greedy evaluation and tests, env steps included) wrapped
in perf_counter timers; everything else of the training loop (acting, learning, logging, checkpoints) is the
rest. split.json gets {"env_s", "eval_s", "rest_s", "wall_s"} and the run's summary.json; the scripts
themselves carry no timers (the timing split moved here from their summary.json).
"""

import json
import os
import runpy
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import ant_env  # noqa: E402
import envs  # noqa: E402

TIMERS = {"env_s": 0.0, "eval_s": 0.0}
IN_EVAL = [False]


def timed(function, key: str):
    def wrapper(*args, **kwargs):
        if key == "env_s" and IN_EVAL[0]:
            return function(*args, **kwargs)  # counted in the evaluation's time
        IN_EVAL[0] |= key == "eval_s"
        tick = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            TIMERS[key] += time.perf_counter() - tick
            IN_EVAL[0] &= key != "eval_s"

    return wrapper


if __name__ == "__main__":
    if len(sys.argv) < 3:
        print("error: usage: python bench/timed_run.py OUT.json SCRIPT [options...]", file=sys.stderr)
        sys.exit(2)
    out, script, options = sys.argv[1], os.path.join(ROOT, sys.argv[2]), sys.argv[3:]
    ant_env.MaMuJoCoTeam.step = timed(ant_env.MaMuJoCoTeam.step, "env_s")
    envs.GridWorld.step_array = timed(envs.GridWorld.step_array, "env_s")
    ant_env.evaluate_team = timed(ant_env.evaluate_team, "eval_s")
    envs.greedy_episode = timed(envs.greedy_episode, "eval_s")
    sys.argv = [script, *options]
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as e:
        if e.code:
            raise
    run_name = options[options.index("--run-name") + 1]
    with open(os.path.join("runs", run_name, "summary.json")) as f:
        summary = json.load(f)
    wall = summary["wall_time_s"]  # the training loop's time (start-up excluded)
    split = TIMERS | {"rest_s": wall - TIMERS["env_s"] - TIMERS["eval_s"], "wall_s": wall, "summary": summary}
    with open(out, "w") as f:
        json.dump(split, f, indent=2)
