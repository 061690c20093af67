"""Structured SE(3) trajectories: twist polynomials, coefficient completion, integration, energy, EL.

Contract (docs/design.md): ``TwistPolynomial(coeffs, T)`` with ``coeffs[..., i, j]`` multiplying
``t**j`` (t in s), stored in normalised time; ``Boundary(g0, gT, xi0, xiT, dxi0, dxiT)``;
``complete(c_free, boundary, T, s)`` (``c_free`` in normalised time); ``duration``; ``pose_error``.
"""
from se3gym.trajectory import integrate, jets
from se3gym.trajectory.boundary import Boundary
from se3gym.trajectory.completion import (
    T_EPS, T_MAX, complete, complete_coefficients, duration, n_free, pose_error,
)
from se3gym.trajectory.polynomial import MAX_DEGREE, TwistPolynomial

__all__ = [
    "Boundary", "MAX_DEGREE", "T_EPS", "T_MAX", "TwistPolynomial", "complete", "complete_coefficients",
    "duration", "integrate", "jets", "n_free", "pose_error",
]
