"""The multi-agent Ant's detector of a failed leg, for ``--detection behaviour`` in iqf_mqf_ca.py and maddpg.py
(detection.py holds the grid-world's, the team-return detector and the monitor the scripts ask).

``--detection behaviour`` (``DynamicsDetector``): a healthy leg's motion follows its torque. Per agent, a ridge
regression of the change of its observation on (observation, chosen action, 1), fitted on healthy replay
transitions, splits each prediction into a part u that the chosen action causes and the rest. The score
z = <u, -e> / |u| (e the model's error, both in units of the error's healthy spread) is about N(0, 1) while
the leg moves as predicted and about |u| once the torque is gone (|u| (1 - f) for a torque weakened to f,
2 |u| for a reversed one): a matched filter for "the action did not act". Each z is standardized by its
level on the fit's own transitions, the median over the watched agents is subtracted (a change all legs
share, e.g. the policy's drift, is no failure), and a CUSUM S_i <- max(0, S_i + z_i - median - k) names
the first agent to cross h. A zero-mean noisy torque leaves z unmoved; it shows in the error's energy
along the torques' directions, q = min_n of |e|^2 - |e - n B|^2 (B the action's rows of the model, n a
torque error), which grows by |n B|^2. log q, standardized and median-subtracted in the same way, feeds a
second CUSUM with the same k and h ("spread"); whichever of the two crosses first names the agent.
A crossing is a candidate until the CONFIRM_STEPS transitions that follow it confirm it, refitted: a policy
that moves into states the healthy model never saw (a collapsing gait while the team learns) makes a
healthy leg's statistics cross as a failed one's would, but a model refitted on those states fits it
again, and a failed leg's it does not. An effect candidate stands if the leg's torque gain in the refit,
g = <B', B> / |B|^2 (B the healthy fit's torque rows, B' the refit's, in the healthy error's metric), is
below CONFIRM_GAIN times the median gain of the other watched legs (a zero, weak, locked or reversed
torque has lost its effect); a spread candidate if the refit's error along the torques' directions, mean
log q standardized as the score is, exceeds the other legs' median by CONFIRM_SPREAD (no refit explains
a torque's noise). A rejected candidate restarts both statistics. A noise too weak to move the per-step
spread CUSUM (its mean shift below k) still shifts a long window's mean: at every refit the latest
WINDOW_STEPS transitions are refitted, and a leg whose spread shift exceeds WINDOW_SPREAD in WINDOW_REPEATS
successive refits' windows is the alarm ("window"). While a leg's first window waits for its successor the
model is not refitted, so the second window is judged by the model that flagged the first (a refit would
learn part of the noise); a collapsing gait's odd window has no successor above the threshold, a noisy
leg's has.
"""

from __future__ import annotations

import numpy as np

import detection

# The Ant's DynamicsDetector is refitted every REFIT_EVERY episodes on the FIT_WINDOW replay transitions that
# end FIT_MARGIN steps ago: a failure younger than the margin is never learned as the healthy relation
# [chosen offline on seed 2's replay and policy: docs/detection.md].
FIT_WINDOW, FIT_MARGIN, REFIT_EVERY = 10_000, 2_000, 50
# A crossing is confirmed on the CONFIRM_STEPS steps after it: an effect one when the leg's refitted torque
# gain is below CONFIRM_GAIN of the other legs', a spread one when the refit's error along its torques is
# CONFIRM_SPREAD above theirs [chosen on seed 2's replay and policy, max target: docs/detection.md].
CONFIRM_STEPS, CONFIRM_GAIN, CONFIRM_SPREAD = 1_000, 0.4, 0.6
# Every refit first tests the replay's latest WINDOW_STEPS transitions, refitted, for a leg whose spread shift
# exceeds WINDOW_SPREAD: a noisy torque too weak to drive the per-step spread CUSUM over h
# [chosen on seed 2's replay and policy, max target: docs/detection.md]; the alarm needs WINDOW_REPEATS
# successive windows of one leg over it [chosen on seed 3's gait collapse, top-mean target: docs/detection.md].
WINDOW_STEPS, WINDOW_SPREAD, WINDOW_REPEATS = 2_000, 0.4, 2


