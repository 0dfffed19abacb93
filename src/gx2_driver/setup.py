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
    entry_points={
        "console_scripts": [
            "gx2_node = gx2_driver.node:main",
            "gx2_emulator = gx2_driver.emulator:main",
        ],
    },
)
