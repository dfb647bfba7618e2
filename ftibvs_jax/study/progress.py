"""One progress line on stderr for every study: done/total, rate, ETA and a note.

On a terminal the line is rewritten in place; otherwise (a log file, CI) a line is written
at most every ``every`` seconds, and at the end. ``skip_first`` leaves the first update
(which includes the compile) out of the rate, and is on by default: the
rate and the ETA appear from the second update on ("rate: measuring" before that), so no
line shows a rate or an ETA of the compile. Hand-written rather than tqdm: it is 60
lines, it must also run inside ``jax.debug.callback`` from a compiled rollout, where the
count arrives as an absolute value (``set``) that restarts when the program is called again.
"""
from __future__ import annotations

import sys
import time


class Progress:
    """Progress of ``total`` units (scenarios, iterations, instants) on stderr.

    Args:
      total: units to do; label: prefix, e.g. "ftibvs-sweep"; unit: name of a unit;
      done: units already done (resumed runs); enabled: print at all;
      skip_first: rate from the end of the first update on (default; the first update of a
        jitted loop holds the compile); False: from the start; every: seconds between lines
        off a terminal; stream: where to write (default sys.stderr).
    """

    def __init__(self, total: int, label: str = "", unit: str = "", done: int = 0, enabled: bool = True,
                 skip_first: bool = True, every: float = 1.0, stream=None):
        self.total, self.label, self.unit = int(total), label, unit
        self.enabled, self.skip_first, self.every = enabled, skip_first, every
        self.stream = stream if stream is not None else sys.stderr
        self._start(done)

    def _start(self, done):
        self.done = self.done0 = int(done)
        self.t0 = time.perf_counter()
        self.ref = None if self.skip_first else (self.t0, self.done)
        self.last = -1e300
        self.open = False

    def update(self, n: int = 1, note: str = "") -> None:
        """``n`` more units done."""
        self.set(self.done + n, note)

    def set(self, done: int, note: str = "") -> None:
        """``done`` units done so far; a count below the last one restarts the line."""
        done = int(done)
        if done < self.done or (done == 0 and self.done > self.done0):
            self._start(0)
        self.done = done
        now = time.perf_counter()
        if self.ref is None:
            self.ref = (now, done)
            rate = float("nan")
        else:
            el = now - self.ref[0]
            rate = (done - self.ref[1]) / el if el > 0 else float("nan")
        if not self.enabled:
            return
        final = done >= self.total
        tty = getattr(self.stream, "isatty", lambda: False)()
        if not (final or tty) and now - self.last < self.every:
            return
        if tty and not final and now - self.last < 0.1:
            return
        self.last = now
        unit = f" {self.unit}" if self.unit else ""
        if rate > 0:
            speed = f"{rate:,.1f}{unit}/s, ETA {0.0 if final else (self.total - done) / rate:,.0f} s"
        else:        # not known yet (the first update holds the compile): neither rate nor ETA
            speed = "ETA 0 s" if final else "rate: measuring"
        msg = (f"[{self.label}] {done}/{self.total}{unit} ({100.0 * done / max(self.total, 1):5.1f}%), "
               f"{speed}, {now - self.t0:,.1f} s" + (f"  {note}" if note else ""))
        self.stream.write(("\r" + msg + "   ") if tty else msg + "\n")
        self.open = tty
        if final:
            self.close()
        self.stream.flush()

    def close(self) -> None:
        """End the line (on a terminal)."""
        if self.enabled and self.open:
            self.stream.write("\n")
            self.stream.flush()
        self.open = False


def instants_callback(total: int, control_period: float, label: str = "ftibvs"):
    """A host callback ``f(k)`` for ``jax.debug.callback`` inside a rollout: one Progress
    line of control instants (``k`` may be batched: its maximum counts). Each traced
    rollout owns one (no module state); a new call of the compiled program restarts it."""
    import numpy as np
    rep = Progress(total, label, "instants")

    def report(k):
        k = int(np.max(np.asarray(k)))
        rep.set(k, f"{k * control_period:.1f} s simulated")
    return report
