"""Behaviour of the grid-world: the PettingZoo contract, the rules (moves, pushes, rewards), malfunction,
the fast path, layouts and rendering. Expected rewards are worked out by hand in each test's docstring."""

import os
import sys

import imageio.v2 as imageio
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from envs import AGENT_COLOURS, AGENTS, DOWN, IDLE, LEFT, RIGHT, UP, GridWorld, make_gridworld

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def positions(env):
    """{agent: (row, col)}, read from the observation (scaled coordinates) rather than internals."""
    obs = env.state()
    scale = np.array([env.n_rows - 1, env.n_cols - 1])
    return {
        a: tuple(int(v) for v in np.rint(obs[2 * i : 2 * i + 2] * scale)) for i, a in enumerate(env.possible_agents)
    }


def run(env, joint_actions):
    """Step the dict API with a list of {agent: action}; return per-step rewards as an (steps, n) array."""
    out = []
    for actions in joint_actions:
        agents = list(env.agents)
        _, rewards, _, _, _ = env.step({a: actions.get(a, IDLE) for a in agents})
        out.append([rewards[a] for a in agents])
    return np.array(out)


# ----- PettingZoo contract -----
def test_pettingzoo_parallel_api():
    parallel_api_test(GridWorld(), num_cycles=1000)
    env = GridWorld()
    env.set_malfunction("green")
    parallel_api_test(env, num_cycles=1000)


def test_pettingzoo_seed():
    parallel_seed_test(make_gridworld)


def test_spaces_and_shapes():
    env = GridWorld()
    assert env.possible_agents == list(AGENTS) and env.n_agents == 4 and env.obs_dim == 12
    for a in AGENTS:
        assert env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) is env.action_space(a)
        assert env.action_space(a).n == 5
    obs, infos = env.reset(seed=3)
    assert set(obs) == set(AGENTS) and set(infos) == set(AGENTS)
    for a in AGENTS:
        assert obs[a].dtype == np.float32 and env.observation_space(a).contains(obs[a])
        np.testing.assert_array_equal(obs[a], env.state())
    # blue (1,1), red (1,2), orange (2,1), green (2,2) scaled by 3; then four unconsumed resources.
    np.testing.assert_allclose(env.state(), np.r_[[1, 1, 1, 2, 2, 1, 2, 2], [0, 0, 0, 0]] / np.r_[[3] * 8, [1] * 4])
    assert env.state_space.contains(env.state())


# ----- rewards -----
def test_optimal_policy_scores_six_each():
    """Each agent walks to its own corner in two steps: step 1 costs -4 (four resources left), step 2
    consumes (+10) leaving none (penalty 0): 6 each, 24 in total, episode over after two steps."""
    env = GridWorld()
    env.reset(seed=0)
    step1 = {"blue": UP, "red": UP, "orange": DOWN, "green": DOWN}
    step2 = {"blue": LEFT, "red": RIGHT, "orange": LEFT, "green": RIGHT}
    _, r1, term1, trunc1, info1 = env.step(step1)
    assert r1 == dict.fromkeys(AGENTS, -4.0) and not any(term1.values()) and not any(trunc1.values())
    assert info1["blue"] == {"consumed": 0, "penalty": -4.0, "pushes": 0}
    _, r2, term2, trunc2, info2 = env.step(step2)
    assert r2 == dict.fromkeys(AGENTS, 10.0)
    assert all(term2.values()) and not any(trunc2.values()) and env.agents == []
    assert all(info2[a] == {"consumed": 1, "penalty": 0.0, "pushes": 0} for a in AGENTS)
    np.testing.assert_array_equal(env.state()[8:], [1, 1, 1, 1])
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_rescue_after_green_malfunction():
    """Green is broken (its chosen UP is ignored). Step 1: red pushes green down to (3,2) (+1 push),
    orange steps down to (3,1), blue steps up; all four resources left: everyone -4, red -4+1 = -3.
    Step 2: orange pushes green right onto the (3,3) corner (green +10), blue walks onto (0,0) (+10),
    red steps up to (0,2); two resources left: red -2, orange -2+1 = -1. Step 3: red and orange take the
    last corners (+10 each); blue and green stand on consumed resources (safe spots, 0).
    Totals: blue 6, red 5, orange 5, green 6 (sum 22); with push_reward=0 red and orange get 4."""
    plan = [
        {"blue": UP, "red": DOWN, "orange": DOWN, "green": UP},
        {"blue": LEFT, "red": UP, "orange": RIGHT, "green": UP},
        {"blue": IDLE, "red": RIGHT, "orange": LEFT, "green": LEFT},
    ]
    env = GridWorld()
    env.set_malfunction("green")
    env.reset()
    _, _, _, _, info = env.step(plan[0])
    assert positions(env) == {"blue": (0, 1), "red": (1, 2), "orange": (3, 1), "green": (3, 2)}
    assert [info[a]["pushes"] for a in AGENTS] == [0, 1, 0, 0]
    _, _, _, _, info = env.step(plan[1])
    assert positions(env) == {"blue": (0, 0), "red": (0, 2), "orange": (3, 1), "green": (3, 3)}
    assert info["green"]["consumed"] == 1 and info["orange"]["pushes"] == 1
    _, _, term, _, _ = env.step(plan[2])
    assert all(term.values())

    env.reset()
    rewards = run(env, plan)
    np.testing.assert_array_equal(rewards, [[-4, -3, -4, -4], [10, -2, -1, 10], [0, 10, 10, 0]])
    np.testing.assert_array_equal(rewards.sum(0), [6, 5, 5, 6])

    env = GridWorld(push_reward=0.0)
    env.set_malfunction("green")
    env.reset()
    np.testing.assert_array_equal(run(env, plan).sum(0), [6, 4, 4, 6])


