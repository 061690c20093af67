"""The compiled closed loop: sensors, controller, aerodynamics, motors and ``mj_step`` in one numba
function per vehicle.

Why a second home for the controller's formulas (STYLE: one implementation per formula, except
where the per-call cost rules it out): the Python loop of :meth:`quad_sim.Simulator.fly` costs about
15x the physics (``mj_step`` of this model ~3.3 us, two per 500 Hz control period, against ~70 us
of numpy per period). Here the whole flight of one vehicle runs compiled, calling MuJoCo's own
``mj_step`` and ``mju_quat2Mat`` through their C addresses (the library the ``mujoco`` package has
loaded), reading and writing the vehicle's ``qpos``, ``qvel``, ``ctrl``, ``xfrc_applied``, ``ncon``
and warning counters in place. MuJoCo stays the physics; what is compiled is the code around it.
The Python loops stay the reference (``loop="python"``); ``tests/quad_sim/test_compiled_loop.py``
checks this one against them flight for flight (ideal, noisy, latency, aerodynamics and wind,
randomised parameters, saturation, crashes).

The fields ``ncon`` and ``warning`` of ``mjData`` have no array view in the bindings; their
offsets in the struct are found once per process by writing marker values through the bindings'
setters and finding them (exactly once) between two fields that do have views
(:func:`data_offsets`). Where that fails, or numba or the library cannot be found, the compiled
loop is unavailable (:func:`available` says why) and the Python loop runs.

Kernels release the GIL, so a batch of vehicles is split over threads (:func:`fly_many`).
"""
from __future__ import annotations

import ctypes
import glob
import math
import os
import threading
from functools import lru_cache

import mujoco
import numpy as np

try:  # numba is a dependency; without it the Python loop runs
    import numba
    from llvmlite import ir
    from numba import types
    from numba.core import cgutils
    from numba.extending import intrinsic

    _NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _NUMBA = False

__all__ = ["available", "data_offsets", "fly_logs", "fly_many", "kernel", "unavailable_reason", "LOOPS", "default_loop"]

#: The flight loops: ``"compiled"`` (this module) and ``"python"`` (the numpy reference).
LOOPS = ("compiled", "python")

#: Crash reason codes of the kernel, in the order of the Python loop's checks.
REASONS = (None, "non-finite rotor command", "simulation unstable (MuJoCo reset the state on a NaN or huge value)",
           "ground contact", "below the floor", "divergence")


def default_loop() -> str:
    """``"python"`` where ``QUAD_SIM_LOOP=python`` or the compiled loop is unavailable, else ``"compiled"``."""
    if os.environ.get("QUAD_SIM_LOOP", "").lower() == "python":
        return "python"
    return "compiled" if available() else "python"


# --- MuJoCo's library and the struct offsets ----------------------------------------------------
def _library_path() -> str | None:
    folder = os.path.dirname(mujoco.__file__)
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll"):
        hits = sorted(p for p in glob.glob(os.path.join(folder, pattern)) if "filament" not in p)
        if hits:
            return hits[0]
    return None


@lru_cache(maxsize=1)
def _functions() -> tuple[int, int]:
    """C addresses of ``mj_step`` and ``mju_quat2Mat`` in the library ``mujoco`` loaded."""
    path = _library_path()
    if path is None:
        raise RuntimeError(f"no MuJoCo shared library beside {mujoco.__file__}")
    lib = ctypes.CDLL(path)
    return (ctypes.cast(lib.mj_step, ctypes.c_void_p).value, ctypes.cast(lib.mju_quat2Mat, ctypes.c_void_p).value)


