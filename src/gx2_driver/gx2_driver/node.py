"""gx2_node: the ROS 2 face of a 3DM-GX2, publishing what the serial device delivers."""

from __future__ import annotations

import gc
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import try_shutdown
from sensor_msgs.msg import Imu, MagneticField
from std_srvs.srv import Trigger

from gx2_driver import messages as m
from gx2_driver import protocol as p
from gx2_driver import startup
from gx2_driver.device import Gx2ConfigError, Gx2Device, Gx2Error, Gx2Event, Gx2Sample

RECORDS = {"C2": 0xC2, "C8": 0xC8, "CB": 0xCB, "CC": 0xCC, "D3": 0xD3}
ORIENTATION_RECORDS = {0xC8, 0xCC}
GYRO_BIAS_CAPTURE_S = 10.0

# Placeholders for a GX2-class unit at 100 Hz (no datasheet figures were found:
# docs/gx2-protocol.md §14): REP-145 names.
DEFAULT_STDDEV = {
    "linear_acceleration_stddev": 0.02,  # m/s²
    "angular_velocity_stddev": 0.006,  # rad/s
    "magnetic_field_stddev": 2.0e-7,  # T
    "orientation_stddev": 0.01,  # rad
}


@dataclass(frozen=True)
class _Param:
    """One parameter of the node: name, default (its type is the parameter's), text, range."""

    name: str
    default: str | int | float | bool
    description: str
    read_only: bool = True
    low: float | None = None
    high: float | None = None

    def descriptor(self) -> ParameterDescriptor:
        descriptor = ParameterDescriptor(description=self.description, read_only=self.read_only)
        if self.low is not None and self.high is not None:
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=self.low, to_value=self.high, step=0.0)
            ]
        return descriptor


PARAMETERS = (
    _Param("port", "/dev/ttyUSB0", "serial device"),
    _Param("baudrate", p.BAUDRATE, "serial baud rate"),
    _Param(
        "record",
        "CB",
        "streamed record: CB accel+rate+mag, C2 accel+rate, C8 accel+rate+orientation, "
        "CC accel+rate+mag+orientation, D3 delta angle+velocity+mag",
    ),
    _Param(
        "rate_hz",
        0.0,
        "data rate to program into the device, Hz; 0 keeps the device's own",
        low=0.0,
        high=1000.0,
    ),
    _Param("frame_id", "imu_link", "frame of the IMU"),
    _Param(
        "use_enu_frame",
        True,
        "true: REP-103 FLU body / ENU world; false: the device's FRD / NED axes in frame "
        "<frame_id>_ned",
    ),
    *(
        _Param(name, default, f"{name} (REP-145), SI units", read_only=False, low=0.0, high=1e3)
        for name, default in DEFAULT_STDDEV.items()
    ),
    _Param(
        "time_offset",
        0.0,
        "offset added to every stamp, s",
        read_only=False,
        low=-10.0,
        high=10.0,
    ),
    _Param(
        "timestamp_source",
        "device",
        "device (timer through a drift filter), device_fixed (timer, offset held from the "
        "first sample) or host",
    ),
    _Param(
        "device_time_scale",
        1.0,
        "device seconds per host second: 1 for a real unit (the emulator's --speed)",
        low=0.01,
        high=100.0,
    ),
)


