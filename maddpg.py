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
import contextlib
import fcntl
import importlib.metadata
import importlib.util
import io
import json
import math
import os
import platform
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


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    cuda: bool = False
    """if toggled, use a GPU when one is present"""
    torch_threads: int = 1
    """CPU threads for torch (1 is fastest for acting and on a shared machine; 2 can speed up learning)"""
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
    """who tells the team (only --replay-action executed listens): oracle (the schedule) or detection.py from
    what the team observes: behaviour (a leg whose torques stop moving it as before) or return (its drop)"""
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
    critic_input: Literal["observations", "state"] = "observations"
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
    """where --tau applies: env-step (the paper's text, "at each time-step": compounded to 1-(1-tau)^train_frequency
    per update) or update (the authors' code: once per learning update, i.e. 1/train_frequency as fast)"""
    td_loss: Literal["squared", "huber"] = "squared"
    """the critics' TD loss: squared (the paper's text and the authors' MADDPG) or huber with --huber-delta"""
    huber_delta: float = 1.0
    """the Huber loss's delta: quadratic for |TD error| <= delta, linear beyond"""
    replay_action: Literal["chosen", "executed"] = "chosen"
    """the failed leg's action in the replay: the one its actor chose, or the one executed (zero torque, as
    the authors' code stores)"""
    exploration_noise: float = 0.1
    """standard deviation of the Gaussian noise added to the actors' actions [inferred]"""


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


METHOD = "MADDPG"


def make_env(args: Args) -> envs.MaMuJoCoTeam:
    return envs.make_ant(scenario=args.scenario, agent_conf=args.agent_conf, agent_obsk=args.agent_obsk,
                         max_episode_steps=args.max_episode_steps)  # fmt: skip


