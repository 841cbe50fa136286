"""Ant training speed: env steps/s of a real training run (acting + learning), split into env / the rest.

Each entry of SCRIPTS is run under bench/timed_run.py for a short budget (a few hundred learning updates
after a short warm-up, evaluation nearly off): "env" is env.step, "act+learn" choosing the actions (network
forward + exploration), the replay sampling, update and target update (every 10 env steps, batch 512, as in
the paper) and logging. To add a script, add an entry to SCRIPTS: it only needs the shared experiment shell.
The machine may be shared and noisy, so compare entries measured side by side in one run.

    python bench/bench_continuous.py                       # CA-MQF with the defaults, 1 torch thread
    python bench/bench_continuous.py --which ca-mqf iqf --threads 1 2 --episodes 60
    python bench/bench_continuous.py --random-baseline 200 # random policy's return and origin distance
    python bench/bench_continuous.py --which mqf --threads 1 2 --precision fp32 bf16   # bf16 matmul ceiling too

For the Q-Functionals it also prints the matmul ceiling: the env steps/s that learning alone would allow
if every update ran at the batched-matmul rate measured here (one update of four 3x256 Q-Functionals on a
batch of 512 is about 2.4 GFLOP, one update every 10 env steps), and each run's SPS as a share of it.
--precision bf16 measures that matmul in bfloat16 too, on its own: the scripts always train in fp32 (their
--bf16 option was removed with the ablation-only switches), so the runs are fp32 whatever --precision says.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

SCRIPTS = {
    "ca-mqf": ["iqf_mqf_ca.py", "--algo", "ca-mqf"],
    "mqf": ["iqf_mqf_ca.py", "--algo", "mqf"],
    "iqf": ["iqf_mqf_ca.py", "--algo", "iqf"],
    "maddpg": ["maddpg.py"],
}


def bench_script(name: str, episodes: int, learning_starts: int, threads: int, extra: list[str]) -> dict:
    """Run one short training under bench/timed_run.py and return its split; the run directory is thrown away."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, os.path.join(ROOT, "bench", "timed_run.py"), "split.json", *SCRIPTS[name]]
        cmd += ["--total-episodes", str(episodes), "--malfunction-episode", str(episodes // 2)]
        cmd += ["--learning-starts", str(learning_starts), "--eval-every", str(episodes), "--eval-episodes", "1"]
        cmd += ["--test-episodes", "1", "--checkpoint-every", "0", "--log-every", str(episodes)]
        cmd += ["--torch-threads", str(threads), "--run-name", "bench", *extra]
        subprocess.run(cmd, cwd=tmp, check=True, stdout=subprocess.DEVNULL)
        with open(os.path.join(tmp, "split.json")) as f:
            split = json.load(f)
    steps, updates = split["summary"]["global_step"], split["summary"]["n_updates"]
    return {
        "sps": steps / (split["wall_s"] - split["eval_s"]),  # env steps per second of training (warm-up included)
        "env_ms": 1e3 * split["env_s"] / steps,
        "rest_ms": 1e3 * split["rest_s"] / steps,  # acting, learning and logging, per env step
        "steps": steps,
        "updates": updates,
    }


def qf_update_flop(
    obs_dim: int = 42,
    hidden: int = 256,
    n_features: int = 6,
    batch: int = 512,
    n_agents: int = 4,
    n_samples: int = 1000,
) -> float:
    """FLOP of one QF learning update: online forward + backward (2x forward) on obs, target forward on
    next_obs, and the max over the sampled actions' values."""
    sizes = [obs_dim, hidden, hidden, hidden, n_features]
    forward = 2 * n_agents * batch * sum(a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    return 4 * forward + 2 * n_agents * batch * n_samples * n_features


def matmul_rate(threads: int, bf16: bool, repeats: int = 200) -> float:
    """FLOP/s of the QF hidden layer's batched product (4 x 512x256 @ 256x256) at this precision."""
    import time

    import torch

    torch.set_num_threads(threads)
    dtype = torch.bfloat16 if bf16 else torch.float32
    x, w, b = (
        torch.randn(4, 512, 256, dtype=dtype),
        torch.randn(4, 256, 256, dtype=dtype),
        torch.randn(4, 1, 256, dtype=dtype),
    )
    for _ in range(20):
        torch.baddbmm(b, x, w)
    tick = time.perf_counter()
    for _ in range(repeats):
        torch.baddbmm(b, x, w)
    return repeats * 2 * 4 * 512 * 256 * 256 / (time.perf_counter() - tick)


def random_baseline(episodes: int) -> dict:
    """Uniformly random actions on the Ant, evaluated like the scripts' greedy evaluation."""
    import numpy as np

    from envs import make_ant

    env, rng = make_ant(), np.random.default_rng(0)
    returns, distances, flips = [], [], []
    for k in range(episodes):
        env.reset(seed=k)
        ep_return, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, (env.n_agents, env.act_dim)))
            ep_return, done = ep_return + reward, terminated or truncated
        returns.append(ep_return)
        distances.append(info["distance_from_origin"])
        flips.append(info["upside_down"])
    return {
        "team_return": float(np.mean(returns)),
        "team_return_std": float(np.std(returns)),
        "origin_distance": float(np.mean(distances)),
        "upside_down_share": float(np.mean(flips)),
    }


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--which", nargs="+", default=["ca-mqf"], choices=sorted(SCRIPTS))
    p.add_argument("--threads", nargs="+", type=int, default=[1], help="torch threads to compare")
    p.add_argument(
        "--precision",
        nargs="+",
        default=["fp32"],
        choices=["fp32", "bf16"],
        help="the matmul ceiling's precisions (bf16: the batched matmul alone; the runs are fp32)",
    )
    p.add_argument("--episodes", type=int, default=40, help="100-step episodes per measurement")
    p.add_argument("--learning-starts", type=int, default=600, help="warm-up steps (not timed)")
    p.add_argument("--extra", default="", help="more options for the scripts, e.g. '--n-action-samples 100'")
    p.add_argument("--random-baseline", type=int, default=0, help="only measure a random policy, N episodes")
    args = p.parse_args()
    if args.random_baseline:
        print(json.dumps(random_baseline(args.random_baseline)))
        sys.exit(0)
    ceiling = {}
    for threads in args.threads:
        for precision in args.precision:
            rate = matmul_rate(threads, precision == "bf16")
            ceiling[threads, precision] = 10 * rate / qf_update_flop()  # 10 env steps per update
            print(
                f"matmul {precision} {threads} thread(s): {rate / 1e9:.0f} GFLOP/s -> QF ceiling "
                f"{ceiling[threads, precision]:.0f} env steps/s",
                flush=True,
            )
    print(
        f"{'script':8s} {'threads':>7s} {'prec':>5s} {'SPS':>6s} {'of ceiling':>10s} {'env ms':>7s} "
        f"{'act+learn ms':>12s}"
    )
    fp32_ceiling = ceiling.get((1, "fp32"), ceiling[next(iter(ceiling))])
    for name in args.which:
        for threads in args.threads:
            r = bench_script(name, args.episodes, args.learning_starts, threads, args.extra.split())
            share = f"{r['sps'] / fp32_ceiling:.0%}" if name != "maddpg" else "—"
            row = f"{name:8s} {threads:7d} {'fp32':>5s} {r['sps']:6.0f} {share:>10s} {r['env_ms']:7.3f}"
            print(f"{row} {r['rest_ms']:12.3f}", flush=True)
    print("'of ceiling': SPS / the fp32 1-thread matmul ceiling above")
    print("ms per env step (the warm-up included): env = env.step, act+learn = choosing actions (greedy of N")
    print("samples + noise), the update every 10 steps (sampling, TD loss, Adam, soft target) and logging")
