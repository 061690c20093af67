"""se3gym.perf: the allocator and OpenMP settings the se3gym command applies at start."""
import os
import platform
import subprocess
import sys

import pytest

from se3gym import perf


def test_tune_allocator_applies_on_glibc_and_is_idempotent():
    first = perf.tune_allocator()
    assert first == (platform.system() == "Linux" and platform.libc_ver()[0] == "glibc")
    assert perf.tune_allocator() == first and perf.allocator_tuned() == first


@pytest.mark.parametrize("value, tuned", [("0", False), ("1", True)])
def test_the_environment_switch(value, tuned):
    if platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt is glibc's")
    code = "from se3gym import perf; print(perf.tune_from_env(), perf.allocator_tuned())"
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, perf.ENV: value},
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == [str(tuned), str(tuned)]


def test_negative_thresholds_are_refused():
    code = "from se3gym import perf; perf.tune_allocator(-1, 0)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode != 0 and "thresholds must be >= 0" in res.stderr


def _clean_env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    return {**env, **extra}


@pytest.mark.parametrize("value, expect", [("1", str(perf.SPIN_COUNT)), ("0", "None")])
def test_openmp_spin_is_set_before_torch_and_can_be_switched_off(value, expect):
    code = ("from se3gym import perf; perf.tune_from_env(); import torch, os; "
            "print(os.environ.get('GOMP_SPINCOUNT'))")
    out = subprocess.run([sys.executable, "-c", code], env=_clean_env(**{perf.ENV_OPENMP: value}),
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == [expect]


def test_openmp_spin_leaves_the_users_choice_and_a_loaded_torch_alone():
    code = "from se3gym import perf; print(perf.tune_openmp(), __import__('os').environ['GOMP_SPINCOUNT'])"
    out = subprocess.run([sys.executable, "-c", code], env=_clean_env(GOMP_SPINCOUNT="77"),
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "77"]
    code = "import torch; from se3gym import perf; print(perf.tune_openmp())"
    out = subprocess.run([sys.executable, "-c", code], env=_clean_env(), capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False"]
    with pytest.raises(ValueError, match="spin_count"):
        perf.tune_openmp(-5)
