# docker compose -f docker/compose.yaml up   (GX2_DEVICE=/dev/ttyUSB1 to use another port)
services:
  inalign:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: inalign:latest
    network_mode: host   # DDS discovery with the host's ROS 2 graph
    ipc: host            # shared-memory transport with host processes
    devices:
      - "${GX2_DEVICE:-/dev/ttyUSB0}:${GX2_DEVICE:-/dev/ttyUSB0}"
    environment:
      ROS_DOMAIN_ID: "${ROS_DOMAIN_ID:-0}"
    command:
      - ros2
      - run
      - inalign_nodes
      - inalign_graph
      - --ros-args
      - --params-file
      - /ws/install/inalign_nodes/share/inalign_nodes/config/inalign.yaml
      - -p
      - "port:=${GX2_DEVICE:-/dev/ttyUSB0}"
    restart: unless-stopped
