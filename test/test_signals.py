"""SIGINT and SIGTERM at any moment of every executable: a quiet end, never a traceback.

A console program spends its first half second importing (rclpy, numpy, the compiled
kernels) before its main() runs; the executables note the two signals from their first line
on (gx2_driver.startup). Signals are sent at random moments of the first second, one in each
quarter of it, so that every executable is hit in its imports as well as once it runs. The
clock starts when the interpreter has finished its own start-up (Python reports its import
of ``site``, asked to time imports): before that, no program's code runs, and a signal gets
the system's default action or Python's own KeyboardInterrupt.
"""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest
from support import executable, installed_environment

from inalign_nodes import cli

EXIT_TIMEOUT_S = 60.0
QUARTERS = 4


@dataclass(frozen=True)
class Case:
    package: str
    name: str
    args: Callable[[Path], list[str]]
    status: Callable[[int], int]  # the exit status expected after a signal

    def command(self, where: Path) -> list[str]:
        return [str(executable(self.package, self.name)), *self.args(where)]


def _node(_signum: int) -> int:
    return 0


ABSENT_PORT = "absent-serial-port"
CASES = [
    Case("gx2_driver", "gx2_emulator", lambda d: ["--link", str(d / "gx2")], _node),
    Case(
        "gx2_driver", "gx2_node", lambda d: ["--ros-args", "-p", f"port:={d / ABSENT_PORT}"], _node
    ),
    Case("inalign_nodes", "alignment_node", lambda d: [], _node),
    Case("inalign_nodes", "strapdown_node", lambda d: [], _node),
    Case(
        "inalign_nodes",
        "inalign_graph",
        lambda d: ["--ros-args", "-p", f"gx2_node:port:={d / ABSENT_PORT}"],
        _node,
    ),
    Case(
        "inalign_nodes",
        "inalign_recorder",
        lambda d: ["--ros-args", "-p", f"output:={d / 'rec'}"],
        _node,
    ),
    Case("inalign_nodes", "inalign_demo", lambda d: ["--output", str(d / "demo")], lambda _: 130),
    Case(
        "inalign_nodes",
        "inalign",
        lambda d: ["replay", str(d.parent / "bag"), "-o", str(d / "out")],
        lambda signum: 128 + signum,
    ),
]


# Python's line for its import of site, the last of its own start-up, with imports timed.
INTERPRETER_STARTED = "| site\n"


def _signal_at(case: Case, where: Path, delay_s: float, signum: int) -> tuple[int, str]:
    where.mkdir()
    stderr = where / "stderr"
    env = {**installed_environment(), "PYTHONPROFILEIMPORTTIME": "1"}
    with stderr.open("wb") as err:
        process = subprocess.Popen(
            case.command(where), stdout=subprocess.DEVNULL, stderr=err, env=env, cwd=where
        )
        try:
            deadline = time.monotonic() + EXIT_TIMEOUT_S
            while time.monotonic() < deadline and process.poll() is None:
                if INTERPRETER_STARTED in stderr.read_text(errors="replace"):
                    break
                time.sleep(0.002)
            time.sleep(delay_s)
            process.send_signal(signum)
            code = process.wait(timeout=EXIT_TIMEOUT_S)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    # Without the lines Python writes for every import it timed.
    text = stderr.read_text(errors="replace").splitlines(keepends=True)
    return code, "".join(line for line in text if not line.startswith("import time:"))


@pytest.fixture(scope="module")
def signal_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[tuple]]:
    """Every executable, once in each quarter of its first second, SIGINT and SIGTERM in turn;
    two at a time (the machine may be busy: that only stretches the window hit)."""
    root = tmp_path_factory.mktemp("signals")
    assert cli.main(["simulate", "static", "-o", str(root / "bag"), "--duration", "120"]) == 0
    rng = random.Random()
    plan = []
    for case in CASES:
        for quarter in range(QUARTERS):
            delay = (quarter + rng.random()) / QUARTERS
            signum = (signal.SIGINT, signal.SIGTERM)[quarter % 2]
            plan.append((case, root / f"{case.name}-{quarter}", delay, signum))
    with ThreadPoolExecutor(2) as pool:
        done = list(pool.map(lambda job: _signal_at(*job), plan))
    runs: dict[str, list[tuple]] = {case.name: [] for case in CASES}
    for (case, where, delay, signum), (code, stderr) in zip(plan, done, strict=True):
        runs[case.name].append((where, delay, signum, code, stderr))
    return runs


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_a_signal_at_any_moment_of_the_first_second_ends_the_program_quietly(
    case: Case, signal_runs: dict[str, list[tuple]]
) -> None:
    for where, delay, signum, code, stderr in signal_runs[case.name]:
        what = f"{case.name}: {signal.Signals(signum).name} {delay:.2f} s in"
        assert "Traceback" not in stderr, f"{what}:\n{stderr}"
        if case.name == "inalign" and code == 0:  # the replay was over before the signal
            assert (where / "out" / "alignment.json").is_file(), what
            continue
        assert code == case.status(signum), f"{what}: exit status {code}\n{stderr}"
        if case.name == "inalign":
            assert not (where / "out").exists(), what
            assert not list(where.glob(".out.partial-*")), f"{what}: staging left behind"


