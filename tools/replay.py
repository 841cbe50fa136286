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

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering for the Ant

import ant_env  # noqa: E402
import envs  # noqa: E402

SCRIPTS = ("idqn.py", "vdn_ca.py", "iqf_mqf_ca.py", "maddpg.py")
NETS = {"idqn": "q_network", "vdn_ca": "q_network", "iqf_mqf_ca": "qf", "maddpg": "actor"}  # the network played


def save_animation(frames: list[np.ndarray], path: str, fps: int = 4) -> None:
    """Write RGB frames (either env's renders) to ``path`` as a .gif (imageio/pillow) or .mp4 (imageio-ffmpeg)."""
    import imageio.v2 as imageio  # lazy: only needed when videos are captured

    if len(frames) == 0:
        raise ValueError("save_animation: no frames to write")
    if fps <= 0:
        raise ValueError(f"save_animation: fps must be positive, got {fps}")
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise ValueError(f"save_animation: unsupported file type {ext!r} for {path!r} (use .gif or .mp4)")
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    if ext == ".gif":
        imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    else:
        # H.264 wants sides divisible by 16; pad with edge pixels instead of letting ffmpeg rescale.
        h, w = frames[0].shape[:2]
        pad = ((0, -h % 16), (0, -w % 16), (0, 0))
        frames = [np.pad(f, pad, mode="edge") for f in frames]
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)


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
    if not isinstance(saved.get("args"), dict):
        raise ValueError(f"{path} holds no args (the run's options): not a model.pt or checkpoint of {script}")
    try:
        module.Args(**saved["args"])
    except TypeError as e:
        raise ValueError(f"{path}: its args are not {script}'s options ({e})") from None
    net = NETS[module.__name__]
    if not isinstance(saved.get("nets"), dict) or not isinstance(saved["nets"].get(net), dict):
        raise ValueError(f"{path} holds no {net} network (nets.{net}): not a model.pt or checkpoint of {script}")
    if not isinstance(saved.get("loop", {}), dict):
        raise ValueError(f"{path}: its loop state is a {type(saved['loop']).__name__}, not a dict")
    return module, saved


def load_weights(network: torch.nn.Module, state: dict, name: str) -> None:
    try:
        network.load_state_dict(state)
    except RuntimeError as e:  # missing or misshapen tensors
        raise ValueError(f"the saved {name} does not fit the run's network: {' '.join(str(e).split())[:300]}") from None


def policy(module, saved: dict, env, seed: int):
    """The saved greedy policy as a function observations -> actions."""
    args, nets = module.Args(**saved["args"]), saved["nets"]
    if module.__name__ in ("idqn", "vdn_ca"):
        q_network = module.BatchedQNetwork(env.n_agents, env.obs_dim, len(envs.ACTION_NAMES), args.hidden_size)
        load_weights(q_network, nets["q_network"], "q_network")
        return lambda obs: module.greedy_actions(q_network, obs, torch.device("cpu"))
    if module.__name__ == "iqf_mqf_ca":
        basis = module.Basis(args.basis, env.act_dim, args.rank)
        qf = module.StackedQFunctionals(env.n_agents, env.obs_dim, basis.n_features, args.hidden_size)
        load_weights(qf, nets["qf"], "qf")
        generator = torch.Generator().manual_seed(seed)  # the action samples of the greedy choice

        @torch.no_grad()
        def act(obs):
            samples = torch.empty(args.n_action_samples, env.act_dim).uniform_(-1, 1, generator=generator)
            return module.greedy_actions(qf(torch.as_tensor(obs).unsqueeze(1)), samples, basis).squeeze(1).numpy()

        return act
    actor_sizes = [env.obs_dim] + [args.hidden_size] * 3 + [env.act_dim]
    actor = module.StackedMLP(env.n_agents, actor_sizes, torch.tanh, torch.tanh)
    load_weights(actor, nets["actor"], "actor")
    return lambda obs: actor(torch.as_tensor(obs).unsqueeze(1)).squeeze(1).detach().numpy()


