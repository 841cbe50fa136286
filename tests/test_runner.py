"""tools/runner.py: seed x grid expansion, skip/resume, the local, ray and slurm backends, bad input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tools import runner  # noqa: E402

# A stand-in training script that follows the logging contract's run-folder rules.
FAKE = """
import json, os, sys, time
argv = sys.argv[1:]
name = argv[argv.index("--run-name") + 1]
d = os.path.join("runs", name)
if "--resume" not in argv and os.path.exists(os.path.join(d, "checkpoint.pt")):
    print("error: run exists", file=sys.stderr); sys.exit(2)
os.makedirs(d, exist_ok=True)
print("training", name, "resume" if "--resume" in argv else "fresh")
if "--sleep" in argv:  # a long run: checkpointed, then busy
    open(os.path.join(d, "checkpoint.pt"), "w").write("x")
    open(os.path.join(d, "pid"), "w").write(str(os.getpid()))
    time.sleep(float(argv[argv.index("--sleep") + 1]))
if "--branch-from" in argv and not os.path.exists(argv[argv.index("--branch-from") + 1]):
    print("error: no branch point", file=sys.stderr); sys.exit(4)
if "--malfunction-checkpoint" in argv:
    open(os.path.join(d, "malfunction.pt"), "w").write("x")
if "--fail" in argv:
    print("error: asked to fail", file=sys.stderr); sys.exit(3)
with open(os.path.join(d, "argv.json"), "w") as f:
    json.dump(argv, f)
with open(os.path.join(d, "summary.json"), "w") as f:
    json.dump({"argv": argv}, f)
"""


# A stand-in gridworld_seeds.py: every seed's run folder complete.
FAKE_SEEDS = """
import json, os, sys
argv = sys.argv[1:]
name, at = argv[argv.index("--run-name") + 1], argv.index("--seeds") + 1
seeds = argv[at : at + next((i for i, a in enumerate(argv[at:]) if a.startswith("--")), len(argv) - at)]
print("batch", name, seeds)
for seed in seeds:
    d = os.path.join("runs", f"{name}__{seed}")
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "summary.json"), "w") as f:
        json.dump({"argv": argv}, f)
