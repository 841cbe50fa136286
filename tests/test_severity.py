"""studies/severity.py: failures of a trained team tested without retraining, paired with the healthy episodes."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))
import severity  # noqa: E402
from report_stats import mean_ci  # noqa: E402

ENV = os.environ | {"MUJOCO_GL": "egl"}
TINY = ["--total-episodes", "4", "--malfunction-episode", "2", "--eval-every", "2", "--eval-episodes", "1"]
TINY += ["--test-episodes", "1", "--max-episode-steps", "20", "--learning-starts", "30", "--batch-size", "16"]
TINY += ["--buffer-size", "500", "--checkpoint-every", "0", "--malfunction-checkpoint"]


@pytest.fixture(scope="module")
def team(tmp_path_factory):
    """A tiny MQF team's malfunction.pt (the state right before the leg fails)."""
    cwd = tmp_path_factory.mktemp("severity")
    cmd = [sys.executable, str(ROOT / "iqf_mqf_ca.py"), "--algo", "mqf", "--n-action-samples", "32", *TINY]
    subprocess.run([*cmd, "--run-name", "m"], cwd=cwd, env=ENV, check=True, capture_output=True)
    return cwd / "runs" / "m" / "malfunction.pt"


def test_a_failure_that_changes_nothing_loses_nothing_and_the_episodes_are_paired(team):
    """The healthy and the failed episodes share their seeds and action samples: a weak leg of factor 1 plays
    the healthy episodes exactly, a zeroed leg does not."""
    torch.set_num_threads(1)  # as severity.main does
    policy, args, env, _ = severity.load_team(str(team))
    healthy = severity.play(env, policy, args.seed, 3)
    assert severity.play(env, policy, args.seed, 3) == healthy
    env.set_malfunction(["agent_1"], "weak", None, 1.0)
    assert severity.play(env, policy, args.seed, 3) == healthy
    env.set_malfunction(["agent_1"], "zero")
    zeroed = severity.play(env, policy, args.seed, 3)
    assert zeroed["distance"] != healthy["distance"] and len(zeroed["team_return"]) == 3


def test_the_map_covers_every_mode_leg_and_pair_and_pools_over_teams(team, tmp_path):
    out = tmp_path / "sev"
    cmd = [sys.executable, str(ROOT / "studies" / "severity.py"), str(team), str(team), "--episodes", "2"]
    proc = subprocess.run([*cmd, "--workers", "2", "--out-dir", str(out)], env=ENV, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(open(out / "severity.csv")))
    per_team = 6 * 4 + 2 * 6  # six failures on each of four legs; zero and lock on each of the six pairs
    assert len(rows) == 2 * per_team
    assert rows[:per_team] == rows[per_team:]  # the same team in two worker processes: the same numbers
    assert {r["failure"] for r in rows} == {"zero", "lock", "reversed", "weak 0.25", "noisy 0.5", "noisy 1"}
    raw = [json.loads(line) for line in open(out / "severity.jsonl")]
    assert len(raw) == 2 * (1 + per_team) and all(len(r["distance"]) == 2 for r in raw)
    assert [r["mode"] for r in raw].count("healthy") == 2 and raw[0]["mode"] == "healthy" and raw[0]["legs"] == []
    first = rows[0]
    lost = float(first["distance_healthy"]) - float(first["distance_failed"])
    assert abs(lost - float(first["distance_lost"])) < 1e-9  # lost = healthy - failed
    assert float(first["distance_healthy"]) == sum(raw[0]["distance"]) / 2  # the healthy line the rows paired with
    table = (out / "severity.md").read_text()
    assert "± 0.00" in table  # the same team twice: the CI over teams is zero
    assert (out / "fig_severity.png").stat().st_size > 0


def test_a_team_measured_before_is_read_back_and_writes_the_same_map(team, tmp_path):
    """The cache in <out-dir>/teams/: the same team file with the same options is not played again, and the
    map it writes is byte-identical; other --episodes measure it afresh."""
    out = tmp_path / "sev"
    cmd = [sys.executable, str(ROOT / "studies" / "severity.py"), str(team), "--episodes", "2", "--out-dir", str(out)]
    first = subprocess.run(cmd, env=ENV, capture_output=True, text=True, check=True)
    assert "read back" not in first.stdout and len(list((out / "teams").glob("*.json"))) == 1
    names = ["severity.md", "severity.csv", "severity.jsonl"]
    written = {n: (out / n).read_bytes() for n in names}
    again = subprocess.run(cmd, env=ENV, capture_output=True, text=True, check=True)
    assert "read back" in again.stdout and "m lost" not in again.stdout  # nothing played
    assert {n: (out / n).read_bytes() for n in names} == written
    team_record = json.loads((out / "provenance.json").read_text())["teams"][0]
    assert len(team_record["sha256"]) == 64 and "git_commit" in team_record["measured_with"]
    (cache,) = (out / "teams").glob("*.json")
    cache.write_text("{not json")  # a damaged cache is measured afresh, not an error
    damaged = subprocess.run(cmd, env=ENV, capture_output=True, text=True, check=True)
    assert "read back" not in damaged.stdout and (out / "severity.csv").read_bytes() == written["severity.csv"]
    other = subprocess.run([*cmd, "--episodes", "3"], env=ENV, capture_output=True, text=True, check=True)
    assert "read back" not in other.stdout
    assert all(len(json.loads(line)["distance"]) == 3 for line in open(out / "severity.jsonl"))


