"""Run training scripts over seeds (x an option grid): skip finished runs, resume interrupted ones.

    python tools/runner.py --script vdn_ca.py --seeds 1 2 3 --grid relational-graph=vdn,green_priority \\
        -- --total-episodes 20000
    python tools/runner.py --protocol gridworld --workers 2     # IDQN, VDN, CA-VDN x seeds 1-10 (a process each)
    python tools/runner.py --protocol ant --workers 2 -- --total-episodes 6000 --malfunction-episode 3000
    python tools/runner.py --protocol gridworld --dry-run       # print the commands, run nothing
    python tools/runner.py --protocol gridworld --backend slurm # write slurm/array-<time>.sbatch + commands
    python tools/runner.py --protocol gridworld --backend ray --ray-address auto   # an existing Ray cluster

Everything after "--" is passed to every training command (the scripts' own options, e.g.
"-- --total-episodes 2000"), with "{seed}" replaced by the run's seed (e.g. "-- --branch-from
runs/ant__mqf__{seed}/malfunction.pt": each seed branches from its own team); the runner's options come before
it. In the ant protocol CA-MQF branches from MQF's
runs/ant__mqf__<seed>/malfunction.pt (the two are identical until the graph switches) and starts once
that file exists. Each run gets a deterministic --run-name
(<prefix>__<label>__<seed>, e.g. gridworld__ca-vdn__3) and its stdout+stderr go to
runs/<run_name>/stdout.log (appended, so a resumed run keeps its earlier output). A run whose
runs/<run_name>/summary.json exists is complete and skipped; one with a checkpoint.pt but no summary
gets --resume. Running the same command again after an interruption therefore finishes the job.
The gridworld protocol runs every seed of a method in one process (gridworld_seeds.py: the same logs,
a job per method, its output in runs/<prefix>__<label>.log); --no-batch-seeds runs a process per seed.
The ray and slurm backends dispatch the same commands to an existing engine; both assume the
working directory is on a file system every node shares.
"""

from __future__ import annotations

import itertools
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    script: str | None = None
    """training script to run over the seeds (e.g. vdn_ca.py); give this or --protocol"""
    protocol: Literal["gridworld", "ant"] | None = None
    """named protocol: gridworld = IDQN, VDN, CA-VDN x seeds 1-10 at the scripts' default budget;
    ant = IQF, MQF, CA-MQF, MADDPG x seeds 1-3 (pass a reduced budget after --)"""
    seeds: list[int] | None = None
    """seeds to run (default: the protocol's, or 1 with --script); the ant protocol takes them in this order"""
    grid: list[str] = field(default_factory=list)
    """option grid entries "name=v1,v2" (run with --name v1, then --name v2); several entries multiply"""
    name_prefix: str | None = None
    """first part of every run name (default: the protocol's name, else the script's file name)"""
    workers: int = 1
    """runs at a time (local processes; for --backend ray, the CPUs of the local Ray it starts)"""
    backend: Literal["local", "ray", "slurm"] = "local"
    """local: worker processes here; ray: one Ray task per run; slurm: write an sbatch array script"""
    dry_run: bool = False
    """print the commands (and which runs are complete or resumed) without running anything"""
    workdir: str = "."
    """directory the scripts run in; their logs go to WORKDIR/runs/<run_name>/"""
    scripts_dir: str = str(ROOT)
    """folder holding the scripts (idqn.py, vdn_ca.py, iqf_mqf_ca.py, maddpg.py), e.g. a snapshot of them"""
    python: str = sys.executable
    """Python interpreter for the commands"""
    ray_address: str | None = None
    """Ray cluster to join ("auto": the one this machine belongs to); default: start a local Ray"""
    ray_cpus_per_run: float = 1.0
    """CPUs Ray reserves for each run"""
    slurm_dir: str = "slurm"
    """folder (inside WORKDIR) the slurm backend writes array-<time>.sbatch, commands-<time>.txt, logs/ to"""
    slurm_partition: str | None = None
    """#SBATCH --partition (default: the cluster's)"""
    slurm_time: str = "24:00:00"
    """#SBATCH --time limit per run"""
    slurm_cpus_per_task: int = 1
    """#SBATCH --cpus-per-task"""
    slurm_mem: str = "4G"
    """#SBATCH --mem per run"""
    slurm_max_parallel: int = 0
    """at most this many array tasks at once (the %N of --array); 0: no limit"""
    methods: list[str] | None = None
    """with --protocol: only these of its methods (e.g. mqf ca-mqf; default: all)"""
    batch_seeds: bool = True
    """gridworld protocol: every seed of a method in one process (gridworld_seeds.py, the same logs); off: a
    process per seed"""


