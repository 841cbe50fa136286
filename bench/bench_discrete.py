"""Speed of the discrete scripts: episodes/s, env steps/s and where the time goes (env, evaluation, the rest).

Part 1 runs idqn.py, VDN and CA-VDN (vdn_ca.py) one after the other as real runs on a schedule scaled down
from the default one (same shape: malfunction at 1/4, each epsilon decay over 1/10 of the episodes) and
extrapolates the wall time to the default 20000 episodes; --episodes 20000 times the real default run.
Learning costs the same every episode (10 gradient steps), so the extrapolation is close; it is an estimate.
Part 2 times one gradient step (4 agents, batch 32) of the scripts' batched networks against four separate
nn.Linear MLPs with an Adam each, side by side, and with and without flushing denormal floats.
The machine may be shared and noisy: compare the figures of one run with each other.

    python bench/bench_discrete.py [--episodes 2000] [--steps 2000]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

from vdn_ca import BatchedQNetwork  # noqa: E402

DEFAULT_EPISODES = 20000
METHODS = {
    "IDQN": ["idqn.py"],
    "VDN": ["vdn_ca.py", "--relational-graph", "vdn"],
    "CA-VDN": ["vdn_ca.py", "--relational-graph", "green_priority"],
}


def time_script(method: str, episodes: int, workdir: str) -> dict:
    """One run under bench/timed_run.py: its summary.json and the env / evaluation / rest split."""
    script, *extra = METHODS[method]
    schedule = ["--total-episodes", str(episodes), "--malfunction-episode", str(episodes // 4)]
    schedule += ["--exploration-episodes", str(max(1, episodes // 10)), "--checkpoint-every", str(episodes)]
    name = f"bench_{method}_{episodes}"
    split = os.path.join(workdir, f"{name}.json")
    cmd = [sys.executable, os.path.join(REPO, "bench", "timed_run.py"), split, script, *extra, *schedule]
    start = time.perf_counter()
    subprocess.run([*cmd, "--run-name", name], cwd=workdir, check=True, stdout=subprocess.DEVNULL)
    process_wall = time.perf_counter() - start
    with open(split) as f:
        timed = json.load(f)
    return timed["summary"] | {"split": timed, "process_wall_s": process_wall}


def train_step_us(kind: str, flush_denormal: bool, steps: int) -> float:
    """Mean CPU time of one VDN gradient step (forward, backward, Adam) over `steps` steps."""
    torch.set_flush_denormal(flush_denormal)
    torch.manual_seed(0)
    n, obs_dim, n_actions, batch = 4, 12, 5, 32
    obs = torch.rand(n, batch, obs_dim)
    obs[..., 8:] = 0.0  # the grid's resource flags are mostly 0: their first-layer weights get no gradient
    actions = torch.randint(0, n_actions, (n, batch, 1))
    targets = torch.randn(batch) * 10
    if kind == "batched":
        net = BatchedQNetwork(n, obs_dim, n_actions, 128)
        optimizers = [torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)]

        def q_taken():
            return net(obs).gather(2, actions)[..., 0]

    else:
        nets = [
            nn.Sequential(nn.Linear(obs_dim, 128), nn.ReLU(), nn.Linear(128, 128), nn.ReLU(), nn.Linear(128, n_actions))
            for _ in range(n)
        ]
        optimizers = [torch.optim.Adam(m.parameters(), lr=1e-3) for m in nets]

        def q_taken():
            return torch.stack([m(obs[k]).gather(1, actions[k])[:, 0] for k, m in enumerate(nets)])

    def step():
        loss = ((q_taken().sum(0) - targets) ** 2).mean()
        for opt in optimizers:
            opt.zero_grad()
        loss.backward()
        for opt in optimizers:
            opt.step()

    for _ in range(1000):  # by then Adam's momentum of the zero-gradient weights (0.9^t) is denormal
        step()
    start = time.process_time()
    for _ in range(steps):
        step()
    return (time.process_time() - start) / steps * 1e6


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2000, help="episodes per timed run (default 2000)")
    parser.add_argument("--steps", type=int, default=2000, help="gradient steps per micro-benchmark")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    args = parser.parse_args()
    if args.episodes < 4 or args.steps < 1:
        print("error: --episodes must be at least 4 and --steps positive", file=sys.stderr)
        sys.exit(2)
    torch.set_num_threads(1)

    print(
        f"Part 1: real runs of {args.episodes} episodes (1 torch thread each), "
        + ("the default schedule" if args.episodes == DEFAULT_EPISODES else f"extrapolated to {DEFAULT_EPISODES}")
    )
    header = f"{'method':8s} {'episodes/s':>10s} {'steps/s':>8s} {'env':>6s} {'eval':>6s} {'act+learn':>9s}"
    print(header + f" {'wall s':>7s} {'est. 20000-episode wall':>24s}")
    with tempfile.TemporaryDirectory() as workdir:
        for method in args.methods:
            s = time_script(method, args.episodes, workdir)
            wall, split = s["wall_time_s"], s["split"]
            share = {k: 100 * split[f"{k}_s"] / wall for k in ("env", "eval", "rest")}
            estimate = wall * DEFAULT_EPISODES / args.episodes
            print(
                f"{method:8s} {args.episodes / wall:10.1f} {s['global_step'] / wall:8.0f} {share['env']:5.1f}%"
                f" {share['eval']:5.1f}% {share['rest']:8.1f}% {wall:7.1f}"
                f" {estimate / 60:17.1f} min{'' if args.episodes == DEFAULT_EPISODES else ' (est.)'}"
            )
            print(f"{'':8s} (process incl. start-up: {s['process_wall_s']:.1f} s, {s['global_step']} env steps)")

    print(f"\nPart 2: one gradient step, 4 agents x batch 32, 2x128 MLPs (CPU time, mean of {args.steps})")
    results = {}
    for kind in ("batched", "separate"):
        for flush in (True, False):
            results[kind, flush] = train_step_us(kind, flush, args.steps)
            label = f"{kind} {'(bmm, fused Adam)' if kind == 'batched' else '(4 MLPs, 4 Adams)'}"
            print(f"{label:32s} flush denormals {'on ' if flush else 'off'}: {results[kind, flush]:7.0f} us")
    torch.set_flush_denormal(True)
    print(
        f"batched vs separate: {results['separate', True] / results['batched', True]:.2f}x faster;"
        f" flushing denormals (batched): {results['batched', False] / results['batched', True]:.2f}x faster"
    )
