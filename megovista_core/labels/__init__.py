"""Label files (DESIGN 4.4) and the shared trajectory / hand-table types."""

from megovista_core.labels.hands_table import (HandsTable, HandTrack, read_hands_csv,
                                               write_hands_csv)
from megovista_core.labels.trajectory import PoseTrajectory, read_tum, write_tum

__all__ = ["HandTrack", "HandsTable", "PoseTrajectory", "read_hands_csv", "read_tum",
           "write_hands_csv", "write_tum"]
