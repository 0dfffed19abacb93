"""Device timer to host time: tick unwrapping and a slew-limited offset and drift filter.

The GX2 timer counts 19,660,800 ticks/s in 32 bits and wraps every 218.45 s. A sample's stamp
is its device time plus an estimate of (host clock - device clock) plus a fixed ``time_offset``
for the latency nobody can measure from the host (docs/gx2-protocol.md §8, §12). Stamps keep
the device's exact spacing; host scheduling jitter reaches them only through the offset
estimate, which moves by at most ``max_slew`` seconds per second.

The estimate follows the ROS 1 driver's idea (accumulate about a second, then a fixed-gain
alpha-beta update of offset and drift) with one change: each block contributes the
**minimum** of (host receive time - device time), not the mean. A record can only arrive late,
never early, so the minimum sits on the true offset plus the smallest transport latency and
ignores scheduling spikes, where a mean is pulled by every one of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gx2_driver.protocol import TICKS_PER_S, TIMER_MODULUS


class TickUnwrapper:
    """Turns the 32-bit device timer into a tick count that keeps increasing past 2³².

    A value below the previous one is a wrap; one wrap between two samples is all that can
    happen at the GX2's lowest rate (1 Hz, wrap period 218 s).
    """

    def __init__(self) -> None:
        self._last: int | None = None
        self._wraps = 0

    def reset(self) -> None:
        """Start over (a new device connection: the timer may have restarted)."""
        self._last = None
        self._wraps = 0

    @property
    def wraps(self) -> int:
        """Wraps of the 32-bit timer seen since the last reset."""
        return self._wraps

    def unwrap(self, ticks: int) -> int:
        """Total ticks of the u32 timer value ``ticks``."""
        if self._last is not None and ticks < self._last:
            self._wraps += 1
        self._last = ticks
        return self._wraps * TIMER_MODULUS + ticks


@dataclass(frozen=True)
class ClockFilterConfig:
    """Tuning of :class:`DeviceClock`.

    Attributes
    ----------
    block_s : device seconds per block minimum (one filter update per block)
    gain_offset, gain_drift : alpha and beta of the per-block update; beta ≈ alpha²/(2 - alpha)
        is the Benedict-Bordner choice (well damped)
    max_slew : largest change of the applied offset per second of device time, s/s. 0.005
        keeps 10 ms stamp steps within 0.05 ms while removing a 20 ms start error in 4 s.
    max_drift : bound on the estimated clock-rate difference, s/s (the timer is ±0.01 %)
    reset_threshold_s : a block minimum this far below the prediction, or ``step_blocks`` of
        them in a row this far above, is a step of the host clock and is followed at once; a
        sample with this much more device time than host time since the last one restarts the
        estimate (device restart, host clock stepped back)
    step_blocks : consecutive late blocks that make a step up
    min_step_s : the smallest step between two stamps. A stamp is never earlier than the one
        before it, unless the host clock itself stepped back by more than ``reset_threshold_s``
    """

    block_s: float = 1.0
    gain_offset: float = 0.2
    gain_drift: float = 0.02
    max_slew: float = 0.005
    max_drift: float = 1e-3
    reset_threshold_s: float = 0.25
    step_blocks: int = 3
    min_step_s: float = 1e-6


class DeviceClock:
    """Maps (device ticks, host receive time) pairs to strictly increasing host-time stamps.

    Parameters
    ----------
    time_offset : fixed offset added to every stamp, s (negative: the sample was taken
        before it could be received)
    time_scale : device seconds per host second; 1 for a real device, the emulator's
        ``--speed`` when it runs faster than real time
    config : filter tuning
    follow_host : False: the offset is that of the first sample (after a restart, of its
        first sample), then held: stamps are the device's time exactly, a host clock that
        runs apart from it is not followed
    """

    def __init__(
        self,
        time_offset: float = 0.0,
        time_scale: float = 1.0,
        config: ClockFilterConfig | None = None,
        follow_host: bool = True,
    ) -> None:
        if not time_scale > 0.0:
            raise ValueError(f"time_scale must be positive, got {time_scale}")
        self.time_offset = time_offset
        self.time_scale = time_scale
        self.config = config or ClockFilterConfig()
        self.follow_host = follow_host
        self.resets = 0
        self._unwrapper = TickUnwrapper()
        self._last_stamp = -math.inf
        self._host0: float | None = None
        self._restart()

    def _restart(self) -> None:
        self._unwrapper.reset()
        self._started = False
        self._offset = 0.0  # applied offset, s
        self._estimate = 0.0  # filtered offset at _update_dev, s
        self._drift = 0.0
        self._updates = 0
        self._late_blocks = 0
        self._block_min = math.inf
        self._block_start = 0.0
        self._update_dev = 0.0
        self._last_dev = 0.0
        self._last_host = 0.0

    def reset(self) -> None:
        """Forget the device (reconnection); stamps stay increasing across the reset."""
        self._restart()

    @property
    def offset_s(self) -> float:
        """Applied offset host time - device time, s (diagnostics: the time-sync offset)."""
        return self._offset

    @property
    def drift(self) -> float:
        """Estimated host clock rate minus device clock rate, s/s."""
        return self._drift

    @property
    def wraps(self) -> int:
        """Timer wraps since the last reset."""
        return self._unwrapper.wraps

    def _host(self, host_time: float) -> float:
        if self._host0 is None:
            self._host0 = host_time
        return self._host0 + (host_time - self._host0) * self.time_scale

    def device_time(self, ticks: int) -> float:
        """Unwrapped device time of u32 ``ticks`` since the last reset's epoch, s.

        Advances the unwrapper: call once per sample, in order (``stamp`` does).
        """
        return self._unwrapper.unwrap(ticks) / TICKS_PER_S

    def stamp(self, ticks: int, host_time: float) -> float:
        """Stamp of a sample with u32 timer ``ticks`` received at ``host_time`` (s)."""
        cfg = self.config
        host = self._host(host_time)
        dev = self.device_time(ticks)
        if self._started and dev - self._last_dev > host - self._last_host + cfg.reset_threshold_s:
            # More device time passed than host time: impossible for one clock pair, so the
            # timer restarted (seen as a wrap) or the host clock stepped back. The opposite,
            # host time running ahead, is what a reader that was not scheduled for a while
            # sees, and is no reason to restart.
            self.resets += 1
            self._restart()
            dev = self.device_time(ticks)
        d = host - dev
        if not self._started:
            self._started = True
            self._offset = self._estimate = d
            self._block_start = self._update_dev = dev
            self._last_dev = dev
        d_dev = dev - self._last_dev
        if self.follow_host:
            self._follow(d, dev, d_dev)
        self._last_dev = dev
        self._last_host = host
        stamp = dev + self._offset + self.time_offset
        # Small steps back (a restart re-anchored on a late sample) are held off; a large one
        # is the host clock itself stepping back, and stamps follow it.
        behind = self._last_stamp + cfg.min_step_s - stamp
        if 0.0 < behind <= cfg.reset_threshold_s:
            stamp = self._last_stamp + cfg.min_step_s
        self._last_stamp = stamp
        return stamp

    def _follow(self, d: float, dev: float, d_dev: float) -> None:
        """Move the applied offset towards the filtered (host - device) time ``d``."""
        cfg = self.config
        self._block_min = min(self._block_min, d)
        if self._updates == 0:
            # Until the first block is complete its running minimum is the best estimate.
            self._estimate = self._block_min
            self._update_dev = dev
        if dev - self._block_start >= cfg.block_s:
            self._update_block(dev)
        target = self._estimate + self._drift * (dev - self._update_dev)
        limit = cfg.max_slew * d_dev
        self._offset += min(max(target - self._offset, -limit), limit)

    def _update_block(self, dev: float) -> None:
        cfg = self.config
        span = dev - self._update_dev
        predicted = self._estimate + self._drift * span
        error = self._block_min - predicted
        if self._updates == 0:
            self._estimate = self._block_min
        elif error < -cfg.reset_threshold_s or (
            error > cfg.reset_threshold_s and self._late_blocks + 1 >= cfg.step_blocks
        ):
            # A step, not noise: slewing would take minutes, so jump. Records cannot arrive
            # before they were sent, so a step down is believed at once; a step up only when
            # it persists, since a backlog read after a stall of the reader looks the same.
            self.resets += 1
            self._estimate = self._offset = self._block_min
            self._drift = 0.0
            self._late_blocks = 0
        elif error > cfg.reset_threshold_s:
            self._late_blocks += 1
        else:
            self._late_blocks = 0
            self._estimate = predicted + cfg.gain_offset * error
            if span > 0.0:
                drift = self._drift + cfg.gain_drift * error / span
                self._drift = min(max(drift, -cfg.max_drift), cfg.max_drift)
        self._updates += 1
        self._update_dev = dev
        self._block_start = dev
        self._block_min = math.inf
