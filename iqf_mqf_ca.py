"""IQF, MQF and CA-MQF: multi-agent Q-Functionals on the multi-agent Ant, with a leg malfunction.

Q-Functionals (Lobel et al., 2023) map an observation to the coefficients of a basis over the agent's own
action, Q(s, a) = coeffs(s) . basis(a), so the values of N sampled actions cost one matrix product.
IQF: every agent learns alone from the team reward. MQF: Q_tot = sum_j Q_j, one TD loss (VDN-style).
CA-MQF: Q_tot = sum_j c_j Q_j with c the relational graph's column sums, switched at the malfunction.

    python iqf_mqf_ca.py --algo ca-mqf                      # the paper's run: 60000 episodes
    python iqf_mqf_ca.py --algo iqf --total-episodes 4000 --malfunction-episode 2000 --test-episodes 500
"""

import atexit
import contextlib
import fcntl
import importlib.metadata
import importlib.util
import io
import itertools
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

import detection
import envs
from relational import graph_sequence


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    cuda: bool = False
    """if toggled, use a GPU when one is present"""
    torch_threads: int = 1
    """CPU threads for torch (1: on the shared 2-core machine 2 threads ran 20x slower, see bench/)"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases (needs wandb installed)"""
    wandb_project_name: str = "collaborative-adaptation"
    """the wandb project name"""
    wandb_entity: str | None = None
    """the entity (team) of the wandb project"""
    save_model: bool = False
    """if toggled, save the greedy policy to runs/{run_name}/model.pt (tools/replay.py plays it)"""
    run_name: str | None = None
    """the run directory name under runs/ (default: {env_id}__{exp_name}__{seed}__{time})"""
    resume: bool = False
    """continue runs/{run_name} from its checkpoint.pt with its saved options (needs --run-name)"""
    checkpoint_every: int = 1000
    """write runs/{run_name}/checkpoint.pt every this many episodes (0: only when stopped)"""
    keep_checkpoint: bool = False
    """if toggled, keep checkpoint.pt when the run completes (it holds the whole replay memory)"""
    malfunction_checkpoint: bool = False
    """if toggled, write runs/{run_name}/malfunction.pt at the malfunction episode, before the leg fails"""
    branch_from: str | None = None
    """a malfunction.pt to start from with its options: only what happens after the malfunction may change"""
    log_every: int = 100
    """a progress line every this many episodes"""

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
    malfunction_mode: Literal["zero", "lock", "weak", "noisy", "reversed"] = "zero"
    """zero: the leg's torques are zero (the authors' code); lock: its joints are held where they were"""
    malfunction_strength: float | None = None
    """weak: the torque factor in [0, 1] (default 0.25); noisy: the std of the noise added to it (default 0.5)"""
    later_malfunctions: tuple[str, ...] = ()
    """more failures after the first, AGENT@EPISODE each (e.g. agent_3@12000): that leg fails too, same mode"""
    detection: Literal["oracle", "behaviour", "return"] = "oracle"
    """who tells the team: oracle (the schedule, the paper's assumption) or detection.py from what the team
    observes: behaviour (a leg whose torques stop moving it as before) or return (a drop of the team return)"""
    detection_threshold: float = 20.0
    """the behaviour detector's CUSUM threshold [chosen offline on seed 2: docs/detection.md]"""
    return_threshold: float = 30.0
    """the return detector's CUSUM threshold [calibrated on two MQF runs; blind to a zero leg: docs/detection.md]"""
    eval_every: int = 1000
    """greedy evaluation every this many training episodes"""
    eval_episodes: int = 100
    """episodes per greedy evaluation"""
    test_episodes: int = 10000
    """greedy episodes of the final test, before the malfunction and at the end (the paper's 10000)"""

    # Algorithm specific arguments
    algo: Literal["iqf", "mqf", "ca-mqf"] = "ca-mqf"
    """IQF (independent), MQF (Q_tot = sum_j Q_j) or CA-MQF (Q_tot = sum_j c_j Q_j)"""
    relational_graph: str = "drop_malfunctioning"
    """relational graph of CA-MQF: a relational.py preset, a 'BEFORE|AFTER' edge list or a .json file"""
    basis: Literal["polynomial", "legendre", "fourier"] = "polynomial"
    """the action basis"""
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
    """where --tau applies: update (the authors' code) or env-step (the paper's text, "at each time-step":
    compounded to 1-(1-tau)^train_frequency per update, 10x faster; MQF's Q diverged with it: docs/continuous.md)"""
    td_loss: Literal["squared", "huber"] = "huber"
    """TD loss: huber with --huber-delta (the authors' code: smooth L1, delta 1) or squared (the paper's
    text); Huber with --tau-per update was the stable pair in the ablation (docs/continuous.md)"""
    huber_delta: float = 1.0
    """the Huber loss's delta: quadratic for |TD error| <= delta, linear beyond"""
    max_grad_norm: float | None = None
    """clip each update's gradient to this global norm (None: no clipping, as in the paper and the authors' code)"""
    target_value: Literal["max", "double", "top-mean"] = "top-mean"
    """the next state's value: top-mean: the mean of the target net's top --top-fraction of the sampled actions'
    values (the authors' quantile option; with max, Q ran away after the failure: docs/continuous.md); max: their
    maximum (the paper's text); double: the target net's value at the online net's best sample"""
    top_fraction: float | None = None
    """with --target-value top-mean: the share of sampled actions averaged (None: 1% for mqf and ca-mqf, the
    authors' quantile; 10% for iqf, whose Q ran away with 1% [inferred]: docs/continuous.md)"""
    replay_action: Literal["chosen", "executed"] = "chosen"
    """the failed leg's action in the replay: the one the policy chose, or the one executed (zero torque, as
    the authors' code stores)"""
    exploration_noise: float = 0.05
    """standard deviation of the Gaussian noise added to the greedy action"""
    bf16: bool = False
    """if toggled, the learning update's network passes run in bfloat16 autocast (faster with CPU bf16 units:
    bench/; other numbers than fp32, so off; an MQF seed kept within fp32's spread: results/ablations/bf16)"""


