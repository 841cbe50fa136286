"""tools/logs.py, the light format of committed runs: on a real (tiny) run of vdn_ca.py and of iqf_mqf_ca.py, pack
keeps the eval.jsonl bytes and every scalar, writes the same bytes twice, and the readers (report, same_logs, compare)
give what they gave on the folder as the script wrote it; unpack gives back eval.jsonl byte for byte and events
holding the same scalars; a branch runs from an unpacked folder; bad input is one error line."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_shell import options, run_script

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import logs  # noqa: E402
from compare import diagnostics  # noqa: E402
from report import load_runs  # noqa: E402
from same_logs import compare  # noqa: E402

LOGS = [sys.executable, str(ROOT / "tools" / "logs.py")]


@pytest.fixture(scope="module", params=["vdn_ca.py", "iqf_mqf_ca.py"])
def run(request, tmp_path_factory):
    """A finished run as the script wrote it (eval.jsonl, TensorBoard events, summary.json)."""
    tmp = tmp_path_factory.mktemp("run")
    code, _, err = run_script(request.param, tmp, *options(request.param), "--run-name", "x")
    assert code == 0, err[-3000:]
    return tmp / "runs" / "x"


def packed_copy(run: Path, where: Path) -> Path:
    copy = where / "runs" / run.name
    shutil.copytree(run, copy)
    proc = subprocess.run([*LOGS, "pack", str(copy)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return copy


def test_pack_keeps_the_bytes_and_the_scalars_and_writes_the_same_bytes_twice(run, tmp_path):
    light = packed_copy(run, tmp_path / "a")
    assert sorted(p.name for p in light.iterdir()) == sorted(
        {p.name for p in run.iterdir() if not p.name.startswith("events.out.tfevents.")} - {"eval.jsonl"}
        | {"eval.jsonl.xz", "scalars.jsonl.xz"}
    )
    assert logs.eval_bytes(light) == (run / "eval.jsonl").read_bytes()
    assert logs.scalars(light) == logs.scalars(run) and len(logs.scalars(run)) > 10
    again = packed_copy(run, tmp_path / "b")
    assert all((light / f).read_bytes() == (again / f).read_bytes() for f in ("eval.jsonl.xz", "scalars.jsonl.xz"))


def test_the_readers_read_a_packed_run_as_the_run_the_script_wrote(run, tmp_path):
    light = packed_copy(run, tmp_path)
    matched, differed = compare(run, light)
    assert differed == [] and matched[0].startswith("eval.jsonl: ") and "scalars: " in matched[1]
    [original], _ = load_runs(run.parent, ["*"], print)
    [packed], _ = load_runs(light.parent, ["*"], print)
    assert packed.rows == original.rows and packed.summary == original.summary and original.rows
    assert diagnostics(light, 100) == diagnostics(run, 100)


def test_unpack_gives_back_eval_jsonl_and_events_with_the_same_scalars(run, tmp_path):
    light = packed_copy(run, tmp_path)
    out = tmp_path / "unpacked"
    proc = subprocess.run([*LOGS, "unpack", str(light), "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert (out / "eval.jsonl").read_bytes() == (run / "eval.jsonl").read_bytes()
    assert logs.event_scalars(out) == logs.scalars(run)
    assert json.loads((out / "config.json").read_text()) == json.loads((run / "config.json").read_text())
    tb = tmp_path / "tb"
    proc = subprocess.run([*LOGS, "tensorboard", str(light.parent), "--out", str(tb)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert logs.event_scalars(tb / run.name) == logs.scalars(run) and not (tb / run.name / "eval.jsonl").exists()


def test_a_run_committed_without_events_opens_in_tensorboard_with_what_its_eval_log_holds(run, tmp_path):
    """Table I's runs were committed without their events: `tensorboard` writes the eval-time scalars from the eval
    rows, the values the script logged at those steps (the grid-world logs its training returns there too)."""
    bare = tmp_path / "runs" / run.name
    bare.mkdir(parents=True)
    shutil.copyfile(run / "eval.jsonl", bare / "eval.jsonl")
    proc = subprocess.run(
        [*LOGS, "tensorboard", str(bare), "--out", str(tmp_path / "tb")], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    written, logged = logs.event_scalars(tmp_path / "tb" / run.name), logs.scalars(run)
    grid = "gridworld" in json.loads((run / "config.json").read_text())["env_id"]
    compared = {k: v for k, v in written.items() if grid or k[0].startswith("eval/")}
    assert compared and all(logged[k] == v for k, v in compared.items())
    assert {"eval/team_return"} <= {tag for tag, _ in compared}


def test_a_branch_runs_from_an_unpacked_committed_run(tmp_path):
    """An Ant run with its malfunction.pt, committed light (its malfunction.pt kept beside): unpacked, a CA-MQF
    branch from it writes the eval log it writes from the original folder."""
    base = [*options("iqf_mqf_ca.py"), "--malfunction-checkpoint"]
    code, _, err = run_script("iqf_mqf_ca.py", tmp_path, *base, "--run-name", "src")
    assert code == 0, err[-3000:]
    source = tmp_path / "runs" / "src"
    light = packed_copy(source, tmp_path / "committed")
    subprocess.run([*LOGS, "unpack", str(light)], check=True, capture_output=True)
    for name, folder in (("from_original", source), ("from_unpacked", light)):
        branch = [*base, "--branch-from", str(folder / "malfunction.pt"), "--algo", "ca-mqf", "--run-name", name]
        code, _, err = run_script("iqf_mqf_ca.py", tmp_path, *branch)
        assert code == 0, err[-3000:]
    runs = tmp_path / "runs"
    assert (runs / "from_unpacked" / "eval.jsonl").read_bytes() == (runs / "from_original" / "eval.jsonl").read_bytes()


def test_bad_input_is_one_error_line(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "scalars.jsonl.xz").write_bytes(logs.compressed(b'{"tag": "a", "step": [1]}\n'))
    cases = [
        (["pack", str(tmp_path / "missing")], "is not a folder"),
        (["pack", str(tmp_path / "empty")], "holds no run logs"),
        (["tensorboard", str(tmp_path / "bad")], "needs --out"),
        (["unpack", str(tmp_path / "bad")], "is not a tag's scalars"),
    ]
    for argv, message in cases:
        proc = subprocess.run([*LOGS, *argv], capture_output=True, text=True)
        assert proc.returncode == 2 and proc.stderr.startswith("error:") and message in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1


def test_results_are_committed_light_and_weigh_at_most_40_mb():
    """Every run folder under results/ holds the light format (no eval.jsonl, no event files: `tools/logs.py pack`
    before committing), and results/ as a whole stays within 40 MB."""
    files = [p for p in (ROOT / "results").rglob("*") if p.is_file()]
    heavy = [p for p in files if p.name == "eval.jsonl" or p.name.startswith("events.out.tfevents.")]
    assert heavy == [], f"pack these first: python tools/logs.py pack {heavy[0].parent}"
    assert sum(p.stat().st_size for p in files) <= 40e6


def test_a_resumed_runs_superseded_events_are_dropped_and_the_last_one_before_the_checkpoint_kept(tmp_path):
    """Two event files as a resume writes them: the second opens with purge step P = 3. The first file's events after
    P are dropped (6: never written again; 4: written again, the new value wins); its event at P is kept, as runs
    whose P was the checkpoint's own step need (TensorBoard's reader drops it)."""
    from torch.utils.tensorboard import SummaryWriter

    first = SummaryWriter(str(tmp_path))
    for step in (1, 2, 3, 4, 6):
        first.add_scalar("a", float(step), step)
    first.close()
    second = SummaryWriter(str(tmp_path), purge_step=3)
    for step in (4, 5):
        second.add_scalar("a", 10.0 * step, step)
    second.close()
    assert logs.event_scalars(tmp_path) == {("a", 1): 1.0, ("a", 2): 2.0, ("a", 3): 3.0, ("a", 4): 40.0, ("a", 5): 50.0}
