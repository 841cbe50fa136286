"""pip install . installs every top-level module of the repository, nothing else (no package named tools, nor any
of tools/ and studies/, which are scripts run from a checkout), and they import.

The modules are read off the checkout (its top-level *.py files), not off pyproject.toml, so a new module that
the packaging leaves out fails here: the built wheel is installed into a folder of its own and every module is
imported from there, in a fresh interpreter that starts elsewhere and cannot see the checkout."""

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = sorted(p.stem for p in ROOT.glob("*.py"))  # envs, relational, the four scripts, detection, experiment, ...
# Imports each module named on the command line; prints {module: file it came from} or the first failure.
IMPORT_ALL = """
import importlib, json, sys
found = {}
for name in sys.argv[1:]:
    found[name] = importlib.import_module(name).__file__
print(json.dumps(found))
"""


def test_the_installed_project_holds_and_imports_every_top_level_module_and_no_tools_package(tmp_path):
    assert {"envs", "relational", "idqn", "vdn_ca", "iqf_mqf_ca", "maddpg", "detection", "ant_env"} <= set(MODULES)
    src = tmp_path / "src"  # a copy, so the build leaves no build/ or *.egg-info in the checkout
    shutil.copytree(
        ROOT,
        src,
        ignore=shutil.ignore_patterns(
            ".git", "runs", "results", "slurm", "build", "*.egg-info", "__pycache__", ".*_cache"
        ),
    )
    wheels, target, elsewhere = tmp_path / "wheels", tmp_path / "site", tmp_path / "elsewhere"
    elsewhere.mkdir()
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    build = [*pip, "wheel", str(src), "--no-deps", "--no-build-isolation", "--no-index", "-w", str(wheels)]
    proc = subprocess.run(build, capture_output=True, text=True, timeout=300, cwd=elsewhere)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    [wheel] = wheels.glob("*.whl")
    install = [*pip, "install", "--no-deps", "--no-index", "--target", str(target), str(wheel)]
    proc = subprocess.run(install, capture_output=True, text=True, timeout=300, cwd=elsewhere)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    # Only the install folder on the path; the interpreter's own site-packages still provide the dependencies.
    env = {"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin", "MPLBACKEND": "Agg", "HOME": str(tmp_path)}
    names = MODULES
    proc = subprocess.run(
        [sys.executable, "-c", IMPORT_ALL, *names], capture_output=True, text=True, timeout=300, cwd=elsewhere, env=env
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    assert sorted(found) == sorted(names)
    outside = {name: path for name, path in found.items() if not Path(path).resolve().is_relative_to(target.resolve())}
    assert not outside, f"imported from outside the install: {outside}"
    # and nothing else: no tools/, studies/, bench/, tests/, results/
    files = {n for n in zipfile.ZipFile(wheel).namelist() if ".dist-info/" not in n}
    expected = {f"{m}.py" for m in MODULES}  # no tools/ among them: the name is taken by other distributions
    assert files == expected, f"missing: {sorted(expected - files)}, not wanted: {sorted(files - expected)}"
