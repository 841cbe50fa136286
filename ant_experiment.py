"""The Ant scripts' part of the experiment shell: the rules of their shared options, and --branch-from, a run
that starts from another run's training up to its malfunction (its malfunction.pt, written by
--malfunction-checkpoint) or from a team file (tools/team.py).

    experiment.check(ant_experiment.ant_rules(args, env.agents, counts) + rules)  # as experiment.common_rules
    run = ant_experiment.Run(__file__, CHECKPOINT_FORMAT, args, given, default_name, BRANCHABLE)  # experiment.Run
    run.save_branch_point(loop, rng, env, **state)  # malfunction.pt, just before the leg fails
"""

import math
import os

import experiment

# Besides experiment.SHELL_OPTIONS and the script's own, what a branch of a trained team may change
BRANCHABLE = {"malfunction_agent", "malfunction_mode", "malfunction_strength", "later_malfunctions", "exp_name"}
BRANCHABLE |= {"malfunction_checkpoint", "detection", "detection_threshold", "return_threshold", "branch_from"}
BRANCHABLE |= {"at_failure"}
TEAM_FILE = ("args", "loop", "nets", "joint_angles")  # what a branch point holds at least: tools/team.py's file


def ant_rules(args, agents, counts=()) -> list:
    """experiment.common_rules and those of the options both Ant scripts have (and of the integer options
    ``counts``, each >= 1)."""
    counts = ("train_frequency", "eval_episodes", "test_episodes", "torch_threads", *counts)
    rules = experiment.common_rules(args, agents, counts)
    rules += [(0 < args.tau <= 1, "--tau must lie in (0, 1]")]
    noise = args.exploration_noise
    rules += [(math.isfinite(noise) and noise >= 0, "--exploration-noise must be a finite number >= 0")]
    strength, mode = args.malfunction_strength, args.malfunction_mode
    rules += [(strength is None or mode in ("weak", "noisy"), "--malfunction-strength applies to weak and noisy only")]
    ok = strength is None or (0 <= strength <= 1 if mode == "weak" else 0 < strength < math.inf)
    rules += [(ok, "--malfunction-strength must lie in [0, 1] for weak, be a finite number > 0 for noisy")]
    return rules


def copy_events_until(source_dir: str, run_dir: str, last_step: int) -> None:
    """A branch shows the curves of the run it branched from up to the branch point, not beyond: copy the
    source's TensorBoard events with step <= last_step."""
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader
    from tensorboard.summary.writer.event_file_writer import EventFileWriter

    for name in sorted(os.listdir(source_dir)):
        if name.startswith("events.out.tfevents."):
            writer = EventFileWriter(run_dir, filename_suffix=".branch")
            for event in LegacyEventFileLoader(os.path.join(source_dir, name)).Load():  # as written, not as tensors
                if event.step <= last_step and not event.HasField("file_version"):
                    writer.add_event(event)
            writer.close()


class Run(experiment.Run):
    """experiment.Run with --branch-from: a fresh run (not --resume) that starts where its source's malfunction.pt
    or team file stood, with the source's options but for those of this command that may change (BRANCHABLE and
    the script's ``branchable``), the source's eval.jsonl rows and TensorBoard events up to that point, and the
    leg failing now."""

    def __init__(self, script, fmt, args, given, default_name, branchable=()):
        super().__init__(script, fmt, args, given, default_name)
        self.branched = self.team = False
        if args.resume or not args.branch_from:
            return
        may_change = experiment.SHELL_OPTIONS | BRANCHABLE | set(branchable)
        # --resume and --run-name describe this command, not the source's: a source resumed before its
        # malfunction saved resume=True, and a branch that kept it would write no config.json
        this_command = given | {"resume", "run_name"}
        self.saved, self.args = self.load(args.branch_from, args, this_command, may_change, TEAM_FILE)
        self.branched, self.source_dir = True, os.path.dirname(args.branch_from)
        self.team = not any(k in self.saved for k in ("memory", "optimizers", "rng"))  # tools/team.py's file
        missing = [k for k in ("rng", "memory") if k not in self.saved and "optimizers" in self.saved]
        experiment.check([(not missing, f"{args.branch_from} is incomplete: it lacks {', '.join(missing)}")])
        needs = "empty-memory-and-optimizer"
        fresh = not self.team or self.args.at_failure == needs
        message = f"{args.branch_from} is a team file (no memory or optimizer): it needs --at-failure {needs}"
        experiment.check([(fresh, message)])
        same_rate = self.team or self.args.learning_rate == self.saved["args"]["learning_rate"]
        message = "--learning-rate may change on a branch from a team file only (a malfunction.pt's Adam keeps its own)"
        experiment.check([(same_rate, message)])
        self.eval_rows = self.kept_rows()

    def start(self, config: dict) -> None:
        self.open_folder(config)
        if self.branched:  # before TensorBoard's writer opens: its purge keeps these, the source's, events
            copy_events_until(self.source_dir, self.dir, self.saved["loop"]["global_step"])
        self.open_logs()

    def load_state(self, rng, **state) -> None:
        """A team file holds the acting network only: the target starts as it, the rest afresh (the memory
        empty, Adam new, the RNGs seeded by --seed)."""
        if not self.team:
            return super().load_state(rng, **state)
        (acting,) = self.saved["nets"].values()
        for net in state["nets"].values():
            net.load_state_dict(acting)

    def restore(self, rng, **state) -> experiment.Loop:
        loop = super().restore(rng, **state)
        if self.branched:  # malfunction.pt was written just before the leg failed: it fails now, where it stood
            loop.phase = "after"
            loop.failed = [self.args.malfunction_agent]
            loop.lock_angles = self.saved["joint_angles"][self.args.malfunction_agent]
        return loop

    def save_branch_point(self, loop, rng, env, **state) -> None:
        """malfunction.pt, just before the leg fails: every agent's joint angles, so that a branch may lock any."""
        joint_angles = {a: None if (v := env.joint_angles(a)) is None else v.tolist() for a in env.agents}
        self.save("malfunction.pt", loop, rng, {"joint_angles": joint_angles}, **state)
