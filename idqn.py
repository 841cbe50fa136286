"""Independent DQN (IDQN) on the malfunction grid-world: the paper's IDQN baseline.

Each agent is its own DQN learning from its own reward r_i; the four networks are merely evaluated together
(stacked weights, one batched forward and one Adam over all, which is elementwise, so still independent).

    python idqn.py
    python idqn.py --save-model --run-name idqn && python idqn.py --replay-model runs/idqn/model.pt --gif idqn.gif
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
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

import envs


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """if toggled, cuda will be enabled (the networks are tiny: the CPU is faster)"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases (needs wandb installed)"""
    wandb_project_name: str = "collaborative-adaptation"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    save_model: bool = False
    """whether to save the networks to runs/{run_name}/model.pt (and model_before.pt at the malfunction)"""
    run_name: str | None = None
    """the run's folder under runs/ (default: {env_id}__{exp_name}__{seed}__{unix time})"""
    resume: bool = False
    """continue runs/{run_name} from its checkpoint.pt (needs --run-name; the run's saved options are used)"""
    checkpoint_every: int = 1000
    """write runs/{run_name}/checkpoint.pt every this many episodes"""
    keep_checkpoint: bool = False
    """if toggled, keep checkpoint.pt when the run completes (it holds the whole replay memory)"""
    replay_model: str | None = None
    """instead of training: play one greedy episode of this saved model.pt (with its malfunction) and exit"""
    gif: str | None = None
    """with --replay-model: write that episode to this .gif (or .mp4)"""

    # Grid-world and malfunction
    layout: str = envs.DEFAULT_LAYOUT
    """the ASCII map: rows split by '/', '*' resource, '.' empty, agents' first letters [inferred]"""
    max_steps: int = 25
    """episode time limit [inferred]"""
    push_reward: float = 1.0
    """reward to the pusher per successful push [inferred]"""
    malfunction_agent: str = "green"
    """the agent that malfunctions ('none': nobody; the epsilon reset and graph switch still happen)"""
    malfunction_episode: int = 5000
    """the malfunction happens after this many training episodes [inferred]"""
    total_episodes: int = 20000
    """total training episodes [inferred]"""
    eval_every: int = 50
    """one greedy test episode every this many training episodes"""
    print_every: int = 1000
    """a progress line every this many episodes"""

    # Algorithm specific arguments
    learning_rate: float = 1e-4
    """Adam's learning rate [inferred; 1e-3 lets VDN/CA-VDN lose their converged policy, see README]"""
    td_loss: Literal["squared", "huber"] = "squared"
    """the TD loss: squared (the paper's text) or huber with --huber-delta (for the sensitivity study)"""
    huber_delta: float = 1.0
    """the Huber loss's delta: quadratic for |TD error| <= delta, linear beyond"""
    buffer_size: int = 50000
    """the replay memory's capacity in time steps"""
    gamma: float = 0.99
    """the discount factor gamma [inferred]"""
    hidden_dim: int = 128
    """width of each agent's two hidden ReLU layers"""
    target_network_frequency: int = 200
    """the target networks are hard-copied from the online networks every this many episodes"""
    batch_size: int = 32
    """transitions per gradient step"""
    train_iterations: int = 10
    """gradient steps at the end of every episode"""
    start_e: float = 1.0
    """the starting epsilon for exploration (and its value right after the malfunction)"""
    end_e: float = 0.05
    """the final epsilon [inferred]"""
    exploration_episodes: int = 2000
    """epsilon decays linearly from start_e to end_e over this many episodes [inferred]"""
    reset_epsilon: bool = True
    """reset epsilon to start_e at the malfunction (the paper does), then decay it again"""
    bootstrap_truncated: bool = True
    """bootstrap through the time limit (the observation has no clock, so a timeout is not a terminal state)"""


SCRIPT = os.path.basename(__file__)
CHECKPOINT_FORMAT = 2  # 2: with the script's name and this number; a checkpoint of another one is refused


def linear_schedule(start_e: float, end_e: float, duration: int, t: int) -> float:
    return start_e + (end_e - start_e) * min(max(t, 0) / duration, 1.0)


def make_env(args: Args, render_mode: str | None = None) -> envs.GridWorld:
    return envs.make_gridworld(
        layout=args.layout, max_steps=args.max_steps, push_reward=args.push_reward, render_mode=render_mode
    )


