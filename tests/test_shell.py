"""The experiment shell of the four training scripts (experiment.py): one test per fault of issue 35.

Each test names the fault it guards. The runs are tiny (seconds) and, but for the provenance test, run in this
interpreter (a fresh one costs seconds of imports on a busy machine): run_script gives what a user would see,
the exit status and stderr, an uncaught exception as exit 1 with its Traceback.
"""

import ast
import contextlib
import gc
import io
import json
import os
import re
import runpy
import shutil
import signal
import subprocess
import sys
import traceback

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ("idqn.py", "vdn_ca.py", "iqf_mqf_ca.py", "maddpg.py")
GRID, ANT = SCRIPTS[:2], SCRIPTS[2:]

# Tiny budgets (see tests/test_discrete.py, test_qfunctionals.py, test_maddpg.py): a grid run of 40 episodes,
# checkpoints every 10 (the last at 30, an eval episode); an Ant run of 6 short episodes, checkpoints every 2 (the
# last at 4, an eval episode). None marks a flag.
GRID_TINY = {"--total-episodes": "40", "--malfunction-episode": "20", "--eval-every": "5"}
GRID_TINY |= {"--exploration-episodes": "10", "--checkpoint-every": "10", "--buffer-size": "2000"}
GRID_TINY |= {"--hidden-size": "32", "--train-iterations": "2", "--log-every": "20"}
ANT_TINY = {"--total-episodes": "6", "--malfunction-episode": "3", "--eval-every": "2", "--eval-episodes": "1"}
ANT_TINY |= {"--test-episodes": "2", "--max-episode-steps": "20", "--learning-starts": "40", "--buffer-size": "1000"}
ANT_TINY |= {"--batch-size": "16", "--hidden-size": "32", "--checkpoint-every": "2", "--log-every": "3"}
TINY = {"idqn.py": GRID_TINY, "vdn_ca.py": GRID_TINY, "maddpg.py": ANT_TINY}
TINY["iqf_mqf_ca.py"] = ANT_TINY | {"--algo": "mqf", "--n-action-samples": "64"}
LAST_CHECKPOINT = {"idqn.py": 30, "vdn_ca.py": 30, "iqf_mqf_ca.py": 4, "maddpg.py": 4}


def options(script: str, **changes) -> list[str]:
    """The script's tiny command line with changes (keyword keep_checkpoint=None adds --keep-checkpoint)."""
    merged = TINY[script] | {"--" + k.replace("_", "-"): v for k, v in changes.items()}
    return [part for k, v in merged.items() for part in ([k] if v is None else [k, v])]


@pytest.fixture(autouse=True, scope="module")
def headless_mujoco():
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MUJOCO_GL", "egl")
        yield


