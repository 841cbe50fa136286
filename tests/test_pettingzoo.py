"""PettingZoo conventions for both environments: factories named as metadata["name"] says, the AEC view,
render and max_cycles tests, the malfunction on the dict views, and TorchRL's wrapper (when installed)."""

import numpy as np
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, render_test

import envs


def test_factories_match_metadata_names():
    for parallel_fn in (envs.gridworld_parallel_env, envs.ant_parallel_env):
        env = parallel_fn()
        module = getattr(envs, env.metadata["name"])
        assert module.parallel_env is parallel_fn and type(module.parallel_env()) is type(env)
        assert module.env().unwrapped.metadata["name"] == env.metadata["name"]


def test_gridworld_aec_api_render_and_max_cycles(capsys):
    api_test(envs.gridworld_env(), num_cycles=200)
    render_test(envs.gridworld_env)  # human (printed text), ansi and rgb_array
    assert "resources left" in capsys.readouterr().out
    max_cycles_test(envs.gridworld_v0)
    parallel_api_test(envs.gridworld_parallel_env(max_cycles=7), num_cycles=100)


def test_ant_views_pass_the_api_and_max_cycles_tests():
    parallel_api_test(envs.ant_parallel_env(), num_cycles=60)
    api_test(envs.ant_env(), num_cycles=60)
    max_cycles_test(envs.ant_team_v0)


def test_ant_view_state_space_and_reset_infos_have_the_step_keys():
    env = envs.ant_parallel_env()
    _, reset_infos = env.reset(seed=0)
    assert env.state_space.shape == env.state().shape == (105,) and env.state_space.contains(env.state())
    _, _, _, _, step_infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    for agent in env.possible_agents:
        assert set(reset_infos[agent]) == set(step_infos[agent])


def test_malfunction_is_set_and_cleared_on_both_dict_views():
    grid = envs.gridworld_parallel_env()
    grid.reset(seed=0)
    grid.set_malfunction("green")
    before = grid.state().copy()
    grid.step(dict.fromkeys(grid.agents, 1))  # every agent tries to move: green cannot
    green = grid.possible_agents.index("green")
    rows_cols = slice(2 * green, 2 * green + 2)  # the observation opens with each agent's (row, col)
    assert np.array_equal(grid.state()[rows_cols], before[rows_cols]) and grid.malfunctioning == "green"
    grid.set_malfunction(None)
    assert grid.malfunctioning is None
    ant = envs.ant_parallel_env()
    ant.set_malfunction("agent_1", "zero")
    assert ant.team.malfunctioning == "agent_1"
    ant.set_malfunction(None)
    assert ant.team.malfunctioning is None


def test_torchrl_pettingzoo_wrapper_takes_both_views():
    pytest.importorskip("torchrl", reason="torchrl is optional (pip install torchrl); BenchMARL uses this wrapper")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    for env in (envs.gridworld_parallel_env(), envs.ant_parallel_env()):
        rollout = PettingZooWrapper(env, use_mask=True).rollout(5)
        assert rollout.batch_size[0] == 5
