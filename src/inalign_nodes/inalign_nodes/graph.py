"""inalign_graph: gx2_node, alignment_node and strapdown_node in one process.

Each node reads its own parameters from the usual `--ros-args` (a parameter file with a
``/**`` section for all and ``gx2_node:``, ``alignment_node:`` and ``strapdown_node:``
sections, or ``-p node:name:=value``).

The driver gets an executor thread of its own: its `imu/capture_gyro_bias` service blocks for
the device's sampling time, and must not hold up the filters meanwhile. The alignment and
strapdown nodes share one single-threaded executor (rclpy's events executor, see
:func:`~inalign_nodes.node_support.make_executor`), which runs the callbacks one at a time
in the order the messages arrive; that keeps the magnetometer pairing exactly that of a
replay (see :class:`~inalign_nodes.node_support.MagPairing`), which a multi-threaded
executor, racing two callbacks of one node, would not guarantee.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Sequence

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.utilities import try_shutdown

from gx2_driver.device import Gx2ConfigError
from gx2_driver.node import Gx2Node
from inalign_nodes.alignment_node import AlignmentNode
from inalign_nodes.node_support import (
    CONFIG_ERRORS,
    freeze_start_up,
    init_ros,
    make_executor,
    spin,
)
from inalign_nodes.strapdown_node import StrapdownNode

STARTUP_ERRORS: tuple[type[BaseException], ...] = (Gx2ConfigError, *CONFIG_ERRORS)


def main(argv: Sequence[str] | None = None) -> int:
    """`ros2 run inalign_nodes inalign_graph`: runs until Ctrl-C."""
    stop = init_ros(argv)
    nodes: list[Node] = []
    driver_executor = SingleThreadedExecutor()
    filter_executor = make_executor()
    driver_thread: threading.Thread | None = None
    try:
        try:
            nodes.append(AlignmentNode())
            nodes.append(StrapdownNode())
            # The driver last: the filters are subscribed before the first sample.
            nodes.append(Gx2Node())
        except STARTUP_ERRORS as error:
            print(f"inalign_graph: {error}", file=sys.stderr)
            return 1
        driver_executor.add_node(nodes[2])
        filter_executor.add_node(nodes[0])
        filter_executor.add_node(nodes[1])
        driver_thread = threading.Thread(
            target=spin, args=(driver_executor, stop), name="gx2-executor", daemon=True
        )
        freeze_start_up()
        driver_thread.start()
        spin(filter_executor, stop)
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        if driver_thread is not None:
            driver_thread.join(2.0)
        driver_executor.shutdown(timeout_sec=1.0)
        filter_executor.shutdown(timeout_sec=1.0)
        for node in reversed(nodes):
            node.destroy_node()
        try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