# label, script, options: the methods of each named protocol
PROTOCOLS = {
    "gridworld": {
        "seeds": list(range(1, 11)),
        "runs": [
            ("idqn", "idqn.py", []),
            ("vdn", "vdn_ca.py", ["--relational-graph", "vdn"]),
            ("ca-vdn", "vdn_ca.py", ["--relational-graph", "green_priority"]),
        ],
    },
    # MQF and CA-MQF are identical until the graph switches: CA-MQF branches from MQF's malfunction.pt
    # (BRANCH:mqf), so one pre-malfunction training serves both. MQF and CA-MQF seed by seed first (the
    # paper's comparison), then IQF for every seed, then the slow MADDPG.
    "ant": {
        "seeds": [1, 2, 3],
        "seed_major": True,
        "late": ["iqf", "maddpg"],
        "runs": [
            ("mqf", "iqf_mqf_ca.py", ["--algo", "mqf", "--malfunction-checkpoint"]),
            ("ca-mqf", "iqf_mqf_ca.py", ["--algo", "ca-mqf", "--branch-from", "BRANCH:mqf"]),
            ("iqf", "iqf_mqf_ca.py", ["--algo", "iqf"]),
            ("maddpg", "maddpg.py", []),
        ],
    },
}
RESERVED = ("--seed", "--run-name", "--resume")
# Every character str.splitlines() breaks a line at. The slurm backend writes one command a line (line i = array
# index i), so a line break inside an option would split its command and make an array task run the text after it.
LINE_BREAKS = frozenset("\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029")
INTERRUPTED = 130  # exit code after Ctrl-C or SIGTERM, as a shell reports it


@dataclass
class Job:
    name: str
    cmd: list[str]
    state: str  # "fresh", "resume" or "complete"
    after: str | None = None  # the run whose malfunction.pt this one branches from
    wait_for: str | None = None  # that file, relative to the workdir: the run starts once it exists
    batch: bool = False  # gridworld_seeds.py: every seed of a method, its runs <name>__<seed>; always --resume

    @property
    def log(self) -> str:
        """Its stdout and stderr, relative to the workdir."""
        return f"runs/{self.name}.log" if self.batch else f"runs/{self.name}/stdout.log"


def parse_grid(entries: list[str]) -> list[list[tuple[str, str]]]:
    """["a=1,2", "b=x"] -> [[("a","1"),("b","x")], [("a","2"),("b","x")]]: every combination."""
    axes = []
    for entry in entries:
        key, sep, values = entry.partition("=")
        key = key.strip().lstrip("-")
        vals = [v.strip() for v in values.split(",")]
        if not sep or not key or not all(vals):
            raise ValueError(f'bad --grid entry "{entry}": expected name=value1,value2')
        if f"--{key}" in RESERVED:
            raise ValueError(f"--grid cannot vary --{key}: the runner sets it")
        axes.append([(key, v) for v in vals])
    return [list(combo) for combo in itertools.product(*axes)]


def refuse_line_breaks(args: Args, extra: list[str]) -> None:
    """ValueError if a runner option or an option passed after -- holds a line break (for every backend)."""
    given = [(f"--{k.replace('_', '-')}", v) for k, v in vars(args).items()]
    given += [("an option after --", v) for v in extra]
    for what, value in given:
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, str) and LINE_BREAKS.intersection(v):
                raise ValueError(f"{what} contains a line break: {v!r}; give each value on one line")


