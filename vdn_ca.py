"""VDN and Collaborative Adaptation VDN (CA-VDN) on the malfunction grid-world (the paper's Algorithm 1).

CA-VDN is VDN trained on the relational team reward r_team = sum_j c_j r_j, where c holds the relational
graph's column sums (relational.py); --weight-q-values also weights Q_tot = sum_j c_j Q_j (Algorithm 1 read
literally). The graph switches from its "before" to its "after" form when the agent malfunctions.

    python vdn_ca.py --relational-graph green_priority   # the paper's CA-VDN (the default)
    python vdn_ca.py --relational-graph vdn              # plain VDN
    python vdn_ca.py --save-model --run-name ca && python tools/replay.py runs/ca/model.pt --out ca.gif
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
import tyro
from torch.utils.tensorboard import SummaryWriter

import detection
import envs
from relational import graph_sequence, team_reward, team_value  # ALGO LOGIC


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    cuda: bool = False
    """if toggled, cuda will be enabled (the networks are tiny: the CPU is faster)"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases (needs wandb installed)"""
    wandb_project_name: str = "collaborative-adaptation"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    save_model: bool = False
    """if toggled, save the greedy policy to runs/{run_name}/model.pt (tools/replay.py plays it)"""
    run_name: str | None = None
    """the run's folder under runs/ (default: {env_id}__{exp_name}__{seed}__{unix time})"""
    resume: bool = False
    """continue runs/{run_name} from its checkpoint.pt with its saved options (needs --run-name)"""
    checkpoint_every: int = 1000
    """write runs/{run_name}/checkpoint.pt every this many episodes (0: only when stopped)"""
    keep_checkpoint: bool = False
    """if toggled, keep checkpoint.pt when the run completes (it holds the whole replay memory)"""
    log_every: int = 1000
    """a progress line every this many episodes"""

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
    malfunction_mode: Literal["immobile", "random", "reversed"] = "immobile"
    """immobile: it acts idle (the paper's; it can be pushed); random: a random action; reversed: moves swapped"""
    later_malfunctions: tuple[str, ...] = ()
    """more failures after the first, AGENT@EPISODE each (e.g. blue@12000): that agent fails too, same mode"""
    detection: Literal["oracle", "behaviour", "return"] = "oracle"
    """who tells the team: oracle (the schedule, the paper's assumption) or detection.py from what the team
    observes: behaviour (moves that do not do what they should) or return (a drop of the team return)"""
    detection_threshold: float = 10.0
    """the behaviour detector's CUSUM threshold [from healthy random play: docs/detection.md]"""
    return_threshold: float = 20.0
    """the return detector's CUSUM threshold [chosen on CA-VDN seeds 101-105: docs/detection.md]"""
    total_episodes: int = 20000
    """total training episodes [inferred]"""
    eval_every: int = 50
    """one greedy test episode every this many training episodes"""

    # Algorithm specific arguments
    learning_rate: float = 1e-4
    """Adam's learning rate [inferred; 1e-3 lets VDN/CA-VDN lose their converged policy, docs/results.md]"""
    td_loss: Literal["squared", "huber"] = "squared"
    """the TD loss: squared (the paper's text) or huber with --huber-delta"""
    huber_delta: float = 1.0
    """the Huber loss's delta: quadratic for |TD error| <= delta, linear beyond"""
    buffer_size: int = 50000
    """the replay memory's capacity in time steps"""
    gamma: float = 0.99
    """the discount factor gamma [inferred]"""
    hidden_size: int = 128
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
    relational_graph: str = "green_priority"
    """relational graph pair: vdn/none (plain VDN), green_priority (the paper's), 'BEFORE|AFTER' edges or a .json"""
    weight_q_values: bool = False
    """also weight the team value Q_tot = sum_j c_j Q_j with the graph (Algorithm 1 read literally)"""


# EXPERIMENT SHELL: command line, run folder, checkpoints; the same in all four scripts (a reader may skip it).
SCRIPT, CHECKPOINT_FORMAT = os.path.basename(__file__), 4  # a checkpoint of another script or format is refused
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


def make_env(args: Args) -> envs.GridWorld:
    return envs.make_gridworld(layout=args.layout, max_steps=args.max_steps, push_reward=args.push_reward)


