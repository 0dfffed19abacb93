"""What the alignment and strapdown nodes share: parameters, QoS, magnetometer pairing, main().

Parameters are declared from the specs of :mod:`inalign_nodes.params` (one descriptor per
spec), so a node and `inalign replay --params FILE` read the same file into the same core
objects. The magnetometer pairing rule is the bag reader's (:mod:`inalign_nodes.bagio`) for a
stream in publishing order, made independent of how an executor interleaves the two
subscriptions by deciding on stamps (see :class:`MagPairing`).
"""

from __future__ import annotations

import gc
import inspect
import math
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.context import Context
from rclpy.event_handler import (
    PublisherEventCallbacks,
    QoSMessageLostInfo,
    QoSRequestedIncompatibleQoSInfo,
    QoSSubscriptionMatchedInfo,
    SubscriptionEventCallbacks,
)
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from rclpy.utilities import try_shutdown
from sensor_msgs.msg import Imu, MagneticField

from gx2_driver import startup
from inalign_core import navigation
from inalign_core.types import FloatArray
from inalign_nodes import cdr
from inalign_nodes.conversions import row_of, stamp_seconds
from inalign_nodes.params import (
    ParameterFileError,
    ParamSpec,
    check_value,
    resolve,
    unknown_parameter_warnings,
)

# Sensor streams: best effort (REP-2003 consumers) and deep enough that the filters, stalled
# for seconds by a busy host, catch up without losing a sample (10 s at 100 Hz).
SENSOR_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
# alignment/result and alignment/initial_pose: the newest result reaches late joiners.
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
# Navigation outputs, like robot_localization's odometry/filtered.
OUTPUT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
DIAGNOSTICS_PERIOD_S = 1.0
# How often a spinning executable looks whether Ctrl-C was pressed, s.
STOP_POLL_S = 0.1
NAN3 = (math.nan, math.nan, math.nan)


# --------------------------------------------------------------------------------------------
# Parameters


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """The ROS descriptor of one parameter spec (range, choices, read-only)."""
    d = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.low is not None and spec.high is not None:
        d.floating_point_range = [
            FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high), step=0.0)
        ]
    constraints: list[str] = []
    if spec.choices:
        constraints.append(f"one of: {', '.join(spec.choices)}")
    if isinstance(spec.default, list):
        constraints.append(f"{len(spec.default)} numbers")
        if spec.low is not None and spec.high is not None:
            constraints.append(f"each in [{spec.low:g}, {spec.high:g}]")
    d.additional_constraints = "; ".join(constraints)
    return d


def declare_specs(node: Node, specs: tuple[ParamSpec, ...]) -> dict[str, Any]:
    """Declare every spec on ``node``; returns the values, checked as a parameter file is.

    Raises
    ------
    rclpy.exceptions.ParameterException
        A value of the wrong type or out of a scalar's range (rclpy's own checks).
    ParameterFileError
        A value the spec rejects (a choice, a list element out of range).
    """
    given: dict[str, Any] = {}
    for spec in specs:
        default = list(spec.default) if isinstance(spec.default, list) else spec.default
        parameter = node.declare_parameter(spec.name, default, descriptor(spec))
        given[spec.name] = _plain(parameter.value)
    warn_undeclared_overrides(node)
    return resolve(specs, given, f"{node.get_name()} parameters")


def warn_undeclared_overrides(node: Node) -> None:
    """A warning for each value given to ``node`` (file, -p) that no node of the graph declares.

    rclpy keeps such values without a word; it has no public accessor for them, hence the
    node's ``_parameter_overrides``. Call it once every parameter is declared.
    """
    undeclared = set(node._parameter_overrides) - set(node._parameters)
    for warning in unknown_parameter_warnings(undeclared):
        node.get_logger().warning(warning)


def _plain(value: Any) -> Any:
    """A parameter value as the specs expect it (arrays as lists of float)."""
    if isinstance(value, str | bool | int | float):
        return value
    return [float(v) for v in value]


