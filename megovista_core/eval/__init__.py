"""The paper's metrics and protocol (DESIGN 5), hand-eye calibration, and an evo peer.

Modules, one concept each:
    association  timestamp matching (evo's nearest) and the protocol's interpolation
    head         head metrics: whole-pose gauge, ATE, rotation, RPE@1s, fitted scale
    hands        hand metrics: PA-MPJPE-p, CT-p, EPE-P, jitter, detection P/R/F1
    audit        the reference's self-audit (frozen, spike, fingertip marker)
    handeye      AX = XB for ``cluster_from_rig``
    protocol     ``megovista eval``: folders in, report out
    evo_compat   evo 1.38.1-compatible APE / RPE; readers: TUM / EuRoC / KITTI files
"""
