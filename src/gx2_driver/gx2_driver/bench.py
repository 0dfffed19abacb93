"""Benchmark of the serial path: records lost and latency from the emulator's write to delivery.

``measure(record, rate_hz, seconds)`` runs the emulator and :class:`Gx2Device` over a real
pseudo-terminal and reports, over the steady-state part of the run, how many streamed records
the driver did not deliver and the latency from the moment the emulator's write of a record
returned to the moment the driver's ``on_sample`` callback received it. Not a test: numbers
depend on the machine. ``python -m gx2_driver.bench`` prints a table.
"""

from __future__ import annotations

import math
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from gx2_driver import protocol as p
from gx2_driver.device import Gx2Device, Gx2Sample
from gx2_driver.emulator import Gx2Emulator, static_source


def link_limited_rate(record: int) -> float:
    """Highest GX2 rate (51200 / divider) whose records fit the 115200-baud link, Hz."""
    divider = max(p.DIVIDER_MIN, math.ceil(p.CYCLE_BASE_HZ * p.REPLY_LENGTH[record] / 11520))
    return p.rate_for_divider(divider)


def measure(
    record: int = 0xCB, rate_hz: float = 100.0, seconds: float = 5.0, speed: float = 1.0
) -> dict[str, Any]:
    """Stream ``record`` at ``rate_hz`` for ``seconds`` (wall) and measure loss and latency.

    Parameters
    ----------
    record : streamed record (0xC2, 0xCB, ...)
    rate_hz : device rate (rounded to 51200 / divider)
    seconds : measured wall time, after a 0.5 s warm-up
    speed : emulator speed (device seconds per wall second): > 1 probes the driver's headroom

    Returns
    -------
    dict with: record, rate_hz, speed, link_use (fraction of 11,520 B/s), written (records the
    emulator wrote in the window), delivered, lost, dropped_by_link (records the emulator could
    not fit on the link), checksum_errors, latency_median_ms, latency_p99_ms, latency_max_ms
    """
    divider = p.divider_for_rate(rate_hz)
    rate = p.rate_for_divider(divider)
    written: dict[int, float] = {}
    delivered: dict[int, float] = {}
    lock = threading.Lock()

    def on_write(_record: int, ticks: int, t: float) -> None:
        with lock:
            written[ticks] = t

    def on_sample(sample: Gx2Sample) -> None:
        t = time.perf_counter()
        with lock:
            delivered[sample.ticks] = t

    with tempfile.TemporaryDirectory(prefix="gx2bench") as tmp:
        link = Path(tmp) / "gx2"
        emulator = Gx2Emulator(
            link, static_source(rate), rate_hz=rate, speed=speed, on_write=on_write
        )
        device = Gx2Device(str(link), record=record, on_sample=on_sample, time_scale=speed)
        emulator.start()
        device.start()
        try:
            if not device.wait_connected(10.0):
                raise RuntimeError(f"the driver did not connect to the emulator at {link}")
            time.sleep(0.5)
            t0 = time.perf_counter()
            time.sleep(seconds)
            t1 = time.perf_counter()
            # Let the last records of the window arrive.
            time.sleep(0.3)
        finally:
            device.stop()
            emulator.stop()
    with lock:
        window = {k: t for k, t in written.items() if t0 <= t < t1}
        latency_s = np.array([delivered[k] - t for k, t in window.items() if k in delivered])
    got = int(latency_s.size)
    stats = device.stats
    return {
        "record": f"0x{record:02X}",
        "rate_hz": rate,
        "speed": speed,
        "link_use": rate * p.REPLY_LENGTH[record] / p.LINK_BYTES_PER_S,
        "written": len(window),
        "delivered": got,
        "lost": len(window) - got,
        "dropped_by_link": emulator.stats.records_dropped,
        "checksum_errors": stats.checksum_errors,
        "latency_median_ms": float(np.median(latency_s) * 1e3) if got else math.nan,
        "latency_p99_ms": float(np.percentile(latency_s, 99) * 1e3) if got else math.nan,
        "latency_max_ms": float(latency_s.max() * 1e3) if got else math.nan,
    }


def _table(rows: list[dict[str, Any]]) -> str:
    head = (
        f"{'record':>6} {'rate Hz':>8} {'speed':>5} {'link':>5} {'written':>7} {'lost':>5} "
        f"{'link drop':>9} {'median ms':>9} {'p99 ms':>7} {'max ms':>7}"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"{r['record']:>6} {r['rate_hz']:8.2f} {r['speed']:5.1f} {r['link_use']:5.0%} "
            f"{r['written']:7d} {r['lost']:5d} {r['dropped_by_link']:9d} "
            f"{r['latency_median_ms']:9.3f} {r['latency_p99_ms']:7.3f} {r['latency_max_ms']:7.3f}"
        )
    return "\n".join(lines)


def main(seconds: float = 10.0) -> str:
    """Run the standard set (100 Hz and the link-limited rate, CB and C2) and print a table."""
    rows = []
    for record in (0xCB, 0xC2):
        for rate in (100.0, link_limited_rate(record)):
            rows.append(measure(record, rate, seconds))
        # Headroom: the same link-limited stream four times faster than real time.
        rows.append(measure(record, link_limited_rate(record), seconds, speed=4.0))
    table = _table(rows)
    print(table)
    return table


if __name__ == "__main__":
    main()
