"""``se3gym export``: a planned (or flown) course as the Crazyflie's piecewise polynomials.

Plans the course as ``se3gym fly`` does (same options), then fits the Crazyflie high-level
commander's 7th-degree pieces in x, y, z and yaw to the plan's flat outputs (or, with ``--source
flown``, to the flight of the plan in ``quad_sim``): continuous through snap where pieces meet,
exact in position, velocity and acceleration at the ends (``quad_sim.poly4d``). Writes the CSV
that crazyswarm's ``uav_trajectory.Trajectory.loadcsv`` reads (default
``runs/export/trajectory.csv``), prints the fit's errors against the source, and with ``--fly``
flies the written pieces in ``quad_sim`` beside the original plan.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def build_parser(p: argparse.ArgumentParser) -> None:
    from se3gym.fly_cli import add_course_args

    add_course_args(p)
    p.add_argument("--out", type=Path, default=Path("runs/export/trajectory.csv"), help="CSV to write")
    p.add_argument("--source", choices=("plan", "flown"), default="plan",
                   help="fit the plan's flat outputs, or the flight of the plan in quad_sim")
    p.add_argument("--max-piece", type=float, default=0.25,
                   help="longest polynomial piece [s]; every planned segment is split into equal pieces (the "
                        "default is the piece length se3gym fly --reference poly4d flies)")
    p.add_argument("--fly", action="store_true", help="also fly the written pieces and compare the tracking")
    p.add_argument("--json", action="store_true", help="print a last line of JSON")
    p.add_argument("--force", action="store_true", help="replace a file under assets/ or docs/results/")


def source_samples(plan, source: str, quad, smooth: bool = False):
    """(t from 0, values (N, 4), velocity (N, 4), acceleration (N, 4) or None) of x, y, z, yaw; the
    flown source flies the plan as ``se3gym fly`` does (``smooth``: its poly4d fit)."""
    import quad_sim

    ref = plan.reference(dt=0.01)
    if source == "plan":
        t = ref.t - ref.t[0]
        yaw = np.unwrap(ref.yaw)
        return (t, np.column_stack([ref.x, yaw]), np.column_stack([ref.x_dot, ref.yaw_dot]),
                np.column_stack([ref.x_ddot, ref.yaw_ddot]))
    log = quad_sim.fly(plan.reference(dt=0.01, smooth=smooth) if smooth else ref, quad)
    if log.crashed:
        raise ValueError(f"the flight crashed ({log.crash_reason}); export --source plan instead")
    t = log.t - log.t[0]
    R = log.rotation
    yaw = np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    return t, np.column_stack([log.position, yaw]), np.column_stack([log.velocity, np.gradient(yaw, t)]), None


def run(args: argparse.Namespace) -> int:
    import torch

    import quad_sim
    from quad_sim.poly4d import fit, piece_breaks
    from se3gym import outputs
    from se3gym.fly_cli import plan_from_args

    outputs.check_file(args.out, force=args.force, what="trajectory CSV (--out)")
    if not (np.isfinite(args.max_piece) and 0.05 <= args.max_piece <= 10.0):
        raise ValueError(f"--max-piece must be a duration in [0.05, 10] s, got {args.max_piece}")
    torch.set_num_threads(1)
    from se3gym.envs.units import regime

    course, plan, quad, not_converged, _ = plan_from_args(args)
    smooth = regime(args.regime).smooth  # how se3gym fly flies this regime's plans
    t, values, vel, acc = source_samples(plan, args.source, quad, smooth)
    durations = [float(s.poly.T) for s in plan.segments]
    if args.source == "flown":  # the flight's clock: the same segments, ending where the log ends
        durations[-1] = max(durations[-1] - (sum(durations) - float(t[-1])), 1e-3)
    pieces = fit(t, values, piece_breaks(durations, args.max_piece), velocity=vel, acceleration=acc)
    path = pieces.to_csv(args.out)
    err = {k: np.abs(pieces.evaluate(t, k) - v).max(0) for k, v in ((0, values), (1, vel), (2, acc)) if v is not None}
    summary = {"csv": str(path), "source": args.source, "pieces": pieces.n_pieces, "duration": pieces.duration,
               "align": bool(args.align), "align_fallbacks": int(sum(not_converged)) if args.align else 0,
               "waypoint_attitude": args.waypoint_attitude, "regime": args.regime, "agility": args.agility,
               "upload_bytes": 132 * pieces.n_pieces,  # the firmware's float32 poly4d: 4 + 4 x 8 floats
               "position_error_max": float(err[0][:3].max()), "yaw_error_max_deg": float(np.degrees(err[0][3])),
               "velocity_error_max": float(err[1][:3].max()),
               "acceleration_error_max": float(err[2][:3].max()) if 2 in err else None,
               "snap_jump_max": pieces.max_joint_jump(4), "waypoints": course.K, "checkpoint": args.checkpoint}
    if args.fly:
        plan_log = quad_sim.fly(plan.reference(dt=0.01, smooth=smooth), quad)  # as se3gym fly flies it
        export_log = quad_sim.fly(pieces.reference(0.01), quad)
        summary.update(plan_rms_tracking_error=float(plan_log.rms_position_error),
                       export_rms_tracking_error=float(export_log.rms_position_error),
                       export_crashed=bool(export_log.crashed))
    print(f"se3gym export — {course.K} waypoints, {pieces.n_pieces} pieces of <= {args.max_piece} s "
          f"({pieces.duration:.2f} s, {summary['upload_bytes']} bytes to upload), fitted to the {args.source}")
    print(f"  fit error max: position {1e3 * summary['position_error_max']:.3f} mm, yaw "
          f"{summary['yaw_error_max_deg']:.4f} deg, velocity {1e3 * summary['velocity_error_max']:.2f} mm/s")
    if args.fly:
        print(f"  flown in quad_sim: tracking RMS {1e3 * summary['export_rms_tracking_error']:.3f} mm "
              f"(the plan itself: {1e3 * summary['plan_rms_tracking_error']:.3f} mm)")
    outputs.wrote(path)
    if args.json:
        print(json.dumps(summary))
    return 0
