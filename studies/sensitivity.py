"""The grid-world sensitivity study: where does VDN collapse, where does CA-VDN beat it, offline.

    python tools/runner.py --script vdn_ca.py --seeds 1 2 3 4 5 --grid relational-graph=vdn,green_priority \\
        learning-rate=1e-3,3e-4 td-loss=squared,huber --name-prefix sens --workers 2     # (and the other cells)
    python studies/sensitivity.py --runs-dir runs results/table1/runs --out-dir results/sensitivity

Reads every complete grid-world run under the --runs-dir folders (config.json, summary.json, eval.jsonl),
groups them into cells by (learning rate, TD loss, push reward) and method (IDQN, VDN, CA-VDN), and writes
  sensitivity.md/.csv   per cell and method: seeds, the failed agent rescued at the end (k/n, Wilson 95%),
                        collapsed at the end (final greedy team return < 0), the before-test team return,
                        episodes from the malfunction to the first rescue (median [IQR], runs that never
                        rescue censored) and the share of post-malfunction evals with the rescue;
  versus.md/.csv        per cell, CA-VDN against VDN: both rescue counts, Fisher's exact p, the medians of
                        the first rescue and a Mann-Whitney p on it (never = later than every run that did);
  pooled.md/.csv        CA-VDN against VDN over all cells at once, paired by (cell, seed): the two methods share
                        a seed's pre-malfunction run, so each pair differs only in the graph after it; the
                        rescue and the collapse at the end (exact McNemar tests on the discordant pairs) and
                        which method rescued first (sign test, ties left out), for every cell, the
                        non-default cells (a check of the default cell's finding on other settings) and the
                        healthy starts;
  fig_sensitivity.png   a heat-map of the rescue rate, cells by method, annotated k/n and median.
A cell reproduces the paper's qualitative picture when most VDN runs collapse after the malfunction (their
before-test team return >= 0, the final one < 0; a run already below 0 before it lost the optimum before
any malfunction, which is another failure) and most CA-VDN runs rescue; the tables say which cells (if
any) do. Runs with other budgets or malfunction settings than the first run read are refused (select the
study's runs with --include).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))  # tools/: report's helpers, cli
import cli  # noqa: E402
from report import censored_quantiles, load_runs, md_table, recovery_metrics, wilson, write_csv  # noqa: E402


@dataclass
class Args:
    runs_dir: list[str] = field(default_factory=lambda: ["runs"])
    """folders holding one sub-folder per run (several: their runs are pooled)"""
    out_dir: str = "results/sensitivity"
    """folder the tables and the figure are written to"""
    include: list[str] = field(default_factory=lambda: ["*"])
    """use only runs whose folder name matches one of these glob patterns"""
    figures: bool = True
    """draw fig_sensitivity.png (--no-figures: tables only)"""


METHODS = ("IDQN", "VDN", "CA-VDN")
DEFAULTS = {"learning_rate": 1e-4, "td_loss": "squared", "push_reward": 1.0}  # what older config.json lacks
SAME = ("total_episodes", "malfunction_episode", "malfunction_agent", "malfunction_mode", "detection")
OLDER = {"malfunction_mode": "immobile", "detection": "oracle"}  # config.json written before these options


def cell_of(config: dict) -> tuple[float, str, float]:
    """(learning rate, TD loss, push reward) of a run's config.json."""
    return tuple(config.get(k, v) if config.get(k) is not None else v for k, v in DEFAULTS.items())


def run_outcome(summary: dict, rows: list[dict], agent: str, malfunction_episode: int) -> dict:
    """One run's numbers: rescued and collapsed at the end, before-test return, first rescue, share."""
    after = summary["after"]
    metrics = recovery_metrics(rows, malfunction_episode, agent=agent)
    return {
        "rescued": bool(after.get("consumed", {}).get(agent)),
        "collapsed": float(after["team_return"]) < 0,
        "before": float(summary["before"]["team_return"]),
        "after": float(after["team_return"]),
        "first_rescue": metrics["first_rescue"],
        "rescue_share": metrics["rescue_share"],
    }


