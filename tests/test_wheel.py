"""The built wheel, installed into a fresh venv, works without the source tree (`make test-dist`).

`make test-dist` builds the sdist and wheel (`python -m build`, `twine check --strict`) and
runs this file with ``ACE_TORCHRL_DIST`` (the folder holding the wheel) and
``ACE_TORCHRL_DEPS_VENV`` (a venv holding the dependencies: the low-end one, with BenchMARL).

The fresh venv (no pip of its own) sees the dependencies' site-packages through a ``.pth`` line instead of a
second multi-GB torch install, and ``pip install --no-index "<wheel>[benchmarl]"
benchmarl==1.5.2`` must then find every requirement of the wheel's own metadata already
satisfied: the ranges in the wheel resolve beside BenchMARL 1.5.2, with nothing downloaded.
Everything then runs from a temporary folder, importing the installed copy.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

DIST = os.environ.get("ACE_TORCHRL_DIST")
DEPS = os.environ.get("ACE_TORCHRL_DEPS_VENV")
ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(
    not (DIST and DEPS), reason="run by `make test-dist` (needs ACE_TORCHRL_DIST and _DEPS_VENV)"
)


def _run(cmd: list[str], cwd: Path, **kwargs) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, **kwargs)
    assert out.returncode == 0, f"{cmd} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out


@pytest.fixture(scope="module")
def venv(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("wheel")
    (wheel,) = sorted((ROOT / DIST).glob("ace_torchrl-*.whl"))
    deps = ROOT / DEPS
    site_deps = next((deps / "lib").glob("python3*/site-packages"))
    venv = work / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=work)
    site = next((venv / "lib").glob("python3*/site-packages"))
    (site / "_ace_deps.pth").write_text(f"{site_deps}\n")
    # the dependencies' pip, run as the fresh venv's (pip --python): the venv holds no pip or
    # setuptools of its own to shadow the dependencies' versions
    pip = [str(deps / "bin" / "python"), "-m", "pip", "--disable-pip-version-check"]
    pip += ["--python", str(venv / "bin" / "python")]
    _run(
        [*pip, "install", "--no-index", "--quiet", f"{wheel}[benchmarl]", "benchmarl==1.5.2"],
        cwd=work,
    )
    return venv


def _python(venv: Path, code: str, cwd: Path) -> str:
    return _run([str(venv / "bin" / "python"), "-c", code], cwd=cwd, timeout=600).stdout


def test_the_installed_copy_is_imported_not_the_source_tree(venv, tmp_path):
    out = _python(venv, "import ace_torchrl; print(ace_torchrl.__file__)", tmp_path)
    assert out.strip().startswith(str(venv)), out


def test_every_public_module_imports(venv, tmp_path):
    code = (
        "import importlib, pkgutil, ace_torchrl\n"
        "names = [m.name for m in pkgutil.walk_packages(ace_torchrl.__path__, 'ace_torchrl.')\n"
        "         if not m.name.rsplit('.', 1)[-1].startswith('_')]\n"
        "for n in names: importlib.import_module(n)\n"
        "print(len(names), ' '.join(names))\n"
    )
    out = _python(venv, code, tmp_path)
    count, names = out.split(" ", 1)
    assert int(count) >= 20
    assert "ace_torchrl.integrations.benchmarl.algorithm" in names
    assert "ace_torchrl.compat" in names


def test_the_wheel_ships_its_data(venv, tmp_path):
    code = (
        "from importlib.resources import files\n"
        "root = files('ace_torchrl')\n"
        "print(root.joinpath('py.typed').is_file(),\n"
        "      root.joinpath('integrations/benchmarl/conf/algorithm/maddpg_ace.yaml').is_file())\n"
    )
    assert _python(venv, code, tmp_path).split() == ["True", "True"]


def test_the_wheel_and_the_sdist_carry_the_license_and_the_sdist_no_tests(venv, tmp_path):
    import tarfile

    code = (
        "import importlib.metadata as md\n"
        "d = md.distribution('ace-torchrl')\n"
        "print(d.metadata['License-Expression'],"
        " any(str(f).endswith('licenses/LICENSE') for f in d.files))\n"
    )
    assert _python(venv, code, tmp_path).split() == ["MIT", "True"]
    (sdist,) = sorted((ROOT / DIST).glob("ace_torchrl-*.tar.gz"))
    with tarfile.open(sdist) as tar:
        names = [name.split("/", 1)[-1] for name in tar.getnames()]
    assert "LICENSE" in names
    # the suite needs the whole repository (examples/, benchmarks/, both conftest.py files)
    assert not [name for name in names if name.startswith("tests/")]


def test_cli_help(venv, tmp_path):
    out = _run([str(venv / "bin" / "ace-torchrl"), "--help"], cwd=tmp_path).stdout
    assert "train" in out


def test_plain_torchrl_example_runs_from_the_wheel(venv, tmp_path):
    script = tmp_path / "components_in_torchrl.py"
    shutil.copy(ROOT / "examples" / "components_in_torchrl.py", script)
    out = _run(
        [str(venv / "bin" / "python"), str(script), "--episodes", "60", "--num-envs", "10"],
        cwd=tmp_path,
        timeout=600,
    ).stdout
    assert "phase 1  screening True" in out
