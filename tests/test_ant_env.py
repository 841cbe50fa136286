"""The multi-agent Ant: paper reward, upside-down rule, leg malfunction, fast path, determinism, video."""

import imageio.v3 as iio
import mujoco
import numpy as np
import pytest
from gymnasium_robotics import mamujoco_v1
from pettingzoo.test import parallel_api_test, parallel_seed_test

from envs import make_ant

FLIPPED = np.array([0.0, 1.0, 0.0, 0.0])  # w, x, y, z: half a turn about the x axis


def random_actions(team, rng, scale=1.0):
    return rng.uniform(-scale, scale, (team.n_agents, team.act_dim))


def test_paper_defaults():
    team = make_ant()
    assert team.agents == ["agent_0", "agent_1", "agent_2", "agent_3"]
    assert (team.n_agents, team.obs_dim, team.act_dim) == (4, 42, 2)
    assert team.state().shape == (105,)
    # MaMuJoCo's actuator order is hip_4, ankle_4, hip_1, ...: agent_3 drives global actions 0-1.
    assert team.actuators["agent_3"].tolist() == [0, 1]
    assert team.actuators["agent_0"].tolist() == [2, 3]
    body = team.mamujoco.single_agent_env.unwrapped
    assert (body._healthy_reward, body._contact_cost_weight, body._terminate_when_unhealthy) == (
        0.01,
        0.0,
        False,
    )
    obs, _ = team.reset(seed=0)
    assert obs.shape == (4, 42) and obs.dtype == np.float32
    for t in range(100):
        _, _, terminated, truncated, _ = team.step(np.zeros((4, 2)))
        assert not terminated
        assert truncated == (t == 99)


def test_parallel_api():
    parallel_api_test(make_ant().parallel_env, num_cycles=150)
    parallel_seed_test(lambda: make_ant().parallel_env)


@pytest.mark.parametrize(
    "scenario, agent_conf, options",
    [
        ("Ant", "4x2", {}),
        ("Ant", "4x2", {"contact_cost_weight": 5e-4, "healthy_z_range": (0.2, 1.0), "ctrl_cost_weight": 0.1}),
        ("HalfCheetah", "2x3", {}),
        ("Hopper", "3x1", {}),
    ],
)
def test_fast_path_matches_mamujoco(scenario, agent_conf, options):
    """Same observations as MaMuJoCo's own per-agent builder, and same rewards as the stock env."""
    team = make_ant(scenario, agent_conf, **options)
    stock = mamujoco_v1.parallel_env(scenario, agent_conf, agent_obsk=1, **team.mamujoco.single_agent_env.spec.kwargs)
    obs, _ = team.reset(seed=7)
    stock.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(60):
        own = team.mamujoco._get_obs()  # MaMuJoCo's build_obs on the team's own simulator
        for i, agent in enumerate(team.agents):
            n = len(own[agent])
            np.testing.assert_array_equal(obs[i, :n], own[agent].astype(np.float32))
            assert not obs[i, n:].any()  # padding to the largest agent
        np.testing.assert_array_equal(team.state(), team.mamujoco.state().astype(np.float32))
        actions = random_actions(team, rng, 0.5)
        obs, reward, terminated, _, info = team.step(actions)
        stock_obs, stock_rew, *_ = stock.step(
            {a: actions[i, : stock.action_space(a).shape[0]] for i, a in enumerate(stock.agents)}
        )
        if terminated:
            break
        assert reward == stock_rew["agent_0"]
        for i, agent in enumerate(team.agents):
            np.testing.assert_array_equal(obs[i, : len(stock_obs[agent])], stock_obs[agent].astype(np.float32))


def test_reward_parts_add_up():
    team = make_ant()
    team.reset(seed=1)
    rng = np.random.default_rng(1)
    x_prev = None
    for _ in range(50):
        actions = random_actions(team, rng, 0.3)
        _, reward, terminated, _, info = team.step(actions)
        assert not info["upside_down"]
        assert info["reward_healthy"] == 0.01
        assert info["reward_contact"] == 0.0
        assert info["reward_ctrl"] == pytest.approx(-0.5 * np.sum(actions**2), rel=1e-12)
        parts = info["reward_healthy"] + info["reward_forward"] + info["reward_ctrl"]
        assert reward == pytest.approx(parts, abs=1e-12)
        assert info["distance_from_origin"] == pytest.approx(np.hypot(info["x"], info["y"]))
        if x_prev is not None:  # forward reward is torso dx/dt (MuJoCo's body position lags one substep)
            assert info["reward_forward"] == pytest.approx((info["x"] - x_prev) / team.dt, abs=0.1)
        x_prev = info["x"]


