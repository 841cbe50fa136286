"""MADDPG (Lowe et al., 2017) on the multi-agent Ant with a leg malfunction: the paper's baseline.

Every agent (leg) has a deterministic actor mu_i(o_i) (3x256 tanh, tanh output in [-1, 1]) and a
centralized critic Q_i(o_1..o_n, a_1..a_n) (3x256 ReLU) that sees all agents' observations (or the
global state) and actions. All critics regress on the one shared team reward:
    y = r + gamma (1 - terminated) Q_i'(o', mu_1'(o_1')..mu_n'(o_n'))
and actor i ascends Q_i(o, a_1..mu_i(o_i)..a_n), the other agents' actions taken from the replay batch.
Nothing is told about the malfunction: the agents must adapt from the reward alone.

    python maddpg.py                                         # the paper's run: 60000 episodes
    python maddpg.py --total-episodes 4000 --malfunction-episode 2000 --test-episodes 500
"""

import atexit
import importlib.util
import json
import math
import os
import platform
import random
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
    """CPU threads for torch (1 is fastest for acting and on a shared machine; 2 can speed up learning)"""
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
    critic_input: str = "observations"
    """what the centralized critics see besides all actions: observations (all agents') | state (global)"""
    hidden_size: int = 256
    """units in each of the three hidden layers (tanh in the actors, ReLU in the critics)"""
    learning_rate: float = 1e-3
    """the learning rate of the critics' Adam optimizer [inferred]"""
    actor_learning_rate: float = 1e-3
    """the learning rate of the actors' Adam optimizer [inferred]"""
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
    """soft target update rate (see --tau-per)"""
    tau_per: Literal["env-step", "update"] = "env-step"
    """where --tau applies: env-step (the paper's text, "at each time-step") or update (the authors' code:
    once per learning update, i.e. 1/train_frequency as fast)"""
    tau_every_step: bool = False
    """with --tau-per env-step: if toggled, soft-update the target every env step; else once per update with
    the compounded rate 1-(1-tau)^train_frequency (the same result: the online net only changes at updates)"""
    td_loss: Literal["squared", "huber"] = "squared"
    """the critics' TD loss: squared (the paper's text and the authors' MADDPG) or huber with --huber-delta"""
    huber_delta: float = 1.0
    """the Huber loss's delta: quadratic for |TD error| <= delta, linear beyond"""
    replay_action: Literal["chosen", "executed"] = "chosen"
    """the failed leg's action in the replay: the one its actor chose, or the one executed (zero torque, as
    the authors' code stores)"""
    exploration_noise: float = 0.1
    """standard deviation of the Gaussian noise added to the actors' actions [inferred]"""


METHOD = "MADDPG"
SCRIPT = os.path.basename(__file__)
CHECKPOINT_FORMAT = 2  # 2: weights-only (the replay as tensors); a checkpoint of another format is refused
CRITIC_INPUTS = ("observations", "state")
POSITIVE = ("hidden_size", "batch_size", "train_frequency", "total_episodes")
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


