"""Play a saved policy of any of the four scripts and optionally film it (CleanRL's enjoy.py, for this project).

    python tools/replay.py runs/ca/model.pt --out ca.gif          # grid-world: a GIF of one greedy episode
    python tools/replay.py runs/mqf/model.pt --out mqf.mp4        # Ant: an MP4, the failed leg drawn grey
    python tools/replay.py runs/mqf/malfunction.pt --episodes 20  # the healthy team, just before the failure

It reads model.pt (written by --save-model), checkpoint.pt or malfunction.pt. Loading uses
torch.load(weights_only=True), so a file never runs code; the script named inside it must be one of the four
and its format the one that script writes. The episode is played with the malfunction the run had at that
point (none in malfunction.pt), unless --healthy.
"""

import argparse
import importlib
import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering for the Ant

import envs  # noqa: E402

SCRIPTS = ("idqn.py", "vdn_ca.py", "iqf_mqf_ca.py", "maddpg.py")


def load(path: str):
    """(the script's module, the saved dict) of a model.pt, checkpoint.pt or malfunction.pt."""
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"cannot read {path} as a weights-only model or checkpoint ({type(e).__name__})") from None
    script = saved.get("script") if isinstance(saved, dict) else None
    if script not in SCRIPTS:
        raise ValueError(f"{path} was not written by one of {', '.join(SCRIPTS)} (script: {script})")
    module = importlib.import_module(script[: -len(".py")])
    if saved.get("format") != module.CHECKPOINT_FORMAT:
        raise ValueError(f"{path} has format {saved.get('format')}; {script} writes {module.CHECKPOINT_FORMAT}")
    return module, saved


def policy(module, saved: dict, env, seed: int):
    """The saved greedy policy as a function observations -> actions."""
    args, nets = module.Args(**saved["args"]), saved["nets"]
    if module.__name__ in ("idqn", "vdn_ca"):
        q_network = module.BatchedQNetwork(env.n_agents, env.obs_dim, len(envs.ACTION_NAMES), args.hidden_size)
        q_network.load_state_dict(nets["q_network"])
        return lambda obs: module.greedy_actions(q_network, obs, torch.device("cpu"))
    if module.__name__ == "iqf_mqf_ca":
        basis = module.Basis(args.basis, env.act_dim, args.rank)
        qf = module.StackedQFunctionals(env.n_agents, env.obs_dim, basis.n_features, args.hidden_size)
        qf.load_state_dict(nets["qf"])
        generator = torch.Generator().manual_seed(seed)  # the action samples of the greedy choice

        @torch.no_grad()
        def act(obs):
            samples = torch.empty(args.n_action_samples, env.act_dim).uniform_(-1, 1, generator=generator)
            return module.greedy_actions(qf(torch.as_tensor(obs).unsqueeze(1)), samples, basis).squeeze(1).numpy()

        return act
    actor_sizes = [env.obs_dim] + [args.hidden_size] * 3 + [env.act_dim]
    actor = module.StackedMLP(env.n_agents, actor_sizes, torch.tanh, torch.tanh)
    actor.load_state_dict(nets["actor"])
    return lambda obs: actor(torch.as_tensor(obs).unsqueeze(1)).squeeze(1).detach().numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("path", help="model.pt, checkpoint.pt or malfunction.pt of a run")
    parser.add_argument("--out", help="write the first episode to this .gif or .mp4")
    parser.add_argument(
        "--episodes", type=int, default=1, help="greedy episodes to play (Ant; the grid-world is deterministic)"
    )
    parser.add_argument("--seed", type=int, default=0, help="the Ant episodes' seeds and the action samples")
    parser.add_argument("--healthy", action="store_true", help="play without the malfunction")
    cli = parser.parse_args()
    try:
        module, saved = load(cli.path)
        if cli.out and os.path.splitext(cli.out)[1].lower() not in (".gif", ".mp4"):
            raise ValueError(f"--out {cli.out}: use a .gif or .mp4 file")
        if cli.episodes < 1:
            raise ValueError("--episodes must be >= 1")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    args = module.Args(**saved["args"])
    malfunction = not cli.healthy and saved.get("malfunction", saved.get("loop", {}).get("malfunction", False))
    malfunction = malfunction and "joint_angles" not in saved  # malfunction.pt: the moment before the failure
    frames = [] if cli.out else None
    if module.__name__ in ("idqn", "vdn_ca"):
        env = envs.make_gridworld(layout=args.layout, max_steps=args.max_steps, push_reward=args.push_reward,
                                  render_mode="rgb_array")  # fmt: skip
        episode = saved.get("episode", saved.get("loop", {}).get("episode", 0))
        schedule = envs.malfunction_schedule(args.malfunction_agent, args.malfunction_episode, args.later_malfunctions,
                                             env.possible_agents, args.total_episodes)  # fmt: skip
        failed = [agent for at, agent in schedule if agent and at <= episode] if malfunction else []
        env.set_malfunction(failed, args.malfunction_mode)
        returns, length, consumed = envs.greedy_episode(env, policy(module, saved, env, cli.seed), frames)
        per_agent = ", ".join(f"{a} {r:+.0f}" for a, r in zip(env.possible_agents, returns, strict=True))
        print(f"{saved.get('method', module.__name__)}, malfunction: {malfunction}; {length} steps: {per_agent}; "
              f"team {returns.sum():+.0f}")  # fmt: skip
    else:
        env = envs.make_ant(scenario=args.scenario, agent_conf=args.agent_conf, agent_obsk=args.agent_obsk,
                            max_episode_steps=args.max_episode_steps, render_mode="rgb_array")  # fmt: skip
        if malfunction:
            env.set_malfunction(args.malfunction_agent, args.malfunction_mode, lock_angles=saved.get("lock_angles"))
        result = envs.evaluate_team(env, policy(module, saved, env, cli.seed), cli.episodes, cli.seed, 1)
        if cli.out:  # the first of those episodes again, filmed
            envs.evaluate_team(env, policy(module, saved, env, cli.seed), 1, cli.seed, 1, frames)
        print(f"{saved.get('method', module.__name__)}, malfunction: {bool(malfunction)}; {cli.episodes} episodes: "
              f"team return {result['team_return']:.2f}, distance from the origin {result['origin_distance']:.2f} m")  # fmt: skip
    if cli.out:
        envs.save_animation(
            frames, cli.out, fps=2 if module.__name__ in ("idqn", "vdn_ca") else 20
        )  # Ant: 0.05 s a step
        print(f"wrote {cli.out}")


if __name__ == "__main__":
    main()
