"""Packaging: one import name (`vislam`), and the README's Python example runs exactly as written."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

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
    printed = float(proc.stdout.split()[-1])
    # The same EKF run here gives the same figure, and the example shows vision helping: below the
    # 4-DoF ATE of dead reckoning on that drive.
    import vislam

    ds = vislam.load("synthetic")
    ekf = vislam.EKF(ds.camera, ds.initial_world_T_imu, vislam.NoiseModel(), vislam.EKFConfig(mode="slam"))
    dead = vislam.EKF(ds.camera, ds.initial_world_T_imu, vislam.NoiseModel(), vislam.EKFConfig(mode="deadreckon"))
    for frame in vislam.frames(ds):
        ekf.process(frame)
        dead.process(frame)
    ate = vislam.metrics.ate(ekf.result().world_T_imu, ds.gt_world_T_imu, "4dof")
    assert printed == pytest.approx(ate, rel=1e-6)
    assert ate < vislam.metrics.ate(dead.result().world_T_imu, ds.gt_world_T_imu, "4dof")


def test_the_readme_is_short_and_its_links_and_the_docs_links_resolve():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", doc.read_text()):
            if not re.match(r"[a-z]+://", target):
                assert (doc.parent / target).exists(), f"{doc.name} links to {target}, which does not exist"


def test_every_scoreboard_block_of_the_experiments_holds_a_generated_table():
    text = (ROOT / "docs" / "experiments.md").read_text()
    blocks = re.findall(r"<!-- scoreboard:(\w+) -->\n(.*?)<!-- /scoreboard:\1 -->", text, flags=re.S)
    assert {name for name, _ in blocks} >= {"default", "calibrated", "builtin"}
    for name, body in blocks:
        assert re.search(r"Measured with vislam \S+ \(\w{7}\)", body), f"{name}: no version and commit"
        assert "\n    vislam bench " in body and "\n| dataset |" in body, f"{name}: no command or no table"


def _tour() -> list[str]:
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## A five-minute tour")[1].split("\n## ")[0]
    block = re.search(r"```sh\n(.*?)```", section, flags=re.S).group(1)
    return [line.split("#")[0].strip() for line in block.splitlines() if line.split("#")[0].strip()]


@pytest.mark.slow
def test_the_readmes_tour_runs_as_written(tmp_path):
    """Each command of the tour, in order, in an empty folder: exit 0 (the consistency check's 1 would
    be a failed check, which the tour says passes)."""
    bin_dir = Path(sys.executable).parent
    for command in _tour():
        assert command.startswith("vislam "), command
        argv = [str(bin_dir / "vislam"), *command.split()[1:]]
        proc = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, f"{command}: exit {proc.returncode}\n{proc.stderr[-2000:]}"