class ParameterUpdates:
    """Checks parameter changes against the specs and keeps the accepted values.

    ``validate`` gets the would-be values (all of them) and may raise ValueError to refuse a
    combination (for instance ``coarse_s > min_static_s``). Accepted values land in
    ``values``; the node reads them when it next builds its core objects.
    """

    def __init__(
        self,
        node: Node,
        specs: tuple[ParamSpec, ...],
        values: dict[str, Any],
        validate: Callable[[Mapping[str, Any]], object],
        takes_effect: str,
    ) -> None:
        self.node = node
        self.values = values
        self._specs = {s.name: s for s in specs}
        self._validate = validate
        self._takes_effect = takes_effect
        node.add_on_set_parameters_callback(self._check)
        node.add_post_set_parameters_callback(self._apply)

    def _candidate(self, parameters: Sequence[Parameter]) -> dict[str, Any]:
        values = dict(self.values)
        for parameter in parameters:
            spec = self._specs.get(parameter.name)
            if spec is not None:
                values[spec.name] = check_value(
                    spec, _plain(parameter.value), f"{self.node.get_name()} parameters"
                )
        return values

    def _check(self, parameters: Sequence[Parameter]) -> SetParametersResult:
        try:
            self._validate(self._candidate(parameters))
        except ValueError as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply(self, parameters: Sequence[Parameter]) -> None:
        changed = [p.name for p in parameters if p.name in self._specs]
        if not changed:
            return
        self.values.update(self._candidate(parameters))
        self.node.get_logger().info(
            f"parameter(s) {', '.join(changed)} changed: in effect {self._takes_effect}"
        )


# --------------------------------------------------------------------------------------------
# Magnetometer samples to IMU samples


# A magnetometer sample: the field (3 floats), tesla.
Field = Sequence[float]


class MagPairing:
    """Attaches each magnetometer sample to the first IMU sample stamped after it.

    For a driver that publishes an IMU message and then the magnetometer message of the same
    instant (gx2_node), this is the bag reader's rule over a recording in publishing order
    ("a magnetometer message goes with the first IMU message recorded after it; a newer one
    replaces a pending older one"). Deciding on stamps, not on which callback ran first,
    makes the pairing independent of how the executor interleaves the two subscriptions,
    provided a magnetometer message is taken before the IMU message published after it:
    a single-threaded executor does that, the events executor by serving messages in their
    order of arrival, the SingleThreadedExecutor by serving ready subscriptions in creation
    order (so the magnetometer is subscribed first).
    """

    def __init__(self, limit: int = 256) -> None:
        self._pending: deque[tuple[float, Field]] = deque(maxlen=limit)
        self.received = 0
        self.attached = 0

    def add(self, stamp_s: float, field_t: Field) -> None:
        """A magnetometer sample (stamp s, 3 floats in tesla) waiting for its IMU sample."""
        self.received += 1
        self._pending.append((stamp_s, field_t))

    def take(self, imu_stamp_s: float) -> Field:
        """The field for an IMU sample: the newest pending one stamped before it, or NaNs.

        Pending samples stamped before the IMU sample are used up (the newest wins); those
        stamped at or after it wait for a later IMU sample.
        """
        if not self._pending:
            return NAN3
        best: tuple[float, Field] | None = None
        later: list[tuple[float, Field]] = []
        for stamp, value in self._pending:
            if stamp < imu_stamp_s:
                if best is None or stamp >= best[0]:
                    best = (stamp, value)
            else:
                later.append((stamp, value))
        if best is None:
            return NAN3
        self._pending.clear()
        self._pending.extend(later)
        self.attached += 1
        return best[1]

    def clear(self) -> None:
        self._pending.clear()


# --------------------------------------------------------------------------------------------
# Events, timers, main()