def check_args(args: Args, agents: list[str]) -> None:
    """Raise ValueError naming the first bad option."""
    positive = ("hidden_size", "batch_size", "train_frequency", "total_episodes", "eval_every", "eval_episodes")
    positive += ("test_episodes", "log_every", "torch_threads")
    rules = [(getattr(args, k) >= 1, f"--{k.replace('_', '-')} must be >= 1") for k in positive]
    rules += [
        (0 < args.malfunction_episode < args.total_episodes, "--malfunction-episode must lie in (0, --total-episodes)")
    ]
    rules += [(args.buffer_size >= args.batch_size, "--buffer-size must be >= --batch-size")]
    rules += [(0 < args.tau <= 1 and 0 <= args.gamma <= 1, "need 0 < --tau <= 1 and 0 <= --gamma <= 1")]
    rules += [(min(args.learning_rate, args.actor_learning_rate, args.huber_delta) > 0, "--learning-rate, "
               "--actor-learning-rate and --huber-delta must be > 0"), (args.exploration_noise >= 0, "--exploration-noise must be >= 0")]  # fmt: skip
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
        keys = ("obs", "next_obs", "actions", "state", "next_state")
        arrays = {k: getattr(self, k)[..., : self.size, :] for k in keys}
        arrays |= {"rewards": self.rewards[: self.size], "terminated": self.terminated[: self.size]}
        return {k: torch.tensor(v) for k, v in arrays.items()} | {"pos": self.pos}

    def load_state_dict(self, state: dict) -> None:
        self.size, self.pos = len(state["rewards"]), state["pos"]
        for k in ("obs", "next_obs", "actions", "state", "next_state"):
            getattr(self, k)[..., : self.size, :] = state[k].numpy()
        self.rewards[: self.size], self.terminated[: self.size] = state["rewards"].numpy(), state["terminated"].numpy()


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
    args, given = parse_args()
    env_id = f"{args.scenario}-{args.agent_conf}"
    run_name = args.run_name or f"{env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    checkpoint_path, eval_path = os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "eval.jsonl")
    checkpoint = None
    try:
        if args.resume and args.run_name:
            checkpoint, args = load_checkpoint(checkpoint_path, args, given, RESUMABLE)
        elif any(os.path.exists(os.path.join(run_dir, f)) for f in ("checkpoint.pt", "summary.json")):
            raise ValueError(f"{run_dir} already holds a run (continue it with --resume, or use another --run-name)")
        eval_rows = open(eval_path).readlines() if checkpoint else []
        if checkpoint and len(eval_rows) < checkpoint["loop"]["eval_lines"]:
            raise ValueError(f"{eval_path} has fewer rows than its checkpoint recorded")
        env, eval_env = make_env(args), make_env(args)
        check_args(args, env.agents)
        schedule = envs.malfunction_schedule(args.malfunction_agent, args.malfunction_episode,
                                             args.later_malfunctions, env.agents, args.total_episodes)  # fmt: skip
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

    @torch.no_grad()
    def greedy(obs: np.ndarray) -> np.ndarray:
        """The actors' deterministic actions."""
        return actor(torch.as_tensor(obs, device=device).unsqueeze(1)).squeeze(1).cpu().numpy()

    detector = None if args.detection == "oracle" else detection.Detector(args.detection, env.agents, 0, 0,
        args.detection_threshold, args.return_threshold, detection.DynamicsDetector(n_agents, args.detection_threshold))  # fmt: skip

    # TRY NOT TO MODIFY: the loop state; a checkpoint holds all of it, so that a resumed run continues exactly.
    memory = ReplayMemory(args.buffer_size, n_agents, env.obs_dim, act_dim, critic_obs_dim * use_state)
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
        named = loop.get("named", [env.agents.index(args.malfunction_agent)] if malfunction else [])
        if detector is not None:
            detector.load_state_dict(loop["detector"])
        with open(eval_path + ".tmp", "w") as f:
            f.writelines(eval_rows[:eval_lines])  # rows written after the checkpoint are redone
        os.replace(eval_path + ".tmp", eval_path)
    broken = [agent for at, agent in schedule if at <= episode] if checkpoint is not None else []  # the world's
    if malfunction:  # the legs fail as they did before the checkpoint
        env.set_malfunction(broken, args.malfunction_mode, checkpoint["lock_angles"], args.malfunction_strength)
        eval_env.set_malfunction(broken, args.malfunction_mode, env.lock_angles, args.malfunction_strength)
    if not args.resume:
        config = asdict(args) | {"method": METHOD, "env_id": env_id, "agents": list(env.agents)}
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
    obs, _ = env.reset(seed=envs.episode_seed(args.seed, 0, episode))
    ep_return = 0.0
    while episode < args.total_episodes:
        if global_step >= args.learning_starts:
            actions = np.clip(greedy(obs) + rng.normal(0.0, args.exploration_noise, (n_agents, act_dim)), -1.0, 1.0)
        else:
            actions = rng.uniform(-1, 1, (n_agents, act_dim))
        state = env.state() if use_state else None
        next_obs, reward, terminated, truncated, info = env.step(actions)
        stored = actions
        if named and args.replay_action == "executed":  # ALGO LOGIC: the failed leg's torque was zero
            stored = actions.copy()
            stored[named] = 0.0
        memory.add(
            obs, stored, reward, next_obs, terminated, state, env.state() if use_state else None
        )  # a truncated episode still bootstraps
        if detector is not None:
            detector.step(obs, actions, next_obs)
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
            policy_loss = actor_loss(critic(critic_inputs(critic_obs, own, n_agents), frozen=True).squeeze(-1))
            actor_optimizer.zero_grad()
            policy_loss.backward()
            actor_optimizer.step()
            n_updates += 1
            soft_update(actor_target, actor, tau_per_update)
            soft_update(critic_target, critic, tau_per_update)
            if n_updates % 100 == 0:
                scalars = {"td_loss": loss.item() / n_agents, "actor_loss": policy_loss.item() / n_agents}
                scalars |= {"td_loss_mse": critic_loss(q_taken.detach(), target).item() / n_agents}
                scalars |= {"q_taken_mean": q_taken.mean().item(), "target_mean": target.mean().item()}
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
            row = {
                "kind": kind,
                "episode": episode,
                "global_step": global_step,
                "phase": ("before", "after")[malfunction],
            }
            row |= envs.evaluate_team(eval_env, greedy, n_episodes, args.seed, stream)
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
        for at, agent in schedule:  # the world: a leg breaks; nothing else changes, MADDPG adapts from the reward
            if episode == at:
                malfunction, broken = True, broken + [agent]
                env.set_malfunction(broken, args.malfunction_mode, strength=args.malfunction_strength)
                eval_env.set_malfunction(broken, args.malfunction_mode, env.lock_angles, args.malfunction_strength)
        alarm = None if detector is None else detector.episode_end(ep_return, episode, global_step)
        if detector is None and len(named) < len(schedule) and episode == schedule[len(named)][0]:
            named = named + [env.agents.index(schedule[len(named)][1])]  # the oracle tells at once
        if alarm:  # the team finds out: from now on the named leg's replay action is zero (if executed)
            named = named + [env.agents.index(alarm["agent"])]
            with open(eval_path, "a") as f:
                f.write(json.dumps({"kind": "alarm", "phase": ("before", "after")[malfunction]} | alarm) + "\n")
            eval_lines += 1
            writer.add_scalar("detection/alarm_episode", episode, global_step)
            detector.rearm()
            print(f"episode {episode}: the detector names {alarm['agent']}", flush=True)
        if detector is not None:
            detection.refit(detector, memory, episode)
        loop = dict(global_step=global_step, episode=episode, n_updates=n_updates, eval_lines=eval_lines,
                    wall_time_s=wall_time_s + time.time() - start_time, tests=tests, window=window,
                    named=named)  # fmt: skip
        loop |= {"detector": detector.state_dict()} if detector is not None else {}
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
            "nets": {"actor": actor.state_dict(), "critic": critic.state_dict()},
            "method": METHOD,
            "episode": episode,
        }
        lock_angles = None if env.lock_angles is None else env.lock_angles.tolist()
        save_checkpoint(
            os.path.join(run_dir, "model.pt"), model | {"malfunction": malfunction, "lock_angles": lock_angles}
        )
    summary = dict(method=METHOD, env_id=env_id, seed=args.seed, **tests, total_episodes=args.total_episodes,
                   malfunction_episode=args.malfunction_episode, wall_time_s=wall_time_s + time.time() - start_time,
                   global_step=global_step, n_updates=n_updates)  # fmt: skip
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    if not args.keep_checkpoint and os.path.exists(checkpoint_path):
        os.remove(checkpoint_path)  # the run is complete (summary.json); its checkpoint only held the way there
    writer.close()
    env.close()
    eval_env.close()
