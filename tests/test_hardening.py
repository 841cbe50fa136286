"""What the scripts load: never code (weights-only checkpoints), only their own script's and format's."""

import os

import pytest
import torch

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
    assert (run_dir / "checkpoint.pt").read_bytes() == before and sorted(os.listdir(run_dir)) == [
        "checkpoint.pt"
    ]
