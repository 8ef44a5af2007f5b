"""What every command line of the package shares: its options, its exit statuses and Ctrl-C.

A sub-command's ``main`` is three lines::

    def main(argv=None) -> int:
        parser = command_parser("torch-msql report", "Regenerate the report.")
        parser.add_argument("--quick", action="store_true")       # its own options
        return run_main(report_from_args, parser.parse_args(argv))

:func:`common_parser` is the shared argparse parent (``--config``, ``--out``/``--run-dir``,
``--set KEY=VALUE``, ``--debug``); :func:`config_from_args` reads ``--config`` with the
``--set`` overrides applied. :func:`run_main` calls the command and maps what it raises to the
exit status, always as one line on stderr:

    0    done
    2    bad input (:class:`MsqlInputError`, a usage error): ``error: <message>``
    1    an internal error: one line; the traceback only under ``--debug``
    130  interrupted by SIGINT (Ctrl-C), 143 by SIGTERM (128 + the signal number)

:func:`guard_startup` (called first thing by ``torch_msql/__init__.py``, and only when a
``torch-msql`` command or ``python -m torch_msql...`` starts) makes a Ctrl-C while torch loads
end in one line instead of a traceback; :func:`run_main` hands the signals back.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import traceback
import warnings

from ..errors import ConfigError, MsqlInputError

__all__ = ["EXIT_CODES", "Interrupted", "StopNow", "one_line", "exit_status", "signal_name", "common_parser",
           "INTERRUPTS", "command_parser", "config_from_args", "run_main", "guard_startup", "end_startup"]

EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143}       # 128 + the signal number, as shells report


class Interrupted(Exception):
    """A signal ended a command; ``str(exc)`` says what was kept (the CLI prints it as is)."""

    def __init__(self, signal_name: str, message: str):
        super().__init__(message)
        self.signal_name = signal_name


class StopNow(BaseException):
    """A second signal: stop at once (raised by :class:`~.checkpoint.GracefulStop`; ``args[0]``
    is the signal's name). Not a KeyboardInterrupt on purpose: Lightning's Trainer turns that
    into ``sys.exit(1)`` and ignores SIGINT from then on, a BaseException it lets through."""


INTERRUPTS = (KeyboardInterrupt, StopNow)


def one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split("\n"))


def signal_name(exc: BaseException) -> str:
    """The signal behind a KeyboardInterrupt or :class:`StopNow` (SIGINT unless it names one)."""
    name = exc.args[0] if exc.args else None
    return name if name in EXIT_CODES else "SIGINT"


def exit_status(exc: BaseException, debug: bool) -> int:
    """Print ``exc`` the way the CLIs do and return the exit status for it."""
    if isinstance(exc, Interrupted):
        print(one_line(exc), file=sys.stderr)
        return EXIT_CODES.get(exc.signal_name, 130)
    if isinstance(exc, INTERRUPTS):
        name = signal_name(exc)
        print(f"interrupted by {name}", file=sys.stderr)
        return EXIT_CODES[name]
    if isinstance(exc, MsqlInputError):
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    if debug:
        traceback.print_exception(type(exc), exc, exc.__traceback__)
    else:
        print(f"internal error: {type(exc).__name__}: {one_line(exc)} (run with --debug for the "
              "traceback)", file=sys.stderr)
    return 1


# -- options ----------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    """argparse with a usage error as one line (exit status 2), like every other bad input."""

    def error(self, message):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def common_parser() -> argparse.ArgumentParser:
    """The options every command shares (an argparse parent: ``parents=[common_parser()]``).

    ``args.config``: a YAML file or None; ``args.out``: the output folder (new or empty) or None
    for a fresh one under runs/; ``args.overrides``: ``["KEY=VALUE", ...]``; ``args.debug``.
    """
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--config", metavar="FILE", default=None, help="YAML config file")
    p.add_argument("--out", "--run-dir", dest="out", metavar="DIR", default=None,
                   help="output folder, new or empty (default: a fresh folder under runs/)")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help="override one config key, e.g. --set learner.beta=0 (repeatable; the value "
                   "is read as YAML)")
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors and "
                   "numerical warnings")
    return p


def command_parser(prog: str, description: str | None = None, **kwargs) -> argparse.ArgumentParser:
    """A sub-command's parser: the shared options, one-line usage errors; ``kwargs`` go to argparse
    (``conflict_handler="resolve"`` lets a command redefine a shared option)."""
    return _Parser(prog=prog, description=description, parents=[common_parser()], **kwargs)


def config_from_args(args: argparse.Namespace, required: bool = True) -> dict | None:
    """The resolved config of ``--config`` with the ``--set`` overrides applied."""
    from .config import apply_overrides, load_config   # imports torch: not before guard_startup's work is done

    if args.config is None:
        if required:
            raise ConfigError("--config FILE is required")
        if args.overrides:
            raise ConfigError("--set needs --config")
        return None
    config = load_config(args.config)
    return apply_overrides(config, args.overrides) if args.overrides else config


def run_main(fn, args: argparse.Namespace) -> int:
    """``fn(args)``, its exceptions turned into the shared exit statuses (see the module doc)."""
    end_startup()
    debug = bool(getattr(args, "debug", False))
    try:
        with warnings.catch_warnings():
            if not debug:       # overflow and the like: the per-episode status reports them
                warnings.simplefilter("ignore", RuntimeWarning)
            return int(fn(args) or 0)
    except (Exception, *INTERRUPTS) as exc:
        return exit_status(exc, debug)


# -- Ctrl-C while the command starts ------------------------------------------------------------
_startup_previous: dict = {}


def _startup_handler(signum, frame):
    name = signal.Signals(signum).name
    os.write(2, f"interrupted by {name} while starting; nothing was written\n".encode())
    os._exit(EXIT_CODES[name])       # importing torch half-way: nothing to clean up, nothing to save


def _is_command_line() -> bool:
    """Started as ``torch-msql ...`` or ``python -m torch_msql...`` (argv[0] is "-m" while the
    module is being found), not imported by a program, a notebook or pytest."""
    start = sys.argv[0] if sys.argv else ""
    return start == "-m" or os.path.basename(start).startswith("torch-msql")


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def guard_startup() -> None:
    """Until :func:`end_startup`: SIGINT/SIGTERM end the process with one line (exit 130/143).
    Only for a command line, and only signals left at their defaults (an ignored SIGINT, as
    under nohup, stays ignored)."""
    if _startup_previous or not _is_command_line() or not _main_thread():
        return
    defaults = {"SIGINT": signal.default_int_handler, "SIGTERM": signal.SIG_DFL}
    for name, default in defaults.items():
        sig = getattr(signal, name)
        if signal.getsignal(sig) is default:
            _startup_previous[sig] = signal.signal(sig, _startup_handler)


def end_startup() -> None:
    """Put back the handlers :func:`guard_startup` replaced (from here Ctrl-C is KeyboardInterrupt)."""
    if not _main_thread():
        return
    for sig, handler in _startup_previous.items():
        signal.signal(sig, handler)
    _startup_previous.clear()
