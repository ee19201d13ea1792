"""Benchmarks and the test harness, outside the library.

``megovista bench`` (:mod:`.runner`, its tables :mod:`.head_table`, :mod:`.hands_table`,
:mod:`.depth`, cached episodes :mod:`.episodes`), the hand front end's scoring against the
simulator's truth (:mod:`.scoring`), the real-data hand checks (:mod:`.realdata`), the
sequence optimiser's solver comparison (:mod:`.optimiser`, on :mod:`.synthetic_hands`), the
service throughput benchmark (:mod:`.service_throughput`), and the dev servers and local
fleet that tests, CI and the throughput benchmark start (:mod:`.devservers`,
:mod:`.localfleet`). Nothing in ``megovista_core`` imports this package at import time.
"""
