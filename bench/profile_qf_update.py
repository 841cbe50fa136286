"""Where one Q-Functionals update (and one greedy action) spends its time: torch.profiler's table of the ops.

    python bench/profile_qf_update.py            # MQF's update as iqf_mqf_ca.py runs it, 1 thread
    python bench/profile_qf_update.py --updates 20 --rows 12

It builds the script's networks and runs the script's own functions (next_value's top-mean target over 1000
sampled actions, td_terms, the Huber td_loss, fused Adam, the soft target update) on a random batch of the
Ant's shapes (4 agents, batch 512, obs 27, 2-D actions, a rank-2 polynomial basis), then prints: the update's
time and FLOP rate beside the batched-matmul rate of its hidden layer (bench_continuous.py's ceiling), the
greedy action's time (iqf_mqf_ca.act, called at every env step), and the op table of the update.
"""

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench_continuous import matmul_rate, qf_update_flop  # noqa: E402

import iqf_mqf_ca as qf_script  # noqa: E402

AGENTS, OBS, ACT, BATCH, SAMPLES, HIDDEN = 4, 27, 2, 512, 1000, 256


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--updates", type=int, default=10, help="updates profiled (after 5 warm-up ones)")
    parser.add_argument("--rows", type=int, default=10, help="ops in the table")
    a = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    basis = qf_script.Basis("polynomial", ACT, 2)
    qf = qf_script.StackedQFunctionals(AGENTS, OBS, basis.n_features, HIDDEN)
    target = qf_script.StackedQFunctionals(AGENTS, OBS, basis.n_features, HIDDEN)
    target.load_state_dict(qf.state_dict())
    optimizer = torch.optim.Adam(qf.parameters(), lr=1e-3, fused=True)
    b = {"obs": torch.randn(AGENTS, BATCH, OBS), "next_obs": torch.randn(AGENTS, BATCH, OBS)}
    b |= {
        "actions": torch.rand(AGENTS, BATCH, ACT) * 2 - 1,
        "rewards": torch.randn(BATCH),
        "terminated": torch.zeros(BATCH),
    }
    mixing = torch.ones(AGENTS)  # MQF

    def update():  # iqf_mqf_ca.py's learning step
        with torch.no_grad():
            samples = torch.empty(SAMPLES, ACT).uniform_(-1, 1)
            next_v = qf_script.next_value(target(b["next_obs"]), samples, basis, "top-mean", 0.01)
        q_taken = (qf(b["obs"]) * basis(b["actions"])).sum(-1)
        q, y = qf_script.td_terms(q_taken, next_v, b["rewards"], b["terminated"], 0.99, mixing)
        loss = qf_script.td_loss(q, y, "huber", 1.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        qf_script.soft_update(target, qf, 0.01)

    for _ in range(5):
        update()
    tick = time.perf_counter()
    for _ in range(a.updates):
        update()
    update_s = (time.perf_counter() - tick) / a.updates
    obs = torch.randn(AGENTS, OBS).numpy()
    tick = time.perf_counter()
    for _ in range(200):
        qf_script.act(qf, basis, obs, SAMPLES)
    act_s = (time.perf_counter() - tick) / 200
    flop, rate = qf_update_flop(obs_dim=OBS, n_features=basis.n_features), matmul_rate(1, False)
    print(f"update: {update_s * 1e3:.1f} ms, {flop / 1e9:.2f} GFLOP, {flop / update_s / 1e9:.1f} GFLOP/s")
    share = flop / update_s / rate
    print(f"the hidden layer's batched matmul: {rate / 1e9:.1f} GFLOP/s; the update runs at {share:.2f} of it")
    per_step = update_s * 100
    print(f"greedy action (every env step): {act_s * 1e3:.2f} ms; the update per env step (1 in 10): {per_step:.1f} ms")
    with torch.profiler.profile() as profile:
        for _ in range(a.updates):
            update()
    print(profile.key_averages().table(sort_by="self_cpu_time_total", row_limit=a.rows))


if __name__ == "__main__":
    main()
