"""`inalign reindex BAG`: a recording whose writer did not finish made readable again."""

from __future__ import annotations

import argparse
from pathlib import Path

from inalign_nodes.bagio import reindex


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "reindex",
        help="recover a recording that was not closed (killed recorder, cut-short file)",
        description="Recover a rosbag2 recording whose writer did not finish, as `ros2 bag "
        "reindex` does: the MCAP file keeps every chunk written in full and gets its summary "
        "(an unfinished record at its end is cut off), an sqlite3 file keeps its committed "
        "transactions, and metadata.yaml is written from the storage.",
    )
    p.add_argument("bag", type=Path, metavar="BAG", help="the bag directory")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    result = reindex(args.bag)
    cut = ""
    if result.dropped_bytes:
        cut = f"; {result.dropped_bytes} bytes of an unfinished record at the end cut off"
    print(
        f"{args.bag}: {result.messages} messages on {result.topics} topics recovered "
        f"({result.storage}){cut}; metadata.yaml written"
    )
    return 0
