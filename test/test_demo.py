"""`inalign_demo` (`make demo`): the live graph recorded, replayed three ways, reported, and
every process it started gone afterwards, also after Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from support import INSTALL, REPO_ROOT, executable

from inalign_core.rotation import quat_conjugate, quat_multiply, quat_to_rotvec
from inalign_nodes import demo
from inalign_nodes.bagio import ImuBagReader, typestore

# Short enough for a test, long enough to align (the window needs 5 s of rest) and swing.
FAST = ["--rest", "12", "--swing", "5", "--speed", "4"]
G = 9.80665


def _environment() -> dict[str, str]:
    """The installed overlay first, as `. ros2_ws/activate` sets it up."""
    env = dict(os.environ)
    installed = sorted(str(p) for p in INSTALL.glob("*/lib/python3*/site-packages"))
    env["PYTHONPATH"] = os.pathsep.join([*installed, env.get("PYTHONPATH", "")])
    prefixes = [str(p) for p in sorted(INSTALL.iterdir()) if (p / "share").is_dir()]
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([*prefixes, env.get("AMENT_PREFIX_PATH", "")])
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _children(out: Path) -> dict[str, tuple[int, int | None]]:
    """name -> (PID, exit status or None) from the demo's OUT/logs/pids.txt."""
    children: dict[str, tuple[int, int | None]] = {}
    for line in (out / "logs" / "pids.txt").read_text().splitlines():
        what, name, pid, *status = line.split()
        code = int(status[0]) if what == "exited" else None
        children[name] = (int(pid), code)
    return children


def _left_behind(out: Path) -> list[str]:
    """Processes the demo started that still run: its PID list, and any command line naming
    the output directory (every child's does: link, parameter file, bag, replay output)."""
    alive = []
    for name, (pid, _) in _children(out).items():
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if str(out).encode() in cmdline:  # not a new process that reuses the PID
            alive.append(f"{name} ({pid})")
    found = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    alive += [f"pgrep: {pid}" for pid in found.stdout.split()]
    return alive


def _not_stopped_cleanly(out: Path) -> dict[str, int | None]:
    """Children the demo did not see exit with status 0 (after its SIGINT, or done)."""
    return {name: code for name, (_, code) in _children(out).items() if code != 0}


def _tracebacks(out: Path, *texts: str) -> list[str]:
    logs = {p.name: p.read_text(errors="replace") for p in (out / "logs").glob("*.log")}
    named = {**logs, **{f"output {k}": t for k, t in enumerate(texts)}}
    return [name for name, text in named.items() if "Traceback" in text]


def test_recorded_samples_are_found_in_the_simulation_despite_a_late_start_and_drops() -> None:
    cfg = demo.DemoConfig(Path("unused"), 4.0, 8.0, 2.0, seed=5, domain_id=1)
    sim = demo.simulate(cfg)
    # As the driver delivers them: from sample 37 on (it connected late), two lost, float32
    # on the wire (accelerometer in g), stamped on the host clock with a little jitter.
    kept = np.setdiff1d(np.arange(37, sim.stamps.size), [500, 501])
    rng = np.random.default_rng(1)
    rec = demo.Recorded(
        stamps=sim.stamps[kept] + 1.7e9 + rng.uniform(-2e-4, 2e-4, kept.size),
        gyro_rad_s=sim.gyro_rad_s[kept].astype(np.float32).astype(np.float64),
        accel_m_s2=(sim.accel_m_s2[kept] / G).astype(np.float32).astype(np.float64) * G,
        imu_raw=[],
        mag_by_stamp={},
    )
    match = demo.match_samples(sim, rec)
    np.testing.assert_array_equal(match.index, kept)
    assert match.first_sample == 37
    assert match.stamp_offset_s == pytest.approx(1.7e9, abs=1e-3)

    other = demo.simulate(demo.DemoConfig(Path("unused"), 4.0, 8.0, 2.0, seed=6, domain_id=1))
    with pytest.raises(demo.DemoError, match="not those of the simulation"):
        demo.match_samples(other, rec)


