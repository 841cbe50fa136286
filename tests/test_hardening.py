"""What the scripts load: never code (weights-only checkpoints), only their own script's and format's."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

SCRIPTS = ("idqn.py", "vdn_ca.py", "iqf_mqf_ca.py", "maddpg.py")


class Exploit:
    """Unpickling this would create a file: what a tampered checkpoint could do with pickle."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_checkpoint_that_would_run_code_is_refused(run_main, tmp_path, script):
    run_dir = tmp_path / "runs" / "x"
    run_dir.mkdir(parents=True)
    pwned = tmp_path / "pwned"
    torch.save({"args": {}, "payload": Exploit(pwned)}, run_dir / "checkpoint.pt")
    code, err = run_main(script, tmp_path, "--resume", "--run-name", "x")
    last = err.strip().splitlines()[-1]
    assert code == 2 and last.startswith("error: ") and "checkpoint" in last and "Traceback" not in err
    assert not pwned.exists()


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("written_by,fmt", [("other.py", 2), (None, 1), ("self", 1)])
def test_a_checkpoint_of_another_script_or_format_is_refused(run_main, tmp_path, script, written_by, fmt):
    run_dir = tmp_path / "runs" / "x"
    run_dir.mkdir(parents=True)
    ckpt = {"args": {}, "format": fmt} | (
        {} if written_by is None else {"script": script if written_by == "self" else written_by}
    )
    torch.save(ckpt, run_dir / "checkpoint.pt")
    before = (run_dir / "checkpoint.pt").read_bytes()
    code, err = run_main(script, tmp_path, "--resume", "--run-name", "x")
    last = err.strip().splitlines()[-1]
    assert code == 2 and last.startswith("error: ") and "Traceback" not in err
    assert (written_by or "unknown") in last if written_by != "self" else "format 1" in last
    assert (run_dir / "checkpoint.pt").read_bytes() == before and sorted(os.listdir(run_dir)) == ["checkpoint.pt"]


# --- one writer per run folder ----------------------------------------------------------------------------
GRID_TINY = [
    "--total-episodes",
    "60",
    "--malfunction-episode",
    "30",
    "--eval-every",
    "10",
    "--log-every",
    "20",
]
GRID_TINY += ["--checkpoint-every", "20", "--batch-size", "16", "--buffer-size", "500"]