def flip(team):
    team.data.qpos[2] = 0.6
    team.data.qpos[3:7] = FLIPPED
    mujoco.mj_forward(team.model, team.data)


def test_upside_down_terminates_with_penalty():
    team = make_ant()
    team.reset(seed=0)
    _, _, _, _, info = team.step(np.zeros((4, 2)))
    assert not info["upside_down"]
    flip(team)
    _, reward, terminated, truncated, info = team.step(np.zeros((4, 2)))
    assert info["upside_down"] and terminated and not truncated
    assert reward == -100.0  # replaces the step's healthy + forward - ctrl
    with pytest.raises(ValueError, match="after the episode ended"):
        team.step(np.zeros((4, 2)))

    team = make_ant(upside_down_penalty=5.0, terminate_upside_down=False)
    team.reset(seed=0)
    flip(team)
    _, reward, terminated, _, info = team.step(np.zeros((4, 2)))
    assert info["upside_down"] and not terminated and reward == -5.0

    assert not make_ant("HalfCheetah", "2x3").upside_down_rule  # no free joint, no quaternion


def test_zero_mode_zeroes_exactly_that_legs_actuators():
    team = make_ant()
    team.reset(seed=0)
    actions = 0.1 * np.arange(1, 9).reshape(4, 2)  # a distinct value per agent and joint
    for agent in team.agents:
        team.set_malfunction(agent, "zero")
        _, _, _, _, info = team.step(actions)
        expected = np.empty(8)
        for i, a in enumerate(team.agents):
            expected[team.actuators[a]] = 0.0 if a == agent else actions[i]
        np.testing.assert_array_equal(team.data.ctrl, expected)
        assert info["reward_ctrl"] == pytest.approx(-0.5 * np.sum(expected**2))
    team.set_malfunction("agent_3", "zero")
    team.step(actions)
    assert team.data.ctrl[:2].tolist() == [0.0, 0.0]  # agent_3 is global 0-1, not the last two

    par = team.parallel_env  # the dict interface applies the malfunction too
    par.reset(seed=0)
    par.step({a: actions[i] for i, a in enumerate(par.agents)})
    assert team.data.ctrl[:2].tolist() == [0.0, 0.0] and team.data.ctrl[2] == pytest.approx(0.1)


def test_lock_mode_holds_the_leg():
    team = make_ant(max_episode_steps=200, terminate_upside_down=False)
    team.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(10):
        team.step(random_actions(team, rng))
    team.set_malfunction("agent_1", "lock")
    joints = team.model.actuator_trnid[team.actuators["agent_1"], 0]
    adr = team.model.jnt_qposadr[joints]
    angles = team.data.qpos[adr].copy()
    np.testing.assert_array_equal(team.lock_angles, angles)
    others = [team.model.jnt_qposadr[team.model.actuator_trnid[team.actuators[a], 0]] for a in team.agents]
    others = np.concatenate([o for a, o in zip(team.agents, others, strict=True) if a != "agent_1"])
    locked, moving = [], []
    for _ in range(190):
        team.step(random_actions(team, rng))
        locked.append(team.data.qpos[adr].copy())
        moving.append(team.data.qpos[others].copy())
        assert (team.data.ctrl[team.actuators["agent_1"]] == 0).all()
    assert np.abs(np.array(locked) - angles).max() <= 0.02
    assert np.array(moving).std(axis=0).min() > 0.1  # the other legs do move

    # Model edits survive reset(): the leg stays locked at the angles captured at failure time.
    team.reset(seed=4)
    np.testing.assert_array_equal(team.data.qpos[adr], angles)
    for _ in range(10):
        team.step(random_actions(team, rng))
    assert np.abs(team.data.qpos[adr] - angles).max() <= 0.02


def model_arrays(model):
    return {k: getattr(model, k).copy() for k in dir(model) if isinstance(getattr(model, k, None), np.ndarray)}


