"""tools/same_logs.py on hand-made run folders: equal over the common stretch of runs of different
lengths, a changed scalar or eval row found, wall-clock scalars ignored, one-line errors."""

import json
import subprocess
import sys
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
from same_logs import compare  # noqa: E402


def write_run(d: Path, losses, returns, sps):
    d.mkdir(parents=True)
    (d / "eval.jsonl").write_text(
        "".join(json.dumps({"episode": 100 * (i + 1), "team_return": r}) + "\n" for i, r in enumerate(returns))
    )
    writer = SummaryWriter(str(d))
    for step, (loss, s) in enumerate(zip(losses, sps, strict=True)):
        writer.add_scalar("losses/td_loss", loss, step)
        writer.add_scalar("charts/SPS", s, step)
    writer.close()


def test_equal_over_the_common_stretch_and_wall_clock_ignored(tmp_path):
    write_run(tmp_path / "a", [1.0, 0.5, 0.25], [-3.0, 1.5], sps=[100, 110, 120])
    write_run(tmp_path / "b", [1.0, 0.5, 0.25, 0.125], [-3.0, 1.5, 2.0], sps=[200, 210, 220, 230])  # runs on
    matched, differed = compare(tmp_path / "a", tmp_path / "b")
    assert differed == []
    assert matched == [
        "eval.jsonl: 2 of 2 common rows identical (2 vs 3 rows)",
        "scalars: 3 of 3 common (tag, step) equal, up to step 2",
    ]


def test_a_changed_scalar_or_row_is_found(tmp_path):
    write_run(tmp_path / "a", [1.0, 0.5, 0.25], [-3.0, 1.5], sps=[1, 1, 1])
    write_run(tmp_path / "b", [1.0, 0.5, 0.375], [-3.0, 1.75], sps=[1, 1, 1])
    matched, differed = compare(tmp_path / "a", tmp_path / "b")
    assert differed == ["eval.jsonl row 2 differs", "losses/td_loss at step 2: 0.25 vs 0.375"]
    assert matched[1] == "scalars: 2 of 3 common (tag, step) equal, up to step 2"


def test_the_cli_exit_codes(tmp_path):
    write_run(tmp_path / "a", [1.0], [0.0], sps=[1])
    write_run(tmp_path / "b", [2.0], [0.0], sps=[1])
    cli = [sys.executable, str(ROOT / "tools" / "same_logs.py")]
    same = subprocess.run([*cli, str(tmp_path / "a"), str(tmp_path / "a")], capture_output=True, text=True)
    assert same.returncode == 0 and "same numbers" in same.stdout, same.stderr
    other = subprocess.run([*cli, str(tmp_path / "a"), str(tmp_path / "b")], capture_output=True, text=True)
    assert other.returncode == 1 and "losses/td_loss at step 0: 1.0 vs 2.0" in other.stdout
    (tmp_path / "empty").mkdir()
    for bad, message in ((tmp_path / "missing", "is not a run folder"), (tmp_path / "empty", "in common")):
        proc = subprocess.run([*cli, str(tmp_path / "a"), str(bad)], capture_output=True, text=True)
        assert proc.returncode == 2 and proc.stderr.startswith("error:") and message in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
