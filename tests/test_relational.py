"""Relational graphs: presets' column sums, the team-sum formulas, custom syntax, JSON files, validation."""

import json

import numpy as np
import pytest
import torch

from relational import PRESETS, RelationalGraph, graph_now, graph_pair, graph_sequence, team_reward, team_value

GRID = ("blue", "red", "orange", "green")
ANT = ("agent_0", "agent_1", "agent_2", "agent_3")


def test_paper_example_and_double_sum():
    """The paper's example w11 = 0.3, w12 = 0.7, w22 = 1: agent 2 counts 1.7, agent 1 counts 0.3."""
    g = RelationalGraph(("v1", "v2"), np.array([[0.3, 0.7], [0.0, 1.0]]))
    np.testing.assert_allclose(g.coefficients, [0.3, 1.7])
    rng = np.random.default_rng(0)
    w = rng.uniform(size=(4, 4))
    g = RelationalGraph(GRID, w)
    r = rng.normal(size=(5, 4))
    double_sum = np.array([sum(w[i, j] * row[j] for i in range(4) for j in range(4)) for row in r])
    np.testing.assert_allclose(team_reward(r, g), double_sum)
    np.testing.assert_allclose(team_value(r, g), double_sum)
    q = torch.tensor(r, dtype=torch.float32)
    out = team_value(q, g)
    assert out.dtype == torch.float32 and out.shape == (5,)
    np.testing.assert_allclose(out.numpy(), double_sum, rtol=1e-5)
    assert team_reward(r.astype(np.float32), g).dtype == np.float32
    with pytest.raises(ValueError, match="one entry per agent"):
        team_reward(np.ones((2, 3)), g)


def test_vdn_presets():
    for name in ("vdn", "none"):
        before, after = graph_pair(name, GRID, "green")
        np.testing.assert_array_equal(before.weights, np.eye(4))
        assert before == after
        np.testing.assert_array_equal(after.coefficients, [1, 1, 1, 1])
    r = np.array([1.0, 2.0, 3.0, 4.0])
    assert team_reward(r, graph_pair("vdn", GRID, None)[0]) == 10.0  # plain VDN: the plain sum


def test_green_priority():
    before, after = graph_pair("green_priority", GRID, "green")
    np.testing.assert_array_equal(before.coefficients, [1, 1, 1, 1])
    np.testing.assert_array_equal(after.coefficients, [1, 1, 1, 4])
    assert after.describe() == (
        "blue>blue:1,blue>green:1,red>red:1,red>green:1,orange>orange:1,orange>green:1,green>green:1"
    )
    assert team_reward(np.array([1.0, 1.0, 1.0, 10.0]), after) == 43.0
    with pytest.raises(ValueError, match="needs an agent named green"):
        graph_pair("green_priority", ANT, "agent_1")
    _, helped = graph_pair("help_malfunctioning", GRID, "red")
    np.testing.assert_array_equal(helped.coefficients, [1, 4, 1, 1])
    assert graph_pair("help_malfunctioning", GRID, "green") == (before, after)
    with pytest.raises(ValueError, match="needs a malfunctioning agent"):
        graph_pair("help_malfunctioning", GRID, None)


def test_drop_malfunctioning():
    before, after = graph_pair("drop_malfunctioning", ANT, "agent_1")
    np.testing.assert_allclose(before.weights, np.full((4, 4), 0.25))
    np.testing.assert_allclose(before.coefficients, [1, 1, 1, 1])  # plain MQF
    np.testing.assert_allclose(after.weights[:, 1], [0, 0.25, 0, 0])  # only the self-loop is kept
    np.testing.assert_allclose(after.weights[:, [0, 2, 3]], 0.25)
    np.testing.assert_allclose(after.coefficients, [1, 0.25, 1, 1])
    with pytest.raises(ValueError, match="needs a malfunctioning agent"):
        graph_pair("drop_malfunctioning", ANT, None)
    assert set(PRESETS) >= {"vdn", "none", "green_priority", "drop_malfunctioning"}


