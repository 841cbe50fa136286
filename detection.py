"""Detecting a malfunction from what the team observes, instead of being told (the paper's oracle).

The paper assumes "a detection mechanism is in place, capable of determining the malfunction's timing (possibly by
monitoring the team's collective reward) and identifying the specific agent ... by analyzing the agents' previous
movements". This module is that mechanism for the grid-world (ant_detection.py: the Ant's), and the monitor every
script asks: the scripts feed it what they see and, at its alarm, do what the oracle does at the malfunction
(switch the relational graph to the named agent, reset epsilon). A detector is state that accumulates over a run
(a checkpoint holds it), so it lives beside relational.py's pure functions of graphs, not among them.

Two signals:

* behaviour (``MoveDetector``): a move into a cell that is free at the start of the step (inside the grid,
  nobody there) takes a healthy agent into that cell, unless another agent claims the same cell (a move or a
  push into it), or an agent already named as failed is within two cells of it (its chosen action says
  nothing about where it really goes); such a step is *explained* and not counted. An unexplained failure
  (the agent stays, or ends elsewhere) is evidence of a malfunction, of any of the grid-world's modes: an
  immobile agent stays, a reversed one goes the other way, a random one mostly does something else. Per agent, a
  Bernoulli CUSUM (Page, 1954) accumulates the log-likelihood ratio of "fails with probability p1" against "p0":
      S_i <- max(0, S_i + log(p1 / p0))            after an unexplained failure,
      S_i <- max(0, S_i + log((1 - p1) / (1 - p0))) after a move that did what it should,
  and the alarm names the agent whose S_i first exceeds the threshold h.
* team return (``ReturnDetector``): a one-sided CUSUM of the episodic team return's standardized drop
  below its running mean, in units of its running mean absolute deviation (exponential averages) and capped
  at 3, S <- max(0, S + min((mean - R) / spread, 3) - k). It times a drop; the agent it names is the one
  with the largest behavioural S_i.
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
        self.steps, self.crossed_at, self.crossed_by = 0, None, None  # steps seen; when and who first crossed h
        self.ignored: list[int] = []  # agents already named: no longer watched

    def cells(self, obs_row) -> list[tuple[int, int]]:
        """The agents' (row, col) from an observation row (positions scaled to [0, 1], agents in order)."""
        scale = (max(self.n_rows - 1, 1), max(self.n_cols - 1, 1))
        return [
            (round(float(obs_row[2 * i]) * scale[0]), round(float(obs_row[2 * i + 1]) * scale[1]))
            for i in range(self.n_agents)
        ]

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
            if not free or target in occupied or i in self.ignored:
                continue  # idle, off the grid or a push: no clean expectation
            others = [j for j in range(self.n_agents) if j != i and moves[j] != (0, 0)]
            if any(claims[j] == target or pushes[j] == target for j in others):
                continue  # a contested cell: failing there is explained
            if any(abs(before[j][0] - target[0]) + abs(before[j][1] - target[1]) <= 2 for j in self.ignored):
                continue  # a named agent's real move (or push) may have taken the cell: its action says nothing
            failed = after[i] != target
            self.attempts[i] += 1
            self.failures[i] += failed
            self.stat[i] = max(0.0, self.stat[i] + (self.fail_llr if failed else self.ok_llr))
            if self.crossed_at is None and self.stat[i] > self.threshold:
                self.crossed_at, self.crossed_by = self.steps, i

    def suspect(self) -> int:
        """The watched agent with the largest statistic now."""
        return max(self.watched(), key=lambda i: self.stat[i])

    def watched(self) -> list[int]:
        """The agents not yet named."""
        return [i for i in range(self.n_agents) if i not in self.ignored]

    def forget(self, agent: int) -> None:
        """Stop watching ``agent`` (the team has named it) and restart every statistic: what the others
        accumulated while the named agent went where its actions did not say is no evidence against them."""
        self.ignored.append(agent)
        self.stat, self.crossed_at, self.crossed_by = [0.0] * self.n_agents, None, None

    def evidence(self, agents) -> dict:
        """An alarm row's evidence of this detector besides its CUSUMs (Detector.episode_end's)."""
        failures = dict(zip(agents, self.failures, strict=True))
        return {"unexplained_failures": failures, "clean_moves": dict(zip(agents, self.attempts, strict=True))}

    def state_dict(self) -> dict:
        lists = {k: list(getattr(self, k)) for k in ("stat", "attempts", "failures", "ignored")}
        return lists | {"steps": self.steps, "crossed_at": self.crossed_at, "crossed_by": self.crossed_by}

    def load_state_dict(self, state: dict) -> None:
        self.stat, self.attempts, self.failures = list(state["stat"]), list(state["attempts"]), list(state["failures"])
        self.steps, self.crossed_at, self.crossed_by = state["steps"], state["crossed_at"], state["crossed_by"]
        self.ignored = list(state.get("ignored", []))