def run_state(run_dir: Path) -> str:
    """complete: summary.json written last; resume: a checkpoint but no summary; fresh: neither."""
    if (run_dir / "summary.json").exists():
        return "complete"
    return "resume" if (run_dir / "checkpoint.pt").exists() else "fresh"


def plan(args: Args, extra: list[str]) -> list[Job]:
    """Expand (method x grid x seed) into commands; ValueError on bad input."""
    if (args.script is None) == (args.protocol is None):
        raise ValueError("give exactly one of --script and --protocol")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    refuse_line_breaks(args, extra)
    for opt in extra:
        if opt.split("=")[0] in RESERVED:
            raise ValueError(f"{opt.split('=')[0]} after -- is set by the runner; remove it")
    if args.protocol:
        known = [label for label, _, _ in PROTOCOLS[args.protocol]["runs"]]
        unknown = sorted(set(args.methods or []) - set(known))
        if unknown:
            raise ValueError(
                f"--methods: {', '.join(unknown)} not in the {args.protocol} protocol ({', '.join(known)})"
            )
        methods = [
            (label, str(Path(args.scripts_dir) / s), opts)
            for label, s, opts in PROTOCOLS[args.protocol]["runs"]
            if args.methods is None or label in args.methods
        ]
        seeds = args.seeds or PROTOCOLS[args.protocol]["seeds"]
        prefix = args.name_prefix or args.protocol
    else:  # --scripts-dir's copy if one is given; else a file here, else this repository's
        in_dir = Path(args.scripts_dir) / args.script
        given_dir = Path(args.scripts_dir).resolve() != ROOT and in_dir.is_file()
        script = str(in_dir) if given_dir or (not Path(args.script).is_file() and in_dir.is_file()) else args.script
        methods = [(Path(args.script).stem, script, [])]
        seeds = args.seeds or [1]
        prefix = args.name_prefix or ""
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds has duplicates: {seeds}")
    for _, script, _ in methods:
        if not Path(script).is_file():
            raise ValueError(f"training script not found: {script}")
    runs_dir = Path(args.workdir) / "runs"
    jobs, names = [], set()

    def run_name(label: str, combo, seed: int) -> str:
        """<prefix>__<label>-<grid values>__<seed>: one folder inside runs/ (a value's / \\ and spaces become _)."""
        tag = "-".join([label] + [re.sub(r"[/\\\s]", "_", v) for _, v in combo])
        name = "__".join(p for p in (prefix, tag, str(seed)) if p)
        if re.search(r"[/\\\0]", name) or name in (".", ".."):
            raise ValueError(f"run name {name!r} is not one folder in runs/: no / or \\ in --name-prefix or the script")
        return name

    for (label, script, opts), combo, seed in itertools.product(methods, parse_grid(args.grid), seeds):
        grid_opts = [x for key, value in combo for x in (f"--{key}", value)]
        name = run_name(label, combo, seed)
        if name in names:
            raise ValueError(f"two runs would share the run name {name}; use distinct --grid values")
        names.add(name)
        state = run_state(runs_dir / name)
        after = next((o.split(":", 1)[1] for o in opts if o.startswith("BRANCH:")), None)
        wait_for = f"runs/{run_name(after, combo, seed)}/malfunction.pt" if after else None
        opts = [wait_for if o.startswith("BRANCH:") else o for o in opts]
        cmd = [args.python, str(Path(script).resolve()), *opts, *grid_opts, "--seed", str(seed)]
        own = [o.replace("{seed}", str(seed)) for o in extra]  # e.g. --branch-from runs/ant__mqf__{seed}/malfunction.pt
        cmd += ["--run-name", name, *own] + ["--resume"] * (state == "resume")
        jobs.append(Job(name, cmd, state, after and run_name(after, combo, seed), wait_for))
    if args.protocol == "gridworld" and args.batch_seeds:
        if any("{seed}" in o for o in extra):
            raise ValueError("{seed} after -- differs by seed: run the gridworld protocol with --no-batch-seeds")
        return batch_jobs(jobs, seeds, Path(args.scripts_dir) / "gridworld_seeds.py")
    if args.protocol and PROTOCOLS[args.protocol].get("seed_major"):
        # seeds in the order given (--seeds 6 4 5: seed 6's runs first), each seed's methods in the protocol's
        late, labels = PROTOCOLS[args.protocol]["late"], [m[0] for m in methods]
        combos = itertools.product(methods, parse_grid(args.grid), seeds)  # the order the jobs were made in
        keys = [(late.index(m) + 1 if m in late else 0, seeds.index(s), labels.index(m)) for (m, *_), _, s in combos]
        jobs = [job for _, job in sorted(zip(keys, jobs, strict=True), key=lambda pair: pair[0])]
    return jobs