class QosEvents:
    """Event callbacks: one warning when a peer's QoS cannot connect; lost samples counted
    (``lost``: the middleware's message-lost events, and what :class:`MissedMessages` finds
    on the sensor streams)."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.incompatible = 0
        self.lost = 0

    def _incompatible(self, side: str, info: QoSRequestedIncompatibleQoSInfo) -> None:
        self.incompatible += 1
        self.node.get_logger().warning(
            f"{side} (policy {info.last_policy_kind}, {info.total_count} so far): no connection"
        )

    def _lost(self, info: QoSMessageLostInfo) -> None:
        self.lost += int(info.total_count_change)

    def publisher(self) -> PublisherEventCallbacks:
        return PublisherEventCallbacks(
            incompatible_qos=lambda info: self._incompatible(
                "a subscriber requests a QoS this publisher cannot offer", info
            )
        )

    def subscription(self, missed: MissedMessages | None = None) -> SubscriptionEventCallbacks:
        """The callbacks of a subscription; one that counts its losses from sequence numbers
        (``missed``) takes no message-lost events, not to count them twice."""
        return SubscriptionEventCallbacks(
            incompatible_qos=lambda info: self._incompatible(
                "a publisher offers a QoS this subscription cannot accept", info
            ),
            message_lost=self._lost if missed is None else None,
            matched=None if missed is None else missed.matched,
        )


class MissedMessages:
    """Messages of a topic published while this subscription existed that it never got,
    found from the publishers' sequence numbers, added to ``events.lost``.

    DDS numbers each publisher's messages from 1. A number more than one past the previous
    one means messages lost on the way. A number at or below the previous one, or one past
    it after a new publisher matched (:meth:`matched`), starts a new publisher (a restarted
    driver): the messages it published before this subscription matched it never arrive,
    and no middleware event reports them; it appeared after this subscription did, so all
    of them count. The first publisher seen may be older than the subscription: of its
    earlier messages, those published since the subscription was created count, as many as
    fit between then and its first message at the rate its next message shows. One
    publisher at a time is assumed: rclpy's message info does not say which publisher sent
    a message.
    """

    def __init__(self, events: QosEvents) -> None:
        self._events = events
        self._since_ns = time.time_ns()
        self._last: int | None = None
        self._first: tuple[int, int] | None = None
        self._matches = 0
        self._new_publisher = False

    def matched(self, info: QoSSubscriptionMatchedInfo) -> None:
        """The subscription's matched event: a publisher came (or went)."""
        if info.total_count > self._matches:
            self._matches = info.total_count
            self._new_publisher = True

    def see(self, info: Mapping[str, Any]) -> None:
        """The message info of one message (rclpy's: sequence number, source timestamp)."""
        seq = info.get("publication_sequence_number")
        if not seq:  # a middleware that does not number its messages
            return
        lost = 0
        if self._first is not None:
            lost += self._since_created(self._first, seq, info["source_timestamp"])
            self._first = None
        last, self._last = self._last, seq
        new, self._new_publisher = self._new_publisher, False
        if last is None:
            if seq > 1:
                self._first = (seq, info["source_timestamp"])
        elif seq <= last or (new and seq != last + 1):
            lost += seq - 1
        else:
            lost += seq - last - 1
        if lost:
            self._events.lost += lost

    def _since_created(self, first: tuple[int, int], seq: int, source_ns: int) -> int:
        """Of the messages the first publisher sent before its first one here (``first``:
        sequence number, source time), those sent since this subscription was created."""
        first_seq, first_ns = first
        if seq <= first_seq or source_ns <= first_ns:
            return 0
        period_ns = (source_ns - first_ns) / (seq - first_seq)
        published_since = int((first_ns - self._since_ns) / period_ns)
        return min(first_seq - 1, max(0, published_since))


class WithInfo:
    """A subscription callback taking each message with its message info.

    rclpy calls a callback of two parameters with (message, info); the events executor of
    rclpy 7.1 passes the pair as one tuple. This takes either.
    """

    __signature__ = inspect.Signature(
        [inspect.Parameter(n, inspect.Parameter.POSITIONAL_ONLY) for n in ("message", "info")]
    )

    def __init__(self, callback: Callable[[bytes, Mapping[str, Any]], None]) -> None:
        self._callback = callback

    def __call__(self, *args: Any) -> None:
        message, info = args if len(args) == 2 else args[0]
        self._callback(message, info)


def steady_timer(node: Node, callback: Callable[[], None]) -> Timer:
    """The diagnostics timer: steady time, so it keeps going when a simulated clock stops."""
    return node.create_timer(
        DIAGNOSTICS_PERIOD_S, callback, clock=Clock(clock_type=ClockType.STEADY_TIME)
    )


def xyz(vector: Any) -> FloatArray:
    """A geometry_msgs Vector3 as a (3,) array."""
    return np.array([vector.x, vector.y, vector.z], dtype=np.float64)


def fmt(value: float, digits: int = 6) -> str:
    """A number for a diagnostics value ('nan' stays readable)."""
    return f"{value:.{digits}g}" if math.isfinite(value) else str(value)


