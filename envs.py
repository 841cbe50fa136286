"""Environments for the Collaborative Adaptation experiments.

The grid-world of the paper's discrete experiment, a PettingZoo ``ParallelEnv`` in pure Python/numpy, and what
both worlds share (``failed_agents``, ``malfunction_schedule``, ``episode_seed``). The MuJoCo Ant is ant_env.py's;
its names (``envs.make_ant``, ...) are reachable from here too, imported (with mujoco) only when asked for.

Grid-world rules (docs/environments.md, "The grid-world", has the full text and a picture):

* Layout: an ASCII map, rows split by ``/`` (or newlines): ``.`` empty, ``*`` resource, an agent's first
  letter (``b``lue, ``r``ed, ``o``range, ``g``reen, also ``p y c m``). Row 0 is the top.
* Actions: 0 idle, 1 up, 2 down, 3 left, 4 right. All agents act simultaneously.
* Moves go only into cells that are inside the grid and free at the start of the step. Moving into a
  cell held by an agent that is idle this step (or malfunctioning) is a *push*: the idle agent moves one
  cell further in that direction if that cell is inside and free; the pusher stays where it is. Moving
  into a cell held by an agent that is itself moving is blocked, even if that agent leaves (no swaps, no
  following). Every successful move or push claims a destination cell; if two claims name the same cell,
  or two agents push the same idle agent, none of them happens. A blocked agent simply stays.
* Rewards, after all moves: +10 to the agent that first occupies an unconsumed resource (walking or
  pushed); each agent *not* on a resource cell (consumed or not: a safe spot) gets -(number of resources
  still unconsumed after this step's consumption); the pusher gets +push_reward per successful push.
* The episode terminates when every resource is consumed and is truncated after ``max_steps`` steps.
* Observation (the same for every agent, and ``state()``): each agent's (row, col) scaled to [0, 1], in
  ``possible_agents`` order, then one consumed flag per resource (row-major order).
* ``set_malfunction(agent)`` replaces that agent's action by idle from then on (it can still be pushed);
  it persists across ``reset()`` until ``set_malfunction(None)``; ``set_malfunction([a, b])`` fails both.

The training scripts use the dict-free fast path ``reset_array``/``step_array``; the PettingZoo API wraps
the same core, so both give identical results.
"""

from __future__ import annotations

import importlib
import math
import types
from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

AGENTS = ("blue", "red", "orange", "green")
DEFAULT_LAYOUT = "*..*/.br./.og./*..*"
IDLE, UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3, 4
ACTION_NAMES = ("idle", "up", "down", "left", "right")
REVERSED = (IDLE, DOWN, UP, RIGHT, LEFT)  # what a "reversed" agent does for each chosen action
GRID_MALFUNCTIONS = ("immobile", "random", "reversed")
CONSUME_REWARD = 10.0
# Layout letter -> agent name; possible_agents follow this order, so the default layout gives AGENTS.
AGENT_LETTERS = {name[0]: name for name in ("blue", "red", "orange", "green", "purple", "yellow", "cyan", "magenta")}
AGENT_COLOURS = {"blue": (31, 119, 180), "red": (214, 39, 40), "orange": (255, 127, 14), "green": (44, 160, 44)}
AGENT_COLOURS |= {"purple": (148, 103, 189), "yellow": (188, 189, 34), "cyan": (23, 190, 207)}
AGENT_COLOURS |= {"magenta": (227, 119, 194)}
_DELTAS = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))
# Normalises any integer-like action (python or numpy int, 2.0) to a python int; anything else -> None.
_ACTION_INDEX = {a: a for a in range(len(ACTION_NAMES))}


