"""The experiment shell of the four training scripts: everything that is not the method.

CleanRL's scripts import ``cleanrl_utils`` for what is not the algorithm; ours import this module. A script
reads top to bottom (Args, make_env, the networks, the method's functions, one flat loop) and calls it for:

    args, given = experiment.parse_args(Args)  # tyro's command line; a bad one is one `error:` line, exit 2
    with experiment.one_line_errors():  # a ValueError inside: `error: ...`, exit 2, nothing written
        run = experiment.Run(__file__, CHECKPOINT_FORMAT, args, given, default_name)  # --resume (ant_experiment.Run)
        run.start(config)  # the lock, config.json, eval.jsonl, TensorBoard, signals
    loop = run.restore(rng, nets=..., optimizers=..., memory=..., monitor=...)  # the Loop, exactly resumed
    run.log_greedy(loop, rows); run.progress(loop, text); run.checkpoint(loop, rng, **state); run.finish(...)

Checkpoints load with ``torch.load(weights_only=True)``: loading never runs code.
"""

import atexit
import contextlib
import dataclasses
import fcntl
import importlib.metadata
import importlib.util
import io
import json
import math
import os
import platform
import signal
import subprocess
import sys
import time

import numpy as np
import torch
import tyro

PACKAGES = ("torch", "numpy", "tyro", "gymnasium", "pettingzoo", "mujoco", "gymnasium-robotics")
SHELL_OPTIONS = {"resume", "run_name", "total_episodes", "checkpoint_every", "keep_checkpoint", "log_every"}
SHELL_OPTIONS |= {"save_model", "track", "wandb_project_name", "wandb_entity", "cuda", "torch_threads"}  # resumable
STOP = []  # SIGTERM or Ctrl-C appends: the run checkpoints at the end of the episode, then exits with 130


def fail(message) -> None:
    """One `error: ...` line on stderr and exit status 2."""
    print(f"error: {' '.join(str(message).replace('│', ' ').split())[:300]}", file=sys.stderr)
    sys.exit(2)


@contextlib.contextmanager
def one_line_errors():
    """Bad input (a ValueError or OSError raised inside) becomes one `error:` line and exit 2."""
    try:
        yield
    except (ValueError, OSError) as e:
        fail(e)


def parse_args(args_class):
    """tyro's command line (a parse error as one `error:` line) and the names of the options given on it."""
    boxed = io.StringIO()
    try:
        with contextlib.redirect_stderr(boxed):
            args = tyro.cli(args_class)
    except SystemExit as e:
        if e.code:
            fail(boxed.getvalue().split("\n", 1)[-1].split("──")[0] or "bad command line")
        raise
    given = {a[2:].split("=")[0].removeprefix("no-").replace("-", "_") for a in sys.argv[1:] if a[:2] == "--"}
    return args, given & set(vars(args))


def check(rules) -> None:
    """Raise ValueError with the message of the first (ok, message) rule that does not hold."""
    for ok, message in rules:
        if not ok:
            raise ValueError(message)


def positive(args, names) -> list:
    """Rules: each option is a finite number > 0."""
    return [(0 < getattr(args, k) < math.inf, f"{flag(k)} must be a finite number > 0") for k in names]


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def common_rules(args, agents, counts=()) -> list:
    """The rules of the options every script has (and of the integer options ``counts``, each >= 1)."""
    counts = ("total_episodes", "eval_every", "log_every", "hidden_size", "batch_size", "buffer_size", *counts)
    rules = [(0 <= args.seed < 2**32, "--seed must lie in [0, 2**32 - 1] (numpy's seeds)")]
    rules += [(getattr(args, k) >= 1, f"{flag(k)} must be >= 1") for k in counts]
    rules += positive(args, ("learning_rate", "huber_delta", "detection_threshold", "return_threshold"))
    rules += [
        (0 < args.malfunction_episode < args.total_episodes, "--malfunction-episode must lie in (0, --total-episodes)"),
        (args.malfunction_agent in agents, f"--malfunction-agent must be one of {', '.join(agents)}"),
        (args.buffer_size >= args.batch_size, "--buffer-size must be >= --batch-size (else nothing is learned)"),
        (0 <= args.gamma <= 1, "--gamma must be in [0, 1]"),
        (args.checkpoint_every >= 0, "--checkpoint-every must be >= 0"),
        (not args.track or importlib.util.find_spec("wandb"), "--track needs wandb (pip install wandb)"),
    ]
    return rules


