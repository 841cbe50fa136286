"""Relational graphs: how much each agent cares about each other agent.

A relational graph is a weight matrix ``W`` over named agents: ``W[i, j]`` in [0, 1] says how much agent
``i`` cares about agent ``j``'s outcome (``W[i, i]`` is a self-loop). The paper's example: w11 = 0.3,
w12 = 0.7, w22 = 1. Collaborative Adaptation (CA) uses it in one of two places:

* team reward from individual rewards:  r_team = sum_i sum_j W[i, j] r_j
* team value from individual Q values:  Q_tot  = sum_i sum_j W[i, j] Q_j

Both sums regroup to ``sum_j c_j x_j`` with ``c = W.sum(axis=0)``, the column sums: agent j counts as much
as the total care the team puts on it. So CA is a *weighted* VDN: self-loops of weight 1 give c = 1 (plain
VDN / MQF), and adding edges blue->green, red->green, orange->green (weight 1) gives green c = 4, which is
why the others learn to push a malfunctioning green onto a resource.

Experiments switch graphs at the malfunction, so ``graph_pair`` returns (before, after). A spec is a
preset name (``PRESETS``), a custom string, or a JSON file:

* custom: ``BEFORE|AFTER``, each a comma-separated list of terms applied left to right: ``i>j:w`` sets
  W[i, j] = w (``i>j`` means w = 1), ``self`` sets every self-loop to 1, ``all`` sets every weight to 1/n.
  Without ``|`` the same graph is used before and after. Example (= green_priority):
  ``self|self,blue>green:1,red>green:1,orange>green:1``
* JSON: ``{"agents": [...] (optional, order of "weights"), "before": {"weights": [[...]]} or
  {"edges": {"blue>green": 1}} or a custom string, "after": ... (optional, default = before)}``
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

PRESETS = {
    "vdn": "self-loops of weight 1 before and after: plain VDN (grid) / MQF (Ant)",
    "none": "same as vdn",
    "green_priority": "before: self-loops; after: self-loops plus blue/red/orange -> green, weight 1 "
    "[inferred weights] (the paper's CA-VDN graph)",
    "help_malfunctioning": "like green_priority but toward whichever agent malfunctions (ours)",
    "drop_malfunctioning": "before: complete graph, every weight 1/n; after: the other agents' edges into the "
    "malfunctioning agent removed [inferred weights] (the paper's CA-MQF graph)",
}


@dataclass(frozen=True)
class RelationalGraph:
    """Weights ``W[i, j]`` = how much ``agents[i]`` cares about ``agents[j]``; validated, read-only."""

    agents: tuple[str, ...]
    weights: np.ndarray

    def __post_init__(self):
        agents = tuple(self.agents)
        if not agents or len(set(agents)) != len(agents):
            raise ValueError(f"relational graph needs distinct agent names, got {list(agents)}")
        w = np.array(self.weights, dtype=np.float64)
        n = len(agents)
        if w.shape != (n, n):
            raise ValueError(f"relational graph weights have shape {w.shape}, expected ({n}, {n}) for {n} agents")
        for i, j in np.argwhere(~((w >= 0) & (w <= 1))):  # also catches NaN
            raise ValueError(f"relational graph weight {agents[i]}>{agents[j]} = {w[i, j]} is not in [0, 1]")
        w.flags.writeable = False
        object.__setattr__(self, "agents", agents)
        object.__setattr__(self, "weights", w)

    @property
    def coefficients(self) -> np.ndarray:
        """c_j = sum_i W[i, j]: the weight of agent j's reward (or Q value) in the team sum."""
        return self.weights.sum(axis=0)

    def describe(self) -> str:
        """The graph in the custom syntax (nonzero edges), e.g. for logs and config.json."""
        edges = [(i, j) for i in range(len(self.agents)) for j in range(len(self.agents)) if self.weights[i, j] > 0]
        return ",".join(f"{self.agents[i]}>{self.agents[j]}:{self.weights[i, j]:g}" for i, j in edges)

    def __eq__(self, other):
        if not isinstance(other, RelationalGraph):
            return NotImplemented
        return self.agents == other.agents and np.array_equal(self.weights, other.weights)

    def __hash__(self):
        return hash((self.agents, self.weights.tobytes()))