class DynamicsDetector:
    """Per agent, a linear model of its observation's change from (observation, chosen action), and two CUSUMs,
    each relative to the other agents': of how far its error points against the action's predicted effect
    ("effect": the torque stopped acting), and of how much of its error lies along the torques' directions
    ("spread": the executed torque scatters around the chosen one); a crossing becomes the alarm once a refit on the
    steps after it confirms it. See the module docstring."""

    def __init__(
        self,
        n_agents: int,
        threshold: float,
        slack: float = 0.5,
        ridge: float = 1e-2,
        confirm_steps: int | None = None,
        confirm_gain: float | None = None,
        confirm_spread: float | None = None,
        window_steps: int | None = None,
        window_spread: float | None = None,
        window_repeats: int | None = None,
    ):
        """confirm_* and window_*: None reads the module's CONFIRM_* and WINDOW_*; confirm_steps 0 makes every
        crossing an alarm at once, window_steps 0 turns the window test off, window_repeats 1 makes one window
        over window_spread the alarm."""
        self.n_agents, self.threshold, self.slack, self.ridge = n_agents, threshold, slack, ridge
        self.confirm_steps = CONFIRM_STEPS if confirm_steps is None else confirm_steps
        self.confirm_gain = CONFIRM_GAIN if confirm_gain is None else confirm_gain
        self.confirm_spread = CONFIRM_SPREAD if confirm_spread is None else confirm_spread
        self.window_steps = WINDOW_STEPS if window_steps is None else window_steps
        self.window_spread = WINDOW_SPREAD if window_spread is None else window_spread
        self.window_repeats = WINDOW_REPEATS if window_repeats is None else window_repeats
        self.window_flag = None  # (step, agent, windows over window_spread so far): a leg's windows in a row
        self.fitted_episode = None  # the episode of the last refit (a resumed run does not test its window twice)
        self.model = None  # (n_agents, obs_dim + act_dim + 1, obs_dim), set by fit()
        self.noise = None  # (n_agents, obs_dim): the model's error variance per observation entry
        self.mean, self.sd = [0.0] * n_agents, [1.0] * n_agents  # z's level on the fit's own transitions
        self.spread_mean, self.spread_sd = [0.0] * n_agents, [1.0] * n_agents  # log q's level there
        self.stat, self.spread_stat, self.steps = [0.0] * n_agents, [0.0] * n_agents, 0
        self.crossed_at, self.crossed_by, self.crossed_score = None, None, None  # the score: effect or spread
        self.ignored: list[int] = []  # agents already named: no longer watched
        self.candidate, self.window = None, []  # a crossing (step, agent, score) and the steps after it
        self.rejected, self.confirmation = 0, None  # candidates refused so far; the last refit's evidence

    def _scaled(self, obs, actions, next_obs):
        """u, the chosen action's predicted effect, and e, the full model's error, both in units of the error's
        healthy spread per observation entry, and the effect's rows B (n_agents, act_dim, obs_dim) in them."""
        x = np.concatenate([obs, actions, np.ones(obs.shape[:-1] + (1,))], -1).astype(np.float64)
        act_dim = actions.shape[-1]
        effect = np.einsum("and,ade->ane", x[..., -act_dim - 1 : -1], self.model[:, -act_dim - 1 : -1])
        error = (next_obs - obs) - np.einsum("and,ade->ane", x, self.model)
        scale = 1.0 / np.sqrt(self.noise)[:, None]
        return effect * scale, error * scale, self.model[:, -act_dim - 1 : -1] * scale

    def scores_and_spreads(self, obs, actions, next_obs) -> tuple[np.ndarray, np.ndarray]:
        """Both scores from one pass over the model. Arrays (n_agents, N, .) -> two (n_agents, N).

        z = <u, u - (change - prediction without the action)> / |u| in the noise's metric, u the action's
        predicted effect: about N(0, 1) while the leg moves as predicted, about |u| once its torque is gone.

        log q, q = min over n of |e - n B|^2 subtracted from |e|^2: the energy of the error that a torque
        error n would explain, p (B B^T)^-1 p^T with p = e B^T projected. A noisy torque adds its noise's
        share |n B|^2; zero-mean, it leaves z unmoved. The log tames the contact steps' heavy tail."""
        u, e, gains = self._scaled(obs, actions, next_obs)
        return -(u * e).sum(-1) / (np.linalg.norm(u, axis=-1) + 1e-6), self._log_q(e, gains)

    @staticmethod
    def _log_q(error, gains) -> np.ndarray:
        """log q of errors (n_agents, N, obs_dim) along torque rows gains (n_agents, act_dim, obs_dim)."""
        projected = np.einsum("ane,ade->and", error, gains)
        inverse = np.linalg.inv(np.einsum("ade,afe->adf", gains, gains))
        return np.log(np.einsum("and,adf,anf->an", projected, inverse, projected) + 1e-9)

    def scores(self, obs, actions, next_obs) -> np.ndarray:
        """The effect score z alone (see scores_and_spreads)."""
        return self.scores_and_spreads(obs, actions, next_obs)[0]

    def spreads(self, obs, actions, next_obs) -> np.ndarray:
        """The spread score log q alone (see scores_and_spreads)."""
        return self.scores_and_spreads(obs, actions, next_obs)[1]

    def _ridge(self, obs, actions, next_obs) -> tuple[np.ndarray, np.ndarray]:
        """Per agent, the ridge regression of the observation's change on (obs, actions, 1) and its error
        variance per observation entry."""
        x = np.concatenate([obs, actions, np.ones(obs.shape[:-1] + (1,))], -1).astype(np.float64)
        change = (next_obs - obs).astype(np.float64)
        gram = np.einsum("and,ane->ade", x, x) + self.ridge * x.shape[1] * np.eye(x.shape[-1])
        model = np.linalg.solve(gram, np.einsum("and,ane->ade", x, change))
        return model, (change - np.einsum("and,ade->ane", x, model)).var(1) + 1e-6

    def refit_evidence(self, obs, actions, next_obs) -> tuple[np.ndarray, np.ndarray]:
        """Refit on these transitions (n_agents, N, .); per agent, against the other watched agents' median:
        gain ratio: the torque gain g_i = <B'_i, B_i> / |B_i|^2 (B the fitted model's torque rows, B' the
            refit's, in the fitted error's metric) over theirs: about 1 for a healthy leg, about f for a
            torque weakened to f, 0 for a zero or locked one, negative for a reversed one;
        spread shift: the refit's error along B, mean log q standardized as the spread score is (see
            scores_and_spreads), minus theirs: about 0 unless the executed torque scatters."""
        act_dim, scale = actions.shape[-1], 1.0 / np.sqrt(self.noise)[:, None]
        old, refit = self.model[:, -act_dim - 1 : -1] * scale, self._ridge(obs, actions, next_obs)[0]
        gain = (old * refit[:, -act_dim - 1 : -1] * scale).sum((1, 2)) / (old * old).sum((1, 2))
        x = np.concatenate([obs, actions, np.ones(obs.shape[:-1] + (1,))], -1).astype(np.float64)
        error = ((next_obs - obs) - np.einsum("and,ade->ane", x, refit)) * scale
        shift = (self._log_q(error, old).mean(1) - np.array(self.spread_mean)) / np.array(self.spread_sd)
        watched = self.watched()

        def others(values, default):
            return np.array(
                [np.median([values[j] for j in watched if j != i] or [default]) for i in range(len(values))]
            )

        return gain / others(gain, 1.0), shift - others(shift, 0.0)

    def window_test(self, obs, actions, next_obs) -> np.ndarray | None:
        """The slow spread test on the latest transitions (n_agents, window_steps, .): refitted, a watched leg
        whose spread shift (refit_evidence) exceeds window_spread is flagged; its window_repeats-th window in a
        row over it is the alarm, score "window", at the first window's step, the last shift as the
        confirmation. A flagged leg's next window below it rejects the flag (another leg over it starts its
        own). Returns the shifts (None: skipped, while a crossing or a candidate stands)."""
        watched = self.watched()
        if self.model is None or self.crossed_at is not None or self.candidate is not None or not watched:
            return None
        shift = self.refit_evidence(obs, actions, next_obs)[1]
        if self.window_flag is not None and shift[self.window_flag[1]] > self.window_spread:
            at, agent, count = self.window_flag
            self.window_flag = (at, agent, count + 1)
        else:
            if self.window_flag is not None:  # a one-off window: the policy's odd states, not a noisy leg
                self.rejected, self.window_flag = self.rejected + 1, None
            agent = max(watched, key=lambda i: shift[i])
            if shift[agent] > self.window_spread:
                self.window_flag = (self.steps, agent, 1)
        if self.window_flag is not None and self.window_flag[2] >= self.window_repeats:
            self.crossed_at, self.crossed_by, self.crossed_score = self.window_flag[0], self.window_flag[1], "window"
            self.confirmation, self.window_flag = round(float(shift[self.window_flag[1]]), 3), None
        return shift

    def fit(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> None:
        """Ridge regression per agent on healthy transitions (n_agents, N, .), and z's and log q's level on
        them. The scripts refit on the replay's transitions older than a margin, so a fresh failure is never
        learned."""
        self.model, self.noise = self._ridge(obs, actions, next_obs)
        z, spread = self.scores_and_spreads(obs, actions, next_obs)
        self.mean, self.sd = z.mean(1).tolist(), (z.std(1) + 1e-6).tolist()
        self.spread_mean, self.spread_sd = spread.mean(1).tolist(), (spread.std(1) + 1e-6).tolist()

    def step(self, obs, actions, next_obs) -> None:
        self.steps += 1
        if self.model is None:
            return
        z, spread = self.scores_and_spreads(obs[:, None], actions[:, None], next_obs[:, None])
        watched = self.watched()
        for stat, value, mean, sd in (
            (self.stat, z[:, 0], self.mean, self.sd),
            (self.spread_stat, spread[:, 0], self.spread_mean, self.spread_sd),
        ):
            standard = np.clip((value - np.array(mean)) / np.array(sd), -3.0, 3.0)  # one odd step: no proof
            common = float(np.median(standard[watched])) if watched else 0.0  # what all legs share is no failure
            for i in watched:
                stat[i] = max(0.0, stat[i] + float(standard[i]) - common - self.slack)
                if self.crossed_at is None and self.candidate is None and stat[i] > self.threshold:
                    score = "effect" if stat is self.stat else "spread"
                    if self.confirm_steps:
                        self.candidate = (self.steps, i, score)  # confirmed (or not) on the steps to come
                    else:
                        self.crossed_at, self.crossed_by, self.crossed_score = self.steps, i, score
        if self.candidate is not None and self.steps > self.candidate[0]:
            self.window.append((np.array(obs), np.array(actions), np.array(next_obs)))  # copies: buffers get reused
            if len(self.window) == self.confirm_steps:
                at, agent, score = self.candidate
                gain, shift = self.refit_evidence(*(np.stack(part, 1) for part in zip(*self.window, strict=True)))
                value = float((gain if score == "effect" else shift)[agent])
                self.confirmation, self.candidate, self.window = round(value, 3), None, []
                if value < self.confirm_gain if score == "effect" else value > self.confirm_spread:
                    self.crossed_at, self.crossed_by, self.crossed_score = at, agent, score
                else:  # refitted on the new states the leg moves as its torques say: the policy's change, not the leg's
                    self.rejected += 1
                    self.restart()

    suspect, watched = detection.MoveDetector.suspect, detection.MoveDetector.watched

    def forget(self, agent: int) -> None:
        detection.MoveDetector.forget(self, agent)
        self.spread_stat, self.candidate, self.window, self.window_flag = [0.0] * self.n_agents, None, [], None

    def restart(self) -> None:
        """Both statistics back to 0, no crossing and no candidate (after a rejected candidate; the offline
        probes, after each alarm they count)."""
        self.stat, self.spread_stat = [0.0] * self.n_agents, [0.0] * self.n_agents
        self.crossed_at, self.crossed_by = None, None
        self.candidate, self.window = None, []  # a window flag stands: a rejected crossing says nothing of it

    def evidence(self, agents) -> dict:
        """An alarm row's evidence of this detector besides the effect CUSUMs (Detector.episode_end's)."""
        evidence = {"spread_cusum": dict(zip(agents, [round(s, 3) for s in self.spread_stat], strict=True))}
        evidence |= {"score": self.crossed_score, "confirmation": self.confirmation}
        return evidence | {"rejected_crossings": self.rejected}

    def state_dict(self) -> dict:
        fitted = self.model is not None
        return {
            "model": self.model.tolist() if fitted else None,
            "noise": self.noise.tolist() if fitted else None,
            "mean": list(self.mean),
            "sd": list(self.sd),
            "stat": list(self.stat),
            "steps": self.steps,
            "spread_mean": list(self.spread_mean),
            "spread_sd": list(self.spread_sd),
            "spread_stat": list(self.spread_stat),
            "candidate": self.candidate,
            "rejected": self.rejected,
            "window": [[part.tolist() for part in step] for step in self.window],
            "confirmation": self.confirmation,
            "fitted_episode": self.fitted_episode,
            "window_flag": self.window_flag,
            "crossed_at": self.crossed_at,
            "crossed_by": self.crossed_by,
            "crossed_score": self.crossed_score,
            "ignored": list(self.ignored),
        }

    def load_state_dict(self, state: dict) -> None:
        fitted = state["model"] is not None
        self.model = np.array(state["model"]) if fitted else None
        self.noise = np.array(state["noise"]) if fitted else None
        self.mean, self.sd, self.stat = list(state["mean"]), list(state["sd"]), list(state["stat"])
        self.spread_mean, self.spread_sd = list(state["spread_mean"]), list(state["spread_sd"])
        self.spread_stat = list(state["spread_stat"])
        candidate = state.get("candidate")  # older checkpoints: none pending, none rejected
        self.candidate = None if candidate is None else tuple(candidate)
        self.window = [tuple(np.array(part) for part in step) for step in state.get("window", [])]
        self.rejected, self.confirmation = state.get("rejected", 0), state.get("confirmation")
        self.fitted_episode = state.get("fitted_episode")
        flag = state.get("window_flag")  # older checkpoints: no window flagged
        self.window_flag = None if flag is None else tuple(flag)
        self.crossed_score = state.get("crossed_score")
        self.steps, self.crossed_at, self.crossed_by = state["steps"], state["crossed_at"], state["crossed_by"]
        self.ignored = list(state.get("ignored", []))


def refit(detector: detection.Detector, memory, episode: int) -> None:
    """The Ant scripts' call at every episode's end: (re)fit the DynamicsDetector on the replay memory
    (arrays (n_agents, capacity, dim), circular at memory.pos) when due and the memory is long enough, after
    the window test on its latest window_steps transitions (once per episode: a resumed run's call repeats
    nothing). While the window test has a leg flagged the model stands, so its next window meets the same
    model."""
    moves, needed = detector.moves, FIT_WINDOW + FIT_MARGIN
    if memory.size < needed or (moves.model is not None and episode % REFIT_EVERY) or moves.fitted_episode == episode:
        return
    if moves.window_steps and memory.size >= moves.window_steps:  # tested against a model that never saw it
        latest = (memory.pos - moves.window_steps + np.arange(moves.window_steps)) % memory.capacity
        moves.window_test(memory.obs[:, latest], memory.actions[:, latest], memory.next_obs[:, latest])
    moves.fitted_episode = episode
    if moves.window_flag is not None:
        return
    idx = (memory.pos - needed + np.arange(FIT_WINDOW)) % memory.capacity  # oldest first, margin left out
    moves.fit(memory.obs[:, idx], memory.actions[:, idx], memory.next_obs[:, idx])


class Alarms(detection.Alarms):
    """detection.Alarms on the Ant: after its alarm check, at every episode's end, the DynamicsDetector is
    (re)fitted on the replay memory when due (``refit``)."""

    def episode_end(self, episode: int, team_return: float | None, global_step: int, memory=None):
        change = super().episode_end(episode, team_return, global_step)
        if memory is not None:
            refit(self.detector, memory, episode)
        return change


def monitor(options, schedule, agents):
    """The Ant scripts' monitor, from their options: --detection oracle (the schedule), or the detector of
    behaviour (the DynamicsDetector, CUSUM threshold --detection-threshold) or of the team return
    (--return-threshold), with the Ant's refit."""
    if options.detection == "oracle":
        return detection.Oracle(schedule)
    moves = DynamicsDetector(len(agents), options.detection_threshold)
    return Alarms(detection.Detector(options.detection, agents, moves, options.return_threshold))