def test_never_consuming_scores_minus_100():
    """Nobody moves: four resources stay, each agent gets -4 per step for 25 steps = -100; the episode is
    truncated (not terminated) exactly at step 25."""
    env = GridWorld()
    env.reset()
    for t in range(25):
        assert env.agents == list(AGENTS)
        _, r, term, trunc, _ = env.step(dict.fromkeys(AGENTS, IDLE))
        assert not any(term.values()) and all(trunc.values()) == (t == 24)
    assert env.agents == []
    env.reset_array()
    total = sum(env.step_array(np.zeros(4, dtype=int))[1] for _ in range(25))
    np.testing.assert_array_equal(total, [-100] * 4)


def test_broken_green_left_alone():
    """Green is broken and nobody helps: the others take their own corners (6 each as in the optimum, then
    0 on their safe spots); green gets -4, then -1 per step for the one resource left: -4 - 24 = -28."""
    env = GridWorld()
    env.set_malfunction("green")
    env.reset()
    plan = [{"blue": UP, "red": UP, "orange": DOWN}, {"blue": LEFT, "red": RIGHT, "orange": LEFT}] + [{}] * 23
    rewards = run(env, plan)
    np.testing.assert_array_equal(rewards.sum(0), [6, 6, 6, -28])
    assert env.agents == []


# ----- moves and pushes -----
def test_moves_off_the_grid_are_blocked():
    env = GridWorld()
    env.reset()
    env.step({"blue": LEFT, "red": UP, "orange": IDLE, "green": RIGHT})
    assert positions(env) == {"blue": (1, 0), "red": (0, 2), "orange": (2, 1), "green": (2, 3)}
    env.step({"blue": LEFT, "red": UP, "orange": IDLE, "green": RIGHT})
    assert positions(env) == {"blue": (1, 0), "red": (0, 2), "orange": (2, 1), "green": (2, 3)}


def test_collision_and_no_swap_and_no_following():
    env = GridWorld(layout="b.r/.../*.*")
    env.reset()
    _, r, _, _, _ = env.step({"blue": RIGHT, "red": LEFT})  # both want (0, 1): both stay
    assert positions(env) == {"blue": (0, 0), "red": (0, 2)} and r == {"blue": -2.0, "red": -2.0}

    env = GridWorld(layout="br./.../*.*")
    env.reset()
    env.step({"blue": RIGHT, "red": LEFT})  # swap: both stay
    assert positions(env) == {"blue": (0, 0), "red": (0, 1)}
    env.step({"blue": RIGHT, "red": RIGHT})  # red leaves (0, 1) but blue may not follow into it
    assert positions(env) == {"blue": (0, 0), "red": (0, 2)}


def test_push_moves_an_idle_agent_and_rewards_the_pusher():
    """Blue pushes the (voluntarily) idle green down; blue stays. Two resources left: blue -2 + 0.5."""
    env = GridWorld(layout="*.*/.b./.g./...", push_reward=0.5)
    env.reset()
    _, r, _, _, info = env.step({"blue": DOWN, "green": IDLE})
    assert positions(env) == {"blue": (1, 1), "green": (3, 1)}
    assert r == {"blue": -1.5, "green": -2.0} and info["blue"]["pushes"] == 1 and info["green"]["pushes"] == 0


def test_push_toward_a_moving_agent_is_not_a_push():
    env = GridWorld()
    env.reset()
    _, r, _, _, info = env.step({"blue": IDLE, "red": DOWN, "orange": IDLE, "green": RIGHT})
    assert positions(env)["red"] == (1, 2) and positions(env)["green"] == (2, 3)  # green moved, red blocked
    assert info["red"]["pushes"] == 0 and r["red"] == -4.0
    env.reset()
    env.step({"blue": IDLE, "red": DOWN, "orange": IDLE, "green": UP})  # head-on: both stay
    assert positions(env)["red"] == (1, 2) and positions(env)["green"] == (2, 2)


