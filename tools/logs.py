"""A run folder's logs, as a script writes them or in the light format that results/ commits.

    python tools/logs.py pack results/ant_study/runs/*            # commit a finished run light
    python tools/logs.py unpack results/table1/runs/gridworld__vdn__1 --out /tmp/vdn1   # a plain run folder again
    python tools/logs.py tensorboard results/ant_protocol/runs --out /tmp/tb && tensorboard --logdir /tmp/tb

A script writes eval.jsonl and TensorBoard event files. The light format keeps the same numbers in a fourteenth of
the bytes (results/: 146 MB became 10.5 MB), xz-compressed (`xzcat` prints them): `eval.jsonl.xz`, the eval.jsonl
bytes; and `scalars.jsonl.xz`, the events' scalars, one line per tag, `{"tag": ..., "step": [...], "value": [...]}`
in step order, each value the shortest text that reads back to the same float32 (what TensorBoard stores), a resumed
run's superseded events dropped. What events hold beyond scalars is not kept: the wall-clock times, and the options
table, which config.json holds. Packing the same logs twice writes the same bytes, and `pack` checks that what it
wrote reads back to what the folder held before it removes eval.jsonl and the event files.

The readers here (`eval_path`, `eval_bytes`, `eval_rows`, `scalars`) take either form, and the tools and studies
read logs through them, so a report, a comparison or a table reads a committed light run as it reads a run that a
script just wrote. `unpack` writes eval.jsonl back (byte for byte) and TensorBoard events made from the scalars:
for `tensorboard --logdir`, or for a script's `--branch-from`, which reads its source's eval.jsonl. `tensorboard`
writes only the events, one sub-folder per run (for a run committed without events, Table I's: the scalars a
script logs at each evaluation, from its eval rows). Bad input: one `error:` line, exit status 2.
"""

from __future__ import annotations

import json
import lzma
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

EVAL, EVAL_XZ, SCALARS = "eval.jsonl", "eval.jsonl.xz", "scalars.jsonl.xz"
EVENTS = "events.out.tfevents.*"


@dataclass
class Args:
    command: tyro.conf.Positional[Literal["pack", "unpack", "tensorboard"]]
    """pack: eval.jsonl and the events -> eval.jsonl.xz, scalars.jsonl.xz; unpack: back (events from the scalars);
    tensorboard: only the events, for `tensorboard --logdir`"""
    folders: tyro.conf.Positional[list[Path]]
    """run folders, or folders of run folders (every sub-folder with a log)"""
    out: Path | None = None
    """unpack, tensorboard: write here (one sub-folder per run) instead of into the run folder; required for
    tensorboard"""


def eval_path(run_dir: Path) -> Path | None:
    """The folder's eval log, eval.jsonl or eval.jsonl.xz (None: neither)."""
    return next((run_dir / name for name in (EVAL, EVAL_XZ) if (run_dir / name).is_file()), None)


def read_bytes(path: Path) -> bytes:
    """A log's bytes, decompressed when its name ends in .xz."""
    return lzma.decompress(path.read_bytes()) if path.suffix == ".xz" else path.read_bytes()


def read_text(path: Path, errors: str = "strict") -> str:
    """A log's text, decompressed when its name ends in .xz."""
    return read_bytes(path).decode(errors=errors)


def eval_bytes(run_dir: Path) -> bytes:
    """The eval.jsonl a script wrote, byte for byte, from either form (b"" if the folder has none)."""
    path = eval_path(run_dir)
    return b"" if path is None else read_bytes(path)


def eval_rows(run_dir: Path) -> list[str]:
    """The eval log's lines (without their newlines); [] if the folder has none."""
    return eval_bytes(run_dir).decode().splitlines()


