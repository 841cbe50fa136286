"""How well ant_detection.py's detector finds a failed leg of a trained team, offline (no learning).

    python studies/detection_probe.py policy runs/mqf_1/malfunction.pt --out results/detection_ant/policy_1.json
    python studies/detection_probe.py replay runs/ca-mqf_2/checkpoint.pt --failure-step 613884

policy: the checkpoint's greedy policy (an iqf_mqf_ca.py malfunction.pt, model.pt or checkpoint.pt) acts with
its training exploration noise; the detector is fitted as the scripts fit it, on the checkpoint's replay (the
FIT_WINDOW transitions ending FIT_MARGIN steps before its end); then --healthy-episodes healthy episodes count
false alarms, and for each leg mode --failure-episodes episodes with --agent's leg failed give the steps to
the first alarm and the agent it names (the statistics restart for each mode). A crossing (of either score)
becomes an alarm only once the --confirm-steps steps after it confirm it (ant_detection.py), so an alarm's
step and the step its score crossed are both given; --confirm-steps 0 probes the detector as it was before confirmation.
replay: the scripts' refit protocol (a refit every REFIT_EVERY episodes, taken as REFIT_EVERY x
max_episode_steps steps) replayed over a checkpoint's replay memory that spans the failure at --failure-step
(the global step of the run's "before" test row): false alarms before it, the first alarm after it; without
--failure-step (a malfunction.pt: its replay is all healthy) the false alarms only, and the global steps at
which they fire. Both also run the window test (ant_detection.refit's, before each refit): policy on the first
--window-steps steps of healthy play and of a noisy leg (std 0.5 and 0.4), then (with --window-repeats > 1,
after every mode's first window) on the next windows of each against the same model, as a flagged leg's next
refit meets it; replay before each refit as the scripts do, the model standing while a leg is flagged
(--tile-windows: on every window too).
Files load with torch.load(weights_only=True); a file of another script or format is a one-line error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tools")]  # the repository's modules, and tools/cli.py
import cli  # noqa: E402

import ant_detection  # noqa: E402
import ant_env  # noqa: E402
import iqf_mqf_ca as qf_script  # noqa: E402

# (key, mode, strength): the leg modes probed, noisy at the scripts' default std and (last, so that the others
# play as they did before each was added) at twice it, then between the two (where the detector's limit lies)
MODES = (
    ("zero", "zero", None),
    ("weak", "weak", 0.25),
    ("noisy", "noisy", 0.5),
    ("reversed", "reversed", None),
    ("lock", "lock", None),
    ("noisy_1.0", "noisy", 1.0),
    ("noisy_0.75", "noisy", 0.75),
)
WINDOW_MODES = (("noisy", "noisy", 0.5), ("noisy_0.4", "noisy", 0.4))  # and healthy: the window test's margins


def load(path: str) -> dict:
    if not os.path.isfile(path):
        raise ValueError(f"no file at {path}")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a pickle that needs code to load, or not a torch file at all
        raise ValueError(f"{path} is not a checkpoint this tool reads ({str(e).splitlines()[0][:120]})") from None
    found = (saved.get("script"), saved.get("format"))
    if found != (qf_script.SCRIPT, qf_script.CHECKPOINT_FORMAT):
        raise ValueError(
            f"{path} is from {found[0]} format {found[1]}, not {qf_script.SCRIPT} format {qf_script.CHECKPOINT_FORMAT}"
        )
    if "memory" not in saved:
        raise ValueError(f"{path} holds no replay memory (use a malfunction.pt or checkpoint.pt)")
    return saved


def chronological(memory: dict) -> dict[str, np.ndarray]:
    """The replay's transitions oldest first (the memory is circular at memory['pos'])."""
    size, pos = len(memory["rewards"]), int(memory["pos"])
    order = np.r_[pos:size, 0:pos] if size == memory["obs"].shape[1] else np.arange(size)
    return {k: memory[k].numpy()[:, order] for k in ("obs", "actions", "next_obs")}


