"""Put the repository root on sys.path so tests import envs.py, relational.py and the scripts, and share
the in-process runner of a script's main."""

import os
import runpy
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
# Ray's nodes on the loopback address only (Linux's default is the machine's network address), set before any test
# imports ray; the runs the tests start inherit it
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")


@pytest.fixture
def run_main(monkeypatch, capsys):
    """run_main(script, cwd, *argv) -> (exit code, stderr): the script's __main__ in this interpreter, which
    skips the seconds of import a subprocess costs (the bad-input tests only need the exit and the message)."""

    def run(script: str, cwd, *argv) -> tuple[int, str]:
        path = os.path.join(ROOT, script)
        monkeypatch.chdir(cwd)
        monkeypatch.setattr(sys, "argv", [path, *argv])
        with pytest.raises(SystemExit) as exit_info:
            runpy.run_path(path, run_name="__main__")
        return exit_info.value.code, capsys.readouterr().err

    return run
