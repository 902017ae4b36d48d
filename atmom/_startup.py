"""Ctrl-C or SIGTERM while ``python -m`` or a console script imports one of the project's command
lines: one line and exit 130 or 143 at once (nothing is written yet; ``atmom.cli.guarded`` takes
over once the command runs). Only in a ``-m`` module of ``atmom``, ``envs`` or ``experiments``
or a console script of ours: importing atmom in any other program changes no signal handling.
"""

import os
import signal
import sys

_argv = getattr(sys, "orig_argv", [])
# pyproject.toml's console scripts, by the module whose main() each runs.
SCRIPTS = {"atmom-export": "atmom.bc.export"}
PROG = (_argv[_argv.index("-m") + 1] if sys.argv[:1] == ["-m"] and "-m" in _argv[:-1]
        else SCRIPTS.get(os.path.basename(sys.argv[0]) if sys.argv else "", ""))


def _exit_now(signum, frame):
    what = "interrupted (Ctrl-C)" if signum == signal.SIGINT else "terminated (SIGTERM)"
    os.write(2, f"{PROG}: {what} while starting; nothing was written\n".encode())
    os._exit(128 + signum)


if PROG.partition(".")[0] in ("atmom", "envs", "experiments"):
    for _sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(_sig, _exit_now)
