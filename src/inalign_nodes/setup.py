"""Build script of inalign_nodes (ament_python)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "inalign_nodes"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools", "numpy", "pyyaml", "rosbags", "matplotlib"],
    python_requires=">=3.11",
    zip_safe=True,
    maintainer="inalign developers",
    maintainer_email="dev@inalign.invalid",
    description="ROS 2 nodes and the inalign command of inalign",
    license="Apache-2.0",
    # The executables are small scripts, not console-script entry points: a generated entry
    # point looks itself up in the installed metadata and imports its module before any
    # code of ours runs, while these note SIGINT and SIGTERM first (gx2_driver.startup).
    scripts=[
        "scripts/inalign",
        "scripts/alignment_node",
        "scripts/strapdown_node",
        "scripts/inalign_graph",
        "scripts/inalign_recorder",
        "scripts/inalign_demo",
    ],
)
