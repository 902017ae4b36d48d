"""What the project's command lines share: output paths checked before any work, one writer per
output, log lines on stderr, and a one-line exit on Ctrl-C, SIGTERM or a full disk, with no
temporary file left behind (how: ``docs/reliability.md``).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import errno
import fcntl
import glob
import json
import logging
import os
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence

from atmom import _startup
from atmom._io import abandon_writes, writing

# Shell convention: 128 + the signal's number.
EXIT_SIGINT = 128 + signal.SIGINT
EXIT_SIGTERM = 128 + signal.SIGTERM


class Terminated(BaseException):
    """SIGTERM arrived (a BaseException, so that no ``except Exception`` swallows it)."""


# Signals received and not yet acted on: Python drops an exception raised in a weakref or GC
# callback, so long writes also call check_terminated() at safe points.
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


class OutputLocked(OSError):
    """Another process holds the lock of an output (:func:`lock_output`)."""


# The packages' loggers, one each; the command lines show their records on stderr.
LOGGERS = ("atmom", "envs", "experiments")
logger = logging.getLogger("atmom")


class _LineHandler(logging.Handler):
    """A record as one line on the current stderr (through tqdm when loaded: a bar stays whole)."""

    def emit(self, record):
        tqdm = sys.modules.get("tqdm")
        (tqdm.tqdm.write if tqdm else print)(self.format(record), file=sys.stderr)


_handler = _LineHandler()


def quiet(on: bool = True) -> None:
    """``--quiet``: under :func:`guarded`, only warnings and errors reach stderr."""
    _handler.setLevel(logging.WARNING if on else logging.INFO)


def guarded(prog: str, fn: Callable[[], int]) -> int:
    """Run ``fn()`` as the command line ``prog``: the packages' log records (:data:`LOGGERS`)
    on stderr (:func:`quiet`: warnings and up); SIGTERM raising :class:`Terminated`, Ctrl-C
    ``KeyboardInterrupt``. An interruption prints one line and returns (or, when the process is
    this command, exits with) 130 or 143; an ``OSError`` naming a file (a full disk,
    :class:`OutputLocked`) prints one line and returns 1."""
    main_thread = threading.current_thread() is threading.main_thread()
    previous = ({sig: signal.signal(sig, _raise_for_signal)
                 for sig in (signal.SIGTERM, signal.SIGINT)} if main_thread else {})
    previous_hook = sys.unraisablehook

    def quiet_terminated(unraisable):
        # A dropped interruption stays pending in _pending; its traceback would be noise.
        if not issubclass(unraisable.exc_type, Terminated | KeyboardInterrupt):
            previous_hook(unraisable)

    sys.unraisablehook = quiet_terminated
    loggers = [logging.getLogger(name) for name in LOGGERS]
    saved = [(lg.level, lg.propagate) for lg in loggers]
    quiet(False)
    for lg in loggers:  # not to the root logger too, which a library may have given a handler
        lg.addHandler(_handler)
        lg.setLevel(logging.INFO)
        lg.propagate = False
    _pending.clear()
    interrupted = False
    try:
        rc = _in_worker(prog, fn) if main_thread else fn()
        if not _pending:
            return rc
        interrupted = signal.SIGINT in _pending
    except KeyboardInterrupt:
        interrupted = True
    except Terminated:
        pass
    except OSError as err:  # a full disk, a locked output, a folder gone: one line on the path
        full = err.errno in (errno.ENOSPC, errno.EDQUOT)
        if err.filename is None and not full:
            raise
        print(f"{prog}: no space left on the device of {err.filename or 'an output'}; nothing "
              "was half written, earlier files are intact" if full else
              f"{prog}: {err.strerror or err}: {err.filename}", file=sys.stderr)
        return 1
    finally:
        sys.unraisablehook = previous_hook
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for lg, (level, propagate) in zip(loggers, saved, strict=True):
            lg.removeHandler(_handler)
            lg.setLevel(level)
            lg.propagate = propagate
    _pending.clear()
    code = _report(prog, interrupted)
    if _startup.PROG == prog:  # the process is this command: no waiting for Python's teardown
        sys.stdout.flush()  # (seconds with JAX loaded); everything was cleaned up above
        os._exit(code)
    return code


def _report(prog: str, interrupted: bool) -> int:
    print(f"{prog}: {'interrupted (Ctrl-C)' if interrupted else 'terminated (SIGTERM)'}; no "
          "partial file was left", file=sys.stderr, flush=True)
    return EXIT_SIGINT if interrupted else EXIT_SIGTERM


# How long a Ctrl-C or SIGTERM waits for the command to stop at its next line of Python before
# the process exits at once: it may be in a compiled call of minutes, which nothing interrupts.
GRACE_S = 1.0


def _in_worker(prog: str, fn: Callable[[], int]) -> int:
    """``fn()`` in a worker thread while the main thread waits, so that a signal is acted on at
    once: the worker gets its exception and ``GRACE_S`` to unwind; still busy then, or at a
    second signal, the files being written are removed (``atmom._io``) and the process exits."""
    out, done = {}, threading.Event()

    def work():
        try:
            out["rc"] = fn()
        except BaseException as err:  # noqa: BLE001 - raised again in the main thread
            out["err"] = err
        finally:
            done.set()

    # The worker (and the threads it starts) with the signals blocked: the kernel hands them to
    # the main thread, also while start() waits for the worker.
    signals = {signal.SIGINT, signal.SIGTERM}
    worker = threading.Thread(target=work, name=prog, daemon=True)
    try:
        signal.pthread_sigmask(signal.SIG_BLOCK, signals)
        try:
            worker.start()
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, signals)
        # Not Thread.join: a signal interrupting it marks a running thread as stopped (3.11).
        while not done.wait(0.1):
            pass
    except (KeyboardInterrupt, Terminated) as err:
        if worker.ident is None:  # nothing started
            raise
        ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(worker.ident),
                                                   ctypes.py_object(type(err)))
        with contextlib.suppress(KeyboardInterrupt, Terminated):
            done.wait(GRACE_S)
        if not done.is_set():
            abandon_writes()
            sys.stdout.flush()
            os._exit(_report(prog, isinstance(err, KeyboardInterrupt)))
        raise
    if "err" in out:
        raise out["err"]
    return out["rc"]


@contextlib.contextmanager
def lock_output(out: str) -> Iterator[None]:
    """Hold the advisory lock of the output ``out`` (a folder: ``<out>/.lock``; a file:
    ``.<name>.lock`` beside it) for the block, so that two processes never write one output;
    :class:`OutputLocked` names the holder. ``fcntl.flock`` ends with its holder, so a lock file
    left by a killed process is taken over (with a log line)."""
    out = os.path.abspath(out)
    path = (os.path.join(out, ".lock") if os.path.isdir(out) else
            os.path.join(os.path.dirname(out), f".{os.path.basename(out)}.lock"))
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            command = " ".join(str(holder.get("command")).split())[:160]  # one line
            raise OutputLocked(errno.EBUSY, f"in use by another process (pid {holder.get('pid')} "
                               f"on {holder.get('host')} since {holder.get('since')}: "
                               f"{command}); wait for it or choose another output", out) from None
        # Its last holder may have removed the file between our open and flock: lock the new one.
        with contextlib.suppress(FileNotFoundError):
            if os.path.samestat(os.fstat(fd), os.stat(path)):
                break
        os.close(fd)
    if stale := _holder(fd):
        logger.info(f"{path}: taking over the lock left by pid {stale.get('pid')} "
                    f"({stale.get('command')}), which is no longer running")
    me = {"pid": os.getpid(), "host": socket.gethostname(),
          "since": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join(sys.orig_argv)}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(me).encode(), 0)
    try:
        with writing(glob.escape(path)):  # an exit that cannot wait removes it too
            yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)  # still holding the lock: a process waiting on this file retries
        os.close(fd)


def _holder(fd: int) -> dict:
    with contextlib.suppress(ValueError):
        holder = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return holder if isinstance(holder, dict) else {}
    return {}


def check_writable_folder(folder: str, what: str) -> None:
    """Raise a one-line ``ValueError`` unless a file can be created in ``folder`` (a probe file:
    permission bits do not tell for root or a read-only mount)."""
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


def report_main(parser: argparse.ArgumentParser, argv: Sequence[str] | None,
                go: Callable[[argparse.Namespace], int],
                writes: Callable[[argparse.Namespace], str | None] = lambda args: None) -> int:
    """Run a report command (it prints a report and may write one output, ``writes(args)``):
    ``--quiet`` (no log lines; the report is still printed), the output's lock and
    :func:`guarded`'s one-line errors and signals."""
    parser.add_argument("--quiet", action="store_true", help="no log lines (the report stays)")
    args = parser.parse_args(argv)

    def run() -> int:
        quiet(args.quiet)
        out = writes(args)
        with lock_output(out) if out else contextlib.nullcontext():
            return go(args)

    return guarded(parser.prog.removeprefix("python -m "), run)
