"""Shared helpers: run the real ``tchi-web`` command in a subprocess."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


class Run:
    def __init__(self, proc: subprocess.CompletedProcess):
        self.rc = proc.returncode
        self.out = proc.stdout
        self.err = proc.stderr

    def json(self):
        return json.loads(self.out.strip().splitlines()[-1])


@pytest.fixture
def cli():
    """``cli("solve", "--json", ...)`` runs ``python -m tchi_web`` and returns a `Run`."""

    def run(*args: str, timeout: float = 120.0) -> Run:
        proc = subprocess.run(
            [sys.executable, "-m", "tchi_web", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=ROOT,
        )
        return Run(proc)

    return run
