"""The statistics behind tools/report.py's tables: Student-t CIs (exact, no scipy needed for the t), Wilson
intervals, censored quantiles, the IQM, percentile and block bootstrap CIs, the two-method comparison, and the
recovery metrics of one run (drop, final level, episodes to target, AUC, the rescue); their definitions are in
tools/report.py's docstring."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats


def _num(x) -> float:
    return math.nan if x is None else float(x)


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
    res = stats.bootstrap(
        samples,
        statistic,
        n_resamples=10_000,
        confidence_level=level,
        method="percentile",
        vectorized=False,
        rng=np.random.default_rng(0),
    )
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
    rows: list[dict],
    malfunction_episode: float,
    final_k: int = 10,
    target: float | None = None,
    drop_window: float = 500,
    agent: str | None = None,
) -> dict:
    """Recovery of one run from its "eval" rows (see tools/report.py's docstring for the definitions).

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
