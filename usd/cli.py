"""The one way a dwg command line ends: :func:`run_cli` wraps every tool's ``main``.

- a :class:`~dwg.usd.errors.DwgError` (bad input, an output that cannot be written) -> one line
  ``prog: error: message`` on stderr, exit status 2;
- Ctrl-C, SIGTERM and SIGHUP -> the outputs' temporaries are removed (the writers clean up on any
  exception, :class:`Interrupted` included), one line, exit status 128 + the signal number;
- anything else is a bug in dwg and keeps its traceback (exit status 1).

Option errors from :class:`ArgumentParser` are DwgErrors too, so they are one line as well.
"""
from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from typing import Callable, Sequence

from dwg.usd.errors import DwgError


class UsageError(DwgError):
    """A command-line option cannot be parsed (the message names the option and the fix)."""


class Interrupted(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP arrived: unwinds like Ctrl-C, so every temporary output is removed."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class ArgumentParser(argparse.ArgumentParser):
    """argparse, but a bad option raises :class:`UsageError` (one line) instead of printing usage."""

    def error(self, message):
        raise UsageError(f"{message}; see {self.prog} --help")


HANDLED_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


def _raise_interrupted(signum, frame):
    raise Interrupted(signum)


@contextlib.contextmanager
def signals_interrupt():
    """While inside, SIGINT/SIGTERM/SIGHUP raise :class:`Interrupted` (main thread only; else a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _raise_interrupted) for s in HANDLED_SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def one_line(message) -> str:
    """``message`` with its line breaks folded, so a user error is always exactly one line."""
    return " ".join(str(message).split())


def run_cli(prog: str, fn: Callable[[Sequence[str] | None], int | None], argv=None, *, err=None) -> int:
    """Run ``fn(argv)`` as the tool ``prog``; return its exit status (see the module docstring).

    ``fn`` parses ``argv`` itself (with :class:`ArgumentParser`) and returns 0/None on success.
    ``err``: where the one line goes (default ``sys.stderr`` at call time).
    """
    try:
        with signals_interrupt():
            status = fn(argv)
    except DwgError as e:
        print(f"{prog}: error: {one_line(e)}", file=err or sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Interrupted included
        return _interrupted(prog, e, err)
    except SystemError as e:
        # A signal that arrives while a compiled (numba) function calls back into Python surfaces as
        # "SystemError: ... returned a result with an exception set", caused by our Interrupted.
        cause = _interrupt_cause(e)
        if cause is None:
            raise
        return _interrupted(prog, cause, err)
    return 0 if status is None else int(status)


def _interrupt_cause(e: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt (or Interrupted) in ``e``'s chain of causes, if any."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _interrupted(prog: str, e: KeyboardInterrupt, err) -> int:
    signum = getattr(e, "signum", signal.SIGINT)
    suffix = f" ({signal.Signals(signum).name})" if isinstance(e, Interrupted) else ""
    print(f"{prog}: interrupted{suffix}; no output written", file=err or sys.stderr)
    return 128 + int(signum)