def parse_layout(layout: str) -> tuple[int, int, dict[str, tuple[int, int]], list[tuple[int, int]]]:
    """Parse an ASCII map into (n_rows, n_cols, {agent: (row, col)}, [resource (row, col), ...])."""
    if not isinstance(layout, str) or not layout.strip():
        raise ValueError("layout is empty")
    rows = [row.strip() for row in layout.strip().replace("\n", "/").split("/")]
    if any(not row for row in rows):
        raise ValueError(f"layout {layout!r} has an empty row")
    if len({len(row) for row in rows}) > 1:
        raise ValueError(f"layout {layout!r} has ragged rows (lengths {[len(row) for row in rows]})")
    agents: dict[str, tuple[int, int]] = {}
    resources = []
    for r, row in enumerate(rows):
        for c, ch in enumerate(row):
            if ch == "*":
                resources.append((r, c))
            elif ch in AGENT_LETTERS:
                name = AGENT_LETTERS[ch]
                if name in agents:
                    raise ValueError(f"layout has agent {ch!r} ({name}) twice: at {agents[name]} and {(r, c)}")
                agents[name] = (r, c)
            elif ch != ".":
                raise ValueError(
                    f"layout has unknown letter {ch!r} at row {r}, column {c} "
                    f"(use '.' empty, '*' resource, agent letters {''.join(AGENT_LETTERS)})"
                )
    if not agents:
        raise ValueError(f"layout {layout!r} has no agents")
    if not resources:
        raise ValueError(f"layout {layout!r} has no resources ('*')")
    ordered = {name: agents[name] for name in AGENT_LETTERS.values() if name in agents}
    return len(rows), len(rows[0]), ordered, resources


