"""``relay-companion run`` against a REAL arduplane SITL binary, when one is available
(``$ARDUPLANE_BIN`` or ``arduplane`` on PATH; skipped with the reason otherwise): it connects
over TCP, tells ArduPilot by its heartbeat and, the plane being on the ground in MANUAL,
waits without commanding."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sim.real_sitl import RealArduPlane, RealSitlConfig, skip_reason
from tests._companion_peer import make_table

pytestmark = pytest.mark.sitl_real


def test_companion_waits_on_a_real_arduplane_on_the_ground(tmp_path):
    why = skip_reason()
    if why is not None:
        pytest.skip(why)
    table = make_table(tmp_path / "o.table")
    log = tmp_path / "ticks.jsonl"
    with RealArduPlane(RealSitlConfig(instance=41, speedup=5.0)) as ap:
        proc = subprocess.run(
            [sys.executable, "-m", "companion.cli", "run", "--table", str(table),
             "--mavlink", ap.url, "--uav-id", "uav1", "--max-ticks", "6",
             "--wait-autopilot", "60", "--log", str(log), "--guidance", "lvfg"],
            capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        summary = json.loads(proc.stderr.strip().splitlines()[-1])
        assert summary["state"] == "waiting"
        lines = [json.loads(x) for x in log.read_text().splitlines()]
        assert all(x["state"] in ("waiting", "starting") for x in lines)
        assert all("sent" not in x for x in lines)
        # ArduPilot told by its heartbeat: its modes decoded by name in the reasons
        assert any("MANUAL" in " ".join(x["reasons"]) or "INITIALISING" in " ".join(
            x["reasons"]) for x in lines)
        assert "unsupported_autopilot" not in summary["mavlink"]
