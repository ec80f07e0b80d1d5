"""Every `companion` module imports with only the board's dependencies.

A fresh interpreter gets a ``sys.meta_path`` finder that refuses the ground and sim side
(shapely, sklearn, matplotlib, jsbsim, dask, ..., and our own gcs_bridge and sim packages),
then imports every module ``pkgutil.walk_packages`` finds under ``companion``. It fails if a
module cannot be imported that way, if anything even *tried* to import a refused package
(a guarded ``try: import shapely`` counts), or if a third-party package outside the board's
set ended up loaded. The full check in a real board venv is tests/test_board_install_venv.py
(``make board-check``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

from tests.conftest import ROOT

REFUSED = [
    "shapely", "sklearn", "matplotlib", "jsbsim", "dask", "distributed", "mavsdk", "tqdm",
    "numba", "gcs_bridge", "sim",
]
# Top-level third-party modules the board install brings (base deps and their deps).
# (swig_runtime_data5 is the pseudo-module casadi's SWIG wrapper registers.)
BOARD = ["numpy", "scipy", "casadi", "pymavlink", "zenoh", "fastcrc", "lxml", "serial",
         "companion", "swig_runtime_data5"]

PROBE = textwrap.dedent(
    """
    import importlib, json, pkgutil, sys, traceback
    REFUSED = set(json.loads(sys.argv[1]))
    BOARD = set(json.loads(sys.argv[2]))
    attempts = []

    class Refuse:
        def find_spec(self, name, path=None, target=None):
            top = name.partition(".")[0]
            if top in REFUSED:
                attempts.append((name, current[0]))
                raise ModuleNotFoundError(f"refused on the board: {name}", name=name)
            return None

    sys.meta_path.insert(0, Refuse())
    current = ["companion"]
    import companion
    failed, found = {}, []
    for info in pkgutil.walk_packages(companion.__path__, "companion."):
        found.append(info.name)
        current[0] = info.name
        try:
            importlib.import_module(info.name)
        except BaseException:
            failed[info.name] = traceback.format_exc(limit=3)
    stdlib = set(sys.stdlib_module_names)
    extra = sorted({
        m.partition(".")[0] for m in list(sys.modules)
        if m.partition(".")[0] not in stdlib and not m.startswith("_")
        and m.partition(".")[0] not in BOARD
    })
    print(json.dumps({"found": found, "failed": failed, "attempts": attempts, "extra": extra}))
    """
)


def run_probe() -> dict[str, object]:
    res = subprocess.run(
        [sys.executable, "-c", PROBE, json.dumps(REFUSED), json.dumps(BOARD)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_every_companion_module_imports_with_board_deps_only():
    out = run_probe()
    found = out["found"]
    assert isinstance(found, list)
    # The walk really covered the tree (the commands and the deploy package too).
    for must in ("companion.params", "companion.watchdog", "companion.deploy",
                 "companion.commands.install_service_cmd", "companion.cli"):
        assert must in found, f"{must} not found by walk_packages: {found}"
    assert out["failed"] == {}, "\n".join(f"{k}:\n{v}" for k, v in out["failed"].items())  # type: ignore[union-attr]
    assert out["attempts"] == [], f"tried to import refused packages: {out['attempts']}"
    assert out["extra"] == [], f"non-board third-party modules loaded: {out['extra']}"


def test_the_blocker_really_refuses(tmp_path):
    """The probe must catch a companion module that pulls in a ground package."""
    pkg = tmp_path / "companion"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "bad.py").write_text("try:\n    import shapely\nexcept ImportError:\n    pass\n")
    (pkg / "worse.py").write_text("import sklearn\n")
    res = subprocess.run(
        [sys.executable, "-c", PROBE, json.dumps(REFUSED), json.dumps(BOARD)],
        cwd=tmp_path, capture_output=True, text=True, timeout=60,
        env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"},
    )
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert ["shapely", "companion.bad"] in out["attempts"]
    assert "companion.worse" in out["failed"] and "refused on the board" in out["failed"]["companion.worse"]


def test_board_dependencies_are_exactly_the_base_install():
    """pyproject's base dependencies are the board's: no ground/sim package among them."""
    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = sorted(d.split(">")[0].split("=")[0].split("<")[0].strip().lower() for d in deps)
    # pyserial: pymavlink's serial links (the UART to TELEM2) import it.
    assert names == ["casadi", "eclipse-zenoh", "numpy", "pymavlink", "pyserial", "scipy"]
