"""The `inalign` command: one entry point for replay, allan, calibrate, simulate, report and
reindex.

Errors the user can act on end in one line and exit status 1, the output file or directory
never left half-written (:func:`output_path`); a file system that refuses the output (read
only, full) is one of them. SIGINT and SIGTERM interrupt a command wherever it is, as Ctrl-C
does, and leave no output either: exit status 130 and 143.
"""

from __future__ import annotations

import argparse
import errno
import gc
import os
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import NoReturn

from gx2_driver import startup

EXIT_OK = 0
EXIT_BAD_INPUT = 1
EXIT_ALIGNMENT_FAILED = 2
EXIT_INTERRUPTED = 128 + signal.SIGINT
# What writing reports when the place is full or refuses writes, without naming the file.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS}


class CliError(Exception):
    """A problem the user can fix (bad file, missing topic, wrong option): one line, exit 1."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM, raised wherever the command is (``signum`` says which)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _interrupt(signum: int, _frame: object) -> None:
    # Once: a second signal does not break off the clean-up the first one started.
    for other in startup.SIGNALS:
        signal.signal(other, signal.SIG_IGN)
    raise Interrupted(signum)


def user_errors() -> tuple[type[BaseException], ...]:
    """Exception types whose message is meant for the user (imported lazily, cheap start)."""
    from inalign_core.alignment import AlignerError
    from inalign_core.imu import CalibrationError, NoiseModelError
    from inalign_core.pipeline import SessionError
    from inalign_core.simulate import SimulationError
    from inalign_nodes.bagio import BagError
    from inalign_nodes.params import ParameterFileError

    return (
        CliError,
        BagError,
        SimulationError,
        CalibrationError,
        NoiseModelError,
        ParameterFileError,
        AlignerError,
        SessionError,
    )


@contextmanager
def output_path(path: Path, overwrite: bool = False) -> Iterator[Path]:
    """A temporary path beside `path` that becomes `path` only when the block succeeds.

    Nothing half-written is ever left under the final name: on any error the temporary
    file or directory is removed.
    """
    path = path.resolve()
    if path.exists() and not overwrite:
        raise CliError(f"{path} exists already (remove it or choose another output)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.partial-", dir=path.parent))
    except OSError as error:
        raise CliError(f"cannot write {path}: {error.strerror or error}") from None
    target = staging / path.name
    try:
        yield target
        if path.exists():
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink()
        os.replace(target, path)
    except OSError as error:
        written = str(error.filename or "")
        if written.startswith(str(staging)) or error.errno in _WRITE_ERRNOS:
            raise CliError(f"cannot write {path}: {error.strerror or error}") from None
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


Command = Callable[[argparse.Namespace], int]


class _Parser(argparse.ArgumentParser):
    """argparse with exit status 1 for bad usage (2 means "alignment failed" here)."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from inalign_nodes import (
        allan_cmd,
        calibrate_cmd,
        reindex_cmd,
        replay,
        report_cmd,
        simulate_cmd,
    )

    parser = _Parser(
        prog="inalign",
        description="Initial alignment and strapdown navigation for IMU recordings (rosbag2).",
    )
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_Parser
    )
    for module in (replay, allan_cmd, calibrate_cmd, simulate_cmd, report_cmd, reindex_cmd):
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one `inalign` command; user errors end in one line on stderr and exit status 1."""
    handling = threading.current_thread() is threading.main_thread()
    previous = {signum: signal.getsignal(signum) for signum in startup.SIGNALS}
    try:
        if handling:
            for signum in startup.SIGNALS:
                signal.signal(signum, _interrupt)
        return _main(argv)
    finally:
        if handling:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        if argv is None:
            # The program ends here and the system takes back its memory: the collector
            # need not walk every object at exit (numba leaves many behind).
            gc.freeze()


def _main(argv: Sequence[str] | None) -> int:
    command = "inalign"
    try:
        early = startup.received()
        if early is not None:  # before these handlers were in place (the imports)
            raise Interrupted(early)
        args = build_parser().parse_args(argv)
        command = f"inalign {args.command}"
        errors = user_errors()
        try:
            run: Command = args.run
            return run(args)
        except errors as error:
            print(f"{command}: {error}", file=sys.stderr)
            return EXIT_BAD_INPUT
        except BrokenPipeError:
            return EXIT_BAD_INPUT
        except OSError as error:
            where = f"{error.filename}: " if error.filename else ""
            print(f"{command}: {where}{error.strerror or error}", file=sys.stderr)
            return EXIT_BAD_INPUT
    except KeyboardInterrupt as interruption:
        signum = getattr(interruption, "signum", signal.SIGINT)
        what = "interrupted" if signum == signal.SIGINT else "terminated"
        print(f"{command}: {what}, no output written", file=sys.stderr)
        return 128 + signum


if __name__ == "__main__":
    # `python -m inalign_nodes.cli`: run the importable module, so exception types match
    from inalign_nodes import cli

    sys.exit(cli.main())
