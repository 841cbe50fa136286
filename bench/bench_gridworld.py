"""Grid-world speed: env steps/s through the PettingZoo API and through the step_array fast path.

Random actions, one process (single core), episodes reset as they end. Three figures:
  1. the PettingZoo API alone (action dicts prepared in advance): the issue's >= 50000 steps/s target;
  2. the PettingZoo API as a training loop uses it: an action array in, obs/reward arrays out;
  3. the fast path reset_array/step_array, which gives those arrays directly.
The machine may be shared and noisy, so the three are timed in short interleaved chunks and the best
chunk of each is reported (with the median), so that other processes' load hits all paths alike.

    python bench/bench_gridworld.py [--steps 20000] [--repeats 15]
"""

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from envs import GridWorld  # noqa: E402


def pettingzoo_dicts(env, n_steps, actions, dicts):
    start = time.perf_counter()
    for t in range(n_steps):
        env.step(dicts[t % len(dicts)])
        if not env.agents:
            env.reset()
    return n_steps / (time.perf_counter() - start)


def pettingzoo_arrays(env, n_steps, actions, dicts):
    agents = env.possible_agents
    start = time.perf_counter()
    for t in range(n_steps):
        obs, rew, _, _, _ = env.step(dict(zip(agents, actions[t % len(actions)], strict=True)))
        obs = np.stack([obs[a] for a in agents])
        rew = np.array([rew[a] for a in agents], dtype=np.float32)
        if not env.agents:
            env.reset()
    return n_steps / (time.perf_counter() - start)


def fast_path(env, n_steps, actions, dicts):
    start = time.perf_counter()
    for t in range(n_steps):
        _, _, terminated, truncated, _ = env.step_array(actions[t % len(actions)])
        if terminated or truncated:
            env.reset_array()
    return n_steps / (time.perf_counter() - start)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per timed chunk")
    parser.add_argument("--repeats", type=int, default=15, help="timed chunks per path (interleaved)")
    args = parser.parse_args()
    if args.steps < 1 or args.repeats < 1:
        print("error: --steps and --repeats must be positive", file=sys.stderr)
        sys.exit(2)
    actions = np.random.default_rng(0).integers(0, 5, size=(4096, 4))
    dicts = [dict(zip(GridWorld().possible_agents, row, strict=True)) for row in actions.tolist()]
    paths = {
        "PettingZoo API, dicts only": pettingzoo_dicts,
        "PettingZoo API + array conversions": pettingzoo_arrays,
        "fast path reset_array/step_array": fast_path,
    }
    envs = {name: GridWorld() for name in paths}
    for env in envs.values():
        env.reset(seed=0)
    rates = {name: [] for name in paths}
    for _ in range(args.repeats):
        for name, bench in paths.items():
            rates[name].append(bench(envs[name], args.steps, actions, dicts))
    best = {name: max(r) for name, r in rates.items()}
    for name, r in rates.items():
        print(f"{name:36s} {best[name]:9.0f} env steps/s (best chunk), median {statistics.median(r):9.0f}")
    api, fast = best["PettingZoo API, dicts only"], best["fast path reset_array/step_array"]
    print(f"target >= 50000 steps/s through the API: {'met' if api >= 50_000 else 'NOT met'}")
    print(
        f"fast path / API dicts only: {fast / api:.2f}x;  "
        f"fast path / API + conversions: {fast / best['PettingZoo API + array conversions']:.2f}x"
    )
