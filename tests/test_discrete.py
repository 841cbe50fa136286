"""idqn.py and vdn_ca.py: TD targets and CA weighting by hand, the batched networks, the experiment shell
(malfunction schedule, logs, resume, determinism, bad input, replay) and a short learning test."""

import contextlib
import io
import json
import os
import runpy
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import idqn
import vdn_ca
from buffers import ReplayMemory
from relational import graph_pair

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
AGENTS = ("blue", "red", "orange", "green")
# Tiny runs: every code path (learning, eval rows, the malfunction at episode 20, checkpoints) in seconds.
TINY = "--total-episodes 40 --malfunction-episode 20 --eval-every 5 --exploration-episodes 10".split()
TINY += "--checkpoint-every 10 --buffer-size 2000 --hidden-size 32 --train-iterations 2 --keep-checkpoint".split()


def run(script, *args, cwd, check=True):
    """Run a script in a fresh interpreter (what a user does)."""
    proc = subprocess.run(
        [sys.executable, os.path.join(REPO, script), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def main(script, *args, cwd, check=True):
    """Run a script's __main__ in this process (no interpreter start-up: most tests use this); returns an
    object like subprocess.run's."""
    out, err, argv, here = io.StringIO(), io.StringIO(), sys.argv, os.getcwd()
    sys.argv = [script, *args]
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            runpy.run_path(os.path.join(REPO, script), run_name="__main__")
        returncode = 0
    except SystemExit as e:
        returncode = e.code if isinstance(e.code, int) else 1
    finally:
        sys.argv = argv
        os.chdir(here)
    result = subprocess.CompletedProcess(args, returncode, out.getvalue(), err.getvalue())
    if check:
        assert returncode == 0, result.stderr
    return result


def rows(run_dir):
    with open(os.path.join(run_dir, "eval.jsonl")) as f:
        return [json.loads(line) for line in f]


# --- the method, against hand-computed numbers ---------------------------------------------------------
REWARDS = torch.tensor([[6.0, -4.0, 10.0, -1.0]])  # (batch 1, agents blue red orange green)
NEXT_Q_MAX = torch.tensor([[1.0, 2.0, 3.0, 4.0]])


def test_idqn_td_target_by_hand():
    target = idqn.td_target(REWARDS, NEXT_Q_MAX, torch.tensor([0.0]), 0.5)
    assert target.tolist() == [[6.5, -3.0, 11.5, 1.0]]  # r_i + 0.5 max Q'_i
    assert idqn.td_target(REWARDS, NEXT_Q_MAX, torch.tensor([1.0]), 0.5).tolist() == REWARDS.tolist()


def test_vdn_and_ca_td_target_by_hand():
    before, after = graph_pair("green_priority", AGENTS, "green")
    assert after.coefficients.tolist() == [1, 1, 1, 4]  # green's column: its self-loop + three edges
    not_done, done = torch.tensor([0.0]), torch.tensor([1.0])
    # VDN: r_team = 6 - 4 + 10 - 1 = 11; Q'_tot = 1 + 2 + 3 + 4 = 10
    assert vdn_ca.td_target(REWARDS, NEXT_Q_MAX, not_done, 0.5, before, False).tolist() == [16.0]
    vdn, _ = graph_pair("vdn", AGENTS, "green")
    assert vdn_ca.td_target(REWARDS, NEXT_Q_MAX, not_done, 0.5, vdn, False).tolist() == [16.0]
    # CA (rewards weighted): r_team = 6 - 4 + 10 + 4 * (-1) = 8; Q'_tot unweighted = 10
    assert vdn_ca.td_target(REWARDS, NEXT_Q_MAX, not_done, 0.5, after, False).tolist() == [13.0]
    # Algorithm 1 read literally (Q weighted too): Q'_tot = 1 + 2 + 3 + 4 * 4 = 22
    assert vdn_ca.td_target(REWARDS, NEXT_Q_MAX, not_done, 0.5, after, True).tolist() == [19.0]
    assert vdn_ca.td_target(REWARDS, NEXT_Q_MAX, done, 0.5, after, True).tolist() == [8.0]


def test_td_losses_by_hand():
    _, after = graph_pair("green_priority", AGENTS, "green")
    q_taken = torch.tensor([[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 1.0]])
    targets = torch.tensor([13.0, 2.0])
    # VDN: Q_tot = 10 and 1 against 13 and 2; CA with weighted Q: 1 + 2 + 3 + 4 * 4 = 22 and 4
    assert vdn_ca.td_loss(q_taken, targets, after, False).item() == pytest.approx((3**2 + 1**2) / 2)
    assert vdn_ca.td_loss(q_taken, targets, after, True).item() == pytest.approx((9**2 + 2**2) / 2)
    per_agent = torch.tensor([[0.0, 2.0, 3.0, 5.0], [0.0, 0.0, 0.0, 0.0]])
    # each agent's mean over the batch, summed: blue 1/2, red 0, orange 0, green (1 + 1)/2
    assert idqn.td_loss(q_taken, per_agent).item() == pytest.approx(0.5 + 0 + 0 + 1.0)
    # Huber (delta 1): errors 3 and 1 -> 2.5 and 0.5; weighted Q: 9 and 2 -> 8.5 and 1.5; delta 4: 4.5, 0.5
    assert vdn_ca.td_loss(q_taken, targets, after, False, "huber").item() == pytest.approx((2.5 + 0.5) / 2)
    assert vdn_ca.td_loss(q_taken, targets, after, True, "huber").item() == pytest.approx((8.5 + 1.5) / 2)
    assert vdn_ca.td_loss(q_taken, targets, after, False, "huber", 4.0).item() == pytest.approx((4.5 + 0.5) / 2)
    # IDQN per agent: blue error 1 in one sample -> 0.5 / 2; green errors 1, 1 -> (0.5 + 0.5) / 2
    assert idqn.td_loss(q_taken, per_agent, "huber").item() == pytest.approx(0.25 + 0 + 0 + 0.5)


def test_batched_network_is_one_independent_mlp_per_agent():
    torch.manual_seed(0)
    net = vdn_ca.BatchedQNetwork(4, 12, 5, 16)
    x = torch.rand(4, 7, 12)
    out = net(x)
    assert out.shape == (4, 7, 5)
    for k in range(4):
        h = x[k]
        for layer, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
            h = h @ w[k] + b[k]
            h = torch.relu(h) if layer < 2 else h
        torch.testing.assert_close(out[k], h)
    out[2].sum().backward()  # agent 2's output depends on agent 2's weights only
    for w in net.weights:
        assert w.grad[[0, 1, 3]].abs().sum() == 0 and w.grad[2].abs().sum() > 0


def test_replay_memory_wraps_and_samples_agent_major():
    memory = ReplayMemory(3, 4, 2)
    for t in range(5):
        obs = np.full((4, 2), t, np.float32)
        memory.add(obs=obs, actions=np.arange(4), rewards=np.full(4, t), next_obs=obs + 1, dones=t == 4)
    assert (memory.size, memory.pos) == (3, 2)
    assert sorted(memory.data["obs"][0, :, 0].tolist()) == [2, 3, 4]  # the oldest two were overwritten
    batch = memory.sample(np.random.default_rng(0), (2, 6), torch.device("cpu"))
    assert batch["obs"].shape == (4, 2, 6, 2) and batch["actions"].shape == (4, 2, 6)
    assert batch["dones"].shape == (1, 2, 6)
    torch.testing.assert_close(batch["next_obs"], batch["obs"] + 1)
    assert (batch["actions"] == torch.arange(4)[:, None, None]).all()


# --- the experiment shell --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "script,extra,method",
    [
        ("idqn.py", [], "IDQN"),
        ("vdn_ca.py", ["--relational-graph", "vdn"], "VDN"),
        ("vdn_ca.py", [], "CA-VDN"),
    ],
)
def test_smoke_run_writes_the_logging_contract(tmp_path, script, extra, method):
    proc = run(script, *TINY, *extra, "--run-name", "r", "--save-model", cwd=tmp_path)
    run_dir = tmp_path / "runs" / "r"
    config = json.loads((run_dir / "config.json").read_text())
    assert config["method"] == method and config["env_id"] == "gridworld" and config["agents"] == list(AGENTS)
    assert config["script"] == script and config["total_episodes"] == 40
    log = rows(run_dir)
    evals, tests = [r for r in log if r["kind"] == "eval"], [r for r in log if r["kind"] == "test"]
    assert [r["episode"] for r in evals] == list(range(5, 41, 5))
    assert [(r["episode"], r["phase"]) for r in tests] == [(20, "before"), (40, "after")]
    assert [r["phase"] for r in evals] == ["before"] * 4 + ["after"] * 4
    for r in log:
        assert set(r["returns"]) == set(AGENTS) and r["team_return"] == pytest.approx(sum(r["returns"].values()))
        assert r["n_episodes"] == 1 and 1 <= r["episode_length"] <= 25
        assert r["train_team_return"] == pytest.approx(sum(r["train_returns"].values()))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["method"] == method and summary["before"] == tests[0] and summary["after"] == tests[1]
    assert (summary["total_episodes"], summary["malfunction_episode"]) == (40, 20)
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(run_dir))
    assert "episode 20: green malfunctions" in proc.stdout and "episodes/s" in proc.stdout
    # replay the saved policy (malfunction applied) into a GIF
    replay = main("tools/replay.py", str(run_dir / "model.pt"), "--out", "ep.gif", cwd=tmp_path)
    assert "malfunction: True" in replay.stdout and (tmp_path / "ep.gif").stat().st_size > 0
    # the last checkpoint (episode 30, kept) is after the malfunction too: its loop state says so
    replay = main("tools/replay.py", str(run_dir / "checkpoint.pt"), cwd=tmp_path)
    assert "malfunction: True" in replay.stdout


