"""IQF, MQF and CA-MQF: multi-agent Q-Functionals on the multi-agent Ant, with a leg malfunction.

Q-Functionals (Lobel et al., 2023) map an observation to the coefficients of a basis over the agent's own
action, Q(s, a) = coeffs(s) . basis(a), so the values of N sampled actions cost one matrix product.
IQF: every agent learns alone from the team reward. MQF: Q_tot = sum_j Q_j, one TD loss (VDN-style).
CA-MQF: Q_tot = sum_j c_j Q_j with c the relational graph's column sums, switched at the malfunction.

    python iqf_mqf_ca.py --algo ca-mqf                      # the paper's run: 60000 episodes
    python iqf_mqf_ca.py --algo iqf --total-episodes 4000 --malfunction-episode 2000 --test-episodes 500
"""

import atexit
import importlib.util
import itertools
import json
import math
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Literal

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering; must precede the mujoco import

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

from envs import make_ant, save_animation
from relational import graph_pair


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """if toggled, use a GPU when one is present"""
    torch_threads: int = 1
    """CPU threads for torch (1: on the shared 2-core machine 2 threads ran 20x slower, see bench/)"""
    track: bool = False
    """if toggled, track the experiment with Weights and Biases"""
    wandb_project_name: str = "collaborative-adaptation"
    """the wandb project name"""
    wandb_entity: str | None = None
    """the entity (team) of the wandb project"""
    save_model: bool = False
    """if toggled, save the agents' networks to runs/{run_name}/model.pt"""
    capture_video: bool = False
    """if toggled, record the first episode of every evaluation to runs/{run_name}/videos/ep{N}.mp4"""
    run_name: str | None = None
    """the run directory name under runs/ (default: {env_id}__{exp_name}__{seed}__{time})"""
    resume: bool = False
    """if toggled, continue runs/{run_name} from its checkpoint.pt (needs --run-name)"""
    checkpoint_every: int = 1000
    """write runs/{run_name}/checkpoint.pt every this many episodes (0: never)"""
    keep_checkpoint: bool = False
    """if toggled, keep checkpoint.pt when the run completes (it holds the whole replay memory)"""
    malfunction_checkpoint: bool = False
    """if toggled, write runs/{run_name}/malfunction.pt at the malfunction episode, before the leg fails"""
    branch_from: str | None = None
    """a malfunction.pt to start from: reuse its pre-malfunction training and change only what happens
    after (--algo mqf/ca-mqf, --relational-graph, --malfunction-mode/-agent, --total-episodes)"""

    # Environment and experiment
    scenario: str = "Ant"
    """the MaMuJoCo scenario"""
    agent_conf: str = "4x2"
    """the MaMuJoCo agent configuration (4x2: one agent per leg)"""
    agent_obsk: int = 1
    """observation depth of each agent (joints this many hops away are observed)"""
    max_episode_steps: int = 100
    """steps per episode (truncation; the paper's 100)"""
    total_episodes: int = 60000
    """training episodes in total"""
    malfunction_episode: int = 30000
    """the malfunction starts after this many training episodes"""
    malfunction_agent: str = "agent_1"
    """the agent whose leg fails [inferred]"""
    malfunction_mode: str = "zero"
    """zero: the leg's torques are zero (the authors' code); lock: its joints are held where they were"""
    eval_every: int = 1000
    """greedy evaluation every this many training episodes"""
    eval_episodes: int = 100
    """episodes per greedy evaluation"""
    test_episodes: int = 10000
    """greedy episodes of the final test, before the malfunction and at the end (the paper's 10000)"""
    log_every: int = 100
    """print a progress line every this many episodes"""

    # Algorithm specific arguments
    algo: str = "ca-mqf"
    """iqf | mqf | ca-mqf"""
    relational_graph: str = "drop_malfunctioning"
    """relational graph of CA-MQF: a relational.py preset, a 'BEFORE|AFTER' edge list or a .json file"""
    basis: str = "polynomial"
    """action basis: polynomial | legendre | fourier"""
    rank: int = 2
    """highest total degree of the basis terms"""
    n_action_samples: int = 1000
    """uniformly sampled actions among which the greedy action and the target's max are taken"""
    hidden_size: int = 256
    """units in each of the three tanh hidden layers"""
    learning_rate: float = 1e-3
    """the learning rate of the Adam optimizer [inferred]"""
    gamma: float = 0.99
    """the discount factor gamma"""
    buffer_size: int = 500_000
    """the replay memory size (transitions)"""
    batch_size: int = 512
    """the batch size of a learning update"""
    train_frequency: int = 10
    """env steps between learning updates"""
    learning_starts: int = 10_000
    """env steps of uniformly random actions before learning starts [inferred]"""
    tau: float = 0.01
    """soft target update rate, applied as --tau-per says (the paper's 0.01)"""
    tau_per: Literal["env-step", "update"] = "update"
    """where --tau applies: update (the authors' code: once per learning update) or env-step (the paper's
    text, "at each time-step": 10x faster here, and MQF's Q diverged with it: docs/continuous.md)"""
    tau_every_step: bool = False
    """with --tau-per env-step: if toggled, soft-update the target every env step; else once per update with
    the compounded rate 1-(1-tau)^train_frequency (the same result: the online net only changes at updates)"""
    td_loss: Literal["squared", "huber"] = "huber"
    """TD loss: huber with --huber-delta (the authors' code: smooth L1, delta 1) or squared (the paper's
    text); Huber with --tau-per update was the stable pair in the ablation (docs/continuous.md)"""
    huber_delta: float = 1.0
    """the Huber loss's delta: quadratic for |TD error| <= delta, linear beyond"""
    max_grad_norm: float | None = None
    """clip each update's gradient to this global norm (None: no clipping, as in the paper and the authors' code)"""
    target_value: Literal["max", "double", "top-mean"] = "max"
    """the next state's value: max of the target net over the sampled actions (the paper); double: the target
    net's value at the online net's best sample; top-mean: the mean of the target's top --top-fraction"""
    top_fraction: float = 0.01
    """with --target-value top-mean: the share of sampled actions averaged (the authors' quantile: 1%)"""
    replay_action: Literal["chosen", "executed"] = "chosen"
    """the failed leg's action in the replay: the one the policy chose, or the one executed (zero torque, as
    the authors' code stores)"""
    exploration_noise: float = 0.05
    """standard deviation of the Gaussian noise added to the greedy action"""
    bf16: bool = False
    """if toggled, run the learning update's network passes in bfloat16 autocast (faster on CPUs with bf16
    units, see bench/; other numbers than fp32, so not the default)"""


