"""``megovista bench`` (joined to the command line through the ``megovista.commands`` entry points)."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_bench(a: argparse.Namespace) -> int:
    if a.real:
        from benchmarks.realdata import run_report

        run_report(Path(a.real), Path(a.out) / "realdata", Path(a.json) if a.json else None)
        return 0
    if a.head_short:
        from benchmarks.head_short import DEFAULT_KITTI, run_short, short_plan

        kitti = [Path(k) for k in a.kitti] if a.kitti else ([DEFAULT_KITTI] if DEFAULT_KITTI.is_dir() else [])
        run_short(Path(a.out), short_plan(episodes=a.episodes, size=a.size), kitti)
        return 0
    from benchmarks.runner import run_bench

    run_bench(Path(a.out), quick=a.quick, with_baseline=not a.no_baseline, with_depth=not a.no_depth, cpus=a.cpus)
    return 0


def add_bench_command(sub: argparse._SubParsersAction) -> None:
    """Add ``bench`` to the ``megovista`` parser."""
    b = sub.add_parser("bench", help="the paper-style tables and timings, side by side")
    b.add_argument("--quick", action="store_true", help="a short version (small, short episodes)")
    b.add_argument("--out", default="bench", help="episodes, labels and reports go here (cached)")
    b.add_argument("--no-baseline", action="store_true", help="skip the monocular COLMAP baseline")
    b.add_argument("--no-depth", action="store_true", help="skip the depth-stage table")
    b.add_argument("--cpus", type=int, default=None,
                   help="CPU budget of the stages (default: the machine's cores; 1: one after another)")
    b.add_argument("--head-short", action="store_true",
                   help="only the head on 12 s episodes (two days) and KITTI clips, beside a stereo-VO peer")
    b.add_argument("--kitti", action="append", default=[], metavar="FOLDER",
                   help="--head-short: a KITTI sequence folder (repeatable; default the shared kitti_seq2)")
    b.add_argument("--episodes", type=int, default=6, help="--head-short: scored 12 s episodes")
    b.add_argument("--size", type=int, default=800, help="--head-short: image side, pixels")
    b.add_argument("--real", metavar="DIR", help="only the front end on real data (../shared/realdata): "
                   "PCK, the Aria clip, the HOT3D clips; overlay sheets under OUT/realdata")
    b.add_argument("--json", metavar="FILE", help="--real: the report's JSON here (default OUT/realdata/realdata.json)")
    b.set_defaults(func=cmd_bench)
