"""The figures of tools/report.py (PNG, matplotlib with the Agg backend): the grid-world's per-agent learning
curves (the paper's Fig. 3), the Ant team return (Fig. 4a) and torso paths (Fig. 4b-c), and the performance
profiles of the final levels."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tools/: its modules import as when run as scripts
from report_logs import Run  # noqa: E402
from report_stats import _num, mean_ci  # noqa: E402
from report_tables import per_run_metrics  # noqa: E402

# The grid-world's own colours (envs.AGENT_COLOURS), so the curves match the layout picture
AGENT_COLORS = {"blue": "#1f77b4", "red": "#d62728", "orange": "#ff7f0e", "green": "#2ca02c"}
METHOD_COLORS = {"IQF": "tab:blue", "MQF": "tab:purple", "CA-MQF": "tab:green", "MADDPG": "tab:red"}


def aligned(rs: list[Run], value) -> tuple[np.ndarray, np.ndarray]:
    """(episodes, values (n_runs, n_episodes)) over the eval episodes that every run logged."""
    per_run = [{row["episode"]: _num(value(row)) for row in r.evals} for r in rs]
    episodes = sorted(set.intersection(*(set(p) for p in per_run))) if per_run else []
    return np.array(episodes), np.array([[p[e] for e in episodes] for p in per_run])


def band(ax, x, values, color, label=None, test=None):
    """Paper Fig. 3 style: shaded = training mean ± CI, solid = greedy test mean over seeds."""
    mean, half, _ = mean_ci(values)
    half = np.nan_to_num(half)
    ax.fill_between(x, mean - half, mean + half, color=color, alpha=0.25, lw=0)
    ax.plot(x, mean, color=color, alpha=0.4, lw=0.6)
    if test is not None:
        ax.plot(x, test.mean(axis=0), color=color, lw=1.6, label=label)


def grid_curves(plt, groups: dict):
    """Paper Fig. 3: per-agent reward of each grid-world method, the malfunction dashed."""
    grid = [(m, rs) for (env, m), rs in groups.items() if env == "gridworld" and rs[0].evals]
    if not grid:
        return None
    fig, axes = plt.subplots(1, len(grid), figsize=(max(6.4, 4.2 * len(grid)), 3.6), sharey=True, squeeze=False)
    for ax, (m, rs) in zip(axes[0], grid, strict=True):
        for agent in rs[0].agents:
            x, test = aligned(rs, lambda row, a=agent: row.get("returns", {}).get(a))
            _, train = aligned(rs, lambda row, a=agent: (row.get("train_returns") or {}).get(a))
            band(ax, x, train, AGENT_COLORS.get(agent), f"{agent.capitalize()} Agent", test)
        ax.axvline(rs[0].budget[1], color="k", ls="--", lw=0.8)
        ax.annotate(
            "malfunction",
            (rs[0].budget[1], 1),
            xycoords=("data", "axes fraction"),
            xytext=(3, -12),
            textcoords="offset points",
            fontsize=7,
        )
        ax.set_yscale("symlog", linthresh=10)  # the post-malfunction range (-30..22) next to the -100 start
        ax.set(title=f"{m} (n={len(rs)})", xlabel="Episode #")
    axes[0][0].set_ylabel("Average reward (symlog: linear within ±10)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=len(labels), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    return fig


def ant_curves(plt, groups: dict):
    """Paper Fig. 4a: team return of each Ant method."""
    ant = [(m, rs) for (env, m), rs in groups.items() if env != "gridworld" and rs[0].evals]
    if not ant:
        return None
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for m, rs in ant:
        x, test = aligned(rs, lambda row: row.get("team_return"))
        _, train = aligned(rs, lambda row: row.get("train_team_return"))
        band(ax, x, train, METHOD_COLORS.get(m), f"{m} (n={len(rs)})", test)
    ax.axvline(ant[0][1][0].budget[1], color="k", ls="--", lw=0.8, label="malfunction")
    if {"MQF", "CA-MQF"} <= {m for m, _ in ant}:
        ax.set_title("MQF = CA-MQF before the malfunction (drawn underneath)", fontsize=8)
    ax.set(xlabel="Episode #", ylabel="Episode return (plain; ×4 = paper scale)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def ant_trajectories(plt, groups: dict):
    """Paper Fig. 4b-c: torso x-y paths of every Ant run's test, before and after the malfunction."""
    paths = [
        (m, r.seed if isinstance(r.seed, int) else i + 1, phase, trajectory(r, phase))
        for (env, m), rs in groups.items()
        if env != "gridworld"
        for i, r in enumerate(rs)
        for phase in ("before", "after")
    ]
    paths = [p for p in paths if p[3] is not None]
    if not paths:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), sharex=True, sharey=True)
    # one line style per seed (five before they repeat: dash-dot-dot is the fifth), one colour per method
    styles = ("-", "--", ":", "-.", (0, (3, 1, 1, 1, 1, 1)))
    for m, seed, phase, xy in paths:
        ax = axes[int(phase == "after")]
        ax.plot(
            xy[:, 0],
            xy[:, 1],
            color=METHOD_COLORS.get(m),
            ls=styles[(seed - 1) % len(styles)],
            lw=1.2,
            alpha=0.8,
            label=f"{m}, seed {seed}",
        )
    shared = {"MQF", "CA-MQF"} <= {p[0] for p in paths}  # a branch: one path before the malfunction
    for ax, phase in zip(axes, ("before", "after"), strict=True):
        ax.plot(0, 0, "ko", ms=4)
        ax.set_aspect("equal", adjustable="box")
        note = "\n(MQF = CA-MQF, drawn underneath)" if shared and phase == "before" else ""
        ax.set(title=f"{phase} the malfunction{note}", xlabel="x (m)")
    axes[0].set_ylabel("y (m)")
    axes[0].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return fig