METHODS = {"iqf": "IQF", "mqf": "MQF", "ca-mqf": "CA-MQF"}
BASES = ("polynomial", "legendre", "fourier")
POSITIVE = ("rank", "n_action_samples", "hidden_size", "batch_size", "train_frequency", "total_episodes")
POSITIVE += ("eval_every", "eval_episodes", "test_episodes", "log_every", "torch_threads")
# Options a resumed run may change; any other must match the checkpoint's.
RESUMABLE_CHANGES = {
    "resume",
    "cuda",
    "torch_threads",
    "track",
    "wandb_project_name",
    "wandb_entity",
    "log_every",
}
RESUMABLE_CHANGES |= {"save_model", "capture_video", "checkpoint_every", "total_episodes", "keep_checkpoint"}
# Options a branch from a malfunction.pt may change besides those: what happens after the malfunction.
BRANCH_CHANGES = {"algo", "relational_graph", "malfunction_mode", "malfunction_agent", "branch_from"}
BRANCH_CHANGES |= {"malfunction_checkpoint", "replay_action", "run_name", "exp_name"}
SCRIPT = os.path.basename(__file__)
CHECKPOINT_FORMAT = 2  # 2: weights-only (the replay as tensors); a checkpoint of another format is refused


def check_args(args: Args) -> None:
    if args.algo not in METHODS:
        raise ValueError(f"unknown --algo {args.algo!r} (choose from {', '.join(METHODS)})")
    if args.basis not in BASES:
        raise ValueError(f"unknown --basis {args.basis!r} (choose from {', '.join(BASES)})")
    if args.malfunction_mode not in ("zero", "lock"):
        raise ValueError(f"unknown --malfunction-mode {args.malfunction_mode!r} (choose zero or lock)")
    for name in POSITIVE:
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not 0 < args.malfunction_episode < args.total_episodes:
        raise ValueError(
            f"--malfunction-episode must lie in (0, --total-episodes), got {args.malfunction_episode}"
        )
    if args.buffer_size < args.batch_size:
        raise ValueError(f"--buffer-size {args.buffer_size} is smaller than --batch-size {args.batch_size}")
    if not (0 < args.tau <= 1 and 0 <= args.gamma <= 1 and args.learning_rate > 0):
        raise ValueError("need 0 < --tau <= 1, 0 <= --gamma <= 1 and --learning-rate > 0")
    if args.exploration_noise < 0:
        raise ValueError(f"--exploration-noise must be >= 0, got {args.exploration_noise}")
    if args.resume and not args.run_name:
        raise ValueError("--resume needs --run-name (the run directory to continue)")
    if args.track and importlib.util.find_spec("wandb") is None:
        raise ValueError("--track needs wandb (pip install wandb)")
    if args.huber_delta <= 0:
        raise ValueError(f"--huber-delta must be > 0, got {args.huber_delta}")
    if args.max_grad_norm is not None and args.max_grad_norm <= 0:
        raise ValueError(f"--max-grad-norm must be > 0 (or None for no clipping), got {args.max_grad_norm}")
    if not 0 < args.top_fraction <= 1:
        raise ValueError(f"--top-fraction must lie in (0, 1], got {args.top_fraction}")
    if args.tau_every_step and args.tau_per == "update":
        raise ValueError("--tau-every-step applies to --tau-per env-step only")


def make_env(args: Args, render_mode: str | None = None):
    return make_ant(
        scenario=args.scenario,
        agent_conf=args.agent_conf,
        agent_obsk=args.agent_obsk,
        max_episode_steps=args.max_episode_steps,
        render_mode=render_mode,
    )


