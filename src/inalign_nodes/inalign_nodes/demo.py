"""`inalign_demo` (`make demo`): the live graph on an emulated pendulum, recorded and replayed.

One command, in a fresh output directory (default ``out/demo/`` at the repository root):

1. **live** -- ``inalign_recorder``, ``alignment_node``, ``strapdown_node`` and ``gx2_node``
   start as separate processes, each the installed console script that ``ros2 run`` would
   execute, on a private ROS domain (``ROS_DOMAIN_ID`` if set, else random in 1..100)
   limited to this host. The driver starts before its device exists (it logs that the port
   is missing and retries every 0.1-0.5 s, so no rest is lost). Once the demo's own node sees
   every subscription in place, ``gx2_emulator`` puts a GX2 on a pseudo-terminal
   (``OUT/gx2``) playing the simulator's ``static-pendulum`` (``--rest`` s of rest, then the
   swing) ``--speed`` times faster than real time; the driver is told the same factor
   (``device_time_scale``), so its device clock stays consistent. The recorder writes
   everything the three nodes publish into ``OUT/live/bag``. When the swing is over, the
   driver and the emulator get SIGINT; the filters then finish what is queued (their
   diagnostics counters stand still, the result is in, the strapdown node navigates) and
   get SIGINT too, the recorder last. Every process gets SIGKILL if it has not exited
   ``STOP_TIMEOUT_S`` after its SIGINT.
2. **truth** -- the emulator plays :mod:`inalign_core.simulate` with the demo's seed, so the
   demo runs the same simulation in-process and finds each recorded sample in it by value
   (the wire rounds to float32; a late start or a dropped sample cannot shift the match).
   ``OUT/input_bag`` holds the recorded ``/imu/data_raw`` and ``/imu/mag`` messages byte for
   byte, at their recorded stamps, with ``/truth/pose`` of the very same samples and the
   simulator's metadata (``inalign.truth``, with where the recording starts in the
   simulation, so that the report re-runs it for the exact true bias path).
3. **replay** -- ``inalign replay OUT/input_bag --params OUT/params.yaml --mode
   coarse|paper|full`` into ``OUT/replay_<mode>``, the three in parallel.
4. **report** -- ``inalign report`` over the three replays and the live run (``OUT/live``:
   ``bag/`` is the recording, ``alignment.json`` is made from the live ``alignment/result``
   and the alignment node's diagnostics) into ``OUT/report``. The table of errors against
   the truth is printed, then how far the live graph's result is from the full-mode replay
   of the samples it consumed (zero when the nodes kept up: the same code on the same
   samples), and the path of ``OUT/report/index.html``.

Exit status 0 when everything aligned, 2 when an alignment failed, 1 on an error, 130 after
Ctrl-C (or SIGTERM, SIGHUP), which at any point stops every process the demo started, in
order. Each child runs in its own process group (a terminal's Ctrl-C reaches it once, from
the demo) and gets SIGTERM should the demo itself die. Their output is in ``OUT/logs/``,
their PIDs and exit statuses in ``OUT/logs/pids.txt`` (``started NAME PID``, ``exited NAME
PID STATUS``).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from gx2_driver import startup
from inalign_core.rotation import quat_from_xyzw, quat_to_euler, quat_to_xyzw
from inalign_core.types import FloatArray
from inalign_nodes import params

SCENARIO = "static-pendulum"
RATE_HZ = 100.0
MODES = ("coarse", "paper", "full")
# The emulator's scenario runs this much beyond the swing the demo records, so that the
# graph never sees the held last sample of a finished simulation.
SCENARIO_MARGIN_S = 10.0
# Device seconds recorded after the swing (the nodes drain their queues meanwhile).
TAIL_S = 1.0
STOP_TIMEOUT_S = 10.0
READY_TIMEOUT_S = 60.0
# After the source stops: the filters' counters standing still this long (their diagnostics
# come once a second) means their queues are empty; give up after DRAIN_TIMEOUT_S.
DRAIN_STILL_S = 2.5
DRAIN_TIMEOUT_S = 60.0
FILTER_NODES = ("alignment_node", "strapdown_node")
# The driver before its device (it would report the port vanishing), the filters next, the
# recorder last: it writes what is still on its way.
STOP_ORDER: tuple[tuple[str, ...], ...] = (
    ("gx2_node",),
    ("gx2_emulator",),
    FILTER_NODES,
    ("inalign_recorder",),
)
MARKER = ".inalign_demo"
EXIT_OK, EXIT_ERROR, EXIT_NOT_ALIGNED, EXIT_INTERRUPTED = 0, 1, 2, 130
_DEG_H = math.degrees(1.0) * 3600.0
_MG = 1e3 / 9.80665
# float32 on the wire: relative and absolute tolerance of a recorded value.
_WIRE_RTOL, _WIRE_ATOL = 1e-6, 1e-9


class DemoError(Exception):
    """The demo cannot go on (a process died, a file is missing); the message says why."""


class Interrupted(Exception):
    """Ctrl-C, SIGTERM or SIGHUP: stop everything and exit 130."""


def say(text: str) -> None:
    print(text, flush=True)


# ------------------------------------------------------------------------------ signals


class StopRequest:
    """SIGINT, SIGTERM and SIGHUP set a flag the demo polls at every wait, never raising
    in the middle of starting or stopping a process."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            self._previous[signum] = signal.signal(signum, self._on_signal)

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        if self.signal is None:
            # os.write: a print here could re-enter a print the main thread is in.
            with contextlib.suppress(OSError):
                os.write(2, f"\ninalign_demo: {signal.Signals(signum).name}: stopping\n".encode())
        self.signal = signum

    def check(self) -> None:
        if self.signal is not None:
            raise Interrupted()

    def sleep(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while True:
            self.check()
            left = deadline - time.monotonic()
            if left <= 0.0:
                return
            time.sleep(min(left, 0.05))


# ---------------------------------------------------------------------------- processes


def die_with_parent() -> Callable[[], None] | None:
    """A function for the child to run before exec: SIGTERM to it when the demo dies.

    Linux's PR_SET_PDEATHSIG; None elsewhere. prctl is looked up here, in the parent, so
    that the child, forked from a process with ROS threads, only makes the call.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    pr_set_pdeathsig, sigterm = 1, int(signal.SIGTERM)

    def preexec() -> None:
        prctl(pr_set_pdeathsig, sigterm)

    return preexec


def executable(package: str, name: str) -> Path:
    """The console script `ros2 run <package> <name>` executes: <prefix>/lib/<package>/<name>."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        path = Path(get_package_prefix(package)) / "lib" / package / name
    except PackageNotFoundError:
        raise DemoError(
            f"package {package} is not installed (run 'make setup', then '. ros2_ws/activate')"
        ) from None
    if not path.is_file():
        raise DemoError(f"{path} is missing (run 'make setup')")
    return path


@dataclass
class Child:
    """A started process: name, Popen, log file."""

    name: str
    popen: subprocess.Popen[bytes]
    log: Path
    reaped: bool = False  # its exit status is in pids.txt

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(f"    {line}" for line in text[-lines:])


class Children:
    """Every process the demo starts, each in its own process group, logged to a file."""

    def __init__(self, env: dict[str, str], log_dir: Path, stop: StopRequest) -> None:
        self.env = env
        self.log_dir = log_dir
        self.stop_request = stop
        self.started: list[Child] = []
        self.pid_file = log_dir / "pids.txt"
        self._preexec = die_with_parent()

    def start(self, name: str, argv: Sequence[str | Path]) -> Child:
        log = self.log_dir / f"{name}.log"
        with log.open("wb") as out:
            popen = subprocess.Popen(
                [str(a) for a in argv],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                env=self.env,
                process_group=0,
                preexec_fn=self._preexec,
            )
        child = Child(name, popen, log)
        self.started.append(child)
        self._note(f"started {name} {popen.pid}")
        return child

    def _note(self, line: str) -> None:
        with self.pid_file.open("a") as f:
            f.write(line + "\n")

    def _reaped(self, child: Child) -> None:
        code = child.popen.poll()
        if code is not None and not child.reaped:
            child.reaped = True
            self._note(f"exited {child.name} {child.popen.pid} {code}")

    def stop(self, children: Sequence[Child], timeout_s: float = STOP_TIMEOUT_S) -> list[str]:
        """SIGINT to each, then wait; SIGKILL (whole group) what is left. Names killed."""
        for child in children:
            if child.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.popen.pid, signal.SIGINT)
        deadline = time.monotonic() + timeout_s
        killed = []
        for child in children:
            try:
                child.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.popen.pid, signal.SIGKILL)
                child.popen.wait()
                killed.append(child.name)
            self._reaped(child)
        return killed

    def stop_all(self) -> list[str]:
        """Stop what still runs, the newest first (the recorder, started first, last)."""
        return self.stop([c for c in reversed(self.started) if not c.reaped])

    def run(self, name: str, argv: Sequence[str | Path]) -> int:
        """Start one process and wait for it (interruptible)."""
        return self.wait([self.start(name, argv)])[0]

    def wait(self, children: Sequence[Child]) -> list[int]:
        """Wait for all of them; Ctrl-C meanwhile raises Interrupted."""
        while any(c.popen.poll() is None for c in children):
            self.stop_request.sleep(0.1)
        for child in children:
            self._reaped(child)
        return [int(c.popen.returncode) for c in children]


