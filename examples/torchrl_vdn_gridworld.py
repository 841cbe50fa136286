"""An outside framework on this repository's grid-world: TorchRL's VDN (QMixerLoss + VDNMixer) through
TorchRL's PettingZooWrapper, with the team reward taken from a relational graph (relational.py), so the
same script trains VDN (--graph vdn) or CA-VDN (--graph green_priority) and breaks green at a chosen frame.

    pip install -r examples/requirements-torchrl.txt     # torchrl + tensordict, next to the pinned torch
    python examples/torchrl_vdn_gridworld.py --frames 25000
    python examples/torchrl_vdn_gridworld.py --graph green_priority --frames 150000 --malfunction-frame 50000

It is an interop example, not one of the reference scripts: TorchRL's learner, replay and collector; this
repository's environment (envs.gridworld_parallel_env) and relational graph (relational.team_reward) only.

Measured on this project's machine (one core, shared with two training runs), seed 0, the first command
(VDN graph, 25000 frames = 1000 episodes, no malfunction): greedy per-agent rewards [6, 6, 6, 5], sum 23
(the optimum is 24), in 177 s; vdn_ca.py runs 1000 episodes in about 13 s (bench/README.md). The
CA-VDN command with a malfunction was not measured.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import MarlGroupMapType
from torchrl.modules import EGreedyModule, MultiAgentMLP, QValueModule, VDNMixer
from torchrl.objectives import QMixerLoss, SoftUpdate, ValueEstimators

import envs
from relational import graph_pair, team_reward

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--graph", default="vdn", help="relational graph: vdn, green_priority, ... (relational.py)")
p.add_argument("--frames", type=int, default=25_000, help="env steps in total (25 per episode)")
p.add_argument("--malfunction-frame", type=int, default=0, help="green fails after this many frames (0: never)")
p.add_argument("--seed", type=int, default=0)
args = p.parse_args()
torch.manual_seed(args.seed)
torch.set_num_threads(1)

pz_env = envs.gridworld_parallel_env()
env = PettingZooWrapper(pz_env, group_map=MarlGroupMapType.ALL_IN_ONE_GROUP, categorical_actions=True, seed=args.seed)
before, after = graph_pair(args.graph, pz_env.possible_agents, "green")
n_agents, n_actions = len(pz_env.possible_agents), pz_env.action_space("green").n

net = MultiAgentMLP(
    n_agent_inputs=pz_env.obs_dim,
    n_agent_outputs=n_actions,
    n_agents=n_agents,
    centralised=False,
    share_params=False,
    depth=2,
    num_cells=128,
)  # the scripts' 2x128
qnet = TensorDictSequential(
    TensorDictModule(net, in_keys=[("agents", "observation")], out_keys=[("agents", "action_value")]),
    QValueModule(
        action_value_key=("agents", "action_value"),
        action_space="categorical",
        out_keys=[("agents", "action"), ("agents", "action_value"), ("agents", "chosen_action_value")],
    ),
)
explore = EGreedyModule(
    env.full_action_spec["agents", "action"],
    eps_init=1.0,
    eps_end=0.05,
    annealing_num_steps=args.frames // 2,
    action_key=("agents", "action"),
)
mixer = TensorDictModule(
    VDNMixer(n_agents=n_agents, device="cpu"),
    in_keys=[("agents", "chosen_action_value")],
    out_keys=["chosen_action_value"],
)
loss = QMixerLoss(qnet, mixer, delay_value=True, action_space="categorical")
loss.set_keys(
    action_value=("agents", "action_value"),
    local_value=("agents", "chosen_action_value"),
    global_value="chosen_action_value",
    action=("agents", "action"),
)
loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
target = SoftUpdate(loss, eps=0.995)
optim = torch.optim.Adam(loss.parameters(), lr=1e-4)  # the grid scripts' learning rate
memory = ReplayBuffer(storage=LazyTensorStorage(100_000), sampler=RandomSampler(), batch_size=128)
collector = Collector(env, TensorDictSequential(qnet, explore), frames_per_batch=250, total_frames=args.frames)


def greedy_team_return() -> list[float]:
    """One greedy episode: each agent's own reward, summed over the episode."""
    with torch.no_grad():
        rollout = env.rollout(25, qnet)
    return rollout["next", "agents", "reward"].sum(0).squeeze(-1).tolist()


start, frames, broken = time.time(), 0, False
for batch in collector:
    frames += batch.numel()
    if args.malfunction_frame and not broken and frames >= args.malfunction_frame:
        pz_env.set_malfunction("green")  # the graph switches with it; epsilon restarts as in the scripts
        explore.eps.fill_(1.0)
        broken = True
    graph = after if broken else before
    # the team reward of the graph: sum_j c_j r_j over the agents' own rewards
    batch["next", "reward"] = team_reward(batch["next", "agents", "reward"].squeeze(-1), graph).unsqueeze(-1)
    memory.extend(batch.reshape(-1))
    for _ in range(25):  # one update per 10 frames, as in vdn_ca.py
        sample = memory.sample()
        optim.zero_grad()
        loss(sample)["loss"].backward()
        optim.step()
        target.step()
    explore.step(batch.numel())
    if frames % 25_000 == 0:
        rewards = greedy_team_return()
        print(
            f"frames {frames} | greedy rewards {[round(r, 1) for r in rewards]} sum {sum(rewards):.1f} | "
            f"{time.time() - start:.0f} s",
            flush=True,
        )