class ReturnDetector:
    """A one-sided CUSUM of the episodic team return's drop below its running (exponential) mean, in units of
    its running mean absolute deviation. Robust on purpose: a trained team's training return is mostly its
    optimum with rare very bad (exploring) episodes, which inflate a variance, so a real drop of a few points
    would hide inside it, and the standardized drop is capped, so that one bad episode is no proof
    [calibrated on the grid-world's seeds 101-105: docs/detection.md]."""

    def __init__(self, threshold: float, slack: float = 0.5, rate: float = 0.01, warmup: int = 200, cap: float = 3.0):
        self.threshold, self.slack, self.rate, self.warmup, self.cap = threshold, slack, rate, warmup, cap
        self.n, self.mean, self.mad, self.stat = 0, 0.0, 0.0, 0.0

    def update(self, value: float) -> None:
        if self.n >= self.warmup:  # judge against the past, then learn from it
            spread = self.mad * math.sqrt(math.pi / 2)  # = the standard deviation for normal returns
            self.stat = max(0.0, self.stat + min((self.mean - value) / (spread + 1e-3), self.cap) - self.slack)
        delta = value - self.mean
        if self.n:  # the plain means during the warm-up, then exponential ones
            self.mad += max(self.rate, 1.0 / self.n) * (abs(delta) - self.mad)
        self.mean += max(self.rate, 1.0 / (self.n + 1)) * delta
        self.n += 1

    def state_dict(self) -> dict:
        return {"n": self.n, "mean": self.mean, "mad": self.mad, "stat": self.stat}

    def load_state_dict(self, state: dict) -> None:
        self.n, self.mean, self.mad, self.stat = state["n"], state["mean"], state["mad"], state["stat"]


class Detector:
    """What a script holds: both signals, and the one alarm (at an episode's end) that its mode listens to.
    moves: the behaviour detector, the grid-world's MoveDetector or the Ant's ant_detection.DynamicsDetector."""

    def __init__(self, mode: str, agents: list[str], moves, return_threshold: float):
        if mode not in DETECTIONS[1:]:
            raise ValueError(f"unknown detection {mode!r}; choose one of {', '.join(DETECTIONS)}")
        self.mode, self.agents, self.moves = mode, list(agents), moves
        self.returns = ReturnDetector(return_threshold)
        self.alarm: dict | None = None

    def step(self, obs, actions, next_obs) -> None:
        if self.alarm is None:
            self.moves.step(obs, actions, next_obs)

    def episode_end(self, episode: int, team_return: float, global_step: int) -> dict | None:
        """The alarm, once until ``rearm()``: the episode and step it fired at, the agent it names, the evidence."""
        if self.alarm is not None or len(self.moves.ignored) == len(self.agents):
            return None
        self.returns.update(team_return)
        suspect = self.moves.suspect() if self.moves.crossed_by is None else self.moves.crossed_by
        if self.mode == "behaviour":
            fired = self.moves.crossed_at is not None
        else:
            fired = self.returns.stat > self.returns.threshold
        if not fired:
            return None
        self.alarm = {"episode": episode, "global_step": global_step, "agent": self.agents[suspect]}
        self.alarm["crossed_at_step"] = self.moves.crossed_at  # the env step the behaviour statistic crossed h
        self.alarm |= {"move_cusum": dict(zip(self.agents, [round(s, 3) for s in self.moves.stat], strict=True))}
        self.alarm |= self.moves.evidence(self.agents)
        self.alarm |= {"return_cusum": round(self.returns.stat, 3), "return_mean": round(self.returns.mean, 3)}
        return self.alarm

    def rearm(self) -> None:
        """After an alarm, watch the agents not yet named for the next failure; the return detector learns
        the team return's new level afresh (its drop at the first failure is not a second one)."""
        self.moves.forget(self.agents.index(self.alarm["agent"]))
        self.returns, self.alarm = ReturnDetector(self.returns.threshold), None

    def state_dict(self) -> dict:
        return {"moves": self.moves.state_dict(), "returns": self.returns.state_dict(), "alarm": self.alarm}

    def load_state_dict(self, state: dict) -> None:
        self.moves.load_state_dict(state["moves"])
        self.returns.load_state_dict(state["returns"])
        self.alarm = state["alarm"]


