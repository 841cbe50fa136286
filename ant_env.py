"""The multi-agent MuJoCo Ant of the paper's continuous experiment: Gymnasium-Robotics MaMuJoCo v1 with the
paper's reward, leg malfunctions and a fast path (the grid-world is envs.py's; ``envs.make_ant`` and the other
names here are also reachable from envs, which imports this module only when one of them is asked for).

make_ant() builds the stock MaMuJoCo env ("Ant", "4x2": one agent per leg) with the paper's reward (healthy 0.01
+ dx/dt - ctrl cost, no contact cost, 100 steps, no height termination; -100 and the end of the episode when the
torso turns upside down) and wraps it in MaMuJoCoTeam, which the training scripts step with arrays: obs
(n_agents, obs_dim) float32, one shared team reward, and an info dict with the torso x, y. The fast path steps
the physics once per env step with one global action and cuts every agent's observation out of the global
observation with a single fancy index built from MaMuJoCo's own observation_factorization (identical to
MaMuJoCo's per-agent observations; tests/test_ant_env.py). mujoco and gymnasium_robotics are imported when an
env is made, not with this module.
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

from envs import _aec, episode_seed, failed_agents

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


def make_env(options) -> MaMuJoCoTeam:
    """The Ant scripts' env, from their options --scenario, --agent-conf, --agent-obsk and --max-episode-steps."""
    steps = options.max_episode_steps
    return make_ant(options.scenario, options.agent_conf, options.agent_obsk, max_episode_steps=steps)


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


def greedy_row(kind: str, loop, env: MaMuJoCoTeam, act, n_episodes: int, seed: int, stream: int) -> dict:
    """The Ant's greedy row of eval.jsonl: ``n_episodes`` episodes of ``act`` on the seeds of ``stream``
    (evaluate_team's numbers), beside the mean training return since the previous row (``loop.window``)."""
    row = {"kind": kind, "episode": loop.episode, "global_step": loop.global_step, "phase": loop.phase}
    row |= evaluate_team(env, act, n_episodes, seed, stream)
    row["train_team_return"] = float(np.mean(loop.window)) if loop.window else None
    return row


def fail_legs(loop, args, env, eval_env, lock_angles=None) -> None:
    """The scripts' world: loop.failed's legs fail in both envs, a locked one held at lock_angles (default: now),
    which loop.lock_angles keeps for a resume."""
    env.set_malfunction(loop.failed, args.malfunction_mode, lock_angles, args.malfunction_strength)
    eval_env.set_malfunction(loop.failed, args.malfunction_mode, env.lock_angles, args.malfunction_strength)
    loop.lock_angles = None if env.lock_angles is None else env.lock_angles.tolist()