def episode_seed(seed: int, stream: int, index: int) -> int:
    """Every episode gets its own env seed, so the env's RNG never needs checkpointing."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1)[0])


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    for t, p in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(p, tau)


class ReplayMemory:
    """Preallocated joint transitions, agent-major, so one shared index set gives (n_agents, B, ...)."""

    def __init__(self, capacity: int, n_agents: int, obs_dim: int, act_dim: int):
        self.capacity, self.pos, self.size = capacity, 0, 0
        self.obs = np.zeros((n_agents, capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((n_agents, capacity, obs_dim), np.float32)
        self.actions = np.zeros((n_agents, capacity, act_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)

    def add(self, obs, actions, reward, next_obs, terminated) -> None:
        i = self.pos
        self.obs[:, i], self.actions[:, i], self.next_obs[:, i] = obs, actions, next_obs
        self.rewards[i], self.terminated[i] = reward, terminated
        self.pos, self.size = (i + 1) % self.capacity, min(self.size + 1, self.capacity)

    def batch(self, idx: np.ndarray, device) -> dict[str, torch.Tensor]:
        """The transitions at idx, the same time steps for every agent."""
        parts = {"obs": self.obs[:, idx], "actions": self.actions[:, idx], "rewards": self.rewards[idx]}
        parts |= {"next_obs": self.next_obs[:, idx], "terminated": self.terminated[idx]}
        return {k: torch.from_numpy(v).to(device) for k, v in parts.items()}

    def state_dict(self) -> dict:
        """Tensors (copies), so a checkpoint loads with torch.load(weights_only=True)."""
        n = self.size
        arrays = {k: getattr(self, k)[..., :n, :] for k in ("obs", "next_obs", "actions")}
        arrays |= {"rewards": self.rewards[:n], "terminated": self.terminated[:n]}
        return {k: torch.tensor(v) for k, v in arrays.items()} | {"pos": self.pos}

    def load_state_dict(self, state: dict) -> None:
        n = len(state["rewards"])
        for k in ("obs", "next_obs", "actions"):
            getattr(self, k)[:, :n] = np.asarray(state[k])
        self.rewards[:n], self.terminated[:n] = np.asarray(state["rewards"]), np.asarray(state["terminated"])
        self.size, self.pos = n, state["pos"]


def evaluate(env, act, n_episodes: int, seed: int, stream: int, frames: list | None = None) -> dict:
    """Greedy episodes on fixed seeds: mean/std team return, mean final origin distance, first trajectory."""
    returns, distances, trajectory = [], [], []
    for k in range(n_episodes):
        obs, _ = env.reset(seed=episode_seed(seed, stream, k))
        if frames is not None:
            frames.append(env.render())
        ep_return, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            ep_return, done = ep_return + reward, terminated or truncated
            if k == 0:
                trajectory.append([round(float(info["x"]), 4), round(float(info["y"]), 4)])
            if frames is not None:
                frames.append(env.render())
        returns.append(ep_return)
        distances.append(float(info["distance_from_origin"]))
    return {
        "team_return": float(np.mean(returns)),
        "team_return_std": float(np.std(returns)),
        "origin_distance": float(np.mean(distances)),
        "n_episodes": n_episodes,
        "trajectory": trajectory,
    }


def save_checkpoint(path: str, state: dict) -> None:
    torch.save(state, path + ".tmp")
    os.replace(path + ".tmp", path)  # atomic: an interrupted save leaves the previous checkpoint intact


STOP = threading.Event()  # set by SIGTERM or Ctrl-C: checkpoint at the end of the episode, then exit


def request_stop(signum, frame) -> None:
    STOP.set()
    signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C stops at once


def provenance() -> dict:
    """Where a run came from: the code's git commit (dirty: with uncommitted changes), Python, the platform
    and the package versions (written into config.json)."""
    from importlib.metadata import PackageNotFoundError, version

    git = ["git", "-C", os.path.dirname(os.path.abspath(__file__))]
    try:
        commit = subprocess.run(
            [*git, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        ).stdout
        status = subprocess.run(
            [*git, "status", "--porcelain"], capture_output=True, text=True, timeout=10
        ).stdout
    except (OSError, subprocess.SubprocessError):
        commit, status = "", ""
    packages = {}
    for name in ("torch", "numpy", "mujoco", "gymnasium", "gymnasium-robotics", "pettingzoo", "tyro"):
        try:
            packages[name] = version(name)
        except PackageNotFoundError:
            packages[name] = None
    return {"git_commit": commit.strip() or None, "git_dirty": bool(status.strip()) if commit.strip() else None,
            "python": platform.python_version(), "platform": platform.platform(), "packages": packages}  # fmt: skip


def take_lock(run_dir: str) -> None:
    """One writer per run folder: runs/<run>/lock holds its pid; a live holder is refused, the lock of a
    process that is gone is taken over, and it is removed at exit."""
    path = os.path.join(run_dir, "lock")
    os.makedirs(run_dir, exist_ok=True)
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            with open(path) as f:
                holder = f.read().strip()
            try:
                os.kill(int(holder), 0)  # signal 0 only asks whether the process exists
                alive = int(holder) != os.getpid()
            except (ValueError, ProcessLookupError):
                alive = False
            except PermissionError:  # it exists, under another user
                alive = True
            if alive:
                raise ValueError(f"{run_dir} is in use by process {holder} (its lock: {path})") from None
            os.remove(path)
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    atexit.register(
        lambda: os.path.exists(path) and open(path).read() == str(os.getpid()) and os.remove(path)
    )


def load_checkpoint(path: str) -> dict:
    """A checkpoint of this script and format; weights_only=True: loading never runs code from the file."""
    if not os.path.isfile(path):
        raise ValueError(f"no checkpoint to resume from at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        reason = f"{type(e).__name__}; only weights-only files are read"
        raise ValueError(f"corrupt checkpoint {path} ({reason}); nothing was modified") from None
    if not isinstance(ckpt, dict) or ckpt.get("script") != SCRIPT:
        script = ckpt.get("script", "unknown") if isinstance(ckpt, dict) else "unknown"
        raise ValueError(f"{path} was not written by {SCRIPT} (script: {script})")
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} has checkpoint format {ckpt.get('format', 1)}, this {SCRIPT} reads format "
                         f"{CHECKPOINT_FORMAT}; continue it with the version that wrote it")  # fmt: skip
    return ckpt


def differing_options(saved: dict, args: Args, allowed: set) -> str:
    """'--a 1 (saved 2), ...' for the options that differ from the checkpoint's and may not."""
    keys = [k for k, v in saved.items() if k not in allowed and hasattr(args, k) and getattr(args, k) != v]
    return ", ".join(f"--{k.replace('_', '-')} {getattr(args, k)} (saved: {saved[k]})" for k in keys)


