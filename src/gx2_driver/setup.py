"""Build script of gx2_driver (ament_python)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "gx2_driver"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools", "pyserial", "numpy"],
    python_requires=">=3.11",
    zip_safe=True,
    maintainer="inalign developers",
    maintainer_email="dev@inalign.invalid",
    description="MicroStrain 3DM-GX2 protocol, serial device, emulator and ROS 2 node",
    license="Apache-2.0",
    # The executables are small scripts, not console-script entry points: a generated entry
    # point looks itself up in the installed metadata and imports its module before any
    # code of ours runs, while these note SIGINT and SIGTERM first (gx2_driver.startup).
    scripts=["scripts/gx2_node", "scripts/gx2_emulator"],
)
