# inalign on a robot PC: ROS 2 Jazzy from the official image, the workspace built with colcon.
# Build from the repository root:  docker build -f docker/Dockerfile -t inalign .
# Pinned to the Ubuntu 24.04 (noble) variant of the Jazzy ros-base image.
FROM ros:jazzy-ros-base-noble

SHELL ["/bin/bash", "-o", "pipefail", "-c"]
WORKDIR /ws

# The package manifests first: the rosdep layer is rebuilt only when dependencies change.
COPY src/inalign_core/package.xml src/inalign_core/package.xml
COPY src/gx2_driver/package.xml src/gx2_driver/package.xml
COPY src/inalign_nodes/package.xml src/inalign_nodes/package.xml
RUN apt-get update \
    && rosdep install --from-paths src --ignore-src -y --rosdistro jazzy \
    && rm -rf /var/lib/apt/lists/*

# rosbags (bag reading and writing for replay and the recorder) has no rosdep key.
COPY ros2_ws/requirements.txt /tmp/requirements.txt
RUN pip install --no-cache-dir --break-system-packages \
        "$(grep -E '^rosbags==' /tmp/requirements.txt)"

COPY src src
# The compiled kernels into numba's cache in the image: a container's nodes start in seconds.
RUN . /opt/ros/jazzy/setup.bash \
    && colcon build --base-paths src --build-base build --install-base install \
    && rm -rf build log \
    && . install/setup.bash \
    && python3 -c "from inalign_core import navigation; navigation.warm_up()"

COPY docker/entrypoint.sh /entrypoint.sh
ENTRYPOINT ["/entrypoint.sh"]
# The three nodes in one process; the serial device comes from compose.yaml.
CMD ["ros2", "run", "inalign_nodes", "inalign_graph", "--ros-args", \
     "--params-file", "/ws/install/inalign_nodes/share/inalign_nodes/config/inalign.yaml"]
