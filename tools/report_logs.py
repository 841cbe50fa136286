"""Reading the run logs for tools/report.py (and compare.py, sensitivity.py, curve_spread.py): the Run record,
the tolerant JSONL reader, the order check, loading a runs folder and grouping its runs by env and method.

A log that cannot be used is reported through `warn` and skipped, never raised on: an unparsable or non-object
line of eval.jsonl is dropped (the rest of the log is used); a run whose config.json or summary.json is not a
JSON object, whose eval.jsonl has a row without a numeric episode or rows out of order, or that has no
summary.json with its before/after tests, is skipped (load_runs returns its name among the incomplete ones).
"""

from __future__ import annotations

import fnmatch
import json
import math
from dataclasses import dataclass
from pathlib import Path

import logs  # tools/logs.py: eval.jsonl or its light form, eval.jsonl.xz

METHOD_ORDER = ("IDQN", "VDN", "CA-VDN", "IQF", "MQF", "CA-MQF", "MADDPG")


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


def json_type(value) -> str:
    """The JSON name of a parsed value's type: "object", "list", "string", "number", "boolean" or "null"."""
    if value is None or isinstance(value, bool):
        return "null" if value is None else "boolean"
    kinds = ((dict, "object"), (list, "list"), (str, "string"), (int | float, "number"))
    return next((name for kind, name in kinds if isinstance(value, kind)), type(value).__name__)


def read_jsonl(path: Path, warn) -> list[dict]:
    """Rows of a JSONL log; an unparsable last line (killed mid-write) is dropped with a warning, and so is
    a line that is JSON but not an object (a row is an object)."""
    lines = logs.read_text(path, errors="replace").splitlines()
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            where = "last line" if i == len(lines) - 1 else f"line {i + 1}"
            warn(f"{path}: {where} is not complete JSON (killed mid-write?); ignored, {len(rows)} rows read so far")
            continue
        if not isinstance(row, dict):
            warn(f"{path}: line {i + 1} is a JSON {json_type(row)}, not an object; ignored")
            continue
        rows.append(row)
    return rows


def bad_episode(rows: list[dict]) -> str:
    """'' if every row has a finite numeric episode; else the first that has not, e.g.
    'a non-numeric episode "200" in row 3' (rows counted from 1) or 'no episode in row 3'."""
    for i, r in enumerate(rows):
        if "episode" not in r:
            return f"no episode in row {i + 1}"
        episode = r["episode"]
        if isinstance(episode, bool) or not isinstance(episode, int | float) or not math.isfinite(episode):
            return f"a non-numeric episode {json.dumps(episode)} in row {i + 1}"
    return ""


def out_of_order(rows: list[dict]) -> str:
    """'' for a log whose episodes only move forward (an eval and a test may share one); else what is
    wrong, e.g. 'episode 200 after episode 400', 'two eval rows at episode 200', or what bad_episode says."""
    if fault := bad_episode(rows):
        return fault
    last, seen = -1, set()
    for r in rows:
        episode, kind = r["episode"], r.get("kind")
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
    names = ("config.json", logs.EVAL, logs.EVAL_XZ, "summary.json")
    dirs = [d for d in sorted(runs_dir.iterdir()) if d.is_dir() and any((d / f).is_file() for f in names)]
    dirs = [d for d in dirs if any(fnmatch.fnmatch(d.name, p) for p in include)]
    if not dirs:
        raise ValueError(f"no run logs (config.json, eval.jsonl, summary.json) under {runs_dir}/ matching {include}")
    runs, incomplete = [], []
    for d in dirs:
        try:
            parsed = {f: json.loads((d / f).read_text()) for f in ("config.json", "summary.json") if (d / f).is_file()}
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            warn(f"{d}: unreadable JSON ({e}); run skipped")
            incomplete.append(d.name)
            continue
        if bad := [f for f, value in parsed.items() if not isinstance(value, dict)]:
            warn(f"{d / bad[0]}: a JSON {json_type(parsed[bad[0]])}, not an object; run skipped")
            incomplete.append(d.name)
            continue
        config, summary = parsed.get("config.json", {}), parsed.get("summary.json")
        rows = read_jsonl(path, warn) if (path := logs.eval_path(d)) else []
        if fault := bad_episode(rows):
            warn(f"{d}: eval.jsonl has {fault}; run skipped")
            incomplete.append(d.name)
            continue
        if disorder := out_of_order(rows):
            warn(f"{d}: eval.jsonl has {disorder} (two writers to one run folder?); run skipped")
            incomplete.append(d.name)
            continue
        if summary is None or not all(isinstance(summary.get(p), dict) for p in ("before", "after")):
            last = rows[-1]["episode"] if rows else 0
            reach = f"eval log reaches episode {last}"
            warn(f"{d}: incomplete (no summary.json with before/after test rows; {reach}); skipped")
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