def batch_jobs(jobs: list[Job], seeds: list[int], batched: Path) -> list[Job]:
    """One gridworld_seeds.py job per method and grid point in place of its per-seed jobs: complete once every
    seed is; always --resume, which continues the seeds with a checkpoint and starts those never started."""
    if not batched.is_file():
        raise ValueError(f"training script not found: {batched} (or run with --no-batch-seeds)")
    grouped = []
    for start in range(0, len(jobs), len(seeds)):
        group = jobs[start : start + len(seeds)]  # one method and grid point, seed by seed
        name = group[0].name.rsplit("__", 1)[0]
        cmd = group[0].cmd
        script, seed_at = Path(cmd[1]).stem, cmd.index("--seed")
        options = cmd[2:seed_at] + cmd[seed_at + 4 :]  # without --seed k --run-name <name>__k
        options = [o for o in options if o != "--resume"]
        seed_args = ["--seeds", *map(str, seeds), "--run-name", name]
        states = {j.state for j in group}
        state = "complete" if states == {"complete"} else "resume" if states - {"fresh"} else "fresh"
        grouped.append(Job(name, [cmd[0], str(batched), script, *options, *seed_args, "--resume"], state, batch=True))
    return grouped


_LOCK, _LIVE, _STOP = threading.Lock(), set(), threading.Event()  # the runs this process started


def start_run(cmd: list[str], cwd: str, log_path: str, where: str = "") -> subprocess.Popen | None:
    """Start one command in cwd, its stdout and stderr appended to log_path; None: its run is complete. Whether
    to --resume is decided now, as the slurm backend's tasks do: a task Ray retries after losing its node goes on
    from the run's checkpoint, and one whose run has completed meanwhile writes nothing. (No module globals
    here: Ray ships this function by value when the runner is the main script.)"""
    if "--run-name" in cmd:  # one run (a gridworld_seeds.py job has --resume always and decides seed by seed)
        run_dir = Path(cwd) / "runs" / cmd[cmd.index("--run-name") + 1]
        if (run_dir / "summary.json").exists():
            return None
        if (run_dir / "checkpoint.pt").exists() and "--resume" not in cmd:
            cmd = [*cmd, "--resume"]
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log:
        log.write(f"# runner {time.strftime('%Y-%m-%d %H:%M:%S')}{where}: {shlex.join(cmd)}\n")
        log.flush()
        return subprocess.Popen(cmd, cwd=cwd, stdout=log, stderr=subprocess.STDOUT)  # the child keeps the file


def wait_run(proc: subprocess.Popen | None) -> int:
    if proc is None:
        return 0
    try:
        return proc.wait()
    except BaseException:  # Ctrl-C, or ray.cancel() interrupting the task: take its run down with it
        proc.terminate()
        proc.wait()
        raise


