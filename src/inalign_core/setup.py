"""Build script of inalign_core: an ament_python package that also installs with plain pip."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "inalign_core"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={PACKAGE: ["py.typed"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["numpy", "scipy", "numba"],
    python_requires=">=3.11",
    zip_safe=True,
    maintainer="inalign developers",
    maintainer_email="dev@inalign.invalid",
    description="ROS-free numerics for IMU initial alignment and strapdown navigation",
    license="Apache-2.0",
)