def run_script(script: str, cwd, *argv) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of `python script *argv` in cwd, run in this interpreter."""
    path, old_cwd, old_argv = os.path.join(ROOT, script), os.getcwd(), sys.argv
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    out, err, code = io.StringIO(), io.StringIO(), 0
    os.chdir(cwd)
    sys.argv = [path, *map(str, argv)]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_path(path, run_name="__main__")
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else int(e.code is not None)
            except Exception:
                traceback.print_exc()
                code = 1
    finally:
        os.chdir(old_cwd)
        sys.argv = old_argv
        for s, handler in handlers.items():
            signal.signal(s, handler)
        gc.collect()  # the run's namespace goes now, with its lock on the run folder
    return code, out.getvalue(), err.getvalue()


def assert_one_line_error(code: int, err: str) -> None:
    assert code == 2, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    assert len(err.strip().splitlines()) == 1 and err.startswith("error:"), err[-3000:]


def read_rows(run_dir) -> list[dict]:
    with open(os.path.join(run_dir, "eval.jsonl")) as f:
        return [json.loads(line) for line in f]


def folder_bytes(folder) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file() and p.name != "lock"}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """finished(script) -> a folder holding runs/src/: a complete tiny run of that script with its model.pt
    (--save-model), its last checkpoint.pt (--keep-checkpoint) and, for iqf_mqf_ca.py (MQF), its malfunction.pt;
    made once per script. Tests copy it."""
    made = {}

    def get(script: str):
        if script not in made:
            cwd = tmp_path_factory.mktemp(script[:-3])
            extra = {"malfunction_checkpoint": None} if script == "iqf_mqf_ca.py" else {}
            argv = options(script, save_model=None, keep_checkpoint=None, run_name="src", **extra)
            code, _, err = run_script(script, cwd, *argv)
            assert code == 0, err[-3000:]
            made[script] = cwd
        return made[script]

    return get


def copy_runs(finished, script: str, tmp_path):
    shutil.copytree(finished(script) / "runs", tmp_path / "runs")
    return tmp_path / "runs" / "src"


# --- 1. a crashed run restarts on top of its stale log -----------------------------------------------------
@pytest.mark.parametrize("script", SCRIPTS)
def test_a_rerun_after_a_crash_before_the_first_checkpoint_starts_its_log_afresh(tmp_path, script):
    """Fault 1: a run folder with config.json and a stale eval.jsonl but no checkpoint.pt nor summary.json (a crash
    before the first checkpoint); the same command again must start eval.jsonl afresh. HEAD's Ant scripts appended
    to the stale rows (the grid scripts truncated: a regression check)."""
    run_dir = tmp_path / "runs" / "x"
    run_dir.mkdir(parents=True)
    stale = [{"kind": "eval", "episode": e, "global_step": 1, "phase": "before", "stale": True} for e in (5, 10, 15)]
    (run_dir / "eval.jsonl").write_text("".join(json.dumps(row) + "\n" for row in stale))
    (run_dir / "config.json").write_text(json.dumps({"stale": True}))
    code, _, err = run_script(script, tmp_path, *options(script, run_name="x"))
    assert code == 0, err[-3000:]
    rows = read_rows(run_dir)
    assert not [row for row in rows if "stale" in row], "the stale rows were kept"
    evals = [row["episode"] for row in rows if row["kind"] == "eval"]
    every, total = int(TINY[script]["--eval-every"]), int(TINY[script]["--total-episodes"])
    assert evals == list(range(every, total + 1, every))  # only the new rows, episodes strictly increasing
    assert "stale" not in json.loads((run_dir / "config.json").read_text())


# --- 2. provenance() built a shell string from the checkout's path -----------------------------------------
@pytest.mark.parametrize("where", ["checkout", "elsewhere"])
def test_provenance_records_the_commit_of_a_checkout_whose_path_holds_shell_characters(tmp_path, where):
    """Fault 2: provenance() ran `git -C '<checkout>' ...` through a shell, so a path with a quote broke out of it
    (here: ran `touch PWNED`) and git_commit was an error text. A copy of the code in such a folder, committed,
    runs a tiny grid run, from the checkout and from another folder (as tools/runner.py runs them): config.json
    must hold that checkout's 40-hex commit, and no PWNED file may appear."""
    checkout = tmp_path / "o'brien; touch PWNED #"
    checkout.mkdir()
    for name in os.listdir(ROOT):
        if name.endswith(".py"):  # the four scripts and the modules they import
            shutil.copy(os.path.join(ROOT, name), checkout)
    git = ["git", "-c", "user.name=test", "-c", "user.email=test@example.com", "-C", str(checkout)]
    for command in (["init", "-q"], ["add", "."], ["commit", "-q", "-m", "code"]):
        subprocess.run([*git, *command], check=True, capture_output=True)
    commit = subprocess.run([*git, "rev-parse", "HEAD"], check=True, capture_output=True, text=True).stdout.strip()
    cwd = checkout if where == "checkout" else tmp_path / "work"
    cwd.mkdir(exist_ok=True)
    argv = [sys.executable, str(checkout / "idqn.py"), *options("idqn.py", run_name="p")]
    proc = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    provenance = json.loads((cwd / "runs" / "p" / "config.json").read_text())["provenance"]
    assert not list(tmp_path.rglob("PWNED")), "the checkout's path ran as a shell command"
    assert re.fullmatch("[0-9a-f]{40}", str(provenance["git_commit"])), provenance
    assert provenance["git_commit"] == commit


# --- 3. --run-name could leave runs/ ------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["../outside", "ABSOLUTE", "a/b"])
@pytest.mark.parametrize("script", SCRIPTS)
def test_a_run_name_that_is_not_a_plain_folder_name_is_refused_and_writes_nothing(tmp_path, script, name):
    """Fault 3: --run-name ../outside, an absolute path or a/b put the run folder outside runs/ (or nested in it);
    each must be one `error:` line, exit 2, with nothing written (not even runs/)."""
    work = tmp_path / "work"
    work.mkdir()
    name = str(tmp_path / "abs" / "run") if name == "ABSOLUTE" else name
    code, _, err = run_script(script, work, *options(script, run_name=name))
    assert_one_line_error(code, err)
    assert "--run-name" in err
    assert list(tmp_path.iterdir()) == [work] and not list(work.iterdir())


