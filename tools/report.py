"""Turn the training logs under runs/ into the paper's tables, recovery metrics and figures, offline.

    python tools/report.py                                   # reads runs/, writes results/
    python tools/report.py --include "gridworld__*" --out-dir results/grid

Reads every runs/<run_name>/ (config.json, eval.jsonl, summary.json; the logging contract) and writes
  table1.md/.csv    grid-world: each agent's greedy reward and the sum, before/after the malfunction
  table2.md/.csv    Ant: episode return, the paper's 4x "team reward" and origin distance, before/after
  recovery.md/.csv  drop at the malfunction, episodes to recover, post-malfunction area under the curve
  paired.md/.csv    where a method has fewer than 5 seeds: per seed, method against method, paired by eval
  runs.csv          the per-run numbers behind every mean (for auditing)
  fig_gridworld_curves.png, fig_ant_curves.png, fig_ant_trajectories.png
with the paper's numbers side by side. Every "±" is a 95% Student-t confidence interval over seeds:
t_{0.975, n-1} * s / sqrt(n) (s: sample standard deviation, n: number of seeds).

Definitions (per run, on the greedy "eval" rows' team_return; then mean ± CI over seeds):
  drop        = last eval before the malfunction - first eval after it (positive: return lost).
  final level = mean of the last --final-k eval rows (all after the malfunction).
  recovery    = episodes from the malfunction episode to the first eval row, at or after the
                post-malfunction minimum "low", that reaches low + f * (final - low), f = 0.9.
                Measuring the way back from the low point (not "90% of final") keeps the metric
                meaningful when returns are negative. It is relative: a method that settles on a
                poor level "recovers" quickly to it, so read it next to the final level. NaN (not
                recovered; the table counts such runs) if no eval from the minimum on reaches it.
  AUC/episode = trapezoidal area under the post-malfunction eval curve divided by the episodes it
                spans: the time-averaged post-malfunction return.
Runs without summary.json (unfinished or killed) are skipped with a warning. A truncated last line of
eval.jsonl (a run killed mid-write) is ignored with a warning; the rest of the log is used. Runs of one
method with different budgets (total_episodes, malfunction_episode) are refused (exit 2, naming the
runs); select one budget with --include.
"""

from __future__ import annotations

import csv
import fnmatch
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro
from scipy import stats


@dataclass
class Args:
    runs_dir: str = "runs"
    """folder holding one sub-folder per run (config.json, eval.jsonl, summary.json)"""
    out_dir: str | None = None
    """folder the tables (Markdown and CSV) and figures (PNG) are written to (default: results/, which
    holds the committed tables: refused there unless given explicitly or with --force)"""
    force: bool = False
    """if toggled, overwrite the tables in the default --out-dir results/"""
    include: list[str] = field(default_factory=lambda: ["*"])
    """use only runs whose folder name matches one of these glob patterns, e.g. "gridworld__*" """
    final_k: int = 10
    """the final level of a learning curve is the mean of its last FINAL_K eval rows"""
    recovery_fraction: float = 0.9
    """recovered = the greedy team return first reaches this fraction of the post-malfunction optimum"""
    gridworld_optimum_after: float = 22.0
    """the grid-world's best team return after the malfunction (22: the rescue, with push reward 1)"""
    drop_window: int = 500
    """drop = mean eval over this many episodes before the malfunction - lowest eval this many after"""
    figures: bool = True
    """draw the PNG figures (--no-figures: tables only)"""
    dpi: int = 100
    """resolution of the PNG figures"""


METHOD_ORDER = ("IDQN", "VDN", "CA-VDN", "IQF", "MQF", "CA-MQF", "MADDPG")
GRID_METHODS = ("IDQN", "VDN", "CA-VDN")
ANT_METHODS = ("IQF", "MQF", "CA-MQF", "MADDPG")
GRID_AGENTS = ("blue", "red", "orange", "green")
PAPER_ANT_AGENTS = 4  # the paper's "team reward" is the shared episode return summed over 4 agents
CI_NOTE = (
    "± = 95% CI over seeds, Student-t: t<sub>0.975,n−1</sub>·s/√n; with fewer than 5 seeds the per-seed "
    "values instead (a t-interval on 3 values, or on outcomes that fall into two clusters, says little)."
)

# The paper's tables as printed (mean±95% CI). Table I: 10 runs; columns IDQN, VDN, CA-VDN before the
# malfunction, then the same after it. Table II: 3 runs; "team reward" (4x the shared episode return)
# and origin distance (m), before then after.
PAPER_TABLE1_TEXT = """
blue    6.00±0.00   5.80±0.25  5.50±0.64   6.00±2.37  -74.20±18.14   6.90±0.19
red     6.00±0.00   5.50±0.50  5.70±0.40  -2.40±12.36 -63.60±20.26   9.90±0.19
orange  6.00±0.00   5.20±0.67  5.40±0.79   8.10±7.39  -66.50±21.47   9.70±0.40
green   6.00±0.00   5.70±0.40  5.60±0.74 -12.70±6.45  -35.70±28.60  10.50±0.93
sum    24.00±0.00  22.20±1.64 22.20±2.38  -1.00±22.59 -240.00±72.87 37.00±1.49
"""
PAPER_TABLE2_TEXT = """
IQF     568.86±16.06  10.37±0.33  369.95±204.02  8.81±1.65
MADDPG  296.24±15.64  13.81±0.25  340.23±20.02  11.37±0.40
CA-MQF  724.38±19.16  13.20±0.43  768.02±14.55  12.80±0.14
"""


def parse_paper(text: str) -> dict[str, list[tuple[float, float]]]:
    rows = (line.split() for line in text.strip().splitlines())
    return {r[0]: [tuple(map(float, cell.split("±"))) for cell in r[1:]] for r in rows}