@pytest.mark.parametrize("reset", [True, False])
def test_epsilon_resets_at_the_malfunction(tmp_path, reset):
    flag = "--reset-epsilon" if reset else "--no-reset-epsilon"
    main("idqn.py", *TINY, "--eval-every", "1", flag, "--run-name", "r", cwd=tmp_path)
    epsilon = {r["episode"]: r["epsilon"] for r in rows(tmp_path / "runs" / "r") if r["kind"] == "eval"}
    # a row at episode e reports the epsilon of training episode e (index e - 1): 1 -> 0.05 over 10 episodes
    assert epsilon[1] == pytest.approx(1.0) and epsilon[6] == pytest.approx(1.0 - 0.95 * 5 / 10)
    assert epsilon[20] == pytest.approx(0.05)
    if reset:  # the first episode after the malfunction explores fully, then decays over 10 episodes again
        assert epsilon[21] == pytest.approx(1.0) and epsilon[26] == pytest.approx(1.0 - 0.95 * 5 / 10)
        assert epsilon[31] == pytest.approx(0.05)
    else:
        assert epsilon[21] == pytest.approx(0.05)


def test_graph_switches_exactly_at_the_malfunction(tmp_path):
    """VDN and CA-VDN share the before-graph (self-loops), so with one seed they train identically up to
    the malfunction; the CA graph changes the training from the first episode after it."""
    budget = ["--total-episodes", "21", "--malfunction-episode", "20", "--eval-every", "5", "--save-model"]
    budget += ["--checkpoint-every", "20"]  # the checkpoint at episode 20 holds the networks before the switch
    for graph in ("vdn", "green_priority"):
        main("vdn_ca.py", *TINY, *budget, "--relational-graph", graph, "--run-name", graph, cwd=tmp_path)
    files = {"_before": "checkpoint.pt", "": "model.pt"}
    models = {
        (graph, when): torch.load(tmp_path / "runs" / graph / files[when], weights_only=True)["nets"]["q_network"]
        for graph in ("vdn", "green_priority")
        for when in ("_before", "")
    }
    for k, w in models["vdn", "_before"].items():
        assert torch.equal(w, models["green_priority", "_before"][k])  # identical through episode 20
    assert not all(torch.equal(w, models["green_priority", ""][k]) for k, w in models["vdn", ""].items())
    config = json.loads((tmp_path / "runs" / "green_priority" / "config.json").read_text())
    assert config["before_coefficients"] == [1, 1, 1, 1] and config["after_coefficients"] == [1, 1, 1, 4]


