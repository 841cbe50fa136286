"""maddpg.py: the MADDPG targets and losses on hand-checked numbers, and tiny end-to-end runs (logging
contract, same seed same log, resume equals uninterrupted, bad input)."""

import json
import math
import os
import shutil
import subprocess
import sys

import pytest
import torch

import ant_env
import maddpg

SCRIPT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "maddpg.py")
# 6 episodes of 20 steps, malfunction (lock mode) after 3, learning from step 40, checkpoints at 2 and 4.
TINY = (
    "--total-episodes 6 --malfunction-episode 3 --malfunction-mode lock --eval-every 2 --eval-episodes 1 "
    "--test-episodes 2 --max-episode-steps 20 --learning-starts 40 --buffer-size 1000 --batch-size 16 "
    "--hidden-size 32 --checkpoint-every 2 --log-every 2 --save-model --keep-checkpoint"
).split()


def test_critic_td_target_hand_checked():
    rewards, terminated = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0])
    next_q = torch.tensor([[10.0, 5.0], [20.0, 7.0]])  # (critics, batch)
    target = maddpg.critic_td_target(rewards, terminated, next_q, gamma=0.9)
    # 1 + 0.9 * 10, 2 (terminated: no bootstrap); 1 + 0.9 * 20, 2
    torch.testing.assert_close(target, torch.tensor([[10.0, 2.0], [19.0, 2.0]]))


def test_critic_loss_hand_checked():
    q, target = torch.tensor([[1.0, 2.0], [3.0, 4.0]]), torch.tensor([[0.0, 0.0], [3.0, 6.0]])
    # critic 0: (1 + 4) / 2, critic 1: (0 + 4) / 2
    assert maddpg.critic_loss(q, target).item() == pytest.approx(4.5)
    # Huber, delta 1: errors 1, 2 | 0, 2 -> 0.5, 1.5 | 0, 1.5; delta 2: 0.5, 2 | 0, 2
    assert maddpg.critic_loss(q, target, "huber").item() == pytest.approx(1.0 + 0.75)
    assert maddpg.critic_loss(q, target, "huber", 2.0).item() == pytest.approx(1.25 + 1.0)


def test_target_rate_per_env_step_compounds_and_per_update_does_not():
    assert maddpg.target_rate(0.01, "update", 10) == 0.01
    assert maddpg.target_rate(0.01, "env-step", 10) == pytest.approx(1 - 0.99**10)


def test_own_action_joint_puts_the_policy_action_in_its_own_slot_only():
    actions = torch.tensor([[[1.0, 1.0]], [[2.0, 2.0]]])  # (agents 2, batch 1, act 2), agent-major
    policy = torch.tensor([[[7.0, 8.0]], [[9.0, 10.0]]])
    mixed = maddpg.own_action_joint(actions, policy)
    torch.testing.assert_close(mixed, torch.tensor([[[7.0, 8.0, 2.0, 2.0]], [[1.0, 1.0, 9.0, 10.0]]]))


