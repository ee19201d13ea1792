"""``megovista bench``: the paper's tables and timings, side by side with ours."""

from megovista_core.bench.runner import run_bench

__all__ = ["run_bench"]
