"""--at-failure: what the team keeps when an agent fails (experiment.at_failure), in the four scripts.

keep (the default) keeps the replay memory and Adam; empty-memory empties the memory, and learning waits until it
again holds the warm-up's transitions (grid-world: --batch-size, Ant: --learning-starts); empty-memory-and-optimizer
also starts Adam afresh. The runs are tests/test_shell.py's tiny ones (seconds each).
"""

import json
import shutil
import subprocess
import sys

import pytest
import torch
from test_shell import ROOT, assert_one_line_error, options, read_rows, run_script

SCRIPTS = ("idqn.py", "vdn_ca.py", "iqf_mqf_ca.py", "maddpg.py")
FAILURE = {"idqn.py": 20, "vdn_ca.py": 20, "iqf_mqf_ca.py": 3, "maddpg.py": 3}  # TINY's --malfunction-episode
EMPTY = ("empty-memory", "empty-memory-and-optimizer")


def load(path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def memory_size(ckpt) -> int:
    memory = ckpt["memory"]
    return memory["dones"].shape[1] if "dones" in memory else len(memory["rewards"])


def adam_states(ckpt) -> list:
    return [optimizer["state"] for optimizer in ckpt["optimizers"].values()]


def run_ok(script, cwd, *argv):
    code, out, err = run_script(script, cwd, *argv)
    assert code == 0, err[-3000:]
    return out


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("what", ["keep", *EMPTY])
def test_right_after_the_failure_the_memory_and_adam_are_what_the_option_says(tmp_path, script, what):
    at = FAILURE[script]  # the checkpoint at the failure's episode is written after the agent failed
    argv = options(script, total_episodes=at + 1, checkpoint_every=at, keep_checkpoint=None, at_failure=what)
    run_ok(script, tmp_path, *argv, "--run-name", "x")
    ckpt = load(tmp_path / "runs" / "x" / "checkpoint.pt")
    assert ckpt["loop"]["episode"] == at and ckpt["loop"]["failed"]
    if what == "keep":
        assert memory_size(ckpt) > 0 and ckpt["loop"]["memory_emptied_at"] == 0
    else:
        assert memory_size(ckpt) == 0 and ckpt["loop"]["memory_emptied_at"] == ckpt["loop"]["global_step"]
    fresh = what == "empty-memory-and-optimizer"
    assert all((state == {}) == fresh for state in adam_states(ckpt)), [len(s) for s in adam_states(ckpt)]


@pytest.mark.parametrize("script", ["idqn.py", "vdn_ca.py"])
def test_the_grid_world_learns_again_once_the_memory_holds_a_batch(tmp_path, script):
    """The failure at episode 20 empties the memory: episode 21's 25 steps are fewer than --batch-size 32, so no
    update; by episode 22 there is a batch, and the updates go on."""
    n_updates, sizes = {}, {}
    for total in (21, 22, 23):  # the kept checkpoint is the episode before the last
        name = f"x{total}"
        argv = options(script, total_episodes=total, checkpoint_every=1, keep_checkpoint=None)
        run_ok(script, tmp_path, *argv, "--at-failure", "empty-memory", "--run-name", name)
        ckpt = load(tmp_path / "runs" / name / "checkpoint.pt")
        n_updates[total - 1], sizes[total - 1] = ckpt["loop"]["n_updates"], memory_size(ckpt)
    assert sizes[20] == 0 and 0 < sizes[21] < 32 <= sizes[22]
    assert n_updates[21] == n_updates[20] < n_updates[22]


@pytest.mark.parametrize("script", ["iqf_mqf_ca.py", "maddpg.py"])
def test_the_ant_learns_again_once_the_memory_holds_learning_starts_transitions(tmp_path, script):
    """The failure at episode 3 empties the memory; no update until it again holds --learning-starts (40)
    transitions, though the warm-up at the start is long over; then the updates go on."""
    argv = options(script, total_episodes=6, checkpoint_every=1, keep_checkpoint=None, malfunction_checkpoint=None)
    run_ok(script, tmp_path, *argv, "--at-failure", "empty-memory", "--run-name", "x")
    run_dir = tmp_path / "runs" / "x"
    before, at_5 = load(run_dir / "malfunction.pt")["loop"], load(run_dir / "checkpoint.pt")
    assert before["n_updates"] > 0  # it learned before the failure
    emptied, since = at_5["loop"]["memory_emptied_at"], at_5["loop"]["global_step"] - at_5["loop"]["memory_emptied_at"]
    assert emptied == before["global_step"] and memory_size(at_5) == since <= 40
    assert at_5["loop"]["n_updates"] == before["n_updates"]
    run_ok(script, tmp_path, *options(script, total_episodes=12), "--resume", "--run-name", "x")
    assert json.loads((run_dir / "summary.json").read_text())["n_updates"] > before["n_updates"]  # learning again


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_option_changes_nothing_before_the_failure_and_keep_is_the_default(tmp_path, script):
    logs = {}
    for what in (None, "keep", *EMPTY):
        name = what or "default"
        run_ok(
            script, tmp_path, *options(script), *([] if what is None else ["--at-failure", what]), "--run-name", name
        )
        logs[name] = read_rows(tmp_path / "runs" / name)
    assert logs["keep"] == logs["default"]
    at = FAILURE[script]
    for what in EMPTY:
        assert [r for r in logs[what] if r["episode"] <= at] == [r for r in logs["keep"] if r["episode"] <= at]
        assert logs[what] != logs["keep"]  # after the failure the team learns from other transitions


def terminate_after(cmd, cwd, marker: str):
    """Start cmd, send SIGTERM once its output shows marker; (exit code, output)."""
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if marker in line:
            proc.terminate()
            break
    lines += proc.stdout.readlines()
    return proc.wait(timeout=300), "".join(lines)


@pytest.mark.parametrize(
    "script,changes,marker",
    [
        ("vdn_ca.py", dict(total_episodes=200, malfunction_episode=10, checkpoint_every=100), "episode 20/"),
        ("iqf_mqf_ca.py", dict(total_episodes=14, malfunction_episode=2, checkpoint_every=0), "episode 3/"),
    ],
)
def test_a_run_stopped_by_sigterm_after_the_failure_resumes_to_the_uninterrupted_log(tmp_path, script, changes, marker):
    """Cut inside the refill (the Ant) or after it (the grid-world): the resumed run has the emptied memory, the
    fresh Adam and the step it was emptied at, and writes the uninterrupted run's eval.jsonl."""
    argv = options(script, **{k: str(v) for k, v in changes.items()}, at_failure="empty-memory-and-optimizer")
    cmd = [sys.executable, f"{ROOT}/{script}", *argv]
    full = subprocess.run([*cmd, "--run-name", "full"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert full.returncode == 0, full.stderr[-2000:]
    code, out = terminate_after([*cmd, "--run-name", "cut"], tmp_path, marker)
    assert code == 130 and "checkpoint written" in out, out[-2000:]
    cut = tmp_path / "runs" / "cut"
    assert load(cut / "checkpoint.pt")["loop"]["memory_emptied_at"] > 0
    resumed = subprocess.run([*cmd, "--run-name", "cut", "--resume"], cwd=tmp_path, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert (cut / "eval.jsonl").read_bytes() == (tmp_path / "runs" / "full" / "eval.jsonl").read_bytes()


@pytest.fixture(scope="module")
def team_file(tmp_path_factory):
    """A tiny MQF run's malfunction.pt cut to a team file (tools/team.py), beside its run's eval.jsonl."""
    cwd = tmp_path_factory.mktemp("team")
    for script in ("iqf_mqf_ca.py", "maddpg.py"):
        name = f"src-{script[:-3]}"
        run_ok(script, cwd, *options(script, malfunction_checkpoint=None), "--run-name", name)
        run_ok("tools/team.py", cwd, f"runs/{name}/malfunction.pt", f"runs/{name}/team.pt")
    return cwd


def test_a_branch_from_a_team_file_starts_with_the_target_as_the_acting_net_an_empty_memory_and_a_new_adam(
    team_file, tmp_path
):

    shutil.copytree(team_file / "runs", tmp_path / "runs")
    argv = options("iqf_mqf_ca.py", total_episodes=5, checkpoint_every=1, keep_checkpoint=None)
    branch = [
        "--branch-from",
        "runs/src-iqf_mqf_ca/team.pt",
        "--at-failure",
        "empty-memory-and-optimizer",
        "--algo",
        "ca-mqf",
    ]
    run_ok("iqf_mqf_ca.py", tmp_path, *argv, *branch, "--run-name", "b")
    ckpt, team = load(tmp_path / "runs" / "b" / "checkpoint.pt"), load(tmp_path / "runs" / "src-iqf_mqf_ca" / "team.pt")
    assert ckpt["loop"]["episode"] == 4 and ckpt["loop"]["n_updates"] == team["loop"]["n_updates"]  # no update yet
    for name in ("qf", "target"):  # no update since the branch: both are still the team file's acting net
        assert all(torch.equal(v, team["nets"]["qf"][k]) for k, v in ckpt["nets"][name].items())
    assert adam_states(ckpt) == [{}] and memory_size(ckpt) == ckpt["loop"]["global_step"] - team["loop"]["global_step"]
    rows = read_rows(tmp_path / "runs" / "b")
    source = read_rows(tmp_path / "runs" / "src-iqf_mqf_ca")[: team["loop"]["eval_lines"]]
    assert rows[: len(source)] == source and rows[-1]["phase"] == "after"  # the source's log up to the branch


@pytest.mark.parametrize(
    "script,what,message",
    [
        ("iqf_mqf_ca.py", "keep", "is a team file (no memory or optimizer): it needs --at-failure"),
        ("iqf_mqf_ca.py", "empty-memory", "is a team file (no memory or optimizer): it needs --at-failure"),
        ("maddpg.py", "empty-memory-and-optimizer", "keeps no critic"),
    ],
)
def test_a_team_file_branch_that_cannot_be_made_is_a_one_line_error_writing_nothing(
    team_file, tmp_path, script, what, message
):

    shutil.copytree(team_file / "runs", tmp_path / "runs")
    argv = ["--branch-from", f"runs/src-{script[:-3]}/team.pt", "--at-failure", what, "--run-name", "b"]
    code, _, err = run_script(script, tmp_path, *argv)
    assert_one_line_error(code, err)
    assert message in err and not (tmp_path / "runs" / "b").exists()


def test_a_branch_from_a_team_file_may_lower_the_learning_rate(team_file, tmp_path):
    shutil.copytree(team_file / "runs", tmp_path / "runs")
    argv = options("iqf_mqf_ca.py", total_episodes=5, checkpoint_every=1, keep_checkpoint=None)
    branch = ["--branch-from", "runs/src-iqf_mqf_ca/team.pt", "--at-failure", "empty-memory-and-optimizer"]
    run_ok("iqf_mqf_ca.py", tmp_path, *argv, *branch, "--learning-rate", "3e-4", "--run-name", "b")
    ckpt = load(tmp_path / "runs" / "b" / "checkpoint.pt")
    assert [g["lr"] for g in ckpt["optimizers"]["qf"]["param_groups"]] == [3e-4]
    assert json.loads((tmp_path / "runs" / "b" / "config.json").read_text())["learning_rate"] == 3e-4


@pytest.mark.parametrize("what", ["keep", "empty-memory-and-optimizer"])
def test_a_branch_from_a_malfunction_checkpoint_keeps_its_learning_rate(team_file, tmp_path, what):
    """Its Adam, restored (and, with a new Adam, its param groups too), carries the source's rate: a changed
    --learning-rate would be silently ignored, so it is a one-line error that writes nothing."""
    shutil.copytree(team_file / "runs", tmp_path / "runs")
    branch = ["--branch-from", "runs/src-iqf_mqf_ca/malfunction.pt", "--at-failure", what, "--learning-rate", "3e-4"]
    code, _, err = run_script("iqf_mqf_ca.py", tmp_path, *branch, "--run-name", "b")
    assert_one_line_error(code, err)
    assert (
        "--learning-rate may change on a branch from a team file only" in err and not (tmp_path / "runs" / "b").exists()
    )