def test_actor_loss_and_its_gradient_hand_checked():
    """Two agents, 1-d observations and actions; actor i = tanh(w_i o_i) with w_i = 1; linear critics
    Q_0 = a_0 + 2 a_1 and Q_1 = 3 a_0 - a_1 (observation weights 0). MADDPG's actor loss puts mu_i in
    critic i's own slot only, the other action comes from the batch."""
    actor = maddpg.StackedMLP(2, [1, 1], torch.tanh, torch.tanh)
    critic = maddpg.StackedMLP(2, [4, 1], torch.relu)  # input [o_0, o_1, a_0, a_1], no hidden layer
    with torch.no_grad():
        actor.weights[0].fill_(1.0), actor.biases[0].zero_()
        critic.weights[0].copy_(torch.tensor([[0.0, 0, 1, 2], [0, 0, 3, -1]]).unsqueeze(-1))
        critic.biases[0].zero_()
    obs = torch.tensor([[[0.5], [1.0]], [[-0.5], [0.0]]])  # (agents, batch 2, 1)
    actions = torch.tensor([[[0.2], [-0.6]], [[0.4], [0.8]]])
    own = maddpg.own_action_joint(actions, actor(obs))
    q_own = critic(maddpg.critic_inputs(maddpg.joint(obs), own, 2), frozen=True).squeeze(-1)
    t = math.tanh
    expected_q = [[t(0.5) + 2 * 0.4, t(1.0) + 2 * 0.8], [3 * 0.2 - t(-0.5), 3 * -0.6 - t(0.0)]]
    torch.testing.assert_close(q_own, torch.tensor(expected_q))
    loss = maddpg.actor_loss(q_own)
    assert loss.item() == pytest.approx(-(sum(expected_q[0]) / 2 + sum(expected_q[1]) / 2), rel=1e-6)
    loss.backward()
    # d/dw_0 of -mean_b tanh(w_0 o_0) = -mean_b (1 - tanh^2) o_0; critic 1's weight 3 on a_0 plays no part
    grad_0 = -((1 - t(0.5) ** 2) * 0.5 + (1 - t(1.0) ** 2) * 1.0) / 2
    grad_1 = -(-(1 - t(-0.5) ** 2) * -0.5 + 0.0) / 2
    torch.testing.assert_close(actor.weights[0].grad.flatten(), torch.tensor([grad_0, grad_1]))
    assert critic.weights[0].grad is None  # frozen: the actor loss never trains the critics


def test_stacked_mlp_equals_one_mlp_per_agent():
    torch.manual_seed(0)
    net = maddpg.StackedMLP(3, [5, 8, 8, 2], torch.relu, torch.tanh)
    x = torch.randn(3, 4, 5)
    for i in range(3):
        h = x[i]
        for k, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
            h = h @ w[i] + b[i]
            h = torch.relu(h) if k < 2 else torch.tanh(h)
        torch.testing.assert_close(net(x)[i], h)


def test_compounded_soft_update_equals_one_per_step():
    torch.manual_seed(0)
    online, a, b = (maddpg.StackedMLP(2, [3, 4, 1], torch.relu) for _ in range(3))
    b.load_state_dict(a.state_dict())
    for _ in range(10):
        maddpg.soft_update(a, online, 0.01)
    maddpg.soft_update(b, online, 1 - 0.99**10)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(pa, pb)


def test_learning_finds_each_agents_best_action_from_the_team_reward():
    """A one-step task (every transition terminates): team reward = sum_j -(a_j - peak_j)^2, replayed from
    random actions. The loop's own update (critics on the TD target, then each actor through its critic
    with the other agents' replayed actions) brings every actor's action near its own peak, whatever the
    observation; before training they are far from it. (The ReLU critics fit the quadratic only roughly, so
    the actions come near their peaks, not onto them: about 0.1 off on average after 900 updates, from 0.5.)"""
    torch.manual_seed(0)
    n, obs_dim, batch = 4, 3, 128
    peaks = torch.tensor([[0.5, -0.5], [-0.6, 0.2], [0.0, 0.7], [0.8, 0.8]])
    actor = maddpg.StackedMLP(n, [obs_dim, 32, 32, 2], torch.tanh, torch.tanh)
    critic = maddpg.StackedMLP(n, [n * obs_dim + n * 2, 64, 64, 1], torch.relu)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=1e-3)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=3e-3)
    test_obs = torch.randn(n, 100, obs_dim)
    with torch.no_grad():
        start_error = (actor(test_obs) - peaks[:, None]).abs().mean().item()
    for _ in range(900):
        obs, actions = torch.randn(n, batch, obs_dim), torch.empty(n, batch, 2).uniform_(-1, 1)
        rewards = -((actions - peaks[:, None]) ** 2).sum(-1).sum(0)  # one team reward per transition
        target = maddpg.critic_td_target(rewards, torch.ones(batch), torch.zeros(n, batch), 0.99)
        q_taken = critic(maddpg.critic_inputs(maddpg.joint(obs), maddpg.joint(actions), n)).squeeze(-1)
        critic_optimizer.zero_grad()
        maddpg.critic_loss(q_taken, target).backward()
        critic_optimizer.step()
        own = maddpg.own_action_joint(actions, actor(obs))
        q_own = critic(maddpg.critic_inputs(maddpg.joint(obs), own, n), frozen=True).squeeze(-1)
        actor_optimizer.zero_grad()
        maddpg.actor_loss(q_own).backward()
        actor_optimizer.step()
    with torch.no_grad():
        error = (actor(test_obs) - peaks[:, None]).abs().mean().item()
    assert start_error > 0.4 and error < 0.15, (start_error, error)


