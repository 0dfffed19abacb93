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
    entry_points={
        "console_scripts": [
            "inalign = inalign_nodes.cli:main",
            "alignment_node = inalign_nodes.alignment_node:main",
            "strapdown_node = inalign_nodes.strapdown_node:main",
            "inalign_graph = inalign_nodes.graph:main",
            "inalign_recorder = inalign_nodes.recorder:main",
            "inalign_demo = inalign_nodes.demo:main",
        ],
    },
)
