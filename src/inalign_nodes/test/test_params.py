"""Parameter specs and files: filter rates reach the Navigator; the file read as ROS reads it."""

from __future__ import annotations

from pathlib import Path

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


def _file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(text)
    return path


def test_the_wildcard_section_reaches_both_filter_nodes_and_a_later_node_section_wins(
    tmp_path: Path,
) -> None:
    path = _file(
        tmp_path,
        "/**:\n  ros__parameters:\n    latitude_deg: 52.5\n    mode: paper\n"
        "    mounting_rpy_deg: [0.0, 0.0, 90.0]\n"
        "alignment_node:\n  ros__parameters:\n    latitude_deg: 50.0\n    min_static_s: 5.0\n",
    )
    nodes = params.load_parameter_file(path)
    align = params.node_values(nodes, params.ALIGNMENT_NODE, params.ALIGNMENT_PARAMS, "t")
    nav = params.node_values(nodes, params.STRAPDOWN_NODE, params.STRAPDOWN_PARAMS, "t")
    assert (align["latitude_deg"], align["mode"], align["min_static_s"]) == (50.0, "paper", 5.0)
    assert (nav["latitude_deg"], nav["mode"], nav["mounting_rpy_deg"]) == (
        52.5,
        "paper",
        [0, 0, 90],
    )
    # A key of the other node in /** is that node's: the alignment node does not get it.
    assert "mounting_rpy_deg" not in nodes[params.ALIGNMENT_NODE]


def test_a_file_with_only_node_sections_loads_as_before(tmp_path: Path) -> None:
    path = _file(
        tmp_path,
        "alignment_node:\n  ros__parameters:\n    latitude_deg: 52.5\n"
        "strapdown_node:\n  ros__parameters:\n    latitude_deg: 52.0\n",
    )
    nodes = params.load_parameter_file(path)
    assert nodes == {
        "alignment_node": {"latitude_deg": 52.5},
        "strapdown_node": {"latitude_deg": 52.0},
    }


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "alignment_nod:\n  ros__parameters:\n    latitude_deg: 52.5\n",
            r"params.yaml: alignment_nod: no node of the graph has this name "
            r"\(did you mean alignment_node\?\)",
        ),
        (
            "alignment_node:\n  ros__parameters:\n    latitude_dge: 52.5\n",
            r"params.yaml: alignment_node: unknown parameter latitude_dge "
            r"\(did you mean latitude_deg\?\)",
        ),
        (
            "/**:\n  ros__parameters:\n    heigth_m: 3.0\n",
            r"params.yaml: /\*\*: unknown parameter heigth_m \(did you mean height_m\?\)",
        ),
        (
            "alignment_node:\n  ros__parameters:\n    mounting_rpy_deg: [0.0, 0.0, 1.0]\n",
            r"alignment_node: mounting_rpy_deg is a parameter of strapdown_node, not of "
            r"alignment_node",
        ),
        (
            "/**:\n  ros__parameters:\n    latitude_deg: 95.0\n",
            r"params.yaml: /\*\*: latitude_deg = 95.0 is out of range",
        ),
        (
            "alignment_node:\n  ros__parameters:\n    latitude_deg: 50.0\n"
            "/**:\n  ros__parameters:\n    latitude_deg: 52.5\n",
            r"latitude_deg of section alignment_node is replaced by the later section /\*\*",
        ),
        (
            "strapdown_node:\n  ros__parameters:\n    detector:\n      margin: 2.0\n",
            r"strapdown_node: unknown parameter detector.margin "
            r"\(did you mean detector_margin\?\)",
        ),
    ],
    ids=["section", "key", "wildcard key", "other node's key", "range", "order", "nested"],
)
def test_what_rclpy_would_ignore_is_refused_naming_file_section_key_and_closest_name(
    tmp_path: Path, text: str, message: str
) -> None:
    with pytest.raises(params.ParameterFileError, match=message):
        params.load_parameter_file(_file(tmp_path, text))


def test_live_warnings_skip_what_another_node_of_the_graph_declares() -> None:
    given = {"mounting_rpy_deg", "port", "topics", "latitude_dge", "use_sim_time"}
    (warning,) = params.unknown_parameter_warnings(given)
    assert warning.startswith("parameter latitude_dge ") and "did you mean latitude_deg?" in warning