def test_push_off_the_grid_or_into_an_agent_fails():
    env = GridWorld(layout="*.*/.b./.g.")
    env.reset()
    _, r, _, _, info = env.step({"blue": DOWN, "green": IDLE})  # green would leave the grid
    assert positions(env) == {"blue": (1, 1), "green": (2, 1)} and info["blue"]["pushes"] == 0
    assert r["blue"] == -2.0

    env = GridWorld(layout="b../g../r../*..")  # no chain pushes: red (idle) blocks green's destination
    env.reset()
    env.step({"blue": DOWN, "green": IDLE, "red": IDLE})
    assert positions(env) == {"blue": (0, 0), "red": (2, 0), "green": (1, 0)}


def test_contested_pushes_fail():
    env = GridWorld(layout="b..*/g.../.r../*...")  # push destination (2,0) also wanted by red walking left
    env.reset()
    _, _, _, _, info = env.step({"blue": DOWN, "green": IDLE, "red": LEFT})
    assert positions(env) == {"blue": (0, 0), "red": (2, 1), "green": (1, 0)} and info["blue"]["pushes"] == 0

    env = GridWorld(layout=".b./rg./..*")  # green pushed from above and from the left at once
    env.reset()
    _, _, _, _, info = env.step({"blue": DOWN, "red": RIGHT, "green": IDLE})
    assert positions(env) == {"blue": (0, 1), "red": (1, 0), "green": (1, 1)}
    assert info["blue"]["pushes"] == info["red"]["pushes"] == 0


# ----- malfunction -----
def test_malfunction_forces_idle_and_persists_across_reset():
    env = GridWorld()
    assert env.malfunctioning is None
    env.set_malfunction("green")
    assert env.malfunctioning == "green"
    env.reset(seed=1)
    env.step({"blue": IDLE, "red": IDLE, "orange": IDLE, "green": RIGHT})
    assert positions(env)["green"] == (2, 2)
    env.reset()
    assert env.malfunctioning == "green"
    env.step({"blue": IDLE, "red": IDLE, "orange": IDLE, "green": RIGHT})
    assert positions(env)["green"] == (2, 2)
    env.set_malfunction(None)
    env.step({"blue": IDLE, "red": IDLE, "orange": IDLE, "green": RIGHT})
    assert positions(env)["green"] == (2, 3)
    with pytest.raises(ValueError, match="unknown agent 'purple'"):
        env.set_malfunction("purple")
    with pytest.raises(AttributeError):
        env.malfunctioning = "red"


# ----- fast path -----
def test_fast_path_matches_dict_api():
    rng = np.random.default_rng(0)
    dict_env, fast_env = GridWorld(), GridWorld()
    for episode in range(40):
        if episode == 20:
            dict_env.set_malfunction("green")
            fast_env.set_malfunction("green")
        obs, _ = dict_env.reset(seed=episode)
        fast_obs = fast_env.reset_array(seed=episode)
        assert fast_obs.shape == (4, 12) and fast_obs.dtype == np.float32
        np.testing.assert_array_equal(fast_obs, np.stack([obs[a] for a in AGENTS]))
        while dict_env.agents:
            actions = rng.integers(0, 5, size=4)
            obs, rew, term, trunc, info = dict_env.step(dict(zip(AGENTS, actions, strict=True)))
            f_obs, f_rew, f_term, f_trunc, f_info = fast_env.step_array(actions)
            np.testing.assert_array_equal(f_obs, np.stack([obs[a] for a in AGENTS]))
            assert f_rew.dtype == np.float32 and f_rew.shape == (4,)
            np.testing.assert_array_equal(f_rew, [rew[a] for a in AGENTS])
            assert f_term == term["blue"] and f_trunc == trunc["blue"]
            for part in ("consumed", "penalty", "pushes"):
                np.testing.assert_array_equal(f_info[part], [info[a][part] for a in AGENTS])
            parts = f_info["consumed"] * 10 + f_info["penalty"] + f_info["pushes"]
            np.testing.assert_allclose(f_rew, parts)
        assert fast_env.agents == []


def test_bad_actions():
    env = GridWorld()
    env.reset()
    with pytest.raises(ValueError, match="actions must be integers"):
        env.step_array(np.array([0, 1, 5, 0]))
    with pytest.raises(ValueError, match="expected 4 actions"):
        env.step_array(np.array([0, 1]))
    with pytest.raises(ValueError, match="no action given for agent 'green'"):
        env.step({"blue": 0, "red": 0, "orange": 0})


