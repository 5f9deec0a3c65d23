"""Anisotropic bundle adjustment without g2o: LM + Schur (`solve_ba`), pose-only optimisation
(`solve_pose`), and the implicitly differentiated torch layer (`ba_layer`).

Pose updates are left-multiplicative on T_cw everywhere: ``T <- exp(delta) T``, delta = (rho, phi)
with the translation first (the convention of `momentba_plugin.geometry.lie`). torch is imported
only when `ba_layer` is used.
"""
from momentba_plugin.ba.lm import BAResult, ba_cost, solve_ba
from momentba_plugin.ba.pose_only import PoseResult, solve_pose

__all__ = ["BAResult", "BALayerReport", "BAGradientWarning", "PoseResult", "ba_cost", "ba_layer", "solve_ba",
           "solve_pose"]


def __getattr__(name):
    if name in ("ba_layer", "BALayerReport", "BAGradientWarning"):
        from momentba_plugin.ba import implicit

        return getattr(implicit, name)
    raise AttributeError(f"module 'momentba_plugin.ba' has no attribute {name!r}")
