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

from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.utilities import try_shutdown

from gx2_driver.device import Gx2ConfigError
from gx2_driver.node import Gx2Node
from gx2_driver.startup import node_arguments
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


DESCRIPTION = (
    "gx2_node, alignment_node and strapdown_node in one process. Each node reads its own "
    "section of a --params-file (gx2_node:, alignment_node:, strapdown_node:) or its own "
    "-p NODE:NAME:=VALUE; their parameters are in gx2_node --help, alignment_node --help and "
    "strapdown_node --help. Runs until SIGINT or SIGTERM."
)


def main(argv: Sequence[str] | None = None) -> int:
    """`ros2 run inalign_nodes inalign_graph`: runs until SIGINT or SIGTERM."""
    args = node_arguments("inalign_graph", DESCRIPTION, "", argv)
    if isinstance(args, int):
        return args
    nodes: list[Node] = []
    driver: Gx2Node | None = None
    driver_executor: SingleThreadedExecutor | None = None
    filter_executor: Executor | None = None
    driver_thread: threading.Thread | None = None
    stop = threading.Event()
    try:
        try:
            stop = init_ros(args)
            if stop.is_set():
                return 0
            driver_executor = SingleThreadedExecutor()
            filter_executor = make_executor()
            nodes.append(AlignmentNode())
            nodes.append(StrapdownNode())
            # The driver last: the filters are subscribed before the first sample.
            driver = Gx2Node()
            nodes.append(driver)
        except STARTUP_ERRORS as error:
            print(f"inalign_graph: {error}", file=sys.stderr)
            return 1
        driver_executor.add_node(driver)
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
        if driver is not None:
            # The driver's reader stops first: its last records go out while the context lives.
            driver.device.stop()
        for executor in (driver_executor, filter_executor):
            if executor is not None:
                executor.shutdown(timeout_sec=1.0)
        for node in reversed(nodes):
            node.destroy_node()
        try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
