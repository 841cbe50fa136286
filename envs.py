"""Environments for the Collaborative Adaptation experiments.

Top half: the multi-agent grid-world of the paper's discrete experiment, a PettingZoo ``ParallelEnv`` in
pure Python/numpy. Bottom half: the multi-agent MuJoCo Ant (``make_ant``, ``MaMuJoCoTeam``).

Grid-world rules (README "The grid-world" has the full text and a picture):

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

import contextlib
import io
import math
import numbers
import os
import types
import warnings
from collections.abc import Sequence

# MuJoCo picks its GL backend at import time; offscreen EGL works headless (set before anything imports it).
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium
import numpy as np
import pettingzoo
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
AGENT_LETTERS = {
    "b": "blue",
    "r": "red",
    "o": "orange",
    "g": "green",
    "p": "purple",
    "y": "yellow",
    "c": "cyan",
    "m": "magenta",
}
AGENT_COLOURS = {
    "blue": (31, 119, 180),
    "red": (214, 39, 40),
    "orange": (255, 127, 14),
    "green": (44, 160, 44),
    "purple": (148, 103, 189),
    "yellow": (188, 189, 34),
    "cyan": (23, 190, 207),
    "magenta": (227, 119, 194),
}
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
        if self.render_mode == "human":  # the text grid, printed
            print(self._render_ansi(), flush=True)
            return None
        if self.render_mode == "ansi":
            return self._render_ansi()
        if self.render_mode == "rgb_array":
            return self._render_rgb()
        return None

    def _render_ansi(self) -> str:
        """Text grid: '.' empty, '*' resource, 'x' consumed resource, agent letters (capital = malfunctioning)."""
        grid = [["."] * self.n_cols for _ in range(self.n_rows)]
        for k, (r, c) in enumerate(self.resource_cells):
            grid[r][c] = "x" if self._consumed[k] else "*"
        for i, cell in enumerate(self._pos):
            r, c = divmod(cell, self.n_cols)
            grid[r][c] = self._letters[i].upper() if i in self._failed else self._letters[i]
        header = f"step {self._t}/{self.max_steps}, resources left {self._left}"
        if self._failed:
            header += f", malfunctioning: {', '.join(self.failed)}"
        return "\n".join([header] + [" ".join(row) for row in grid])

    def _render_rgb(self, cell: int = 32) -> np.ndarray:
        """A small picture: coloured agent squares, gold diamonds (resources; grey outline once consumed),
        and a black cross on the malfunctioning agent."""
        img = np.full((self.n_rows * cell + 1, self.n_cols * cell + 1, 3), 245, dtype=np.uint8)
        img[::cell, :] = 200
        img[:, ::cell] = 200
        yy, xx = np.mgrid[0:cell, 0:cell]
        dist = np.abs(yy - cell / 2) + np.abs(xx - cell / 2)
        full, ring = dist <= 0.36 * cell, (dist <= 0.36 * cell) & (dist >= 0.28 * cell)
        inset = cell // 5
        cross = (np.abs(yy - xx) <= 1) | (np.abs(yy + xx - (cell - 1)) <= 1)
        cross &= (yy >= inset) & (yy < cell - inset) & (xx >= inset) & (xx < cell - inset)
        for k, (r, c) in enumerate(self.resource_cells):
            patch = img[r * cell + 1 : (r + 1) * cell, c * cell + 1 : (c + 1) * cell]
            if self._consumed[k]:
                patch[ring[1:, 1:]] = (160, 160, 160)
            else:
                patch[full[1:, 1:]] = (230, 180, 20)
        for i, pos in enumerate(self._pos):
            r, c = divmod(pos, self.n_cols)
            patch = img[r * cell : (r + 1) * cell, c * cell : (c + 1) * cell]
            patch[inset : cell - inset, inset : cell - inset] = AGENT_COLOURS[self.possible_agents[i]]
            if i in self._failed:
                patch[cross] = 0
        return img


def make_gridworld(**kwargs) -> GridWorld:
    """Build the grid-world (keyword arguments as for GridWorld)."""
    return GridWorld(**kwargs)


def _aec(parallel_fn):
    def env(**kwargs):
        from pettingzoo.utils.conversions import parallel_to_aec

        return parallel_to_aec(parallel_fn(**kwargs))

    env.__doc__ = f"The AEC (turn-by-turn) view of {parallel_fn.__name__}(**kwargs), via parallel_to_aec."
    return env


def gridworld_parallel_env(**kwargs) -> GridWorld:
    """PettingZoo-style factory: the grid-world ParallelEnv (kwargs as for GridWorld, max_cycles too).
    Malfunction: env.set_malfunction("green") after reset(); env.set_malfunction(None) clears it."""
    return GridWorld(**kwargs)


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


def malfunction_schedule(
    agent: str, episode: int, later: Sequence[str], agents: Sequence[str], total_episodes: int
) -> list[tuple[int, str | None]]:
    """The scripts' failures in time order, [(episode, agent), ...]: ``agent`` ('none': nobody) at
    ``episode``, then each ``AGENT@EPISODE`` of ``later`` (e.g. ``blue@12000``). Raises ValueError naming a
    bad item, an agent failing twice, episodes out of order, or a failure at or beyond ``total_episodes``."""
    schedule = [(episode, None if agent == "none" else agent)]
    for item in later:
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


def save_animation(frames: list[np.ndarray], path: str, fps: int = 4) -> None:
    """Write RGB frames to ``path`` as a .gif (imageio/pillow) or .mp4 (imageio-ffmpeg)."""
    import imageio.v2 as imageio  # lazy: only needed when videos are captured

    if len(frames) == 0:
        raise ValueError("save_animation: no frames to write")
    if fps <= 0:
        raise ValueError(f"save_animation: fps must be positive, got {fps}")
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise ValueError(f"save_animation: unsupported file type {ext!r} for {path!r} (use .gif or .mp4)")
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    if ext == ".gif":
        imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    else:
        # H.264 wants sides divisible by 16; pad with edge pixels instead of letting ffmpeg rescale.
        h, w = frames[0].shape[:2]
        pad = ((0, -h % 16), (0, -w % 16), (0, 0))
        frames = [np.pad(f, pad, mode="edge") for f in frames]
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)


# ---------------------------------------------------------------------------------------------------------
# Multi-agent Ant: Gymnasium-Robotics MaMuJoCo v1 with the paper's reward, leg malfunctions and a fast path.
#
# make_ant() builds the stock MaMuJoCo env ("Ant", "4x2": one agent per leg) with the paper's reward
# (healthy 0.01 + dx/dt - ctrl cost, no contact cost, 100 steps, no height termination; -100 and the end
# of the episode when the torso turns upside down) and wraps it in MaMuJoCoTeam, which the training
# scripts step with arrays:
#   obs (n_agents, obs_dim) float32, one shared team reward, and an info dict with the torso x, y.
# The fast path steps the physics once per env step with one global action and cuts every agent's
# observation out of the global observation with a single fancy index built from MaMuJoCo's own
# observation_factorization (identical to MaMuJoCo's per-agent observations; tests/test_ant_env.py).
# mujoco and gymnasium_robotics are imported lazily so that the grid-world never pays for them.
# ---------------------------------------------------------------------------------------------------------
MALFUNCTION_MODES = ("zero", "lock", "weak", "noisy", "reversed")
DEFAULT_STRENGTH = {"weak": 0.25, "noisy": 0.5}  # weak: torque factor in [0, 1]; noisy: noise std > 0
# Rendering only: each agent's leg in its own colour (as in the paper's figure), a failed leg in grey.
LEG_COLOURS = ((0.12, 0.47, 0.71, 1), (0.84, 0.15, 0.16, 1), (1.0, 0.5, 0.05, 1), (0.17, 0.63, 0.17, 1))
FAILED_LEG_COLOUR = (0.3, 0.3, 0.3, 1)
MAMUJOCO_SCENARIOS = (
    "Ant",
    "HalfCheetah",
    "Hopper",
    "HumanoidStandup",
    "Humanoid",
    "Reacher",
    "Swimmer",
    "Pusher",
    "Walker2d",
    "InvertedPendulum",
    "InvertedDoublePendulum",
    "ManySegmentSwimmer",
    "ManySegmentAnt",
    "CoupledHalfCheetah",
)


def _body_parameters(scenario: str) -> set[str]:
    """Keyword arguments the scenario's single-agent Gymnasium MuJoCo env accepts (HalfCheetah has no
    healthy reward, so the paper's Ant options are passed only to bodies that have them)."""
    if scenario == "CoupledHalfCheetah":  # built by MaMuJoCo itself, takes no options
        return set()
    import inspect

    from gymnasium.envs.registration import load_env_creator

    env_id = {"ManySegmentAnt": "Ant-v5", "ManySegmentSwimmer": "Swimmer-v5"}.get(scenario, f"{scenario}-v5")
    return set(inspect.signature(load_env_creator(gymnasium.spec(env_id).entry_point)).parameters)


