"""Packaging: one import name (`vislam`), and the README's Python example runs exactly as written."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_outside_the_repository(code: str, tmp_path) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter from a directory with nothing importable in it."""
    return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)


def test_only_vislam_is_importable(tmp_path):
    code = ("import importlib.util as u, vislam\n"
            "print([n for n in ('core', 'filters', 'smoothers', 'bench') if u.find_spec(n)])\n"
            "print(sorted(n for n in vislam.__all__))")
    proc = run_outside_the_repository(code, tmp_path)
    assert proc.returncode == 0, proc.stderr
    generic, public = proc.stdout.splitlines()
    assert generic == "[]"
    for name in ("load", "EKF", "ISAM2Smoother", "NoiseModel", "frames", "metrics"):
        assert repr(name) in public


def test_readme_python_example_runs_as_written(tmp_path):
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert len(blocks) == 1, "the README has one Python example"
    proc = run_outside_the_repository(blocks[0], tmp_path)
    assert proc.returncode == 0, proc.stderr
    ate = float(proc.stdout.split()[-1])
    assert 0.0 < ate < 1.0  # the EKF on the built-in synthetic drive: a few centimetres
