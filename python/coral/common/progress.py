"""Progress output on stderr for long runs of episodes."""

from __future__ import annotations

import sys
import time


class Progress:
    """Progress lines on stderr: a live counter on a terminal, every 10 %
    otherwise."""

    def __init__(self, label: str, quiet: bool) -> None:
        self.label, self.quiet = label, quiet
        self.decile = -1
        self.clock = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        if self.quiet:
            return
        t = time.perf_counter() - self.clock
        if sys.stderr.isatty():
            sys.stderr.write(f"\r  {self.label}: {done}/{total} episodes, {t:.1f} s" + ("\n" if done >= total else ""))
        elif done * 10 // max(total, 1) > self.decile:
            self.decile = done * 10 // max(total, 1)
            sys.stderr.write(f"  {self.label}: {done}/{total} episodes, {t:.1f} s\n")
        sys.stderr.flush()

    def say(self, text: str) -> None:
        if not self.quiet:
            print(text, file=sys.stderr, flush=True)