_T1, _T2 = parse_paper(PAPER_TABLE1_TEXT), parse_paper(PAPER_TABLE2_TEXT)
PAPER_TABLE1 = {  # [phase][method][agent or "sum"] = (mean, ci)
    phase: {m: {agent: cells[3 * p + i] for agent, cells in _T1.items()} for i, m in enumerate(GRID_METHODS)}
    for p, phase in enumerate(("before", "after"))
}
PAPER_TABLE2 = {  # [phase][method] = ((team reward, ci), (origin distance, ci))
    phase: {m: (cells[2 * p], cells[2 * p + 1]) for m, cells in _T2.items()}
    for p, phase in enumerate(("before", "after"))
}


# ---------------------------------------------------------------- statistics
def t_cdf(t: float, df: int) -> float:
    """Student-t CDF for an integer df >= 1, exact (Abramowitz & Stegun 26.7.3-4: finite series in theta)."""
    if df < 1 or int(df) != df:
        raise ValueError(f"t_cdf needs an integer df >= 1, got {df}")
    theta = math.atan(abs(t) / math.sqrt(df))
    s, c2 = math.sin(theta), math.cos(theta) ** 2
    if df % 2 == 1:  # odd: (2/pi) (theta + sin cos (1 + 2/3 cos^2 + 2*4/(3*5) cos^4 + ...))
        term, total = 1.0, 1.0 if df > 1 else 0.0
        for k in range(1, (df - 1) // 2):
            term *= c2 * (2 * k) / (2 * k + 1)
            total += term
        a = 2 / math.pi * (theta + s * math.cos(theta) * total)
    else:  # even: sin (1 + 1/2 cos^2 + 1*3/(2*4) cos^4 + ...)
        term, total = 1.0, 1.0
        for k in range(1, df // 2):
            term *= c2 * (2 * k - 1) / (2 * k)
            total += term
        a = s * total
    return 0.5 + math.copysign(0.5 * a, t)


def t_quantile(p: float, df: int) -> float:
    """Inverse of t_cdf by bisection (no scipy needed); e.g. t_quantile(0.975, 9) = 2.2622."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"t_quantile needs 0 < p < 1, got {p}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if t_cdf(mid, df) < p else (lo, mid)
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def mean_ci(values, level: float = 0.95, axis: int = 0):
    """Mean and Student-t CI half-width over `axis` (seeds); the half-width is NaN for fewer than 2 values."""
    x = np.asarray(values, dtype=float)
    n = x.shape[axis] if x.ndim else 1
    if n == 0:
        return np.nan, np.nan, 0
    mean = x.mean(axis=axis)
    if n < 2:
        return mean, np.full_like(mean, np.nan), n
    half = t_quantile(0.5 + level / 2, n - 1) * x.std(axis=axis, ddof=1) / math.sqrt(n)
    return mean, half, n


def wilson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate k/n (sensible at k = 0 or n, unlike p ± z sqrt(p(1-p)/n))."""
    if n == 0:
        return math.nan, math.nan
    z, p = float(stats.norm.ppf(0.5 + level / 2)), k / n
    centre, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, (centre - half) / (1 + z * z / n)), min(1.0, (centre + half) / (1 + z * z / n))


def censored_quantiles(times, qs=(0.25, 0.5, 0.75)) -> list[float]:
    """Quantiles of event times where NaN means the event never came (censored at the run's end): such
    runs count as later than any observed time, so a quantile beyond the observed share is inf."""
    x = np.sort([t if np.isfinite(t) else math.inf for t in np.asarray(times, dtype=float)])
    return [float(np.quantile(x, q, method="inverted_cdf")) if len(x) else math.nan for q in qs]


def iqm(x) -> float:
    """Interquartile mean: the mean of the middle 50% of the values (Agarwal et al., 2021)."""
    return float(stats.trim_mean(np.asarray(x, dtype=float), 0.25))


def bootstrap_ci(samples: tuple, statistic, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap CI over runs (one stratum per table: the runs of one method and env)."""
    if min(len(s) for s in samples) < 2:
        return math.nan, math.nan
    res = stats.bootstrap(samples, statistic, n_resamples=10_000, confidence_level=level, method="percentile",
                          vectorized=False, rng=np.random.default_rng(0))  # fmt: skip
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def block_length(x) -> int:
    """Block length for the block bootstrap of a mean: Carlstein's (1986) AR(1) plug-in,
    L = (2ρ / (1 − ρ²))^(2/3) · n^(1/3) rounded up, with ρ the lag-1 sample autocorrelation; 1 (the
    plain bootstrap) where ρ ≤ 0, at most n // 2 so that a resample mixes at least two blocks."""
    x = np.asarray(x, dtype=float)
    n, dev = len(x), x - x.mean()
    den = float(dev @ dev)
    rho = float(dev[:-1] @ dev[1:]) / den if n > 1 and den > 0 else 0.0
    if rho <= 0:
        return 1
    rho = min(rho, 0.99)
    return int(max(1, min(n // 2, math.ceil((2 * rho / (1 - rho**2)) ** (2 / 3) * n ** (1 / 3)))))


def block_bootstrap_ci(x, level: float = 0.95, n_resamples: int = 10_000) -> tuple[float, float, int]:
    """Circular block bootstrap CI of the mean of a series whose successive values are correlated (one
    run's evals): resample runs of L successive values, L from `block_length`, so that a resample keeps the
    series' autocorrelation and its mean varies as much as the series' does. Returns (low, high, L)."""
    x = np.asarray(x, dtype=float)
    n = len(x)
    if n < 2:
        return math.nan, math.nan, 1
    length = block_length(x)
    starts = np.random.default_rng(0).integers(0, n, size=(n_resamples, math.ceil(n / length)))
    idx = ((starts[:, :, None] + np.arange(length)) % n).reshape(n_resamples, -1)[:, :n]
    means = x[idx].mean(axis=1)
    alpha = (1 - level) / 2
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1 - alpha)), length


def compare_two(a, b, statistic=np.mean) -> dict:
    """A against B: the difference of the statistic, its bootstrap CI, and the two-sided Mann-Whitney U
    test's p (ranks, so censored times, inf, count as the latest)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    a, b = np.where(np.isnan(a), math.inf, a), np.where(np.isnan(b), math.inf, b)
    if len(a) == 0 or len(b) == 0:
        return {"diff": math.nan, "lo": math.nan, "hi": math.nan, "p": math.nan}
    diff = float(statistic(a) - statistic(b))
    lo, hi = bootstrap_ci((a, b), lambda x, y: statistic(x) - statistic(y))
    p = float(stats.mannwhitneyu(a, b, alternative="two-sided").pvalue) if len(a) > 1 and len(b) > 1 else math.nan
    return {"diff": diff, "lo": lo, "hi": hi, "p": p}


# ---------------------------------------------------------------- recovery metrics
def recovery_metrics(
    rows: list[dict], malfunction_episode: float, final_k: int = 10, target: float | None = None,
    drop_window: float = 500, agent: str | None = None,
) -> dict:  # fmt: skip
    """Recovery of one run from its "eval" rows (see the module docstring for the definitions).

    Returns drop, final, episodes_to_target (NaN if target is None or never reached), auc_per_episode,
    and, with `agent` (the malfunctioning one, on logs with per-agent "consumed" flags), first_rescue
    (episodes from the malfunction to the first eval where it consumed a resource; NaN: never) and
    rescue_share (the share of post-malfunction evals where it did). `agent` may instead be (failed agents,
    episode of the last failure): then both count from the last failure and need every failed agent
    rescued. NaN where a phase has no rows.
    """
    rows = sorted((r for r in rows if r.get("kind", "eval") == "eval"), key=lambda r: r["episode"])
    before = [r for r in rows if r.get("phase") == "before"]
    after = [r for r in rows if r.get("phase") == "after"]
    keys = ("drop", "final", "episodes_to_target", "auc_per_episode", "first_rescue", "rescue_share")
    out = dict.fromkeys(keys, math.nan)
    if not after:
        return out
    ep = np.array([r["episode"] for r in after], dtype=float)
    ret = np.array([_num(r.get("team_return")) for r in after])
    if before:
        level = [_num(r.get("team_return")) for r in before if r["episode"] > malfunction_episode - drop_window]
        low = ret[ep <= malfunction_episode + drop_window]
        if low.size:
            out["drop"] = float(np.mean(level or [_num(before[-1].get("team_return"))]) - np.min(low))
    out["final"] = float(np.nanmean(ret[-final_k:]))
    if target is not None:
        reached = np.flatnonzero(ret >= target - 1e-9 * max(1.0, abs(target)))
        if reached.size:
            out["episodes_to_target"] = float(ep[reached[0]] - malfunction_episode)
    span = ep[-1] - ep[0]
    out["auc_per_episode"] = float(ret[0] if span == 0 else np.sum(np.diff(ep) * (ret[1:] + ret[:-1]) / 2) / span)
    if agent is not None and all(isinstance(r.get("consumed"), dict) for r in after):
        agents, since = ([agent], malfunction_episode) if isinstance(agent, str) else agent
        late = np.array([r["episode"] > since for r in after])  # several failures: after the last one
        rescued = np.array([all(r["consumed"].get(a) for a in agents) for r in after])[late]
        out["rescue_share"] = float(rescued.mean()) if rescued.size else math.nan
        if rescued.any():
            out["first_rescue"] = float(ep[late][np.argmax(rescued)] - since)
    return out


# ---------------------------------------------------------------- reading the logs
@dataclass
class Run:
    """A complete run: its folder name, config.json, summary.json and eval.jsonl rows."""

    name: str
    config: dict
    summary: dict
    rows: list[dict]

    @property
    def method(self) -> str:
        return str(self.summary.get("method") or self.config.get("method", "?"))

    @property
    def env_id(self) -> str:
        return str(self.summary.get("env_id") or self.config.get("env_id", "?"))

    @property
    def seed(self):
        return self.summary.get("seed", self.config.get("seed"))

    @property
    def budget(self) -> tuple:
        return (self.summary.get("total_episodes"), self.summary.get("malfunction_episode"))

    @property
    def agents(self) -> list[str]:
        return list(self.config.get("agents") or self.summary["before"].get("returns", {}))

    @property
    def evals(self) -> list[dict]:
        return [r for r in self.rows if r.get("kind") == "eval"]

    @property
    def malfunction_agent(self) -> str | None:
        return self.config.get("malfunction_agent")

    @property
    def rescue_target(self):
        """recovery_metrics' `agent`: the failed agent, or (all failed agents, the last failure's episode)."""
        later = self.config.get("later_malfunctions") or []
        return (self.failed_agents, int(later[-1].partition("@")[2])) if later else self.malfunction_agent

    @property
    def failed_agents(self) -> list[str]:
        """Every agent that fails in the run: the first, then those of --later-malfunctions (AGENT@EPISODE)."""
        later = [item.partition("@")[0] for item in self.config.get("later_malfunctions") or []]
        return [a for a in [self.malfunction_agent, *later] if a and a != "none"]


def _num(x) -> float:
    return math.nan if x is None else float(x)


def read_jsonl(path: Path, warn) -> list[dict]:
    """Rows of a JSONL log; an unparsable last line (killed mid-write) is dropped with a warning."""
    lines = path.read_text(errors="replace").splitlines()
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            where = "last line" if i == len(lines) - 1 else f"line {i + 1}"
            warn(f"{path}: {where} is not complete JSON (killed mid-write?); ignored, {len(rows)} rows read so far")
    return rows


def out_of_order(rows: list[dict]) -> str:
    """'' for a log whose episodes only move forward (an eval and a test may share one); else what is
    wrong, e.g. 'episode 200 after episode 400' or 'two eval rows at episode 200'."""
    last, seen = -1, set()
    for r in rows:
        episode, kind = r.get("episode", -1), r.get("kind")
        if episode < last:
            return f"episode {episode} after episode {last}"
        if (kind, episode) in seen:
            return f"two {kind} rows at episode {episode}"
        last = episode
        seen.add((kind, episode))
    return ""


def load_runs(runs_dir: Path, include: list[str], warn) -> tuple[list[Run], list[str]]:
    """(complete runs, names of incomplete ones). Raises ValueError if there are no run logs at all."""
    if not runs_dir.is_dir():
        raise ValueError(f"no run logs: {runs_dir}/ does not exist")
    logs = ("config.json", "eval.jsonl", "summary.json")
    dirs = [d for d in sorted(runs_dir.iterdir()) if d.is_dir() and any((d / f).is_file() for f in logs)]
    dirs = [d for d in dirs if any(fnmatch.fnmatch(d.name, p) for p in include)]
    if not dirs:
        raise ValueError(f"no run logs (config.json, eval.jsonl, summary.json) under {runs_dir}/ matching {include}")
    runs, incomplete = [], []
    for d in dirs:
        try:
            config = json.loads((d / "config.json").read_text()) if (d / "config.json").is_file() else {}
            summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").is_file() else None
        except json.JSONDecodeError as e:
            warn(f"{d}: unreadable JSON ({e}); run skipped")
            incomplete.append(d.name)
            continue
        rows = read_jsonl(d / "eval.jsonl", warn) if (d / "eval.jsonl").is_file() else []
        if disorder := out_of_order(rows):
            warn(f"{d}: eval.jsonl has {disorder} (two writers to one run folder?); run skipped")
            incomplete.append(d.name)
            continue
        if summary is None or not all(isinstance(summary.get(p), dict) for p in ("before", "after")):
            last = rows[-1]["episode"] if rows else 0
            warn(
                f"{d}: incomplete (no summary.json with before/after test rows; eval log reaches episode {last}); skipped"
            )
            incomplete.append(d.name)
            continue
        runs.append(Run(d.name, config, summary, rows))
    return runs, incomplete


def group_runs(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    """{(env_id, method): runs}, in the paper's method order; ValueError if one group mixes budgets."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for r in sorted(runs, key=lambda r: (r.seed is None, r.seed if isinstance(r.seed, int) else 0, r.name)):
        groups.setdefault((r.env_id, r.method), []).append(r)
    for (env_id, method), rs in groups.items():
        budgets = {}
        for r in rs:
            budgets.setdefault(r.budget, []).append(r.name)
        if len(budgets) > 1:
            detail = "; ".join(f"{t} episodes, malfunction at {m}: {', '.join(n)}" for (t, m), n in budgets.items())
            raise ValueError(f"mixed budgets for {method} on {env_id} ({detail}); select one with --include")
    rank = {m: i for i, m in enumerate(METHOD_ORDER)}

    def order(item):  # grid-world first, then the paper's method order
        (env_id, method), _ = item
        return (env_id != "gridworld", env_id, rank.get(method, len(rank)), method)

    return dict(sorted(groups.items(), key=order))


# ---------------------------------------------------------------- tables
def fmt(mean, half, n) -> str:
    if n == 0 or not np.isfinite(mean):
        return "—"
    return f"{mean:.2f} (n=1)" if n < 2 else f"{mean:.2f} ± {half:.2f}"


PER_SEED_BELOW = 5  # fewer seeds than this: the values themselves, not an interval


def cell(values, scale: float = 1.0) -> str:
    """mean ± 95% t-CI for n >= 5 seeds; the per-seed values (in seed order) below that."""
    values = [scale * v for v in values if np.isfinite(v)]
    if 1 < len(values) < PER_SEED_BELOW:
        return " / ".join(f"{v:.2f}" for v in values) + " (per seed)"
    return fmt(*mean_ci(values))


def rate(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return "—" if n == 0 else f"{k}/{n} [{lo:.2f}, {hi:.2f}]"


def episodes_text(times) -> str:
    """Median [IQR] of censored event times, 'not reached' for an infinite quantile, and how many never."""
    if not len(times):
        return "—"
    q1, med, q3 = (("not reached" if math.isinf(q) else f"{q:.0f}") for q in censored_quantiles(times))
    never = int(np.sum(~np.isfinite(np.asarray(times, dtype=float))))
    return f"{med} [{q1}, {q3}]" + (f" ({never} of {len(times)} never)" if never else "")


def fmt_paper(v) -> str:
    return "—" if v is None else f"{v[0]:.2f} ± {v[1]:.2f}"


def seeds_text(rs: list[Run]) -> str:
    seeds = sorted(r.seed for r in rs if r.seed is not None)
    if seeds and seeds == list(range(seeds[0], seeds[0] + len(seeds))) and len(seeds) > 2:
        return f"{seeds[0]}–{seeds[-1]}"
    return ", ".join(map(str, seeds))


def protocol_text(groups: dict) -> str:
    """Seeds and budget of each method, methods that share them named together (the provenance)."""
    shared: dict[str, list[str]] = {}
    for (_, m), rs in groups.items():
        total, malfunction = rs[0].budget
        word = "seed" if len(rs) == 1 else "seeds"
        key = f"{word} {seeds_text(rs)} (n={len(rs)}), {total} episodes, malfunction at episode {malfunction}"
        shared.setdefault(key, []).append(m)
    parts = [f"{', '.join(ms)}: {key}" for key, ms in shared.items()]
    return "Our runs — " + "; ".join(parts) + "." if parts else "Our runs — none found."


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(map(str, r)) + " |" for r in rows])


def write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows([[f"{v:.6g}" if isinstance(v, float) else v for v in r] for r in rows])


def table1(groups: dict) -> tuple[str, list[str], list[list]]:
    """Grid-world: each agent's greedy test reward and the sum, before/after, ours vs the paper."""
    grid = {m: rs for (env, m), rs in groups.items() if env == "gridworld"}
    methods = list(GRID_METHODS) + [m for m in grid if m not in GRID_METHODS]
    agents = next((rs[0].agents for rs in grid.values()), list(GRID_AGENTS))
    header = ["Phase", "Agent"] + [f"{m} {w}" for m in methods for w in ("(ours)", "(paper)")]
    rows, csv_rows = [], []
    for phase in ("before", "after"):
        for agent in [*agents, "sum"]:
            row = [phase.capitalize() if agent == agents[0] else "", agent.capitalize()]
            for m in methods:
                rs = grid.get(m, [])
                key = (lambda t: t["team_return"]) if agent == "sum" else (lambda t, a=agent: t["returns"][a])
                values = [_num(key(r.summary[phase])) for r in rs]
                mean, half, n = mean_ci(values)
                paper = PAPER_TABLE1[phase].get(m, {}).get(agent)
                row += [cell(values), fmt_paper(paper)]
                csv_rows.append([phase, agent, m, n, mean, half, *(paper or ("", ""))])
            rows.append(row)
    md = "\n\n".join(
        [
            "**Table I (grid-world): each agent's greedy test reward and their sum, before and after the "
            "green agent's malfunction.**",
            md_table(header, rows),
            f"{CI_NOTE} Values: the greedy test episode right before the malfunction and at the end of "
            f"training (the runs' summary.json). {protocol_text({k: v for k, v in groups.items() if k[0] == 'gridworld'})} "
            "Paper: its Table I (ten runs, 95% CI of unstated type).",
        ]
    )
    return md, ["phase", "agent", "method", "n", "mean", "ci95_t", "paper_mean", "paper_ci95"], csv_rows


def table2(groups: dict) -> tuple[str, list[str], list[list]]:
    """Ant: plain episode return, the paper's 4x team reward and origin distance, before/after."""
    ant = {k: rs for k, rs in groups.items() if k[0] != "gridworld"}
    env_ids = sorted({env for env, _ in ant})
    keys = [(env, m) for env in (env_ids or ["Ant-4x2"]) for m in ANT_METHODS]
    keys += [k for k in ant if k not in keys]
    header = "Method|Phase|n|Episode return (ours)|Paper ÷ 4|Team reward 4× (ours)|Team reward (paper)"
    header = (header + "|Origin distance m (ours)|Origin distance (paper)").split("|")
    rows, csv_rows = [], []
    for env, m in keys:
        rs = ant.get((env, m), [])
        scale = len(rs[0].agents) if rs and rs[0].agents else PAPER_ANT_AGENTS
        label = m if len(env_ids) <= 1 else f"{m} [{env}]"
        for phase in ("before", "after"):
            rets = [_num(r.summary[phase]["team_return"]) for r in rs]
            dists = [_num(r.summary[phase].get("origin_distance")) for r in rs]
            ret, half, n = mean_ci(rets)
            dist, dhalf, _ = mean_ci(dists)
            p_ret, p_dist = PAPER_TABLE2[phase].get(m, (None, None))
            p_plain = None if p_ret is None else (p_ret[0] / PAPER_ANT_AGENTS, p_ret[1] / PAPER_ANT_AGENTS)
            cells = [cell(rets), fmt_paper(p_plain), cell(rets, scale), fmt_paper(p_ret)]
            rows.append([label if phase == "before" else "", phase, n, *cells, cell(dists), fmt_paper(p_dist)])
            ours = [ret, half, scale * ret, scale * half, dist, dhalf]
            csv_rows.append([m, env, phase, n, *ours, *(p_ret or ("", "")), *(p_dist or ("", ""))])
    md = "\n\n".join(
        [
            "**Table II (Ant): team return and origin distance, before and after the leg malfunction.**",
            md_table(header, rows),
            f"{CI_NOTE} Episode return: the plain shared reward summed over one episode, averaged over "
            "each run's test episodes. Team reward 4×: the paper's scale (the authors summed the identical "
            "team reward over the four agents), i.e. n_agents × episode return. Origin distance: the "
            f"torso's final distance from the origin. {protocol_text(ant)} Paper: its Table II (three runs, "
            "10000 test episodes after 60000 training episodes, malfunction at 30000).",
        ]
    )
    cols = "method env_id phase n episode_return episode_return_ci95_t team_reward_4x team_reward_4x_ci95_t"
    cols += " origin_distance origin_distance_ci95_t paper_team_reward_4x paper_team_reward_ci95"
    cols = (cols + " paper_origin_distance paper_origin_distance_ci95").split()
    return md, cols, csv_rows


RECOVERY_KEYS = ("drop", "final", "episodes_to_target", "auc_per_episode", "first_rescue", "rescue_share")


def target_of(env_id: str, args_target: float, fraction: float) -> float | None:
    """The absolute recovery threshold: a fraction of the post-malfunction optimum, where one is known."""
    return fraction * args_target if env_id == "gridworld" else None


def per_run_metrics(rs: list[Run], opts: dict) -> list[dict]:
    return [recovery_metrics(r.evals, r.budget[1], opts["final_k"], target_of(r.env_id, opts["optimum"],
            opts["fraction"]), opts["drop_window"], r.rescue_target) for r in rs]  # fmt: skip


def recovery_table(groups: dict, opts: dict) -> tuple[str, list[str], list[list]]:
    frac, optimum, window = opts["fraction"], opts["optimum"], opts["drop_window"]
    header = ["Method", "Env", "n", f"Drop (window {window})", f"Final level (last {opts['final_k']} evals)"]
    header += [f"Episodes to {frac:g} × optimum: median [IQR]", "Post-malfunction AUC / episode"]
    rows, csv_rows = [], []
    for (env, m), rs in groups.items():
        per_run = per_run_metrics(rs, opts)
        col = {k: [p[k] for p in per_run] for k in RECOVERY_KEYS}
        to_target = episodes_text(col["episodes_to_target"]) if env == "gridworld" else "— (no known optimum)"
        rows.append([m, env, len(rs), cell(col["drop"]), cell(col["final"]), to_target, cell(col["auc_per_episode"])])
        stats_ = [mean_ci([v for v in col[k] if np.isfinite(v)]) for k in ("drop", "final", "auc_per_episode")]
        med = censored_quantiles(col["episodes_to_target"])[1] if env == "gridworld" else math.nan
        csv_rows.append([m, env, len(rs), *(v for st in stats_ for v in st[:2]), med])
    md = "\n\n".join(
        [
            "**Recovery after the malfunction (greedy eval team return; not reported in the paper).**",
            md_table(header, rows),
            f"{CI_NOTE} Drop: the mean eval over the {window} episodes before the malfunction minus the lowest "
            f"eval in the {window} episodes after it (positive = return lost). Final level: mean of the last "
            f"{opts['final_k']} eval rows. Episodes to target: from the malfunction to the first eval whose team "
            f"return reaches {frac:g} × the post-malfunction optimum ({optimum:g} on the grid-world, so "
            f"{frac * optimum:g}); runs that never reach it are censored (counted as later than any run "
            "that did), and the median is 'not reached' when fewer than half did. AUC / episode: the "
            "trapezoidal area under the post-malfunction eval curve divided by the episodes it spans. "
            f"{protocol_text(groups)}",
        ]
    )
    cols = ["method", "env_id", "n", "drop", "drop_ci95_t", "final", "final_ci95_t", "auc_per_episode",
            "auc_per_episode_ci95_t", "episodes_to_target_median"]  # fmt: skip
    return md, cols, csv_rows


def rescue_table(groups: dict, opts: dict) -> tuple[str, list[str], list[list]]:
    """Grid-world success rates (Wilson), time to the first rescue (censored), share of rescued evals."""
    optimum = opts["optimum"]
    header = [
        "Method",
        "n",
        "Failed agent rescued at the end",
        f"Team at the optimum ({optimum:g}) at the end",
    ]
    header += [
        "Episodes to the first rescue: median [IQR]",
        "Share of post-malfunction evals with the rescue",
    ]
    rows, csv_rows = [], []
    for (env, m), rs in groups.items():
        if env != "gridworld":
            continue
        per_run = per_run_metrics(rs, opts)
        rescued = sum(all(r.summary["after"].get("consumed", {}).get(a) for a in r.failed_agents) for r in rs)
        optimal = sum(_num(r.summary["after"]["team_return"]) >= optimum - 1e-9 for r in rs)
        first = [p["first_rescue"] for p in per_run]
        share = [p["rescue_share"] for p in per_run]
        lo, hi = bootstrap_ci((np.asarray(share),), np.mean) if len(share) >= PER_SEED_BELOW else (math.nan,) * 2
        share_text = cell(share) if len(share) < PER_SEED_BELOW else f"{np.mean(share):.2f} [{lo:.2f}, {hi:.2f}]"
        rows.append([m, len(rs), rate(rescued, len(rs)), rate(optimal, len(rs)), episodes_text(first), share_text])
        q1, med, q3 = censored_quantiles(first)
        csv_rows.append([m, len(rs), rescued, *wilson(rescued, len(rs)), optimal, *wilson(optimal, len(rs)),
                         med, q1, q3, int(np.sum(~np.isfinite(first))), float(np.mean(share)), lo, hi])  # fmt: skip
    md = "\n\n".join(
        [
            "**The rescue (grid-world): how often, and how soon, the failed agent is brought to a resource.**",
            md_table(header, rows),
            "Rescued: the failed agent (with several failures: every one) consumed a resource in the run's final "
            "greedy test episode; optimum: the "
            "team return of that episode reached the post-malfunction optimum. Rates k/n with 95% Wilson "
            "intervals. First rescue: episodes from the malfunction (with several: the last) to the first greedy "
            "eval in which the failed agent (every one) consumed a resource; runs that never did are censored "
            "(counted as later than every run that did). Share: the fraction of a run's evals after that "
            "malfunction with the rescue, mean over runs with a "
            f"95% percentile-bootstrap CI over runs. {protocol_text({k: v for k, v in groups.items() if k[0] == 'gridworld'})}",
        ]
    )
    cols = ["method", "n", "rescued", "rescued_lo", "rescued_hi", "optimal", "optimal_lo", "optimal_hi",
            "first_rescue_median", "first_rescue_q1", "first_rescue_q3", "never_rescued", "rescue_share",
            "rescue_share_lo", "rescue_share_hi"]  # fmt: skip
    return md, cols, csv_rows


PAIRS = {"gridworld": [("CA-VDN", "VDN"), ("CA-VDN", "IDQN"), ("VDN", "IDQN")],
         "ant": [("CA-MQF", "MQF"), ("CA-MQF", "IQF"), ("CA-MQF", "MADDPG")]}  # fmt: skip


def comparison_table(groups: dict, opts: dict) -> tuple[str, list[str], list[list]]:
    """Method A against method B on each env: difference, bootstrap CI and Mann-Whitney p per metric."""
    header = ["A vs B", "Env", "n (A, B)", "Metric", "A − B", "95% bootstrap CI", "Mann–Whitney p"]
    metrics = [("auc_per_episode", "post-malfunction AUC / episode", np.mean),
               ("final", "final level", np.mean),
               ("first_rescue", "episodes to the first rescue (median)", np.median),
               ("rescue_share", "share of evals with the rescue", np.mean)]  # fmt: skip
    rows, csv_rows = [], []
    envs = sorted({env for env, _ in groups})
    for env in envs:
        per_method = {m: per_run_metrics(rs, opts) for (e, m), rs in groups.items() if e == env}
        for a, b in PAIRS["gridworld" if env == "gridworld" else "ant"]:
            if a not in per_method or b not in per_method:
                continue
            for key, label, statistic in metrics:
                va, vb = [p[key] for p in per_method[a]], [p[key] for p in per_method[b]]
                if key in ("first_rescue", "rescue_share") and env != "gridworld":
                    continue
                if key != "first_rescue":
                    va, vb = [v for v in va if np.isfinite(v)], [v for v in vb if np.isfinite(v)]
                c = compare_two(va, vb, statistic)
                ci = "—" if not np.isfinite(c["lo"]) else f"[{c['lo']:.2f}, {c['hi']:.2f}]"
                if len(va) < PER_SEED_BELOW or len(vb) < PER_SEED_BELOW:
                    ci = "— (fewer than 5 seeds)"
                p = "—" if not np.isfinite(c["p"]) else f"{c['p']:.3f}"
                rows.append([f"{a} vs {b}", env, f"{len(va)}, {len(vb)}", label, f"{c['diff']:.2f}", ci, p])
                csv_rows.append([a, b, env, len(va), len(vb), key, c["diff"], c["lo"], c["hi"], c["p"]])
    md = "\n\n".join(
        [
            "**Method against method: the difference, its bootstrap CI and a rank test.**",
            md_table(header, rows),
            "A − B: the difference of the means (of the medians for the episodes to the first rescue, where a run "
            "that never rescued counts as infinitely late: an infinite difference means more than half of one "
            "method's runs never did). CI: 95% percentile bootstrap, resampling each method's runs separately "
            "(10000 resamples, seed 0). p: two-sided Mann–Whitney U test on the per-run values (ranks, so a "
            "never-rescued run is the latest). Per-run values are those of the recovery and rescue tables.",
        ]
    )
    cols = ["a", "b", "env_id", "n_a", "n_b", "metric", "diff", "ci_lo", "ci_hi", "mannwhitney_p"]
    return md, cols, csv_rows


def paired_by_eval(a: Run, b: Run, key: str) -> dict:
    """Two runs of one seed (B's pre-malfunction training shared, as a branch shares it): A - B at every
    post-malfunction eval episode both logged, its mean, the percentile bootstrap CI over those evals (as if
    independent), the block bootstrap CI (keeping their autocorrelation) and the Wilcoxon signed-rank p; and
    the difference of the final greedy tests."""
    after_a = {r["episode"]: r[key] for r in a.evals if r.get("phase") == "after" and key in r}
    after_b = {r["episode"]: r[key] for r in b.evals if r.get("phase") == "after" and key in r}
    diff = np.array([after_a[e] - after_b[e] for e in sorted(set(after_a) & set(after_b))], dtype=float)
    tests = [(run.summary.get("after") or {}).get(key) for run in (a, b)]
    out = {"n": len(diff), "ahead": int((diff > 0).sum()), "mean": float(diff.mean()) if len(diff) else math.nan}
    out["lo"], out["hi"] = bootstrap_ci((diff,), np.mean) if len(diff) >= 2 else (math.nan, math.nan)
    out["block_lo"], out["block_hi"], out["block_len"] = block_bootstrap_ci(diff)
    out["p"] = float(stats.wilcoxon(diff).pvalue) if len(diff) >= 2 and np.any(diff) else math.nan
    out["test"] = tests[0] - tests[1] if None not in tests else math.nan
    return out


def paired_table(groups: dict) -> tuple[str, list[str], list[list]] | None:
    """Where a method has fewer than PER_SEED_BELOW seeds: per seed, A against B paired by eval episode after
    the malfunction (None: every method has enough seeds for the comparison table)."""
    header = ["A vs B", "Env", "Seed", "Metric", "final test A − B", "evals (A ahead)", "mean A − B over evals",
              "95% bootstrap CI", "Wilcoxon p", "95% block-bootstrap CI (block)"]  # fmt: skip
    rows, csv_rows = [], []
    for env in sorted({env for env, _ in groups}):
        by_method = {m: {r.seed: r for r in rs} for (e, m), rs in groups.items() if e == env}
        if all(len(runs) >= PER_SEED_BELOW for runs in by_method.values()):
            continue
        keys = ("team_return",) if env == "gridworld" else ("team_return", "origin_distance")
        for a, b in PAIRS["gridworld" if env == "gridworld" else "ant"]:
            for seed in sorted(set(by_method.get(a, {})) & set(by_method.get(b, {})), key=str):
                for key in keys:
                    c = paired_by_eval(by_method[a][seed], by_method[b][seed], key)
                    ci = "—" if not np.isfinite(c["lo"]) else f"[{c['lo']:.2f}, {c['hi']:.2f}]"
                    p = "—" if not np.isfinite(c["p"]) else f"{c['p']:.3f}"
                    block = "—" if not np.isfinite(c["block_lo"]) else (
                        f"[{c['block_lo']:.2f}, {c['block_hi']:.2f}] ({c['block_len']})")  # fmt: skip
                    rows.append([f"{a} vs {b}", env, str(seed), key, f"{c['test']:.2f}", f"{c['n']} ({c['ahead']})",
                                 f"{c['mean']:.2f}", ci, p, block])  # fmt: skip
                    csv_rows.append([a, b, env, seed, key, c["test"], c["n"], c["ahead"], c["mean"], c["lo"], c["hi"],
                                     c["p"], c["block_len"], c["block_lo"], c["block_hi"]])  # fmt: skip
    if not rows:
        return None
    md = "\n\n".join(
        [
            "**Per seed, method against method after the malfunction (too few seeds for an interval over seeds).**",
            md_table(header, rows),
            "Final test: the difference of the two runs' greedy tests at the end (their episodes' standard "
            "deviations are in the runs' logs). Evals: the post-malfunction eval episodes both runs logged, paired "
            "by episode; mean, 95% percentile bootstrap CI over those evals (10000 resamples, seed 0) and the "
            "two-sided Wilcoxon signed-rank p, both of which treat the evals as independent. Successive evals of "
            "one run are autocorrelated, which makes that CI and p too narrow; the block-bootstrap CI keeps the "
            "autocorrelation (circular blocks of the number of successive evals in brackets, from the lag-1 "
            "autocorrelation of the differences by Carlstein's AR(1) rule; 10000 resamples, seed 0) and is the "
            "one to read. Either says whether one seed's two curves can be told apart, not how the methods "
            "compare in general.",
        ]
    )
    cols = ["a", "b", "env_id", "seed", "metric", "final_test_diff", "n_evals", "a_ahead", "mean_diff", "ci_lo",
            "ci_hi", "wilcoxon_p", "block_len", "block_ci_lo", "block_ci_hi"]  # fmt: skip
    return md, cols, csv_rows


def aggregate_table(groups: dict, opts: dict) -> tuple[str, list[str], list[list]]:
    """IQM of each run's final level with a bootstrap CI (Agarwal et al., 2021), per method and env."""
    header = ["Method", "Env", "n", "IQM of the final level", "95% bootstrap CI", "Mean", "Median"]
    rows, csv_rows = [], []
    for (env, m), rs in groups.items():
        finals = np.array([p["final"] for p in per_run_metrics(rs, opts)], dtype=float)
        finals = finals[np.isfinite(finals)]
        if not finals.size:
            continue
        lo, hi = bootstrap_ci((finals,), iqm) if finals.size >= PER_SEED_BELOW else (math.nan, math.nan)
        ci = (
            f"[{lo:.2f}, {hi:.2f}]"
            if np.isfinite(lo)
            else "— (per seed: " + ", ".join(f"{v:.2f}" for v in finals) + ")"
        )
        rows.append(
            [
                m,
                env,
                finals.size,
                f"{iqm(finals):.2f}",
                ci,
                f"{finals.mean():.2f}",
                f"{np.median(finals):.2f}",
            ]
        )
        csv_rows.append([m, env, finals.size, iqm(finals), lo, hi, finals.mean(), float(np.median(finals))])
    md = "\n\n".join(
        [
            f"**Final level (mean of each run's last {opts['final_k']} evals): interquartile mean over runs.**",
            md_table(header, rows),
            "IQM: the mean of the middle 50% of the runs' values (robust to one outlying seed, less noisy than "
            "the median). CI: 95% percentile bootstrap over runs (10000 resamples, seed 0; each method and env "
            "is one stratum), shown from 5 runs on. The performance profile (fig_profiles.png) draws, for "
            "every threshold τ, the share of runs whose final level exceeds τ.",
        ]
    )
    return md, ["method", "env_id", "n", "iqm", "iqm_lo", "iqm_hi", "mean", "median"], csv_rows


def runs_rows(groups: dict, opts: dict) -> tuple[list[str], list[list]]:
    header = "run_name method env_id seed total_episodes malfunction_episode before_team_return after_team_return"
    header = header.split() + list(RECOVERY_KEYS)
    rows = []
    for rs in groups.values():
        for r, rec in zip(rs, per_run_metrics(rs, opts), strict=True):
            tests = [_num(r.summary[phase]["team_return"]) for phase in ("before", "after")]
            rows.append([r.name, r.method, r.env_id, r.seed, *r.budget, *tests, *(rec[k] for k in RECOVERY_KEYS)])
    return header, rows


# ---------------------------------------------------------------- figures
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
        ax.annotate("malfunction", (rs[0].budget[1], 1), xycoords=("data", "axes fraction"), xytext=(3, -12),
                    textcoords="offset points", fontsize=7)  # fmt: skip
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
    styles = ("-", "--", ":", "-.")  # one line style per seed, one colour per method
    for m, seed, phase, xy in paths:
        ax = axes[int(phase == "after")]
        ax.plot(xy[:, 0], xy[:, 1], color=METHOD_COLORS.get(m), ls=styles[(seed - 1) % len(styles)], lw=1.2,
                alpha=0.8, label=f"{m}, seed {seed}")  # fmt: skip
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
        ax.set(title=env, xlabel=f"τ (final level, last {opts['final_k']} evals)", ylabel="share of runs > τ",
               ylim=(-0.03, 1.03))  # fmt: skip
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


# ---------------------------------------------------------------- main
def report(args: Args) -> list[Path]:
    """Write every table and figure; returns the paths written. Raises ValueError on bad input."""
    if args.final_k < 1:
        raise ValueError(f"--final-k must be >= 1, got {args.final_k}")
    if not 0.0 < args.recovery_fraction <= 1.0:
        raise ValueError(f"--recovery-fraction must be in (0, 1], got {args.recovery_fraction}")

    def warn(msg):
        print(f"warning: {msg}", file=sys.stderr)

    runs, incomplete = load_runs(Path(args.runs_dir), args.include, warn)
    if not runs:
        raise ValueError(
            f"no complete runs (summary.json) under {args.runs_dir}/; {len(incomplete)} incomplete skipped"
        )
    groups = group_runs(runs)
    out = Path(args.out_dir or "results")
    held = [f for f in ("table1.md", "table2.md", "recovery.md", "runs.csv") if (out / f).exists()]
    if args.out_dir is None and held and not args.force:
        raise ValueError(f"{out}/ already holds tables ({', '.join(held)}); pass --out-dir {out} to overwrite "
                         "them, another --out-dir, or --force")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    written = []
    tables = {}  # a table only for the environments that have runs, so no empty table is written
    if any(env == "gridworld" for env, _ in groups):
        tables["table1"] = table1(groups)
    if any(env != "gridworld" for env, _ in groups):
        tables["table2"] = table2(groups)
    opts = {"final_k": args.final_k, "fraction": args.recovery_fraction, "optimum": args.gridworld_optimum_after,
            "drop_window": args.drop_window}  # fmt: skip
    tables["recovery"] = recovery_table(groups, opts)
    if any(env == "gridworld" for env, _ in groups):
        tables["rescue"] = rescue_table(groups, opts)
    tables["comparison"] = comparison_table(groups, opts)
    if (paired := paired_table(groups)) is not None:
        tables["paired"] = paired
    tables["aggregate"] = aggregate_table(groups, opts)
    for name, (md, header, rows) in tables.items():
        if incomplete:
            md += f"\n\nSkipped (incomplete, no summary.json): {', '.join(incomplete)}."
        (out / f"{name}.md").write_text(md + "\n")
        write_csv(out / f"{name}.csv", header, rows)
        written += [out / f"{name}.md", out / f"{name}.csv"]
        print(md + "\n")
    write_csv(out / "runs.csv", *runs_rows(groups, opts))
    written.append(out / "runs.csv")
    if args.figures:
        written += figures(groups, out, args.dpi, opts)
    print("wrote " + ", ".join(str(p) for p in written))
    return written


if __name__ == "__main__":
    try:
        report(tyro.cli(Args))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
