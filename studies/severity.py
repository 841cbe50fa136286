"""Severity map: how much each leg failure costs a trained Ant team, with no retraining.

For every trained team (a malfunction.pt of iqf_mqf_ca.py or maddpg.py: the state right before the leg
fails) and every failure (mode x leg, and two legs at once), greedy test episodes with the failure, beside
the same episodes healthy (the same episode seeds and action samples, so the two are paired):

    python studies/severity.py runs/ant__mqf__4/malfunction.pt runs/ant__mqf__5/malfunction.pt \
        --episodes 200 --out-dir results/severity --workers 2     # a team per core

A team file of tools/team.py (the malfunction.pt without its replay memory: a few MB, to commit) does as well.

Per team and failure: the distance from the origin at the episode's end, the team return, its control-cost
part (the failed legs' torques leave the control cost, so a failure can raise the return while the ant walks
less), and the share of episodes that end upside down. "Lost" is healthy minus failed, paired by episode,
with a Student-t 95% CI over the episodes: it describes that team only. The pooled rows give the mean over
teams with a t CI over the teams (seeds), and each team's value. A locked leg is held at the angles it had
at the branch point (the malfunction.pt's joint angles), as a branch of that team would hold it.
Writes severity.md, severity.csv, severity.jsonl (per-episode values: each team's healthy episodes, "mode":
"healthy", then each failure's, so that every paired interval can be re-derived), fig_severity.png and
provenance.json (per team: the file's SHA-256 and the commit and CPU that measured it). Each team's
measurement is kept in <out-dir>/teams/ under the file's SHA-256, so a team added later, or a run cut off
after some teams, measures only the teams not yet measured with the same --episodes and --pair-modes. A cached
team measured before the healthy episodes were stored plays only those (one play of the episodes, of a team's
37) and keeps its rows: provenance.json gives that play's own commit and CPU, and how far its means lie from
the rows' healthy means (0.0 each where it played the very episodes the rows were paired with).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import itertools
import json
import multiprocessing
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tools")]  # the repository's modules; tools/'s report helpers, cli
import cli  # noqa: E402
from report_stats import mean_ci, wilson  # noqa: E402

import ant_env  # noqa: E402
import envs  # noqa: E402
import experiment  # noqa: E402
import iqf_mqf_ca  # noqa: E402
import maddpg  # noqa: E402

HEALTHY_KEYS = ("distance", "team_return", "ctrl", "upside_down")  # the per-episode values, each row's *_healthy
FAILURES = [("zero", None), ("lock", None), ("reversed", None), ("weak", 0.25), ("noisy", 0.5), ("noisy", 1.0)]


@dataclass
class Args:
    checkpoints: tyro.conf.Positional[list[str]]
    """malfunction.pt files of trained teams (iqf_mqf_ca.py or maddpg.py, --malfunction-checkpoint), or their
    team files (tools/team.py)"""
    episodes: int = 200
    """greedy test episodes per team and failure (the healthy ones are the same episodes)"""
    pair_modes: list[str] = field(default_factory=lambda: ["zero", "lock"])
    """modes tried on every pair of legs at once"""
    out_dir: str = "results/severity"
    """folder for severity.md/.csv/.jsonl and fig_severity.png"""
    workers: int = 1
    """teams measured at a time, one process each (the results do not depend on it)"""


def load_team(path: str):
    """The greedy policy of a malfunction.pt (weights only), its options, its env and its joint angles."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"cannot read {path} as a weights-only checkpoint ({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or not {"args", "nets", "joint_angles"} <= set(ckpt):
        raise ValueError(f"{path} is not a malfunction.pt (it needs args, nets and joint_angles)")
    script = ckpt.get("script")
    module = {"iqf_mqf_ca.py": iqf_mqf_ca, "maddpg.py": maddpg}.get(script)
    if module is None:
        raise ValueError(f"{path} is from {script}, not iqf_mqf_ca.py or maddpg.py")
    fields = {f.name for f in dataclasses.fields(module.Args)}
    args = module.Args(**{k: v for k, v in ckpt["args"].items() if k in fields})
    env = ant_env.make_env(args)
    if module is iqf_mqf_ca:
        basis = iqf_mqf_ca.Basis(args.basis, env.act_dim, args.rank)
        qf = iqf_mqf_ca.StackedQFunctionals(env.n_agents, env.obs_dim, basis.n_features, args.hidden_size)
        qf.load_state_dict(ckpt["nets"]["qf"])

        def policy(obs, generator):
            return iqf_mqf_ca.act(qf, basis, obs, args.n_action_samples, generator)
    else:
        sizes = [env.obs_dim] + [args.hidden_size] * 3 + [env.act_dim]
        actor = maddpg.StackedMLP(env.n_agents, sizes, torch.tanh, torch.tanh)
        actor.load_state_dict(ckpt["nets"]["actor"])

        def policy(obs, generator):
            return maddpg.act(actor, obs)

    return policy, args, env, ckpt["joint_angles"]


def play(env, policy, seed: int, episodes: int) -> dict:
    """Greedy episodes on the test stream's seeds (stream 2, as the scripts' tests): per-episode values."""
    out = {"distance": [], "team_return": [], "ctrl": [], "upside_down": []}
    generator = torch.Generator().manual_seed(envs.episode_seed(seed, 2, 0))  # the same samples every failure
    for k in range(episodes):
        obs, _ = env.reset(seed=envs.episode_seed(seed, 2, k))
        ep_return, ctrl, done = 0.0, 0.0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs, generator))
            ep_return, ctrl, done = ep_return + reward, ctrl + info["reward_ctrl"], terminated or truncated
        out["distance"].append(float(info["distance_from_origin"]))
        out["team_return"].append(float(ep_return))
        out["ctrl"].append(float(ctrl))
        out["upside_down"].append(bool(info["upside_down"]))
    return out


