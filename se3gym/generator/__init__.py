"""The metric-conditioned trajectory generator: network, losses, data, training, refinement.

``Generator.pretrained()`` loads the shipped model; ``gen.plan(boundary, W, refine=...)`` returns a
batched :class:`~se3gym.trajectory.TwistPolynomial` (``return_info=True`` adds a ``PlanInfo``).
"""
from se3gym.generator.model import Generator, GeneratorConfig
from se3gym.generator.plan import OutOfDistributionWarning, PlanInfo, RefinementWarning

__all__ = ["Generator", "GeneratorConfig", "OutOfDistributionWarning", "PlanInfo", "RefinementWarning"]
