"""``megovista bench`` (joined to the command line through the ``megovista.commands`` entry points)."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_bench(a: argparse.Namespace) -> int:
    if a.head_short:
        from benchmarks.head_short import DEFAULT_KITTI, run_short, short_plan

        kitti = [Path(k) for k in a.kitti] if a.kitti else ([DEFAULT_KITTI] if DEFAULT_KITTI.is_dir() else [])
        run_short(Path(a.out), short_plan(episodes=a.episodes, size=a.size), kitti)
        return 0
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
    b.add_argument("--head-short", action="store_true",
                   help="only the head on 12 s episodes (two days) and KITTI clips, beside a stereo-VO peer")
    b.add_argument("--kitti", action="append", default=[], metavar="FOLDER",
                   help="--head-short: a KITTI sequence folder (repeatable; default the shared kitti_seq2)")
    b.add_argument("--episodes", type=int, default=6, help="--head-short: scored 12 s episodes")
    b.add_argument("--size", type=int, default=800, help="--head-short: image side, pixels")
    b.set_defaults(func=cmd_bench)
