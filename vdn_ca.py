"""VDN and Collaborative Adaptation VDN (CA-VDN) on the malfunction grid-world (the paper's Algorithm 1).

CA-VDN is VDN trained on the relational team reward r_team = sum_j c_j r_j, where c holds the relational
graph's column sums (relational.py); --weight-q-values also weights Q_tot = sum_j c_j Q_j (Algorithm 1 read
literally). The graph switches from its "before" to its "after" form when the agent malfunctions.

    python vdn_ca.py --relational-graph green_priority   # the paper's CA-VDN (the default)
    python vdn_ca.py --relational-graph vdn              # plain VDN
    python vdn_ca.py --save-model --run-name ca && python tools/replay.py runs/ca/model.pt --out ca.gif

Read Args, the networks and the method's functions, then the loop under __main__; experiment.py is the
shell (run folder, checkpoints, logs), detection.py tells the team who failed.
"""

import math
import os
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn

import detection
import envs
import experiment
from buffers import ReplayMemory
from relational import graph_now, graph_sequence, team_reward, team_value  # ALGO LOGIC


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
    at_failure: Literal["keep", "empty-memory", "empty-memory-and-optimizer"] = "keep"
    """what the team keeps when an agent fails: everything, or an empty replay memory (learning waits until it
    again holds --batch-size transitions, as at the start), or that and a fresh Adam (experiment.at_failure)"""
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


SCRIPT, CHECKPOINT_FORMAT = os.path.basename(__file__), 5  # a checkpoint of another script or format is refused


def make_env(args: Args) -> envs.GridWorld:
    return envs.make_gridworld(layout=args.layout, max_steps=args.max_steps, push_reward=args.push_reward)


def check_args(args: Args, agents: list[str]) -> None:
    """Raise ValueError naming the first bad option."""
    counts = ("target_network_frequency", "train_iterations", "exploration_episodes")
    rules = experiment.common_rules(args, [*agents, "none"], counts)
    rules += [(0 <= getattr(args, k) <= 1, f"--{k.replace('_', '-')} must be in [0, 1]") for k in ("start_e", "end_e")]
    experiment.check(rules)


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
    """Mean squared (or Huber) TD error of the team value; q_taken: (..., batch, n_agents) holds Q_j(s, a_j),
    one loss per leading index (a scalar here, one per seed in gridworld_seeds.py)."""
    q_tot = team_q(q_taken, graph, weight_q_values)
    if kind == "huber":
        return nn.functional.huber_loss(q_tot, targets, reduction="none", delta=delta).mean(-1)
    return ((q_tot - targets) ** 2).mean(-1)


