"""Physics presets in one place: ``ideal``, ``realistic`` and ``windy`` worlds as ``Disturbance``s.

| preset | aerodynamics | wind | sensing | parameters |
|---|---|---|---|---|
| ``ideal`` | off | still | exact, no latency | nominal (today's regression world) |
| ``realistic`` (a lab with motion capture) | rotor drag, translational lift, frame drag | Dryden, sigma (0.2, 0.2, 0.1) m/s, L (2, 2, 1) m at V = 1 m/s | mocap 0.5 mm / 0.2 deg, velocity 5 mm/s, gyro 0.01 rad/s, rotor speed 5 rad/s; 5 control periods latency (10 ms at 500 Hz) | mass, inertia, thrust and moment coefficients, motor time constant +-10 %, drag +-20 % per reset |
| ``windy`` (outdoors) | as realistic | a mean wind of 0-2.5 m/s in a random horizontal direction per reset, Dryden sigma (0.6, 0.6, 0.3) m/s, L (5, 5, 2) m at V = 2 m/s, 1-cosine gusts of 0.5-2 m/s every 5 s on average | as realistic | as realistic |

Every random draw (turbulence, gusts, noise, parameters) comes from the generator the simulator is
reset with (an env's ``np_random``), or from ``Disturbance.seed``.

:func:`controller_config` gives the controller each preset is flown with: the plain geometric
controller in the ideal world (the regression figures), and with integral action (k_i = 4 N/(m s))
and drag feed-forward in the others, which the mass and thrust errors and the rotor drag otherwise
leave with centimetre offsets (``se3gym bench flight`` measures both).
"""
from __future__ import annotations

import dataclasses

from quad_sim.controller import ControllerConfig
from quad_sim.flight import Disturbance
from quad_sim.physics import Aero, Gusts, Randomization, Turbulence, Wind

__all__ = ["PRESETS", "controller_config", "preset"]

PRESETS = ("ideal", "realistic", "windy")

_SENSING = dict(position_noise=5e-4, attitude_noise=3.5e-3, velocity_noise=5e-3, rate_noise=1e-2,
                motor_noise=5.0, latency_steps=5)


def preset(name: str, **overrides) -> Disturbance:
    """The :class:`~quad_sim.Disturbance` of preset ``name`` (module table); keyword ``overrides``
    replace its fields (e.g. ``wind_force=...``, ``seed=...``)."""
    if name == "ideal":
        d = Disturbance()
    elif name == "realistic":
        d = Disturbance(aero=Aero(), wind=Wind(turbulence=Turbulence()), randomize=Randomization(), **_SENSING)
    elif name == "windy":
        d = Disturbance(aero=Aero(),
                        wind=Wind(turbulence=Turbulence(sigma=(0.6, 0.6, 0.3), length=(5.0, 5.0, 2.0), airspeed=2.0),
                                  gusts=Gusts(rate=0.2, amplitude=(0.5, 2.0), duration=(0.5, 2.0))),
                        randomize=Randomization(wind=2.5), **_SENSING)
    else:
        raise ValueError(f"unknown physics preset {name!r}; choose one of {', '.join(PRESETS)}")
    return dataclasses.replace(d, **overrides) if overrides else d


def controller_config(name: str) -> ControllerConfig:
    """The controller gains a preset is flown with (module docstring)."""
    if name not in PRESETS:
        raise ValueError(f"unknown physics preset {name!r}; choose one of {', '.join(PRESETS)}")
    return ControllerConfig() if name == "ideal" else ControllerConfig(k_i=4.0, drag_compensation=Aero())
