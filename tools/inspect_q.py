"""What a Q-Functionals checkpoint believes, next to what its agents were paid.

On the latest transitions in the checkpoint's replay memory, per agent: the mean Q of the actions taken, the
mean max over sampled actions (online and target network) and how hard the greedy action pushes (mean |a|),
beside the mean reward of those transitions and the return of an episode paid that much at every step. A Q far
above that return is the overestimation that made the long CA-MQF run diverge (README, "A longer run").

    python tools/inspect_q.py runs/ant_long__ca-mqf__1/checkpoint.pt
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import numpy as np
import torch
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import experiment  # noqa: E402
import iqf_mqf_ca  # noqa: E402
from iqf_mqf_ca import Args as QFArgs  # noqa: E402
from iqf_mqf_ca import Basis, StackedQFunctionals, greedy_actions, max_q  # noqa: E402


@dataclass
class Args:
    checkpoint: tyro.conf.Positional[str]
    """an iqf_mqf_ca.py checkpoint.pt or malfunction.pt (a model.pt holds no replay memory)"""
    last: int = 2000
    """use this many of the latest transitions in the replay memory"""
    n_action_samples: int = 1000
    """uniformly sampled actions for the max and the greedy action"""
    seed: int = 0
    """seed of the action samples"""


def load(path: str) -> tuple[dict, QFArgs]:
    """An iqf_mqf_ca.py checkpoint.pt or malfunction.pt (weights only: never runs code) and its run's options;
    ValueError if it is anything else or lacks a part this tool reads."""
    ckpt = experiment.load_checkpoint(path, iqf_mqf_ca.SCRIPT, iqf_mqf_ca.CHECKPOINT_FORMAT, needs=("args", "nets"))
    if not isinstance(ckpt.get("memory"), dict):
        need = "needs a checkpoint.pt or malfunction.pt of the run (--keep-checkpoint keeps the last one)"
        raise ValueError(f"{path} holds no replay memory (a model.pt?): inspect_q {need}")
    missing = [f"memory.{k}" for k in ("obs", "actions", "rewards", "pos") if k not in ckpt["memory"]]
    nets, loop = (part if isinstance(part, dict) else {} for part in (ckpt["nets"], ckpt.get("loop")))
    missing += [f"nets.{k}" for k in ("qf", "target") if k not in nets] + ["loop.episode"] * ("episode" not in loop)
    if missing:
        raise ValueError(f"{path} lacks {', '.join(missing)}: not a whole {iqf_mqf_ca.SCRIPT} checkpoint")
    try:
        return ckpt, QFArgs(**ckpt["args"])
    except TypeError as e:
        raise ValueError(f"{path}: its args are not {iqf_mqf_ca.SCRIPT}'s options ({e})") from None


@torch.no_grad()
def inspect(args: Args) -> dict:
    if args.last < 1 or args.n_action_samples < 1:
        raise ValueError("--last and --n-action-samples must be >= 1")
    ckpt, run = load(args.checkpoint)
    memory = ckpt["memory"]
    n_agents, size, obs_dim = memory["obs"].shape
    act_dim = memory["actions"].shape[-1]
    idx = torch.as_tensor((memory["pos"] - 1 - np.arange(min(args.last, size))) % size)  # newest first: a ring
    obs, actions = memory["obs"][:, idx], memory["actions"][:, idx]
    basis = Basis(run.basis, act_dim, run.rank)
    nets = {}
    for k in ("qf", "target"):
        nets[k] = StackedQFunctionals(n_agents, obs_dim, basis.n_features, run.hidden_size)
        try:
            nets[k].load_state_dict(ckpt["nets"][k])
        except RuntimeError as e:  # missing or misshapen tensors
            message = " ".join(str(e).split())[:300]
            raise ValueError(f"{args.checkpoint}: the saved {k} network does not fit its options: {message}") from None
    samples = torch.empty(args.n_action_samples, act_dim).uniform_(
        -1, 1, generator=torch.Generator().manual_seed(args.seed)
    )
    coeffs = nets["qf"](obs)
    reward = float(memory["rewards"][idx].mean())
    gamma, horizon = run.gamma, run.max_episode_steps
    return {
        "episode": ckpt["loop"]["episode"],
        "n_transitions": len(idx),
        "mean_reward": reward,
        "constant_reward_return": reward * (1 - gamma**horizon) / (1 - gamma),
        "q_taken": (coeffs * basis(actions)).sum(-1).mean(1).tolist(),
        "max_q": max_q(coeffs, samples, basis).mean(1).tolist(),
        "target_max_q": max_q(nets["target"](obs), samples, basis).mean(1).tolist(),
        "greedy_abs_action": greedy_actions(coeffs, samples, basis).abs().mean((1, 2)).tolist(),
    }


def main(args: Args) -> None:
    """Print inspect's numbers: the latest transitions' rewards, then each agent's Q values."""
    r = inspect(args)
    print(
        f"episode {r['episode']}, the latest {r['n_transitions']} transitions: mean reward {r['mean_reward']:.3f} "
        f"per step; an episode paid that every step returns {r['constant_reward_return']:.1f} (discounted)"
    )
    print("agent    Q(taken)   max Q   target max Q   greedy |a|")
    for j in range(len(r["q_taken"])):
        q = f"{r['q_taken'][j]:>11.1f} {r['max_q'][j]:>7.1f} {r['target_max_q'][j]:>14.1f}"
        print(f"{j:>5} {q} {r['greedy_abs_action'][j]:>12.2f}")


if __name__ == "__main__":
    import cli  # tools/cli.py, beside this file

    torch.set_num_threads(1)  # one small forward at a time: a second thread only waits
    cli.run(main, Args)
