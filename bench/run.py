"""`make bench`: speed and memory of inalign, measured on this machine, written to bench/.

Every figure is measured here in one run; results.md says how each was taken. Nothing in
this file asserts a speed: it reports.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
import timeit
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
TMP = HERE / "tmp"
RATES = (100.0, 266.67)  # live graph: the design rate and the 0xCB link limit


def _machine() -> dict[str, str]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "python": platform.python_version(),
        "system": f"{platform.system()} {platform.release()}",
    }


# Runs `inalign` and reports the process's own peak memory: VmHWM of /proc/self/status
# (ru_maxrss is no good: Linux carries it over the exec from the forking bench process, which
# is bigger than a replay by the time it runs).
_CLI_WITH_PEAK = (
    "import sys\n"
    "from inalign_nodes import cli\n"
    "code = cli.main(sys.argv[1:])\n"
    "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM:')][0].split()[1]\n"
    "print(f'peak_kib={hwm}', file=sys.stderr)\n"
    "sys.exit(code)\n"
)


def _run(args: list[str], env: dict[str, str] | None = None) -> tuple[float, float, str]:
    """Wall time (s), peak RSS (MiB) and stdout of an `inalign` command (args after it)."""
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", _CLI_WITH_PEAK, *args],
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, **(env or {})},
    )
    wall = time.perf_counter() - start
    if done.returncode not in (0, 2):
        raise RuntimeError(f"inalign {' '.join(args)} failed: {done.stderr.strip()}")
    peak = [line for line in done.stderr.splitlines() if line.startswith("peak_kib=")]
    return wall, int(peak[-1].split("=")[1]) / 1024.0, done.stdout


def _simulated_bag(name: str, duration_s: float) -> Path:
    bag = TMP / name
    if not (bag / "metadata.yaml").exists():
        shutil.rmtree(bag, ignore_errors=True)
        subprocess.run(
            [
                sys.executable,
                "-m",
                "inalign_nodes.cli",
                "simulate",
                "static-pendulum",
                "-o",
                str(bag),
                "--duration",
                str(duration_s),
                "--rest",
                "60",
                "--seed",
                "1",
            ],
            check=True,
            capture_output=True,
        )
    return bag


def read_floor(bag: Path) -> tuple[float, int]:
    """Seconds rosbags needs to read and deserialise the IMU and magnetometer topics."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    start = time.perf_counter()
    n = 0
    with AnyReader([bag], default_typestore=store) as reader:
        wanted = [c for c in reader.connections if c.topic in ("/imu/data_raw", "/imu/mag")]
        for connection, _, raw in reader.messages(connections=wanted):
            reader.deserialize(raw, connection.msgtype)
            n += connection.topic == "/imu/data_raw"
    return time.perf_counter() - start, n


def bench_replay(quick: bool) -> dict[str, Any]:
    long_s = 600.0 if quick else 3600.0
    short = _simulated_bag("static_pendulum_10min", 600.0)
    long = _simulated_bag(f"static_pendulum_{int(long_s)}s", long_s)
    # One replay first: the kernels are in numba's cache for the runs below.
    _run(["replay", str(short), "-o", str(TMP / "replay_warm"), "--overwrite"])
    runs = {}
    for name, bag, repeat in (
        ("short", short, 1),
        # The best of three: the VM's disk and neighbours vary from one run to the next.
        ("long", long, 3),
    ):
        target = TMP / f"replay_{name}"
        for _ in range(repeat):
            shutil.rmtree(target, ignore_errors=True)
            result = _run(["replay", str(bag), "-o", str(target)])
            if name not in runs or result[0] < runs[name][0]:
                runs[name] = result
    # The floor right after the replays, on the same machine state.
    floor_s, samples = read_floor(long)
    wall = runs["long"][0]
    return {
        "samples": samples,
        "bag_s": long_s,
        "floor_s": floor_s,
        "floor_samples_per_s": samples / floor_s,
        "replay_s": wall,
        "replay_samples_per_s": samples / wall,
        "ratio_to_floor": wall / floor_s,
        "peak_rss_mib_10min": runs["short"][1],
        "peak_rss_mib_long": runs["long"][1],
    }


