"""gridworld_seeds.py: every seed of a grid-world method in one process writes, seed by seed, the eval.jsonl the
one-seed script writes with that seed (byte for byte), resumes after SIGTERM to the same logs, and refuses bad
input in one line. Budgets are tests/test_shell.py's tiny ones (seconds per run)."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from test_shell import GRID_TINY, ROOT, assert_one_line_error, run_script

TINY = [part for k, v in GRID_TINY.items() for part in (k, v)]


def eval_bytes(folder) -> bytes:
    return (folder / "eval.jsonl").read_bytes()


def config_without_provenance(folder) -> dict:
    config = json.loads((folder / "config.json").read_text())
    return {k: v for k, v in config.items() if k not in ("provenance", "seeds_in_process")}


@pytest.mark.parametrize(
    "method,options",
    [
        ("idqn", []),
        ("idqn", ["--td-loss", "huber", "--batch-size", "24"]),
        ("vdn_ca", []),  # CA-VDN, the paper's graph
        ("vdn_ca", ["--relational-graph", "vdn"]),
        # a detector names the failed agent seed by seed, so the seeds' graphs (here weighting Q_tot) part ways
        ("vdn_ca", ["--detection", "behaviour", "--weight-q-values", "--malfunction-mode", "random"]),
    ],
)
def test_each_seed_writes_the_one_seed_scripts_log(tmp_path, method, options):
    code, _, err = run_script(
        "gridworld_seeds.py", tmp_path, method, "--seeds", 1, 2, 3, *TINY, *options, "--run-name", "b"
    )
    assert code == 0, err[-3000:]
    for seed in (1, 2, 3):
        code, _, err = run_script(f"{method}.py", tmp_path, *TINY, *options, "--seed", seed, "--run-name", f"s__{seed}")
        assert code == 0, err[-3000:]
        batched, single = tmp_path / "runs" / f"b__{seed}", tmp_path / "runs" / f"s__{seed}"
        assert eval_bytes(batched) == eval_bytes(single), f"seed {seed}"
        assert len(eval_bytes(batched).splitlines()) >= 8  # evals, tests at the malfunction and at the end
        assert config_without_provenance(batched) == config_without_provenance(single) | {"run_name": f"b__{seed}"}
        summary = json.loads((batched / "summary.json").read_text())
        assert summary["seed"] == seed and not (batched / "checkpoint.pt").exists()
    # the seeds differ (their own random streams), so equality above is not one log three times
    assert len({eval_bytes(tmp_path / "runs" / f"b__{seed}") for seed in (1, 2, 3)}) == 3


def test_sigterm_checkpoints_every_seed_and_resume_finishes_the_same_logs(tmp_path):
    """SIGTERM: every seed writes its checkpoint, the process exits with 130; --resume continues each seed to the
    log an uninterrupted one-seed run writes. A seed already complete is left as it is."""
    budget = [*TINY, "--total-episodes", "300", "--malfunction-episode", "150", "--checkpoint-every", "1000"]
    command = [sys.executable, os.path.join(ROOT, "gridworld_seeds.py"), "vdn_ca", "--seeds", "1", "2", *budget]
    proc = subprocess.Popen([*command, "--run-name", "b"], cwd=tmp_path, stdout=subprocess.PIPE, text=True)
    log, deadline = tmp_path / "runs" / "b__2" / "eval.jsonl", time.time() + 300
    while not (log.exists() and log.read_text()) and time.time() < deadline:  # the loop runs: a row is written
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)  # a few episodes in, long before the 300th
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 130, out[-2000:]
    for seed in (1, 2):
        assert (tmp_path / "runs" / f"b__{seed}" / "checkpoint.pt").exists()
        assert not (tmp_path / "runs" / f"b__{seed}" / "summary.json").exists()
    code, _, err = run_script("gridworld_seeds.py", tmp_path, "vdn_ca", "--seeds", 1, 2, "--resume", "--run-name", "b")
    assert code == 0, err[-3000:]
    complete = (tmp_path / "runs" / "b__1" / "summary.json").read_bytes()
    code, out, err = run_script(
        "gridworld_seeds.py", tmp_path, "vdn_ca", "--seeds", 1, 2, 3, *budget, "--resume", "--run-name", "b"
    )
    assert code == 0 and "runs/b__1 is complete" in out, err[-3000:]
    assert (tmp_path / "runs" / "b__1" / "summary.json").read_bytes() == complete
    for seed in (1, 2, 3):
        code, _, err = run_script("vdn_ca.py", tmp_path, *budget, "--seed", seed, "--run-name", f"s__{seed}")
        assert code == 0, err[-3000:]
        assert eval_bytes(tmp_path / "runs" / f"b__{seed}") == eval_bytes(tmp_path / "runs" / f"s__{seed}")


def test_a_stop_that_comes_between_two_seeds_checkpoints_still_saves_every_seed(tmp_path, monkeypatch):
    """SIGTERM read seed by seed let a signal that came after seed 1 had passed its checkpoint save only seed 2,
    then exit: seed 1 lost its episodes. The stop is read once a round, so both save at the same episode."""
    import torch

    import experiment

    monkeypatch.setattr(experiment, "STOP", [])
    progress = experiment.Run.progress

    def signal_during_seed_2(self, loop, text):  # SIGTERM arrives after seed 1's checkpoint call
        progress(self, loop, text)
        if self.name == "b__2" and loop.episode == 7:
            experiment.STOP.append(15)

    monkeypatch.setattr(experiment.Run, "progress", signal_during_seed_2)
    code, _, err = run_script("gridworld_seeds.py", tmp_path, "vdn_ca", "--seeds", 1, 2, *TINY, "--run-name", "b")
    assert code == 130, err[-3000:]
    episodes = [
        torch.load(tmp_path / "runs" / f"b__{k}" / "checkpoint.pt", weights_only=True)["loop"]["episode"]
        for k in (1, 2)
    ]
    assert episodes == [8, 8]


@pytest.mark.parametrize(
    "argv,message",
    [
        (["vdn_ca", "--seeds", "1", "1"], "--seeds must name distinct seeds"),
        (["vdn_ca", "--seed", "3"], "--seed"),
        (["vdn_ca", "--seeds", "1", "--relational-graph", "blue_priority"], "unknown relational graph"),
        (["idqn", "--seeds", "1", "--learning-rate", "nan"], "--learning-rate"),
        (["sarsa", "--seeds", "1"], "sarsa"),
        (["idqn", "--seeds", "1", "2", "--track"], "--track"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, argv, message):
    code, _, err = run_script("gridworld_seeds.py", tmp_path, *argv)
    assert_one_line_error(code, err)
    assert message in err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_a_seed_already_run_is_refused_before_any_seed_starts(tmp_path):
    code, _, err = run_script("vdn_ca.py", tmp_path, *TINY, "--seed", 2, "--run-name", "b__2")
    assert code == 0, err[-3000:]
    code, _, err = run_script("gridworld_seeds.py", tmp_path, "vdn_ca", "--seeds", 1, 2, *TINY, "--run-name", "b")
    assert_one_line_error(code, err)
    assert "runs/b__2 already holds a run" in err
    assert not (tmp_path / "runs" / "b__1").exists()
