"""Env steps per second of the multi-agent Ant: raw MuJoCo physics vs stock MaMuJoCo vs MaMuJoCoTeam's fast path.

One env step is frame_skip physics steps (mujoco.mj_step(model, data, nstep=frame_skip)), so every figure is
per env step, on the same model, seeds and action sequence (the same trajectories, so the same contacts).
Time is this thread's CPU time (time.thread_time), so time spent descheduled while neighbours on a shared
machine run does not count; methods run interleaved, round after round, and each 100-step episode counts
at its fastest round (timeit's best-of convention), which filters the rest of the noise alike for all.
Resets are not timed.

    python bench/bench_ant_env.py            # ~15 s; target (Ant): fast path >= 0.9x raw physics

Other bodies (--scenario HalfCheetah --agent-conf 2x3) take the body's own step() inside the fast path, so
only the Ant reaches the target.
"""

import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from envs import make_ant  # noqa: E402


@dataclass
class Args:
    scenario: str = "Ant"
    """MaMuJoCo scenario"""
    agent_conf: str = "4x2"
    """MaMuJoCo agent factorization"""
    episodes: int = 5
    """100-step episodes per method per round"""
    rounds: int = 20
    """interleaved rounds; each method reports its best"""
    seed: int = 0
    """seed of the env resets and the random actions"""


def timed(reset, step, actions):
    """CPU seconds spent in step() in each episode (resets not counted)."""
    seconds = []
    for e, episode in enumerate(actions):
        reset(e)
        t0 = time.thread_time()
        for a in episode:
            step(a)
        seconds.append(time.thread_time() - t0)
    return np.array(seconds)


if __name__ == "__main__":
    args = tyro.cli(Args)
    import mujoco

    try:
        if args.episodes < 1 or args.rounds < 1:
            raise ValueError("--episodes and --rounds must be >= 1")
        # The flip rule stays on (its check is timed) but does not end episodes, so all methods step alike.
        team = make_ant(args.scenario, args.agent_conf, terminate_upside_down=False)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    stock = make_ant(args.scenario, args.agent_conf).mamujoco  # the stock PettingZoo env, paper kwargs
    raw_env = make_ant(args.scenario, args.agent_conf).mamujoco.single_agent_env.unwrapped
    model, data, frame_skip = raw_env.model, raw_env.data, raw_env.frame_skip
    steps = team.max_episode_steps

    rng = np.random.default_rng(args.seed)
    local = rng.uniform(-1, 1, (args.episodes, steps, team.n_agents, team.act_dim))
    dicts = [[{a: act[i] for i, a in enumerate(team.agents)} for act in ep] for ep in local]
    glob = np.zeros((args.episodes, steps, model.nu))
    for agent_id, agent in enumerate(team.agents):
        glob[..., team.actuators[agent]] = local[..., agent_id, :]

    def raw_step(a):
        data.ctrl[:] = a
        mujoco.mj_step(model, data, nstep=frame_skip)

    methods = {
        "raw mujoco.mj_step": (lambda e: raw_env.reset(seed=args.seed + e), raw_step, glob),
        "stock MaMuJoCo parallel_env.step": (lambda e: stock.reset(seed=args.seed + e), stock.step, dicts),
        "stock single-agent env step": (
            lambda e: stock.single_agent_env.reset(seed=args.seed + e),
            stock.single_agent_env.step,
            glob,
        ),
        "MaMuJoCoTeam.step (fast path)": (lambda e: team.reset(seed=args.seed + e), team.step, local),
    }
    fastest = {name: np.full(args.episodes, np.inf) for name in methods}
    for _ in range(args.rounds):
        for name, (reset, step, actions) in methods.items():
            fastest[name] = np.minimum(fastest[name], timed(reset, step, actions))
    best = {name: seconds.sum() for name, seconds in fastest.items()}

    n = args.episodes * steps
    raw_rate = n / best["raw mujoco.mj_step"]
    print(
        f"{args.scenario} {args.agent_conf}: env step = {frame_skip} physics steps; {n} env steps per method per "
        f"round, each episode at its best of {args.rounds} interleaved rounds (shared machine: noisy)"
    )
    for name, seconds in best.items():
        rate = n / seconds
        print(f"  {name:34s} {rate:7.0f} env steps/s  {1e6 / rate:6.1f} us/step  {rate / raw_rate:5.2f}x raw")
    ratio = n / best["MaMuJoCoTeam.step (fast path)"] / raw_rate
    print(f"fast path / raw physics = {ratio:.3f} (target >= 0.9): {'OK' if ratio >= 0.9 else 'BELOW TARGET'}")
