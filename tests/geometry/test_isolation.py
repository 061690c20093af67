"""se3gym.geometry is pure torch: importing it pulls in no simulator or RL library."""
import subprocess
import sys


def test_geometry_imports_no_heavy_dependencies():
    code = (
        "import sys, se3gym.geometry as G\n"
        "names = ['hat', 'vee', 'exp_so3', 'log_so3', 'exp_se3', 'log_se3', 'ad', 'Ad', 'bracket',\n"
        "         'levi_civita', 'curvature', 'geodesic', 'so3', 'se3', 'metrics']\n"
        "missing = [n for n in names if not hasattr(G, n)]\n"
        "assert not missing, missing\n"
        "assert G.metrics.FAMILIES == ('W0', 'WH', 'WB', 'WC', 'WCB')\n"
        "bad = [m for m in ('mujoco', 'gymnasium', 'stable_baselines3') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"se3gym.geometry imported {out.stdout.strip()}"
