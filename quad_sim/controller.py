"""Geometric tracking control on SE(3) (Lee, Leok, McClamroch, CDC 2010), world z up.

Per control step (numpy, one vehicle):

    e_x = x − x_d,  e_v = v − v_d
    F   = m (a_d + g e3) − k_x e_x − k_v e_v          (desired force; feedback part and tilt bounded)
    R_d = attitude_from_force(F, ψ_d)                 (b3 = F/|F|, b1 from the heading)
    f   = F · R e3
    e_R = ½ vee(R_dᵀ R − Rᵀ R_d),  e_Ω = Ω − Rᵀ R_d Ω_d
    M   = −k_R e_R − k_Ω e_Ω + Ω × JΩ − J (Ω̂ Rᵀ R_d Ω_d − Rᵀ R_d Ω̇_d)

Ω_d, Ω̇_d are the flatness feed-forward of the reference (from jerk, snap and the heading
derivatives, ``quad_sim.flatness.flat_to_state``), evaluated once for the whole reference.
(f, M) go to rotor thrusts through the inverse mixer with saturation handling (roll/pitch kept
first, then collective thrust, yaw last) and to rotor-speed commands with a lead on the motor lag:
with measured rotor speeds w, ``w_cmd = w + (tau_motor / motor_tau_eff) (w_des − w)`` turns the
50 ms first-order motor into one with time constant ``motor_tau_eff`` wherever it does not saturate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quad_sim.flatness import attitude_from_force
from quad_sim.model import QuadParams
from quad_sim.so3np import cross, vee

__all__ = ["ControllerConfig", "GeometricController", "attitude_error"]


def _vec3(v, name: str) -> tuple[float, float, float]:
    a = np.broadcast_to(np.asarray(v, dtype=float), (3,))
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"ControllerConfig.{name} must be a finite number >= 0 or three of them, got {v}")
    return tuple(float(x) for x in a)


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    """Gains of the geometric controller, tuned for the Crazyflie 2.1 Brushless model.

    Scalars are broadcast to the three axes (world axes for k_x, k_v; body axes for k_R, k_omega).
    The defaults place the position loop near 7.5 rad/s (ζ ≈ 0.9; k_x = m w^2, k_v = 2 ζ w m) and the
    attitude loop near 30 rad/s in roll/pitch and 20 rad/s in yaw (ζ ≈ 0.8; k_R = J w^2,
    k_omega = 2 ζ w J), inside what the lead-compensated motors (10 ms) follow. Tuned by sweeps of
    set-point steps up to 2 m in 3-D with sensor noise and ±50% inertia error: 40 rad/s is faster but
    went unstable in saturated diagonal steps, 30 rad/s flew every case.

    Attributes:
        k_x: position gain [N/m].
        k_v: velocity gain [N s/m].
        k_R: attitude gain [N m/rad].
        k_omega: angular-rate gain [N m s/rad].
        motor_tau_eff: closed-loop motor time constant [s] of the lag compensation; None commands the
            desired rotor speeds directly (the motors then lag with their own tau_motor).
        max_feedback_accel: bound [m/s^2] on the norm of the feedback acceleration
            (k_x e_x + k_v e_v)/m, so that a large error (a set-point step) asks for a bounded tilt;
            the reference's own acceleration is never cut.
        max_tilt: largest angle [rad] between the desired thrust axis and world z.
        k_i: integral gain on the position error [N/(m s)]; 0 (default) turns it off. It takes out
            steady offsets (a mass or thrust-coefficient error, a steady wind) that the PD loop
            leaves at ``m g error / k_x``.
        integral_limit: bound on each axis of the integrated error [m s] (anti-windup).
        drag_compensation: the aerodynamics the controller assumes (``quad_sim.physics.Aero``), or
            None: it then adds the rotor and frame drag expected at the reference velocity in
            still air (rotors at hover speed) to its desired force (feed-forward).
    """

    k_x: float | tuple[float, float, float] = 2.5
    k_v: float | tuple[float, float, float] = 0.6
    k_R: float | tuple[float, float, float] = (0.0297, 0.0324, 0.0236)
    k_omega: float | tuple[float, float, float] = (1.58e-3, 1.73e-3, 1.89e-3)
    motor_tau_eff: float | None = 0.01
    max_feedback_accel: float = 6.0
    max_tilt: float = 1.2
    k_i: float | tuple[float, float, float] = 0.0
    integral_limit: float = 0.05
    drag_compensation: object | None = None

    def __post_init__(self) -> None:
        for name in ("k_x", "k_v", "k_R", "k_omega", "k_i"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        if self.motor_tau_eff is not None and not (math.isfinite(self.motor_tau_eff) and self.motor_tau_eff > 0):
            raise ValueError(f"ControllerConfig.motor_tau_eff must be > 0 or None, got {self.motor_tau_eff}")
        if not (math.isfinite(self.max_feedback_accel) and self.max_feedback_accel > 0):
            raise ValueError(f"ControllerConfig.max_feedback_accel must be > 0, got {self.max_feedback_accel}")
        if not 0 < self.max_tilt < math.pi / 2:
            raise ValueError(f"ControllerConfig.max_tilt must lie in (0, π/2) rad, got {self.max_tilt}")
        if not (math.isfinite(self.integral_limit) and self.integral_limit > 0):
            raise ValueError(f"ControllerConfig.integral_limit must be > 0 [m s], got {self.integral_limit}")
        from quad_sim.physics import Aero

        if self.drag_compensation is not None and not isinstance(self.drag_compensation, Aero):
            raise ValueError("ControllerConfig.drag_compensation must be a quad_sim.physics.Aero or None, "
                             f"got {type(self.drag_compensation).__name__}")


def attitude_error(R: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """e_R = ½ vee(R_dᵀ R − Rᵀ R_d); (..., 3, 3) twice -> (..., 3). Zero iff R = R_d (for
    rotations less than π apart); equals sin θ · a when R = R_d exp(θ hat(a))."""
    A = np.swapaxes(R_d, -1, -2) @ R
    return 0.5 * vee(A - np.swapaxes(A, -1, -2))


class GeometricController:
    """The SE(3) tracking controller for one vehicle; stateless between steps.

    Args:
        params: the model the controller believes in (mass, inertia, mixer, rotor limits).
        config: gains; defaults to ``ControllerConfig()``.
    """

    def __init__(self, params: QuadParams, config: ControllerConfig | None = None) -> None:
        self.params = params
        self.config = ControllerConfig() if config is None else config
        c = self.config
        self.m, self.g = params.mass, params.gravity
        self.J = params.J
        self.k_x, self.k_v = np.array(c.k_x), np.array(c.k_v)
        self.k_R, self.k_omega = np.array(c.k_R), np.array(c.k_omega)
        Minv = self._mixer_inv = np.array(params.mixer_inv)
        self._col_rp, self._col_yaw = Minv[:, 1:3].copy(), Minv[:, 3].copy()
        self._mixer = np.array(params.mixer)
        self.u_min, self.u_max = params.thrust_min, params.thrust_max
        self._tan_tilt = math.tan(c.max_tilt)
        self._fz_min = 0.05 * self.m * self.g
        self._fb_max = self.m * c.max_feedback_accel
        self._lead = None if c.motor_tau_eff is None else params.tau_motor / c.motor_tau_eff
        self._inv_kf = 1.0 / params.k_f
        self._w_min, self._w_max = params.omega_min, params.omega_max
        self.k_i = np.array(c.k_i)
        self._integral_on = bool(np.any(self.k_i > 0))
        self._w_hover = np.full(4, params.hover_omega)
        self._rotor_xy = np.asarray(params.rotor_xy, dtype=float)
        self.reset()

    def reset(self) -> None:
        """Clear the controller's state (the integrated position error)."""
        self.integral = np.zeros(3)

    # --- allocation ----------------------------------------------------------------------------
    def allocate(self, f: float, M: np.ndarray) -> tuple[np.ndarray, bool]:
        """Rotor thrusts [N] (4,) for collective thrust ``f`` [N] and moments ``M`` (3,) [N m].

        Unsaturated: exactly ``mixer_inv @ (f, M)``. Otherwise, in order of priority: roll/pitch are
        kept (scaled down only if their spread alone exceeds the thrust range), the collective thrust
        is shifted just enough to fit them, and the yaw moment is scaled into what remains.

        Returns:
            (thrusts, saturated) — saturated is True when the wrench had to be changed.
        """
        u = self._mixer_inv @ np.array((f, *M.tolist()))
        lo, hi = self.u_min, self.u_max
        ul = u.tolist()  # Python min/max on 4 floats: 10x cheaper than ndarray.min/max
        if min(ul) >= lo and max(ul) <= hi:
            return u, False
        rp = self._col_rp @ M[:2]
        yaw = M[2] * self._col_yaw
        rp_lo, rp_hi = float(rp.min()), float(rp.max())
        spread = rp_hi - rp_lo
        if spread > hi - lo:  # roll/pitch alone do not fit: shrink them, keep their direction
            rp = rp * ((hi - lo) / spread)
            rp_lo, rp_hi = rp.min(), rp.max()
        b = min(max(f * 0.25, lo - rp_lo), hi - rp_hi)
        v = b + rp
        s = 1.0
        for vi, yi in zip(v.tolist(), yaw.tolist()):
            if yi > 0:
                s = min(s, (hi - vi) / yi)
            elif yi < 0:
                s = min(s, (lo - vi) / yi)
        return np.clip(v + max(s, 0.0) * yaw, lo, hi), True

    def rotor_commands(self, thrusts: np.ndarray, rotor_speed: np.ndarray) -> np.ndarray:
        """Rotor-speed commands [rad/s] (4,) for desired thrusts [N] given measured speeds [rad/s]."""
        w_des = np.sqrt(thrusts * self._inv_kf)
        if self._lead is not None:
            w_des = rotor_speed + self._lead * (w_des - rotor_speed)
        return np.minimum(np.maximum(w_des, self._w_min), self._w_max)

    # --- many vehicles at once ------------------------------------------------------------------
    def control_batch(self, x, v, R, omega, x_d, v_d, a_d, yaw_d, omega_d, omega_dot_d, dt: float = 0.0,
                      integral: np.ndarray | None = None):
        """:meth:`control` for N vehicles of these parameters at once (each row one vehicle; parity
        with :meth:`control` is tested). ``integral`` (N, 3) is the vehicles' integrated position
        errors, updated in place (None: no integral action).

        Returns:
            (thrusts (N, 4), saturated (N,), f (N,), M (N, 3), R_d (N, 3, 3), e_R (N, 3), e_omega (N, 3)).
        """
        c = self.config
        e_x = x - x_d
        fb = self.k_x * e_x + self.k_v * (v - v_d)
        if self._integral_on and integral is not None:
            np.clip(integral + dt * e_x, -c.integral_limit, c.integral_limit, out=integral)
            fb = fb + self.k_i * integral
        n_fb = np.sqrt(np.einsum("ni,ni->n", fb, fb))
        big = n_fb > self._fb_max
        if big.any():
            fb[big] *= (self._fb_max / n_fb[big])[:, None]
        F = self.m * a_d - fb
        F[:, 2] += self.m * self.g
        if c.drag_compensation is not None:
            from quad_sim.physics import aero_wrench_batch

            n = len(F)
            F_b, _ = aero_wrench_batch(c.drag_compensation, R, v_d, np.zeros((n, 3)), np.zeros((n, 3)),
                                       np.tile(self._w_hover, (n, 1)), self._rotor_xy)
            F -= np.einsum("nij,nj->ni", R, F_b)
        F[:, 2] = np.maximum(F[:, 2], self._fz_min)
        fh, lim = np.hypot(F[:, 0], F[:, 1]), self._tan_tilt * F[:, 2]
        over = fh > lim
        if over.any():
            F[over, :2] *= (lim[over] / fh[over])[:, None]
        R_d = attitude_from_force(F, yaw_d)
        f = np.einsum("ni,ni->n", F, R[:, :, 2])
        RtRd = np.swapaxes(R, -1, -2) @ R_d
        e_R = vee(np.swapaxes(RtRd, -1, -2))
        w_d = np.einsum("nij,nj->ni", RtRd, omega_d)
        e_w = omega - w_d
        J = np.diag(self.J)
        Jw = J * omega
        M = (-self.k_R * e_R - self.k_omega * e_w + cross(omega, Jw)
             - J * (cross(omega, w_d) - np.einsum("nij,nj->ni", RtRd, omega_dot_d)))
        u = np.concatenate((f[:, None], M), 1) @ self._mixer_inv.T
        sat = (u.min(1) < self.u_min) | (u.max(1) > self.u_max)
        for i in np.nonzero(sat)[0]:  # the rare saturated vehicles: the scalar allocation's priorities
            u[i], _ = self.allocate(float(f[i]), M[i])
            w = self._mixer @ u[i]
            f[i], M[i] = w[0], w[1:]
        return u, sat, f, M, R_d, e_R, e_w

    def rotor_commands_batch(self, thrusts: np.ndarray, rotor_speed: np.ndarray) -> np.ndarray:
        """:meth:`rotor_commands` for (N, 4) thrusts and measured speeds."""
        w_des = np.sqrt(thrusts * self._inv_kf)
        if self._lead is not None:
            w_des = rotor_speed + self._lead * (w_des - rotor_speed)
        return np.minimum(np.maximum(w_des, self._w_min), self._w_max)

    # --- one step ------------------------------------------------------------------------------
    def control(self, x, v, R, omega, x_d, v_d, a_d, yaw_d: float, omega_d, omega_dot_d, dt: float = 0.0):
        """One control step (``dt`` [s]: the control period, for the integral action).

        Args:
            x, v: (3,) measured world position [m] and velocity [m/s].
            R: (3, 3) measured attitude; omega: (3,) measured body rates [rad/s].
            x_d, v_d, a_d: (3,) reference position, velocity, acceleration (world).
            yaw_d: reference heading [rad]; omega_d, omega_dot_d: (3,) feed-forward body rates
                [rad/s] and angular acceleration [rad/s^2] of the reference attitude.

        Returns:
            (thrusts (4,) [N], saturated, f [N], M (3,) [N m], R_d (3, 3), e_R (3,), e_omega (3,)),
            f and M being the wrench actually allocated.
        """
        e_x = x - x_d
        fb = self.k_x * e_x + self.k_v * (v - v_d)
        if self._integral_on:
            lim = self.config.integral_limit
            self.integral = np.clip(self.integral + dt * e_x, -lim, lim)
            fb = fb + self.k_i * self.integral
        n_fb = math.sqrt(fb @ fb)
        if n_fb > self._fb_max:  # bounded feedback: a large error asks for a bounded acceleration
            fb *= self._fb_max / n_fb
        F = self.m * a_d - fb
        F[2] += self.m * self.g
        aero = self.config.drag_compensation
        if aero is not None:  # expected drag at the reference velocity, still air: push against it
            from quad_sim.physics import aero_wrench

            F_b, _ = aero_wrench(aero, R, v_d, np.zeros(3), np.zeros(3), self._w_hover, self._rotor_xy)
            F -= R @ F_b
        if F[2] < self._fz_min:  # keep the thrust axis pointing up (no inverted flight)
            F[2] = self._fz_min
        fh, lim = math.hypot(F[0], F[1]), self._tan_tilt * F[2]
        if fh > lim:  # tilt limit: shorten the horizontal part of the desired force
            F[:2] *= lim / fh
        R_d = attitude_from_force(F, yaw_d)
        f = float(F @ R[:, 2])
        RtRd = R.T @ R_d
        e_R = vee(RtRd.T)  # = ½ vee(R_dᵀR − RᵀR_d): vee reads the antisymmetric part
        w_d = RtRd @ omega_d
        e_w = omega - w_d
        Jw = self.J @ omega
        M = -self.k_R * e_R - self.k_omega * e_w + cross(omega, Jw) - self.J @ (cross(omega, w_d) - RtRd @ omega_dot_d)
        thrusts, sat = self.allocate(f, M)
        if sat:
            u = self._mixer @ thrusts
            f, M = float(u[0]), u[1:]
        return thrusts, sat, f, M, R_d, e_R, e_w