def _weighted_sum(x, graph: RelationalGraph):
    n = len(graph.agents)
    if x.shape[-1] != n:
        raise ValueError(f"last dimension is {x.shape[-1]}, expected one entry per agent ({n})")
    if hasattr(x, "new_tensor"):  # torch, without importing it here
        return x @ x.new_tensor(graph.coefficients)
    x = np.asarray(x)
    return x @ graph.coefficients.astype(x.dtype if x.dtype.kind == "f" else np.float64)


def team_reward(rewards, graph: RelationalGraph):
    """r_team = sum_ij W[i, j] r_j = rewards @ c, for (..., n) numpy arrays or torch tensors."""
    return _weighted_sum(rewards, graph)


def team_value(q, graph: RelationalGraph):
    """Q_tot = sum_ij W[i, j] Q_j = q @ c, for (..., n) numpy arrays or torch tensors."""
    return _weighted_sum(q, graph)


def _parse_side(text: str, agents: tuple[str, ...]) -> np.ndarray:
    n = len(agents)
    w = np.zeros((n, n))
    terms = [t.strip() for t in text.split(",")]
    if not any(terms):
        raise ValueError(f"relational graph {text!r} is empty (use 'self' for self-loops only)")
    for term in terms:
        if term == "self":
            np.fill_diagonal(w, 1.0)
        elif term == "all":
            w[:] = 1.0 / n
        elif ">" in term:
            edge, _, weight = term.partition(":")
            src, _, dst = (s.strip() for s in edge.partition(">"))
            for name in (src, dst):
                if name not in agents:
                    raise ValueError(f"relational graph names unknown agent {name!r} (agents: {', '.join(agents)})")
            try:
                w[agents.index(src), agents.index(dst)] = float(weight) if weight.strip() else 1.0
            except ValueError:
                raise ValueError(f"relational graph edge {term!r} has a bad weight {weight!r}") from None
        else:
            raise ValueError(f"relational graph term {term!r} is not 'self', 'all' or 'i>j:w'")
    return w


def _json_side(side, agents: tuple[str, ...], order: tuple[str, ...], path: str) -> np.ndarray:
    if isinstance(side, str):
        return _parse_side(side, agents)
    if isinstance(side, dict) and "weights" in side:
        rows = side["weights"]
        if not (isinstance(rows, list) and all(isinstance(r, list) and all(map(_is_number, r)) for r in rows)):
            raise ValueError(f"{path}: 'weights' is not a numeric matrix (numbers, not strings or booleans)")
        w = np.array(rows, dtype=np.float64) if rows and len({len(r) for r in rows}) == 1 else np.zeros((0, 0))
        if w.shape != (len(order), len(order)):
            raise ValueError(f"{path}: weights have shape {w.shape}, expected ({len(order)}, {len(order)})")
        idx = [order.index(a) for a in agents]
        return w[np.ix_(idx, idx)]
    if isinstance(side, dict) and "edges" in side and isinstance(side["edges"], dict):
        for edge, weight in side["edges"].items():
            if not _is_number(weight):
                raise ValueError(f"{path}: edge {edge!r} has weight {weight!r}, not a number")
        return _parse_side(",".join(f"{k}:{v}" for k, v in side["edges"].items()), agents)
    raise ValueError(f"{path}: each of 'before'/'after' must be {{'weights': ...}}, {{'edges': ...}} or a string")


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)  # JSON true is not a weight