@lru_cache(maxsize=1)
def data_offsets() -> tuple[int, int]:
    """Byte offsets of ``ncon`` and of ``warning[0]`` in ``mjData`` (found by markers, verified)."""
    d = mujoco.MjData(mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>"))
    base = d._address
    lo = d.solver_fwdinv.ctypes.data - base + d.solver_fwdinv.nbytes
    hi = d.energy.ctypes.data - base
    if not 0 < lo < hi <= lo + 4096 or lo % 4:
        raise RuntimeError(f"unexpected mjData layout (fields between offsets {lo} and {hi})")

    def find(value: int) -> int:
        words = np.frombuffer(ctypes.string_at(base + lo, hi - lo), dtype=np.int32)
        hits = np.nonzero(words == value)[0]
        if hits.size != 1:
            raise RuntimeError(f"marker {value:#x} found {hits.size} times in mjData")
        return lo + 4 * int(hits[0])

    Wn = mujoco.mjtWarning
    offs = []
    for marker in (0x5E3A7C91, 0x2B6D1F47):
        d.ncon = marker
        offs.append(find(marker))
        d.ncon = 0
    if offs[0] != offs[1]:
        raise RuntimeError("mjData.ncon's offset is not stable")
    off_ncon = offs[0]
    warn = set()
    for i, marker in ((int(Wn.mjWARN_BADQPOS), 0x3C5A9E17), (int(Wn.mjWARN_BADCTRL), 0x4D1B7A63)):
        d.warning[i].number = marker  # mjWarningStat {int lastinfo; int number;}
        warn.add(find(marker) - (8 * i + 4))
        d.warning[i].number = 0
    if len(warn) != 1:
        raise RuntimeError("mjData.warning's offset is not stable")
    return off_ncon, warn.pop()


@lru_cache(maxsize=1)
def unavailable_reason() -> str | None:
    """Why the compiled loop cannot run here, or None when it can."""
    if not _NUMBA:
        return "numba is not installed"
    try:
        _functions()
        data_offsets()
    except Exception as exc:  # any failure means: use the Python loop
        return f"{type(exc).__name__}: {exc}"
    return None


def kernel(name: str):
    """The compiled kernel ``name`` of this module, or None where numba is missing (the caller then
    runs its numpy form)."""
    return globals()[name] if _NUMBA else None


def available() -> bool:
    """Whether the compiled loop can run here (numba, MuJoCo's library, the mjData offsets)."""
    return unavailable_reason() is None


# --- the kernels ----------------------------------------------------------------------------------
if _NUMBA:
    njit = numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")

    @intrinsic
    def _voidptr(typingctx, addr):
        """An integer address as a ``void*``."""
        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], cgutils.voidptr_t)
        return types.voidptr(addr), codegen

    @intrinsic
    def _call2(typingctx, fn, a, b):
        """Call the C function ``void fn(void*, void*)`` at address ``fn`` with addresses a, b."""
        def codegen(context, builder, signature, args):
            fnty = ir.FunctionType(ir.VoidType(), [cgutils.voidptr_t, cgutils.voidptr_t])
            f = builder.inttoptr(args[0], fnty.as_pointer())
            builder.call(f, [builder.inttoptr(args[1], cgutils.voidptr_t), builder.inttoptr(args[2], cgutils.voidptr_t)])
            return context.get_dummy_value()
        return types.void(fn, a, b), codegen

    @njit
    def _f64(addr, n):
        return numba.carray(_voidptr(addr), n, np.float64)

    @njit
    def _i32(addr, n):
        return numba.carray(_voidptr(addr), n, np.int32)

    @njit
    def _aero(kd, kz, kh, cD, R, v, om, air, w, rxy, F, M):
        """quad_sim.physics.aero_wrench_batch for one vehicle: body-frame F (3,), M (3,)."""
        d0, d1, d2 = v[0] - air[0], v[1] - air[1], v[2] - air[2]
        vb0 = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2
        vb1 = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
        vb2 = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
        sx = sy = sz = 0.0
        mx = my = mz = 0.0
        for i in range(4):
            rx, ry = rxy[i, 0], rxy[i, 1]
            vx = vb0 - om[2] * ry
            vy = vb1 + om[2] * rx
            vz = vb2 + om[0] * ry - om[1] * rx
            W = abs(w[i])
            fx, fy = -W * kd * vx, -W * kd * vy
            fz = -W * kz * vz + kh * (vx * vx + vy * vy)
            sx += fx
            sy += fy
            sz += fz
            mx += ry * fz
            my += rx * fz
            mz += rx * fy - ry * fx
        nb = math.sqrt(vb0 * vb0 + vb1 * vb1 + vb2 * vb2)
        F[0] = sx - cD[0] * nb * vb0
        F[1] = sy - cD[1] * nb * vb1
        F[2] = sz - cD[2] * nb * vb2
        M[0], M[1], M[2] = mx, -my, mz

    @njit
    def _allocate(f, M, Minv, mixer, u_lo, u_hi, u):
        """GeometricController.allocate into u (4,); returns saturated (f, M then the allocated wrench)."""
        for i in range(4):
            u[i] = Minv[i, 0] * f + Minv[i, 1] * M[0] + Minv[i, 2] * M[1] + Minv[i, 3] * M[2]
        if min(u[0], u[1], u[2], u[3]) >= u_lo and max(u[0], u[1], u[2], u[3]) <= u_hi:
            return False
        rp = np.empty(4)
        for i in range(4):
            rp[i] = Minv[i, 1] * M[0] + Minv[i, 2] * M[1]
        rp_lo, rp_hi = rp.min(), rp.max()
        spread = rp_hi - rp_lo
        if spread > u_hi - u_lo:
            for i in range(4):
                rp[i] = rp[i] * ((u_hi - u_lo) / spread)
            rp_lo, rp_hi = rp.min(), rp.max()
        b = min(max(f * 0.25, u_lo - rp_lo), u_hi - rp_hi)
        s = 1.0
        for i in range(4):
            vi, yi = b + rp[i], M[2] * Minv[i, 3]
            if yi > 0:
                s = min(s, (u_hi - vi) / yi)
            elif yi < 0:
                s = min(s, (u_lo - vi) / yi)
        s = max(s, 0.0)
        for i in range(4):
            u[i] = min(max(b + rp[i] + s * (M[2] * Minv[i, 3]), u_lo), u_hi)
        return True

    @njit
    def _fly_one(fns, addr, act, wn, C, G, mats, veh, ref, noise, wind, hist, state, L, out):
        """One vehicle's flight; arguments packed as :func:`_pack` builds them (see there)."""
        fn_step, fn_q2m = fns[0], fns[1]
        mptr, dptr, a_qpos, a_qvel, a_ctrl, a_xfrc, a_ncon, a_warn = (
            addr[0], addr[1], addr[2], addr[3], addr[4], addr[5], addr[6], addr[7])
        qpos, qvel = _f64(a_qpos, 7), _f64(a_qvel, 6)
        ctrl, xfrc = _f64(a_ctrl, act.max() + 1), _f64(a_xfrc, 6)
        ncon, warn = _i32(a_ncon, 1), _i32(a_warn, 16)
        w_bqpos, w_bqvel, w_bqacc, w_bctrl = wn[0], wn[1], wn[2], wn[3]
        (m, g, ilim, fb_max, fz_min, tan_tilt, lead, inv_kf, w_min, w_max, u_lo, u_hi, integral_on, dc_on,
         dc_kd, dc_kz, dc_kh) = (C[0], C[1], C[2], C[3], C[4], C[5], C[6], C[7], C[8], C[9], C[10], C[11],
                                 C[12] > 0, C[13] > 0, C[14], C[15], C[16])
        dc_cD = C[17:20]
        k_x, k_v, k_R, k_w, k_i, J = G[0], G[1], G[2], G[3], G[4], G[5]
        Minv, mixer, rxy = mats[0], mats[1], mats[2][:, :2]
        w_hover = mats[3][0]
        (alpha, k_f, aero_on, kd, kz, kh) = veh[0], veh[1], veh[2] > 0, veh[3], veh[4], veh[5]
        cD, f_ext, tau_ext = veh[6:9], veh[9:12], veh[12:15]
        airborne, z_takeoff, floor, bound, dt = veh[15] > 0, veh[16], veh[17], veh[18], veh[19]
        n_sub, delay, K = int(veh[20]), int(veh[21]), int(veh[22])
        X, V, A, YAW, OM, OMD = ref[:, 0:3], ref[:, 3:6], ref[:, 6:9], ref[:, 9], ref[:, 10:13], ref[:, 13:16]
        has_nx, has_nv, has_nR, has_nw, has_mn = veh[23] > 0, veh[24] > 0, veh[25] > 0, veh[26] > 0, veh[27] > 0
        has_wind = veh[28] > 0
        NX, NV, NW, MN = noise[:, 0:3], noise[:, 3:6], noise[:, 15:18], noise[:, 18:22]
        integral, w = state[0:3], state[3:7]
        n_hist = int(state[7])
        POS, VEL, QUAT, ROT, RATE, WROT = L[:, 0:3], L[:, 3:6], L[:, 6:10], L[:, 10:19], L[:, 19:22], L[:, 22:26]
        RD, THR, MOM, TCMD, WCMD, ER, EW, SAT, AER = (L[:, 26:35], L[:, 35], L[:, 36:39], L[:, 39:43], L[:, 43:47],
                                                      L[:, 47:50], L[:, 50:53], L[:, 53], L[:, 54:57])
        R9 = np.empty(9)
        q4 = np.empty(4)
        R = np.empty((3, 3))
        Rm = np.empty((3, 3))
        xm, vm, wm = np.empty(3), np.empty(3), np.empty(3)
        fb, F, Fb, Mb, zero3 = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.zeros(3)
        Rd, RtRd = np.empty((3, 3)), np.empty((3, 3))
        b1, b2, b3 = np.empty(3), np.empty(3), np.empty(3)
        eR, ew, wd, Mo, u = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(4)
        wcmd = np.empty(4)
        reason, n_done, k, err = 0, K, 0, 0.0
        for k in range(K):
            if warn[2 * w_bctrl + 1]:
                reason, n_done = 1, k
                break
            if warn[2 * w_bqpos + 1] or warn[2 * w_bqvel + 1] or warn[2 * w_bqacc + 1]:
                reason, n_done = 2, k
                break
            for i in range(4):
                q4[i] = qpos[3 + i]
            _call2(fn_q2m, R9.ctypes.data, q4.ctypes.data)
            for i in range(3):
                for jj in range(3):
                    R[i, jj] = R9[3 * i + jj]
            for i in range(3):
                POS[k, i], VEL[k, i], RATE[k, i] = qpos[i], qvel[i], qvel[3 + i]
            for i in range(4):
                QUAT[k, i], WROT[k, i] = q4[i], w[i]
            for i in range(9):
                ROT[k, i] = R9[i]
            # measurement (noise, then latency)
            for i in range(3):
                xm[i] = qpos[i] + NX[k, i] if has_nx else qpos[i]
                vm[i] = qvel[i] + NV[k, i] if has_nv else qvel[i]
                wm[i] = qvel[3 + i] + NW[k, i] if has_nw else qvel[3 + i]
            if has_nR:
                for i in range(3):
                    for jj in range(3):
                        Rm[i, jj] = (R[i, 0] * noise[k, 6 + jj] + R[i, 1] * noise[k, 9 + jj]
                                     + R[i, 2] * noise[k, 12 + jj])
            else:
                Rm[:, :] = R
            if delay:
                if n_hist < delay + 1:
                    row = n_hist
                    n_hist += 1
                else:
                    for r in range(delay):
                        hist[r, :] = hist[r + 1, :]
                    row = delay
                hist[row, 0:3], hist[row, 3:6], hist[row, 15:18] = xm, vm, wm
                for i in range(3):
                    for jj in range(3):
                        hist[row, 6 + 3 * i + jj] = Rm[i, jj]
                xm[:], vm[:], wm[:] = hist[0, 0:3], hist[0, 3:6], hist[0, 15:18]
                for i in range(3):
                    for jj in range(3):
                        Rm[i, jj] = hist[0, 6 + 3 * i + jj]
            # the geometric controller (GeometricController.control)
            for i in range(3):
                e = xm[i] - X[k, i]
                fb[i] = k_x[i] * e + k_v[i] * (vm[i] - V[k, i])
                if integral_on:
                    integral[i] = min(max(integral[i] + dt * e, -ilim), ilim)
            if integral_on:
                for i in range(3):
                    fb[i] = fb[i] + k_i[i] * integral[i]
            n_fb = math.sqrt(fb[0] * fb[0] + fb[1] * fb[1] + fb[2] * fb[2])
            if n_fb > fb_max:
                s = fb_max / n_fb
                for i in range(3):
                    fb[i] *= s
            for i in range(3):
                F[i] = m * A[k, i] - fb[i]
            F[2] += m * g
            if dc_on:
                _aero(dc_kd, dc_kz, dc_kh, dc_cD, Rm, V[k], zero3, zero3, w_hover, rxy, Fb, Mb)
                for i in range(3):
                    F[i] -= Rm[i, 0] * Fb[0] + Rm[i, 1] * Fb[1] + Rm[i, 2] * Fb[2]
            if F[2] < fz_min:
                F[2] = fz_min
            fh, lim = math.hypot(F[0], F[1]), tan_tilt * F[2]
            if fh > lim:
                F[0] *= lim / fh
                F[1] *= lim / fh
            nF = math.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2])
            for i in range(3):
                b3[i] = F[i] / nF
            c0, c1 = math.cos(YAW[k]), math.sin(YAW[k])
            b2[0], b2[1], b2[2] = -b3[2] * c1, b3[2] * c0, b3[0] * c1 - b3[1] * c0  # b3 x (c0, c1, 0)
            n2 = math.sqrt(b2[0] * b2[0] + b2[1] * b2[1] + b2[2] * b2[2])
            for i in range(3):
                b2[i] /= n2
            b1[0] = b2[1] * b3[2] - b2[2] * b3[1]
            b1[1] = b2[2] * b3[0] - b2[0] * b3[2]
            b1[2] = b2[0] * b3[1] - b2[1] * b3[0]
            for i in range(3):
                Rd[i, 0], Rd[i, 1], Rd[i, 2] = b1[i], b2[i], b3[i]
            f = F[0] * Rm[0, 2] + F[1] * Rm[1, 2] + F[2] * Rm[2, 2]
            for i in range(3):
                for jj in range(3):
                    RtRd[i, jj] = Rm[0, i] * Rd[0, jj] + Rm[1, i] * Rd[1, jj] + Rm[2, i] * Rd[2, jj]
            # e_R = vee(RtRd^T): S = RtRd^T, 0.5 (S21 - S12, S02 - S20, S10 - S01)
            eR[0] = 0.5 * (RtRd[1, 2] - RtRd[2, 1])
            eR[1] = 0.5 * (RtRd[2, 0] - RtRd[0, 2])
            eR[2] = 0.5 * (RtRd[0, 1] - RtRd[1, 0])
            for i in range(3):
                wd[i] = RtRd[i, 0] * OM[k, 0] + RtRd[i, 1] * OM[k, 1] + RtRd[i, 2] * OM[k, 2]
                ew[i] = wm[i] - wd[i]
            Jw0, Jw1, Jw2 = J[0] * wm[0], J[1] * wm[1], J[2] * wm[2]
            cx0 = wm[1] * Jw2 - wm[2] * Jw1
            cx1 = wm[2] * Jw0 - wm[0] * Jw2
            cx2 = wm[0] * Jw1 - wm[1] * Jw0
            cw0 = wm[1] * wd[2] - wm[2] * wd[1]
            cw1 = wm[2] * wd[0] - wm[0] * wd[2]
            cw2 = wm[0] * wd[1] - wm[1] * wd[0]
            cx = (cx0, cx1, cx2)
            cw = (cw0, cw1, cw2)
            for i in range(3):
                rod = RtRd[i, 0] * OMD[k, 0] + RtRd[i, 1] * OMD[k, 1] + RtRd[i, 2] * OMD[k, 2]
                Mo[i] = -k_R[i] * eR[i] - k_w[i] * ew[i] + cx[i] - J[i] * (cw[i] - rod)
            sat = _allocate(f, Mo, Minv, mixer, u_lo, u_hi, u)
            if sat:
                f = mixer[0, 0] * u[0] + mixer[0, 1] * u[1] + mixer[0, 2] * u[2] + mixer[0, 3] * u[3]
                for i in range(3):
                    Mo[i] = (mixer[i + 1, 0] * u[0] + mixer[i + 1, 1] * u[1] + mixer[i + 1, 2] * u[2]
                             + mixer[i + 1, 3] * u[3])
            for i in range(4):  # GeometricController.rotor_commands
                wdes = math.sqrt(u[i] * inv_kf)
                if lead == lead:  # not NaN: the lag compensation is on
                    wdes = w[i] + lead * (wdes - w[i])
                wcmd[i] = min(max(wdes, w_min), w_max)
            if aero_on:  # the air's wrench on the true state, held over the control period
                if has_wind:
                    _aero(kd, kz, kh, cD, R, qvel[0:3], qvel[3:6], wind[k], w, rxy, Fb, Mb)
                else:
                    _aero(kd, kz, kh, cD, R, qvel[0:3], qvel[3:6], zero3, w, rxy, Fb, Mb)
                for i in range(3):
                    Fw = R[i, 0] * Fb[0] + R[i, 1] * Fb[1] + R[i, 2] * Fb[2]
                    xfrc[i] = f_ext[i] + Fw
                    xfrc[3 + i] = tau_ext[i] + (R[i, 0] * Mb[0] + R[i, 1] * Mb[1] + R[i, 2] * Mb[2])
                    AER[k, i] = Fw
            for i in range(3):
                for jj in range(3):
                    RD[k, 3 * i + jj] = Rd[i, jj]
                MOM[k, i], ER[k, i], EW[k, i] = Mo[i], eR[i], ew[i]
            THR[k] = f
            for i in range(4):
                TCMD[k, i], WCMD[k, i] = u[i], wcmd[i]
            SAT[k] = 1.0 if sat else 0.0
            # crash checks on this sample's state (Simulator._crash_check)
            dx, dy, dz = qpos[0] - X[k, 0], qpos[1] - X[k, 1], qpos[2] - X[k, 2]
            err = math.sqrt(dx * dx + dy * dy + dz * dz)
            if ncon[0] and airborne:
                reason = 3
            elif qpos[2] < floor:
                reason = 4
            elif err > bound:
                reason = 5
            airborne = airborne or qpos[2] > z_takeoff
            if reason:
                n_done = k + 1
                break
            if k == K - 1:
                break
            for _ in range(n_sub):
                for i in range(4):
                    w[i] = wcmd[i] + (w[i] - wcmd[i]) * alpha
                    wa = max(w[i] + MN[k, i], 0.0) if has_mn else w[i]
                    ctrl[act[i]] = k_f * wa * wa
                _call2(fn_step, mptr, dptr)
        state[7] = n_hist
        state[8] = 1.0 if airborne else 0.0
        out[0], out[1], out[2], out[3] = n_done, k, reason, err

    @njit
    def linear_filter(Ad, Lq, c, x, Z, ys):
        """ys[k] = c . x_k, x_{k+1} = Ad x_k + Lq Z[k] for k < len(Z); x (n,) is updated in place to
        the state after the last step (the Dryden shaping filters of quad_sim.physics.WindProcess)."""
        n = x.shape[0]
        xn = np.empty(n)
        for k in range(Z.shape[0]):
            acc = 0.0
            for i in range(n):
                acc += c[i] * x[i]
            ys[k] = acc
            for i in range(n):
                s1 = 0.0
                s2 = 0.0
                for j in range(n):
                    s1 += Ad[i, j] * x[j]
                    s2 += Lq[i, j] * Z[k, j]
                xn[i] = s1 + s2
            for i in range(n):
                x[i] = xn[i]

    @njit
    def _cross(a0, a1, a2, b0, b1, b2):
        return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0

    @njit
    def _unit_jet3(F, F1, F2, u, u1, u2):
        """quad_sim.flatness._unit_jet for one sample (3-vectors in, written to u, u1, u2)."""
        n = math.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2])
        for i in range(3):
            u[i] = F[i] / n
        n1 = u[0] * F1[0] + u[1] * F1[1] + u[2] * F1[2]
        for i in range(3):
            u1[i] = (F1[i] - n1 * u[i]) / n
        n2 = (u1[0] * F1[0] + u1[1] * F1[1] + u1[2] * F1[2]) + (u[0] * F2[0] + u[1] * F2[1] + u[2] * F2[2])
        for i in range(3):
            u2[i] = (F2[i] - n2 * u[i] - 2.0 * n1 * u1[i]) / n

    @njit
    def _vee_rt(R, k, Q, S, out):
        """out[k] = vee(R[k]^T Q) (S: scratch)."""
        for r in range(3):
            for c in range(3):
                S[r, c] = R[k, 0, r] * Q[0, c] + R[k, 1, r] * Q[1, c] + R[k, 2, r] * Q[2, c]
        out[k, 0] = 0.5 * (S[2, 1] - S[1, 2])
        out[k, 1] = 0.5 * (S[0, 2] - S[2, 0])
        out[k, 2] = 0.5 * (S[1, 0] - S[0, 1])

    @njit
    def flat_state(a, j, s, yaw, yd, ydd, mass, g, J, R, W, WD, thrust, M, F):
        """quad_sim.flatness.flat_to_state for N samples (its formulas, per sample): inputs a, j, s
        (N, 3), yaw, yd, ydd (N,); J (3, 3); outputs R (N, 3, 3), W, WD, M, F (N, 3), thrust (N,)."""
        Fv, F1, F2 = np.empty(3), np.empty(3), np.empty(3)
        b3, b31, b32 = np.empty(3), np.empty(3), np.empty(3)
        w, w1, w2 = np.empty(3), np.empty(3), np.empty(3)
        b2, b21, b22 = np.empty(3), np.empty(3), np.empty(3)
        R1, R2 = np.empty((3, 3)), np.empty((3, 3))
        S, Jw = np.empty((3, 3)), np.empty(3)
        for k in range(a.shape[0]):
            for i in range(3):
                Fv[i] = mass * (a[k, i] + g * (1.0 if i == 2 else 0.0))
                F1[i] = mass * j[k, i]
                F2[i] = mass * s[k, i]
                F[k, i] = Fv[i]
            _unit_jet3(Fv, F1, F2, b3, b31, b32)
            c0, c1 = math.cos(yaw[k]), math.sin(yaw[k])
            # heading jet: c = (c0, c1, 0), c' = yd (-c1, c0, 0), c'' = ydd (-c1, c0, 0) - yd^2 c
            p0, p1 = -c1, c0
            d0, d1 = yd[k] * p0, yd[k] * p1
            e0, e1 = ydd[k] * p0 - yd[k] * yd[k] * c0, ydd[k] * p1 - yd[k] * yd[k] * c1
            x = _cross(b3[0], b3[1], b3[2], c0, c1, 0.0)
            w[0], w[1], w[2] = x
            xa = _cross(b31[0], b31[1], b31[2], c0, c1, 0.0)
            xb = _cross(b3[0], b3[1], b3[2], d0, d1, 0.0)
            for i in range(3):
                w1[i] = xa[i] + xb[i]
            xa = _cross(b32[0], b32[1], b32[2], c0, c1, 0.0)
            xb = _cross(b31[0], b31[1], b31[2], d0, d1, 0.0)
            xc = _cross(b3[0], b3[1], b3[2], e0, e1, 0.0)
            for i in range(3):
                w2[i] = xa[i] + 2.0 * xb[i] + xc[i]
            _unit_jet3(w, w1, w2, b2, b21, b22)
            b1 = _cross(b2[0], b2[1], b2[2], b3[0], b3[1], b3[2])
            xa = _cross(b21[0], b21[1], b21[2], b3[0], b3[1], b3[2])
            xb = _cross(b2[0], b2[1], b2[2], b31[0], b31[1], b31[2])
            b11 = (xa[0] + xb[0], xa[1] + xb[1], xa[2] + xb[2])
            xa = _cross(b22[0], b22[1], b22[2], b3[0], b3[1], b3[2])
            xb = _cross(b21[0], b21[1], b21[2], b31[0], b31[1], b31[2])
            xc = _cross(b2[0], b2[1], b2[2], b32[0], b32[1], b32[2])
            b12 = (xa[0] + 2.0 * xb[0] + xc[0], xa[1] + 2.0 * xb[1] + xc[1], xa[2] + 2.0 * xb[2] + xc[2])
            for i in range(3):
                R[k, i, 0], R[k, i, 1], R[k, i, 2] = b1[i], b2[i], b3[i]
                R1[i, 0], R1[i, 1], R1[i, 2] = b11[i], b21[i], b31[i]
                R2[i, 0], R2[i, 1], R2[i, 2] = b12[i], b22[i], b32[i]
            # omega = vee(R^T R1), omega_dot = vee(R^T R2); vee(S) = 0.5 (S21 - S12, S02 - S20, S10 - S01)
            _vee_rt(R, k, R1, S, W)
            _vee_rt(R, k, R2, S, WD)
            for i in range(3):
                Jw[i] = W[k, 0] * J[i, 0] + W[k, 1] * J[i, 1] + W[k, 2] * J[i, 2]
            cx = _cross(W[k, 0], W[k, 1], W[k, 2], Jw[0], Jw[1], Jw[2])
            for i in range(3):
                M[k, i] = (WD[k, 0] * J[i, 0] + WD[k, 1] * J[i, 1] + WD[k, 2] * J[i, 2]) + cx[i]
            thrust[k] = Fv[0] * R[k, 0, 2] + Fv[1] * R[k, 1, 2] + Fv[2] * R[k, 2, 2]

    @njit
    def hermite_resample(t, Y, dY, hermite, tq, out):
        """quad_sim.reference._hermite / _linear for all columns of Y (N, C) at once: column c is
        cubic Hermite with slopes dY[:, c] where hermite[c], else linear; out (M, C)."""
        N, C = Y.shape
        for m in range(tq.shape[0]):
            i = np.searchsorted(t, tq[m], side="right") - 1
            i = min(max(i, 0), N - 2)
            h = t[i + 1] - t[i]
            s = (tq[m] - t[i]) / h
            sl = (tq[m] - t[i]) / (t[i + 1] - t[i])
            s2 = s * s
            s3 = s * s * s
            a0, a1, a2, a3 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
            for c in range(C):
                if hermite[c]:
                    out[m, c] = a0 * Y[i, c] + a1 * h * dY[i, c] + a2 * Y[i + 1, c] + a3 * h * dY[i + 1, c]
                else:
                    out[m, c] = (1 - sl) * Y[i, c] + sl * Y[i + 1, c]

    @njit
    def _fly_range(lo, hi, fns, addr, act, wn, C, G, mats, veh, ref, noise, wind, hist, state, L, out):
        for j in range(lo, hi):
            _fly_one(fns, addr[j], act[j], wn, C, G, mats, veh[j], ref[j], noise[j], wind[j], hist[j], state[j],
                     L[j], out[j])


