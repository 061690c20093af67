"""Rerun replay of a flight: ``write_rrd(log, path)`` (also ``FlightLog.to_rerun``), rerun-sdk 0.41.

Entities (timeline ``sim_time``, a duration in seconds):

========================  ======================================================  =========
entity                    content                                                  rows
========================  ======================================================  =========
world                     view coordinates: right-handed, z up                     static
world/axes                world x, y, z arrows (red, green, blue), 0.3 m            static
world/waypoints           ``Points3D`` of the waypoints (if given)                 static
world/reference_path      ``LineStrips3D`` of the reference position               static
world/flown_path          ``LineStrips3D`` of the flown position                   static
world/quad                body pose ``Transform3D`` (translation, quaternion)      K
world/quad/frame          arms and rotor discs in the body frame                   static
world/quad/thrust         ``Arrows3D`` collective thrust along body z, 0.2 m/N     K
world/quad/axes           the flown body frame's x, y, z axes (6 cm)               static
world/plan, world/plan/axes  the planned body frame (when a plan is given)          M
plots/position_error      x, y, z position error [m]                               K
plots/position_error_norm |position error| [m]                                     K
plots/twist/omega         body rates Ω [rad/s]                                     K
plots/twist/v_body        body-frame velocity Rᵀv [m/s]                            K
plots/rotor_speed         four rotor speeds [rad/s]                                K
plots/thrust              collective thrust command [N]                            K
events                    ``TextLog`` at the crash time (only if crashed)          1
========================  ======================================================  =========

A dedicated ``rr.RecordingStream`` is used (never the global one), so several logs can be written
from one process; the default blueprint shows the 3-D view beside the time series.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from quad_sim.so3np import R_to_quat_wxyz

if TYPE_CHECKING:
    from quad_sim.log import FlightLog

__all__ = ["write_rrd", "ENTITIES"]

THRUST_ARROW_SCALE = 0.2  # [m/N] length of the thrust arrow per newton
WIND_ARROW_SCALE = 0.1  # [s] length of the wind arrow per m/s of air velocity
BODY_AXES_LENGTH = 0.06  # [m] the body-frame axis triads (flown and planned)
ENTITIES = (
    "world/axes", "world/reference_path", "world/flown_path", "world/quad", "world/quad/frame",
    "world/quad/thrust", "plots/position_error", "plots/position_error_norm", "plots/twist/omega",
    "plots/twist/v_body", "plots/rotor_speed", "plots/thrust",
)
_RGB = [[230, 60, 60], [60, 180, 75], [60, 100, 230], [200, 160, 30]]


def _frame_strips(rotor_xy: np.ndarray, disc_radius: float = 0.022, n: int = 24) -> list[np.ndarray]:
    """Arms (centre -> rotor) and rotor discs as line strips in the body frame [m]."""
    strips = [np.array([[0.0, 0.0, 0.0], [x, y, 0.0]]) for x, y in rotor_xy]
    a = np.linspace(0, 2 * np.pi, n + 1)
    for x, y in rotor_xy:
        strips.append(np.stack((x + disc_radius * np.cos(a), y + disc_radius * np.sin(a), np.full_like(a, 0.004)), -1))
    return strips


def _blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="flight"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/position_error", name="position error [m]"),
                rrb.TimeSeriesView(origin="plots/twist", name="body twist"),
                rrb.TimeSeriesView(origin="plots/rotor_speed", name="rotor speed [rad/s]"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def write_rrd(log: "FlightLog", path: str | Path, waypoints: np.ndarray | None = None, *,
              rotor_xy: np.ndarray | None = None, application_id: str = "se3gym_flight", plan=None) -> Path:
    """Write ``log`` as a Rerun recording to ``path``.

    Args:
        log: the flight.
        path: output ``.rrd`` file (parent folders are created).
        waypoints: optional (P, 3) world points [m] to mark.
        plan: optional ``(t (M,), g (M, 4, 4))`` planned poses on the flight's clock: the planned body
            frame (``world/plan``, an axis triad) moves beside the flown one (``world/quad/axes``).
        rotor_xy: (4, 2) rotor positions [m] for the drawn frame; default ``log.meta["rotor_xy"]``
            (``fly`` records it), else the shipped Crazyflie layout.
        application_id: the Rerun application id.

    Returns:
        The path written.
    """
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if waypoints is not None:
        waypoints = np.asarray(waypoints, dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(waypoints)):
            raise ValueError("waypoints contain NaN or Inf")
    if rotor_xy is None:
        rotor_xy = log.meta.get("rotor_xy")
    if rotor_xy is None:
        from quad_sim.model import Quadrotor

        rotor_xy = np.asarray(Quadrotor.crazyflie().params.rotor_xy)
    K = len(log)
    if K == 0:
        raise ValueError("the flight log is empty")

    rec = rr.RecordingStream(application_id)
    rec.set_log_time_enabled(False)  # only sim_time: the file does not depend on the wall clock
    rec.save(str(path), default_blueprint=_blueprint())
    try:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/axes", rr.Arrows3D(vectors=0.3 * np.eye(3), colors=_RGB[:3]), static=True)
        if waypoints is not None:
            rec.log("world/waypoints", rr.Points3D(waypoints, radii=0.02, colors=[255, 170, 0]), static=True)
        rec.log("world/reference_path", rr.LineStrips3D([log.ref_position], radii=0.002, colors=[150, 150, 150]),
                static=True)
        rec.log("world/flown_path", rr.LineStrips3D([log.position], radii=0.002, colors=[30, 120, 255]), static=True)
        rec.log("world/quad/frame", rr.LineStrips3D(_frame_strips(np.asarray(rotor_xy)), radii=0.002,
                                                   colors=[60, 60, 60]), static=True)

        times = [rr.TimeColumn("sim_time", duration=np.asarray(log.t, dtype=float))]
        quat_xyzw = R_to_quat_wxyz(log.rotation)[:, [1, 2, 3, 0]]
        rec.send_columns("world/quad", indexes=times,
                         columns=rr.Transform3D.columns(translation=log.position, quaternion=quat_xyzw))
        thrust_vec = np.zeros((K, 3))
        thrust_vec[:, 2] = THRUST_ARROW_SCALE * log.thrust
        rec.send_columns("world/quad/thrust", indexes=times,
                         columns=rr.Arrows3D.columns(vectors=thrust_vec, origins=np.zeros((K, 3))))
        rec.log("world/quad/thrust", rr.Arrows3D.from_fields(colors=[[255, 60, 200]], radii=[0.003]), static=True)

        twist = log.twist
        series = {
            "plots/position_error": (log.position_error, ["x", "y", "z"]),
            "plots/position_error_norm": (log.position_error_norm[:, None], ["|e_x|"]),
            "plots/twist/omega": (twist[:, :3], ["omega_x", "omega_y", "omega_z"]),
            "plots/twist/v_body": (twist[:, 3:], ["v_x", "v_y", "v_z"]),
            "plots/rotor_speed": (log.rotor_speed, [f"rotor {i}" for i in range(4)]),
            "plots/thrust": (log.thrust[:, None], ["f"]),
        }
        for entity, (values, names) in series.items():
            rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values))
            rec.log(entity, rr.SeriesLines(names=names, colors=(_RGB * 2)[: len(names)]), static=True)
        triad = rr.Arrows3D(vectors=BODY_AXES_LENGTH * np.eye(3), colors=_RGB[:3], radii=0.002)
        rec.log("world/quad/axes", triad, static=True)
        if plan is not None:  # the planned SE(3) motion: its body frame, on the same timeline
            t_p, g_p = (np.asarray(a, dtype=float) for a in plan)
            if t_p.ndim != 1 or g_p.shape != t_p.shape + (4, 4) or not np.all(np.isfinite(g_p)):
                raise ValueError(f"plan must be (t (M,), g (M, 4, 4)) finite, got {t_p.shape}, {g_p.shape}")
            q_p = R_to_quat_wxyz(g_p[:, :3, :3])[:, [1, 2, 3, 0]]
            rec.send_columns("world/plan", indexes=[rr.TimeColumn("sim_time", duration=t_p)],
                             columns=rr.Transform3D.columns(translation=g_p[:, :3, 3], quaternion=q_p))
            rec.log("world/plan/axes", rr.Arrows3D(vectors=BODY_AXES_LENGTH * np.eye(3), colors=_RGB[:3],
                                                    radii=0.0012), static=True)
        if log.wind is not None:  # the air the vehicle felt: an arrow at the vehicle, and its components
            rec.send_columns("world/wind", indexes=times,
                             columns=rr.Arrows3D.columns(vectors=WIND_ARROW_SCALE * log.wind, origins=log.position))
            rec.log("world/wind", rr.Arrows3D.from_fields(colors=[[0, 190, 220]], radii=[0.003]), static=True)
            series_w = {"plots/wind": (log.wind, ["w_x", "w_y", "w_z"])}
            if log.aero_force is not None:
                series_w["plots/aero_force"] = (log.aero_force, ["F_x", "F_y", "F_z"])
            for entity, (values, names) in series_w.items():
                rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values))
                rec.log(entity, rr.SeriesLines(names=names, colors=_RGB[: len(names)]), static=True)
        if log.crashed:
            rec.set_time("sim_time", duration=float(log.crash_time))
            rec.log("events", rr.TextLog(f"crash: {log.crash_reason}", level=rr.TextLogLevel.ERROR))
    finally:
        rec.disconnect()  # flushes and writes the footer
    return path
