"""results/ant_study/run_rest.sh, the Ant study's resumable chain, against a stand-in runner: the order of its
steps, a team stopped once its malfunction.pt exists, the committed runs skipped after a lost workdir, and the
chain stopping when the runner is interrupted (exit 130)."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STUDY = "study-lock-agent_0+agent_3__iqf_mqf_ca-{}__{}", "study-lock-agent_0+agent_1__iqf_mqf_ca-{}__{}"
G2 = "study-lock-agent_0+agent_3-g2__iqf_mqf_ca__{}"

# A stand-in for tools/runner.py: it names the runs as the runner does and logs each call (the snapshot, then the
# runs still to do); a run "finishes" (summary.json) after a few steps unless SIGTERM comes first, and an MQF
# protocol run writes its malfunction.pt on the way.
STANDIN = r"""
import os, signal, sys, time
argv = sys.argv[1:]
own = argv[: argv.index("--")] if "--" in argv else argv
def values(key):
    if key not in own:
        return []
    i, out = own.index(key) + 1, []
    while i < len(own) and not own[i].startswith("--"):
        out, i = out + [own[i]], i + 1
    return out
workdir, seeds = values("--workdir")[0], values("--seeds")
if values("--protocol"):
    names = [f"ant__{m}__{s}" for s in seeds for m in values("--methods")]
else:
    grid = values("--grid")
    algos = grid[0].split("=")[1].split(",") if grid else [None]
    names = [f"{values('--name-prefix')[0]}__iqf_mqf_ca{'-' + a if a else ''}__{s}" for s in seeds for a in algos]
todo = [n for n in names if not os.path.exists(f"{workdir}/runs/{n}/summary.json")]
with open(os.environ["STANDIN_LOG"], "a") as log:
    print(values("--scripts-dir")[0], *todo, file=log)
calls = len(open(os.environ["STANDIN_LOG"]).read().splitlines())
if str(calls) == os.environ.get("STANDIN_INTERRUPT_AT"):
    sys.exit(130)  # what the runner returns when SIGTERM stops it
stopped = []
signal.signal(signal.SIGTERM, lambda *_: stopped.append(1))
for step in range(int(os.environ.get("STANDIN_STEPS", "4"))):
    if stopped:
        sys.exit(130)
    for n in todo:
        os.makedirs(f"{workdir}/runs/{n}", exist_ok=True)
        if step == 1 and n.startswith("ant__mqf"):
            open(f"{workdir}/runs/{n}/malfunction.pt", "w").close()
    time.sleep(0.1)
for n in todo:
    open(f"{workdir}/runs/{n}/summary.json", "w").close()
"""


def checkout(tmp_path: Path, committed: list[str], table2: list[str] = ()) -> Path:
    """A stand-in repository: the two chain scripts, the stand-in runner, committed runs (a summary.json each)."""
    repo = tmp_path / "repo"
    (repo / "results/ant_study/runs").mkdir(parents=True)
    for script in ("run_rest.sh", "run_study.sh"):
        shutil.copy(ROOT / "results/ant_study" / script, repo / "results/ant_study" / script)
    (repo / "tools").mkdir()
    (repo / "tools/runner.py").write_text(STANDIN)
    for where, names in (("ant_study", committed), ("ant_protocol", table2)):
        for name in names:
            (repo / f"results/{where}/runs/{name}").mkdir(parents=True)
            (repo / f"results/{where}/runs/{name}/summary.json").write_text("{}")
    return repo


def chain(repo: Path, tmp_path: Path, steps: int = 4, interrupt_at: int | None = None) -> tuple[int, list[list[str]]]:
    log = tmp_path / "calls.log"
    env = os.environ | {"STANDIN_LOG": str(log), "STANDIN_STEPS": str(steps), "RUN_REST_POLL_S": "0.1"}
    env |= {"PATH": f"{Path(sys.executable).parent}:{env['PATH']}"}  # `python` is this interpreter
    if interrupt_at:
        env["STANDIN_INTERRUPT_AT"] = str(interrupt_at)
    script = ["bash", "results/ant_study/run_rest.sh", "S24", "S25", str(tmp_path / "work")]
    done = subprocess.run(script, cwd=repo, env=env, capture_output=True, text=True, timeout=120)
    return done.returncode, [line.split() for line in log.read_text().splitlines()]


def seeds_4_5_done() -> list[str]:
    return [f.format(m, s) for f in STUDY for m in ("mqf", "ca-mqf") for s in (4, 5)]


def test_order_and_teams_stopped_at_their_malfunction(tmp_path):
    repo = checkout(tmp_path, seeds_4_5_done())
    rc, calls = chain(repo, tmp_path, steps=8)
    assert rc == 0
    # seeds 4-5: teams to their malfunction.pt (from the pre-training's snapshot), the committed branches skipped,
    # the second graph's two branches run; then Table II's MQF and CA-MQF; then seeds 6-7 and 8
    assert calls[0] == ["S24", "ant__mqf__4", "ant__mqf__5"]
    assert calls[1] == ["S25"] and calls[2] == ["S25"]  # failures A and B: committed, skipped
    assert calls[3] == ["S25", G2.format(4), G2.format(5)]
    assert calls[4] == ["S24", "ant__mqf__4", "ant__mqf__5"]  # Table II's MQF resumes to the end
    assert calls[5] == ["S25", "ant__ca-mqf__4", "ant__ca-mqf__5"]
    assert calls[6] == ["S24", "ant__mqf__6", "ant__mqf__7"]
    assert calls[9] == ["S25", G2.format(6), G2.format(7)]
    assert calls[10] == ["S24", "ant__mqf__8"]
    assert len(calls) == 14
    work = tmp_path / "work/runs"
    # a team stops at its malfunction.pt: seeds 6-8's MQF never finish; Table II's seeds 4-5 do
    assert not any((work / f"ant__mqf__{s}/summary.json").exists() for s in (6, 7, 8))
    assert all((work / f"ant__mqf__{s}/summary.json").exists() for s in (4, 5))
    assert (work / STUDY[0].format("mqf", 4) / "summary.json").exists()  # committed runs copied in


def test_a_lost_workdir_trains_a_team_again_for_its_branches(tmp_path):
    study = seeds_4_5_done() + [G2.format(4), G2.format(5)]
    repo = checkout(tmp_path, study, table2=["ant__mqf__4", "ant__mqf__5"])
    rc, calls = chain(repo, tmp_path, steps=8)
    assert rc == 0
    # nothing of seeds 4-5's study runs again; Table II's committed MQF is skipped, but its CA-MQF branches need
    # the teams' malfunction.pt, so the teams are trained again to that file first
    assert calls[0] == ["S24", "ant__mqf__4", "ant__mqf__5"]
    assert calls[1] == ["S25", "ant__ca-mqf__4", "ant__ca-mqf__5"]
    assert calls[2] == ["S24", "ant__mqf__6", "ant__mqf__7"]
    assert not (tmp_path / "work/runs/ant__mqf__4/summary.json").exists()


@pytest.mark.parametrize("interrupt_at", [1, 4])
def test_an_interrupted_runner_stops_the_chain(tmp_path, interrupt_at):
    repo = checkout(tmp_path, seeds_4_5_done())
    rc, calls = chain(repo, tmp_path, interrupt_at=interrupt_at)
    assert rc == 130
    assert len(calls) == interrupt_at  # no later step started
