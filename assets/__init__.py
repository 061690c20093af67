"""The shipped assets, installed as the package data of ``se3gym_assets``: the Crazyflie MJCF model,
the generator checkpoints, the residual policy, their cards and the run configs.

Code finds them through :data:`se3gym.paths.ASSETS` (``importlib.resources``), so they load the same
from a checkout, an editable install, a wheel or an sdist.
"""