def event_scalars(run_dir: Path) -> dict[tuple[str, int], float]:
    """(tag, step) -> value over the folder's TensorBoard event files, read in the order they were written.

    A resumed run opens a new file that starts with a SessionLog START at its purge step P (experiment.py sets P to
    the checkpoint's step + 1): the earlier files' events after P were superseded, and are dropped; a (tag, step)
    written again replaces the earlier value. TensorBoard itself also drops the earlier events *at* P; they are
    kept here, because the scripts before commit 7bda230 set P to the checkpoint's own step, where the last episode
    before the checkpoint is logged (23 of results/' 156 folders with events would lose such events)."""
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader
    from tensorboard.compat.proto.event_pb2 import SessionLog

    values: dict[tuple[str, int], float] = {}
    for path in sorted(run_dir.glob(EVENTS), key=lambda p: (int(p.name.split(".")[3]), p.name)):  # by creation time
        for event in LegacyEventFileLoader(str(path)).Load():
            if event.HasField("session_log") and event.session_log.status == SessionLog.START:
                values = {key: v for key, v in values.items() if key[1] <= event.step}
            for value in event.summary.value if event.HasField("summary") else ():
                if value.HasField("simple_value"):  # the scalars (add_text's table is a tensor)
                    values[value.tag, event.step] = value.simple_value
    return values


def read_scalars_file(path: Path) -> dict[tuple[str, int], float]:
    """(tag, step) -> value from a scalars.jsonl.xz."""
    values = {}
    for i, line in enumerate(read_text(path).splitlines()):
        try:
            row = json.loads(line)
            values |= {
                (row["tag"], int(s)): float(np.float32(v)) for s, v in zip(row["step"], row["value"], strict=True)
            }
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path} line {i + 1} is not a tag's scalars ({e})") from None
    return values


def scalars(run_dir: Path) -> dict[tuple[str, int], float]:
    """(tag, step) -> value: from the event files, or else from scalars.jsonl.xz ({} if the folder has neither)."""
    if any(run_dir.glob(EVENTS)) or not (run_dir / SCALARS).is_file():
        return event_scalars(run_dir)
    return read_scalars_file(run_dir / SCALARS)


def compressed(data: bytes) -> bytes:
    """xz at its strongest setting; the same input always gives the same bytes."""
    return lzma.compress(data, preset=9 | lzma.PRESET_EXTREME)


def same_values(a: dict, b: dict) -> bool:
    """Equal scalars, a NaN equal to a NaN."""
    return a.keys() == b.keys() and all(a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])) for k in a)


def scalars_jsonl(values: dict[tuple[str, int], float]) -> bytes:
    """One line per tag (sorted), its steps and float32 values in step order."""
    tags = sorted({tag for tag, _ in values})
    lines = []
    for tag in tags:
        steps = sorted(step for t, step in values if t == tag)
        numbers = ", ".join(str(np.float32(values[tag, step])) for step in steps)
        lines.append(f'{{"tag": {json.dumps(tag)}, "step": {json.dumps(steps)}, "value": [{numbers}]}}')
    return "".join(line + "\n" for line in lines).encode()


def pack(run_dir: Path) -> str:
    """Write the folder's light logs, check they read back, remove the originals; what was done, in words."""
    done = []
    if (run_dir / EVAL).is_file():
        original = (run_dir / EVAL).read_bytes()
        (run_dir / EVAL_XZ).write_bytes(compressed(original))
        if read_bytes(run_dir / EVAL_XZ) != original:
            raise ValueError(f"{run_dir / EVAL_XZ} does not read back to {EVAL}")
        (run_dir / EVAL).unlink()
        done.append(f"{EVAL} {len(original)} -> {EVAL_XZ} {(run_dir / EVAL_XZ).stat().st_size} bytes")
    events = sorted(run_dir.glob(EVENTS))
    if events:
        values = event_scalars(run_dir)
        (run_dir / SCALARS).write_bytes(compressed(scalars_jsonl(values)))
        if not same_values(read_scalars_file(run_dir / SCALARS), values):
            raise ValueError(f"{run_dir / SCALARS} does not read back to the event files' scalars")
        size = sum(p.stat().st_size for p in events)
        for p in events:
            p.unlink()
        done.append(f"{len(events)} event files {size} -> {SCALARS} {(run_dir / SCALARS).stat().st_size} bytes")
    return "; ".join(done) or "nothing to pack"


def write_events(values: dict[tuple[str, int], float], out_dir: Path) -> None:
    """TensorBoard events holding these scalars (their steps and float32 values; the wall times are not kept)."""
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(out_dir))
    for tag, step in sorted(values, key=lambda k: (k[1], k[0])):
        writer.add_scalar(tag, values[tag, step], step)
    writer.close()