def cusum_alarms(detector: ant_detection.DynamicsDetector, obs, actions, next_obs, rejections: list | None = None):
    """Feed transitions (n_agents, T, .) one by one; every alarm (a spread crossing, or an effect crossing once
    confirmed) is (the step it fires at, agent, the score that crossed: effect or spread, the step the score
    crossed), and then both statistics restart. Each rejected candidate appends (step, agent, score, the refit's
    evidence: gain ratio or spread shift) to `rejections`."""
    alarms, first = [], detector.steps
    for t in range(obs.shape[1]):
        candidate, rejected = detector.candidate, detector.rejected
        detector.step(obs[:, t], actions[:, t], next_obs[:, t])
        if detector.rejected > rejected and rejections is not None:
            rejections.append((t, candidate[1], candidate[2], detector.confirmation))
        if detector.crossed_at is not None:
            alarms.append((t, detector.crossed_by, detector.crossed_score, detector.crossed_at - first - 1))
            detector.restart()
    return alarms


def refit_evidence(detector: ant_detection.DynamicsDetector, agents: list[str], steps) -> dict:
    """What a confirmation would see in the first CONFIRM_STEPS (at least 300) of these steps: every leg's gain
    ratio and spread shift (ant_detection.DynamicsDetector.refit_evidence)."""
    window = min(steps[0].shape[1], max(detector.confirm_steps, 300))
    gain, shift = detector.refit_evidence(*(part[:, :window] for part in steps))
    return {
        "steps": window,
        "gain_ratio": dict(zip(agents, np.round(gain, 3).tolist(), strict=True)),
        "spread_shift": dict(zip(agents, np.round(shift, 3).tolist(), strict=True)),
    }


