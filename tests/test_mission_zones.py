"""No-fly zones that change during a SITL mission (``relay-sim mission --no-fly-at T:FILE``):
the schedule's parsing and checks, the working copy it replaces, the report's per-file
scoring; the refusals at the command line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.frames import GeoOrigin
from companion.no_fly import load_no_fly
from sim.commands import mission_cmd
from sim.mission_zones import (
    INITIAL,
    ZoneSchedule,
    check_schedule,
    parse_no_fly_at,
    zone_segments,
)
from tests.conftest import ROOT
from tests.test_mission_repeat import parser

ORIGIN = GeoOrigin(51.9, 4.45, 0.0)
FIG8 = ROOT / "params" / "no-fly-case1.toml"


def test_parse_no_fly_at() -> None:
    assert parse_no_fly_at("10:params/x.toml") == (10.0, "params/x.toml")
    assert parse_no_fly_at("2.5:C:/zones.toml") == (2.5, "C:/zones.toml")  # the first ':' splits
    for bad in ("10", "x:f.toml", "-1:f.toml", "10:", "inf:f.toml", "nan:f.toml"):
        with pytest.raises(ValueError, match="expected T:FILE"):
            parse_no_fly_at(bad)


def test_check_schedule(tmp_path: Path) -> None:
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    check_schedule(((5.0, str(FIG8)), (20.0, str(empty))), ORIGIN, 40.0)
    with pytest.raises(ValueError, match="times must increase"):
        check_schedule(((20.0, str(FIG8)), (20.0, str(empty))), ORIGIN, 40.0)
    with pytest.raises(ValueError, match="not before the mission's end"):
        check_schedule(((40.0, str(FIG8)),), ORIGIN, 40.0)
    bad = tmp_path / "bad.toml"
    bad.write_text("[[zone]]\nx_m = 1\ny_m = 1\nradius_m = -3\n")
    with pytest.raises(ValueError, match="radius_m must be in"):
        check_schedule(((5.0, str(bad)),), ORIGIN, 40.0)
    with pytest.raises(ValueError, match="cannot read"):
        check_schedule(((5.0, str(tmp_path / "none.toml")),), ORIGIN, 40.0)


def test_the_schedule_replaces_the_working_copy_and_records_when(tmp_path: Path) -> None:
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    logs = tmp_path / "logs"
    logs.mkdir()
    zs = ZoneSchedule.start(logs, empty, ((8.0, str(FIG8)), (30.0, str(empty))))
    assert zs.published.read_text() == "" and (logs / INITIAL).read_text() == ""
    m0 = os.stat(zs.published).st_mtime_ns
    assert zs.poll(7.9) == []
    said = zs.poll(8.2)
    assert len(said) == 1 and "t=8.2 s: the GCS's zone file is now" in said[0]
    assert zs.published.read_bytes() == FIG8.read_bytes()
    assert os.stat(zs.published).st_mtime_ns > m0  # relay-gcs no-fly sees the change
    assert zs.poll(50.0) and zs.published.read_text() == ""
    assert zs.applied == [(0.0, "logs/no_fly.toml"), (8.2, "logs/no_fly-at-1.toml"),
                          (50.0, "logs/no_fly-at-2.toml")]
    segs = zone_segments(tmp_path, zs.applied, ORIGIN, 60.0)
    assert [(a, b, len(z)) for a, b, z in segs] == [(0.0, 8.2, 0), (8.2, 50.0, 1), (50.0, 60.0, 0)]
    assert segs[1][2] == load_no_fly(FIG8, ORIGIN).zones


def test_the_report_scores_a_zone_only_from_when_it_was_in_force(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from sim.report import no_fly_segments

    empty = tmp_path / "empty.toml"
    empty.write_text("")
    logs = tmp_path / "logs"
    logs.mkdir()
    zs = ZoneSchedule.start(logs, empty, ((10.0, str(FIG8)),))
    zs.poll(10.0)
    (zone,) = load_no_fly(FIG8, ORIGIN).zones
    t = np.arange(0.0, 20.0, 0.5)
    track = np.zeros((2, t.size, 3))
    track[:, :, 0], track[:, :, 1] = zone.centre_x_m + 100.0, zone.centre_y_m
    track[0, t < 10.0, 0] = zone.centre_x_m  # inside before the zone existed: not counted
    track[1, t >= 10.0, 0] = zone.centre_x_m + zone.radius_m + 7.0  # 7 m clear after
    result = SimpleNamespace(t_s=t, fine_xyz_m=track)
    run = SimpleNamespace(config=SimpleNamespace(out_dir=tmp_path), zone_schedule=zs.applied)
    segs = no_fly_segments(result, run, SimpleNamespace(origin=ORIGIN))
    assert [(g["from_s"], g["zones"], g["min_clearance_m"]) for g in segs] == [
        (0.0, 0, None), (10.0, 1, pytest.approx(7.0))]


def test_cli_refuses_a_bad_schedule(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parser().parse_args(["case1", "--no-fly-at", "soon:z.toml"])
    assert "expected T:FILE" in capsys.readouterr().err
    a = parser().parse_args(["case1", "--no-fly", str(FIG8), "--no-fly-at", f"5:{FIG8}"])
    assert a.no_fly_at == [(5.0, str(FIG8))]
    assert mission_cmd.run(a) == 2  # without --no-fly-via gcs
    assert "--no-fly-at needs --no-fly FILE --no-fly-via gcs" in capsys.readouterr().err
    a = parser().parse_args(["case1", "--no-fly", str(FIG8), "--no-fly-via", "gcs", "--duration",
                             "20", "--no-fly-at", f"25:{FIG8}"])
    assert mission_cmd.run(a) == 2
    assert "not before the mission's end (20 s)" in capsys.readouterr().err


def test_help_names_the_option() -> None:
    out = subprocess.run([sys.executable, "-m", "sim.cli", "mission", "--help"], capture_output=True,
                         text=True, cwd=ROOT, check=True).stdout
    assert "--no-fly-at T:FILE" in out


def test_write_atomic_replaces_whole_and_keeps_the_old_file_on_failure(tmp_path: Path) -> None:
    from gcs_bridge.atomic import write_atomic

    p = tmp_path / "f.json"
    write_atomic(p, "one")
    write_atomic(p, b"two")
    assert p.read_text() == "two" and sorted(x.name for x in tmp_path.iterdir()) == ["f.json"]
    (tmp_path / "d").mkdir()
    with pytest.raises(OSError):
        write_atomic(tmp_path / "d", "x")  # a folder cannot be replaced by a file
    assert p.read_text() == "two" and sorted(x.name for x in tmp_path.iterdir()) == ["d", "f.json"]
