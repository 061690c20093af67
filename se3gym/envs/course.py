"""Waypoint courses for the quadrotor: a start state and K waypoint poses (position + heading),
optionally with boundary twists; random courses by seed; course files (JSON or TOML).

A course file::

    {"start": {"position": [0, 0, 1], "yaw": 0.0},
     "waypoints": [
        {"position": [0.5, 0.0, 1.2], "yaw": 0.5},
        {"position": [0.8, 0.4, 1.0], "yaw": 1.0, "twist": [0, 0, 0, 0.1, 0, 0], "twist_dot": [0, 0, 0, 0, 0, 0]}
     ]}

Positions in metres (world frame, z up), yaw in radians, ``twist`` the body twist ``(omega, v)``
[rad/s, m/s] and ``twist_dot`` its time derivative at the waypoint. Waypoints without a twist get
the pass-through twist of :func:`pass_through_twists`; the last waypoint defaults to rest.
The same keys in TOML use ``[start]`` and ``[[waypoints]]`` tables.
"""
from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from se3gym.envs.units import QUAD_LENGTH_UNIT, SEGMENT_UNITS, SPRINT_LENGTH_UNIT

#: Lowest waypoint altitude [m]: below it the vehicle would touch the floor.
MIN_ALTITUDE = 0.15
#: Longest segment one plan can cover [m] at the default planning length unit: the generator's
#: training translation radius (:data:`SEGMENT_UNITS` planning lengths); longer legs must be split
#: into more waypoints, or planned with a larger length unit (:func:`max_segment`).
MAX_SEGMENT = SEGMENT_UNITS * QUAD_LENGTH_UNIT
#: Longest leg a course may have at all [m]: one segment at the largest shipped length unit (the
#: sprint regime's); :func:`check_legs` holds a course to the length unit it is planned with.
MAX_LEG = SEGMENT_UNITS * SPRINT_LENGTH_UNIT


def max_segment(length_unit: float = QUAD_LENGTH_UNIT) -> float:
    """Longest segment [m] one plan covers at a planning ``length_unit`` [m]."""
    return SEGMENT_UNITS * float(length_unit)


