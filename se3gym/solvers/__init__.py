"""Reference and baseline solvers for the SE(3) boundary-value problem.

- :func:`optimize` — the reference optimum of the paper's constrained problem (energy J_s plus
  alpha_t T, exact terminal pose, dynamic limits), SLSQP with autograd gradients;
- :func:`bvp_opt` — BVP-Opt, ``scipy.integrate.solve_bvp`` on the Euler–Lagrange equation;
- :func:`bvp_nn` — BVP-NN, a per-instance physics-informed network.

All return ``(plan, SolveReport)``; :class:`Limits` holds the dynamic limits.
"""
from se3gym.problem import Limits
from se3gym.solvers.report import SolveReport
from se3gym.solvers.optimize import optimize
from se3gym.solvers.bvp import bvp_opt
from se3gym.solvers.pinn import bvp_nn

__all__ = ["Limits", "SolveReport", "bvp_nn", "bvp_opt", "optimize"]
