"""The inalign command on a place that refuses its output: one line, exit 1, nothing left."""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import pytest

from inalign_nodes import cli

# A file this large is all a process may write (RLIMIT_FSIZE): every output here is larger.
FULL_AT_BYTES = 20_000
COMMANDS: dict[str, Callable[[Path, Path], list[str]]] = {
    "simulate": lambda _, out: ["simulate", "static", "-o", str(out), "--duration", "30"],
    "replay": lambda inputs, out: ["replay", str(inputs / "bag"), "-o", str(out)],
    "allan": lambda inputs, out: ["allan", str(inputs / "bag"), "-o", str(out)],
    "report": lambda inputs, out: ["report", str(inputs / "replay"), "-o", str(out)],
}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("inputs")
    simulate = ["simulate", "static-pendulum", "-o", str(root / "bag"), "--rest", "20"]
    assert cli.main([*simulate, "--duration", "40"]) == 0
    assert cli.main(["replay", str(root / "bag"), "-o", str(root / "replay")]) == 0
    return root


@contextmanager
def _read_only(directory: Path) -> Iterator[None]:
    """``directory`` refuses new entries for the block: by its mode, or for root (whom modes
    do not stop) by the immutable attribute; skips where neither works."""
    directory.chmod(0o555)
    immutable = False
    try:
        try:
            (directory / "probe").touch()
        except PermissionError:
            pass
        else:
            (directory / "probe").unlink()
            chattr = shutil.which("chattr")
            if chattr is None or subprocess.run([chattr, "+i", str(directory)]).returncode:
                pytest.skip("no way to make a directory read-only for this user")
            immutable = True
        yield
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(directory)], check=True)
        directory.chmod(0o755)


def _inalign(args: list[str], full: bool) -> subprocess.CompletedProcess[str]:
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (FULL_AT_BYTES, FULL_AT_BYTES))

    return subprocess.run(
        [sys.executable, "-m", "inalign_nodes.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=limit if full else None,
        env={**os.environ, "MPLBACKEND": "Agg"},
    )


@pytest.mark.parametrize("place", ["full", "read-only"])
def test_an_output_place_that_refuses_writes_is_one_line_exit_1_and_leaves_nothing(
    inputs: Path, tmp_path: Path, place: str
) -> None:
    parent = tmp_path / "place"
    parent.mkdir()
    outs = {name: parent / f"out_{name}" for name in COMMANDS}
    jobs = [command(inputs, outs[name]) for name, command in COMMANDS.items()]
    if place == "full":
        with ThreadPoolExecutor(2) as pool:
            done = list(pool.map(lambda args: _inalign(args, full=True), jobs))
        reasons: tuple[str, ...] = ("File too large",)
    else:
        with _read_only(parent), ThreadPoolExecutor(2) as pool:
            done = list(pool.map(lambda args: _inalign(args, full=False), jobs))
        reasons = ("Permission denied", "Operation not permitted", "Read-only file system")
    for (name, out), result in zip(outs.items(), done, strict=True):
        lines = result.stderr.splitlines()
        assert result.returncode == cli.EXIT_BAD_INPUT, (
            f"{name}: {result.returncode}\n{result.stderr}"
        )
        assert "Traceback" not in result.stderr, f"{name}:\n{result.stderr}"
        assert lines and lines[-1].startswith(f"inalign {name}: cannot write {out}: "), lines
        assert lines[-1].endswith(reasons), lines[-1]
        assert not out.exists(), name
    assert sorted(p.name for p in parent.iterdir()) == [], "something was left in the place"