def test_custom_syntax():
    spec = "self|self,blue>green:1,red>green:1,orange>green:1"
    assert graph_pair(spec, GRID, "green") == graph_pair("green_priority", GRID, "green")
    before, after = graph_pair("self,blue>red:0.5", GRID)  # no '|': the same graph before and after
    assert before == after and before.weights[0, 1] == 0.5 and before.weights[1, 0] == 0
    before, _ = graph_pair("all", GRID)
    np.testing.assert_allclose(before.weights, 0.25)
    before, _ = graph_pair("all, green>green:1, blue > red", GRID)  # later terms override; weight 1 default
    assert before.weights[3, 3] == 1 and before.weights[0, 1] == 1 and before.weights[0, 0] == 0.25
    assert graph_pair(after.describe(), GRID)[0] == after  # describe() round-trips


def test_json_files(tmp_path):
    path = tmp_path / "g.json"
    # Agents listed in another order than the env's: weights are reordered by name.
    w = [
        [1, 0, 0, 0],
        [0, 1, 0, 0],
        [0.5, 0, 1, 0],
        [0, 0, 0, 1],
    ]  # row orange, column green: orange>green 0.5
    path.write_text(json.dumps({"agents": ["green", "red", "orange", "blue"], "before": {"weights": w}}))
    before, after = graph_pair(str(path), GRID)
    assert before == after and before.weights[3, 0] == 0 and before.weights[2, 3] == 0.5
    path.write_text(json.dumps({"before": "self", "after": {"edges": {"blue>green": 1, "green>green": 1}}}))
    before, after = graph_pair(str(path), GRID)
    np.testing.assert_array_equal(before.weights, np.eye(4))
    np.testing.assert_array_equal(after.coefficients, [0, 0, 0, 2])


@pytest.mark.parametrize(
    "spec, message",
    [
        ("fancy", "unknown relational graph 'fancy'"),
        ("self|blue>pink:1", "unknown agent 'pink'"),
        ("blue>red:1.5", r"blue>red = 1.5 is not in \[0, 1\]"),
        ("blue>red:-0.1", r"blue>red = -0.1 is not in \[0, 1\]"),
        ("blue>red:nan", r"blue>red = nan is not in \[0, 1\]"),
        ("blue>red:x", "bad weight 'x'"),
        ("self,sefl|self", "term 'sefl' is not"),
        ("self|", "is empty"),
        ("self|self|self", "more than one '|'"),
    ],
)
def test_bad_specs(spec, message):
    with pytest.raises(ValueError, match=message):
        graph_pair(spec, GRID, "green")


def test_bad_graphs_and_files(tmp_path):
    with pytest.raises(ValueError, match=r"shape \(3, 3\), expected \(4, 4\)"):
        RelationalGraph(GRID, np.eye(3))
    with pytest.raises(ValueError, match="distinct agent names"):
        RelationalGraph(("a", "a"), np.eye(2))
    with pytest.raises(ValueError, match="unknown malfunctioning agent 'purple'"):
        graph_pair("vdn", GRID, "purple")
    g = RelationalGraph(GRID, np.eye(4))
    with pytest.raises(ValueError):
        g.weights[0, 0] = 0.5  # read-only
    path = tmp_path / "g.json"
    cases = [
        ("{not json", "cannot read relational graph file"),
        (json.dumps({"after": "self"}), "with a 'before' graph"),
        (json.dumps({"agents": ["a", "b"], "before": "self"}), "do not match"),
        (json.dumps({"before": {"weights": np.eye(3).tolist()}}), r"shape \(3, 3\)"),
        (json.dumps({"before": {"weights": [["x"] * 4] * 4}}), "not a numeric matrix"),
        (json.dumps({"before": {"weights": (np.eye(4) * 2).tolist()}}), "not in"),
        (json.dumps({"before": {"edges": {"blue>pink": 1}}}), "unknown agent 'pink'"),
        (json.dumps({"before": [1, 2]}), "must be"),
        (json.dumps({"before": {"weights": [["0.5"] * 4] * 4}}), "not a numeric matrix"),
        (json.dumps({"before": {"weights": [[True] * 4] * 4}}), "not a numeric matrix"),
        (json.dumps({"before": {"weights": [[1, 0], [1]]}}), r"shape \(0, 0\)"),
        (json.dumps({"before": {"edges": {"blue>green": "0.5"}}}), "has weight '0.5', not a number"),
        (json.dumps({"before": {"edges": {"blue>green": True}}}), "has weight True, not a number"),
        (json.dumps({"before": {"weights": np.zeros((4, 4)).tolist()}}), "before graph has no edges"),
        (json.dumps({"before": "self", "after": "blue>green:0"}), "after graph has no edges"),
        (json.dumps({"agents": "blue", "before": "self"}), "'agents' must be a list"),
        ("[" * 100000 + "]" * 100000, "nested too deeply"),
    ]
    for text, message in cases:
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            graph_pair(str(path), GRID)
    with pytest.raises(ValueError, match="cannot read"):
        graph_pair(str(tmp_path / "missing.json"), GRID)


