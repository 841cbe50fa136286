"""Issue 50's ten bad inputs, tried as a new user would: each is one `error: ...` line on stderr and exit status 2,
with nothing half-written (no run folder, no config.json, no table). The runs are tests/test_shell.py's tiny ones;
the tools run as a user runs them, in a fresh interpreter."""

import shutil
import subprocess
import sys

import pytest
from test_shell import ROOT, assert_one_line_error, folder_bytes, options, run_script


def run_tool(path: str, cwd, *argv) -> tuple[int, str]:
    """(exit status, stderr) of `python <path> *argv` in cwd (path relative to the checkout)."""
    proc = subprocess.run([sys.executable, f"{ROOT}/{path}", *map(str, argv)], cwd=cwd, capture_output=True, text=True)
    return proc.returncode, proc.stderr


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A folder holding runs/done/: a finished tiny vdn_ca.py run of 40 episodes, with its model.pt and its last
    checkpoint (episode 30, --keep-checkpoint)."""
    cwd = tmp_path_factory.mktemp("finished")
    argv = options("vdn_ca.py", save_model=None, keep_checkpoint=None, run_name="done")
    code, _, err = run_script("vdn_ca.py", cwd, *argv)
    assert code == 0, err[-3000:]
    return cwd


# 1, 2: a negative seed ended in numpy's traceback, config.json, eval.jsonl and the events left behind
def test_a_negative_seed_is_refused_before_anything_is_written(tmp_path):
    code, _, err = run_script("vdn_ca.py", tmp_path, *options("vdn_ca.py", seed="-1", run_name="s"))
    assert_one_line_error(code, err)
    assert "--seed" in err and not list(tmp_path.iterdir())


@pytest.mark.parametrize("seeds", [["-1"], ["1", "-1"]])
def test_a_negative_seed_among_the_seeds_is_refused_and_no_seed_starts(tmp_path, seeds):
    argv = ["vdn_ca", "--seeds", *seeds, *options("vdn_ca.py", run_name="s")]
    code, _, err = run_script("gridworld_seeds.py", tmp_path, *argv)
    assert_one_line_error(code, err)
    assert "--seeds" in err and not list(tmp_path.iterdir())


# 3: a resume shortened a finished run (its eval.jsonl cut back, its summary rewritten)
def assert_resume_to_35_refused(cwd, run_dir) -> None:
    """`--resume --total-episodes 35` of the 40-episode run in run_dir: one error line naming both, nothing touched."""
    before = folder_bytes(run_dir)
    argv = ["--resume", "--run-name", run_dir.name, "--total-episodes", "35"]
    code, _, err = run_script("vdn_ca.py", cwd, *argv)
    assert_one_line_error(code, err)
    assert "--total-episodes 35" in err and "40" in err
    assert folder_bytes(run_dir) == before


def test_a_resume_that_would_shorten_a_finished_run_is_refused(finished, tmp_path):
    """The run's 40 episodes, its kept checkpoint at 30: --total-episodes 35 is above the checkpoint yet below
    the run; refused, the folder byte for byte as it was. 40 (as long) and 45 (longer) are resumes."""
    shutil.copytree(finished / "runs", tmp_path / "runs")
    run_dir = tmp_path / "runs" / "done"
    assert_resume_to_35_refused(tmp_path, run_dir)
    code, _, err = run_script("vdn_ca.py", tmp_path, "--resume", "--run-name", "done", "--total-episodes", "45")
    assert code == 0, err[-3000:]


def test_a_resume_is_refused_to_shorten_a_run_extended_past_its_kept_checkpoint(tmp_path):
    """A run of 30 episodes keeps its checkpoint at 20; extended to 40 with no checkpoint on the way (every 100
    episodes), it keeps that old checkpoint, whose options say 30: the run's own 40 (summary.json) still bounds
    a resume, whichever checkpoint is kept."""
    argv = options("vdn_ca.py", total_episodes="30", keep_checkpoint=None, run_name="x")
    assert run_script("vdn_ca.py", tmp_path, *argv)[0] == 0
    more = ["--resume", "--run-name", "x", "--total-episodes", "40", "--checkpoint-every", "100"]
    assert run_script("vdn_ca.py", tmp_path, *more)[0] == 0
    run_dir = tmp_path / "runs" / "x"
    assert_resume_to_35_refused(tmp_path, run_dir)


# 4: a run name with a newline made a folder whose name broke the progress lines in two
@pytest.mark.parametrize("name", ["a\nb", "tab\there", "esc\x1b[31m"])
def test_a_run_name_with_a_control_character_is_refused(tmp_path, name):
    code, _, err = run_script("vdn_ca.py", tmp_path, *options("vdn_ca.py", run_name=name))
    assert_one_line_error(code, err)
    assert "--run-name" in err and not list(tmp_path.iterdir())


# 5: tools/report.py --out-dir <a file> ended in FileExistsError's traceback
def test_the_report_refuses_an_out_dir_that_is_a_file(finished, tmp_path):
    (tmp_path / "tables").write_text("mine")
    code, err = run_tool("tools/report.py", tmp_path, "--runs-dir", finished / "runs", "--out-dir", "tables")
    assert_one_line_error(code, err)
    assert "--out-dir" in err and (tmp_path / "tables").read_text() == "mine" and len(list(tmp_path.iterdir())) == 1


# 6: tools/replay.py --out <a folder named x.gif> ended in IsADirectoryError's traceback
def test_replay_refuses_an_out_that_is_a_folder(finished, tmp_path):
    (tmp_path / "x.gif").mkdir()
    code, err = run_tool("tools/replay.py", tmp_path, finished / "runs" / "done" / "model.pt", "--out", "x.gif")
    assert_one_line_error(code, err)
    assert "--out" in err and not list((tmp_path / "x.gif").iterdir())


# 7: studies/severity.py with no team files ended in an IndexError
def test_severity_without_a_team_is_refused(tmp_path):
    code, err = run_tool("studies/severity.py", tmp_path, "--out-dir", "X")
    assert_one_line_error(code, err)
    assert not list(tmp_path.iterdir())


# 8: tools/runner.py --scripts-dir /nonexistent was silently ignored: it ran the script of the folder it ran in
@pytest.mark.parametrize("plan", [["--script", "vdn_ca.py"], ["--protocol", "gridworld"]])
def test_the_runner_refuses_a_scripts_dir_that_does_not_exist(tmp_path, plan):
    (tmp_path / "vdn_ca.py").write_text("raise SystemExit('ran the wrong script')\n")  # a script of that name here
    argv = [*plan, "--dry-run", "--workdir", tmp_path / "work", "--scripts-dir", tmp_path / "nonexistent"]
    code, err = run_tool("tools/runner.py", tmp_path, *argv)
    assert_one_line_error(code, err)
    assert "--scripts-dir" in err and sorted(p.name for p in tmp_path.iterdir()) == ["vdn_ca.py"]


# 9, 10: studies/study.py took --collapse-return nan (0 collapses everywhere) and ignored --graph-name noequals
@pytest.mark.parametrize("argv", [["--collapse-return", "nan"], ["--graph-name", "noequals"]])
def test_the_study_refuses_a_nan_threshold_and_a_graph_name_without_a_label(finished, tmp_path, argv):
    code, err = run_tool("studies/study.py", tmp_path, "--runs-dir", finished / "runs", "--out-dir", "out", *argv)
    assert_one_line_error(code, err)
    assert argv[0] in err and not list(tmp_path.iterdir())
