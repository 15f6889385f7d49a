"""Contract path of the GTSAM pose graph (``mptf_ros.pose_graph``); the code lives in
:mod:`mptf_ros.mapping.pose_graph`."""

from mptf_ros.mapping.pose_graph import ROBUST_KERNELS, LoopFactor, PoseGraph, PoseGraphError

__all__ = ["PoseGraph", "PoseGraphError", "LoopFactor", "ROBUST_KERNELS"]
