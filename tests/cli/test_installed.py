"""Heavy tier: the package as a user installs it. A wheel built from the sources, installed (not
editable) into a fresh virtual environment, runs ``mpchgg`` from a folder outside the clone: the
help of train, reproduce and demo, the shipped planners, and a smoke study on a point task, with
nothing imported from the source tree."""

from __future__ import annotations

import glob
import json
import os
import shutil
import site
import subprocess
import sys
import venv
from pathlib import Path

import pytest

pytestmark = pytest.mark.heavy

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the fresh venv's python, its mpchgg, a working folder outside the clone)."""
    tmp = tmp_path_factory.mktemp("installed")
    src = tmp / "src"  # a copy: building in the clone would leave build/ and egg-info behind
    shutil.copytree(ROOT / "mpchgg_jax", src / "mpchgg_jax", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp / "dist"), str(src)],
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stdout + build.stderr
    (wheel,) = glob.glob(str(tmp / "dist" / "mpchgg_jax-*.whl"))
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    # The dependencies come from this interpreter's environment (a path line in a .pth file adds
    # the folder only: its own .pth files, this clone's editable install among them, are not read).
    inner = subprocess.run([str(py), "-c", "import site; print(site.getsitepackages()[0])"], capture_output=True,
                           text=True, check=True).stdout.strip()
    Path(inner, "outer_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    done = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", wheel],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    work = tmp / "work"
    work.mkdir()
    return py, env_dir / "bin" / "mpchgg", work


def _run(argv, cwd, timeout=600):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def test_the_installed_package_is_the_wheel_not_the_clone(installed):
    py, _, work = installed
    done = _run([str(py), "-c", "import mpchgg_jax, mpchgg_jax.cli; print(mpchgg_jax.__file__)"], work)
    assert done.returncode == 0, done.stderr
    where = Path(done.stdout.strip()).resolve()
    assert py.parent.parent.resolve() in where.parents, where  # inside the fresh venv
    assert ROOT.resolve() not in where.parents


@pytest.mark.parametrize("command, words", [("train", "--total-env-steps"), ("reproduce", "--etas"),
                                            ("demo", "--episodes")])
def test_installed_help(installed, command, words):
    _, mpchgg, work = installed
    done = _run([str(mpchgg), command, "--help"], work)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"usage: mpchgg {command}") and words in done.stdout
    assert "Failed to import" not in done.stdout


def test_installed_package_carries_the_shipped_planners(installed):
    """Every shipped planner is in the installed package, whole: its hash verifies on load."""
    py, _, work = installed
    code = ("import json; from mpchgg_jax import planners, checkpoint as c\n"
            "print(json.dumps({t: [str(planners.shipped(t)), c.load_policy(planners.shipped(t)).info['meta']['task'],"
            " planners.provenance(t)['task']] for t in planners.SHIPPED}))")
    done = _run([str(py), "-c", code], work)
    assert done.returncode == 0, done.stderr[-3000:]
    found = json.loads(done.stdout.strip().splitlines()[-1])
    from mpchgg_jax import planners
    assert set(found) == set(planners.SHIPPED) and planners.SHIPPED
    for task, (where, trained, recorded) in found.items():
        assert py.parent.parent.resolve() in Path(where).resolve().parents, where
        assert trained == recorded == task


def test_installed_smoke_study_on_a_point_task(installed):
    """mpchgg reproduce on a point task from the installed package: a planner trained, evaluated,
    reported and archived in the working folder."""
    _, mpchgg, work = installed
    task = "Point:DynamicSquareObstacles"
    done = _run([str(mpchgg), "reproduce", "--task", task, "--preset", "cpu", "--etas", "-4", "--methods", "mpc_hgg",
                 "--episodes", "2", "--runs", "1", "--clock-s", "0.3", "--predictor", "true", "--out", "study",
                 "--train-args=--num-cycles 2 --eval-every 2 --warmup-steps 100 --num-envs 2 --ddpg.hidden 16 16"],
                work, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    results = json.loads((work / "study" / "report" / "results.json").read_text())
    assert {(e["task"], e["method"]) for e in results["entries"]} == {(task, "mpc_hgg")}
    assert (work / "study" / "reproduce.tar.gz").is_file()
    assert (work / "study" / "train" / "Point-DynamicSquareObstacles-eta-4" / "best_policy" / "policy.json").is_file()
