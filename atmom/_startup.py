"""Ctrl-C or SIGTERM while ``python -m`` imports one of the project's command lines: one line
and exit 130 or 143 at once (nothing is written yet; ``atmom.cli.guarded`` takes over once the
command runs). Only while Python locates a ``-m`` module of ``atmom``, ``envs`` or
``experiments``: importing atmom in any other program changes no signal handling.
"""

import os
import signal
import sys

_argv = getattr(sys, "orig_argv", [])
PROG = (_argv[_argv.index("-m") + 1] if sys.argv[:1] == ["-m"] and "-m" in _argv[:-1] else "")


def _exit_now(signum, frame):
    what = "interrupted (Ctrl-C)" if signum == signal.SIGINT else "terminated (SIGTERM)"
    os.write(2, f"{PROG}: {what} while starting; nothing was written\n".encode())
    os._exit(128 + signum)


if PROG.partition(".")[0] in ("atmom", "envs", "experiments"):
    for _sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(_sig, _exit_now)