def _cpu_seconds(pid: int) -> float:
    """utime + stime of a process from /proc, s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_live(
    rate_hz: float, seconds: float, graph: bool = False, imu_consumer: bool = False
) -> dict[str, Any]:
    """The three nodes against the emulator: latency to odometry/ins and CPU.

    As three processes, or with ``graph`` in one (`inalign_graph`); with ``imu_consumer``
    the probe subscribes to imu/data too (which the strapdown node otherwise does not build).
    The probe's own CPU share is measured alongside: a bare Python subscriber's cost at that
    moment, for comparing runs on a host whose speed varies.

    Latency: from the return of the emulator's write of a record (CLOCK_MONOTONIC, shared by
    all processes) to the arrival of the odometry message whose stamp is that record's, in a
    probe process (bench/probe.py). A record gets its stamp from the imu/data_raw message
    that reaches the probe after it and before the next record is written (the driver takes
    well under a period: see the driver bench); stamps are not compared with wall-clock
    write times, since the driver's stamps follow the device clock through its offset filter
    and can sit a period or more from them.
    """
    import random

    from gx2_driver.emulator import Gx2Emulator, static_source

    root = HERE.parent / "ros2_ws" / "install"
    work = TMP / f"live_{'graph_' if graph else ''}{'imu_' if imu_consumer else ''}{rate_hz:g}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(random.randint(120, 200))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    writes: list[float] = []  # monotonic time of each record's write
    link = work / "gx2"
    emulator = Gx2Emulator(
        link,
        source=static_source(rate_hz),
        rate_hz=rate_hz,
        on_write=lambda _r, _t, mono: writes.append(mono),
    )
    fast = ["-p", "min_static_s:=3.0", "-p", "max_static_s:=4.0", "-p", "coarse_s:=1.0"]
    commands = {
        "gx2_node": (["gx2_driver", "gx2_node"], ["-p", f"port:={link}"]),
        "alignment_node": (["inalign_nodes", "alignment_node"], fast),
        "strapdown_node": (["inalign_nodes", "strapdown_node"], []),
    }
    if graph:
        # One process; each parameter addressed to its node.
        scoped = [f"gx2_node:port:={link}"] + [
            f"alignment_node:{value}" for value in fast if value != "-p"
        ]
        commands = {
            "inalign_graph": (
                ["inalign_nodes", "inalign_graph"],
                [arg for value in scoped for arg in ("-p", value)],
            )
        }
    probe_out = work / "probe.json"
    ready = work / "probe.json.ready"
    probe = subprocess.Popen(
        [sys.executable, str(HERE / "probe.py"), str(probe_out)]
        + (["imu_data"] if imu_consumer else []),
        env=env,
        stderr=(work / "probe.stderr").open("wb"),
    )
    processes: dict[str, subprocess.Popen[bytes]] = {}
    time.sleep(1.0)  # the probe subscribed before the first record
    emulator.start()
    try:
        for name, ((package, exe), extra) in commands.items():
            processes[name] = subprocess.Popen(
                [str(root / package / "lib" / package / exe), "--ros-args", *extra],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=(work / f"{name}.stderr").open("wb"),
            )
        deadline = time.monotonic() + 60.0
        while not ready.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        if not ready.exists():
            raise RuntimeError("no odometry/ins within 60 s")
        # The strapdown node first works through the samples it buffered during alignment:
        # let it catch up before measuring the steady state.
        time.sleep(3.0)
        cpu0 = {name: _cpu_seconds(p.pid) for name, p in processes.items()}
        probe0 = _cpu_seconds(probe.pid)
        start = time.monotonic()
        writes_before = len(writes)
        time.sleep(seconds)
        elapsed = time.monotonic() - start
        cpu = {name: (_cpu_seconds(p.pid) - cpu0[name]) / elapsed for name, p in processes.items()}
        probe_cpu = (_cpu_seconds(probe.pid) - probe0) / elapsed
        written = len(writes) - writes_before
        end = start + elapsed
        time.sleep(0.2)  # the last odometry of the window on its way
    finally:
        for p in (*processes.values(), probe):
            p.send_signal(2)
        for p in (*processes.values(), probe):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        emulator.stop()
    seen = json.loads(probe_out.read_text())
    mono = np.array(writes)
    # The write each imu/data_raw message followed: the last one before its arrival, if the
    # message came before the next write.
    written_at: dict[float, float] = {}
    for stamp, arrival in seen["raw"]:
        k = int(np.searchsorted(mono, arrival)) - 1
        if k >= 0 and (k + 1 == mono.size or arrival < mono[k + 1]):
            written_at[stamp] = float(mono[k])
    window = [
        (s, a) for s, a in seen["odometry"] if s in written_at and start <= written_at[s] < end
    ]
    lat = np.array([a - written_at[s] for s, a in window]) * 1e3
    return {
        "rate_hz": rate_hz,
        "seconds": elapsed,
        "records_written": written,
        "odometry_received": sum(start <= a < end for _, a in seen["odometry"]),
        "matched": int(lat.size),
        "latency_median_ms": float(np.median(lat)) if lat.size else float("nan"),
        "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "cpu_share": cpu,
        "cpu_share_total": float(sum(cpu.values())),
        "probe_cpu_share": probe_cpu,
        "imu_consumer": imu_consumer,
        "imu_data_received": sum(start <= a < end for _, a in seen.get("imu_data", [])),
    }


def _per_call_us(func: Callable[[], object], number: int) -> float:
    return min(timeit.repeat(func, number=number, repeat=3)) / number * 1e6


def bench_core() -> dict[str, float]:
    from inalign_core import aiding
    from inalign_core.imu import NoiseModel
    from inalign_core.navigation import NavConfig, Navigator, NavInitialState
    from inalign_core.simulate import make_scenario, simulate
    from inalign_core.strapdown import NavState, integrate_rates

    sim = simulate(make_scenario("pendulum", duration_s=60.0), imu="gx2", seed=0)
    n = len(sim.stamps)
    q0 = sim.truth.q_enu_flu[0]
    lat, lon, h = sim.truth.lat_rad[0], sim.truth.lon_rad[0], sim.truth.h_m[0]

    start = NavState(q_enu_flu=q0, v_enu=np.zeros(3), lat_rad=lat, lon_rad=lon, h_m=h)

    def strapdown() -> object:
        return integrate_rates(start, sim.stamps, sim.gyro_rad_s, sim.accel_m_s2)

    def navigator(config: NavConfig) -> Callable[[], object]:
        def run() -> object:
            init = NavInitialState(
                stamp_s=float(sim.stamps[0]),
                q_enu_flu=q0,
                lat_rad=lat,
                lon_rad=lon,
                h_m=h,
                attitude_cov_rad2=1e-4,
                gyro_bias_cov=1e-6,
                accel_bias_cov=1e-3,
            )
            nav = Navigator(init, NoiseModel.gx2(), config)
            return nav.process(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)

        return run

    from inalign_core import ekf
    from inalign_core.error_model import N_BASE

    P = np.eye(N_BASE)
    x = np.zeros(N_BASE)
    zupt = aiding.zero_velocity(np.zeros(3), 0.01)
    cross = np.zeros((N_BASE, 3))
    gate = ekf.gate_threshold(0.9999, 3)

    def update() -> object:
        P[:, :] = np.eye(N_BASE)
        return ekf.update(P, x, zupt.H, zupt.R, zupt.innovation, cross, False, gate, np.eye(3))

    session = NavConfig(moving_filter_rate_hz=10.0, mag_rate_hz=1.0)
    out: dict[str, float] = {
        "zupt_update_us": _per_call_us(update, 2000),
        "strapdown_us_per_sample": _per_call_us(strapdown, 1) / n,
        "navigator_100hz_us_per_sample": (
            _per_call_us(navigator(NavConfig(filter_rate_hz=100.0)), 1) / n
        ),
        "navigator_session_us_per_sample": _per_call_us(navigator(session), 1) / n,
    }
    out.update(_start_up())
    return out


_KERNELS_START = """
import sys, time
t0 = time.perf_counter()
import numba
t1 = time.perf_counter()
from inalign_core import navigation
navigation.warm_up()
t2 = time.perf_counter()
print(t1 - t0, t2 - t1)
"""


def _start_up() -> dict[str, float]:
    """Seconds to import numba and to load every kernel from its cache (the warm-up)."""
    done = subprocess.run(
        [sys.executable, "-c", _KERNELS_START], capture_output=True, text=True, check=True
    )
    imported, loaded = (float(v) for v in done.stdout.split())
    return {"numba_import_s": imported, "kernels_from_cache_s": loaded}


def bench_node_start(repeat: int = 3) -> dict[str, float]:
    """Start-up of an alignment_node or strapdown_node process with the kernels in numba's
    cache: the seconds from the process's start to its "ready" log line (subscribed), and to
    its subscription on imu/data_raw seen from another process (discovery included); the
    best of ``repeat`` starts each."""
    import random
    import re

    import rclpy
    from rclpy.context import Context

    root = HERE.parent / "ros2_ws" / "install" / "inalign_nodes" / "lib" / "inalign_nodes"
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(random.randint(120, 200))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    context = Context()
    rclpy.init(context=context)
    watcher = rclpy.create_node("bench_start_watcher", context=context)
    out: dict[str, float] = {}
    try:
        for name in ("alignment_node", "strapdown_node"):
            seen, ready = math.inf, math.inf
            for k in range(repeat):
                log = TMP / f"start_{name}_{k}.stderr"
                start = time.monotonic()
                with log.open("wb") as stderr:
                    process = subprocess.Popen(
                        [str(root / name)], env=env, stdout=subprocess.DEVNULL, stderr=stderr
                    )
                try:
                    while time.monotonic() - start < 60.0:
                        infos = watcher.get_subscriptions_info_by_topic("/imu/data_raw")
                        if any(info.node_name == name for info in infos):
                            seen = min(seen, time.monotonic() - start)
                            break
                        time.sleep(0.01)
                finally:
                    process.send_signal(2)
                    process.wait(timeout=10)
                found = re.search(r"ready, ([0-9.]+) s after the process started", log.read_text())
                if found:
                    ready = min(ready, float(found.group(1)))
            out[f"{name}_ready_s"] = ready
            out[f"{name}_seen_s"] = seen
    finally:
        watcher.destroy_node()
        rclpy.try_shutdown(context=context)
    return out


def bench_driver(seconds: float) -> list[dict[str, Any]]:
    from gx2_driver import bench as driver_bench
    from gx2_driver import protocol as p

    rows = []
    for record in (p.Command.ACCEL_RATE_MAG, p.Command.ACCEL_RATE):
        for rate in (100.0, driver_bench.link_limited_rate(record)):
            rows.append(driver_bench.measure(record, min(rate, 301.18), seconds))
    return rows


def _record_name(record: object) -> str:
    return f"0x{record:02X}" if isinstance(record, int) else str(record)


def _markdown(machine: dict[str, str], results: dict[str, Any]) -> str:
    lines = [
        "# inalign benchmarks",
        "",
        f"{machine['date']}, {machine['cpu']}, {machine['cores']} cores, Python "
        f"{machine['python']}, {machine['system']}. Made by `make bench` (bench/run.py).",
        "",
    ]
    replay = results.get("replay")
    if replay:
        lines += [
            "## Replay (full mode, simulated static-pendulum at 100 Hz)",
            "",
            "| figure | value | how |",
            "|---|---|---|",
            f"| samples | {replay['samples']:,} | {replay['bag_s']:.0f} s of 100 Hz data |",
            f"| read-only floor | {replay['floor_s']:.1f} s ({replay['floor_samples_per_s']:,.0f}"
            " samples/s) | rosbags AnyReader reads and deserialises /imu/data_raw + /imu/mag |",
            f"| replay | {replay['replay_s']:.1f} s ({replay['replay_samples_per_s']:,.0f}"
            " samples/s) | `inalign replay BAG -o OUT` wall time, start-up included, best of"
            " three runs |",
            f"| ratio to floor | {replay['ratio_to_floor']:.2f} | replay / floor |",
            f"| peak memory, 10 min bag | {replay['peak_rss_mib_10min']:.0f} MiB "
            "| VmHWM of the replay process |",
            f"| peak memory, long bag | {replay['peak_rss_mib_long']:.0f} MiB | VmHWM |",
            "",
        ]
    core = results.get("core")
    if core:
        lines += [
            "## Core cost per sample (60 s simulated pendulum, 100 Hz)",
            "",
            "| figure | µs |",
            "|---|---|",
            f"| strapdown (`integrate_rates`) per sample | {core['strapdown_us_per_sample']:.2f} |",
            "| Navigator, covariance at 100 Hz throughout, per sample | "
            f"{core['navigator_100hz_us_per_sample']:.2f} |",
            "| Navigator as navigation runs it (covariance at 10 Hz moving), per sample | "
            f"{core['navigator_session_us_per_sample']:.2f} |",
            f"| one zero-velocity update (gated Joseph form, from Python) | "
            f"{core['zupt_update_us']:.2f} |",
            "",
            f"Start-up: numba's import {core['numba_import_s']:.2f} s, every kernel from its "
            f"cache {core['kernels_from_cache_s']:.2f} s (`navigation.warm_up`; compiling "
            "them into an empty cache, as `make setup` does, takes about a minute).",
            "",
        ]
    start = results.get("start")
    if start:
        lines += [
            "## Node start-up (kernels in numba's cache)",
            "",
            "| node | ready, s | subscription seen, s |",
            "|---|---|---|",
            f"| alignment_node | {start['alignment_node_ready_s']:.2f} | "
            f"{start['alignment_node_seen_s']:.2f} |",
            f"| strapdown_node | {start['strapdown_node_ready_s']:.2f} | "
            f"{start['strapdown_node_seen_s']:.2f} |",
            "",
            "Ready: from the process's start to the node's \"ready\" log line (kernels loaded, "
            "subscriptions made); seen: to its subscription on imu/data_raw as another "
            "process discovers it (DDS discovery included). Best of three starts each.",
            "",
        ]
    driver = results.get("driver")
    if driver:
        lines += [
            "## Driver over a pseudo-terminal (emulator at 115200 baud)",
            "",
            "| record | rate Hz | link use | written | lost | latency median ms | p99 ms |",
            "|---|---|---|---|---|---|---|",
        ]
        for row in driver:
            lines.append(
                f"| {_record_name(row['record'])} | {row['rate_hz']:.2f} | "
                f"{row['link_use'] * 100:.0f} % "
                f"| {row['written']} | {row['lost']} | {row['latency_median_ms']:.2f} | "
                f"{row['latency_p99_ms']:.2f} |"
            )
        lines.append(
            "\nLatency: from the return of the emulator's write of a record's last byte to the "
            "driver's sample callback."
        )
    live = results.get("live")
    if live:
        lines += [
            "",
            "## Live graph (gx2_node, alignment_node, strapdown_node against the emulator)",
            "",
            "| nodes | rate Hz | records | odometry | latency median ms | p99 ms | CPU of one "
            "core | probe |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for row in live:
            c = row["cpu_share"]
            if "inalign_graph" in c:
                layout, cpu = "one process (`inalign_graph`)", ""
            else:
                layout = "three processes"
                if row.get("imu_consumer"):
                    layout += f", imu/data subscribed ({row['imu_data_received']} messages)"
                cpu = (
                    f" (gx2 {c['gx2_node'] * 100:.0f} %, alignment "
                    f"{c['alignment_node'] * 100:.0f} %, strapdown "
                    f"{c['strapdown_node'] * 100:.0f} %)"
                )
            lines.append(
                f"| {layout} | {row['rate_hz']:.2f} | {row['records_written']} | "
                f"{row['odometry_received']} | {row['latency_median_ms']:.2f} | "
                f"{row['latency_p99_ms']:.2f} | {row['cpu_share_total'] * 100:.0f} %{cpu} | "
                f"{row.get('probe_cpu_share', math.nan) * 100:.1f} % |"
            )
        lines.append(
            "\nLatency: from the emulator's write of a record (monotonic clock, shared by the "
            "processes) to the arrival of its odometry/ins message in a probe process "
            "(bench/probe.py), the record known by the imu/data_raw message that followed its "
            "write; CPU: utime + stime from /proc over the measured seconds, after alignment; "
            "probe: the probe's own CPU over the same seconds (a bare rclpy subscriber of "
            "imu/data_raw and odometry/ins: how costly a Python subscriber is at that moment "
            "on this host, whose speed varies). imu/data is built only for a subscriber: the "
            "row with it subscribed shows what it costs."
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="10 min replay instead of 1 h")
    parser.add_argument("--driver-seconds", type=float, default=10.0)
    parser.add_argument("--live-seconds", type=float, default=20.0)
    args = parser.parse_args()
    TMP.mkdir(parents=True, exist_ok=True)
    machine = _machine()
    results: dict[str, Any] = {"machine": machine}
    results["core"] = bench_core()
    results["start"] = bench_node_start()
    results["driver"] = bench_driver(args.driver_seconds)
    results["live"] = [bench_live(rate, args.live_seconds) for rate in RATES]
    results["live"].append(bench_live(RATES[0], args.live_seconds, imu_consumer=True))
    results["live"] += [bench_live(rate, args.live_seconds, graph=True) for rate in RATES]
    results["replay"] = bench_replay(args.quick)
    (HERE / "results.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    text = _markdown(machine, results)
    (HERE / "results.md").write_text(text)
    print(text)
    print(f"written: {HERE / 'results.md'}, {HERE / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
