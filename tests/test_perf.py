"""se3gym.perf: the allocator setting the se3gym command applies at start."""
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
