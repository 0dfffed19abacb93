#!/bin/bash
# Enter ROS 2 Jazzy and the inalign overlay, then run the command (default: the node graph).
set -e
# shellcheck disable=SC1091
source /opt/ros/jazzy/setup.bash
# shellcheck disable=SC1091
source /ws/install/setup.bash
exec "$@"
