"""inalign_nodes: ROS 2 nodes and the inalign command."""