def probe_policy(
    saved: dict,
    healthy_episodes: int,
    failure_episodes: int,
    agent: str,
    threshold: float,
    confirm_steps: int | None = None,
    window_steps: int | None = None,
    window_repeats: int | None = None,
) -> dict:
    fields = {f.name for f in dataclasses.fields(qf_script.Args)}
    args = qf_script.Args(**{k: v for k, v in saved["args"].items() if k in fields})
    env = ant_env.make_env(args)
    basis = qf_script.Basis(args.basis, env.act_dim, args.rank)
    qf = qf_script.StackedQFunctionals(env.n_agents, env.obs_dim, basis.n_features, args.hidden_size)
    qf.load_state_dict(saved["nets"]["qf"])
    rng, generator = np.random.default_rng(args.seed), torch.Generator().manual_seed(args.seed)
    detector = ant_detection.DynamicsDetector(
        env.n_agents, threshold, confirm_steps=confirm_steps, window_steps=window_steps, window_repeats=window_repeats
    )
    replay = chronological(saved["memory"])
    end = replay["obs"].shape[1] - ant_detection.FIT_MARGIN
    detector.fit(*(replay[k][:, end - ant_detection.FIT_WINDOW : end] for k in ("obs", "actions", "next_obs")))

    @torch.no_grad()
    def act(obs):
        samples = torch.empty(args.n_action_samples, env.act_dim).uniform_(-1, 1, generator=generator)
        a = qf_script.greedy_actions(qf(torch.as_tensor(obs).unsqueeze(1)), samples, basis).squeeze(1).numpy()
        return np.clip(a + rng.normal(0.0, args.exploration_noise, a.shape), -1.0, 1.0)

    def play(episodes: int, first_seed: int):
        steps = [[], [], []]
        for e in range(episodes):
            obs, _ = env.reset(seed=first_seed + e)
            while True:
                a = act(obs)
                next_obs, _, terminated, truncated, _ = env.step(a)
                for part, x in zip(steps, (obs, a, next_obs), strict=True):
                    part.append(x)
                obs = next_obs
                if terminated or truncated:
                    break
        return [np.stack(part, 1) for part in steps]

    healthy = play(healthy_episodes, 10_000)
    out = {"seed": args.seed, "threshold": threshold, "confirm_steps": detector.confirm_steps, "agent": agent}
    out |= {"healthy_steps": healthy[0].shape[1], "healthy_alarms": cusum_alarms(detector, *healthy)}
    out["healthy_rejected"] = detector.rejected
    out["healthy_refit"] = refit_evidence(detector, env.agents, healthy)
    for key, mode, strength in MODES:
        detector.restart()
        rejected = detector.rejected
        env.set_malfunction(agent, mode, strength=strength)
        failed = play(failure_episodes, 20_000)
        env.set_malfunction(None)
        alarms = cusum_alarms(detector, *failed)
        first = alarms[0] if alarms else None
        out[key] = {
            "steps": failed[0].shape[1],
            "first_alarm_step": first and first[0] + 1,
            "crossed_step": first and first[3] + 1,
            "named": first and env.agents[first[1]],
            "by": first and first[2],
            "confirmation": first and detector.confirmation,
            "alarms": len(alarms),
            "rejected": detector.rejected - rejected,
        }
        out[key]["refit"] = refit_evidence(detector, env.agents, failed)
    out["window"], flags = {}, {}  # the scripts' window test (at a refit) on the first window_steps steps of each mode
    for key, mode, strength in (("healthy", None, None), *WINDOW_MODES) if detector.window_steps else ():
        detector.restart()
        detector.window_flag = None
        *steps, episodes = window(env, play, agent, mode, strength, detector.window_steps, 0)
        shift = detector.window_test(*steps)
        named = None if detector.crossed_at is None else env.agents[detector.crossed_by]
        out["window"][key] = {
            "steps": detector.window_steps,
            "episodes": episodes,
            "named": named,
            "spread_shift": dict(zip(env.agents, np.round(shift, 3).tolist(), strict=True)),
        }
        flags[key] = detector.window_flag
    for key, mode, strength in (("healthy", None, None), *WINDOW_MODES) if detector.window_steps else ():
        for repeat in range(1, detector.window_repeats):  # a flagged leg's next windows, against the same model
            if out["window"][key]["named"] is not None or flags[key] is None:
                break
            detector.restart()
            detector.window_flag = flags[key]
            *steps, _ = window(env, play, agent, mode, strength, detector.window_steps, repeat)
            shift = detector.window_test(*steps)
            out["window"][key]["named"] = None if detector.crossed_at is None else env.agents[detector.crossed_by]
            out["window"][key][f"spread_shift_{repeat + 1}"] = dict(
                zip(env.agents, np.round(shift, 3).tolist(), strict=True)
            )
            flags[key] = detector.window_flag
    env.close()
    return out


def window(env, play, agent: str, mode, strength, steps: int, repeat: int):
    """The first `steps` steps of fresh play (one episode at a time, seeds 30000 + 1000 repeat on) with
    `agent`'s leg in `mode` (None: healthy), and the episodes they took."""
    env.set_malfunction(agent, mode, strength=strength) if mode else env.set_malfunction(None)
    parts = []
    while sum(part[0].shape[1] for part in parts) < steps:
        parts.append(play(1, 30_000 + 1000 * repeat + len(parts)))
    env.set_malfunction(None)
    return *(np.concatenate(x, 1)[:, :steps] for x in zip(*parts, strict=True)), len(parts)


