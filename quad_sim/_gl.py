"""MuJoCo's OpenGL backend on a machine without a display.

MuJoCo reads ``MUJOCO_GL`` once, when it is first imported. On Linux without a display (no
``DISPLAY`` or ``WAYLAND_DISPLAY``) and with ``MUJOCO_GL`` unset, its default (GLFW) cannot make a
context, so offscreen rendering fails; EGL (Mesa's, or a GPU driver's) renders without one.
"""
from __future__ import annotations

import os
import sys


def choose_headless_gl() -> str | None:
    """Set ``MUJOCO_GL=egl`` when it is unset, the platform is Linux and there is no display;
    returns the value set, or None when nothing was changed (an explicit choice always wins)."""
    if "MUJOCO_GL" in os.environ or not sys.platform.startswith("linux"):
        return None
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    if "mujoco" in sys.modules:  # too late: mujoco has chosen already
        return None
    os.environ["MUJOCO_GL"] = "egl"
    return "egl"


_LLVM_ORDERED = False


def load_llvm_users_first() -> None:
    """Import triton (torch's GPU compiler, shipped with torch's Linux wheels) before the first GL
    context. Mesa's software renderer (llvmpipe, what EGL gives without a GPU) and triton both load
    an LLVM; in the order Mesa then triton, triton's import kills the process with a segmentation
    fault — which ``import torch._dynamo`` does lazily, e.g. when stable-baselines3 builds a policy
    after a frame was rendered. In the order triton then Mesa both work."""
    global _LLVM_ORDERED
    if _LLVM_ORDERED:
        return
    _LLVM_ORDERED = True
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        try:
            import triton  # noqa: F401
        except Exception:  # a broken triton is torch's business, not the renderer's
            pass