def failures(agents: list[str], pair_modes: list[str]) -> list[tuple[str, float | None, tuple[str, ...]]]:
    single = [(mode, strength, (agent,)) for (mode, strength), agent in itertools.product(FAILURES, agents)]
    pairs = [(mode, None, pair) for mode in pair_modes for pair in itertools.combinations(agents, 2)]
    return single + pairs


def name(mode: str, strength: float | None) -> str:
    return mode if strength is None else f"{mode} {strength:g}"


def measure(path: str, episodes: int, pair_modes: list[str], raw) -> list[dict]:
    """One row per failure of the team at path: means, paired losses with CIs, the upside-down share."""
    policy, args, env, joint_angles = load_team(path)
    agents = list(env.agents)
    env.set_malfunction(None)
    healthy = play(env, policy, args.seed, episodes)
    raw.write(json.dumps(healthy_record(path, args.seed, healthy)) + "\n")
    rows = []
    for mode, strength, legs in failures(agents, pair_modes):
        angles = np.concatenate([joint_angles[a] for a in legs]) if mode == "lock" else None
        env.set_malfunction(list(legs), mode, angles, strength)
        failed = play(env, policy, args.seed, episodes)
        env.set_malfunction(None)
        raw.write(json.dumps({"team": path, "seed": args.seed, "mode": name(mode, strength), "legs": legs} | failed))
        raw.write("\n")
        row = {"team": path, "seed": args.seed, "failure": name(mode, strength), "legs": "+".join(legs)}
        row["n"] = episodes
        for key in ("distance", "team_return", "ctrl"):
            lost = np.array(healthy[key]) - np.array(failed[key])
            mean, half, _ = mean_ci(lost)
            row |= {f"{key}_healthy": float(np.mean(healthy[key])), f"{key}_failed": float(np.mean(failed[key]))}
            row |= {f"{key}_lost": float(mean), f"{key}_lost_half": float(half)}
        k = int(sum(failed["upside_down"]))
        row |= {"upside_down": k / episodes, "upside_down_ci": wilson(k, episodes)}
        row["upside_down_healthy"] = float(np.mean(healthy["upside_down"]))
        rows.append(row)
        print(f"{path} seed {args.seed} {row['failure']} {row['legs']}: {row['distance_lost']:+.2f} m lost", flush=True)
    return rows


