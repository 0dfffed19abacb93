"""Paths and small utilities shared by the cross-package tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
INSTALL = REPO_ROOT / "ros2_ws" / "install"
SHARED = REPO_ROOT.parent / "shared"


def executable(package: str, name: str) -> Path:
    """The console script as `ros2 run <package> <name>` would find it."""
    path = INSTALL / package / "lib" / package / name
    if not path.is_file():
        pytest.fail(f"{path} is not installed: run 'make setup'")
    return path


def shared_data(*parts: str) -> Path:
    """A file under ../shared/data, or skip the test where the project has no ../shared."""
    path = SHARED.joinpath("data", *parts)
    if not path.exists():
        pytest.skip(f"{path} is absent (only development checkouts have ../shared)")
    return path


def installed_environment() -> dict[str, str]:
    """The environment of an executable run as `ros2 run` runs it: the installed packages
    first on its path, its output unbuffered."""
    env = dict(os.environ)
    installed = sorted(str(p) for p in INSTALL.glob("*/lib/python3*/site-packages"))
    env["PYTHONPATH"] = os.pathsep.join([*installed, env.get("PYTHONPATH", "")])
    env["PYTHONUNBUFFERED"] = "1"
    return env