# --- 4. --branch-from a model.pt ----------------------------------------------------------------------------
def test_a_branch_of_a_source_resumed_before_its_malfunction_writes_its_config(finished, tmp_path):
    """A source run resumed before its malfunction saved resume=True in its malfunction.pt; the branch is a fresh
    run all the same: it writes config.json with its provenance, under its own name, and its log is unchanged."""
    source = copy_runs(finished, "iqf_mqf_ca.py", tmp_path)
    code, _, err = run_script(
        "iqf_mqf_ca.py", tmp_path, "--algo", "ca-mqf", "--run-name", "b1", "--branch-from", "runs/src/malfunction.pt"
    )
    assert code == 0, err[-3000:]
    ckpt = torch.load(source / "malfunction.pt", weights_only=True)
    ckpt["args"] = ckpt["args"] | {"resume": True, "run_name": "src"}  # as a resumed source's process saves them
    torch.save(ckpt, source / "malfunction.pt")
    code, _, err = run_script(
        "iqf_mqf_ca.py", tmp_path, "--algo", "ca-mqf", "--run-name", "b2", "--branch-from", "runs/src/malfunction.pt"
    )
    assert code == 0, err[-3000:]
    config = json.loads((tmp_path / "runs" / "b2" / "config.json").read_text())
    assert config["run_name"] == "b2" and config["resume"] is False and "git_commit" in config["provenance"]
    assert (tmp_path / "runs" / "b2" / "eval.jsonl").read_bytes() == (
        tmp_path / "runs" / "b1" / "eval.jsonl"
    ).read_bytes()


@pytest.mark.parametrize("script", ANT)
def test_a_branch_from_a_model_pt_is_a_one_line_error(finished, tmp_path, script):
    """Fault 4: `--branch-from runs/X/model.pt` (a greedy policy written by --save-model, not a malfunction.pt)
    was a KeyError 'loop' in iqf_mqf_ca.py; maddpg.py has --branch-from now too (HEAD: no such option). It must
    be one `error:` line naming the file, exit 2, nothing written."""
    copy_runs(finished, script, tmp_path)
    code, _, err = run_script(script, tmp_path, "--run-name", "b", "--branch-from", "runs/src/model.pt")
    assert_one_line_error(code, err)
    assert "runs/src/model.pt" in err and "unrecognized" not in err.lower()
    assert not (tmp_path / "runs" / "b").exists()


# --- 5. --resume from a model.pt in place of checkpoint.pt --------------------------------------------------
@pytest.mark.parametrize("script", SCRIPTS)
def test_a_resume_from_a_model_pt_in_place_of_the_checkpoint_is_a_one_line_error(finished, tmp_path, script):
    """Fault 5: `--resume` with a model.pt copied over checkpoint.pt (vdn_ca.py, and the other scripts) was a
    KeyError; it must be one `error:` line naming checkpoint.pt, exit 2, the run folder left as it was."""
    run_dir = copy_runs(finished, script, tmp_path)
    shutil.copy(run_dir / "model.pt", run_dir / "checkpoint.pt")
    before = folder_bytes(run_dir)
    code, _, err = run_script(script, tmp_path, "--resume", "--run-name", "src")
    assert_one_line_error(code, err)
    assert "checkpoint.pt" in err
    assert folder_bytes(run_dir) == before


# --- 6. bad options accepted silently -----------------------------------------------------------------------
BAD_OPTIONS = [(s, "--buffer-size", {"buffer_size": "8", "batch_size": "32"}) for s in GRID]
BAD_OPTIONS += [(s, "--learning-rate", {"learning_rate": "inf"}) for s in SCRIPTS]
BAD_OPTIONS += [(s, "--return-threshold", {"return_threshold": "inf"}) for s in SCRIPTS]


