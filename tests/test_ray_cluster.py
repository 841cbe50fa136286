"""tools/runner.py --backend ray on a real two-node Ray cluster on this machine (ray.cluster_utils.Cluster: a head
and a worker node of 1 CPU each, on the loopback address): the grid-world protocol (VDN and CA-VDN, 2 seeds
batched, 200 episodes) writes the local backend's logs byte for byte, and still does when the worker node is lost
in mid-run (Ray retries its task on the head, which resumes the run from its checkpoint).

CI installs requirements-ray.txt, so there these tests run (CI=true makes a missing ray a failure, not a skip).
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if os.environ.get("CI"):
    import ray  # CI must run these tests: a missing ray fails them
else:
    ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

SEEDS = ["--seeds", "1", "2"]
BUDGET = ["--total-episodes", "200", "--malfunction-episode", "100", "--checkpoint-every", "50", "--log-every", "50"]
RUNS = [f"p__{method}__{seed}" for method in ("vdn", "ca-vdn") for seed in (1, 2)]


def runner(workdir, *options) -> list[str]:
    own = ["--protocol", "gridworld", "--methods", "vdn", "ca-vdn", *SEEDS, "--name-prefix", "p", *options]
    return [sys.executable, str(ROOT / "tools" / "runner.py"), *own, "--workdir", str(workdir), "--", *BUDGET]


def eval_logs(workdir) -> dict[str, bytes]:
    return {name: (Path(workdir) / "runs" / name / "eval.jsonl").read_bytes() for name in RUNS}


def nodes_in_log(workdir, job: str) -> list[str]:
    """The Ray node of each start of a job, from the runner's header lines in its log."""
    lines = (Path(workdir) / "runs" / f"{job}.log").read_text().splitlines()
    return [line.split(" on Ray node ")[1].split(":")[0] for line in lines if " on Ray node " in line]


@pytest.fixture(scope="module")
def local_logs(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("local")
    proc = subprocess.run(runner(workdir, "--workers", "2"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return eval_logs(workdir)


@pytest.fixture
def cluster(monkeypatch):
    # Ray runs its workers at niceness 15 by default: beside other work on the machine, the runs would crawl
    monkeypatch.setenv("RAY_worker_niceness", "0")
    started = time.time()
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    worker = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    assert time.time() - started < 120
    yield cluster, worker
    cluster.shutdown()


def test_a_two_node_cluster_writes_the_local_backends_logs(cluster, local_logs, tmp_path):
    cluster, worker = cluster
    assert cluster.address.startswith("127.0.0.1:")  # on this machine only
    cmd = runner(tmp_path, "--backend", "ray", "--ray-address", cluster.address)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert eval_logs(tmp_path) == local_logs
    where = [nodes_in_log(tmp_path, job) for job in ("p__vdn", "p__ca-vdn")]
    assert sorted(len(w) for w in where) == [1, 1] and where[0] != where[1]  # one job on each node


def test_a_lost_node_s_run_is_retried_by_ray_and_resumes_to_the_same_logs(cluster, local_logs, tmp_path):
    """remove_node kills the worker node (and the training process of its task) once every run has a checkpoint;
    Ray retries that task on the head, where it resumes from the checkpoint: the logs equal the uninterrupted
    ones, and the retry writes nothing twice (eval.jsonl equal, not longer)."""
    cluster, worker = cluster
    proc = subprocess.Popen(
        runner(tmp_path, "--backend", "ray", "--ray-address", cluster.address),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    runs = [tmp_path / "runs" / name for name in RUNS]
    deadline = time.time() + 300
    while not all((r / "checkpoint.pt").exists() for r in runs) and time.time() < deadline:
        assert proc.poll() is None, proc.stdout.read()[-3000:]
        time.sleep(0.1)
    assert not any((r / "summary.json").exists() for r in runs), "a run finished before the node could be lost"
    cluster.remove_node(worker)
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out[-3000:]
    assert eval_logs(tmp_path) == local_logs
    where = {job: nodes_in_log(tmp_path, job) for job in ("p__vdn", "p__ca-vdn")}
    lost = [job for job, nodes in where.items() if nodes[0] == worker.node_id[:12]]
    assert len(lost) == 1 and len(where[lost[0]]) == 2 and where[lost[0]][1] != worker.node_id[:12], where
    retried = (tmp_path / "runs" / f"{lost[0]}.log").read_text().split(" on Ray node ")[2]
    assert "episode 50/200" not in retried  # the retry went on from a checkpoint (at 50 or later), not from 0


def test_an_unreachable_ray_address_is_a_one_line_error_naming_it(tmp_path):
    started = time.time()
    cmd = runner(tmp_path, "--backend", "ray", "--ray-address", "127.0.0.1:1")  # nothing listens on port 1
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and time.time() - started < 60
    assert proc.stderr.startswith("error: ") and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "127.0.0.1:1" in proc.stderr
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_without_ray_the_runner_names_the_file_to_install(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT))
    from tools import runner as runner_module

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    args = runner_module.Args(script="vdn_ca.py", workdir=str(tmp_path), backend="ray")
    with pytest.raises(ValueError, match="pip install -r requirements-ray.txt"):
        runner_module.main(args, ["--total-episodes", "3"])