def _load_json(path: str, agents: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    try:
        with open(path) as f:
            spec = json.load(f)
    except (OSError, ValueError, RecursionError) as e:  # RecursionError: absurdly deep nesting
        reason = "nested too deeply" if isinstance(e, RecursionError) else str(e).splitlines()[0]
        raise ValueError(f"cannot read relational graph file {path!r}: {reason}") from None
    if not isinstance(spec, dict) or "before" not in spec:
        raise ValueError(f"{path}: expected a JSON object with a 'before' graph")
    order = spec.get("agents", agents)
    if not (isinstance(order, list | tuple) and all(isinstance(a, str) for a in order)):
        raise ValueError(f"{path}: 'agents' must be a list of agent names")
    order = tuple(order)
    if sorted(order) != sorted(agents):
        raise ValueError(f"{path}: agents {list(order)} do not match the environment's {list(agents)}")
    before = _json_side(spec["before"], agents, order, path)
    return before, _json_side(spec.get("after", spec["before"]), agents, order, path)


def graph_sequence(spec: str, agents: Sequence[str], failures: Sequence[str]) -> list[RelationalGraph]:
    """The graphs of a run with several malfunctions, one after another: [healthy, after failures[0],
    after failures[0] and [1], ...]. The presets that depend on the failed agent compose over the set
    (drop_malfunctioning drops the others' edges into every failed agent; help_malfunctioning adds edges
    into each); green_priority, vdn and custom graphs switch once, to their after-graph. No failures (a run
    whose malfunction hits nobody): the (before, after) pair of graph_pair for nobody."""
    if not failures:
        return list(graph_pair(spec, agents, None))
    if len(set(failures)) != len(failures):
        raise ValueError(f"an agent can fail only once, got {list(failures)}")
    graphs = [graph_pair(spec, agents, failures[:1] or None)[0]]
    for k in range(1, len(failures) + 1):
        graphs.append(graph_pair(spec, agents, failures[:k])[1])
    return graphs


def graph_pair(
    spec: str, agents: Sequence[str], malfunctioning: str | Sequence[str] | None = None
) -> tuple[RelationalGraph, RelationalGraph]:
    """(graph before the malfunction, graph after it) for a preset name, custom string or .json path;
    `malfunctioning` is the failed agent, or a sequence of them (the graph after all have failed)."""
    agents = tuple(agents)
    n = len(agents)
    failed = [malfunctioning] if isinstance(malfunctioning, str) else list(malfunctioning or [])
    for agent in failed:
        if agent not in agents:
            raise ValueError(f"unknown malfunctioning agent {agent!r} (agents: {', '.join(agents)})")
    malfunctioning = failed[0] if failed else None
    eye = np.eye(n)
    if spec in ("vdn", "none"):
        before, after = eye, eye
    elif spec in ("green_priority", "help_malfunctioning"):
        targets = ["green"] if spec == "green_priority" else failed
        if not targets or targets[0] not in agents:
            needs = "an agent named green" if spec == "green_priority" else "a malfunctioning agent"
            raise ValueError(f"preset {spec!r} needs {needs}")
        after = eye.copy()
        for target in targets:
            after[:, agents.index(target)] = 1.0
        before = eye
    elif spec == "drop_malfunctioning":
        if not failed:
            raise ValueError("preset 'drop_malfunctioning' needs a malfunctioning agent")
        before = np.full((n, n), 1.0 / n)
        after = before.copy()
        for m in (agents.index(a) for a in failed):
            after[[i for i in range(n) if i != m], m] = 0.0
    elif spec.endswith(".json") or os.path.isfile(spec):
        before, after = _load_json(spec, agents)
    elif ">" in spec or "|" in spec or all(t.strip() in ("self", "all") for t in spec.split(",")):
        sides = spec.split("|")
        if len(sides) > 2:
            raise ValueError(f"relational graph {spec!r} has more than one '|' (use BEFORE|AFTER)")
        before = _parse_side(sides[0], agents)
        after = _parse_side(sides[-1], agents)
    else:
        raise ValueError(
            f"unknown relational graph {spec!r}: use a preset ({', '.join(PRESETS)}), "
            "a custom graph like 'self|self,blue>green:1', or a .json file"
        )
    pair = RelationalGraph(agents, before), RelationalGraph(agents, after)
    for side, graph in zip(("before", "after"), pair, strict=True):
        if not graph.coefficients.any():  # every agent's reward (or Q) would count zero times
            raise ValueError(f"relational graph {spec!r}: the {side} graph has no edges (all weights are 0)")
    return pair


def graph_now(spec: str, agents: Sequence[str], named: Sequence[str | None], planned: Sequence[str] = ()):
    """The graph of a team that treats ``named`` as failed, in the order it learned of them (None: a
    malfunction that hit nobody): entry len(named) of graph_sequence. Before any failure it is the healthy
    graph, which the presets that depend on the failed agent define from the failure ``planned`` first."""
    failures = [a for a in named if a] or list(planned)[:1]
    return graph_sequence(spec, agents, failures)[len(named)]
