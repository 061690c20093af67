"""Geometry core: the SE(3) Lie group, left-invariant metrics, Levi-Civita connection, curvature.

Pure torch; never imports mujoco, gymnasium or stable_baselines3. Modules are namespaces:
``so3.exp``, ``se3.log``, ``metrics.sample("WC", n)``; the contract names are re-exported here.
"""
from se3gym.geometry import connection, lie, metrics, se3, so3
from se3gym.geometry.connection import LeviCivita, curvature, geodesic, geodesic_path, levi_civita
from se3gym.geometry.lie import Ad, ad, bracket, coad, hat, vee

exp_so3 = so3.exp
log_so3 = so3.log
exp_se3 = se3.exp
log_se3 = se3.log

__all__ = [
    "Ad", "LeviCivita", "ad", "bracket", "coad", "connection", "curvature", "exp_se3", "exp_so3",
    "geodesic", "geodesic_path", "hat", "levi_civita", "lie", "log_se3", "log_so3", "metrics",
    "se3", "so3", "vee",
]