def at_failure(what: str, loop, memory, optimizers: dict) -> None:
    """What the team keeps when an agent fails (--at-failure): keep: all; empty-memory: learning then waits until the
    memory again holds the warm-up's transitions (grid-world: --batch-size; Ant: --learning-starts, gathered by the
    noisy greedy policy), as in the authors' transfer script; empty-memory-and-optimizer: a fresh Adam too."""
    if what == "keep":
        return
    memory.clear()
    loop.memory_emptied_at = loop.global_step
    if what == "empty-memory-and-optimizer":
        for optimizer in optimizers.values():
            optimizer.state.clear()  # Adam makes a parameter's state anew at its next step


def provenance(script: str) -> dict:
    """The code's git commit (dirty: with uncommitted changes), Python, the platform, the CPU, the packages."""

    def git(*command):  # an argument list, never a shell string: the checkout's path may hold any character
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            out = subprocess.run(["git", "-C", folder, *command], capture_output=True, text=True, timeout=30)
            return out.stdout.strip() if out.returncode == 0 else None

    folder, info = os.path.dirname(os.path.abspath(script)), {}
    commit, dirty = git("rev-parse", "HEAD"), git("status", "--porcelain")
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for key, _, value in (line.partition(":") for line in f):
            info.setdefault(key.strip(), value.strip())  # the first core's lines
    cpu = info.get("model name", "")
    # A model name such as "AMD EPYC" can cover several generations: family/model/stepping tell them apart
    cpu_id = " ".join(f"{k} {info[k]}" for k in ("cpu family", "model", "stepping") if k in info) or None
    found = {d.name for d in importlib.metadata.distributions()}
    versions = {p: importlib.metadata.version(p) for p in PACKAGES if p in found}
    out = dict(git_commit=commit or None, git_dirty=bool(dirty) if commit else None, cpu=cpu or platform.processor())
    # The code paths the numbers went through: MKL's branch and ATen's vector width (docs/run-folder.md)
    numerics = {k: os.environ.get(k) for k in ("MKL_CBWR", "ATEN_CPU_CAPABILITY")}
    out |= {"cpu_id": cpu_id, "numerics": numerics | {"cpu_capability": torch.backends.cpu.get_cpu_capability()}}
    return out | dict(python=platform.python_version(), platform=platform.platform(), packages=versions)


@dataclasses.dataclass
class Loop:
    """The training loop's state in one place: a checkpoint holds it, so that a resumed run continues exactly."""

    episode: int = 0
    global_step: int = 0
    n_updates: int = 0
    eval_lines: int = 0  # rows written to eval.jsonl (a resumed run keeps these)
    wall_time_s: float = 0.0  # training time before this process
    phase: str = "before"  # "after" from the first malfunction on
    failed: list = dataclasses.field(default_factory=list)  # the agents that have failed (the world)
    named: list = dataclasses.field(default_factory=list)  # whom the team treats as failed (the monitor's word)
    tests: dict = dataclasses.field(default_factory=dict)  # the greedy "test" rows, by phase
    window: list = dataclasses.field(default_factory=list)  # the training returns since the last eval row
    window_loss: float = 0.0  # grid-world: the TD losses of those episodes' last updates, summed
    epsilon_origin: int = 0  # grid-world: the episode epsilon's decay (re)started at
    lock_angles: list | None = None  # Ant: where locked legs are held (ant_env.py), to fail them again on resume
    memory_emptied_at: int = 0  # Ant: the global step the replay memory was last emptied at (--at-failure)


def load_checkpoint(path: str, script: str, fmt: int, needs=("args", "loop", "rng", "memory")) -> dict:
    """A file of this script and format (weights-only: loading never runs code) holding the keys ``needs``."""
    if not os.path.isfile(path):
        raise ValueError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"cannot read {path} as a weights-only checkpoint ({type(e).__name__})") from None
    found = (ckpt.get("script", "an unknown script"), ckpt.get("format")) if isinstance(ckpt, dict) else ("?", None)
    if found != (script, fmt):
        raise ValueError(f"{path} is from {found[0]} format {found[1]}, not {script} format {fmt}")
    missing = [k for k in needs if k not in ckpt]
    if missing == ["joint_angles"]:
        raise ValueError(f"{path} is a checkpoint, not a malfunction.pt (written by --malfunction-checkpoint)")
    if missing:
        what = "a model.pt (a greedy policy)" if "nets" in ckpt and "loop" not in ckpt else "incomplete"
        raise ValueError(f"{path} is {what}, not a training checkpoint: it lacks {', '.join(missing)}")
    return ckpt


