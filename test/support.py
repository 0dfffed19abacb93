"""Paths and small utilities shared by the cross-package tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
INSTALL = REPO_ROOT / "ros2_ws" / "install"
DATA_ENV = "INALIGN_DATA_DIR"
"""Environment variable naming the directory of the shared recordings (``real/broad``...)."""


def data_dir() -> Path:
    """The shared recordings: ``$INALIGN_DATA_DIR``, else ``../shared/data`` beside the
    checkout (development checkouts have it)."""
    return Path(os.environ.get(DATA_ENV) or REPO_ROOT.parent / "shared" / "data")


def executable(package: str, name: str) -> Path:
    """The console script as `ros2 run <package> <name>` would find it."""
    path = INSTALL / package / "lib" / package / name
    if not path.is_file():
        pytest.fail(f"{path} is not installed: run 'make setup'")
    return path


def shared_data(*parts: str) -> Path:
    """A file of the shared recordings (:func:`data_dir`), or skip the test where they are
    absent, naming the path looked at and how to point elsewhere."""
    path = data_dir().joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent: set {DATA_ENV} to the directory holding real/broad")
    return path


def installed_environment() -> dict[str, str]:
    """The environment of an executable run as `ros2 run` runs it: the installed packages
    first on its path, its output unbuffered."""
    env = dict(os.environ)
    installed = sorted(str(p) for p in INSTALL.glob("*/lib/python3*/site-packages"))
    env["PYTHONPATH"] = os.pathsep.join([*installed, env.get("PYTHONPATH", "")])
    env["PYTHONUNBUFFERED"] = "1"
    return env
