"""The inalign graph on a robot PC: gx2_node, alignment_node and strapdown_node.

    ros2 launch inalign_nodes inalign.launch.py port:=/dev/ttyUSB0 namespace:=imu0 \
        params_file:=/path/to/inalign.yaml

The parameter file has a `/**` section for what the two filter nodes share and one section
per node (the installed config/inalign.yaml holds the defaults); `port` overrides the
driver's. All topics are relative, so `namespace` moves the
whole graph (except /diagnostics).
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(
        get_package_share_directory("inalign_nodes"), "config", "inalign.yaml"
    )
    port = LaunchConfiguration("port")
    namespace = LaunchConfiguration("namespace")
    params_file = LaunchConfiguration("params_file")
    arguments = [
        DeclareLaunchArgument("port", default_value="/dev/ttyUSB0", description="serial device"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the graph"),
        DeclareLaunchArgument(
            "params_file", default_value=default_params, description="the nodes' parameter file"
        ),
    ]
    driver = Node(
        package="gx2_driver",
        executable="gx2_node",
        name="gx2_node",
        namespace=namespace,
        parameters=[params_file, {"port": port}],
        output="screen",
    )
    alignment = Node(
        package="inalign_nodes",
        executable="alignment_node",
        name="alignment_node",
        namespace=namespace,
        parameters=[params_file],
        output="screen",
    )
    strapdown = Node(
        package="inalign_nodes",
        executable="strapdown_node",
        name="strapdown_node",
        namespace=namespace,
        parameters=[params_file],
        output="screen",
    )
    return LaunchDescription([*arguments, driver, alignment, strapdown])