@pytest.mark.parametrize("script,option,changes", BAD_OPTIONS)
def test_a_bad_option_is_a_one_line_error_before_anything_is_written(tmp_path, script, option, changes):
    """Fault 6: the grid scripts' --buffer-size below --batch-size (exit 0 after 0 updates), --learning-rate inf
    and --return-threshold inf (all four scripts) were accepted; each must be one `error:` line naming the option,
    exit 2, before anything is written."""
    code, _, err = run_script(script, tmp_path, *options(script, run_name="r", **changes))
    assert_one_line_error(code, err)
    assert option in err
    assert not list(tmp_path.iterdir())


# --- 7. a resume lost the TensorBoard scalars at the checkpoint's step -------------------------------------
@pytest.mark.parametrize("script", SCRIPTS)
def test_a_resume_keeps_the_scalars_logged_at_the_checkpoints_step(finished, tmp_path, script):
    """Fault 7: a resume purged the TensorBoard events from the checkpoint's global_step on, so the eval logged at
    that step (the checkpoint lands on an eval episode here) was lost and never redone: a grid run ended with 39
    eval points for 40 eval rows. After `--resume --total-episodes <more>` there is one eval/team_return point per
    eval row of eval.jsonl, at its step."""
    run_dir = copy_runs(finished, script, tmp_path)
    more = str(int(TINY[script]["--total-episodes"]) + 2 * int(TINY[script]["--eval-every"]))
    code, _, err = run_script(script, tmp_path, "--resume", "--run-name", "src", "--total-episodes", more)
    assert code == 0, err[-3000:]
    eval_steps = [row["global_step"] for row in read_rows(run_dir) if row["kind"] == "eval"]
    assert any(row["episode"] == LAST_CHECKPOINT[script] for row in read_rows(run_dir) if row["kind"] == "eval")
    accumulator = EventAccumulator(str(run_dir))
    accumulator.Reload()
    assert [event.step for event in accumulator.Scalars("eval/team_return")] == eval_steps


# --- 8. a resume could shrink a finished run ----------------------------------------------------------------
@pytest.mark.parametrize("script", SCRIPTS)
def test_a_resume_to_at_most_the_checkpoints_episode_is_refused_untouched(finished, tmp_path, script):
    """Fault 8: `--resume --total-episodes N` with N at or below the checkpoint's episode rewrote summary.json and
    cut eval.jsonl back to the checkpoint; it must be one `error:` line, exit 2, the run folder byte-identical."""
    run_dir = copy_runs(finished, script, tmp_path)
    before = folder_bytes(run_dir)
    for total in (LAST_CHECKPOINT[script], LAST_CHECKPOINT[script] - 1):
        code, _, err = run_script(script, tmp_path, "--resume", "--run-name", "src", "--total-episodes", str(total))
        assert_one_line_error(code, err)
        assert "--total-episodes" in err
        assert folder_bytes(run_dir) == before


# --- 9. a branch folder held all of the source run's TensorBoard events -------------------------------------
BRANCH_TAGS = ("charts/episodic_return", "eval/team_return")


def shown(folder, tag: str) -> list[tuple[int, float]]:
    """(step, value) of a tag as EventAccumulator.Scalars gives them for a run folder (as tools/compare.py,
    tools/same_logs.py and studies/return_calibration.py read them): a resume's superseded points purged."""
    accumulator = EventAccumulator(str(folder))
    accumulator.Reload()
    if tag not in accumulator.Tags()["scalars"]:
        return []
    return [(event.step, event.value) for event in accumulator.Scalars(tag)]


def held(folder, tag: str) -> list[tuple[int, float]]:
    """(step, value) of every point of a tag that the folder's event files hold, nothing purged, in either
    encoding (a simple_value, or a scalar tensor as tensorboard's data_compat rewrites it), sorted."""
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader
    from tensorboard.util.tensor_util import make_ndarray

    points = []
    for name in os.listdir(folder):
        if name.startswith("events.out.tfevents."):
            for event in LegacyEventFileLoader(str(folder / name)).Load():
                for v in event.summary.value:
                    if v.tag == tag:
                        value = v.simple_value if v.HasField("simple_value") else make_ndarray(v.tensor).item()
                        points.append((event.step, value))
    return sorted(points)