def test_a_cache_without_its_healthy_episodes_plays_only_those_and_keeps_its_rows(team, tmp_path):
    """A team measured before severity.jsonl held the healthy episodes (teams 4 and 5 of results/severity):
    reading its cache back plays the healthy episodes only, and on this CPU they are the very episodes the rows
    were paired with, so the map is byte-identical to a fresh one and the means' gaps are 0.0."""
    out = tmp_path / "sev"
    cmd = [sys.executable, str(ROOT / "studies" / "severity.py"), str(team), "--episodes", "2", "--out-dir", str(out)]
    subprocess.run(cmd, env=ENV, capture_output=True, text=True, check=True)
    names = ["severity.md", "severity.csv", "severity.jsonl"]
    fresh = {n: (out / n).read_bytes() for n in names}
    (cache,) = (out / "teams").glob("*.json")
    saved = json.loads(cache.read_text())
    saved["raw"] = [r for r in saved["raw"] if r["mode"] != "healthy"]  # as the caches written before
    cache.write_text(json.dumps(saved))
    again = subprocess.run(cmd, env=ENV, capture_output=True, text=True, check=True)
    assert "playing those only" in again.stdout and "m lost" not in again.stdout  # no failure played again
    assert {n: (out / n).read_bytes() for n in names} == fresh
    (record,) = json.loads((out / "provenance.json").read_text())["teams"]
    assert record["healthy_remeasured"]["mean_minus_rows"] == dict.fromkeys(severity.HEALTHY_KEYS, 0.0)
    assert "git_commit" in record["healthy_remeasured"]["measured_with"]
    third = subprocess.run(cmd, env=ENV, capture_output=True, text=True, check=True)
    assert "playing those only" not in third.stdout and "read back" in third.stdout  # kept in the cache


def test_the_committed_paired_intervals_re_derive_from_the_committed_episodes():
    """results/severity/severity.jsonl holds each team's healthy episodes beside its failures': every row's
    losses (healthy minus failed, paired by episode) and their t 95% half-widths in severity.csv follow from
    them, and the healthy means are the rows' healthy means."""
    folder = ROOT / "results" / "severity"
    raw = [json.loads(line) for line in open(folder / "severity.jsonl")]
    healthy = {r["team"]: r for r in raw if r["mode"] == "healthy"}
    failed = {(r["team"], r["mode"], "+".join(r["legs"])): r for r in raw if r["mode"] != "healthy"}
    rows = list(csv.DictReader(open(folder / "severity.csv")))
    assert set(healthy) == {r["team"] for r in rows} and len(failed) == len(rows) == 3 * 36
    for row in rows:
        base, hit = healthy[row["team"]], failed[row["team"], row["failure"], row["legs"]]
        for key in ("distance", "team_return", "ctrl"):
            assert float(row[f"{key}_healthy"]) == float(np.mean(base[key]))
            mean, half, n = mean_ci(np.array(base[key]) - np.array(hit[key]))
            assert (float(row[f"{key}_lost"]), float(row[f"{key}_lost_half"]), n) == (mean, half, 200)
        assert float(row["upside_down_healthy"]) == float(np.mean(base["upside_down"]))
    protocol = next(r for r in rows if r["seed"] == "4" and r["failure"] == "zero" and r["legs"] == "agent_1")
    assert f"{float(protocol['distance_lost']):.2f} ± {float(protocol['distance_lost_half']):.2f}" == "4.08 ± 0.78"


def test_a_file_that_is_not_a_malfunction_pt_is_a_one_line_error(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_text("not a checkpoint")
    out = tmp_path / "sev"
    cmd = [sys.executable, str(ROOT / "studies" / "severity.py"), str(bad), "--out-dir", str(out)]
    proc = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1
    assert not out.exists()  # nothing written


def test_a_team_file_plays_the_same_episodes_as_its_malfunction_pt(team, tmp_path):
    """tools/team.py keeps only what plays the team: a fraction of the file, the same greedy episodes."""
    slim = tmp_path / "teams" / "m.pt"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "team.py"), str(team), str(slim)], env=ENV, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    assert "memory" not in torch.load(slim, weights_only=True) and slim.stat().st_size < team.stat().st_size / 2
    torch.set_num_threads(1)
    played = []
    for path in (team, slim):
        policy, args, env, angles = severity.load_team(str(path))
        env.set_malfunction(["agent_2"], "lock", angles["agent_2"])
        played.append((severity.play(env, policy, args.seed, 2), angles))
    assert played[0] == played[1]
    proc = subprocess.run(  # a team file is not a malfunction.pt: it cannot be slimmed again, nor branched
        [sys.executable, str(ROOT / "tools" / "team.py"), str(slim), str(tmp_path / "again.pt")],
        env=ENV,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1
    assert not (tmp_path / "again.pt").exists()


def test_a_maddpg_team_file_keeps_its_actor(tmp_path):
    """MADDPG's team acts with its actor: the team file keeps it, and plays the malfunction.pt's episodes."""
    cmd = [sys.executable, str(ROOT / "maddpg.py"), *TINY, "--run-name", "m"]
    subprocess.run(cmd, cwd=tmp_path, env=ENV, check=True, capture_output=True)
    full, slim = tmp_path / "runs" / "m" / "malfunction.pt", tmp_path / "m.pt"
    subprocess.run([sys.executable, str(ROOT / "tools" / "team.py"), str(full), str(slim)], env=ENV, check=True)
    assert set(torch.load(slim, weights_only=True)["nets"]) == {"actor"}
    torch.set_num_threads(1)
    played = []
    for path in (full, slim):
        policy, args, env, _ = severity.load_team(str(path))
        played.append(severity.play(env, policy, args.seed, 2))
    assert played[0] == played[1]
