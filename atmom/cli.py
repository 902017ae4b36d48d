"""What the project's command lines share: output paths checked before any work, and a one-line
exit on Ctrl-C or SIGTERM.

Every file the project writes lands by a rename from a temporary file that is removed when the
write is interrupted (``atmom.bc.data.write``, ``atmom._io.atomic_write_bytes``). SIGTERM's
default action kills the process without unwinding, which would leave that temporary file behind;
:func:`guarded` turns it into an exception, so the cleanup runs, and then reports the interruption
in one line instead of a traceback.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import threading
from collections.abc import Callable

# Shell convention: 128 + the signal's number.
EXIT_SIGINT = 128 + signal.SIGINT
EXIT_SIGTERM = 128 + signal.SIGTERM


class Terminated(BaseException):
    """SIGTERM arrived; a BaseException (as KeyboardInterrupt is), so that no ``except Exception``
    swallows it."""


# Signals received and not yet acted on. Python drops an exception raised while it runs a weakref
# or GC callback ("Exception ignored in ..."), so a raise from the handler alone can be lost; long
# writes also call check_terminated() at safe points.
_pending: list[int] = []


def _raise_for_signal(signum, frame):
    _pending.append(signum)
    raise KeyboardInterrupt() if signum == signal.SIGINT else Terminated()


def check_terminated() -> None:
    """Raise ``KeyboardInterrupt`` (Ctrl-C) or :class:`Terminated` (SIGTERM) if such a signal
    arrived under :func:`guarded` and was not acted on (its exception was dropped)."""
    if signal.SIGINT in _pending:
        raise KeyboardInterrupt()
    if _pending:
        raise Terminated()


def guarded(prog: str, fn: Callable[[], int]) -> int:
    """Run ``fn()`` with SIGTERM raising :class:`Terminated` and Ctrl-C ``KeyboardInterrupt``,
    both recorded as pending (a dropped one is acted on at the next :func:`check_terminated`); an
    interruption prints one line on stderr and returns 130 (Ctrl-C) or 143 (SIGTERM)."""
    main_thread = threading.current_thread() is threading.main_thread()
    previous = ({sig: signal.signal(sig, _raise_for_signal)
                 for sig in (signal.SIGTERM, signal.SIGINT)} if main_thread else {})
    previous_hook = sys.unraisablehook

    def quiet_terminated(unraisable):
        # A dropped interruption stays pending in _pending; its traceback would be noise.
        if not issubclass(unraisable.exc_type, Terminated | KeyboardInterrupt):
            previous_hook(unraisable)

    sys.unraisablehook = quiet_terminated
    _pending.clear()
    interrupted = False
    try:
        rc = fn()
        if not _pending:
            return rc
        interrupted = signal.SIGINT in _pending
    except KeyboardInterrupt:
        interrupted = True
    except Terminated:
        pass
    finally:
        sys.unraisablehook = previous_hook
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    _pending.clear()
    if interrupted:
        print(f"{prog}: interrupted (Ctrl-C); no partial file was left", file=sys.stderr)
        return EXIT_SIGINT
    print(f"{prog}: terminated (SIGTERM); no partial file was left", file=sys.stderr)
    return EXIT_SIGTERM


def check_writable_folder(folder: str, what: str) -> None:
    """Raise a one-line ``ValueError`` unless a file can be created in ``folder``.

    Creates and removes a probe file: permission bits do not tell (root writes anywhere, a
    read-only mount refuses everyone).
    """
    if not os.path.isdir(folder):
        raise ValueError(f"{what} {folder} is not a directory")
    try:
        fd, probe = tempfile.mkstemp(prefix=".tmp-write-check-", dir=folder)
    except OSError as err:
        raise ValueError(f"{what} {folder} is not writable: {err.strerror}") from None
    os.close(fd)
    os.unlink(probe)


def check_seed(seed, name: str = "seed") -> int:
    """``seed`` as an int in [0, 2**32) (the PRNG keys' range; a larger seed would alias a smaller
    one), else a one-line ``ValueError``."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ValueError(f"{name} must be an integer in [0, 2**32), got {seed!r}")
    return int(seed)


def positive_int(text: str) -> int:
    """argparse ``type=`` for a positive integer, with a one-line error naming the bad value."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value