def probe_replay(
    saved: dict,
    failure_step: int | None,
    threshold: float,
    confirm_steps: int | None = None,
    window_steps: int | None = None,
    tile: bool = False,
    window_repeats: int | None = None,
) -> dict:
    replay = chronological(saved["memory"])
    total = replay["obs"].shape[1]
    first_step = saved["loop"]["global_step"] - total  # the global step of the oldest transition
    failure = total if failure_step is None else failure_step - first_step  # none: every step is healthy
    needed, every = (
        ant_detection.FIT_WINDOW + ant_detection.FIT_MARGIN,
        ant_detection.REFIT_EVERY * saved["args"]["max_episode_steps"],
    )
    if not needed <= failure < total + (failure_step is None):
        raise ValueError(
            f"--failure-step {failure_step} is not inside the replay (steps {first_step + needed} to "
            f"{first_step + total - 1} can be probed)"
        )
    detector = ant_detection.DynamicsDetector(
        replay["obs"].shape[0],
        threshold,
        confirm_steps=confirm_steps,
        window_steps=window_steps,
        window_repeats=window_repeats,
    )
    alarms, rejections, evidence, windows, tiled, over = [], [], [], [], [], 0
    for start in range(needed, total, every):
        if detector.window_steps:  # ant_detection.refit: the latest window_steps steps, before the model is refitted
            latest = slice(start - detector.window_steps, start)
            flag, rejected = detector.window_flag, detector.rejected
            shift = detector.window_test(*(replay[k][:, latest] for k in ("obs", "actions", "next_obs")))
            if shift is not None:
                windows.append(shift)
                if detector.rejected > rejected:  # the flagged leg's next window fell below the threshold
                    rejections.append((first_step + start - 1, flag[1], "window", round(float(shift[flag[1]]), 3)))
                over += int(max(shift[i] for i in detector.watched()) > detector.window_spread)
            if detector.crossed_at is not None:
                alarms.append((start - 1 - failure, detector.crossed_by, "window"))
                detector.restart()
        if detector.window_flag is None:  # ant_detection.refit: a flagged leg's next window meets the same model
            fit = slice(start - needed, start - ant_detection.FIT_MARGIN)
            detector.fit(*(replay[k][:, fit] for k in ("obs", "actions", "next_obs")))
        chunk = slice(start, min(start + every, total))
        step = detector.window_steps if tile else 0  # 0: no tiling
        for w in range(start, chunk.stop - step + 1, step) if step else ():
            tiled.append(
                detector.refit_evidence(
                    *(replay[k][:, w : w + detector.window_steps] for k in ("obs", "actions", "next_obs"))
                )[1]
            )
        chunk_rejections = []
        chunk_alarms = cusum_alarms(
            detector, *(replay[k][:, chunk] for k in ("obs", "actions", "next_obs")), rejections=chunk_rejections
        )
        rejections += [(first_step + start + t, *rest) for t, *rest in chunk_rejections]
        for t, agent, by, crossed in chunk_alarms:  # what a refit on the steps after each crossing sees
            after = slice(
                start + crossed + 1, start + crossed + 1 + max(confirm_steps or 0, ant_detection.CONFIRM_STEPS)
            )
            if after.stop <= total:
                gain, shift = detector.refit_evidence(*(replay[k][:, after] for k in ("obs", "actions", "next_obs")))
                evidence.append(
                    (first_step + start + t, agent, by, round(float(gain[agent]), 3), round(float(shift[agent]), 3))
                )
        alarms += [(start + t - failure, a, by) for t, a, by, _ in chunk_alarms]
    before, after = [a for a in alarms if a[0] < 0], [a for a in alarms if a[0] >= 0]
    out = {"threshold": threshold, "confirm_steps": detector.confirm_steps, "healthy_steps": failure - needed}
    out |= {"first_healthy_step": first_step + needed, "rejected_crossings": detector.rejected}
    out["false_alarms"] = len(before)
    out["false_alarms_by_agent"] = np.bincount([a[1] for a in before], minlength=replay["obs"].shape[0]).tolist()
    out["false_alarms_by_statistic"] = {by: sum(a[2] == by for a in before) for by in ("effect", "spread", "window")}
    out["false_alarm_steps"] = [first_step + failure + a[0] for a in before]  # global steps
    out["first_false_alarms"] = before[:5]
    out["first_alarm_after_failure"] = after[0] if after else None
    out["rejected"] = rejections  # (global step, agent, score, evidence) of each candidate the refit refused
    out["alarm_refits"] = evidence  # (global step, agent, score, gain ratio, spread shift) after each alarm
    if windows:  # the window tests' spread shifts, per leg: their largest (how close a healthy leg came)
        out["window_tests"], out["window_max_shift"] = len(windows), np.round(np.max(windows, 0), 3).tolist()
        out["window_repeats"], out["windows_over_threshold"] = detector.window_repeats, over
    if tiled:  # every window of the replay, not only the one before each refit: how often a leg passes the test
        out["tiled_windows"] = {
            "steps": detector.window_steps,
            "windows": len(tiled),
            "max_shift": np.round(np.max(tiled, 0), 3).tolist(),
            "legs_over_threshold": int((np.array(tiled) > detector.window_spread).sum()),
        }
    return out