# ------------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class DemoConfig:
    """What one demo run does."""

    output: Path
    speed: float
    rest_s: float
    swing_s: float
    seed: int
    domain_id: int
    readme: Path | None = None  # a file whose demo table the run's table replaces

    @property
    def scenario_duration_s(self) -> float:
        return self.rest_s + self.swing_s + SCENARIO_MARGIN_S

    def scenario(self) -> Any:
        from inalign_core.simulate import make_scenario

        return make_scenario(
            SCENARIO, rest_s=self.rest_s, duration_s=self.scenario_duration_s, rate_hz=RATE_HZ
        )


def repo_root() -> Path:
    """The checkout the demo is installed from (ros2_ws/install/<pkg> lies inside it)."""
    candidates = []
    with contextlib.suppress(Exception):
        from ament_index_python.packages import get_package_prefix

        candidates.append(Path(get_package_prefix("inalign_nodes")).resolve().parents[2])
    candidates += [Path.cwd(), *Path.cwd().parents]
    for path in candidates:
        if (path / "Makefile").is_file() and (path / "ros2_ws").is_dir():
            return path
    return Path.cwd()


def prepare_output(path: Path) -> Path:
    """An empty directory at `path`; an earlier demo output there is replaced."""
    path = path.resolve()
    if path.exists():
        if not path.is_dir():
            raise DemoError(f"{path} exists and is not a directory")
        if any(path.iterdir()) and not (path / MARKER).exists():
            raise DemoError(f"{path} exists and is not an inalign_demo output: choose another")
        shutil.rmtree(path)
    path.mkdir(parents=True)
    (path / MARKER).write_text("written by inalign_demo; replaced by the next run\n")
    (path / "logs").mkdir()
    return path


def write_params(cfg: DemoConfig, link: Path) -> Path:
    """The nodes' parameter file: the scenario's site (shared), windows that fit its rest."""
    sc = cfg.scenario()
    shared = {
        "mode": "full",
        "latitude_deg": float(sc.lat_deg),
        "longitude_deg": float(sc.lon_deg),
        "height_m": float(sc.height_m),
        "declination_deg": float(sc.declination_deg),
    }
    # The window ends when the swing starts: the longest rest the graph can see.
    align = {
        "min_static_s": round(min(10.0, 0.5 * cfg.rest_s), 3),
        "max_static_s": round(cfg.rest_s + 60.0, 3),
        "coarse_s": round(min(5.0, 0.25 * cfg.rest_s), 3),
    }
    doc = {
        "/**": {"ros__parameters": shared},
        # Stamps from the device timer alone (the offset of the first sample held): the
        # host's scheduling does not reach them, and the same seed records the same data.
        "gx2_node": {
            "ros__parameters": {
                "port": str(link),
                "device_time_scale": cfg.speed,
                "timestamp_source": "device_fixed",
            }
        },
        "alignment_node": {"ros__parameters": align},
    }
    path = cfg.output / "params.yaml"
    header = "# inalign_demo: the nodes' parameters (also given to `inalign replay --params`)\n"
    path.write_text(header + yaml.safe_dump(doc, sort_keys=False))
    return path


