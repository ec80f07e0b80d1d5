"""The board install, for real: a fresh venv, `pip install -c constraints.txt .` (the base
package only, no extras), then check what pip installed and that every companion module
imports there and the board commands run.

It needs PyPI (or pip's cache) for the six board packages and their two dependencies and
takes 30-70 s on the shared 2-core box (mostly unpacking casadi), so it runs under
``make test`` and ``make board-check`` (both set CONVOY_BOARD_CHECK=1) but is skipped by a
bare ``pytest``; the fast meta_path check in test_board_install_isolation.py always runs.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT
from tests.test_board_install_isolation import BOARD, PROBE, REFUSED

pytestmark = pytest.mark.skipif(
    os.environ.get("CONVOY_BOARD_CHECK") != "1",
    reason="real board venv (30-70 s, needs PyPI/pip cache): run by `make board-check`",
)

GROUND_AND_SIM = {
    "shapely", "scikit-learn", "matplotlib", "jsbsim", "dask", "distributed", "mavsdk", "tqdm",
    "numba", "llvmlite", "playwright", "hypothesis", "pytest",
}
ALLOWED = {
    "convoy-relay", "numpy", "scipy", "casadi", "pymavlink", "eclipse-zenoh", "fastcrc",
    "lxml", "pyserial", "pip", "setuptools",
}


def _copy_sources(dst: Path) -> Path:
    """The package sources only (not .venv, build/ or egg-info), so pip builds a clean wheel."""
    src = dst / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for pkg in ("companion", "gcs_bridge", "sim"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=ignore)
    return src


@pytest.fixture(scope="module")
def board_venv(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("board")
    src = _copy_sources(base)
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PYTHON"))}
    res = subprocess.run(
        [str(venv / "bin/pip"), "install", "-q", "--disable-pip-version-check",
         "-c", str(ROOT / "constraints.txt"), str(src)],
        capture_output=True, text=True, timeout=600, env=env, cwd=base,
    )
    assert res.returncode == 0, f"board install failed:\n{res.stdout}\n{res.stderr}"
    return venv


def test_pip_list_has_board_deps_only(board_venv):
    res = subprocess.run([str(board_venv / "bin/pip"), "list", "--format=json"],
                         capture_output=True, text=True, timeout=120, check=True)
    names = {d["name"].lower().replace("_", "-") for d in json.loads(res.stdout)}
    assert not names & GROUND_AND_SIM, f"ground/sim packages in the board venv: {names & GROUND_AND_SIM}"
    assert {"numpy", "scipy", "casadi", "pymavlink", "eclipse-zenoh", "pyserial",
            "convoy-relay"} <= names
    assert names <= ALLOWED, f"unexpected packages in the board venv: {sorted(names - ALLOWED)}"


def test_every_companion_module_imports_in_the_board_venv(board_venv, tmp_path):
    res = subprocess.run(
        [str(board_venv / "bin/python"), "-I", "-c", PROBE, json.dumps(REFUSED), json.dumps(BOARD)],
        capture_output=True, text=True, timeout=180, cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert "companion.watchdog" in out["found"] and str(ROOT) not in res.stdout
    assert out["failed"] == {}, out["failed"]
    assert out["attempts"] == [] and out["extra"] == []
    where = subprocess.run(
        [str(board_venv / "bin/python"), "-I", "-c", "import companion; print(companion.__file__)"],
        capture_output=True, text=True, timeout=60, cwd=tmp_path, check=True,
    ).stdout
    assert where.startswith(str(board_venv)), where  # the installed copy, not the work tree


def test_board_commands_run_from_the_installed_package(board_venv, tmp_path):
    exe = str(board_venv / "bin/relay-companion")
    assert subprocess.run([exe, "--help"], capture_output=True, timeout=60).returncode == 0
    res = subprocess.run(
        [exe, "install-service", "--prefix", str(tmp_path / "stage"),
         "--params", str(ROOT / "params/default.toml")],
        capture_output=True, text=True, timeout=60, cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    unit = (tmp_path / "stage/etc/systemd/system/relay-companion.service").read_text()
    assert f"ExecStart={exe} run " in unit  # the venv's own script, found without PATH
    # gcs_bridge is in the wheel, but its ground deps are not installed: it must say so.
    gcs = subprocess.run([str(board_venv / "bin/python"), "-I", "-c", "import shapely"],
                         capture_output=True, timeout=60)
    assert gcs.returncode != 0