def main() -> None:
    torch.set_num_threads(1)  # one small forward at a time: a second thread only waits
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("path", help="model.pt, checkpoint.pt or malfunction.pt of a run")
    parser.add_argument("--out", help="write the first episode to this .gif or .mp4")
    parser.add_argument(
        "--episodes", type=int, default=1, help="greedy episodes to play (Ant; the grid-world is deterministic)"
    )
    parser.add_argument("--seed", type=int, default=0, help="the Ant episodes' seeds and the action samples")
    parser.add_argument("--healthy", action="store_true", help="play without the malfunction")
    opt = parser.parse_args()
    module, saved = load(opt.path)
    if opt.out and os.path.isdir(opt.out):
        raise ValueError(f"--out {opt.out} is a folder: name the .gif or .mp4 file to write")
    if opt.out and os.path.splitext(opt.out)[1].lower() not in (".gif", ".mp4"):
        raise ValueError(f"--out {opt.out}: use a .gif or .mp4 file")
    if opt.episodes < 1:
        raise ValueError("--episodes must be >= 1")
    try:
        play(opt, module, saved)
    except ValueError as e:
        raise ValueError(f"{opt.path}: {e}") from None


def play(opt: argparse.Namespace, module, saved: dict) -> None:
    """Play (and film) the saved policy; ValueError where the saved weights do not fit the run's networks."""
    args, loop = module.Args(**saved["args"]), saved.get("loop", {})
    # model.pt says whether the run had failed by its end; a checkpoint's loop state says it by its phase
    malfunction = not opt.healthy and saved.get("malfunction", loop.get("phase", "before") != "before")
    malfunction = malfunction and "joint_angles" not in saved  # malfunction.pt: the moment before the failure
    episode = saved.get("episode", loop.get("episode", 0))
    frames = [] if opt.out else None

    def failed(agents) -> list:
        """The agents failed by the saved episode (a checkpoint lists them; a model.pt's run had all failed)."""
        if not malfunction:
            return []
        if "failed" in loop:
            return list(loop["failed"])
        schedule = envs.malfunction_schedule(args, agents)
        return [agent for at, agent in schedule if agent and at <= episode]

    if module.__name__ in ("idqn", "vdn_ca"):
        env = envs.make_gridworld(
            layout=args.layout, max_steps=args.max_steps, push_reward=args.push_reward, render_mode="rgb_array"
        )
        env.set_malfunction(failed(env.possible_agents), args.malfunction_mode)
        returns, length, consumed = envs.greedy_episode(env, policy(module, saved, env, opt.seed), frames)
        per_agent = ", ".join(f"{a} {r:+.0f}" for a, r in zip(env.possible_agents, returns, strict=True))
        print(
            f"{saved.get('method', module.__name__)}, malfunction: {malfunction}; {length} steps: {per_agent}; "
            f"team {returns.sum():+.0f}"
        )
    else:
        env = ant_env.make_ant(
            scenario=args.scenario,
            agent_conf=args.agent_conf,
            agent_obsk=args.agent_obsk,
            max_episode_steps=args.max_episode_steps,
            render_mode="rgb_array",
        )
        if malfunction:  # the failed legs as the run left them: a locked one where it was held
            lock_angles = saved.get("lock_angles", loop.get("lock_angles"))
            env.set_malfunction(failed(env.agents), args.malfunction_mode, lock_angles, args.malfunction_strength)
        result = ant_env.evaluate_team(env, policy(module, saved, env, opt.seed), opt.episodes, opt.seed, 1)
        if opt.out:  # the first of those episodes again, filmed
            ant_env.evaluate_team(env, policy(module, saved, env, opt.seed), 1, opt.seed, 1, frames)
        print(
            f"{saved.get('method', module.__name__)}, malfunction: {bool(malfunction)}; {opt.episodes} episodes: "
            f"team return {result['team_return']:.2f}, distance from the origin {result['origin_distance']:.2f} m"
        )
    if opt.out:
        fps = 2 if module.__name__ in ("idqn", "vdn_ca") else 20  # the Ant: 0.05 s a step
        save_animation(frames, opt.out, fps=fps)
        print(f"wrote {opt.out}")


if __name__ == "__main__":
    import cli  # tools/cli.py, beside this file

    cli.run(main)