#: Columns of the packed log (``L`` of the kernel), in order, with their per-sample shapes.
LOG_COLUMNS = (("position", (3,)), ("velocity", (3,)), ("quat_wxyz", (4,)), ("rotation", (3, 3)),
               ("body_rates", (3,)), ("rotor_speed", (4,)), ("desired_rotation", (3, 3)), ("thrust", ()),
               ("moment", (3,)), ("rotor_thrust_cmd", (4,)), ("rotor_speed_cmd", (4,)), ("e_R", (3,)),
               ("e_omega", (3,)), ("saturated", ()), ("aero_force", (3,)))
LOG_WIDTH = sum(math.prod(shape) for _, shape in LOG_COLUMNS)  # 57


def _controller_pack(controller):
    """(C, G, mats) of a GeometricController: its scalars, per-axis gains and matrices."""
    c, p = controller.config, controller.params
    dc = c.drag_compensation
    lead = float("nan") if controller._lead is None else controller._lead
    C = np.array([controller.m, controller.g, c.integral_limit, controller._fb_max, controller._fz_min,
                  controller._tan_tilt, lead, controller._inv_kf, controller._w_min, controller._w_max,
                  controller.u_min, controller.u_max, float(controller._integral_on), float(dc is not None),
                  0.0 if dc is None else dc.k_d, 0.0 if dc is None else dc.k_z, 0.0 if dc is None else dc.k_h,
                  *((0.0, 0.0, 0.0) if dc is None else dc.c_D)])
    J = np.asarray(controller.J, dtype=float)
    if np.abs(J - np.diag(np.diag(J))).max() > 0:
        raise ValueError("the compiled loop needs a diagonal inertia (principal axes)")
    G = np.array([controller.k_x, controller.k_v, controller.k_R, controller.k_omega, controller.k_i, np.diag(J)])
    mats = np.zeros((4, 4, 4))
    mats[0], mats[1] = controller._mixer_inv, controller._mixer
    mats[2][:, :2] = np.asarray(p.rotor_xy, dtype=float)
    mats[3][0] = controller._w_hover
    return C, G, mats