# EXPERIMENT SHELL: command line, run folder, checkpoints; the same in all four scripts (a reader may skip it).
SCRIPT, CHECKPOINT_FORMAT = os.path.basename(__file__), 3  # a checkpoint of another script or format is refused
RESUMABLE = {"resume", "run_name", "total_episodes", "checkpoint_every", "keep_checkpoint", "log_every", "save_model"}
RESUMABLE |= {"track", "wandb_project_name", "wandb_entity", "cuda", "torch_threads"}  # may change on resume
PACKAGES = ("torch", "numpy", "tyro", "gymnasium", "pettingzoo", "mujoco", "gymnasium-robotics")
STOP = []  # SIGTERM or Ctrl-C appends: the run checkpoints at the end of the episode, then exits with 130


def fail(message) -> None:
    print(f"error: {' '.join(str(message).replace('│', ' ').split())[:300]}", file=sys.stderr)  # one line, exit 2
    sys.exit(2)


def parse_args() -> tuple[Args, set[str]]:
    """tyro's command line (a parse error as one `error:` line) and the names of the options given on it."""
    boxed = io.StringIO()
    try:
        with contextlib.redirect_stderr(boxed):
            args = tyro.cli(Args)
    except SystemExit as e:
        e.code and fail(boxed.getvalue().split("\n", 1)[-1].split("──")[0] or "bad command line")
        raise
    given = {a[2:].split("=")[0].removeprefix("no-").replace("-", "_") for a in sys.argv[1:] if a[:2] == "--"}
    return args, given & set(vars(args))