def save_file(path: str, script: str, fmt: int, content: dict) -> None:
    torch.save({"script": script, "format": fmt} | content, path + ".tmp")
    os.replace(path + ".tmp", path)  # atomic: an interrupted save leaves the previous file intact


def take_lock(run_dir: str):
    """One writer per run folder: a POSIX lock on runs/<run>/lock (which holds the pid), freed when the process
    ends however it ends, so the lock of a dead process never blocks; the file is removed at a normal exit."""
    os.makedirs(run_dir, exist_ok=True)
    lock = open(os.path.join(run_dir, "lock"), "a+")
    try:
        fcntl.lockf(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        raise ValueError(f"{run_dir} is in use by process {open(lock.name).read() or '?'}") from None
    os.ftruncate(lock.fileno(), 0)
    os.write(lock.fileno(), str(os.getpid()).encode())
    atexit.register(lambda path=lock.name: os.path.exists(path) and os.remove(path))  # the OS frees the lock
    return lock  # keep it referenced: closing the file frees the lock


def verdict(loop, args) -> str:
    """The outcome in one line: who failed, the greedy test before the failure and the last (Ant: the distance)."""
    before, end = loop.tests.get("before", {}), loop.tests.get("after", {})
    who = " + ".join(loop.failed) or "nobody"
    line = f"{who} failed ({args.malfunction_mode}) from episode {args.malfunction_episode}"
    key, form = ("origin_distance", "{:.2f} m") if "origin_distance" in end else ("team_return", "{:+.0f}")
    then, now = (form.format(test.get(key, math.nan)) for test in (before, end))
    line += f"; {'distance' if key == 'origin_distance' else 'greedy team return'} {then} before, {now} at the end"
    for agent in loop.failed if "consumed" in end else []:  # the grid-world
        line += f"; {agent} {'reached' if end['consumed'][agent] else 'did not reach'} a resource"
    return line


class Run:
    """A run folder runs/<name>/ and its files: lock, config.json, eval.jsonl (one JSON row per greedy
    evaluation, test or alarm), TensorBoard events, checkpoint.pt, model.pt, summary.json. A fresh run, or
    --resume; the Ant scripts' ant_experiment.Run adds --branch-from."""

    def __init__(self, script, fmt, args, given, default_name):
        name = args.run_name
        plain = name is None or (name not in ("", ".", "..") and os.path.basename(name) == name and "\\" not in name)
        check([(plain, f"--run-name must be a plain folder name inside runs/, got {name!r}")])
        check([(name is None or name.isprintable(), f"--run-name must not hold control characters, got {name!r}")])
        check([(args.run_name or not args.resume, "--resume needs --run-name")])
        self.script, self.path, self.format = os.path.basename(script), os.path.abspath(script), fmt
        self.name = args.run_name or default_name
        self.dir = os.path.join("runs", self.name)
        self.checkpoint_path, self.eval_path = f"{self.dir}/checkpoint.pt", f"{self.dir}/eval.jsonl"
        self.saved, self.source_dir = None, self.dir
        if args.resume:
            self.saved, args = self.load(self.checkpoint_path, args, given, SHELL_OPTIONS)
            episode, length = self.saved["loop"]["episode"], self.length()
            check([(args.total_episodes > episode, f"--total-episodes must be above the checkpoint's {episode}")])
            shorter = f"--total-episodes {args.total_episodes} would cut the run's {length} episodes short"
            check([(args.total_episodes >= length, shorter + " (a resume may only extend a run)")])
        elif any(os.path.exists(os.path.join(self.dir, f)) for f in ("checkpoint.pt", "summary.json")):
            raise ValueError(f"{self.dir} already holds a run (continue it with --resume, or use another --run-name)")
        self.args = args
        self.eval_rows = self.kept_rows() if self.saved else []

    def length(self) -> int:
        """The run's episodes: its checkpoint's, or its summary.json's (a finished run may have been extended
        since the checkpoint it kept)."""
        with contextlib.suppress(OSError), open(os.path.join(self.dir, "summary.json")) as f:
            return max(json.load(f)["total_episodes"], self.saved["args"]["total_episodes"])
        return self.saved["args"]["total_episodes"]

    def kept_rows(self) -> list[str]:
        """The rows of the saved run's eval.jsonl that its checkpoint counted (later rows are redone)."""
        with open(os.path.join(self.source_dir, "eval.jsonl")) as f:
            rows = f.readlines()[: self.saved["loop"]["eval_lines"]]
        if len(rows) < self.saved["loop"]["eval_lines"]:
            raise ValueError(f"{self.source_dir}/eval.jsonl has fewer rows than its checkpoint recorded")
        return rows

    def load(self, path, args, given, may_change, needs=("args", "loop", "rng", "memory")):
        """The checkpoint at path and the run's options: the saved ones, but for those given that may change."""
        ckpt = load_checkpoint(path, self.script, self.format, needs)
        saved = ckpt["args"]
        differ = sorted(k for k in given - may_change if getattr(args, k) != saved.get(k))
        if differ:
            changes = (f"{flag(k)} {getattr(args, k)} (saved: {saved.get(k)})" for k in differ)
            raise ValueError(f"{path} was written with other options: " + ", ".join(changes))
        return ckpt, type(args)(**saved | {k: getattr(args, k) for k in given})

    def start(self, config: dict) -> None:
        """The lock, config.json (a fresh run's) and eval.jsonl (open_folder); TensorBoard, W&B, signals (open_logs)."""
        self.open_folder(config)
        self.open_logs()

    def open_folder(self, config: dict) -> None:
        self.lock = take_lock(self.dir)
        if not self.args.resume:
            config = dataclasses.asdict(self.args) | config | {"script": self.script, "run_name": self.name}
            with open(os.path.join(self.dir, "config.json"), "w") as f:
                json.dump(config | {"provenance": provenance(self.path)}, f, indent=2)
        with open(self.eval_path + ".tmp", "w") as f:
            f.writelines(self.eval_rows)  # a fresh start never builds on a stale log
        os.replace(self.eval_path + ".tmp", self.eval_path)

    def open_logs(self) -> None:
        args, step = self.args, self.saved["loop"]["global_step"] if self.saved else None
        if args.track:
            import wandb

            project, entity = args.wandb_project_name, args.wandb_entity
            options = dict(sync_tensorboard=True, config=vars(args), id=self.name, resume="allow", save_code=True)
            wandb.init(project=project, entity=entity, name=self.name, **options)
        from torch.utils.tensorboard import SummaryWriter

        # Everything up to the checkpoint's step was written before the checkpoint; later events are redone.
        self.writer = SummaryWriter(self.dir, purge_step=None if step is None else step + 1)
        table = "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
        self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
        print(f"run folder: {self.dir}", flush=True)
        for sig in (signal.SIGTERM, signal.SIGINT):  # stop cleanly: checkpoint at the episode's end, then exit
            signal.signal(sig, lambda signum, frame: STOP.append(signum))
        self.start_time = time.time()

    def restore(self, rng: np.random.Generator, **state) -> Loop:
        """The loop state, the RNGs and every object's state from the checkpoint; a fresh run's new loop state."""
        self.start_step = self.start_episode = 0
        if self.saved is None:
            return Loop()
        self.load_state(rng, **state)
        loop = Loop(**self.saved["loop"])
        self.start_step, self.start_episode = loop.global_step, loop.episode
        return loop

    def load_state(self, rng: np.random.Generator, **state) -> None:
        """Every object's state (e.g. nets={"qf": qf, ...}, memory=memory) and the RNGs, from the checkpoint."""
        for key, objects in state.items():
            for name, obj in objects.items() if isinstance(objects, dict) else [(None, objects)]:
                obj.load_state_dict(self.saved[key] if name is None else self.saved[key][name])
        rng.bit_generator.state = self.saved["rng"]["numpy"]
        torch.set_rng_state(self.saved["rng"]["torch"])
        if torch.cuda.is_available() and self.saved["rng"]["cuda"] is not None:
            torch.cuda.set_rng_state_all(self.saved["rng"]["cuda"])

    def wall_time(self, loop) -> float:
        return loop.wall_time_s + time.time() - self.start_time

    def log_rows(self, loop, rows) -> None:
        """Append rows to eval.jsonl; loop.eval_lines counts them (a resume keeps that many)."""
        with open(self.eval_path, "a") as f:
            f.writelines(json.dumps(row) + "\n" for row in rows)
        loop.eval_lines += len(rows)

    def log_greedy(self, loop, rows) -> None:
        """Log the greedy rows of an episode's end: an "eval" row's team return (and Ant distance) also goes to
        TensorBoard, a "test" row is kept for the summary."""
        self.log_rows(loop, rows)
        for row in rows:
            if row["kind"] == "test":
                loop.tests[loop.phase] = row
            else:
                keys = [k for k in ("team_return", "origin_distance") if k in row]
                self.scalars({f"eval/{k}": row[k] for k in keys}, loop.global_step)

    def log_alarm(self, loop, alarm: dict) -> None:
        """A detector's alarm: a row of eval.jsonl, a TensorBoard scalar and a line on stdout."""
        self.log_rows(loop, [{"kind": "alarm", "phase": loop.phase} | alarm])
        self.scalars({"detection/alarm_episode": loop.episode}, loop.global_step)
        print(f"episode {loop.episode}: the detector names {alarm['agent']}", flush=True)

    def scalars(self, values: dict, step: int) -> None:
        for tag, value in values.items():
            self.writer.add_scalar(tag, value, step)

    def progress(self, loop, text: str) -> None:
        """Every --log-every episodes and at the end: episodes/s, steps/s, the script's text, the time left."""
        if loop.episode % self.args.log_every and loop.episode != self.args.total_episodes:
            return
        elapsed = max(time.time() - self.start_time, 1e-9)
        rate, sps = (loop.episode - self.start_episode) / elapsed, (loop.global_step - self.start_step) / elapsed
        eta = (self.args.total_episodes - loop.episode) / max(rate, 1e-9)
        self.writer.add_scalar("charts/SPS", int(sps), loop.global_step)
        episodes = f"episode {loop.episode}/{self.args.total_episodes}"
        speed = f"{rate:.2f} episodes/s | {sps:.0f} steps/s"
        print(f"{self.name}: {episodes} | {speed} | {text} | ETA {eta / 60:.1f} min", flush=True)

    def save(self, name: str, loop, rng: np.random.Generator, extra=None, **state) -> None:
        """Everything a resumed run needs: options, loop state, RNGs, every object's state (and extra)."""
        self.writer.flush()  # the events up to this step are kept by a resume
        rngs = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}
        rngs["cuda"] = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
        content = {
            k: {n: o.state_dict() for n, o in v.items()} if isinstance(v, dict) else v.state_dict()
            for k, v in state.items()
        }
        content |= {"args": dataclasses.asdict(self.args), "rng": rngs}
        content["loop"] = dataclasses.asdict(dataclasses.replace(loop, wall_time_s=self.wall_time(loop)))
        save_file(os.path.join(self.dir, name), self.script, self.format, content | (extra or {}))

    def checkpoint(self, loop, rng: np.random.Generator, stop=None, **state) -> None:
        """At an episode's end: checkpoint.pt every --checkpoint-every episodes and after SIGTERM or Ctrl-C,
        which then exit with 130 (rerun with --resume to continue). stop: whether to stop, decided by the
        caller, who then exits itself (gridworld_seeds.py reads STOP once per round, so every seed saves)."""
        args, asked = self.args, bool(STOP) if stop is None else stop
        stopping = asked and loop.episode < args.total_episodes
        due = args.checkpoint_every and loop.episode % args.checkpoint_every == 0 and loop.episode < args.total_episodes
        if stopping or due:
            self.save("checkpoint.pt", loop, rng, **state)
        if stopping:
            print(f"stopped at episode {loop.episode}; checkpoint written; continue: --resume --run-name {self.name}")
        if stopping and stop is None:
            sys.exit(130)

    def finish(self, loop, method: str, env_id: str, model: dict) -> None:
        """model.pt (with --save-model), summary.json (the run is complete), and the checkpoint removed."""
        if self.args.save_model:  # the greedy policy and what tools/replay.py needs to play it
            model |= {"method": method, "episode": loop.episode, "malfunction": loop.phase != "before"}
            model = {"args": dataclasses.asdict(self.args)} | model
            save_file(os.path.join(self.dir, "model.pt"), self.script, self.format, model)
        summary = dict(method=method, env_id=env_id, seed=self.args.seed, **loop.tests)
        summary |= {"total_episodes": self.args.total_episodes, "malfunction_episode": self.args.malfunction_episode}
        summary |= {"wall_time_s": self.wall_time(loop), "global_step": loop.global_step, "n_updates": loop.n_updates}
        summary |= {"failed": loop.failed, "verdict": verdict(loop, self.args)}
        with open(os.path.join(self.dir, "summary.json"), "w") as f:
            json.dump(summary, f, indent=2)
        print(f"{self.name}: verdict: {summary['verdict']}", flush=True)
        if not self.args.keep_checkpoint and os.path.exists(self.checkpoint_path):
            os.remove(self.checkpoint_path)  # the run is complete: its checkpoint only held the way there
        self.writer.close()
