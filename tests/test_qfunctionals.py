"""iqf_mqf_ca.py: bases, greedy selection, the IQF / MQF / CA-MQF losses, and the experiment shell."""

import importlib
import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

import iqf_mqf_ca
from ant_buffers import JointReplayMemory
from iqf_mqf_ca import (
    Basis,
    StackedQFunctionals,
    greedy_actions,
    max_q,
    multi_indices,
    next_value,
    soft_update,
    target_rate,
    td_loss,
    td_terms,
)
from relational import graph_pair

SCRIPT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "iqf_mqf_ca.py")
AGENTS = ("agent_0", "agent_1", "agent_2", "agent_3")
# A few 30-step episodes with small batches: every code path (warm-up, learning, evaluation, the
# malfunction at episode 3, checkpoints) runs in seconds.
TINY = ["--total-episodes", "6", "--malfunction-episode", "3", "--eval-every", "2", "--eval-episodes", "2"]
TINY += ["--test-episodes", "2", "--max-episode-steps", "30", "--learning-starts", "40", "--batch-size", "32"]
TINY += ["--buffer-size", "1000", "--n-action-samples", "64", "--checkpoint-every", "2", "--log-every", "3"]
TINY += ["--keep-checkpoint"]  # the tests resume and inspect finished runs from their last checkpoint
# The locked leg is the malfunction with state (its joint angles), so resuming it is the harder case.
CA = ["--algo", "ca-mqf", "--malfunction-mode", "lock", "--run-name", "a"]


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Tiny tensors: a second thread only adds synchronisation (and the machine may be shared)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# --- bases -----------------------------------------------------------------------------------------------
def test_multi_indices_rank2_in_2d_are_the_six_quadratic_terms():
    assert multi_indices(2, 2).tolist() == [[0, 0], [1, 0], [0, 1], [2, 0], [1, 1], [0, 2]]


@pytest.mark.parametrize("dim,rank", [(1, 3), (2, 1), (2, 2), (2, 4), (3, 2)])
def test_basis_sizes(dim, rank):
    n_terms = math.comb(dim + rank, dim)  # multi-indices of total degree <= rank
    assert len(multi_indices(dim, rank)) == n_terms
    assert Basis("polynomial", dim, rank).n_features == n_terms
    assert Basis("legendre", dim, rank).n_features == n_terms
    assert Basis("fourier", dim, rank).n_features == 2 * n_terms - 1  # cos and sin, no sin(0)


def test_polynomial_values_by_hand():
    a = torch.tensor([[0.5, -0.25]])
    # 1, x, y, x^2/4, xy/2, y^2/4: the 1/|p|^2 scaling of the quadratic terms
    expected = [1.0, 0.5, -0.25, 0.25 / 4, -0.125 / 2, 0.0625 / 4]
    assert Basis("polynomial", 2, 2)(a)[0].tolist() == pytest.approx(expected)


def test_legendre_values_by_hand_and_orthogonality():
    x = 0.5
    p2 = (3 * x**2 - 1) / 2
    assert Basis("legendre", 1, 2)(torch.tensor([[x]]))[0].tolist() == pytest.approx([1, x, p2 / 4])
    # Gauss-Legendre quadrature (exact for these degrees) of phi_p * phi_q over [-1, 1]^2.
    nodes, weights = np.polynomial.legendre.leggauss(8)
    grid = torch.tensor(np.stack(np.meshgrid(nodes, nodes), -1).reshape(-1, 2))
    w = torch.tensor(np.outer(weights, weights).reshape(-1))
    basis = Basis("legendre", 2, 3).double()
    phi = basis(grid)
    gram = (phi * w[:, None]).T @ phi
    off_diagonal = gram - torch.diag(torch.diag(gram))
    assert off_diagonal.abs().max() < 1e-12
    p = torch.as_tensor(multi_indices(2, 3)).double()
    norms = (2 / (2 * p + 1)).prod(1) * basis.scale**2  # int P_n^2 = 2 / (2n + 1), per dimension
    assert torch.allclose(torch.diag(gram), norms)
    # The polynomial basis spans the same space but is not orthogonal (x^2 and 1 overlap).
    phi = Basis("polynomial", 2, 3).double()(grid)
    assert ((phi * w[:, None]).T @ phi)[0, 3] > 0.1


