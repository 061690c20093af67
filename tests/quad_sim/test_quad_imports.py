"""quad_sim sits left of finetune/policies: importing it pulls in none of the parts to its right."""
import subprocess
import sys


def test_quad_sim_imports_nothing_to_its_right():
    code = ("import sys, quad_sim, quad_sim.rerun_log, quad_sim.flatness; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('finetune', 'policies', 'gymnasium', "
            "'stable_baselines3') or m.startswith(('se3gym.generator', 'se3gym.envs'))]; print(bad); "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
