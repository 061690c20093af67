"""se3gym: smooth SE(3) trajectories under left-invariant Riemannian metrics.

Importing the package registers the Gymnasium environment ``SE3Waypoints-v0`` (once it exists).
"""
__version__ = "0.1.0"

from se3gym import _register as _r

_r.install()
