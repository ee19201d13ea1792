"""Progress reporting for long work: a bar on a terminal, plain lines elsewhere."""

from __future__ import annotations

import sys
from typing import Callable, TextIO

Progress = Callable[[float, str], None]


def silent(fraction: float, message: str = "") -> None:
    """A progress callback that reports nothing."""


def progress_printer(stage: str, stream: TextIO | None = None, step_percent: int = 10) -> Progress:
    """A progress callback ``(fraction, message)`` for one stage.

    On a terminal it redraws one bar; elsewhere (logs, CI) it prints a line every
    ``step_percent`` percent.
    """
    out = stream or sys.stderr
    tty = out.isatty()
    last = [-1]

    def report(fraction: float, message: str = "") -> None:
        pct = int(round(100 * max(0.0, min(1.0, fraction))))
        if tty:
            bar = "#" * (pct // 4) + "-" * (25 - pct // 4)
            out.write(f"\r{stage:>10} [{bar}] {pct:3d}% {message[:40]:<40}")
            if pct >= 100:
                out.write("\n")
            out.flush()
        elif last[0] < 0 or pct // step_percent != last[0] // step_percent:
            out.write(f"{stage}: {pct}% {message}\n")
            out.flush()
        last[0] = pct

    return report
