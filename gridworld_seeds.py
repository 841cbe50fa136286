"""Every seed of IDQN, VDN or CA-VDN in one process: the grid-world protocol's seeds side by side.

    python gridworld_seeds.py vdn_ca --seeds 1 2 3 4 5 6 7 8 9 10 --relational-graph green_priority --run-name ca
    python gridworld_seeds.py idqn --seeds 1 2 3 --total-episodes 2000 --malfunction-episode 1000

Seed k writes runs/{run_name}__{k}/, the folder `python vdn_ca.py --seed k --run-name {run_name}__{k}` writes,
with the same eval.jsonl byte for byte (tests/test_seeds.py). Each seed keeps its own environments, replay
memory, random generator, monitor, Adam state and run folder; only the arithmetic is shared:

- the seeds' networks sit side by side in the batched matmuls that already hold a seed's agents, and bmm
  computes each batch entry on its own;
- the loss is the sum of the seeds' losses, so each seed's weights get the gradient of their own loss;
- one fused Adam steps every seed's weights, elementwise, each tensor with its own step count.

The seeds advance episode by episode together: all play their next episode (a seed whose episode has ended
waits for the others), then all learn from their own memories in one batched update. This file only stacks
the method; idqn.py and vdn_ca.py are where to read it.
"""

import dataclasses
import os
import sys
import time
from dataclasses import dataclass
from typing import Annotated

import numpy as np
import torch
import tyro

import detection
import envs
import experiment
import idqn
import vdn_ca
from buffers import ReplayMemory
from relational import graph_now, graph_sequence


@dataclass
class IdqnSeeds(idqn.Args):
    """idqn.py's IDQN, every seed in one process (idqn.py's options, --seeds for --seed)"""

    seed: tyro.conf.Suppress[int] = 1
    resume: bool = False
    """continue each seed from its checkpoint.pt; a complete seed is left as it is, one never started starts"""
    seeds: tuple[int, ...] = tuple(range(1, 11))
    """the seeds to run side by side: seed k writes runs/{run_name}__{k}/, as --seed k with that run name would"""


@dataclass
class VdnCaSeeds(vdn_ca.Args):
    """vdn_ca.py's VDN and CA-VDN, every seed in one process (vdn_ca.py's options, --seeds for --seed)"""

    seed: tyro.conf.Suppress[int] = 1
    resume: bool = False
    """continue each seed from its checkpoint.pt; a complete seed is left as it is, one never started starts"""
    seeds: tuple[int, ...] = tuple(range(1, 11))
    """the seeds to run side by side: seed k writes runs/{run_name}__{k}/, as --seed k with that run name would"""


Command = Annotated[IdqnSeeds, tyro.conf.subcommand("idqn")] | Annotated[VdnCaSeeds, tyro.conf.subcommand("vdn_ca")]
PER_SEED = {"seed", "run_name", "resume"}  # the options that differ between the seeds of one process


@dataclass
class Seed:
    """One seed's own objects: what the one-seed script's loop holds, once per seed."""

    run: experiment.Run
    env: envs.GridWorld
    eval_env: envs.GridWorld
    monitor: object
    rng: np.random.Generator = None
    q_network: torch.nn.Module = None
    target_network: torch.nn.Module = None
    optimizer: torch.optim.Adam = None  # checkpoints only: the shared Adam steps (and holds) its state
    memory: ReplayMemory = None
    loop: experiment.Loop = None
    graph: object = None  # CA-VDN: the relational graph the team uses now
    epsilon: float = 0.0
    obs: np.ndarray = None
    episode_returns: np.ndarray = None
    running: bool = False  # its episode has not ended yet
    explore: np.ndarray = None  # this step's exploration draws
    actions: np.ndarray = None
    last_row: dict = dataclasses.field(default_factory=dict)

    def state(self) -> dict:  # what a checkpoint holds, as in the one-seed script
        nets = {"q_network": self.q_network, "target_network": self.target_network}
        return dict(nets=nets, optimizers={"q_network": self.optimizer}, memory=self.memory, monitor=self.monitor)


def stack(networks):
    """Every seed's BatchedQNetwork weights side by side, layer by layer: [(n_seeds * n_agents, in, out)] and
    [(n_seeds * n_agents, 1, out)]."""
    weights = [torch.cat(layer) for layer in zip(*(n.weights for n in networks), strict=True)]
    return weights, [torch.cat(layer) for layer in zip(*(n.biases for n in networks), strict=True)]


