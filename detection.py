"""Detecting a malfunction from what the team observes, instead of being told (the paper's oracle).

The paper assumes "a detection mechanism is in place, capable of determining the malfunction's timing
(possibly by monitoring the team's collective reward) and identifying the specific agent ... by analyzing
the agents' previous movements". This module is that mechanism for the grid-world; the scripts feed it what
they see and, at its alarm, do what the oracle does at the malfunction (switch the relational graph to the
named agent, reset epsilon). It lives beside relational.py rather than in it: relational.py holds pure
functions of graphs, a detector is state that accumulates over a run (and is checkpointed with it).

Two signals:

* behaviour (``MoveDetector``): a move into a cell that is free at the start of the step (inside the grid,
  nobody there) takes a healthy agent into that cell, unless another agent claims the same cell (a move or a
  push into it; such a step is *explained* and not counted). An unexplained failure (the agent stays, or ends
  elsewhere) is evidence of a malfunction, of any of the grid-world's modes: an immobile agent stays, a
  reversed one goes the other way, a random one mostly does something else. Per agent, a Bernoulli CUSUM
  (Page, 1954) accumulates the log-likelihood ratio of "fails with probability p1" against "with p0":
      S_i <- max(0, S_i + log(p1 / p0))            after an unexplained failure,
      S_i <- max(0, S_i + log((1 - p1) / (1 - p0))) after a move that did what it should,
  and the alarm names the agent whose S_i first exceeds the threshold h.
* team return (``ReturnDetector``): a one-sided CUSUM of the episodic team return's standardized drop
  below its running mean and deviation (exponential averages), S <- max(0, S + (mean - R) / sd - k). It
  times a drop; the agent it names is the one with the largest behavioural S_i.
"""

from __future__ import annotations

import math

DELTAS = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))  # envs.py's actions: idle, up, down, left, right
DETECTIONS = ("oracle", "behaviour", "return")


class MoveDetector:
    """Per-agent Bernoulli CUSUMs of unexplained failed moves in the grid-world, from observations and actions."""

    def __init__(self, n_agents: int, n_rows: int, n_cols: int, threshold: float, p0: float = 0.02, p1: float = 0.5):
        if not 0 < p0 < p1 < 1 or threshold <= 0:
            raise ValueError(f"need 0 < p0 < p1 < 1 and a positive threshold, got {p0}, {p1}, {threshold}")
        self.n_agents, self.n_rows, self.n_cols, self.threshold = n_agents, n_rows, n_cols, threshold
        self.fail_llr, self.ok_llr = math.log(p1 / p0), math.log((1 - p1) / (1 - p0))
        self.stat, self.attempts, self.failures = [0.0] * n_agents, [0] * n_agents, [0] * n_agents
        self.steps, self.crossed_at = 0, None  # env steps seen; the step at which a statistic first crossed h

    def cells(self, obs_row) -> list[tuple[int, int]]:
        """The agents' (row, col) from an observation row (positions scaled to [0, 1], agents in order)."""
        scale = (max(self.n_rows - 1, 1), max(self.n_cols - 1, 1))
        return [(round(float(obs_row[2 * i]) * scale[0]), round(float(obs_row[2 * i + 1]) * scale[1]))
                for i in range(self.n_agents)]  # fmt: skip

    def step(self, obs, actions, next_obs) -> None:
        """One env step: obs and next_obs (n_agents, obs_dim) as the agents saw them, the actions they chose."""
        self.steps += 1
        before, after = self.cells(obs[0]), self.cells(next_obs[0])
        occupied = set(before)
        moves = [DELTAS[int(a)] for a in actions]
        claims = [(r + dr, c + dc) for (r, c), (dr, dc) in zip(before, moves, strict=True)]
        pushes = [(r + 2 * dr, c + 2 * dc) for (r, c), (dr, dc) in zip(before, moves, strict=True)]
        for i, ((r, c), (dr, dc)) in enumerate(zip(before, moves, strict=True)):
            target = (r + dr, c + dc)
            free = (dr, dc) != (0, 0) and 0 <= target[0] < self.n_rows and 0 <= target[1] < self.n_cols
            if not free or target in occupied:
                continue  # idle, off the grid or a push: no clean expectation
            others = [j for j in range(self.n_agents) if j != i and moves[j] != (0, 0)]
            if any(claims[j] == target or pushes[j] == target for j in others):
                continue  # a contested cell: failing there is explained
            failed = after[i] != target
            self.attempts[i] += 1
            self.failures[i] += failed
            self.stat[i] = max(0.0, self.stat[i] + (self.fail_llr if failed else self.ok_llr))
            if self.crossed_at is None and self.stat[i] > self.threshold:
                self.crossed_at = self.steps

    def suspect(self) -> int:
        return max(range(self.n_agents), key=lambda i: self.stat[i])

    def state_dict(self) -> dict:
        return {"stat": list(self.stat), "attempts": list(self.attempts), "failures": list(self.failures),
                "steps": self.steps, "crossed_at": self.crossed_at}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.stat, self.attempts, self.failures = list(state["stat"]), list(state["attempts"]), list(state["failures"])
        self.steps, self.crossed_at = state["steps"], state["crossed_at"]