def _body_rate_from_truth(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N-1, 3) rad/s between consecutive truth attitudes (q_enu_flu), body axes."""
    dq = quat_multiply(quat_conjugate(q[:-1]), q[1:])
    return quat_to_rotvec(dq) / np.diff(t)[:, None]


def test_the_demo_records_replays_and_reports_the_three_modes_and_leaves_no_process(
    tmp_path: Path,
) -> None:
    out = tmp_path / "demo"
    done = subprocess.run(
        [str(executable("inalign_nodes", "inalign_demo")), "--output", str(out), *FAST],
        capture_output=True,
        text=True,
        env=_environment(),
        timeout=240,
    )
    text = done.stdout + done.stderr
    assert done.returncode == 0, text
    assert not _left_behind(out), _left_behind(out)
    assert not _not_stopped_cleanly(out), _not_stopped_cleanly(out)
    started = set(_children(out))
    assert {"gx2_emulator", "gx2_node", "alignment_node", "strapdown_node"} <= started
    assert {"inalign_recorder", "replay_coarse", "replay_paper", "replay_full"} <= started
    assert not _tracebacks(out, done.stdout, done.stderr), text

    for mode in demo.MODES:
        doc = json.loads((out / f"replay_{mode}" / "alignment.json").read_text())
        assert doc["status"] == "aligned" and doc["mode"] == mode
    assert (out / "report" / "index.html").is_file()
    assert f"report: {out / 'report' / 'index.html'}" in done.stdout
    # The printed table: one line per mode, and the live graph's.
    lines = done.stdout.splitlines()
    for label in ("coarse (replay)", "paper (replay)", "full (replay)", "full (live)"):
        assert any(line.startswith(label) for line in lines), (label, done.stdout)

    summary = json.loads((out / "report" / "summary.json").read_text())
    rows = {Path(r["out"]).name: r for r in summary["replays"]}
    assert set(rows) == {"replay_coarse", "replay_paper", "replay_full", "live"}
    for row in rows.values():
        # The unit rests level: leveling is good to the accelerometer bias over g (a few mg).
        assert abs(row["roll_error_deg"]) < 1.0 and abs(row["pitch_error_deg"]) < 1.0, row
    assert "exact path" in " ".join(summary["notes"])  # the report re-ran the simulation

    # The truth sits on the very samples the graph recorded: the body rate between truth
    # attitudes matches the recorded gyro best at zero shift, through the swing.
    with ImuBagReader(out / "input_bag") as reader:
        blocks = list(reader.blocks())
        poses = list(reader.poses())
    t = np.concatenate([b.stamps for b in blocks])
    gyro = np.concatenate([b.gyro_rad_s for b in blocks])
    t_truth = np.array([p[0] for p in poses])
    np.testing.assert_allclose(t_truth, t, rtol=0.0, atol=1e-6)
    rate = _body_rate_from_truth(np.array([p[2] for p in poses]), t_truth)
    swing = slice(-300, -1)  # the last 3 s: well into the swing
    mid = 0.5 * (gyro[:-1] + gyro[1:])  # the rate between samples k and k+1
    rms = {
        shift: float(np.sqrt(np.mean((np.roll(mid, shift, axis=0)[swing] - rate[swing]) ** 2)))
        for shift in (-2, -1, 0, 1, 2)
    }
    assert min(rms, key=rms.__getitem__) == 0, rms
    assert np.max(np.abs(rate[swing])) > 0.5  # it does swing

    with AnyReader([out / "live" / "bag"], default_typestore=typestore()) as bag:
        counts = {c.topic: c.msgcount for c in bag.connections}
    assert counts["/imu/data_raw"] == t.size
    assert counts["/alignment/result"] == 1 and counts["/odometry/ins"] > 0


def test_ctrl_c_in_the_live_phase_stops_every_process_cleanly(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    stdout_path, stderr_path = tmp_path / "stdout", tmp_path / "stderr"
    with stdout_path.open("w") as stdout, stderr_path.open("w") as stderr:
        process = subprocess.Popen(
            [str(executable("inalign_nodes", "inalign_demo")), "--output", str(out), *FAST],
            stdout=stdout,
            stderr=stderr,
            env=_environment(),
        )
    try:
        deadline = time.monotonic() + 90.0
        while "gx2_emulator on" not in stdout_path.read_text():
            assert process.poll() is None, stdout_path.read_text() + stderr_path.read_text()
            assert time.monotonic() < deadline, "the live phase did not start"
            time.sleep(0.1)
        time.sleep(2.0)  # the emulator streams, the nodes align
        process.send_signal(signal.SIGINT)
        code = process.wait(timeout=30.0)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    stdout, stderr = stdout_path.read_text(), stderr_path.read_text()
    assert code == demo.EXIT_INTERRUPTED, stdout + stderr
    assert "every process it started has stopped" in stderr
    assert not _left_behind(out), _left_behind(out)
    # Each got SIGINT from the demo and exited 0 by itself (none killed, none orphaned).
    assert "gx2_emulator" in _children(out)
    assert not _not_stopped_cleanly(out), _not_stopped_cleanly(out)
    assert not _tracebacks(out, stdout, stderr), stdout + stderr
    # The recorder got its SIGINT and closed the bag.
    with AnyReader([out / "live" / "bag"], default_typestore=typestore()) as bag:
        assert any(c.topic == "/imu/data_raw" for c in bag.connections)


def _numbers(table: str) -> list[list[tuple[float, float]]]:
    """Each data row of a markdown table as (value, one unit of its last printed digit)."""
    rows = []
    for line in table.strip().splitlines()[2:]:
        cells = line.strip("|").split("|")[1:]
        tokens = [x for cell in cells for x in cell.replace("/", " ").split()]
        rows.append([(float(x), 10.0 ** -len(x.partition(".")[2])) for x in tokens])
    return rows


def test_the_readme_table_is_what_a_fresh_demo_with_the_defaults_prints(tmp_path: Path) -> None:
    # The demo is deterministic for its seed (the scenario begins with the driver's stream,
    # stamps come from the device timer alone): the README's table, which `make figures`
    # writes, is what any fresh run gives, to the last printed digit (one unit of it allowed
    # for a rounding boundary on another CPU).
    readme = tmp_path / "README.md"
    text = (REPO_ROOT / "README.md").read_text()
    readme.write_text(text)
    out = tmp_path / "demo"
    argv = [str(executable("inalign_nodes", "inalign_demo")), "--output", str(out)]
    done = subprocess.run(
        [*argv, "--readme", str(readme)],
        capture_output=True,
        text=True,
        env=_environment(),
        timeout=400,
    )
    assert done.returncode == 0, done.stdout + done.stderr

    def table(doc: str) -> str:
        begin = doc.index(demo.README_BEGIN) + len(demo.README_BEGIN)
        return doc[begin : doc.index(demo.README_END)]

    committed, fresh = _numbers(table(text)), _numbers(table(readme.read_text()))
    assert len(committed) == len(fresh) == 4
    cells = table(text).strip().splitlines()[2:]
    for row_committed, row_fresh, line in zip(committed, fresh, cells, strict=True):
        assert len(row_committed) == len(row_fresh) == 13, line
        for (a, unit), (b, _) in zip(row_committed, row_fresh, strict=True):
            assert abs(a - b) <= 1.01 * unit, (line, a, b)
    # The rest of the README is left as it was.
    assert readme.read_text().replace(table(readme.read_text()), "") == text.replace(
        table(text), ""
    )