def forward(weights, biases, x: torch.Tensor) -> torch.Tensor:
    """BatchedQNetwork.forward on stacked weights: (n_seeds * n_agents, batch, obs_dim) -> (..., n_actions)."""
    for k, (w, b) in enumerate(zip(weights, biases, strict=True)):
        x = torch.baddbmm(b, x, w)
        x = torch.relu(x) if k < len(weights) - 1 else x
    return x


def method_config(module, args, agents, schedule):
    """The method's name and config.json's entries (the relational graphs too), as the one-seed script has them."""
    if module is idqn:
        return "IDQN", {"method": "IDQN", "env_id": "gridworld", "agents": agents}
    method = "VDN" if args.relational_graph in ("vdn", "none") else "CA-VDN"
    phases = ["before", "after"] + [f"after_{agent}" for _, agent in schedule[1:]]
    graphs = graph_sequence(args.relational_graph, agents, [a for _, a in schedule if a])
    config = {"method": method, "env_id": "gridworld", "agents": agents}
    config |= {f"{p}_graph": g.describe() for p, g in zip(phases, graphs, strict=True)}
    return method, config | {f"{p}_coefficients": g.coefficients.tolist() for p, g in zip(phases, graphs, strict=True)}


def open_seed(module, args, given, seed: int, stamp: int) -> Seed | None:
    """Seed's run folder and environments (None: --resume and the seed is complete); nothing is written yet."""
    name = f"{args.run_name}__{seed}" if args.run_name else f"gridworld__{args.exp_name}__{seed}__{stamp}"
    folder = os.path.join("runs", name)
    if args.resume and os.path.exists(os.path.join(folder, "summary.json")):
        print(f"{folder} is complete: left as it is")
        return None
    options = {f.name: getattr(args, f.name) for f in dataclasses.fields(module.Args)}
    resume = args.resume and os.path.exists(os.path.join(folder, "checkpoint.pt"))
    seed_args = module.Args(**options | {"seed": seed, "run_name": name, "resume": resume})
    run = experiment.Run(module.__file__, module.CHECKPOINT_FORMAT, seed_args, given | PER_SEED, name)
    env, eval_env = module.make_env(run.args), module.make_env(run.args)
    module.check_args(run.args, env.possible_agents)
    schedule = envs.malfunction_schedule(run.args, env.possible_agents)
    monitor = detection.monitor(run.args, schedule, env.possible_agents, (env.n_rows, env.n_cols))
    return Seed(run, env, eval_env, monitor)


