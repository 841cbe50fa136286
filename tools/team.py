"""A trained Ant team cut out of a malfunction.pt: its greedy policy, options and joint angles, a few MB.

A malfunction.pt holds the whole replay memory (about 700 MB for an Ant run at episode 8000), too much to
commit, and a session's files outside git may not survive it. The team file keeps what studies/severity.py
needs (the acting network, the options, the joint angles at the branch point), so the severity map can be
measured again from a commit; branching a run still needs the full malfunction.pt.

    python tools/team.py runs/ant__mqf__4/malfunction.pt results/ant_study/teams/ant__mqf__4.pt
    python studies/severity.py results/ant_study/teams/ant__mqf__*.pt --episodes 200 --out-dir results/severity
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import torch
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import experiment  # noqa: E402
import iqf_mqf_ca  # noqa: E402
import maddpg  # noqa: E402

SCRIPTS = {"iqf_mqf_ca.py": (iqf_mqf_ca, "qf"), "maddpg.py": (maddpg, "actor")}  # and the net that acts


@dataclass
class Args:
    malfunction_pt: tyro.conf.Positional[str]
    """a malfunction.pt of iqf_mqf_ca.py or maddpg.py (--malfunction-checkpoint)"""
    out: tyro.conf.Positional[str]
    """the team file to write (an existing file is only replaced once the new one is complete)"""


def team(ckpt: dict) -> dict:
    """The parts of a malfunction.pt that play the trained team: no memory, optimizers, RNGs or target nets."""
    net = SCRIPTS[ckpt["script"]][1]
    kept = {k: ckpt[k] for k in ("args", "loop", "joint_angles")}
    return kept | {"nets": {net: ckpt["nets"][net]}}


def main(args: Args) -> None:
    path = args.malfunction_pt
    if not os.path.isfile(path):
        raise ValueError(f"no file at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)  # weights only: loading runs no code
    except Exception as e:
        raise ValueError(f"cannot read {path} as a weights-only checkpoint ({type(e).__name__})") from None
    script = ckpt.get("script") if isinstance(ckpt, dict) else None
    if script not in SCRIPTS or ckpt.get("format") != SCRIPTS[script][0].CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a checkpoint of iqf_mqf_ca.py or maddpg.py in today's format")
    if "joint_angles" not in ckpt or "memory" not in ckpt:
        raise ValueError(f"{path} is not a malfunction.pt (written by --malfunction-checkpoint)")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    experiment.save_file(args.out, ckpt["script"], ckpt["format"], team(ckpt))
    size, seed, episode = os.path.getsize(args.out) / 2**20, ckpt["args"]["seed"], ckpt["loop"]["episode"]
    print(f"wrote {args.out} ({size:.1f} MB): {script} seed {seed} at episode {episode}")


if __name__ == "__main__":
    from tools import cli  # tools/cli.py (the checkout is on sys.path: also when run in-process, as the tests do)

    cli.run(main, Args)
