"""IQF, MQF and CA-MQF: multi-agent Q-Functionals on the multi-agent Ant, with a leg malfunction.

Q-Functionals (Lobel et al., 2023) map an observation to the coefficients of a basis over the agent's own
action, Q(s, a) = coeffs(s) . basis(a), so the values of N sampled actions cost one matrix product.
IQF: every agent learns alone from the team reward. MQF: Q_tot = sum_j Q_j, one TD loss (VDN-style).
CA-MQF: Q_tot = sum_j c_j Q_j with c the relational graph's column sums, switched at the malfunction.

    python iqf_mqf_ca.py --algo ca-mqf                      # the paper's run: 60000 episodes
    python iqf_mqf_ca.py --algo iqf --total-episodes 4000 --malfunction-episode 2000 --test-episodes 500

Read Args, the networks and the method's functions, then the loop under __main__; experiment.py and
ant_experiment.py are the shell (run folder, checkpoints, logs, --branch-from), ant_detection.py tells who failed.
"""

import itertools
import math
import os
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn

import ant_detection
import ant_env
import ant_experiment
import envs
import experiment
from ant_buffers import JointReplayMemory
from relational import graph_now, graph_sequence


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
    """a malfunction.pt or a team file (tools/team.py) to start from, with its options: only the after may change"""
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
    at_failure: Literal["keep", "empty-memory", "empty-memory-and-optimizer"] = "keep"
    """what the team keeps when a leg fails: everything, an empty memory, or that and a fresh Adam (experiment.py)"""
    detection: Literal["oracle", "behaviour", "return"] = "oracle"
    """who tells the team who failed: oracle (the paper's assumption), or ant_detection.py's behaviour or return"""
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
    """where --tau applies: update (the authors' code) or env-step (the paper's text: 10x faster; docs/continuous.md)"""
    td_loss: Literal["squared", "huber"] = "huber"
    """huber with --huber-delta (the authors' code; with --tau-per update the stable pair) or squared (the paper's)"""
    huber_delta: float = 1.0
    """the Huber loss's delta: quadratic for |TD error| <= delta, linear beyond"""
    target_value: Literal["max", "top-mean"] = "top-mean"
    """V(s'): top-mean, the mean of the top --top-fraction of the sampled actions' target values (the authors'
    quantile; with max, Q ran away after the failure: docs/continuous.md), or max, their maximum (the paper's)"""
    top_fraction: float | None = None
    """with --target-value top-mean: the share of sampled actions averaged (None: 1% for mqf and ca-mqf, the
    authors' quantile; 10% for iqf, whose Q ran away with 1% [inferred]: docs/continuous.md)"""
    exploration_noise: float = 0.05
    """standard deviation of the Gaussian noise added to the greedy action"""


