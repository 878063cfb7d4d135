"""Interoperability with the real `lerobot` package (0.7.1), run in its own environment by `make interop`
(scripts/interop_env.sh builds it): the default test run never collects this folder (tests/conftest.py).

ENFOLD_PYTHON names the main environment's interpreter (numpy < 2 and MetaWorld, which lerobot's numpy >= 2 cannot
share), which collects the MetaWorld dataset with `enfold collect`."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def mt10_dataset(tmp_path_factory) -> Path:
    python = os.environ.get("ENFOLD_PYTHON")
    if not python:
        raise RuntimeError("set ENFOLD_PYTHON to the main environment's python (make interop does)")
    output = tmp_path_factory.mktemp("mt10") / "mt10"
    command = [python, "-m", "enfold.cli", "collect", "--output", str(output), "--tasks", "reach-v3", "button-press-v3"]
    command += ["--demos-per-task", "2", "--workers", "1", "--max-steps", "200"]
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "1"}
    subprocess.run(command, check=True, env=env, capture_output=True, text=True)
    return output