def unpack(run_dir: Path, out_dir: Path, events_only: bool) -> str:
    """eval.jsonl (unless events_only) and TensorBoard events in out_dir, from the light logs; what, in words."""
    done = []
    out_dir.mkdir(parents=True, exist_ok=True)
    if not events_only:
        if (run_dir / EVAL_XZ).is_file():
            (out_dir / EVAL).write_bytes(eval_bytes(run_dir))
            done.append(EVAL)
        for name in ("config.json", "summary.json", "stdout.log"):  # the rest of a run folder, where it is apart
            if out_dir.resolve() != run_dir.resolve() and (run_dir / name).is_file():
                shutil.copyfile(run_dir / name, out_dir / name)
    if (run_dir / SCALARS).is_file() and not any(run_dir.glob(EVENTS)):
        write_events(read_scalars_file(run_dir / SCALARS), out_dir)
        done.append("TensorBoard events")
    elif any(run_dir.glob(EVENTS)) and out_dir.resolve() != run_dir.resolve():
        for p in run_dir.glob(EVENTS):
            shutil.copyfile(p, out_dir / p.name)
        done.append("TensorBoard events (copied)")
    elif events_only and eval_path(run_dir):
        write_events(eval_scalars(eval_rows(run_dir)), out_dir)
        done.append("TensorBoard events of its eval log (committed without its events)")
    return ", ".join(done) or "nothing to unpack"


def eval_scalars(rows: list[str]) -> dict[tuple[str, int], float]:
    """For TensorBoard, a run committed without its events (Table I's): the scalars a script logs at an eval that
    the eval rows hold too, at the same steps: eval/team_return, eval/return_<agent>, eval/origin_distance, and
    the training return since the previous row as charts/episodic_return(_<agent>), charts/epsilon (not the losses,
    which only the events held)."""
    values = {}
    for row in map(json.loads, rows):
        if row.get("kind") != "eval":
            continue
        step = row["global_step"]
        named = {"eval/team_return": row.get("team_return"), "eval/origin_distance": row.get("origin_distance")}
        named |= {"charts/episodic_return": row.get("train_team_return"), "charts/epsilon": row.get("epsilon")}
        named |= {f"eval/return_{a}": r for a, r in row.get("returns", {}).items()}
        named |= {f"charts/episodic_return_{a}": r for a, r in row.get("train_returns", {}).items()}
        values |= {(tag, step): float(np.float32(v)) for tag, v in named.items() if isinstance(v, int | float)}
    return values


def run_folders(folders: list[Path]) -> list[Path]:
    """The run folders named, a folder of run folders standing for each of its sub-folders with a log."""
    logs = (EVAL, EVAL_XZ, SCALARS, "config.json")
    found = []
    for folder in folders:
        if not folder.is_dir():
            raise ValueError(f"{folder} is not a folder")
        if any((folder / name).is_file() for name in logs) or any(folder.glob(EVENTS)):
            found.append(folder)
        else:
            subs = [d for d in sorted(folder.iterdir()) if d.is_dir() and any((d / n).is_file() for n in logs)]
            if not subs:
                raise ValueError(f"{folder} holds no run logs (eval.jsonl, TensorBoard events or their light form)")
            found += subs
    return found


def destination(folder: Path, args: Args, several: bool) -> Path:
    """Where unpack or tensorboard writes a run's logs: the run folder itself (unpack without --out), --out (one
    run unpacked), or --out/<run name>."""
    if args.out is None:
        return folder
    return args.out / folder.name if several or args.command == "tensorboard" else args.out


def main(args: Args) -> int:
    folders = run_folders(args.folders)
    if args.command == "tensorboard" and args.out is None:
        raise ValueError("tensorboard needs --out, the folder to write the events into")
    if args.out is not None and len({f.name for f in folders}) < len(folders):
        raise ValueError("two run folders of the same name would be written into one --out sub-folder")
    for folder in folders:
        if args.command == "pack":
            print(f"{folder}: {pack(folder)}")
        else:
            out = destination(folder, args, several=len(folders) > 1)
            print(f"{folder} -> {out}: {unpack(folder, out, events_only=args.command == 'tensorboard')}")
    return 0


if __name__ == "__main__":
    import cli

    cli.run(main, Args)
