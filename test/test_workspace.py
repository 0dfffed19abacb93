"""The workspace is as documented: packages, installed executables, Docker, README."""

from __future__ import annotations

import ast
import re
import shlex
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from support import INSTALL, REPO_ROOT

PACKAGES = ("inalign_core", "gx2_driver", "inalign_nodes")


def _console_scripts(package: str) -> dict[str, str]:
    """name -> what runs it: the package's setup.py console scripts (module:function) and
    scripts (their file)."""
    tree = ast.parse((REPO_ROOT / "src" / package / "setup.py").read_text())
    scripts: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values, strict=True):
                if isinstance(key, ast.Constant) and key.value == "console_scripts":
                    assert isinstance(value, ast.List)
                    for item in value.elts:
                        assert isinstance(item, ast.Constant)
                        name, target = (part.strip() for part in str(item.value).split("="))
                        scripts[name] = target
        if isinstance(node, ast.keyword) and node.arg == "scripts":
            assert isinstance(node.value, ast.List)
            for item in node.value.elts:
                assert isinstance(item, ast.Constant)
                path = REPO_ROOT / "src" / package / str(item.value)
                assert path.is_file() and path.stat().st_mode & 0o111, path
                scripts[path.name] = str(item.value)
    return scripts


def _dependencies(package: str) -> tuple[str, set[str]]:
    root = ET.parse(REPO_ROOT / "src" / package / "package.xml").getroot()
    depends = {e.text or "" for e in root if e.tag in ("depend", "exec_depend", "build_depend")}
    return root.attrib.get("format", ""), depends


def test_every_package_is_ament_python_format_3_with_its_rosdep_keys() -> None:
    for package in PACKAGES:
        fmt, _depends = _dependencies(package)
        assert fmt == "3", package
        root = ET.parse(REPO_ROOT / "src" / package / "package.xml").getroot()
        assert root.findtext("export/build_type") == "ament_python", package
        assert (REPO_ROOT / "src" / package / "resource" / package).is_file()
        cfg = (REPO_ROOT / "src" / package / "setup.cfg").read_text()
        assert f"install_scripts=$base/lib/{package}" in cfg
    assert _dependencies("inalign_core")[1] == {"python3-numpy", "python3-scipy", "python3-numba"}
    driver = _dependencies("gx2_driver")[1]
    assert {"rclpy", "sensor_msgs", "python3-serial", "inalign_core"} <= driver
    nodes = _dependencies("inalign_nodes")[1]
    assert {"rclpy", "sensor_msgs", "nav_msgs", "geometry_msgs", "inalign_core"} <= nodes


@pytest.mark.parametrize("package", PACKAGES)
def test_console_scripts_are_installed_where_ros2_run_looks(package: str) -> None:
    for name in _console_scripts(package):
        path = INSTALL / package / "lib" / package / name
        assert path.is_file(), f"{path} missing: is the workspace built (make setup)?"
        assert path.stat().st_mode & 0o111


def test_installed_executable_runs_and_answers_help() -> None:
    inalign = INSTALL / "inalign_nodes" / "lib" / "inalign_nodes" / "inalign"
    result = subprocess.run([str(inalign), "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "replay" in result.stdout and "simulate" in result.stdout


def test_build_outputs_are_ignored_by_git() -> None:
    ignored = (REPO_ROOT / ".gitignore").read_text().split()
    for entry in ("/.venv/", "/ros2_ws/build/", "/ros2_ws/install/", "/ros2_ws/log/"):
        assert entry in ignored


def _all_executables() -> dict[tuple[str, str], str]:
    return {(p, name): t for p in PACKAGES for name, t in _console_scripts(p).items()}


def _ros2_run_targets(words: list[str]) -> list[tuple[str, str]]:
    return [
        (words[i + 2], words[i + 3])
        for i in range(len(words) - 3)
        if words[i] == "ros2" and words[i + 1] == "run"
    ]


def test_dockerfile_copies_existing_paths_and_runs_installed_executables() -> None:
    dockerfile = (REPO_ROOT / "docker" / "Dockerfile").read_text()
    copies = re.findall(r"^COPY\s+(\S+)\s+\S+", dockerfile, flags=re.MULTILINE)
    assert copies, "no COPY in the Dockerfile"
    for source in copies:
        assert (REPO_ROOT / source).exists(), f"Dockerfile copies missing {source}"
    assert re.search(r"^FROM ros:jazzy-ros-base-\w+", dockerfile, flags=re.MULTILINE)
    cmd = re.search(r"^CMD (\[.*?\])", dockerfile, flags=re.MULTILINE | re.DOTALL)
    assert cmd is not None
    words = ast.literal_eval(cmd.group(1).replace("\\\n", ""))
    compose = (REPO_ROOT / "docker" / "compose.yaml").read_text()
    compose_words = re.findall(r"^\s+- (\S+)$", compose, flags=re.MULTILINE)
    executables = _all_executables()
    for target in _ros2_run_targets(words) + _ros2_run_targets(compose_words):
        assert target in executables, f"{target} is not a console script of the workspace"
    assert (REPO_ROOT / "docker" / "entrypoint.sh").stat().st_mode & 0o111


def _readme_commands() -> list[str]:
    readme = (REPO_ROOT / "README.md").read_text()
    blocks = re.findall(r"```(?:sh|bash|console)\n(.*?)```", readme, flags=re.DOTALL)
    lines = []
    for block in blocks:
        for line in block.splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                lines.append(line)
    return lines


def test_every_command_the_readme_shows_names_something_that_exists() -> None:
    makefile = (REPO_ROOT / "Makefile").read_text()
    targets = set(re.findall(r"^([a-z][\w-]*):", makefile, flags=re.MULTILINE))
    executables = _all_executables()
    commands = _readme_commands()
    assert commands, "the README shows no commands"
    for line in commands:
        words = shlex.split(line)
        if words[0] == "make":
            for target in (w for w in words[1:] if not w.startswith("-") and "=" not in w):
                assert target in targets, f"README: make {target}: no such target"
        elif words[0] in (".", "source"):
            assert (REPO_ROOT / words[1]).exists() or words[1].startswith(
                ("/opt/ros", "ros2_ws/install")
            ), line
        elif words[0] == "ros2" and words[1] == "run":
            assert (words[2], words[3]) in executables, f"README: {line}"
        elif words[0] == "ros2" and words[1] == "launch":
            launch = INSTALL / words[2] / "share" / words[2] / "launch" / words[3]
            assert launch.is_file(), f"README: {line}: {launch} is not installed"
        elif words[0] == "inalign":
            help_text = subprocess.run(
                [str(INSTALL / "inalign_nodes" / "lib" / "inalign_nodes" / "inalign"), "--help"],
                capture_output=True,
                text=True,
                timeout=60,
            ).stdout
            assert words[1] in help_text, f"README: inalign {words[1]}: no such command"
        elif words[0] in ("docker", "rosdep", "colcon", "git", "cd", "pip", "export"):
            continue  # tools of the robot PC; their arguments are checked by the Docker test
        else:
            assert (REPO_ROOT / words[0]).exists() or Path(words[0]).name in {
                name for _, name in executables
            }, f"README: unknown command {line}"