def load_checkpoint(path: str, args: Args, given: set[str], may_change: set[str]) -> tuple[dict, Args]:
    """This script's checkpoint (weights_only: never runs code) and its options: the saved ones, or those given."""
    if not os.path.isfile(path):
        raise ValueError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"cannot read {path} as a weights-only checkpoint ({type(e).__name__})") from None
    found = (
        (ckpt.get("script", "an unknown script"), ckpt.get("format"))
        if isinstance(ckpt, dict)
        else ("an unknown script", None)
    )
    if found != (SCRIPT, CHECKPOINT_FORMAT):
        raise ValueError(f"{path} is from {found[0]} format {found[1]}, not {SCRIPT} format {CHECKPOINT_FORMAT}")
    saved, differ = ckpt["args"], sorted(k for k in given - may_change if getattr(args, k) != ckpt["args"].get(k))
    if differ:
        raise ValueError(f"{path} was written with other options: " + ", ".join(
            f"--{k.replace('_', '-')} {getattr(args, k)} (saved: {saved.get(k)})" for k in differ))  # fmt: skip
    return ckpt, Args(**saved | {k: getattr(args, k) for k in given})


def save_checkpoint(path: str, state: dict) -> None:
    torch.save({"script": SCRIPT, "format": CHECKPOINT_FORMAT} | state, path + ".tmp")
    os.replace(path + ".tmp", path)  # atomic: an interrupted save leaves the previous file intact


def training_state(args: Args, nets: dict, optimizers: dict, memory, rng: np.random.Generator, **loop) -> dict:
    """Everything a resumed run needs: the options, networks, optimizers, replay memory, RNGs and loop state."""
    rngs = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}
    rngs["cuda"] = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    return {"args": asdict(args), "nets": {k: v.state_dict() for k, v in nets.items()}, "rng": rngs, "loop": loop,
            "optimizers": {k: v.state_dict() for k, v in optimizers.items()}, "memory": memory.state_dict()}  # fmt: skip


def restore_state(checkpoint: dict, nets: dict, optimizers: dict, memory, rng: np.random.Generator) -> dict:
    """Load a training_state into the objects; returns its loop state."""
    for k, v in [*nets.items(), *optimizers.items()]:
        v.load_state_dict(checkpoint["nets" if isinstance(v, nn.Module) else "optimizers"][k])
    memory.load_state_dict(checkpoint["memory"])
    rng.bit_generator.state = checkpoint["rng"]["numpy"]
    torch.set_rng_state(checkpoint["rng"]["torch"])
    if torch.cuda.is_available() and checkpoint["rng"]["cuda"] is not None:
        torch.cuda.set_rng_state_all(checkpoint["rng"]["cuda"])
    return checkpoint["loop"]


