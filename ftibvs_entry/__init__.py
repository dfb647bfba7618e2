"""The console entry points (``ftibvs``, ``ftibvs-sweep``, ``ftibvs-tune``,
``ftibvs-falsify``): a Ctrl-C is honoured from the first instant, while jax is still being
imported too. This package imports nothing heavy: it installs the SIGINT handler (one
line, exit 130, no traceback), then imports the command. Once the command's
``run_main`` starts it takes over (its line says how to resume) and gives this one back.

``FTIBVS_SAY_STARTING=1`` prints ``PROG: starting`` on stderr before the heavy import (the
start-up test waits for it, then sends SIGINT: no dependence on the machine's speed).
"""
import os
import signal
import sys

INTERRUPTED = 130


def _run(prog: str, module: str):
    import shlex

    def on_sigint(*_):
        cmd = shlex.join([prog, *sys.argv[1:]])
        os.write(2, f"\n{prog}: interrupted during start-up (nothing was run); rerun with: {cmd}\n".encode()
                 if getattr(sys.stderr, "isatty", lambda: False)() else
                 f"{prog}: interrupted during start-up (nothing was run); rerun with: {cmd}\n".encode())
        os._exit(INTERRUPTED)
    signal.signal(signal.SIGINT, on_sigint)
    if os.environ.get("FTIBVS_SAY_STARTING") == "1":
        os.write(2, f"{prog}: starting\n".encode())
    import importlib
    return importlib.import_module(module).main()


def ftibvs():
    return _run("ftibvs", "ftibvs_jax.cli")


def sweep():
    return _run("ftibvs-sweep", "sweeps.cli")


def tune():
    return _run("ftibvs-tune", "tuning.cli")


def falsify():
    return _run("ftibvs-falsify", "falsify.cli")
