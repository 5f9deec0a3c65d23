"""Anisotropic bundle adjustment without g2o: LM + Schur (`solve_ba`), pose-only optimisation
(`solve_pose`), and the implicitly differentiated torch layer (`ba_layer`).

Pose updates are left-multiplicative on T_cw everywhere: ``T <- exp(delta) T``, delta = (rho, phi)
with the translation first (the convention of `momentba_plugin.geometry.lie`).
"""
from momentba_plugin.ba.lm import BAResult, ba_cost, solve_ba

__all__ = ["BAResult", "ba_cost", "solve_ba"]
