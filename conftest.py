"""Test-session settings shared by every test directory: an isolated DDS graph per run."""

from __future__ import annotations

import os

# Each pytest run gets its own ROS domain and stays on this host, so that two runs (or a
# robot's graph on the same machine) never see each other's topics. Set before any test
# imports rclpy; subprocesses started by the tests inherit it.
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