def rate_text(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return f"{k}/{n} [{lo:.2f}, {hi:.2f}]"


def first_rescue_text(times) -> str:
    q1, med, q3 = censored_quantiles(times)
    never = int(np.sum(~np.isfinite(times)))
    show = lambda x: "never" if not math.isfinite(x) else f"{x:.0f}"  # noqa: E731
    return f"{show(med)} [{show(q1)}, {show(q3)}]" + (f", {never} never" if never else "")


def mann_whitney(a, b) -> float:
    """Two-sided Mann-Whitney p on first-rescue times, a run that never rescued ranked after every one that did."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    big = np.nanmax(np.concatenate([a[np.isfinite(a)], b[np.isfinite(b)], [0.0]])) + 1.0
    a, b = np.where(np.isfinite(a), a, big), np.where(np.isfinite(b), b, big)
    if np.all(a == a[0]) and np.all(b == a[0]):
        return 1.0
    return float(stats.mannwhitneyu(a, b, alternative="two-sided").pvalue)


def study(runs) -> dict:
    """{cell: {method: [outcome, ...]}} from report.Run objects; ValueError on mixed protocols."""
    grid = [r for r in runs if r.env_id == "gridworld" and r.method in METHODS]
    if not grid:
        raise ValueError("no complete grid-world runs (IDQN, VDN, CA-VDN) to compare")
    protocol = lambda run, key: run.config.get(key, OLDER.get(key))  # noqa: E731
    reference = {k: protocol(grid[0], k) for k in SAME}
    cells: dict = {}
    for r in grid:
        differs = [f"{k}={protocol(r, k)} (not {v})" for k, v in reference.items() if protocol(r, k) != v]
        if differs:
            raise ValueError(f"{r.name} has another protocol than {grid[0].name}: {', '.join(differs)}")
        outcome = run_outcome(r.summary, r.rows, r.malfunction_agent, r.config["malfunction_episode"])
        cells.setdefault(cell_of(r.config), {}).setdefault(r.method, []).append(outcome | {"seed": r.seed})
    return dict(sorted(cells.items(), key=lambda kv: (-kv[0][0], kv[0][1], -kv[0][2])))


def cell_name(cell) -> str:
    lr, loss, push = cell
    return f"lr {lr:g}, {loss}, push {push:g}"


def tables(cells: dict):
    header = [
        "Cell",
        "Method",
        "n",
        "Rescued at the end",
        "Collapsed at the end (return < 0)",
        "Below 0 already before the malfunction",
        "Before-test team return: mean",
        "Episodes to the first rescue: median [IQR]",
        "Share of evals rescued",
    ]
    rows, csv_rows = [], []
    for cell, methods in cells.items():
        for m in METHODS:
            if m not in methods:
                continue
            out = methods[m]
            n, k, c = len(out), sum(o["rescued"] for o in out), sum(o["collapsed"] for o in out)
            first = np.array([o["first_rescue"] for o in out])
            share, before = np.mean([o["rescue_share"] for o in out]), np.mean([o["before"] for o in out])
            early = sum(o["before"] < 0 for o in out)
            rows.append(
                [
                    cell_name(cell),
                    m,
                    n,
                    rate_text(k, n),
                    rate_text(c, n),
                    f"{early}/{n}",
                    f"{before:.1f}",
                    first_rescue_text(first),
                    f"{share:.2f}",
                ]
            )
            q1, med, q3 = censored_quantiles(first)
            csv_rows.append(
                [
                    *cell,
                    m,
                    n,
                    k,
                    *wilson(k, n),
                    c,
                    *wilson(c, n),
                    early,
                    before,
                    med,
                    q1,
                    q3,
                    int(np.sum(~np.isfinite(first))),
                    share,
                ]
            )
    cols = [
        "learning_rate",
        "td_loss",
        "push_reward",
        "method",
        "n",
        "rescued",
        "rescued_lo",
        "rescued_hi",
        "collapsed",
        "collapsed_lo",
        "collapsed_hi",
        "below_zero_before",
        "before_mean",
        "first_rescue_median",
        "first_rescue_q1",
        "first_rescue_q3",
        "never_rescued",
        "rescue_share",
    ]
    vs_header = [
        "Cell",
        "Rescued CA-VDN / VDN",
        "Fisher p",
        "First rescue median CA-VDN / VDN",
        "Mann-Whitney p",
        "VDN collapses after a healthy start (most runs)",
        "Paper's picture (VDN collapses, CA-VDN rescues)",
    ]
    vs_rows, vs_csv = [], []
    for cell, methods in cells.items():
        if not {"VDN", "CA-VDN"} <= set(methods):
            continue
        ca, vdn = methods["CA-VDN"], methods["VDN"]
        k_ca, k_vdn = sum(o["rescued"] for o in ca), sum(o["rescued"] for o in vdn)
        fisher = float(stats.fisher_exact([[k_ca, len(ca) - k_ca], [k_vdn, len(vdn) - k_vdn]]).pvalue)
        t_ca, t_vdn = [o["first_rescue"] for o in ca], [o["first_rescue"] for o in vdn]
        p_mw = mann_whitney(t_ca, t_vdn)
        collapses = sum(o["collapsed"] and o["before"] >= 0 for o in vdn) > len(vdn) / 2
        picture = collapses and k_ca > len(ca) / 2
        med = lambda t: censored_quantiles(np.array(t))[1]  # noqa: E731
        show = lambda x: "never" if not math.isfinite(x) else f"{x:.0f}"  # noqa: E731
        vs_rows.append(
            [
                cell_name(cell),
                f"{k_ca}/{len(ca)} vs {k_vdn}/{len(vdn)}",
                f"{fisher:.3f}",
                f"{show(med(t_ca))} vs {show(med(t_vdn))}",
                f"{p_mw:.3f}",
                "yes" if collapses else "no",
                "yes" if picture else "no",
            ]
        )
        vs_csv.append([*cell, k_ca, len(ca), k_vdn, len(vdn), fisher, med(t_ca), med(t_vdn), p_mw, collapses, picture])
    vs_cols = [
        "learning_rate",
        "td_loss",
        "push_reward",
        "ca_rescued",
        "ca_n",
        "vdn_rescued",
        "vdn_n",
        "fisher_p",
        "ca_first_rescue_median",
        "vdn_first_rescue_median",
        "mann_whitney_p",
        "vdn_collapses",
        "paper_picture",
    ]
    note = (
        "Rescued: the failed agent consumed a resource in the run's final greedy test episode; collapsed: "
        "that episode's team return was below 0. k/n with 95% Wilson intervals. First rescue: episodes from "
        "the malfunction to the first greedy eval with the rescue; runs that never rescue are censored "
        "(later than every run that did). Fisher's exact test on the rescue counts, Mann-Whitney on the "
        "first-rescue times (two-sided); with 5 seeds a cell only shows large effects."
    )
    md = "\n\n".join(["**Grid-world sensitivity: each cell and method.**", md_table(header, rows), note])
    vs_md = "\n\n".join(["**CA-VDN against VDN, cell by cell.**", md_table(vs_header, vs_rows), note])
    return (md, cols, csv_rows), (vs_md, vs_cols, vs_csv)


def paired_outcomes(cells: dict, keep=lambda cell, pair: True) -> dict:
    """Pair CA-VDN and VDN runs by (cell, seed) and count, over the pairs that `keep` selects, the rescue at
    the end (both, CA-VDN only, VDN only, neither), who rescued first (a run that never did is later than
    one that did; two that never did, or did at the same eval, tie) and the collapse at the end (final team
    return < 0: CA-VDN only, VDN only), with exact McNemar p's (two-sided binomial tests on the discordant
    pairs) and a sign test p on the first rescue."""
    n = both = ca_only = vdn_only = ca_first = vdn_first = ca_collapsed = vdn_collapsed = 0
    for cell, methods in cells.items():
        vdn = {o["seed"]: o for o in methods.get("VDN", [])}
        for ca in methods.get("CA-VDN", []):
            v = vdn.get(ca["seed"])
            if v is None or not keep(cell, (ca, v)):
                continue
            n += 1
            both, ca_only = both + (ca["rescued"] and v["rescued"]), ca_only + (ca["rescued"] and not v["rescued"])
            vdn_only += v["rescued"] and not ca["rescued"]
            ca_collapsed += ca["collapsed"] and not v["collapsed"]
            vdn_collapsed += v["collapsed"] and not ca["collapsed"]
            t_ca, t_vdn = (math.inf if math.isnan(o["first_rescue"]) else o["first_rescue"] for o in (ca, v))
            ca_first, vdn_first = ca_first + (t_ca < t_vdn), vdn_first + (t_vdn < t_ca)
    binomial = lambda k, m: float(stats.binomtest(k, m).pvalue) if m else 1.0  # noqa: E731
    return {
        "pairs": n,
        "both": both,
        "ca_only": ca_only,
        "vdn_only": vdn_only,
        "neither": n - both - ca_only - vdn_only,
        "mcnemar_p": binomial(ca_only, ca_only + vdn_only),
        "ca_first": ca_first,
        "vdn_first": vdn_first,
        "ties": n - ca_first - vdn_first,
        "sign_p": binomial(ca_first, ca_first + vdn_first),
        "ca_only_collapsed": ca_collapsed,
        "vdn_only_collapsed": vdn_collapsed,
        "collapse_mcnemar_p": binomial(ca_collapsed, ca_collapsed + vdn_collapsed),
    }


def pooled_table(cells: dict):
    default = tuple(DEFAULTS.values())
    subsets = [
        ("every cell", lambda cell, pair: True),
        ("the non-default cells", lambda cell, pair: cell != default),
        ("healthy before the malfunction (before-test >= 0)", lambda cell, pair: pair[0]["before"] >= 0),
    ]
    header = [
        "Pairs",
        "n",
        "Rescued at the end: both / CA-VDN only / VDN only / neither",
        "McNemar p",
        "First to rescue: CA-VDN / VDN / tie",
        "Sign test p",
        "Collapsed at the end (return < 0): CA-VDN only / VDN only",
        "McNemar p (collapse)",
    ]
    rows, csv_rows = [], []
    for name, keep in subsets:
        o = paired_outcomes(cells, keep)
        rows.append(
            [
                name,
                o["pairs"],
                f"{o['both']} / {o['ca_only']} / {o['vdn_only']} / {o['neither']}",
                f"{o['mcnemar_p']:.2g}",
                f"{o['ca_first']} / {o['vdn_first']} / {o['ties']}",
                f"{o['sign_p']:.2g}",
                f"{o['ca_only_collapsed']} / {o['vdn_only_collapsed']}",
                f"{o['collapse_mcnemar_p']:.2g}",
            ]
        )
        csv_rows.append([name, *o.values()])
    note = (
        "A pair is one seed of one cell run with both graphs: VDN and CA-VDN share that seed's training up to "
        "the malfunction (their before-tests are identical), so the pair isolates the graph. Exact McNemar: "
        "two-sided binomial test of the discordant pairs (CA-VDN only against VDN only), for the rescue and "
        "for the collapse at the end; sign test: the same on who rescued first, ties left out. Cells are "
        "pooled, so this asks whether CA-VDN is ahead across settings, not in any one of them."
    )
    md = "\n\n".join(["**CA-VDN against VDN, all cells pooled, paired by seed.**", md_table(header, rows), note])
    return md, ["pairs_of", *paired_outcomes({}).keys()], csv_rows


def heat_map(cells: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [cell_name(c) for c in cells]
    fig, ax = plt.subplots(figsize=(6.5, 0.55 * len(names) + 1.4))
    grid = np.full((len(names), len(METHODS)), np.nan)
    for i, methods in enumerate(cells.values()):
        for j, m in enumerate(METHODS):
            if m in methods:
                out = methods[m]
                grid[i, j] = np.mean([o["rescued"] for o in out])
                first = censored_quantiles(np.array([o["first_rescue"] for o in out]))[1]
                med = "never" if not math.isfinite(first) else f"{first:.0f}"
                k = sum(o["rescued"] for o in out)
                ax.text(j, i, f"{k}/{len(out)}\n{med}", ha="center", va="center", fontsize=8)
    image = ax.imshow(grid, cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
    ax.set_xticks(range(len(METHODS)), METHODS)
    ax.set_yticks(range(len(names)), names)
    ax.set_title("failed agent rescued at the end (k/n; median episodes to the first rescue)", fontsize=9)
    fig.colorbar(image, ax=ax, label="rescue rate")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(args: Args) -> list[Path]:
    runs = []
    for d in args.runs_dir:
        found, _ = load_runs(Path(d), args.include, lambda msg: print(f"warning: {msg}", file=sys.stderr))
        runs += found
    cells = study(runs)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (md, header, rows) in zip(
        ("sensitivity", "versus", "pooled"), (*tables(cells), pooled_table(cells)), strict=True
    ):
        (out / f"{name}.md").write_text(md + "\n")
        write_csv(out / f"{name}.csv", header, rows)
        written += [out / f"{name}.md", out / f"{name}.csv"]
        print(md + "\n")
    if args.figures:
        heat_map(cells, out / "fig_sensitivity.png")
        written.append(out / "fig_sensitivity.png")
    print("wrote " + ", ".join(map(str, written)))
    return written


if __name__ == "__main__":
    cli.run(main, Args)
