"""Start-up of the executables: SIGINT and SIGTERM are quiet from the program's first line.

A node's module imports rclpy, numpy and the compiled kernels before its ``main()`` can set
up any signal handling, and Python's own answer to Ctrl-C in that time is a
KeyboardInterrupt traceback. The installed scripts therefore block the two signals as their
first statement and call :func:`run`, which installs handlers that note them (nothing more),
lets through what came meanwhile, then imports the program's module and runs its
``main()``. The programs take the note over: the nodes spin until :func:`stop_event` is set;
the ``inalign`` command turns a signal noted before it could raise (:func:`received`) into
its usual interruption. So a signal at any moment ends a program as it does once it runs.

Only the interpreter's own start-up (tens of milliseconds before the script's first line)
is beyond reach: a signal then ends the process as the system's default action does.

This module imports nothing heavy: it runs before everything else.
"""

from __future__ import annotations

import faulthandler
import importlib
import os
import re
import signal
import sys
import threading
from collections.abc import Sequence
from typing import NoReturn

SIGNALS = (signal.SIGINT, signal.SIGTERM)
# A node still running this long after SIGINT/SIGTERM prints every thread's stack and exits
# with status 1 (see :func:`dump_if_stuck`), s.
STOP_GRACE_S = 8.0

_stop = threading.Event()
_received: list[int] = []
_launched = False


def _note(signum: int, _frame: object) -> None:
    if not _received:
        _received.append(signum)
    _stop.set()


def _install() -> None:
    for signum in SIGNALS:
        signal.signal(signum, _note)


def run(module: str) -> NoReturn:
    """Note SIGINT and SIGTERM (blocked until now by the script), import ``module`` and exit
    with what its ``main()`` returns."""
    global _launched
    _install()
    _launched = True
    signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)
    main = importlib.import_module(module).main
    sys.exit(main())


def stop_event() -> threading.Event:
    """The event SIGINT and SIGTERM set, from the start when the program came through
    :func:`run`; otherwise (a ``main()`` called in a process of its own making) a new one,
    with the handlers installed now."""
    global _stop
    if not _launched:
        _stop = threading.Event()
        _received.clear()
        _install()
    return _stop


def dump_if_stuck(grace_s: float = STOP_GRACE_S) -> None:
    """From now on, a process that has not ended ``grace_s`` after SIGINT or SIGTERM prints
    the stack of every thread to stderr and exits with status 1: a stop that hangs (in rcl,
    the middleware or a callback) says where, instead of waiting for SIGKILL.

    The signal is seen by a thread reading the interpreter's wake-up pipe, so the timer
    starts even while the main thread is blocked in C. Only in a program that came through
    :func:`run` (an installed executable), from its main thread, once.
    """
    if not _launched:
        return
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)

    def watch() -> None:
        if os.read(read_fd, 1):
            faulthandler.dump_traceback_later(grace_s, exit=True)

    threading.Thread(target=watch, name="stop-watchdog", daemon=True).start()


def received() -> int | None:
    """The first signal noted, or None."""
    return _received[0] if _received else None


def rcl_error_text(error: BaseException) -> str:
    """An error of rcl on one line, without the source locations rcl appends."""
    text = re.sub(r", at [^,]+:\d+", "", " ".join(str(error).split()))
    for prefix in ("failed to initialize rcl: ", "Failed to parse ROS arguments: "):
        text = text.removeprefix(prefix)
    return text


def node_arguments(
    prog: str, description: str, parameters: str, argv: Sequence[str] | None
) -> list[str] | int:
    """The arguments for ``rclpy.init`` of a node executable, or the exit status when there is
    nothing to run: ``-h``/``--help`` prints the usage (0); ROS arguments that do not parse
    (a malformed parameter file) are one line (1); an argument outside ``--ros-args`` is
    refused with a line naming it (2).

    Parameters
    ----------
    prog, description : the executable's name and what it does
    parameters : the text listing its parameters (shown after the usage)
    argv : the process arguments, program name first (default ``sys.argv``)
    """
    import argparse

    from rclpy.impl.implementation_singleton import rclpy_implementation
    from rclpy.utilities import remove_ros_args

    args = list(argv) if argv is not None else list(sys.argv)
    try:
        own = remove_ros_args(args)[1:]
    except rclpy_implementation.RCLError as error:  # a parameter file that does not parse
        print(f"{prog}: {rcl_error_text(error)}", file=sys.stderr)
        return 1
    parser = argparse.ArgumentParser(
        prog=prog,
        usage=f"{prog} [--ros-args -p NAME:=VALUE ... --params-file FILE ...]",
        description=description,
        epilog=parameters,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    try:
        parser.parse_args(own)
    except SystemExit as done:
        return done.code if isinstance(done.code, int) else 2
    return args


def parameter_lines(specs: Sequence[tuple[str, object, str]]) -> str:
    """The list of a node's parameters for its --help: (name, default, description) each."""
    import textwrap

    lines = ["parameters (--ros-args -p NAME:=VALUE, or --params-file FILE):"]
    for name, default, description in specs:
        lines.append(f"  {name} (default {default!r})")
        lines += textwrap.wrap(description, 88, initial_indent=" " * 6, subsequent_indent=" " * 6)
    return "\n".join(lines)