def check_branch(ckpt: dict, path: str, args: Args) -> None:
    """A branch starts from this script's pre-malfunction checkpoint with the same training options."""
    if "joint_angles" not in ckpt:
        when = "after the malfunction" if ckpt.get("malfunction", True) else "before the malfunction"
        raise ValueError(f"{path} is a checkpoint of episode {ckpt['episode']}, {when}; branch from a "
                         "malfunction.pt (written by --malfunction-checkpoint)")  # fmt: skip
    if (ckpt["args"]["algo"] == "iqf") != (args.algo == "iqf"):
        raise ValueError("a branch may switch between mqf and ca-mqf only (IQF trains differently before)")
    if differ := differing_options(ckpt["args"], args, RESUMABLE_CHANGES | BRANCH_CHANGES):
        raise ValueError(f"a branch must train as its checkpoint did; differing: {differ}")


# ALGO LOGIC: the action basis, the agents' Q-Functionals, their greedy action and the TD loss.
def multi_indices(act_dim: int, rank: int) -> np.ndarray:
    """All exponent vectors p with sum(p) <= rank, by total degree: (0,0) (1,0) (0,1) (2,0) (1,1) (0,2)."""
    terms = [p for p in itertools.product(range(rank + 1), repeat=act_dim) if sum(p) <= rank]
    return np.array(sorted(terms, key=lambda p: (sum(p), [-e for e in p])), dtype=np.int64)


class Basis(nn.Module):
    """Features of actions a in [-1, 1]^d: products of 1-D terms (a_i^p_i or Legendre P_p_i(a_i)) for
    polynomial/legendre; cos and sin of (pi/2) p.a for fourier (the sine of p = 0 is zero and dropped).
    Each term is scaled by 1/|p|^2 (|p|^2 = sum p_i^2, taken as 1 for p = 0) so high orders learn slower."""

    def __init__(self, kind: str, act_dim: int, rank: int):
        super().__init__()
        self.kind, self.rank = kind, rank
        p = torch.as_tensor(multi_indices(act_dim, rank))
        scale = 1.0 / (p**2).sum(1).clamp(min=1).float()
        if kind == "fourier":
            scale = torch.cat([scale, scale[1:]])
        self.register_buffer("exponents", p)
        self.register_buffer("scale", scale)
        self.register_buffer("frequencies", (math.pi / 2) * p.T.float())  # fourier: theta = (pi/2) p.a
        # polynomial/legendre: where term k's factor for dimension i sits in the flattened 1-D table
        self.register_buffer("table_index", (torch.arange(act_dim) * (rank + 1) + p).flatten())
        self.n_features = len(scale)

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        if self.kind == "fourier":
            theta = a @ self.frequencies
            return torch.cat([torch.cos(theta), torch.sin(theta[..., 1:])], -1) * self.scale
        table = [torch.ones_like(a), a]  # 1-D terms of degree 0..rank of every action dimension
        for k in range(1, self.rank):
            if self.kind == "polynomial":
                table.append(table[-1] * a)
            else:  # Bonnet's recursion: (k+1) P_{k+1} = (2k+1) a P_k - k P_{k-1}
                table.append(((2 * k + 1) * a * table[-1] - k * table[-2]) / (k + 1))
        table = torch.stack(table, -1).flatten(-2)  # (..., act_dim * (rank + 1))
        factors = table[..., self.table_index].unflatten(-1, (-1, a.shape[-1]))  # (..., K, act_dim)
        return factors.prod(-1) * self.scale