def check_args(args: Args, agents: list[str]) -> None:
    """Raise ValueError naming the first bad option."""
    positive = ("total_episodes", "malfunction_episode", "eval_every", "log_every", "buffer_size", "hidden_size")
    positive += ("target_network_frequency", "batch_size", "train_iterations", "exploration_episodes")
    rules = [
        (getattr(args, k) > 0, f"--{k.replace('_', '-')} must be positive")
        for k in (*positive, "learning_rate", "huber_delta")
    ]
    rules += [
        (0 <= getattr(args, k) <= 1, f"--{k.replace('_', '-')} must be in [0, 1]")
        for k in ("gamma", "start_e", "end_e")
    ]
    rules += [(args.malfunction_episode < args.total_episodes, "--malfunction-episode must be below --total-episodes")]
    rules += [(args.malfunction_agent in (*agents, "none"), f"--malfunction-agent must be one of {agents} or none")]
    rules += [(min(args.detection_threshold, args.return_threshold) > 0, "--detection-threshold and --return-threshold must be > 0")]  # fmt: skip
    rules += [(args.checkpoint_every >= 0, "--checkpoint-every must be >= 0"), (args.run_name or not args.resume,
              "--resume needs --run-name"), (not args.track or importlib.util.find_spec("wandb"), "--track needs wandb (pip install wandb)")]  # fmt: skip
    for ok, message in rules:
        if not ok:
            raise ValueError(message)


def linear_schedule(start_e: float, end_e: float, duration: int, t: int) -> float:
    return start_e + (end_e - start_e) * min(max(t, 0) / duration, 1.0)


