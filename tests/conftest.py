"""Fixtures shared across the suite: the repository root, running a recipe script, one torch thread."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

if os.environ.get("PYTEST_XDIST_WORKER"):  # one of pytest -n's workers: one core each, no oversubscription
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def run_script():
    """``run_script("recipes/maddpg_cbf.py", *overrides, check=True)``: the script in a subprocess
    from the repository root, wandb offline and silent; a failure shows the output's tail."""

    def run(script: str, *args: str, check: bool = True, timeout: float = 400) -> subprocess.CompletedProcess:
        env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true", "HYDRA_FULL_ERROR": "1"}
        proc = subprocess.run([sys.executable, str(ROOT / script), *map(str, args)], capture_output=True,
                              text=True, env=env, cwd=ROOT, timeout=timeout)
        if check and proc.returncode != 0:
            raise AssertionError(f"{script} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
        return proc

    return run


@pytest.fixture
def one_thread():
    """Tiny problems gain nothing from intra-op threads, and on a shared 2-core machine OpenMP
    barriers can make them 100× slower; the thread count is restored after the test."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
