"""The ``mano`` stage (DESIGN 3): metric two-hand MANO motion of the wearer.

The hand model: MANO's kinematic tree (:mod:`.skeleton`), the built-in MANO-compatible layer
(:mod:`.layer`, joints only) and the official model's loader (:mod:`.official`); anatomical
axes, ranges of motion and angle conversions (:mod:`.anatomy`). The per-frame initialisation
(:mod:`.frame_init`: palm PnP :mod:`.palm_pose`, finger lifting :mod:`.lifting`, the
articulated fit :mod:`.fit`) and the full-sequence optimiser (:mod:`.optimise`). The stage is
:mod:`megovista_core.mano.stage` (not imported here: importing it registers the stage).
"""
