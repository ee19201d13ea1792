"""Tri-fisheye virtual-plane metric depth (paper III-B): rectification, matching, fusion.

The library calls: :func:`~megovista_core.depth.roi.roi_depth` (hand boxes, every frame) and
:func:`~megovista_core.depth.dense.dense_depth` (keyframes), both on a
:class:`~megovista_core.depth.config.DepthRig` built once per calibration. The stage is
:mod:`megovista_core.depth.stage` (not imported here: importing it registers the stage).
"""

from megovista_core.depth.config import DenseParams, DepthParams, DepthRig, RoiParams
from megovista_core.depth.dense import DenseDepth, dense_depth
from megovista_core.depth.roi import RoiDepth, RoiRequest, roi_depth

__all__ = ["DenseDepth", "DenseParams", "DepthParams", "DepthRig", "RoiDepth", "RoiParams",
           "RoiRequest", "dense_depth", "roi_depth"]