def child_environment(domain_id: int) -> dict[str, str]:
    """This process's environment on a private domain, discovery limited to this host."""
    env = dict(os.environ)
    env.pop("ROS_LOCALHOST_ONLY", None)  # superseded in Jazzy; mixing both warns
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_STATIC_PEERS"] = ""
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    return env


def pick_domain_id() -> int:
    given = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if given:
        try:
            value = int(given)
        except ValueError:
            raise DemoError(f"ROS_DOMAIN_ID={given!r} is not a number") from None
        if not 0 <= value <= 232:
            raise DemoError(f"ROS_DOMAIN_ID={value} is outside 0..232")
        return value
    return random.randint(1, 100)


# ---------------------------------------------------------------------------- live phase


class Listener:
    """The demo's own node: sees the graph come up and takes the latched alignment/result."""

    def __init__(self, domain_id: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import qos_profile_sensor_data
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import Imu

        from inalign_nodes.node_support import LATCHED_QOS

        self.context = Context()
        rclpy.init(
            context=self.context,
            domain_id=domain_id,
            signal_handler_options=SignalHandlerOptions.NO,
        )
        self.node = rclpy.create_node("inalign_demo", context=self.context)
        from diagnostic_msgs.msg import DiagnosticArray

        self.result: Any = None
        # The last diagnostics of each node, by node name: {key: value}.
        self.diagnostics: dict[str, dict[str, str]] = {}
        # Stamps of the first and the latest raw sample seen, s.
        self.first_stamp_s: float | None = None
        self.last_stamp_s: float | None = None
        self.node.create_subscription(Imu, "/alignment/result", self._on_result, LATCHED_QOS)
        sensor_qos = qos_profile_sensor_data
        self.node.create_subscription(Imu, "/imu/data_raw", self._on_sample, sensor_qos)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_result(self, message: Any) -> None:
        self.result = message

    def _on_sample(self, message: Any) -> None:
        stamp = message.header.stamp.sec + message.header.stamp.nanosec * 1e-9
        if self.first_stamp_s is None:
            self.first_stamp_s = stamp
        self.last_stamp_s = stamp

    def scenario_s(self) -> float:
        """Device seconds streamed so far (the scenario begins with the stream)."""
        if self.first_stamp_s is None or self.last_stamp_s is None:
            return 0.0
        return self.last_stamp_s - self.first_stamp_s

    def _on_diagnostics(self, message: Any) -> None:
        for status in message.status:
            node = str(status.name).split(":", 1)[0]
            values = {str(kv.key): str(kv.value) for kv in status.values}
            self.diagnostics[node] = {"message": str(status.message), **values}

    def counter(self, node: str, key: str) -> int:
        text = self.diagnostics.get(node, {}).get(key, "0")
        return int(text) if text.isdigit() else 0

    def spin(self, seconds: float) -> None:
        self.executor.spin_once(timeout_sec=seconds)

    def subscribers(self, topic: str) -> int:
        return int(self.node.count_subscribers(topic))

    def published_topics(self, node_names: Sequence[str]) -> set[str]:
        topics: set[str] = set()
        for name in node_names:
            with contextlib.suppress(Exception):
                for topic, _ in self.node.get_publisher_names_and_types_by_node(name, "/"):
                    topics.add(topic)
        return topics - {"/rosout", "/parameter_events"}

    def close(self) -> None:
        from rclpy.utilities import try_shutdown

        self.executor.shutdown()
        self.node.destroy_node()
        try_shutdown(context=self.context)


@dataclass
class LiveRun:
    """What the live phase produced."""

    bag: Path
    result: Any  # sensor_msgs/Imu bundle of alignment/result, or None
    wall_s: float
    missing_topics: list[str] = field(default_factory=list)
    killed: list[str] = field(default_factory=list)
    taken: dict[str, int] = field(default_factory=dict)  # IMU messages each filter took
    recorded: dict[str, int] = field(default_factory=dict)  # messages per recorded topic


def _check_alive(children: Sequence[Child]) -> None:
    for child in children:
        code = child.popen.poll()
        if code is not None:
            raise DemoError(
                f"{child.name} exited with status {code} during the live phase; its log "
                f"({child.log}) ends:\n{child.tail()}"
            )


def drain(listener: Listener, filters: Sequence[Child], stop: StopRequest) -> None:
    """Wait until the filters have taken every sample (their counters stand still) and the
    strapdown node navigates from the result, or DRAIN_TIMEOUT_S."""
    deadline = time.monotonic() + DRAIN_TIMEOUT_S
    last: tuple[int, ...] = ()
    still_since = time.monotonic()
    while time.monotonic() < deadline:
        stop.check()
        _check_alive(filters)
        listener.spin(0.05)
        counts = tuple(listener.counter(n, "imu_messages") for n in FILTER_NODES)
        if counts != last:
            last, still_since = counts, time.monotonic()
        navigating = listener.diagnostics.get("strapdown_node", {}).get("state") == "navigating"
        failed = listener.diagnostics.get("alignment_node", {}).get("state") == "failed"
        done = failed or (listener.result is not None and navigating)
        if done and time.monotonic() - still_since > DRAIN_STILL_S:
            return
    say(f"[live] warning: the filters were still busy after {DRAIN_TIMEOUT_S:g} s")


def run_live(cfg: DemoConfig, procs: Children, params_file: Path, stop: StopRequest) -> LiveRun:
    """Start the graph and the emulator, wait for the result and the swing, stop them all."""
    link = cfg.output / "gx2"
    bag = cfg.output / "live" / "bag"
    bag.parent.mkdir()
    ros_params = ["--ros-args", "--params-file", str(params_file)]
    say(
        f"[live] ROS_DOMAIN_ID {cfg.domain_id} (this host only): starting inalign_recorder, "
        "alignment_node, strapdown_node, gx2_node"
    )
    started = time.monotonic()
    listener = Listener(cfg.domain_id)
    live: list[Child] = []
    killed: list[str] = []
    try:
        live.append(
            procs.start(
                "inalign_recorder",
                [
                    executable("inalign_nodes", "inalign_recorder"),
                    *("--ros-args", "-p", f"output:={bag}"),
                ],
            )
        )
        live.append(
            procs.start(
                "alignment_node", [executable("inalign_nodes", "alignment_node"), *ros_params]
            )
        )
        live.append(
            procs.start(
                "strapdown_node", [executable("inalign_nodes", "strapdown_node"), *ros_params]
            )
        )
        # Before the device exists: it retries the port, and loses no rest once it appears.
        live.append(procs.start("gx2_node", [executable("gx2_driver", "gx2_node"), *ros_params]))
        # Up and connected: the filters and the recorder subscribe to the driver's samples,
        # the strapdown node and the recorder (and this node) to the alignment result.
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not (
            listener.subscribers("/imu/data_raw") >= 3
            and listener.subscribers("/imu/mag") >= 3
            and listener.subscribers("/alignment/result") >= 3
            and listener.subscribers("/odometry/ins") >= 1
        ):
            stop.check()
            _check_alive(live)
            if time.monotonic() > deadline:
                raise DemoError(
                    f"the nodes did not come up within {READY_TIMEOUT_S:g} s (logs in "
                    f"{procs.log_dir})"
                )
            listener.spin(0.05)
        say(
            f"[live] gx2_emulator on {link}: {SCENARIO}, {cfg.rest_s:g} s of rest then "
            f"{cfg.swing_s:g} s of swing, seed {cfg.seed}, {cfg.speed:g}x real time"
        )
        live.append(
            procs.start(
                "gx2_emulator",
                [
                    executable("gx2_driver", "gx2_emulator"),
                    *("--link", link, "--scenario", SCENARIO, "--speed", repr(cfg.speed)),
                    *("--seed", str(cfg.seed), "--rate", repr(RATE_HZ)),
                    *("--rest", repr(cfg.rest_s), "--sim-duration", repr(cfg.scenario_duration_s)),
                    "--start-on-stream",
                ],
            )
        )
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not link.is_symlink():
            stop.check()
            _check_alive(live)
            if time.monotonic() > deadline:
                raise DemoError(f"the emulator made no {link} within {READY_TIMEOUT_S:g} s")
            time.sleep(0.02)
        # The scenario begins with the driver's stream (whenever it connects), and its time
        # is that of the samples: the same seed records the same samples.
        end_s = cfg.rest_s + cfg.swing_s + TAIL_S
        next_report = 10.0
        announced = False
        deadline = time.monotonic() + READY_TIMEOUT_S
        while listener.scenario_s() < end_s:
            stop.check()
            _check_alive(live)
            listener.spin(0.05)
            if listener.first_stamp_s is None and time.monotonic() > deadline:
                raise DemoError(
                    f"no /imu/data_raw from gx2_node within {READY_TIMEOUT_S:g} s (logs in "
                    f"{procs.log_dir})"
                )
            if listener.result is not None and not announced:
                announced = True
                say(f"[live] {_result_line(listener.result)}")
            t = listener.scenario_s()
            if next_report <= t < end_s:
                phase = "rest" if t < cfg.rest_s else "swing"
                say(f"[live] {next_report:4.0f} / {end_s:.0f} s of the scenario ({phase})")
                next_report += 10.0
        # The swing is over: stop the source (the driver before its device), let the filters
        # take what is on its way.
        for group in STOP_ORDER[:2]:
            killed += procs.stop([c for c in live if c.name in group])
        drain(listener, [c for c in live if c.name in FILTER_NODES], stop)
        if listener.result is not None and not announced:
            say(f"[live] {_result_line(listener.result)}")
        if listener.result is None:
            say("[live] warning: no alignment/result from alignment_node (see its log)")
        lost = sum(listener.counter(n, "lost_messages") for n in FILTER_NODES)
        if lost:
            say(f"[live] warning: the filters lost {lost} messages (too slow: try a lower --speed)")
        published = listener.published_topics(["alignment_node", "strapdown_node"])
        published |= {"/imu/data_raw", "/imu/mag", "/diagnostics"}  # the driver's, gone now
        taken = {n: listener.counter(n, "imu_messages") for n in FILTER_NODES}
    finally:
        for group in STOP_ORDER:
            killed += procs.stop([c for c in live if c.name in group])
        result = listener.result
        listener.close()
    recorded = _bag_topics(bag)
    missing = sorted(published - set(recorded))
    run = LiveRun(bag, result, time.monotonic() - started, missing, killed, taken, recorded)
    how = f"{', '.join(killed)} killed" if killed else "all cleanly"
    say(f"[live] stopped {len(live)} processes ({how}); recorded {', '.join(sorted(recorded))}")
    if missing:
        say(f"[live] warning: published but not recorded: {', '.join(missing)}")
    samples = recorded.get("/imu/data_raw", 0)
    for node, count in taken.items():
        if count < samples:
            say(
                f"[live] warning: {node} took {count} of the {samples} samples (it fell behind "
                "and its queue overflowed: a lower --speed keeps up)"
            )
    return run


def _result_line(message: Any) -> str:
    o = message.orientation
    rpy = np.degrees(quat_to_euler(quat_from_xyzw(np.array([o.x, o.y, o.z, o.w]))))
    return (
        f"alignment/result: roll {rpy[0]:.3f}°, pitch {rpy[1]:.3f}°, yaw {rpy[2]:.3f}° "
        f"(ENU) at {_stamp(message.header.stamp):.3f} s"
    )


def _stamp(stamp: Any) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def _bag_topics(bag: Path) -> dict[str, int]:
    """Messages per topic of a bag (topics without any left out)."""
    from rosbags.highlevel import AnyReader

    from inalign_nodes.bagio import typestore

    try:
        with AnyReader([bag], default_typestore=typestore()) as reader:
            return {c.topic: c.msgcount for c in reader.connections if c.msgcount > 0}
    except Exception as error:
        raise DemoError(f"{bag}: the recorder left no readable bag ({error})") from None


# ------------------------------------------------------------------------------- truth


@dataclass
class Simulated:
    """The simulation the emulator played: samples, truth, exact bias path, metadata."""

    stamps: FloatArray  # (N,) s
    gyro_rad_s: FloatArray  # (N, 3)
    accel_m_s2: FloatArray  # (N, 3)
    q_enu_flu: FloatArray  # (N, 4)
    pos_enu_m: FloatArray  # (N, 3)
    metadata: dict[str, Any]


def simulate(cfg: DemoConfig) -> Simulated:
    from inalign_core.simulate import iter_simulation

    parts: dict[str, list[FloatArray]] = {k: [] for k in ("t", "g", "a", "q", "p")}
    metadata: dict[str, Any] | None = None
    for chunk in iter_simulation(cfg.scenario(), imu="gx2", seed=cfg.seed):
        if metadata is None:
            metadata = chunk.metadata()
        parts["t"].append(chunk.stamps)
        parts["g"].append(chunk.gyro_rad_s)
        parts["a"].append(chunk.accel_m_s2)
        parts["q"].append(chunk.truth.q_enu_flu)
        parts["p"].append(chunk.truth.pos_enu_m)
    assert metadata is not None
    c = {k: np.concatenate(v) for k, v in parts.items()}
    return Simulated(c["t"], c["g"], c["a"], c["q"], c["p"], metadata)


@dataclass
class Recorded:
    """The raw samples of the live bag: stamps, values and the messages' bytes."""

    stamps: FloatArray  # (M,) s, header stamps
    gyro_rad_s: FloatArray  # (M, 3)
    accel_m_s2: FloatArray  # (M, 3)
    imu_raw: list[bytes]
    mag_by_stamp: dict[int, bytes]  # header stamp in ns -> MagneticField bytes


def read_recorded(bag: Path) -> Recorded:
    from rosbags.highlevel import AnyReader

    from inalign_nodes import cdr
    from inalign_nodes.bagio import IMU_TYPE, MAG_TYPE, typestore

    imu: list[bytes] = []
    mag: list[bytes] = []
    with AnyReader([bag], default_typestore=typestore()) as reader:
        wanted = {
            c.id: c.topic
            for c in reader.connections
            if (c.topic, c.msgtype) in (("/imu/data_raw", IMU_TYPE), ("/imu/mag", MAG_TYPE))
        }
        if "/imu/data_raw" not in wanted.values():
            raise DemoError(f"{bag}: no /imu/data_raw recorded (see {bag.parent.parent}/logs)")
        connections = [c for c in reader.connections if c.id in wanted]
        for connection, _, raw in reader.messages(connections=connections):
            (imu if wanted[connection.id] == "/imu/data_raw" else mag).append(bytes(raw))

        def decoded(raws: list[bytes], msgtype: str) -> tuple[FloatArray, FloatArray]:
            fast = cdr.decode(msgtype, raws)
            if fast is not None:
                return fast[0], fast[1]
            rows, stamps = [], []
            for raw in raws:  # a layout the block decoder does not take: one by one
                m: Any = reader.deserialize(raw, msgtype)
                stamps.append(_stamp(m.header.stamp))
                if msgtype == IMU_TYPE:
                    w, f = m.angular_velocity, m.linear_acceleration
                    row = np.zeros(28)
                    row[13:16] = [w.x, w.y, w.z]
                    row[25:28] = [f.x, f.y, f.z]
                else:
                    row = np.zeros(3)
                rows.append(row)
            return np.array(stamps), np.array(rows)

        t, values = decoded(imu, IMU_TYPE)
        mag_t = decoded(mag, MAG_TYPE)[0] if mag else np.zeros(0)
    order = np.argsort(t, kind="stable")
    return Recorded(
        stamps=t[order],
        gyro_rad_s=values[order, 13:16],
        accel_m_s2=values[order, 25:28],
        imu_raw=[imu[i] for i in order],
        mag_by_stamp={round(s * 1e9): raw for s, raw in zip(mag_t.tolist(), mag, strict=True)},
    )


def _wire_match(sim: FloatArray, rec: FloatArray) -> npt.NDArray[np.bool_]:
    """Rows of `rec` (..., 6) equal to `sim` (..., 6) to the wire's float32 precision."""
    close = np.abs(sim - rec) <= _WIRE_RTOL * np.abs(sim) + _WIRE_ATOL
    return np.asarray(np.all(close, axis=-1))


@dataclass
class Match:
    """Where each recorded sample is in the simulation."""

    index: npt.NDArray[np.int64]  # (M,), simulation sample of each recorded one, -1 if none
    first_sample: int
    stamp_offset_s: float  # recorded stamp - simulated stamp (median)

    @property
    def matched(self) -> int:
        return int(np.count_nonzero(self.index >= 0))


def match_samples(sim: Simulated, rec: Recorded) -> Match:
    """Find the recorded samples in the simulation by value (the device clock places them)."""
    s = np.hstack([sim.gyro_rad_s, sim.accel_m_s2])
    r = np.hstack([rec.gyro_rad_s, rec.accel_m_s2])
    if r.shape[0] == 0:
        raise DemoError("the live recording has no IMU samples")
    # The first recorded sample that is found once, and whose successors follow it.
    start = None
    for i in range(min(r.shape[0], 50)):
        hits = np.flatnonzero(_wire_match(s, r[i]))
        if hits.size == 1:
            start = (i, int(hits[0]))
            break
    if start is None:
        raise DemoError(
            "the recorded samples are not those of the simulation (seed, scenario or wire "
            "format differ): no truth for them"
        )
    i0, j0 = start
    expected = j0 + np.rint((rec.stamps - rec.stamps[i0]) * RATE_HZ).astype(np.int64)
    index = np.full(r.shape[0], -1, dtype=np.int64)
    for shift in (0, -1, 1, -2, 2):
        todo = index < 0
        j = expected[todo] + shift
        ok = (j >= 0) & (j < s.shape[0])
        found = np.zeros(j.shape, dtype=bool)
        found[ok] = _wire_match(s[j[ok]], r[todo][ok])
        sel = np.flatnonzero(todo)[found]
        index[sel] = j[found]
    good = index >= 0
    if np.count_nonzero(good) < 0.99 * r.shape[0]:
        raise DemoError(
            f"only {np.count_nonzero(good)} of {r.shape[0]} recorded samples were found in the "
            "simulation"
        )
    offset = float(np.median(rec.stamps[good] - sim.stamps[index[good]]))
    first = int(index[good][0])
    return Match(index, first, offset)


def write_input_bag(
    path: Path, sim: Simulated, rec: Recorded, match: Match, live_bag: Path
) -> None:
    """The recorded raw messages as they were, with the truth of each sample, and metadata."""
    from inalign_nodes import cdr
    from inalign_nodes.bagio import IMU_TYPE, MAG_TYPE, POSE_TYPE, TRUTH_KEY, BagWriter

    good = np.flatnonzero(match.index >= 0)
    # Consecutive from the first sample: the report re-runs the simulation from there.
    metadata = dict(sim.metadata)
    metadata["recording"] = {
        "source": "gx2_emulator -> gx2_node -> inalign_recorder",
        "bag": str(live_bag),
        "first_sample": match.first_sample,
        "stamp_offset_s": match.stamp_offset_s,
        "samples": int(rec.stamps.size),
        "matched": match.matched,
    }
    pose = np.empty((good.size, 7))
    pose[:, 0:3] = sim.pos_enu_m[match.index[good]]
    pose[:, 3:7] = quat_to_xyzw(sim.q_enu_flu[match.index[good]])
    stamps = rec.stamps[good]
    pose_raw = cdr.encode(cdr.layout(POSE_TYPE, "odom"), stamps, pose)
    with BagWriter(path) as writer:
        writer.add_topic("/imu/data_raw", IMU_TYPE)
        writer.add_topic("/imu/mag", MAG_TYPE)
        writer.add_topic("/truth/pose", POSE_TYPE)
        # Per sample in the order `inalign simulate` writes: IMU, its magnetometer, truth.
        for k, i in enumerate(good.tolist()):
            stamp = float(rec.stamps[i])
            writer.write_raw("/imu/data_raw", stamp, rec.imu_raw[i])
            mag = rec.mag_by_stamp.get(round(stamp * 1e9))
            if mag is not None:
                writer.write_raw("/imu/mag", stamp, mag)
            writer.write_raw("/truth/pose", stamp, pose_raw[k].tobytes())
        writer.set_custom_data(TRUTH_KEY, json.dumps(metadata, allow_nan=False))


def live_alignment_doc(live: LiveRun, input_bag: Path, params_file: Path) -> dict[str, Any] | None:
    """`alignment.json` of the live run, from alignment/result, the node's diagnostics and
    the parameters it was started with."""
    message = live.result
    if message is None:
        return None
    o = message.orientation
    q = quat_from_xyzw(np.array([o.x, o.y, o.z, o.w]))
    rpy = np.degrees(quat_to_euler(q))
    cov = np.array(message.orientation_covariance).reshape(3, 3)
    gyro_cov = np.array(message.angular_velocity_covariance).reshape(3, 3)
    accel_cov = np.array(message.linear_acceleration_covariance).reshape(3, 3)
    w, f = message.angular_velocity, message.linear_acceleration
    end = _stamp(message.header.stamp)
    diag = _alignment_diagnostics(live.bag)
    start = diag.get("window_start_s")
    return {
        "status": "aligned",
        "reason": diag.get("reason", "alignment/result of the live graph"),
        "mode": diag.get("mode", "full"),
        "static_window": {"start": float(start) if start else None, "end": end},
        "attitude": {
            "quaternion_xyzw": [o.x, o.y, o.z, o.w],
            "roll_deg": float(rpy[0]),
            "pitch_deg": float(rpy[1]),
            "yaw_deg": float(rpy[2]),
            "heading_deg": float((90.0 - rpy[2]) % 360.0),
            "stddev_deg": np.degrees(np.sqrt(np.clip(np.diag(cov), 0, None))).tolist(),
        },
        "gyro_bias_rad_s": [w.x, w.y, w.z],
        "gyro_bias_stddev_rad_s": np.sqrt(np.clip(np.diag(gyro_cov), 0, None)).tolist(),
        "accel_bias_m_s2": [f.x, f.y, f.z],
        "accel_bias_stddev_m_s2": np.sqrt(np.clip(np.diag(accel_cov), 0, None)).tolist(),
        "samples": int(diag["samples_in_window"]) if "samples_in_window" in diag else None,
        "rate_hz": float(diag["rate_hz"]) if _is_number(diag.get("rate_hz")) else None,
        "input": {"bag": os.path.relpath(input_bag, live.bag.parent), "imu_topic": "/imu/data_raw"},
        "source": "live graph: alignment/result, alignment_node diagnostics",
        "parameters": params.node_values(
            params.load_parameter_file(params_file),
            params.ALIGNMENT_NODE,
            params.ALIGNMENT_PARAMS,
            str(params_file),
        ),
    }


def _is_number(text: Any) -> bool:
    try:
        return math.isfinite(float(text))
    except (TypeError, ValueError):
        return False


def _alignment_diagnostics(bag: Path) -> dict[str, str]:
    """The last diagnostics of alignment_node with a result in them."""
    from rosbags.highlevel import AnyReader

    from inalign_nodes.bagio import typestore

    found: dict[str, str] = {}
    with contextlib.suppress(Exception), AnyReader([bag], default_typestore=typestore()) as reader:
        connections = [c for c in reader.connections if c.topic == "/diagnostics"]
        for connection, _, raw in reader.messages(connections=connections):
            message: Any = reader.deserialize(raw, connection.msgtype)
            for status in message.status:
                if not status.name.startswith("alignment_node"):
                    continue
                values = {kv.key: kv.value for kv in status.values}
                if values.get("window_start_s"):
                    found = values
    return found


# ------------------------------------------------------------------------------ summary


def print_summary(summary: dict[str, Any], labels: dict[str, str]) -> None:
    """The report's table of errors against the truth, one line per run."""
    times = summary.get("check_times_s", [10.0, 20.0])
    head1 = f"{'':16} {'window':>7}  {'attitude error, deg':^21}  {'gyro bias error, deg/h':^23}"
    head1 += f"  {'accel bias error, mg':^20}  {'|pos err|, m':^13}  {'|vel err|, m/s':^13}"
    head2 = f"{'run':16} {'s':>7}  {'roll':>6} {'pitch':>6} {'yaw':>7}  {'x':>7} {'y':>7} {'z':>7}"
    head2 += f"  {'x':>6} {'y':>6} {'z':>6}  " + " ".join(f"{f'+{t:g} s':>6}" for t in times)
    head2 += "  " + " ".join(f"{f'+{t:g} s':>6}" for t in times)
    say(head1)
    say(head2)
    for row in summary["replays"]:
        label = labels.get(Path(row["out"]).name, row["label"])
        if row.get("status") != "aligned":
            say(f"{label:16} {row.get('status')}")
            continue
        line = f"{label:16} {_n(row['window_s'], 7, 1)}  "
        line += " ".join(
            _n(row[k], w, 2)
            for k, w in (("roll_error_deg", 6), ("pitch_error_deg", 6), ("yaw_error_deg", 7))
        )
        line += "  " + _triple(row["gyro_bias_error_deg_h"], 7, 1)
        line += "  " + _triple(row["accel_bias_error_mg"], 6, 2)
        line += "  " + " ".join(_n(row[f"position_error_m_{t:g}s"], 6, 2) for t in times)
        line += "  " + " ".join(_n(row[f"velocity_error_m_s_{t:g}s"], 6, 2) for t in times)
        say(line)


README_BEGIN = "<!-- demo table: `make figures` writes it from a fresh run -->"
README_END = "<!-- end of the demo table -->"
_README_ROWS = (
    ("replay_coarse", "coarse"),
    ("replay_paper", "paper"),
    ("replay_full", "full"),
    ("live", "full, live graph"),
)


def markdown_table(summary: dict[str, Any]) -> str:
    """The README's table of a demo's errors against the truth (from the report's summary)."""
    times = summary.get("check_times_s", [10.0, 20.0])
    span = " / ".join(f"{t:g} s" for t in times)
    lines = [
        "| run | roll err ° | pitch err ° | yaw err ° | gyro bias err x/y/z °/h "
        f"| accel bias err x/y/z mg | pos err {span}, m | vel err {span}, m/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rows = {Path(row["out"]).name: row for row in summary["replays"]}
    for name, label in _README_ROWS:
        row = rows.get(name)
        if row is None or row.get("status") != "aligned":
            continue
        cells = [label]
        cells += [_fixed(row[k], 2) for k in ("roll_error_deg", "pitch_error_deg", "yaw_error_deg")]
        cells.append(" / ".join(_fixed(v, 0) for v in row["gyro_bias_error_deg_h"]))
        cells.append(" / ".join(_fixed(v, 1) for v in row["accel_bias_error_mg"]))
        cells.append(" / ".join(_fixed(row[f"position_error_m_{t:g}s"], 1) for t in times))
        cells.append(" / ".join(_fixed(row[f"velocity_error_m_s_{t:g}s"], 2) for t in times))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _fixed(value: float, digits: int) -> str:
    """``value`` with ``digits`` decimals, without the sign of a value that rounds to zero."""
    text = f"{value:.{digits}f}"
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


def update_readme(path: Path, table: str) -> None:
    """Replace what stands between the demo-table markers of ``path`` with ``table``."""
    try:
        text = path.read_text()
    except OSError as error:
        raise DemoError(f"{path}: {error.strerror or error}") from None
    begin, end = text.find(README_BEGIN), text.find(README_END)
    if begin < 0 or end < begin:
        raise DemoError(f"{path}: no lines {README_BEGIN!r} ... {README_END!r} to put the table in")
    head = text[: begin + len(README_BEGIN)]
    try:
        path.write_text(f"{head}\n{table}\n{text[end:]}")
    except OSError as error:
        raise DemoError(f"{path}: {error.strerror or error}") from None


def _n(value: Any, width: int, digits: int) -> str:
    if value is None:
        return f"{'n/a':>{width}}"
    return f"{float(value):{width}.{digits}f}"


def _triple(values: Any, width: int, digits: int) -> str:
    if values is None:
        return " ".join(f"{'n/a':>{width}}" for _ in range(3))
    return " ".join(_n(v, width, digits) for v in values)


def compare_live(live_doc: dict[str, Any] | None, full_doc: dict[str, Any] | None) -> str | None:
    """How far the live graph's result is from the full-mode replay of what it consumed."""
    if live_doc is None or full_doc is None or full_doc.get("status") != "aligned":
        return None
    la, fa = live_doc["attitude"], full_doc["attitude"]
    d_att = max(
        abs((la[k] - fa[k] + 180.0) % 360.0 - 180.0) for k in ("roll_deg", "pitch_deg", "yaw_deg")
    )
    d_gyro = np.max(np.abs(np.subtract(live_doc["gyro_bias_rad_s"], full_doc["gyro_bias_rad_s"])))
    d_accel = np.max(np.abs(np.subtract(live_doc["accel_bias_m_s2"], full_doc["accel_bias_m_s2"])))
    d_end = abs(live_doc["static_window"]["end"] - full_doc["static_window"]["end"])
    text = (
        f"live graph vs replay (full) of the same samples: attitude {d_att:.2g} deg, gyro bias "
        f"{d_gyro * _DEG_H:.2g} deg/h, accel bias {d_accel * _MG:.2g} mg, window end {d_end:.3g} s"
    )
    live_n, replay_n = live_doc.get("samples"), full_doc.get("samples")
    if live_n is not None and replay_n is not None and live_n != replay_n:
        text += (
            f" (alignment_node took {live_n} of the window's {replay_n} samples: it fell behind)"
        )
    return text


# ---------------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="inalign_demo",
        description="The live graph (gx2_node, alignment_node, strapdown_node) on a GX2 "
        f"emulator playing {SCENARIO}, recorded, replayed in modes coarse, paper and full, "
        "and reported against the simulator's truth.",
    )
    ap.add_argument(
        "--output", type=Path, default=None, metavar="DIR", help="output directory (out/demo)"
    )
    ap.add_argument("--speed", type=float, default=2.0, metavar="X", help="times real time (2)")
    ap.add_argument("--rest", type=float, default=40.0, metavar="S", help="rest, s (40)")
    ap.add_argument("--swing", type=float, default=25.0, metavar="S", help="swing, s (25)")
    ap.add_argument("--seed", type=int, default=0, metavar="N", help="simulation seed (0)")
    ap.add_argument(
        "--readme",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the table into FILE between its demo-table markers (make figures)",
    )
    return ap


def _config(args: argparse.Namespace) -> DemoConfig:
    if not 0.1 <= args.speed <= 20.0:
        raise DemoError(f"--speed must be within 0.1..20, got {args.speed:g}")
    if not 8.0 <= args.rest <= 3600.0:
        raise DemoError(f"--rest must be within 8..3600 s, got {args.rest:g}")
    if not 2.0 <= args.swing <= 3600.0:
        raise DemoError(f"--swing must be within 2..3600 s, got {args.swing:g}")
    output = args.output if args.output is not None else repo_root() / "out" / "demo"
    return DemoConfig(
        output=Path(output),
        speed=float(args.speed),
        rest_s=float(args.rest),
        swing_s=float(args.swing),
        seed=int(args.seed),
        domain_id=pick_domain_id(),
        readme=args.readme,
    )


def run_demo(cfg: DemoConfig, stop: StopRequest) -> int:
    t_start = time.monotonic()
    out = prepare_output(cfg.output)
    cfg = dataclasses.replace(cfg, output=out)
    procs = Children(child_environment(cfg.domain_id), out / "logs", stop)
    # This process joins the domain too (its listener node), on the same terms.
    os.environ.update({k: v for k, v in procs.env.items() if k.startswith("ROS_")})
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    say(f"inalign demo: output in {out}")
    try:
        params_file = write_params(cfg, out / "gx2")
        live = run_live(cfg, procs, params_file, stop)
        stop.check()

        say(f"[truth] the simulation the emulator played ({SCENARIO}, seed {cfg.seed})")
        sim = simulate(cfg)
        stop.check()
        rec = read_recorded(live.bag)
        match = match_samples(sim, rec)
        input_bag = out / "input_bag"
        write_input_bag(input_bag, sim, rec, match, live.bag)
        seen_rest = cfg.rest_s - (match.first_sample / RATE_HZ)
        say(
            f"[truth] {match.matched} of {rec.stamps.size} recorded samples found in it (the "
            f"graph saw {seen_rest:.1f} s of the rest); {input_bag}: the recorded "
            "/imu/data_raw and /imu/mag with /truth/pose"
        )
        live_doc = live_alignment_doc(live, input_bag, params_file)
        if live_doc is not None:
            (out / "live" / "alignment.json").write_text(json.dumps(live_doc, indent=2) + "\n")
        stop.check()

        inalign = executable("inalign_nodes", "inalign")
        say(f"[replay] inalign replay {input_bag.name} --mode {'|'.join(MODES)} (in parallel)")
        replays = [
            procs.start(
                f"replay_{mode}",
                [
                    inalign,
                    *("replay", input_bag, "-o", out / f"replay_{mode}"),
                    *("--params", params_file, "--mode", mode),
                ],
            )
            for mode in MODES
        ]
        codes = procs.wait(replays)
        for mode, code, child in zip(MODES, codes, replays, strict=True):
            if code not in (0, 2):
                raise DemoError(f"inalign replay --mode {mode} failed ({code}):\n{child.tail()}")
            if code == 2:
                say(f"[replay] {mode}: alignment failed (see {out / f'replay_{mode}'})")
        outputs = [out / f"replay_{mode}" for mode in MODES]
        labels = {f"replay_{mode}": f"{mode} (replay)" for mode in MODES}
        if live_doc is not None:
            outputs.append(out / "live")
            labels["live"] = "full (live)"
        report = out / "report"
        say("[report] inalign report " + " ".join(p.name for p in outputs))
        code = procs.run("report", [inalign, "report", *outputs, "-o", report])
        if code != 0:
            raise DemoError(f"inalign report failed ({code}):\n{procs.started[-1].tail()}")
        summary = json.loads((report / "summary.json").read_text())

        say("")
        say(
            f"errors against the truth ({SCENARIO}: {cfg.rest_s:g} s rest, {cfg.swing_s:g} s "
            f"swing, seed {cfg.seed}; attitude and biases at the window end, position and "
            "velocity after it)"
        )
        print_summary(summary, labels)
        if cfg.readme is not None:
            update_readme(cfg.readme, markdown_table(summary))
            say(f"[report] the table is in {cfg.readme}")
        full_doc = json.loads((out / "replay_full" / "alignment.json").read_text())
        line = compare_live(live_doc, full_doc)
        if line:
            say(line)
        say(f"demo took {time.monotonic() - t_start:.0f} s (live phase {live.wall_s:.0f} s)")
        say(f"report: {report / 'index.html'}")
        aligned = all(c == 0 for c in codes) and live_doc is not None
        return EXIT_OK if aligned else EXIT_NOT_ALIGNED
    finally:
        killed = procs.stop_all()
        if killed:
            say(f"inalign_demo: killed {', '.join(killed)} after {STOP_TIMEOUT_S:g} s")


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point `inalign_demo`."""
    args = build_parser().parse_args(argv)
    stop = StopRequest()
    stop.install()
    if stop.signal is None:  # one that came while the modules loaded (gx2_driver.startup)
        stop.signal = startup.received()
    try:
        cfg = _config(args)
        return run_demo(cfg, stop)
    except Interrupted:
        print("inalign_demo: interrupted; every process it started has stopped", file=sys.stderr)
        return EXIT_INTERRUPTED
    except DemoError as error:
        print(f"inalign_demo: {error}", file=sys.stderr)
        return EXIT_ERROR
    finally:
        stop.restore()


if __name__ == "__main__":
    sys.exit(main())
