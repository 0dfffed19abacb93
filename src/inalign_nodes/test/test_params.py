"""The strapdown node's filter rates reach the Navigator through the shared parameter specs."""

from __future__ import annotations

import pytest

from inalign_nodes import params


def _strapdown(**given: object) -> dict[str, object]:
    return params.resolve(params.STRAPDOWN_PARAMS, given, "test")


def test_moving_filter_rate_reaches_the_navigator_and_the_rest_rate_stays() -> None:
    default = params.nav_session_config(_strapdown()).nav_config()
    assert default.moving_filter_rate_hz == 10.0
    assert default.filter_rate_hz == 100.0
    chosen = params.nav_session_config(
        _strapdown(moving_filter_rate_hz=25.0, filter_rate_hz=50.0)
    ).nav_config()
    assert (chosen.moving_filter_rate_hz, chosen.filter_rate_hz) == (25.0, 50.0)


def test_moving_filter_rate_out_of_range_is_refused_with_its_name() -> None:
    with pytest.raises(params.ParameterFileError, match=r"moving_filter_rate_hz = 0.0 is out"):
        _strapdown(moving_filter_rate_hz=0.0)


def test_the_alignment_node_has_no_moving_rate() -> None:
    # Alignment is a rest: its filter runs at filter_rate_hz throughout.
    with pytest.raises(params.ParameterFileError, match="unknown parameter"):
        params.resolve(params.ALIGNMENT_PARAMS, {"moving_filter_rate_hz": 10.0}, "test")
