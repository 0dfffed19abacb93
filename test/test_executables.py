"""Every executable explains itself; a node refuses a configuration it cannot run in one line."""

from __future__ import annotations

import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from support import executable, installed_environment

EXECUTABLES = [
    ("gx2_driver", "gx2_node"),
    ("gx2_driver", "gx2_emulator"),
    ("inalign_nodes", "alignment_node"),
    ("inalign_nodes", "strapdown_node"),
    ("inalign_nodes", "inalign_graph"),
    ("inalign_nodes", "inalign_recorder"),
    ("inalign_nodes", "inalign_demo"),
    ("inalign_nodes", "inalign"),
]
TIMEOUT_S = 60.0


def _run(package: str, name: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(executable(package, name)), *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        env=installed_environment(),
    )


def test_every_executable_prints_its_usage_for_help_and_exits_0() -> None:
    with ThreadPoolExecutor(2) as pool:
        done = list(pool.map(lambda e: _run(*e, "--help"), EXECUTABLES))
    for (_, name), result in zip(EXECUTABLES, done, strict=True):
        assert result.returncode == 0, f"{name}: {result.returncode}\n{result.stderr}"
        assert result.stdout.startswith(f"usage: {name} "), f"{name}:\n{result.stdout}"
        assert result.stderr == "", f"{name}:\n{result.stderr}"
    node_help = dict(zip([n for _, n in EXECUTABLES], done, strict=True))
    assert "port (default '/dev/ttyUSB0')" in node_help["gx2_node"].stdout
    assert "min_static_s" in node_help["alignment_node"].stdout
    assert "output (default 'inalign_recording')" in node_help["inalign_recorder"].stdout


@pytest.fixture(scope="module")
def bad_parameters(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("params") / "bad.yaml"
    path.write_text("gx2_node:\n  ros__parameters:\n    port: [not closed\n")
    return path


REFUSED = [
    ("gx2_driver", "gx2_node", ("-p", "rate_hz:=5000.0"), "rate_hz"),
    ("gx2_driver", "gx2_node", ("-p", "rate_hz:=500.0"), "outside the GX2's range"),
    ("gx2_driver", "gx2_node", ("-p", "device_time_scale:=0.0"), "device_time_scale"),
    ("gx2_driver", "gx2_node", ("-p", "baudrate:=fast"), "baudrate"),
    ("gx2_driver", "gx2_node", ("--params-file", "BAD"), "Couldn't parse params file"),
    ("inalign_nodes", "alignment_node", ("--params-file", "BAD"), "Couldn't parse params file"),
    ("inalign_nodes", "strapdown_node", ("-p", "mode:=7"), "mode"),
]


def test_a_configuration_a_node_cannot_run_is_refused_at_start_in_one_line(
    bad_parameters: Path,
) -> None:
    def refuse(case: tuple[str, str, tuple[str, ...], str]) -> subprocess.CompletedProcess[str]:
        package, name, args, _ = case
        args = tuple(str(bad_parameters) if a == "BAD" else a for a in args)
        return _run(package, name, "--ros-args", "-p", "port:=/nonexistent/gx2", *args)

    with ThreadPoolExecutor(2) as pool:
        done = list(pool.map(refuse, REFUSED))
    for (_, name, args, says), result in zip(REFUSED, done, strict=True):
        what = f"{name} {' '.join(args)}"
        lines = result.stderr.splitlines()
        assert result.returncode == 1, f"{what}: {result.returncode}\n{result.stderr}"
        assert len(lines) == 1 and lines[0].startswith(f"{name}: "), f"{what}:\n{result.stderr}"
        assert says in lines[0], f"{what}: {lines[0]}"
