"""inalign_core installs with plain pip and imports with no ROS package reachable."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

from support import REPO_ROOT

CORE = REPO_ROOT / "src" / "inalign_core"
ALLOWED_THIRD_PARTY = {"numpy", "scipy", "numba"}

# A meta-path finder that makes every ROS package unimportable, then imports every module of
# the pip-installed core and checks it came from the pip target, not the colcon overlay.
PROBE = r"""
import importlib, pkgutil, sys
ROS_PREFIXES = ("rclpy", "rosidl", "rcl_", "rmw", "sensor_msgs", "geometry_msgs", "nav_msgs",
                "std_msgs", "diagnostic_msgs", "std_srvs", "builtin_interfaces", "ament_index")
class BlockRos:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0].startswith(ROS_PREFIXES):
            raise ImportError(f"ROS is off the path: {name}")
        return None
sys.meta_path.insert(0, BlockRos())
target = sys.argv[1]
import inalign_core
assert inalign_core.__file__.startswith(target), inalign_core.__file__
for info in pkgutil.iter_modules(inalign_core.__path__):
    importlib.import_module(f"inalign_core.{info.name}")
print("imported", len(list(pkgutil.iter_modules(inalign_core.__path__))), "modules")
"""


def test_core_installs_with_pip_and_imports_without_ros(tmp_path: Path) -> None:
    target = tmp_path / "site"
    source = tmp_path / "inalign_core"  # a copy, so that the build leaves the tree clean
    shutil.copytree(CORE, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "test"))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--disable-pip-version-check",
            "--target",
            str(target),
            str(source),
        ],
        check=True,
        capture_output=True,
        cwd=tmp_path,
    )
    result = subprocess.run(
        [sys.executable, "-c", PROBE, str(target)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("imported")


def test_core_sources_import_only_numpy_scipy_numba_and_the_standard_library() -> None:
    stdlib = set(sys.stdlib_module_names)
    for path in sorted((CORE / "inalign_core").rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                assert top in stdlib | ALLOWED_THIRD_PARTY | {"inalign_core"}, (
                    f"{path.relative_to(REPO_ROOT)} imports {name}"
                )