class ReturnDetector:
    """A one-sided CUSUM of the episodic team return's drop below its running (exponential) mean."""

    def __init__(self, threshold: float, slack: float = 0.5, rate: float = 0.01, warmup: int = 200):
        self.threshold, self.slack, self.rate, self.warmup = threshold, slack, rate, warmup
        self.n, self.mean, self.var, self.stat = 0, 0.0, 0.0, 0.0

    def update(self, value: float) -> None:
        if self.n >= self.warmup:  # judge against the past, then learn from it
            self.stat = max(0.0, self.stat + (self.mean - value) / math.sqrt(self.var + 1e-6) - self.slack)
        rate = max(self.rate, 1.0 / (self.n + 1))  # the plain mean and variance during the warm-up
        delta = value - self.mean
        self.mean += rate * delta
        self.var = (1 - rate) * (self.var + rate * delta * delta)
        self.n += 1

    def state_dict(self) -> dict:
        return {"n": self.n, "mean": self.mean, "var": self.var, "stat": self.stat}

    def load_state_dict(self, state: dict) -> None:
        self.n, self.mean, self.var, self.stat = state["n"], state["mean"], state["var"], state["stat"]


class Detector:
    """What a script holds: both signals, and the one alarm (at an episode's end) that its mode listens to."""

    def __init__(self, mode: str, agents: list[str], n_rows: int, n_cols: int, threshold: float,
                 return_threshold: float):  # fmt: skip
        if mode not in DETECTIONS[1:]:
            raise ValueError(f"unknown detection {mode!r}; choose one of {', '.join(DETECTIONS)}")
        self.mode, self.agents = mode, list(agents)
        self.moves = MoveDetector(len(agents), n_rows, n_cols, threshold)
        self.returns = ReturnDetector(return_threshold)
        self.alarm: dict | None = None

    def step(self, obs, actions, next_obs) -> None:
        if self.alarm is None:
            self.moves.step(obs, actions, next_obs)

    def episode_end(self, team_return: float, episode: int, global_step: int) -> dict | None:
        """The alarm, once: the episode and step it fired at, the agent it names and the evidence."""
        if self.alarm is not None:
            return None
        self.returns.update(team_return)
        suspect = self.moves.suspect()
        fired = (self.moves.stat[suspect] > self.moves.threshold if self.mode == "behaviour"
                 else self.returns.stat > self.returns.threshold)  # fmt: skip
        if not fired:
            return None
        self.alarm = {"episode": episode, "global_step": global_step, "agent": self.agents[suspect]}
        self.alarm["crossed_at_step"] = self.moves.crossed_at  # the env step the behaviour statistic crossed h
        self.alarm |= {"move_cusum": dict(zip(self.agents, [round(s, 3) for s in self.moves.stat], strict=True))}
        self.alarm |= {"unexplained_failures": dict(zip(self.agents, self.moves.failures, strict=True))}
        self.alarm |= {"clean_moves": dict(zip(self.agents, self.moves.attempts, strict=True))}
        self.alarm |= {"return_cusum": round(self.returns.stat, 3), "return_mean": round(self.returns.mean, 3)}
        return self.alarm

    def state_dict(self) -> dict:
        return {"moves": self.moves.state_dict(), "returns": self.returns.state_dict(), "alarm": self.alarm}

    def load_state_dict(self, state: dict) -> None:
        self.moves.load_state_dict(state["moves"])
        self.returns.load_state_dict(state["returns"])
        self.alarm = state["alarm"]