def run_one(cmd: list[str], cwd: str, log_path: str) -> int:
    """The local backend's run: start_run unless the runner is stopping; its exit code."""
    with _LOCK:
        if _STOP.is_set():
            return INTERRUPTED
        proc = start_run(cmd, cwd, log_path)
        if proc is not None:
            _LIVE.add(proc)
    try:
        return wait_run(proc)
    finally:
        with _LOCK:
            _LIVE.discard(proc)


def stop_all() -> None:
    """Terminate the running runs (they resume from their last checkpoint) and start no more."""
    with _LOCK:
        _STOP.set()
        for proc in _LIVE:
            proc.terminate()


def last_line(path: Path) -> str:
    lines = path.read_text(errors="replace").strip().splitlines() if path.is_file() else []
    return lines[-1] if lines else ""


def readiness(job: Job, cwd: Path, todo_names: set[str], results: dict[str, int]) -> bool | None:
    """True: the run can start; False: its branch point is still to come; None: it never will (the run it
    branches from ended, or is not being run, without writing its malfunction.pt)."""
    if job.wait_for is None or (cwd / job.wait_for).exists():
        return True
    return False if job.after in todo_names and job.after not in results else None


def dispatch_local(todo: list[Job], args: Args) -> dict[str, int]:
    """Start the runs in order as workers free up; a branch starts once its malfunction.pt exists."""
    cwd = Path(args.workdir).resolve()
    pool = ThreadPoolExecutor(max_workers=args.workers)  # the threads only wait on the processes
    pending, running, results, names = list(todo), {}, {}, {j.name for j in todo}
    try:
        while pending or running:
            for job in list(pending):
                state = readiness(job, cwd, names, results)
                if state is None:
                    print(f"FAILED: {job.name}  [{job.wait_for} was never written]", flush=True)
                    results[job.name] = 1
                    pending.remove(job)
                elif state and len(running) < args.workers:
                    running[pool.submit(run_one, job.cmd, str(cwd), str(cwd / job.log))] = job
                    pending.remove(job)
            done, _ = wait(running, timeout=2, return_when=FIRST_COMPLETED)
            for f in done:
                job = running.pop(f)
                results[job.name] = report_done(job, f.result(), args)
        return results
    except KeyboardInterrupt:
        pool.shutdown(wait=False, cancel_futures=True)
        stop_all()
        raise
    finally:
        pool.shutdown(wait=True)


def run_on_ray_node(cmd: list[str], cwd: str, log_path: str, wait_for: str | None) -> int:
    """The Ray task: once wait_for exists (a branch's malfunction.pt), start_run, naming the node it runs on in
    the log's header (a retried task's header names its new node)."""
    import ray

    while wait_for and not (Path(cwd) / wait_for).exists():
        time.sleep(10)
    node = ray.get_runtime_context().get_node_id()[:12]
    return wait_run(start_run(cmd, cwd, log_path, f" on Ray node {node}"))


