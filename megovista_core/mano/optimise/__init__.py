"""Full-sequence hand motion optimisation (paper, Hand Reconstruction C).

Both wearer hands are optimised jointly over the whole episode in the metric world frame:
observation selection (:mod:`.selection`), the objective's terms (:mod:`.terms`,
:mod:`.objective`), a chunked, warm-started, bounded solver (:mod:`.solver`,
:mod:`.sequence`) preconditioned by the Gauss–Newton structure (:mod:`.gn_preconditioner`),
a shape pass (:mod:`.shape_pass`), one typed configuration (:mod:`.config`).
"""

from megovista_core.mano.optimise.config import (
                                                  AnatomyLimits,
                                                  OptimiseConfig,
                                                  SelectionConfig,
                                                  SolverConfig,
                                                  TermScales,
                                                  TermWeights,
)
from megovista_core.mano.optimise.observations import (
                                                  HandInit,
                                                  HandObservations,
                                                  SequenceObservations,
)
from megovista_core.mano.optimise.result import (
                                                  ChunkRecord,
                                                  ConvergenceRecord,
                                                  HandSequence,
                                                  SequenceResult,
)
from megovista_core.mano.optimise.sequence import optimise_sequence

__all__ = ["AnatomyLimits", "ChunkRecord", "ConvergenceRecord", "HandInit", "HandObservations",
           "HandSequence", "OptimiseConfig", "SelectionConfig", "SequenceObservations",
           "SequenceResult", "SolverConfig", "TermScales", "TermWeights", "optimise_sequence"]