class GridWorld(ParallelEnv):
    """The paper's cooperative resource-collection grid-world with pushing and malfunctions."""

    metadata = {"name": "gridworld_v0", "render_modes": ["human", "ansi", "rgb_array"], "render_fps": 4}

    def __init__(self, layout=DEFAULT_LAYOUT, max_steps=25, push_reward=1.0, render_mode=None, max_cycles=None):
        max_steps = max_steps if max_cycles is None else max_cycles  # PettingZoo's name for the step limit
        if isinstance(max_steps, bool) or not isinstance(max_steps, int | np.integer) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
        if not isinstance(push_reward, int | float | np.number) or not math.isfinite(push_reward):
            raise ValueError(f"push_reward must be a finite number, got {push_reward!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None, 'human', 'ansi' or 'rgb_array', got {render_mode!r}")
        self.layout, self.max_steps, self.push_reward = layout, int(max_steps), float(push_reward)
        self.render_mode = render_mode
        self.n_rows, self.n_cols, starts, self.resource_cells = parse_layout(layout)
        self.possible_agents = list(starts)
        self.agents = list(starts)
        self.n_agents = len(starts)
        self.n_resources = len(self.resource_cells)
        self.obs_dim = 2 * self.n_agents + self.n_resources
        self._letters = [next(k for k, v in AGENT_LETTERS.items() if v == a) for a in starts]

        # Flat cell index = row * n_cols + col; lookup tables keep the step loop in plain Python ints.
        rows, cols = self.n_rows, self.n_cols
        self._start = [r * cols + c for r, c in starts.values()]
        self._next = []
        for cell in range(rows * cols):
            r, c = divmod(cell, cols)
            targets = []
            for dr, dc in _DELTAS:
                inside = 0 <= r + dr < rows and 0 <= c + dc < cols
                targets.append((r + dr) * cols + c + dc if inside else -1)
            self._next.append(tuple(targets))
        self._resource_of = [-1] * (rows * cols)
        for k, (r, c) in enumerate(self.resource_cells):
            self._resource_of[r * cols + c] = k
        self._coords = [
            (r / (rows - 1) if rows > 1 else 0.0, c / (cols - 1) if cols > 1 else 0.0)
            for r, c in (divmod(cell, cols) for cell in range(rows * cols))
        ]

        box = spaces.Box(0.0, 1.0, shape=(self.obs_dim,), dtype=np.float32)
        self.observation_spaces = {a: box for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(len(ACTION_NAMES)) for a in self.possible_agents}
        self.state_space = spaces.Box(0.0, 1.0, shape=(self.obs_dim,), dtype=np.float32)
        self._failed: tuple[int, ...] = ()  # indices of the malfunctioning agents, in the order they failed
        self.malfunction_mode = "immobile"
        self.np_random, _ = seeding.np_random(None)
        self._reset_core()

    # ----- spaces and malfunction -----
    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def action_space(self, agent):
        return self.action_spaces[agent]

    @property
    def malfunctioning(self) -> str | None:
        """The (first) malfunctioning agent, or None; ``failed`` lists them all."""
        return self.possible_agents[self._failed[0]] if self._failed else None

    @property
    def failed(self) -> tuple[str, ...]:
        return tuple(self.possible_agents[i] for i in self._failed)

    def set_malfunction(self, agent: str | Sequence[str] | None, mode: str = "immobile") -> None:
        """From now on (across resets) ``agent`` malfunctions (a sequence: each of them); None clears it.
        Modes (GRID_MALFUNCTIONS): immobile, it acts idle whatever it chooses (the paper's; it can be pushed);
        random, its action is replaced by a uniformly random one (from the env's np_random); reversed,
        up/down and left/right swap."""
        if mode not in GRID_MALFUNCTIONS:
            raise ValueError(f"unknown malfunction mode {mode!r}; choose one of {', '.join(GRID_MALFUNCTIONS)}")
        agents = failed_agents(agent, self.possible_agents)
        self._failed = tuple(self.possible_agents.index(a) for a in agents)
        self.malfunction_mode = mode

    # ----- core (shared by both APIs) -----
    def _reset_core(self):
        self._pos = list(self._start)
        self._occupant = [-1] * (self.n_rows * self.n_cols)
        for i, cell in enumerate(self._pos):
            self._occupant[cell] = i
        self._consumed = [0] * self.n_resources
        self._left = self.n_resources
        self._t = 0
        self._done = False

    def _obs_list(self):
        out = []
        coords = self._coords
        for cell in self._pos:
            out += coords[cell]
        out += self._consumed
        return out

    def _step_core(self, actions):
        """Advance one step; returns per-agent lists (rewards, consumed, penalty, pushes) and the end flags."""
        if self._done:
            raise RuntimeError("step called after the episode ended; call reset() first")
        n = self.n_agents
        if len(actions) != n:
            raise ValueError(f"expected {n} actions, got {len(actions)}")
        acts = list(map(_ACTION_INDEX.get, actions))
        if None in acts:
            raise ValueError(f"actions must be integers in 0..{len(ACTION_NAMES) - 1}, got {list(actions)}")
        mode = self.malfunction_mode
        for m in self._failed:
            if mode == "immobile":
                acts[m] = IDLE
            elif mode == "reversed":
                acts[m] = REVERSED[acts[m]]
            else:  # random: a uniform action, drawn from the env's own generator
                acts[m] = int(self.np_random.integers(len(ACTION_NAMES)))
        pos, occupant, nxt = self._pos, self._occupant, self._next

        # Each mover proposes one claim (destination cell, mover, pushed agent or -1) using start-of-step cells.
        claims = []
        for i in range(n):
            a = acts[i]
            if a == IDLE:
                continue
            target = nxt[pos[i]][a]
            if target < 0:
                continue  # off the grid
            k = occupant[target]
            if k < 0:
                claims.append((target, i, -1))
            elif acts[k] == IDLE:
                beyond = nxt[target][a]
                if beyond >= 0 and occupant[beyond] < 0:
                    claims.append((beyond, i, k))
            # else: the cell's agent is moving itself; no following into vacated cells.
        pushes = [0] * n
        if len(claims) > 1:
            pushed = [c[2] for c in claims if c[2] >= 0]
            if len(pushed) != len(set(pushed)):  # an idle agent pushed from two sides stays
                claims = [c for c in claims if c[2] < 0 or pushed.count(c[2]) == 1]
            dests = [c[0] for c in claims]
            if len(dests) != len(set(dests)):  # contested cell: every claimant stays
                claims = [c for c in claims if dests.count(c[0]) == 1]
        # Destinations were free at the start, so applying claims in any order gives the same result.
        for target, i, k in claims:
            mover = i if k < 0 else k
            occupant[pos[mover]] = -1
            occupant[target] = mover
            pos[mover] = target
            if k >= 0:
                pushes[i] = 1

        resource_of, flags = self._resource_of, self._consumed
        consumed = [0] * n
        for i, cell in enumerate(pos):
            res = resource_of[cell]
            if res >= 0 and not flags[res]:
                flags[res] = 1
                consumed[i] = 1
                self._left -= 1
        left = -float(self._left)
        penalty = [0.0 if resource_of[cell] >= 0 else left for cell in pos]
        pr = self.push_reward
        rewards = [CONSUME_REWARD * c + p + pr * q for c, p, q in zip(consumed, penalty, pushes, strict=True)]
        self._t += 1
        terminated = self._left == 0
        truncated = not terminated and self._t >= self.max_steps
        self._done = terminated or truncated
        return rewards, consumed, penalty, pushes, terminated, truncated

    # ----- fast path (no dicts) -----
    def reset_array(self, seed=None) -> np.ndarray:
        """Reset; returns observations as an (n_agents, obs_dim) float32 array (rows identical)."""
        if seed is not None:
            self.np_random, _ = seeding.np_random(seed)
        self._reset_core()
        self.agents = list(self.possible_agents)
        obs = np.empty((self.n_agents, self.obs_dim), dtype=np.float32)
        obs[:] = self._obs_list()
        return obs

    def step_array(self, actions):
        """Step with an (n_agents,) int array; returns (obs, rewards, terminated, truncated, info)."""
        acts = actions.tolist() if isinstance(actions, np.ndarray) else list(actions)
        rewards, consumed, penalty, pushes, terminated, truncated = self._step_core(acts)
        if self._done:
            self.agents = []
        # One conversion for all per-agent numbers (rows are views): the fast path's cost is array creation.
        parts = np.array([rewards, consumed, penalty, pushes], dtype=np.float32)
        info = {"consumed": parts[1], "penalty": parts[2], "pushes": parts[3]}
        obs = np.empty((self.n_agents, self.obs_dim), dtype=np.float32)
        obs[:] = self._obs_list()
        return obs, parts[0], terminated, truncated, info

    # ----- PettingZoo API -----
    def reset(self, seed=None, options=None):
        """PettingZoo reset; ``options`` is accepted and ignored (the start state is fixed by the layout)."""
        obs = self.reset_array(seed)[0]
        return {a: obs.copy() for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("step called after the episode ended; call reset() first")
        try:
            acts = [actions[a] for a in self.possible_agents]
        except KeyError as e:
            raise ValueError(f"no action given for agent {e.args[0]!r}") from None
        rewards, consumed, penalty, pushes, terminated, truncated = self._step_core(acts)
        obs = np.array(self._obs_list(), dtype=np.float32)
        agents = self.agents
        observations, rews, terms, truncs, infos = {}, {}, {}, {}, {}
        for i, a in enumerate(agents):
            observations[a] = obs.copy()
            rews[a] = rewards[i]
            terms[a] = terminated
            truncs[a] = truncated
            infos[a] = {"consumed": consumed[i], "penalty": penalty[i], "pushes": pushes[i]}
        if self._done:
            self.agents = []
        return observations, rews, terms, truncs, infos

    def state(self) -> np.ndarray:
        return np.array(self._obs_list(), dtype=np.float32)

    def close(self):
        pass

    # ----- rendering -----
    def render(self):
        """PettingZoo's render: "ansi" the text grid ("human" prints it), "rgb_array" a small picture; drawn by
        gridworld_render.py, which is imported only when a picture is asked for (training never draws)."""
        if self.render_mode is None:
            return None
        import gridworld_render

        if self.render_mode == "rgb_array":
            return gridworld_render.rgb(self)
        text = gridworld_render.ansi(self)
        if self.render_mode == "human":
            print(text, flush=True)
            return None
        return text


def make_gridworld(**kwargs) -> GridWorld:
    """The grid-world ParallelEnv (kwargs as for GridWorld, PettingZoo's max_cycles too); PettingZoo's name for it
    is gridworld_parallel_env. Malfunction: env.set_malfunction("green") after reset(); None clears it."""
    return GridWorld(**kwargs)


def _aec(parallel_fn):
    def env(**kwargs):
        from pettingzoo.utils.conversions import parallel_to_aec

        return parallel_to_aec(parallel_fn(**kwargs))

    env.__doc__ = f"The AEC (turn-by-turn) view of {parallel_fn.__name__}(**kwargs), via parallel_to_aec."
    return env


gridworld_parallel_env = make_gridworld  # the PettingZoo-style factory
gridworld_env = _aec(gridworld_parallel_env)
# The PettingZoo module convention, matching metadata["name"]: gridworld_v0.parallel_env(), .env()
gridworld_v0 = types.SimpleNamespace(parallel_env=gridworld_parallel_env, env=gridworld_env)


def failed_agents(agent: str | Sequence[str] | None, known: Sequence[str]) -> list[str]:
    """set_malfunction's argument as a list: one name, several (each failing once) or None for nobody."""
    agents = [agent] if isinstance(agent, str) else list(agent or [])
    for a in agents:
        if a not in known:
            raise ValueError(f"unknown agent {a!r} for the malfunction (agents: {', '.join(known)})")
    if len(set(agents)) != len(agents):
        raise ValueError(f"an agent can malfunction only once, got {agents}")
    return agents


def malfunction_schedule(options, agents: Sequence[str]) -> list[tuple[int, str | None]]:
    """A run's failures in time order, [(episode, agent), ...], from the scripts' options: --malfunction-agent
    ('none': nobody) at --malfunction-episode, then each AGENT@EPISODE of --later-malfunctions (e.g. blue@12000).
    Raises ValueError naming a bad item, an agent failing twice, episodes out of order, or a failure at or beyond
    --total-episodes."""
    agent, episode, total_episodes = options.malfunction_agent, options.malfunction_episode, options.total_episodes
    schedule = [(episode, None if agent == "none" else agent)]
    for item in options.later_malfunctions:
        name, sep, at = item.partition("@")
        if not sep or not at.strip().isdigit():
            raise ValueError(f"--later-malfunctions {item!r}: expected AGENT@EPISODE, e.g. blue@12000")
        if name not in agents:
            raise ValueError(f"--later-malfunctions {item!r}: unknown agent {name!r} (agents: {', '.join(agents)})")
        schedule.append((int(at), name))
    if len(schedule) > 1 and schedule[0][1] is None:
        raise ValueError("--later-malfunctions needs a --malfunction-agent (not none) to fail first")
    names, episodes = [a for _, a in schedule], [e for e, _ in schedule]
    if len(set(names)) != len(names):
        raise ValueError(f"an agent can malfunction only once, got {', '.join(map(str, names))}")
    if episodes != sorted(set(episodes)):
        raise ValueError(f"the malfunctions must come one after another, got episodes {episodes}")
    if episodes[-1] >= total_episodes:
        raise ValueError(f"a malfunction at episode {episodes[-1]} is not below --total-episodes {total_episodes}")
    return schedule


def greedy_episode(env: GridWorld, act, frames: list | None = None, seed: int | None = None):
    """One episode of the policy ``act`` ((n_agents, obs_dim) array -> actions) on the fast path; the
    grid-world and a greedy policy are deterministic (but for a random-mode malfunction, whose draws ``seed``
    fixes), so one episode is the exact test. Returns each agent's episode reward, the episode length and
    which agents consumed a resource; ``frames`` collects renders."""
    obs = env.reset_array(seed)
    returns, consumed, length = np.zeros(env.n_agents), np.zeros(env.n_agents, bool), 0
    if frames is not None:
        frames.append(env.render())
    while True:
        obs, rewards, terminated, truncated, info = env.step_array(act(obs))
        returns, consumed, length = returns + rewards, consumed | (info["consumed"] > 0), length + 1
        if frames is not None:
            frames.append(env.render())
        if terminated or truncated:
            return returns, length, consumed


def grid_row(loop, agents, returns, length, consumed, epsilon) -> dict:
    """The grid-world's greedy row of eval.jsonl: the greedy episode's rewards per agent, its length and who
    consumed a resource (greedy_episode's), beside the training returns since the previous row (``loop.window``,
    their mean per agent)."""
    summed = np.zeros(len(agents))
    for episode_return in loop.window:  # in episode order, as a running sum would add them
        summed = summed + episode_return
    train = dict(zip(agents, (summed / len(loop.window)).tolist(), strict=True))
    returns = dict(zip(agents, returns.tolist(), strict=True))
    row = dict(episode=loop.episode, global_step=loop.global_step, phase=loop.phase)
    row |= dict(team_return=float(np.sum(list(returns.values()))), returns=returns)
    row |= dict(train_team_return=sum(train.values()), train_returns=train, team_return_std=0.0, n_episodes=1)
    consumed = dict(zip(agents, consumed.tolist(), strict=True))
    return row | dict(episode_length=length, consumed=consumed, epsilon=epsilon)


def episode_seed(seed: int, stream: int, index: int) -> int:
    """An env seed for every (run seed, stream, episode): the env's RNG then never needs checkpointing, and a
    stream (0 training, 1 evaluation, 2 tests) never perturbs another."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1)[0])


# The Ant's names live in ant_env.py, imported when one is first asked for: envs.make_ant(...) and
# `from envs import make_ant` work, and `import envs` imports neither mujoco nor gymnasium_robotics.
ANT_NAMES = ("make_ant", "MaMuJoCoTeam", "TeamParallelEnv", "ant_parallel_env", "ant_env", "ant_team_v0")
ANT_NAMES += ("evaluate_team", "MALFUNCTION_MODES", "DEFAULT_STRENGTH", "MAMUJOCO_SCENARIOS")


def __getattr__(name: str):
    if name in ANT_NAMES:
        return getattr(importlib.import_module("ant_env"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