def reachable(address: str) -> None:
    """A host:port address must accept a connection within 5 s (ray.init would wait minutes, then fail)."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "://" in address:
        return  # "auto", or a ray:// client address: ray.init's own error is quick
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as e:
        raise ValueError(f"cannot reach the Ray cluster at --ray-address {address} ({e.strerror or e})") from None


def dispatch_ray(todo: list[Job], args: Args) -> dict[str, int]:
    """One Ray task per job. A task whose node is lost is retried by Ray on another node (up to 3 times), and the
    retry resumes the run from its checkpoint; a task Ray gives up on is reported failed: rerun the command."""
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs the optional extra: pip install -r requirements-ray.txt") from None
    started = not ray.is_initialized()
    if started:  # a caller that already ran ray.init() keeps its own instance
        if args.ray_address:
            reachable(args.ray_address)
        try:
            cpus = None if args.ray_address else args.workers
            ray.init(address=args.ray_address, num_cpus=cpus, include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError) as e:
            raise ValueError(f"cannot connect to the Ray cluster at --ray-address {args.ray_address}: {e}") from None
    try:
        task = ray.remote(num_cpus=args.ray_cpus_per_run, max_retries=3)(run_on_ray_node)
        cwd = str(Path(args.workdir).resolve())
        refs = {task.remote(j.cmd, cwd, str(Path(cwd) / j.log), j.wait_for): j for j in todo}
        results, pending = {}, list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                job = refs[done[0]]
                try:
                    rc = ray.get(done[0])
                except ray.exceptions.RayError as e:  # lost more often than Ray retries: the run resumes next time
                    print(f"FAILED: {job.name}  [Ray lost it: {type(e).__name__}; run the same command again]")
                    results[job.name] = 1
                    continue
                results[job.name] = report_done(job, rc, args)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref)  # raises KeyboardInterrupt inside the task, whose wait_run stops its run
            raise
        return results
    finally:
        if started:
            ray.shutdown()


def report_done(job: Job, rc: int, args: Args) -> int:
    if _STOP.is_set():  # stopped on purpose: not a failure to report
        return rc
    log = Path(args.workdir) / job.log
    print(
        f"{'done' if rc == 0 else f'FAILED (exit {rc})'}: {job.name}" + (f"  [{log}: {last_line(log)}]" if rc else ""),
        flush=True,
    )
    return rc


def main(args: Args, extra: list[str]) -> int:
    jobs = plan(args, extra)
    todo = [j for j in jobs if j.state != "complete"]
    print(
        f"{len(jobs)} {'jobs (all seeds of a method each)' if any(j.batch for j in jobs) else 'runs'}: "
        f"{len(jobs) - len(todo)} complete (skipped), {sum(j.state == 'resume' for j in jobs)} to resume, "
        f"{sum(j.state == 'fresh' for j in jobs)} to start",
        flush=True,
    )
    if args.protocol == "ant" and not extra:
        note = "the ant protocol at the scripts' default budget is days of CPU per run; pass a reduced budget after --"
        print(f"note: {note}", file=sys.stderr)
    if args.dry_run:
        for j in jobs:
            print(f"# {j.name}: complete, skipped" if j.state == "complete" else shlex.join(j.cmd))
            if j.wait_for and j.state != "complete":
                print(f"#   (starts once {j.wait_for} exists)")
        return 0
    if not todo:
        return 0
    if args.backend == "slurm":
        sys.path.insert(0, str(Path(__file__).resolve().parent))  # tools/, also when imported as tools.runner
        from runner_slurm import write_slurm

        path = write_slurm(todo, args)
        print(f"wrote {path} and its commands file ({len(todo)} runs); submit with: sbatch {path}")
        return 0
    results = (dispatch_ray if args.backend == "ray" else dispatch_local)(todo, args)
    failed = sorted(name for name, rc in results.items() if rc != 0)
    if failed:
        print(f"{len(failed)} of {len(todo)} runs failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


def split_argv(argv: list[str]) -> tuple[list[str], list[str]]:
    """The runner's own options, and everything after the first "--" (passed to every command)."""
    return (argv[: argv.index("--")], argv[argv.index("--") + 1 :]) if "--" in argv else (argv, [])


def interrupt(signum, frame):
    raise KeyboardInterrupt


if __name__ == "__main__":
    import cli  # tools/cli.py, beside this file

    own, extra = split_argv(sys.argv[1:])
    args = tyro.cli(Args, args=own)
    if not Path(args.scripts_dir).is_dir():  # else the checkout's (or the working folder's) scripts would run
        cli.fail(f"--scripts-dir {args.scripts_dir} is not a folder")
    signal.signal(signal.SIGTERM, interrupt)  # `kill` stops the runs too, not only Ctrl-C
    try:
        cli.run(lambda: main(args, extra))  # a ValueError or OSError: one `error:` line, exit 2
    except KeyboardInterrupt:
        print(
            "interrupted: the running runs were stopped; run the same command again to resume them",
            file=sys.stderr,
        )
        sys.exit(INTERRUPTED)