def test_presets_compose_over_several_failed_agents():
    ant = ("agent_0", "agent_1", "agent_2", "agent_3")
    healthy, one, two = graph_sequence("drop_malfunctioning", ant, ["agent_1", "agent_3"])
    np.testing.assert_allclose(healthy.coefficients, [1, 1, 1, 1])
    np.testing.assert_allclose(one.coefficients, [1, 0.25, 1, 1])
    np.testing.assert_allclose(two.coefficients, [1, 0.25, 1, 0.25])  # both failed legs dropped
    assert graph_pair("drop_malfunctioning", ant, ["agent_1", "agent_3"])[1] == two
    _, help_one, help_two = graph_sequence("help_malfunctioning", GRID, ["green", "blue"])
    np.testing.assert_allclose(help_one.coefficients, [1, 1, 1, 4])
    np.testing.assert_allclose(help_two.coefficients, [4, 1, 1, 4])  # GRID is blue, red, orange, green
    g0, g1, g2 = graph_sequence("green_priority", GRID, ["green", "blue"])  # switches once, to its after
    assert g1 == g2 and g0 != g1
    with pytest.raises(ValueError, match="an agent can fail only once"):
        graph_sequence("vdn", GRID, ["green", "green"])
    with pytest.raises(ValueError, match="unknown malfunctioning agent 'pink'"):
        graph_sequence("vdn", GRID, ["green", "pink"])


def test_the_graph_now_follows_whom_the_team_treats_as_failed():
    """graph_now: the scripts' graph at any point of a run, from the agents named so far (in the order the team
    learned of them) and, before any, the failures planned (which the healthy graph of some presets needs)."""
    planned = ["agent_1", "agent_3"]
    sequence = graph_sequence("drop_malfunctioning", ANT, planned)
    assert graph_now("drop_malfunctioning", ANT, [], planned) == sequence[0]
    assert graph_now("drop_malfunctioning", ANT, ["agent_1"], planned) == sequence[1]
    assert graph_now("drop_malfunctioning", ANT, ["agent_1", "agent_3"], planned) == sequence[2]
    # a detector that names the legs the other way round: the graph of the team it told
    np.testing.assert_allclose(
        graph_now("drop_malfunctioning", ANT, ["agent_3"], planned).coefficients, [1, 1, 1, 0.25]
    )
    # green_priority's healthy graph is built from the failure planned first; it switches once
    before, after = graph_pair("green_priority", GRID, "green")
    assert graph_now("green_priority", GRID, [], ["green"]) == before
    assert graph_now("green_priority", GRID, ["green"], ["green"]) == after
    np.testing.assert_allclose(after.coefficients, [1, 1, 1, 4])
    # a malfunction that hits nobody (--malfunction-agent none): the team still switches to the after-graph
    assert graph_now("vdn", GRID, [None], []) == graph_pair("vdn", GRID, None)[1]
    assert graph_now("green_priority", GRID, [None], []) == graph_pair("green_priority", GRID, None)[1]