@pytest.fixture(scope="module")
def branched(finished, tmp_path_factory):
    """(source run folder, branch run folder, the malfunction's global step): a CA-MQF branch
    (--algo ca-mqf --branch-from runs/src/malfunction.pt) of a finished tiny MQF run, run to its end."""
    cwd = tmp_path_factory.mktemp("branch")
    shutil.copytree(finished("iqf_mqf_ca.py") / "runs", cwd / "runs")
    argv = ["--algo", "ca-mqf", "--run-name", "b", "--branch-from", "runs/src/malfunction.pt"]
    code, _, err = run_script("iqf_mqf_ca.py", cwd, *argv)
    assert code == 0, err[-3000:]
    source = cwd / "runs" / "src"
    at = next(row["global_step"] for row in read_rows(source) if row["kind"] == "test" and row["phase"] == "before")
    return source, cwd / "runs" / "b", at


@pytest.mark.parametrize("tag", BRANCH_TAGS)
def test_a_branch_folder_holds_the_source_runs_events_only_up_to_the_malfunction(branched, tag):
    """Fault 9: a CA-MQF branch copied ALL the source run's event files into its folder, the source's scalars after
    the malfunction too (TensorBoard's purge hid them, other readers of the files see them). The branch folder's
    event files must hold the source's points up to the malfunction step, and after it the branch's own only."""
    source, branch, at = branched
    assert [p for p in held(branch, tag) if p[0] <= at] == [p for p in held(source, tag) if p[0] <= at]
    own = [p for p in shown(branch, tag) if p[0] > at]
    assert own, f"the branch logged no {tag} of its own"
    assert [p for p in held(branch, tag) if p[0] > at] == sorted(own), "the source's points after the malfunction"


@pytest.mark.parametrize("tag", BRANCH_TAGS)
def test_a_branch_folder_shows_the_source_runs_scalars_up_to_the_malfunction(branched, tag):
    """Fault 9 (and 7): EventAccumulator.Scalars on the branch folder (how tools/ read runs) must show the source's
    points up to the malfunction step, each once: HEAD's purge at the malfunction step dropped the points at it."""
    source, branch, at = branched
    assert [p for p in shown(branch, tag) if p[0] <= at] == [p for p in shown(source, tag) if p[0] <= at]


# --- 10. names assigned in a script's __main__ block and never used -----------------------------------------
@pytest.mark.parametrize("script", [*SCRIPTS, "gridworld_seeds.py"])
def test_every_name_assigned_in_the_main_block_is_read(script):
    """Fault 10: vdn_ca.py assigned `malfunctioning` and never used it. Every name assigned in a script's
    `if __name__ == "__main__":` block (but `_`) is read somewhere in the module."""
    with open(os.path.join(ROOT, script)) as f:
        tree = ast.parse(f.read())
    main = [node for node in tree.body if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)]
    assert len(main) == 1
    assigned = {n.id for n in ast.walk(main[0]) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
    read = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)}
    assert sorted(assigned - read - {"_"}) == []


# --- 11. style gates of the "done when" -------------------------------------------------------------
@pytest.mark.parametrize("script", [*SCRIPTS, "gridworld_seeds.py"])
def test_a_script_has_no_fmt_skip_and_no_line_over_120_characters(script):
    """Fault 11: the scripts hid long lines behind fmt-skip comments; none may remain, nor a line over 120 columns."""
    with open(os.path.join(ROOT, script)) as f:
        lines = f.read().splitlines()
    marker = "fmt" + ": skip"  # spelt in two parts, so that this test's own source holds no such comment
    assert [n for n, line in enumerate(lines, 1) if marker in line] == []
    assert [n for n, line in enumerate(lines, 1) if len(line) > 120] == []


@pytest.mark.parametrize("script", [*SCRIPTS, "gridworld_seeds.py"])
def test_a_script_is_at_most_400_lines(script):
    """Fault 11: each script reads top to bottom in at most 400 lines (the shell lives in experiment.py)."""
    with open(os.path.join(ROOT, script)) as f:
        assert len(f.read().splitlines()) <= 400


def test_no_file_in_tools_exceeds_500_lines():
    """Fault 11: no file in tools/ exceeds 500 lines (tools/report.py had grown past 1000)."""
    tools = os.path.join(ROOT, "tools")
    sizes = {}
    for name in sorted(os.listdir(tools)):
        if os.path.isfile(os.path.join(tools, name)):
            with open(os.path.join(tools, name), errors="replace") as f:
                sizes[name] = len(f.read().splitlines())
    assert {name: n for name, n in sizes.items() if n > 500} == {}
