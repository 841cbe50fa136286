"""Each world in its own rooms (issue 50): what a grid-world script imports from this repository holds nothing of
the Ant and stays short, the Ant's names are still reachable from envs, and no Python file hides a long line."""

import json
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ANT_MODULES = {"ant_env", "ant_detection", "ant_buffers", "ant_experiment"}
# In a fresh interpreter: import one module, then report this repository's modules it holds (with their line
# counts) and which of mujoco and gymnasium_robotics came with them.
CLOSURE = """
import importlib, json, os, sys
root = os.path.abspath(sys.argv[1])
importlib.import_module(sys.argv[2])
lines = {}
for name, module in list(sys.modules.items()):
    path = getattr(module, "__file__", None)
    if path and os.path.isabs(path) and os.path.abspath(path).startswith(root + os.sep):
        with open(path) as f:
            lines[name] = len(f.read().splitlines())
ant = [m for m in ("mujoco", "gymnasium_robotics") if m in sys.modules]
print(json.dumps({"lines": lines, "ant": ant}))
"""


def closure(module: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", CLOSURE, ROOT, module], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("script", ["idqn", "vdn_ca"])
def test_a_grid_world_script_and_what_it_imports_come_to_at_most_1700_lines_without_the_ant(script):
    """Copying a grid-world script into another project takes it and the modules it imports from here: at most
    1,700 lines in all (2,708 before the Ant moved out), none of them the Ant's, and neither mujoco nor
    gymnasium_robotics gets imported."""
    found = closure(script)
    assert script in found["lines"] and "envs" in found["lines"]
    assert not ANT_MODULES & set(found["lines"]), found["lines"]
    assert found["ant"] == []
    assert sum(found["lines"].values()) <= 1700, found["lines"]


def test_envs_still_names_the_ant_and_imports_it_only_when_asked():
    """`import envs` stays light; envs.make_ant, `from envs import ant_team_v0` and the other Ant names of the
    design card are ant_env.py's, imported on first use; a name neither world has is an AttributeError."""
    probe = """
import sys
import envs
before = "ant_env" in sys.modules or "mujoco" in sys.modules
from envs import ant_team_v0, make_ant
import ant_env
assert make_ant is ant_env.make_ant and ant_team_v0 is ant_env.ant_team_v0 and envs.MaMuJoCoTeam is ant_env.MaMuJoCoTeam
assert envs.evaluate_team is ant_env.evaluate_team and envs.ant_parallel_env is ant_env.ant_parallel_env
try:
    envs.no_such_name
except AttributeError as e:
    assert "no_such_name" in str(e)
else:
    raise AssertionError("envs.no_such_name did not raise")
print(before, "mujoco" in sys.modules)
"""
    proc = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == ["False", "False"]  # not even ant_env's import brings mujoco: making an env does


def python_files() -> list[str]:
    """The repository's .py files: the tracked ones and the untracked ones git does not ignore."""
    proc = subprocess.run(
        ["git", "-C", ROOT, "ls-files", "-co", "--exclude-standard", "*.py"], capture_output=True, text=True
    )
    if proc.returncode != 0:
        pytest.skip("not a git checkout: the .py files to read are git's")
    return sorted(p for p in proc.stdout.splitlines() if os.path.isfile(os.path.join(ROOT, p)))


DIRECTIVE = re.compile("#" + r"\s*fmt:\s*(skip|off)")  # the formatter's skip comments (spelt so as not to be one)


def test_no_python_file_has_a_fmt_skip_or_a_line_over_120_characters():
    """Issue 50: 94 fmt-skip comments in tools/, tests/ and bench/ kept lines over 120 characters away from the
    formatter; none may remain in any .py file, nor a line over 120 characters."""
    files = python_files()
    assert "envs.py" in files and any(f.startswith("tests/") for f in files)
    found = []
    for name in files:
        with open(os.path.join(ROOT, name), encoding="utf-8") as f:
            for n, line in enumerate(f.read().splitlines(), 1):
                if DIRECTIVE.search(line) or len(line) > 120:
                    found.append(f"{name}:{n}")
    assert found == []