def check_args(args: Args, agents: list[str]) -> None:
    """Raise ValueError naming the first bad option."""
    positive = ("total_episodes", "malfunction_episode", "eval_every", "checkpoint_every", "print_every")
    positive += ("buffer_size", "hidden_dim", "target_network_frequency", "batch_size", "train_iterations")
    for name in (*positive, "exploration_episodes", "learning_rate", "huber_delta"):
        if not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.malfunction_episode >= args.total_episodes:
        raise ValueError(
            f"--malfunction-episode {args.malfunction_episode} is not below --total-episodes {args.total_episodes}"
        )
    if args.malfunction_agent != "none" and args.malfunction_agent not in agents:
        raise ValueError(f"--malfunction-agent {args.malfunction_agent!r} is not one of {agents} (or 'none')")
    for name in ("gamma", "start_e", "end_e"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    if args.resume and not args.run_name:
        raise ValueError("--resume needs --run-name (the run to continue)")
    if args.track and importlib.util.find_spec("wandb") is None:
        raise ValueError("--track needs wandb (pip install wandb)")
    if args.gif and not args.replay_model:
        raise ValueError("--gif needs --replay-model")


def fail(message: str) -> None:
    print(f"error: {' '.join(message.split())[:300]}", file=sys.stderr)  # one line, even for long exceptions
    sys.exit(2)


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


class BatchedQNetwork(nn.Module):
    """One MLP per agent (obs -> hidden -> hidden -> one Q value per action, ReLU), all agents in one
    forward pass: each layer's weights are stacked to (n_agents, in, out) and applied as a batched matmul."""

    def __init__(self, n_agents: int, obs_dim: int, n_actions: int, hidden_dim: int):
        super().__init__()
        dims = [obs_dim, hidden_dim, hidden_dim, n_actions]
        # nn.Linear's default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), for every agent.
        self.weights = nn.ParameterList(
            nn.Parameter(torch.empty(n_agents, i, o).uniform_(-1 / math.sqrt(i), 1 / math.sqrt(i)))
            for i, o in zip(dims[:-1], dims[1:], strict=True)
        )
        self.biases = nn.ParameterList(
            nn.Parameter(torch.empty(n_agents, 1, o).uniform_(-1 / math.sqrt(i), 1 / math.sqrt(i)))
            for i, o in zip(dims[:-1], dims[1:], strict=True)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(n_agents, batch, obs_dim) -> (n_agents, batch, n_actions)."""
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if k < len(self.weights) - 1:
                x = torch.relu(x)
        return x


class ReplayMemory:
    """Preallocated ring buffer of per-agent transitions, stored agent-major so that a sample is already
    shaped (n_agents, ...) for the batched networks; "dones" holds one shared flag per transition."""

    def __init__(self, capacity: int, n_agents: int, obs_dim: int):
        self.capacity, self.pos, self.size = capacity, 0, 0
        self.data = {
            "obs": np.zeros((n_agents, capacity, obs_dim), np.float32),
            "actions": np.zeros((n_agents, capacity), np.int64),
            "rewards": np.zeros((n_agents, capacity), np.float32),
            "next_obs": np.zeros((n_agents, capacity, obs_dim), np.float32),
            "dones": np.zeros((1, capacity), np.float32),
        }

    def add(self, **transition) -> None:
        for k, v in transition.items():
            self.data[k][:, self.pos] = v
        self.pos, self.size = (self.pos + 1) % self.capacity, min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, shape: tuple[int, ...], device: torch.device) -> dict:
        """Uniform indices of the given shape; every array comes back shaped (n_agents or 1, *shape, ...)."""
        idx = rng.integers(0, self.size, size=shape)
        return {k: torch.from_numpy(v[:, idx]).to(device) for k, v in self.data.items()}

    def state_dict(self) -> dict:
        arrays = {k: torch.from_numpy(v[:, : self.size].copy()) for k, v in self.data.items()}
        return arrays | {"pos": self.pos, "size": self.size}

    def load_state_dict(self, state: dict) -> None:
        self.pos, self.size = state["pos"], state["size"]
        for k, v in self.data.items():
            v[:, : self.size] = state[k].numpy()


def greedy_actions(q_network: BatchedQNetwork, obs: np.ndarray, device: torch.device) -> np.ndarray:
    """Each agent's argmax action for its own (n_agents, obs_dim) observation row."""
    with torch.inference_mode():
        return q_network(torch.from_numpy(obs).to(device)[:, None]).argmax(2)[:, 0].cpu().numpy()


def greedy_episode(env: envs.GridWorld, q_network: BatchedQNetwork, device: torch.device, frames=None):
    """One greedy episode (env and policy are deterministic, so one episode is the exact test). Returns
    each agent's episode reward, the episode length and which agents consumed a resource."""
    obs = env.reset_array()
    returns, consumed, length = np.zeros(env.n_agents), np.zeros(env.n_agents, bool), 0
    if frames is not None:
        frames.append(env.render())
    while True:
        actions = greedy_actions(q_network, obs, device)
        obs, rewards, terminated, truncated, info = env.step_array(actions)
        returns, consumed, length = returns + rewards, consumed | (info["consumed"] > 0), length + 1
        if frames is not None:
            frames.append(env.render())
        if terminated or truncated:
            return returns, length, consumed


def save_model(path: str, q_network: BatchedQNetwork, args: Args, method: str, malfunctioning, episode: int):
    """The networks plus what replay() needs to rebuild the env and play them."""
    model = {"q_network": q_network.state_dict(), "args": asdict(args), "method": method, "episode": episode}
    torch.save(model | {"malfunctioning": malfunctioning}, path)


def replay(path: str, gif: str | None, device: torch.device) -> None:
    """Play one greedy episode of a saved model.pt with the malfunction it was saved with; optionally a GIF."""
    try:
        saved = torch.load(path, map_location=device, weights_only=True)
        train_args = Args(**saved["args"])
        env = make_env(train_args, render_mode="rgb_array")
        env.set_malfunction(saved["malfunctioning"])
        n_actions = env.action_space(env.possible_agents[0]).n
        q_network = BatchedQNetwork(env.n_agents, env.obs_dim, n_actions, train_args.hidden_dim).to(device)
        q_network.load_state_dict(saved["q_network"])
    except Exception as e:  # missing, corrupt or foreign file: one line, not a traceback
        fail(f"cannot load model {path!r} ({type(e).__name__}: {e})")
    frames = [] if gif else None
    returns, length, consumed = greedy_episode(env, q_network, device, frames)
    rewards = [
        f"{a} {r:+.0f}" + ("" if c else " (no resource)")
        for a, r, c in zip(env.possible_agents, returns, consumed, strict=True)
    ]
    print(
        f"{saved['method']} after {saved['episode']} episodes, malfunctioning: {saved['malfunctioning']}; "
        f"greedy episode of {length} steps: {', '.join(rewards)}; team {returns.sum():+.0f}"
    )
    if gif:
        envs.save_animation(frames, gif, fps=2)
        print(f"wrote {gif}")


# ALGO LOGIC: one DQN per agent on its own reward (agents on the last axis)
def td_target(rewards, next_q_max, dones, gamma: float):
    """Each agent's DQN target r_i + gamma (1 - done) max_a Q'_i(s', a). rewards, next_q_max: (..., n_agents);
    dones: (...)."""
    return rewards + gamma * (1.0 - dones)[..., None] * next_q_max


def td_loss(q_taken, targets, kind: str = "squared", delta: float = 1.0):
    """Sum over agents of each agent's mean squared (or Huber) TD error, so each network gets exactly its
    own DQN gradient; q_taken, targets: (batch, n_agents)."""
    if kind == "huber":
        return F.huber_loss(q_taken, targets, reduction="none", delta=delta).mean(0).sum()
    return ((q_taken - targets) ** 2).mean(0).sum()


if __name__ == "__main__":
    args = tyro.cli(Args)
    torch.set_num_threads(1)  # tiny batches: one thread is fastest, and parallel runs don't fight
    # Adam's running averages for parameters with zero gradients (dead ReLUs, inputs that stay 0) decay into
    # denormal floats, which make CPU arithmetic several times slower; flushing them to 0 changes nothing else.
    torch.set_flush_denormal(True)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    try:
        env, eval_env = make_env(args), make_env(args)
        agents = env.possible_agents
        check_args(args, agents)
    except ValueError as e:
        fail(str(e))
    if args.replay_model:
        replay(args.replay_model, args.gif, device)
        sys.exit(0)

    # Run folder: resume from its checkpoint, or refuse to start over a run that holds one.
    run_name = args.run_name or f"gridworld__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    checkpoint_path, eval_path = os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "eval.jsonl")
    checkpoint = None
    if args.resume:
        if not os.path.isfile(checkpoint_path):
            fail(f"--resume: no checkpoint at {checkpoint_path}")
        try:
            checkpoint = torch.load(
                checkpoint_path, map_location=device, weights_only=True
            )  # never runs code
            if not isinstance(checkpoint, dict):
                raise TypeError(type(checkpoint).__name__)
        except Exception as e:
            fail(f"--resume: {checkpoint_path} is unreadable or not a checkpoint ({type(e).__name__})")
        if checkpoint.get("script") != SCRIPT or checkpoint.get("format") != CHECKPOINT_FORMAT:
            fail(f"--resume: {checkpoint_path} is a checkpoint of {checkpoint.get('script', 'an unknown script')} "
                 f"format {checkpoint.get('format', 1)}, not of {SCRIPT} format {CHECKPOINT_FORMAT}")  # fmt: skip
        cli_args, args = args, Args(**{**checkpoint["args"], "resume": True})
        env, eval_env = make_env(args), make_env(args)
        given = [k for k, v in asdict(cli_args).items() if v != getattr(Args(), k)]  # options set on the CLI
        ignored = [k.replace("_", "-") for k in given if getattr(args, k) != getattr(cli_args, k)]
        if ignored:
            print(f"resume: using the run's saved options, ignoring --{', --'.join(ignored)}")
    elif any(os.path.exists(os.path.join(run_dir, f)) for f in ("checkpoint.pt", "summary.json")):
        fail(f"{run_dir} already holds a run (continue it with --resume, or choose another --run-name)")

    malfunctioning = None if args.malfunction_agent == "none" else args.malfunction_agent
    # ALGO LOGIC: no relational graph; each agent has its own reward
    method = "IDQN"
    algo_config = {}

    try:
        take_lock(run_dir)
    except ValueError as e:
        fail(str(e))
    print(f"run folder: {run_dir}", flush=True)
    for sig in (signal.SIGTERM, signal.SIGINT):  # stop cleanly: checkpoint at the episode's end, then exit
        signal.signal(sig, request_stop)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    rng = np.random.default_rng(args.seed)
    env.reset_array(seed=args.seed)  # seeds env.np_random (the grid-world itself is deterministic)
    n_agents, obs_dim, n_actions = env.n_agents, env.obs_dim, env.action_space(agents[0]).n

    q_network = BatchedQNetwork(n_agents, obs_dim, n_actions, args.hidden_dim).to(device)
    target_network = BatchedQNetwork(n_agents, obs_dim, n_actions, args.hidden_dim).to(device)
    target_network.load_state_dict(q_network.state_dict())
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=True)
    memory = ReplayMemory(args.buffer_size, n_agents, obs_dim)

    # Loop state; a checkpoint holds all of it, so a resumed run continues exactly where it stopped.
    episode, global_step, epsilon_origin, eval_lines, wall_time, phase, test_rows = (
        0,
        0,
        0,
        0,
        0.0,
        "before",
        {},
    )
    window_returns, window_episodes, window_loss = np.zeros(n_agents), 0, 0.0  # training since the last row
    if checkpoint is not None:
        q_network.load_state_dict(checkpoint["q_network"])
        target_network.load_state_dict(checkpoint["target_network"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        memory.load_state_dict(checkpoint["memory"])
        rng.bit_generator.state = checkpoint["rng"]
        torch.set_rng_state(checkpoint["torch_rng"])
        random.setstate(checkpoint["python_rng"])
        episode, global_step, epsilon_origin, eval_lines, wall_time = checkpoint["counters"]
        (phase, test_rows), (window_returns, window_episodes, window_loss) = (
            checkpoint["phase"],
            checkpoint["window"],
        )
        window_returns = window_returns.numpy()
        if phase == "after":
            env.set_malfunction(malfunctioning)
            eval_env.set_malfunction(malfunctioning)
        with open(eval_path) as f:
            kept = f.readlines()[:eval_lines]
        with open(eval_path + ".tmp", "w") as f:
            f.writelines(kept)
        os.replace(eval_path + ".tmp", eval_path)
    else:
        os.makedirs(run_dir, exist_ok=True)
        config = asdict(args) | {"method": method, "env_id": "gridworld", "agents": agents}
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump(config | {"script": SCRIPT, "provenance": provenance()} | algo_config, f, indent=2)
        open(eval_path, "w").close()

    if args.track:
        import wandb

        wandb.init(
            project=args.wandb_project_name,
            entity=args.wandb_entity,
            sync_tensorboard=True,
            config=vars(args),
            name=run_name,
            id=run_name,  # one W&B run per run folder: a resumed run continues it
            resume="allow",
            save_code=True,
        )
    writer = SummaryWriter(run_dir, purge_step=global_step if checkpoint else None)
    writer.add_text(
        "hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
    )

    start_time, start_step, start_episode = time.time(), global_step, episode
    time_split = dict.fromkeys(("env", "acting", "learning", "eval_and_logging"), 0.0)
    last_team_return = float("nan")
    while episode < args.total_episodes:
        epsilon = linear_schedule(
            args.start_e, args.end_e, args.exploration_episodes, episode - epsilon_origin
        )
        obs = env.reset_array()
        episode_returns = np.zeros(n_agents)
        while True:
            t0 = time.perf_counter()
            explore = rng.random(n_agents) < epsilon
            actions = rng.integers(n_actions, size=n_agents)
            if not explore.all():
                actions = np.where(explore, actions, greedy_actions(q_network, obs, device))
            t1 = time.perf_counter()
            next_obs, rewards, terminated, truncated, info = env.step_array(actions)
            t2 = time.perf_counter()
            # All resources consumed is terminal; the time limit is not, unless --no-bootstrap-truncated.
            done = terminated or (truncated and not args.bootstrap_truncated)
            memory.add(obs=obs, actions=actions, rewards=rewards, next_obs=next_obs, dones=done)
            obs, episode_returns, global_step = next_obs, episode_returns + rewards, global_step + 1
            time_split["acting"] += t1 - t0
            time_split["env"] += t2 - t1
            if terminated or truncated:
                break
        episode += 1
        window_returns, window_episodes = window_returns + episode_returns, window_episodes + 1

        t0 = time.perf_counter()
        if memory.size >= args.batch_size:
            batch = memory.sample(rng, (args.train_iterations, args.batch_size), device)
            with torch.no_grad():
                # The target network is fixed during these iterations, so one forward pass gives all targets.
                next_q = target_network(batch["next_obs"].flatten(1, 2)).view(
                    *batch["rewards"].shape, n_actions
                )
                next_q_max, rewards = next_q.max(-1).values.movedim(0, -1), batch["rewards"].movedim(0, -1)
                # ALGO LOGIC: each agent's own reward and its own next-state value
                targets = td_target(rewards, next_q_max, batch["dones"][0], args.gamma)
            for k in range(args.train_iterations):
                q_taken = q_network(batch["obs"][:, k]).gather(2, batch["actions"][:, k, :, None])[..., 0].T
                loss = td_loss(q_taken, targets[k], args.td_loss, args.huber_delta)  # ALGO LOGIC
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            window_loss += loss.item()
        if episode % args.target_network_frequency == 0:
            target_network.load_state_dict(q_network.state_dict())
        t1 = time.perf_counter()
        time_split["learning"] += t1 - t0

        # Greedy test rows: "eval" every eval_every episodes, "test" right before the malfunction and at the end.
        kinds = ["eval"] * (episode % args.eval_every == 0)
        kinds += ["test"] * (episode in (args.malfunction_episode, args.total_episodes))
        if kinds:
            returns, length, consumed = greedy_episode(eval_env, q_network, device)
            train_returns = (window_returns / window_episodes).tolist()
            row = {
                "episode": episode,
                "global_step": global_step,
                "phase": phase,
                "team_return": float(returns.sum()),
                "returns": dict(zip(agents, returns.tolist(), strict=True)),
                "train_team_return": sum(train_returns),
                "train_returns": dict(zip(agents, train_returns, strict=True)),
                "team_return_std": 0.0,
                "n_episodes": 1,
                "episode_length": length,
                "consumed": dict(zip(agents, consumed.tolist(), strict=True)),
                "epsilon": epsilon,
            }
            with open(eval_path, "a") as f:
                f.writelines(json.dumps({"kind": kind} | row) + "\n" for kind in kinds)
            eval_lines += len(kinds)
            if "test" in kinds:
                test_rows[phase] = {"kind": "test"} | row
            writer.add_scalar("charts/episodic_return", sum(train_returns), global_step)
            for agent, value in zip(agents, train_returns, strict=True):
                writer.add_scalar(f"charts/episodic_return_{agent}", value, global_step)
            writer.add_scalar("charts/epsilon", epsilon, global_step)
            writer.add_scalar(
                "charts/SPS", int((global_step - start_step) / (time.time() - start_time)), global_step
            )
            writer.add_scalar("losses/td_loss", window_loss / window_episodes, global_step)
            writer.add_scalar("eval/team_return", row["team_return"], global_step)
            for agent, value in row["returns"].items():
                writer.add_scalar(f"eval/return_{agent}", value, global_step)
            window_returns, window_episodes, window_loss = np.zeros(n_agents), 0, 0.0
            last_team_return = row["team_return"]

        if episode == args.malfunction_episode:
            if args.save_model:
                save_model(os.path.join(run_dir, "model_before.pt"), q_network, args, method, None, episode)
            phase = "after"
            env.set_malfunction(malfunctioning)
            eval_env.set_malfunction(malfunctioning)
            epsilon_origin = episode if args.reset_epsilon else epsilon_origin
            print(
                f"episode {episode}: {args.malfunction_agent} malfunctions, epsilon reset: {args.reset_epsilon}"
            )

        if episode % args.print_every == 0 or episode == args.total_episodes:
            elapsed = time.time() - start_time
            rate = (episode - start_episode) / elapsed
            print(
                f"{method} seed {args.seed}: episode {episode}/{args.total_episodes} | {rate:.0f} episodes/s"
                f" | {(global_step - start_step) / elapsed:.0f} steps/s | epsilon {epsilon:.2f}"
                f" | greedy team return {last_team_return:+.0f} | ETA {(args.total_episodes - episode) / rate:.0f} s",
                flush=True,
            )
        stopping = STOP.is_set() and episode < args.total_episodes
        if stopping or (episode % args.checkpoint_every == 0 and episode < args.total_episodes):
            checkpoint = {
                "script": SCRIPT,
                "format": CHECKPOINT_FORMAT,
                "args": asdict(args),
                "q_network": q_network.state_dict(),
                "target_network": target_network.state_dict(),
                "optimizer": optimizer.state_dict(),
                "memory": memory.state_dict(),
                "rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
                "python_rng": random.getstate(),
                "counters": [
                    episode,
                    global_step,
                    epsilon_origin,
                    eval_lines,
                    wall_time + time.time() - start_time,
                ],
                "phase": [phase, test_rows],
                "window": [torch.from_numpy(window_returns), window_episodes, window_loss],
            }
            torch.save(checkpoint, checkpoint_path + ".tmp")
            os.replace(checkpoint_path + ".tmp", checkpoint_path)
        if stopping:
            writer.close()
            print(f"stopped at episode {episode}; checkpoint written, continue with --resume --run-name {run_name}",
                  flush=True)  # fmt: skip
            sys.exit(130)
        time_split["eval_and_logging"] += time.perf_counter() - t1

    if args.save_model:
        save_model(os.path.join(run_dir, "model.pt"), q_network, args, method, env.malfunctioning, episode)
    summary = {"method": method, "env_id": "gridworld", "seed": args.seed, **test_rows}
    summary |= {"total_episodes": args.total_episodes, "malfunction_episode": args.malfunction_episode}
    summary |= {"wall_time_s": wall_time + time.time() - start_time, "global_step": global_step}
    summary |= {"time_split_s": time_split}  # this process only (a resumed run timed its last part)
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    if not args.keep_checkpoint and os.path.exists(checkpoint_path):
        os.remove(
            checkpoint_path
        )  # the run is complete (summary.json); its checkpoint only held the way there
    print("time split (this process): " + ", ".join(f"{k} {v:.1f} s" for k, v in time_split.items()))
    writer.close()