def profiles(plt, groups: dict, opts: dict):
    """Performance profiles: per env, the share of each method's runs whose final level exceeds tau."""
    envs = sorted({env for env, _ in groups})
    fig, axes = plt.subplots(1, len(envs), figsize=(4.2 * len(envs), 3.2), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        finals = {
            m: np.array([p["final"] for p in per_run_metrics(rs, opts)]) for (e, m), rs in groups.items() if e == env
        }
        values = np.concatenate(list(finals.values()))
        values = values[np.isfinite(values)]
        if not values.size:
            continue
        taus = np.linspace(values.min() - 1, values.max() + 1, 200)
        for m, f in finals.items():
            color = METHOD_COLORS.get(m, {"IDQN": "tab:gray", "VDN": "tab:orange", "CA-VDN": "tab:green"}.get(m))
            ax.step(taus, [(f > t).mean() for t in taus], where="post", color=color, label=f"{m} (n={len(f)})")
        ax.set(
            title=env,
            xlabel=f"τ (final level, last {opts['final_k']} evals)",
            ylabel="share of runs > τ",
            ylim=(-0.03, 1.03),
        )
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def figures(groups: dict, out: Path, dpi: int, opts: dict) -> list[Path]:
    """Draw the figures the runs have data for; returns the PNG paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = "seaborn-v0_8-darkgrid"
    drawers = {"fig_gridworld_curves.png": grid_curves, "fig_ant_curves.png": ant_curves}
    drawers["fig_ant_trajectories.png"] = ant_trajectories
    drawers["fig_profiles.png"] = lambda plt, groups: profiles(plt, groups, opts)
    written = []
    with plt.style.context(style if style in plt.style.available else "default"):
        for name, draw in drawers.items():
            fig = draw(plt, groups)
            if fig is not None:
                fig.savefig(out / name, dpi=dpi)
                plt.close(fig)
                written.append(out / name)
    return written


def trajectory(run: Run, phase: str) -> np.ndarray | None:
    """Torso x-y path of the phase's test row, else of the phase's last eval row that has one."""
    candidates = [run.summary[phase]] + [r for r in reversed(run.evals) if r.get("phase") == phase]
    for row in candidates:
        if row.get("trajectory"):
            return np.asarray(row["trajectory"], dtype=float).reshape(-1, 2)
    return None
