"""The README's Python example runs as written (on a smaller batch)."""
import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs():
    text = README.read_text()
    block = re.search(r"## The generator from Python\n\n```python\n(.*?)```", text, re.S)
    assert block, "README lost its Python example"
    scope: dict = {}
    exec(compile(block.group(1).replace("512", "8"), "README.md", "exec"), scope)
    assert scope["poly"].shape == (8,) and scope["poses"].shape == (8, 65, 4, 4)
    assert bool(scope["info"].converged.all()) and scope["info"].polished
    assert scope["prop"].c.shape[0] == 8 and bool(torch.isfinite(scope["prop"].T).all())


def test_ci_runs_exactly_the_readme_test_command():
    """`.ci/run`'s command is the README Quickstart's test line, word for word."""
    text = README.read_text()
    block = re.search(r"Install and run the tests.*?```bash\n(.*?)\n```", text, re.S)
    assert block, "README lost its test command"
    ci = (README.parent / ".ci" / "run").read_text().strip().splitlines()
    assert ci[-1] == block.group(1).strip()