# The failure monitor: what the training loop asks, the same whoever tells the team (the oracle or a detector).
class Oracle:
    """The paper's assumption: at the episode an agent fails, the team is told who (the schedule,
    [(episode, agent), ...]; agent None: the malfunction hits nobody, the team still reacts)."""

    def __init__(self, schedule):
        self.schedule, self.named = list(schedule), []

    def step(self, obs, actions, next_obs) -> None:
        pass

    def episode_end(self, episode: int, team_return: float | None, global_step: int, memory=None):
        """(the agents the team now treats as failed, None) at a failure, else None."""
        if len(self.named) < len(self.schedule) and episode == self.schedule[len(self.named)][0]:
            self.named.append(self.schedule[len(self.named)][1])
            return list(self.named), None
        return None

    def state_dict(self) -> dict:
        return {"named": list(self.named)}

    def load_state_dict(self, state: dict) -> None:
        """A monitor's state; a detector's (a branch from a detector run's malfunction.pt) starts afresh."""
        self.named = [] if "detector" in state else list(state["named"])


class Alarms:
    """A Detector in the oracle's place: the team reacts to its alarms (the Ant's, ant_detection.Alarms, also
    refits its detector on the replay memory)."""

    def __init__(self, detector: Detector):
        self.detector, self.named = detector, []

    def step(self, obs, actions, next_obs) -> None:
        self.detector.step(obs, actions, next_obs)

    def episode_end(self, episode: int, team_return: float | None, global_step: int, memory=None):
        """(the agents named so far, the alarm's evidence) at an alarm, else None; team_return None (a
        branch's first call, whose episode ended in the run it branched from): no alarm. memory: the Ant's
        replay memory, which ant_detection.Alarms refits its detector on."""
        alarm = None if team_return is None else self.detector.episode_end(episode, team_return, global_step)
        if alarm:
            self.named.append(alarm["agent"])
            self.detector.rearm()  # and go on watching the others
        return (list(self.named), alarm) if alarm else None

    def state_dict(self) -> dict:
        return {"named": list(self.named), "detector": self.detector.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """A monitor's state; an oracle's (a branch from an oracle run's malfunction.pt) starts a fresh detector."""
        self.named = list(state["named"])
        if "detector" in state:
            self.detector.load_state_dict(state["detector"])


def monitor(options, schedule, agents, grid: tuple[int, int]):
    """The grid-world scripts' monitor, from their options: --detection oracle (the schedule), or the detector of
    behaviour (the MoveDetector of a grid of (n_rows, n_cols), CUSUM threshold --detection-threshold) or of the
    team return (--return-threshold)."""
    if options.detection == "oracle":
        return Oracle(schedule)
    moves = MoveDetector(len(agents), *grid, options.detection_threshold)
    return Alarms(Detector(options.detection, agents, moves, options.return_threshold))
