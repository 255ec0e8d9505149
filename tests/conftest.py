"""Shared fixtures: where the C++ build is, and a helper to run its tools."""

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUILD = Path(os.environ.get("GVX_BUILD", ROOT / "build"))


def tool(name: str) -> str:
    path = BUILD / name
    if not path.exists():
        pytest.skip(f"{name} not built in {BUILD}")
    return str(path)


def run(args, check=True, **kw):
    """Runs a tool, returning CompletedProcess with text output."""
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, check=check, **kw)


@pytest.fixture
def tools():
    return tool
