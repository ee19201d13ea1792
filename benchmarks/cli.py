"""``megovista bench`` (joined to the command line through the ``megovista.commands`` entry points)."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_bench(a: argparse.Namespace) -> int:
    from benchmarks.runner import run_bench

    run_bench(Path(a.out), quick=a.quick, with_baseline=not a.no_baseline, with_depth=not a.no_depth)
    return 0


def add_bench_command(sub: argparse._SubParsersAction) -> None:
    """Add ``bench`` to the ``megovista`` parser."""
    b = sub.add_parser("bench", help="the paper-style tables and timings, side by side")
    b.add_argument("--quick", action="store_true", help="a short version (small, short episodes)")
    b.add_argument("--out", default="bench", help="episodes, labels and reports go here (cached)")
    b.add_argument("--no-baseline", action="store_true", help="skip the monocular COLMAP baseline")
    b.add_argument("--no-depth", action="store_true", help="skip the depth-stage table")
    b.set_defaults(func=cmd_bench)