@pytest.mark.parametrize("mode", ["immobile", "random"])
def test_same_seed_same_log_and_another_seed_differs(tmp_path, mode):
    for name, seed in (("a", "1"), ("b", "1"), ("c", "2")):
        main("vdn_ca.py", *TINY, "--seed", seed, "--malfunction-mode", mode, "--run-name", name, cwd=tmp_path)
    log = {name: (tmp_path / "runs" / name / "eval.jsonl").read_text() for name in "abc"}
    assert log["a"] == log["b"] and log["a"] != log["c"]


@pytest.mark.parametrize("script,mode", [("idqn.py", "immobile"), ("vdn_ca.py", "random")])
def test_killed_run_resumes_to_the_uninterrupted_log(tmp_path, script, mode):
    """A random-mode agent draws from the env's RNG, which is seeded per episode: it resumes exactly too."""
    budget = [
        "--total-episodes",
        "300",
        "--malfunction-episode",
        "150",
        "--eval-every",
        "10",
        "--malfunction-mode",
        mode,
    ]
    budget += ["--exploration-episodes", "50", "--checkpoint-every", "40", "--hidden-size", "32"]
    main(script, *budget, "--run-name", "whole", cwd=tmp_path)
    proc = subprocess.Popen(
        [sys.executable, os.path.join(REPO, script), *budget, "--run-name", "killed"],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    checkpoint = tmp_path / "runs" / "killed" / "checkpoint.pt"
    deadline = time.time() + 300
    while not checkpoint.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    time.sleep(0.3)  # let it run past the checkpoint, so eval.jsonl has rows the checkpoint does not know
    proc.kill()
    proc.wait()
    assert not (tmp_path / "runs" / "killed" / "summary.json").exists(), "the run finished before the kill"
    main(script, "--resume", "--run-name", "killed", cwd=tmp_path)
    whole, killed = tmp_path / "runs" / "whole", tmp_path / "runs" / "killed"
    assert (killed / "eval.jsonl").read_text() == (whole / "eval.jsonl").read_text()
    summaries = [json.loads((d / "summary.json").read_text()) for d in (whole, killed)]
    assert summaries[0]["after"] == summaries[1]["after"] and summaries[0]["before"] == summaries[1]["before"]


def test_resume_from_a_missing_or_corrupt_checkpoint_changes_nothing(tmp_path):
    main("idqn.py", *TINY, "--run-name", "r", cwd=tmp_path)
    run_dir = tmp_path / "runs" / "r"
    (run_dir / "checkpoint.pt").write_bytes(b"not a checkpoint")
    (run_dir / "summary.json").unlink()
    before = {f: (run_dir / f).read_bytes() for f in os.listdir(run_dir)}
    proc = main("idqn.py", "--resume", "--run-name", "r", cwd=tmp_path, check=False)
    assert proc.returncode == 2 and proc.stderr.startswith("error:") and proc.stderr.count("\n") == 1
    assert "checkpoint.pt" in proc.stderr
    assert {f: (run_dir / f).read_bytes() for f in os.listdir(run_dir)} == before
    proc = main("idqn.py", "--resume", "--run-name", "nothing", cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "no checkpoint" in proc.stderr
    # a fresh run into a run folder that holds a checkpoint is refused, not started over it
    proc = main("idqn.py", *TINY, "--run-name", "r", cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "already holds a run" in proc.stderr
    assert {f: (run_dir / f).read_bytes() for f in os.listdir(run_dir)} == before


@pytest.mark.parametrize(
    "args,message",
    [
        (["--relational-graph", "blue_priority"], "unknown relational graph"),
        (["--relational-graph", "self|self,purple>green"], "unknown agent 'purple'"),
        (["--malfunction-agent", "purple"], "--malfunction-agent must be one of blue, red, orange, green, none"),
        (["--malfunction-episode", "30000"], "--malfunction-episode must lie in (0, --total-episodes)"),
        (["--malfunction-episode", "0"], "--malfunction-episode must lie in (0, --total-episodes)"),
        (["--td-loss", "cubic"], "invalid choice 'cubic' for argument '--td-loss'"),
        (["--seed", "x"], "--seed"),
        (["--sed", "3"], "Unrecognized options: --sed"),
        (["--total-episodes", "0"], "--total-episodes must be >= 1"),
        (["--batch-size", "-1"], "--batch-size must be >= 1"),
        (["--exploration-episodes", "0"], "--exploration-episodes must be >= 1"),
        (["--learning-rate", "0"], "--learning-rate must be a finite number > 0"),
        (["--huber-delta", "0"], "--huber-delta must be a finite number > 0"),
        (["--gamma", "1.5"], "--gamma must be in [0, 1]"),
        (["--layout", "*..*/.bq./*..*"], "unknown letter 'q'"),
        (["--resume"], "--resume needs --run-name"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, message):
    proc = main("vdn_ca.py", *args, cwd=tmp_path, check=False)
    assert proc.returncode == 2 and proc.stderr.startswith("error:") and proc.stderr.count("\n") == 1
    assert message in proc.stderr
    assert not (tmp_path / "runs").exists()


# --- learning ----------------------------------------------------------------------------------------------
# 2000 episodes, malfunction at 600, each epsilon decay over 300. The learning rate is 3e-4, chosen for this
# short budget (1e-3 makes VDN's greedy policy often degrade a few hundred episodes after epsilon
# bottoms out: measured at this budget, green rescued in 5 of seeds 1-8 with 1e-3, in 7 of 8 with 3e-4).
# The outcome of a seed depends on the CPU (its float rounding): with 3e-4, 7 of seeds 1-8 on the machine
# that chose these numbers, 5 of 8 on an AMD EPYC (seeds 1, 3, 4 failed; 2026-12-20). So the
# rescue test asks for 2 of 6 seeds, which a team that does not learn the push (0 rescues) cannot pass and a
# 5-in-8 learner passes with probability 0.97 (binomial).
LEARN = ["--total-episodes", "2000", "--malfunction-episode", "600", "--exploration-episodes", "300"]
LEARN += ["--learning-rate", "3e-4", "--eval-every", "100", "--checkpoint-every", "2000"]


def test_ca_vdn_learns_the_rescue(tmp_path):
    """Short CA-VDN runs: before the malfunction all four agents consume (6 each); after it, the greedy team
    consumes every resource with green pushed onto one (green's reward > 0 needs that: it cannot move)."""
    seeds, outcomes = (1, 2, 3, 4, 5, 6), []
    # Two processes of three seeds (gridworld_seeds.py: each seed's log is the one vdn_ca.py --seed k writes),
    # one per core: 215 s against 276 s for six one-seed processes on two 2 GHz AMD cores, the same six logs.
    procs = [
        subprocess.Popen(
            [sys.executable, os.path.join(REPO, "gridworld_seeds.py"), "vdn_ca", *LEARN, "--run-name", "s"]
            + ["--seeds", *map(str, group)],
            cwd=tmp_path,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for group in (seeds[:3], seeds[3:])
    ]
    for p in procs:
        _, stderr = p.communicate(timeout=900)
        assert p.returncode == 0, stderr
    for s in seeds:
        summary = json.loads((tmp_path / "runs" / f"s__{s}" / "summary.json").read_text())
        after = summary["after"]
        outcomes.append((summary["before"]["returns"], after["returns"], after["consumed"]))
    rescued = [all(consumed.values()) and after["green"] > 0 for _, after, consumed in outcomes]
    assert sum(rescued) >= 2, outcomes
    assert sum(before["green"] > 0 for before, _, _ in outcomes) >= 4, outcomes
    shutil.rmtree(tmp_path / "runs")


def test_the_readme_snippet_loads_a_saved_model_and_acts(tmp_path):
    """The README's "Use a trained model" code, run as written against a model saved here."""
    main("vdn_ca.py", *TINY, "--save-model", "--run-name", "ca", cwd=tmp_path)
    readme = open(os.path.join(REPO, "README.md")).read()
    snippet = readme.split("## Use a trained model")[1].split("```python\n")[1].split("```")[0]
    out, here = io.StringIO(), os.getcwd()
    os.chdir(tmp_path)
    try:
        with contextlib.redirect_stdout(out):
            exec(compile(snippet, "README.md", "exec"), {})
    finally:
        os.chdir(here)
    assert "'green':" in out.getvalue() and "green on a resource:" in out.getvalue()