def test_clearing_restores_the_model():
    team = make_ant()
    fresh = make_ant()
    before = model_arrays(team.model)
    team.reset(seed=0)
    team.step(np.zeros((4, 2)))
    team.set_malfunction("agent_0", "lock")
    assert not np.array_equal(team.model.jnt_range, before["jnt_range"])
    team.set_malfunction("agent_2", "lock")  # switching legs releases the first
    team.set_malfunction("agent_2", "zero")
    team.set_malfunction(None)
    after = model_arrays(team.model)
    assert before.keys() == after.keys()
    for k in before:
        np.testing.assert_array_equal(after[k], before[k], err_msg=k)
    assert team.malfunctioning is None and team.lock_angles is None
    rng = np.random.default_rng(5)
    a, b = team.reset(seed=5)[0], fresh.reset(seed=5)[0]
    for _ in range(30):
        np.testing.assert_array_equal(a, b)
        actions = random_actions(team, rng)
        a, b = team.step(actions)[0], fresh.step(actions)[0]


def test_lock_angles_restore_a_checkpointed_failure():
    team = make_ant()
    team.reset(seed=0)
    team.set_malfunction("agent_2", "lock", lock_angles=[0.1, -0.9])
    joints = team.model.actuator_trnid[team.actuators["agent_2"], 0]
    np.testing.assert_array_equal(team.model.jnt_range[joints], [[0.1, 0.1], [-0.9, -0.9]])
    np.testing.assert_array_equal(team.data.qpos[team.model.jnt_qposadr[joints]], [0.1, -0.9])


def test_two_failed_legs_and_a_lock_that_keeps_its_angles():
    """A second leg fails later: the first one's lock keeps the angles of its own failure, the second is held
    where it is then, and both come back from the concatenated lock_angles of a checkpoint."""
    team = make_ant(max_episode_steps=200, terminate_upside_down=False)
    team.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(10):
        team.step(random_actions(team, rng))
    team.set_malfunction("agent_1", "lock")
    first = team.lock_angles.copy()
    for _ in range(10):
        team.step(random_actions(team, rng))
    now = team.joint_angles("agent_3")
    team.set_malfunction(["agent_1", "agent_3"], "lock")
    np.testing.assert_array_equal(team.lock_angles, np.concatenate([first, now]))
    assert team.failed == ("agent_1", "agent_3") and team.malfunctioning == "agent_1"
    for _ in range(20):
        team.step(random_actions(team, rng))
        dead = np.concatenate([team.actuators["agent_1"], team.actuators["agent_3"]])
        assert (team.data.ctrl[dead] == 0).all()
    restored = make_ant()
    restored.reset(seed=0)
    restored.set_malfunction(["agent_1", "agent_3"], "lock", lock_angles=team.lock_angles)
    np.testing.assert_array_equal(restored.model.jnt_range, team.model.jnt_range)
    team.set_malfunction(["agent_0", "agent_2"], "zero")
    assert team.lock_angles is None and (team.model.jnt_range == restored._orig_jnt_range).all()
    with pytest.raises(ValueError, match="only once"):
        team.set_malfunction(["agent_0", "agent_0"])


def rollout(team, seed):
    rng = np.random.default_rng(seed)
    obs, _ = team.reset(seed=seed)
    out = [obs]
    for _ in range(100):
        obs, reward, terminated, truncated, info = team.step(random_actions(team, rng, 0.5))
        out.append(obs)
        if terminated or truncated:
            break
    return np.array(out)


