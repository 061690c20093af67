"""``BatchSimulator``: N vehicles flown in lock-step with one vectorised controller.

Each vehicle is a :class:`~quad_sim.Simulator` of its own (its MuJoCo data, model copy where
randomised, random generator, wind, latency buffer): resets, states, the per-flight preparation
(reference on the control grid, flatness feed-forward, noise and wind draws) and the closing of a
flight are those of the single simulator, not copies. With the compiled loop (the default,
:mod:`quad_sim._loop`) each vehicle's whole flight runs in one compiled function and the vehicles
are split over threads (the kernels release the GIL). With the Python loop (``loop="python"``)
what is batched is the step: the states of
all flying vehicles are read, measured, controlled (:meth:`GeometricController.control_batch`,
tested equal to the scalar law) and given their aerodynamic wrench at once, then each vehicle's
motors and ``mj_step`` run. Vehicles whose reference ends (references may differ in length) or that
crash drop out of the step; the others go on. So N vehicles give the same flights as N single
simulators with the same seeds (tested to ~1e-12), at a fraction of the per-vehicle Python cost.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

import mujoco
import numpy as np

from quad_sim.controller import ControllerConfig, GeometricController
from quad_sim.flight import MAX_DT_CONTROL, Disturbance, FlightLog, Simulator, _check_loop, _log_arrays
from quad_sim.model import Quadrotor
from quad_sim.physics import aero_wrench_batch
from quad_sim.reference import FlatReference
from quad_sim.so3np import quat_wxyz_to_R

__all__ = ["BatchSimulator"]


def _threads(threads: int | None) -> int:
    if threads is None:
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an int >= 1 or None, got {threads!r}")
    return threads


class BatchSimulator:
    """N vehicles of one model, one controller law, one disturbance setting (drawn per vehicle).

    Args:
        n: number of vehicles.
        quad: the vehicle model (default ``Quadrotor.crazyflie()``).
        controller_config: the gains every vehicle is flown with (default ``ControllerConfig()``).
        disturbance: the world of every vehicle (its draws are per vehicle, from the generator each
            is reset with).
        dt_control, divergence_bound, floor_margin, loop: as :class:`~quad_sim.Simulator`'s.
        threads: threads the compiled loop splits the vehicles over (default: the cores this
            process may use); the flights do not depend on it. The Python loop runs in one thread.
    """

    def __init__(self, n: int, quad: Quadrotor | None = None, *, controller_config: ControllerConfig | None = None,
                 disturbance: Disturbance | None = None, dt_control: float = MAX_DT_CONTROL,
                 divergence_bound: float = 1.0, floor_margin: float = 0.05, loop: str | None = None,
                 threads: int | None = None) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be an int >= 1, got {n!r}")
        quad = Quadrotor.crazyflie() if quad is None else quad
        cfg = ControllerConfig() if controller_config is None else controller_config
        self.quad, self.n = quad, n
        self.controller = GeometricController(quad.params, cfg)  # the batched law (shared parameters)
        self.loop = _check_loop(loop)
        self.threads = _threads(threads)
        self.sims = [Simulator(quad, GeometricController(quad.params, cfg), disturbance=disturbance,
                               dt_control=dt_control, divergence_bound=divergence_bound, floor_margin=floor_margin,
                               loop=self.loop)
                     for _ in range(n)]

    @classmethod
    def of(cls, sims: Sequence[Simulator], *, threads: int | None = None) -> "BatchSimulator":
        """A batch of existing simulators (e.g. the vehicles of N environments), flown together.
        They must share the model's parameters, the controller's gains, the world, the control
        period and the loop; each keeps its own state and random generator."""
        sims = list(sims)
        if not sims or not all(isinstance(s, Simulator) for s in sims):
            raise ValueError("BatchSimulator.of needs a non-empty sequence of quad_sim.Simulator")
        s0 = sims[0]
        for i, s in enumerate(sims[1:], 1):
            for what, a, b in (("model parameters", s.sim.params, s0.sim.params),
                               ("controller gains", s.controller.config, s0.controller.config),
                               ("controller model", s.controller.params, s0.controller.params),
                               ("disturbance", s.disturbance, s0.disturbance), ("dt_control", s.dt_control, s0.dt_control),
                               ("physics timestep", s.sim.timestep, s0.sim.timestep), ("loop", s.loop, s0.loop)):
                if a != b:
                    raise ValueError(f"BatchSimulator.of: simulator {i} differs from simulator 0 in its {what}")
        b = cls.__new__(cls)
        b.quad, b.n, b.sims, b.loop = s0.quad, len(sims), sims, s0.loop
        b.controller = GeometricController(s0.controller.params, s0.controller.config)
        b.threads = _threads(threads)
        return b

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> Simulator:
        return self.sims[i]

    def reset(self, i: int, *args, **kwargs):
        """``Simulator.reset`` of vehicle ``i``."""
        return self.sims[i].reset(*args, **kwargs)

    def reset_to_reference(self, i: int, reference: FlatReference, *, rng=None):
        """``Simulator.reset_to_reference`` of vehicle ``i``."""
        return self.sims[i].reset_to_reference(reference, rng=rng)

    def fly(self, references: Sequence[FlatReference | None], *, errors: str = "raise") -> list[FlightLog | None]:
        """Fly vehicle i along ``references[i]`` (None: it sits this flight out), all in lock-step;
        returns each vehicle's log (None where it did not fly).

        ``errors``: what a reference that cannot be flown does (a singular reference, a simulator
        not reset or crashed: the errors of ``Simulator.fly``) — ``"raise"``: nothing flies and the
        first error is raised; ``"return"``: that vehicle's entry is the exception and the others fly.
        """
        if len(references) != self.n:
            raise ValueError(f"need {self.n} references (None to skip a vehicle), got {len(references)}")
        if errors not in ("raise", "return"):
            raise ValueError(f"errors must be 'raise' or 'return', got {errors!r}")
        idx = [i for i, r in enumerate(references) if r is not None]

        def prepare(i):
            try:
                return self.sims[i]._prepare(references[i])
            except (ValueError, RuntimeError) as exc:  # checked before any random draw: nothing consumed
                return exc

        logs: list = [None] * self.n
        if self.loop == "compiled" and errors == "return" and self.threads > 1 and len(idx) > 1:
            # a pipeline: each thread prepares its share of the vehicles (numpy, mostly under the GIL)
            # and flies it (compiled, without the GIL), so one thread's flights overlap another's
            # preparation. Each vehicle's draws come from its own generator: threads change nothing.
            from quad_sim._loop import fly_logs

            def chunk(part):
                prepared = [(i, prepare(i)) for i in part]
                ok = [(i, p) for i, p in prepared if not isinstance(p, Exception)]
                return prepared, ok, fly_logs([self.sims[i] for i, _ in ok], [p for _, p in ok], self.controller)

            # a few chunks per thread, so that flights start while other chunks are still prepared
            parts = [list(a) for a in np.array_split(np.array(idx), min(4 * self.threads, len(idx)))]
            with ThreadPoolExecutor(min(self.threads, len(parts))) as pool:
                for prepared, ok, flown in pool.map(chunk, parts):
                    for i, p in prepared:
                        if isinstance(p, Exception):
                            logs[i] = p
                    for (i, _), log in zip(ok, flown):
                        logs[i] = log
            return logs
        if self.loop == "compiled" and self.threads > 1 and len(idx) > 1:
            # each vehicle's draws come from its own generator: preparing in threads changes nothing
            with ThreadPoolExecutor(min(self.threads, len(idx))) as pool:
                prepared = list(pool.map(prepare, idx))
        else:
            prepared = [prepare(i) for i in idx]
        failed = [(i, p) for i, p in zip(idx, prepared) if isinstance(p, Exception)]
        if failed and errors == "raise":
            raise failed[0][1]
        for i, exc in failed:
            logs[i] = exc
        keep = [j for j, p in enumerate(prepared) if not isinstance(p, Exception)]
        idx, preps = [idx[j] for j in keep], [prepared[j] for j in keep]
        sims = [self.sims[i] for i in idx]
        m = len(sims)
        if m == 0:
            return logs
        if self.loop == "compiled":  # each vehicle's whole flight compiled; vehicles split over threads
            from quad_sim._loop import fly_logs

            for i, log in zip(idx, fly_logs(sims, preps, self.controller, self.threads)):
                logs[i] = log
            return logs
        c = self.controller
        K = np.array([p.K for p in preps])
        Km = int(K.max())
        j_all = np.arange(m)

        def stacked(get, shape):  # (m, Km, ...) of per-vehicle (K_j, ...) arrays, padded with zeros
            out = np.zeros((m, Km) + shape)
            for j, p in enumerate(preps):
                a = get(p)
                if a is not None:
                    out[j, : p.K] = a
            return out

        X, V, Acc = stacked(lambda p: p.ref.x, (3,)), stacked(lambda p: p.ref.x_dot, (3,)), stacked(lambda p: p.ref.x_ddot, (3,))
        YAW, OM, OMD = stacked(lambda p: p.ref.yaw, ()), stacked(lambda p: p.ff.omega, (3,)), stacked(lambda p: p.ff.omega_dot, (3,))
        p0 = preps[0]
        NX = stacked(lambda p: p.n_x, (3,)) if p0.n_x is not None else None
        NV = stacked(lambda p: p.n_v, (3,)) if p0.n_v is not None else None
        ER = stacked(lambda p: p.E_R, (3, 3)) if p0.E_R is not None else None
        NW = stacked(lambda p: p.n_w, (3,)) if p0.n_w is not None else None
        MN = stacked(lambda p: p.motor_n, (4,)) if p0.motor_n is not None else None
        WIND = stacked(lambda p: p.wind, (3,)) if p0.wind is not None else None
        LB = {name: np.zeros((m,) + a.shape) for name, a in _log_arrays(Km).items()}  # (m, Km, ...)
        SAT = np.zeros((m, Km), dtype=bool)
        has_aero = sims[0]._aero is not None
        AERO = np.zeros((m, Km, 3)) if has_aero else None
        aeros = [s._aero for s in sims]
        dist = sims[0].disturbance
        delay = dist.latency_steps
        f_ext, tau_ext = np.asarray(dist.wind_force), np.asarray(dist.wind_torque)
        dt = sims[0].dt_control
        sp = sims[0].sim.params
        rotor_xy = np.asarray(sp.rotor_xy)
        alpha = np.array([math.exp(-s.sim.timestep / (sp.tau_motor * s.draw["motor_tau"])) for s in sims])[:, None]
        k_f = np.array([sp.k_f * s.draw["thrust"] for s in sims])[:, None]
        w = np.array([s._w for s in sims])
        integral = np.array([s.controller.integral for s in sims])
        airborne = np.array([s._airborne for s in sims])
        z_takeoff = np.array([s._z_takeoff for s in sims])
        floor = np.array([-s.floor_margin for s in sims])
        bound = np.array([s.divergence_bound for s in sims])
        models, datas = [s.sim.model for s in sims], [s.data for s in sims]
        adr = [(s.sim.qpos_adr, s.sim.qvel_adr) for s in sims]
        acts = [s._act_slice for s in sims]
        bodies = [s.sim.body_id for s in sims]
        warns = [s._warnings() for s in sims]
        qpos, qvel = np.zeros((m, 7)), np.zeros((m, 6))
        flying = np.ones(m, dtype=bool)
        last_k = np.zeros(m, dtype=int)
        n_done = K.copy()
        reasons: list[str | None] = [None] * m
        n_sub = sims[0].n_sub
        for k in range(Km):
            for j in np.nonzero(flying)[0]:  # MuJoCo's NaN checks (see Simulator._warnings)
                unstable, bad_ctrl = warns[j]
                if bad_ctrl.number:
                    reasons[j], n_done[j], flying[j] = "non-finite rotor command", k, False
                elif unstable[0].number or unstable[1].number or unstable[2].number:
                    reasons[j] = "simulation unstable (MuJoCo reset the state on a NaN or huge value)"
                    n_done[j], flying[j] = k, False
            A = j_all[flying]
            if A.size == 0:
                break
            for j in A:
                a, b = adr[j]
                qpos[j] = datas[j].qpos[a : a + 7]
                qvel[j] = datas[j].qvel[b : b + 6]
            pos, quat, vel, rate = qpos[A, :3], qpos[A, 3:], qvel[A, :3], qvel[A, 3:]
            R = quat_wxyz_to_R(quat)
            LB["position"][A, k], LB["velocity"][A, k], LB["quat_wxyz"][A, k] = pos, vel, quat
            LB["rotation"][A, k], LB["body_rates"][A, k], LB["rotor_speed"][A, k] = R, rate, w[A]
            x_m = pos if NX is None else pos + NX[A, k]
            v_m = vel if NV is None else vel + NV[A, k]
            R_m = R if ER is None else R @ ER[A, k]
            w_m = rate if NW is None else rate + NW[A, k]
            if delay:  # each vehicle acts on its measurement of `delay` control periods ago
                x_m, v_m, R_m, w_m = x_m.copy(), v_m.copy(), R_m.copy(), w_m.copy()
                for r, j in enumerate(A):
                    hist = sims[j]._history
                    hist.append((x_m[r].copy(), v_m[r].copy(), R_m[r].copy(), w_m[r].copy()))
                    if len(hist) > delay + 1:
                        del hist[0]
                    x_m[r], v_m[r], R_m[r], w_m[r] = hist[0]
            x_r = X[A, k]
            integ = integral[A]
            thrusts, sat, f, M, R_d, e_R, e_w = c.control_batch(x_m, v_m, R_m, w_m, x_r, V[A, k], Acc[A, k], YAW[A, k],
                                                                 OM[A, k], OMD[A, k], dt, integral=integ)
            integral[A] = integ
            w_cmd = c.rotor_commands_batch(thrusts, w[A])
            if has_aero:
                air = WIND[A, k] if WIND is not None else np.zeros((A.size, 3))
                F_b, M_b = aero_wrench_batch([aeros[j] for j in A], R, vel, rate, air, w[A], rotor_xy)
                F_w, M_w = np.einsum("nij,nj->ni", R, F_b), np.einsum("nij,nj->ni", R, M_b)
                AERO[A, k] = F_w
                for r, j in enumerate(A):
                    datas[j].xfrc_applied[bodies[j], :3] = f_ext + F_w[r]
                    datas[j].xfrc_applied[bodies[j], 3:] = tau_ext + M_w[r]
            LB["desired_rotation"][A, k], LB["thrust"][A, k], LB["moment"][A, k] = R_d, f, M
            LB["rotor_thrust_cmd"][A, k], LB["rotor_speed_cmd"][A, k] = thrusts, w_cmd
            LB["e_R"][A, k], LB["e_omega"][A, k] = e_R, e_w
            SAT[A, k] = sat
            # crash checks on the state of sample k (Simulator._crash_check, vectorised)
            ncon = np.array([datas[j].ncon for j in A]) > 0
            err = np.linalg.norm(pos - x_r, axis=1)
            ground, below, far = ncon & airborne[A], pos[:, 2] < floor[A], err > bound[A]
            airborne[A] |= pos[:, 2] > z_takeoff[A]
            last_k[A] = k
            for r in np.nonzero(ground | below | far)[0]:
                j = A[r]
                reasons[j] = ("ground contact" if ground[r] else "below the floor" if below[r] else
                              f"divergence: position error {err[r]:.3g} m > {bound[j]} m")
                n_done[j], flying[j] = k + 1, False
            flying[A[K[A] - 1 == k]] = False
            go = flying[A]
            S, wc = A[go], w_cmd[go]
            if S.size == 0:
                continue
            for _ in range(n_sub):
                w[S] = wc + (w[S] - wc) * alpha[S]
                w_act = w[S] if MN is None else np.maximum(w[S] + MN[S, k], 0.0)
                ctrl = k_f[S] * w_act * w_act
                for r, j in enumerate(S):
                    datas[j].ctrl[acts[j]] = ctrl[r]
                    mujoco.mj_step(models[j], datas[j])
        for j, (s, i) in enumerate(zip(sims, idx)):
            s._w, s._airborne = w[j].copy(), bool(airborne[j])
            s.controller.integral = integral[j].copy()
            Kj = int(K[j])
            Lj = {name: arr[j, :Kj] for name, arr in LB.items()}
            logs[i] = s._finish(preps[j], Lj, SAT[j, :Kj], int(n_done[j]), int(last_k[j]), reasons[j],
                                None if WIND is None else WIND[j, :Kj], None if AERO is None else AERO[j, :Kj])
        return logs