def fly_logs(sims, preps, controller, threads: int = 1) -> list:
    """:func:`fly_many`, each flight closed by its simulator (``Simulator._finish``): the logs."""
    if not sims:
        return []
    return [s._finish(p, L, saturated, n_done, k, reason, p.wind, aero_log)
            for s, p, (L, saturated, n_done, k, reason, aero_log) in zip(sims, preps,
                                                                        fly_many(sims, preps, controller, threads))]


def fly_many(sims, preps, controller, threads: int = 1):
    """Fly ``sims[j]`` along ``preps[j]`` (``Simulator._prepare``'s) with the compiled loop, the
    vehicles split over ``threads`` threads; returns, per vehicle, ``(L, saturated, n_done, k,
    reason, aero_log)`` as ``Simulator._finish`` takes them and updates each simulator's state
    (rotor speeds, controller integral, latency history, airborne flag)."""
    n = len(sims)
    fns = np.array(_functions(), dtype=np.uint64)
    off_ncon, off_warn = data_offsets()
    Wn = mujoco.mjtWarning
    wn = np.array([int(Wn.mjWARN_BADQPOS), int(Wn.mjWARN_BADQVEL), int(Wn.mjWARN_BADQACC), int(Wn.mjWARN_BADCTRL)],
                  dtype=np.int64)
    C, G, mats = _controller_pack(controller)
    Km = max(p.K for p in preps)
    delay = sims[0].disturbance.latency_steps
    addr = np.zeros((n, 8), dtype=np.uint64)
    act = np.zeros((n, 4), dtype=np.int64)
    veh = np.zeros((n, 29))
    ref = np.zeros((n, Km, 16))
    noise = np.zeros((n, Km, 22))
    wind = np.zeros((n, Km, 3))
    hist = np.zeros((n, delay + 1, 18))
    state = np.zeros((n, 9))
    L = np.zeros((n, Km, LOG_WIDTH))
    out = np.zeros((n, 4))
    for j, (s, p) in enumerate(zip(sims, preps)):
        sim, d, sp = s.sim, s.data, s.sim.params
        a, b = sim.qpos_adr, sim.qvel_adr
        addr[j] = (sim.model._address, d._address, d.qpos.ctypes.data + 8 * a, d.qvel.ctypes.data + 8 * b,
                   d.ctrl.ctypes.data, d.xfrc_applied.ctypes.data + 48 * sim.body_id, d._address + off_ncon,
                   d._address + off_warn)
        act[j] = np.asarray(sim.actuator_ids, dtype=np.int64)
        aero, dist = s._aero, s.disturbance
        veh[j, 0] = math.exp(-sim.timestep / (sp.tau_motor * s.draw["motor_tau"]))
        veh[j, 1] = sp.k_f * s.draw["thrust"]
        if aero is not None:
            veh[j, 2:9] = (1.0, aero.k_d, aero.k_z, aero.k_h, *aero.c_D)
        veh[j, 9:12], veh[j, 12:15] = dist.wind_force, dist.wind_torque
        veh[j, 15:23] = (float(s._airborne), s._z_takeoff, -s.floor_margin, s.divergence_bound, s.dt_control,
                         s.n_sub, delay, p.K)
        K = p.K
        r = ref[j]
        r[:K, 0:3], r[:K, 3:6], r[:K, 6:9], r[:K, 9] = p.ref.x, p.ref.x_dot, p.ref.x_ddot, p.ref.yaw
        r[:K, 10:13], r[:K, 13:16] = p.ff.omega, p.ff.omega_dot
        for col, arr, flag in ((0, p.n_x, 23), (3, p.n_v, 24), (15, p.n_w, 26), (18, p.motor_n, 27)):
            if arr is not None:
                noise[j, :K, col : col + arr.shape[1]] = arr
                veh[j, flag] = 1.0
        if p.E_R is not None:
            noise[j, :K, 6:15] = p.E_R.reshape(K, 9)  # row-major: column 6 + 3 l + c holds E_R[l, c]
            veh[j, 25] = 1.0
        if p.wind is not None:
            wind[j, :K] = p.wind
            veh[j, 28] = 1.0
        state[j, 0:3], state[j, 3:7] = s.controller.integral, s._w
        state[j, 7] = len(s._history)
        for r_, (x_, v_, R_, w_) in enumerate(s._history):
            hist[j, r_, 0:3], hist[j, r_, 3:6], hist[j, r_, 6:15], hist[j, r_, 15:18] = x_, v_, np.ravel(R_), w_
    args = (fns, addr, act, wn, C, G, mats, veh, ref, noise, wind, hist, state, L, out)
    threads = max(1, min(int(threads), n))
    if threads == 1:
        _fly_range(0, n, *args)
    else:
        bounds = np.linspace(0, n, threads + 1).round().astype(int)
        workers = [threading.Thread(target=_fly_range, args=(int(lo), int(hi)) + args)
                   for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]
        for t in workers:
            t.start()
        for t in workers:
            t.join()
    results = []
    for j, (s, p) in enumerate(zip(sims, preps)):
        K = p.K
        s._w = state[j, 3:7].copy()
        s.controller.integral = state[j, 0:3].copy()
        s._airborne = bool(state[j, 8])
        s._history = [(hist[j, r_, 0:3].copy(), hist[j, r_, 3:6].copy(), hist[j, r_, 6:15].reshape(3, 3).copy(),
                       hist[j, r_, 15:18].copy()) for r_ in range(int(state[j, 7]))]
        cols, c0 = {}, 0
        for name, shape in LOG_COLUMNS:
            width = math.prod(shape)
            block = L[j, :K, c0 : c0 + width]
            cols[name] = block.reshape((K,) + shape) if shape else block[:, 0]
            c0 += width
        sat = cols.pop("saturated") > 0.5
        aero_log = cols.pop("aero_force")
        aero_log = aero_log if s._aero is not None else None
        n_done, k, code, err = int(out[j, 0]), int(out[j, 1]), int(out[j, 2]), float(out[j, 3])
        reason = REASONS[code]
        if code == 5:
            reason = f"divergence: position error {err:.3g} m > {s.divergence_bound} m"
        results.append((cols, sat, n_done, k, reason, aero_log))
    return results
