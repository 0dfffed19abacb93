"""Simulated IMU and magnetometer data: smooth trajectories, their exact signals, sensor errors.

A scenario is a trajectory written in closed form in the Earth-fixed east-north-up tangent
frame ``t`` at the starting point (position, velocity and acceleration, attitude ``q_t_b`` and
body rate ``ω_tb^b``, all analytic). From it the exact IMU signals follow without any
numerical differentiation, with Earth rate, Coriolis and the change of the gravity vector
over the trajectory included (``t`` rotates with the Earth at ``ω_ie``):

    ω_ib^b = C_b^t ω_ie^t + ω_tb^b
    f^b    = C_b^t (r̈^t + 2 ω_ie^t × ṙ^t - g^t(r))

where ``g^t(r)`` is WGS-84 normal gravity (gravitation plus centrifugal), of magnitude
``earth.gravity(lat, h)`` and along the local geodetic down at the current point. The truth
is reported in the local ENU frame ``n`` of the current point, as a strapdown mechanization
propagates it (Groves 2nd ed. §5.4): ``q_enu_flu = q_n_t ⊗ q_t_b``, ``v^n = C_n^t ṙ^t``, and the
signals equal those of the local-frame form ``ω_ib^b = C_b^n (ω_ie^n + ω_en^n) + ω_nb^b``,
``f^b = C_b^n (v̇^n + (2 ω_ie^n + ω_en^n) × v^n - g^n)`` (the tests check it numerically).

Scenarios (:data:`SCENARIOS`)
-----------------------------
``static``
    At rest for the whole duration.
``pendulum`` / ``static-pendulum``
    A simple pendulum (point mass on a massless arm of length ``arm_length_m``, pivot above
    the unit) swinging about the unit's body x axis, so roll oscillates, after ``rest_s``
    of rest (0 for ``pendulum``). The swing is the exact large-amplitude solution
    ``θ = 2 asin(k sn(ω0 τ, k²))``, ``k = sin(A/2)``, ``ω0 = sqrt(g/L)``, whose period is
    ``4 K(k²)/ω0 = 2π sqrt(L/g) (1 + A²/16 + ...)``; its amplitude is ramped up smoothly
    over ``ramp_s`` (the hand starting the swing). After the ramp the specific force has no
    component along the swing tangent (body y) apart from terms of order 1e-7 m/s² from the
    change of gravity with position. A secondary pitch wobble (a rotation of the unit
    about its own y axis, so it does not move the sensor nor change the tangent) of
    ``pitch_amplitude_deg`` at twice the swing frequency is added. The mount should be
    level (``roll_deg = pitch_deg = 0``); the swing axis is horizontal at ``yaw_deg``.
``turns``
    Rest, then repeated yaw turns of ``turn_deg`` about the vertical in place, each followed
    by a straight drive of ``drive_m`` along the heading (90° gives a square).
``stop-and-go``
    Rest, then repeated straight drives of ``drive_m`` forward, each followed by a stop
    (rest) of ``stop_s``.
``stop-turn-go``
    Rest, then repeated cycles of: a straight drive forward, a stop of ``stop_s``, a turn in
    place about the vertical by ``turn_deg`` (always the same way: counter-clockwise seen from
    above for a positive angle, i.e. to the left), another stop of ``stop_s``. The drive
    lengths follow ``drive_pattern_m`` cyclically, by default 2, 3, 4, 3, 4, 3, 2, 3 m: with
    quarter turns the eight legs close the path (each heading's legs sum to the opposite
    heading's), so every 8 cycles the unit is back where it started, in its initial heading,
    after turning a full circle twice. A leg of ``L`` metres takes ``drive_s L / drive_m``
    seconds (the pace of the other scenarios' drives). The default, 10 minutes, is a rest of
    ``rest_s`` = 120 s and three rounds of the pattern (160 s each), ending at rest. It is
    the indoor scenario: its field has a local disturbance of 0.3 µT per axis over 60 s by
    default (the other scenarios have none unless asked).
``tumble``
    Rest, then roll, pitch and yaw advance at different constant rates (ramped in
    smoothly), about the sensor's own centre: the body directions of gravity and of the
    magnetic field sweep the whole sphere (magnetometer calibration).
``six-position``
    Holds with z up, y up, y down, x down, x up and z down (the first lasting ``rest_s``,
    the others ``hold_s``), joined by smooth rotations of ``rotate_s`` about a body axis
    (accelerometer calibration).

Every motion uses the septic smooth step ``35u⁴ - 84u⁵ + 70u⁶ - 20u⁷``, whose first three
derivatives vanish at both ends: rates, specific force and their first derivative are
continuous, and every rest window is exactly at rest.

Sensor error model (:class:`SensorErrorModel`, :class:`SensorErrors`)
---------------------------------------------------------------------
Per sensor triad (gyro in rad/s, accel in m/s²)::

    raw = M @ true + b + b_gm(t) + b_rw(t) + w,   then rounded to the quantisation step

with ``M = I + diag(scale) + misalignment`` (small non-orthogonality, zero diagonal), ``b``
the turn-on bias (per axis: random sign, magnitude uniform in the preset's range), ``b_gm`` a
first-order Gauss-Markov process of standard deviation σ and correlation time τ, started
from its stationary distribution and propagated exactly
(``b_k = e^(-Δt/τ) b_(k-1) + σ sqrt(1 - e^(-2Δt/τ)) n_k``, driving-noise PSD 2σ²/τ),
``b_rw`` a rate random walk starting at zero (step ``RRW sqrt(Δt)``), and ``w`` white noise
of standard deviation ``ARW sqrt(rate)`` (VRW for the accelerometer), the samples being
point samples with that noise density over the Nyquist band. The calibration that undoes
it is ``true ≈ M⁻¹ (raw - b)`` (:class:`inalign_core.imu.Calibration` form:
``matrix = M⁻¹``). The magnetometer reads ``raw = S @ true + h + w`` with a symmetric
near-identity soft-iron matrix ``S`` and a hard-iron offset ``h`` in tesla.

Two calibrations are reported. The *exact* one (:meth:`SensorErrors.calibration`,
``exact_calibration`` in the truth metadata) undoes ``M``, ``b``, ``S`` and ``h`` exactly.
The *reported* one (:meth:`SensorErrors.reported_calibration`, ``calibration`` in the truth
metadata, what ``inalign simulate --calibration-out`` writes) is what a good but imperfect
magnetometer calibration (``inalign calibrate mag``) leaves: applied to the raw field it gives
``R @ true + r`` (plus the noise through it), with ``r`` the residual hard iron (T) and ``R``
the residual soft iron (symmetric, near identity), i.e. ``soft_iron = R S⁻¹`` and
``hard_iron = h - S R⁻¹ r``. Its gyro and accelerometer sections are the exact ones (no
residual is modelled for them).

The Earth field in ENU is ``F [cos I sin D, cos I cos D, -sin I]`` (strength ``F``,
inclination ``I`` positive downwards, declination ``D`` positive east); by default
``F = 50 µT``, ``D = 0`` and ``tan I = 2 tan(lat)`` (a dipole aligned with the spin axis).
``D`` is the true declination: a filter may be told another one (say 0) and its heading is
then off by the difference. Indoors the field at the sensor is the Earth field ``m^n`` plus a
local disturbance ``d(t)`` (``Scenario.mag_disturbance_sigma_t``, ``mag_disturbance_tau_s``),
modelled in ENU as a first-order Gauss-Markov vector of standard deviation σ per axis and
correlation time τ, started from its stationary distribution and propagated exactly like the
biases. The truth's magnetic field (``Truth.mag_t``) is then the field really at the sensor,
``C_b^n (m^n + d(t))``: what an error-free magnetometer reads, and what the exact calibration
recovers; the Earth field alone, what a filter's reference model knows, is ``C_b^n m^n``
(:func:`exact_imu`, :attr:`Scenario.field_enu_t`).

All randomness comes from one seed, split into independent streams (turn-on errors, and for
each triad the Gauss-Markov, the random walk and the white noise, and the disturbance), so the
same seed gives the same data whether it is generated at once (:func:`simulate`) or in chunks
(:func:`iter_simulation`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from inalign_core import earth
from inalign_core.imu import STANDARD_GRAVITY_M_S2, Calibration, NoiseModel
from inalign_core.rotation import (
    euler_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_rotate,
    rotvec_to_quat,
)
from inalign_core.types import FloatArray

JsonDict = dict[str, Any]

_DEG = math.pi / 180.0
_E_X = np.array([1.0, 0.0, 0.0])
_E_Y = np.array([0.0, 1.0, 0.0])
_E_Z = np.array([0.0, 0.0, 1.0])


class SimulationError(ValueError):
    """A scenario, sensor model or argument of the simulator is invalid."""


# --------------------------------------------------------------------------------------------
# Smooth profiles


def _special() -> Any:
    """scipy.special, imported at first use (a few tenths of a second)."""
    from scipy import special

    return special


def _smoothstep(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Septic smooth step s(u) on [0, 1] and its first two derivatives (u clipped)."""
    u = np.clip(u, 0.0, 1.0)
    u2 = u * u
    u3 = u2 * u
    s = u3 * u * (35.0 + u * (-84.0 + u * (70.0 - 20.0 * u)))
    ds = u3 * (140.0 + u * (-420.0 + u * (420.0 - 140.0 * u)))
    dds = u2 * (420.0 + u * (-1680.0 + u * (2100.0 - 840.0 * u)))
    return s, ds, dds