def healthy_record(path: str, seed: int, healthy: dict) -> dict:
    """The healthy episodes' line of severity.jsonl: the failures' format, mode "healthy" and no leg."""
    return {"team": path, "seed": seed, "mode": "healthy", "legs": []} | healthy


def healthy_gap(healthy: dict, rows: list[dict]) -> dict:
    """Per measure, the mean of these healthy episodes minus the rows' healthy mean (the largest gap over the
    rows, which all hold the same one): 0.0 each where these are the episodes the rows were paired with."""
    gaps = {}
    for key in HEALTHY_KEYS:
        mean = float(np.mean(healthy[key]))
        gaps[key] = max((mean - r[f"{key}_healthy"] for r in rows), key=abs)
    return gaps


def remeasure_healthy(path: str, saved: dict, cached: Path) -> dict:
    """A cache written before the healthy episodes were stored: play only those (the rows stay as they are,
    whatever this CPU gives), insert their line before the failures' and record their own provenance."""
    print(f"{path}: measured before ({cached}) without its healthy episodes: playing those only", flush=True)
    torch.set_num_threads(1)
    policy, args, env, _ = load_team(path)
    env.set_malfunction(None)
    healthy = play(env, policy, args.seed, saved["episodes"])
    record = healthy_record(path, args.seed, healthy)
    gaps = healthy_gap(healthy, saved["rows"])
    print(f"{path}: healthy means minus the rows' healthy means: {gaps}", flush=True)
    saved["raw"] = [{k: v for k, v in record.items() if k != "team"}, *saved["raw"]]
    saved["healthy_remeasured"] = {"measured_with": experiment.provenance(__file__), "mean_minus_rows": gaps}
    tmp = cached.with_suffix(".tmp")
    tmp.write_text(json.dumps(saved))
    os.replace(tmp, cached)
    return saved


def sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def measure_team(job: tuple) -> tuple[list[dict], str, dict]:
    """measure() in a worker process, or its earlier result read back from the cache: its rows, its per-episode
    lines and its provenance record. The cache key is the team file's content, --episodes and --pair-modes."""
    path, episodes, pair_modes, cache_dir = job
    key = {"sha256": sha256(path), "episodes": episodes, "pair_modes": list(pair_modes)}
    cached = Path(cache_dir) / f"{key['sha256'][:16]}.json"
    try:
        saved = json.loads(cached.read_text())
        if {k: saved.get(k) for k in key} == key:
            if not any(r["mode"] == "healthy" for r in saved["raw"]):
                saved = remeasure_healthy(path, saved, cached)
            rows = [r | {"team": path} for r in saved["rows"]]
            lines = "".join(json.dumps({"team": path} | r) + "\n" for r in saved["raw"])
            record = {"team": path, "sha256": key["sha256"], "measured_with": saved.get("measured_with")}
            if "healthy_remeasured" in saved:
                record["healthy_remeasured"] = saved["healthy_remeasured"]
            print(f"{path}: measured before ({cached}), read back", flush=True)
            return rows, lines, record
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass  # no cache, or one that cannot be read as such: measure the team (and write the cache anew)
    torch.set_num_threads(1)
    raw = io.StringIO()
    rows = measure(path, episodes, pair_modes, raw)
    per_episode = [{k: v for k, v in json.loads(line).items() if k != "team"} for line in raw.getvalue().splitlines()]
    tmp = cached.with_suffix(".tmp")
    measured_with = experiment.provenance(__file__)  # the commit and the CPU that played the episodes
    tmp.write_text(json.dumps(key | {"team": path, "measured_with": measured_with, "rows": rows, "raw": per_episode}))
    os.replace(tmp, cached)  # whole or absent: a run cut off mid-team leaves no half result
    return rows, raw.getvalue(), {"team": path, "sha256": key["sha256"], "measured_with": measured_with}


