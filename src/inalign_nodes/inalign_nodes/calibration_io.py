"""The calibration file (YAML) read into and written from the core's Calibration.

Format (every section and key optional; identity and zeros by default)::

    gyro:  {bias_rad_s: [x, y, z], matrix: [[..], [..], [..]]}   # corrected = matrix @ (raw - bias)
    accel: {bias_m_s2: [x, y, z], matrix: [[..], [..], [..]]}
    mag:   {hard_iron_t: [x, y, z], soft_iron: [[..], [..], [..]]}   # soft_iron @ (raw - hard_iron)
"""

from __future__ import annotations

from pathlib import Path

import yaml

from inalign_core.imu import Calibration, CalibrationError


def read_calibration(path: str | Path) -> Calibration:
    """Read a calibration file; a problem raises CalibrationError naming the file and key."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read calibration file: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "syntax error"
        raise CalibrationError(f"{p}: not valid YAML: {first}") from None
    return Calibration.from_dict(data, source=str(p))


def write_calibration(calibration: Calibration, path: str | Path) -> None:
    """Write the calibration file (floats written exactly: reading it back round-trips)."""
    Path(path).write_text(
        yaml.safe_dump(calibration.to_dict(), sort_keys=False, default_flow_style=None),
        encoding="utf-8",
    )