def take_lock(run_dir: str):
    """One writer per run folder: a POSIX lock on runs/<run>/lock (which holds the pid), freed when the process
    ends however it ends, so the lock of a dead process never blocks; the file is removed at a normal exit."""
    os.makedirs(run_dir, exist_ok=True)
    lock = open(os.path.join(run_dir, "lock"), "a+")
    try:
        fcntl.lockf(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        raise ValueError(f"{run_dir} is in use by process {open(lock.name).read() or '?'}") from None
    os.ftruncate(lock.fileno(), 0)
    os.write(lock.fileno(), str(os.getpid()).encode())
    atexit.register(lambda path=lock.name: os.path.exists(path) and os.remove(path))  # tidy: the OS frees the lock
    return lock  # keep it referenced: closing the file frees the lock


def provenance() -> dict:
    """The code's git commit (dirty: with uncommitted changes), Python, the platform, the CPU and package versions."""
    git = f"git -C '{os.path.dirname(os.path.abspath(__file__))}' "
    commit, dirty = (subprocess.getoutput(git + c + " 2>/dev/null").strip() for c in ("rev-parse HEAD", "status -s"))
    found = {d.name for d in importlib.metadata.distributions()}
    cpu = subprocess.getoutput("grep -m1 'model name' /proc/cpuinfo 2>/dev/null").partition(":")[2].strip()
    return {"git_commit": commit or None, "git_dirty": bool(dirty) if commit else None,
            "python": platform.python_version(), "platform": platform.platform(), "cpu": cpu or platform.processor(),
            "packages": {p: importlib.metadata.version(p) for p in PACKAGES if p in found}}  # fmt: skip


BRANCH = {"algo", "relational_graph", "malfunction_mode", "malfunction_agent", "replay_action", "branch_from"}
BRANCH |= {"malfunction_checkpoint", "exp_name", "malfunction_strength"}  # what a branch may change besides RESUMABLE
BRANCH |= {"max_grad_norm", "target_value", "top_fraction"}  # post-malfunction stabilisers, for ablations
BRANCH |= {"detection", "detection_threshold", "return_threshold", "later_malfunctions"}  # a trained team
METHODS = {"iqf": "IQF", "mqf": "MQF", "ca-mqf": "CA-MQF"}


def make_env(args: Args) -> envs.MaMuJoCoTeam:
    return envs.make_ant(scenario=args.scenario, agent_conf=args.agent_conf, agent_obsk=args.agent_obsk,
                         max_episode_steps=args.max_episode_steps)  # fmt: skip


def check_args(args: Args, agents: list[str]) -> None:
    """Raise ValueError naming the first bad option."""
    positive = ("rank", "n_action_samples", "hidden_size", "batch_size", "train_frequency", "total_episodes")
    positive += ("eval_every", "eval_episodes", "test_episodes", "log_every", "torch_threads")
    rules = [(getattr(args, k) >= 1, f"--{k.replace('_', '-')} must be >= 1") for k in positive]
    rules += [
        (0 < args.malfunction_episode < args.total_episodes, "--malfunction-episode must lie in (0, --total-episodes)")
    ]
    rules += [(args.buffer_size >= args.batch_size, "--buffer-size must be >= --batch-size")]
    rules += [(0 < args.tau <= 1 and 0 <= args.gamma <= 1, "need 0 < --tau <= 1 and 0 <= --gamma <= 1")]
    rules += [(min(args.learning_rate, args.huber_delta) > 0, "--learning-rate and --huber-delta must be > 0")]
    rules += [(args.exploration_noise >= 0, "--exploration-noise must be >= 0"), (0 < args.top_fraction <= 1,
              "--top-fraction must lie in (0, 1]"), ((args.max_grad_norm or 1) > 0, "--max-grad-norm must be > 0")]  # fmt: skip
    rules += [(args.malfunction_agent in agents, f"--malfunction-agent must be one of {agents}")]
    strength, mode = args.malfunction_strength, args.malfunction_mode
    rules += [(strength is None or mode in ("weak", "noisy"), "--malfunction-strength applies to weak and noisy only"),
              (strength is None or (0 <= strength <= 1 if mode == "weak" else strength > 0), "--malfunction-strength "
               "must lie in [0, 1] for weak, be > 0 for noisy")]  # fmt: skip
    rules += [(min(args.detection_threshold, args.return_threshold) > 0, "--detection-threshold and --return-threshold must be > 0")]  # fmt: skip
    rules += [(args.checkpoint_every >= 0, "--checkpoint-every must be >= 0"), (args.run_name or not args.resume,
              "--resume needs --run-name"), (not args.track or importlib.util.find_spec("wandb"), "--track needs wandb (pip install wandb)")]  # fmt: skip
    for ok, message in rules:
        if not ok:
            raise ValueError(message)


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
        arrays = {k: getattr(self, k)[..., : self.size, :] for k in ("obs", "next_obs", "actions")}
        arrays |= {"rewards": self.rewards[: self.size], "terminated": self.terminated[: self.size]}
        return {k: torch.tensor(v) for k, v in arrays.items()} | {"pos": self.pos}

    def load_state_dict(self, state: dict) -> None:
        self.size, self.pos = len(state["rewards"]), state["pos"]
        for k in ("obs", "next_obs", "actions"):
            getattr(self, k)[:, : self.size] = state[k].numpy()
        self.rewards[: self.size], self.terminated[: self.size] = state["rewards"].numpy(), state["terminated"].numpy()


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


def mixing_weights(algo: str, graphs, device) -> tuple:
    """One mixing per stage (healthy, after the first failure the team reacts to, ...): None for IQF's
    independent losses, all ones for MQF, the relational graphs' column sums for CA-MQF."""
    if algo == "iqf":
        return (None,) * len(graphs)
    if algo == "mqf":
        return (torch.ones(len(graphs[0].agents), device=device),) * len(graphs)
    return tuple(torch.as_tensor(g.coefficients, dtype=torch.float32, device=device) for g in graphs)


def td_loss(q, target, kind: str = "squared", delta: float = 1.0) -> torch.Tensor:
    """Squared or Huber TD error, mean over the batch, summed over IQF's agents (q, target: (n_agents, B))
    or of the one Q_tot (B,). Huber: (q-y)^2/2 for |q-y| <= delta, else delta (|q-y| - delta/2)."""
    if kind == "squared":
        err = (target - q) ** 2
    else:
        err = F.huber_loss(q, target, reduction="none", delta=delta)
    return err.mean(-1).sum() if q.dim() == 2 else err.mean()


if __name__ == "__main__":
    args, given = parse_args()
    env_id = f"{args.scenario}-{args.agent_conf}"
    run_name = args.run_name or f"{env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    checkpoint_path, eval_path = os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "eval.jsonl")
    checkpoint, branch = None, args.branch_from and not args.resume
    try:
        if args.resume and args.run_name:
            checkpoint, args = load_checkpoint(checkpoint_path, args, given, RESUMABLE)
        elif any(os.path.exists(os.path.join(run_dir, f)) for f in ("checkpoint.pt", "summary.json")):
            raise ValueError(f"{run_dir} already holds a run (continue it with --resume, or use another --run-name)")
        if branch:  # the pre-malfunction training of another run, then what this command says
            checkpoint, args = load_checkpoint(args.branch_from, args, given, RESUMABLE | BRANCH | {"run_name"})
            if "joint_angles" not in checkpoint:
                raise ValueError(f"{args.branch_from} is a checkpoint of episode {checkpoint['loop']['episode']}, not "
                                 "a malfunction.pt (written by --malfunction-checkpoint)")  # fmt: skip
            if (checkpoint["args"]["algo"] == "iqf") != (args.algo == "iqf"):
                raise ValueError("a branch may switch between mqf and ca-mqf only (IQF trains differently before)")
        source_dir = os.path.dirname(args.branch_from) if branch else run_dir
        eval_rows = open(os.path.join(source_dir, "eval.jsonl")).readlines() if checkpoint else []
        if checkpoint and len(eval_rows) < checkpoint["loop"]["eval_lines"]:
            raise ValueError(f"{source_dir}/eval.jsonl has fewer rows than its checkpoint recorded")
        env, eval_env = make_env(args), make_env(args)
        if args.top_fraction is None:  # IQF's every agent bootstraps on its own max: it needs the softer one
            args.top_fraction = 0.1 if args.algo == "iqf" else 0.01
        check_args(args, env.agents)
        schedule = envs.malfunction_schedule(args.malfunction_agent, args.malfunction_episode,
                                             args.later_malfunctions, env.agents, args.total_episodes)  # fmt: skip
        graphs = graph_sequence(args.relational_graph, env.agents, [a for _, a in schedule])
        lock = take_lock(run_dir)
    except (ValueError, OSError) as e:
        fail(e)
    print(f"run folder: {run_dir}", flush=True)
    for sig in (signal.SIGTERM, signal.SIGINT):  # stop cleanly: checkpoint at the episode's end, then exit
        signal.signal(sig, lambda signum, frame: STOP.append(signum))

    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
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
    mixing = mixing_weights(args.algo, graphs, device)
    detector = None if args.detection == "oracle" else detection.Detector(args.detection, env.agents, 0, 0,
        args.detection_threshold, args.return_threshold, detection.DynamicsDetector(n_agents, args.detection_threshold))  # fmt: skip

    @torch.no_grad()
    def greedy(obs: np.ndarray, generator: torch.Generator | None = None) -> np.ndarray:
        """The best of N fresh uniform actions per agent; the samples are shared by all agents."""
        samples = torch.empty(args.n_action_samples, act_dim, device=device).uniform_(-1, 1, generator=generator)
        coeffs = qf(torch.as_tensor(obs, device=device).unsqueeze(1))
        return greedy_actions(coeffs, samples, basis).squeeze(1).cpu().numpy()

    # TRY NOT TO MODIFY: the loop state; a checkpoint holds all of it, so that a resumed run continues exactly.
    memory = ReplayMemory(args.buffer_size, n_agents, env.obs_dim, act_dim)
    global_step, episode, n_updates, eval_lines, wall_time_s, malfunction, tests, window = (
        0,
        0,
        0,
        0,
        0.0,
        False,
        {},
        [],
    )
    named = []  # the legs the team has reacted to (the oracle: each at its failure; else the detector's alarms)
    if checkpoint is not None:
        loop = restore_state(checkpoint, nets, optimizers, memory, rng)
        global_step, episode, n_updates, eval_lines, wall_time_s, malfunction, tests, window = (
            loop[k] for k in ("global_step", "episode", "n_updates", "eval_lines", "wall_time_s", "malfunction",
                              "tests", "window"))  # fmt: skip
        first = [env.agents.index(args.malfunction_agent)]  # a checkpoint of an older format has no "named"
        named = loop.get("named", first if malfunction else []) or (first if branch and detector is None else [])
        if detector is not None and "detector" in loop:
            detector.load_state_dict(loop["detector"])
        if detector is not None and named:  # the graphs follow the detector's names
            mixing = mixing_weights(args.algo, graph_sequence(args.relational_graph, env.agents,
                                                              [env.agents[i] for i in named]), device)  # fmt: skip
        with open(eval_path + ".tmp", "w") as f:
            f.writelines(eval_rows[:eval_lines])  # rows written after the checkpoint are redone
        os.replace(eval_path + ".tmp", eval_path)
        for name in os.listdir(source_dir) if branch else []:  # a branch shows its pre-malfunction curves too
            if name.startswith("events.out.tfevents."):
                shutil.copy(os.path.join(source_dir, name), run_dir)
    broken = [agent for at, agent in schedule if at <= episode] if checkpoint is not None else []  # the world's
    if branch or malfunction:  # the legs fail as they did in the run that wrote the checkpoint
        lock_angles = checkpoint["joint_angles"][args.malfunction_agent] if branch else checkpoint["lock_angles"]
        malfunction, broken = True, broken or [args.malfunction_agent]
        env.set_malfunction(broken, args.malfunction_mode, lock_angles, args.malfunction_strength)
        eval_env.set_malfunction(broken, args.malfunction_mode, env.lock_angles, args.malfunction_strength)
    if not args.resume:
        config = asdict(args) | {"method": METHODS[args.algo], "env_id": env_id, "agents": list(env.agents)}
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump(config | {"script": SCRIPT, "run_name": run_name, "provenance": provenance()}, f, indent=2)
        open(eval_path, "a").close()
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True, config=vars(args),
                   name=run_name, id=run_name, resume="allow", save_code=True)  # fmt: skip
    writer = SummaryWriter(run_dir, purge_step=global_step if checkpoint else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))  # fmt: skip
    start_time, start_step, start_episode = time.time(), global_step, episode
    if detector is not None:
        detection.refit(detector, memory, episode)  # a branch watches from its first step
    obs, _ = env.reset(seed=envs.episode_seed(args.seed, 0, episode))
    ep_return = 0.0
    while episode < args.total_episodes:
        if global_step >= args.learning_starts:
            actions = np.clip(greedy(obs) + rng.normal(0.0, args.exploration_noise, (n_agents, act_dim)), -1.0, 1.0)
        else:
            actions = rng.uniform(-1, 1, (n_agents, act_dim))
        next_obs, reward, terminated, truncated, info = env.step(actions)
        stored = actions
        if named and args.replay_action == "executed":  # ALGO LOGIC: the failed leg's torque was zero
            stored = actions.copy()
            stored[named] = 0.0
        memory.add(obs, stored, reward, next_obs, terminated)  # a truncated episode still bootstraps
        if detector is not None:
            detector.step(obs, actions, next_obs)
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
            q, y = td_terms(q_taken, next_v, b["rewards"], b["terminated"], args.gamma, mixing[len(named)])
            loss = td_loss(q, y, args.td_loss, args.huber_delta)
            optimizer.zero_grad()
            loss.backward()
            diagnose = (n_updates + 1) % 100 == 0
            if args.max_grad_norm is not None or diagnose:
                grad_norm = clip_gradients(qf.parameters(), args.max_grad_norm)
            optimizer.step()
            n_updates += 1
            soft_update(target, qf, tau_per_update)
            if diagnose:  # a runaway Q shows in q_taken_mean and grad_norm long before the returns fall
                scalars = {"td_loss": loss.item(), "td_loss_mse": td_loss(q.detach(), y).item()}
                scalars |= {"q_taken_mean": q.mean().item(), "target_mean": y.mean().item()}
                scalars |= {"reward_mean": b["rewards"].mean().item(), "grad_norm": grad_norm.item()}
                for tag, value in scalars.items():
                    writer.add_scalar(f"losses/{tag}", value, global_step)
        if not (terminated or truncated):
            continue

        # TRY NOT TO MODIFY: the episode's end: greedy evaluation and tests (on their own RNG, so training is not
        # perturbed), the malfunction, checkpoints and the progress line.
        episode += 1
        window.append(ep_return)
        writer.add_scalar("charts/episodic_return", ep_return, global_step)
        kinds = [("eval", args.eval_episodes, 1)] * (episode % args.eval_every == 0)
        kinds += [("test", args.test_episodes, 2)] * (episode in (*[at for at, _ in schedule], args.total_episodes))
        for kind, n_episodes, stream in kinds:
            generator = torch.Generator(device).manual_seed(envs.episode_seed(args.seed, stream, episode))
            row = {
                "kind": kind,
                "episode": episode,
                "global_step": global_step,
                "phase": ("before", "after")[malfunction],
            }
            row |= envs.evaluate_team(eval_env, lambda o, g=generator: greedy(o, g), n_episodes, args.seed, stream)
            row["train_team_return"] = float(np.mean(window)) if window else None
            with open(eval_path, "a") as f:
                f.write(json.dumps(row) + "\n")
            eval_lines += 1
            if kind == "test":
                tests[row["phase"]] = row
            else:
                writer.add_scalar("eval/team_return", row["team_return"], global_step)
                writer.add_scalar("eval/origin_distance", row["origin_distance"], global_step)
        if episode % args.eval_every == 0 or episode == args.malfunction_episode:
            window = []
        loop = dict(global_step=global_step, episode=episode, n_updates=n_updates, eval_lines=eval_lines,
                    wall_time_s=wall_time_s + time.time() - start_time, tests=tests, window=window,
                    named=named)  # fmt: skip
        loop |= {"detector": detector.state_dict()} if detector is not None else {}
        if episode == args.malfunction_episode:
            if args.malfunction_checkpoint:  # the point where MQF and CA-MQF (or two leg modes) part ways
                state = training_state(args, nets, optimizers, memory, rng, malfunction=False, **loop)
                joint_angles = {a: None if (v := env.joint_angles(a)) is None else v.tolist() for a in env.agents}
                save_checkpoint(os.path.join(run_dir, "malfunction.pt"), state | {"joint_angles": joint_angles})
        for at, agent in schedule:  # the world: a leg breaks (a locked one where it is now)
            if episode == at:
                malfunction, broken = True, broken + [agent]
                env.set_malfunction(broken, args.malfunction_mode, strength=args.malfunction_strength)
                eval_env.set_malfunction(broken, args.malfunction_mode, env.lock_angles, args.malfunction_strength)
        alarm = None if detector is None else detector.episode_end(ep_return, episode, global_step)
        told = detector is None and len(named) < len(schedule) and episode == schedule[len(named)][0]
        if alarm or told:  # the team is told, or finds out
            named = named + [env.agents.index(alarm["agent"] if alarm else schedule[len(named)][1])]
            # ALGO LOGIC: the relational graph moves on (mixing[len(named)])
            if alarm:
                graphs = graph_sequence(args.relational_graph, env.agents, [env.agents[i] for i in named])
                mixing = mixing_weights(args.algo, graphs, device)
                with open(eval_path, "a") as f:
                    f.write(json.dumps({"kind": "alarm", "phase": ("before", "after")[malfunction]} | alarm) + "\n")
                eval_lines += 1
                writer.add_scalar("detection/alarm_episode", episode, global_step)
                detector.rearm()
                print(f"episode {episode}: the detector names {alarm['agent']}", flush=True)
        if detector is not None:
            detection.refit(detector, memory, episode)
            loop |= dict(eval_lines=eval_lines, detector=detector.state_dict())
        loop["named"] = named
        stopping = bool(STOP) and episode < args.total_episodes
        if stopping or (args.checkpoint_every and episode % args.checkpoint_every == 0 and episode < args.total_episodes):  # fmt: skip
            state = training_state(args, nets, optimizers, memory, rng, malfunction=malfunction, **loop)
            save_checkpoint(checkpoint_path, state | {"lock_angles": None if env.lock_angles is None else env.lock_angles.tolist()})  # fmt: skip
        if stopping:
            print(f"stopped at episode {episode}; checkpoint written, continue with --resume --run-name {run_name}")
            sys.exit(130)
        if episode % args.log_every == 0 or episode == args.total_episodes:
            elapsed = max(time.time() - start_time, 1e-9)
            sps, eps = (global_step - start_step) / elapsed, (episode - start_episode) / elapsed
            writer.add_scalar("charts/SPS", int(sps), global_step)
            print(f"episode {episode}/{args.total_episodes} step {global_step} | {eps:.2f} ep/s {sps:.0f} SPS | return "
                  f"{np.mean(window or [ep_return]):.2f} | ETA {(args.total_episodes - episode) / eps / 60:.1f} min", flush=True)  # fmt: skip
        obs, _ = env.reset(seed=envs.episode_seed(args.seed, 0, episode))
        ep_return = 0.0

    if args.save_model:  # the greedy policy and what tools/replay.py needs to play it
        model = {
            "args": asdict(args),
            "nets": {"qf": qf.state_dict()},
            "method": METHODS[args.algo],
            "episode": episode,
        }
        lock_angles = None if env.lock_angles is None else env.lock_angles.tolist()
        save_checkpoint(
            os.path.join(run_dir, "model.pt"), model | {"malfunction": malfunction, "lock_angles": lock_angles}
        )
    summary = dict(method=METHODS[args.algo], env_id=env_id, seed=args.seed, **tests, total_episodes=args.total_episodes,
                   malfunction_episode=args.malfunction_episode, wall_time_s=wall_time_s + time.time() - start_time,
                   global_step=global_step, n_updates=n_updates)  # fmt: skip
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    if not args.keep_checkpoint and os.path.exists(checkpoint_path):
        os.remove(checkpoint_path)  # the run is complete (summary.json); its checkpoint only held the way there
    writer.close()
    env.close()
    eval_env.close()