def test_a_run_folder_in_use_is_refused_and_a_dead_holders_lock_taken_over(run_main, tmp_path):
    run_dir = tmp_path / "runs" / "x"
    run_dir.mkdir(parents=True)
    hold = "import fcntl, os, sys, time; f = open(sys.argv[1], 'a+'); fcntl.lockf(f, fcntl.LOCK_EX); "
    hold += "f.write(str(os.getpid())); f.flush(); print('held', flush=True); time.sleep(60)"
    holder = subprocess.Popen([sys.executable, "-c", hold, str(run_dir / "lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        code, err = run_main("vdn_ca.py", tmp_path, "--run-name", "x", *GRID_TINY)
        assert code == 2 and f"in use by process {holder.pid}" in err.strip().splitlines()[-1]
        assert sorted(os.listdir(run_dir)) == ["lock"]
    finally:
        holder.kill()
        holder.wait()
    # the holder is gone (killed, its lock file left behind): the OS freed its lock, so the run goes ahead
    cmd = [sys.executable, str(ROOT / "vdn_ca.py"), "--run-name", "x", *GRID_TINY]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (run_dir / "summary.json").exists()


# --- SIGTERM (a preempted job) and Ctrl-C write a checkpoint before exiting -----------------------------------
def terminate_after(cmd, cwd, marker: str, sig=signal.SIGTERM):
    """Start cmd, send sig once its output shows marker, return (exit code, output)."""
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if marker in line:
            proc.send_signal(sig)
            break
    lines += proc.stdout.readlines()
    return proc.wait(timeout=300), "".join(lines)


@pytest.mark.parametrize(
    "script,options,marker",
    [
        ("vdn_ca.py", [*GRID_TINY, "--total-episodes", "200", "--checkpoint-every", "100"], "episode 20/"),
        (
            "iqf_mqf_ca.py",
            "--total-episodes 14 --malfunction-episode 5 --eval-every 2 --eval-episodes 1 --test-episodes 1 "
            "--max-episode-steps 20 --learning-starts 30 --batch-size 16 --buffer-size 500 --n-action-samples 32 "
            "--checkpoint-every 0 --log-every 3".split(),
            "episode 3/",
        ),
    ],
)
def test_sigterm_checkpoints_and_the_resumed_run_equals_an_uninterrupted_one(tmp_path, script, options, marker):
    cmd = [sys.executable, str(ROOT / script), *options]
    full = subprocess.run([*cmd, "--run-name", "full"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert full.returncode == 0, full.stderr[-2000:]
    code, out = terminate_after([*cmd, "--run-name", "cut"], tmp_path, marker)
    assert code == 130 and "checkpoint written" in out, out[-2000:]
    cut = tmp_path / "runs" / "cut"
    assert (cut / "checkpoint.pt").exists() and not (cut / "summary.json").exists() and not (cut / "lock").exists()
    resumed = subprocess.run(
        [*cmd, "--run-name", "cut", "--resume"], cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert (cut / "eval.jsonl").read_text() == (tmp_path / "runs" / "full" / "eval.jsonl").read_text()


def test_a_finished_run_names_its_folder_records_provenance_and_drops_its_checkpoint(tmp_path):
    import json

    cmd = [sys.executable, str(ROOT / "vdn_ca.py"), "--run-name", "done", *GRID_TINY]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.splitlines()[0] == "run folder: runs/done"
    run_dir = tmp_path / "runs" / "done"
    assert (run_dir / "summary.json").exists() and not (run_dir / "checkpoint.pt").exists()
    prov = json.loads((run_dir / "config.json").read_text())["provenance"]
    assert prov["python"] == ".".join(map(str, sys.version_info[:3])) and prov["packages"]["torch"] == torch.__version__
    assert prov["git_commit"] is None or (len(prov["git_commit"]) == 40 and isinstance(prov["git_dirty"], bool))
    assert isinstance(prov["cpu"], str)  # the CPU model: another CPU rounds differently (docs/results.md)
    assert prov["cpu_id"] is None or prov["cpu_id"].startswith("cpu family ")  # e.g. "cpu family 25 model 1 ..."
    assert prov["numerics"] == {"MKL_CBWR": None, "ATEN_CPU_CAPABILITY": None} | {
        "cpu_capability": torch.backends.cpu.get_cpu_capability()
    }


def test_the_cpu_independent_numerics_mode_is_taken_and_recorded(tmp_path):
    """MKL_CBWR=COMPATIBLE ATEN_CPU_CAPABILITY=default (docs/run-folder.md): torch runs its DEFAULT kernels and
    config.json says so."""
    import json

    env = {k: v for k, v in os.environ.items() if k not in ("MKL_CBWR", "ATEN_CPU_CAPABILITY")}
    env |= {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default"}
    command = [sys.executable, str(ROOT / "vdn_ca.py"), "--run-name", "same", *GRID_TINY]
    proc = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    prov = json.loads((tmp_path / "runs" / "same" / "config.json").read_text())["provenance"]
    assert prov["numerics"] == {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default", "cpu_capability": "DEFAULT"}


@pytest.mark.parametrize("script", SCRIPTS)
def test_track_without_wandb_is_a_one_line_error_before_anything_is_written(run_main, tmp_path, script):
    import importlib.util

    if importlib.util.find_spec("wandb") is not None:
        pytest.skip("wandb is installed here")
    code, err = run_main(script, tmp_path, "--track", "--run-name", "t")
    assert code == 2 and err.strip().splitlines()[-1] == "error: --track needs wandb (pip install wandb)"
    assert not (tmp_path / "runs").exists()


# --- one resume rule: a bare --resume --run-name X continues with the saved options ------------------------
ANT_TINY = ["--total-episodes", "6", "--malfunction-episode", "3", "--eval-every", "2", "--eval-episodes", "1"]
ANT_TINY += ["--test-episodes", "1", "--max-episode-steps", "20", "--learning-starts", "30", "--batch-size", "16"]
ANT_TINY += ["--buffer-size", "500", "--hidden-size", "32", "--checkpoint-every", "2"]
RESUME_TINY = {"idqn.py": GRID_TINY, "vdn_ca.py": GRID_TINY, "iqf_mqf_ca.py": [*ANT_TINY, "--n-action-samples", "32"]}
RESUME_TINY["maddpg.py"] = ANT_TINY


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_bare_resume_continues_with_the_saved_options_and_refuses_other_ones(tmp_path, script):
    def run(*argv):
        return subprocess.run(
            [sys.executable, str(ROOT / script), *argv], cwd=tmp_path, capture_output=True, text=True, timeout=600
        )

    first = run("--run-name", "x", "--seed", "3", "--keep-checkpoint", *RESUME_TINY[script])
    assert first.returncode == 0, first.stderr[-2000:]
    run_dir = tmp_path / "runs" / "x"
    whole = (run_dir / "eval.jsonl").read_text()
    (run_dir / "summary.json").unlink()  # back to the last checkpoint, with the rows after it still in the log
    bare = run("--resume", "--run-name", "x")
    assert bare.returncode == 0, bare.stderr[-2000:]
    assert (run_dir / "eval.jsonl").read_text() == whole and (run_dir / "summary.json").exists()
    other = run("--resume", "--run-name", "x", "--seed", "4", "--gamma", "0.5", "--log-every", "7")
    last = other.stderr.strip().splitlines()[-1]
    assert other.returncode == 2 and "other options: --gamma 0.5 (saved: 0.99), --seed 4 (saved: 3)" in last


@pytest.mark.parametrize("content,message", [(b"garbage", "cannot read"), (None, "was not written by one of")])
def test_replay_refuses_what_is_not_a_model_of_the_four_scripts(tmp_path, content, message):
    path = tmp_path / "model.pt"
    if content is None:
        torch.save({"script": "other.py", "format": 3}, path)
    else:
        path.write_bytes(content)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "replay.py"), str(path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and message in proc.stderr
    assert proc.stderr.count("\n") == 1


NETS = {"idqn.py": "q_network", "vdn_ca.py": "q_network", "iqf_mqf_ca.py": "qf", "maddpg.py": "actor"}


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize(
    "content,message",
    [
        ({}, "args"),  # a weights-only file of the right script and format, but no options
        ({"args": [1, 2]}, "args"),
        ({"args": {}}, "nets"),
        ({"args": {}, "nets": {}}, "NET"),  # no network to play
        ({"args": {}, "nets": "weights"}, "nets"),
        ({"args": {"no_such_option": 1}, "nets": {"NET": {}}}, "no_such_option"),
        ({"args": {}, "nets": {"NET": {"weight": torch.zeros(1)}}}, "does not fit"),  # other tensors
    ],
)
def test_replay_of_a_file_that_lacks_what_it_reads_is_a_one_line_error(run_main, tmp_path, script, content, message):
    """A model.pt / checkpoint.pt of the right script and format, with a key replay.py reads missing or wrong."""
    module = __import__(script[: -len(".py")])
    net = NETS[script]
    if "nets" in content and isinstance(content["nets"], dict):
        content = content | {"nets": {net if k == "NET" else k: v for k, v in content["nets"].items()}}
    torch.save({"script": script, "format": module.CHECKPOINT_FORMAT} | content, tmp_path / "model.pt")
    code, err = run_main("tools/replay.py", tmp_path, str(tmp_path / "model.pt"))
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert message.replace("NET", net) in err and "model.pt" in err
    assert sorted(os.listdir(tmp_path)) == ["model.pt"]