class StackedQFunctionals(nn.Module):
    """One 3x256 tanh MLP per agent, observation -> basis coefficients, all agents in one batched matmul."""

    def __init__(self, n_agents: int, obs_dim: int, n_features: int, hidden: int):
        super().__init__()
        sizes = [obs_dim, hidden, hidden, hidden, n_features]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1 / math.sqrt(fan_in)  # nn.Linear's default initialisation, per agent
            self.weights.append(nn.Parameter(torch.empty(n_agents, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n_agents, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (n_agents, B, obs_dim) -> coefficients (n_agents, B, n_features)."""
        x = obs
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if k < len(self.weights) - 1:
                x = torch.tanh(x)
        return x


def greedy_actions(coeffs: torch.Tensor, samples: torch.Tensor, basis: Basis) -> torch.Tensor:
    """The best of the sampled actions (N, act_dim) for every coefficient row (n_agents, B, K)."""
    return samples[(coeffs @ basis(samples).T).argmax(-1)]


def max_q(coeffs: torch.Tensor, samples: torch.Tensor, basis: Basis) -> torch.Tensor:
    """max over the sampled actions of Q, (n_agents, B)."""
    return (coeffs @ basis(samples).T).amax(-1)


def target_rate(tau: float, tau_per: str, train_frequency: int) -> float:
    """The soft-update rate per learning update: tau (--tau-per update, the authors' code) or, for tau per
    env step (the paper's text), tau compounded over the train_frequency steps between updates."""
    return 1 - (1 - tau) ** train_frequency if tau_per == "env-step" else tau


def clip_gradients(parameters, max_norm: float | None) -> torch.Tensor:
    """The gradients' global L2 norm before clipping; with max_norm, gradients are scaled by
    min(1, max_norm / norm); without, they are left untouched."""
    parameters = list(parameters)
    norm = nn.utils.get_total_norm([p.grad for p in parameters])
    if max_norm is not None:
        nn.utils.clip_grads_with_norm_(parameters, max_norm, norm)
    return norm


def next_value(target_coeffs, online_coeffs, samples, basis: Basis, kind: str, top_fraction: float):
    """V(s') per agent, (n_agents, B), from the N sampled actions' target values Q'(s', a_k).
    max: max_k Q'(s', a_k), biased upward by the noise in Q' (and MQF sums four such maxima);
    double: Q'(s', a*) with a* = argmax_k Q(s', a_k) of the online net (van Hasselt et al., 2016);
    top-mean: the mean of the largest ceil(top_fraction N) values Q'(s', a_k), a softer maximum."""
    if kind == "max":
        return max_q(target_coeffs, samples, basis)
    features = basis(samples).T
    values = target_coeffs @ features  # (n_agents, B, N)
    if kind == "double":
        best = (online_coeffs @ features).argmax(-1, keepdim=True)
        return values.gather(-1, best).squeeze(-1)
    k = max(1, math.ceil(top_fraction * values.shape[-1]))
    return values.topk(k, dim=-1).values.mean(-1)


def td_terms(q_taken, next_v, rewards, terminated, gamma: float, mixing: torch.Tensor | None):
    """The regressed value and its TD target. q_taken, next_v: (n_agents, B). mixing None: IQF, every
    agent regresses its own Q on the team reward, both (n_agents, B); else Q_tot = sum_j mixing_j Q_j (MQF:
    all ones, CA-MQF: graph column sums) on r + gamma sum_j mixing_j V_j(s'), both (B,): with weights >= 0
    the mix of each agent's max is the max of Q_tot."""
    not_done = 1.0 - terminated
    if mixing is None:
        return q_taken, rewards + gamma * not_done * next_v
    return mixing @ q_taken, rewards + gamma * not_done * (mixing @ next_v)


def td_loss(q, target, kind: str = "squared", delta: float = 1.0) -> torch.Tensor:
    """Squared or Huber TD error, mean over the batch, summed over IQF's agents (q, target: (n_agents, B))
    or of the one Q_tot (B,). Huber: (q-y)^2/2 for |q-y| <= delta, else delta (|q-y| - delta/2)."""
    if kind == "squared":
        err = (target - q) ** 2
    else:
        err = F.huber_loss(q, target, reduction="none", delta=delta)
    return err.mean(-1).sum() if q.dim() == 2 else err.mean()


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        check_args(args)
        env, eval_env = make_env(args), make_env(args)
        if args.malfunction_agent not in env.agents:
            raise ValueError(f"--malfunction-agent {args.malfunction_agent!r} is not in the env {env.agents}")
        graphs = graph_pair(args.relational_graph, env.agents, args.malfunction_agent)
        env_id = f"{args.scenario}-{args.agent_conf}"
        run_name = args.run_name or f"{env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run_dir = os.path.join("runs", run_name)
        ckpt_path, eval_path = os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "eval.jsonl")
        source_dir = os.path.dirname(args.branch_from) if args.branch_from and not args.resume else run_dir
        if args.resume or args.branch_from:
            ckpt = load_checkpoint(ckpt_path if args.resume else args.branch_from)
            if args.resume and (differ := differing_options(ckpt["args"], args, RESUMABLE_CHANGES)):
                raise ValueError(f"the checkpoint was written with other options: {differ}")
            if not args.resume:
                check_branch(ckpt, args.branch_from, args)
            source_eval = os.path.join(source_dir, "eval.jsonl")
            eval_rows = open(source_eval).readlines() if os.path.exists(source_eval) else []
            if len(eval_rows) < ckpt["eval_lines"]:
                raise ValueError(
                    f"{source_eval} has fewer rows than its checkpoint recorded ({ckpt['eval_lines']})"
                )
        if not args.resume and any(
            os.path.exists(os.path.join(run_dir, f)) for f in ("checkpoint.pt", "summary.json")
        ):
            raise ValueError(f"{run_dir} already holds a run; use --resume or another --run-name")
        take_lock(run_dir)
        print(f"run folder: {run_dir}", flush=True)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    for sig in (signal.SIGTERM, signal.SIGINT):  # stop cleanly: checkpoint at the episode's end, then exit
        signal.signal(sig, request_stop)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)
    rng = np.random.default_rng(args.seed)  # warm-up actions, exploration noise, minibatch indices
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    n_agents, act_dim = env.n_agents, env.act_dim

    # ALGO LOGIC: networks, optimizer, mixing weights, acting
    basis = Basis(args.basis, act_dim, args.rank).to(device)
    qf = StackedQFunctionals(n_agents, env.obs_dim, basis.n_features, args.hidden_size).to(device)
    target = StackedQFunctionals(n_agents, env.obs_dim, basis.n_features, args.hidden_size).to(device)
    target.load_state_dict(qf.state_dict())
    optimizer = torch.optim.Adam(qf.parameters(), lr=args.learning_rate, fused=True)
    nets, optimizers = {"qf": qf, "target": target}, {"qf": optimizer}
    tau_per_update = target_rate(args.tau, args.tau_per, args.train_frequency)
    failed = env.agents.index(args.malfunction_agent)

    def mixing_weights(malfunction: bool) -> torch.Tensor | None:
        if args.algo == "iqf":
            return None
        if args.algo == "mqf":
            return torch.ones(n_agents, device=device)
        return torch.as_tensor(graphs[malfunction].coefficients, dtype=torch.float32, device=device)

    @torch.no_grad()
    def greedy(obs: np.ndarray, generator: torch.Generator | None = None) -> np.ndarray:
        """The best of N fresh uniform actions per agent; the samples are shared by all agents."""
        samples = torch.empty(args.n_action_samples, act_dim, device=device).uniform_(
            -1, 1, generator=generator
        )
        coeffs = qf(torch.as_tensor(obs, device=device).unsqueeze(1))
        return greedy_actions(coeffs, samples, basis).squeeze(1).cpu().numpy()

    def explore(obs: np.ndarray) -> np.ndarray:
        noise = rng.normal(0.0, args.exploration_noise, (n_agents, act_dim))
        return np.clip(greedy(obs) + noise, -1.0, 1.0)

    memory = ReplayMemory(args.buffer_size, n_agents, env.obs_dim, act_dim)
    global_step, episode, n_updates, eval_lines, window, tests, prior_wall = 0, 0, 0, 0, [], {}, 0.0
    if args.resume or args.branch_from:
        for k, net in nets.items():
            net.load_state_dict(ckpt["nets"][k])
        for k, opt in optimizers.items():
            opt.load_state_dict(ckpt["optimizers"][k])
        memory.load_state_dict(ckpt["memory"])
        random.setstate(ckpt["rng"]["python"])
        rng.bit_generator.state = ckpt["rng"]["numpy"]
        torch.set_rng_state(ckpt["rng"]["torch"])
        if device.type == "cuda":
            torch.cuda.set_rng_state_all(ckpt["rng"]["cuda"])
        global_step, episode, n_updates = ckpt["global_step"], ckpt["episode"], ckpt["n_updates"]
        eval_lines, window, tests = ckpt["eval_lines"], ckpt["window"], ckpt["tests"]
        prior_wall = ckpt["wall_time_s"]
        os.makedirs(run_dir, exist_ok=True)
        with open(eval_path, "w") as f:  # rows written after the checkpoint are redone
            f.writelines(eval_rows[:eval_lines])
        if not args.resume:  # a branch shows its pre-malfunction curves too (the writer purges what follows)
            for name in os.listdir(source_dir):
                if name.startswith("events.out.tfevents."):
                    shutil.copy(os.path.join(source_dir, name), run_dir)
    render_env = None  # built at the first captured video

    def apply_malfunction(lock_angles=None) -> None:
        """Fail the leg in the training env; the eval envs copy its failure (the lock angles, if locked)."""
        env.set_malfunction(args.malfunction_agent, args.malfunction_mode, lock_angles=lock_angles)
        for e in (eval_env, render_env):
            if e is not None:
                e.set_malfunction(args.malfunction_agent, args.malfunction_mode, lock_angles=env.lock_angles)

    malfunction = episode >= args.malfunction_episode
    if args.branch_from and not args.resume:  # the leg fails where the branched run's did
        apply_malfunction(ckpt["joint_angles"][args.malfunction_agent])
    elif malfunction:
        apply_malfunction(ckpt["lock_angles"])
    mixing = mixing_weights(malfunction)

    os.makedirs(run_dir, exist_ok=True)
    config = vars(args) | {"method": METHODS[args.algo], "env_id": env_id, "agents": list(env.agents)}
    config |= {"script": SCRIPT, "run_name": run_name, "provenance": provenance()}
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=config, name=run_name, id=run_name, save_code=True, resume="allow")  # fmt: skip
    writer = SummaryWriter(run_dir, purge_step=global_step if args.resume or args.branch_from else None)
    writer.add_text(
        "hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in config.items())
    )
    timing = {"env": 0.0, "act": 0.0, "learn": 0.0, "eval": 0.0}
    start_time, start_step, start_episode = time.time(), global_step, episode

    def log_evaluation(kind: str, n_episodes: int, stream: int) -> dict:
        """Greedy episodes on their own RNG (training is not perturbed); append the eval.jsonl row."""
        global eval_lines, render_env
        tick = time.perf_counter()
        generator = torch.Generator(device).manual_seed(episode_seed(args.seed, stream, episode))
        row = {
            "kind": kind,
            "episode": episode,
            "global_step": global_step,
            "phase": ("before", "after")[malfunction],
        }
        row |= evaluate(eval_env, lambda o: greedy(o, generator), n_episodes, args.seed, stream)
        row["train_team_return"] = float(np.mean(window)) if window else None
        if args.capture_video and kind == "eval":
            if render_env is None:
                render_env = make_env(args, render_mode="rgb_array")
                if malfunction:
                    render_env.set_malfunction(args.malfunction_agent, args.malfunction_mode, env.lock_angles)
            # The seeds of eval episode 0, so the video shows exactly that episode.
            frames, generator = (
                [],
                torch.Generator(device).manual_seed(episode_seed(args.seed, stream, episode)),
            )
            evaluate(render_env, lambda o: greedy(o, generator), 1, args.seed, stream, frames)
            save_animation(
                frames, os.path.join(run_dir, "videos", f"ep{episode}.mp4"), fps=20
            )  # 0.05 s per Ant step
        with open(eval_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        eval_lines += 1
        if kind == "eval":
            writer.add_scalar("eval/team_return", row["team_return"], global_step)
            writer.add_scalar("eval/origin_distance", row["origin_distance"], global_step)
        timing["eval"] += time.perf_counter() - tick
        return row

    def training_state() -> dict:
        """Everything a resumed (or branched) run needs to continue exactly where this one is."""
        rng_states = {
            "python": random.getstate(),
            "numpy": rng.bit_generator.state,
            "torch": torch.get_rng_state(),
        }
        rng_states["cuda"] = torch.cuda.get_rng_state_all() if device.type == "cuda" else None
        return {
            "nets": {k: v.state_dict() for k, v in nets.items()}, "script": SCRIPT, "format": CHECKPOINT_FORMAT, "args": vars(args),
            "optimizers": {k: v.state_dict() for k, v in optimizers.items()}, "malfunction": malfunction,
            "memory": memory.state_dict(), "rng": rng_states, "global_step": global_step, "episode": episode,
            "n_updates": n_updates, "eval_lines": eval_lines, "window": window, "tests": tests,
            "wall_time_s": prior_wall + time.time() - start_time,
        }  # fmt: skip

    obs, _ = env.reset(seed=episode_seed(args.seed, 0, episode))
    ep_return = 0.0
    while episode < args.total_episodes:
        t0 = time.perf_counter()
        actions = (
            explore(obs) if global_step >= args.learning_starts else rng.uniform(-1, 1, (n_agents, act_dim))
        )
        t1 = time.perf_counter()
        next_obs, reward, terminated, truncated, info = env.step(actions)
        t2 = time.perf_counter()
        stored = actions
        if malfunction and args.replay_action == "executed":  # ALGO LOGIC: the failed leg's torque was zero
            stored = actions.copy()
            stored[failed] = 0.0
        memory.add(obs, stored, reward, next_obs, terminated)  # a truncated episode still bootstraps
        obs, ep_return, global_step = next_obs, ep_return + reward, global_step + 1

        # ALGO LOGIC: learn (one shared minibatch of transitions for all agents)
        if global_step > args.learning_starts and global_step % args.train_frequency == 0:
            b = memory.batch(rng.integers(0, memory.size, args.batch_size), device)
            # One fresh action sample per update, shared by the whole batch; bf16 only inside the networks.
            with torch.no_grad(), torch.autocast(device.type, torch.bfloat16, enabled=args.bf16):
                samples = torch.empty(args.n_action_samples, act_dim, device=device).uniform_(-1, 1)
                online_next = qf(b["next_obs"]) if args.target_value == "double" else None
                next_v = next_value(target(b["next_obs"]), online_next, samples, basis, args.target_value,
                                    args.top_fraction).float()  # fmt: skip
            with torch.autocast(device.type, torch.bfloat16, enabled=args.bf16):
                coeffs = qf(b["obs"])
            q_taken = (coeffs.float() * basis(b["actions"])).sum(-1)
            q, y = td_terms(q_taken, next_v, b["rewards"], b["terminated"], args.gamma, mixing)
            loss = td_loss(q, y, args.td_loss, args.huber_delta)
            optimizer.zero_grad()
            loss.backward()
            diagnose = (n_updates + 1) % 100 == 0
            if args.max_grad_norm is not None or diagnose:
                grad_norm = clip_gradients(qf.parameters(), args.max_grad_norm)
            optimizer.step()
            n_updates += 1
            if not args.tau_every_step:
                soft_update(target, qf, tau_per_update)
            if diagnose:  # a runaway Q shows in q_taken_mean and grad_norm long before the returns fall
                writer.add_scalar("losses/td_loss", loss.item(), global_step)
                writer.add_scalar("losses/td_loss_mse", td_loss(q.detach(), y).item(), global_step)
                writer.add_scalar("losses/q_taken_mean", q.mean().item(), global_step)
                writer.add_scalar("losses/target_mean", y.mean().item(), global_step)
                writer.add_scalar("losses/reward_mean", b["rewards"].mean().item(), global_step)
                writer.add_scalar("losses/grad_norm", grad_norm.item(), global_step)
        if args.tau_every_step:
            soft_update(target, qf, args.tau)
        timing["act"], timing["env"] = timing["act"] + t1 - t0, timing["env"] + t2 - t1
        timing["learn"] += time.perf_counter() - t2
        if global_step == args.learning_starts:  # the timers measure training with learning only
            timing = dict.fromkeys(timing, 0.0)
        if not (terminated or truncated):
            continue

        # Episode boundary: log, evaluate, test and switch at the malfunction, checkpoint.
        episode += 1
        window.append(ep_return)
        writer.add_scalar("charts/episodic_return", ep_return, global_step)
        if episode % args.eval_every == 0:
            log_evaluation("eval", args.eval_episodes, stream=1)
        if episode in (args.malfunction_episode, args.total_episodes):
            tests[("before", "after")[malfunction]] = log_evaluation("test", args.test_episodes, stream=2)
        if episode % args.eval_every == 0 or episode == args.malfunction_episode:
            window = []
        if episode == args.malfunction_episode:
            if args.malfunction_checkpoint:  # the point where MQF and CA-MQF (or two leg modes) part ways
                joint_angles = {
                    a: None if (v := env.joint_angles(a)) is None else v.tolist() for a in env.agents
                }
                save_checkpoint(
                    os.path.join(run_dir, "malfunction.pt"), training_state() | {"joint_angles": joint_angles}
                )
            apply_malfunction()
            malfunction, mixing = True, mixing_weights(True)  # ALGO LOGIC: the relational graph switches
        stopping = STOP.is_set() and episode < args.total_episodes
        if stopping or (
            args.checkpoint_every and episode % args.checkpoint_every == 0 and episode < args.total_episodes
        ):
            lock = None if env.lock_angles is None else env.lock_angles.tolist()
            save_checkpoint(ckpt_path, training_state() | {"lock_angles": lock})
        if stopping:
            writer.close()
            print(f"stopped at episode {episode}; checkpoint written, continue with --resume --run-name {run_name}",
                  flush=True)  # fmt: skip
            sys.exit(130)
        if episode % args.log_every == 0 or episode == args.total_episodes:
            elapsed = max(time.time() - start_time, 1e-9)
            sps, eps = (global_step - start_step) / elapsed, (episode - start_episode) / elapsed
            writer.add_scalar("charts/SPS", int(sps), global_step)
            split = " ".join(f"{k} {v / max(sum(timing.values()), 1e-9):.0%}" for k, v in timing.items())
            print(f"episode {episode}/{args.total_episodes} step {global_step} | {eps:.2f} ep/s {sps:.0f} SPS | "
                  f"return {np.mean(window or [ep_return]):.2f} | {split} | "
                  f"ETA {(args.total_episodes - episode) / eps / 60:.1f} min", flush=True)  # fmt: skip
        obs, _ = env.reset(seed=episode_seed(args.seed, 0, episode))
        ep_return = 0.0

    if args.save_model:
        torch.save({"qf": qf.state_dict(), "args": vars(args)}, os.path.join(run_dir, "model.pt"))
    summary = {"method": METHODS[args.algo], "env_id": env_id, "seed": args.seed} | tests
    summary |= {"total_episodes": args.total_episodes, "malfunction_episode": args.malfunction_episode}
    summary |= {"wall_time_s": prior_wall + time.time() - start_time, "global_step": global_step}
    summary |= {"n_updates": n_updates, "timing_s": timing}
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    if not args.keep_checkpoint and os.path.exists(ckpt_path):
        os.remove(ckpt_path)  # the run is complete (summary.json); its checkpoint only held the way there
    writer.close()
    env.close()
    eval_env.close()