def _upside_down(qx: float, qy: float) -> bool:
    """The torso's up axis points below the horizon: its world z, 1 - 2(qx^2 + qy^2), is negative."""
    return 1.0 - 2.0 * (qx * qx + qy * qy) < 0.0


def _is_finite_number(value) -> bool:
    try:
        return not isinstance(value, bool | str) and math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


def make_ant(
    scenario: str = "Ant",
    agent_conf: str | None = "4x2",
    agent_obsk: int = 1,
    healthy_reward: float = 0.01,
    contact_cost_weight: float = 0.0,
    max_episode_steps: int = 100,
    upside_down_penalty: float = 100.0,
    terminate_upside_down: bool = True,
    render_mode: str | None = None,
    camera_name: str = "track",
    healthy_z_range: tuple[float, float] = (-math.inf, math.inf),
    **env_kwargs,
) -> MaMuJoCoTeam:
    """The paper's multi-agent Ant (defaults) or another MaMuJoCo body, as a MaMuJoCoTeam.

    healthy_reward, contact_cost_weight, healthy_z_range and terminate_when_unhealthy=False go to the
    single-agent env where it has them (Ant, Hopper, Walker2d, Humanoid); healthy_z_range defaults to
    "any height" so the stable reward is paid every step the torso is not upside down [inferred].
    env_kwargs go to gymnasium.make(f"{scenario}-v5") unchanged and override the above (e.g.
    terminate_when_unhealthy=True, ctrl_cost_weight=0.5, frame_skip=5, width=480).
    """
    if scenario not in MAMUJOCO_SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; MaMuJoCo has {', '.join(MAMUJOCO_SCENARIOS)}")
    if not isinstance(agent_obsk, int) or isinstance(agent_obsk, bool) or agent_obsk < 0:
        raise ValueError(f"agent_obsk must be an int >= 0, got {agent_obsk!r}")
    if not isinstance(max_episode_steps, int) or isinstance(max_episode_steps, bool) or max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be an int >= 1, got {max_episode_steps!r}")
    for name, value in [
        ("healthy_reward", healthy_reward),
        ("contact_cost_weight", contact_cost_weight),
        ("upside_down_penalty", upside_down_penalty),
    ]:
        if not _is_finite_number(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
    if len(healthy_z_range) != 2 or not all(isinstance(v, numbers.Real) for v in healthy_z_range):
        raise ValueError(f"healthy_z_range must be (low, high), got {healthy_z_range!r}")
    if render_mode not in (None, "rgb_array", "depth_array", "human"):
        raise ValueError(f"render_mode must be None, 'rgb_array', 'depth_array' or 'human', got {render_mode!r}")

    # gymnasium_robotics announces an unrelated Adroit reward change on import; keep stderr for our errors.
    with contextlib.redirect_stderr(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from gymnasium_robotics import mamujoco_v1

    try:
        mamujoco_v1.get_parts_and_edges(scenario, agent_conf)
    except Exception:
        raise ValueError(f"agent_conf {agent_conf!r} is not a MaMuJoCo factorization of {scenario}") from None

    accepted = _body_parameters(scenario)
    paper = {
        "healthy_reward": healthy_reward,
        "contact_cost_weight": contact_cost_weight,
        "healthy_z_range": tuple(healthy_z_range),
        "terminate_when_unhealthy": False,
    }
    kwargs = {k: v for k, v in paper.items() if k in accepted} | env_kwargs
    if scenario != "CoupledHalfCheetah":
        kwargs["max_episode_steps"] = max_episode_steps
    if render_mode is not None:
        kwargs["camera_name"] = camera_name
    try:
        mamujoco = mamujoco_v1.parallel_env(
            scenario, agent_conf, agent_obsk=agent_obsk, render_mode=render_mode, **kwargs
        )
    except TypeError as e:  # a misspelt or foreign env_kwargs name
        raise ValueError(f"{scenario}: {e}") from None
    return MaMuJoCoTeam(mamujoco, max_episode_steps, upside_down_penalty, terminate_upside_down)


class MaMuJoCoTeam:
    """Array interface to a MaMuJoCo env: one (n_agents, act_dim) action in, one shared team reward out.

    Reward: the body's own reward (Ant: reward_healthy + reward_forward + reward_ctrl, with reward_ctrl
    = -ctrl_cost <= 0); a step that ends upside down (torso up-axis world z = 1 - 2(qx^2 + qy^2) < 0,
    bodies with a free joint only) instead returns -upside_down_penalty and, by default, terminates.
    Malfunction (set_malfunction): the failed agent's actuators get zero control in the zero and lock modes (applied
    to the global action, so the ctrl cost excludes them); "lock" also holds its joints at the angles
    they had at failure by narrowing model.jnt_range to that angle, kept across reset().
    """

    def __init__(self, mamujoco, max_episode_steps: int, upside_down_penalty: float, terminate_upside_down: bool):
        import mujoco
        from gymnasium.envs.mujoco.ant_v5 import AntEnv

        self._mj_step, self._mj_rne, self._mj_forward = (
            mujoco.mj_step,
            mujoco.mj_rnePostConstraint,
            mujoco.mj_forward,
        )
        self.mamujoco = mamujoco  # the stock PettingZoo MaMuJoCo env, same simulator
        self._base = mamujoco.single_agent_env.unwrapped
        self.model, self.data = self._base.model, self._base.data
        self.max_episode_steps = max_episode_steps
        self.upside_down_penalty = float(upside_down_penalty)
        self.terminate_upside_down = terminate_upside_down
        self.render_mode = self._base.render_mode
        self.dt = float(self._base.dt)

        self.agents = list(mamujoco.possible_agents)
        self.n_agents = len(self.agents)
        # Actuators by MaMuJoCo's own partition, never by slicing: Ant 4x2 agent_3 drives actuators 0-1.
        self.actuators = {
            agent: np.array([node.act_ids for node in part], dtype=np.int64)
            for agent, part in zip(self.agents, mamujoco.agent_action_partitions, strict=True)
        }
        self.act_dim = max(len(ids) for ids in self.actuators.values())
        self._act_dst = np.concatenate(list(self.actuators.values()))
        if sorted(self._act_dst.tolist()) != list(range(self.model.nu)):
            raise ValueError("the agent partition must drive every actuator exactly once")
        self._act_src = np.concatenate(
            [i * self.act_dim + np.arange(len(ids)) for i, ids in enumerate(self.actuators.values())]
        )
        if np.array_equal(self._act_src, np.arange(self.n_agents * self.act_dim)):
            self._act_src = slice(None)  # every agent has act_dim actions: a view, not a gather
        self._global_action = np.zeros(self.model.nu)

        # One fancy index (n_agents, obs_dim) into [global obs, 0]; shorter agents point at the trailing 0.
        n_global = self._base.observation_space.shape[0]
        if mamujoco.observation_factorization is None:
            raise ValueError("this MaMuJoCo body has no observation_structure to slice observations with")
        parts = [np.asarray(mamujoco.observation_factorization[a], dtype=np.int64) for a in self.agents]
        self.obs_dim = max(len(p) for p in parts)
        self._obs_index = np.full((self.n_agents, self.obs_dim), n_global, dtype=np.int64)
        for i, p in enumerate(parts):
            self._obs_index[i, : len(p)] = p
        self._gbuf = np.zeros(n_global + 1, dtype=np.float32)

        # The upside-down rule needs the torso's orientation quaternion: bodies with a free joint only.
        free = np.flatnonzero(self.model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
        self._quat_adr = int(self.model.jnt_qposadr[free[0]]) + 3 if len(free) else None
        self.upside_down_rule = self._quat_adr is not None

        # Ant-v5 step reproduced on raw mujoco (its python overhead is ~25% of the physics); other bodies
        # (and render_mode="human") go through the body's own step().
        self._ant = isinstance(self._base, AntEnv) and self.render_mode != "human"
        if self._ant:
            b = self._base
            self._frame_skip = b.frame_skip
            self._main_body = b.data.body(b._main_body).id
            assert self._quat_adr == 3  # the torso's free joint comes first: qpos[:7] = x, y, z, quaternion
            d, skip = self.data, 2 * b._exclude_current_positions_from_observation
            self._obs_parts = [d.qpos[skip:], d.qvel]  # views into MjData, read afresh every step
            if b._include_cfrc_ext_in_observation:
                self._obs_parts.append(d.cfrc_ext[1:].reshape(-1))
            assert sum(len(v) for v in self._obs_parts) == n_global
            # Bounds that clip only the contact forces (clipping commutes with rounding to float32).
            self._obs_low = np.full(n_global + 1, -np.inf, dtype=np.float32)
            self._obs_high = np.full(n_global + 1, np.inf, dtype=np.float32)
            n_qv = self.model.nq - skip + self.model.nv
            self._obs_low[n_qv:-1], self._obs_high[n_qv:-1] = b._contact_force_range
            self._ant_params = {
                "forward_reward_weight": float(b._forward_reward_weight),
                "ctrl_cost_weight": float(b._ctrl_cost_weight),
                "contact_cost_weight": float(b._contact_cost_weight),
                "healthy_reward": float(b._healthy_reward),
                "z_low": float(b._healthy_z_range[0]),
                "z_high": float(b._healthy_z_range[1]),
                "contact_force_range": tuple(float(v) for v in b._contact_force_range),
                "terminate_when_unhealthy": bool(b._terminate_when_unhealthy),
            }

        self._orig_jnt_range = self.model.jnt_range.copy()
        self._orig_jnt_limited = self.model.jnt_limited.copy()
        self.malfunctioning: str | None = None  # the first failed leg; `failed` lists them all
        self.failed: tuple[str, ...] = ()
        self._held: dict[str, np.ndarray] = {}  # lock mode: each locked leg's held angles
        self.malfunction_mode = "zero"
        self.malfunction_strength: float | None = None
        self.lock_angles: np.ndarray | None = None
        self._dead = None  # actuator ids with zero control
        self._lock_qpos = self._lock_dof = None
        self._t = 0
        self._done = True
        self._parallel = None
        self._paint_legs()

    # --- malfunction ----------------------------------------------------------------------------------
    def set_malfunction(
        self, agent: str | Sequence[str] | None, mode: str = "zero", lock_angles=None, strength=None
    ) -> None:
        """Fail `agent`'s leg (a sequence: each of theirs, in the order they failed). zero: limp, zero torque;
        lock: zero torque and the joints held at their current angles (or at `lock_angles`, the legs' angles
        concatenated, to restore a checkpointed failure; a leg already locked keeps its angles); weak: its
        torques scaled by `strength` in [0, 1] (default 0.25); noisy: Gaussian noise of std `strength` (default
        0.5) added to its torques, clipped to [-1, 1] (from the env's np_random, seeded by reset); reversed: its
        torques' signs flipped (an adversarial leg). None (or []) clears it and restores the model."""
        if mode in DEFAULT_STRENGTH:
            strength = DEFAULT_STRENGTH[mode] if strength is None else strength
            ok = _is_finite_number(strength) and (0 <= strength <= 1 if mode == "weak" else strength > 0)
            if not ok:
                need = "a factor in [0, 1]" if mode == "weak" else "a noise std > 0"
                raise ValueError(f"malfunction mode {mode!r} needs {need}, got {strength!r}")
        self.malfunction_strength = strength if mode in DEFAULT_STRENGTH else None
        agents = failed_agents(agent, self.agents)
        if mode not in MALFUNCTION_MODES:
            raise ValueError(f"unknown malfunction mode {mode!r}; choose one of {', '.join(MALFUNCTION_MODES)}")
        m = self.model
        if agents and mode == "lock":
            dead = np.concatenate([self.actuators[a] for a in agents])
            if not (m.actuator_trntype[dead] == 0).all():  # 0 = mjTRN_JOINT
                raise ValueError(f"lock mode needs joint actuators; {', '.join(agents)} drive a tendon or site")
            joints = m.actuator_trnid[dead, 0]
            if lock_angles is None:  # now, but a leg that is locked already stays where it is held
                held = dict(self._held) if self.malfunction_mode == "lock" else {}
                angles = np.concatenate([held.get(a, self.joint_angles(a)) for a in agents])
            else:
                angles = lock_angles
            try:
                angles = np.array(angles, dtype=np.float64)
            except (TypeError, ValueError):
                angles = np.array([np.nan])
            if angles.shape != (len(joints),) or not np.isfinite(angles).all():
                raise ValueError(f"lock_angles must be {len(joints)} finite angles, got {lock_angles!r}")

        m.jnt_range[:] = self._orig_jnt_range
        m.jnt_limited[:] = self._orig_jnt_limited
        self.failed, self.malfunction_mode = tuple(agents), mode
        self.malfunctioning = agents[0] if agents else None
        self._dead = np.concatenate([self.actuators[a] for a in agents]) if agents else None
        self.lock_angles = self._lock_qpos = self._lock_dof = None
        self._held = {}
        self._paint_legs()
        if agents and mode == "lock":
            self.lock_angles = angles
            ends = np.cumsum([len(self.actuators[a]) for a in agents])[:-1]
            self._held = dict(zip(agents, np.split(angles, ends), strict=True))
            self._lock_qpos, self._lock_dof = m.jnt_qposadr[joints], m.jnt_dofadr[joints]
            # A zero-width joint range: MuJoCo's limit constraint holds the joint (drift ~0.002 rad measured).
            m.jnt_range[joints] = np.stack([angles, angles], axis=1)
            m.jnt_limited[joints] = True
            self._hold_lock()

    def joint_angles(self, agent: str) -> np.ndarray | None:
        """The current angles of `agent`'s joints (what a lock at this moment would hold); None when its
        actuators drive tendons or sites rather than joints."""
        m, dead = self.model, self.actuators[agent]
        if not (m.actuator_trntype[dead] == 0).all():  # 0 = mjTRN_JOINT
            return None
        return self.data.qpos[m.jnt_qposadr[m.actuator_trnid[dead, 0]]].copy()

    def _paint_legs(self) -> None:
        """Colour the geoms of the bodies each agent's joints move (only when rendering)."""
        if self.render_mode is None:
            return
        m = self.model
        for i, agent in enumerate(self.agents):
            bodies = m.jnt_bodyid[m.actuator_trnid[self.actuators[agent], 0]]
            colour = FAILED_LEG_COLOUR if agent in self.failed else LEG_COLOURS[i % len(LEG_COLOURS)]
            m.geom_rgba[np.isin(m.geom_bodyid, bodies)] = colour

    def _hold_lock(self) -> None:
        """Put the locked joints at their lock angles, at rest (at failure and after every reset)."""
        self.data.qpos[self._lock_qpos] = self.lock_angles
        self.data.qvel[self._lock_dof] = 0.0
        self._mj_forward(self.model, self.data)

    # --- episode ----------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        _, info = self._base.reset(seed=seed)
        if self.lock_angles is not None:
            self._hold_lock()
        self._gbuf[:-1] = self._base._get_obs()
        self._t, self._done = 0, False
        return self._gbuf[self._obs_index], self._position_info(info)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.n_agents, self.act_dim):
            raise ValueError(f"actions must have shape ({self.n_agents}, {self.act_dim}), got {a.shape}")
        if not math.isfinite(np.add.reduce(a, axis=None)):  # any NaN or inf makes the sum non-finite
            raise ValueError("actions contain NaN or inf")
        if self._done:
            raise ValueError("step() called before reset() or after the episode ended")
        # The Ant path writes straight into MuJoCo's controls; every actuator belongs to one agent.
        action = self.data.ctrl if self._ant else self._global_action
        action[self._act_dst] = a.reshape(-1)[self._act_src]
        if self._dead is not None:
            mode, dead = self.malfunction_mode, self._dead
            if mode in ("zero", "lock"):
                action[dead] = 0.0
            elif mode == "weak":
                action[dead] *= self.malfunction_strength
            elif mode == "noisy":
                noise = self._base.np_random.normal(0.0, self.malfunction_strength, len(dead))
                action[dead] = np.clip(action[dead] + noise, -1.0, 1.0)
            else:  # reversed
                action[dead] = -action[dead]

        if self._ant:
            reward, terminated, info = self._ant_step(action)  # sets info["upside_down"] too
        else:
            obs, reward, terminated, _, body_info = self._base.step(action)
            self._gbuf[:-1] = obs
            info = self._position_info(body_info)
            info["reward_forward"] = float(body_info.get("reward_forward", 0.0))
            info["reward_ctrl"] = float(body_info.get("reward_ctrl", 0.0))
            info["reward_healthy"] = float(body_info.get("reward_survive", 0.0))
            info["reward_contact"] = float(body_info.get("reward_contact", 0.0))
            info["upside_down"] = False
            if self._quat_adr is not None:
                _, qx, qy, _ = self.data.qpos[self._quat_adr : self._quat_adr + 4].tolist()
                info["upside_down"] = _upside_down(qx, qy)

        if info["upside_down"]:
            reward = -self.upside_down_penalty
            terminated = terminated or self.terminate_upside_down
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        self._done = terminated or truncated
        return self._gbuf[self._obs_index], float(reward), bool(terminated), truncated, info

    def _ant_step(self, ctrl: np.ndarray) -> tuple[float, bool, dict]:
        """Ant-v5's step() on raw mujoco: the same expressions, so the same numbers (tested)."""
        m, d, g, p = self.model, self.data, self._gbuf, self._ant_params
        x_before = d.xpos[self._main_body, 0].item()
        self._mj_step(m, d, self._frame_skip)
        self._mj_rne(m, d)  # fills cfrc_ext for the observation
        qpos = d.qpos
        forward = (d.xpos[self._main_body, 0].item() - x_before) / self.dt * p["forward_reward_weight"]
        x, y, z, _, qx, qy, _ = qpos[:7].tolist()
        # Ant-v5 also asks for a finite state; mj_step already resets a diverged (non-finite) one.
        healthy = p["z_low"] <= z <= p["z_high"]
        ctrl_cost = p["ctrl_cost_weight"] * np.add.reduce(ctrl * ctrl)  # == np.sum(np.square(ctrl))
        lo, hi = p["contact_force_range"]
        contact_cost = 0.0
        if p["contact_cost_weight"]:
            forces = np.minimum(np.maximum(d.cfrc_ext, lo), hi)
            contact_cost = p["contact_cost_weight"] * np.sum(np.square(forces))
        reward = (forward + healthy * p["healthy_reward"]) - (ctrl_cost + contact_cost)

        # Ant-v5's observation (qpos[2:], qvel, cfrc_ext[1:] clipped to contact_force_range) in 3 numpy calls.
        np.concatenate(self._obs_parts, out=g[:-1])
        np.minimum(np.maximum(g, self._obs_low, out=g), self._obs_high, out=g)
        info = {
            "x": x,
            "y": y,
            "distance_from_origin": math.hypot(x, y),
            "reward_forward": forward,
            "reward_ctrl": 0.0 - float(ctrl_cost),
            "reward_healthy": float(healthy * p["healthy_reward"]),
            "reward_contact": 0.0 - float(contact_cost),
            "upside_down": _upside_down(qx, qy),
        }
        return reward, p["terminate_when_unhealthy"] and not healthy, info

    @staticmethod
    def _position_info(body_info: dict) -> dict:
        x, y = float(body_info.get("x_position", 0.0)), float(body_info.get("y_position", 0.0))
        return {
            "x": x,
            "y": y,
            "distance_from_origin": float(body_info.get("distance_from_origin", math.hypot(x, y))),
        }

    def state(self) -> np.ndarray:
        """The body's global observation (105-d for Ant) as float32, as of the last reset()/step()."""
        return self._gbuf[:-1].copy()

    def render(self) -> np.ndarray:
        if self.render_mode is None:
            raise ValueError("render() needs make_ant(render_mode='rgb_array')")
        return self._base.render()

    def close(self) -> None:
        self.mamujoco.close()

    @property
    def parallel_env(self) -> TeamParallelEnv:
        """PettingZoo ParallelEnv (dict) view of this team: same simulator, reward, malfunction."""
        if self._parallel is None:
            self._parallel = TeamParallelEnv(self)
        return self._parallel


class TeamParallelEnv(pettingzoo.ParallelEnv):
    """The PettingZoo dict interface over a MaMuJoCoTeam (observations padded to obs_dim, float32)."""

    metadata = {"name": "ant_team_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, team: MaMuJoCoTeam):
        self.team = team
        self.possible_agents = list(team.agents)
        self.agents = []
        self.render_mode = team.render_mode
        self.observation_spaces = {
            a: gymnasium.spaces.Box(-np.inf, np.inf, (team.obs_dim,), np.float32) for a in self.possible_agents
        }
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, team.state().shape, np.float32)
        self.action_spaces = {
            a: gymnasium.spaces.Box(
                team.mamujoco.action_space(a).low[0],
                team.mamujoco.action_space(a).high[0],
                (team.act_dim,),
                np.float32,
            )
            for a in self.possible_agents
        }

    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def action_space(self, agent):
        return self.action_spaces[agent]

    def set_malfunction(self, agent: str | Sequence[str] | None, mode: str = "zero", lock_angles=None) -> None:
        """Fail `agent`'s leg (or several), or clear the failure with None (MaMuJoCoTeam's)."""
        self.team.set_malfunction(agent, mode, lock_angles)

    def reset(self, seed=None, options=None):
        obs, info = self.team.reset(seed=seed)
        self.agents = list(self.possible_agents)
        # The keys of step()'s infos with neutral values, so wrappers that read the info layout off
        # reset() (TorchRL's PettingZooWrapper) see every key.
        info = {
            "reward_forward": 0.0,
            "reward_ctrl": 0.0,
            "reward_healthy": 0.0,
            "reward_contact": 0.0,
        } | info
        info["upside_down"] = False
        return {a: obs[i] for i, a in enumerate(self.agents)}, {a: dict(info) for a in self.agents}

    def step(self, actions):
        missing = set(self.agents) - set(actions)
        if missing:
            raise ValueError(f"no action for {', '.join(sorted(missing))}")
        joint = np.zeros((self.team.n_agents, self.team.act_dim))
        for i, a in enumerate(self.possible_agents):
            act = np.asarray(actions[a], dtype=np.float64)
            if act.shape != (self.team.act_dim,):
                raise ValueError(f"action for {a} must have shape ({self.team.act_dim},), got {act.shape}")
            joint[i] = act
        obs, reward, terminated, truncated, info = self.team.step(joint)
        agents = self.agents
        if terminated or truncated:
            self.agents = []
        return (
            {a: obs[i] for i, a in enumerate(agents)},
            dict.fromkeys(agents, reward),
            dict.fromkeys(agents, terminated),
            dict.fromkeys(agents, truncated),
            {a: dict(info) for a in agents},
        )

    def state(self):
        return self.team.state()

    def render(self):
        return self.team.render()

    def close(self):
        self.team.close()


def ant_parallel_env(max_cycles: int | None = None, **kwargs) -> TeamParallelEnv:
    """PettingZoo-style factory: make_ant(**kwargs).parallel_env (max_cycles: the step limit). Malfunction:
    env.set_malfunction("agent_1", "zero") after reset(); env.set_malfunction(None) clears it."""
    if max_cycles is not None:
        kwargs["max_episode_steps"] = max_cycles
    return make_ant(**kwargs).parallel_env


ant_env = _aec(ant_parallel_env)
ant_team_v0 = types.SimpleNamespace(parallel_env=ant_parallel_env, env=ant_env)  # = metadata["name"]


def episode_seed(seed: int, stream: int, index: int) -> int:
    """An env seed for every (run seed, stream, episode): the env's RNG then never needs checkpointing, and a
    stream (0 training, 1 evaluation, 2 tests) never perturbs another."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1)[0])


def evaluate_team(env: MaMuJoCoTeam, act, n_episodes: int, seed: int, stream: int, frames=None) -> dict:
    """``n_episodes`` episodes of the policy ``act`` (observations -> actions) on the seeds of ``stream``:
    mean and std team return, mean final distance from the origin, and the first episode's (x, y) path;
    ``frames`` collects the renders."""
    returns, distances, trajectory = [], [], []
    for k in range(n_episodes):
        obs, _ = env.reset(seed=episode_seed(seed, stream, k))
        if frames is not None:
            frames.append(env.render())
        ep_return, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            ep_return, done = ep_return + reward, terminated or truncated
            if k == 0:
                trajectory.append([round(float(info["x"]), 4), round(float(info["y"]), 4)])
            if frames is not None:
                frames.append(env.render())
        returns.append(ep_return)
        distances.append(float(info["distance_from_origin"]))
    return {
        "team_return": float(np.mean(returns)),
        "team_return_std": float(np.std(returns)),
        "origin_distance": float(np.mean(distances)),
        "n_episodes": n_episodes,
        "trajectory": trajectory,
    }