if __name__ == "__main__":
    args, given = experiment.parse_args(Args)
    torch.set_num_threads(1)  # tiny batches: one thread is fastest, and parallel runs don't fight
    torch.set_flush_denormal(True)  # Adam's decaying averages of zero gradients turn denormal: slow on CPUs
    with experiment.one_line_errors():
        default_name = f"gridworld__{args.exp_name}__{args.seed}__{int(time.time())}"
        run = experiment.Run(__file__, CHECKPOINT_FORMAT, args, given, default_name)
        args = run.args
        env, eval_env = make_env(args), make_env(args)
        agents = env.possible_agents
        check_args(args, agents)
        schedule = envs.malfunction_schedule(args, agents)
        planned = [a for _, a in schedule if a]
        # ALGO LOGIC: the relational graphs: healthy, then after each failure the team knows of
        method = "VDN" if args.relational_graph in ("vdn", "none") else "CA-VDN"
        graphs = graph_sequence(args.relational_graph, agents, planned)
        phases = ["before", "after"] + [f"after_{agent}" for _, agent in schedule[1:]]  # config.json's names
        config = {"method": method, "env_id": "gridworld", "agents": agents}
        config |= {f"{p}_graph": g.describe() for p, g in zip(phases, graphs, strict=True)}
        config |= {f"{p}_coefficients": g.coefficients.tolist() for p, g in zip(phases, graphs, strict=True)}
        monitor = detection.monitor(args, schedule, agents, (env.n_rows, env.n_cols))
        run.start(config)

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
    state = dict(nets=nets, optimizers=optimizers, memory=memory, monitor=monitor)  # what a checkpoint holds
    loop = run.restore(rng, **state)
    graph = graph_now(args.relational_graph, agents, loop.named, planned)  # ALGO LOGIC
    env.set_malfunction(loop.failed, args.malfunction_mode)
    eval_env.set_malfunction(loop.failed, args.malfunction_mode)
    last_row = {}
    while loop.episode < args.total_episodes:
        since = loop.episode - loop.epsilon_origin  # the episodes since epsilon's decay (re)started
        epsilon = linear_schedule(args.start_e, args.end_e, args.exploration_episodes, since)
        obs = env.reset_array(seed=envs.episode_seed(args.seed, 0, loop.episode))  # random-mode draws resume exactly
        episode_returns = np.zeros(n_agents)
        while True:
            explore = rng.random(n_agents) < epsilon
            actions = rng.integers(n_actions, size=n_agents)
            if not explore.all():
                actions = np.where(explore, actions, greedy_actions(q_network, obs, device))
            next_obs, rewards, terminated, truncated, _ = env.step_array(actions)
            # All resources consumed is terminal; the time limit is not, unless --no-bootstrap-truncated.
            done = terminated or (truncated and not args.bootstrap_truncated)
            memory.add(obs=obs, actions=actions, rewards=rewards, next_obs=next_obs, dones=done)
            monitor.step(obs, actions, next_obs)
            obs = next_obs
            episode_returns = episode_returns + rewards
            loop.global_step += 1
            if terminated or truncated:
                break
        loop.episode += 1
        loop.window.append(episode_returns.tolist())

        if memory.size >= args.batch_size:
            batch = memory.sample(rng, (args.train_iterations, args.batch_size), device)
            with torch.no_grad():
                # The target network is fixed during these iterations, so one forward pass gives all targets.
                next_q = target_network(batch["next_obs"].flatten(1, 2)).view(*batch["rewards"].shape, n_actions)
                next_q_max, rewards = next_q.max(-1).values.movedim(0, -1), batch["rewards"].movedim(0, -1)
                # ALGO LOGIC: the current graph weights the rewards (and, with --weight-q-values, the Q values)
                targets = td_target(rewards, next_q_max, batch["dones"][0], args.gamma, graph, args.weight_q_values)
            for k in range(args.train_iterations):
                q_taken = q_network(batch["obs"][:, k]).gather(2, batch["actions"][:, k, :, None])[..., 0].T
                loss = td_loss(q_taken, targets[k], graph, args.weight_q_values, args.td_loss, args.huber_delta)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            loop.window_loss += loss.item()
            loop.n_updates += args.train_iterations
        if loop.episode % args.target_network_frequency == 0:
            target_network.load_state_dict(q_network.state_dict())

        # Greedy rows: "eval" every --eval-every episodes, "test" at each malfunction and at the end.
        kinds = []
        if loop.episode % args.eval_every == 0:
            kinds.append("eval")
        if loop.episode in (*[e for e, _ in schedule], args.total_episodes):
            kinds.append("test")
        if kinds:
            policy = lambda o: greedy_actions(q_network, o, device)  # noqa: E731
            seed = envs.episode_seed(args.seed, 1, loop.episode)  # a random-mode malfunction's draws
            returns, length, consumed = envs.greedy_episode(eval_env, policy, seed=seed)
            row = envs.grid_row(loop, agents, returns, length, consumed, epsilon)
            run.log_greedy(loop, [{"kind": kind} | row for kind in kinds])
            scalars = {"charts/episodic_return": row["train_team_return"], "charts/epsilon": epsilon}
            scalars |= {f"charts/episodic_return_{a}": r for a, r in row["train_returns"].items()}
            scalars |= {"losses/td_loss": loop.window_loss / len(loop.window)}
            run.scalars(scalars | {f"eval/return_{a}": r for a, r in row["returns"].items()}, loop.global_step)
            loop.window = []
            loop.window_loss = 0.0
            last_row = row

        for at, agent in schedule:  # the world: an agent breaks down
            if loop.episode == at:
                loop.phase = "after"
                loop.failed = loop.failed + ([agent] if agent else [])  # none: nobody
                env.set_malfunction(loop.failed, args.malfunction_mode)
                eval_env.set_malfunction(loop.failed, args.malfunction_mode)
                experiment.at_failure(args.at_failure, loop, memory, optimizers)
        change = monitor.episode_end(loop.episode, float(episode_returns.sum()), loop.global_step)
        if change:  # the team is told (the oracle), or finds out (a detector's alarm)
            loop.named, alarm = change
            loop.epsilon_origin = loop.episode if args.reset_epsilon else loop.epsilon_origin
            graph = graph_now(args.relational_graph, agents, loop.named, planned)  # ALGO LOGIC: the graph switches
            if alarm:
                run.log_alarm(loop, alarm)
            print(f"episode {loop.episode}: {loop.named[-1]} malfunctions; graph {graph.describe()}")
        run.progress(loop, f"epsilon {epsilon:.2f} | greedy team return {last_row.get('team_return', math.nan):+.0f}")
        run.checkpoint(loop, rng, **state)

    run.finish(loop, method, "gridworld", {"nets": {"q_network": q_network.state_dict()}})