def pooled(rows: list[dict]) -> list[dict]:
    """Per failure and legs: the mean over teams (seeds) with a t CI over them, and each team's value."""
    out = []
    keys = sorted({(r["failure"], r["legs"]) for r in rows}, key=lambda k: [r["failure"] for r in rows].index(k[0]))
    for failure, legs in keys:
        group = [r for r in rows if (r["failure"], r["legs"]) == (failure, legs)]
        row = {"failure": failure, "legs": legs, "teams": len(group), "seeds": [r["seed"] for r in group]}
        for key in ("distance_lost", "team_return_lost", "ctrl_lost", "upside_down", "upside_down_healthy"):
            values = [r[key] for r in group]
            mean, half, _ = mean_ci(values)
            row |= {key: float(mean), f"{key}_half": float(half), f"{key}_per_seed": values}
        out.append(row)
    return out


def fmt(mean: float, half: float, digits: int = 2) -> str:
    return f"{mean:.{digits}f}" if np.isnan(half) else f"{mean:.{digits}f} ± {half:.{digits}f}"


def write(rows: list[dict], pool: list[dict], out: Path) -> None:
    with open(out / "severity.csv", "w", newline="") as f:
        writer = csv.writer(f)
        header = [k for k in rows[0] if k != "upside_down_ci"] + ["upside_down_lo", "upside_down_hi"]
        writer.writerow(header)
        for r in rows:
            writer.writerow([r[k] for k in header[:-2]] + list(r["upside_down_ci"]))
    seeds = sorted({r["seed"] for r in rows})
    lines = ["# Severity map: what each leg failure costs a trained team (no retraining)", ""]
    episodes = rows[0]["n"]
    lines += [
        f"Teams (seeds): {', '.join(map(str, seeds))}; {episodes} greedy test episodes per team and failure, paired",
        "with the same episodes healthy. Pooled: the mean over the teams ± a t 95% CI over them (per-seed values in",
        "brackets). Lost = healthy − failed; the control-cost part is the change of the (negative) control reward.",
        "Upside down: the share of the failed episodes that end with the torso upside down (the episode stops there,",
        "with a −100 penalty), beside the same episodes healthy.",
        "",
    ]
    lines += ["| failure | legs | distance lost (m) | return lost | of which control cost | upside down (healthy) |"]
    lines += ["|---|---|---|---|---|---|"]
    for r in sorted(pool, key=lambda r: -r["distance_lost"]):
        per_seed = ", ".join(f"{v:.2f}" for v in r["distance_lost_per_seed"])
        cells = [r["failure"], r["legs"], f"{fmt(r['distance_lost'], r['distance_lost_half'])} [{per_seed}]"]
        cells += [
            fmt(r["team_return_lost"], r["team_return_lost_half"], 1),
            fmt(r["ctrl_lost"], r["ctrl_lost_half"], 1),
        ]
        cells += [f"{fmt(r['upside_down'], r['upside_down_half'])} ({r['upside_down_healthy']:.2f})"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Per team (t 95% CI over its episodes; upside down: Wilson 95%):", ""]
    head = ["seed", "failure", "legs", "distance healthy → failed (m)", "lost", "return lost", "upside down (healthy)"]
    lines += ["| " + " | ".join(head) + " |"]
    lines += ["|---|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["upside_down_ci"]
        cells = [str(r["seed"]), r["failure"], r["legs"], f"{r['distance_healthy']:.2f} → {r['distance_failed']:.2f}"]
        cells += [
            fmt(r["distance_lost"], r["distance_lost_half"]),
            fmt(r["team_return_lost"], r["team_return_lost_half"], 1),
        ]
        cells += [f"{r['upside_down']:.2f} [{lo:.2f}, {hi:.2f}] ({r['upside_down_healthy']:.2f})"]
        lines.append("| " + " | ".join(cells) + " |")
    (out / "severity.md").write_text("\n".join(lines) + "\n")


def figure(pool: list[dict], out: Path) -> None:
    """Three panels, the failures ranked by distance lost: distance lost, return lost (and its control-cost part),
    the share ending upside down (and the healthy share); bars the mean over teams, whiskers its t 95% CI (none
    with one team), dots each team."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pool = sorted(pool, key=lambda r: -r["distance_lost"])
    y = np.arange(len(pool))
    fig, axes = plt.subplots(1, 3, figsize=(15, max(4, 0.22 * len(pool))), sharey=True)
    panels = [
        ("distance_lost", None, "distance lost (m): healthy − failed"),
        ("team_return_lost", "ctrl_lost", "return lost per episode (hatched: its control-cost part)"),
        ("upside_down", "upside_down_healthy", "share ending upside down (open: the same episodes healthy)"),
    ]
    for ax, (key, second, label) in zip(axes, panels, strict=True):
        means, halves = [r[key] for r in pool], [r[f"{key}_half"] for r in pool]
        ax.barh(y, means, xerr=np.nan_to_num(halves), color="#bbbbbb", ecolor="#555555", capsize=2)
        for i, r in enumerate(pool):
            ax.plot(r[f"{key}_per_seed"], [i] * len(r[f"{key}_per_seed"]), "k.", ms=4)
        if second == "ctrl_lost":
            ax.barh(y, [r[second] for r in pool], height=0.4, fill=False, hatch="///", edgecolor="#333333")
        elif second:
            ax.plot([r[second] for r in pool], y, "o", mfc="none", mec="#cc4444", ms=4)
            ax.set_xlim(-0.02, 1.02)  # a share: a t CI over few teams can reach past [0, 1]
        ax.axvline(0, color="k", lw=0.8)
        ax.set_xlabel(label, fontsize=8)
    axes[0].set_yticks(y, [f"{r['failure']} · {r['legs']}" for r in pool], fontsize=7)
    axes[0].invert_yaxis()
    teams = ", ".join(map(str, pool[0]["seeds"]))
    fig.suptitle(f"What each leg failure costs a trained Ant team, no retraining (teams: seeds {teams})", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "fig_severity.png", dpi=120)


def main(args: Args) -> None:
    torch.set_num_threads(1)  # one greedy action at a time: a second thread only waits (25x slower on a busy core)
    if not args.checkpoints:
        raise ValueError("name the trained teams to test: malfunction.pt files or team files (tools/team.py)")
    if args.episodes < 2 or args.workers < 1:
        raise ValueError("--episodes must be >= 2 and --workers >= 1")
    for mode in args.pair_modes:
        if mode not in ant_env.MALFUNCTION_MODES:
            raise ValueError(f"--pair-modes: unknown mode {mode!r} (modes: {', '.join(ant_env.MALFUNCTION_MODES)})")
    for path in args.checkpoints:  # every file is checked before anything is written
        if not os.path.isfile(path):
            raise ValueError(f"no file at {path}")
        load_team(path)
    out = Path(args.out_dir)
    (out / "teams").mkdir(parents=True, exist_ok=True)
    jobs = [(path, args.episodes, args.pair_modes, str(out / "teams")) for path in args.checkpoints]
    if args.workers > 1:
        with multiprocessing.get_context("spawn").Pool(min(args.workers, len(jobs))) as workers:
            results = workers.map(measure_team, jobs)  # in the order of the checkpoints
    else:
        results = [measure_team(job) for job in jobs]
    rows = [row for team_rows, _, _ in results for row in team_rows]
    teams = [record for _, _, record in results]
    options = {"episodes": args.episodes, "pair_modes": args.pair_modes}
    (out / "provenance.json").write_text(json.dumps({"options": options, "teams": teams}, indent=1) + "\n")
    (out / "severity.jsonl").write_text("".join(lines for _, lines, _ in results))
    pool = pooled(rows)
    write(rows, pool, out)
    figure(pool, out)
    print(f"wrote {out}/severity.md, severity.csv, severity.jsonl, fig_severity.png, provenance.json")


if __name__ == "__main__":
    cli.run(main, Args)