def _vec(x, n: int, what: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {n} numbers, got {x!r}") from None
    if a.shape != (n,):
        raise ValueError(f"{what} must be {n} numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} contains NaN or Inf: {a.tolist()}")
    return a


def yaw_pose(position: np.ndarray, yaw: float) -> np.ndarray:
    """(4, 4) world pose with the body rotated by ``yaw`` about world z, at ``position`` [m]."""
    c, s = math.cos(yaw), math.sin(yaw)
    g = np.eye(4)
    g[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    g[:3, 3] = position
    return g


@dataclass(frozen=True)
class Course:
    """A start state and K waypoints.

    Attributes:
        start_position: (3,) [m]; start_yaw [rad]. The vehicle starts at rest there.
        positions: (K, 3) waypoint positions [m]; yaws: (K,) headings [rad].
        twists: (K, 6) body twists at the waypoints [rad/s, m/s], NaN rows where not given.
        twist_dots: (K, 6) their derivatives [rad/s^2, m/s^2], NaN rows where not given.
    """

    start_position: np.ndarray
    start_yaw: float
    positions: np.ndarray
    yaws: np.ndarray
    twists: np.ndarray
    twist_dots: np.ndarray

    def __post_init__(self) -> None:
        K = self.positions.shape[0] if self.positions.ndim == 2 else 0
        if K < 1 or self.positions.shape != (K, 3):
            raise ValueError(f"a course needs waypoints of shape (K, 3) with K >= 1, got {self.positions.shape}")
        if self.yaws.shape != (K,) or self.twists.shape != (K, 6) or self.twist_dots.shape != (K, 6):
            raise ValueError("yaws, twists and twist_dots must have shapes (K,), (K, 6), (K, 6)")
        pts = np.vstack([self.start_position[None], self.positions])
        if not np.all(np.isfinite(pts)) or not np.all(np.isfinite(self.yaws)):
            raise ValueError("course positions and yaws must be finite")
        low = np.nonzero(pts[:, 2] < MIN_ALTITUDE)[0]
        if low.size:
            i = int(low[0])
            where = "the start" if i == 0 else f"waypoint {i}"
            raise ValueError(f"{where} is unreachable: altitude {pts[i, 2]:.3f} m is below {MIN_ALTITUDE} m")
        legs = self.legs()
        far = np.nonzero(legs > MAX_LEG)[0]
        if far.size:
            i = int(far[0])
            raise ValueError(
                f"waypoint {i + 1} is unreachable in one segment: {legs[i]:.3f} m from the previous point, "
                f"more than {MAX_LEG} m; add intermediate waypoints")
        if np.any(legs < 1e-3):
            i = int(np.nonzero(legs < 1e-3)[0][0])
            raise ValueError(f"waypoint {i + 1} coincides with the previous point")

    def legs(self) -> np.ndarray:
        """(K,) leg lengths [m] (start to waypoint 1, then between waypoints)."""
        pts = np.vstack([self.start_position[None], self.positions])
        return np.linalg.norm(np.diff(pts, axis=0), axis=1)

    @property
    def K(self) -> int:
        return int(self.positions.shape[0])

    def poses(self) -> np.ndarray:
        """(K, 4, 4) waypoint poses in the world frame."""
        return np.stack([yaw_pose(p, y) for p, y in zip(self.positions, self.yaws)])

    def start_pose(self) -> np.ndarray:
        return yaw_pose(self.start_position, self.start_yaw)

    def to_dict(self) -> dict:
        wps = []
        for k in range(self.K):
            d = {"position": self.positions[k].tolist(), "yaw": float(self.yaws[k])}
            if np.all(np.isfinite(self.twists[k])):
                d["twist"] = self.twists[k].tolist()
            if np.all(np.isfinite(self.twist_dots[k])):
                d["twist_dot"] = self.twist_dots[k].tolist()
            wps.append(d)
        return {"start": {"position": self.start_position.tolist(), "yaw": self.start_yaw}, "waypoints": wps}

    @staticmethod
    def from_dict(d: object, source: str = "course") -> "Course":
        if not isinstance(d, dict) or not isinstance(d.get("waypoints"), list) or not d["waypoints"]:
            raise ValueError(f"{source}: needs a non-empty list 'waypoints'")
        unknown = set(d) - {"start", "waypoints"}
        if unknown:
            raise ValueError(f"{source}: unknown keys {sorted(unknown)}; a course has 'start' and 'waypoints'")
        start = d.get("start", {"position": [0.0, 0.0, 1.0], "yaw": 0.0})
        if not isinstance(start, dict) or "position" not in start:
            raise ValueError(f"{source}: 'start' must be a table with a 'position'")
        unknown = set(start) - {"position", "yaw"}
        if unknown:
            raise ValueError(f"{source}: 'start' has unknown keys {sorted(unknown)}; it takes 'position' and 'yaw'")
        pos, yaw, tw, twd = [], [], [], []
        for k, w in enumerate(d["waypoints"]):
            if not isinstance(w, dict) or "position" not in w:
                raise ValueError(f"{source}: waypoint {k + 1} must be a table with a 'position'")
            unknown = set(w) - {"position", "yaw", "twist", "twist_dot"}
            if unknown:
                raise ValueError(f"{source}: waypoint {k + 1} has unknown keys {sorted(unknown)}")
            pos.append(_vec(w["position"], 3, f"{source}: waypoint {k + 1} position"))
            yaw.append(float(_vec([w.get("yaw", 0.0)], 1, f"{source}: waypoint {k + 1} yaw")[0]))
            tw.append(_vec(w["twist"], 6, f"{source}: waypoint {k + 1} twist") if "twist" in w else np.full(6, np.nan))
            twd.append(_vec(w["twist_dot"], 6, f"{source}: waypoint {k + 1} twist_dot")
                       if "twist_dot" in w else np.full(6, np.nan))
        return Course(
            start_position=_vec(start["position"], 3, f"{source}: start position"),
            start_yaw=float(_vec([start.get("yaw", 0.0)], 1, f"{source}: start yaw")[0]),
            positions=np.stack(pos), yaws=np.array(yaw), twists=np.stack(tw), twist_dots=np.stack(twd),
        )


def load_course(path: str | Path) -> Course:
    """Read a course file (``.json`` or ``.toml``); errors name the file and what is wrong."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"course file not found: {p}")
    text = p.read_text()
    try:
        d = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{p}: not valid {'TOML' if p.suffix.lower() == '.toml' else 'JSON'}: {exc}") from None
    return Course.from_dict(d, source=str(p))


def check_legs(course: "Course", length_unit: float = QUAD_LENGTH_UNIT) -> None:
    """Refuse a course with a leg longer than one plan covers at ``length_unit`` [m] (:func:`max_segment`)."""
    limit = max_segment(length_unit)
    legs = course.legs()
    far = np.nonzero(legs > limit + 1e-9)[0]
    if far.size:
        i = int(far[0])
        hint = (f"; or plan with the {SPRINT_LENGTH_UNIT} m length unit (length_unit={SPRINT_LENGTH_UNIT}, e.g. "
                f"se3gym fly --regime sprint) for legs up to {max_segment(SPRINT_LENGTH_UNIT)} m"
                if length_unit < SPRINT_LENGTH_UNIT and legs[i] <= MAX_LEG else "")
        raise ValueError(f"waypoint {i + 1} is unreachable in one segment: {legs[i]:.3f} m from the previous point, "
                         f"more than {limit:g} m ({SEGMENT_UNITS:g} planning lengths of {length_unit:g} m); add "
                         f"intermediate waypoints{hint}")


def check_random_course(start, leg, altitude, length_unit: float = QUAD_LENGTH_UNIT,
                        max_bend: float | None = None) -> None:
    """Refuse random-course settings that cannot give a valid course, naming the conflict: legs
    within (0, :func:`max_segment` of ``length_unit``], an altitude range above the floor
    (:data:`MIN_ALTITUDE`) that holds the start, a ``max_bend`` in [0, pi] or None."""
    if max_bend is not None and not (isinstance(max_bend, (int, float)) and 0 <= max_bend <= math.pi):
        raise ValueError(f"random course: max_bend must be an angle in [0, pi] [rad] or None, got {max_bend!r}")
    start = np.asarray(start, dtype=float)
    if start.shape != (3,) or not np.all(np.isfinite(start)):
        raise ValueError(f"random course: start must be 3 finite numbers [m], got {start.tolist()}")
    lo, hi = (float(v) for v in leg)
    limit = min(max_segment(length_unit), MAX_LEG)
    if not 1e-3 <= lo <= hi <= limit:
        raise ValueError(f"random course: leg lengths {(lo, hi)} m must satisfy 0.001 <= lo <= hi <= "
                         f"{limit:g} m (the longest segment one plan covers at the length unit {length_unit:g} m)")
    a_lo, a_hi = (float(v) for v in altitude)
    if not MIN_ALTITUDE <= a_lo <= a_hi:
        raise ValueError(f"random course: altitude range {(a_lo, a_hi)} m must satisfy {MIN_ALTITUDE} <= lo <= hi "
                         f"(below {MIN_ALTITUDE} m the vehicle touches the floor)")
    if not a_lo <= start[2] <= a_hi:
        raise ValueError(f"random course: the start altitude {start[2]:.3f} m lies outside the altitude range "
                         f"{(a_lo, a_hi)} m")


def random_course(K: int = 4, seed: int = 0, *, start=(0.0, 0.0, 1.0), leg=(0.35, 0.6),
                  altitude=(0.6, 1.4), max_turn: float = math.pi / 2,
                  length_unit: float = QUAD_LENGTH_UNIT, max_bend: float | None = None) -> Course:
    """A seeded random course of ``K`` waypoints.

    Each leg has a length uniform in ``leg`` [m] in a random direction (elevation within ±30°; with
    ``max_bend`` [rad] its azimuth turns from the previous leg's by a uniform angle within ±max_bend,
    a racing course; None: any azimuth, reversals included);
    every waypoint stays inside ``altitude`` [m]: a leg that would leave it is mirrored in height,
    and if that leaves it too, its climb is clipped to the range (the leg keeps its length). The
    heading turns by a uniform angle in ``±max_turn`` [rad] per leg. Settings that cannot give a
    valid course raise ``ValueError`` (:func:`check_random_course`; legs up to one segment at the
    planning ``length_unit`` [m] the course will be planned with).
    """
    if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or K < 1:
        raise ValueError(f"K must be an int >= 1, got {K!r}")
    K = int(K)
    check_random_course(start, leg, altitude, length_unit, max_bend)
    rng = np.random.default_rng(seed)
    p = np.asarray(start, dtype=float)
    yaw = 0.0
    pos, yaws = [], []
    prev_az = None
    for _ in range(K):
        length = rng.uniform(*leg)
        az, el = rng.uniform(-math.pi, math.pi), rng.uniform(-math.pi / 6, math.pi / 6)
        if max_bend is not None:  # the same draws, the azimuth taken relative to the previous leg's
            az = az if prev_az is None else prev_az + az * max_bend / math.pi
            prev_az = az
        d = length * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        if not altitude[0] <= p[2] + d[2] <= altitude[1]:
            d[2] = -d[2]
        if not altitude[0] <= p[2] + d[2] <= altitude[1]:  # narrow range: clip the climb, keep the length
            dz = float(np.clip(p[2] + d[2], altitude[0], altitude[1]) - p[2])
            h = math.hypot(d[0], d[1])
            d[:2] *= math.sqrt(max(length**2 - dz**2, 0.0)) / max(h, 1e-12)
            d[2] = dz
        p = p + d
        p[2] = min(max(p[2], altitude[0]), altitude[1])  # rounding of the sums above
        yaw += rng.uniform(-max_turn, max_turn)
        pos.append(p.copy())
        yaws.append(yaw)
    nan = np.full((K, 6), np.nan)
    return Course(start_position=np.asarray(start, dtype=float), start_yaw=0.0, positions=np.stack(pos),
                  yaws=np.array(yaws), twists=nan, twist_dots=nan.copy())


#: ``waypoint_attitude`` choices of :func:`pass_through` (``se3gym fly --waypoint-attitude``).
WAYPOINT_ATTITUDES = ("level", "thrust")
#: Cap on the pass-through acceleration of ``waypoint_attitude="thrust"`` [m/s^2] (half of g: <= 27 deg tilt).
THRUST_PASS_ACC_MAX = 4.9


def pass_through(course: Course, speed: float = 0.15, waypoint_attitude: str = "level"
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boundary twists and waypoint attitudes of a course's segments: (K, 6) twists, (K, 6) twist
    derivatives (body frame, SI) and (K, 3, 3) the attitudes the segments end at.

    ``"level"``: :func:`pass_through_twists`, every waypoint at its yaw, level. ``"thrust"``: an
    intermediate waypoint without given twists is passed as a quadrotor passes it on the circle
    through it and its neighbours, at ``speed``: with that circle's centripetal acceleration
    ``a = speed^2 kappa n`` (capped at :data:`THRUST_PASS_ACC_MAX`), its jerk ``-speed^3 kappa^2 t``
    and snap ``-speed^4 kappa^3 n`` (scaled as ``a``), at the course's yaw with zero yaw rate, and the
    attitude, body rates and angular acceleration these give by differential flatness (body z along
    ``a + g e3``). A level waypoint asks an aligned plan for zero acceleration, jerk and snap there, so it
    sheds its tilt just before each waypoint; a thrust-aligned one lets the turn run through it. The
    last waypoint (rest) and waypoints with given twists stay level."""
    if waypoint_attitude not in WAYPOINT_ATTITUDES:
        raise ValueError(f"waypoint_attitude must be one of {WAYPOINT_ATTITUDES}, got {waypoint_attitude!r}")
    xi, dxi = pass_through_twists(course, speed)
    R_wp = course.poses()[:, :3, :3].copy()
    if waypoint_attitude == "level":
        return xi, dxi, R_wp
    from quad_sim.flatness import flat_to_state

    pts = np.vstack([course.start_position[None], course.positions])
    for k in range(course.K - 1):
        if np.all(np.isfinite(course.twists[k])) or np.all(np.isfinite(course.twist_dots[k])):
            continue
        u, w = pts[k + 1] - pts[k], pts[k + 2] - pts[k + 1]
        t_hat = (pts[k + 2] - pts[k]) / max(np.linalg.norm(pts[k + 2] - pts[k]), 1e-12)
        binormal = np.cross(u, w)
        den = np.linalg.norm(u) * np.linalg.norm(w) * np.linalg.norm(u + w)
        kappa = 2.0 * np.linalg.norm(binormal) / max(den, 1e-12)  # the circle through the three points
        n_hat = np.cross(binormal, t_hat)
        if kappa < 1e-9 or np.linalg.norm(n_hat) < 1e-12:
            continue  # straight: level is the aligned attitude
        n_hat /= np.linalg.norm(n_hat)
        a_c = speed**2 * kappa
        scale = min(1.0, THRUST_PASS_ACC_MAX / a_c)
        acc = scale * a_c * n_hat
        jerk = -scale * speed**3 * kappa**2 * t_hat
        snap = -scale * speed**4 * kappa**3 * n_hat
        z = np.zeros(1)
        fs = flat_to_state(acc[None], jerk[None], snap[None], np.array([course.yaws[k]]), z, z, 1.0, (1.0, 1.0, 1.0))
        R, om, omd = fs.R[0], fs.omega[0], fs.omega_dot[0]
        vb = R.T @ (speed * t_hat)
        xi[k] = np.concatenate((om, vb))
        dxi[k] = np.concatenate((omd, R.T @ acc - np.cross(om, vb)))  # a_b = v_dot + omega x v
        R_wp[k] = R
    return xi, dxi, R_wp


def pass_through_twists(course: Course, speed: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """Boundary twists at the waypoints: given ones where the course has them; elsewhere, at an
    intermediate waypoint, a body velocity of ``speed`` [m/s] along the chord from the previous to the
    next point (Catmull–Rom direction), no rotation and no acceleration; rest at the last waypoint.

    Returns:
        (K, 6) twists and (K, 6) twist derivatives, body frame, SI.
    """
    pts = np.vstack([course.start_position[None], course.positions])
    xi = np.zeros((course.K, 6))
    dxi = np.zeros((course.K, 6))
    for k in range(course.K):
        if k < course.K - 1:
            chord = pts[k + 2] - pts[k]
            v_world = speed * chord / max(np.linalg.norm(chord), 1e-9)
            R = yaw_pose(pts[k + 1], course.yaws[k])[:3, :3]
            xi[k, 3:] = R.T @ v_world
        if np.all(np.isfinite(course.twists[k])):
            xi[k] = course.twists[k]
        if np.all(np.isfinite(course.twist_dots[k])):
            dxi[k] = course.twist_dots[k]
    return xi, dxi


def check_twist_limits(course: Course, limits, units) -> None:
    """Refuse legs longer than one plan covers in ``units`` (:func:`check_legs`) and given boundary
    twists beyond the generator's dynamic limits (which it would otherwise have to clamp): ``limits``
    a :class:`~se3gym.problem.Limits`-like object with ``bounds(order)`` in planning units, ``units``
    the :class:`~se3gym.envs.units.PlanningUnits`. The error names the waypoint, the part and both
    values in SI."""
    import torch

    check_legs(course, units.length)
    for name, arr, order, unit in (("twist", course.twists, 0, ("rad/s", "m/s")),
                                   ("twist_dot", course.twist_dots, 1, ("rad/s^2", "m/s^2"))):
        b_ang, b_lin = limits.bounds(order)
        # the bounds in SI, by the units' own conversion (a scaling per part: norms scale with it)
        b_si = units.twist_from_planning(torch.tensor([b_ang, 0.0, 0.0, b_lin, 0.0, 0.0], dtype=torch.float64),
                                         order=order).numpy()
        for k in range(course.K):
            if not np.all(np.isfinite(arr[k])):
                continue
            for part, sl, b, u in (("angular", slice(0, 3), b_si[0], unit[0]), ("linear", slice(3, 6), b_si[3], unit[1])):
                n = float(np.linalg.norm(arr[k][sl]))
                if n > b * (1.0 + 1e-9):
                    raise ValueError(f"waypoint {k + 1}: the {part} part of its {name} has norm {n:.4g} {u}, "
                                     f"beyond the generator's limit {b:.4g} {u}")