class BatchedQNetwork(nn.Module):
    """One MLP per agent (obs -> hidden -> hidden -> one Q value per action, ReLU), all agents in one
    forward pass: each layer's weights are stacked to (n_agents, in, out) and applied as a batched matmul."""

    def __init__(self, n_agents: int, obs_dim: int, n_actions: int, hidden_size: int):
        super().__init__()
        sizes = list(zip([obs_dim, hidden_size, hidden_size], [hidden_size, hidden_size, n_actions], strict=True))
        # nn.Linear's default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), for every agent.
        self.weights = nn.ParameterList(
            nn.Parameter(torch.empty(n_agents, i, o).uniform_(-1 / math.sqrt(i), 1 / math.sqrt(i))) for i, o in sizes
        )
        self.biases = nn.ParameterList(
            nn.Parameter(torch.empty(n_agents, 1, o).uniform_(-1 / math.sqrt(i), 1 / math.sqrt(i))) for i, o in sizes
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(n_agents, batch, obs_dim) -> (n_agents, batch, n_actions)."""
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            x = torch.relu(x) if k < len(self.weights) - 1 else x
        return x


class ReplayMemory:
    """Preallocated ring buffer of per-agent transitions, stored agent-major so that a sample is already
    shaped (n_agents, ...) for the batched networks; "dones" holds one shared flag per transition."""

    def __init__(self, capacity: int, n_agents: int, obs_dim: int):
        self.capacity, self.pos, self.size = capacity, 0, 0
        shapes = {"obs": (n_agents, capacity, obs_dim), "actions": (n_agents, capacity), "dones": (1, capacity)}
        shapes |= {"rewards": (n_agents, capacity), "next_obs": (n_agents, capacity, obs_dim)}
        self.data = {k: np.zeros(s, np.int64 if k == "actions" else np.float32) for k, s in shapes.items()}

    def add(self, **transition) -> None:
        for k, v in transition.items():
            self.data[k][:, self.pos] = v
        self.pos, self.size = (self.pos + 1) % self.capacity, min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, shape: tuple[int, ...], device: torch.device) -> dict:
        """Uniform indices of the given shape; every array comes back shaped (n_agents or 1, *shape, ...)."""
        idx = rng.integers(0, self.size, size=shape)
        return {k: torch.from_numpy(v[:, idx]).to(device) for k, v in self.data.items()}

    def state_dict(self) -> dict:
        return {k: torch.from_numpy(v[:, : self.size].copy()) for k, v in self.data.items()} | {"pos": self.pos}

    def load_state_dict(self, state: dict) -> None:
        self.pos, self.size = state["pos"], state["dones"].shape[1]
        for k, v in self.data.items():
            v[:, : self.size] = state[k].numpy()


def greedy_actions(q_network: BatchedQNetwork, obs: np.ndarray, device: torch.device) -> np.ndarray:
    """Each agent's argmax action for its own (n_agents, obs_dim) observation row."""
    with torch.inference_mode():
        return q_network(torch.from_numpy(obs).to(device)[:, None]).argmax(2)[:, 0].cpu().numpy()


# ALGO LOGIC: VDN on the relational team sums (agents on the last axis)
def team_q(q, graph, weight_q_values: bool):
    """Q_tot = sum_j c_j Q_j with --weight-q-values (Algorithm 1 read literally), else VDN's sum_j Q_j."""
    return team_value(q, graph) if weight_q_values else q.sum(-1)


def td_target(rewards, next_q_max, dones, gamma: float, graph, weight_q_values: bool):
    """r_team + gamma (1 - done) Q'_tot(s'), with r_team = sum_j c_j r_j and Q'_tot made of each agent's
    max_a Q'_j(s', a). rewards, next_q_max: (..., n_agents); dones: (...)."""
    return team_reward(rewards, graph) + gamma * (1.0 - dones) * team_q(next_q_max, graph, weight_q_values)


def td_loss(q_taken, targets, graph, weight_q_values: bool, kind: str = "squared", delta: float = 1.0):
    """Mean squared (or Huber) TD error of the team value; q_taken: (batch, n_agents) holds Q_j(s, a_j)."""
    q_tot = team_q(q_taken, graph, weight_q_values)
    if kind == "huber":
        return nn.functional.huber_loss(q_tot, targets, delta=delta)
    return ((q_tot - targets) ** 2).mean()


if __name__ == "__main__":
    args, given = parse_args()
    torch.set_num_threads(1)  # tiny batches: one thread is fastest, and parallel runs don't fight
    torch.set_flush_denormal(True)  # Adam's decaying averages of zero gradients turn denormal: slow on CPUs
    run_name = args.run_name or f"gridworld__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    checkpoint_path, eval_path = os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "eval.jsonl")
    checkpoint = None
    try:
        if args.resume and args.run_name:
            checkpoint, args = load_checkpoint(checkpoint_path, args, given, RESUMABLE)
        elif any(os.path.exists(os.path.join(run_dir, f)) for f in ("checkpoint.pt", "summary.json")):
            raise ValueError(f"{run_dir} already holds a run (continue it with --resume, or use another --run-name)")
        env, eval_env = make_env(args), make_env(args)
        agents = env.possible_agents
        check_args(args, agents)
        schedule = envs.malfunction_schedule(args.malfunction_agent, args.malfunction_episode,
                                             args.later_malfunctions, agents, args.total_episodes)  # fmt: skip
        malfunctioning = schedule[0][1]
        # ALGO LOGIC: the relational graphs: healthy, then after each failure the team knows of
        method = "VDN" if args.relational_graph in ("vdn", "none") else "CA-VDN"
        graphs = graph_sequence(args.relational_graph, agents, [a for _, a in schedule if a])
        phases = ["before", "after"] + [f"after_{agent}" for _, agent in schedule[1:]]  # config.json's names
        algo_config = {f"{p}_graph": g.describe() for p, g in zip(phases, graphs, strict=True)}
        algo_config |= {f"{p}_coefficients": g.coefficients.tolist() for p, g in zip(phases, graphs, strict=True)}
        detector = None if args.detection == "oracle" else detection.Detector(args.detection, agents, env.n_rows,
                                                                           env.n_cols, args.detection_threshold, args.return_threshold)  # fmt: skip
        lock = take_lock(run_dir)
    except ValueError as e:
        fail(e)
    print(f"run folder: {run_dir}", flush=True)
    for sig in (signal.SIGTERM, signal.SIGINT):  # stop cleanly: checkpoint at the episode's end, then exit
        signal.signal(sig, lambda signum, frame: STOP.append(signum))

    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    n_agents, obs_dim, n_actions = env.n_agents, env.obs_dim, env.action_space(agents[0]).n
    q_network = BatchedQNetwork(n_agents, obs_dim, n_actions, args.hidden_size).to(device)
    target_network = BatchedQNetwork(n_agents, obs_dim, n_actions, args.hidden_size).to(device)
    target_network.load_state_dict(q_network.state_dict())
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=True)
    memory = ReplayMemory(args.buffer_size, n_agents, obs_dim)
    nets, optimizers = {"q_network": q_network, "target_network": target_network}, {"q_network": optimizer}

    # TRY NOT TO MODIFY: the loop state; a checkpoint holds all of it, so that a resumed run continues exactly.
    episode, global_step, n_updates, eval_lines, wall_time_s, malfunction, tests = 0, 0, 0, 0, 0.0, False, {}
    window, epsilon_origin = [[0.0] * n_agents, 0, 0.0], 0  # training returns, episodes and loss since the last row
    failed, named = [], []  # who has failed (the world) and whom the team has reacted to (told, or by its alarms)
    if checkpoint is None:
        config = asdict(args) | {"method": method, "env_id": "gridworld", "agents": agents, "script": SCRIPT}
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump(config | {"provenance": provenance()} | algo_config, f, indent=2)
        open(eval_path, "w").close()
    else:
        loop = restore_state(checkpoint, nets, optimizers, memory, rng)
        episode, global_step, n_updates, eval_lines, wall_time_s, malfunction, tests, window, epsilon_origin = (
            loop[k] for k in ("episode", "global_step", "n_updates", "eval_lines", "wall_time_s", "malfunction",
                              "tests", "window", "epsilon_origin"))  # fmt: skip
        failed, named = loop["failed"], loop["named"]
        graphs = graphs if detector is None else graph_sequence(args.relational_graph, agents, named)
        if detector is not None:
            detector.load_state_dict(loop["detector"])
        with open(eval_path) as f:
            kept = f.readlines()[:eval_lines]  # rows written after the checkpoint are redone
        with open(eval_path + ".tmp", "w") as f:
            f.writelines(kept)
        os.replace(eval_path + ".tmp", eval_path)
    window_returns, window_episodes, window_loss = np.array(window[0]), window[1], window[2]
    phase = ("before", "after")[malfunction]
    env.set_malfunction(failed, args.malfunction_mode)
    eval_env.set_malfunction(failed, args.malfunction_mode)
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True, config=vars(args),
                   name=run_name, id=run_name, resume="allow", save_code=True)  # fmt: skip
    writer = SummaryWriter(run_dir, purge_step=global_step if checkpoint else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))  # fmt: skip
    start_time, start_step, start_episode, last_team_return = time.time(), global_step, episode, float("nan")
    while episode < args.total_episodes:
        epsilon = linear_schedule(args.start_e, args.end_e, args.exploration_episodes, episode - epsilon_origin)
        obs = env.reset_array(seed=envs.episode_seed(args.seed, 0, episode))  # random-mode draws resume exactly
        episode_returns = np.zeros(n_agents)
        while True:
            explore = rng.random(n_agents) < epsilon
            actions = rng.integers(n_actions, size=n_agents)
            if not explore.all():
                actions = np.where(explore, actions, greedy_actions(q_network, obs, device))
            next_obs, rewards, terminated, truncated, info = env.step_array(actions)
            # All resources consumed is terminal; the time limit is not, unless --no-bootstrap-truncated.
            done = terminated or (truncated and not args.bootstrap_truncated)
            memory.add(obs=obs, actions=actions, rewards=rewards, next_obs=next_obs, dones=done)
            if detector is not None:
                detector.step(obs, actions, next_obs)
            obs, episode_returns, global_step = next_obs, episode_returns + rewards, global_step + 1
            if terminated or truncated:
                break
        episode += 1
        window_returns, window_episodes = window_returns + episode_returns, window_episodes + 1

        if memory.size >= args.batch_size:
            batch = memory.sample(rng, (args.train_iterations, args.batch_size), device)
            with torch.no_grad():
                # The target network is fixed during these iterations, so one forward pass gives all targets.
                next_q = target_network(batch["next_obs"].flatten(1, 2)).view(*batch["rewards"].shape, n_actions)
                next_q_max, rewards = next_q.max(-1).values.movedim(0, -1), batch["rewards"].movedim(0, -1)
                # ALGO LOGIC: the current graph weights the rewards (and, with --weight-q-values, the Q values)
                graph = graphs[len(named)]
                targets = td_target(rewards, next_q_max, batch["dones"][0], args.gamma, graph, args.weight_q_values)
            for k in range(args.train_iterations):
                q_taken = q_network(batch["obs"][:, k]).gather(2, batch["actions"][:, k, :, None])[..., 0].T
                loss = td_loss(q_taken, targets[k], graph, args.weight_q_values, args.td_loss, args.huber_delta)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            window_loss, n_updates = window_loss + loss.item(), n_updates + args.train_iterations
        if episode % args.target_network_frequency == 0:
            target_network.load_state_dict(q_network.state_dict())

        # TRY NOT TO MODIFY: greedy rows ("eval" every eval_every episodes, "test" before the malfunction and at the
        # end), the malfunction, logging and checkpoints.
        kinds = ["eval"] * (episode % args.eval_every == 0)
        kinds += ["test"] * (episode in (*[e for e, _ in schedule], args.total_episodes))
        if kinds:
            returns, length, consumed = envs.greedy_episode(eval_env, lambda o: greedy_actions(q_network, o, device),
                                                             seed=envs.episode_seed(args.seed, 1, episode))  # fmt: skip
            train, returns = (
                dict(zip(agents, (window_returns / window_episodes).tolist(), strict=True)),
                returns.tolist(),
            )
            row = dict(episode=episode, global_step=global_step, phase=phase, team_return=float(np.sum(returns)),
                       returns=dict(zip(agents, returns, strict=True)), train_team_return=sum(train.values()),
                       train_returns=train, team_return_std=0.0, n_episodes=1, episode_length=length,
                       consumed=dict(zip(agents, consumed.tolist(), strict=True)), epsilon=epsilon)  # fmt: skip
            with open(eval_path, "a") as f:
                f.writelines(json.dumps({"kind": kind} | row) + "\n" for kind in kinds)
            eval_lines += len(kinds)
            if "test" in kinds:
                tests[phase] = {"kind": "test"} | row
            scalars = {"charts/episodic_return": row["train_team_return"], "charts/epsilon": epsilon}
            scalars |= {f"charts/episodic_return_{a}": r for a, r in train.items()}
            scalars |= {"charts/SPS": int((global_step - start_step) / (time.time() - start_time))}
            scalars |= {"losses/td_loss": window_loss / window_episodes, "eval/team_return": row["team_return"]}
            scalars |= {f"eval/return_{a}": r for a, r in row["returns"].items()}
            for tag, value in scalars.items():
                writer.add_scalar(tag, value, global_step)
            window_returns, window_episodes, window_loss = np.zeros(n_agents), 0, 0.0
            last_team_return = row["team_return"]

        for at, agent in schedule:  # the world: an agent breaks down
            if episode == at:
                malfunction, phase = True, "after"
                failed += [agent] if agent else []  # --malfunction-agent none: nobody
                env.set_malfunction(failed, args.malfunction_mode)
                eval_env.set_malfunction(failed, args.malfunction_mode)
        alarm = None if detector is None else detector.episode_end(float(episode_returns.sum()), episode, global_step)
        told = detector is None and len(named) < len(schedule) and episode == schedule[len(named)][0]
        if alarm or told:  # the team is told, or finds out
            named.append(alarm["agent"] if alarm else schedule[len(named)][1])
            epsilon_origin = episode if args.reset_epsilon else epsilon_origin
            if alarm:
                graphs = graph_sequence(args.relational_graph, agents, named)
                with open(eval_path, "a") as f:
                    f.write(json.dumps({"kind": "alarm", "phase": phase} | alarm) + "\n")
                eval_lines += 1
                writer.add_scalar("detection/alarm_episode", episode, global_step)
                detector.rearm()  # and go on watching the others
            print(f"episode {episode}: {named[-1]} malfunctions; graph {graphs[len(named)].describe()}")  # fmt: skip
        if episode % args.log_every == 0 or episode == args.total_episodes:
            elapsed = time.time() - start_time
            rate = (episode - start_episode) / elapsed
            print(f"{method} seed {args.seed}: episode {episode}/{args.total_episodes} | {rate:.0f} episodes/s | "
                  f"{(global_step - start_step) / elapsed:.0f} steps/s | epsilon {epsilon:.2f} | greedy team return "
                  f"{last_team_return:+.0f} | ETA {(args.total_episodes - episode) / rate:.0f} s", flush=True)  # fmt: skip
        stopping = bool(STOP) and episode < args.total_episodes
        if stopping or (args.checkpoint_every and episode % args.checkpoint_every == 0 and episode < args.total_episodes):  # fmt: skip
            window = [window_returns.tolist(), window_episodes, window_loss]
            loop = dict(episode=episode, global_step=global_step, n_updates=n_updates, eval_lines=eval_lines, tests=tests,
                        wall_time_s=wall_time_s + time.time() - start_time, malfunction=malfunction, window=window,
                        epsilon_origin=epsilon_origin, failed=failed, named=named)  # fmt: skip
            loop |= {"detector": detector.state_dict()} if detector is not None else {}
            save_checkpoint(checkpoint_path, training_state(args, nets, optimizers, memory, rng, **loop))
        if stopping:
            print(f"stopped at episode {episode}; checkpoint written, continue with --resume --run-name {run_name}")
            sys.exit(130)

    if args.save_model:  # the greedy policy and what tools/replay.py needs to play it
        model = {"args": asdict(args), "nets": {"q_network": q_network.state_dict()}, "method": method}
        save_checkpoint(os.path.join(run_dir, "model.pt"), model | {"episode": episode, "malfunction": malfunction})
    summary = dict(method=method, env_id="gridworld", seed=args.seed, **tests, total_episodes=args.total_episodes,
                   malfunction_episode=args.malfunction_episode, wall_time_s=wall_time_s + time.time() - start_time,
                   global_step=global_step, n_updates=n_updates)  # fmt: skip
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    if not args.keep_checkpoint and os.path.exists(checkpoint_path):
        os.remove(checkpoint_path)  # the run is complete (summary.json); its checkpoint only held the way there
    writer.close()