def main() -> None:
    torch.set_num_threads(1)  # one small forward at a time: a second thread only waits
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("kind", choices=("policy", "replay"), help="what to probe (see the module docstring)")
    parser.add_argument("path", help="an iqf_mqf_ca.py malfunction.pt or checkpoint.pt")
    parser.add_argument("--threshold", type=float, default=20.0, help="the CUSUM threshold h (the scripts' 20)")
    parser.add_argument("--healthy-episodes", type=int, default=40, help="policy: healthy episodes")
    parser.add_argument("--failure-episodes", type=int, default=20, help="policy: episodes per leg mode")
    parser.add_argument("--agent", default="agent_1", help="policy: the leg that fails")
    parser.add_argument(
        "--failure-step",
        type=int,
        help="replay: the global step at which the leg failed (none: "
        "the whole replay is healthy, as in a malfunction.pt, and only false alarms are counted)",
    )
    parser.add_argument(
        "--confirm-steps",
        type=int,
        default=ant_detection.CONFIRM_STEPS,
        help="steps after an effect crossing that confirm it (0: every crossing is an alarm)",
    )
    parser.add_argument(
        "--window-steps",
        type=int,
        default=ant_detection.WINDOW_STEPS,
        help="the window test's length (0: no window test, the detector as before it)",
    )
    parser.add_argument(
        "--window-repeats",
        type=int,
        default=ant_detection.WINDOW_REPEATS,
        help="successive windows of one leg over the threshold that make the alarm (1: one window)",
    )
    parser.add_argument(
        "--tile-windows",
        action="store_true",
        help="replay: also test every --window-steps "
        "window of the replay against the model of its refit period (the test's false-alarm odds)",
    )
    parser.add_argument("--out", help="also write the numbers to this JSON file")
    opt = parser.parse_args()
    counts_ok = min(opt.healthy_episodes, opt.failure_episodes) >= 1 and opt.window_repeats >= 1
    if opt.threshold <= 0 or not counts_ok or min(opt.confirm_steps, opt.window_steps) < 0:
        message = "--threshold must be > 0, the episode counts and --window-repeats >= 1"
        raise ValueError(message + ", --confirm-steps and --window-steps >= 0")
    saved = load(opt.path)
    steps = opt.confirm_steps, opt.window_steps
    if opt.kind == "policy":
        episodes = opt.healthy_episodes, opt.failure_episodes
        result = probe_policy(saved, *episodes, opt.agent, opt.threshold, *steps, opt.window_repeats)
    else:
        result = probe_replay(saved, opt.failure_step, opt.threshold, *steps, opt.tile_windows, opt.window_repeats)
    print(json.dumps(result, indent=1))
    if opt.out:
        os.makedirs(os.path.dirname(opt.out) or ".", exist_ok=True)
        with open(opt.out, "w") as f:
            json.dump(result | {"file": os.path.basename(opt.path), "kind": opt.kind}, f, indent=1)


if __name__ == "__main__":
    cli.run(main)