def test_same_seed_same_trajectory():
    one, two = make_ant(), make_ant()
    np.testing.assert_array_equal(rollout(one, 11), rollout(two, 11))
    np.testing.assert_array_equal(rollout(one, 11), rollout(one, 11))
    assert not np.array_equal(rollout(one, 11)[0], rollout(one, 12)[0])


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda: make_ant(agent_conf="3x3"), "agent_conf '3x3'"),
        (lambda: make_ant(scenario="Spider"), "unknown scenario 'Spider'"),
        (lambda: make_ant(max_episode_steps=0), "max_episode_steps"),
        (lambda: make_ant(healthy_reward=float("nan")), "healthy_reward"),
        (lambda: make_ant(not_an_option=1), "not_an_option"),
        (lambda: make_ant().set_malfunction("agent_7"), "unknown agent 'agent_7'"),
        (lambda: make_ant().set_malfunction("agent_1", "broken"), "unknown malfunction mode 'broken'"),
        (lambda: make_ant().set_malfunction("agent_1", "lock", lock_angles=[0.1]), "lock_angles must be 2"),
        (lambda: make_ant().set_malfunction("agent_1", "lock", lock_angles="x"), "lock_angles must be 2"),
        (lambda: make_ant(healthy_z_range=(0.2,)), "healthy_z_range"),
    ],
)
def test_bad_configuration(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_bad_actions():
    team = make_ant()
    with pytest.raises(ValueError, match="before reset"):
        team.step(np.zeros((4, 2)))
    team.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(4, 2\), got \(8,\)"):
        team.step(np.zeros(8))
    with pytest.raises(ValueError, match="NaN"):
        team.step(np.full((4, 2), np.nan))
    with pytest.raises(ValueError, match="agent_1"):
        team.parallel_env.step({"agent_0": np.zeros(2), "agent_1": np.zeros(3)})


def test_render_colours_each_leg_and_greys_the_failed_one():
    team = make_ant(render_mode="rgb_array")
    m = team.model
    leg = np.isin(m.geom_bodyid, m.jnt_bodyid[m.actuator_trnid[team.actuators["agent_1"], 0]])
    assert leg.sum() == 2  # thigh and shin
    colour = m.geom_rgba[leg].copy()
    team.set_malfunction("agent_1", "zero")
    assert (m.geom_rgba[leg] != colour).any()
    team.set_malfunction(None)
    np.testing.assert_array_equal(m.geom_rgba[leg], colour)
    assert not make_ant().model.geom_rgba[leg].tolist() == colour.tolist()  # training envs keep the stock look


def test_video(tmp_path):
    team = make_ant(render_mode="rgb_array", width=64, height=48)
    team.reset(seed=0)
    try:
        frames = [team.render()]
    except Exception as e:  # a machine without an offscreen OpenGL (EGL) driver
        pytest.skip(f"offscreen rendering unavailable: {e}")
    rng = np.random.default_rng(0)
    for _ in range(3):
        team.step(random_actions(team, rng))
        frames.append(team.render())
    assert frames[0].shape == (48, 64, 3) and frames[0].dtype == np.uint8
    assert frames[0].std() > 0  # not a blank image
    iio.imwrite(tmp_path / "ant.mp4", np.stack(frames), fps=round(1 / team.dt))
    iio.imwrite(tmp_path / "ant.gif", np.stack(frames), duration=1000 * team.dt)
    for name in ("ant.mp4", "ant.gif"):
        assert len(iio.imread(tmp_path / name)) == 4
    team.close()


@pytest.mark.parametrize("mode,strength,expected", [("weak", 0.5, 0.5), ("weak", None, 0.25), ("reversed", None, -1.0)])
def test_weak_and_reversed_legs_scale_their_torques(mode, strength, expected):
    team = make_ant()
    team.reset(seed=0)
    actions = 0.1 * np.arange(1, 9).reshape(4, 2)
    team.set_malfunction("agent_1", mode, strength=strength)
    _, _, _, _, info = team.step(actions)
    ids = team.actuators["agent_1"]
    np.testing.assert_allclose(team.data.ctrl[ids], expected * actions[1])
    others = [i for i, a in enumerate(team.agents) if a != "agent_1"]
    np.testing.assert_array_equal(team.data.ctrl[team.actuators["agent_0"]], actions[0])
    assert others == [0, 2, 3] and info["reward_ctrl"] == pytest.approx(-0.5 * np.sum(team.data.ctrl**2))


def test_noisy_leg_adds_seeded_gaussian_noise():
    team = make_ant()
    runs = []
    for seed in (5, 5, 6):
        team.reset(seed=seed)
        team.set_malfunction("agent_1", "noisy", strength=0.2)
        ctrl = []
        for _ in range(200):
            team.step(np.zeros((4, 2)))
            ctrl.append(team.data.ctrl[team.actuators["agent_1"]].copy())
            if team._done:
                team.reset(seed=seed)
        runs.append(np.array(ctrl))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])
    assert 0.15 < runs[0].std() < 0.25 and abs(runs[0].mean()) < 0.05 and np.abs(runs[0]).max() <= 1


@pytest.mark.parametrize(
    "mode,strength,message",
    [
        ("weak", 1.5, r"a factor in \[0, 1\]"),
        ("noisy", 0.0, "noise std > 0"),
        ("noisy", float("nan"), "noise std > 0"),
        ("shaky", None, "unknown"),
    ],
)
def test_bad_malfunction_strengths(mode, strength, message):
    with pytest.raises(ValueError, match=message):
        make_ant().set_malfunction("agent_1", mode, strength=strength)
