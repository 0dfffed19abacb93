"""inalign_core.aot: the argument check in front of the kernels built ahead of time.

(That they give the JIT's numbers bit for bit is in test_filter_kernels.)
"""

from __future__ import annotations

import numpy as np
import pytest

from inalign_core import aot, filter_kernels


def test_arguments_of_other_types_go_to_the_jit(built: filter_kernels.Kernels) -> None:
    # The built function would read a float32 or strided array as float64 memory.
    glrt = built.glrt_windows
    assert isinstance(glrt, aot.Checked)
    config = np.array([2.0, 0.0, 0.0, 0.0, 0.0, 9.8, 0.0, 1e-4, 1e-2])
    rng = np.random.default_rng(0)
    gyro, accel = (
        rng.normal(size=(50, 3)) * 0.01,
        rng.normal(size=(50, 3)) + np.array([0.0, 0.0, 9.8]),
    )
    expected = np.empty(49)
    glrt(gyro, accel, config, expected)
    assert glrt.fallbacks == 0
    for odd in (gyro.astype(np.float32), np.asfortranarray(gyro), gyro[::1, :][:, [0, 1, 2]]):
        got = np.empty(49)
        before = glrt.fallbacks
        glrt(odd, accel, config, got)
        np.testing.assert_allclose(got, expected, rtol=1e-6)
        assert glrt.fallbacks == before + (
            0 if odd.flags.c_contiguous and odd.dtype == np.float64 else 1
        )
    frozen = accel.copy()
    frozen.flags.writeable = False
    glrt(gyro, frozen, config, np.empty(49))
    assert glrt.fallbacks >= 3


@pytest.mark.parametrize(
    ("value", "spec", "ok"),
    [
        (np.zeros((2, 3)), ["array", "float64", 2], True),
        (np.zeros((2, 3)), ["array", "float64", 1], False),
        (np.zeros((2, 3), dtype=np.int64), ["array", "float64", 2], False),
        (np.zeros((2, 3), dtype=">f8"), ["array", "float64", 2], False),
        (np.zeros((3, 2)).T, ["array", "float64", 2], False),
        (np.zeros((2, 3))[:, ::2], ["array", "float64", 2], False),
        (np.frombuffer(bytes(48)).reshape(2, 3), ["array", "float64", 2], False),
        (
            np.frombuffer(bytearray(49), offset=1, count=6).reshape(2, 3),
            ["array", "float64", 2],
            False,
        ),
        (
            np.zeros((2, 3), dtype=np.dtype("float64", metadata={"a": 1})),
            ["array", "float64", 2],
            True,
        ),
        (np.zeros(2, dtype=bool), ["array", "bool", 1], True),
        ((np.zeros(2), np.zeros(2)), ["tuple", [["array", "float64", 1]] * 2], True),
        ((np.zeros(2),), ["tuple", [["array", "float64", 1]] * 2], False),
        (3, ["int"], True),
        (True, ["int"], False),
        (np.int64(3), ["int"], True),
        (False, ["bool"], True),
        (1, ["bool"], False),
        (0.5, ["float"], True),
        ("0.5", ["float"], False),
    ],
)
def test_argument_types_are_matched_exactly(value: object, spec: aot.Spec, ok: bool) -> None:
    assert aot._matches(value, spec) is ok


def test_a_module_for_other_sources_is_not_loaded(tmp_path: object) -> None:
    from pathlib import Path

    directory = Path(str(tmp_path))
    assert aot._import(aot.module_path(directory)) is None  # nothing built there
    stale = directory / "inalign_kernels_0000000000000000.cpython-311-x86_64-linux-gnu.so"
    stale.write_bytes(b"not a module")
    (directory / "inalign_kernels_0000000000000000.json").write_text("{}")
    assert aot.module_path(directory) != stale
    assert aot._import(stale) is None
    assert len(aot.digest()) == 16 and aot.digest() == aot.digest()
