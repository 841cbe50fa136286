"""pip install . installs envs, relational, the four scripts' modules and tools/, and nothing else."""

import glob
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_holds_the_modules_and_tools_only(tmp_path):
    src = tmp_path / "src"  # a copy, so the build leaves no build/ folder in the checkout
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", "runs", "results", "*.egg-info", "build"))
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "wheel",
        str(src),
        "--no-deps",
        "--no-build-isolation",
        "-w",
        str(tmp_path),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    [wheel] = glob.glob(str(tmp_path / "*.whl"))
    files = {n for n in zipfile.ZipFile(wheel).namelist() if ".dist-info/" not in n}
    modules = {"envs.py", "relational.py", "idqn.py", "vdn_ca.py", "iqf_mqf_ca.py", "maddpg.py"}
    tools = {f"tools/{p.name}" for p in (ROOT / "tools").glob("*.py")}
    assert files == modules | tools and "tools/runner.py" in tools