def test_fourier_values_by_hand():
    a = torch.tensor([[0.5, -0.25]])
    phi = Basis("fourier", 2, 2)(a)[0].tolist()
    theta = {p: math.pi / 2 * (p[0] * 0.5 - p[1] * 0.25) for p in [(1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]}
    s = {(1, 0): 1, (0, 1): 1, (2, 0): 4, (1, 1): 2, (0, 2): 4}
    cos = [1.0] + [math.cos(theta[p]) / s[p] for p in theta]
    sin = [math.sin(theta[p]) / s[p] for p in theta]
    assert phi == pytest.approx(cos + sin, abs=1e-6)


# --- greedy selection and targets ------------------------------------------------------------------------
def test_greedy_action_finds_the_maximum_of_a_known_quadratic():
    """Q_j(a) = -(a1 - u_j)^2 - 2 (a2 - v_j)^2 written in the scaled polynomial basis, one maximum per agent."""
    basis = Basis("polynomial", 2, 2).double()
    peaks = torch.tensor([[0.3, -0.6], [-0.8, 0.1], [0.0, 0.0], [0.9, 0.9]], dtype=torch.float64)
    u, v = peaks[:, 0], peaks[:, 1]
    # monomials 1, a1, a2, a1^2, a1 a2, a2^2; dividing by the scale undoes the basis's 1/|p|^2
    monomial = torch.stack([-(u**2) - 2 * v**2, 2 * u, 4 * v, -torch.ones(4), torch.zeros(4), -2 * torch.ones(4)], 1)
    coeffs = (monomial / basis.scale)[:, None, :]  # (n_agents, B=1, K)
    torch.manual_seed(0)
    samples = torch.empty(20000, 2, dtype=torch.float64).uniform_(-1, 1)
    best = greedy_actions(coeffs, samples, basis)[:, 0]
    assert torch.allclose(best, peaks, atol=0.05)
    assert max_q(coeffs, samples, basis)[:, 0].tolist() == pytest.approx([0.0] * 4, abs=5e-3)


def test_stacked_network_equals_one_mlp_per_agent():
    torch.manual_seed(0)
    net = StackedQFunctionals(n_agents=3, obs_dim=5, n_features=6, hidden=8)
    obs = torch.randn(3, 7, 5)
    out = net(obs)
    for j in range(3):
        x = obs[j]
        for k, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
            x = x @ w[j] + b[j]
            x = torch.tanh(x) if k < 3 else x
        assert torch.allclose(out[j], x, atol=1e-6)


# --- IQF / MQF / CA-MQF ------------------------------------------------------------------------------------
def test_ca_weighting_equals_the_column_sum_formula():
    before, after = graph_pair("drop_malfunctioning", AGENTS, "agent_1")
    assert before.coefficients.tolist() == pytest.approx([1, 1, 1, 1])  # complete graph 1/n: plain MQF
    assert after.coefficients.tolist() == pytest.approx([1, 0.25, 1, 1])  # others stop caring about agent_1
    torch.manual_seed(0)
    q, next_q = torch.randn(4, 16), torch.randn(4, 16)
    rewards, terminated = torch.randn(16), (torch.rand(16) < 0.3).float()
    W = after.weights
    # Q_tot = sum_i sum_j W[i, j] Q_j, spelled out
    q_tot = sum(W[i, j] * q[j] for i in range(4) for j in range(4))
    next_tot = sum(W[i, j] * next_q[j] for i in range(4) for j in range(4))
    expected = ((rewards + 0.9 * (1 - terminated) * next_tot - q_tot) ** 2).mean()
    mixing = torch.as_tensor(after.coefficients, dtype=torch.float32)
    assert td_loss(*td_terms(q, next_q, rewards, terminated, 0.9, mixing)).item() == pytest.approx(
        expected.item(), rel=1e-5
    )


def test_iqf_agents_learn_independently_and_mqf_couples_them():
    torch.manual_seed(0)
    q = torch.randn(4, 8, requires_grad=True)
    next_q, rewards, terminated = torch.randn(4, 8), torch.randn(8), torch.zeros(8)

    def grad_of_agent0(q_values, mixing):
        td_loss(*td_terms(q_values, next_q, rewards, terminated, 0.99, mixing)).backward()
        return q.grad[0].clone()

    for mixing in (None, torch.ones(4)):  # IQF, MQF
        q.grad = None
        g = grad_of_agent0(q, mixing)
        q.grad = None
        shifted = q + torch.tensor([0.0, 5.0, 0.0, 0.0])[:, None]  # change agent_1's Q only
        g_shifted = grad_of_agent0(shifted, mixing)
        assert torch.equal(g, g_shifted) == (mixing is None)
    # IQF's target: r + gamma * (agent's own max), per agent
    loss = td_loss(*td_terms(q.detach(), next_q, rewards, terminated, 0.5, None))
    assert loss.item() == pytest.approx((((rewards + 0.5 * next_q) - q.detach()) ** 2).mean(1).sum().item())


@pytest.mark.parametrize("mixing", [None, torch.ones(4)], ids=["iqf", "mqf"])
def test_learning_finds_each_agents_best_action_from_the_team_reward(mixing):
    """A one-step task (gamma 0): team reward = sum_j -(a_j - peak_j)^2 from random actions; after a few
    hundred updates of the TD loss the greedy action of every agent is near its own peak."""
    torch.manual_seed(0)
    peaks = torch.tensor([[0.5, -0.5], [-0.6, 0.2], [0.0, 0.7], [0.8, 0.8]])
    basis = Basis("polynomial", 2, 2)
    qf = StackedQFunctionals(n_agents=4, obs_dim=3, n_features=basis.n_features, hidden=32)
    optimizer = torch.optim.Adam(qf.parameters(), lr=3e-3)
    obs = torch.zeros(4, 256, 3)
    for _ in range(400):
        actions = torch.empty(4, 256, 2).uniform_(-1, 1)
        rewards = -((actions - peaks[:, None]) ** 2).sum(-1).sum(0)  # one team reward per sample
        q_taken = (qf(obs) * basis(actions)).sum(-1)
        loss = td_loss(*td_terms(q_taken, torch.zeros(4, 256), rewards, torch.zeros(256), 0.0, mixing))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        samples = torch.empty(5000, 2).uniform_(-1, 1)
        best = greedy_actions(qf(obs[:, :1]), samples, basis)[:, 0]
    assert torch.allclose(best, peaks, atol=0.1), best


def test_one_shared_index_set_gives_every_agent_the_same_time_steps():
    memory = JointReplayMemory(capacity=50, n_agents=4, obs_dim=3, act_dim=2)
    for t in range(70):  # wraps around
        obs = np.full((4, 3), t, np.float32) + np.arange(4)[:, None] / 10  # agent j at step t: t + j/10
        memory.add(obs, np.full((4, 2), t), float(t), obs + 1, t % 7 == 0)
    assert memory.size == 50
    batch = memory.batch(np.random.default_rng(0).integers(0, memory.size, 32), "cpu")
    t = batch["rewards"]
    assert batch["obs"].shape == (4, 32, 3)
    for j in range(4):
        assert torch.allclose(batch["obs"][j, :, 0], t + j / 10)
        assert torch.allclose(batch["next_obs"][j, :, 0], t + 1 + j / 10)
        assert torch.equal(batch["actions"][j, :, 0], t)
    assert torch.equal(batch["terminated"], (t % 7 == 0).float())
    restored = JointReplayMemory(capacity=50, n_agents=4, obs_dim=3, act_dim=2)
    restored.load_state_dict(memory.state_dict())
    assert np.array_equal(restored.obs, memory.obs) and restored.pos == memory.pos


def test_compounded_soft_update_equals_one_update_per_step():
    torch.manual_seed(0)
    online, target = torch.nn.Linear(4, 3), torch.nn.Linear(4, 3)
    stepwise = torch.nn.Linear(4, 3)
    stepwise.load_state_dict(target.state_dict())
    for _ in range(10):
        soft_update(stepwise, online, 0.01)
    soft_update(target, online, 1 - (1 - 0.01) ** 10)
    for a, b in zip(stepwise.parameters(), target.parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-6)


def test_target_rate_per_env_step_compounds_and_per_update_does_not():
    assert target_rate(0.01, "update", 10) == 0.01  # the authors' code
    assert target_rate(0.01, "env-step", 10) == pytest.approx(0.0956179, abs=1e-7)  # 1 - 0.99^10
    assert target_rate(0.01, "env-step", 1) == pytest.approx(0.01)


def test_squared_and_huber_td_losses_by_hand():
    q, y = torch.tensor([0.0, 0.0]), torch.tensor([0.5, 3.0])
    assert td_loss(q, y).item() == pytest.approx((0.25 + 9) / 2)
    # Huber, delta 1: 0.5 * 0.5^2 inside, 1 * (3 - 0.5) outside; delta 2: 0.5 * 0.25 and 2 * (3 - 1)
    assert td_loss(q, y, "huber", 1.0).item() == pytest.approx((0.125 + 2.5) / 2)
    assert td_loss(q, y, "huber", 2.0).item() == pytest.approx((0.125 + 4.0) / 2)
    # IQF: (n_agents, B), the agents' mean losses are summed
    q2, y2 = torch.zeros(2, 2), torch.tensor([[0.5, 3.0], [1.0, -1.0]])
    assert td_loss(q2, y2, "huber").item() == pytest.approx((0.125 + 2.5) / 2 + (0.5 + 0.5) / 2)
    assert td_loss(q2, y2).item() == pytest.approx(9.25 / 2 + 1.0)


def test_td_terms_by_hand():
    q_taken = torch.tensor([[1.0, 2.0], [3.0, 4.0]])  # (2 agents, B=2)
    next_v = torch.tensor([[10.0, 20.0], [30.0, 40.0]])
    rewards, terminated = torch.tensor([1.0, -1.0]), torch.tensor([0.0, 1.0])
    q, y = td_terms(q_taken, next_v, rewards, terminated, 0.5, None)  # IQF: per agent
    assert q.tolist() == q_taken.tolist() and y.tolist() == [[6.0, -1.0], [16.0, -1.0]]
    q, y = td_terms(q_taken, next_v, rewards, terminated, 0.5, torch.tensor([1.0, 0.25]))  # CA
    assert q.tolist() == [1 + 0.75, 2 + 1.0] and y.tolist() == [1 + 0.5 * (10 + 7.5), -1.0]


def test_next_value_max_and_top_mean_by_hand():
    basis = Basis("polynomial", 1, 1)  # features (1, a)
    samples = torch.tensor([[-1.0], [0.0], [1.0]])
    target_coeffs = torch.tensor([[[0.0, 2.0]]])  # Q'(s', a) = 2a: values -2, 0, 2
    assert next_value(target_coeffs, samples, basis, "max", 0.01).item() == 2.0
    assert next_value(target_coeffs, samples, basis, "top-mean", 0.5).item() == 1.0  # top 2 of 3
    assert next_value(target_coeffs, samples, basis, "top-mean", 0.01).item() == 2.0  # at least one
    assert next_value(target_coeffs, samples, basis, "top-mean", 1.0).item() == 0.0  # all: the mean
    # per agent and per transition: (n_agents 2, B 2, K) -> (2, 2)
    two = torch.tensor([[[0.0, 2.0], [1.0, -1.0]], [[3.0, 0.0], [0.0, 0.0]]])
    assert next_value(two, samples, basis, "max", 0.01).tolist() == [[2.0, 2.0], [3.0, 0.0]]
    assert next_value(two, samples, basis, "top-mean", 0.5).tolist() == [[1.0, 1.5], [3.0, 0.0]]


# --- the experiment -------------------------------------------------------------------------------------
def run(cwd, *args, check=True):
    proc = subprocess.run([sys.executable, SCRIPT, *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def read_rows(run_dir):
    with open(os.path.join(run_dir, "eval.jsonl")) as f:
        return [json.loads(line) for line in f]


@pytest.fixture(scope="module")
def ca_run(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("ca")
    run(cwd, *CA, "--save-model", *TINY)
    return cwd


def test_ca_mqf_smoke_run_writes_the_logging_contract(ca_run):
    run_dir = ca_run / "runs" / "a"
    config = json.loads((run_dir / "config.json").read_text())
    assert config["method"] == "CA-MQF" and config["env_id"] == "Ant-4x2" and config["agents"] == list(AGENTS)
    rows = read_rows(run_dir)
    assert [(r["kind"], r["episode"], r["phase"]) for r in rows] == [
        ("eval", 2, "before"),
        ("test", 3, "before"),
        ("eval", 4, "after"),
        ("eval", 6, "after"),
        ("test", 6, "after"),
    ]
    for r in rows:
        assert r["n_episodes"] == 2 and np.isfinite(r["team_return"]) and r["origin_distance"] >= 0
        assert 1 <= len(r["trajectory"]) <= 30 and len(r["trajectory"][0]) == 2
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["before"] == rows[1] and summary["after"] == rows[4]
    assert summary["malfunction_episode"] == 3 and summary["n_updates"] > 0
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(run_dir))
    # tools/replay.py plays the saved policy with the locked leg and films it
    cmd = [sys.executable, os.path.join(os.path.dirname(SCRIPT), "tools", "replay.py"), str(run_dir / "model.pt")]
    argv = [*cmd, "--out", "a.mp4", "--episodes", "2"]
    replay = subprocess.run(argv, cwd=ca_run, capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0, replay.stderr
    assert "CA-MQF, malfunction: True; 2 episodes" in replay.stdout and (ca_run / "a.mp4").stat().st_size > 0


def test_replay_plays_a_checkpoint_with_the_locked_leg_it_had(ca_run):
    """checkpoint.pt (episode 4, after the lock at episode 3): the failed legs and their held angles come from its
    loop state; with --healthy the same policy plays without them."""
    ckpt = torch.load(ca_run / "runs" / "a" / "checkpoint.pt", weights_only=True)
    assert ckpt["loop"]["phase"] == "after" and ckpt["loop"]["failed"] == ["agent_1"]
    assert len(ckpt["loop"]["lock_angles"]) == 2  # agent_1's hip and ankle
    replay = [sys.executable, os.path.join(os.path.dirname(SCRIPT), "tools", "replay.py")]
    out = {}
    for extra in ([], ["--healthy"]):
        cmd = [*replay, str(ca_run / "runs" / "a" / "checkpoint.pt"), *extra]
        proc = subprocess.run(cmd, cwd=ca_run, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        out[bool(extra)] = proc.stdout
    assert "malfunction: True; 1 episodes" in out[False] and "malfunction: False; 1 episodes" in out[True]


@pytest.mark.parametrize(
    "algo,method,options,top_fraction",
    [
        ("iqf", "IQF", ["--basis", "fourier", "--target-value", "max", "--td-loss", "huber"], 0.1),
        ("iqf", "IQF", ["--top-fraction", "0.05"], 0.05),
        ("mqf", "MQF", ["--basis", "legendre", "--tau-per", "env-step"], 0.01),
        ("mqf", "MQF", ["--tau-per", "update", "--target-value", "max", "--td-loss", "squared"], 0.01),
    ],
)
def test_iqf_and_mqf_smoke_runs_with_other_bases_and_a_locked_leg(tmp_path, algo, method, options, top_fraction):
    run(tmp_path, "--algo", algo, "--run-name", "r", "--malfunction-mode", "lock", *options, *TINY)
    summary = json.loads((tmp_path / "runs" / "r" / "summary.json").read_text())
    assert summary["method"] == method and summary["n_updates"] > 0
    assert (summary["before"]["phase"], summary["after"]["phase"]) == ("before", "after")
    # --top-fraction's default is per method (IQF 10%, MQF 1%), written resolved into config.json
    assert json.loads((tmp_path / "runs" / "r" / "config.json").read_text())["top_fraction"] == top_fraction


def test_same_seed_same_log(ca_run, tmp_path):
    run(tmp_path, *CA, *TINY)
    assert read_rows(tmp_path / "runs" / "a") == read_rows(ca_run / "runs" / "a")


def test_resume_equals_uninterrupted(ca_run, tmp_path, run_main):
    """Continue a copy of the finished run from its last checkpoint (episode 4, after the malfunction)."""
    shutil.copytree(ca_run / "runs", tmp_path / "runs")
    run_dir = tmp_path / "runs" / "a"
    for f in ("summary.json", "model.pt"):
        os.remove(run_dir / f)
    with open(run_dir / "eval.jsonl", "a") as f:
        f.write('{"kind": "eval", "episode": 999, "stale": "written after the checkpoint"}\n')
    code, err = run_main("iqf_mqf_ca.py", tmp_path, *CA, "--algo", "iqf", "--resume", *TINY)
    assert code == 2 and "written with other options: --algo iqf (saved: ca-mqf)" in err
    run(tmp_path, *CA, "--save-model", "--resume", *TINY)
    assert read_rows(run_dir) == read_rows(ca_run / "runs" / "a")
    resumed = torch.load(run_dir / "model.pt", weights_only=True)["nets"]["qf"]
    original = torch.load(ca_run / "runs" / "a" / "model.pt", weights_only=True)["nets"]["qf"]
    assert all(torch.equal(resumed[k], original[k]) for k in original)
    assert json.loads((run_dir / "summary.json").read_text())["before"] == read_rows(run_dir)[1]


def test_diagnostics_reach_tensorboard(tmp_path):
    """Every 100 updates: the loss, its squared-error equivalent, Q_tot, the target, the reward, the gradient's
    norm (a diagnostic only: nothing clips it)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run(tmp_path, "--algo", "mqf", "--run-name", "d", "--td-loss", "huber", *TINY, "--train-frequency", "1")
    events = EventAccumulator(str(tmp_path / "runs" / "d"))
    events.Reload()
    tags = ("td_loss", "td_loss_mse", "q_taken_mean", "target_mean", "reward_mean", "grad_norm")
    for tag in tags:
        values = [e.value for e in events.Scalars(f"losses/{tag}")]
        assert len(values) == 1 and np.isfinite(values[0])
    huber, mse = events.Scalars("losses/td_loss")[0].value, events.Scalars("losses/td_loss_mse")[0].value
    assert huber <= mse / 2 + 1e-6  # Huber (delta 1) never exceeds half the squared error
    assert events.Scalars("losses/grad_norm")[0].value > 0


def test_the_replay_memory_holds_the_chosen_action_of_the_failed_leg(tmp_path):
    """The zero malfunction zeroes the failed leg's torque in the env; the memory keeps what the agent chose."""
    run(tmp_path, "--algo", "ca-mqf", "--run-name", "e", "--malfunction-mode", "zero", *TINY)
    ckpt = torch.load(tmp_path / "runs" / "e" / "checkpoint.pt", weights_only=True)  # at episode 4
    actions, steps = ckpt["memory"]["actions"], 3 * 30  # three healthy 30-step episodes first
    assert ckpt["loop"]["episode"] == 4 and actions.shape[1] == 4 * 30  # no flip in these short episodes
    assert ckpt["loop"]["failed"] == ckpt["loop"]["named"] == ["agent_1"]
    assert (actions[1, steps:] != 0).all() and (actions[1, :steps] != 0).all()
    assert (actions[[0, 2, 3], steps:] != 0).all()


def test_branching_mqf_and_ca_mqf_from_one_checkpoint_equals_the_full_runs(ca_run, tmp_path):
    """One MQF run writes malfunction.pt; CA-MQF and MQF branched from it log what full runs log."""
    lock = ["--malfunction-mode", "lock"]
    run(tmp_path, "--algo", "mqf", "--run-name", "mqf", "--malfunction-checkpoint", *lock, *TINY)
    branch = ["--branch-from", "runs/mqf/malfunction.pt", *lock, *TINY]
    run(tmp_path, "--algo", "ca-mqf", "--run-name", "b_ca", *branch)
    run(tmp_path, "--algo", "mqf", "--run-name", "b_mqf", *branch)
    assert read_rows(tmp_path / "runs" / "b_ca") == read_rows(ca_run / "runs" / "a")
    assert read_rows(tmp_path / "runs" / "b_mqf") == read_rows(tmp_path / "runs" / "mqf")
    full = json.loads((tmp_path / "runs" / "mqf" / "summary.json").read_text())
    branched = json.loads((tmp_path / "runs" / "b_mqf" / "summary.json").read_text())
    assert branched["before"] == full["before"] and branched["after"] == full["after"]


def test_a_branch_may_change_the_target_value_after_the_malfunction(tmp_path):
    """--target-value acts from the branch point on: the same healthy rows, another after-phase. (With the
    default 1% of TINY's 64 sampled actions, top-mean would average one value, the max: hence --top-fraction.)"""
    source = [*TINY, "--train-frequency", "1", "--target-value", "max"]
    run(tmp_path, "--algo", "mqf", "--run-name", "mqf", "--malfunction-checkpoint", *source)
    branch = ["--branch-from", "runs/mqf/malfunction.pt", *TINY, "--train-frequency", "1"]
    run(tmp_path, "--algo", "mqf", "--run-name", "top", *branch, "--target-value", "top-mean", "--top-fraction", "0.5")
    full, top = read_rows(tmp_path / "runs" / "mqf"), read_rows(tmp_path / "runs" / "top")
    before = [r for r in full if r["phase"] == "before"]
    assert before and [r for r in top if r["phase"] == "before"] == before
    assert [r for r in top if r["phase"] == "after"] != [r for r in full if r["phase"] == "after"]
    config = json.loads((tmp_path / "runs" / "top" / "config.json").read_text())
    assert config["target_value"] == "top-mean" and config["top_fraction"] == 0.5 and "max_grad_norm" not in config
    run(
        tmp_path,
        "--algo",
        "mqf",
        "--run-name",
        "noisy",
        *branch,
        "--malfunction-mode",
        "noisy",
        "--malfunction-strength",
        "1.0",
    )
    assert [r for r in read_rows(tmp_path / "runs" / "noisy") if r["phase"] == "before"] == before
    config = json.loads((tmp_path / "runs" / "noisy" / "config.json").read_text())
    assert config["malfunction_mode"] == "noisy" and config["malfunction_strength"] == 1.0


def test_bad_branches_are_refused_and_write_nothing(ca_run, run_main, tmp_path):
    shutil.copytree(ca_run / "runs", tmp_path / "runs")
    later = str(tmp_path / "runs" / "a" / "checkpoint.pt")  # episode 4, after the malfunction at 3
    code, err = run_main("iqf_mqf_ca.py", tmp_path, *CA[:-1], "b", "--branch-from", later, *TINY)
    assert code == 2 and "is a checkpoint, not a malfunction.pt" in err.strip().splitlines()[-1]
    foreign = tmp_path / "maddpg.pt"
    torch.save({"script": "maddpg.py", "args": {}, "episode": 3}, foreign)
    code, err = run_main("iqf_mqf_ca.py", tmp_path, "--run-name", "b", "--branch-from", str(foreign), *TINY)
    assert code == 2 and "is from maddpg.py" in err
    run(tmp_path, "--algo", "mqf", "--run-name", "m", "--malfunction-checkpoint", *TINY)
    point = str(tmp_path / "runs" / "m" / "malfunction.pt")
    code, err = run_main(
        "iqf_mqf_ca.py", tmp_path, "--run-name", "b", "--branch-from", point, "--agent-conf", "2x4", *TINY
    )
    assert code == 2 and "written with other options: --agent-conf 2x4 (saved: 4x2)" in err
    code, err = run_main("iqf_mqf_ca.py", tmp_path, "--algo", "iqf", "--run-name", "b", "--branch-from", point, *TINY)
    assert code == 2 and "between mqf and ca-mqf only" in err
    assert not (tmp_path / "runs" / "b").exists()


# --- bad input: a one-line error, exit 2, nothing written --------------------------------------------------
@pytest.mark.parametrize(
    "args,message",
    [
        (["--algo", "qmix"], "invalid choice 'qmix' for argument '--algo'"),
        (["--basis", "wavelet"], "invalid choice 'wavelet' for argument '--basis'"),
        (["--relational-graph", "nonsense"], "unknown relational graph 'nonsense'"),
        (["--rank", "0"], "--rank must be >= 1"),
        (["--n-action-samples", "0"], "--n-action-samples must be >= 1"),
        (["--malfunction-agent", "agent_9"], "--malfunction-agent must be one of agent_0, agent_1, agent_2, agent_3"),
        (["--malfunction-mode", "melt"], "invalid choice 'melt' for argument '--malfunction-mode'"),
        (["--resume"], "--resume needs --run-name"),
        (["--resume", "--run-name", "missing"], "no checkpoint at runs/missing/checkpoint.pt"),
        (["--huber-delta", "0"], "--huber-delta must be a finite number > 0"),
        (["--learning-rate", "inf"], "--learning-rate must be a finite number > 0"),
        (["--tau", "0"], "--tau must lie in (0, 1]"),
        (["--exploration-noise", "-0.1"], "--exploration-noise must be a finite number >= 0"),
        (
            ["--malfunction-episode", "6", "--total-episodes", "6"],
            "--malfunction-episode must lie in (0, --total-episodes)",
        ),
        (["--buffer-size", "16", "--batch-size", "32"], "--buffer-size must be >= --batch-size"),
        (["--max-grad-norm", "1"], "Unrecognized options: --max-grad-norm"),  # removed (issue 35)
        (["--bf16"], "Unrecognized options: --bf16"),
        (["--target-value", "double"], "invalid choice 'double' for argument '--target-value'"),
        (["--replay-action", "executed"], "Unrecognized options: --replay-action"),
        (["--top-fraction", "1.5"], "--top-fraction must lie in (0, 1]"),
        (["--branch-from", "nowhere.pt"], "no checkpoint at nowhere.pt"),
    ],
)
def test_bad_input_exits_2_with_one_line(run_main, tmp_path, args, message):
    code, err = run_main("iqf_mqf_ca.py", tmp_path, *args)
    # The last line: gymnasium_robotics prints a notice about Adroit envs on stderr when first imported.
    last = err.strip().splitlines()[-1]
    assert code == 2 and last.startswith("error: ") and message in last and "Traceback" not in err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("*.json"))


def test_corrupt_checkpoint_and_existing_run_are_refused_untouched(run_main, tmp_path):
    run_dir = tmp_path / "runs" / "x"
    run_dir.mkdir(parents=True)
    (run_dir / "checkpoint.pt").write_bytes(b"not a checkpoint")
    (run_dir / "eval.jsonl").write_text('{"kind": "eval"}\n')
    before = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    code, err = run_main("iqf_mqf_ca.py", tmp_path, "--resume", "--run-name", "x")
    assert code == 2 and "cannot read" in err.strip().splitlines()[-1] and "Traceback" not in err
    code, err = run_main("iqf_mqf_ca.py", tmp_path, "--run-name", "x")
    assert code == 2 and "already holds a run" in err
    assert {p.name: p.read_bytes() for p in run_dir.iterdir()} == before


def test_inspect_q_reads_a_checkpoint_and_recomputes_its_q(ca_run, run_main, tmp_path):
    sys.path.insert(0, os.path.join(os.path.dirname(SCRIPT), "tools"))
    from inspect_q import Args, inspect

    ckpt_path = ca_run / "runs" / "a" / "checkpoint.pt"
    r = inspect(Args(str(ckpt_path), last=50))
    ckpt = torch.load(ckpt_path, weights_only=True)
    memory = ckpt["memory"]
    assert r["episode"] == ckpt["loop"]["episode"] == 4 and r["n_transitions"] == 50
    newest = (memory["pos"] - 1 - np.arange(50)) % len(memory["rewards"])
    assert r["mean_reward"] == pytest.approx(float(memory["rewards"][newest].mean()))
    # Q of the taken actions, recomputed here from the saved online network
    basis = Basis("polynomial", 2, 2)
    qf = StackedQFunctionals(4, memory["obs"].shape[-1], basis.n_features, ckpt["args"]["hidden_size"])
    qf.load_state_dict(ckpt["nets"]["qf"])
    obs, actions = memory["obs"][:, newest], memory["actions"][:, newest]  # tensors: a weights-only file
    with torch.no_grad():
        expected = (qf(obs) * basis(actions)).sum(-1).mean(1)
    assert r["q_taken"] == pytest.approx(expected.tolist(), rel=1e-5)
    # the max over samples bounds Q at the greedy action; |a| <= 1
    assert all(0 <= a <= 1 for a in r["greedy_abs_action"]) and len(r["max_q"]) == len(r["target_max_q"]) == 4
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    code, err = run_main("tools/inspect_q.py", tmp_path, str(tmp_path / "bad.pt"))
    assert code == 2 and "cannot read" in err and "Traceback" not in err


def a_checkpoint(hidden_size: int = 8, **changes) -> dict:
    """A small iqf_mqf_ca.py checkpoint.pt as inspect_q reads it: options, both networks, replay memory, loop."""
    args = iqf_mqf_ca.Args(hidden_size=hidden_size)
    basis = Basis(args.basis, 2, args.rank)
    memory = JointReplayMemory(30, 4, 5, 2)
    rng = np.random.default_rng(0)
    for _ in range(40):  # wraps around
        memory.add(rng.normal(size=(4, 5)), rng.uniform(-1, 1, (4, 2)), rng.normal(), rng.normal(size=(4, 5)), 0.0)
    nets = {k: StackedQFunctionals(4, 5, basis.n_features, args.hidden_size).state_dict() for k in ("qf", "target")}
    ckpt = {"script": iqf_mqf_ca.SCRIPT, "format": iqf_mqf_ca.CHECKPOINT_FORMAT, "args": vars(args), "nets": nets}
    return ckpt | {"memory": memory.state_dict(), "loop": {"episode": 7}} | changes


def test_inspect_q_reads_the_file_itself_weights_only(tmp_path, monkeypatch):
    """It needs no loader of iqf_mqf_ca.py's (the experiment shell moves out of the script)."""
    monkeypatch.delattr(iqf_mqf_ca, "load_checkpoint", raising=False)
    monkeypatch.delitem(sys.modules, "inspect_q", raising=False)  # a fresh import, without that loader
    monkeypatch.syspath_prepend(os.path.join(os.path.dirname(SCRIPT), "tools"))
    inspect_q = importlib.import_module("inspect_q")
    torch.save(a_checkpoint(), tmp_path / "checkpoint.pt")
    r = inspect_q.inspect(inspect_q.Args(str(tmp_path / "checkpoint.pt"), last=10, n_action_samples=16))
    assert r["episode"] == 7 and r["n_transitions"] == 10 and len(r["q_taken"]) == 4
    assert all(0 <= a <= 1 for a in r["greedy_abs_action"]) and len(r["target_max_q"]) == 4


@pytest.mark.parametrize(
    "content,message",
    [
        ("model", "needs a checkpoint.pt or malfunction.pt"),  # --save-model's file: the policy, no replay memory
        ({"script": "vdn_ca.py", "format": 4}, "vdn_ca.py"),
        ("other format", "format"),
        ([1, 2, 3], "iqf_mqf_ca.py"),
        ("exploit", "cannot read"),
        ("missing", "no checkpoint at"),
        ("no target", "target"),
        ("no loop", "loop"),
        ("no args", "args"),
        ("short memory", "memory"),
        ("wrong shapes", "does not fit"),
    ],
)
def test_inspect_q_on_a_file_it_cannot_use_is_a_one_line_error(run_main, tmp_path, content, message):
    class Exploit:  # unpickling this would create a file
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'pwned'}",))

    path, ckpt = tmp_path / "x.pt", a_checkpoint()
    model = {k: ckpt[k] for k in ("script", "format", "args")} | {"nets": {"qf": ckpt["nets"]["qf"]}, "episode": 7}
    contents = {
        "model": model | {"method": "CA-MQF", "malfunction": True, "lock_angles": None},
        "other format": ckpt | {"format": iqf_mqf_ca.CHECKPOINT_FORMAT + 1},
        "exploit": ckpt | {"payload": Exploit()},
        "no target": ckpt | {"nets": {"qf": ckpt["nets"]["qf"]}},
        "no loop": {k: v for k, v in ckpt.items() if k != "loop"},
        "no args": {k: v for k, v in ckpt.items() if k != "args"},
        "short memory": ckpt | {"memory": {k: v for k, v in ckpt["memory"].items() if k != "pos"}},
        "wrong shapes": ckpt | {"nets": ckpt["nets"] | {"target": a_checkpoint(hidden_size=4)["nets"]["qf"]}},
    }
    if content != "missing":
        torch.save(contents.get(content, content) if isinstance(content, str) else content, path)
    code, err = run_main("tools/inspect_q.py", tmp_path, str(path))
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert message in err and str(path) in err
    assert not (tmp_path / "pwned").exists()
