"""Fixtures shared by the inalign_core tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from inalign_core import aot, filter_kernels, strapdown


@pytest.fixture
def built() -> Iterator[filter_kernels.Kernels]:
    """The compiled kernels of the module built ahead of time (skips where it is not)."""
    if aot.load() is None:
        pytest.skip("the ahead-of-time module is not built (make setup builds it)")
    kernels = filter_kernels.load()
    assert kernels is not None and isinstance(kernels.navigate, aot.Checked)
    yield kernels
    strapdown.use_compiled("auto")


@pytest.fixture(params=["python", "compiled"])
def code(request: pytest.FixtureRequest) -> Iterator[str]:
    """The test runs the numpy code or the compiled kernels (skips the latter without numba)."""
    try:
        if not strapdown.use_compiled(request.param) and request.param == "compiled":
            pytest.skip("numba is not installed")
        yield request.param
    finally:
        strapdown.use_compiled("auto")