class Gx2Node(Node):
    """Streams one GX2 record type and publishes it as Imu / MagneticField messages."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__("gx2_node", **kwargs)  # type: ignore[arg-type]
        value = {
            spec.name: self.declare_parameter(spec.name, spec.default, spec.descriptor()).value
            for spec in PARAMETERS
        }
        self.port = str(value["port"])
        baudrate = int(value["baudrate"])
        record_name = str(value["record"]).upper()
        rate_hz = float(value["rate_hz"])
        self.frame_id = str(value["frame_id"])
        self.use_enu = bool(value["use_enu_frame"])
        time_offset = float(value["time_offset"])
        source = str(value["timestamp_source"])
        time_scale = float(value["device_time_scale"])
        self._warn_undeclared_overrides()
        if record_name not in RECORDS:
            raise Gx2ConfigError(
                f"record {record_name!r} is not one of {', '.join(sorted(RECORDS))}"
            )
        if source not in ("device", "device_fixed", "host"):
            raise Gx2ConfigError(
                f"timestamp_source must be device, device_fixed or host, got {source!r}"
            )
        self.record = RECORDS[record_name]
        if not self.use_enu:
            self.frame_id = f"{self.frame_id}_ned"
        self._accel_var = self._gyro_var = self._mag_var = self._orientation_var = 0.0
        self._read_stddevs()
        self.add_on_set_parameters_callback(self._on_parameters)

        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE
        )
        self.pub_raw = self.create_publisher(Imu, "imu/data_raw", qos)
        self.pub_mag = self.create_publisher(MagneticField, "imu/mag", qos)
        self.pub_data = (
            self.create_publisher(Imu, "imu/data", qos)
            if self.record in ORIENTATION_RECORDS
            else None
        )
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._imu_bytes = m.MessageBytes(self.frame_id, m.IMU_DOUBLES)
        self._mag_bytes = m.MessageBytes(self.frame_id, m.MAG_DOUBLES)
        self._events_lock = threading.Lock()
        self._last_event = ""
        self._open_failures_logged = 0
        self.device = Gx2Device(
            self.port,
            baudrate=baudrate,
            record=self.record,
            rate_hz=rate_hz if rate_hz > 0.0 else None,
            time_offset=time_offset,
            timestamp_source=source,  # type: ignore[arg-type]
            use_enu_frame=self.use_enu,
            on_sample=self._on_sample,
            on_event=self._on_event,
            time_scale=time_scale,
        )
        self.create_service(Trigger, "imu/capture_gyro_bias", self._capture_gyro_bias)
        self.create_timer(1.0, self._publish_diagnostics)
        self.device.start()

    def _warn_undeclared_overrides(self) -> None:
        """A warning for each value given to the node (file, -p) that nothing declares.

        A parameter file for the whole graph gives every node the filter nodes' shared `/**`
        keys as well: those are not typos, and inalign_nodes (when installed) knows them.
        """
        undeclared = set(self._parameter_overrides) - set(self._parameters)
        try:
            from inalign_nodes.params import unknown_parameter_warnings
        except ImportError:  # the driver on its own: nothing else could want them
            warnings = [
                f"parameter {n} is not one of gx2_node's: ignored" for n in sorted(undeclared)
            ]
        else:
            warnings = unknown_parameter_warnings(undeclared)
        for warning in warnings:
            self.get_logger().warning(warning)

    def _read_stddevs(self) -> None:
        self._set_stddevs({n: float(self.get_parameter(n).value) for n in DEFAULT_STDDEV})

    def _set_stddevs(self, stddev: dict[str, float]) -> None:
        """Covariance diagonals of the published messages (REP-145 stddev parameters)."""
        variance = {name: value**2 for name, value in stddev.items()}
        self._accel_var = variance.get("linear_acceleration_stddev", self._accel_var)
        self._gyro_var = variance.get("angular_velocity_stddev", self._gyro_var)
        self._mag_var = variance.get("magnetic_field_stddev", self._mag_var)
        self._orientation_var = variance.get("orientation_stddev", self._orientation_var)

    def _on_parameters(self, parameters: Sequence[Parameter]) -> SetParametersResult:
        stddev = {x.name: float(x.value) for x in parameters if x.name in DEFAULT_STDDEV}
        self._set_stddevs(stddev)
        for parameter in parameters:
            if parameter.name == "time_offset":
                self.device.time_offset = float(parameter.value)
        return SetParametersResult(successful=True)

    # ----------------------------------------------------------------- reader-thread side

    def _on_sample(self, sample: Gx2Sample) -> None:
        # Serialised here (gx2_driver.messages) and published as bytes. Of the Imu fields
        # only those the record gives are set; the orientation is (0, 0, 0, 1), a message's
        # default, with covariance -1 (REP-145: none in imu/data_raw).
        values = [0.0] * m.IMU_DOUBLES
        values[m.IMU_ORIENTATION + 3] = 1.0
        values[m.IMU_ORIENTATION_COV] = -1.0
        values[m.IMU_GYRO : m.IMU_GYRO + 3] = sample.gyro_rad_s.tolist()
        values[m.IMU_ACCEL : m.IMU_ACCEL + 3] = sample.accel_m_s2.tolist()
        for i in (0, 4, 8):
            values[m.IMU_GYRO_COV + i] = self._gyro_var
            values[m.IMU_ACCEL_COV + i] = self._accel_var
        self.pub_raw.publish(self._imu_bytes(sample.stamp, values))
        if sample.mag_t is not None and not sample.mag_invalid:
            field = [0.0] * m.MAG_DOUBLES
            field[0:3] = sample.mag_t.tolist()
            for i in (0, 4, 8):
                field[3 + i] = self._mag_var
            self.pub_mag.publish(self._mag_bytes(sample.stamp, field))
        if self.pub_data is not None and sample.orientation is not None:
            w, x, y, z = sample.orientation.tolist()
            values[m.IMU_ORIENTATION : m.IMU_ORIENTATION + 4] = x, y, z, w
            values[m.IMU_ORIENTATION_COV] = 0.0
            for i in (0, 4, 8):
                values[m.IMU_ORIENTATION_COV + i] = self._orientation_var
            self.pub_data.publish(self._imu_bytes(sample.stamp, values))

    def _on_event(self, event: Gx2Event) -> None:
        with self._events_lock:
            self._last_event = event.message
        logger = self.get_logger()
        if event.kind == "open_failed":
            # One clear line at first, then a reminder every 30 attempts while it retries.
            if self._open_failures_logged % 30 == 0:
                logger.error(f"{event.message} (retrying)")
            self._open_failures_logged += 1
            return
        if event.kind == "connected":
            self._open_failures_logged = 0
        if event.level == "error":
            logger.error(event.message)
        elif event.level == "warn":
            logger.warning(event.message)
        elif event.kind not in ("checksum_error",):
            logger.info(event.message)

    # -------------------------------------------------------------------- executor side

    def _capture_gyro_bias(
        self, _request: Trigger.Request, response: Trigger.Response
    ) -> Trigger.Response:
        try:
            bias = self.device.capture_gyro_bias(GYRO_BIAS_CAPTURE_S)
        except Gx2Error as error:
            response.success = False
            response.message = str(error)
            return response
        response.success = True
        response.message = (
            f"gyro bias [{bias[0]:.6e}, {bias[1]:.6e}, {bias[2]:.6e}] rad/s "
            f"captured over {GYRO_BIAS_CAPTURE_S:g} s; the device subtracts it from now on"
        )
        return response

    def diagnostic_status(self) -> DiagnosticStatus:
        stats = self.device.stats
        status = DiagnosticStatus()
        status.name = f"{self.get_name()}: GX2 on {self.port}"
        identity = stats.identity
        status.hardware_id = identity.hardware_id if identity is not None else ""
        if not stats.connected:
            status.level = DiagnosticStatus.ERROR
            status.message = stats.last_error or "not connected"
        elif stats.expected_rate_hz > 0 and stats.rate_hz < 0.9 * stats.expected_rate_hz:
            status.level = DiagnosticStatus.WARN
            status.message = f"rate {stats.rate_hz:.1f} Hz below {stats.expected_rate_hz:.1f} Hz"
        else:
            status.level = DiagnosticStatus.OK
            status.message = "streaming"
        values = {
            "record": f"0x{self.record:02X}",
            "rate_hz": f"{stats.rate_hz:.2f}",
            "expected_rate_hz": f"{stats.expected_rate_hz:.2f}",
            "records": stats.records,
            "samples": stats.samples,
            "checksum_errors": stats.checksum_errors,
            "false_records": stats.false_records,
            "resyncs": stats.resyncs,
            "bytes_skipped": stats.bytes_skipped,
            "reconnects": stats.reconnects,
            "open_failures": stats.open_failures,
            "stalls": stats.stalls,
            "gaps": stats.gaps,
            "missed_cycles": stats.missed_cycles,
            "mag_invalid": stats.mag_invalid,
            "invalid_samples": stats.invalid_samples,
            "time_sync_offset_s": f"{stats.time_sync_offset_s:.6f}",
            "time_resets": stats.time_resets,
        }
        if identity is not None:
            values.update(
                model=f"{identity.model_name} {identity.model_number}",
                serial_number=identity.serial_number,
                firmware=identity.firmware,
            )
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        return status

    def _publish_diagnostics(self) -> None:
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [self.diagnostic_status()]
        self.pub_diag.publish(array)

    def destroy_node(self) -> None:
        self.device.stop()
        super().destroy_node()


DESCRIPTION = (
    "The ROS 2 driver of a MicroStrain 3DM-GX2 / Inertia-Link on a serial port: publishes "
    "imu/data_raw, imu/mag, imu/data (records with the orientation) and /diagnostics, "
    "serves imu/capture_gyro_bias. Runs until SIGINT or SIGTERM."
)
STARTUP_ERRORS: tuple[type[BaseException], ...] = (Gx2ConfigError, ParameterException)
# How often the spinning executable looks whether it was asked to stop, s.
STOP_POLL_S = 0.1


def main(argv: Sequence[str] | None = None) -> int:
    """`ros2 run gx2_driver gx2_node`: runs until SIGINT or SIGTERM, then stops the reader
    thread (its last records still published) before the node and the context go."""
    listing = startup.parameter_lines([(s.name, s.default, s.description) for s in PARAMETERS])
    args = startup.node_arguments("gx2_node", DESCRIPTION, listing, argv)
    if isinstance(args, int):
        return args
    stop = startup.stop_event()
    if stop.is_set():
        return 0
    startup.dump_if_stuck()
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as error:
        print(f"gx2_node: {startup.rcl_error_text(error)}", file=sys.stderr)
        return 1
    node: Gx2Node | None = None
    executor: MultiThreadedExecutor | None = None
    try:
        try:
            node = Gx2Node()
        except STARTUP_ERRORS as error:
            print(f"gx2_node: {error}", file=sys.stderr)
            return 1
        executor = MultiThreadedExecutor(num_threads=2)
        executor.add_node(node)
        executor.context.on_shutdown(stop.set)
        # What start-up made stays for the process's life: out of the collector's passes.
        gc.collect()
        gc.freeze()
        while not stop.is_set():
            executor.spin_once(timeout_sec=STOP_POLL_S)
    except ExternalShutdownException:
        pass
    finally:
        if node is not None:
            node.device.stop()
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