if __name__ == "__main__":
    cli, given = experiment.parse_args(Command)
    module = idqn if isinstance(cli, IdqnSeeds) else vdn_ca
    torch.set_num_threads(1)  # as in the one-seed scripts: the arithmetic is what the seeds share
    torch.set_flush_denormal(True)
    with experiment.one_line_errors():
        experiment.check([(len(set(cli.seeds)) == len(cli.seeds) > 0, "--seeds must name distinct seeds")])
        experiment.check([(all(0 <= k < 2**32 for k in cli.seeds), "--seeds must lie in [0, 2**32 - 1]")])
        experiment.check(
            [(not cli.track, "--track: W&B holds one run per process; track seeds with the one-seed script")]
        )
        opened = [open_seed(module, cli, given - {"seeds"}, seed, int(time.time())) for seed in cli.seeds]
        seeds = [s for s in opened if s is not None]
        if not seeds:
            print("every seed is complete")
            sys.exit(0)
        args = seeds[0].run.args
        shared = {k: v for k, v in vars(args).items() if k not in PER_SEED}
        for s in seeds:  # a resumed seed brings its saved options: the arithmetic the seeds share must agree
            other = sorted(k for k, v in shared.items() if vars(s.run.args)[k] != v)
            experiment.check([(not other, f"{s.run.dir} was run with other options: {', '.join(other)}")])
        env, agents = seeds[0].env, seeds[0].env.possible_agents
        schedule = envs.malfunction_schedule(args, agents)
        planned = [a for _, a in schedule if a]
        method, config = method_config(module, args, agents, schedule)
        for s in seeds:
            s.run.start(config | {"seeds_in_process": list(cli.seeds)})

    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    n_agents, obs_dim, n_actions = env.n_agents, env.obs_dim, env.action_space(agents[0]).n
    for s in seeds:  # each seed's objects, made in the one-seed script's order from its own seed
        k = s.run.args.seed
        np.random.seed(k)
        torch.manual_seed(k)
        s.rng = np.random.default_rng(k)
        s.q_network = module.BatchedQNetwork(n_agents, obs_dim, n_actions, args.hidden_size).to(device)
        s.target_network = module.BatchedQNetwork(n_agents, obs_dim, n_actions, args.hidden_size).to(device)
        s.target_network.load_state_dict(s.q_network.state_dict())
        s.optimizer = torch.optim.Adam(s.q_network.parameters(), lr=args.learning_rate, fused=True)
        s.memory = ReplayMemory(args.buffer_size, n_agents, obs_dim)
        s.loop = s.run.restore(s.rng, **s.state())
        s.graph = graph_now(args.relational_graph, agents, s.loop.named, planned) if module is vdn_ca else None
        s.env.set_malfunction(s.loop.failed, args.malfunction_mode)
        s.eval_env.set_malfunction(s.loop.failed, args.malfunction_mode)
    # One fused Adam over every seed's weights; it starts from (and shares) each seed's restored state.
    optimizer = torch.optim.Adam(
        [p for s in seeds for p in s.q_network.parameters()], lr=args.learning_rate, fused=True
    )
    for s in seeds:
        optimizer.state.update(s.optimizer.state)

    while active := [s for s in seeds if s.loop.episode < args.total_episodes]:
        for s in active:
            s.epsilon = module.linear_schedule(
                args.start_e, args.end_e, args.exploration_episodes, s.loop.episode - s.loop.epsilon_origin
            )
            s.obs = s.env.reset_array(seed=envs.episode_seed(s.run.args.seed, 0, s.loop.episode))
            s.episode_returns = np.zeros(n_agents)
            s.running = True
        with torch.no_grad():
            acting = stack([s.q_network for s in active])  # the weights are fixed during the episode
        while any(s.running for s in active):
            for s in active:  # each seed's own draws, in the one-seed script's order
                if s.running:
                    s.explore = s.rng.random(n_agents) < s.epsilon
                    s.actions = s.rng.integers(n_actions, size=n_agents)
            greedy = [None] * len(active)
            if any(s.running and not s.explore.all() for s in active):
                with torch.inference_mode():
                    obs = torch.from_numpy(np.stack([s.obs for s in active])).to(device).view(-1, 1, obs_dim)
                    greedy = forward(*acting, obs).argmax(2).view(len(active), n_agents).cpu().numpy()
            for s, greedy_actions in zip(active, greedy, strict=True):
                if not s.running:
                    continue
                actions = s.actions if s.explore.all() else np.where(s.explore, s.actions, greedy_actions)
                next_obs, rewards, terminated, truncated, _ = s.env.step_array(actions)
                done = terminated or (truncated and not args.bootstrap_truncated)
                s.memory.add(obs=s.obs, actions=actions, rewards=rewards, next_obs=next_obs, dones=done)
                s.monitor.step(s.obs, actions, next_obs)
                s.obs = next_obs
                s.episode_returns = s.episode_returns + rewards
                s.loop.global_step += 1
                s.running = not (terminated or truncated)
        for s in active:
            s.loop.episode += 1
            s.loop.window.append(s.episode_returns.tolist())

        learners = [s for s in active if s.memory.size >= args.batch_size]
        if learners:  # ALGO LOGIC: one update of every learning seed at once
            n, shape = len(learners), (args.train_iterations, args.batch_size)
            batches = [s.memory.sample(s.rng, shape, device) for s in learners]
            batch = {key: torch.cat([b[key] for b in batches]) for key in batches[0]}
            with torch.no_grad():
                next_q = forward(*stack([s.target_network for s in learners]), batch["next_obs"].flatten(1, 2))
                next_q_max = next_q.view(n, n_agents, *shape, n_actions).max(-1).values
                targets = []
                for s, b, q_max in zip(learners, batches, next_q_max, strict=True):  # each seed's own graph
                    graph = () if module is idqn else (s.graph, args.weight_q_values)
                    rewards, q_max = b["rewards"].movedim(0, -1), q_max.movedim(0, -1)
                    targets.append(module.td_target(rewards, q_max, b["dones"][0], args.gamma, *graph))
                targets = torch.stack(targets)
            for k in range(args.train_iterations):
                q = forward(*stack([s.q_network for s in learners]), batch["obs"][:, k])
                q_taken = q.gather(2, batch["actions"][:, k, :, None])[..., 0].view(n, n_agents, -1).transpose(1, 2)
                if module is idqn:
                    losses = idqn.td_loss(q_taken, targets[:, k], args.td_loss, args.huber_delta)
                elif not args.weight_q_values:  # the graph enters through the targets only: one call for all
                    losses = vdn_ca.td_loss(q_taken, targets[:, k], None, False, args.td_loss, args.huber_delta)
                else:  # Q_tot = sum_j c_j Q_j with each seed's own graph
                    losses = torch.stack(
                        [
                            vdn_ca.td_loss(q_taken[i], targets[i, k], s.graph, True, args.td_loss, args.huber_delta)
                            for i, s in enumerate(learners)
                        ]
                    )
                optimizer.zero_grad()
                losses.sum().backward()  # each seed's weights get the gradient of their own loss
                optimizer.step()
            for s, loss in zip(learners, losses.tolist(), strict=True):
                s.loop.window_loss += loss
                s.loop.n_updates += args.train_iterations

        stop = bool(experiment.STOP)  # SIGTERM or Ctrl-C, read once a round: every seed saves, or none
        for s in active:  # the one-seed script's episode end, seed by seed
            loop, seed = s.loop, s.run.args.seed
            if loop.episode % args.target_network_frequency == 0:
                s.target_network.load_state_dict(s.q_network.state_dict())
            kinds = []
            if loop.episode % args.eval_every == 0:
                kinds.append("eval")
            if loop.episode in (*[e for e, _ in schedule], args.total_episodes):
                kinds.append("test")
            if kinds:
                returns, length, consumed = envs.greedy_episode(
                    s.eval_env,
                    lambda o, net=s.q_network: module.greedy_actions(net, o, device),
                    seed=envs.episode_seed(seed, 1, loop.episode),
                )
                row = envs.grid_row(loop, agents, returns, length, consumed, s.epsilon)
                s.run.log_greedy(loop, [{"kind": kind} | row for kind in kinds])
                scalars = {"charts/episodic_return": row["train_team_return"], "charts/epsilon": s.epsilon}
                scalars |= {f"charts/episodic_return_{a}": r for a, r in row["train_returns"].items()}
                scalars |= {"losses/td_loss": loop.window_loss / len(loop.window)}
                s.run.scalars(scalars | {f"eval/return_{a}": r for a, r in row["returns"].items()}, loop.global_step)
                loop.window = []
                loop.window_loss = 0.0
                s.last_row = row

            for at, agent in schedule:  # the world: an agent breaks down
                if loop.episode == at:
                    loop.phase = "after"
                    loop.failed = loop.failed + ([agent] if agent else [])
                    s.env.set_malfunction(loop.failed, args.malfunction_mode)
                    s.eval_env.set_malfunction(loop.failed, args.malfunction_mode)
                    experiment.at_failure(args.at_failure, loop, s.memory, {"q_network": s.optimizer})
                    if args.at_failure == "empty-memory-and-optimizer":  # the seeds' one Adam forgets this seed
                        for p in s.q_network.parameters():
                            optimizer.state.pop(p, None)
            change = s.monitor.episode_end(loop.episode, float(s.episode_returns.sum()), loop.global_step)
            if change:  # the team is told (the oracle), or finds out (a detector's alarm)
                loop.named, alarm = change
                loop.epsilon_origin = loop.episode if args.reset_epsilon else loop.epsilon_origin
                if module is vdn_ca:  # ALGO LOGIC: the graph switches
                    s.graph = graph_now(args.relational_graph, agents, loop.named, planned)
                if alarm:
                    s.run.log_alarm(loop, alarm)
                print(f"{s.run.name}: episode {loop.episode}: {loop.named[-1]} malfunctions")
            greedy_return = s.last_row.get("team_return", float("nan"))
            s.run.progress(loop, f"epsilon {s.epsilon:.2f} | greedy team return {greedy_return:+.0f}")
            s.optimizer.state.update({p: optimizer.state[p] for p in s.q_network.parameters() if p in optimizer.state})
            s.run.checkpoint(loop, s.rng, stop=stop, **s.state())
            if loop.episode == args.total_episodes:
                s.run.finish(loop, method, "gridworld", {"nets": {"q_network": s.q_network.state_dict()}})
        if stop and any(s.loop.episode < args.total_episodes for s in seeds):
            sys.exit(130)  # every seed has written its checkpoint
