"""MADDPG (Lowe et al., 2017) on the multi-agent Ant with a leg malfunction: the paper's baseline.

Every agent (leg) has a deterministic actor mu_i(o_i) (3x256 tanh, tanh output in [-1, 1]) and a
centralized critic Q_i(o_1..o_n, a_1..a_n) (3x256 ReLU) that sees all agents' observations (or the
global state) and actions. All critics regress on the one shared team reward:
    y = r + gamma (1 - terminated) Q_i'(o', mu_1'(o_1')..mu_n'(o_n'))
and actor i ascends Q_i(o, a_1..mu_i(o_i)..a_n), the other agents' actions taken from the replay batch.
MADDPG has no relational graph: what the team is told of the malfunction (the oracle, or --detection's alarm,
logged) changes nothing it learns; the agents must adapt from the reward alone.

    python maddpg.py                                         # the paper's run: 60000 episodes
    python maddpg.py --total-episodes 4000 --malfunction-episode 2000 --test-episodes 500

Read Args, the networks and the method's functions, then the loop under __main__; experiment.py and
ant_experiment.py are the shell (run folder, checkpoints, logs, --branch-from), ant_detection.py tells who failed.
"""

import math
import os
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import ant_detection
import ant_env
import ant_experiment
import envs
import experiment
from ant_buffers import JointReplayMemory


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
    at_failure: Literal["keep", "empty-memory", "empty-memory-and-optimizer"] = "keep"
    """what the team keeps when a leg fails: everything, or an empty replay memory (learning waits until it again
    holds --learning-starts transitions), or that and a fresh Adam (experiment.at_failure)"""
    detection: Literal["oracle", "behaviour", "return"] = "oracle"
    """who names the failed leg (logged; MADDPG learns the same): oracle, or ant_detection.py's behaviour or return"""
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
    exploration_noise: float = 0.1
    """standard deviation of the Gaussian noise added to the actors' actions [inferred]"""


SCRIPT, CHECKPOINT_FORMAT = os.path.basename(__file__), 4  # a checkpoint of another script or format is refused
BRANCHABLE = set()  # besides ant_experiment.BRANCHABLE
METHOD = "MADDPG"


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    for t, p in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(p, tau)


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


@torch.no_grad()
def act(actor: StackedMLP, obs: np.ndarray) -> np.ndarray:
    """The actors' deterministic joint action."""
    return actor(torch.as_tensor(obs, device=actor.weights[0].device).unsqueeze(1)).squeeze(1).cpu().numpy()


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
    args, given = experiment.parse_args(Args)
    with experiment.one_line_errors():
        env_id = f"{args.scenario}-{args.agent_conf}"
        default_name = f"{env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run = ant_experiment.Run(__file__, CHECKPOINT_FORMAT, args, given, default_name, BRANCHABLE)
        args = run.args
        experiment.check([(not run.team, "a team file (tools/team.py) keeps no critic: branch from a malfunction.pt")])
        env, eval_env = ant_env.make_env(args), ant_env.make_env(args)
        positive = experiment.positive(args, ["actor_learning_rate"])
        experiment.check(ant_experiment.ant_rules(args, env.agents) + positive)
        schedule = envs.malfunction_schedule(args, env.agents)
        monitor = ant_detection.monitor(args, schedule, env.agents)
        run.start({"method": METHOD, "env_id": env_id, "agents": list(env.agents)})

    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    rng = np.random.default_rng(args.seed)  # warm-up actions, exploration noise, minibatch indices
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    n_agents, act_dim = env.n_agents, env.act_dim

    # ALGO LOGIC: actors, centralized critics, their targets and optimizers, the soft-update rate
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
    tau_per_update = target_rate(args.tau, args.tau_per, args.train_frequency)
    memory = JointReplayMemory(args.buffer_size, n_agents, env.obs_dim, act_dim, critic_obs_dim * use_state)
    nets = {"actor": actor, "critic": critic, "actor_target": actor_target, "critic_target": critic_target}
    optimizers = {"actor": actor_optimizer, "critic": critic_optimizer}
    state = dict(nets=nets, optimizers=optimizers, memory=memory, monitor=monitor)  # what a checkpoint holds
    loop = run.restore(rng, **state)
    if run.branched:  # the branch point's episode end goes on: the team is told (oracle) or refits (detector)
        change = monitor.episode_end(loop.episode, None, loop.global_step, memory)
        loop.named = change[0] if change else loop.named
        experiment.at_failure(args.at_failure, loop, memory, optimizers)  # the leg fails now: what the team keeps
    if loop.failed:  # the legs fail as they did before the checkpoint (a branch's: now)
        ant_env.fail_legs(loop, args, env, eval_env, loop.lock_angles)
    obs, _ = env.reset(seed=envs.episode_seed(args.seed, 0, loop.episode))
    ep_return = 0.0
    while loop.episode < args.total_episodes:
        if loop.global_step >= args.learning_starts:
            noise = rng.normal(0.0, args.exploration_noise, (n_agents, act_dim))
            actions = np.clip(act(actor, obs) + noise, -1.0, 1.0)
        else:
            actions = rng.uniform(-1, 1, (n_agents, act_dim))
        state_now = env.state() if use_state else None  # ALGO LOGIC: the critics may see the global state
        next_obs, reward, terminated, truncated, _ = env.step(actions)
        memory.add(obs, actions, reward, next_obs, terminated, state_now, env.state() if use_state else None)
        monitor.step(obs, actions, next_obs)
        obs = next_obs
        ep_return += reward
        loop.global_step += 1

        # ALGO LOGIC: learn (one shared minibatch of transitions for all agents)
        refilled = loop.global_step - loop.memory_emptied_at > args.learning_starts  # the warm-up, or its refill
        if refilled and loop.global_step % args.train_frequency == 0:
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
            loop.n_updates += 1
            soft_update(actor_target, actor, tau_per_update)
            soft_update(critic_target, critic, tau_per_update)
            if loop.n_updates % 100 == 0:
                scalars = {"td_loss": loss.item() / n_agents, "actor_loss": policy_loss.item() / n_agents}
                scalars |= {"td_loss_mse": critic_loss(q_taken.detach(), target).item() / n_agents}
                scalars |= {"q_taken_mean": q_taken.mean().item(), "target_mean": target.mean().item()}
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
            policy = lambda o: act(actor, o)  # noqa: E731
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
            if alarm:
                run.log_alarm(loop, alarm)
        run.progress(loop, f"return {np.mean(loop.window or [ep_return]):.2f}")
        run.checkpoint(loop, rng, **state)
        obs, _ = env.reset(seed=envs.episode_seed(args.seed, 0, loop.episode))
        ep_return = 0.0

    model = {"nets": {"actor": actor.state_dict(), "critic": critic.state_dict()}, "lock_angles": loop.lock_angles}
    run.finish(loop, METHOD, env_id, model)
    env.close()
    eval_env.close()