def _wait_for(done: Callable[[], bool], timeout_s: float = EXIT_TIMEOUT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        time.sleep(0.005)
    return done()


@pytest.fixture(scope="module")
def long_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four minutes of rest and swing: a replay of it writes for a second or more."""
    bag = tmp_path_factory.mktemp("long") / "bag"
    assert cli.main(["simulate", "static-pendulum", "-o", str(bag), "--duration", "240"]) == 0
    return bag


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_replay_stopped_while_it_writes_says_so_and_leaves_nothing(
    tmp_path: Path, long_bag: Path, signum: int
) -> None:
    bag = long_bag
    out = tmp_path / "out"
    process = subprocess.Popen(
        [str(executable("inalign_nodes", "inalign")), "replay", str(bag), "-o", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=installed_environment(),
        text=True,
    )
    try:
        # The replay writes into its staging directory: its bag is there.
        assert _wait_for(
            lambda: any(tmp_path.glob(".out.partial-*/out/bag/*")) or process.poll() is not None
        )
        assert process.poll() is None, "the replay was over before it could be stopped"
        process.send_signal(signum)
        _, stderr = process.communicate(timeout=EXIT_TIMEOUT_S)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    word = "terminated" if signum == signal.SIGTERM else "interrupted"
    assert stderr.strip() == f"inalign replay: {word}, no output written"
    assert process.returncode == 128 + signum
    assert not out.exists()
    assert not list(tmp_path.glob(".out.partial-*"))


def _stop_streaming_driver(link: Path, log: Path, signum: int, env: dict[str, str]) -> int:
    """Start gx2_node on the emulator's link, let it stream, signal it; its exit status."""
    with log.open("wb") as err:
        driver = subprocess.Popen(
            [str(executable("gx2_driver", "gx2_node")), "--ros-args", "-p", f"port:={link}"],
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=env,
        )
        try:
            assert _wait_for(lambda: "0xCB at" in log.read_text()), log.read_text()
            time.sleep(random.uniform(0.0, 0.3))  # streaming, somewhere in a record
            driver.send_signal(signum)
            return driver.wait(timeout=EXIT_TIMEOUT_S)
        finally:
            if driver.poll() is None:
                driver.kill()
                driver.wait()


def test_a_streaming_driver_stopped_by_a_signal_publishes_its_last_records_and_logs_no_error(
    tmp_path: Path,
) -> None:
    env = installed_environment()
    link = tmp_path / "gx2"
    emulator = subprocess.Popen(
        [str(executable("gx2_driver", "gx2_emulator")), "--link", str(link)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    try:
        assert _wait_for(link.exists)
        for attempt in range(4):
            log = tmp_path / f"gx2_node-{attempt}.stderr"
            code = _stop_streaming_driver(
                link, log, (signal.SIGINT, signal.SIGTERM)[attempt % 2], env
            )
            text = log.read_text()
            assert code == 0, text
            assert "raised" not in text and "Traceback" not in text, text
    finally:
        emulator.send_signal(signal.SIGINT)
        emulator.wait(timeout=EXIT_TIMEOUT_S)


STUCK_PROGRAM = """
import sys, threading, time
from gx2_driver import startup

def main():
    stop = startup.stop_event()
    startup.dump_if_stuck(grace_s=float(sys.argv[2]))
    print("running", flush=True)
    if sys.argv[1] == "hangs":
        while True:  # a stop that never comes: blocked in C, as a hung middleware call
            time.sleep(3600)
    stop.wait()
    return 0
"""


@pytest.mark.parametrize("behaviour", ["hangs", "stops"])
def test_a_node_that_hangs_after_the_signal_prints_its_stacks_and_exits(
    tmp_path: Path, behaviour: str
) -> None:
    (tmp_path / "stuck_program.py").write_text(STUCK_PROGRAM)
    script = "from gx2_driver import startup; startup.run('stuck_program')"
    env = installed_environment()
    env["PYTHONPATH"] = f"{tmp_path}:{env['PYTHONPATH']}"
    process = subprocess.Popen(
        [sys.executable, "-c", script, behaviour, "0.5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert process.stdout is not None
    assert process.stdout.readline() == "running\n"
    process.send_signal(signal.SIGINT)
    try:
        _, stderr = process.communicate(timeout=20.0)
    finally:
        process.kill()
    if behaviour == "hangs":
        assert process.returncode == 1, stderr
        assert "Timeout" in stderr and "stuck_program.py" in stderr, stderr
    else:
        assert process.returncode == 0 and stderr == "", stderr