def fmt3(values: Sequence[float] | FloatArray, digits: int = 6) -> str:
    return "[" + ", ".join(fmt(float(v), digits) for v in values) + "]"


class StartupError(Exception):
    """An executable cannot start (rcl refused its arguments); the message says why."""


CONFIG_ERRORS: tuple[type[BaseException], ...] = (
    StartupError,
    ParameterException,
    ParameterFileError,
    ValueError,
)


def parameter_help(specs: Sequence[ParamSpec]) -> str:
    """The parameter list of a node's --help, from its specs."""
    listed = []
    for spec in specs:
        text = spec.description
        if spec.choices:
            text += f" (one of: {', '.join(spec.choices)})"
        elif spec.low is not None and spec.high is not None:
            text += f" (within {spec.low:g}..{spec.high:g})"
        listed.append((spec.name, spec.default, text))
    return startup.parameter_lines(listed)


def init_ros(args: Sequence[str], kernels: bool = True) -> threading.Event:
    """``rclpy.init`` for an executable; SIGINT and SIGTERM set the returned event (from the
    program's first line on: :mod:`gx2_driver.startup`).

    With ``kernels`` (a filter node), the compiled kernels are compiled, or loaded from
    numba's cache, here, before any subscription exists: not in the first callbacks; and a
    stop that hangs prints the threads' stacks (:func:`gx2_driver.startup.dump_if_stuck`). The
    recorder passes False: it is never cut short while it closes its bag.

    rclpy's own handlers shut the context down from under a running executor, whose take
    of a message then fails with a traceback; here the spin loop sees the event, returns,
    and the caller destroys the nodes and shuts down in order.

    Raises
    ------
    StartupError
        rcl refused to start (what it said, on one line).
    """
    stop = startup.stop_event()
    try:
        rclpy.init(args=list(args), signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as error:
        raise StartupError(startup.rcl_error_text(error)) from None
    if kernels:
        navigation.warm_up()
        startup.dump_if_stuck()  # after the kernels: a first compilation takes a while
    return stop


def process_age_s() -> float:
    """Seconds since this process started (Linux: from /proc; elsewhere NaN)."""
    try:
        stat = Path("/proc/self/stat").read_text()
        start_ticks = int(stat.rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return math.nan
    return uptime - start_ticks / os.sysconf("SC_CLK_TCK")


def freeze_start_up() -> None:
    """Take the objects made until now (modules, compiled kernels, nodes) out of the garbage
    collector's passes: they stay for the life of the process, and a full pass over tens of
    thousands of them would interrupt a running node for milliseconds."""
    gc.collect()
    gc.freeze()


def make_executor(context: Context | None = None) -> Executor:
    """The executor of the filter nodes: rclpy's events executor where it exists.

    The events executor (C++, in rclpy since Jazzy 7.1.4) serves each message as its event
    arrives, in arrival order, without the Python wait-set loop that the
    SingleThreadedExecutor runs per message (its cost is in ``make bench``).
    ``INALIGN_EXECUTOR=single`` selects the SingleThreadedExecutor instead.
    """
    if os.environ.get("INALIGN_EXECUTOR", "events") != "single":
        try:
            from rclpy.experimental.events_executor import EventsExecutor
        except ImportError:  # an rclpy older than 7.1.4
            pass
        else:
            return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


def spin(executor: Executor, stop: threading.Event) -> None:
    """Spin until ``stop`` is set or the context shuts down (which sets ``stop``).

    Idle, the loop looks at ``stop`` ten times a second. It asks nothing of the context
    per message: ``Context.ok()`` takes two locks a call.
    """
    executor.context.on_shutdown(stop.set)
    try:
        while not stop.is_set():
            executor.spin_once(timeout_sec=STOP_POLL_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


def run_nodes(
    name: str,
    description: str,
    specs: Sequence[ParamSpec],
    factories: Sequence[Callable[[], Node]],
    argv: Sequence[str] | None = None,
) -> int:
    """`ros2 run` entry: create the nodes, spin until SIGINT or SIGTERM, then shut down
    without a trace; ``--help`` prints the usage, ``description`` and the parameters.

    A configuration the nodes refuse (wrong parameter type or value, a parameter file that
    does not parse, an unreadable calibration) ends in one line on stderr and exit status 1.
    """
    args = startup.node_arguments(name, description, parameter_help(specs), argv)
    if isinstance(args, int):
        return args
    nodes: list[Node] = []
    try:
        try:
            stop = init_ros(args)
            if stop.is_set():
                return 0
            for factory in factories:
                nodes.append(factory())
        except CONFIG_ERRORS as error:
            print(f"{name}: {error}", file=sys.stderr)
            return 1
        executor = make_executor()
        started = process_age_s()
        for node in nodes:
            executor.add_node(node)
            node.get_logger().info(f"ready, {started:.2f} s after the process started")
        freeze_start_up()
        spin(executor, stop)
        executor.shutdown()
    except KeyboardInterrupt:
        pass
    finally:
        for node in reversed(nodes):
            node.destroy_node()
        try_shutdown()
    return 0


# (stamp s, gyro (3 floats) rad/s, accel (3 floats) m/s², frame id) of an imu/data_raw message.
ImuCallback = Callable[[float, Sequence[float], Sequence[float], str], None]


class SensorSubscriptions:
    """imu/mag, then imu/data_raw, with sensor-data QoS (the order matters: see MagPairing).

    Magnetometer samples go to ``mag``, for ``on_imu`` to take with its IMU sample. A node
    that needs no magnetometer for a while stops listening to it (:meth:`stop_mag`): each
    message costs the driver a delivery and the node a wake-up.

    The messages are taken serialised and decoded by :class:`inalign_nodes.cdr.MessageDecoder`
    (the layout the replay reads from bags), which costs a fraction of building rclpy message
    objects; a message in another layout is deserialised by rclpy.
    """

    def __init__(self, node: Node, on_imu: ImuCallback, mag: MagPairing, events: QosEvents) -> None:
        self._node = node
        self._mag = mag
        self._events = events
        self._imu_decoder = cdr.MessageDecoder(cdr.IMU_TYPE)
        self._mag_decoder = cdr.MessageDecoder(cdr.MAG_TYPE)
        self._on_imu = on_imu
        self._mag_subscription: Subscription | None = None
        self.start_mag()
        self._imu_missed = MissedMessages(events)
        node.create_subscription(
            Imu,
            "imu/data_raw",
            WithInfo(self._imu_raw),
            SENSOR_QOS,
            event_callbacks=events.subscription(self._imu_missed),
            raw=True,
        )

    @property
    def listening_to_mag(self) -> bool:
        return self._mag_subscription is not None

    def start_mag(self) -> None:
        """Listen to imu/mag (again).

        Subscribed again, it comes after imu/data_raw: a SingleThreadedExecutor then serves
        an IMU message before a magnetometer message waiting with it, which MagPairing's
        stamps still pair as the bag reader does while the executor alternates the two.
        """
        if self._mag_subscription is None:
            self._mag_missed = MissedMessages(self._events)
            self._mag_subscription = self._node.create_subscription(
                MagneticField,
                "imu/mag",
                WithInfo(self._mag_raw),
                SENSOR_QOS,
                event_callbacks=self._events.subscription(self._mag_missed),
                raw=True,
            )

    def stop_mag(self) -> None:
        """Stop listening to imu/mag (nothing pending is kept)."""
        if self._mag_subscription is not None:
            self._node.destroy_subscription(self._mag_subscription)
            self._mag_subscription = None
            self._mag.clear()

    def _imu_raw(self, raw: bytes, info: Mapping[str, Any]) -> None:
        self._imu_missed.see(info)
        decoded = self._imu_decoder(raw)
        if decoded is None:
            decoded = _deserialised(raw, Imu)
        stamp, v, frame_id = decoded
        self._on_imu(stamp, v[13:16], v[25:28], frame_id)

    def _mag_raw(self, raw: bytes, info: Mapping[str, Any]) -> None:
        self._mag_missed.see(info)
        decoded = self._mag_decoder(raw)
        if decoded is None:
            decoded = _deserialised(raw, MagneticField)
        self._mag.add(decoded[0], decoded[1][0:3])


def _deserialised(raw: bytes, msg_type: Any) -> tuple[float, tuple[float, ...], str]:
    """(stamp, float fields, frame id) of a message rclpy deserialises."""
    message = deserialize_message(raw, msg_type)
    stamp = stamp_seconds(message.header.stamp)
    return stamp, tuple(row_of(message).tolist()), message.header.frame_id
