"""The package is installable: a wheel built by maturin, installed into a
fresh virtual environment outside the checkout, trains and evaluates with
the configs it carries (no `configs/` of a checkout in sight).

The fresh venv reuses the test environment's installed dependencies
(torch, stable-baselines3, ...) through a path file instead of downloading
them again; the wheel itself is installed with ``--no-deps``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> str:
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p.stdout + p.stderr


def test_wheel_installs_and_runs_outside_the_checkout(tmp_path: Path) -> None:
    maturin = shutil.which("maturin", path=str(Path(sys.executable).parent)) or shutil.which("maturin")
    if maturin is None:
        pytest.skip("maturin is not installed (make setup installs it)")
    wheels = tmp_path / "wheels"
    run([maturin, "build", "--release", "--quiet", "--out", str(wheels)], cwd=ROOT)
    (wheel,) = wheels.glob("coral-*.whl")

    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp_path)
    py = venv / "bin" / "python"
    site = Path(run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp_path).strip())
    # The test environment's packages, behind the venv's own (a plain path
    # line: the checkout's editable-install hooks in there are not run).
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", "--target", str(site),
         str(wheel)], cwd=tmp_path)

    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["OMP_NUM_THREADS"] = "1"
    where = run([str(py), "-c", "import coral, coral.config as c; print(coral.__file__); print(c.DEFAULT_CONFIG)"],
                cwd=tmp_path, env=env).split()
    assert all(Path(p).is_relative_to(venv) for p in where), where
    assert Path(where[1]).is_file(), "the paper config ships inside the package"

    coral = [str(py), "-m", "coral.cli"]
    run(coral + ["train", "--steps", "1024", "--envs", "8", "--out", "run", "--quiet",
                 "--set", "ppo.n_steps=1024"], cwd=tmp_path, env=env)
    assert json.loads((tmp_path / "run" / "run.json").read_text())["total_steps"] == 1024
    run(coral + ["eval", "--model", "run", "--n", "2", "--envs", "2", "--out", "eval", "--quiet"], cwd=tmp_path,
        env=env)
    summary = next((tmp_path / "eval").rglob("summary.json"))
    assert json.loads(summary.read_text())