def _smoothstep_integral(u: FloatArray) -> FloatArray:
    """∫₀ᵘ s(x) dx, continued linearly (slope 1) for u > 1, 0 for u < 0."""
    c = np.clip(u, 0.0, 1.0)
    c4 = c**4
    inner = c4 * c * (7.0 + c * (-14.0 + c * (10.0 - 2.5 * c)))
    return np.asarray(inner + np.maximum(u - 1.0, 0.0), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Trajectories in the Earth-fixed tangent frame t


@dataclass(frozen=True)
class Kinematics:
    """Trajectory of the sensor in the Earth-fixed ENU tangent frame ``t`` at the start.

    Attributes
    ----------
    pos_m, vel_m_s, acc_m_s2 : ndarray, shape (N, 3)
        Position from the start point, and its first and second time derivatives in ``t``.
    q_t_b : ndarray, shape (N, 4)
        Attitude, body FLU to ``t`` (scalar first).
    rate_tb_b_rad_s : ndarray, shape (N, 3)
        Angular rate of the body relative to ``t``, in body axes.
    """

    pos_m: FloatArray
    vel_m_s: FloatArray
    acc_m_s2: FloatArray
    q_t_b: FloatArray
    rate_tb_b_rad_s: FloatArray


Trajectory = Callable[[FloatArray], Kinematics]


@dataclass(frozen=True)
class _Segment:
    duration_s: float
    axis_b: FloatArray  # unit rotation axis in body axes (fixed during the segment)
    angle_rad: float
    move_t_m: FloatArray  # displacement in t over the segment

    @property
    def is_rest(self) -> bool:
        return self.angle_rad == 0.0 and not np.any(self.move_t_m)


class _SegmentPath:
    """Piecewise motion: per segment a smooth rotation about a body axis and a translation."""

    def __init__(self, q0: FloatArray, segments: list[_Segment]) -> None:
        if not segments:
            raise SimulationError("a segment path needs at least one segment")
        self.segments = segments
        durations = np.array([s.duration_s for s in segments])
        self.starts = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
        self.durations = durations
        self.axes = np.array([s.axis_b for s in segments])
        self.angles = np.array([s.angle_rad for s in segments])
        self.moves = np.array([s.move_t_m for s in segments])
        q_start = [q0]
        p_start = [np.zeros(3)]
        for s in segments[:-1]:
            q_start.append(quat_multiply(q_start[-1], rotvec_to_quat(s.axis_b * s.angle_rad)))
            p_start.append(p_start[-1] + s.move_t_m)
        self.q_start = np.array(q_start)
        self.p_start = np.array(p_start)

    def __call__(self, time_s: FloatArray) -> Kinematics:
        k = np.clip(np.searchsorted(self.starts, time_s, side="right") - 1, 0, len(self.starts) - 1)
        dur = self.durations[k]
        s, ds, dds = _smoothstep((time_s - self.starts[k]) / dur)
        angle = self.angles[k]
        axis = self.axes[k]
        move = self.moves[k]
        q = quat_multiply(self.q_start[k], rotvec_to_quat(axis * (angle * s)[:, None]))
        return Kinematics(
            pos_m=self.p_start[k] + move * s[:, None],
            vel_m_s=move * (ds / dur)[:, None],
            acc_m_s2=move * (dds / dur**2)[:, None],
            q_t_b=q,
            rate_tb_b_rad_s=axis * (angle * ds / dur)[:, None],
        )

    def rest_windows(self) -> list[tuple[float, float]]:
        windows: list[tuple[float, float]] = []
        for seg, start in zip(self.segments, self.starts, strict=True):
            if not seg.is_rest:
                continue
            end = float(start) + seg.duration_s
            if windows and windows[-1][1] == float(start):
                windows[-1] = (windows[-1][0], end)
            else:
                windows.append((float(start), end))
        return windows


class _PathBuilder:
    """Appends segments while tracking the attitude and heading at the end of the path."""

    def __init__(self, q0: FloatArray) -> None:
        self.q0 = q0
        self.q = q0
        self.segments: list[_Segment] = []
        self.length_s = 0.0

    def _add(self, seg: _Segment) -> None:
        self.segments.append(seg)
        self.length_s += seg.duration_s
        self.q = quat_multiply(self.q, rotvec_to_quat(seg.axis_b * seg.angle_rad))

    def rest(self, duration_s: float) -> None:
        self._add(_Segment(duration_s, _E_Z, 0.0, np.zeros(3)))

    def rotate_body(self, axis_b: FloatArray, angle_rad: float, duration_s: float) -> None:
        self._add(_Segment(duration_s, axis_b / np.linalg.norm(axis_b), angle_rad, np.zeros(3)))

    def turn(self, angle_rad: float, duration_s: float) -> None:
        # About the vertical of t: the same fixed axis seen from the body at segment start.
        self.rotate_body(quat_rotate(quat_conjugate(self.q), _E_Z), angle_rad, duration_s)

    def drive(self, distance_m: float, duration_s: float) -> None:
        forward = quat_rotate(self.q, _E_X)
        horizontal = np.array([forward[0], forward[1], 0.0])
        norm = float(np.linalg.norm(horizontal))
        if norm < 1e-6:
            raise SimulationError("cannot drive: the body x axis is vertical (no heading)")
        self._add(_Segment(duration_s, _E_Z, 0.0, horizontal / norm * distance_m))

    def build(self) -> _SegmentPath:
        return _SegmentPath(self.q0, self.segments)


class _Pendulum:
    """Simple pendulum swinging about a horizontal axis through a pivot above the sensor."""

    def __init__(
        self,
        q0: FloatArray,
        yaw_rad: float,
        arm_m: float,
        amplitude_rad: float,
        pitch_amplitude_rad: float,
        ramp_s: float,
        start_s: float,
        gravity_m_s2: float,
    ) -> None:
        self.q0 = q0
        self.axis_t = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
        self.side_t = np.cross(_E_Z, self.axis_t)  # direction the sensor moves for θ > 0
        self.arm_m = arm_m
        self.k = math.sin(0.5 * amplitude_rad)
        self.omega0 = math.sqrt(gravity_m_s2 / arm_m)
        self.period_s = 4.0 * float(_special().ellipk(self.k**2)) / self.omega0
        self.pitch_amplitude_rad = pitch_amplitude_rad
        self.pitch_omega = 2.0 * (2.0 * math.pi / self.period_s)
        self.ramp_s = ramp_s
        self.start_s = start_s

    def __call__(self, time_s: FloatArray) -> Kinematics:
        tau = np.maximum(time_s - self.start_s, 0.0)
        r, dr, ddr = _smoothstep(tau / self.ramp_s)
        dr = dr / self.ramp_s
        ddr = ddr / self.ramp_s**2
        sn, cn, _, _ = _special().ellipj(self.omega0 * tau, self.k**2)
        # Free swing Θ and its derivatives (sin(Θ/2) = k sn, cos(Θ/2) = dn).
        big = 2.0 * np.arcsin(self.k * sn)
        dbig = 2.0 * self.k * self.omega0 * cn
        ddbig = -(self.omega0**2) * np.sin(big)
        theta = r * big
        dtheta = dr * big + r * dbig
        ddtheta = ddr * big + 2.0 * dr * dbig + r * ddbig
        sp = np.sin(self.pitch_omega * tau)
        cp = np.cos(self.pitch_omega * tau)
        psi = self.pitch_amplitude_rad * r * sp
        dpsi = self.pitch_amplitude_rad * (dr * sp + r * self.pitch_omega * cp)

        st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
        up, side = _E_Z, self.side_t
        tangent = st * up + ct * side
        normal = ct * up - st * side
        pos = self.arm_m * ((1.0 - ct) * up + st * side)
        vel = self.arm_m * dtheta[:, None] * tangent
        acc = self.arm_m * (ddtheta[:, None] * tangent + (dtheta**2)[:, None] * normal)

        q_swing = rotvec_to_quat(self.axis_t * theta[:, None])
        q_wobble = rotvec_to_quat(_E_Y * psi[:, None])
        q = quat_multiply(quat_multiply(q_swing, self.q0), q_wobble)
        rate = dtheta[:, None] * quat_rotate(quat_conjugate(q), self.axis_t) + _E_Y * dpsi[:, None]
        return Kinematics(pos, vel, acc, q, rate)


class _Tumble:
    """Roll, pitch and yaw advancing at constant rates (ramped in) about the sensor's centre."""

    def __init__(
        self, rpy0_rad: FloatArray, rates_rad_s: FloatArray, ramp_s: float, start_s: float
    ) -> None:
        self.rpy0 = rpy0_rad
        self.rates = rates_rad_s
        self.ramp_s = ramp_s
        self.start_s = start_s

    def __call__(self, time_s: FloatArray) -> Kinematics:
        u = (time_s - self.start_s) / self.ramp_s
        r, _, _ = _smoothstep(u)
        angles = self.rpy0 + self.rates * (self.ramp_s * _smoothstep_integral(u))[:, None]
        d_angles = self.rates * r[:, None]
        roll, pitch, yaw = angles[:, 0], angles[:, 1], angles[:, 2]
        dr, dp, dy = d_angles[:, 0], d_angles[:, 1], d_angles[:, 2]
        sr, cr = np.sin(roll), np.cos(roll)
        sp, cp = np.sin(pitch), np.cos(pitch)
        # Body rate of C = Rz(yaw) Ry(pitch) Rx(roll) from the angle rates.
        rate = np.stack(
            [dr - dy * sp, dp * cr + dy * cp * sr, -dp * sr + dy * cp * cr],
            axis=-1,
        )
        n = time_s.shape[0]
        zeros = np.zeros((n, 3))
        return Kinematics(zeros, zeros.copy(), zeros.copy(), euler_to_quat(roll, pitch, yaw), rate)


# --------------------------------------------------------------------------------------------
# Scenarios


@dataclass(frozen=True)
class Scenario:
    """A trajectory and where it happens; see the module docstring for each ``name``.

    Attributes
    ----------
    name : str
        One of :data:`SCENARIOS`.
    duration_s : float
        Length of the record, s. The trajectory is cut at the end (or, if its motions end
        earlier, the last pose is held).
    rest_s : float
        Initial rest before any motion, s (unused by ``static``).
    rate_hz : float
        Sample rate, Hz.
    t0_s : float
        Stamp of the first sample, s; sample k has stamp ``t0_s + k / rate_hz``.
    lat_deg, lon_deg, height_m : float
        Geodetic start point (deg, deg, ellipsoidal m).
    roll_deg, pitch_deg, yaw_deg : float
        Initial attitude (REP-103 angles of ``q_enu_flu``), deg.
    arm_length_m, amplitude_deg, pitch_amplitude_deg, ramp_s : float
        Pendulum arm, swing amplitude (roll), secondary pitch wobble amplitude, and the time
        over which the swing (or the tumble rate) builds up.
    turn_deg, turn_s, drive_m, drive_s, stop_s : float
        ``turns``, ``stop-and-go`` and ``stop-turn-go``: turn angle (positive
        counter-clockwise seen from above) and time, drive length and time, stop time.
    drive_pattern_m : tuple of float
        ``stop-turn-go``: the lengths of its drives, m, repeated in this order.
    hold_s, rotate_s : float
        ``six-position``: length of each hold after the first, and of each rotation.
    tumble_rates_deg_s : tuple of 3 float
        ``tumble``: final roll, pitch and yaw rates, deg/s.
    field_t : float
        Earth magnetic field strength, T.
    inclination_deg : float or None
        Magnetic inclination (dip, positive down), deg; None for ``atan(2 tan(lat))``.
    declination_deg : float
        True magnetic declination (positive east) of the simulated field, deg.
    mag_disturbance_sigma_t, mag_disturbance_tau_s : float
        Local field disturbance added to the Earth field: σ per ENU axis (T, 0 for none) and
        correlation time (s) of its Gauss-Markov process, drawn from the seed. A property of
        the place, not of the unit: a calibration tumble done away from iron and a drive
        indoors can then use the same simulated unit (the same :class:`SensorErrors`).
    """

    name: str
    duration_s: float = 60.0
    rest_s: float = 0.0
    rate_hz: float = 100.0
    t0_s: float = 1000.0
    lat_deg: float = 45.0
    lon_deg: float = 9.0
    height_m: float = 100.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 30.0
    arm_length_m: float = 0.5
    amplitude_deg: float = 20.0
    pitch_amplitude_deg: float = 2.0
    ramp_s: float = 2.0
    turn_deg: float = 90.0
    turn_s: float = 4.0
    drive_m: float = 2.0
    drive_s: float = 4.0
    stop_s: float = 5.0
    drive_pattern_m: tuple[float, ...] = (2.0, 3.0, 4.0, 3.0, 4.0, 3.0, 2.0, 3.0)
    hold_s: float = 15.0
    rotate_s: float = 5.0
    tumble_rates_deg_s: tuple[float, float, float] = (25.3, 2.1, 8.9)
    field_t: float = 50e-6
    inclination_deg: float | None = None
    declination_deg: float = 0.0
    mag_disturbance_sigma_t: float = 0.0
    mag_disturbance_tau_s: float = 60.0

    def __post_init__(self) -> None:
        if self.name not in SCENARIOS:
            raise SimulationError(
                f"unknown scenario {self.name!r}; choose one of {', '.join(SCENARIOS)}"
            )
        positive = (
            *("duration_s", "rate_hz", "arm_length_m", "ramp_s", "turn_s", "drive_s"),
            *("stop_s", "hold_s", "rotate_s", "field_t", "mag_disturbance_tau_s"),
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise SimulationError(f"scenario {self.name!r}: {name} must be > 0, got {value}")
        for name in ("rest_s", "mag_disturbance_sigma_t"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise SimulationError(f"scenario {self.name!r}: {name} must be >= 0, got {value}")
        if self.name == "six-position" and self.rest_s <= 0.0:
            raise SimulationError("scenario 'six-position': rest_s (the first hold) must be > 0")
        if not -90.0 < self.lat_deg < 90.0:
            raise SimulationError(f"lat_deg must be strictly inside (-90, 90), got {self.lat_deg}")
        if not 0.0 <= self.amplitude_deg < 180.0:
            raise SimulationError(f"amplitude_deg must be in [0, 180), got {self.amplitude_deg}")
        if self.duration_s * self.rate_hz < 1.0:
            raise SimulationError("duration_s * rate_hz must give at least one sample")
        pattern = self.drive_pattern_m
        if not pattern or not all(math.isfinite(x) and x > 0.0 for x in pattern):
            raise SimulationError(
                f"scenario {self.name!r}: drive_pattern_m must be lengths > 0, got {pattern}"
            )

    # -- derived quantities ------------------------------------------------------------------

    @property
    def n_samples(self) -> int:
        """Number of samples, ``round(duration_s * rate_hz)``."""
        return round(self.duration_s * self.rate_hz)

    @property
    def lla0(self) -> FloatArray:
        """Start point ``[lat_rad, lon_rad, h_m]``, shape (3,)."""
        return np.array([self.lat_deg * _DEG, self.lon_deg * _DEG, self.height_m])

    @property
    def q0_enu_flu(self) -> FloatArray:
        """Initial attitude, shape (4,)."""
        return euler_to_quat(self.roll_deg * _DEG, self.pitch_deg * _DEG, self.yaw_deg * _DEG)

    @property
    def inclination_rad(self) -> float:
        """Magnetic inclination used, rad (the dipole value when not given)."""
        if self.inclination_deg is not None:
            return self.inclination_deg * _DEG
        return math.atan(2.0 * math.tan(self.lat_deg * _DEG))

    @property
    def field_enu_t(self) -> FloatArray:
        """Earth magnetic field in ENU (without the local disturbance), T, shape (3,)."""
        inc = self.inclination_rad
        dec = self.declination_deg * _DEG
        return self.field_t * np.array(
            [math.cos(inc) * math.sin(dec), math.cos(inc) * math.cos(dec), -math.sin(inc)]
        )

    @property
    def swing_period_s(self) -> float | None:
        """Period of the pendulum swing, s (exact for the amplitude), None if no pendulum."""
        traj = self.trajectory()
        return traj.period_s if isinstance(traj, _Pendulum) else None

    def trajectory(self) -> Trajectory:
        """The trajectory as a function of time since the start (s, shape (N,))."""
        q0 = self.q0_enu_flu
        name = self.name
        if name in ("pendulum", "static-pendulum"):
            g0 = float(earth.gravity(self.lat_deg * _DEG, self.height_m))
            return _Pendulum(
                q0,
                self.yaw_deg * _DEG,
                self.arm_length_m,
                self.amplitude_deg * _DEG,
                self.pitch_amplitude_deg * _DEG,
                self.ramp_s,
                self.rest_s,
                g0,
            )
        if name == "tumble":
            rpy0 = np.array([self.roll_deg, self.pitch_deg, self.yaw_deg]) * _DEG
            return _Tumble(rpy0, np.array(self.tumble_rates_deg_s) * _DEG, self.ramp_s, self.rest_s)
        return self._segment_path()

    def _segment_path(self) -> _SegmentPath:
        b = _PathBuilder(self.q0_enu_flu)
        name = self.name
        if name == "static":
            b.rest(self.duration_s)
        elif name == "six-position":
            b.rest(self.rest_s)
            # z up -> y up -> y down -> x down -> x up -> z down.
            moves = [(_E_X, 90.0), (_E_X, 180.0), (_E_Z, 90.0), (_E_Y, 180.0), (_E_Y, -90.0)]
            for axis, angle_deg in moves:
                b.rotate_body(axis, angle_deg * _DEG, self.rotate_s)
                b.rest(self.hold_s)
        else:
            if self.rest_s > 0.0:
                b.rest(self.rest_s)
            leg = 0
            while b.length_s < self.duration_s:
                if name == "turns":
                    b.turn(self.turn_deg * _DEG, self.turn_s)
                    b.drive(self.drive_m, self.drive_s)
                elif name == "stop-turn-go":
                    length_m = self.drive_pattern_m[leg % len(self.drive_pattern_m)]
                    leg += 1
                    # The pace of a drive_m drive in drive_s: longer legs take longer, so
                    # no leg is driven harder than the others.
                    b.drive(length_m, self.drive_s * length_m / self.drive_m)
                    b.rest(self.stop_s)
                    b.turn(self.turn_deg * _DEG, self.turn_s)
                    b.rest(self.stop_s)
                else:  # stop-and-go
                    b.drive(self.drive_m, self.drive_s)
                    b.rest(self.stop_s)
        return b.build()

    def rest_windows_s(self) -> list[tuple[float, float]]:
        """Intervals of exact rest, as times since the start (s), clipped to the record."""
        traj = self.trajectory()
        if isinstance(traj, _SegmentPath):
            windows = traj.rest_windows()
            if traj.segments[-1].is_rest:
                # The last pose is held beyond the final segment.
                windows[-1] = (windows[-1][0], math.inf)
        else:
            windows = [(0.0, self.rest_s)] if self.rest_s > 0.0 else []
        last = (self.n_samples - 1) / self.rate_hz
        return [(start, min(end, last)) for start, end in windows if start <= last]


def _factory(name: str, **defaults: Any) -> Callable[[], Scenario]:
    def make() -> Scenario:
        return Scenario(name, **defaults)

    return make


SCENARIOS: dict[str, Callable[[], Scenario]] = {
    "static": _factory("static", duration_s=300.0, roll_deg=2.0, pitch_deg=-1.5),
    "pendulum": _factory("pendulum", duration_s=60.0),
    "static-pendulum": _factory("static-pendulum", duration_s=180.0, rest_s=120.0),
    "turns": _factory("turns", duration_s=120.0, rest_s=30.0),
    "stop-and-go": _factory("stop-and-go", duration_s=120.0, rest_s=30.0),
    "stop-turn-go": _factory(
        "stop-turn-go",
        duration_s=600.0,
        rest_s=120.0,
        mag_disturbance_sigma_t=0.3e-6,
        mag_disturbance_tau_s=60.0,
    ),
    "tumble": _factory("tumble", duration_s=190.0, rest_s=10.0),
    "six-position": _factory("six-position", duration_s=120.0, rest_s=15.0),
}
"""Scenario name -> factory of its default :class:`Scenario`."""


def make_scenario(name: str, **overrides: Any) -> Scenario:
    """Default scenario ``name`` with some fields replaced (``dataclasses.replace``).

    Raises
    ------
    SimulationError
        If the name is unknown or a field is invalid.
    """
    if name not in SCENARIOS:
        raise SimulationError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    try:
        return dataclasses.replace(SCENARIOS[name](), **overrides)
    except TypeError as exc:
        raise SimulationError(f"scenario {name!r}: {exc}") from exc


# --------------------------------------------------------------------------------------------
# Exact signals


@dataclass(frozen=True)
class Truth:
    """True state and error-free sensor signals at each sample (local ENU frame, FLU body).

    Attributes
    ----------
    q_enu_flu : ndarray, shape (N, 4)
        Attitude, body to the local ENU frame at the current point (sign continuous in
        time, not forced to w >= 0).
    pos_enu_m : ndarray, shape (N, 3)
        Position in the ENU tangent frame at the start point, m.
    vel_enu_m_s : ndarray, shape (N, 3)
        Velocity over the Earth in the local ENU frame, m/s.
    lat_rad, lon_rad, h_m : ndarray, shape (N,)
        Geodetic position.
    gyro_rad_s : ndarray, shape (N, 3)
        Exact angular rate ω_ib^b (inertial, Earth rate included), rad/s.
    accel_m_s2 : ndarray, shape (N, 3)
        Exact specific force f^b, m/s².
    mag_t : ndarray, shape (N, 3)
        Exact magnetic field at the sensor in body axes, T: the Earth field plus the local
        disturbance (what an error-free magnetometer reads, and what the exact calibration
        recovers from the raw readings).
    mag_disturbance_enu_t : ndarray, shape (N, 3)
        The local disturbance included in ``mag_t``, in ENU, T (zero from :func:`exact_imu`,
        which knows only the Earth field; :func:`iter_simulation` draws it). The Earth field
        alone in body axes is ``quat_rotate(quat_conjugate(q_enu_flu), scenario.field_enu_t)``.
    """

    q_enu_flu: FloatArray
    pos_enu_m: FloatArray
    vel_enu_m_s: FloatArray
    lat_rad: FloatArray
    lon_rad: FloatArray
    h_m: FloatArray
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    mag_t: FloatArray
    mag_disturbance_enu_t: FloatArray


def _c_ecef_enu(lat: FloatArray, lon: FloatArray) -> FloatArray:
    """Matrices (..., 3, 3) whose columns are east, north and up in ECEF."""
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    zero = np.zeros_like(lat)
    return np.stack(
        [
            np.stack([-so, -sl * co, cl * co], axis=-1),
            np.stack([co, -sl * so, cl * so], axis=-1),
            np.stack([zero, cl, sl], axis=-1),
        ],
        axis=-2,
    )


def exact_imu(scenario: Scenario, time_s: npt.ArrayLike) -> Truth:
    """Truth and exact IMU/magnetometer signals of a scenario at arbitrary times.

    Parameters
    ----------
    scenario : Scenario
    time_s : array_like, shape (N,)
        Times since the start of the trajectory (not stamps), s.

    Returns
    -------
    Truth
        With the Earth field only (the local disturbance is a random process, drawn from the
        seed by :func:`iter_simulation`).
    """
    t = np.atleast_1d(np.asarray(time_s, dtype=np.float64))
    if t.ndim != 1:
        raise SimulationError(f"time_s must be one-dimensional, got shape {t.shape}")
    kin = scenario.trajectory()(t)
    lla0 = scenario.lla0
    lla = earth.enu_to_lla(kin.pos_m, lla0)
    lat, lon, h = lla[:, 0], lla[:, 1], lla[:, 2]
    c_e_t = _c_ecef_enu(lla0[:1], lla0[1:2])[0]
    c_e_n = _c_ecef_enu(lat, lon)
    c_n_t = np.einsum("nji,jk->nik", c_e_n, c_e_t)
    up_t = np.einsum("ji,nj->ni", c_e_t, c_e_n[:, :, 2])
    gravity_t = -earth.gravity(lat, h)[:, None] * up_t
    w_ie_t = earth.earth_rate_enu(lla0[0])

    f_t = kin.acc_m_s2 + 2.0 * np.cross(w_ie_t, kin.vel_m_s) - gravity_t
    q_b_t = quat_conjugate(kin.q_t_b)
    accel = quat_rotate(q_b_t, f_t)
    gyro = quat_rotate(q_b_t, w_ie_t) + kin.rate_tb_b_rad_s

    # c_n_t is within ~|pos|/R of identity: its quaternion has w near 1 (no sign flips).
    q_n_t = _dcm_to_quat_near_identity(c_n_t)
    q_n_b = quat_multiply(q_n_t, kin.q_t_b)
    vel_n = np.einsum("nij,nj->ni", c_n_t, kin.vel_m_s)
    mag = quat_rotate(quat_conjugate(q_n_b), scenario.field_enu_t)
    no_disturbance = np.zeros((t.shape[0], 3))
    return Truth(q_n_b, kin.pos_m, vel_n, lat, lon, h, gyro, accel, mag, no_disturbance)


def _dcm_to_quat_near_identity(c: FloatArray) -> FloatArray:
    w = 0.5 * np.sqrt(np.maximum(1.0 + c[:, 0, 0] + c[:, 1, 1] + c[:, 2, 2], 0.0))
    inv = 0.25 / w
    q = np.stack(
        [
            w,
            (c[:, 2, 1] - c[:, 1, 2]) * inv,
            (c[:, 0, 2] - c[:, 2, 0]) * inv,
            (c[:, 1, 0] - c[:, 0, 1]) * inv,
        ],
        axis=-1,
    )
    return np.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Sensor errors


@dataclass(frozen=True)
class SensorErrorModel:
    """Distribution of sensor errors (the same for each axis, SI units); see :meth:`draw`.

    Turn-on biases are drawn per axis with a random sign and a magnitude uniform in
    ``[min, max]`` (so a preset's stated range is a guarantee); scale factors, misalignment
    entries, hard iron and soft-iron deviations are zero-mean normal with the given sigma.
    Rate random walk (``*_rrw_*``) adds a random walk, starting at zero, to the bias.

    ``mag_residual_hard_iron_sigma_t`` and ``mag_residual_soft_iron_sigma`` are the errors the
    reported calibration leaves (see the module docstring): the residual offset per axis, T,
    and the residual soft-iron deviation, drawn like the soft iron (``I + (A + Aᵀ)/2`` with
    ``A`` normal of that σ: σ on the diagonal, σ/√2 off it). They change no reading, only
    :meth:`SensorErrors.reported_calibration`.

    The local field disturbance is the place's, not the unit's: see :class:`Scenario`.
    """

    name: str
    gyro_bias_range_rad_s: tuple[float, float] = (0.0, 0.0)
    gyro_bias_instability_rad_s: float = 0.0
    gyro_bias_tau_s: float = 100.0
    gyro_rrw_rad_s_sqrt_s: float = 0.0
    gyro_arw_rad_sqrt_s: float = 0.0
    gyro_scale_sigma: float = 0.0
    gyro_misalignment_sigma_rad: float = 0.0
    gyro_quantization_rad_s: float = 0.0
    accel_bias_range_m_s2: tuple[float, float] = (0.0, 0.0)
    accel_bias_instability_m_s2: float = 0.0
    accel_bias_tau_s: float = 100.0
    accel_rrw_m_s2_sqrt_s: float = 0.0
    accel_vrw_m_s_sqrt_s: float = 0.0
    accel_scale_sigma: float = 0.0
    accel_misalignment_sigma_rad: float = 0.0
    accel_quantization_m_s2: float = 0.0
    mag_hard_iron_sigma_t: float = 0.0
    mag_soft_iron_sigma: float = 0.0
    mag_noise_t: float = 0.0
    mag_quantization_t: float = 0.0
    mag_residual_hard_iron_sigma_t: float = 0.0
    mag_residual_soft_iron_sigma: float = 0.0

    def __post_init__(self) -> None:
        for name in ("gyro_bias_range_rad_s", "accel_bias_range_m_s2"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi < math.inf:
                raise SimulationError(f"sensor model {self.name!r}: {name} needs 0 <= min <= max")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not (math.isfinite(value) and value >= 0.0):
                raise SimulationError(f"sensor model {self.name!r}: {f.name} must be finite, >= 0")
        if self.gyro_bias_tau_s <= 0.0 or self.accel_bias_tau_s <= 0.0:
            raise SimulationError(f"sensor model {self.name!r}: bias correlation times must be > 0")

    @classmethod
    def from_noise_model(cls, name: str, noise: NoiseModel, **others: Any) -> SensorErrorModel:
        """Model whose random errors are those of a filter's :class:`NoiseModel`.

        ARW, VRW, Gauss-Markov σ and τ and rate random walk are taken over; the turn-on
        bias magnitudes are uniform in ``[σ/2, 3σ/2]`` of the noise model's turn-on σ (RMS
        1.04 σ). ``others`` sets the remaining fields (scale, misalignment, quantisation,
        magnetometer). The noise model must be the same on the three axes.

        Raises
        ------
        SimulationError
            If a noise parameter differs between axes or a field is invalid.
        """

        def iso(attr: str) -> float:
            values = np.asarray(getattr(noise, attr), dtype=np.float64)
            if not np.all(values == values.flat[0]):
                raise SimulationError(f"noise model {name!r}: {attr} differs between axes")
            return float(values.flat[0])

        def bias_range(attr: str) -> tuple[float, float]:
            sigma = iso(attr)
            return (0.5 * sigma, 1.5 * sigma)

        fields_from_noise: dict[str, Any] = {
            "gyro_bias_range_rad_s": bias_range("gyro_bias_sigma_rad_s"),
            "gyro_bias_instability_rad_s": iso("gyro_bias_instability_rad_s"),
            "gyro_bias_tau_s": iso("gyro_bias_tau_s"),
            "gyro_rrw_rad_s_sqrt_s": iso("gyro_rrw_rad_s_sqrt_s"),
            "gyro_arw_rad_sqrt_s": iso("gyro_arw_rad_sqrt_s"),
            "accel_bias_range_m_s2": bias_range("accel_bias_sigma_m_s2"),
            "accel_bias_instability_m_s2": iso("accel_bias_instability_m_s2"),
            "accel_bias_tau_s": iso("accel_bias_tau_s"),
            "accel_rrw_m_s2_sqrt_s": iso("accel_rrw_m_s2_sqrt_s"),
            "accel_vrw_m_s_sqrt_s": iso("accel_vrw_m_s_sqrt_s"),
        }
        try:
            return cls(name, **(fields_from_noise | others))
        except TypeError as exc:
            raise SimulationError(f"sensor model {name!r}: {exc}") from exc

    @classmethod
    def ideal(cls) -> SensorErrorModel:
        """No errors at all."""
        return cls("ideal")

    @classmethod
    def gx2(cls) -> SensorErrorModel:
        """MicroStrain 3DM-GX2 class (MEMS), built on :meth:`NoiseModel.gx2`.

        From the noise model (placeholders, the datasheet was not found;
        docs/gx2-protocol.md §14): gyro turn-on bias 0.1-0.3 deg/s per axis, ARW 3.5 deg/√h
        (0.58 deg/s per sample at 100 Hz, like the ROS 1 driver's default 0.012 rad/s),
        Gauss-Markov instability 20 deg/h over 300 s; accelerometer turn-on bias 2.5-7.5 mg, VRW
        0.12 m/s/√h, instability 0.5 mg over 100 s (at the time of writing). Added here:
        scale factor 0.2 % and misalignment 1 mrad (σ), quantisation of a 16-bit converter
        over ±300 deg/s, ±5 g and ±1.2 G; magnetometer hard iron 2 µT, soft iron 2 % (σ),
        noise 0.1 µT per sample; what its calibration leaves: residual hard iron 0.3 µT and
        soft iron 0.5 % (σ).
        """
        return cls.from_noise_model(
            "gx2",
            NoiseModel.gx2(),
            gyro_scale_sigma=2e-3,
            gyro_misalignment_sigma_rad=1e-3,
            gyro_quantization_rad_s=600.0 * _DEG / 65536.0,
            accel_scale_sigma=2e-3,
            accel_misalignment_sigma_rad=1e-3,
            accel_quantization_m_s2=10.0 * STANDARD_GRAVITY_M_S2 / 65536.0,
            mag_hard_iron_sigma_t=2e-6,
            mag_soft_iron_sigma=0.02,
            mag_noise_t=0.1e-6,
            mag_quantization_t=2.4e-4 / 65536.0,
            mag_residual_hard_iron_sigma_t=0.3e-6,
            mag_residual_soft_iron_sigma=0.005,
        )

    @classmethod
    def tactical(cls) -> SensorErrorModel:
        """Tactical grade, built on :meth:`NoiseModel.tactical`.

        Gyro turn-on bias 0.5-1.5 deg/h, ARW 0.05 deg/√h; accelerometer turn-on bias
        50-150 µg (tighter than the noise model's 1 mg prior), VRW 0.03 m/s/√h; scale
        factor and misalignment 100 ppm and 0.1 mrad (σ); magnetometer hard iron 0.5 µT,
        soft iron 0.5 %, noise 0.05 µT; calibration residuals 0.1 µT and 0.1 %.
        """
        micro_g = 1e-6 * STANDARD_GRAVITY_M_S2
        return cls.from_noise_model(
            "tactical",
            NoiseModel.tactical(),
            accel_bias_range_m_s2=(50.0 * micro_g, 150.0 * micro_g),
            gyro_scale_sigma=1e-4,
            gyro_misalignment_sigma_rad=1e-4,
            gyro_quantization_rad_s=1e-7,
            accel_scale_sigma=1e-4,
            accel_misalignment_sigma_rad=1e-4,
            accel_quantization_m_s2=1e-5,
            mag_hard_iron_sigma_t=0.5e-6,
            mag_soft_iron_sigma=0.005,
            mag_noise_t=0.05e-6,
            mag_residual_hard_iron_sigma_t=0.1e-6,
            mag_residual_soft_iron_sigma=0.001,
        )

    def draw(self, rng: np.random.Generator) -> SensorErrors:
        """One realisation of the turn-on errors (and the Gauss-Markov starting values).

        The same number of values is drawn whatever the sigmas, so each error depends on the
        seed and its own sigma only, not on the other fields of the model.
        """

        def bias(lo_hi: tuple[float, float]) -> FloatArray:
            lo, hi = lo_hi
            sign = rng.choice(np.array([-1.0, 1.0]), size=3)
            return np.asarray(sign * rng.uniform(lo, hi, size=3), dtype=np.float64)

        def misalignment(sigma: float) -> FloatArray:
            m = sigma * rng.standard_normal((3, 3))
            np.fill_diagonal(m, 0.0)
            return np.asarray(m, dtype=np.float64)

        soft = self.mag_soft_iron_sigma * rng.standard_normal((3, 3))
        errors = SensorErrors(
            model=self.name,
            gyro_bias_rad_s=bias(self.gyro_bias_range_rad_s),
            gyro_scale=self.gyro_scale_sigma * rng.standard_normal(3),
            gyro_misalignment=misalignment(self.gyro_misalignment_sigma_rad),
            gyro_gm_initial_rad_s=self.gyro_bias_instability_rad_s * rng.standard_normal(3),
            gyro_bias_instability_rad_s=self.gyro_bias_instability_rad_s,
            gyro_bias_tau_s=self.gyro_bias_tau_s,
            gyro_rrw_rad_s_sqrt_s=self.gyro_rrw_rad_s_sqrt_s,
            gyro_arw_rad_sqrt_s=self.gyro_arw_rad_sqrt_s,
            gyro_quantization_rad_s=self.gyro_quantization_rad_s,
            accel_bias_m_s2=bias(self.accel_bias_range_m_s2),
            accel_scale=self.accel_scale_sigma * rng.standard_normal(3),
            accel_misalignment=misalignment(self.accel_misalignment_sigma_rad),
            accel_gm_initial_m_s2=self.accel_bias_instability_m_s2 * rng.standard_normal(3),
            accel_bias_instability_m_s2=self.accel_bias_instability_m_s2,
            accel_bias_tau_s=self.accel_bias_tau_s,
            accel_rrw_m_s2_sqrt_s=self.accel_rrw_m_s2_sqrt_s,
            accel_vrw_m_s_sqrt_s=self.accel_vrw_m_s_sqrt_s,
            accel_quantization_m_s2=self.accel_quantization_m_s2,
            mag_hard_iron_t=self.mag_hard_iron_sigma_t * rng.standard_normal(3),
            mag_soft_iron=np.eye(3) + 0.5 * (soft + soft.T),
            mag_noise_t=self.mag_noise_t,
            mag_quantization_t=self.mag_quantization_t,
        )
        # Drawn after all the others, so that those (and every record made before these
        # fields existed) stay the same for a seed.
        residual_hard_iron = self.mag_residual_hard_iron_sigma_t * rng.standard_normal(3)
        residual_soft = self.mag_residual_soft_iron_sigma * rng.standard_normal((3, 3))
        return dataclasses.replace(
            errors,
            mag_residual_hard_iron_t=residual_hard_iron,
            mag_residual_soft_iron=np.eye(3) + 0.5 * (residual_soft + residual_soft.T),
        )


SENSOR_MODELS: dict[str, Callable[[], SensorErrorModel]] = {
    "gx2": SensorErrorModel.gx2,
    "tactical": SensorErrorModel.tactical,
    "ideal": SensorErrorModel.ideal,
}
"""Preset name -> factory of its :class:`SensorErrorModel`."""


def _zeros3() -> FloatArray:
    return np.zeros(3)


def _zeros33() -> FloatArray:
    return np.zeros((3, 3))


def _eye3() -> FloatArray:
    return np.eye(3)


def _inv(m: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.inv(m), dtype=np.float64)


@dataclass(frozen=True)
class SensorErrors:
    """One realisation of the sensor errors (see the module docstring for the model).

    The default instance has no errors at all.

    Attributes
    ----------
    gyro_bias_rad_s, accel_bias_m_s2 : ndarray, shape (3,)
        Turn-on (constant) biases.
    gyro_scale, accel_scale : ndarray, shape (3,)
        Scale-factor errors (fractions).
    gyro_misalignment, accel_misalignment : ndarray, shape (3, 3)
        Non-orthogonality / misalignment, rad, zero diagonal.
    gyro_gm_initial_rad_s, accel_gm_initial_m_s2 : ndarray, shape (3,)
        Gauss-Markov bias at the first sample.
    gyro_bias_instability_rad_s, gyro_bias_tau_s, accel_bias_instability_m_s2,
    accel_bias_tau_s : float
        Gauss-Markov σ and τ.
    gyro_rrw_rad_s_sqrt_s, accel_rrw_m_s2_sqrt_s : float
        Rate (acceleration) random walk of the bias.
    gyro_arw_rad_sqrt_s, accel_vrw_m_s_sqrt_s : float
        White-noise densities.
    gyro_quantization_rad_s, accel_quantization_m_s2, mag_quantization_t : float
        Output resolution (0 for none).
    mag_hard_iron_t : ndarray, shape (3,)
        Hard-iron offset, T.
    mag_soft_iron : ndarray, shape (3, 3)
        Soft-iron distortion ``S`` (symmetric, near identity): raw = S true + hard iron.
    mag_noise_t : float
        Magnetometer white noise per sample, T.
    mag_residual_hard_iron_t : ndarray, shape (3,)
        Residual hard iron ``r`` left by the reported calibration, T: its output is
        ``R true + r`` (body axes, after the correction).
    mag_residual_soft_iron : ndarray, shape (3, 3)
        Residual soft iron ``R`` left by the reported calibration (symmetric, near identity).
    """

    model: str = "ideal"
    gyro_bias_rad_s: FloatArray = field(default_factory=_zeros3)
    gyro_scale: FloatArray = field(default_factory=_zeros3)
    gyro_misalignment: FloatArray = field(default_factory=_zeros33)
    gyro_gm_initial_rad_s: FloatArray = field(default_factory=_zeros3)
    gyro_bias_instability_rad_s: float = 0.0
    gyro_bias_tau_s: float = 100.0
    gyro_rrw_rad_s_sqrt_s: float = 0.0
    gyro_arw_rad_sqrt_s: float = 0.0
    gyro_quantization_rad_s: float = 0.0
    accel_bias_m_s2: FloatArray = field(default_factory=_zeros3)
    accel_scale: FloatArray = field(default_factory=_zeros3)
    accel_misalignment: FloatArray = field(default_factory=_zeros33)
    accel_gm_initial_m_s2: FloatArray = field(default_factory=_zeros3)
    accel_bias_instability_m_s2: float = 0.0
    accel_bias_tau_s: float = 100.0
    accel_rrw_m_s2_sqrt_s: float = 0.0
    accel_vrw_m_s_sqrt_s: float = 0.0
    accel_quantization_m_s2: float = 0.0
    mag_hard_iron_t: FloatArray = field(default_factory=_zeros3)
    mag_soft_iron: FloatArray = field(default_factory=_eye3)
    mag_noise_t: float = 0.0
    mag_quantization_t: float = 0.0
    mag_residual_hard_iron_t: FloatArray = field(default_factory=_zeros3)
    mag_residual_soft_iron: FloatArray = field(default_factory=_eye3)

    @property
    def gyro_matrix(self) -> FloatArray:
        """``M = I + diag(scale) + misalignment`` of the gyro (raw = M true + bias)."""
        return np.asarray(np.eye(3) + np.diag(self.gyro_scale) + self.gyro_misalignment)

    @property
    def accel_matrix(self) -> FloatArray:
        """``M = I + diag(scale) + misalignment`` of the accelerometer."""
        return np.asarray(np.eye(3) + np.diag(self.accel_scale) + self.accel_misalignment)

    def calibration(self) -> Calibration:
        """The exact calibration: it removes the deterministic errors exactly.

        ``Calibration.apply_*(raw)`` then returns the true signal plus the noise and the
        Gauss-Markov / random-walk part of the bias (through ``M⁻¹``); for the magnetometer
        the true field at the sensor (local disturbance included) plus the noise. It is
        ``exact_calibration`` in :meth:`to_dict`. A user's calibration is never this good:
        see :meth:`reported_calibration`.
        """
        return Calibration(
            gyro_bias_rad_s=self.gyro_bias_rad_s.copy(),
            gyro_matrix=_inv(self.gyro_matrix),
            accel_bias_m_s2=self.accel_bias_m_s2.copy(),
            accel_matrix=_inv(self.accel_matrix),
            mag_hard_iron_t=self.mag_hard_iron_t.copy(),
            mag_soft_iron=_inv(self.mag_soft_iron),
        )

    def reported_calibration(self) -> Calibration:
        """The calibration the simulation reports: the exact one with the magnetometer residuals.

        What a good but imperfect magnetometer calibration leaves: ``apply_mag(raw)`` returns
        ``R @ true + r`` plus the noise through the correction (``R`` =
        ``mag_residual_soft_iron``, ``r`` = ``mag_residual_hard_iron_t``), so its
        ``mag_soft_iron`` is ``R S⁻¹`` and its ``mag_hard_iron_t`` is ``h - S R⁻¹ r``. The
        gyro and accelerometer sections are those of :meth:`calibration` (no residual is
        modelled there). It is ``calibration`` in :meth:`to_dict` and the file
        ``inalign simulate --calibration-out`` writes; without residuals (the ``ideal``
        preset) it equals :meth:`calibration`.
        """
        exact = self.calibration()
        r_soft = self.mag_residual_soft_iron
        # R S⁻¹ (raw - h') = R true + r for raw = S true + h  <=>  h' = h - S R⁻¹ r
        offset = self.mag_soft_iron @ np.linalg.solve(r_soft, self.mag_residual_hard_iron_t)
        return dataclasses.replace(
            exact,
            mag_hard_iron_t=self.mag_hard_iron_t - offset,
            mag_soft_iron=r_soft @ exact.mag_soft_iron,
        )

    def to_dict(self) -> JsonDict:
        """JSON-serialisable form (lists and floats only), e.g. for ``inalign.truth``.

        ``calibration`` holds the reported calibration (:meth:`reported_calibration`, with the
        magnetometer residuals) and ``exact_calibration`` the exact one (:meth:`calibration`),
        both in the YAML layout of :class:`inalign_core.imu.Calibration`.
        """

        def lst(a: npt.ArrayLike) -> list[Any]:
            out: list[Any] = np.asarray(a, dtype=np.float64).tolist()
            return out

        return {
            "model": self.model,
            "convention": (
                "raw = error_matrix @ true + bias + gauss_markov(t) + random_walk(t) + white "
                "noise, then quantised; mag raw = soft_iron_distortion @ true + hard_iron + "
                "noise, true mag = the field at the sensor (Earth field + local disturbance); "
                "a calibration gives matrix @ (raw - bias), and soft_iron @ (raw - hard_iron) "
                "for the mag; exact_calibration: the true signals; calibration (the reported "
                "one, what a user's calibration file would hold): gyro and accel exact, mag "
                "residual_soft_iron @ true mag + residual_hard_iron"
            ),
            "gyro": {
                "bias_rad_s": lst(self.gyro_bias_rad_s),
                "scale_factor": lst(self.gyro_scale),
                "misalignment_rad": lst(self.gyro_misalignment),
                "error_matrix": lst(self.gyro_matrix),
                "gauss_markov_initial_rad_s": lst(self.gyro_gm_initial_rad_s),
                "bias_instability_rad_s": self.gyro_bias_instability_rad_s,
                "bias_tau_s": self.gyro_bias_tau_s,
                "rrw_rad_s_sqrt_s": self.gyro_rrw_rad_s_sqrt_s,
                "arw_rad_sqrt_s": self.gyro_arw_rad_sqrt_s,
                "quantization_rad_s": self.gyro_quantization_rad_s,
            },
            "accel": {
                "bias_m_s2": lst(self.accel_bias_m_s2),
                "scale_factor": lst(self.accel_scale),
                "misalignment_rad": lst(self.accel_misalignment),
                "error_matrix": lst(self.accel_matrix),
                "gauss_markov_initial_m_s2": lst(self.accel_gm_initial_m_s2),
                "bias_instability_m_s2": self.accel_bias_instability_m_s2,
                "bias_tau_s": self.accel_bias_tau_s,
                "rrw_m_s2_sqrt_s": self.accel_rrw_m_s2_sqrt_s,
                "vrw_m_s_sqrt_s": self.accel_vrw_m_s_sqrt_s,
                "quantization_m_s2": self.accel_quantization_m_s2,
            },
            "mag": {
                "hard_iron_t": lst(self.mag_hard_iron_t),
                "soft_iron_distortion": lst(self.mag_soft_iron),
                "noise_t": self.mag_noise_t,
                "quantization_t": self.mag_quantization_t,
                "residual_hard_iron_t": lst(self.mag_residual_hard_iron_t),
                "residual_soft_iron": lst(self.mag_residual_soft_iron),
            },
            "calibration": self.reported_calibration().to_dict(),
            "exact_calibration": self.calibration().to_dict(),
        }


# --------------------------------------------------------------------------------------------
# Simulation


@dataclass(frozen=True)
class Simulation:
    """Simulated measurements with their truth (one record, or one chunk of it).

    Attributes
    ----------
    scenario : Scenario
    stamps : ndarray, shape (N,)
        Sample stamps, s.
    gyro_rad_s, accel_m_s2, mag_t : ndarray, shape (N, 3)
        Measured angular rate (rad/s), specific force (m/s²) and magnetic field (T), FLU.
    truth : Truth
        True state and error-free signals at the same samples (the magnetic field with the
        local disturbance: the field at the sensor).
    gyro_bias_rad_s, accel_bias_m_s2 : ndarray, shape (N, 3)
        True additive bias at each sample (turn-on plus Gauss-Markov).
    sensor_errors : SensorErrors
    seed : int or None
        The integer seed used (None when a Generator was given).
    rest_windows : list of (float, float)
        Stamps (start, end) of the intervals of exact rest of the whole record.
    """

    scenario: Scenario
    stamps: FloatArray
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    mag_t: FloatArray
    truth: Truth
    gyro_bias_rad_s: FloatArray
    accel_bias_m_s2: FloatArray
    sensor_errors: SensorErrors
    seed: int | None
    rest_windows: list[tuple[float, float]]

    @property
    def errors(self) -> JsonDict:
        """The true sensor errors, JSON-serialisable (:meth:`SensorErrors.to_dict`)."""
        return self.sensor_errors.to_dict()

    def metadata(self) -> JsonDict:
        """Everything needed to reproduce and judge the record, JSON-serialisable.

        Keys: ``generator``, ``scenario`` (all fields), ``seed``, ``t0_s``, ``rate_hz``,
        ``lat_deg``, ``lon_deg``, ``height_m``, ``initial_q_enu_flu``, ``swing_period_s``,
        ``rest_windows`` (stamp pairs), ``magnetic_field`` (the true Earth field: its
        declination is the true one, which a filter need not be told; and the local
        disturbance's parameters) and ``sensor_errors`` (:meth:`SensorErrors.to_dict`:
        ``calibration`` the reported calibration, ``exact_calibration`` the exact one).
        """
        sc = self.scenario
        inc = sc.inclination_rad
        return {
            "generator": "inalign_core.simulate",
            "scenario": dataclasses.asdict(sc),
            "seed": self.seed,
            "t0_s": sc.t0_s,
            "rate_hz": sc.rate_hz,
            "lat_deg": sc.lat_deg,
            "lon_deg": sc.lon_deg,
            "height_m": sc.height_m,
            "initial_q_enu_flu": sc.q0_enu_flu.tolist(),
            "swing_period_s": sc.swing_period_s,
            "rest_windows": [[a, b] for a, b in self.rest_windows],
            "magnetic_field": {
                "note": (
                    "the true Earth field the data were made with: a filter told another "
                    "declination (e.g. 0) errs in heading by the difference; the field at the "
                    "sensor (truth mag) adds the local disturbance, a Gauss-Markov ENU vector"
                ),
                "strength_t": sc.field_t,
                "inclination_deg": inc / _DEG,
                "true_declination_deg": sc.declination_deg,
                "earth_enu_t": sc.field_enu_t.tolist(),
                "disturbance_sigma_t": sc.mag_disturbance_sigma_t,
                "disturbance_tau_s": sc.mag_disturbance_tau_s,
            },
            "sensor_errors": self.errors,
        }


class _BiasProcess:
    """Gauss-Markov plus random-walk bias per axis, generated chunk by chunk (exact recursion)."""

    def __init__(
        self,
        initial: FloatArray,
        sigma: float,
        tau_s: float,
        rrw: float,
        dt_s: float,
        rng_gm: np.random.Generator,
        rng_rw: np.random.Generator,
    ) -> None:
        self.phi = math.exp(-dt_s / tau_s)
        self.gain = sigma * math.sqrt(-math.expm1(-2.0 * dt_s / tau_s))
        self.rw_gain = rrw * math.sqrt(dt_s)
        self.initial = initial
        self.sigma = sigma
        self.gm_prev: FloatArray | None = None
        self.rw_prev = np.zeros(3)
        self.rng_gm = rng_gm
        self.rng_rw = rng_rw
        self.started = False

    def next(self, n: int) -> FloatArray:
        first = not self.started
        self.started = True
        if self.sigma == 0.0:
            gm = np.tile(self.initial, (n, 1))
        else:
            w = self.gain * self.rng_gm.standard_normal((n, 3))
            if self.gm_prev is None:
                # The first sample is the (stationary) initial value; its driving draw is unused.
                w[0] = self.initial
                zi = np.zeros((1, 3))
            else:
                zi = self.phi * self.gm_prev[None]
            from scipy import signal  # here: scipy.signal takes half a second to import

            gm = np.asarray(
                signal.lfilter([1.0], [1.0, -self.phi], w, axis=0, zi=zi)[0], dtype=np.float64
            )
            self.gm_prev = gm[-1].copy()
        if self.rw_gain == 0.0:
            return gm
        steps = self.rw_gain * self.rng_rw.standard_normal((n, 3))
        if first:
            steps[0] = 0.0  # the random walk starts at zero
        rw = self.rw_prev + np.cumsum(steps, axis=0)
        self.rw_prev = rw[-1].copy()
        return np.asarray(gm + rw, dtype=np.float64)


def _quantize(x: FloatArray, step: float) -> FloatArray:
    return x if step == 0.0 else np.asarray(step * np.round(x / step), dtype=np.float64)


def _resolve_errors(
    imu: str | SensorErrorModel | SensorErrors, ideal: bool, rng: np.random.Generator
) -> SensorErrors:
    if ideal:
        return SensorErrors()
    if isinstance(imu, SensorErrors):
        return imu
    if isinstance(imu, str):
        if imu not in SENSOR_MODELS:
            raise SimulationError(
                f"unknown sensor model {imu!r}; choose one of {', '.join(SENSOR_MODELS)}"
            )
        imu = SENSOR_MODELS[imu]()
    return imu.draw(rng)


def iter_simulation(
    scenario: Scenario,
    imu: str | SensorErrorModel | SensorErrors = "gx2",
    seed: int | np.random.Generator = 0,
    ideal: bool = False,
    chunk_samples: int = 60_000,
) -> Iterator[Simulation]:
    """Generate a record chunk by chunk (bounded memory for long records).

    Parameters
    ----------
    scenario : Scenario
    imu : str, SensorErrorModel or SensorErrors
        A preset name (``gx2``, ``tactical``, ``ideal``), a model to draw from, or fixed
        errors (the noise is still drawn from ``seed``).
    seed : int or numpy Generator
        Source of all randomness; the same seed gives the same record for any chunking.
    ideal : bool
        If true, no sensor errors at all whatever ``imu`` says (the scenario's local field
        disturbance stays: it is the field an ideal magnetometer measures).
    chunk_samples : int
        Samples per chunk (the last may be shorter).

    Yields
    ------
    Simulation
        Consecutive chunks; each carries the whole record's rest windows.
    """
    if chunk_samples < 1:
        raise SimulationError(f"chunk_samples must be >= 1, got {chunk_samples}")
    # Streams: 0 turn-on errors, 1/2 gyro/accel Gauss-Markov, 3/4/5 gyro/accel/mag white
    # noise, 6/7 gyro/accel random walk, 8 the local field disturbance. A stream added at the
    # end leaves the others as they were (spawned children depend on their index only).
    if isinstance(seed, np.random.Generator):
        streams = seed.spawn(9)
        seed_value: int | None = None
    else:
        streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(9)]
        seed_value = int(seed)
    errors = _resolve_errors(imu, ideal, streams[0])
    dt = 1.0 / scenario.rate_hz
    gyro_bias_process = _BiasProcess(
        errors.gyro_gm_initial_rad_s,
        errors.gyro_bias_instability_rad_s,
        errors.gyro_bias_tau_s,
        errors.gyro_rrw_rad_s_sqrt_s,
        dt,
        streams[1],
        streams[6],
    )
    accel_bias_process = _BiasProcess(
        errors.accel_gm_initial_m_s2,
        errors.accel_bias_instability_m_s2,
        errors.accel_bias_tau_s,
        errors.accel_rrw_m_s2_sqrt_s,
        dt,
        streams[2],
        streams[7],
    )
    # The disturbance is a Gauss-Markov vector like a bias (no random walk): the same exact
    # recursion, carried over from chunk to chunk.
    disturbance_sigma = scenario.mag_disturbance_sigma_t
    disturbance_process = _BiasProcess(
        disturbance_sigma * streams[8].standard_normal(3),  # stationary start
        disturbance_sigma,
        scenario.mag_disturbance_tau_s,
        0.0,
        dt,
        streams[8],
        streams[8],
    )
    field_enu_t = scenario.field_enu_t
    gyro_sigma = errors.gyro_arw_rad_sqrt_s * math.sqrt(scenario.rate_hz)
    accel_sigma = errors.accel_vrw_m_s_sqrt_s * math.sqrt(scenario.rate_hz)
    windows = [(scenario.t0_s + a, scenario.t0_s + b) for a, b in scenario.rest_windows_s()]
    m_gyro, m_accel = errors.gyro_matrix, errors.accel_matrix

    def white(sigma: float, rng: np.random.Generator, n: int) -> FloatArray:
        return sigma * rng.standard_normal((n, 3)) if sigma > 0.0 else np.zeros((n, 3))

    n_total = scenario.n_samples
    for k0 in range(0, n_total, chunk_samples):
        n = min(chunk_samples, n_total - k0)
        time_s = np.arange(k0, k0 + n, dtype=np.float64) / scenario.rate_hz
        truth = exact_imu(scenario, time_s)
        disturbance = disturbance_process.next(n)
        if disturbance_sigma > 0.0:
            truth = dataclasses.replace(
                truth,
                mag_t=quat_rotate(quat_conjugate(truth.q_enu_flu), field_enu_t + disturbance),
                mag_disturbance_enu_t=disturbance,
            )
        gyro_bias = errors.gyro_bias_rad_s + gyro_bias_process.next(n)
        accel_bias = errors.accel_bias_m_s2 + accel_bias_process.next(n)
        gyro = truth.gyro_rad_s @ m_gyro.T + gyro_bias + white(gyro_sigma, streams[3], n)
        accel = truth.accel_m_s2 @ m_accel.T + accel_bias + white(accel_sigma, streams[4], n)
        mag = (
            truth.mag_t @ errors.mag_soft_iron.T
            + errors.mag_hard_iron_t
            + white(errors.mag_noise_t, streams[5], n)
        )
        yield Simulation(
            scenario=scenario,
            stamps=scenario.t0_s + time_s,
            gyro_rad_s=_quantize(gyro, errors.gyro_quantization_rad_s),
            accel_m_s2=_quantize(accel, errors.accel_quantization_m_s2),
            mag_t=_quantize(mag, errors.mag_quantization_t),
            truth=truth,
            gyro_bias_rad_s=gyro_bias,
            accel_bias_m_s2=accel_bias,
            sensor_errors=errors,
            seed=seed_value,
            rest_windows=windows,
        )


def simulate(
    scenario: Scenario | str,
    imu: str | SensorErrorModel | SensorErrors = "gx2",
    seed: int | np.random.Generator = 0,
    ideal: bool = False,
) -> Simulation:
    """Generate a whole record at once (equal to the concatenation of :func:`iter_simulation`).

    Parameters
    ----------
    scenario : Scenario or str
        A scenario, or the name of a default one (:data:`SCENARIOS`).
    imu, seed, ideal
        As for :func:`iter_simulation`.

    Returns
    -------
    Simulation
    """
    if isinstance(scenario, str):
        scenario = make_scenario(scenario)
    return next(iter_simulation(scenario, imu, seed, ideal, chunk_samples=scenario.n_samples))