def start(cwd, *extra):
    return subprocess.Popen(
        [sys.executable, SCRIPT, *extra], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(proc):
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two identical tiny runs and one with the global-state critic."""
    cwd = tmp_path_factory.mktemp("maddpg")
    procs = [start(cwd, "--run-name", "a", *TINY), start(cwd, "--run-name", "b", *TINY)]
    procs.append(start(cwd, "--run-name", "s", "--critic-input", "state", *TINY[:-1], "--no-save-model"))
    results = [finish(p) for p in procs]
    for rc, _, err in results:
        assert rc == 0, err
    return cwd, results


def read(path):
    with open(path) as f:
        return f.read()


def test_smoke_run_follows_the_logging_contract(runs):
    cwd, results = runs
    run = cwd / "runs" / "a"
    config = json.loads(read(run / "config.json"))
    assert (config["method"], config["env_id"], config["script"]) == ("MADDPG", "Ant-4x2", "maddpg.py")
    assert config["agents"] == ["agent_0", "agent_1", "agent_2", "agent_3"]
    rows = [json.loads(line) for line in read(run / "eval.jsonl").splitlines()]
    got = [(r["kind"], r["episode"], r["phase"]) for r in rows]
    assert got == [
        ("eval", 2, "before"),
        ("test", 3, "before"),
        ("eval", 4, "after"),
        ("eval", 6, "after"),
        ("test", 6, "after"),
    ]
    for r in rows:
        assert math.isfinite(r["team_return"]) and r["origin_distance"] >= 0
        assert len(r["trajectory"]) >= 1 and len(r["trajectory"][0]) == 2
    summary = json.loads(read(run / "summary.json"))
    assert summary["before"] == rows[1] and summary["after"] == rows[4]
    assert summary["method"] == "MADDPG" and summary["n_updates"] == summary["global_step"] // 10 - 4 > 0
    model = torch.load(run / "model.pt", weights_only=True)["nets"]
    assert model["actor"]["weights.0"].shape == (4, 42, 32)
    assert model["critic"]["weights.0"].shape == (4, 4 * 42 + 4 * 2, 32)  # all observations + actions
    progress = [line for line in results[0][1].splitlines() if line.startswith("a: episode ")]
    assert [line.split(" | ")[0] for line in progress] == ["a: episode 2/6", "a: episode 4/6", "a: episode 6/6"]
    assert all("episodes/s" in line and "steps/s" in line and "ETA" in line for line in progress)
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(run))
    cmd = [sys.executable, os.path.join(os.path.dirname(SCRIPT), "tools", "replay.py"), str(run / "model.pt")]
    replay = subprocess.run([*cmd, "--out", "a.mp4"], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0 and "MADDPG, malfunction: True" in replay.stdout, replay.stderr
    assert (cwd / "a.mp4").stat().st_size > 0
    state_config = json.loads(read(cwd / "runs" / "s" / "config.json"))
    assert state_config["critic_input"] == "state" and (cwd / "runs" / "s" / "summary.json").exists()


def test_same_seed_same_log(runs):
    cwd, _ = runs
    assert read(cwd / "runs" / "a" / "eval.jsonl") == read(cwd / "runs" / "b" / "eval.jsonl")


def test_resume_equals_uninterrupted(runs):
    """Run b's last checkpoint (episode 4, after the lock malfunction) resumed to the end gives run a's
    log and networks exactly."""
    cwd, _ = runs
    os.remove(cwd / "runs" / "b" / "summary.json")
    with open(cwd / "runs" / "b" / "eval.jsonl", "a") as f:  # a row the checkpoint does not know
        f.write('{"kind": "eval", "episode": 999, "stale": "written after the checkpoint"}\n')
    rc, _, err = finish(start(cwd, "--run-name", "b", "--resume", *TINY))
    assert rc == 0, err
    assert read(cwd / "runs" / "a" / "eval.jsonl") == read(cwd / "runs" / "b" / "eval.jsonl")
    a, b = (torch.load(cwd / "runs" / r / "model.pt", weights_only=True)["nets"] for r in ("a", "b"))
    for net in ("actor", "critic"):
        for k, v in a[net].items():
            assert torch.equal(v, b[net][k]), (net, k)


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--critic-input", "rgb"], "invalid choice 'rgb' for argument '--critic-input'"),
        (["--actor-learning-rate", "0"], "--actor-learning-rate must be a finite number > 0"),
        (["--learning-rate", "nan"], "--learning-rate must be a finite number > 0"),
        (["--malfunction-agent", "agent_9"], "--malfunction-agent must be one of agent_0, agent_1, agent_2, agent_3"),
        (["--tau", "1.5"], "--tau must lie in (0, 1]"),
        (["--exploration-noise", "inf"], "--exploration-noise must be a finite number >= 0"),
        (["--train-frequency", "0"], "--train-frequency must be >= 1"),
        (
            ["--malfunction-mode", "weak", "--malfunction-strength", "2"],
            "--malfunction-strength must lie in [0, 1] for weak",
        ),
        (["--replay-action", "executed"], "Unrecognized options: --replay-action"),  # removed (issue 35)
        (["--resume"], "--resume needs --run-name"),
        (["--resume", "--run-name", "missing"], "no checkpoint at"),
        (["--huber-delta", "-1"], "--huber-delta must be a finite number > 0"),
    ],
)
def test_bad_input_exits_2_with_one_line(run_main, tmp_path, argv, message):
    code, err = run_main("maddpg.py", tmp_path, *argv)
    # The last line: gymnasium_robotics prints a notice about Adroit envs on stderr when first imported.
    last = err.strip().splitlines()[-1]
    assert code == 2 and last.startswith("error: ") and message in last and "Traceback" not in err
    assert not (tmp_path / "runs").exists()


def test_corrupt_checkpoint_and_existing_run_are_refused_untouched(run_main, runs, tmp_path):
    run_dir = tmp_path / "runs" / "a"
    shutil.copytree(runs[0] / "runs" / "a", run_dir)
    (run_dir / "checkpoint.pt").write_bytes(b"not a checkpoint")
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}
    code, err = run_main("maddpg.py", tmp_path, "--run-name", "a", "--resume", *TINY)
    assert code == 2 and "cannot read" in err.strip().splitlines()[-1] and "Traceback" not in err
    code, err = run_main("maddpg.py", tmp_path, "--run-name", "a", *TINY)
    assert code == 2 and "already holds a run" in err.strip().splitlines()[-1]
    assert {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()} == before
    shutil.copy(runs[0] / "runs" / "a" / "checkpoint.pt", run_dir / "checkpoint.pt")
    before["checkpoint.pt"] = (run_dir / "checkpoint.pt").read_bytes()
    argv = ["--run-name", "a", "--resume", "--critic-input", "state", *TINY]
    code, err = run_main("maddpg.py", tmp_path, *argv)
    last = err.strip().splitlines()[-1]
    assert code == 2 and "written with other options: --critic-input state (saved: observations)" in last
    assert {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()} == before


def test_all_observations_contain_the_global_state():
    """Why the default critic input is the concatenated observations: on Ant 4x2 (agent_obsk 1) the
    agents' observations together cover every entry of the 105-d global state."""
    env = ant_env.make_env(maddpg.Args())
    covered = set().union(*(set(map(int, ix)) for ix in env.mamujoco.observation_factorization.values()))
    assert covered == set(range(len(env.state()))) and len(env.state()) == 105