# ----- layouts and options -----
@pytest.mark.parametrize(
    "layout, message",
    [
        ("", "empty"),
        ("*../.../...", "no agents"),
        ("b../.../...", r"no resources"),
        ("b.*/..../...", "ragged rows"),
        ("b.*/.x./...", r"unknown letter 'x' at row 1, column 1"),
        ("b.*/.b./...", r"agent 'b' \(blue\) twice"),
        ("b.*//...", "empty row"),
    ],
)
def test_bad_layouts(layout, message):
    with pytest.raises(ValueError, match=message):
        GridWorld(layout=layout)


def test_custom_layout_and_options():
    env = GridWorld(layout="\n  g.*\n  ..b\n", max_steps=3)
    assert env.possible_agents == ["blue", "green"] and (env.n_rows, env.n_cols) == (2, 3)
    env.reset()
    for _ in range(3):
        _, _, _, trunc, _ = env.step({"blue": IDLE, "green": IDLE})
    assert all(trunc.values())
    for kwargs, message in [
        ({"max_steps": 0}, "max_steps"),
        ({"push_reward": float("nan")}, "push_reward"),
        ({"render_mode": "video"}, "render_mode"),
    ]:
        with pytest.raises(ValueError, match=message):
            GridWorld(**kwargs)


# ----- rendering -----
def test_render_ansi():
    env = GridWorld(render_mode="ansi")
    env.set_malfunction("green")
    env.reset()
    env.step({"blue": UP, "red": UP, "orange": DOWN, "green": IDLE})
    env.step({"blue": LEFT, "red": IDLE, "orange": IDLE, "green": IDLE})
    assert env.render().splitlines() == [
        "step 2/25, resources left 3, malfunctioning: green",
        "b . r *",
        ". . . .",
        ". . G .",
        "* o . *",
    ]


def test_render_rgb_array(tmp_path):
    env = GridWorld(layout="b*./..g/..*", render_mode="rgb_array")
    env.set_malfunction("green")
    env.reset()
    first = env.render()
    assert first.shape == (3 * 32 + 1, 3 * 32 + 1, 3) and first.dtype == np.uint8
    assert tuple(first[16, 16]) == AGENT_COLOURS["blue"]  # centre of blue's cell (0, 0)
    assert tuple(first[16, 48]) == (230, 180, 20)  # unconsumed resource at (0, 1)
    assert (first[32:64, 64:96] == 0).all(axis=-1).any()  # black cross on broken green at (1, 2)
    env.step({"blue": RIGHT, "green": IDLE})  # blue consumes (0, 1)
    env.step({"blue": DOWN, "green": IDLE})  # and leaves it: the consumed marker is a grey outline, centre empty
    last = env.render()
    assert tuple(last[16, 48]) == (245, 245, 245) and (last[0:32, 32:64] == 160).all(axis=-1).any()

    sys.path.insert(0, os.path.join(ROOT, "tools"))
    from replay import save_animation  # tools/replay.py writes the videos

    save_animation([first, last], str(tmp_path / "a.gif"), fps=2)
    assert len(imageio.mimread(str(tmp_path / "a.gif"))) == 2
    save_animation([first, last], str(tmp_path / "sub" / "a.mp4"), fps=2)
    assert (tmp_path / "sub" / "a.mp4").stat().st_size > 0
    with pytest.raises(ValueError, match="unsupported file type"):
        save_animation([first], str(tmp_path / "a.avi"))
    with pytest.raises(ValueError, match="no frames"):
        save_animation([], str(tmp_path / "b.gif"))


def test_reversed_and_random_malfunctions():
    env = GridWorld()
    env.reset(seed=1)
    env.set_malfunction("green", "reversed")  # green (2, 2): right becomes left, into orange? no: (2, 1) is orange
    env.step({"blue": IDLE, "red": IDLE, "orange": IDLE, "green": DOWN})  # down becomes up, into red: a push
    assert positions(env)["green"] == (2, 2) and positions(env)["red"] == (0, 2)  # green pushed red up
    env.reset(seed=1)
    env.step({"blue": IDLE, "red": IDLE, "orange": IDLE, "green": UP})  # up becomes down: a free cell
    assert positions(env)["green"] == (3, 2)
    moves = []
    for seed in (3, 3, 4):  # random: the env's np_random, so one seed gives one sequence
        env.set_malfunction("green", "random")
        env.reset(seed=seed)
        trail = []
        for _ in range(10):
            env.step({"blue": IDLE, "red": IDLE, "orange": IDLE, "green": IDLE})
            trail.append(positions(env)["green"])
        moves.append(trail)
    assert moves[0] == moves[1] and moves[0] != moves[2] and len(set(moves[0])) > 1
    with pytest.raises(ValueError, match="unknown malfunction mode 'melted'"):
        env.set_malfunction("green", "melted")