"""


@pytest.fixture
def fake(tmp_path):
    for name in ("fake.py", "idqn.py", "vdn_ca.py", "iqf_mqf_ca.py", "maddpg.py"):
        (tmp_path / name).write_text(FAKE)
    (tmp_path / "gridworld_seeds.py").write_text(FAKE_SEEDS)
    return tmp_path


def args_for(tmp_path, **kw):
    return runner.Args(**{"script": str(tmp_path / "fake.py"), "workdir": str(tmp_path), **kw})


def argv_of(tmp_path, name):
    return json.loads((tmp_path / "runs" / name / "argv.json").read_text())


def test_seed_and_grid_expansion(fake):
    jobs = runner.plan(
        args_for(fake, seeds=[1, 2], grid=["relational-graph=vdn,green_priority", "--lr=1,2"]),
        ["--total-episodes", "20"],
    )
    assert [j.name for j in jobs][:4] == ["fake-vdn-1__1", "fake-vdn-1__2", "fake-vdn-2__1", "fake-vdn-2__2"]
    assert len(jobs) == 8 and len({j.name for j in jobs}) == 8
    cmd = jobs[-1].cmd
    assert cmd[:2] == [sys.executable, str(fake / "fake.py")] and jobs[-1].name == "fake-green_priority-2__2"
    assert cmd[2:] == [
        "--relational-graph",
        "green_priority",
        "--lr",
        "2",
        "--seed",
        "2",
        "--run-name",
        "fake-green_priority-2__2",
        "--total-episodes",
        "20",
    ]


def test_a_bare_script_name_comes_from_scripts_dir(fake, monkeypatch, tmp_path):
    """A snapshot in --scripts-dir wins over a same-named file where the runner starts (e.g. the repository)."""
    (tmp_path / "vdn_ca.py").write_text("")
    monkeypatch.chdir(tmp_path)
    job = runner.plan(runner.Args(script="vdn_ca.py", scripts_dir=str(fake), workdir=str(fake)), [])[0]
    assert job.cmd[1] == str(fake / "vdn_ca.py")
    job = runner.plan(runner.Args(script="vdn_ca.py", workdir=str(fake)), [])[0]
    assert job.cmd[1] == str(tmp_path / "vdn_ca.py")  # no --scripts-dir: the file here


def test_the_gridworld_protocol_runs_every_seed_of_a_method_in_one_process(fake, capsys):
    args = runner.Args(protocol="gridworld", scripts_dir=str(fake), workdir=str(fake), seeds=[1, 2, 3])
    jobs = runner.plan(args, ["--total-episodes", "20"])
    assert [j.name for j in jobs] == ["gridworld__idqn", "gridworld__vdn", "gridworld__ca-vdn"]
    expected = [str(fake / "gridworld_seeds.py"), "vdn_ca", "--relational-graph", "green_priority"]
    expected += ["--total-episodes", "20", "--seeds", "1", "2", "3", "--run-name", "gridworld__ca-vdn", "--resume"]
    assert jobs[2].cmd[1:] == expected
    assert jobs[0].cmd[2] == "idqn" and all(j.state == "fresh" and j.log == f"runs/{j.name}.log" for j in jobs)
    (fake / "runs" / "gridworld__vdn__2").mkdir(parents=True)
    (fake / "runs" / "gridworld__vdn__2" / "checkpoint.pt").write_text("x")
    assert [j.state for j in runner.plan(args, [])] == ["fresh", "resume", "fresh"]
    assert runner.main(args, []) == 0
    assert (fake / "runs" / "gridworld__vdn.log").read_text().count("batch gridworld__vdn") == 1
    assert all(
        (fake / "runs" / f"gridworld__{m}__{s}" / "summary.json").exists() for m in ("idqn", "vdn") for s in (1, 2, 3)
    )
    assert [j.state for j in runner.plan(args, [])] == ["complete"] * 3
    capsys.readouterr()
    assert runner.main(args, []) == 0 and "3 complete (skipped)" in capsys.readouterr().out


def test_seed_in_an_option_after_the_separator_becomes_each_runs_seed(fake):
    """The Ant study branches each seed from its own team: --branch-from runs/ant__mqf__{seed}/malfunction.pt."""
    extra = ["--branch-from", "runs/ant__mqf__{seed}/malfunction.pt", "--total-episodes", "20"]
    jobs = runner.plan(args_for(fake, seeds=[4, 5], grid=["algo=mqf,ca-mqf"], name_prefix="study"), extra)
    froms = {j.name: j.cmd[j.cmd.index("--branch-from") + 1] for j in jobs}
    assert froms == {
        f"study__fake-{a}__{s}": f"runs/ant__mqf__{s}/malfunction.pt" for a in ("mqf", "ca-mqf") for s in (4, 5)
    }


def test_a_protocol_may_run_only_some_of_its_methods(fake):
    args = runner.Args(protocol="ant", scripts_dir=str(fake), workdir=str(fake), seeds=[4], methods=["mqf", "ca-mqf"])
    assert [j.name for j in runner.plan(args, [])] == ["ant__mqf__4", "ant__ca-mqf__4"]
    with pytest.raises(ValueError, match="--methods: sac not in the ant protocol"):
        runner.plan(runner.Args(protocol="ant", scripts_dir=str(fake), workdir=str(fake), methods=["sac"]), [])


def test_protocol_presets(fake):
    jobs = runner.plan(
        runner.Args(protocol="gridworld", scripts_dir=str(fake), workdir=str(fake), batch_seeds=False), []
    )
    assert len(jobs) == 30 and all(j.state == "fresh" for j in jobs)
    ca = {j.name: j.cmd for j in jobs}["gridworld__ca-vdn__3"]
    assert ca[1] == str(fake / "vdn_ca.py") and ca[2:4] == ["--relational-graph", "green_priority"]
    assert ca[4:] == ["--seed", "3", "--run-name", "gridworld__ca-vdn__3"]
    assert {j.name for j in jobs} >= {"gridworld__idqn__10", "gridworld__vdn__1"}
    ant = runner.plan(
        runner.Args(protocol="ant", scripts_dir=str(fake), workdir=str(fake)), ["--total-episodes", "600"]
    )
    # Seed by seed MQF, then CA-MQF (it branches from MQF); then IQF, then MADDPG (the slowest), each by seed.
    assert [j.name for j in ant] == [f"ant__{m}__{s}" for s in (1, 2, 3) for m in ("mqf", "ca-mqf")] + [
        f"ant__{m}__{s}" for m in ("iqf", "maddpg") for s in (1, 2, 3)
    ]
    cmds = {j.name: j.cmd for j in ant}
    assert cmds["ant__mqf__2"][2:5] == ["--algo", "mqf", "--malfunction-checkpoint"] and len(ant) == 12
    assert cmds["ant__ca-mqf__2"][2:6] == [
        "--algo",
        "ca-mqf",
        "--branch-from",
        "runs/ant__mqf__2/malfunction.pt",
    ]
    assert [(j.after, j.wait_for) for j in ant if j.name == "ant__ca-mqf__3"] == [
        ("ant__mqf__3", "runs/ant__mqf__3/malfunction.pt")
    ]
    # The seeds in the order given: a team wanted first (seed 6) goes before the others' runs
    args = runner.Args(
        protocol="ant", scripts_dir=str(fake), workdir=str(fake), seeds=[6, 4, 5], methods=["mqf", "ca-mqf"]
    )
    assert [j.name for j in runner.plan(args, [])] == [f"ant__{m}__{s}" for s in (6, 4, 5) for m in ("mqf", "ca-mqf")]


def test_a_branch_starts_once_its_malfunction_checkpoint_exists(fake, capsys):
    args = runner.Args(protocol="ant", scripts_dir=str(fake), workdir=str(fake), seeds=[1, 2], workers=2)
    assert runner.main(args, ["--total-episodes", "600"]) == 0  # the fake exits 4 if started too early
    assert argv_of(fake, "ant__ca-mqf__2")[2:4] == ["--branch-from", "runs/ant__mqf__2/malfunction.pt"]
    assert "FAILED" not in capsys.readouterr().out


def test_a_branch_whose_checkpoint_never_comes_fails_without_running(fake, capsys):
    jobs = [runner.Job("b", [sys.executable, str(fake / "fake.py"), "--run-name", "b"], "fresh", "a", "runs/a/x.pt")]
    jobs.insert(0, runner.Job("a", [sys.executable, str(fake / "fake.py"), "--run-name", "a"], "fresh"))
    assert runner.dispatch_local(jobs, args_for(fake, workers=2)) == {"a": 0, "b": 1}
    assert "FAILED: b  [runs/a/x.pt was never written]" in capsys.readouterr().out
    assert not (fake / "runs" / "b").exists()


def test_local_backend_skips_complete_resumes_checkpointed(fake, capsys):
    runs = fake / "runs"
    (runs / "fake__1").mkdir(parents=True)
    (runs / "fake__1" / "summary.json").write_text("{}")  # complete: must not run again
    (runs / "fake__2").mkdir()
    (runs / "fake__2" / "checkpoint.pt").write_bytes(b"x")  # interrupted: must get --resume
    assert runner.main(args_for(fake, seeds=[1, 2, 3], workers=2), ["--total-episodes", "5"]) == 0
    assert "3 runs: 1 complete (skipped), 1 to resume, 1 to start" in capsys.readouterr().out
    assert (runs / "fake__1" / "summary.json").read_text() == "{}" and not (runs / "fake__1" / "stdout.log").exists()
    assert argv_of(fake, "fake__2")[-1] == "--resume" and "--resume" not in argv_of(fake, "fake__3")
    log = (runs / "fake__3" / "stdout.log").read_text()
    assert log.startswith("# runner ") and "training fake__3 fresh" in log
    assert runner.main(args_for(fake, seeds=[1, 2, 3]), []) == 0  # everything complete now
    assert "3 complete (skipped)" in capsys.readouterr().out


def test_local_backend_reports_failures(fake, capsys):
    assert runner.main(args_for(fake, seeds=[1, 2]), ["--fail"]) == 1
    out, err = capsys.readouterr()
    assert "FAILED (exit 3): fake__1" in out and "error: asked to fail" in out
    assert "2 of 2 runs failed: fake__1, fake__2" in err
    assert "error: asked to fail" in (fake / "runs" / "fake__2" / "stdout.log").read_text()


def test_sigterm_stops_the_runs_and_a_rerun_resumes_them(fake):
    cmd = [
        sys.executable,
        str(ROOT / "tools" / "runner.py"),
        "--script",
        str(fake / "fake.py"),
        "--seeds",
        "1",
        "2",
    ]
    proc = subprocess.Popen(
        [*cmd, "--workdir", str(fake), "--", "--sleep", "60"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    pid_file = fake / "runs" / "fake__1" / "pid"
    deadline = time.monotonic() + 60
    while not pid_file.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.1)  # let the pid be written out completely
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "interrupted" in err and "FAILED" not in err
    with pytest.raises(ProcessLookupError):  # the training process went down with the runner
        os.kill(int(pid_file.read_text()), 0)
    assert not (fake / "runs" / "fake__2").exists()  # the queued run never started
    again = runner.plan(args_for(fake, seeds=[1, 2]), ["--sleep", "60"])
    assert [j.state for j in again] == ["resume", "fresh"] and again[0].cmd[-1] == "--resume"


def test_dry_run_prints_and_runs_nothing(fake, capsys):
    (fake / "runs" / "fake__1").mkdir(parents=True)
    (fake / "runs" / "fake__1" / "summary.json").write_text("{}")
    assert runner.main(args_for(fake, seeds=[1, 2], dry_run=True), []) == 0
    out = capsys.readouterr().out
    assert "# fake__1: complete, skipped" in out and "--run-name fake__2" in out
    assert not (fake / "runs" / "fake__2").exists()


def test_slurm_backend_writes_an_array_that_runs(fake):
    (fake / "runs" / "fake__2").mkdir(parents=True)
    (fake / "runs" / "fake__2" / "checkpoint.pt").write_bytes(b"x")
    (fake / "runs" / "fake__3").mkdir()
    (fake / "runs" / "fake__3" / "summary.json").write_text("{}")
    args = args_for(fake, seeds=[1, 2, 3, 4], backend="slurm", slurm_partition="cpu", slurm_max_parallel=2)
    assert runner.main(args, ["--total-episodes", "7"]) == 0
    [commands] = (fake / "slurm").glob("commands-*.txt")
    lines = commands.read_text().splitlines()
    assert len(lines) == 3 and "fake__3" not in "".join(lines)  # the complete run is left out
    # --resume is decided when the task starts (a requeued task resumes), not when the array is written
    assert lines[1].startswith("mkdir -p runs/fake__2 && ") and lines[1].endswith(
        " $([ -f runs/fake__2/checkpoint.pt ] && echo --resume) >> runs/fake__2/stdout.log 2>&1"
    )
    [script] = (fake / "slurm").glob("array-*.sbatch")
    sbatch = script.read_text()
    assert str(commands) in sbatch
    for directive in (
        "#SBATCH --array=1-3%2",
        "#SBATCH --partition=cpu",
        "#SBATCH --cpus-per-task=1",
        "#SBATCH --time=24:00:00",
        "#SBATCH --signal=TERM@300",
        "#SBATCH --requeue",
    ):
        assert directive in sbatch
    assert (fake / "slurm" / "logs").is_dir() and not (fake / "runs" / "fake__1").exists()  # nothing ran
    # #SBATCH lines are bash comments: run array index 2 the way a Slurm node would
    env = {**os.environ, "SLURM_ARRAY_TASK_ID": "2"}
    subprocess.run(["bash", str(script)], env=env, check=True, cwd="/", timeout=60)
    assert argv_of(fake, "fake__2")[-3:] == ["--total-episodes", "7", "--resume"]
    assert not (fake / "runs" / "fake__1").exists()
    assert runner.main(args, ["--total-episodes", "7"]) == 0  # a second array: new files, the first kept
    assert len(list((fake / "slurm").glob("commands-*.txt"))) == 2 and commands.read_text().splitlines() == lines


def test_slurm_lines_quote_shell_text_in_grid_values(fake):
    """A grid value full of shell syntax reaches the script as one argument; nothing else runs."""
    evil = "self|red>green:1; touch pwned $(touch pwned2) 'q' > out"
    args = args_for(fake, backend="slurm", grid=[f"relational-graph={evil}"])
    assert runner.main(args, []) == 0
    [script] = (fake / "slurm").glob("array-*.sbatch")
    env = {**os.environ, "SLURM_ARRAY_TASK_ID": "1"}
    subprocess.run(["bash", str(script)], env=env, check=True, cwd="/", timeout=60)
    [run] = (fake / "runs").iterdir()
    argv = argv_of(fake, run.name)
    assert argv[argv.index("--relational-graph") + 1] == evil
    scripts = ["fake.py", "gridworld_seeds.py", "idqn.py", "iqf_mqf_ca.py", "maddpg.py", "vdn_ca.py"]
    assert sorted(p.name for p in fake.iterdir()) == sorted([*scripts, "runs", "slurm"])
    # requeued after preemption: the same line now resumes from the run's checkpoint
    (run / "checkpoint.pt").write_text("x")
    subprocess.run(["bash", str(script)], env=env, check=True, cwd="/", timeout=60)
    assert argv_of(fake, run.name)[-1] == "--resume"


LINE_BREAKS = ["\n", "\r", "\r\n", "\v", "\f", "\x85", "\u2028", "\u2029"]


@pytest.mark.parametrize("backend", ["local", "ray", "slurm"])
@pytest.mark.parametrize("brk", LINE_BREAKS)
def test_a_line_break_in_a_grid_value_or_passed_option_is_refused_when_planning(fake, backend, brk):
    """Slurm's commands file is one run a line (line i = array index i): a line break would split a command and
    make an array task run the text after it. Every backend refuses it before writing or running anything."""
    evil = f"vdn{brk}touch pwned"
    cases = [
        ({"grid": [f"relational-graph={evil}"]}, []),  # a grid value
        ({"grid": [f"relational{brk}graph=vdn"]}, []),  # a grid option name
        ({}, ["--total-episodes", evil]),  # an option passed after --
        ({}, [f"--total-episodes={evil}"]),
        ({"name_prefix": f"x{brk}y"}, []),
        ({"slurm_partition": f"cpu{brk}touch pwned"}, []),  # an #SBATCH line
    ]
    for options, extra in cases:
        args = args_for(fake, seeds=[1, 2], backend=backend, **options)
        with pytest.raises(ValueError, match="contains a line break"):
            runner.plan(args, extra)
        with pytest.raises(ValueError, match="contains a line break"):
            runner.main(args, extra)
    scripts = ["fake.py", "gridworld_seeds.py", "idqn.py", "iqf_mqf_ca.py", "maddpg.py", "vdn_ca.py"]
    assert sorted(p.name for p in fake.iterdir()) == scripts


def test_a_slurm_commands_file_holds_one_line_per_run(fake):
    """Tabs and other shell text stay inside their quoted argument: the file has one line per array index."""
    args = args_for(fake, seeds=[1, 2], backend="slurm", grid=["relational-graph=a\tb; echo x,c"])
    assert runner.main(args, ["--log-every", "1\t2"]) == 0
    [commands] = (fake / "slurm").glob("commands-*.txt")
    text = commands.read_text()
    assert text.count("\n") == len(text.splitlines()) == 4


@pytest.mark.parametrize("value", ["../x", "..", "a/../../b", "..\\..\\x", "/abs", "."])
def test_run_names_from_grid_values_stay_inside_runs(fake, value):
    jobs = runner.plan(args_for(fake, grid=[f"relational-graph={value},vdn"]), [])
    for job in jobs:
        assert "/" not in job.name and "\\" not in job.name and job.name not in (".", "..")
        assert (fake / "runs" / job.name).resolve().parent == (fake / "runs").resolve()


@pytest.mark.parametrize("prefix", ["../x", "a/b", "..\\x"])
def test_a_name_prefix_that_leaves_runs_is_refused(fake, prefix):
    with pytest.raises(ValueError, match="run name"):
        runner.plan(args_for(fake, name_prefix=prefix), [])


def test_a_bare_script_name_resolves_in_the_repository(tmp_path):
    jobs = runner.plan(runner.Args(script="vdn_ca.py", workdir=str(tmp_path)), [])
    assert jobs[0].cmd[1] == str(ROOT / "vdn_ca.py")


def test_ray_backend_on_a_local_ray(fake):
    ray = __import__("ray") if os.environ.get("CI") else pytest.importorskip("ray")  # CI installs it: no skip
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        assert runner.main(args_for(fake, seeds=[1, 2], backend="ray"), ["--total-episodes", "3"]) == 0
    finally:
        ray.shutdown()
    for name in ("fake__1", "fake__2"):
        assert argv_of(fake, name)[-2:] == ["--total-episodes", "3"]
        assert "training" in (fake / "runs" / name / "stdout.log").read_text()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--seeds", "1"], "give exactly one of --script and --protocol"),
        (["--script", "missing.py"], "training script not found: missing.py"),
        (["--script", "{fake}", "--grid", "lr"], 'bad --grid entry "lr"'),
        (["--script", "{fake}", "--grid", "seed=1,2"], "--grid cannot vary --seed"),
        (["--script", "{fake}", "--seeds", "1", "1"], "--seeds has duplicates"),
        (["--script", "{fake}", "--", "--run-name", "x"], "--run-name after -- is set by the runner"),
        (["--script", "{fake}", "--grid", "a=x/y,x_y"], "two runs would share the run name"),
        (["--script", "{fake}", "--workers", "0"], "--workers must be >= 1"),
        (["--script", "{fake}", "--grid", "relational-graph=vdn\ntouch pwned"], "contains a line break"),
        (["--script", "{fake}", "--", "--total-episodes", "5\rtouch pwned"], "contains a line break"),
        (["--script", "{fake}", "--name-prefix", "../out"], "run name"),
    ],
)
def test_bad_input_is_a_one_line_error(fake, argv, message):
    argv = [a.replace("{fake}", str(fake / "fake.py")) for a in argv]
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "runner.py"), *argv],
        capture_output=True,
        text=True,
        cwd=fake,
        timeout=60,
    )
    assert proc.returncode == 2 and proc.stderr.strip() == f"error: {proc.stderr.strip()[7:]}"
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (fake / "runs").exists()