SCRIPT, CHECKPOINT_FORMAT = os.path.basename(__file__), 4  # a checkpoint of another script or format is refused
BRANCHABLE = {"algo", "relational_graph", "target_value", "top_fraction", "learning_rate"}  # + ant_experiment's
METHODS = {"iqf": "IQF", "mqf": "MQF", "ca-mqf": "CA-MQF"}


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    for t, p in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(p, tau)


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
        self.kind, self.rank, self.act_dim = kind, rank, act_dim
        p = torch.as_tensor(multi_indices(act_dim, rank))
        scale = 1.0 / (p**2).sum(1).clamp(min=1).float()
        if kind == "fourier":
            scale = torch.cat([scale, scale[1:]])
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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Observations (n_agents, B, obs_dim) -> coefficients (n_agents, B, n_features)."""
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if k < len(self.weights) - 1:
                x = torch.tanh(x)
        return x


def greedy_actions(coeffs: torch.Tensor, samples: torch.Tensor, basis: Basis) -> torch.Tensor:
    """The best of the sampled actions (N, act_dim) for every coefficient row (n_agents, B, K)."""
    return samples[(coeffs @ basis(samples).T).argmax(-1)]


@torch.no_grad()
def act(qf: StackedQFunctionals, basis: Basis, obs: np.ndarray, n_samples: int, generator=None) -> np.ndarray:
    """The greedy joint action: the best of N fresh uniform actions per agent (the samples shared by all)."""
    samples = torch.empty(n_samples, basis.act_dim, device=basis.scale.device).uniform_(-1, 1, generator=generator)
    coeffs = qf(torch.as_tensor(obs, device=basis.scale.device).unsqueeze(1))
    return greedy_actions(coeffs, samples, basis).squeeze(1).cpu().numpy()


def max_q(coeffs: torch.Tensor, samples: torch.Tensor, basis: Basis) -> torch.Tensor:
    """max over the sampled actions of Q, (n_agents, B)."""
    return (coeffs @ basis(samples).T).amax(-1)


def target_rate(tau: float, tau_per: str, train_frequency: int) -> float:
    """The soft-update rate per learning update: tau (--tau-per update, the authors' code) or tau compounded
    over the train_frequency env steps between updates (--tau-per env-step, the paper's text)."""
    return 1 - (1 - tau) ** train_frequency if tau_per == "env-step" else tau


def next_value(target_coeffs, samples, basis: Basis, kind: str, top_fraction: float):
    """V(s') per agent, (n_agents, B), from the N sampled actions' target values Q'(s', a_k).
    max: max_k Q'(s', a_k), biased upward by the noise in Q' (and MQF sums four such maxima);
    top-mean: the mean of the largest ceil(top_fraction N) values Q'(s', a_k), a softer maximum."""
    if kind == "max":
        return max_q(target_coeffs, samples, basis)
    values = target_coeffs @ basis(samples).T  # (n_agents, B, N)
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


def mixing_weights(algo: str, graph, device) -> torch.Tensor | None:
    """Q_tot's weights: None for IQF's independent losses, the graph's column sums for CA-MQF, all 1 for MQF."""
    weights = graph.coefficients if algo == "ca-mqf" else np.ones(len(graph.agents))
    return None if algo == "iqf" else torch.as_tensor(weights, dtype=torch.float32, device=device)


def td_loss(q, target, kind: str = "squared", delta: float = 1.0) -> torch.Tensor:
    """Squared or Huber TD error, mean over the batch, summed over IQF's agents (q, target: (n_agents, B))
    or of the one Q_tot (B,). Huber: (q-y)^2/2 for |q-y| <= delta, else delta (|q-y| - delta/2)."""
    huber = kind == "huber"
    err = nn.functional.huber_loss(q, target, reduction="none", delta=delta) if huber else (target - q) ** 2
    return err.mean(-1).sum() if q.dim() == 2 else err.mean()


if __name__ == "__main__":
    args, given = experiment.parse_args(Args)
    with experiment.one_line_errors():
        env_id = f"{args.scenario}-{args.agent_conf}"
        default_name = f"{env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run = ant_experiment.Run(__file__, CHECKPOINT_FORMAT, args, given, default_name, BRANCHABLE)
        if run.branched and (run.saved["args"]["algo"] == "iqf") != (run.args.algo == "iqf"):
            raise ValueError("a branch may switch between mqf and ca-mqf only (IQF trains differently before)")
        args = run.args
        env, eval_env = ant_env.make_env(args), ant_env.make_env(args)
        if args.top_fraction is None:  # IQF's every agent bootstraps on its own max: it needs the softer one
            args.top_fraction = 0.1 if args.algo == "iqf" else 0.01
        top = [(0 < args.top_fraction <= 1, "--top-fraction must lie in (0, 1]")]
        experiment.check(ant_experiment.ant_rules(args, env.agents, ("rank", "n_action_samples")) + top)
        schedule = envs.malfunction_schedule(args, env.agents)
        planned = [agent for _, agent in schedule]
        graph_sequence(args.relational_graph, env.agents, planned)  # a bad graph is refused before anything is written
        monitor = ant_detection.monitor(args, schedule, env.agents)
        run.start({"method": METHODS[args.algo], "env_id": env_id, "agents": list(env.agents)})

    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    rng = np.random.default_rng(args.seed)  # warm-up actions, exploration noise, minibatch indices
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    n_agents, act_dim = env.n_agents, env.act_dim

    # ALGO LOGIC: the basis, the networks, the optimizer and the soft-update rate
    basis = Basis(args.basis, act_dim, args.rank).to(device)
    qf = StackedQFunctionals(n_agents, env.obs_dim, basis.n_features, args.hidden_size).to(device)
    target = StackedQFunctionals(n_agents, env.obs_dim, basis.n_features, args.hidden_size).to(device)
    target.load_state_dict(qf.state_dict())
    optimizer = torch.optim.Adam(qf.parameters(), lr=args.learning_rate, fused=True)
    tau_per_update = target_rate(args.tau, args.tau_per, args.train_frequency)
    memory = JointReplayMemory(args.buffer_size, n_agents, env.obs_dim, act_dim)
    nets, optimizers = {"qf": qf, "target": target}, {"qf": optimizer}
    state = dict(nets=nets, optimizers=optimizers, memory=memory, monitor=monitor)  # what a checkpoint holds
    loop = run.restore(rng, **state)
    if run.branched:  # the branch point's episode end goes on: the team is told (oracle) or refits (detector)
        change = monitor.episode_end(loop.episode, None, loop.global_step, memory)
        loop.named = change[0] if change else loop.named
        experiment.at_failure(args.at_failure, loop, memory, optimizers)  # the leg fails now: what the team keeps
    if loop.failed:  # the legs fail as they did before the checkpoint (a branch's: now)
        ant_env.fail_legs(loop, args, env, eval_env, loop.lock_angles)
    mixing = mixing_weights(args.algo, graph_now(args.relational_graph, env.agents, loop.named, planned), device)
    obs, _ = env.reset(seed=envs.episode_seed(args.seed, 0, loop.episode))
    ep_return = 0.0
    while loop.episode < args.total_episodes:
        if loop.global_step >= args.learning_starts:
            noise = rng.normal(0.0, args.exploration_noise, (n_agents, act_dim))
            actions = np.clip(act(qf, basis, obs, args.n_action_samples) + noise, -1.0, 1.0)
        else:
            actions = rng.uniform(-1, 1, (n_agents, act_dim))
        next_obs, reward, terminated, truncated, _ = env.step(actions)
        memory.add(obs, actions, reward, next_obs, terminated)  # a truncated episode still bootstraps
        monitor.step(obs, actions, next_obs)
        obs = next_obs
        ep_return += reward
        loop.global_step += 1

        # ALGO LOGIC: learn (one shared minibatch of transitions for all agents)
        refilled = loop.global_step - loop.memory_emptied_at > args.learning_starts  # the warm-up, or its refill
        if refilled and loop.global_step % args.train_frequency == 0:
            b = memory.batch(rng.integers(0, memory.size, args.batch_size), device)
            with torch.no_grad():  # one fresh action sample per update, shared by the whole batch
                samples = torch.empty(args.n_action_samples, act_dim, device=device).uniform_(-1, 1)
                next_v = next_value(target(b["next_obs"]), samples, basis, args.target_value, args.top_fraction)
            q_taken = (qf(b["obs"]) * basis(b["actions"])).sum(-1)
            q, y = td_terms(q_taken, next_v, b["rewards"], b["terminated"], args.gamma, mixing)
            loss = td_loss(q, y, args.td_loss, args.huber_delta)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            loop.n_updates += 1
            soft_update(target, qf, tau_per_update)
            if loop.n_updates % 100 == 0:  # a runaway Q shows in q_taken_mean and grad_norm long before the returns
                grad_norm = nn.utils.get_total_norm([p.grad for p in qf.parameters()]).item()
                scalars = dict(td_loss=loss.item(), td_loss_mse=td_loss(q.detach(), y).item(), grad_norm=grad_norm)
                scalars |= dict(q_taken_mean=q.mean().item(), target_mean=y.mean().item())
                scalars["reward_mean"] = b["rewards"].mean().item()
                run.scalars({f"losses/{tag}": value for tag, value in scalars.items()}, loop.global_step)
        if not (terminated or truncated):
            continue

        # The episode's end: greedy rows (own RNG streams: training is not perturbed), the failure, the monitor, logs
        loop.episode += 1
        loop.window.append(ep_return)
        run.scalars({"charts/episodic_return": ep_return}, loop.global_step)
        kinds = []
        if loop.episode % args.eval_every == 0:
            kinds.append(("eval", args.eval_episodes, 1))
        if loop.episode in (*[e for e, _ in schedule], args.total_episodes):
            kinds.append(("test", args.test_episodes, 2))
        for kind, n_episodes, stream in kinds:
            generator = torch.Generator(device).manual_seed(envs.episode_seed(args.seed, stream, loop.episode))
            policy = lambda o, g=generator: act(qf, basis, o, args.n_action_samples, g)  # noqa: E731
            run.log_greedy(loop, [ant_env.greedy_row(kind, loop, eval_env, policy, n_episodes, args.seed, stream)])
        if loop.episode % args.eval_every == 0 or loop.episode == args.malfunction_episode:
            loop.window = []
        if loop.episode == args.malfunction_episode and args.malfunction_checkpoint:  # where branches part ways
            run.save_branch_point(loop, rng, env, **state)
        for at, agent in schedule:  # the world: a leg breaks (a locked one where it is now)
            if loop.episode == at:
                loop.phase = "after"
                loop.failed = loop.failed + [agent]
                ant_env.fail_legs(loop, args, env, eval_env)
                experiment.at_failure(args.at_failure, loop, memory, optimizers)
        change = monitor.episode_end(loop.episode, ep_return, loop.global_step, memory)
        if change:  # the team is told (the oracle), or finds out (a detector's alarm)
            loop.named, alarm = change
            graph = graph_now(args.relational_graph, env.agents, loop.named, planned)
            mixing = mixing_weights(args.algo, graph, device)  # ALGO LOGIC: the relational graph switches
            if alarm:
                run.log_alarm(loop, alarm)
        run.progress(loop, f"return {np.mean(loop.window or [ep_return]):.2f}")
        run.checkpoint(loop, rng, **state)
        obs, _ = env.reset(seed=envs.episode_seed(args.seed, 0, loop.episode))
        ep_return = 0.0

    run.finish(loop, METHODS[args.algo], env_id, {"nets": {"qf": qf.state_dict()}, "lock_angles": loop.lock_angles})
    env.close()
    eval_env.close()
