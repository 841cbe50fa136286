"""tools/runner.py's slurm backend: an sbatch array script, one training run per array index.

Every value is shell-quoted, each task decides at its start whether to --resume, and the array asks for SIGTERM
five minutes before its time limit and --requeue, so a preempted or timed-out task continues from its checkpoint.
"""

import shlex
import time
from pathlib import Path


def write_slurm(todo: list, args) -> Path:
    """Write <slurm_dir>/commands-<time>.txt (line i = array index i) and array-<time>.sbatch.

    Each write gets new names, so an array still queued keeps the commands it was submitted with.
    """
    workdir = Path(args.workdir).resolve()
    out = workdir / args.slurm_dir
    (out / "logs").mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    while (out / f"commands-{stamp}.txt").exists():
        stamp += "x"
    commands = out / f"commands-{stamp}.txt"
    lines = []
    for j in todo:
        # Every value is quoted; whether to --resume is decided when the task starts, so a requeued
        # (preempted) task continues from its checkpoint. A branch waits for its malfunction.pt.
        run_dir = shlex.quote(f"runs/{j.name}")
        if j.batch:  # gridworld_seeds.py --resume decides seed by seed
            line = f"mkdir -p runs && {shlex.join(j.cmd)}"
        else:
            cmd = shlex.join([c for c in j.cmd if c != "--resume"])
            line = f"mkdir -p {run_dir} && {cmd} $([ -f {run_dir}/checkpoint.pt ] && echo --resume)"
        line += f" >> {shlex.quote(j.log)} 2>&1"
        wait = f"until [ -f {shlex.quote(j.wait_for)} ]; do sleep 60; done && " if j.wait_for else ""
        lines.append(wait + line)
    commands.write_text("\n".join(lines) + "\n")
    limit = f"%{args.slurm_max_parallel}" if args.slurm_max_parallel > 0 else ""
    directives = [
        f"--job-name=ca-{args.name_prefix or args.protocol or Path(args.script).stem}",
        f"--array=1-{len(todo)}{limit}",
        f"--cpus-per-task={args.slurm_cpus_per_task}",
        f"--mem={args.slurm_mem}",
        f"--time={args.slurm_time}",
        f"--output={out}/logs/%A_%a.out",
        # SIGTERM 5 min before the time limit (the scripts stop cleanly), then requeue: the task reruns
        # its line, which resumes from the run's checkpoint.
        "--signal=TERM@300",
        "--requeue",
        "--open-mode=append",
    ] + ([f"--partition={args.slurm_partition}"] if args.slurm_partition else [])
    directives = [shlex.quote(d) for d in directives]
    script = "\n".join(
        ["#!/bin/bash"]
        + [f"#SBATCH {d}" for d in directives]
        + [
            f"# One training run per array index: line $SLURM_ARRAY_TASK_ID of {commands.name}.",
            "# After an interruption, run the same tools/runner.py command again: it writes a new array",
            "# of only the unfinished runs, with --resume for those that have a checkpoint.",
            "set -euo pipefail",
            f"cd {shlex.quote(str(workdir))}",
            f'eval "$(sed -n "${{SLURM_ARRAY_TASK_ID}}p" {shlex.quote(str(commands))})"',
        ]
    )
    (out / f"array-{stamp}.sbatch").write_text(script + "\n")
    return out / f"array-{stamp}.sbatch"