def check_args(args: Args) -> None:
    if args.critic_input not in CRITIC_INPUTS:
        raise ValueError(
            f"unknown --critic-input {args.critic_input!r} (choose from {', '.join(CRITIC_INPUTS)})"
        )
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
    if not (
        0 < args.tau <= 1 and 0 <= args.gamma <= 1 and min(args.learning_rate, args.actor_learning_rate) > 0
    ):
        raise ValueError(
            "need 0 < --tau <= 1, 0 <= --gamma <= 1, --learning-rate > 0 and --actor-learning-rate > 0"
        )
    if args.exploration_noise < 0:
        raise ValueError(f"--exploration-noise must be >= 0, got {args.exploration_noise}")
    if args.resume and not args.run_name:
        raise ValueError("--resume needs --run-name (the run directory to continue)")
    if args.track and importlib.util.find_spec("wandb") is None:
        raise ValueError("--track needs wandb (pip install wandb)")
    if args.huber_delta <= 0:
        raise ValueError(f"--huber-delta must be > 0, got {args.huber_delta}")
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
    """Preallocated joint transitions, agent-major, so one shared index set gives (n_agents, B, ...).
    ALGO LOGIC: with state_dim > 0 it also keeps the global state and next state for the critics."""

    def __init__(self, capacity: int, n_agents: int, obs_dim: int, act_dim: int, state_dim: int = 0):
        self.capacity, self.pos, self.size = capacity, 0, 0
        self.obs = np.zeros((n_agents, capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((n_agents, capacity, obs_dim), np.float32)
        self.actions = np.zeros((n_agents, capacity, act_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.state = np.zeros((capacity, state_dim), np.float32)  # zero width when unused
        self.next_state = np.zeros_like(self.state)

    def add(self, obs, actions, reward, next_obs, terminated, state=None, next_state=None) -> None:
        i = self.pos
        self.obs[:, i], self.actions[:, i], self.next_obs[:, i] = obs, actions, next_obs
        self.rewards[i], self.terminated[i] = reward, terminated
        if state is not None:
            self.state[i], self.next_state[i] = state, next_state
        self.pos, self.size = (i + 1) % self.capacity, min(self.size + 1, self.capacity)

    def batch(self, idx: np.ndarray, device) -> dict[str, torch.Tensor]:
        """The transitions at idx, the same time steps for every agent."""
        parts = {"obs": self.obs[:, idx], "actions": self.actions[:, idx], "rewards": self.rewards[idx]}
        parts |= {"next_obs": self.next_obs[:, idx], "terminated": self.terminated[idx]}
        if self.state.shape[1]:
            parts |= {"state": self.state[idx], "next_state": self.next_state[idx]}
        return {k: torch.from_numpy(v).to(device) for k, v in parts.items()}

    def state_dict(self) -> dict:
        """Tensors (copies), so a checkpoint loads with torch.load(weights_only=True)."""
        n = self.size
        arrays = {
            k: getattr(self, k)[..., :n, :] for k in ("obs", "next_obs", "actions", "state", "next_state")
        }
        arrays |= {"rewards": self.rewards[:n], "terminated": self.terminated[:n]}
        return {k: torch.tensor(v) for k, v in arrays.items()} | {"pos": self.pos}

    def load_state_dict(self, state: dict) -> None:
        n = len(state["rewards"])
        for k in ("obs", "next_obs", "actions", "state", "next_state"):
            getattr(self, k)[..., :n, :] = np.asarray(state[k])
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


# ALGO LOGIC: the stacked actors and critics, and the MADDPG targets and losses.
class StackedMLP(nn.Module):
    """One MLP per agent, all agents in one torch.baddbmm per layer on weights of shape (n_agents, in, out)."""

    def __init__(self, n_agents: int, sizes: list[int], activation, out_activation=None):
        super().__init__()
        self.activation, self.out_activation = activation, out_activation
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1 / math.sqrt(fan_in)  # nn.Linear's default initialisation, per agent
            self.weights.append(nn.Parameter(torch.empty(n_agents, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n_agents, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """x (n_agents, B, in) -> (n_agents, B, out). frozen: gradients flow to x but not to the weights
        (the actor loss differentiates the critic with respect to the action only)."""
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if frozen:
                w, b = w.detach(), b.detach()
            x = torch.baddbmm(b, x, w)
            if k < len(self.weights) - 1:
                x = self.activation(x)
        return x if self.out_activation is None else self.out_activation(x)


def joint(x: torch.Tensor) -> torch.Tensor:
    """Agent-major (n_agents, B, d) -> one joint row per transition (B, n_agents * d)."""
    return x.transpose(0, 1).reshape(x.shape[1], -1)


def critic_inputs(critic_obs: torch.Tensor, joint_actions: torch.Tensor, n_agents: int) -> torch.Tensor:
    """Every critic's input (n_agents, B, D): critic_obs (B, D_obs) and joint actions, either the same
    for all critics (B, n_agents * act_dim) or one per critic (n_agents, B, n_agents * act_dim)."""
    return torch.cat([critic_obs.expand(n_agents, -1, -1), joint_actions.expand(n_agents, -1, -1)], -1)


def own_action_joint(actions: torch.Tensor, policy_actions: torch.Tensor) -> torch.Tensor:
    """The joint action critic i judges in actor i's loss: agent i's slot holds mu_i(o_i), the others
    hold the replayed actions (the MADDPG form). Both (n_agents, B, act_dim) -> (n_agents, B, n * act)."""
    n, batch, act_dim = actions.shape
    own = torch.eye(n, dtype=torch.bool, device=actions.device)[:, None, :, None]
    mixed = torch.where(own, policy_actions.transpose(0, 1)[None], actions.transpose(0, 1)[None])
    return mixed.reshape(n, batch, n * act_dim)


def critic_td_target(rewards, terminated, next_q, gamma: float) -> torch.Tensor:
    """y_i = r + gamma (1 - terminated) Q_i'(o', mu'(o')): every critic regresses on the team reward.
    rewards, terminated: (B,); next_q: (n_agents, B). Truncation is not termination: it bootstraps."""
    return rewards + gamma * (1.0 - terminated) * next_q


def critic_loss(q_taken: torch.Tensor, target: torch.Tensor, kind: str = "squared", delta: float = 1.0):
    """Each critic's squared (or Huber: (q-y)^2/2 for |q-y| <= delta, else delta (|q-y| - delta/2)) TD
    error, averaged over the batch and summed over the critics; q_taken, target: (n_agents, B)."""
    if kind == "squared":
        return ((target - q_taken) ** 2).mean(1).sum()
    return F.huber_loss(q_taken, target, reduction="none", delta=delta).mean(1).sum()


def target_rate(tau: float, tau_per: str, train_frequency: int) -> float:
    """The soft-update rate per learning update: tau (--tau-per update, the authors' code) or, for tau per
    env step (the paper's text), tau compounded over the train_frequency steps between updates."""
    return 1 - (1 - tau) ** train_frequency if tau_per == "env-step" else tau


def actor_loss(q_own: torch.Tensor) -> torch.Tensor:
    """-Q_i(o, a_1..mu_i(o_i)..a_n), averaged over the batch and summed over the agents (n_agents, B).
    The sum gives every actor the gradient it would get alone: actor i moves only its own critic's input."""
    return -q_own.mean(1).sum()


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        check_args(args)
        env, eval_env = make_env(args), make_env(args)
        if args.malfunction_agent not in env.agents:
            raise ValueError(f"--malfunction-agent {args.malfunction_agent!r} is not in the env {env.agents}")
        env_id = f"{args.scenario}-{args.agent_conf}"
        run_name = args.run_name or f"{env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run_dir = os.path.join("runs", run_name)
        ckpt_path, eval_path = os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "eval.jsonl")
        if args.resume:
            ckpt = load_checkpoint(ckpt_path)
            for k, v in ckpt["args"].items():
                if k not in RESUMABLE_CHANGES and getattr(args, k) != v:
                    raise ValueError(
                        f"the checkpoint was written with --{k.replace('_', '-')} {v}, not {getattr(args, k)}"
                    )
            eval_rows = open(eval_path).readlines() if os.path.exists(eval_path) else []
            if len(eval_rows) < ckpt["eval_lines"]:
                raise ValueError(
                    f"{eval_path} has fewer rows than its checkpoint recorded ({ckpt['eval_lines']})"
                )
        elif any(os.path.exists(os.path.join(run_dir, f)) for f in ("checkpoint.pt", "summary.json")):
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

    # ALGO LOGIC: actors, centralized critics, their targets and optimizers, acting
    use_state = args.critic_input == "state"
    critic_obs_dim = len(env.state()) if use_state else n_agents * env.obs_dim
    actor_sizes = [env.obs_dim] + [args.hidden_size] * 3 + [act_dim]
    critic_sizes = [critic_obs_dim + n_agents * act_dim] + [args.hidden_size] * 3 + [1]
    actor = StackedMLP(n_agents, actor_sizes, torch.tanh, torch.tanh).to(device)
    critic = StackedMLP(n_agents, critic_sizes, torch.relu).to(device)
    actor_target = StackedMLP(n_agents, actor_sizes, torch.tanh, torch.tanh).to(device)
    critic_target = StackedMLP(n_agents, critic_sizes, torch.relu).to(device)
    actor_target.load_state_dict(actor.state_dict())
    critic_target.load_state_dict(critic.state_dict())
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.actor_learning_rate, fused=True)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, fused=True)
    nets = {"actor": actor, "critic": critic, "actor_target": actor_target, "critic_target": critic_target}
    optimizers = {"actor": actor_optimizer, "critic": critic_optimizer}
    tau_per_update = target_rate(args.tau, args.tau_per, args.train_frequency)
    failed = env.agents.index(args.malfunction_agent)

    @torch.no_grad()
    def greedy(obs: np.ndarray, generator: torch.Generator | None = None) -> np.ndarray:
        """The actors' deterministic actions (the generator is unused: nothing here is random)."""
        return actor(torch.as_tensor(obs, device=device).unsqueeze(1)).squeeze(1).cpu().numpy()

    def explore(obs: np.ndarray) -> np.ndarray:
        noise = rng.normal(0.0, args.exploration_noise, (n_agents, act_dim))
        return np.clip(greedy(obs) + noise, -1.0, 1.0)

    memory = ReplayMemory(args.buffer_size, n_agents, env.obs_dim, act_dim, critic_obs_dim * use_state)
    global_step, episode, n_updates, eval_lines, window, tests, prior_wall = 0, 0, 0, 0, [], {}, 0.0
    if args.resume:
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
        with open(eval_path, "w") as f:  # rows written after the checkpoint are redone
            f.writelines(eval_rows[:eval_lines])
    render_env = None  # built at the first captured video

    def apply_malfunction(lock_angles=None) -> None:
        """Fail the leg in the training env; the eval envs copy its failure (the lock angles, if locked)."""
        env.set_malfunction(args.malfunction_agent, args.malfunction_mode, lock_angles=lock_angles)
        for e in (eval_env, render_env):
            if e is not None:
                e.set_malfunction(args.malfunction_agent, args.malfunction_mode, lock_angles=env.lock_angles)

    malfunction = episode >= args.malfunction_episode
    if malfunction:
        apply_malfunction(ckpt["lock_angles"])

    os.makedirs(run_dir, exist_ok=True)
    config = vars(args) | {"method": METHOD, "env_id": env_id, "agents": list(env.agents)}
    config |= {"script": SCRIPT, "run_name": run_name, "provenance": provenance()}
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=config, name=run_name, id=run_name, save_code=True, resume="allow")  # fmt: skip
    writer = SummaryWriter(run_dir, purge_step=global_step if args.resume else None)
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

    obs, _ = env.reset(seed=episode_seed(args.seed, 0, episode))
    ep_return = 0.0
    while episode < args.total_episodes:
        t0 = time.perf_counter()
        actions = (
            explore(obs) if global_step >= args.learning_starts else rng.uniform(-1, 1, (n_agents, act_dim))
        )
        t1 = time.perf_counter()
        state = env.state() if use_state else None
        next_obs, reward, terminated, truncated, info = env.step(actions)
        t2 = time.perf_counter()
        next_state = env.state() if use_state else None
        # a truncated episode still bootstraps
        stored = actions
        if malfunction and args.replay_action == "executed":  # ALGO LOGIC: the failed leg's torque was zero
            stored = actions.copy()
            stored[failed] = 0.0
        memory.add(obs, stored, reward, next_obs, terminated, state, next_state)
        obs, ep_return, global_step = next_obs, ep_return + reward, global_step + 1

        # ALGO LOGIC: learn (one shared minibatch of transitions for all agents)
        if global_step > args.learning_starts and global_step % args.train_frequency == 0:
            b = memory.batch(rng.integers(0, memory.size, args.batch_size), device)
            critic_obs = b["state"] if use_state else joint(b["obs"])
            with torch.no_grad():
                next_critic_obs = b["next_state"] if use_state else joint(b["next_obs"])
                next_actions = joint(actor_target(b["next_obs"]))
                next_q = critic_target(critic_inputs(next_critic_obs, next_actions, n_agents)).squeeze(-1)
                target = critic_td_target(b["rewards"], b["terminated"], next_q, args.gamma)
            q_taken = critic(critic_inputs(critic_obs, joint(b["actions"]), n_agents)).squeeze(-1)
            loss = critic_loss(q_taken, target, args.td_loss, args.huber_delta)
            critic_optimizer.zero_grad()
            loss.backward()
            critic_optimizer.step()
            own = own_action_joint(b["actions"], actor(b["obs"]))  # the updated critic judges the actors
            policy_loss = actor_loss(
                critic(critic_inputs(critic_obs, own, n_agents), frozen=True).squeeze(-1)
            )
            actor_optimizer.zero_grad()
            policy_loss.backward()
            actor_optimizer.step()
            n_updates += 1
            if not args.tau_every_step:
                soft_update(actor_target, actor, tau_per_update)
                soft_update(critic_target, critic, tau_per_update)
            if n_updates % 100 == 0:
                writer.add_scalar("losses/td_loss", loss.item() / n_agents, global_step)
                writer.add_scalar("losses/actor_loss", policy_loss.item() / n_agents, global_step)
                mse = critic_loss(q_taken.detach(), target).item() / n_agents
                writer.add_scalar("losses/td_loss_mse", mse, global_step)
                writer.add_scalar("losses/q_taken_mean", q_taken.mean().item(), global_step)
                writer.add_scalar("losses/target_mean", target.mean().item(), global_step)
        if args.tau_every_step:
            soft_update(actor_target, actor, args.tau)
            soft_update(critic_target, critic, args.tau)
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
            apply_malfunction()
            malfunction = True
        stopping = STOP.is_set() and episode < args.total_episodes
        if stopping or (
            args.checkpoint_every and episode % args.checkpoint_every == 0 and episode < args.total_episodes
        ):
            rng_states = {
                "python": random.getstate(),
                "numpy": rng.bit_generator.state,
                "torch": torch.get_rng_state(),
            }
            rng_states["cuda"] = torch.cuda.get_rng_state_all() if device.type == "cuda" else None
            save_checkpoint(ckpt_path, {
                "nets": {k: v.state_dict() for k, v in nets.items()},
                "optimizers": {k: v.state_dict() for k, v in optimizers.items()},
                "args": vars(args), "memory": memory.state_dict(), "rng": rng_states, "malfunction": malfunction,
                "lock_angles": None if env.lock_angles is None else env.lock_angles.tolist(),
                "script": SCRIPT, "format": CHECKPOINT_FORMAT,
                "global_step": global_step, "episode": episode, "n_updates": n_updates, "eval_lines": eval_lines,
                "window": window, "tests": tests, "wall_time_s": prior_wall + time.time() - start_time,
            })  # fmt: skip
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
        torch.save(
            {"actor": actor.state_dict(), "critic": critic.state_dict(), "args": vars(args)},
            os.path.join(run_dir, "model.pt"),
        )
    summary = {"method": METHOD, "env_id": env_id, "seed": args.seed} | tests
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
