"""What every command line of the project shares (``ftibvs``, ``ftibvs-sweep``,
``ftibvs-tune``, ``ftibvs-falsify``): ``--version``, the one-line errors and Ctrl-C.

A resumed run says where it starts again with ``resume_line``. Adopting it in a command
is two lines::

    ap = argparse.ArgumentParser(prog="ftibvs-sweep", ...)
    add_version(ap)                       # --version: "ftibvs-sweep 0.1.0 (jax ..., git ...)"
    ...
    return run_main("ftibvs-sweep", lambda: body(args), argv, resumable=True)

``run_main`` returns the body's exit code; a ``ValueError`` becomes ``PROG: error: MSG``
and exit code 2; Ctrl-C (``KeyboardInterrupt``) becomes ONE line, with the command that
resumes the run (or reruns it, for a command that does not resume), and exit code 130
(the shell's code for SIGINT), never a traceback. In a console run (``argv`` None: the
process's own command line) the process then ends at once with ``os._exit``: a Ctrl-C
interrupts only the wait for a result, XLA goes on computing in its own threads, and the
interpreter's normal exit under a running computation crashes (SIGSEGV instead of 130,
seen on ``ftibvs simulate case2`` and ``ftibvs-sweep`` interrupted mid-run). Every result
file is written atomically, so nothing half-written is left behind.
"""
from __future__ import annotations

import os
import shlex
import signal
import sys
import threading

from .provenance import version_string

INTERRUPTED = 130          # 128 + SIGINT, what a shell reports for a Ctrl-C


def add_version(parser) -> None:
    """Add ``--version`` to an argparse parser (prints ``version_string(parser.prog)``)."""
    parser.add_argument("--version", action="version", version=version_string(parser.prog),
                        help="print the version of ftibvs-jax, jax and jaxlib (and the git commit) and exit")


def command_line(prog: str, argv=None) -> str:
    """The shell command ``prog ARGV...`` (quoted; ``argv`` None: ``sys.argv[1:]``)."""
    return shlex.join([prog, *(sys.argv[1:] if argv is None else [str(a) for a in argv])])


def interrupted_message(prog: str, argv=None, resumable: bool = True) -> str:
    """The one line printed on Ctrl-C."""
    cmd = command_line(prog, argv)
    if resumable:
        return f"{prog}: interrupted; finished work is kept: resume with: {cmd}"
    return f"{prog}: interrupted (this command does not resume); rerun with: {cmd}"


def resume_line(prog: str, out, done: int, total: int, unit: str, detail: str = "") -> str:
    """The one line a resumed run prints: ``PROG: resuming OUT at DONE of TOTAL UNIT (DETAIL)``,
    e.g. ``ftibvs-tune: resuming runs/t at iteration 12 of 40 (checkpoint.npz)`` (unit
    "iteration") or ``ftibvs-sweep: resuming runs/s at 3000 of 10000 scenarios (12 chunks done)``."""
    what = f"{unit} {done} of {total}" if unit in ("iteration", "generation", "step") else f"{done} of {total} {unit}"
    return f"{prog}: resuming {out} at {what}" + (f" ({detail})" if detail else "")


def run_main(prog: str, body, argv=None, resumable: bool = True, errors=(ValueError,), stream=None,
             error_prefix: str | None = None) -> int:
    """Run ``body()`` (returns an exit code, None = 0) as the body of a command.

    Args:
      prog: the command's name (for the messages); argv: its arguments (for the resume
        line; None: ``sys.argv[1:]``, a console run, which a Ctrl-C ends with
        ``os._exit(130)``); resumable: whether rerunning the same command
        resumes the run (the message says "resume" or "rerun");
      errors: exception types printed as ``PROG: error: MSG`` with exit code 2;
      stream: where messages go (default sys.stderr); error_prefix: what precedes an
        error message (default ``"PROG: error: "``).
    Returns the exit code: body's, 2 for ``errors``, 130 for Ctrl-C.
    """
    out = sys.stderr if stream is None else stream

    def interrupted():
        if getattr(out, "isatty", lambda: False)():
            out.write("\n")                 # end a progress line rewritten in place
        print(interrupted_message(prog, argv, resumable), file=out, flush=True)
        if argv is None:                    # a console run: leave now (see the module docstring)
            for f in (sys.stdout, sys.stderr):
                f.flush()
            os._exit(INTERRUPTED)
        return INTERRUPTED

    # A console run leaves from the SIGINT handler itself: the default handler's
    # KeyboardInterrupt can be raised inside a callback that swallows it (seen: "Exception
    # ignored in: <function _xla_gc_callback>", then the run went on to exit 0).
    old = None
    if argv is None and threading.current_thread() is threading.main_thread():
        old = signal.signal(signal.SIGINT, lambda *_: interrupted())
    try:
        rc = body()
        return 0 if rc is None else int(rc)
    except KeyboardInterrupt:
        return interrupted()
    except errors as exc:
        print(f"{prog + ': error: ' if error_prefix is None else error_prefix}{exc}", file=out, flush=True)
        return 2
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)
